//! The real `hiprehab-logger` binary against telemetry published from the test in an isolated
//! iceoryx2 domain (`TestDomain`), paced at 1 kHz with the daemon's QoS and the telemetry event:
//!
//! * completeness: 12 000 cycles (12 s) → the MCAP holds every cycle, no gap; its `log_time`s
//!   are Unix-epoch ns of the recording's time, its `timestamp_ns` CLOCK_MONOTONIC;
//! * a slow disk (`--test-slow-writer-ms`) loses nothing while the queue holds;
//! * a queue overflow is detected, attributed and reported as gaps, never silent;
//! * headroom: 3 kHz (three times the control rate) is still recorded completely;
//! * sessions (`[logger] record = "sessions"`): an Enabled stretch is its own recording, named
//!   `<UTC start>_<planner's session>`, the idle time around it decimated to `idle_rate_hz`;
//! * a full disk (a 1 MB tmpfs, root only): the logger counts the samples it cannot write, keeps
//!   running, says so, and resumes when space comes back; nothing is lost silently.
//!
//! The tests run one at a time (a lock): each paces a 1 kHz publisher on the 2 shared cores.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use hiprehab_log::mcap_io::{
    clock_pair, read_mcap_events, read_mcap_samples, session_parts, LogEvent,
};
use hiprehab_log::record::{decode_json, TELEMETRY_TOPIC};
use hiprehab_log::summary::Summary;
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::testing::TestDomain;
use hiprehab_shm::{qos, State, Telemetry};

const BIN: &str = env!("CARGO_BIN_EXE_hiprehab-logger");
static SERIAL: Mutex<()> = Mutex::new(());

struct Logger {
    child: Option<Child>,
    out_dir: PathBuf,
    stderr: PathBuf,
}

impl Logger {
    /// The logger recording continuously (one recording, every sample) into `out_dir`.
    fn start(domain: &TestDomain, out_dir: &Path, extra: &[&str]) -> Logger {
        let mut args = vec!["--continuous"];
        args.extend_from_slice(extra);
        Self::start_with(domain, out_dir, &out_dir.join("logger.stderr"), &args)
    }

