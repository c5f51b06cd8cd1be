//! The SDKs' Zenoh transports (issue 14 item 3) against a real stack: daemon, motor-io (sim) and
//! `hiprehab-bridge` with `"telemetry"` and `"setpoint"` allowed on a loopback port, and the
//! ~20-line examples run as a user runs them: Python's clients/python/examples/remote_planner.py
//! (`hiprehab.remote`; the venv of tests/python_planner.sh, the package with its `zenoh` extra),
//! Rust's clients/planner/examples/remote_flexion.rs (`custom::run_main --connect`, the
//! `zenoh` feature's `remote::ZenohTransport`). Both stream the same motion.
//!
//! Checked on the daemon's own telemetry (iceoryx2, every cycle): the remote stream tracked
//! (the daemon's setpoint sequence advanced by about the setpoints the SDK sent, nothing
//! rejected, no fault, always Enabled, tracking error bounded) and, on SIGINT mid-motion, the
//! SDK's smooth stop (exit 130; the reference brought to rest by the stream itself, the daemon
//! left Enabled holding it, as with the local transport); the bridge refused nothing. A stall of
//! the planner (this machine is shared) is re-entered by the SDK and allowed.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use hiprehab_shm::{fault_names, State, Telemetry};
use hiprehab_tests::{bin_dir, repo_root, test_config, Probe, Stack, TrackingJudge, PERIOD_NS};

const T: Duration = Duration::from_secs(20);
const RATE_HZ: f64 = 100.0;

/// A free loopback TCP port (bound and released: the bridge binds it next).
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a loopback port");
    l.local_addr().expect("local address").port()
}

/// What one run of the example left: its exit code and output, every telemetry sample seen.
struct Run {
    code: Option<i32>,
    stdout: String,
    stderr: String,
    seen: Vec<Telemetry>,
}

/// Which SDK's example to run.
#[derive(Debug, Clone, Copy)]
enum Sdk {
    Python,
    Rust,
}

/// Run `sdk`'s example (`cycles` cycles of the motion) against `endpoint`; SIGINT after
/// `interrupt_after`.
fn run_example(
    s: &Stack,
    p: &mut Probe,
    sdk: Sdk,
    endpoint: &str,
    cycles: u32,
    interrupt_after: Option<Duration>,
) -> Run {
    let mut cmd = match sdk {
        Sdk::Python => {
            let mut c = Command::new(repo_root().join("tests/python_planner.sh"));
            c.arg(repo_root().join("clients/python/examples/remote_planner.py"))
                .args(["--cycles", &cycles.to_string()]);
            c
        }
        Sdk::Rust => {
            let exe = bin_dir().join("examples/remote_flexion");
            assert!(
                exe.exists(),
                "{} not built: run `cargo build -p hiprehab-planner --features zenoh --examples`",
                exe.display()
            );
            let mut c = Command::new(exe);
            c.env("REMOTE_FLEXION_CYCLES", cycles.to_string());
            c
        }
    };
    let child = cmd
        .args(["--connect", endpoint, "--config"])
        .arg(&s.cfg_path)
        .args(["--rate-hz", &RATE_HZ.to_string()])
        .current_dir(repo_root())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("spawn the {sdk:?} example: {e}"));
    // python_planner.sh execs the interpreter: the pid is the planner's, in both cases
    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
    let h = std::thread::spawn(move || child.wait_with_output().expect("planner output"));
    let (start, mut seen, mut interrupted) = (Instant::now(), Vec::new(), false);
    while !h.is_finished() {
        seen.extend(p.poll_all());
        if interrupt_after.is_some_and(|d| !interrupted && start.elapsed() > d) {
            nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGINT).expect("SIGINT");
            interrupted = true;
        }
        if start.elapsed() > Duration::from_secs(90) {
            let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGKILL);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    // the daemon's hold after the stream (stale after setpoint_hold_s)
    let settle = Instant::now();
    while settle.elapsed() < Duration::from_millis(500) {
        seen.extend(p.poll_all());
        std::thread::sleep(Duration::from_millis(2));
    }
    let o = h.join().expect("planner thread");
    Run {
        code: o.status.code(),
        stdout: String::from_utf8_lossy(&o.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
        seen,
    }
}

