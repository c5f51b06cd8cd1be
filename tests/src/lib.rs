//! Harness for multi-process tests: an isolated iceoryx2 domain (unique prefix and root), a test
//! config, the real binaries as child processes, and in-test iceoryx2 ports to publish setpoints
//! and watch commands and telemetry.
//!
//! The binaries come from the same target directory as the test (`cargo test --workspace`
//! builds them); a missing binary is a loud failure naming the build command.

use hiprehab_core::config::{Config, RtPolicy};
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::testing::TestDomain;
use hiprehab_shm::{qos, MotorCommand, PoseSetpoint, State, Telemetry};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hiprehab_core::kinematics::Leg;
use hiprehab_planner::Plan;

pub mod quality;
pub mod tracking;
pub use tracking::{Tracking, TrackingJudge};

/// Directory of the workspace binaries (`target/<profile>`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    // target/<profile>/deps/<test> → target/<profile>
    exe.parent()
        .and_then(Path::parent)
        .expect("target dir")
        .to_path_buf()
}

/// Path of a workspace binary; panics with the build command if it is missing.
pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.exists(),
        "{} not built: run `cargo build --workspace` (or `cargo test --workspace`)",
        p.display()
    );
    p
}

/// Repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repo root")
        .to_path_buf()
}

/// A test configuration: the shipped config with test-friendly real-time settings. Production
/// defaults stay strict; tests widen the feedback watchdog because this shared VM stalls
/// single processes for 4–20 ms (see BENCHMARKS.md), and run degraded when not root.
pub fn test_config() -> Config {
    let mut cfg = Config::load(&repo_root().join("config/hiprehab.toml")).expect("shipped config");
    assert_eq!(
        cfg.robot.period_ns(),
        PERIOD_NS,
        "the shipped period is the tests' PERIOD_NS"
    );
    cfg.daemon.rt_policy = RtPolicy::Degrade;
    cfg.daemon.feedback_timeout_cycles = 50;
    cfg.daemon.motor_io_dead_s = 0.1;
    cfg
}

/// SCHED_FIFO priority of the emulator in the tests (motor-io 70, the daemon 80).
pub const EMULATOR_PRIORITY: &str = "60";

/// A running stack in its own iceoryx2 domain.
pub struct Stack {
    /// The isolated domain.
    pub dom: TestDomain,
    /// Scratch directory (config, logs).
    pub tmp: tempfile::TempDir,
    /// The config file the processes read.
    pub cfg_path: PathBuf,
    /// The config.
    pub cfg: Config,
    children: Vec<(String, Child)>,
}

impl Stack {
    /// A new domain with `cfg` written to a temporary file.
    pub fn new(tag: &str, cfg: Config) -> Self {
        let dom = TestDomain::new(tag);
        let tmp = tempfile::tempdir().expect("tempdir");
        let cfg_path = tmp.path().join("hiprehab.toml");
        std::fs::write(&cfg_path, toml::to_string(&cfg).expect("serialise config"))
            .expect("write config");
        Self {
            dom,
            tmp,
            cfg_path,
            cfg,
            children: Vec::new(),
        }
    }

    /// A command for a workspace binary with the domain's environment.
    pub fn command(&self, binary: &str) -> Command {
        let mut c = Command::new(bin(binary));
        for (k, v) in self.dom.env() {
            c.env(k, v);
        }
        c.current_dir(self.tmp.path());
        c
    }

