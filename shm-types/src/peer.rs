//! Who is behind an iceoryx2 node, judged by something a process cannot claim by a name: the
//! pid iceoryx2 encodes in every [`UniqueNodeId`], and the executable that process runs as the
//! kernel sees it (`/proc/<pid>/exe`). motor-io identifies the daemon this way (its "the daemon is
//! the only source" rule), and the daemon identifies motor-io (its liveness watch): a process
//! that merely names its node `hiprehabd` or `hiprehab-motor-io` is neither.
//!
//! Reading another process' `/proc/<pid>/exe` needs the same user (or `CAP_SYS_PTRACE`): the
//! shipped units run the daemon and motor-io as the service user. What it does not cover
//! (docs/SAFETY.md): a process that can write the domain's shared memory directly can forge a
//! node id; that is what the closed domain is for.

use std::path::{Path, PathBuf};

use iceoryx2::identifiers::UniqueNodeId;
use iceoryx2::prelude::ipc;

/// What a node's process turned out to be when it is not the expected executable.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NotThat {
    /// The node id carries no pid.
    NoPid,
    /// The process runs another executable (the path the kernel resolved; `… (deleted)` for
    /// a binary replaced while it runs).
    OtherExe {
        /// Its process.
        pid: i32,
        /// What `/proc/<pid>/exe` resolved to.
        exe: PathBuf,
    },
    /// `/proc/<pid>/exe` could not be read (the process is gone, or another user's).
    Unreadable {
        /// Its process.
        pid: i32,
        /// Why.
        error: String,
    },
}

impl NotThat {
    /// The node's process, if the id carried one.
    pub fn pid(&self) -> Option<i32> {
        match self {
            NotThat::NoPid => None,
            NotThat::OtherExe { pid, .. } | NotThat::Unreadable { pid, .. } => Some(*pid),
        }
    }

    /// What its executable is, or why that is unknown.
    pub fn exe_text(&self) -> String {
        match self {
            NotThat::NoPid => "no pid in the node id".into(),
            NotThat::OtherExe { exe, .. } => exe.display().to_string(),
            NotThat::Unreadable { error, .. } => format!("unreadable ({error})"),
        }
    }
}

/// The pid of the process that created the node `id`.
pub fn node_pid(id: &UniqueNodeId) -> Option<i32> {
    id.pid::<ipc::Service>().ok().map(|p| p.value())
}

/// The executable process `pid` runs, as the kernel sees it.
pub fn exe_of(pid: i32) -> std::io::Result<PathBuf> {
    std::fs::read_link(format!("/proc/{pid}/exe"))
}

/// `Ok(pid)` if the node `id` belongs to a live process running `exe` (a canonical path, see
/// [`sibling_executable`]), else what it is instead.
pub fn node_runs(id: &UniqueNodeId, exe: &Path) -> Result<i32, NotThat> {
    let pid = node_pid(id).ok_or(NotThat::NoPid)?;
    match exe_of(pid) {
        Ok(e) if e == exe => Ok(pid),
        Ok(e) => Err(NotThat::OtherExe { pid, exe: e }),
        Err(e) => Err(NotThat::Unreadable {
            pid,
            error: e.to_string(),
        }),
    }
}

/// The canonical path of the executable `name` next to this process' own executable (the
/// installed layout: every hiprehab binary in one directory), or `path` itself if given;
/// an error naming `what` if it does not exist.
pub fn sibling_executable(path: Option<&Path>, name: &str, what: &str) -> Result<PathBuf, String> {
    let (p, derived) = match path {
        Some(p) => (p.to_path_buf(), false),
        None => (
            std::env::current_exe()
                .map_err(|e| format!("this process' executable: {e}"))?
                .with_file_name(name),
            true,
        ),
    };
    match p.canonicalize() {
        Ok(c) => Ok(c),
        // Next to this process' own executable, whose path the kernel gives canonical
        // (/proc/self/exe), or an absolute path resolved so before (hiprehabd's main hands its
        // resolved path on): a service user that may run the binaries but not search every
        // directory above them (a checkout under a root-only directory) cannot canonicalize it,
        // and need not. A path that is not canonical matches no /proc/<pid>/exe: the safe side.
        Err(e)
            if (derived || p.is_absolute()) && e.kind() == std::io::ErrorKind::PermissionDenied =>
        {
            Ok(p)
        }
        Err(e) => Err(format!("{what} {}: {e}", p.display())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_runs_its_own_executable_and_not_another() {
        let me = std::env::current_exe().unwrap().canonicalize().unwrap();
        assert_eq!(exe_of(std::process::id() as i32).unwrap(), me);
        assert!(exe_of(i32::MAX).is_err(), "no such process");
        let other = sibling_executable(None, "no-such-binary", "the test binary").unwrap_err();
        assert!(
            other.contains("the test binary") && other.contains("no-such-binary"),
            "{other}"
        );
        assert_eq!(sibling_executable(Some(&me), "ignored", "x").unwrap(), me);
    }
}