/// The SDK's "N setpoints (sequence a..=b)" of its last line.
fn setpoints_sent(stdout: &str) -> u64 {
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with("completed: ") || l.starts_with("stopped: "))
        .unwrap_or_else(|| panic!("no completion line:\n{stdout}"));
    line.split_whitespace()
        .nth(1)
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count in {line:?}"))
}

/// The daemon followed the remote stream: Enabled without fault throughout, nothing rejected,
/// its setpoint sequence advanced by about what was sent, the reference moved and was tracked;
/// the bridge refused nothing. The daemon's last sample.
fn assert_tracked(r: &Run, what: &str) -> Telemetry {
    assert!(
        r.stdout.contains("bridge: refused nothing"),
        "{what}: the bridge refused setpoints:\n{}",
        r.stdout
    );
    let (first, last) = (r.seen.first().expect("telemetry"), r.seen.last().unwrap());
    for t in &r.seen {
        assert!(
            t.state == State::Enabled as u8 && t.fault_bits.is_empty(),
            "{what}: state {:?} faults {:?} at cycle {}",
            t.state(),
            fault_names(t.fault_bits).collect::<Vec<_>>(),
            t.cycle
        );
    }
    assert_eq!(
        last.counters.rejected_setpoints, first.counters.rejected_setpoints,
        "{what}: the daemon rejected setpoints"
    );
    let sent = setpoints_sent(&r.stdout);
    let advanced = last.setpoint_sequence - first.setpoint_sequence;
    assert!(
        advanced <= sent && advanced as f64 >= 0.95 * sent as f64,
        "{what}: the daemon's sequence advanced {advanced} for {sent} sent:\n{}",
        r.stdout
    );
    let travel = r
        .seen
        .iter()
        .map(|t| (t.legs[0].pose_ref_rad[0] - first.legs[0].pose_ref_rad[0]).abs())
        .fold(0.0, f64::max)
        .to_degrees();
    assert!(travel > 4.0, "{what}: the reference travelled {travel:.2}°");
    let mut judge = TrackingJudge::new(PERIOD_NS, 0.5).setpoint_period_ns((1e9 / RATE_HZ) as u64);
    r.seen.iter().for_each(|t| judge.observe(t));
    let tr = judge.finish();
    eprintln!(
        "{what}: {sent} sent, sequence +{advanced}, travel {travel:.1}°, tracking {tr}\n{}",
        r.stdout
    );
    assert!(tr.p99_e_deg < 1.0, "{what}: tracking {tr}");
    *last
}

#[test]
fn the_python_sdk_streams_over_zenoh_through_the_bridge() {
    hiprehab_tests::retry_while_too_disturbed(
        "the_python_sdk_streams_over_zenoh_through_the_bridge",
        || scenario(Sdk::Python),
    );
}

#[test]
fn the_rust_sdk_streams_over_zenoh_through_the_bridge() {
    hiprehab_tests::retry_while_too_disturbed(
        "the_rust_sdk_streams_over_zenoh_through_the_bridge",
        || scenario(Sdk::Rust),
    );
}

