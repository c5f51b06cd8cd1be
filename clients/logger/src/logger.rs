//! The `hiprehab-logger` process: iceoryx2 → reader thread → queue → writer thread → files.
//!
//! * **Reader thread** (its own iceoryx2 node): waits on `hiprehab/telemetry_event` with a
//!   timeout ([`READER_WAIT`]), then drains the Telemetry subscriber (the service's full
//!   512-sample buffer, 0.5 s at 1 kHz) completely and moves every sample into a bounded
//!   in-memory queue. It does nothing else, so it keeps up with the daemon whatever the disk
//!   does; the daemon's publisher is never blocked (DiscardData/safe overflow). If the queue is
//!   full (the disk stalled for longer than the queue holds: 60 s by default), the reader drops
//!   the sample and records its cycle, so the gap is attributed to `queue_overflow`.
//! * **Writer thread**: takes samples from the queue, runs the streaming [`Analyzer`] (which finds
//!   gaps by the cycle counter), writes the MCAP (and CSV) parts and logs each gap as an event.
//! * **Stop** on SIGINT/SIGTERM (the binary's `ctrlc` handler sets the stop flag) or after
//!   `--duration-s`: the reader drains once more and closes the queue, the writer drains the
//!   queue completely, finishes the files (MCAP summary, fsync) and the summary is written.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use hdrhistogram::Histogram;
use hiprehab_shm::iceoryx2::port::listener::ListenerWaitError;
use hiprehab_shm::iceoryx2::prelude::{ipc, SignalHandlingMode};
use hiprehab_shm::{config_from_env, create_node, qos, Telemetry, LEG_MASK_LEFT, LEG_MASK_RIGHT};

use crate::analysis::{default_u_max_v, parse_marks, Analyzer, AnalyzerConfig, ExerciseMark};
use crate::mcap_io::{clock_pair, utc_rfc3339, utc_stamp, LogEvent, LogOptions, LogWriter, PartInfo};
use crate::summary::{LoggerStats, Summary};

/// Gaps printed on stderr as they happen (all are in the summary and the MCAP events).
const MAX_GAP_LINES: usize = 20;

/// Longest wait of the reader for a telemetry event before it drains anyway.
pub const READER_WAIT: Duration = Duration::from_millis(20);

/// Command-line options of `hiprehab-logger`.
#[derive(Debug, Clone, clap::Args)]
pub struct LoggerArgs {
    /// hiprehab configuration (robot.period_s and robot.legs are used).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Directory of the log files.
    #[arg(long, value_name = "DIR", default_value = "out/logs")]
    pub out_dir: PathBuf,
    /// File name prefix: files are `<out-dir>/<name>_<UTC start>_NNN.mcap`.
    #[arg(long = "name", value_name = "PREFIX", default_value = "hiprehab")]
    pub name: String,
    /// Also write CSV (`<session>_NNN.csv`; angles in degrees).
    #[arg(long)]
    pub csv: bool,
    /// Start a new part when a file reaches this size, MB (10^6 bytes).
    #[arg(long, value_name = "MB")]
    pub rotate_mb: Option<f64>,
    /// Start a new part after this many seconds of samples.
    #[arg(long, value_name = "S")]
    pub rotate_s: Option<f64>,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration_s: Option<f64>,
    /// Exercise intervals for the summary instead of the automatic motion segments: lines
    /// `name,start_s,end_s` (seconds since the first logged sample).
    #[arg(long, value_name = "FILE")]
    pub exercise_marks: Option<PathBuf>,
    /// In-memory queue between the reader and the writer, seconds of samples at the control
    /// rate (how long the disk may stall without losing anything).
    #[arg(long, value_name = "S", default_value_t = 60.0)]
    pub queue_s: f64,
    /// Queue capacity in samples (overrides --queue-s).
    #[arg(long, value_name = "N")]
    pub queue_samples: Option<usize>,
    /// Uncompressed MCAP chunks (default: zstd).
    #[arg(long)]
    pub no_compression: bool,
    /// No progress on stderr (gaps and the final report are still printed).
    #[arg(long)]
    pub quiet: bool,
    /// Test only: the writer sleeps this long after each sample (a slow or stalled disk).
    #[arg(long, value_name = "MS", hide = true)]
    pub test_slow_writer_ms: Option<f64>,
}