    fn start_with(domain: &TestDomain, out_dir: &Path, stderr: &Path, extra: &[&str]) -> Logger {
        let stderr = stderr.to_owned();
        std::fs::create_dir_all(out_dir).unwrap();
        let child = Command::new(BIN)
            .args(["--out-dir", out_dir.to_str().unwrap(), "--name", "test"])
            .args(extra)
            .envs(domain.env())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(File::create(&stderr).unwrap()))
            .spawn()
            .expect("starting hiprehab-logger");
        Logger {
            child: Some(child),
            out_dir: out_dir.to_owned(),
            stderr,
        }
    }

    /// SIGTERM, wait (at most `timeout`), return the summary, the parts and stderr.
    fn stop(&mut self, timeout: Duration) -> (Summary, Vec<PathBuf>, String) {
        let mut child = self.child.take().unwrap();
        assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
        let t0 = Instant::now();
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            if t0.elapsed() > timeout {
                let _ = child.kill();
                panic!("hiprehab-logger did not stop within {timeout:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let stderr = std::fs::read_to_string(&self.stderr).unwrap();
        assert!(
            status.success(),
            "hiprehab-logger failed: {status}\n{stderr}"
        );
        let json = std::fs::read_dir(&self.out_dir)
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .find(|p| p.to_string_lossy().ends_with(".summary.json"))
            .expect("summary json");
        let summary: Summary =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let md = json
            .to_string_lossy()
            .replace(".summary.json", ".summary.md");
        assert!(Path::new(&md).exists());
        let parts = session_parts(&summary.files[0].mcap);
        (summary, parts, stderr)
    }
}

impl Drop for Logger {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The daemon side of the test: the telemetry publisher and the telemetry event notifier.
struct Daemon {
    _node: Node<ipc::Service>,
    service: qos::TelemetryService,
    event: qos::EventService,
    publisher: qos::HiPublisher<Telemetry>,
    notifier: hiprehab_shm::iceoryx2::port::notifier::Notifier<ipc::Service>,
}

impl Daemon {
    fn new(domain: &TestDomain) -> Daemon {
        let node = domain.node("test_daemon");
        let service = qos::open_telemetry_service(&node).unwrap();
        let publisher = qos::publisher(&service, &qos::TELEMETRY).unwrap();
        let event = qos::open_telemetry_event(&node).unwrap();
        let notifier = qos::notifier(&event).unwrap();
        Daemon {
            _node: node,
            service,
            event,
            publisher,
            notifier,
        }
    }

    fn wait_for_logger(&self, logger: &mut Logger) {
        let t0 = Instant::now();
        while self.service.dynamic_config().number_of_subscribers() < 1
            || self.event.dynamic_config().number_of_listeners() < 1
        {
            if let Some(s) = logger.child.as_mut().unwrap().try_wait().unwrap() {
                panic!(
                    "logger exited early: {s}\n{}",
                    std::fs::read_to_string(&logger.stderr).unwrap_or_default()
                );
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "the logger did not subscribe"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Publishes cycles `1..=n` paced at `rate_hz` on absolute deadlines, notifying after each;
    /// returns the achieved rate. Like the daemon it never bursts: when the test thread is
    /// late by more than 5 periods (a loaded machine) it restarts the schedule instead of
    /// catching up.
    fn publish(&self, n: u64, rate_hz: f64) -> f64 {
        let period = Duration::from_secs_f64(1.0 / rate_hz);
        let start = Instant::now();
        let mut due = start;
        let mut t = Telemetry::default();
        for cycle in 1..=n {
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            } else if now - due > 5 * period {
                due = now;
            }
            due += period;
            fill(&mut t, cycle, rate_hz);
            self.publisher
                .loan_uninit()
                .unwrap()
                .write_payload(t)
                .send()
                .unwrap();
            self.notifier.notify().unwrap();
        }
        n as f64 / start.elapsed().as_secs_f64()
    }
}

/// Telemetry of cycle `c`: Enabled from cycle 1001 on, with a 20°·sin(2πt) flexion reference
/// (t = cycle time) for two periods starting at cycle 2001, a constant 0.1° error.
fn fill(t: &mut Telemetry, c: u64, rate_hz: f64) {
    t.cycle = c;
    t.timestamp_ns = hiprehab_shm::now_ns();
    t.counters.cycles = c;
    t.state = if c > 1000 {
        State::Enabled.as_u8()
    } else {
        State::Disabled.as_u8()
    };
    t.wake_latency_ns = 5_000 + c % 7_000;
    t.compute_ns = 3_000 + c % 2_000;
    t.round_trip_ns = 50_000 + c % 30_000;
    let tm = (c as f64 - 2001.0) / rate_hz;
    let alpha = if (0.0..=2.0).contains(&tm) {
        20f64.to_radians() * (2.0 * std::f64::consts::PI * tm).sin()
    } else {
        0.0
    };
    t.legs[0].pose_ref_rad = [alpha, 0.0, 0.0];
    t.legs[0].pose_fk_rad = [alpha - 0.001, 0.0, 0.0];
    for m in 0..3 {
        t.motors[m].ref_rad = alpha * if m == 1 { 0.0 } else { 1.1 };
        t.motors[m].e_rad = 0.1f64.to_radians();
        t.motors[m].meas_rad = t.motors[m].ref_rad - t.motors[m].e_rad;
    }
}

fn logged_cycles(parts: &[PathBuf]) -> (Vec<u64>, Vec<LogEvent>) {
    let mut cycles = Vec::new();
    let mut events = Vec::new();
    for p in parts {
        let (s, e) = read_mcap_samples(p).unwrap();
        cycles.extend(s.iter().map(|t| t.cycle));
        events.extend(e);
    }
    (cycles, events)
}

/// Every telemetry message of `parts` was stamped between `from` and `to` (`clock_pair`s): its
/// `log_time` (= `publish_time`) on the wall clock in Unix-epoch ns, its JSON `timestamp_ns` on
/// CLOCK_MONOTONIC, the two the part's `log_time_offset_ns` apart.
fn assert_epoch_log_times(parts: &[PathBuf], from: (u128, u64), to: (u128, u64)) {
    for p in parts {
        let (_, stats) = read_mcap_events(p).unwrap();
        let offset: i128 = stats.metadata["log_time_offset_ns"].parse().unwrap();
        let data = std::fs::read(p).unwrap();
        let mut n = 0;
        for m in mcap::MessageStream::new(&data).unwrap() {
            let m = m.unwrap();
            if m.channel.topic != TELEMETRY_TOPIC {
                continue;
            }
            let t = decode_json(&m.data).unwrap();
            assert_eq!(m.log_time, m.publish_time);
            assert_eq!(i128::from(m.log_time), i128::from(t.timestamp_ns) + offset);
            // a clock step during the test moves the wall clock, not the recording: 1 s slack
            let slack = 1_000_000_000;
            assert!(
                (from.0.saturating_sub(slack)..=to.0 + slack).contains(&u128::from(m.log_time)),
                "{}: log_time {} outside the test's wall-clock time {from:?}..{to:?}",
                p.display(),
                m.log_time
            );
            assert!(
                (from.1..=to.1).contains(&t.timestamp_ns),
                "{}: timestamp_ns {} is not the test's CLOCK_MONOTONIC {from:?}..{to:?}",
                p.display(),
                t.timestamp_ns
            );
            n += 1;
        }
        assert!(n > 0, "{}: no telemetry", p.display());
    }
}

#[test]
fn every_cycle_of_12000_at_1khz_is_logged() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = TestDomain::new("logall");
    let tmp = tempfile::tempdir().unwrap();
    let daemon = Daemon::new(&domain);
    let mut logger = Logger::start(&domain, tmp.path(), &["--csv", "--rotate-s", "5"]);
    daemon.wait_for_logger(&mut logger);
    let n = 12_000;
    let from = clock_pair();
    let rate = daemon.publish(n, 1000.0);
    let to = clock_pair();
    std::thread::sleep(Duration::from_millis(200));
    let (summary, parts, stderr) = logger.stop(Duration::from_secs(20));
    let l = summary.logger.as_ref().unwrap();
    eprintln!(
        "published at {rate:.0} Hz; reader: {} wake-ups, max batch {}, max queue depth {}; writer {:.1} µs/sample mean, {:.1} p99, {:.0} max → {:.0} samples/s",
        l.reader_wakeups, l.max_drain_batch, l.max_queue_depth, l.write_us_mean, l.write_us_p99, l.write_us_max, l.writer_capacity_hz
    );
    assert_eq!(l.received, n, "{stderr}");
    assert_eq!(l.written, n);
    assert_eq!(l.dropped_queue_full, 0);
    let a = &summary.analysis;
    assert_eq!(a.counts.gaps, 0, "{:?}", &a.gaps[..a.gaps.len().min(3)]);
    assert_eq!(a.counts.samples, n);
    assert_eq!(
        (a.counts.first_cycle, a.counts.last_cycle),
        (Some(1), Some(n))
    );
    // the reader keeps up: far from the 512-sample subscriber buffer
    assert_eq!(l.subscriber_buffer, 512);
    assert!(
        l.max_drain_batch < 256,
        "max drain batch {}",
        l.max_drain_batch
    );
    // the files: every cycle exactly once, in order, over the rotated parts (5 s each)
    assert!(parts.len() >= 3, "{} parts", parts.len());
    let (cycles, events) = logged_cycles(&parts);
    assert_eq!(cycles, (1..=n).collect::<Vec<_>>());
    assert!(events.is_empty(), "{events:?}");
    for p in &parts {
        assert!(p.with_extension("csv").exists());
    }
    assert_epoch_log_times(&parts, from, to);
    // the summary found the exercise: one flexion segment of two 1-s periods
    assert_eq!(a.segments.len(), 1, "{:?}", a.segments);
    let s = &a.segments[0];
    assert_eq!(s.name, "flexion");
    assert!(
        (s.period_s - 1.0).abs() < 0.01 && (s.duration_s - 2.0).abs() < 0.01,
        "{s:?}"
    );
    assert!((s.motors[0].metrics.max_error_deg - 0.1).abs() < 1e-6);
    assert!((s.motors[0].metrics.stable_deg - 0.1).abs() < 1e-6);
    assert_eq!(a.state_runs.len(), 2);
    assert!(stderr.contains("0 gap(s)"), "{stderr}");
    drop(daemon);
}

#[test]
fn a_slow_disk_loses_nothing_while_the_queue_holds() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = TestDomain::new("logslow");
    let tmp = tempfile::tempdir().unwrap();
    let daemon = Daemon::new(&domain);
    // at most ~450 samples/s written, 1000/s arriving: the backlog grows to ~1700 of 4000
    let mut logger = Logger::start(
        &domain,
        tmp.path(),
        &["--test-slow-writer-ms", "2", "--queue-samples", "4000"],
    );
    daemon.wait_for_logger(&mut logger);
    let n = 3_000;
    daemon.publish(n, 1000.0);
    std::thread::sleep(Duration::from_millis(100));
    let (summary, parts, stderr) = logger.stop(Duration::from_secs(30));
    let l = summary.logger.as_ref().unwrap();
    eprintln!(
        "slow writer: max queue depth {} of {}",
        l.max_queue_depth, l.queue_capacity
    );
    assert!(
        l.max_queue_depth > 1000,
        "the writer was not slow: depth {}",
        l.max_queue_depth
    );
    assert_eq!(
        (l.received, l.written, l.dropped_queue_full),
        (n, n, 0),
        "{stderr}"
    );
    assert_eq!(summary.analysis.counts.gaps, 0);
    let (cycles, _) = logged_cycles(&parts);
    assert_eq!(cycles, (1..=n).collect::<Vec<_>>());
}

#[test]
fn a_queue_overflow_is_reported_as_gaps() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = TestDomain::new("logovf");
    let tmp = tempfile::tempdir().unwrap();
    let daemon = Daemon::new(&domain);
    // ~190 samples/s written, a 300-sample queue: it overflows after ~0.4 s
    let mut logger = Logger::start(
        &domain,
        tmp.path(),
        &["--test-slow-writer-ms", "5", "--queue-samples", "300"],
    );
    daemon.wait_for_logger(&mut logger);
    let n = 2_000;
    daemon.publish(n, 1000.0);
    std::thread::sleep(Duration::from_millis(100));
    let (summary, parts, stderr) = logger.stop(Duration::from_secs(30));
    let l = summary.logger.as_ref().unwrap();
    let a = &summary.analysis;
    assert_eq!(l.received, n, "every sample reached the logger");
    assert!(
        l.dropped_queue_full > 500,
        "dropped {}",
        l.dropped_queue_full
    );
    assert_eq!(l.written + l.dropped_queue_full, n);
    assert!(a.counts.gaps > 0);
    assert_eq!(
        a.counts.missing, l.dropped_queue_full,
        "every dropped sample is in a gap"
    );
    let odd: Vec<_> = a
        .gaps
        .iter()
        .filter(|g| {
            g.cause != hiprehab_log::analysis::GapCause::QueueOverflow
                || g.dropped_by_logger != g.count
        })
        .take(3)
        .collect();
    assert!(odd.is_empty(), "{odd:?}");
    // on stderr, and in the MCAP as events
    assert!(
        stderr.contains("GAP cycles") && stderr.contains("queue_overflow"),
        "{stderr}"
    );
    assert!(
        stderr.contains(&format!("dropped {} (queue full)", l.dropped_queue_full)),
        "{stderr}"
    );
    let (cycles, events) = logged_cycles(&parts);
    assert_eq!(cycles.len() as u64, l.written);
    let gap_events: Vec<&LogEvent> = events.iter().filter(|e| e.kind == "gap").collect();
    assert_eq!(gap_events.len() as u64, a.counts.gaps);
    // written cycles and gap ranges tile 1..=n exactly
    let mut covered = vec![0u8; n as usize + 1];
    for c in &cycles {
        covered[*c as usize] += 1;
    }
    for g in &a.gaps {
        for c in g.first_missing..=g.last_missing {
            covered[c as usize] += 1;
        }
    }
    assert!(
        covered[1..].iter().all(|&k| k == 1),
        "written cycles and gaps must tile 1..={n}"
    );
    let md = std::fs::read_to_string(
        summary.files[0]
            .mcap
            .to_string_lossy()
            .replace("_000.mcap", ".summary.md"),
    )
    .unwrap();
    assert!(md.contains("## Gaps") && md.contains("queue_overflow"));
}

#[test]
fn three_times_the_control_rate_is_still_complete() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = TestDomain::new("logfast");
    let tmp = tempfile::tempdir().unwrap();
    let daemon = Daemon::new(&domain);
    let mut logger = Logger::start(&domain, tmp.path(), &[]);
    daemon.wait_for_logger(&mut logger);
    let n = 9_000;
    let rate = daemon.publish(n, 3000.0);
    std::thread::sleep(Duration::from_millis(200));
    let (summary, _, stderr) = logger.stop(Duration::from_secs(20));
    let l = summary.logger.as_ref().unwrap();
    eprintln!(
        "3 kHz: published at {rate:.0} Hz, received {}, max batch {}, max depth {}, writer capacity {:.0}/s",
        l.received, l.max_drain_batch, l.max_queue_depth, l.writer_capacity_hz
    );
    assert_eq!((l.received, l.written), (n, n), "{stderr}");
    assert_eq!(summary.analysis.counts.gaps, 0);
}