fn scenario(sdk: Sdk) {
    if let Sdk::Python = sdk {
        let setup = Command::new(repo_root().join("tests/python_planner.sh"))
            .arg("--setup")
            .output()
            .expect("tests/python_planner.sh --setup");
        assert!(
            setup.status.success(),
            "venv: {}",
            String::from_utf8_lossy(&setup.stderr)
        );
    }
    let name = match sdk {
        Sdk::Python => "sdkzenohpy",
        Sdk::Rust => "sdkzenohrs",
    };
    let mut s = Stack::new(name, test_config());
    s.start_daemon();
    s.start_motor_io();
    let mut p = Probe::new(&s, false);
    p.wait_for(T, "motor feedback in telemetry", |t| {
        t.counters.feedback_received > 10
    });
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    start_bridge(&mut s, "bridge", &endpoint, r#"["telemetry", "setpoint"]"#);
    let (ok, v) = s.cli_json(&["enable"]);
    assert!(ok, "enable: {v}\nhiprehabd: {}", s.logs("hiprehabd"));
    p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);

    // To completion: approach, ramp in, two cycles, ramp out, at rest.
    let r = run_example(&s, &mut p, sdk, &endpoint, 2, None);
    assert_eq!(r.code, Some(0), "{sdk:?}:\n{}\n{}", r.stdout, r.stderr);
    // a stall of this loaded machine's (the planner's gap > 0.8 × hold) is re-entered, as the
    // local transport does: counted, not a failure
    assert!(r.stdout.contains("completed: "), "{}", r.stdout);
    assert_tracked(&r, "completed");

    // SIGINT mid-motion: the SDK's smooth stop; the daemon stays Enabled, holding the pose the
    // stream came to rest at.
    let r = run_example(&s, &mut p, sdk, &endpoint, 4, Some(Duration::from_secs(4)));
    assert_eq!(
        r.code,
        Some(130),
        "{sdk:?} after SIGINT:\n{}\n{}",
        r.stdout,
        r.stderr
    );
    assert!(
        r.stdout.contains("SIGINT: stopping smoothly") && r.stdout.contains("stopped: "),
        "{}",
        r.stdout
    );
    let last = assert_tracked(&r, "smooth stop");
    // the last accepted setpoint was at rest: the daemon never had to decelerate a stale stream
    let at_last = r
        .seen
        .iter()
        .find(|t| t.setpoint_sequence == last.setpoint_sequence)
        .expect("the last setpoint's sample");
    let rate = at_last.legs[0].pose_ref_rate_rad_s[0].to_degrees();
    assert!(
        rate.abs() < 0.5,
        "the stream ended at {rate:.2}°/s, not at rest:\n{}",
        r.stdout
    );

    s.signal("bridge", nix::sys::signal::Signal::SIGTERM);
    let st = s.wait("bridge", T);
    assert!(st.success(), "the bridge exited {st}: {}", s.logs("bridge"));

    // A bridge that takes no setpoints (view only), and no bridge at all: refused with exit 1
    // and a message naming why, nothing sent (the daemon's sequence does not move).
    let view = format!("tcp/127.0.0.1:{}", free_port());
    start_bridge(&mut s, "bridge-view", &view, r#"["telemetry"]"#);
    let nobody = format!("tcp/127.0.0.1:{}", free_port());
    for (endpoint, why) in [(&view, "does not subscribe"), (&nobody, "cannot reach")] {
        let before = p.wait_for(T, "telemetry", |_| true).setpoint_sequence;
        let r = run_example(&s, &mut p, sdk, endpoint, 1, None);
        assert_eq!(
            r.code,
            Some(1),
            "{sdk:?} at {endpoint}:\n{}\n{}",
            r.stdout,
            r.stderr
        );
        assert!(
            r.stderr.contains(why),
            "{sdk:?} at {endpoint}: {why:?} not in\n{}",
            r.stderr
        );
        let after = r.seen.last().expect("telemetry").setpoint_sequence;
        assert_eq!(
            after, before,
            "{sdk:?} at {endpoint}: setpoints reached the daemon"
        );
    }
    s.signal("bridge-view", nix::sys::signal::Signal::SIGTERM);
    let st = s.wait("bridge-view", T);
    assert!(
        st.success(),
        "the view-only bridge exited {st}: {}",
        s.logs("bridge-view")
    );
}

/// Start `hiprehab-bridge` as `name` with Zenoh on `endpoint`, `allow` its allow-list (TOML).
fn start_bridge(s: &mut Stack, name: &str, endpoint: &str, allow: &str) {
    let cfg = s.tmp.path().join(format!("{name}.toml"));
    std::fs::write(
        &cfg,
        format!("[zenoh]\nenabled = true\nlisten = [\"{endpoint}\"]\nallow = {allow}\n"),
    )
    .expect("write the bridge's config");
    s.spawn(
        name,
        "hiprehab-bridge",
        &["--config", &cfg.display().to_string()],
    );
    let start = Instant::now();
    while !s.logs(name).contains("zenoh on") {
        assert!(
            start.elapsed() < T,
            "{name} did not start: {}",
            s.logs(name)
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}