    /// Spawn a child, stdout/stderr into files `<name>.out` / `<name>.err` in the scratch dir.
    pub fn spawn(&mut self, name: &str, binary: &str, args: &[&str]) {
        let out = std::fs::File::create(self.tmp.path().join(format!("{name}.out"))).unwrap();
        let err = std::fs::File::create(self.tmp.path().join(format!("{name}.err"))).unwrap();
        let child = self
            .command(binary)
            .args(args)
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("spawn {binary}: {e}"));
        self.children.push((name.to_string(), child));
    }

    /// Start hiprehabd.
    pub fn start_daemon(&mut self) {
        let cfg = self.cfg_path.display().to_string();
        self.spawn(
            "hiprehabd",
            "hiprehabd",
            &["--config", &cfg, "--rt", "degrade"],
        );
    }

    /// Start motor-io with the sim backend.
    pub fn start_motor_io(&mut self) {
        let cfg = self.cfg_path.display().to_string();
        self.spawn(
            "motor-io",
            "hiprehab-motor-io",
            &["--config", &cfg, "--backend", "sim", "--rt", "degrade"],
        );
    }

    /// Start `hiprehab-emulator --pty` (plus `extra` flags: `--gravity`, fault injection) as
    /// child `emulator` and return the pty slave path it serves (read from its `--pty-link`).
    pub fn start_emulator_pty(&mut self, extra: &[&str]) -> String {
        let cfg = self.cfg_path.display().to_string();
        let link = self.tmp.path().join("emulator.pty");
        let _ = std::fs::remove_file(&link);
        let link_s = link.display().to_string();
        let mut args = vec![
            "--config",
            cfg.as_str(),
            "--pty",
            "--pty-link",
            link_s.as_str(),
        ];
        // The emulator plays the drives and their MCU, hardware that the host's scheduler never
        // delays: SCHED_FIFO when this test may (below motor-io and the daemon, as in the demo),
        // so that the busy processes of a loaded machine do not starve it. Without the right it
        // warns and runs as it is.
        args.extend(["--priority", EMULATOR_PRIORITY]);
        args.extend_from_slice(extra);
        self.spawn("emulator", "hiprehab-emulator", &args);
        let start = Instant::now();
        loop {
            if let Ok(p) = std::fs::read_to_string(&link) {
                if !p.trim().is_empty() {
                    return p.trim().to_string();
                }
            }
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "emulator wrote no pty path\n{}",
                self.logs("emulator")
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Start motor-io with the serial backend on `device`.
    pub fn start_motor_io_serial(&mut self, device: &str) {
        let cfg = self.cfg_path.display().to_string();
        self.spawn(
            "motor-io",
            "hiprehab-motor-io",
            &[
                "--config",
                &cfg,
                "--backend",
                "serial",
                "--serial-device",
                device,
                "--rt",
                "degrade",
            ],
        );
    }

    /// A child's stdout so far.
    pub fn stdout(&self, name: &str) -> String {
        std::fs::read_to_string(self.tmp.path().join(format!("{name}.out"))).unwrap_or_default()
    }

    /// Run the CLI to completion.
    pub fn cli(&self, args: &[&str]) -> Output {
        self.command("hiprehab")
            .args(args)
            .output()
            .expect("run hiprehab")
    }

    /// Run the CLI with --json and parse stdout.
    pub fn cli_json(&self, args: &[&str]) -> (bool, serde_json::Value) {
        let mut a = args.to_vec();
        a.push("--json");
        let o = self.cli(&a);
        let v = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
            panic!(
                "hiprehab {args:?}: bad JSON ({e}): stdout {:?} stderr {:?}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            )
        });
        (o.status.success(), v)
    }

    /// Send a signal to a child.
    pub fn signal(&mut self, name: &str, sig: nix::sys::signal::Signal) {
        let child = &self
            .children
            .iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no child {name}"))
            .1;
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), sig).expect("kill");
    }

    /// Wait for a child to exit (and forget it).
    pub fn wait(&mut self, name: &str, timeout: Duration) -> std::process::ExitStatus {
        let i = self
            .children
            .iter()
            .position(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no child {name}"));
        let start = Instant::now();
        loop {
            if let Some(st) = self.children[i].1.try_wait().expect("try_wait") {
                self.children.remove(i);
                return st;
            }
            assert!(
                start.elapsed() < timeout,
                "{name} did not exit within {timeout:?}\n{}",
                self.logs(name)
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// A child's stderr so far.
    pub fn logs(&self, name: &str) -> String {
        std::fs::read_to_string(self.tmp.path().join(format!("{name}.err"))).unwrap_or_default()
    }

    /// Stop every child with SIGTERM and wait.
    pub fn shutdown(&mut self) -> Vec<(String, std::process::ExitStatus)> {
        let names: Vec<String> = self.children.iter().map(|(n, _)| n.clone()).collect();
        let mut out = Vec::new();
        for n in names.iter().rev() {
            self.signal(n, nix::sys::signal::Signal::SIGTERM);
            out.push((n.clone(), self.wait(n, Duration::from_secs(10))));
        }
        out
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        let failed = std::thread::panicking();
        if failed {
            // Stopped with SIGTERM first, in reverse start order, so that each child writes its
            // exit summary into the logs kept below.
            for (_, c) in self.children.iter_mut().rev() {
                let _ = nix::sys::signal::kill(
                    nix::unistd::Pid::from_raw(c.id() as i32),
                    nix::sys::signal::Signal::SIGTERM,
                );
                let start = Instant::now();
                while matches!(c.try_wait(), Ok(None)) && start.elapsed() < Duration::from_secs(2) {
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        }
        for (_, c) in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        if failed {
            // A failed test keeps its scratch directory (config, every child's stdout and
            // stderr with their exit summaries) for the post-mortem, and says where.
            let kept =
                std::mem::replace(&mut self.tmp, tempfile::tempdir().expect("tempdir")).keep();
            eprintln!(
                "test failed: the stack's config and logs are kept in {}",
                kept.display()
            );
        }
    }
}

/// In-test iceoryx2 ports on a stack's domain.
pub struct Probe {
    /// Node (kept for the ports' lifetime).
    pub node: Node<ipc::Service>,
    tel: qos::HiSubscriber<Telemetry>,
    cmd: qos::HiSubscriber<MotorCommand>,
    setpoint: Option<qos::HiPublisher<PoseSetpoint>>,
    /// Last telemetry seen.
    pub last: Telemetry,
    /// Every command seen since the last `take_commands`.
    pub commands: Vec<MotorCommand>,
    seq: u64,
}

impl Probe {
    /// Open the probe; with `publish_setpoints` it takes the (single) setpoint publisher slot.
    pub fn new(stack: &Stack, publish_setpoints: bool) -> Self {
        Self::with_node(
            stack
                .dom
                .node(&format!("test-probe-{}", std::process::id())),
            publish_setpoints,
        )
    }

    /// Open the probe in a domain this test did not create (e.g. `hiprehab demo`'s private
    /// one), given its iceoryx2 prefix and root directory.
    pub fn attach(prefix: &str, root: &Path, publish_setpoints: bool) -> Self {
        let cfg = hiprehab_shm::iceoryx2_config(Some(prefix), Some(root))
            .expect("iceoryx2 config of the domain");
        let node = hiprehab_shm::create_node::<ipc::Service>(
            &format!("test-probe-{}", std::process::id()),
            &cfg,
            SignalHandlingMode::Disabled,
        )
        .expect("probe node");
        Self::with_node(node, publish_setpoints)
    }

    /// Open the probe's ports on `node`.
    pub fn with_node(node: Node<ipc::Service>, publish_setpoints: bool) -> Self {
        let tel_s = qos::open_telemetry_service(&node).expect("telemetry service");
        let cmd_s = qos::open_command_service(&node).expect("command service");
        let tel = qos::subscriber(&tel_s, None).expect("telemetry subscriber");
        let cmd = qos::subscriber(&cmd_s, None).expect("command subscriber");
        let setpoint = publish_setpoints.then(|| {
            let s = qos::open_setpoint_service(&node).expect("setpoint service");
            qos::publisher(&s, &qos::POSE_SETPOINT).expect("setpoint publisher")
        });
        Self {
            node,
            tel,
            cmd,
            setpoint,
            last: Telemetry::zeroed(),
            commands: Vec::new(),
            seq: 0,
        }
    }

    /// Drain telemetry and commands.
    pub fn poll(&mut self) {
        while let Ok(Some(s)) = self.tel.receive() {
            self.last = *s.payload();
        }
        while let Ok(Some(s)) = self.cmd.receive() {
            self.commands.push(*s.payload());
        }
    }

    /// Drain telemetry (every sample, oldest first; also updates `last`) and commands.
    pub fn poll_all(&mut self) -> Vec<Telemetry> {
        let mut out = Vec::new();
        while let Ok(Some(s)) = self.tel.receive() {
            out.push(*s.payload());
        }
        if let Some(t) = out.last() {
            self.last = *t;
        }
        while let Ok(Some(s)) = self.cmd.receive() {
            self.commands.push(*s.payload());
        }
        out
    }

    /// Poll until `pred(last telemetry)` holds or the timeout passes.
    pub fn wait_for(
        &mut self,
        timeout: Duration,
        what: &str,
        mut pred: impl FnMut(&Telemetry) -> bool,
    ) -> Telemetry {
        let start = Instant::now();
        loop {
            self.poll();
            if self.last.cycle > 0 && pred(&self.last) {
                return self.last;
            }
            assert!(start.elapsed() < timeout, "timeout waiting for {what}; last telemetry: state {:?} faults {:?} cycle {} fb cycle {}",
                self.last.state(), hiprehab_shm::fault_names(self.last.fault_bits).collect::<Vec<_>>(), self.last.cycle, self.last.feedback_cycle);
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Publish a setpoint for leg 0 (right).
    pub fn send_pose(&mut self, angle_rad: [f64; 3], rate_rad_s: [f64; 3]) {
        self.seq += 1;
        let sp =
            PoseSetpoint::new(self.seq, hiprehab_shm::now_ns()).with_leg(0, angle_rad, rate_rad_s);
        let p = self
            .setpoint
            .as_ref()
            .expect("probe without setpoint publisher");
        p.send_copy(sp).expect("send setpoint");
    }

    /// Take the commands collected so far.
    pub fn take_commands(&mut self) -> Vec<MotorCommand> {
        self.poll();
        std::mem::take(&mut self.commands)
    }

    /// State of the last telemetry.
    pub fn state(&self) -> Option<State> {
        self.last.state()
    }
}

/// 99th percentile of `v` (0 when empty).
pub fn p99(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 * 0.99).ceil() as usize).min(v.len()) - 1]
}

/// Largest |e| (and |FK − reference|) of any sample that [`TrackingJudge`] judges, deg: only
/// catches a loop that is really broken; the percentile bounds of each test decide tracking.
pub const STALL_SPIKE_BOUND_DEG: f64 = 3.0;

/// The control period of [`test_config`], ns.
pub const PERIOD_NS: u64 = 1_000_000;

/// Attempts of [`Stack::track_sine`] after a fault that a detected disturbance explains.
pub const MAX_STALL_RETRIES: usize = 2;

/// How long [`stream_sine`] may stream, in multiples of the requested duration, to collect
/// enough judged samples on a stalling machine.
pub const MAX_STREAM_FACTOR: u32 = 3;

/// Attempts of [`retry_while_too_disturbed`].
pub const MAX_DISTURBED_ATTEMPTS: usize = 3;

/// Runs a judged scenario (a whole test body: its own stack) up to [`MAX_DISTURBED_ATTEMPTS`]
/// times. It is run again, after a pause, only when it failed on figures that had to include the
/// disturbed samples ([`tracking::DISTURBED_INCLUDED`] in the panic message: the machine stalled
/// through the whole run, as CI's does in a bad spell, and too few samples were left to judge the
/// loop alone). A failure on undisturbed samples, or any other failure, fails at once; the last
/// attempt's failure fails the test whatever it was.
pub fn retry_while_too_disturbed(what: &str, scenario: impl Fn()) {
    retry_while_too_disturbed_with(what, Duration::from_secs(10), scenario)
}

fn retry_while_too_disturbed_with(what: &str, pause: Duration, scenario: impl Fn()) {
    for attempt in 1..=MAX_DISTURBED_ATTEMPTS {
        let Err(e) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(&scenario)) else {
            return;
        };
        let msg = e
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| e.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if attempt == MAX_DISTURBED_ATTEMPTS || !msg.contains(tracking::DISTURBED_INCLUDED) {
            std::panic::resume_unwind(e);
        }
        eprintln!("{what}: attempt {attempt} of {MAX_DISTURBED_ATTEMPTS} failed on figures that include the disturbed samples (the machine stalled throughout); again in {pause:?}");
        std::thread::sleep(pause);
    }
}

#[cfg(test)]
mod retry_tests {
    use super::*;
    use std::cell::Cell;

    /// Only a failure on figures that include disturbed samples is run again, at most
    /// MAX_DISTURBED_ATTEMPTS times in all; any other failure fails at once.
    #[test]
    fn only_a_too_disturbed_failure_is_run_again() {
        let p = Duration::ZERO;
        let n = Cell::new(0);
        retry_while_too_disturbed_with("t", p, || {
            n.set(n.get() + 1);
            assert!(
                n.get() == 3,
                "p99 0.6°; only 10 undisturbed samples: {}",
                tracking::DISTURBED_INCLUDED
            );
        });
        assert_eq!(n.get(), 3);
        let n = Cell::new(0);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            retry_while_too_disturbed_with("t", p, || {
                n.set(n.get() + 1);
                panic!("tracking error on undisturbed samples");
            })
        }));
        assert!(r.is_err() && n.get() == 1);
        let n = Cell::new(0);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            retry_while_too_disturbed_with("t", p, || {
                n.set(n.get() + 1);
                panic!("{}", tracking::DISTURBED_INCLUDED);
            })
        }));
        assert!(r.is_err() && n.get() == MAX_DISTURBED_ATTEMPTS);
    }
}