#[test]
fn stops_by_itself_after_duration_s() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = TestDomain::new("logdur");
    let tmp = tempfile::tempdir().unwrap();
    let daemon = Daemon::new(&domain);
    let mut logger = Logger::start(&domain, tmp.path(), &["--duration-s", "2"]);
    daemon.wait_for_logger(&mut logger);
    daemon.publish(500, 1000.0);
    let mut child = logger.child.take().unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "did not stop after --duration-s"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success());
    let json = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.to_string_lossy().ends_with(".summary.json"))
        .unwrap();
    assert!(
        json.file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with("test_"),
        "--name test"
    );
    let summary: Summary = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let l = summary.logger.unwrap();
    assert_eq!(l.stop_reason, "duration");
    assert_eq!((l.received, l.written), (500, 500));
}

/// Every summary of a directory, in the order of their recordings' names (= UTC start).
fn summaries(dir: &Path) -> Vec<(String, Summary)> {
    let mut v: Vec<(String, Summary)> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".summary.json"))
        .map(|p| {
            let stem = p
                .file_name()
                .unwrap()
                .to_string_lossy()
                .trim_end_matches(".summary.json")
                .to_owned();
            (
                stem,
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap(),
            )
        })
        .collect();
    v.sort_by(|a, b| {
        a.0.cmp(&b.0).then(
            a.1.analysis
                .counts
                .first_cycle
                .cmp(&b.1.analysis.counts.first_cycle),
        )
    });
    v.sort_by_key(|(_, s)| s.analysis.counts.first_cycle);
    v
}

