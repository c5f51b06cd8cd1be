//! The real `hiprehab-logger` binary against telemetry published from the test in an isolated
//! iceoryx2 domain (`TestDomain`), paced at 1 kHz with the daemon's QoS and the telemetry event:
//!
//! * completeness: 12 000 cycles (12 s) → the MCAP holds every cycle, no gap;
//! * a slow disk (`--test-slow-writer-ms`) loses nothing while the queue holds;
//! * a queue overflow is detected, attributed and reported as gaps, never silent;
//! * headroom: 3 kHz (three times the control rate) is still recorded completely.
//!
//! The tests run one at a time (a lock): each paces a 1 kHz publisher on the 2 shared cores.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use hiprehab_log::mcap_io::{read_mcap_samples, session_parts, LogEvent};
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
    fn start(domain: &TestDomain, out_dir: &Path, extra: &[&str]) -> Logger {
        let stderr = out_dir.join("logger.stderr");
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
        Logger { child: Some(child), out_dir: out_dir.to_owned(), stderr }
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
        assert!(status.success(), "hiprehab-logger failed: {status}\n{stderr}");
        let json = std::fs::read_dir(&self.out_dir)
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .find(|p| p.to_string_lossy().ends_with(".summary.json"))
            .expect("summary json");
        let summary: Summary = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let md = json.to_string_lossy().replace(".summary.json", ".summary.md");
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
        Daemon { _node: node, service, event, publisher, notifier }
    }

    fn wait_for_logger(&self, logger: &mut Logger) {
        let t0 = Instant::now();
        while self.service.dynamic_config().number_of_subscribers() < 1 || self.event.dynamic_config().number_of_listeners() < 1 {
            if let Some(s) = logger.child.as_mut().unwrap().try_wait().unwrap() {
                panic!("logger exited early: {s}\n{}", std::fs::read_to_string(&logger.stderr).unwrap_or_default());
            }
            assert!(t0.elapsed() < Duration::from_secs(20), "the logger did not subscribe");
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
            self.publisher.loan_uninit().unwrap().write_payload(t).send().unwrap();
            self.notifier.notify().unwrap();
        }
        n as f64 / start.elapsed().as_secs_f64()
    }
}

/// Telemetry of cycle `c`: Enabled from cycle 1001 on, with a 20°·sin(2πt) flexion reference
/// (t = cycle time) for two periods starting at cycle 2001, a constant 0.1° error.
fn fill(t: &mut Telemetry, c: u64, rate_hz: f64) {
    t.cycle = c;
    t.timestamp_ns = hiprehab_shm::monotonic_now_ns();
    t.counters.cycles = c;
    t.state = if c > 1000 { State::Enabled.as_u8() } else { State::Disabled.as_u8() };
    t.wake_latency_ns = 5_000 + c % 7_000;
    t.compute_ns = 3_000 + c % 2_000;
    t.round_trip_ns = 50_000 + c % 30_000;
    let tm = (c as f64 - 2001.0) / rate_hz;
    let alpha = if (0.0..=2.0).contains(&tm) { 20f64.to_radians() * (2.0 * std::f64::consts::PI * tm).sin() } else { 0.0 };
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

#[test]
fn every_cycle_of_12000_at_1khz_is_logged() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = TestDomain::new("logall");
    let tmp = tempfile::tempdir().unwrap();
    let daemon = Daemon::new(&domain);
    let mut logger = Logger::start(&domain, tmp.path(), &["--csv", "--rotate-s", "5"]);
    daemon.wait_for_logger(&mut logger);
    let n = 12_000;
    let rate = daemon.publish(n, 1000.0);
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
    assert_eq!((a.counts.first_cycle, a.counts.last_cycle), (Some(1), Some(n)));
    // the reader keeps up: far from the 512-sample subscriber buffer
    assert_eq!(l.subscriber_buffer, 512);
    assert!(l.max_drain_batch < 256, "max drain batch {}", l.max_drain_batch);
    // the files: every cycle exactly once, in order, over the rotated parts (5 s each)
    assert!(parts.len() >= 3, "{} parts", parts.len());
    let (cycles, events) = logged_cycles(&parts);
    assert_eq!(cycles, (1..=n).collect::<Vec<_>>());
    assert!(events.is_empty(), "{events:?}");
    for p in &parts {
        assert!(p.with_extension("csv").exists());
    }
    // the summary found the exercise: one flexion segment of two 1-s periods
    assert_eq!(a.segments.len(), 1, "{:?}", a.segments);
    let s = &a.segments[0];
    assert_eq!(s.name, "flexion");
    assert!((s.period_s - 1.0).abs() < 0.01 && (s.duration_s - 2.0).abs() < 0.01, "{s:?}");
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
    let mut logger = Logger::start(&domain, tmp.path(), &["--test-slow-writer-ms", "2", "--queue-samples", "4000"]);
    daemon.wait_for_logger(&mut logger);
    let n = 3_000;
    daemon.publish(n, 1000.0);
    std::thread::sleep(Duration::from_millis(100));
    let (summary, parts, stderr) = logger.stop(Duration::from_secs(30));
    let l = summary.logger.as_ref().unwrap();
    eprintln!("slow writer: max queue depth {} of {}", l.max_queue_depth, l.queue_capacity);
    assert!(l.max_queue_depth > 1000, "the writer was not slow: depth {}", l.max_queue_depth);
    assert_eq!((l.received, l.written, l.dropped_queue_full), (n, n, 0), "{stderr}");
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
    let mut logger = Logger::start(&domain, tmp.path(), &["--test-slow-writer-ms", "5", "--queue-samples", "300"]);
    daemon.wait_for_logger(&mut logger);
    let n = 2_000;
    daemon.publish(n, 1000.0);
    std::thread::sleep(Duration::from_millis(100));
    let (summary, parts, stderr) = logger.stop(Duration::from_secs(30));
    let l = summary.logger.as_ref().unwrap();
    let a = &summary.analysis;
    assert_eq!(l.received, n, "every sample reached the logger");
    assert!(l.dropped_queue_full > 500, "dropped {}", l.dropped_queue_full);
    assert_eq!(l.written + l.dropped_queue_full, n);
    assert!(a.counts.gaps > 0);
    assert_eq!(a.counts.missing, l.dropped_queue_full, "every dropped sample is in a gap");
    let odd: Vec<_> = a.gaps.iter().filter(|g| g.cause != hiprehab_log::analysis::GapCause::QueueOverflow || g.dropped_by_logger != g.count).take(3).collect();
    assert!(odd.is_empty(), "{odd:?}");
    // on stderr, and in the MCAP as events
    assert!(stderr.contains("GAP cycles") && stderr.contains("queue_overflow"), "{stderr}");
    assert!(stderr.contains(&format!("dropped {} (queue full)", l.dropped_queue_full)), "{stderr}");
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
    assert!(covered[1..].iter().all(|&k| k == 1), "written cycles and gaps must tile 1..={n}");
    let md = std::fs::read_to_string(summary.files[0].mcap.to_string_lossy().replace("_000.mcap", ".summary.md")).unwrap();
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
        assert!(t0.elapsed() < Duration::from_secs(10), "did not stop after --duration-s");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success());
    let json = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.to_string_lossy().ends_with(".summary.json"))
        .unwrap();
    assert!(json.file_name().unwrap().to_string_lossy().starts_with("test_"), "--name test");
    let summary: Summary = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let l = summary.logger.unwrap();
    assert_eq!(l.stop_reason, "duration");
    assert_eq!((l.received, l.written), (500, 500));
}
