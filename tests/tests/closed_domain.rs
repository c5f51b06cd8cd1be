//! The closed domain as real users (issue #11, findings 3 and 4; docs/SAFETY.md, part
//! "closed domain"): the daemon runs as a service user in a closed domain (root and `shm/` mode
//! 2770, service user : test group, as `systemd/tmpfiles.d/hiprehab.conf` makes `/run/hiprehab`);
//! * a member of the group (not the service user) and root run `hiprehab status` and
//!   `hiprehab estop` (before: `NodeCreationFailure`, and root's CLI timed out);
//! * a user outside the group is refused at once with "you are not in group …" by the CLI, the
//!   planner (setpoint publisher) and motor-io (command subscriber), cannot list or write the
//!   domain's `…global_mgmt`, and nothing of the domain is in the host's `/dev/shm` (before:
//!   `global_mgmt` was 0666 there, and 16 bytes written into it blocked every new node);
//! * after the outsider's attempts a member still gets through.
//!
//! Needs root (it creates and removes three system users and a group with useradd/userdel);
//! skipped with a printed reason otherwise.

use hiprehab_shm::domain::{create_closed_domain, SHM_SUBDIR};
use hiprehab_shm::testing::GLOBAL_MGMT_SUFFIX;
use hiprehab_tests::{bin, test_config};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Temporary system users and their group, removed on drop.
struct Users {
    group: String,
    users: Vec<String>,
}

fn run_ok(cmd: &mut Command) {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(out.status.success(), "{cmd:?}: {}", String::from_utf8_lossy(&out.stderr));
}

impl Users {
    fn new(tag: &str) -> Self {
        let group = format!("hrg{tag}");
        run_ok(Command::new("groupadd").args(["--system", &group]));
        Users { group, users: Vec::new() }
    }

    /// A system user with primary group `primary` and supplementary groups `extra`.
    fn add(&mut self, name: &str, primary: Option<&str>, extra: &[&str]) -> (u32, u32) {
        let mut c = Command::new("useradd");
        c.args(["--system", "--no-create-home", "--shell", "/usr/sbin/nologin"]);
        match primary {
            Some(g) => c.args(["-g", g]),
            None => c.arg("--user-group"),
        };
        if !extra.is_empty() {
            c.args(["-G", &extra.join(",")]);
        }
        run_ok(c.arg(name));
        self.users.push(name.to_owned());
        let user = nix::unistd::User::from_name(name).unwrap().expect("user just created");
        (user.uid.as_raw(), user.gid.as_raw())
    }
}

impl Drop for Users {
    fn drop(&mut self) {
        for u in self.users.iter().rev() {
            let _ = Command::new("userdel").arg(u).status();
            // --user-group's group, if userdel left it
            let _ = Command::new("groupdel").arg(u).stderr(Stdio::null()).status();
        }
        let _ = Command::new("groupdel").arg(&self.group).status();
    }
}

/// `program args` as `user` with the groups a login would give (`setpriv --init-groups`), the
/// domain's environment kept.
fn as_user(user: &str, env: &[(&str, String)], program: &Path, args: &[&str]) -> Command {
    let gid = nix::unistd::User::from_name(user).unwrap().expect("test user").gid;
    let mut c = Command::new("setpriv");
    c.args([&format!("--reuid={user}"), &format!("--regid={gid}"), "--init-groups", "--"]);
    c.arg(program).args(args);
    c.envs(env.iter().map(|(k, v)| (*k, v.as_str())));
    c
}

fn as_root(env: &[(&str, String)], program: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(program);
    c.args(args).envs(env.iter().map(|(k, v)| (*k, v.as_str())));
    c
}