fn stop_child(logger: &mut Logger) -> String {
    let mut child = logger.child.take().unwrap();
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the logger did not stop"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let stderr = std::fs::read_to_string(&logger.stderr).unwrap();
    assert!(
        status.success(),
        "hiprehab-logger failed: {status}\n{stderr}"
    );
    stderr
}

/// Publishes cycles `first..=last` at 1 kHz in `state`.
fn publish_state(daemon: &Daemon, first: u64, last: u64, state: State) {
    let period = Duration::from_millis(1);
    let mut due = Instant::now();
    let mut t = Telemetry::default();
    for cycle in first..=last {
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        } else if now - due > 5 * period {
            due = now;
        }
        due += period;
        fill(&mut t, cycle, 1000.0);
        t.state = state.as_u8();
        daemon
            .publisher
            .loan_uninit()
            .unwrap()
            .write_payload(t)
            .send()
            .unwrap();
        daemon.notifier.notify().unwrap();
    }
}

fn write_config(dir: &Path, logger_section: &str) -> PathBuf {
    let shipped = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/hiprehab.toml"
    ))
    .unwrap();
    let cut = shipped
        .find("[logger]")
        .expect("the shipped config has [logger]");
    let path = dir.join("hiprehab.toml");
    std::fs::write(
        &path,
        format!("{}[logger]\n{logger_section}", &shipped[..cut]),
    )
    .unwrap();
    path
}

