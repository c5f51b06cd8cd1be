//! `hiprehab demo` (clients/cli/src/demo.rs) end to end: the real binary with the short session
//! (config/sessions/demo-short.toml, ~6 s of motion) and its five child processes.
//!
//! * [`ctrl_c_mid_motion_stops_safely_then_every_process`]: SIGINT to the demo's process group
//!   (what a terminal's Ctrl-C does) while the leg moves. The motion ramps down and the daemon
//!   disables before anything stops (watched live on the demo's iceoryx2 domain: no Fault, zero
//!   commands after the disable), the demo exits 130, no child survives, nothing of the domain is
//!   left in /dev/shm or its root directory, and the log so far has no gap.
//! * [`a_planner_stall_mid_motion_is_survived`]: the planner SIGSTOPped for 0.3 s mid-motion
//!   re-approaches and completes the session; the demo exits 0, no fault, nothing rejected.
//! * [`ctrl_c_during_start_up_never_enables`]: SIGINT while the stack is still starting: the
//!   robot is never enabled, the demo exits 130, nothing is left behind.
//! * [`unprivileged_user_runs_degraded_with_a_warning`]: the demo as user `nobody` (uid 65534)
//!   with RLIMIT_RTPRIO 0 and a 64 KiB RLIMIT_MEMLOCK: it warns that it runs DEGRADED without
//!   real-time privileges, every process runs `--rt degrade`, and the session completes. As
//!   root the test switches user with `setpriv`; when the tests already run as a non-root user
//!   it runs the demo as that user. It never silently skips: a missing `setpriv` fails it.
//! * [`root_without_rt_capabilities_runs_degraded`]: root with CAP_SYS_NICE and CAP_IPC_LOCK
//!   dropped (a container's root): degraded with the warning, not a refusal. Only meaningful as
//!   root — a non-root user cannot be root without capabilities, and that case is the previous
//!   test; as non-root it says so on stderr and passes (explicitly not applicable).
//!
//! Tests of this file run one at a time (each starts a whole stack on a 2-core machine).
//! Assertions are about correctness; times are only generous sanity bounds.

use hiprehab_shm::{State, Telemetry};
use hiprehab_tests::{
    bin, bin_dir, domain_processes, iceoryx2_leftovers, kill_domain_processes, proc_start_ticks,
    repo_root, DomainProcess, Probe,
};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

const CHILDREN: [&str; 5] = [
    "hiprehab-emulator",
    "hiprehabd",
    "hiprehab-motor-io",
    "hiprehab-logger",
    "hiprehab-planner",
];
/// Documented exit status of an interrupted demo (`hiprehab demo --help`): 128 + SIGINT.
const EXIT_INTERRUPTED: i32 = 130;
const NOBODY: u32 = 65534;

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

fn uid() -> u32 {
    // SAFETY: getuid has no preconditions.
    unsafe { libc::getuid() }
}

/// A running `hiprehab demo`; on drop (a failed test) kills it and whatever runs in its domain.
struct Demo {
    child: Option<Child>,
    /// Output directory (`--out`).
    out: PathBuf,
    stdout_path: PathBuf,
    stderr_path: PathBuf,
    domain: Option<(String, PathBuf)>,
}