/// How a judged stream ended.
#[derive(Debug)]
pub enum Streamed {
    /// Enough samples judged: the result.
    Judged(Tracking),
    /// The daemon left Enabled (a fault) at `cycle`; `explained`: within the recovery window of
    /// a detected disturbance (the machine stalled), not by the loop alone.
    Faulted {
        /// Latched fault bits.
        fault_bits: hiprehab_shm::FaultBits,
        /// Cycle of the first non-Enabled sample.
        cycle: u64,
        /// A disturbance was detected within [`tracking::RECOVERY_CYCLES`] before it.
        explained: bool,
        /// What the judge had found so far.
        so_far: Tracking,
    },
}

/// Stream a ramped sine about `axis` at 1 kHz and judge every telemetry sample after `settle_s`
/// with a [`TrackingJudge`] (see [`tracking`]): for `duration`, longer (up to
/// [`MAX_STREAM_FACTOR`] × `duration`) until half of `duration`'s samples were judged; stops at
/// the first sample that is not Enabled after having been Enabled.
pub fn stream_sine(
    probe: &mut Probe,
    axis: usize,
    amp_deg: f64,
    freq_hz: f64,
    duration: Duration,
    settle_s: f64,
) -> Streamed {
    let mut judge = TrackingJudge::new(PERIOD_NS, settle_s);
    let wanted = ((duration.as_secs_f64() - settle_s).max(0.0) * 1e9 / PERIOD_NS as f64
        * tracking::MIN_JUDGED_FRACTION) as usize;
    let mut was_enabled = false;
    let mut left: Option<Telemetry> = None;
    drive_sine_until(probe, axis, amp_deg, freq_hz, |samples, elapsed| {
        for t in samples {
            judge.observe(t);
            if t.state == State::Enabled as u8 {
                was_enabled = true;
            } else if was_enabled {
                left = Some(*t);
                return true;
            }
        }
        (elapsed >= duration && judge.judged() >= wanted) || elapsed >= duration * MAX_STREAM_FACTOR
    });
    match left {
        Some(t) => Streamed::Faulted {
            fault_bits: t.fault_bits,
            cycle: t.cycle,
            explained: judge.disturbed_at(t.cycle),
            so_far: judge.so_far(),
        },
        None => Streamed::Judged(judge.finish_with(wanted.max(1))),
    }
}