/// Idle 1.5 s, a session of 2 s Enabled with the planner `hiprehab-planner:test-session` in the
/// domain, idle again: three recordings, the session's named after the planner and holding
/// every cycle from its first Enabled one to session_end_s after the last, the idle ones at
/// 10 samples/s plus every state change.
#[test]
fn a_session_is_its_own_recording_and_idle_time_is_decimated() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = TestDomain::new("logses");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rec");
    let cfg = write_config(
        tmp.path(),
        "record = \"sessions\"\nidle_rate_hz = 10.0\nsession_end_s = 0.5\n",
    );
    let daemon = Daemon::new(&domain);
    let _planner = domain.node("hiprehab-planner:test-session");
    let mut logger = Logger::start_with(
        &domain,
        &out,
        &tmp.path().join("stderr"),
        &["--config", cfg.to_str().unwrap()],
    );
    daemon.wait_for_logger(&mut logger);
    publish_state(&daemon, 1, 1500, State::Disabled);
    publish_state(&daemon, 1501, 3500, State::Enabled);
    publish_state(&daemon, 3501, 5500, State::Disabled);
    std::thread::sleep(Duration::from_millis(200));
    let stderr = stop_child(&mut logger);
    let recs = summaries(&out);
    let names: Vec<&str> = recs.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(recs.len(), 3, "{names:?}\n{stderr}");
    let stamp = |n: &str| {
        n.len() > 21
            && n.as_bytes()[10] == b'T'
            && n[..4].parse::<u32>().unwrap() >= 2026
            && n.as_bytes()[20] == b'_'
    };
    assert!(names.iter().all(|n| stamp(n)), "{names:?}");
    assert!(
        names[0].ends_with("_idle")
            && names[1].ends_with("_test-session")
            && names[2].ends_with("_idle"),
        "{names:?}"
    );
    // the session: every cycle from the first Enabled one through session_end_s after the last
    let (_, session) = &recs[1];
    let l = session.logger.as_ref().unwrap();
    assert_eq!(l.recording, "session test-session");
    let (cycles, _) = logged_cycles(&session_parts(&session.files[0].mcap));
    assert_eq!(cycles.first(), Some(&1501));
    let last = *cycles.last().unwrap();
    assert!(
        (3700..=4100).contains(&last),
        "the session ended at cycle {last}, 0.5 s after 3500 expected"
    );
    assert_eq!(cycles, (1501..=last).collect::<Vec<_>>());
    assert_eq!(
        (l.written, l.skipped_idle, l.dropped_write_failed),
        (cycles.len() as u64, 0, 0)
    );
    // idle: 10/s plus the state changes, all counted
    for (name, s) in [&recs[0], &recs[2]] {
        let l = s.logger.as_ref().unwrap();
        let (cycles, _) = logged_cycles(&session_parts(&s.files[0].mcap));
        let span_s = s.analysis.counts.duration_s;
        assert_eq!(l.written, cycles.len() as u64, "{name}");
        assert!(
            (cycles.len() as f64) <= 10.0 * span_s + 3.0
                && cycles.len() as f64 >= 10.0 * span_s - 3.0,
            "{name}: {} idle samples over {span_s} s",
            cycles.len()
        );
        assert_eq!(l.written + l.skipped_idle, l.received, "{name}");
        // the analysis saw every received sample
        assert_eq!(s.analysis.counts.samples, l.received, "{name}");
    }
    assert_eq!(
        recs.iter()
            .map(|(_, s)| s.logger.as_ref().unwrap().received)
            .sum::<u64>(),
        5500,
        "{stderr}"
    );
}