impl LoggerArgs {
    /// The defaults, writing to `out_dir`.
    pub fn new(out_dir: impl Into<PathBuf>) -> Self {
        LoggerArgs {
            config: None,
            out_dir: out_dir.into(),
            name: "hiprehab".into(),
            csv: false,
            rotate_mb: None,
            rotate_s: None,
            duration_s: None,
            exercise_marks: None,
            queue_s: 60.0,
            queue_samples: None,
            no_compression: false,
            quiet: false,
            test_slow_writer_ms: None,
        }
    }
}

/// What the logger uses of the hiprehab configuration file.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotConfig {
    /// `robot.period_s`.
    pub period_s: f64,
    /// `robot.legs` as a leg mask.
    pub leg_mask: Option<u8>,
    /// `controller.u_max_v` (the controller's default when absent), V: the rail of the
    /// saturation figure.
    pub u_max_v: f64,
}

/// Reads `robot.period_s`, `robot.legs` and `controller.u_max_v` from a hiprehab TOML file (other sections are the
/// other processes' business and are not checked here). The hiprehab configuration has no
/// `[logger]` section (the core's `Config` refuses unknown keys): the logger's settings are its
/// command-line options.
pub fn read_robot_config(path: &Path) -> Result<RobotConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: toml::Value = toml::from_str(&text).with_context(|| format!("{} is not valid TOML", path.display()))?;
    let robot = v.get("robot");
    let period_s = robot
        .and_then(|r| r.get("period_s"))
        .map(|p| p.as_float().ok_or_else(|| anyhow!("robot.period_s must be a number")))
        .transpose()?
        .unwrap_or(0.001);
    if !(period_s > 0.0 && period_s < 1.0) {
        bail!("robot.period_s = {period_s} is out of range");
    }
    let leg_mask = match robot.and_then(|r| r.get("legs")) {
        None => None,
        Some(l) => {
            let mut mask = 0u8;
            for leg in l.as_array().ok_or_else(|| anyhow!("robot.legs must be an array"))? {
                mask |= match leg.as_str() {
                    Some("right") => LEG_MASK_RIGHT,
                    Some("left") => LEG_MASK_LEFT,
                    other => bail!("robot.legs: unknown leg {other:?}"),
                };
            }
            Some(mask)
        }
    };
    let u_max_v = v
        .get("controller")
        .and_then(|c| c.get("u_max_v"))
        .map(|u| u.as_float().ok_or_else(|| anyhow!("controller.u_max_v must be a number")))
        .transpose()?
        .unwrap_or_else(default_u_max_v);
    if !(u_max_v > 0.0 && u_max_v.is_finite()) {
        bail!("controller.u_max_v = {u_max_v} is out of range");
    }
    Ok(RobotConfig { period_s, leg_mask, u_max_v })
}

#[derive(Debug, Default)]
struct ReaderStats {
    received: u64,
    dropped: u64,
    wakeups: u64,
    max_batch: usize,
    max_depth: usize,
    last_cycle: Option<u64>,
}

struct Shared {
    /// Cycle ranges the reader dropped (queue full), in order.
    drops: Mutex<Vec<(u64, u64)>>,
    depth: AtomicUsize,
    stop_reader: AtomicBool,
    /// The writer hit an I/O error (disk full, …): stop.
    writer_failed: AtomicBool,
}