/// Stream a sine about `axis` (amplitude ramped up over 0.5 s) for `duration` at 1 kHz, handing
/// every telemetry sample to `each`, oldest first.
pub fn drive_sine(
    probe: &mut Probe,
    axis: usize,
    amp_deg: f64,
    freq_hz: f64,
    duration: Duration,
    mut each: impl FnMut(&Telemetry),
) {
    drive_sine_until(probe, axis, amp_deg, freq_hz, |samples, elapsed| {
        samples.iter().for_each(&mut each);
        elapsed >= duration
    });
}

/// The setpoint stream of [`drive_sine`] until `stop(new telemetry samples, elapsed)`, at most
/// [`MAX_STREAM_FACTOR`] × 60 s.
///
/// The motion is `hiprehab-planner`'s: the quick exercise `sine:axis=…,amp_deg=…,freq_hz=…`
/// with 0.5 s min-jerk amplitude ramps, approached from the daemon's reference, sampled on the
/// wall clock. Like the planner (docs/SETPOINT_API.md §7) it re-enters after a stall instead of
/// resuming on the trajectory (which the daemon would refuse once the stream is stale): a gap
/// between two setpoints above `STALL_FRACTION_OF_HOLD` × `daemon.setpoint_hold_s`, or a
/// rejection, stops sending until the daemon's stream is stale and its reference at rest; then
/// [`Plan::reentry`] from there, the sine's clock paused at the last setpoint sent.
fn drive_sine_until(
    probe: &mut Probe,
    axis: usize,
    amp_deg: f64,
    freq_hz: f64,
    mut stop: impl FnMut(&[Telemetry], Duration) -> bool,
) {
    use hiprehab_planner::stream::{REENTRY_MARGIN_S, REST_RATE_DEG_S, STALL_FRACTION_OF_HOLD};
    let cfg = test_config();
    let hold_s = cfg.daemon.setpoint_hold_s;
    let accel_rad_s2 = hiprehab_planner::Checker::new(&cfg, 1000.0).accel_limit_rad_s2();
    let cycles = (MAX_STREAM_FACTOR as f64 * 60.0 * freq_hz).ceil();
    let spec = format!(
        "sine:axis={},amp_deg={amp_deg},freq_hz={freq_hz},cycles={cycles},ramp_s=0.5",
        ["x", "y", "z"][axis]
    );
    let session = hiprehab_planner::Session::from_quick(&[spec], &repo_root())
        .expect("the harness's sine is a valid exercise");
    probe.poll();
    // Approached from the daemon's reference unless it is already at the start (the planner's
    // --no-approach rule: within half the jump tolerance), so the sine starts at once.
    let from = probe.last.legs[0].pose_ref_rad;
    let at_start = from
        .iter()
        .all(|a| a.to_degrees().abs() <= cfg.limits.setpoint_jump_deg * 0.5);
    let mut plan = Arc::new(Plan::build(
        &session,
        &[Leg::Right],
        (!at_start).then_some([from, [0.0; 3]]),
    ));
    let start = Instant::now();
    let mut t0 = start;
    let mut rejected_seen = probe.last.counters.rejected_setpoints;
    // When the last setpoint was sent and its plan time; silent since, paused at (re-entering).
    let mut last_sent: Option<(Instant, f64)> = None;
    let mut reentering: Option<(Instant, f64)> = None;
    let mut next = Instant::now();
    loop {
        let samples = probe.poll_all();
        if let (None, Some((at, t_sent))) = (reentering, last_sent) {
            let gap_s = at.elapsed().as_secs_f64();
            if gap_s > STALL_FRACTION_OF_HOLD * hold_s
                || probe.last.counters.rejected_setpoints > rejected_seen
            {
                eprintln!("drive_sine: stream stale after {:.0} ms without a setpoint ({} rejected): re-entering", gap_s * 1e3, probe.last.counters.rejected_setpoints - rejected_seen);
                reentering = Some((at, t_sent));
            }
        }
        if let Some((silent_since, paused_at_s)) = reentering {
            let l = &probe.last.legs[0];
            let at_rest = l
                .pose_ref_rate_rad_s
                .iter()
                .all(|v| v.to_degrees().abs() < REST_RATE_DEG_S);
            if silent_since.elapsed().as_secs_f64() > hold_s + REENTRY_MARGIN_S
                && !samples.is_empty()
                && at_rest
            {
                let re = plan.reentry(paused_at_s, [l.pose_ref_rad, [0.0; 3]], accel_rad_s2);
                plan = Arc::new(re.plan);
                t0 = Instant::now();
                rejected_seen = probe.last.counters.rejected_setpoints;
                reentering = None;
            }
        }
        if reentering.is_none() {
            let t = t0.elapsed().as_secs_f64().min(plan.duration_s());
            let s = plan.sample(t)[0];
            probe.send_pose(s.pos_rad, s.vel_rad_s);
            last_sent = Some((Instant::now(), t));
        }
        if stop(&samples, start.elapsed()) {
            return;
        }
        next += Duration::from_millis(1);
        match next.checked_duration_since(Instant::now()) {
            Some(d) => std::thread::sleep(d),
            None => next = Instant::now(),
        }
    }
}

