//! The real `hiprehab-motor-io` binary in its own iceoryx2 domain, driven by the test acting as
//! the daemon through the shm-types helpers: start-up feedback, echoed cycles, motion, the
//! watchdog after commands stop, invalid commands, SIGTERM with nothing left behind, two legs,
//! the `--rt require` refusal and the single-feedback-publisher rule.

use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use hiprehab_shm::iceoryx2::node::NodeState;
use hiprehab_shm::iceoryx2::port::listener::Listener;
use hiprehab_shm::iceoryx2::port::notifier::Notifier;
use hiprehab_shm::iceoryx2::prelude::{ipc, CallbackProgression, Node};
use hiprehab_shm::qos::{self, HiPublisher, HiSubscriber};
use hiprehab_shm::testing::TestDomain;
use hiprehab_shm::{
    backend, motor_fault, motor_status, now_ns, MotorCommand, MotorDrive, MotorFeedback,
    LEG_MASK_BOTH, LEG_MASK_RIGHT,
};

const BIN: &str = env!("CARGO_BIN_EXE_hiprehab-motor-io");
const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hiprehab.toml");
/// Generous: the test machine may be busy building.
const WAIT: Duration = Duration::from_secs(10);

/// The test's side of the link: what the daemon holds.
struct FakeDaemon {
    commands: HiPublisher<MotorCommand>,
    command_event: Notifier<ipc::Service>,
    feedback: HiSubscriber<MotorFeedback>,
    feedback_event: Listener<ipc::Service>,
    _services: (
        qos::MotorCommandService,
        qos::MotorFeedbackService,
        qos::EventService,
        qos::EventService,
    ),
    node: Node<ipc::Service>,
}

impl FakeDaemon {
    fn new(domain: &TestDomain) -> Self {
        let node = domain.node("fake-daemon");
        let cs = qos::open_command_service(&node).unwrap();
        let fs = qos::open_feedback_service(&node).unwrap();
        let ce = qos::open_command_event(&node).unwrap();
        let fe = qos::open_feedback_event(&node).unwrap();
        FakeDaemon {
            commands: qos::publisher(&cs, &qos::MOTOR_COMMAND).unwrap(),
            command_event: qos::notifier(&ce).unwrap(),
            feedback: qos::subscriber(&fs, None).unwrap(),
            feedback_event: qos::listener(&fe).unwrap(),
            _services: (cs, fs, ce, fe),
            node,
        }
    }

    /// Publishes `cmd` stamped now and notifies, as the daemon does.
    fn send(&self, mut cmd: MotorCommand) {
        cmd.timestamp_ns = now_ns();
        self.commands.send_copy(cmd).unwrap();
        self.command_event.notify().unwrap();
    }

    /// The next feedback sample, waiting on the feedback event up to `timeout`.
    fn next(&self, timeout: Duration) -> Option<MotorFeedback> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.feedback.receive().unwrap() {
                return Some(*s.payload());
            }
            let left = end.checked_duration_since(Instant::now())?;
            self.feedback_event
                .timed_wait(|_| {}, left.min(Duration::from_millis(20)))
                .unwrap();
        }
    }

    /// The first feedback for which `pred` holds (earlier ones are dropped).
    fn wait_for(&self, what: &str, pred: impl Fn(&MotorFeedback) -> bool) -> MotorFeedback {
        let end = Instant::now() + WAIT;
        while let Some(left) = end.checked_duration_since(Instant::now()) {
            match self.next(left) {
                Some(fb) if pred(&fb) => return fb,
                Some(_) => {}
                None => break,
            }
        }
        panic!("no feedback {what} within {WAIT:?}");
    }

    /// (alive, dead) nodes of the domain.
    fn nodes(&self, domain: &TestDomain) -> (usize, usize) {
        let (mut alive, mut dead) = (0, 0);
        Node::<ipc::Service>::list(domain.config(), |state| {
            match state {
                NodeState::Alive(_) => alive += 1,
                NodeState::Dead(_) => dead += 1,
                _ => {}
            }
            CallbackProgression::Continue
        })
        .unwrap();
        let _ = &self.node;
        (alive, dead)
    }
}

/// The child process; killed if the test fails before it exits.
struct MotorIoProcess {
    child: Option<Child>,
}

impl MotorIoProcess {
    /// motor-io with `args`; the [`FakeDaemon`] lives in this test process, so this test's
    /// executable is named as the daemon's (`--daemon-exe`): its commands are applied.
    fn spawn(domain: &TestDomain, args: &[&str]) -> Self {
        let me = std::env::current_exe().expect("test executable");
        let child = Command::new(BIN)
            .args(args)
            .arg("--daemon-exe")
            .arg(me)
            .envs(domain.env())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("starting hiprehab-motor-io");
        MotorIoProcess { child: Some(child) }
    }

