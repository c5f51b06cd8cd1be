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
//! * **Recordings** (`[logger] record`, docs/RECORDINGS.md): `sessions` — one recording per
//!   therapy session found by [`crate::sessions::SessionDetector`], named
//!   `<UTC start>_<session>`, and between sessions an idle recording at `logger.idle_rate_hz`;
//!   `continuous` (`--continuous`) — one recording `<name>_<UTC start>` of every sample. A
//!   **planner watcher** thread lists the domain's nodes every
//!   [`crate::sessions::PLANNER_POLL`] for the planner's session name. Recordings are pruned by
//!   total size and age ([`crate::sessions::prune`]) at start, after each recording and every
//!   minute.
//! * **A failed write never stops the logger** (disk full, I/O error): the part is given up, the
//!   samples are counted and dropped, a line goes to stderr (the journal), and every
//!   `logger.retry_s` the logger prunes and tries a new part; when the disk takes it again the
//!   stretch is an event `gap` with cause `write_failed` and a row of the summary. The reader
//!   thread and the daemon never notice.
//! * **Stop** on SIGINT/SIGTERM (the binary's `ctrlc` handler sets the stop flag) or after
//!   `--duration-s`: the reader drains once more and closes the queue, the writer drains the
//!   queue completely, finishes the files (MCAP summary, fsync) and the summary is written.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use hdrhistogram::Histogram;
use hiprehab_shm::iceoryx2::port::listener::ListenerWaitError;
use hiprehab_shm::iceoryx2::prelude::{ipc, SignalHandlingMode};
use hiprehab_shm::{config_from_env, create_node, qos, Telemetry, LEG_MASK_LEFT, LEG_MASK_RIGHT};

use hiprehab_core::config::{Config, LoggerConfig, RecordMode};

use crate::analysis::{parse_marks, Analyzer, AnalyzerConfig, ExerciseMark, GapCause};
use crate::mcap_io::{clock_pair, utc_rfc3339, utc_stamp, LogEvent, LogOptions, LogWriter};
use crate::sessions::{
    boot_tag, clock_is_sane, planner_of_node, prune, recording_stem, unix_now_s, IdleDecimator,
    PlannerSeen, PruneLimits, SessionDetector, Transition, CLOCK_SANE_AFTER_UNIX_S, IDLE,
    PLANNER_POLL,
};
use crate::summary::{LoggerStats, Summary, WriteFailure};

/// Gaps printed on stderr as they happen (all are in the summary and the MCAP events).
const MAX_GAP_LINES: usize = 20;

/// Longest wait of the reader for a telemetry event before it drains anyway.
pub const READER_WAIT: Duration = Duration::from_millis(20);

/// Command-line options of `hiprehab-logger`.
#[derive(Debug, Clone, clap::Args)]
pub struct LoggerArgs {
    /// hiprehab configuration (`[robot]`, `controller.u_max_v` and `[logger]` are used).
    /// Default: the search order of every binary (`hiprehab_core::config::locate`: $HIPREHAB_CONFIG,
    /// the checkout's config/hiprehab.toml, /etc/hiprehab/hiprehab.toml).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// One recording of every sample for the whole run (`logger.record = "continuous"`), named
    /// `<name>_<UTC start>`: tests, the demo, benches.
    #[arg(long)]
    pub continuous: bool,
    /// Directory of the log files.
    #[arg(long, value_name = "DIR", default_value = "out/logs")]
    pub out_dir: PathBuf,
    /// Continuous recording: file name prefix, files are `<out-dir>/<name>_<UTC start>_NNN.mcap`.
    /// (Session recordings are named `<UTC start>_<session>`.)
    #[arg(long = "name", value_name = "PREFIX", default_value = "hiprehab")]
    pub name: String,
    /// Also write CSV (`<session>_NNN.csv`; angles in degrees).
    #[arg(long)]
    pub csv: bool,
    /// Start a new part when a file reaches this size, MB (10^6 bytes) [default: logger.part_max_mb].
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
            continuous: false,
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
    /// `controller.u_max_v`, V: the rail of the saturation figure.
    pub u_max_v: f64,
    /// `limits.max_tracking_error_deg`: the report draws it.
    pub max_tracking_error_deg: f64,
    /// `[logger]`.
    pub logger: LoggerConfig,
}

impl RobotConfig {
    /// From a validated configuration.
    pub fn of(c: &Config) -> Self {
        let mut mask = 0u8;
        for leg in &c.robot.legs {
            mask |= match leg {
                hiprehab_core::kinematics::Leg::Right => LEG_MASK_RIGHT,
                hiprehab_core::kinematics::Leg::Left => LEG_MASK_LEFT,
            };
        }
        RobotConfig {
            period_s: c.robot.period_s,
            leg_mask: Some(mask),
            u_max_v: c.controller.u_max_v,
            max_tracking_error_deg: c.limits.max_tracking_error_deg,
            logger: c.logger,
        }
    }
}