impl Stack {
    /// The operator's way out of a fault that a stall explains: reset (retried for up to 2 s, as
    /// it is refused while the cause lasts), then enable; returns once Enabled.
    pub fn reset_and_enable(&self, probe: &mut Probe) {
        let mut reset = self.cli_json(&["reset"]);
        for _ in 0..20 {
            if reset.0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
            reset = self.cli_json(&["reset"]);
        }
        assert!(
            reset.0,
            "reset refused for 2 s after a stall-explained fault: {}",
            reset.1
        );
        probe.wait_for(Duration::from_secs(10), "Disabled after reset", |t| {
            t.state == State::Disabled as u8
        });
        let (ok, v) = self.cli_json(&["enable"]);
        assert!(ok, "enable refused after a stall-explained fault: {v}");
        probe.wait_for(Duration::from_secs(10), "Enabled again", |t| {
            t.state == State::Enabled as u8
        });
    }

    /// [`stream_sine`] on an Enabled stack; a fault that a detected disturbance explains (the
    /// machine stalled, see [`tracking`]) is reported, reset and enabled again, and the sine
    /// streamed again, up to [`MAX_STALL_RETRIES`] times ([`Tracking::retries`]). A fault no
    /// disturbance explains fails at once, as does one more explained fault.
    pub fn track_sine(
        &self,
        probe: &mut Probe,
        axis: usize,
        amp_deg: f64,
        freq_hz: f64,
        duration: Duration,
        settle_s: f64,
    ) -> Tracking {
        for attempt in 0..=MAX_STALL_RETRIES {
            match stream_sine(probe, axis, amp_deg, freq_hz, duration, settle_s) {
                Streamed::Judged(mut tr) => {
                    tr.retries = attempt;
                    return tr;
                }
                Streamed::Faulted {
                    fault_bits,
                    cycle,
                    explained,
                    so_far,
                } => {
                    let faults: Vec<_> = hiprehab_shm::fault_names(fault_bits).collect();
                    assert!(
                        explained && attempt < MAX_STALL_RETRIES,
                        "fault {faults:?} at cycle {cycle} while tracking ({}; attempt {}): {so_far}\nhiprehabd: {}",
                        if explained { "after a detected disturbance, retries exhausted" } else { "no disturbance detected before it" },
                        attempt + 1,
                        self.logs("hiprehabd")
                    );
                    eprintln!("track_sine: fault {faults:?} at cycle {cycle} right after a detected disturbance ({so_far}): reset, enable, stream again");
                    self.reset_and_enable(probe);
                }
            }
        }
        unreachable!("the last attempt returns or fails")
    }
}