    /// Waits for the exit (at most `WAIT`): status, stdout, stderr.
    fn wait(mut self) -> (ExitStatus, String, String) {
        let mut child = self.child.take().unwrap();
        let end = Instant::now() + WAIT;
        let status = loop {
            if let Some(status) = child.try_wait().unwrap() {
                break status;
            }
            if Instant::now() > end {
                let _ = child.kill();
                panic!("hiprehab-motor-io did not exit within {WAIT:?}");
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        let (mut out, mut err) = (String::new(), String::new());
        child
            .stdout
            .take()
            .unwrap()
            .read_to_string(&mut out)
            .unwrap();
        child
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut err)
            .unwrap();
        (status, out, err)
    }

    /// SIGTERM, then [`MotorIoProcess::wait`].
    fn terminate(self) -> (ExitStatus, String, String) {
        let pid = self.child.as_ref().unwrap().id() as libc::pid_t;
        // SAFETY: plain system call on our own child.
        assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
        self.wait()
    }
}

impl Drop for MotorIoProcess {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn enabled(cycle: u64, leg_mask: u8, drive: MotorDrive) -> MotorCommand {
    let mut c = MotorCommand::disabled(cycle, 0, leg_mask);
    c.enable = 1;
    for s in hiprehab_shm::active_motor_slots(leg_mask) {
        c.motors[s] = drive;
    }
    c
}

/// The number just before `suffix` in `line`.
fn number_before(line: &str, suffix: &str) -> u64 {
    let head = &line[..line
        .find(suffix)
        .unwrap_or_else(|| panic!("{suffix:?} in {line:?}"))];
    head.rsplit(|c: char| !c.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

fn assert_nothing_left(domain: &TestDomain, daemon: FakeDaemon) {
    let (alive, dead) = daemon.nodes(domain);
    assert_eq!(
        (alive, dead),
        (1, 0),
        "only the test's node may remain, and no dead node"
    );
    drop(daemon);
    domain.assert_clean();
    let nodes_dir = domain.root().join("nodes");
    let left: Vec<_> = std::fs::read_dir(&nodes_dir)
        .map(|d| d.filter_map(Result::ok).map(|e| e.file_name()).collect())
        .unwrap_or_default();
    assert!(
        left.is_empty(),
        "node files left in {}: {left:?}",
        nodes_dir.display()
    );
}

#[test]
fn drives_the_sim_echoes_cycles_times_out_and_exits_cleanly() {
    let domain = TestDomain::new("motorio");
    let daemon = FakeDaemon::new(&domain);
    let proc = MotorIoProcess::spawn(
        &domain,
        &[
            "--config",
            CONFIG,
            "--backend",
            "sim",
            "--rt",
            "degrade",
            "--command-timeout-ms",
            "50",
        ],
    );

    // Start-up feedback: cycle 0, initial position, nothing enabled.
    let start = daemon.wait_for("at start-up", |fb| fb.cycle == 0);
    start.validate(LEG_MASK_RIGHT).unwrap();
    assert_eq!(
        (start.backend_id, start.leg_mask, start.motor_count),
        (backend::EMULATOR, LEG_MASK_RIGHT, 3)
    );
    for m in &start.motors[..3] {
        assert_eq!(m.angle_rad, 0.0);
        assert_ne!(m.status & motor_status::SIMULATED, 0);
        assert_eq!(m.status & motor_status::ENABLED, 0);
    }

    // 200 cycles of +2 V: every cycle echoed, the joints turn positive (slowly enough, at most
    // 0.8 rad/s, that they stay inside motor-io's own joint range of ±60° on a slow machine).
    let mut last_seq = start.sequence;
    let mut last_angle = 0.0;
    let mut fb = start;
    let mut last_sent_ns = 0;
    for k in 1..=200 {
        last_sent_ns = now_ns();
        daemon.send(enabled(k, LEG_MASK_RIGHT, MotorDrive::voltage(2.0)));
        fb = daemon.wait_for("echoing the command", |fb| fb.cycle == k);
        assert!(fb.sequence > last_seq, "sequence increases");
        last_seq = fb.sequence;
        fb.validate(LEG_MASK_RIGHT).unwrap();
        assert_eq!(fb.bus.rx_errors, 0);
        assert!(fb.any_motor_fault().is_empty(), "cycle {k}: {fb:?}");
        assert!(fb.motors[0].angle_rad >= last_angle, "monotonic under +2 V");
        last_angle = fb.motors[0].angle_rad;
        assert!(fb.timestamp_ns > 0 && fb.timestamp_ns <= now_ns());
        std::thread::sleep(Duration::from_millis(1));
    }
    for m in &fb.motors[..3] {
        assert!(
            m.angle_rad > 0.1 && m.velocity_rad_s > 0.4,
            "moved positive: {m:?}"
        );
        let on = motor_status::ONLINE | motor_status::ENABLED | motor_status::VOLTAGE_MODE;
        assert_eq!(m.status & on, on);
    }

    // Commands stop: after the 50 ms timeout every motor reports CommandTimeout, then a
    // feedback every 10 ms while the motors stop at 0 V.
    let stopped_at = Instant::now();
    let timeout = daemon.wait_for("with CommandTimeout", |fb| !fb.any_motor_fault().is_empty());
    let waited = stopped_at.elapsed();
    assert!(
        waited >= Duration::from_millis(45),
        "tripped after {waited:?}"
    );
    assert_eq!(timeout.cycle, 200, "names the last command");
    for m in &timeout.motors[..3] {
        assert_eq!(m.fault, motor_fault::COMMAND_TIMEOUT);
        assert_eq!(m.status & motor_status::ENABLED, 0);
    }
    let mut slow = vec![timeout];
    let window = Instant::now();
    while window.elapsed() < Duration::from_millis(400) {
        if let Some(fb) = daemon.next(Duration::from_millis(100)) {
            slow.push(fb);
        }
    }
    assert!(
        slow.len() >= 15 && slow.len() <= 45,
        "{} timeout feedbacks in 400 ms",
        slow.len()
    );
    let mut gaps: Vec<u64> = slow
        .windows(2)
        .map(|p| p[1].timestamp_ns - p[0].timestamp_ns)
        .collect();
    for (pair, dt) in slow.windows(2).zip(&gaps) {
        assert_eq!(pair[1].any_motor_fault(), motor_fault::COMMAND_TIMEOUT);
        // stamped at publish, so scheduling jitter shows; a burst would be ~0 apart (the exact
        // schedule is pinned by the engine tests)
        assert!(*dt >= 5_000_000, "no burst: {dt} ns apart");
    }
    gaps.sort_unstable();
    let median = gaps[gaps.len() / 2];
    assert!(
        median < 13_000_000,
        "slow feedback every 10 ms, median gap {median} ns"
    );
    // The trip itself: 50 ms after the last command was handled (not tick-rounded); the
    // feedback is stamped with the sample time (for the sim: when motor-io sampled).
    assert!(
        fb.timestamp_ns >= last_sent_ns,
        "sampled after the last command"
    );
    let trip_ns = timeout.timestamp_ns - last_sent_ns;
    assert!(
        (50_000_000..100_000_000).contains(&trip_ns),
        "tripped {trip_ns} ns after the last command"
    );
    let tail = &slow[slow.len() - 5..];
    assert!(
        tail.iter()
            .all(|fb| fb.motors[0].angle_rad == tail[0].motors[0].angle_rad),
        "stopped, never moving on the old command"
    );
    assert!(
        tail[0].motors[0].angle_rad > last_angle,
        "it coasted before stopping"
    );

    // An invalid command: answered, counted in rx_errors, output stays zero.
    let mut bad = enabled(5000, LEG_MASK_RIGHT, MotorDrive::voltage(12.0));
    bad.motors[1].voltage_v = f64::NAN;
    daemon.send(bad);
    let fb = daemon.wait_for("answering the invalid command", |fb| fb.cycle == 5000);
    assert_eq!(fb.bus.rx_errors, 1);
    assert_eq!(
        fb.any_motor_fault(),
        motor_fault::COMMAND_TIMEOUT,
        "no valid command yet"
    );
    assert_eq!(fb.motors[0].status & motor_status::ENABLED, 0);

    // A valid (disabled) command clears the timeout.
    daemon.send(MotorCommand::disabled(5001, 0, LEG_MASK_RIGHT));
    let fb = daemon.wait_for("answering the valid command", |fb| fb.cycle == 5001);
    assert_eq!((fb.any_motor_fault().bits(), fb.bus.rx_errors), (0, 1));

    // SIGTERM: exit 0, a last feedback, a summary, nothing left behind.
    let (status, out, err) = proc.terminate();
    assert!(
        status.success(),
        "exit {status:?}\nstdout: {out}\nstderr: {err}"
    );
    let mut last = None;
    while let Some(fb) = daemon.next(Duration::from_millis(200)) {
        last = Some(fb);
    }
    let last = last.expect("a last feedback at shutdown");
    assert_eq!(last.cycle, 5001);
    assert_eq!(last.motors[0].status & motor_status::ENABLED, 0);
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 2, "one start-up line and one summary: {out}");
    assert!(
        lines[0].starts_with("hiprehab-motor-io: backend sim"),
        "{out}"
    );
    assert!(
        lines[1].contains("stopped after")
            && lines[1].contains("1 invalid")
            && lines[1].contains("1 watchdog timeouts"),
        "{out}"
    );
    // motor-io's own loop allocates nothing; iceoryx2 0.10 allocates one bookkeeping object per
    // published sample (see the crate docs), served by the TLSF pool: no system allocation at
    // all on the loop thread. The pool count proves the allocator really served the loop.
    let published = number_before(lines[1], " feedback published");
    let system = number_before(lines[1], " system allocations in the loop");
    let pool = number_before(lines[1], " from the TLSF pool");
    assert_eq!(system, 0, "system allocations in the loop: {out}");
    assert!(
        pool >= published.saturating_sub(2),
        "{pool} pool allocations for {published} samples: {out}"
    );
    assert_nothing_left(&domain, daemon);
}

#[test]
fn two_legs_give_six_motors() {
    let domain = TestDomain::new("motorio2");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("two_legs.toml");
    std::fs::write(&config, "[robot]\nlegs = [\"right\", \"left\"]\n").unwrap();
    let daemon = FakeDaemon::new(&domain);
    let proc = MotorIoProcess::spawn(
        &domain,
        &["--config", config.to_str().unwrap(), "--rt", "degrade"],
    );
    let start = daemon.wait_for("at start-up", |fb| fb.cycle == 0);
    assert_eq!((start.leg_mask, start.motor_count), (LEG_MASK_BOTH, 6));
    start.validate(LEG_MASK_BOTH).unwrap();
    let mut fb = start;
    for k in 1..=50 {
        daemon.send(enabled(k, LEG_MASK_BOTH, MotorDrive::voltage(-12.0)));
        fb = daemon.wait_for("echoing", |fb| fb.cycle == k);
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(fb.bus.rx_errors, 0);
    for m in &fb.motors {
        assert!(
            m.angle_rad < 0.0 && m.status & motor_status::ONLINE != 0,
            "{m:?}"
        );
    }
    let (status, out, err) = proc.terminate();
    assert!(status.success(), "{status:?} {out} {err}");
    assert!(out.contains("legs right+left (6 motors)"), "{out}");
    assert_nothing_left(&domain, daemon);
}

#[test]
fn rt_require_refuses_with_the_missing_right_named() {
    let domain = TestDomain::new("motorio3");
    let daemon = FakeDaemon::new(&domain);
    let proc = MotorIoProcess::spawn(
        &domain,
        &["--config", CONFIG, "--rt", "require", "--cpu", "4095"],
    );
    let (status, out, err) = proc.wait();
    assert!(!status.success(), "must refuse: {out}");
    assert!(
        err.contains("--rt require") && err.contains("CPU 4095"),
        "{err}"
    );
    assert!(out.is_empty(), "no start-up line when refusing: {out}");
    assert_nothing_left(&domain, daemon);
}

#[test]
fn a_second_motor_io_is_refused() {
    let domain = TestDomain::new("motorio4");
    let daemon = FakeDaemon::new(&domain);
    let first = MotorIoProcess::spawn(&domain, &["--config", CONFIG, "--rt", "degrade"]);
    daemon.wait_for("from the first", |fb| fb.cycle == 0);
    let second = MotorIoProcess::spawn(&domain, &["--config", CONFIG, "--rt", "degrade"]);
    let (status, _, err) = second.wait();
    assert!(!status.success());
    assert!(err.contains("already publishes motor feedback"), "{err}");
    let (status, _, _) = first.terminate();
    assert!(status.success());
    assert_nothing_left(&domain, daemon);
}

#[test]
fn a_missing_config_is_a_clear_error() {
    let domain = TestDomain::new("motorio5");
    let proc = MotorIoProcess::spawn(
        &domain,
        &["--config", "/nonexistent/hiprehab.toml", "--rt", "degrade"],
    );
    let (status, _, err) = proc.wait();
    assert!(!status.success());
    assert!(err.contains("/nonexistent/hiprehab.toml"), "{err}");
    assert!(Path::new(BIN).exists());
    domain.assert_clean();
}