impl Demo {
    /// Starts `cmd` (a `hiprehab demo` invocation, possibly behind `setpriv`) in its own process
    /// group, as a shell starts a foreground job, with stdout/stderr into files in `log_dir`.
    fn start(mut cmd: Command, out: PathBuf, log_dir: &Path) -> Self {
        let stdout_path = log_dir.join("demo.stdout");
        let stderr_path = log_dir.join("demo.stderr");
        cmd.stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout_path).unwrap())
            .stderr(std::fs::File::create(&stderr_path).unwrap())
            .env_remove(hiprehab_shm::ENV_PREFIX)
            .env_remove(hiprehab_shm::ENV_ROOT)
            // Not "under cargo": the demo would build its sibling binaries first (README's
            // `cargo run`), which the test has done already (and `nobody` could not).
            .env_remove("CARGO")
            .process_group(0);
        let child = cmd.spawn().expect("start hiprehab demo");
        Demo {
            child: Some(child),
            out,
            stdout_path,
            stderr_path,
            domain: None,
        }
    }

    fn pid(&self) -> i32 {
        self.child.as_ref().expect("demo child").id() as i32
    }

    fn stdout(&self) -> String {
        std::fs::read_to_string(&self.stdout_path).unwrap_or_default()
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }

    fn out_log(&self, name: &str) -> String {
        std::fs::read_to_string(self.out.join(format!("{name}.log"))).unwrap_or_default()
    }

    /// Everything the demo and its children wrote, for failure messages.
    fn dump(&self) -> String {
        let mut s = format!(
            "--- demo stdout\n{}\n--- demo stderr\n{}",
            self.stdout(),
            self.stderr()
        );
        for n in ["hiprehabd", "motor-io", "emulator", "logger", "planner"] {
            s.push_str(&format!("\n--- {n}.log\n{}", self.out_log(n)));
        }
        s
    }

    /// Panics (with every log) if the demo has exited.
    fn assert_running(&mut self, what: &str) {
        if let Some(st) = self.child.as_mut().unwrap().try_wait().expect("try_wait") {
            panic!(
                "the demo exited ({st}) while waiting for {what}\n{}",
                self.dump()
            );
        }
    }

    /// Waits until stdout contains `needle`.
    fn wait_stdout(&mut self, needle: &str, timeout: Duration) {
        let start = Instant::now();
        while !self.stdout().contains(needle) {
            self.assert_running(&format!("{needle:?} on stdout"));
            assert!(
                start.elapsed() < timeout,
                "no {needle:?} on the demo's stdout within {timeout:?}\n{}",
                self.dump()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The private iceoryx2 domain the demo announces on stdout (prefix, root).
    fn domain(&mut self) -> (String, PathBuf) {
        if self.domain.is_none() {
            self.wait_stdout(hiprehab_shm::ENV_ROOT, Duration::from_secs(20));
            let out = self.stdout();
            let field = |key: &str| -> String {
                let at = out
                    .find(&format!("{key}="))
                    .unwrap_or_else(|| panic!("no {key}= on stdout:\n{out}"))
                    + key.len()
                    + 1;
                out[at..]
                    .split(|c: char| c.is_whitespace() || c == ',')
                    .next()
                    .unwrap()
                    .to_string()
            };
            let prefix = field(hiprehab_shm::ENV_PREFIX);
            let root = PathBuf::from(field(hiprehab_shm::ENV_ROOT));
            assert_eq!(
                prefix,
                format!("hrdemo{}_", self.pid()),
                "the demo's prefix is its pid's"
            );
            self.domain = Some((prefix, root));
        }
        self.domain.clone().unwrap()
    }

    /// The five children, once all of them run in the domain.
    fn children(&mut self, timeout: Duration) -> Vec<DomainProcess> {
        let (prefix, _) = self.domain();
        let start = Instant::now();
        loop {
            let procs = domain_processes(&prefix);
            if CHILDREN.iter().all(|c| procs.iter().any(|p| p.name == *c)) {
                assert_eq!(
                    procs.len(),
                    CHILDREN.len(),
                    "exactly the five children in the domain: {procs:?}"
                );
                return procs;
            }
            self.assert_running("the five children");
            assert!(
                start.elapsed() < timeout,
                "not all of {CHILDREN:?} running in {prefix} after {timeout:?}: {procs:?}\n{}",
                self.dump()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for the demo to exit.
    fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(st) = self.child.as_mut().unwrap().try_wait().expect("try_wait") {
                self.child = None;
                return st;
            }
            assert!(
                start.elapsed() < timeout,
                "the demo did not exit within {timeout:?}\n{}",
                self.dump()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// After the exit: no child of `seen` lives on, nothing runs in the domain, and nothing of
    /// the domain is left in /dev/shm or under its root directory.
    fn assert_all_gone(&mut self, seen: &[DomainProcess]) {
        assert!(self.child.is_none(), "call after wait()");
        let (prefix, root) = self.domain();
        for p in seen {
            assert_ne!(
                proc_start_ticks(p.pid),
                Some(p.start_ticks),
                "{} (pid {}) outlived the demo\n{}",
                p.name,
                p.pid,
                self.dump()
            );
        }
        let left = domain_processes(&prefix);
        assert!(
            left.is_empty(),
            "processes left in the demo's domain {prefix}: {left:?}\n{}",
            self.dump()
        );
        let stale = iceoryx2_leftovers(&prefix, &root);
        assert!(
            stale.is_empty(),
            "iceoryx2 resources of the demo's domain left behind: {stale:?}\n{}",
            self.dump()
        );
        assert!(
            !self.stderr().contains("stale iceoryx2"),
            "the demo found stale iceoryx2 resources of its children\n{}",
            self.dump()
        );
    }

    /// The logger's summary (`logs/*.summary.json`).
    fn log_summary(&self) -> serde_json::Value {
        let logs = self.out.join("logs");
        let path = std::fs::read_dir(&logs)
            .unwrap_or_else(|e| panic!("{}: {e}\n{}", logs.display(), self.dump()))
            .flatten()
            .map(|e| e.path())
            .find(|p| p.to_string_lossy().ends_with(".summary.json"))
            .unwrap_or_else(|| panic!("no logger summary in {}\n{}", logs.display(), self.dump()));
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap())
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }
}

impl Drop for Demo {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = nix::sys::signal::killpg(
                nix::unistd::Pid::from_raw(c.id() as i32),
                nix::sys::signal::Signal::SIGKILL,
            );
            let _ = c.wait();
        }
        if let Some((prefix, root)) = &self.domain {
            // The children get SIGTERM from the kernel when the demo dies (PR_SET_PDEATHSIG);
            // give them a moment, then make sure.
            let start = Instant::now();
            while !domain_processes(prefix).is_empty() && start.elapsed() < Duration::from_secs(3) {
                std::thread::sleep(Duration::from_millis(50));
            }
            kill_domain_processes(prefix);
            for f in iceoryx2_leftovers(prefix, root) {
                if f.starts_with("/dev/shm/") {
                    let _ = std::fs::remove_file(&f);
                }
            }
            let _ = std::fs::remove_dir_all(root);
        }
    }
}

/// The logger's summary says: no sample lost, the robot was enabled, the last state is
/// Disabled, and no Fault or E-stop ever happened.
fn assert_log_complete_and_safe(demo: &Demo) -> serde_json::Value {
    let s = demo.log_summary();
    let ctx = || format!("logger summary: {s:#}\n{}", demo.dump());
    let counts = &s["counts"];
    assert!(
        counts["samples"].as_u64().unwrap() > 500,
        "too few samples logged; {}",
        ctx()
    );
    assert_eq!(
        counts["gaps"].as_u64(),
        Some(0),
        "gaps in the log; {}",
        ctx()
    );
    assert_eq!(
        counts["missing"].as_u64(),
        Some(0),
        "cycles missing in the log; {}",
        ctx()
    );
    assert_eq!(
        s["logger"]["dropped_queue_full"].as_u64(),
        Some(0),
        "{}",
        ctx()
    );
    assert_eq!(s["logger"]["received"], s["logger"]["written"], "{}", ctx());
    let runs: Vec<&str> = s["state_runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["state"].as_str().unwrap())
        .collect();
    assert!(
        runs.contains(&"enabled"),
        "never enabled: {runs:?}; {}",
        ctx()
    );
    assert_eq!(
        runs.last(),
        Some(&"disabled"),
        "the log does not end Disabled: {runs:?}; {}",
        ctx()
    );
    assert!(
        runs.iter().all(|r| *r == "enabled" || *r == "disabled"),
        "a fault or e-stop: {runs:?}; {}",
        ctx()
    );
    for ev in s["fault_events"].as_array().unwrap() {
        assert!(
            ev["faults"].as_array().unwrap().is_empty(),
            "fault event {ev}; {}",
            ctx()
        );
    }
    s
}

fn demo_command(program: &Path, session: &Path, config: &Path, out: &Path) -> Command {
    let mut c = Command::new(program);
    c.arg("demo")
        .arg("--session")
        .arg(session)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(config);
    c
}

/// The short demo session with the shipped config, run from the repository root; output in a
/// fresh temporary directory (returned first: keep it alive).
fn short_demo_as_root() -> (tempfile::TempDir, PathBuf, Command) {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let repo = repo_root();
    let mut cmd = demo_command(
        &bin("hiprehab"),
        &repo.join("config/sessions/demo-short.toml"),
        &repo.join("config/hiprehab.toml"),
        &out,
    );
    cmd.current_dir(&repo);
    (tmp, out, cmd)
}

fn deg(rad: f64) -> f64 {
    rad.to_degrees()
}

fn max_abs_deg(v: &[f64; 3]) -> f64 {
    v.iter().map(|x| deg(x.abs())).fold(0.0, f64::max)
}

#[test]
fn ctrl_c_mid_motion_stops_safely_then_every_process() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (tmp, out, cmd) = short_demo_as_root();
    let test_start = Instant::now();
    let mut demo = Demo::start(cmd, out, tmp.path());
    let (prefix, root) = demo.domain();

    // Mid-motion: Enabled for 1.5 s (inside the 1 Hz flexion sine, past its 0.5 s ramp-in),
    // the reference away from the start pose and moving fast.
    demo.wait_stdout("enabled; running session", Duration::from_secs(30));
    let mut probe = Probe::attach(&prefix, &root, false);
    let mut before: Vec<Telemetry> = Vec::new();
    let mut enabled_at: Option<Instant> = None;
    let start = Instant::now();
    loop {
        before.extend(probe.poll_all());
        if probe.state() == Some(State::Enabled) {
            let t = *enabled_at.get_or_insert_with(Instant::now);
            let leg = &probe.last.legs[0];
            if t.elapsed() > Duration::from_millis(1500)
                && max_abs_deg(&leg.pose_ref_rad) > 2.0
                && max_abs_deg(&leg.pose_ref_rate_rad_s) > 10.0
            {
                break;
            }
        }
        demo.assert_running("motion");
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "no motion within 20 s; last state {:?}\n{}",
            probe.state(),
            demo.dump()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let children = demo.children(Duration::from_secs(5));
    let peak_rate_before = before
        .iter()
        .map(|t| max_abs_deg(&t.legs[0].pose_ref_rate_rad_s))
        .fold(0.0, f64::max);
    assert!(
        peak_rate_before > 10.0,
        "the leg was not moving before the Ctrl-C (peak reference rate {peak_rate_before:.1}°/s)"
    );

    // Ctrl-C as a terminal sends it: to the whole foreground process group.
    let sigint_at = Instant::now();
    nix::sys::signal::killpg(
        nix::unistd::Pid::from_raw(demo.pid()),
        nix::sys::signal::Signal::SIGINT,
    )
    .expect("SIGINT");

    // Watch the daemon until it has been Disabled for a while (or its telemetry ends).
    let mut after: Vec<Telemetry> = Vec::new();
    probe.commands.clear();
    let mut disabled_at: Option<Instant> = None;
    let mut last_sample = Instant::now();
    loop {
        let batch = probe.poll_all();
        if !batch.is_empty() {
            last_sample = Instant::now();
        }
        after.extend(batch);
        if disabled_at.is_none() && after.iter().any(|t| t.state() == Some(State::Disabled)) {
            disabled_at = Some(Instant::now());
        }
        if disabled_at.is_some_and(|t| t.elapsed() > Duration::from_millis(150))
            || last_sample.elapsed() > Duration::from_secs(2)
        {
            break;
        }
        assert!(
            sigint_at.elapsed() < Duration::from_secs(15),
            "the daemon was not disabled within 15 s of the Ctrl-C\n{}",
            demo.dump()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let commands = std::mem::take(&mut probe.commands);
    drop(probe); // leave the domain before the demo checks it for stale resources

    // Safe stop: Enabled (ramping down) → Disabled, never Fault or E-stop; at rest when disabled.
    let states: Vec<Option<State>> = after.iter().map(Telemetry::state).collect();
    assert!(
        states
            .iter()
            .all(|s| matches!(s, Some(State::Enabled) | Some(State::Disabled))),
        "a state other than Enabled/Disabled after the Ctrl-C: {:?}\n{}",
        states
            .iter()
            .filter(|s| !matches!(s, Some(State::Enabled) | Some(State::Disabled)))
            .take(5)
            .collect::<Vec<_>>(),
        demo.dump()
    );
    let first_disabled = after
        .iter()
        .position(|t| t.state() == Some(State::Disabled))
        .unwrap_or_else(|| {
            panic!(
                "no Disabled telemetry after the Ctrl-C ({} samples; last state {:?})\n{}",
                after.len(),
                states.last(),
                demo.dump()
            )
        });
    assert!(
        after[first_disabled..]
            .iter()
            .all(|t| t.state() == Some(State::Disabled)),
        "re-enabled after the Ctrl-C\n{}",
        demo.dump()
    );
    assert!(
        first_disabled > 0,
        "no Enabled telemetry after the Ctrl-C: disabled without ramping down?\n{}",
        demo.dump()
    );
    let last_enabled = &after[first_disabled - 1];
    let rate_at_disable = max_abs_deg(&last_enabled.legs[0].pose_ref_rate_rad_s);
    assert!(rate_at_disable < 1.0, "the reference still moved at {rate_at_disable:.2}°/s when the daemon disabled (no ramp down)");
    let disable_cycle = after[first_disabled].cycle;
    for t in &after[first_disabled..] {
        let u: Vec<f64> = t.motors[..3].iter().map(|m| m.u_v).collect();
        assert!(
            u.iter().all(|u| *u == 0.0),
            "Disabled telemetry at cycle {} with drive {u:?} V",
            t.cycle
        );
    }
    let after_disable: Vec<_> = commands
        .iter()
        .filter(|c| c.cycle >= disable_cycle)
        .collect();
    assert!(
        !after_disable.is_empty(),
        "no motor command seen after the disable at cycle {disable_cycle}"
    );
    for c in &after_disable {
        assert!(
            c.enable == 0 && c.motors.iter().all(|m| m.voltage_v == 0.0),
            "non-zero motor command after the disable: {c:?}"
        );
    }

    // The demo then stops every process and exits with the documented status.
    let status = demo.wait(Duration::from_secs(45));
    let exit_s = sigint_at.elapsed().as_secs_f64();
    assert_eq!(
        status.code(),
        Some(EXIT_INTERRUPTED),
        "exit status after Ctrl-C\n{}",
        demo.dump()
    );
    let stdout = demo.stdout();
    let stderr = demo.stderr();
    assert!(
        stdout.contains("SIGINT (Ctrl-C): ramping the motion down"),
        "{}",
        demo.dump()
    );
    assert!(
        stdout.contains("final state disabled, faults: none"),
        "{}",
        demo.dump()
    );
    assert!(
        stderr.contains("stopped by SIGINT (Ctrl-C)"),
        "{}",
        demo.dump()
    );
    assert!(
        !stderr.contains("warning"),
        "the demo warned about its shutdown\n{}",
        demo.dump()
    );
    let planner = demo.out_log("planner");
    assert!(
        planner.contains("SIGINT: stopping smoothly") && planner.contains("stopped:"),
        "the planner did not stop smoothly:\n{planner}"
    );
    assert!(
        !planner.contains("hiprehab-planner: error"),
        "planner:\n{planner}"
    );
    let summary = assert_log_complete_and_safe(&demo);
    assert_eq!(summary["logger"]["stop_reason"].as_str(), Some("signal"));
    demo.assert_all_gone(&children);
    eprintln!(
        "demo Ctrl-C: SIGINT {:.1} s after start, daemon disabled {:.2} s later (reference rate {rate_at_disable:.3}°/s), demo exited {exit_s:.1} s after SIGINT, {} samples logged",
        (sigint_at - test_start).as_secs_f64(),
        disabled_at.map_or(f64::NAN, |t| (t - sigint_at).as_secs_f64()),
        summary["counts"]["samples"]
    );
}

/// The planner frozen for 0.3 s mid-motion (SIGSTOP/SIGCONT, as this loaded host does to a
/// process): its stream goes stale, the daemon brings the leg to rest, and the planner
/// re-approaches and finishes the session (docs/SETPOINT_API.md §7.7) — the demo completes
/// normally, with no fault, nothing rejected, and nothing left behind.
#[test]
fn a_planner_stall_mid_motion_is_survived() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (tmp, out, cmd) = short_demo_as_root();
    let mut demo = Demo::start(cmd, out, tmp.path());
    let (prefix, root) = demo.domain();
    demo.wait_stdout("enabled; running session", Duration::from_secs(30));
    let mut probe = Probe::attach(&prefix, &root, false);
    let start = Instant::now();
    let mut enabled_at: Option<Instant> = None;
    loop {
        probe.poll();
        if probe.state() == Some(State::Enabled) {
            let t = *enabled_at.get_or_insert_with(Instant::now);
            let leg = &probe.last.legs[0];
            if t.elapsed() > Duration::from_millis(1500)
                && max_abs_deg(&leg.pose_ref_rad) > 2.0
                && max_abs_deg(&leg.pose_ref_rate_rad_s) > 10.0
            {
                break;
            }
        }
        demo.assert_running("motion");
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "no motion within 20 s\n{}",
            demo.dump()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let children = demo.children(Duration::from_secs(5));
    let planner = children
        .iter()
        .find(|p| p.name == "hiprehab-planner")
        .expect("the planner runs");
    let pid = nix::unistd::Pid::from_raw(planner.pid);
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGSTOP).expect("SIGSTOP");
    std::thread::sleep(Duration::from_millis(300));
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGCONT).expect("SIGCONT");
    // Watch until the planner is done, then leave the domain before the demo checks it for
    // stale resources.
    let mut rejected = 0;
    while !(demo.out_log("planner").contains("completed:")
        || demo.out_log("planner").contains("error"))
    {
        probe.poll();
        rejected = rejected.max(probe.last.counters.rejected_setpoints);
        demo.assert_running("the planner to finish");
        assert!(
            start.elapsed() < Duration::from_secs(90),
            "the planner did not finish\n{}",
            demo.dump()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    drop(probe);
    let status = demo.wait(Duration::from_secs(45));
    assert_eq!(
        status.code(),
        Some(0),
        "the demo did not survive a planner stall\n{}",
        demo.dump()
    );
    let log = demo.out_log("planner");
    assert!(
        log.contains("re-approach 1 after")
            && log.contains("completed:")
            && log.contains("re-approaches 1"),
        "the planner did not re-approach and complete:\n{log}"
    );
    assert_eq!(
        rejected, 0,
        "setpoints rejected: the planner fought the daemon's validation\n{log}"
    );
    assert!(
        demo.stdout().contains("final state disabled, faults: none")
            && demo.stdout().contains("rejected 0"),
        "{}",
        demo.dump()
    );
    assert_log_complete_and_safe(&demo);
    demo.assert_all_gone(&children);
}

#[test]
fn ctrl_c_during_start_up_never_enables() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (tmp, out, cmd) = short_demo_as_root();
    let mut demo = Demo::start(cmd, out, tmp.path());
    let (prefix, _) = demo.domain();
    // The emulator is up; hiprehabd and motor-io are starting.
    demo.wait_stdout("emulator on", Duration::from_secs(20));
    let seen = domain_processes(&prefix);
    nix::sys::signal::killpg(
        nix::unistd::Pid::from_raw(demo.pid()),
        nix::sys::signal::Signal::SIGINT,
    )
    .expect("SIGINT");
    let status = demo.wait(Duration::from_secs(30));
    assert_eq!(
        status.code(),
        Some(EXIT_INTERRUPTED),
        "exit status after Ctrl-C during the start\n{}",
        demo.dump()
    );
    assert!(
        !demo.stdout().contains("enabled;"),
        "enabled after a Ctrl-C during the start\n{}",
        demo.dump()
    );
    assert!(
        demo.stderr().contains("stopped by SIGINT (Ctrl-C)"),
        "{}",
        demo.dump()
    );
    assert!(
        !demo.out_log("planner").contains("setpoints"),
        "the planner ran\n{}",
        demo.dump()
    );
    assert!(!seen.is_empty(), "no child was running at the Ctrl-C");
    demo.assert_all_gone(&seen);
}

/// Whether user `uid` can reach and read+execute `path` (mode bits of the file and every
/// directory above it; `uid` is neither owner nor in the group of root's files).
fn accessible_to_other(path: &Path, uid: u32) -> bool {
    use std::os::unix::fs::MetadataExt;
    let ok = |p: &Path, need: u32| {
        std::fs::metadata(p).is_ok_and(|m| {
            let bits = if m.uid() == uid {
                (m.mode() >> 6) & 7
            } else {
                m.mode() & 7
            };
            bits & need == need
        })
    };
    ok(path, 5) && path.ancestors().skip(1).all(|d| ok(d, 1))
}

/// The demo's binaries where `uid` can execute them: `target/<profile>` itself if it can, else
/// hard links (or copies, across file systems) in `dir`. Says which on stderr.
fn binaries_for(uid: u32, dir: &Path) -> PathBuf {
    let src = bin_dir();
    let names: Vec<&str> = std::iter::once("hiprehab").chain(CHILDREN).collect();
    for n in &names {
        bin(n); // built?
    }
    if names.iter().all(|n| accessible_to_other(&src.join(n), uid)) {
        eprintln!(
            "demo test: uid {uid} runs the binaries in {} directly",
            src.display()
        );
        return src;
    }
    std::fs::create_dir_all(dir).unwrap();
    for n in &names {
        let (from, to) = (src.join(n), dir.join(n));
        // A hard link shares the file's mode: only where that already lets others execute it
        // (the build's files are never chmod-ed); otherwise, or across file systems, a copy.
        let others_rx =
            std::fs::metadata(&from).is_ok_and(|m| m.permissions().mode() & 0o005 == 0o005);
        if !(others_rx && std::fs::hard_link(&from, &to).is_ok()) {
            std::fs::copy(&from, &to)
                .unwrap_or_else(|e| panic!("copy {n} to {}: {e}", dir.display()));
            std::fs::set_permissions(&to, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
    }
    eprintln!(
        "demo test: {} is not reachable by uid {uid}: the binaries were linked/copied to {}",
        src.display(),
        dir.display()
    );
    dir.to_path_buf()
}

/// How the degraded tests take the real-time privileges away.
enum Unprivileged {
    /// User `nobody` (as root, via setpriv) or the current non-root user.
    User,
    /// uid 0 without CAP_SYS_NICE and CAP_IPC_LOCK (bounding set), like a container's root.
    RootWithoutCaps,
}

/// Runs the short session without real-time privileges and checks it completes, degraded,
/// with the warning.
fn run_degraded(mode: Unprivileged) {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    // tempdir is 0700: let the other user traverse it; the out dir becomes theirs.
    std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let out = tmp.path().join("out");
    std::fs::create_dir(&out).unwrap();
    let as_nobody = matches!(mode, Unprivileged::User) && is_root();
    let uid = if as_nobody { NOBODY } else { uid() };
    if as_nobody {
        std::os::unix::fs::chown(&out, Some(NOBODY), Some(NOBODY))
            .expect("chown the out dir to nobody");
    }
    // Config and session where that user can read them.
    let repo = repo_root();
    let input = tmp.path().join("in");
    std::fs::create_dir(&input).unwrap();
    std::fs::set_permissions(&input, std::fs::Permissions::from_mode(0o755)).unwrap();
    let config = input.join("hiprehab.toml");
    let session = input.join("demo-short.toml");
    std::fs::copy(repo.join("config/hiprehab.toml"), &config).unwrap();
    std::fs::copy(repo.join("config/sessions/demo-short.toml"), &session).unwrap();
    let bins = binaries_for(uid, &tmp.path().join("bin"));
    let hiprehab = bins.join("hiprehab");

    let mut cmd = match mode {
        Unprivileged::User if as_nobody => {
            let setpriv = ["/usr/bin/setpriv", "/bin/setpriv"].into_iter().map(PathBuf::from).find(|p| p.exists()).unwrap_or_else(|| {
                panic!("setpriv (util-linux) not found: as root this test needs it to run the demo as user nobody (apt-get install util-linux)")
            });
            let mut c = Command::new(setpriv);
            c.args(["--reuid=65534", "--regid=65534", "--clear-groups", "--"]);
            c.arg(&hiprehab);
            c
        }
        Unprivileged::User => {
            // Already unprivileged: the demo runs as this user. It must not hold the rights by
            // capability (rlimits are lowered below).
            let status = std::fs::read_to_string("/proc/self/status").unwrap();
            let eff = status
                .lines()
                .find_map(|l| l.strip_prefix("CapEff:"))
                .map(|v| u64::from_str_radix(v.trim(), 16).unwrap())
                .unwrap();
            assert!(eff & (1 << 23 | 1 << 14) == 0, "non-root with CAP_SYS_NICE/CAP_IPC_LOCK (CapEff {eff:x}): cannot test the unprivileged demo here");
            Command::new(&hiprehab)
        }
        Unprivileged::RootWithoutCaps => {
            let setpriv = ["/usr/bin/setpriv", "/bin/setpriv"].into_iter().map(PathBuf::from).find(|p| p.exists())
                .unwrap_or_else(|| panic!("setpriv (util-linux) not found: this test needs it to drop root's capabilities"));
            let mut c = Command::new(setpriv);
            c.args([
                "--bounding-set=-sys_nice,-ipc_lock",
                "--inh-caps=-sys_nice,-ipc_lock",
                "--",
            ]);
            c.arg(&hiprehab);
            c
        }
    };
    cmd.arg("demo")
        .arg("--session")
        .arg(&session)
        .arg("--out")
        .arg(&out)
        .arg("--config")
        .arg(&config);
    cmd.current_dir(&input);
    // No real-time rights by resource limit either (setpriv keeps the limits; a host may grant
    // RLIMIT_RTPRIO to everyone): lowering a limit needs no privilege.
    // SAFETY: only setrlimit, async-signal-safe, between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            for (res, v) in [(libc::RLIMIT_RTPRIO, 0), (libc::RLIMIT_MEMLOCK, 64 * 1024)] {
                let lim = libc::rlimit {
                    rlim_cur: v,
                    rlim_max: v,
                };
                if libc::setrlimit(res, &lim) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
            }
            Ok(())
        });
    }
    let start = Instant::now();
    let mut demo = Demo::start(cmd, out, tmp.path());
    demo.wait_stdout("enabled; running session", Duration::from_secs(30));
    let children = demo.children(Duration::from_secs(10));
    for p in &children {
        assert_eq!(
            p.uid, uid,
            "{} runs as uid {} instead of {uid}",
            p.name, p.uid
        );
    }
    let status = demo.wait(Duration::from_secs(50));
    let took = start.elapsed().as_secs_f64();
    assert_eq!(
        status.code(),
        Some(0),
        "the degraded demo failed\n{}",
        demo.dump()
    );

    let stdout = demo.stdout();
    let stderr = demo.stderr();
    assert!(
        stderr.contains("WARNING: no real-time privileges") && stderr.contains("running DEGRADED"),
        "no clear warning about running degraded without real-time privileges\n{}",
        demo.dump()
    );
    assert!(
        stderr.contains("this run was DEGRADED"),
        "no reminder after the run\n{}",
        demo.dump()
    );
    assert!(
        !stderr.contains("warning"),
        "the demo warned about its shutdown\n{}",
        demo.dump()
    );
    assert!(
        stdout.contains("final state disabled, faults: none"),
        "{}",
        demo.dump()
    );
    let daemon = demo.out_log("hiprehabd");
    assert!(
        daemon.contains("running DEGRADED") && daemon.contains("degrade allowed"),
        "hiprehabd did not run degraded:\n{daemon}"
    );
    let mio = demo.out_log("motor-io");
    assert!(
        mio.contains("DEGRADED"),
        "motor-io did not run degraded:\n{mio}"
    );
    let planner = demo.out_log("planner");
    let done = planner
        .lines()
        .find(|l| l.starts_with("completed:"))
        .unwrap_or_else(|| panic!("the session did not complete:\n{planner}"));
    let peak: f64 = done
        .split("peak tracking error ")
        .nth(1)
        .and_then(|r| r.split('°').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no peak tracking error in {done:?}"));
    assert!(peak < 5.0, "tracking: {done}");
    let summary = assert_log_complete_and_safe(&demo);
    let segments = summary["segments"].as_array().map_or(0, Vec::len);
    assert_eq!(
        segments, 2,
        "both exercises tracked in the log: {:#}",
        summary["segments"]
    );
    demo.assert_all_gone(&children);
    eprintln!("degraded demo as uid {uid}: completed in {took:.1} s, peak tracking error {peak}°, {} samples, no gap", summary["counts"]["samples"]);
}

#[test]
fn unprivileged_user_runs_degraded_with_a_warning() {
    run_degraded(Unprivileged::User);
}

#[test]
fn root_without_rt_capabilities_runs_degraded() {
    if !is_root() {
        eprintln!("NOT APPLICABLE: root without CAP_SYS_NICE/CAP_IPC_LOCK needs root; the non-root case is unprivileged_user_runs_degraded_with_a_warning");
        return;
    }
    run_degraded(Unprivileged::RootWithoutCaps);
}
