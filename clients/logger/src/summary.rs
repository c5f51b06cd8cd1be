//! The run summary: JSON (machine-readable, [`Summary`]) and Markdown (for people), written next
//! to the log by the logger at exit and by [`crate::report()`].

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::analysis::{Analysis, TimingStats};
use crate::mcap_io::PartInfo;
use crate::record::{motor_label, MOTOR_NAMES};

/// Most rows of a Markdown event table (the JSON summary lists up to `MAX_LISTED`).
const MARKDOWN_ROWS: usize = 50;

/// What the logger process itself measured.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LoggerStats {
    /// Logger version.
    pub version: String,
    /// Start, UTC.
    pub started_utc: String,
    /// Stop, UTC.
    pub stopped_utc: String,
    /// Wall-clock duration, s.
    pub wall_s: f64,
    /// `signal`, `duration` or `error: …`.
    pub stop_reason: String,
    /// Samples taken from iceoryx2 by the reader thread.
    pub received: u64,
    /// Samples written to the log.
    pub written: u64,
    /// Samples the reader had to drop because the queue was full (each is in a gap).
    pub dropped_queue_full: u64,
    /// Capacity of the in-memory queue, samples.
    pub queue_capacity: usize,
    /// Most samples ever waiting in the queue.
    pub max_queue_depth: usize,
    /// iceoryx2 subscriber buffer, samples.
    pub subscriber_buffer: usize,
    /// Reader wake-ups.
    pub reader_wakeups: u64,
    /// Most samples drained in one wake-up (near `subscriber_buffer` = about to lose samples).
    pub max_drain_batch: usize,
    /// Time to encode and write one sample (JSON + MCAP + CSV), µs: mean.
    pub write_us_mean: f64,
    /// … 99th percentile.
    pub write_us_p99: f64,
    /// … maximum (includes chunk compression and flushes).
    pub write_us_max: f64,
    /// Samples per second the writer could sustain (1e6 / mean write µs).
    pub writer_capacity_hz: f64,
    /// The recording (`continuous`, `session <name>`, `idle`; docs/RECORDINGS.md).
    #[serde(default)]
    pub recording: String,
    /// Samples not written because writing failed (disk full, I/O error); each stretch is in
    /// `write_failures` and an event `gap`/`write_failed` of the MCAP.
    #[serde(default)]
    pub dropped_write_failed: u64,
    /// Idle samples left out by `logger.idle_rate_hz` (by design, not lost).
    #[serde(default)]
    pub skipped_idle: u64,
    /// Each stretch of failed writes.
    #[serde(default)]
    pub write_failures: Vec<WriteFailure>,
}

/// A stretch of samples the logger could not write (the disk full, an I/O error), after which it
/// wrote again (or the recording ended).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct WriteFailure {
    /// First cycle not written.
    pub first_cycle: u64,
    /// Last cycle not written.
    pub last_cycle: u64,
    /// Samples not written.
    pub samples: u64,
    /// The error.
    pub error: String,
    /// Whether writing resumed within the recording.
    pub resumed: bool,
}

/// Summary of a log.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The logger process (absent when made by `report` from a log).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub logger: Option<LoggerStats>,
    /// The files of the log.
    pub files: Vec<PartInfo>,
    /// The analysis.
    #[serde(flatten)]
    pub analysis: Analysis,
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

fn timing_row(md: &mut String, name: &str, t: &TimingStats) {
    writeln!(
        md,
        "| {name} | {} | {} | {} | {} | {} | {} | {} | {:.1} |",
        t.count,
        us(t.p50_ns),
        us(t.p90_ns),
        us(t.p99_ns),
        us(t.p999_ns),
        us(t.p9999_ns),
        us(t.max_ns),
        t.mean_ns / 1000.0
    )
    .unwrap();
}

/// `Some(v)` with `digits` (scaled by `k`), "—" for `None`.
fn some(v: Option<f64>, k: f64, digits: usize) -> String {
    v.map_or_else(|| "—".to_owned(), |v| format!("{:.digits$}", v * k))
}

fn opt(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "—".to_owned()
    }
}