fn reader_thread(
    tx: SyncSender<Telemetry>,
    shared: Arc<Shared>,
    ready: std::sync::mpsc::Sender<Result<usize>>,
) -> Result<ReaderStats> {
    let setup = || -> Result<_> {
        let config = config_from_env()?;
        let node = create_node::<ipc::Service>("hiprehab_logger", &config, SignalHandlingMode::Disabled)?;
        let service = qos::open_telemetry_service(&node)?;
        let subscriber = qos::subscriber(&service, None)?;
        let event = qos::open_telemetry_event(&node)?;
        let listener = qos::listener(&event)?;
        Ok((node, service, subscriber, event, listener))
    };
    let (_node, _service, subscriber, _event, listener) = match setup() {
        Ok(x) => {
            let _ = ready.send(Ok(x.2.buffer_size()));
            x
        }
        Err(e) => {
            let _ = ready.send(Err(anyhow!("{e:#}")));
            return Err(e);
        }
    };
    let mut st = ReaderStats::default();
    let drain = |st: &mut ReaderStats| -> Result<()> {
        let mut batch = 0usize;
        while let Some(sample) = subscriber.receive().map_err(|e| anyhow!("receiving telemetry: {e:?}"))? {
            let t: Telemetry = *sample.payload();
            drop(sample);
            batch += 1;
            st.received += 1;
            st.last_cycle = Some(t.cycle);
            // count before sending, so the writer's decrement never comes first
            let d = shared.depth.fetch_add(1, Ordering::Relaxed) + 1;
            match tx.try_send(t) {
                Ok(()) => st.max_depth = st.max_depth.max(d),
                Err(TrySendError::Full(t)) => {
                    shared.depth.fetch_sub(1, Ordering::Relaxed);
                    st.dropped += 1;
                    let mut drops = shared.drops.lock().expect("drops lock");
                    match drops.last_mut() {
                        Some((_, last)) if *last + 1 == t.cycle => *last = t.cycle,
                        _ => drops.push((t.cycle, t.cycle)),
                    }
                }
                Err(TrySendError::Disconnected(_)) => bail!("the writer thread has stopped"),
            }
        }
        st.max_batch = st.max_batch.max(batch);
        Ok(())
    };
    while !shared.stop_reader.load(Ordering::Relaxed) {
        match listener.timed_wait(|_| {}, READER_WAIT) {
            // SIGINT/SIGTERM delivered to this thread: not an error, the stop flag follows
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => bail!("waiting for the telemetry event: {e:?}"),
        }
        st.wakeups += 1;
        drain(&mut st)?;
    }
    drain(&mut st)?;
    Ok(st)
}

struct WriterOut {
    analyzer_result: (crate::analysis::Analysis, [Histogram<u64>; 3]),
    parts: Vec<PartInfo>,
    written: u64,
    write_ns: Histogram<u64>,
    error: Option<anyhow::Error>,
}