/// A process found by [`domain_processes`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DomainProcess {
    /// Process id.
    pub pid: i32,
    /// Start time (clock ticks since boot, `/proc/<pid>/stat` field 22): tells a recycled pid apart.
    pub start_ticks: u64,
    /// Base name of `argv[0]`.
    pub name: String,
    /// Real user id.
    pub uid: u32,
}

/// Start time of `pid` (see [`DomainProcess::start_ticks`]), `None` if there is no such process
/// or it is a zombie.
pub fn proc_start_ticks(pid: i32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // "pid (comm) state ppid …": comm may contain spaces; fields after the last ')'.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split(' ').collect();
    if fields.first() == Some(&"Z") {
        return None;
    }
    fields.get(19)?.parse().ok() // field 22 overall = index 19 after "pid (comm)"
}

/// Every live process whose environment has `HIPREHAB_IOX2_PREFIX=<prefix>` (the children of a
/// stack in that domain, whoever started them). Processes whose environment this test cannot
/// read (other users, when not root) are not listed.
pub fn domain_processes(prefix: &str) -> Vec<DomainProcess> {
    let needle = format!("{}={prefix}", hiprehab_shm::ENV_PREFIX);
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else {
            continue;
        };
        let Ok(env) = std::fs::read(format!("/proc/{pid}/environ")) else {
            continue;
        };
        if !env.split(|b| *b == 0).any(|v| v == needle.as_bytes()) {
            continue;
        }
        let Some(start_ticks) = proc_start_ticks(pid) else {
            continue;
        };
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let argv0 = cmdline
            .split(|b| *b == 0)
            .next()
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .unwrap_or_default();
        let name = Path::new(&argv0)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or(argv0);
        let uid = std::fs::read_to_string(format!("/proc/{pid}/status"))
            .ok()
            .and_then(|s| {
                s.lines().find_map(|l| {
                    l.strip_prefix("Uid:")
                        .and_then(|v| v.split_whitespace().next()?.parse().ok())
                })
            })
            .unwrap_or(u32::MAX);
        out.push(DomainProcess {
            pid,
            start_ticks,
            name,
            uid,
        });
    }
    out.sort_by_key(|p| p.pid);
    out
}

