//! The closed domain: every shared-memory object and file of a production stack lives in one
//! directory that only the service user and its group can enter.
//!
//! iceoryx2 0.10 has no run-time permission setting. It creates its files with fixed modes
//! (0600 shared memory, 0400 static configs, 0750 directories, whatever the umask), except its
//! per-domain node counter `…global_mgmt`, which it always creates 0666 in the world-writable
//! `/dev/shm`: any local user could block every new node (and with it `hiprehab estop`), and
//! no operator other than the service user could open a file the daemon created. Its only
//! switch is the build feature `dev_permissions` (every file 0666, every directory 0777), which
//! this crate enables: access is decided by the directory the files are in, not by the files.
//!
//! A domain is **closed** when its iceoryx2 root path (`$HIPREHAB_IOX2_ROOT`, systemd:
//! `/run/hiprehab`) has a subdirectory [`SHM_SUBDIR`] (`shm`). Then
//! * the root and `shm/` must give others no access at all (mode `2770`, service user and
//!   group `hiprehab`; `systemd/tmpfiles.d/hiprehab.conf`), else [`DomainError::OpenToOthers`];
//! * every process sees `shm/` as its `/dev/shm` (where glibc's `shm_open` puts iceoryx2's
//!   shared memory): the systemd units bind-mount it there (`BindPaths=`); any other process
//!   (the operator CLI, a planner started by hand, a test's child) enters a private mount
//!   namespace at start-up and bind-mounts it itself ([`enter_domain`]): as root with
//!   `unshare(CLONE_NEWNS)`, as anyone else in a new user namespace mapped to its own uid/gid,
//!   which keeps its supplementary groups, so a member of group `hiprehab` gets in;
//! * a user outside the group cannot search the root: [`DomainError::Unreachable`] ("you are
//!   not in group hiprehab"), before iceoryx2 is touched; nothing of the domain exists in the
//!   host's `/dev/shm`, so there is no `global_mgmt` to write.
//!
//! A root without `shm/` (tests' `TestDomain`, `hiprehab demo`, iceoryx2's default
//! `/tmp/iceoryx2`) is an **open** domain, for development only: with `dev_permissions` its
//! objects in `/dev/shm` are readable and writable by every local user.
//!
//! Entering must happen while the process has one thread (a mount namespace belongs to the
//! whole process only then), so it runs before `main` ([`ENTER_BEFORE_MAIN`]), and
//! [`crate::config_from_env`] reports its outcome.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use iceoryx2::prelude::SemanticString;

/// The subdirectory of a domain's root that makes it closed and becomes `/dev/shm`.
pub const SHM_SUBDIR: &str = "shm";

/// Where glibc's `shm_open` (and so iceoryx2) puts POSIX shared memory.
pub const HOST_SHM_DIR: &str = "/dev/shm";

/// What kind of domain a root path is, once entered.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Domain {
    /// No `shm/` under the root: shared memory in the host's `/dev/shm`, open to every user.
    Open,
    /// `/dev/shm` of this process is `shm_dir`, reachable only by the service user and group.
    Closed {
        /// `<root>/shm`.
        shm_dir: PathBuf,
    },
}

/// Why a process could not join a domain. `Clone`, so the outcome of the start-up attempt can
/// be returned by every later [`crate::config_from_env`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DomainError {
    /// The root (or its `shm/`) cannot be searched by this user: not in the group.
    #[error(
        "cannot reach the hiprehab domain at {root}: {reason}; you are not in group {group} \
         (an administrator adds you with `usermod -aG {group} {user}`; log in again afterwards)"
    )]
    Unreachable {
        /// The domain's root path.
        root: PathBuf,
        /// The group owning the root (name, or the number if it has none).
        group: String,
        /// This process's user name (or number).
        user: String,
        /// The failed access, e.g. "permission denied".
        reason: String,
    },
    /// A closed domain whose root or `shm/` grants others some access.
    #[error(
        "the hiprehab domain at {path} is open to every user (mode {mode:04o}); a closed domain \
         must be mode 2770, owned by the service user and group (systemd/tmpfiles.d/hiprehab.conf)"
    )]
    OpenToOthers {
        /// The directory.
        path: PathBuf,
        /// Its mode bits.
        mode: u32,
    },
    /// The private mount namespace with `shm/` as `/dev/shm` could not be set up.
    #[error("cannot enter the closed hiprehab domain at {root}: {step}: {reason}")]
    Entry {
        /// The domain's root path.
        root: PathBuf,
        /// What failed.
        step: &'static str,
        /// The OS error (and a hint).
        reason: String,
    },
}

