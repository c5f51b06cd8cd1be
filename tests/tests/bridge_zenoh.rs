//! Remote planners over Zenoh (issue 14 item 3, docs/BRIDGE.md §3): the stack (emulator over a
//! pty, motor-io, daemon) with `hiprehab-bridge` in one network namespace, the example remote
//! planner (`clients/bridge/examples/remote_planner.rs`) in another, joined by a veth pair.
//!
//! Checked: the allow-list (a bridge without `"setpoint"` has no setpoint subscriber), the
//! daemon tracking a remote sine at 100 Hz and 1 kHz, telemetry at the remote at the configured
//! rate, malformed setpoints and a burst above the rate limit counted and kept from the daemon,
//! and the daemon's stale-setpoint behaviour when the remote stops mid-motion (it stays Enabled,
//! decelerates to rest without reversing and holds: docs/SAFETY.md M2). The latency and jitter
//! of the setpoint path are printed (BENCHMARKS.md), bounded only by generous sanity limits.
//!
//! Needs root and `ip` (network namespaces); otherwise it prints why and passes without running.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hiprehab_shm::{fault_names, State, Telemetry};
use hiprehab_tests::{bin, bin_dir, test_config, Probe, Stack, TrackingJudge, PERIOD_NS};
use serde_json::Value;

const T: Duration = Duration::from_secs(20);
const TELEMETRY_HZ: f64 = 100.0;
const SETPOINT_MAX_HZ: f64 = 1000.0;
const PORT: u16 = 7447;

/// Two network namespaces joined by a veth pair, deleted on drop.
struct Netns {
    robot: String,
    remote: String,
    robot_ip: String,
}

impl Netns {
    /// Why network namespaces cannot be made here, if they cannot.
    fn usable() -> Result<(), String> {
        if !nix::unistd::Uid::effective().is_root() {
            return Err("not root (network namespaces need CAP_SYS_ADMIN)".into());
        }
        if Command::new("ip").arg("-V").output().is_err() {
            return Err("`ip` (iproute2) is not installed".into());
        }
        Ok(())
    }

    /// The pair (see [`Netns::usable`]).
    fn new() -> Self {
        let id = std::process::id();
        let n = Netns {
            robot: format!("hrz-{id}-robot"),
            remote: format!("hrz-{id}-remote"),
            robot_ip: format!("10.231.{}.1", id % 250),
        };
        let remote_ip = format!("10.231.{}.2", id % 250);
        let (va, vb) = (format!("hrz{id}a"), format!("hrz{id}b"));
        let ip = |args: &[&str]| {
            let o = Command::new("ip").args(args).output().expect("run ip");
            assert!(
                o.status.success(),
                "ip {args:?}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
        };
        ip(&["netns", "add", &n.robot]);
        ip(&["netns", "add", &n.remote]);
        ip(&["link", "add", &va, "type", "veth", "peer", "name", &vb]);
        ip(&["link", "set", &va, "netns", &n.robot]);
        ip(&["link", "set", &vb, "netns", &n.remote]);
        for (ns, dev, addr) in [(&n.robot, &va, &n.robot_ip), (&n.remote, &vb, &remote_ip)] {
            ip(&["-n", ns, "addr", "add", &format!("{addr}/30"), "dev", dev]);
            ip(&["-n", ns, "link", "set", dev, "up"]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
        }
        n
    }

    /// The bridge's endpoint on `port`.
    fn endpoint(&self, port: u16) -> String {
        format!("tcp/{}:{port}", self.robot_ip)
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        // deleting a namespace deletes its end of the veth pair, and with it the other end
        for ns in [&self.robot, &self.remote] {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
    }
}

/// `hiprehab-bridge` in the robot's namespace, on the stack's iceoryx2 domain.
struct Bridge {
    child: Option<Child>,
    err: PathBuf,
    endpoint: String,
}

impl Bridge {
    /// Started listening on `port` (a new port per bridge: no wait for the old one's sockets).
    fn start(s: &Stack, n: &Netns, port: u16, allow: &[&str]) -> Self {
        let endpoint = n.endpoint(port);
        let cfg = s.tmp.path().join("bridge.toml");
        std::fs::write(
            &cfg,
            format!(
                "exposure = \"network\"\n[zenoh]\nenabled = true\nlisten = [\"{endpoint}\"]\nallow = {allow:?}\ntelemetry_rate_hz = {TELEMETRY_HZ:?}\nsetpoint_max_rate_hz = {SETPOINT_MAX_HZ:?}\n"
            ),
        )
        .expect("write bridge.toml");
        let err = s.tmp.path().join(format!("bridge-{}.err", allow.len()));
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &n.robot])
            .arg(bin("hiprehab-bridge"))
            .arg("--config")
            .arg(&cfg)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&err).expect("bridge log"));
        for (k, v) in s.dom.env() {
            cmd.env(k, v);
        }
        let child = cmd.spawn().expect("spawn hiprehab-bridge");
        let b = Bridge {
            child: Some(child),
            err,
            endpoint,
        };
        let start = Instant::now();
        while !b.log().contains("zenoh on") {
            assert!(start.elapsed() < T, "the bridge did not start: {}", b.log());
            std::thread::sleep(Duration::from_millis(20));
        }
        b
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }

    /// SIGTERM, and its exit (it must stop cleanly and print its counters).
    fn stop(mut self) -> String {
        let mut c = self.child.take().expect("running");
        let pid = nix::unistd::Pid::from_raw(c.id() as i32);
        nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).expect("SIGTERM");
        let start = Instant::now();
        let st = loop {
            if let Some(st) = c.try_wait().expect("try_wait") {
                break st;
            }
            assert!(
                start.elapsed() < T,
                "the bridge ignored SIGTERM: {}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        assert!(st.success(), "the bridge exited {st}: {}", self.log());
        let log = self.log();
        assert!(log.contains("stopped; counters"), "{log}");
        log
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        if let Some(c) = &mut self.child {
            let _ = c.kill();
            let _ = c.wait();
            if std::thread::panicking() {
                eprintln!("hiprehab-bridge:\n{}", self.log());
            }
        }
    }
}