/// Asserts that a process named each of `want` runs in the iceoryx2 domain `prefix`, and returns
/// the names of all the domain's processes (for further checks, e.g. that one is absent).
pub fn assert_running_in_domain(prefix: &str, want: &[&str]) -> Vec<String> {
    let procs: Vec<String> = domain_processes(prefix)
        .into_iter()
        .map(|p| p.name)
        .collect();
    for w in want {
        assert!(
            procs.iter().any(|p| p == w),
            "{w} not running in the domain {prefix}: {procs:?}"
        );
    }
    procs
}

/// SIGKILL every process of [`domain_processes`] (clean-up after a failed test).
pub fn kill_domain_processes(prefix: &str) {
    for p in domain_processes(prefix) {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(p.pid),
            nix::sys::signal::Signal::SIGKILL,
        );
    }
}

/// What is left of an iceoryx2 domain: its objects in /dev/shm (including the persistent
/// `.global_mgmt` segment) and every file or directory under its root directory (including the
/// root itself, if it still exists).
pub fn iceoryx2_leftovers(prefix: &str, root: &Path) -> Vec<String> {
    let mut out: Vec<String> = std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(prefix))
        .map(|n| format!("/dev/shm/{n}"))
        .collect();
    if root.exists() {
        out.push(root.display().to_string());
        let mut dirs = vec![root.to_path_buf()];
        while let Some(d) = dirs.pop() {
            for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
                if e.file_type().is_ok_and(|t| t.is_dir()) {
                    dirs.push(e.path());
                }
                out.push(e.path().display().to_string());
            }
        }
    }
    out.sort();
    out
}