impl Summary {
    /// The Markdown rendering.
    pub fn to_markdown(&self, title: &str) -> String {
        let a = &self.analysis;
        let c = &a.counts;
        let mut md = String::new();
        writeln!(md, "# {title}\n").unwrap();
        writeln!(md, "## Samples\n").unwrap();
        writeln!(md, "| | |\n|---|---|").unwrap();
        if let Some(l) = &self.logger {
            writeln!(
                md,
                "| started / stopped (UTC) | {} / {} ({}) |",
                l.started_utc, l.stopped_utc, l.stop_reason
            )
            .unwrap();
            writeln!(md, "| received from iceoryx2 | {} |", l.received).unwrap();
            writeln!(md, "| written to the log | {} |", l.written).unwrap();
            writeln!(
                md,
                "| dropped by the logger (queue full) | {} |",
                l.dropped_queue_full
            )
            .unwrap();
            if !l.recording.is_empty() {
                writeln!(md, "| recording | {} |", l.recording).unwrap();
            }
            writeln!(
                md,
                "| **not written (write failed: disk full, I/O)** | **{}** |",
                l.dropped_write_failed
            )
            .unwrap();
            if l.skipped_idle > 0 {
                writeln!(
                    md,
                    "| idle samples left out (logger.idle_rate_hz) | {} |",
                    l.skipped_idle
                )
                .unwrap();
            }
            for f in &l.write_failures {
                writeln!(
                    md,
                    "| write failed | cycles {}…{} ({} samples): {}{} |",
                    f.first_cycle,
                    f.last_cycle,
                    f.samples,
                    f.error,
                    if f.resumed { "; resumed" } else { "" }
                )
                .unwrap();
            }
        }
        writeln!(md, "| samples in the log | {} |", c.samples).unwrap();
        writeln!(
            md,
            "| cycles | {} … {} ({} expected) |",
            c.first_cycle.map_or("—".into(), |v| v.to_string()),
            c.last_cycle.map_or("—".into(), |v| v.to_string()),
            c.expected
        )
        .unwrap();
        writeln!(
            md,
            "| **gaps** | **{} ({} cycles missing)** |",
            c.gaps, c.missing
        )
        .unwrap();
        writeln!(
            md,
            "| repeats / daemon restarts | {} / {} |",
            c.repeats, c.restarts
        )
        .unwrap();
        writeln!(md, "| duration | {:.3} s |", c.duration_s).unwrap();
        if let Some(l) = &self.logger {
            writeln!(
                md,
                "| reader | {} wake-ups, at most {} samples per drain (subscriber buffer {}) |",
                l.reader_wakeups, l.max_drain_batch, l.subscriber_buffer
            )
            .unwrap();
            writeln!(
                md,
                "| queue | at most {} of {} samples waiting |",
                l.max_queue_depth, l.queue_capacity
            )
            .unwrap();
            writeln!(
                md,
                "| writer | {:.1} µs per sample mean, {:.1} p99, {:.0} max → capacity ≈ {:.0} samples/s |",
                l.write_us_mean, l.write_us_p99, l.write_us_max, l.writer_capacity_hz
            )
            .unwrap();
        }
        writeln!(md).unwrap();

        if !a.gaps.is_empty() {
            writeln!(md, "## Gaps (missing cycles)\n").unwrap();
            writeln!(md, "| first | last | cycles | cause | dropped by logger | after t (s) |\n|---|---|---|---|---|---|").unwrap();
            for g in &a.gaps {
                writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {:.3} |",
                    g.first_missing,
                    g.last_missing,
                    g.count,
                    g.cause.as_str(),
                    g.dropped_by_logger,
                    g.after_s
                )
                .unwrap();
            }
            if (a.gaps.len() as u64) < c.gaps {
                writeln!(md, "\n({} more not listed)", c.gaps - a.gaps.len() as u64).unwrap();
            }
            writeln!(md).unwrap();
        }