fn writer_thread(
    rx: Receiver<Telemetry>,
    mut writer: LogWriter,
    mut analyzer: Analyzer,
    shared: Arc<Shared>,
    slow: Option<Duration>,
    reader_last: Arc<Mutex<Option<u64>>>,
) -> WriterOut {
    let mut written = 0u64;
    let mut write_ns = Histogram::<u64>::new(3).expect("histogram");
    let mut last_cycle: Option<u64> = None;
    let mut synced_drops = 0usize;
    let mut error = None;
    let mut gaps_seen = 0usize;
    let sync_drops = |analyzer: &mut Analyzer, synced: &mut usize| {
        let drops = shared.drops.lock().expect("drops lock");
        // a range may still be growing: re-note the last one (note_dropped merges)
        let from = synced.saturating_sub(1);
        for &(a, b) in &drops[from..] {
            analyzer.note_dropped(a, b);
        }
        *synced = drops.len();
    };
    for t in rx.iter() {
        shared.depth.fetch_sub(1, Ordering::Relaxed);
        if let Some(e) = &error {
            if !shared.writer_failed.swap(true, Ordering::Relaxed) {
                eprintln!("hiprehab-logger: writing failed: {e:#}");
            }
            continue; // keep draining so the reader never blocks; nothing more is written
        }
        let started = Instant::now();
        if last_cycle.is_some_and(|c| t.cycle != c + 1) {
            sync_drops(&mut analyzer, &mut synced_drops);
        }
        if let Some(gap) = analyzer.push(&t) {
            gaps_seen += 1;
            if gaps_seen <= MAX_GAP_LINES {
                eprintln!(
                    "hiprehab-logger: GAP cycles {}..={} ({} missing, {})",
                    gap.first_missing,
                    gap.last_missing,
                    gap.count,
                    gap.cause.as_str()
                );
            } else if gaps_seen == MAX_GAP_LINES + 1 {
                eprintln!("hiprehab-logger: more gaps: counted in the summary and logged in the MCAP events");
            }
            let ev = LogEvent {
                kind: "gap".into(),
                first_cycle: gap.first_missing,
                last_cycle: Some(gap.last_missing),
                count: Some(gap.count),
                cause: Some(gap.cause.as_str().into()),
                timestamp_ns: t.timestamp_ns,
            };
            if let Err(e) = writer.write_event(&ev) {
                error = Some(e);
                continue;
            }
        } else if last_cycle.is_some_and(|c| t.cycle < c) {
            let ev = LogEvent {
                kind: "restart".into(),
                first_cycle: t.cycle,
                last_cycle: None,
                count: None,
                cause: None,
                timestamp_ns: t.timestamp_ns,
            };
            if let Err(e) = writer.write_event(&ev) {
                error = Some(e);
                continue;
            }
        }
        last_cycle = Some(t.cycle);
        if let Err(e) = writer.write(&t) {
            error = Some(e);
            continue;
        }
        written += 1;
        let _ = write_ns.record(started.elapsed().as_nanos() as u64);
        if let Some(d) = slow {
            std::thread::sleep(d);
        }
    }
    // trailing drops: cycles dropped after the last sample that was written
    sync_drops(&mut analyzer, &mut synced_drops);
    let trailing = {
        let drops = shared.drops.lock().expect("drops lock");
        let lw = last_cycle.unwrap_or(0);
        let after: Vec<(u64, u64)> = drops.iter().copied().filter(|(a, _)| *a > lw).collect();
        match (after.first(), after.last()) {
            (Some(f), Some(l)) => Some((f.0, l.1)),
            _ => {
                // the reader received samples after the last written one (only if writing failed)
                let rl = *reader_last.lock().expect("lock");
                rl.filter(|r| *r > lw && error.is_some()).map(|r| (lw + 1, r))
            }
        }
    };
    if let Some((a, b)) = trailing {
        eprintln!("hiprehab-logger: GAP cycles {a}..={b} ({} missing) at the end of the log", b - a + 1);
        let _ = writer.write_event(&LogEvent {
            kind: "gap".into(),
            first_cycle: a,
            last_cycle: Some(b),
            count: Some(b - a + 1),
            cause: Some("queue_overflow".into()),
            timestamp_ns: hiprehab_shm::monotonic_now_ns(),
        });
    }
    let analyzer_result = analyzer.finish(trailing);
    let parts = match writer.finish() {
        Ok(p) => p,
        Err(e) => {
            error.get_or_insert(e);
            Vec::new()
        }
    };
    WriterOut { analyzer_result, parts, written, write_ns, error }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_owned()).unwrap_or_default()
}

/// Result of [`run`].
#[derive(Debug)]
pub struct RunResult {
    /// The summary (also written to `summary_md` / `summary_json`).
    pub summary: Summary,
    /// Markdown summary file.
    pub summary_md: PathBuf,
    /// JSON summary file.
    pub summary_json: PathBuf,
}