/// The recordings on a 1 MB tmpfs; the test fills it up: the logger counts what it cannot
/// write, keeps running, says so on stderr, and resumes when the space comes back. Every
/// cycle is either in the files or in a reported stretch of failed writes.
#[test]
fn a_full_disk_is_counted_reported_and_survived() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    assert_eq!(
        unsafe { libc::geteuid() },
        0,
        "this test mounts a tmpfs: run it as root (CI does)"
    );
    let domain = TestDomain::new("logfull");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("small");
    std::fs::create_dir_all(&out).unwrap();
    let mount = Command::new("mount")
        .args([
            "-t",
            "tmpfs",
            "-o",
            "size=1m",
            "hiprehab-test",
            out.to_str().unwrap(),
        ])
        .status()
        .unwrap();
    assert!(mount.success(), "mount tmpfs");
    struct Unmount(PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(&self.0).status();
        }
    }
    let _unmount = Unmount(out.clone());
    let daemon = Daemon::new(&domain);
    let mut logger = Logger::start_with(
        &domain,
        &out,
        &tmp.path().join("stderr"),
        &["--continuous", "--rotate-mb", "0.2"],
    );
    daemon.wait_for_logger(&mut logger);
    publish_state(&daemon, 1, 2000, State::Enabled);
    // fill the file system
    let filler = out.join("filler");
    {
        use std::io::Write as _;
        let mut f = File::create(&filler).unwrap();
        let block = vec![0x5au8; 4096];
        while f.write_all(&block).and_then(|_| f.sync_all()).is_ok() {}
    }
    publish_state(&daemon, 2001, 5000, State::Enabled);
    let full = std::fs::read_to_string(tmp.path().join("stderr")).unwrap();
    assert!(
        full.contains("WRITE FAILED") && full.contains("No space left on device"),
        "{full}"
    );
    assert!(
        logger.child.as_mut().unwrap().try_wait().unwrap().is_none(),
        "the logger exited on a full disk"
    );
    std::fs::remove_file(&filler).unwrap();
    publish_state(&daemon, 5001, 7000, State::Enabled);
    std::thread::sleep(Duration::from_millis(200));
    let stderr = stop_child(&mut logger);
    assert!(stderr.contains("writing resumed"), "{stderr}");
    let recs = summaries(&out);
    assert_eq!(recs.len(), 1, "{stderr}");
    let s = &recs[0].1;
    let l = s.logger.as_ref().unwrap();
    assert_eq!(l.received, 7000, "{stderr}");
    assert!(l.dropped_write_failed > 1000, "{l:?}");
    assert_eq!(l.written + l.dropped_write_failed, 7000, "{l:?}");
    assert!(
        !l.write_failures.is_empty() && l.write_failures.iter().any(|f| f.resumed),
        "{:?}",
        l.write_failures
    );
    // every cycle is in the files or in a reported failure; the files hold at least `written`
    let (cycles, events) = logged_cycles(&session_parts(&s.files[0].mcap));
    assert!(
        cycles.len() as u64 >= l.written,
        "{} in the files, {} counted written",
        cycles.len(),
        l.written
    );
    let reported = |c: u64| {
        l.write_failures
            .iter()
            .any(|f| (f.first_cycle..=f.last_cycle).contains(&c))
    };
    let mut have = vec![false; 7001];
    for c in &cycles {
        have[*c as usize] = true;
    }
    let silent: Vec<u64> = (1..=7000)
        .filter(|&c| !have[c as usize] && !reported(c))
        .take(5)
        .collect();
    assert!(
        silent.is_empty(),
        "cycles lost without a report: {silent:?} {:?}",
        l.write_failures
    );
    assert!(
        cycles.iter().any(|&c| c > 5500),
        "nothing written after the space came back"
    );
    assert!(
        events
            .iter()
            .any(|e| e.cause.as_deref() == Some("write_failed")),
        "{events:?}"
    );
}