/// Run the remote planner in the remote namespace with `args` to completion, handing every
/// telemetry sample seen meanwhile to `each`; its JSON report.
fn remote(
    n: &Netns,
    b: &Bridge,
    p: &mut Probe,
    args: &[&str],
    mut each: impl FnMut(&Telemetry),
) -> Value {
    let exe = bin_dir().join("examples/remote_planner");
    assert!(
        exe.exists(),
        "{} not built: run `cargo build -p hiprehab-bridge --examples`",
        exe.display()
    );
    let child = Command::new("ip")
        .args(["netns", "exec", &n.remote])
        .arg(&exe)
        .args(["--connect", &b.endpoint])
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn the remote planner");
    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
    let handle = std::thread::spawn(move || child.wait_with_output().expect("remote output"));
    let start = Instant::now();
    while !handle.is_finished() {
        p.poll_all().iter().for_each(&mut each);
        if start.elapsed() > Duration::from_secs(60) {
            let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGKILL);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    p.poll_all().iter().for_each(&mut each);
    let out = handle.join().expect("remote thread");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "remote planner {args:?} failed ({}): {stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("remote planner report: {e}: {stdout}"))
}

fn u(v: &Value, path: &str) -> u64 {
    v.pointer(path)
        .and_then(Value::as_u64)
        .unwrap_or_else(|| panic!("{path} missing in {v}"))
}

/// Bridge counter `path` after minus before, from a remote report.
fn delta(r: &Value, path: &str) -> u64 {
    u(&r["stats_after"], path) - u(&r["stats_before"], path)
}

fn assert_enabled_without_fault(t: &Telemetry, what: &str) {
    assert!(
        t.state == State::Enabled as u8 && t.fault_bits.is_empty(),
        "{what}: state {:?} faults {:?}",
        t.state(),
        fault_names(t.fault_bits).collect::<Vec<_>>()
    );
}

/// The telemetry rate at the remote is the configured one (at most; a loaded machine may lose
/// some periods) and every sample decoded.
fn assert_telemetry_rate(r: &Value) {
    let rate = r["telemetry"]["rate_hz"].as_f64().unwrap_or(0.0);
    assert!(
        (0.6 * TELEMETRY_HZ..=1.05 * TELEMETRY_HZ).contains(&rate),
        "telemetry at {rate:.1} Hz at the remote, configured {TELEMETRY_HZ} Hz: {r}"
    );
    assert_eq!(u(r, "/telemetry/decode_errors"), 0, "{r}");
}

/// Stream a sine at `rate_hz` for `duration_s` from the remote; checks tracking and returns the
/// report and the telemetry seen.
fn stream(
    n: &Netns,
    b: &Bridge,
    p: &mut Probe,
    rate_hz: f64,
    duration_s: f64,
) -> (Value, Vec<Telemetry>) {
    let mut judge = TrackingJudge::new(PERIOD_NS, 0.5).setpoint_period_ns((1e9 / rate_hz) as u64);
    let mut seen = Vec::new();
    let r = remote(
        n,
        b,
        p,
        &[
            "--rate-hz",
            &rate_hz.to_string(),
            "--duration-s",
            &duration_s.to_string(),
            "--amp-deg",
            "6",
            "--freq-hz",
            "0.5",
        ],
        |t| {
            judge.observe(t);
            seen.push(*t);
        },
    );
    let tr = judge.finish();
    let sent = u(&r, "/sent");
    let lat = &r["stats_after"]["zenoh"]["setpoint"]["stream"];
    eprintln!(
        "remote sine at {rate_hz} Hz: sent {sent} (skipped slots {}; send period jitter {}), bridge: latency ns {} jitter ns {}; telemetry at the remote {:.1} Hz; tracking {tr}",
        r["skipped_slots"], r["send_period_jitter_ns"], lat["latency_ns"], lat["jitter_ns"], r["telemetry"]["rate_hz"].as_f64().unwrap_or(0.0)
    );
    assert!(
        sent as f64 > 0.5 * rate_hz * duration_s,
        "the remote sent {sent}: {r}"
    );
    assert_eq!(r["setpoint_matched"], true, "{r}");
    assert_telemetry_rate(&r);
    assert_eq!(delta(&r, "/zenoh/setpoint/malformed"), 0, "{r}");
    assert_eq!(delta(&r, "/hub/setpoints_invalid"), 0, "{r}");
    // One new stream per remote run, and one more per re-entry after a stall whose silence
    // outlasted the bridge's NEW_STREAM_AFTER (200 ms).
    let streams = delta(&r, "/zenoh/setpoint/streams");
    assert!(
        (1..=1 + u(&r, "/reentries")).contains(&streams),
        "{streams} streams: {r}"
    );
    // Every message that arrived is accounted for: forwarded, rate-limited or refused by the
    // hub (its queue full); the remote drops under congestion, so only half must arrive.
    let received = delta(&r, "/zenoh/setpoint/received");
    assert!(
        received <= sent && received as f64 >= 0.5 * sent as f64,
        "{received} of {sent} arrived: {r}"
    );
    let forwarded = delta(&r, "/zenoh/setpoint/forwarded");
    assert_eq!(
        forwarded
            + delta(&r, "/zenoh/setpoint/rate_limited")
            + delta(&r, "/zenoh/setpoint/hub_refused"),
        received,
        "{r}"
    );
    assert_eq!(
        delta(&r, "/zenoh/setpoint/latency_ns/count"),
        received,
        "{r}"
    );
    let published = delta(&r, "/hub/setpoints_published");
    assert_eq!(
        published, forwarded,
        "the hub published what was queued: {r}"
    );
    let enabled: Vec<&Telemetry> = seen.iter().filter(|t| t.cycle > 0).collect();
    let (first, last) = (enabled.first().expect("telemetry"), enabled.last().unwrap());
    let rejected = last.counters.rejected_setpoints - first.counters.rejected_setpoints;
    assert!(
        last.setpoint_sequence - first.setpoint_sequence >= published / 2 && rejected <= 2,
        "the daemon's setpoint sequence advanced {} for {published} published, {rejected} rejected (re-entries {})",
        last.setpoint_sequence - first.setpoint_sequence,
        r["reentries"]
    );
    for t in &seen {
        assert_enabled_without_fault(t, &format!("streaming at {rate_hz} Hz"));
    }
    let travel = seen
        .iter()
        .map(|t| {
            (t.legs[0].pose_ref_rad[0] - first.legs[0].pose_ref_rad[0])
                .abs()
                .to_degrees()
        })
        .fold(0.0, f64::max);
    assert!(
        travel > 4.0,
        "the reference did not follow the remote sine (travel {travel:.2}°)"
    );
    assert!(tr.p99_e_deg < 1.0, "tracking at {rate_hz} Hz: {tr}");
    // sanity only (the machine is noisy): the path is local, a setpoint is not 50 ms old
    assert!(
        u(lat, "/latency_ns/p50") < 50_000_000,
        "median latency: {lat}"
    );
    assert_eq!(
        u(&r, "/stats_after/zenoh/setpoint/sent_in_future"),
        0,
        "one clock: {r}"
    );
    (r, seen)
}

#[test]
fn remote_planner_over_zenoh_between_network_namespaces() {
    if let Err(why) = Netns::usable() {
        eprintln!("SKIPPED remote_planner_over_zenoh_between_network_namespaces: {why}");
        return;
    }
    hiprehab_tests::retry_while_too_disturbed(
        "remote_planner_over_zenoh_between_network_namespaces",
        scenario,
    );
}

fn scenario() {
    let n = Netns::new();
    let mut s = Stack::new("zenoh", test_config());
    let pty = s.start_emulator_pty(&[]);
    s.start_daemon();
    s.start_motor_io_serial(&pty);
    let mut p = Probe::new(&s, false);
    p.wait_for(T, "serial motor feedback in telemetry", |t| {
        t.counters.feedback_received > 10
    });

    // The allow-list: without "setpoint" the key has no subscriber, and telemetry still flows.
    let b = Bridge::start(&s, &n, PORT, &["telemetry"]);
    let r = remote(
        &n,
        &b,
        &mut p,
        &["--listen-only", "--duration-s", "1.5"],
        |_| {},
    );
    assert_eq!(
        r["setpoint_matched"], false,
        "a telemetry-only bridge subscribed to setpoints: {r}"
    );
    assert!(r["stats_after"]["zenoh"]["setpoint"].is_null(), "{r}");
    assert_telemetry_rate(&r);
    b.stop();

    let b = Bridge::start(&s, &n, PORT + 1, &["telemetry", "setpoint"]);
    let (ok, v) = s.cli_json(&["enable"]);
    if ok {
        p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);
    } else {
        // a stall of this machine (FeedbackStale while disabled): the operator's way out
        eprintln!("enable refused ({v}): reset and enable");
        s.reset_and_enable(&mut p);
    }

    // 100 Hz for two whole periods (ends at rest), then 1 kHz stopped mid-motion.
    let (r100, _) = stream(&n, &b, &mut p, 100.0, 4.0);
    let (r1k, seen) = stream(&n, &b, &mut p, 1000.0, 3.5);
    eprintln!(
        "1 kHz under a {SETPOINT_MAX_HZ} Hz limit: {} of {} rate-limited (arrivals bunched by stalls)",
        delta(&r1k, "/zenoh/setpoint/rate_limited"),
        u(&r1k, "/sent")
    );

    // The remote stopped at full speed: the stream goes stale, the daemon stays Enabled,
    // decelerates to rest without reversing and holds there (docs/SAFETY.md M2).
    let last_seq = seen.last().expect("telemetry").setpoint_sequence;
    let since_last = seen
        .iter()
        .position(|t| t.setpoint_sequence == last_seq)
        .expect("the last setpoint's sample");
    let v0 = seen[since_last].legs[0].pose_ref_rate_rad_s[0];
    let mut after = seen[since_last..].to_vec();
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(1500) {
        after.extend(p.poll_all());
        std::thread::sleep(Duration::from_millis(2));
    }
    for t in &after {
        assert_enabled_without_fault(t, "after the remote stopped");
        assert_eq!(
            t.setpoint_sequence, last_seq,
            "a setpoint after the remote stopped"
        );
        assert!(
            t.legs[0].pose_ref_rate_rad_s[0] * v0.signum() > -1e-3,
            "the stale stop reversed: v0 {v0} rad/s, now {} rad/s",
            t.legs[0].pose_ref_rate_rad_s[0]
        );
    }
    let held: Vec<f64> = after
        .iter()
        .rev()
        .take(300)
        .map(|t| t.legs[0].pose_ref_rad[0])
        .collect();
    let spread = held.iter().cloned().fold(f64::MIN, f64::max)
        - held.iter().cloned().fold(f64::MAX, f64::min);
    eprintln!(
        "stale stop: v0 {:.1}°/s, at rest {:.3}° (spread over the last 0.3 s {:.5}°)",
        v0.to_degrees(),
        held[0].to_degrees(),
        spread.to_degrees()
    );
    assert!(
        v0.abs().to_degrees() > 2.0,
        "the remote did not stop mid-motion (v0 {v0})"
    );
    assert!(
        spread.to_degrees() < 1e-3,
        "the reference is not held at rest: {spread} rad"
    );

    // Malformed messages and a burst far above the rate limit: counted, never to the daemon.
    p.poll();
    let before = p.last.counters;
    let r = remote(&n, &b, &mut p, &["--malformed", "--burst", "300"], |t| {
        assert_enabled_without_fault(t, "malformed and burst");
    });
    std::thread::sleep(Duration::from_millis(300));
    p.poll();
    let after = p.last.counters;
    let forwarded = delta(&r, "/zenoh/setpoint/forwarded");
    let limited = delta(&r, "/zenoh/setpoint/rate_limited");
    let burst_s = r["burst_s"].as_f64().unwrap_or(0.0);
    let latency_max_s = u(&r, "/stats_after/zenoh/setpoint/stream/latency_ns/max") as f64 * 1e-9;
    eprintln!(
        "malformed and burst: {r}\n  forwarded {forwarded}, rate-limited {limited}, burst sent in {:.1} ms; daemon accepted {} rejected {}",
        burst_s * 1e3,
        after.accepted_setpoints - before.accepted_setpoints,
        after.rejected_setpoints - before.rejected_setpoints
    );
    assert_eq!(delta(&r, "/zenoh/setpoint/received"), 306, "{r}");
    assert_eq!(delta(&r, "/zenoh/setpoint/malformed"), 6, "{r}");
    assert_eq!(delta(&r, "/zenoh/setpoint/repeated"), 0, "{r}");
    // the burst outruns the hub's queue of 8 at times: those are refused there, and counted
    let hub_refused = delta(&r, "/zenoh/setpoint/hub_refused");
    assert_eq!(
        forwarded + limited + hub_refused,
        300,
        "every well-formed message accounted for: {r}"
    );
    let bound = 20.0 + SETPOINT_MAX_HZ * (burst_s + latency_max_s) + 1.0;
    assert!(
        (forwarded as f64) <= bound,
        "{forwarded} passed a bucket of 20 at {SETPOINT_MAX_HZ} Hz in {burst_s} s: {r}"
    );
    assert!(limited > 0, "a burst of 300 was not limited: {r}");
    assert_eq!(delta(&r, "/hub/setpoints_invalid"), 0, "{r}");
    let published = delta(&r, "/hub/setpoints_published");
    assert!(published <= forwarded, "{r}");
    assert_eq!(
        after.rejected_setpoints, before.rejected_setpoints,
        "the daemon rejected setpoints: something malformed or over the limit reached it"
    );
    assert!(after.accepted_setpoints - before.accepted_setpoints <= published);
    assert_enabled_without_fault(&p.last, "at the end");

    let log = b.stop();
    assert!(
        log.contains("\"rate_limited\":"),
        "the counters at exit lack the setpoint path's: {log}"
    );
    eprintln!(
        "100 Hz: {}\n1 kHz: {}\nbridge: {}",
        r100["stats_after"]["zenoh"]["setpoint"]["stream"],
        r1k["stats_after"]["zenoh"]["setpoint"]["stream"],
        log.lines().last().unwrap_or_default()
    );
}