        writeln!(md, "## Exercise segments (Table-4 metrics)\n").unwrap();
        if a.segments.is_empty() {
            writeln!(
                md,
                "No segment: no Enabled stretch with a moving pose reference.\n"
            )
            .unwrap();
        }
        for s in &a.segments {
            writeln!(
                md,
                "### {}. {} — t = {:.3} s, {:.3} s (cycles {}–{})\n",
                s.index, s.name, s.start_s, s.duration_s, s.first_cycle, s.last_cycle
            )
            .unwrap();
            writeln!(
                md,
                "Dominant axis {} ({:.0} % of the motion), period {:.3} s ({}), {:.2} periods{}.\n",
                s.dominant_axis,
                100.0 * s.dominant_share,
                s.period_s,
                s.period_source.replace('_', " "),
                s.periods,
                if s.second_period_complete {
                    ""
                } else {
                    ", second period incomplete"
                }
            )
            .unwrap();
            writeln!(
                md,
                "| motor | max error (°) | stable convergence value (°) | convergence time (s) | max error after 1st period (°) |\n|---|---|---|---|---|"
            )
            .unwrap();
            for m in &s.motors {
                writeln!(
                    md,
                    "| {} | {:.4} | {:.4} | {} | {:.4} |",
                    motor_label(m.slot),
                    m.metrics.max_error_deg,
                    m.metrics.stable_deg,
                    opt(m.metrics.convergence_s, 3),
                    m.metrics.max_error_after_first_period_deg
                )
                .unwrap();
            }
            writeln!(
                md,
                "\n| motor | tracking figure (°) | paper max error (°) | ours / paper | within | within half | saturated while moving (%) | RMS current while moving (A) | command power > 50 Hz | max I²t |\n|---|---|---|---|---|---|---|---|---|---|"
            )
            .unwrap();
            for m in &s.motors {
                let q = &m.quality;
                let yes = |b: bool| if b { "yes" } else { "no" };
                writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                    motor_label(m.slot),
                    some(q.tracking_deg, 1.0, 4),
                    q.paper
                        .map_or("—".to_owned(), |p| p.paper_max_error_deg.to_string()),
                    some(q.paper.map(|p| p.ratio), 1.0, 2),
                    q.paper.map_or("—", |p| yes(p.within)),
                    q.paper.map_or("—", |p| yes(p.within_half)),
                    some(q.saturation_frac, 100.0, 1),
                    some(q.rms_current_moving_a, 1.0, 3),
                    some(q.hf_power_frac, 1.0, 3),
                    some(q.max_i2t_frac, 1.0, 3)
                )
                .unwrap();
            }
            for p in &s.pose {
                writeln!(
                    md,
                    "\n{} leg: amplitude α/β/γ {:.2}/{:.2}/{:.2}°, max |pose ref − FK| α/β/γ {:.4}/{:.4}/{:.4}°",
                    p.leg,
                    p.amplitude_deg[0],
                    p.amplitude_deg[1],
                    p.amplitude_deg[2],
                    p.max_pose_error_deg[0],
                    p.max_pose_error_deg[1],
                    p.max_pose_error_deg[2]
                )
                .unwrap();
            }
            writeln!(md).unwrap();
        }
        writeln!(
            md,
            "Definitions (as `hiprehab_core::sim::motor_metrics`, the paper's Table 4): max error = largest |e|; \
             stable convergence value = mean |e| over the second period [P, 2P); convergence time = first t \
             after the first-period error peak with |e| ≤ the stable value (0 if never above it). t from the \
             segment start, P from the reference's mid-line crossings.\n"
        )
        .unwrap();
        writeln!(
            md,
            "Control quality (as `hiprehab_core::quality`, the same in `hiprehab sim`): tracking figure = median over the \
             whole periods after the first of each period's max |e| (P from crossings only), against the paper's Table-4 \
             max error of that motor and motion ({}° bounds a 0 cell); moving = the leg's largest |reference velocity| > \
             {} rad/s; saturated = |u| within {} V of u_max = {} V or |u_unsat| beyond it; command power > {} Hz = \
             spectral power of u above {} Hz over its total (mean removed, Hann window over the segment).\n",
            hiprehab_core::quality::PAPER_ZERO_BOUND_DEG,
            hiprehab_core::quality::MOVING_REF_SPEED_RAD_S,
            hiprehab_core::quality::SATURATION_EPS_V,
            a.config.u_max_v,
            hiprehab_core::quality::HF_CUTOFF_HZ,
            hiprehab_core::quality::HF_CUTOFF_HZ
        )
        .unwrap();

        writeln!(md, "## Timing (µs)\n").unwrap();
        writeln!(md, "| quantity | samples | p50 | p90 | p99 | p99.9 | p99.99 | max | mean |\n|---|---|---|---|---|---|---|---|---|").unwrap();
        timing_row(&mut md, "wake latency", &a.timing.wake_latency_ns);
        timing_row(&mut md, "compute", &a.timing.compute_ns);
        timing_row(&mut md, "round trip", &a.timing.round_trip_ns);
        timing_row(&mut md, "feedback age", &a.timing.feedback_age_ns);
        writeln!(md).unwrap();

        writeln!(md, "## Drive-reported motor faults\n").unwrap();
        if a.motor_fault_onsets == 0 {
            writeln!(md, "None.\n").unwrap();
        } else {
            writeln!(
                md,
                "{} onsets (a drive that stopped itself for one sample and resumed is listed too).\n",
                a.motor_fault_onsets
            )
            .unwrap();
            writeln!(
                md,
                "| t (s) | cycle | motor | state | new |\n|---|---|---|---|---|"
            )
            .unwrap();
            for e in a.motor_fault_events.iter().take(MARKDOWN_ROWS) {
                writeln!(
                    md,
                    "| {:.3} | {} | {} | {} | {} |",
                    e.t_s,
                    e.cycle,
                    e.motor,
                    e.state,
                    e.new_faults.join(", ")
                )
                .unwrap();
            }
            if a.motor_fault_events.len() > MARKDOWN_ROWS {
                writeln!(
                    md,
                    "\n… {} more in the JSON summary.",
                    a.motor_fault_events.len() - MARKDOWN_ROWS
                )
                .unwrap();
            }
            writeln!(md).unwrap();
        }

        writeln!(md, "## State and fault events\n").unwrap();
        if a.fault_events.is_empty() {
            writeln!(md, "None.\n").unwrap();
        } else {
            writeln!(
                md,
                "| t (s) | cycle | from | to | faults | new |\n|---|---|---|---|---|---|"
            )
            .unwrap();
            for e in &a.fault_events {
                writeln!(
                    md,
                    "| {:.3} | {} | {} | {} | {} | {} |",
                    e.t_s,
                    e.cycle,
                    e.from_state.as_deref().unwrap_or("—"),
                    e.to_state,
                    if e.faults.is_empty() {
                        "none".to_owned()
                    } else {
                        e.faults.join(", ")
                    },
                    e.new_faults.join(", ")
                )
                .unwrap();
            }
            writeln!(md).unwrap();
        }
        let k = &a.counters;
        writeln!(
            md,
            "## Daemon counters (last sample{})\n",
            if k.reset_seen {
                "; a reset was seen"
            } else {
                ""
            }
        )
        .unwrap();
        writeln!(
            md,
            "cycles {}, deadline misses {} (+{} in the log), overruns {}, stale feedback {}, setpoints accepted {} / rejected {}, fault events {}\n",
            k.last.cycles,
            k.last.deadline_misses,
            k.last.deadline_misses.saturating_sub(k.first.deadline_misses),
            k.last.overruns,
            k.last.stale_feedback,
            k.last.accepted_setpoints,
            k.last.rejected_setpoints,
            k.last.fault_events
        )
        .unwrap();
        if !self.files.is_empty() {
            writeln!(md, "## Files\n").unwrap();
            writeln!(md, "| file | samples | cycles | bytes |\n|---|---|---|---|").unwrap();
            for p in &self.files {
                let name = p.mcap.file_name().unwrap_or_default().to_string_lossy();
                writeln!(
                    md,
                    "| {name} | {} | {}–{} | {} |",
                    p.samples,
                    p.first_cycle.unwrap_or(0),
                    p.last_cycle.unwrap_or(0),
                    p.mcap_bytes
                )
                .unwrap();
                if let Some(c) = &p.csv {
                    writeln!(
                        md,
                        "| {} | {} | | {} |",
                        c.file_name().unwrap_or_default().to_string_lossy(),
                        p.samples,
                        p.csv_bytes
                    )
                    .unwrap();
                }
            }
        }
        let _ = MOTOR_NAMES;
        md
    }

    /// The control-quality figures in a compact console table: per segment and motor the
    /// tracking figure against the paper's Table-4 cell, saturation, RMS current while moving,
    /// HF power fraction and the largest I²t; then the run's feedback age.
    pub fn quality_text(&self) -> String {
        let a = &self.analysis;
        let mut s = String::new();
        writeln!(s, "control quality (hiprehab_core::quality)").unwrap();
        writeln!(
            s,
            "{:<14} {:<14} {:>9} {:>7} {:>6} {:>11} {:>7} {:>8} {:>7} {:>6}",
            "segment",
            "motor",
            "track (°)",
            "paper",
            "ratio",
            "within",
            "sat %",
            "I rms A",
            "HF>50",
            "I²t"
        )
        .unwrap();
        for seg in &a.segments {
            for m in &seg.motors {
                let q = &m.quality;
                let within = q.paper.map_or("—", |p| {
                    if p.within_half {
                        "yes (½)"
                    } else if p.within {
                        "yes"
                    } else {
                        "no"
                    }
                });
                writeln!(
                    s,
                    "{:<14} {:<14} {:>9} {:>7} {:>6} {:>11} {:>7} {:>8} {:>7} {:>6}",
                    format!("{}. {}", seg.index, seg.name),
                    motor_label(m.slot),
                    some(q.tracking_deg, 1.0, 4),
                    q.paper
                        .map_or("—".to_owned(), |p| p.paper_max_error_deg.to_string()),
                    some(q.paper.map(|p| p.ratio), 1.0, 2),
                    within,
                    some(q.saturation_frac, 100.0, 1),
                    some(q.rms_current_moving_a, 1.0, 3),
                    some(q.hf_power_frac, 1.0, 3),
                    some(q.max_i2t_frac, 1.0, 3)
                )
                .unwrap();
            }
        }
        if a.segments.is_empty() {
            writeln!(s, "no exercise segment").unwrap();
        }
        let f = &a.timing.feedback_age_ns;
        if f.count == 0 {
            writeln!(s, "feedback age: no sample with feedback").unwrap();
        } else {
            writeln!(
                s,
                "feedback age (µs): p50 {} p99 {} max {} ({} samples)",
                us(f.p50_ns),
                us(f.p99_ns),
                us(f.max_ns),
                f.count
            )
            .unwrap();
        }
        s
    }

    /// Writes `<md>` and `<json>`.
    pub fn write(&self, md_path: &Path, json_path: &Path, title: &str) -> Result<()> {
        std::fs::write(md_path, self.to_markdown(title))
            .with_context(|| format!("cannot write {}", md_path.display()))?;
        let json = serde_json::to_string_pretty(self)?;
        std::fs::write(json_path, json)
            .with_context(|| format!("cannot write {}", json_path.display()))?;
        Ok(())
    }

    /// One line per gap for stderr, plus the totals line.
    pub fn gap_report(&self) -> String {
        let c = &self.analysis.counts;
        let mut s = String::new();
        if let Some(l) = &self.logger {
            writeln!(
                s,
                "hiprehab-logger: received {} samples, wrote {}, dropped {} (queue full), {} not written (write failed); {} gap(s), {} cycle(s) missing",
                l.received, l.written, l.dropped_queue_full, l.dropped_write_failed, c.gaps, c.missing
            )
            .unwrap();
        } else {
            writeln!(
                s,
                "{} samples, {} gap(s), {} cycle(s) missing",
                c.samples, c.gaps, c.missing
            )
            .unwrap();
        }
        for g in self.analysis.gaps.iter().take(50) {
            writeln!(
                s,
                "  gap: cycles {}..={} ({} missing, {}) after t = {:.3} s",
                g.first_missing,
                g.last_missing,
                g.count,
                g.cause.as_str(),
                g.after_s
            )
            .unwrap();
        }
        if self.analysis.gaps.len() > 50 {
            writeln!(s, "  … {} more gaps in the summary", c.gaps - 50).unwrap();
        }
        s
    }
}
