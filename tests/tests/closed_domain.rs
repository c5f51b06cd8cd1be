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
    assert!(
        out.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

impl Users {
    fn new(tag: &str) -> Self {
        let group = format!("hrg{tag}");
        run_ok(Command::new("groupadd").args(["--system", &group]));
        Users {
            group,
            users: Vec::new(),
        }
    }

    /// A system user with primary group `primary` and supplementary groups `extra`.
    fn add(&mut self, name: &str, primary: Option<&str>, extra: &[&str]) -> (u32, u32) {
        let mut c = Command::new("useradd");
        c.args([
            "--system",
            "--no-create-home",
            "--shell",
            "/usr/sbin/nologin",
        ]);
        match primary {
            Some(g) => c.args(["-g", g]),
            None => c.arg("--user-group"),
        };
        if !extra.is_empty() {
            c.args(["-G", &extra.join(",")]);
        }
        run_ok(c.arg(name));
        self.users.push(name.to_owned());
        let user = nix::unistd::User::from_name(name)
            .unwrap()
            .expect("user just created");
        (user.uid.as_raw(), user.gid.as_raw())
    }
}

impl Drop for Users {
    fn drop(&mut self) {
        for u in self.users.iter().rev() {
            let _ = Command::new("userdel").arg(u).status();
            // --user-group's group, if userdel left it
            let _ = Command::new("groupdel")
                .arg(u)
                .stderr(Stdio::null())
                .status();
        }
        let _ = Command::new("groupdel").arg(&self.group).status();
    }
}

/// `program args` as `user` with the groups a login would give (`setpriv --init-groups`), the
/// domain's environment kept.
fn as_user(user: &str, env: &[(&str, String)], program: &Path, args: &[&str]) -> Command {
    let gid = nix::unistd::User::from_name(user)
        .unwrap()
        .expect("test user")
        .gid;
    let mut c = Command::new("setpriv");
    c.args([
        &format!("--reuid={user}"),
        &format!("--regid={gid}"),
        "--init-groups",
        "--",
    ]);
    c.arg(program).args(args);
    c.envs(env.iter().map(|(k, v)| (*k, v.as_str())));
    c
}

/// `program args` as the service `user` the way the shipped units start it: in a mount namespace
/// of its own with the domain's `shm/` bound on `/dev/shm` (`BindPaths=/run/hiprehab/shm:/dev/shm`,
/// set up by root, so the process stays in the host's user namespace), with the rights the units
/// grant (`AmbientCapabilities=CAP_SYS_NICE CAP_IPC_LOCK`: the daemon, motor-io and the emulator
/// at their SCHED_FIFO priorities).
fn as_service(
    user: &str,
    shm: &Path,
    env: &[(&str, String)],
    program: &Path,
    args: &[&str],
) -> Command {
    let gid = nix::unistd::User::from_name(user)
        .unwrap()
        .expect("test user")
        .gid;
    let mut c = Command::new("unshare");
    c.args([
        "--mount",
        "--propagation",
        "slave",
        "--",
        "/bin/sh",
        "-c",
        r#"mount --bind "$1" /dev/shm && shift && exec "$@""#,
        "sh",
    ]);
    c.arg(shm);
    c.args([
        "setpriv",
        &format!("--reuid={user}"),
        &format!("--regid={gid}"),
        "--init-groups",
    ]);
    c.args([
        "--inh-caps=+sys_nice,+ipc_lock",
        "--ambient-caps=+sys_nice,+ipc_lock",
        "--",
    ]);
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
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!(
                "{cmd:?} still running after {limit:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    (child.wait_with_output().unwrap(), start.elapsed())
}

fn text(out: &Output) -> String {
    format!(
        "status {:?}\nstdout: {}\nstderr: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

struct Daemon(Child, PathBuf);

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(self.0.id() as i32),
            nix::sys::signal::Signal::SIGTERM,
        );
        let deadline = Instant::now() + Duration::from_secs(5);
        while self.0.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
        if std::thread::panicking() {
            eprintln!(
                "daemon's stderr: {}",
                std::fs::read_to_string(&self.1).unwrap_or_default()
            );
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
    let env = [
        (hiprehab_shm::ENV_ROOT, root.display().to_string()),
        (hiprehab_shm::ENV_PREFIX, prefix.clone()),
    ];
    let cfg_path = scratch.path().join("hiprehab.toml");
    std::fs::write(&cfg_path, toml::to_string(&test_config()).unwrap()).unwrap();
    std::fs::set_permissions(&cfg_path, std::fs::Permissions::from_mode(0o644)).unwrap();
    let cfg = cfg_path.display().to_string();

    let err_path = scratch.path().join("hiprehabd.err");
    let err = std::fs::File::create(&err_path).unwrap();
    let mut daemon_cmd = as_user(
        &svc,
        &env,
        &bin("hiprehabd"),
        &["--config", &cfg, "--rt", "degrade"],
    );
    let mut daemon = Daemon(
        daemon_cmd
            .current_dir(scratch.path())
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .unwrap(),
        err_path,
    );

    // the member: status until the daemon answers
    let cli = bin("hiprehab");
    let start = Instant::now();
    let status = loop {
        let mut d = daemon;
        if let Some(exit) = d.0.try_wait().unwrap() {
            panic!(
                "hiprehabd as {svc} exited ({exit}): {}",
                std::fs::read_to_string(&d.1).unwrap_or_default()
            );
        }
        daemon = d;
        let (out, _) = output_within(
            &mut as_user(&member, &env, &cli, &["status"]),
            Duration::from_secs(10),
        );
        if out.status.success() {
            break out;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the member's `hiprehab status` never succeeded:\n{}\ndaemon: {}",
            text(&out),
            std::fs::read_to_string(&daemon.1).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(
        String::from_utf8_lossy(&status.stdout).contains("status ok"),
        "{}",
        text(&status)
    );
    println!(
        "member {member}: {}",
        String::from_utf8_lossy(&status.stdout)
            .lines()
            .next()
            .unwrap_or("")
    );

    // root's CLI too (before: it timed out against a daemon of another user)
    let (out, _) = output_within(
        &mut as_root(&env, &cli, &["status"]),
        Duration::from_secs(10),
    );
    assert!(
        out.status.success(),
        "root's `hiprehab status`: {}",
        text(&out)
    );

    // the files: owned by the service user, in shm/ (not the host's /dev/shm)
    let shm = root.join(SHM_SUBDIR);
    let objects: Vec<(String, std::fs::Metadata)> = std::fs::read_dir(&shm)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                e.metadata().unwrap(),
            )
        })
        .collect();
    let global_mgmt = objects
        .iter()
        .find(|(n, _)| n.starts_with(&prefix) && n.ends_with(GLOBAL_MGMT_SUFFIX))
        .map(|(n, _)| shm.join(n))
        .unwrap_or_else(|| {
            panic!(
                "no {GLOBAL_MGMT_SUFFIX} in {}: {:?}",
                shm.display(),
                objects.iter().map(|o| &o.0).collect::<Vec<_>>()
            )
        });
    assert!(
        objects
            .iter()
            .any(|(n, m)| n.starts_with(&prefix) && m.uid() == svc_uid),
        "no object of the daemon's user in {}",
        shm.display()
    );
    let host: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    assert!(
        host.is_empty(),
        "objects of the closed domain in the host's /dev/shm: {host:?}"
    );
    for dir in [&root, &shm] {
        let m = std::fs::metadata(dir).unwrap();
        assert_eq!(
            (m.mode() & 0o7777, m.uid(), m.gid()),
            (0o2770, svc_uid, gid),
            "{}",
            dir.display()
        );
    }

    // the outsider: refused at once, clearly, by every process kind
    let not_in_group = format!("you are not in group {group}");
    for (what, program, args) in [
        ("hiprehab status", cli.clone(), vec!["status"]),
        ("hiprehab estop", cli.clone(), vec!["estop"]),
        (
            "hiprehab-planner (setpoint publisher)",
            bin("hiprehab-planner"),
            vec![
                "--config",
                &cfg,
                "--exercise",
                "sine:axis=x,amp_deg=5,freq_hz=0.5,cycles=1",
                "--no-wait-enabled",
            ],
        ),
        (
            "hiprehab-motor-io (command subscriber)",
            bin("hiprehab-motor-io"),
            vec!["--config", &cfg, "--backend", "sim", "--rt", "degrade"],
        ),
    ] {
        let (out, took) = output_within(
            as_user(&outsider, &env, &program, &args).current_dir(scratch.path()),
            Duration::from_secs(10),
        );
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success()
                && stderr.contains(&not_in_group)
                && stderr.contains(&root.display().to_string()),
            "outsider's {what}: {}",
            text(&out)
        );
        assert!(
            took < Duration::from_secs(3),
            "outsider's {what} took {took:?} (a time-out, not a refusal)"
        );
        println!(
            "outsider {what}: refused in {} ms: {}",
            took.as_millis(),
            stderr
                .lines()
                .find(|l| l.contains(&not_in_group))
                .unwrap_or("")
                .trim()
        );
    }
    // … and the old attack: 16 bytes into global_mgmt, with plain tools
    let gm = global_mgmt.display().to_string();
    let mut attack = as_user(
        &outsider,
        &[],
        Path::new("/bin/sh"),
        &["-c", &format!("printf 0123456789abcdef > '{gm}'")],
    );
    let (out, _) = output_within(&mut attack, Duration::from_secs(5));
    assert!(
        !out.status.success() && String::from_utf8_lossy(&out.stderr).contains("Permission denied"),
        "outsider writing {gm}: {}",
        text(&out)
    );
    let (out, _) = output_within(
        &mut as_user(
            &outsider,
            &[],
            Path::new("/bin/ls"),
            &[&shm.display().to_string()],
        ),
        Duration::from_secs(5),
    );
    assert!(
        !out.status.success(),
        "outsider listing {}: {}",
        shm.display(),
        text(&out)
    );

    // the member still gets through, and can stop
    let (out, _) = output_within(
        &mut as_user(&member, &env, &cli, &["estop"]),
        Duration::from_secs(10),
    );
    assert!(
        out.status.success() && String::from_utf8_lossy(&out.stdout).contains("estop ok"),
        "member's estop after the outsider's attempts: {}",
        text(&out)
    );
    let (out, _) = output_within(
        &mut as_user(&member, &env, &cli, &["status"]),
        Duration::from_secs(10),
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("estop"),
        "state after the member's estop: {}",
        text(&out)
    );
    drop(daemon);
}

/// What the observer thread saw on the domain's feedback and telemetry.
#[derive(Default)]
struct Observed {
    /// Set by the test: the first feedback after this (its sample time) showing every motor
    /// braked by the E-stop is recorded in `braked_ns`.
    armed_ns: Option<u64>,
    braked_ns: Option<u64>,
    /// Any feedback with an E-stop bit since `armed_ns` (or ever, unarmed).
    estop_seen: bool,
    feedback: u64,
    state: Option<u8>,
}

/// Every motor of the leg braked by motor-io's E-stop, in a drive's answer (online).
fn all_braked(f: &hiprehab_shm::MotorFeedback) -> bool {
    use hiprehab_shm::{motor_fault, motor_status};
    f.motors[..3].iter().all(|m| {
        m.fault.intersects(motor_fault::ESTOP)
            && m.status & motor_status::BRAKE != 0
            && m.status & motor_status::ONLINE != 0
    })
}

/// A thread in the closed domain (its own mount namespace: the test process itself never
/// entered it) that follows every feedback and telemetry sample into `seen`.
fn observe(
    root: PathBuf,
    prefix: String,
    seen: std::sync::Arc<std::sync::Mutex<Observed>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> std::thread::JoinHandle<()> {
    use hiprehab_shm::iceoryx2::prelude::*;
    use hiprehab_shm::qos;
    std::thread::spawn(move || {
        // unshare(CLONE_NEWNS) moves only this thread (CLONE_FS is implied): the bind of shm/ on
        // /dev/shm is seen by this thread alone, and the children the test starts from its own
        // thread enter the domain by themselves as in production.
        let d = hiprehab_shm::domain::enter_domain(&root)
            .expect("the observer thread enters the closed domain");
        assert!(
            matches!(d, hiprehab_shm::domain::Domain::Closed { .. }),
            "{d:?}"
        );
        let cfg = hiprehab_shm::iceoryx2_config(Some(&prefix), Some(&root)).unwrap();
        let node = hiprehab_shm::create_node::<ipc::Service>(
            "test-observer",
            &cfg,
            SignalHandlingMode::Disabled,
        )
        .expect("observer node");
        let fsvc = qos::open_feedback_service(&node).expect("feedback service");
        let fb = qos::subscriber(&fsvc, None).expect("feedback subscriber");
        let tsvc = qos::open_telemetry_service(&node).expect("telemetry service");
        let tel = qos::subscriber(&tsvc, None).expect("telemetry subscriber");
        while !stop.load(std::sync::atomic::Ordering::SeqCst) {
            {
                let mut s = seen.lock().unwrap();
                while let Ok(Some(sample)) = fb.receive() {
                    let f = *sample.payload();
                    s.feedback += 1;
                    if f.motors[..3]
                        .iter()
                        .any(|m| m.fault.intersects(hiprehab_shm::motor_fault::ESTOP))
                    {
                        s.estop_seen = true;
                    }
                    if let Some(t0) = s.armed_ns {
                        if s.braked_ns.is_none() && f.timestamp_ns >= t0 && all_braked(&f) {
                            s.braked_ns = Some(f.timestamp_ns);
                        }
                    }
                }
                while let Ok(Some(sample)) = tel.receive() {
                    s.state = Some(sample.payload().state);
                }
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    })
}

fn wait_until(what: &str, limit: Duration, mut f: impl FnMut() -> bool, logs: &dyn Fn() -> String) {
    let start = Instant::now();
    while !f() {
        assert!(
            start.elapsed() < limit,
            "timeout ({limit:?}) waiting for {what}\n{}",
            logs()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn median_max(v: &[f64]) -> (f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    (s[s.len() / 2], s[s.len() - 1])
}

/// Issue #11 finding 8 for the operator who is a member of the group, not the service user:
/// `kill` of motor-io is refused to them (EPERM), so before the E-stop socket their only path was
/// the daemon's, which a frozen daemon blocks. The stack runs as the service user in a closed
/// domain — hiprehabd, motor-io over the serial link, and the emulator as the drives on the far
/// side of its pty — and the member's `hiprehab estop` must brake every motor (the drives'
/// sample showing it) within [`ESTOP_BOUND`], the daemon frozen (SIGSTOP) or not, each
/// `HIPREHAB_ESTOP_RUNS` times (default 3; `bench/estop-latency.sh` runs 25). An outsider's
/// `hiprehab estop` is refused at the socket and moves nothing.
#[test]
fn a_member_stops_every_motor_over_the_serial_link_with_the_daemon_frozen() {
    /// The worst-case time this test accepts from the member's `hiprehab estop` (process start)
    /// to the drives' sample with every motor braked; the measured figures are far below
    /// (docs/PROTOCOL.md §8), the bound leaves room for this shared 2-core VM without real time.
    const ESTOP_BOUND: Duration = Duration::from_millis(250);
    if !nix::unistd::geteuid().is_root() {
        println!(
            "SKIPPED closed_domain estop: needs root to create the test users (useradd/userdel)"
        );
        return;
    }
    let runs: usize = std::env::var("HIPREHAB_ESTOP_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3)
        .max(1);
    let tag = format!("{}e", std::process::id() % 1_000_000);
    let mut users = Users::new(&tag);
    let group = users.group.clone();
    let svc = format!("hrs{tag}");
    let (svc_uid, gid) = users.add(&svc, Some(&group), &[]);
    let member = format!("hrm{tag}");
    let outsider = format!("hro{tag}");
    let (member_uid, _) = users.add(&member, None, &[&group]);
    users.add(&outsider, None, &[]);

    let scratch = tempfile::tempdir().unwrap();
    std::fs::set_permissions(scratch.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    // the emulator (as the service user) writes its pty's path here
    let svc_dir = scratch.path().join("svc");
    std::fs::create_dir(&svc_dir).unwrap();
    nix::unistd::chown(&svc_dir, Some(svc_uid.into()), Some(gid.into())).unwrap();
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
    let env = [
        (hiprehab_shm::ENV_ROOT, root.display().to_string()),
        (hiprehab_shm::ENV_PREFIX, prefix.clone()),
    ];
    let cfg_path = scratch.path().join("hiprehab.toml");
    std::fs::write(&cfg_path, toml::to_string(&test_config()).unwrap()).unwrap();
    std::fs::set_permissions(&cfg_path, std::fs::Permissions::from_mode(0o644)).unwrap();
    let cfg = cfg_path.display().to_string();
    let log = |name: &str| scratch.path().join(format!("{name}.err"));
    let logs = || {
        ["hiprehabd", "motor-io", "emulator"]
            .iter()
            .map(|n| {
                format!(
                    "--- {n}:\n{}",
                    std::fs::read_to_string(log(n)).unwrap_or_default()
                )
            })
            .collect::<String>()
    };
    let spawn_svc = |name: &str, program: &str, args: &[&str]| {
        let err = std::fs::File::create(log(name)).unwrap();
        let out = std::fs::File::create(scratch.path().join(format!("{name}.out"))).unwrap();
        Daemon(
            as_service(&svc, &root.join(SHM_SUBDIR), &env, &bin(program), args)
                .current_dir(&svc_dir)
                .stdout(out)
                .stderr(err)
                .spawn()
                .unwrap(),
            log(name),
        )
    };

    let daemon = spawn_svc(
        "hiprehabd",
        "hiprehabd",
        &["--config", &cfg, "--rt", "degrade"],
    );
    let link = svc_dir.join("emulator.pty");
    let link_s = link.display().to_string();
    let emulator = spawn_svc(
        "emulator",
        "hiprehab-emulator",
        &[
            "--config",
            &cfg,
            "--pty",
            "--pty-link",
            &link_s,
            "--priority",
            hiprehab_tests::EMULATOR_PRIORITY,
        ],
    );
    let mut pty = String::new();
    wait_until(
        "the emulator's pty",
        Duration::from_secs(10),
        || {
            pty = std::fs::read_to_string(&link)
                .unwrap_or_default()
                .trim()
                .to_owned();
            !pty.is_empty()
        },
        &logs,
    );
    let motor_io = spawn_svc(
        "motor-io",
        "hiprehab-motor-io",
        &[
            "--config",
            &cfg,
            "--backend",
            "serial",
            "--serial-device",
            &pty,
            "--rt",
            "degrade",
        ],
    );

    // motor-io's socket: the service user's, the group's, nobody else's
    let sock = root.join(format!(
        "{prefix}{}",
        hiprehab_shm::estop::ESTOP_SOCKET_NAME
    ));
    wait_until(
        "motor-io's E-stop socket",
        Duration::from_secs(10),
        || sock.exists(),
        &logs,
    );
    let m = std::fs::metadata(&sock).unwrap();
    assert_eq!(
        (m.mode() & 0o7777, m.uid(), m.gid()),
        (hiprehab_shm::estop::ESTOP_SOCKET_MODE, svc_uid, gid),
        "{}",
        sock.display()
    );

    let seen = std::sync::Arc::new(std::sync::Mutex::new(Observed::default()));
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    struct Stop(
        std::sync::Arc<std::sync::atomic::AtomicBool>,
        Option<std::thread::JoinHandle<()>>,
    );
    impl Drop for Stop {
        fn drop(&mut self) {
            self.0.store(true, std::sync::atomic::Ordering::SeqCst);
            if let Some(h) = self.1.take() {
                let _ = h.join();
            }
        }
    }
    let observer = Stop(
        stop.clone(),
        Some(observe(root.clone(), prefix.clone(), seen.clone(), stop)),
    );
    let state = || seen.lock().unwrap().state;
    let cli = bin("hiprehab");
    let member_cli = |args: &[&str]| {
        output_within(
            &mut as_user(&member, &env, &cli, args),
            Duration::from_secs(10),
        )
        .0
    };
    wait_until(
        "feedback over the serial link in the daemon's telemetry",
        Duration::from_secs(20),
        || {
            seen.lock().unwrap().feedback > 50
                && state() == Some(hiprehab_shm::State::Disabled as u8)
        },
        &logs,
    );

    let enable = || {
        let mut out = member_cli(&["enable"]);
        for _ in 0..20 {
            if out.status.success() {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
            out = member_cli(&["enable"]);
        }
        assert!(out.status.success(), "member's enable: {}", text(&out));
        wait_until(
            "Enabled",
            Duration::from_secs(10),
            || state() == Some(hiprehab_shm::State::Enabled as u8),
            &logs,
        );
    };
    enable();

    // The outsider cannot reach the socket: refused clearly, and nothing is braked.
    seen.lock().unwrap().estop_seen = false;
    let (out, took) = output_within(
        &mut as_user(&outsider, &env, &cli, &["estop"]),
        Duration::from_secs(10),
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && stderr.contains(&sock.display().to_string())
            && stderr.contains("Permission denied")
            && stderr.contains(&format!("you are not in group {group}"))
            && stderr.contains("E-STOP NOT DELIVERED"),
        "outsider's estop: {}",
        text(&out)
    );
    assert!(
        took < Duration::from_secs(3),
        "outsider's estop took {took:?}"
    );
    std::thread::sleep(Duration::from_millis(200));
    assert!(
        !seen.lock().unwrap().estop_seen && state() == Some(hiprehab_shm::State::Enabled as u8),
        "the outsider's estop reached motor-io\n{}",
        logs()
    );
    println!(
        "outsider's estop: refused in {} ms: {}",
        took.as_millis(),
        stderr
            .lines()
            .find(|l| l.contains("estop.sock"))
            .unwrap_or("")
            .trim()
    );

    let pid_of = |d: &Daemon| nix::unistd::Pid::from_raw(d.0.id() as i32);
    let mut times = [Vec::new(), Vec::new()];
    for run in 0..2 * runs {
        let frozen = run % 2 == 1;
        if frozen {
            nix::sys::signal::kill(pid_of(&daemon), nix::sys::signal::Signal::SIGSTOP).unwrap();
            std::thread::sleep(Duration::from_millis(100));
        }
        {
            let mut s = seen.lock().unwrap();
            s.braked_ns = None;
            s.armed_ns = Some(hiprehab_shm::now_ns());
        }
        let t0 = hiprehab_shm::now_ns();
        let mut estop = as_user(&member, &env, &cli, &["estop"]);
        let child = estop
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        wait_until(
            "every motor braked after the member's estop",
            Duration::from_secs(5),
            || seen.lock().unwrap().braked_ns.is_some(),
            &logs,
        );
        let took_ms = (seen.lock().unwrap().braked_ns.unwrap() - t0) as f64 / 1e6;
        times[usize::from(frozen)].push(took_ms);
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        println!("run {run} (daemon {}): member's hiprehab estop → every motor braked (drives' sample) {took_ms:.2} ms", if frozen { "frozen" } else { "running" });
        assert!(
            took_ms < ESTOP_BOUND.as_secs_f64() * 1e3,
            "E-stop took {took_ms:.2} ms (bound {ESTOP_BOUND:?})\n{}",
            logs()
        );
        assert!(
            out.status.success()
                && stderr.contains("E-stop socket")
                && stderr.contains("took the stop"),
            "member's estop: {}",
            text(&out)
        );
        assert_eq!(
            stderr.contains("WARNING: the daemon did not take the E-stop"),
            frozen,
            "member's estop: {}",
            text(&out)
        );
        if frozen {
            nix::sys::signal::kill(pid_of(&daemon), nix::sys::signal::Signal::SIGCONT).unwrap();
        }
        wait_until(
            "the daemon out of Enabled",
            Duration::from_secs(10),
            || state() != Some(hiprehab_shm::State::Enabled as u8),
            &logs,
        );
        // only the operator's reset releases, into Disabled
        let mut out = member_cli(&["reset"]);
        for _ in 0..20 {
            if out.status.success() {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
            out = member_cli(&["reset"]);
        }
        assert!(
            out.status.success(),
            "member's reset: {}\n{}",
            text(&out),
            logs()
        );
        wait_until(
            "Disabled after the reset",
            Duration::from_secs(10),
            || state() == Some(hiprehab_shm::State::Disabled as u8),
            &logs,
        );
        if run + 1 < 2 * runs {
            enable();
        }
    }
    let motor_io_log = std::fs::read_to_string(log("motor-io")).unwrap_or_default();
    assert!(
        motor_io_log.contains(&format!(
            "E-STOP from the E-stop socket by uid {member_uid} "
        )),
        "the member is named in motor-io's log:\n{motor_io_log}"
    );
    // The signal input stays for root and the service user (here: root), the same latch.
    {
        let mut s = seen.lock().unwrap();
        s.braked_ns = None;
        s.armed_ns = Some(hiprehab_shm::now_ns());
    }
    nix::sys::signal::kill(pid_of(&motor_io), nix::sys::signal::Signal::SIGUSR1).unwrap();
    wait_until(
        "every motor braked after root's SIGUSR1",
        Duration::from_secs(5),
        || seen.lock().unwrap().braked_ns.is_some(),
        &logs,
    );
    for (case, v) in ["running", "frozen"].iter().zip(&times) {
        let (median, max) = median_max(v);
        println!("E-stop over the serial link, member's CLI, daemon {case}: n = {}, median {median:.2} ms, max {max:.2} ms", v.len());
    }
    drop(observer);
    drop(motor_io);
    drop(emulator);
    drop(daemon);
}