/// Reads and validates the hiprehab configuration (every check of the daemon: the logger
/// records what the daemon runs with, and refuses a file the daemon would refuse).
pub fn read_robot_config(path: &Path) -> Result<RobotConfig> {
    Ok(RobotConfig::of(&Config::load(path)?))
}

#[derive(Debug, Default, Clone)]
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
    /// The reader's counts so far (the writer's summaries take them per recording).
    received: AtomicU64,
    dropped: AtomicU64,
    wakeups: AtomicU64,
    max_batch: AtomicUsize,
    max_depth: AtomicUsize,
    /// Why the logger stops (set before the reader is stopped).
    stop_reason: Mutex<String>,
    /// The planner alive in the domain (the planner watcher's).
    planner: Mutex<Option<PlannerSeen>>,
}

fn reader_thread(
    tx: SyncSender<Telemetry>,
    shared: Arc<Shared>,
    ready: std::sync::mpsc::Sender<Result<usize>>,
) -> Result<ReaderStats> {
    let setup = || -> Result<_> {
        let config = config_from_env()?;
        let node =
            create_node::<ipc::Service>("hiprehab_logger", &config, SignalHandlingMode::Disabled)?;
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
        while let Some(sample) = subscriber
            .receive()
            .map_err(|e| anyhow!("receiving telemetry: {e:?}"))?
        {
            let t: Telemetry = *sample.payload();
            drop(sample);
            batch += 1;
            st.received += 1;
            shared.received.fetch_add(1, Ordering::Relaxed);
            st.last_cycle = Some(t.cycle);
            // count before sending, so the writer's decrement never comes first
            let d = shared.depth.fetch_add(1, Ordering::Relaxed) + 1;
            match tx.try_send(t) {
                Ok(()) => {
                    st.max_depth = st.max_depth.max(d);
                    shared.max_depth.fetch_max(d, Ordering::Relaxed);
                }
                Err(TrySendError::Full(t)) => {
                    shared.depth.fetch_sub(1, Ordering::Relaxed);
                    st.dropped += 1;
                    shared.dropped.fetch_add(1, Ordering::Relaxed);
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
        shared.max_batch.fetch_max(batch, Ordering::Relaxed);
        Ok(())
    };
    while !shared.stop_reader.load(Ordering::Relaxed) {
        match listener.timed_wait(|_| {}, READER_WAIT) {
            // SIGINT/SIGTERM delivered to this thread: not an error, the stop flag follows
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => bail!("waiting for the telemetry event: {e:?}"),
        }
        st.wakeups += 1;
        shared.wakeups.fetch_add(1, Ordering::Relaxed);
        drain(&mut st)?;
    }
    drain(&mut st)?;
    Ok(st)
}

/// The planner watcher: lists the domain's nodes every [`PLANNER_POLL`] and keeps the alive
/// `hiprehab-planner:<session>` node (if any) in `shared.planner`. Errors are skipped (a node
/// list that cannot be read is tried again next poll): it only names recordings.
fn planner_watcher(shared: Arc<Shared>, stop: Arc<AtomicBool>) {
    use hiprehab_shm::iceoryx2::node::{NodeState, NodeView};
    use hiprehab_shm::iceoryx2::prelude::Node;
    let Ok(config) = config_from_env() else {
        return;
    };
    while !stop.load(Ordering::Relaxed) {
        let mut found = None;
        let _ = Node::<ipc::Service>::list(&config, |state| {
            if let NodeState::Alive(view) = &state {
                if let Some(d) = view.details() {
                    if let Some(p) = planner_of_node(d.name().as_str(), &format!("{:?}", view.id()))
                    {
                        found = Some(p);
                        return hiprehab_shm::iceoryx2::prelude::CallbackProgression::Stop;
                    }
                }
            }
            hiprehab_shm::iceoryx2::prelude::CallbackProgression::Continue
        });
        *shared.planner.lock().expect("planner lock") = found;
        let t0 = Instant::now();
        while t0.elapsed() < PLANNER_POLL && !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// What kind of recording.
#[derive(Debug, Clone, PartialEq)]
enum Kind {
    Continuous,
    Session(String),
    Idle,
}

impl Kind {
    fn describe(&self) -> String {
        match self {
            Kind::Continuous => "continuous".into(),
            Kind::Session(n) => format!("session {n}"),
            Kind::Idle => IDLE.into(),
        }
    }
}

/// A stretch of failed writes still going on.
struct Failing {
    first_cycle: u64,
    last_cycle: u64,
    samples: u64,
    error: String,
    last_try: Instant,
}

/// Everything the writer needs to open recordings.
struct Setup {
    opts: LogOptions,
    acfg: AnalyzerConfig,
    marks: Vec<ExerciseMark>,
    mode: RecordMode,
    logger: LoggerConfig,
    prefix: String,
    queue_capacity: usize,
    subscriber_buffer: usize,
    slow: Option<Duration>,
    quiet: bool,
}

/// One recording being written.
struct Recording {
    kind: Kind,
    writer: LogWriter,
    analyzer: Analyzer,
    started_utc: String,
    t_start: Instant,
    first_ts: Option<u64>,
    last_cycle: Option<u64>,
    routed: u64,
    written: u64,
    skipped_idle: u64,
    dropped_write: u64,
    failures: Vec<WriteFailure>,
    failing: Option<Failing>,
    write_ns: Histogram<u64>,
    synced_drops: usize,
    gaps_seen: usize,
    received_at_open: u64,
    dropped_at_open: u64,
}

impl Recording {
    fn open(setup: &Setup, kind: Kind) -> Result<Recording> {
        let (unix_ns, mono_ns) = clock_pair();
        let unix_s = (unix_ns / 1_000_000_000) as u64;
        let mut opts = setup.opts.clone();
        let sane = clock_is_sane(unix_s);
        opts.metadata.insert("recording".into(), kind.describe());
        opts.metadata
            .insert("session_started_utc".into(), utc_rfc3339(unix_ns));
        opts.metadata
            .insert("session_started_unix_ns".into(), unix_ns.to_string());
        opts.metadata
            .insert("session_started_monotonic_ns".into(), mono_ns.to_string());
        opts.metadata.insert("clock_sane".into(), sane.to_string());
        let writer = match &kind {
            Kind::Continuous => LogWriter::create(opts, &utc_stamp(unix_s))?,
            Kind::Session(_) | Kind::Idle => {
                let name = if let Kind::Session(n) = &kind {
                    n.as_str()
                } else {
                    IDLE
                };
                let stem = recording_stem(unix_s, &boot_tag(), mono_ns / 1_000_000_000, name);
                if !sane {
                    eprintln!(
                        "hiprehab-logger: WARNING: the wall clock reads {} (before {}): it is not set; recording {stem} \
                         (named by boot and uptime, not by date). Synchronise the clock (docs/RECORDINGS.md §Time).",
                        utc_rfc3339(unix_ns),
                        utc_rfc3339(u128::from(CLOCK_SANE_AFTER_UNIX_S) * 1_000_000_000)
                    );
                }
                LogWriter::create_named(opts, &stem)?
            }
        };
        Ok(Recording {
            kind,
            writer,
            analyzer: Analyzer::new(setup.acfg.clone(), setup.marks.clone()),
            started_utc: utc_rfc3339(unix_ns),
            t_start: Instant::now(),
            first_ts: None,
            last_cycle: None,
            routed: 0,
            written: 0,
            skipped_idle: 0,
            dropped_write: 0,
            failures: Vec::new(),
            failing: None,
            write_ns: Histogram::<u64>::new(3).expect("histogram"),
            synced_drops: 0,
            gaps_seen: 0,
            received_at_open: 0,
            dropped_at_open: 0,
        })
    }

    fn stem(&self) -> String {
        self.writer
            .session()
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned()
    }

    /// A write failed: give up the part, start (or extend) the failing stretch.
    fn failed(&mut self, e: anyhow::Error, cycle: u64, retry_s: f64) {
        // samples "written" into the part's buffers since its last flush are lost with it
        let lost = self.writer.abandon_part();
        let cycle = match lost {
            Some((n, first)) => {
                self.written -= n.min(self.written);
                self.dropped_write += n;
                first
            }
            None => cycle,
        };
        let lost_n = lost.map_or(0, |l| l.0);
        match self.failing.as_mut() {
            Some(f) => {
                f.last_try = Instant::now();
                f.samples += lost_n;
            }
            None => {
                eprintln!(
                    "hiprehab-logger: WRITE FAILED in {}: {e:#}. Samples are dropped and counted from cycle {cycle}; \
                     pruning and retrying every {retry_s} s (the daemon is not affected)",
                    self.stem()
                );
                self.failing = Some(Failing {
                    first_cycle: cycle,
                    last_cycle: cycle,
                    samples: lost_n,
                    error: format!("{e:#}"),
                    last_try: Instant::now(),
                });
            }
        }
    }

    /// Writes an event; a failure starts a failing stretch.
    fn event(&mut self, ev: &LogEvent, cycle: u64, retry_s: f64) {
        if self.failing.is_some() {
            return;
        }
        if let Err(e) = self.writer.write_event(ev) {
            self.failed(e, cycle, retry_s);
        }
    }

    /// Writes a sample, or counts it dropped while writing fails (retrying every `retry`).
    /// Returns true when it was written after a failing stretch (the caller prunes first).
    fn put(
        &mut self,
        t: &Telemetry,
        retry: Duration,
        retry_s: f64,
        before_retry: &mut dyn FnMut(&Recording),
    ) {
        let started = Instant::now();
        if let Some(f) = self.failing.as_mut() {
            if f.last_try.elapsed() < retry {
                f.last_cycle = t.cycle;
                f.samples += 1;
                self.dropped_write += 1;
                return;
            }
            f.last_try = Instant::now();
            before_retry(self);
            match self.writer.write(t) {
                Ok(()) => {
                    let f = self.failing.take().expect("failing");
                    eprintln!(
                        "hiprehab-logger: writing resumed in {} at cycle {}: cycles {}..={} ({} samples) were not written ({})",
                        self.stem(),
                        t.cycle,
                        f.first_cycle,
                        f.last_cycle,
                        f.samples,
                        f.error
                    );
                    self.failures.push(WriteFailure {
                        first_cycle: f.first_cycle,
                        last_cycle: f.last_cycle,
                        samples: f.samples,
                        error: f.error,
                        resumed: true,
                    });
                    self.analyzer
                        .note_gap_cause(f.first_cycle, GapCause::WriteFailed);
                    let ev = LogEvent {
                        kind: "gap".into(),
                        first_cycle: f.first_cycle,
                        last_cycle: Some(f.last_cycle),
                        count: Some(f.samples),
                        cause: Some(GapCause::WriteFailed.as_str().into()),
                        timestamp_ns: t.timestamp_ns,
                    };
                    self.event(&ev, t.cycle, retry_s);
                    self.written += 1;
                }
                Err(e) => {
                    self.failed(e, t.cycle, retry_s);
                    let f = self.failing.as_mut().expect("failing");
                    f.last_cycle = t.cycle;
                    f.samples += 1;
                    self.dropped_write += 1;
                }
            }
            return;
        }
        match self.writer.write(t) {
            Ok(()) => {
                self.written += 1;
                let _ = self.write_ns.record(started.elapsed().as_nanos() as u64);
            }
            Err(e) => {
                self.failed(e, t.cycle, retry_s);
                let f = self.failing.as_mut().expect("failing");
                f.last_cycle = t.cycle;
                f.samples += 1;
                self.dropped_write += 1;
            }
        }
    }
}

/// What the writer thread hands back.
struct WriterOut {
    /// Summary files written (json), in order.
    summaries: Vec<PathBuf>,
    /// The last recording's summary.
    last: Option<Summary>,
    /// Every recording's samples written / not written (write failed) / left out (idle).
    written: u64,
    dropped_write: u64,
    skipped_idle: u64,
    recordings: usize,
    error: Option<anyhow::Error>,
}

fn prune_now(setup: &Setup, keep: Option<&str>) {
    if setup.mode == RecordMode::Continuous {
        return;
    }
    let limits = PruneLimits {
        max_total_bytes: (setup.logger.max_total_gb * 1e9) as u64,
        max_age_s: (setup.logger.max_age_days * 86_400.0) as u64,
    };
    match prune(&setup.opts.out_dir, limits, unix_now_s(), keep) {
        Ok(r) => {
            if !r.removed.is_empty() && !setup.quiet {
                eprintln!(
                    "hiprehab-logger: pruned {} recording(s), {:.1} MB freed ({} oldest), {:.1} MB left",
                    r.removed.len(),
                    r.freed_bytes as f64 / 1e6,
                    r.removed[0],
                    r.total_bytes as f64 / 1e6
                );
            }
            for e in r.errors {
                eprintln!("hiprehab-logger: pruning: {e}");
            }
        }
        Err(e) => eprintln!(
            "hiprehab-logger: pruning {}: {e}",
            setup.opts.out_dir.display()
        ),
    }
}

/// Finishes a recording: trailing drops, the files, the summary. Never fails the logger: errors
/// are printed (a full disk may refuse the summary too).
fn close(setup: &Setup, shared: &Shared, mut rec: Recording, reason: &str, out: &mut WriterOut) {
    sync_drops(shared, &mut rec);
    let lw = rec.last_cycle.unwrap_or(0);
    let trailing = {
        let drops = shared.drops.lock().expect("drops lock");
        let after: Vec<(u64, u64)> = drops.iter().copied().filter(|(a, _)| *a > lw).collect();
        match (after.first(), after.last()) {
            (Some(f), Some(l)) if reason_is_final(reason) => Some((f.0, l.1)),
            _ => None,
        }
    };
    if let Some((a, b)) = trailing {
        eprintln!(
            "hiprehab-logger: GAP cycles {a}..={b} ({} missing) at the end of the log",
            b - a + 1
        );
        let ev = LogEvent {
            kind: "gap".into(),
            first_cycle: a,
            last_cycle: Some(b),
            count: Some(b - a + 1),
            cause: Some("queue_overflow".into()),
            timestamp_ns: hiprehab_shm::now_ns(),
        };
        rec.event(&ev, lw, setup.logger.retry_s);
    }
    if let Some(f) = rec.failing.take() {
        rec.failures.push(WriteFailure {
            first_cycle: f.first_cycle,
            last_cycle: f.last_cycle,
            samples: f.samples,
            error: f.error,
            resumed: false,
        });
    }
    let summary_md = rec.writer.summary_path("md");
    let summary_json = rec.writer.summary_path("json");
    let stem = rec.stem();
    let analysis = rec.analyzer.finish(trailing).0;
    let parts = match rec.writer.finish() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("hiprehab-logger: finishing {stem}: {e:#}");
            Vec::new()
        }
    };
    let mean_us = rec.write_ns.mean() / 1000.0;
    let stats = LoggerStats {
        version: env!("CARGO_PKG_VERSION").into(),
        started_utc: rec.started_utc.clone(),
        stopped_utc: utc_rfc3339(clock_pair().0),
        wall_s: rec.t_start.elapsed().as_secs_f64(),
        stop_reason: reason.to_owned(),
        received: if setup.mode == RecordMode::Continuous {
            shared.received.load(Ordering::Relaxed)
        } else {
            rec.routed
        },
        written: rec.written,
        dropped_queue_full: shared.dropped.load(Ordering::Relaxed) - rec.dropped_at_open,
        queue_capacity: setup.queue_capacity,
        max_queue_depth: shared.max_depth.load(Ordering::Relaxed),
        subscriber_buffer: setup.subscriber_buffer,
        reader_wakeups: shared.wakeups.load(Ordering::Relaxed),
        max_drain_batch: shared.max_batch.load(Ordering::Relaxed),
        write_us_mean: mean_us,
        write_us_p99: rec.write_ns.value_at_quantile(0.99) as f64 / 1000.0,
        write_us_max: rec.write_ns.max() as f64 / 1000.0,
        writer_capacity_hz: if mean_us > 0.0 { 1e6 / mean_us } else { 0.0 },
        recording: rec.kind.describe(),
        dropped_write_failed: rec.dropped_write,
        skipped_idle: rec.skipped_idle,
        write_failures: rec.failures.clone(),
    };
    let _ = rec.received_at_open;
    out.written += rec.written;
    out.dropped_write += rec.dropped_write;
    out.skipped_idle += rec.skipped_idle;
    out.recordings += 1;
    let summary = Summary {
        logger: Some(stats),
        files: parts,
        analysis,
    };
    let title = format!("hiprehab log {stem}");
    match summary.write(&summary_md, &summary_json, &title) {
        Ok(()) => out.summaries.push(summary_json),
        Err(e) => eprintln!("hiprehab-logger: summary of {stem}: {e:#}"),
    }
    if !setup.quiet && setup.mode != RecordMode::Continuous {
        eprintln!(
            "hiprehab-logger: closed {stem} ({}): {} samples written, {} not written (write failed), {} idle left out",
            reason, rec.written, rec.dropped_write, rec.skipped_idle
        );
    }
    out.last = Some(summary);
    prune_now(setup, None);
}

fn reason_is_final(reason: &str) -> bool {
    !matches!(
        reason,
        "session ended" | "session started" | "another planner" | "idle recording rotated"
    )
}

fn sync_drops(shared: &Shared, rec: &mut Recording) {
    let drops = shared.drops.lock().expect("drops lock");
    // a range may still be growing: re-note the last one (note_dropped merges)
    let from = rec.synced_drops.saturating_sub(1);
    for &(a, b) in &drops[from.min(drops.len())..] {
        rec.analyzer.note_dropped(a, b);
    }
    rec.synced_drops = drops.len();
}

fn writer_thread(rx: Receiver<Telemetry>, setup: Setup, shared: Arc<Shared>) -> WriterOut {
    let mut out = WriterOut {
        summaries: Vec::new(),
        last: None,
        written: 0,
        dropped_write: 0,
        skipped_idle: 0,
        recordings: 0,
        error: None,
    };
    let retry = Duration::from_secs_f64(setup.logger.retry_s);
    let retry_s = setup.logger.retry_s;
    let mut detector = SessionDetector::new(Duration::from_secs_f64(setup.logger.session_end_s));
    let mut idle = IdleDecimator::new(setup.logger.idle_rate_hz, setup.acfg.period_s);
    let idle_span_ns = (setup.logger.idle_recording_s * 1e9) as u64;
    let mut current: Option<Recording> = None;
    let mut last_prune = Instant::now();
    let open = |kind: Kind, out: &mut WriterOut| -> Option<Recording> {
        match Recording::open(&setup, kind) {
            Ok(mut r) => {
                r.received_at_open = shared.received.load(Ordering::Relaxed);
                r.dropped_at_open = if setup.mode == RecordMode::Continuous {
                    0
                } else {
                    shared.dropped.load(Ordering::Relaxed)
                };
                if !setup.quiet && setup.mode != RecordMode::Continuous {
                    eprintln!(
                        "hiprehab-logger: recording {} ({})",
                        r.writer.session().display(),
                        r.kind.describe()
                    );
                }
                Some(r)
            }
            Err(e) => {
                eprintln!("hiprehab-logger: cannot start a recording: {e:#}");
                out.error.get_or_insert(e);
                None
            }
        }
    };
    if setup.mode == RecordMode::Continuous {
        current = open(Kind::Continuous, &mut out);
    }
    for t in rx.iter() {
        shared.depth.fetch_sub(1, Ordering::Relaxed);
        let mut keep = true;
        if setup.mode == RecordMode::Sessions {
            let planner = shared.planner.lock().expect("planner lock").clone();
            match detector.step(&t, planner.as_ref()) {
                Transition::None => {}
                Transition::Start(name) => {
                    if let Some(r) = current.take() {
                        close(&setup, &shared, r, "session started", &mut out);
                    }
                    current = open(Kind::Session(name), &mut out);
                }
                Transition::Split(name) => {
                    if let Some(r) = current.take() {
                        close(&setup, &shared, r, "another planner", &mut out);
                    }
                    current = open(Kind::Session(name), &mut out);
                }
                Transition::Rename(name) => {
                    if let Some(r) = current.as_mut() {
                        let stem = r.stem().replacen(crate::sessions::UNNAMED, &name, 1);
                        match r.writer.rename(&stem) {
                            Ok(()) => {
                                r.kind = Kind::Session(name);
                                if !setup.quiet {
                                    eprintln!("hiprehab-logger: recording renamed {} (the planner started)", r.writer.session().display());
                                }
                            }
                            Err(e) => eprintln!("hiprehab-logger: renaming {}: {e:#}", r.stem()),
                        }
                    }
                }
                Transition::End => {
                    if let Some(r) = current.take() {
                        close(&setup, &shared, r, "session ended", &mut out);
                    }
                    idle.reset();
                }
            }
            if !detector.active() {
                keep = idle.keep(&t);
                if idle.off() {
                    continue;
                }
                let rotate = current.as_ref().is_some_and(|r| {
                    r.first_ts
                        .is_some_and(|f| t.timestamp_ns.saturating_sub(f) >= idle_span_ns)
                });
                if rotate {
                    if let Some(r) = current.take() {
                        close(&setup, &shared, r, "idle recording rotated", &mut out);
                    }
                    idle.reset();
                    keep = idle.keep(&t);
                }
                if current.is_none() {
                    current = open(Kind::Idle, &mut out);
                }
            }
        }
        let Some(rec) = current.as_mut() else {
            continue;
        };
        rec.routed += 1;
        rec.first_ts.get_or_insert(t.timestamp_ns);
        if rec.last_cycle.is_some_and(|c| t.cycle != c + 1) {
            sync_drops(&shared, rec);
        }
        if let Some(gap) = rec.analyzer.push(&t) {
            rec.gaps_seen += 1;
            if rec.gaps_seen <= MAX_GAP_LINES {
                eprintln!(
                    "hiprehab-logger: GAP cycles {}..={} ({} missing, {})",
                    gap.first_missing,
                    gap.last_missing,
                    gap.count,
                    gap.cause.as_str()
                );
            } else if rec.gaps_seen == MAX_GAP_LINES + 1 {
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
            rec.event(&ev, t.cycle, retry_s);
        } else if rec.last_cycle.is_some_and(|c| t.cycle < c) {
            let ev = LogEvent {
                kind: "restart".into(),
                first_cycle: t.cycle,
                last_cycle: None,
                count: None,
                cause: None,
                timestamp_ns: t.timestamp_ns,
            };
            rec.event(&ev, t.cycle, retry_s);
        }
        rec.last_cycle = Some(t.cycle);
        if keep {
            let keep_stem = rec.stem();
            rec.put(&t, retry, retry_s, &mut |_| {
                prune_now(&setup, Some(&keep_stem))
            });
            if let Some(d) = setup.slow {
                std::thread::sleep(d);
            }
        } else {
            rec.skipped_idle += 1;
        }
        if last_prune.elapsed() >= Duration::from_secs(60) {
            last_prune = Instant::now();
            prune_now(&setup, current.as_ref().map(|r| r.stem()).as_deref());
        }
    }
    let reason = shared.stop_reason.lock().expect("lock").clone();
    if let Some(r) = current.take() {
        close(&setup, &shared, r, &reason, &mut out);
    }
    out
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_owned())
        .unwrap_or_default()
}

/// Result of [`run`].
#[derive(Debug)]
pub struct RunResult {
    /// The last recording's summary (in continuous mode the only one); none if nothing was
    /// recorded (sessions mode, idle rate 0 and no session).
    pub summary: Option<Summary>,
    /// Every summary written (`.summary.json`), in order.
    pub summaries: Vec<PathBuf>,
}

/// Runs the logger until `stop` is set (by the binary's signal handler) or `--duration-s`
/// passes; writes the recordings and their summaries.
pub fn run(args: &LoggerArgs, stop: Arc<AtomicBool>) -> Result<RunResult> {
    let (cfg, loc) = Config::find_and_load(args.config.as_deref())?;
    let robot = RobotConfig::of(&cfg);
    let config_path = loc.path.display().to_string();
    let marks: Vec<ExerciseMark> = match &args.exercise_marks {
        Some(p) => parse_marks(
            &std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?,
        )?,
        None => Vec::new(),
    };
    let mode = if args.continuous {
        RecordMode::Continuous
    } else {
        robot.logger.record
    };
    let rate_hz = 1.0 / robot.period_s;
    let capacity = args
        .queue_samples
        .unwrap_or((args.queue_s * rate_hz).ceil() as usize)
        .max(16);
    for (flag, v) in [
        ("--rotate-mb", args.rotate_mb),
        ("--rotate-s", args.rotate_s),
    ] {
        if let Some(v) = v {
            if !(v.is_finite() && v > 0.0) {
                bail!("{flag} {v}: must be a number > 0");
            }
        }
    }

    let mut opts = LogOptions::new(&args.out_dir);
    opts.prefix = args.name.clone();
    opts.csv = args.csv;
    opts.compress = !args.no_compression;
    opts.rotate_bytes = Some((args.rotate_mb.unwrap_or(robot.logger.part_max_mb) * 1e6) as u64);
    opts.rotate_ns = args.rotate_s.map(|s| (s * 1e9) as u64);
    opts.metadata
        .insert("period_s".into(), robot.period_s.to_string());
    opts.metadata
        .insert("u_max_v".into(), robot.u_max_v.to_string());
    opts.metadata.insert(
        "max_tracking_error_deg".into(),
        robot.max_tracking_error_deg.to_string(),
    );
    opts.metadata.insert("host".into(), hostname());
    opts.metadata.insert("config".into(), config_path.clone());
    if let Some(m) = robot.leg_mask {
        opts.metadata
            .insert("config_leg_mask".into(), m.to_string());
    }
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("cannot create {}", args.out_dir.display()))?;

    let acfg = AnalyzerConfig {
        period_s: robot.period_s,
        u_max_v: robot.u_max_v,
        ..Default::default()
    };
    let shared = Arc::new(Shared {
        drops: Mutex::new(Vec::new()),
        depth: AtomicUsize::new(0),
        stop_reader: AtomicBool::new(false),
        received: AtomicU64::new(0),
        dropped: AtomicU64::new(0),
        wakeups: AtomicU64::new(0),
        max_batch: AtomicUsize::new(0),
        max_depth: AtomicUsize::new(0),
        stop_reason: Mutex::new(String::new()),
        planner: Mutex::new(None),
    });
    let (tx, rx) = sync_channel::<Telemetry>(capacity);

    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let rshared = shared.clone();
    let reader_handle = std::thread::Builder::new()
        .name("hiprehab-log-reader".into())
        .spawn(move || reader_thread(tx, rshared, ready_tx))?;
    let subscriber_buffer = match ready_rx.recv() {
        Ok(Ok(n)) => n,
        Ok(Err(e)) => {
            let _ = reader_handle.join();
            return Err(e.context("subscribing to the telemetry"));
        }
        Err(_) => bail!("the reader thread died during set-up"),
    };
    let setup = Setup {
        opts,
        acfg,
        marks,
        mode,
        logger: robot.logger,
        prefix: args.name.clone(),
        queue_capacity: capacity,
        subscriber_buffer,
        slow: args
            .test_slow_writer_ms
            .map(|ms| Duration::from_secs_f64(ms / 1000.0)),
        quiet: args.quiet,
    };
    let _ = &setup.prefix;
    prune_now(&setup, None);
    if !args.quiet {
        eprintln!(
            "hiprehab-logger: config {} ({}); subscribed to {} (buffer {subscriber_buffer}); {} into {}{}; queue {capacity} samples ({:.1} s)",
            config_path,
            loc.source.as_str(),
            hiprehab_shm::SERVICE_TELEMETRY,
            match mode {
                RecordMode::Continuous => format!("one continuous recording {}_<UTC start>_NNN.mcap", args.name),
                RecordMode::Sessions => format!(
                    "a recording per session <UTC start>_<session>_NNN.mcap, idle at {} Hz, pruned above {} GB and {} days",
                    robot.logger.idle_rate_hz, robot.logger.max_total_gb, robot.logger.max_age_days
                ),
            },
            args.out_dir.display(),
            if args.csv { " (+ .csv)" } else { "" },
            capacity as f64 / rate_hz
        );
        if !clock_is_sane(unix_now_s()) {
            eprintln!("hiprehab-logger: WARNING: the wall clock is not set (before 2026-12-01): recordings are named CLOCK-UNSET_… until it is");
        }
    }
    let wshared = shared.clone();
    let writer_handle = std::thread::Builder::new()
        .name("hiprehab-log-writer".into())
        .spawn(move || writer_thread(rx, setup, wshared))?;
    let watch_stop = Arc::new(AtomicBool::new(false));
    let watcher = if mode == RecordMode::Sessions {
        let (s, st) = (shared.clone(), watch_stop.clone());
        Some(
            std::thread::Builder::new()
                .name("hiprehab-log-planner".into())
                .spawn(move || planner_watcher(s, st))?,
        )
    } else {
        None
    };

    let t_start = Instant::now();
    let deadline = args
        .duration_s
        .map(|s| t_start + Duration::from_secs_f64(s.max(0.0)));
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
        if writer_handle.is_finished() {
            break "writer stopped".to_owned();
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    *shared.stop_reason.lock().expect("lock") = stop_reason;
    shared.stop_reader.store(true, Ordering::Relaxed);
    watch_stop.store(true, Ordering::Relaxed);
    let reader = reader_handle
        .join()
        .map_err(|_| anyhow!("the reader thread panicked"))?;
    if let Err(e) = &reader {
        *shared.stop_reason.lock().expect("lock") = format!("error: {e:#}");
    }
    if !args.quiet && shared.depth.load(Ordering::Relaxed) > 1000 {
        eprintln!(
            "hiprehab-logger: writing the {} queued samples …",
            shared.depth.load(Ordering::Relaxed)
        );
    }
    let w = writer_handle
        .join()
        .map_err(|_| anyhow!("the writer thread panicked"))?;
    if let Some(h) = watcher {
        let _ = h.join();
    }
    if let Some(s) = &w.last {
        eprint!("{}", s.gap_report());
    }
    eprintln!(
        "hiprehab-logger: {} recording(s); received {}, written {}, dropped {} (queue full), {} not written (write failed), {} idle left out",
        w.recordings,
        shared.received.load(Ordering::Relaxed),
        w.written,
        shared.dropped.load(Ordering::Relaxed),
        w.dropped_write,
        w.skipped_idle
    );
    if !args.quiet {
        if let Some(p) = w.summaries.last() {
            eprintln!(
                "hiprehab-logger: summary {}",
                p.with_extension("md").display()
            );
        }
    }
    if let Err(e) = reader {
        return Err(e.context("telemetry reader"));
    }
    if let Some(e) = w.error {
        return Err(e.context("log writer"));
    }
    Ok(RunResult {
        summary: w.last,
        summaries: w.summaries,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_repository_config() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/hiprehab.toml");
        let c = read_robot_config(&path).unwrap();
        let full = hiprehab_core::config::Config::load(&path).unwrap();
        assert_eq!(
            c,
            RobotConfig {
                period_s: 0.001,
                leg_mask: Some(LEG_MASK_RIGHT),
                u_max_v: full.controller.u_max_v,
                max_tracking_error_deg: full.limits.max_tracking_error_deg,
                logger: full.logger
            }
        );
        assert_eq!(c.logger.record, RecordMode::Sessions);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(
            &p,
            "[robot]\nlegs = [\"right\", \"left\"]\nperiod_s = 0.002\n",
        )
        .unwrap();
        let c = read_robot_config(&p).unwrap();
        assert_eq!((c.period_s, c.leg_mask), (0.002, Some(3)));
        std::fs::write(
            &p,
            "[robot]\nperiod_s = 0.002\n[controller]\nu_max_v = 12.0\n",
        )
        .unwrap();
        assert_eq!(read_robot_config(&p).unwrap().u_max_v, 12.0);
        // the logger refuses what the daemon refuses
        for bad in [
            "[robot]\nlegs = [\"middle\"]\n",
            "[logger]\nmax_total_gb = -1.0\n",
            "version = 7\n",
        ] {
            std::fs::write(&p, bad).unwrap();
            assert!(read_robot_config(&p).is_err(), "{bad}");
        }
    }
}