/// Runs `cmd` with a deadline; returns its output and how long it took.
fn output_within(cmd: &mut Command, limit: Duration) -> (Output, Duration) {
    let start = Instant::now();
    let mut child = cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!("{cmd:?} still running after {limit:?}: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    (child.wait_with_output().unwrap(), start.elapsed())
}

fn text(out: &Output) -> String {
    format!("status {:?}\nstdout: {}\nstderr: {}", out.status.code(), String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

struct Daemon(Child, PathBuf);

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.0.id() as i32), nix::sys::signal::Signal::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(5);
        while self.0.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
        if std::thread::panicking() {
            eprintln!("daemon's stderr: {}", std::fs::read_to_string(&self.1).unwrap_or_default());
        }
    }
}

#[test]
fn members_reach_the_closed_domain_and_outsiders_are_refused() {
    if !nix::unistd::geteuid().is_root() {
        println!("SKIPPED closed_domain: needs root to create the test users (useradd/userdel)");
        return;
    }
    let tag = format!("{}", std::process::id() % 1_000_000);
    let mut users = Users::new(&tag);
    let group = users.group.clone();
    let (svc_uid, gid) = users.add(&format!("hrs{tag}"), Some(&group), &[]);
    let member = format!("hrm{tag}");
    let outsider = format!("hro{tag}");
    users.add(&member, None, &[&group]);
    users.add(&outsider, None, &[]);
    let svc = format!("hrs{tag}");

    // the domain, as tmpfiles.d makes /run/hiprehab; config and logs in a readable scratch dir
    let scratch = tempfile::tempdir().unwrap();
    std::fs::set_permissions(scratch.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let root = PathBuf::from(format!("/tmp/hrc{tag}"));
    let _ = std::fs::remove_dir_all(&root);
    create_closed_domain(&root, svc_uid, gid).unwrap();
    struct RemoveDir(PathBuf);
    impl Drop for RemoveDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
    let _remove_root = RemoveDir(root.clone());
    let prefix = format!("hrc{tag}_");
    let env = [(hiprehab_shm::ENV_ROOT, root.display().to_string()), (hiprehab_shm::ENV_PREFIX, prefix.clone())];
    let cfg_path = scratch.path().join("hiprehab.toml");
    std::fs::write(&cfg_path, toml::to_string(&test_config()).unwrap()).unwrap();
    std::fs::set_permissions(&cfg_path, std::fs::Permissions::from_mode(0o644)).unwrap();
    let cfg = cfg_path.display().to_string();

    let err_path = scratch.path().join("hiprehabd.err");
    let err = std::fs::File::create(&err_path).unwrap();
    let mut daemon_cmd = as_user(&svc, &env, &bin("hiprehabd"), &["--config", &cfg, "--rt", "degrade"]);
    let mut daemon = Daemon(daemon_cmd.current_dir(scratch.path()).stdout(Stdio::null()).stderr(err).spawn().unwrap(), err_path);

    // the member: status until the daemon answers
    let cli = bin("hiprehab");
    let start = Instant::now();
    let status = loop {
        let mut d = daemon;
        if let Some(exit) = d.0.try_wait().unwrap() {
            panic!("hiprehabd as {svc} exited ({exit}): {}", std::fs::read_to_string(&d.1).unwrap_or_default());
        }
        daemon = d;
        let (out, _) = output_within(&mut as_user(&member, &env, &cli, &["status"]), Duration::from_secs(10));
        if out.status.success() {
            break out;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "the member's `hiprehab status` never succeeded:\n{}\ndaemon: {}", text(&out), std::fs::read_to_string(&daemon.1).unwrap_or_default());
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(String::from_utf8_lossy(&status.stdout).contains("status ok"), "{}", text(&status));
    println!("member {member}: {}", String::from_utf8_lossy(&status.stdout).lines().next().unwrap_or(""));

    // root's CLI too (before: it timed out against a daemon of another user)
    let (out, _) = output_within(&mut as_root(&env, &cli, &["status"]), Duration::from_secs(10));
    assert!(out.status.success(), "root's `hiprehab status`: {}", text(&out));

    // the files: owned by the service user, in shm/ (not the host's /dev/shm)
    let shm = root.join(SHM_SUBDIR);
    let objects: Vec<(String, std::fs::Metadata)> = std::fs::read_dir(&shm).unwrap().map(|e| {
        let e = e.unwrap();
        (e.file_name().to_string_lossy().into_owned(), e.metadata().unwrap())
    }).collect();
    let global_mgmt = objects.iter().find(|(n, _)| n.starts_with(&prefix) && n.ends_with(GLOBAL_MGMT_SUFFIX)).map(|(n, _)| shm.join(n)).unwrap_or_else(|| panic!("no {GLOBAL_MGMT_SUFFIX} in {}: {:?}", shm.display(), objects.iter().map(|o| &o.0).collect::<Vec<_>>()));
    assert!(objects.iter().any(|(n, m)| n.starts_with(&prefix) && m.uid() == svc_uid), "no object of the daemon's user in {}", shm.display());
    let host: Vec<String> = std::fs::read_dir("/dev/shm").unwrap().filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with(&prefix)).collect();
    assert!(host.is_empty(), "objects of the closed domain in the host's /dev/shm: {host:?}");
    for dir in [&root, &shm] {
        let m = std::fs::metadata(dir).unwrap();
        assert_eq!((m.mode() & 0o7777, m.uid(), m.gid()), (0o2770, svc_uid, gid), "{}", dir.display());
    }

    // the outsider: refused at once, clearly, by every process kind
    let not_in_group = format!("you are not in group {group}");
    for (what, program, args) in [
        ("hiprehab status", cli.clone(), vec!["status"]),
        ("hiprehab estop", cli.clone(), vec!["estop"]),
        ("hiprehab-planner (setpoint publisher)", bin("hiprehab-planner"), vec!["--config", &cfg, "--exercise", "sine:axis=x,amp_deg=5,freq_hz=0.5,cycles=1", "--no-wait-enabled"]),
        ("hiprehab-motor-io (command subscriber)", bin("hiprehab-motor-io"), vec!["--config", &cfg, "--backend", "sim", "--rt", "degrade"]),
    ] {
        let (out, took) = output_within(as_user(&outsider, &env, &program, &args).current_dir(scratch.path()), Duration::from_secs(10));
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(&not_in_group) && stderr.contains(&root.display().to_string()), "outsider's {what}: {}", text(&out));
        assert!(took < Duration::from_secs(3), "outsider's {what} took {took:?} (a time-out, not a refusal)");
        println!("outsider {what}: refused in {} ms: {}", took.as_millis(), stderr.lines().find(|l| l.contains(&not_in_group)).unwrap_or("").trim());
    }
    // … and the old attack: 16 bytes into global_mgmt, with plain tools
    let gm = global_mgmt.display().to_string();
    let mut attack = as_user(&outsider, &[], Path::new("/bin/sh"), &["-c", &format!("printf 0123456789abcdef > '{gm}'")]);
    let (out, _) = output_within(&mut attack, Duration::from_secs(5));
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("Permission denied"), "outsider writing {gm}: {}", text(&out));
    let (out, _) = output_within(&mut as_user(&outsider, &[], Path::new("/bin/ls"), &[&shm.display().to_string()]), Duration::from_secs(5));
    assert!(!out.status.success(), "outsider listing {}: {}", shm.display(), text(&out));

    // the member still gets through, and can stop
    let (out, _) = output_within(&mut as_user(&member, &env, &cli, &["estop"]), Duration::from_secs(10));
    assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("estop ok"), "member's estop after the outsider's attempts: {}", text(&out));
    let (out, _) = output_within(&mut as_user(&member, &env, &cli, &["status"]), Duration::from_secs(10));
    assert!(String::from_utf8_lossy(&out.stdout).contains("estop"), "state after the member's estop: {}", text(&out));
    drop(daemon);
}