/// Runs the logger until `stop` is set (by the binary's signal handler) or `--duration-s`
/// passes; writes the files and the summary and returns it.
pub fn run(args: &LoggerArgs, stop: Arc<AtomicBool>) -> Result<RunResult> {
    let (robot, config_path) = match &args.config {
        Some(p) => (read_robot_config(p)?, Some(p.display().to_string())),
        None => (RobotConfig { period_s: 0.001, leg_mask: None, u_max_v: default_u_max_v() }, None),
    };
    let marks: Vec<ExerciseMark> = match &args.exercise_marks {
        Some(p) => parse_marks(&std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?)?,
        None => Vec::new(),
    };
    let rate_hz = 1.0 / robot.period_s;
    let capacity = args.queue_samples.unwrap_or((args.queue_s * rate_hz).ceil() as usize).max(16);

    let (unix_ns, mono_ns) = clock_pair();
    let started_utc = utc_rfc3339(unix_ns);
    let mut opts = LogOptions::new(&args.out_dir);
    opts.prefix = args.name.clone();
    opts.csv = args.csv;
    opts.compress = !args.no_compression;
    opts.rotate_bytes = args.rotate_mb.map(|mb| (mb * 1e6) as u64);
    opts.rotate_ns = args.rotate_s.map(|s| (s * 1e9) as u64);
    opts.metadata.insert("session_started_utc".into(), started_utc.clone());
    opts.metadata.insert("session_started_unix_ns".into(), unix_ns.to_string());
    opts.metadata.insert("session_started_monotonic_ns".into(), mono_ns.to_string());
    opts.metadata.insert("period_s".into(), robot.period_s.to_string());
    opts.metadata.insert("u_max_v".into(), robot.u_max_v.to_string());
    opts.metadata.insert("host".into(), hostname());
    if let Some(c) = &config_path {
        opts.metadata.insert("config".into(), c.clone());
    }
    if let Some(m) = robot.leg_mask {
        opts.metadata.insert("config_leg_mask".into(), m.to_string());
    }
    let writer = LogWriter::create(opts, &utc_stamp((unix_ns / 1_000_000_000) as u64))?;
    let session = writer.session().to_owned();
    let summary_md = writer.summary_path("md");
    let summary_json = writer.summary_path("json");

    let acfg = AnalyzerConfig { period_s: robot.period_s, u_max_v: robot.u_max_v, ..Default::default() };
    let analyzer = Analyzer::new(acfg, marks);
    let shared = Arc::new(Shared {
        drops: Mutex::new(Vec::new()),
        depth: AtomicUsize::new(0),
        stop_reader: AtomicBool::new(false),
        writer_failed: AtomicBool::new(false),
    });
    let (tx, rx) = sync_channel::<Telemetry>(capacity);
    let reader_last = Arc::new(Mutex::new(None::<u64>));

    let slow = args.test_slow_writer_ms.map(|ms| Duration::from_secs_f64(ms / 1000.0));
    let wshared = shared.clone();
    let wlast = reader_last.clone();
    let writer_handle = std::thread::Builder::new()
        .name("hiprehab-log-writer".into())
        .spawn(move || writer_thread(rx, writer, analyzer, wshared, slow, wlast))?;
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let rshared = shared.clone();
    let reader_handle = std::thread::Builder::new()
        .name("hiprehab-log-reader".into())
        .spawn(move || reader_thread(tx, rshared, ready_tx))?;
    let subscriber_buffer = match ready_rx.recv() {
        Ok(Ok(n)) => n,
        Ok(Err(e)) => {
            let _ = reader_handle.join();
            let _ = writer_handle.join();
            return Err(e.context("subscribing to the telemetry"));
        }
        Err(_) => bail!("the reader thread died during set-up"),
    };
    if !args.quiet {
        eprintln!(
            "hiprehab-logger: subscribed to {} (buffer {subscriber_buffer}), recording to {}_NNN.mcap{}, queue {capacity} samples ({:.1} s)",
            hiprehab_shm::SERVICE_TELEMETRY,
            session.display(),
            if args.csv { " + .csv" } else { "" },
            capacity as f64 / rate_hz
        );
    }
    let t_start = Instant::now();
    let deadline = args.duration_s.map(|s| t_start + Duration::from_secs_f64(s.max(0.0)));
    let stop_reason = loop {
        if stop.load(Ordering::Relaxed) {
            break "signal".to_owned();
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            break "duration".to_owned();
        }
        if reader_handle.is_finished() {
            break "reader stopped".to_owned();
        }
        if shared.writer_failed.load(Ordering::Relaxed) {
            break "writer failed".to_owned();
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    shared.stop_reader.store(true, Ordering::Relaxed);
    let reader = reader_handle.join().map_err(|_| anyhow!("the reader thread panicked"))?;
    let (reader_stats, reader_error) = match reader {
        Ok(s) => (s, None),
        Err(e) => (ReaderStats::default(), Some(e)),
    };
    *reader_last.lock().expect("lock") = reader_stats.last_cycle;
    if !args.quiet && shared.depth.load(Ordering::Relaxed) > 1000 {
        eprintln!("hiprehab-logger: writing the {} queued samples …", shared.depth.load(Ordering::Relaxed));
    }
    let w = writer_handle.join().map_err(|_| anyhow!("the writer thread panicked"))?;
    let (unix_end, _) = clock_pair();
    let mean_us = w.write_ns.mean() / 1000.0;
    let stats = LoggerStats {
        version: env!("CARGO_PKG_VERSION").into(),
        started_utc,
        stopped_utc: utc_rfc3339(unix_end),
        wall_s: t_start.elapsed().as_secs_f64(),
        stop_reason: match (&reader_error, &w.error) {
            (Some(e), _) | (None, Some(e)) => format!("error: {e:#}"),
            _ => stop_reason,
        },
        received: reader_stats.received,
        written: w.written,
        dropped_queue_full: reader_stats.dropped,
        queue_capacity: capacity,
        max_queue_depth: reader_stats.max_depth,
        subscriber_buffer,
        reader_wakeups: reader_stats.wakeups,
        max_drain_batch: reader_stats.max_batch,
        write_us_mean: mean_us,
        write_us_p99: w.write_ns.value_at_quantile(0.99) as f64 / 1000.0,
        write_us_max: w.write_ns.max() as f64 / 1000.0,
        writer_capacity_hz: if mean_us > 0.0 { 1e6 / mean_us } else { 0.0 },
    };
    let summary = Summary { logger: Some(stats), files: w.parts, analysis: w.analyzer_result.0 };
    let title = format!("hiprehab log {}", session.file_name().unwrap_or_default().to_string_lossy());
    summary.write(&summary_md, &summary_json, &title)?;
    eprint!("{}", summary.gap_report());
    if !args.quiet {
        eprintln!("hiprehab-logger: summary {}", summary_md.display());
    }
    if let Some(e) = reader_error {
        return Err(e.context("telemetry reader"));
    }
    if let Some(e) = w.error {
        return Err(e.context("log writer"));
    }
    Ok(RunResult { summary, summary_md, summary_json })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_repository_config() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/hiprehab.toml");
        let c = read_robot_config(&path).unwrap();
        let full = hiprehab::config::Config::load(&path).unwrap();
        assert_eq!(c, RobotConfig { period_s: 0.001, leg_mask: Some(LEG_MASK_RIGHT), u_max_v: full.controller.u_max_v });
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "[robot]\nlegs = [\"right\", \"left\"]\nperiod_s = 0.002\n").unwrap();
        assert_eq!(read_robot_config(&p).unwrap(), RobotConfig { period_s: 0.002, leg_mask: Some(3), u_max_v: default_u_max_v() });
        std::fs::write(&p, "[robot]\nperiod_s = 0.002\n[controller]\nu_max_v = 12.0\n").unwrap();
        assert_eq!(read_robot_config(&p).unwrap().u_max_v, 12.0);
        std::fs::write(&p, "[robot]\nlegs = [\"middle\"]\n").unwrap();
        assert!(read_robot_config(&p).is_err());
    }
}