fn user_name(uid: u32) -> String {
    nix::unistd::User::from_uid(uid.into())
        .ok()
        .flatten()
        .map(|u| u.name)
        .unwrap_or_else(|| uid.to_string())
}

fn group_name(gid: u32) -> String {
    nix::unistd::Group::from_gid(gid.into())
        .ok()
        .flatten()
        .map(|g| g.name)
        .unwrap_or_else(|| gid.to_string())
}

fn unreachable(root: &Path, err: &std::io::Error) -> DomainError {
    let group = std::fs::metadata(root)
        .map(|m| group_name(m.gid()))
        .unwrap_or_else(|_| "hiprehab".to_owned());
    DomainError::Unreachable {
        root: root.to_owned(),
        group,
        user: user_name(nix::unistd::getuid().as_raw()),
        reason: err.to_string().to_lowercase(),
    }
}

fn same_dir(a: &Path, b: &Path) -> bool {
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

/// The kind of domain at `root`, checked but not entered: [`Domain::Closed`] if `root/shm` is
/// a directory (then both directories must deny others any access), [`Domain::Open`] if it is
/// absent or the root does not exist yet (iceoryx2 creates it), [`DomainError::Unreachable`]
/// if this user cannot search the root.
pub fn domain_of(root: &Path) -> Result<Domain, DomainError> {
    let shm_dir = root.join(SHM_SUBDIR);
    match std::fs::metadata(&shm_dir) {
        Ok(m) if m.is_dir() => {
            for (path, mode) in [
                (
                    root.to_owned(),
                    std::fs::metadata(root)
                        .map_err(|e| unreachable(root, &e))?
                        .mode(),
                ),
                (shm_dir.clone(), m.mode()),
            ] {
                if mode & 0o007 != 0 {
                    return Err(DomainError::OpenToOthers {
                        path,
                        mode: mode & 0o7777,
                    });
                }
            }
            Ok(Domain::Closed { shm_dir })
        }
        Ok(_) => Ok(Domain::Open),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            // No shm/ — or no root yet; a root we cannot search would say PermissionDenied.
            match std::fs::read_dir(root) {
                Ok(_) => Ok(Domain::Open),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Domain::Open),
                Err(e) => Err(unreachable(root, &e)),
            }
        }
        Err(e) => Err(unreachable(root, &e)),
    }
}

fn entry_err<'a>(
    root: &'a Path,
    step: &'static str,
    hint: &str,
) -> impl Fn(nix::Error) -> DomainError + 'a {
    let hint = hint.to_owned();
    move |e| DomainError::Entry {
        root: root.to_owned(),
        step,
        reason: format!("{e}{hint}"),
    }
}

/// Joins the domain at `root`: for a closed one makes `root/shm` this process's `/dev/shm`
/// (nothing to do if it already is, as under the systemd units), in a private mount namespace
/// — `unshare(CLONE_NEWNS)` when the process may mount, else a user namespace mapping only its
/// own uid and gid (supplementary groups kept). Must be called while the process has a single
/// thread; [`ENTER_BEFORE_MAIN`] does it for every hiprehab binary.
pub fn enter_domain(root: &Path) -> Result<Domain, DomainError> {
    use nix::mount::{mount, MsFlags};
    use nix::sched::{unshare, CloneFlags};

    let domain = domain_of(root)?;
    let Domain::Closed { shm_dir } = &domain else {
        return Ok(domain);
    };
    let host = Path::new(HOST_SHM_DIR);
    if same_dir(shm_dir, host) {
        return Ok(domain);
    }
    let threads_hint = " (the process must still have one thread: enter the domain before \
                         spawning any)";
    if unshare(CloneFlags::CLONE_NEWNS).is_ok() {
        // Our bind mount must not propagate back to the host's mount namespace.
        mount(
            None::<&str>,
            "/",
            None::<&str>,
            MsFlags::MS_REC | MsFlags::MS_SLAVE,
            None::<&str>,
        )
        .map_err(entry_err(root, "making the mounts private", ""))?;
    } else {
        let uid = nix::unistd::getuid();
        let gid = nix::unistd::getgid();
        unshare(CloneFlags::CLONE_NEWUSER | CloneFlags::CLONE_NEWNS).map_err(entry_err(
            root,
            "unshare(CLONE_NEWUSER | CLONE_NEWNS)",
            &format!(
                "{threads_hint}; or unprivileged user namespaces are disabled \
                 (sysctl kernel.unprivileged_userns_clone / user.max_user_namespaces / \
                 kernel.apparmor_restrict_unprivileged_userns)"
            ),
        ))?;
        let write = |file: &str, text: String, step: &'static str| {
            std::fs::write(file, text).map_err(|e| DomainError::Entry {
                root: root.to_owned(),
                step,
                reason: e.to_string(),
            })
        };
        write(
            "/proc/self/uid_map",
            format!("{uid} {uid} 1\n"),
            "writing /proc/self/uid_map",
        )?;
        write(
            "/proc/self/setgroups",
            "deny\n".into(),
            "writing /proc/self/setgroups",
        )?;
        write(
            "/proc/self/gid_map",
            format!("{gid} {gid} 1\n"),
            "writing /proc/self/gid_map",
        )?;
    }
    mount(
        Some(shm_dir.as_path()),
        host,
        None::<&str>,
        MsFlags::MS_BIND,
        None::<&str>,
    )
    .map_err(entry_err(root, "bind-mounting shm/ on /dev/shm", ""))?;
    if !same_dir(shm_dir, host) {
        return Err(DomainError::Entry {
            root: root.to_owned(),
            step: "checking /dev/shm",
            reason: format!(
                "{HOST_SHM_DIR} is not {} after the bind mount",
                shm_dir.display()
            ),
        });
    }
    Ok(domain)
}

/// The root path `config_from_env` uses: `$HIPREHAB_IOX2_ROOT`, else iceoryx2's default.
pub(crate) fn root_from_env() -> PathBuf {
    match std::env::var_os(crate::ENV_ROOT).filter(|s| !s.is_empty()) {
        Some(root) => PathBuf::from(root),
        None => {
            let config = iceoryx2::config::Config::default();
            PathBuf::from(
                String::from_utf8_lossy(config.global.root_path().as_bytes()).into_owned(),
            )
        }
    }
}

/// The domain this process entered, per root path (the start-up attempt and any later one).
static ENTERED: Mutex<Vec<(PathBuf, Result<Domain, DomainError>)>> = Mutex::new(Vec::new());

/// [`enter_domain`] once per root for this process; later calls return the first outcome.
pub fn enter_domain_once(root: &Path) -> Result<Domain, DomainError> {
    let mut entered = ENTERED.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, outcome)) = entered.iter().find(|(r, _)| r == root) {
        return outcome.clone();
    }
    let outcome = enter_domain(root);
    entered.push((root.to_owned(), outcome.clone()));
    outcome
}

extern "C" fn enter_before_main() {
    let _ = enter_domain_once(&root_from_env());
}

/// Runs [`enter_domain_once`] for `$HIPREHAB_IOX2_ROOT` before `main` of every binary that
/// links this crate, while it has a single thread (an ELF `.init_array` entry); its error is
/// returned by [`crate::config_from_env`].
#[cfg(target_os = "linux")]
#[used]
#[link_section = ".init_array"]
pub static ENTER_BEFORE_MAIN: extern "C" fn() = enter_before_main;

/// The mode a closed domain's directories must have (`rwxrws---`).
pub const CLOSED_DIR_MODE: u32 = 0o2770;

/// Creates a closed domain at `root` (and `root/shm`), mode [`CLOSED_DIR_MODE`], owned by
/// `uid`/`gid` — what `systemd/tmpfiles.d/hiprehab.conf` does for `/run/hiprehab`. For tests
/// and bench set-ups run as root.
pub fn create_closed_domain(root: &Path, uid: u32, gid: u32) -> std::io::Result<()> {
    for dir in [root.to_owned(), root.join(SHM_SUBDIR)] {
        std::fs::create_dir_all(&dir)?;
        nix::unistd::chown(&dir, Some(uid.into()), Some(gid.into()))?;
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(CLOSED_DIR_MODE))?;
    }
    Ok(())
}
