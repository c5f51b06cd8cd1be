//! Streaming analysis of a telemetry log: gap detection by the cycle counter, state and fault
//! events, timing percentiles, motion segments and the paper's Table-4 metrics per segment and
//! motor. The logger feeds every sample it writes; [`crate::report`] feeds the samples it reads
//! back, so the summary of a run and the report of its log agree.
//!
//! # Gaps
//!
//! The daemon's `cycle` is +1 per executed cycle (`hiprehabd` counts executed cycles; skipped
//! periods are counted in `counters.overruns`, not by skipping numbers), so every missing number
//! between two consecutive samples is a lost sample. Each gap is a range of missing cycles with a
//! cause: `queue_overflow` (the logger's own disk queue was full and it dropped them, recorded by
//! the reader thread when it happens), `not_received` (they never reached the logger: the
//! subscriber buffer overflowed because the reader did not keep up, or the daemon could not
//! publish), or `mixed`. A cycle number lower than the previous one is a `restart` of the daemon
//! (not a gap); an equal one a `repeat`.
//!
//! # Segments and the Table-4 metrics
//!
//! The planner writes nothing into telemetry, so exercises are found in the data: an *Enabled
//! run* is a stretch of consecutive samples in state Enabled; inside it, the *motion* is where the
//! pose reference moves (|Δ pose_ref| > 0 between consecutive samples), with pauses shorter than
//! [`AnalyzerConfig::min_pause_s`] bridged and motions shorter than
//! [`AnalyzerConfig::min_motion_s`] dropped. A motion is split where its dominant axis (the axis
//! carrying most of |Δ pose_ref| in blocks of [`AnalyzerConfig::axis_block_s`]) changes for at
//! least [`AnalyzerConfig::min_axis_run_s`]. A segment is named by its dominant axis when that axis
//! carries at least [`AnalyzerConfig::dominant_share`] of the motion: α → `flexion`
//! (flexion/extension, about X), β → `abduction` (abduction/adduction, about Y; on the right leg
//! β > 0 is adduction, docs/CONVENTIONS.md), γ → `rotation` (internal/external, about Z); otherwise
//! `mixed`. With `--exercise-marks`, the marked intervals replace the automatic motion detection.
//!
//! Per segment and motor, with t the scheduled time of the cycle from the segment start
//! ((cycle − first cycle) × period, like the simulation's t = k·dt) and the period P of the
//! reference estimated from the crossings of its mid-line on the dominant axis (2 × the median
//! interval between crossings, hysteresis 10 % of the half range; without two crossings P is
//! taken as half the segment), the metrics are exactly those of `hiprehab_core::sim::motor_metrics`
//! (`daemon/core/src/sim.rs`, the paper's Table 4):
//!
//! * **max error**: the largest |e| over the segment (deg);
//! * **stable convergence value**: the mean |e| over the second period, t ∈ [P, 2P) (deg);
//! * **convergence time**: the first t at or after the error peak of the first period at which
//!   |e| ≤ the stable value (s); 0 when |e| never exceeds the stable value; none (NaN → `null`)
//!   when it never gets there;
//! * also the largest |e| after the first period (deg).
//!
//! A segment shorter than 2P has an incomplete second period (`second_period_complete: false`);
//! the stable value is then the mean over [P, end).
//!
//! # Control quality
//!
//! Per segment and motor also the figures of `hiprehab_core::quality` (daemon/core/src/quality.rs, one
//! definition for the simulation, the logs and the stack tests), over the segment's samples with
//! the same t: the **tracking figure** (median over the whole periods after the first of each
//! period's max |e|; only with a period estimated from crossings) and, for a `flexion`,
//! `abduction` or `rotation` segment, its comparison with the paper's Table-4 max-error cell of
//! that motor (0.05° bounds a 0 cell); the **saturation fraction** and the **RMS current** of the
//! moving samples (moving: the largest |ref_vel_rad_s| of the leg's motors above
//! `hiprehab_core::quality::MOVING_REF_SPEED_RAD_S`; the rail is [`AnalyzerConfig::u_max_v`]); the
//! **HF power fraction** of `u_v` (spectral power above 50 Hz over the total, mean removed, Hann
//! window over the segment); the largest `i2t_frac`. Per run, the **feedback age**
//! (`Telemetry.feedback_age_ns`, non-zero samples) is a fourth timing distribution, kept like the
//! other three in an HdrHistogram (3 significant digits), so a long run needs no more memory.

use std::collections::HashMap;

use hdrhistogram::Histogram;
use hiprehab_shm::{
    active_legs, active_motor_slots, fault_names, motor_fault, Counters, FaultBits, MotorFaultBits,
    State, Telemetry, MAX_MOTORS,
};

use serde::{Deserialize, Serialize};

use anyhow::Context as _;

use crate::record::{motor_label, state_name, AXIS_NAMES, LEG_NAMES, MOTOR_NAMES};
use hiprehab_core::quality::{self, MotorSignals, PaperMotion};

/// Thresholds of the segmentation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnalyzerConfig {
    /// Nominal control period, s (`robot.period_s`).
    pub period_s: f64,
    /// Motions shorter than this are not segments, s.
    pub min_motion_s: f64,
    /// Pauses of the reference shorter than this do not end a motion, s.
    pub min_pause_s: f64,
    /// Block length of the dominant-axis classification, s.
    pub axis_block_s: f64,
    /// A change of the dominant axis must last this long to split a motion, s.
    pub min_axis_run_s: f64,
    /// Share of |Δ pose_ref| the dominant axis needs to name the segment after it.
    pub dominant_share: f64,
    /// An Enabled run longer than this is analysed in pieces of this length (bounds memory), s.
    pub max_run_s: f64,
    /// A |Δ pose_ref| (sum over axes and legs, rad) above this between consecutive samples
    /// counts as motion.
    pub motion_eps_rad: f64,
    /// The command's rail, V (`controller.u_max_v`): the saturation fraction counts samples at it.
    #[serde(default = "default_u_max_v")]
    pub u_max_v: f64,
}

/// The controller's default rail (`hiprehab_core::controller::ControllerConfig::default().u_max_v`), V.
pub fn default_u_max_v() -> f64 {
    hiprehab_core::controller::ControllerConfig::default().u_max_v
}

impl Default for AnalyzerConfig {
    fn default() -> Self {
        AnalyzerConfig {
            period_s: 0.001,
            min_motion_s: 0.2,
            min_pause_s: 0.5,
            axis_block_s: 0.1,
            min_axis_run_s: 0.5,
            dominant_share: 0.8,
            max_run_s: 600.0,
            motion_eps_rad: 1e-9,
            u_max_v: default_u_max_v(),
        }
    }
}

/// A user-given exercise interval (`--exercise-marks`), seconds from the first sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExerciseMark {
    /// Name of the exercise.
    pub name: String,
    /// Start, s since the first logged sample.
    pub start_s: f64,
    /// End, s since the first logged sample.
    pub end_s: f64,
}

/// Parses an exercise-marks file: one `name,start_s,end_s` per line (seconds since the first
/// logged sample), `#` comments and blank lines ignored, an optional `name,start_s,end_s` header.
/// Read by [`crate::record::csv_lines`]: quoted fields (a name with a comma), a UTF-8 BOM, CRLF.
pub fn parse_marks(text: &str) -> anyhow::Result<Vec<ExerciseMark>> {
    let mut out = Vec::new();
    for (i, (n, rec)) in crate::record::csv_lines(text, Some('#')).enumerate() {
        let f = rec.context("marks")?;
        if i == 0 && f.first().map(String::as_str) == Some("name") {
            continue;
        }
        let [name, start_s, end_s] = &f[..] else {
            anyhow::bail!("marks line {n}: expected name,start_s,end_s");
        };
        let num = |v: &str| {
            v.parse::<f64>()
                .map_err(|e| anyhow::anyhow!("marks line {n}: {v:?}: {e}"))
        };
        let (start_s, end_s) = (num(start_s)?, num(end_s)?);
        anyhow::ensure!(end_s > start_s, "marks line {n}: end before start");
        out.push(ExerciseMark {
            name: name.to_owned(),
            start_s,
            end_s,
        });
    }
    Ok(out)
}

/// Why cycles are missing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GapCause {
    /// The logger's in-memory queue was full (disk too slow for too long): dropped by the logger.
    QueueOverflow,
    /// Never received: lost before the logger (subscriber buffer overflow, not published).
    NotReceived,
    /// Partly both.
    Mixed,
    /// Received, but writing failed (disk full, I/O error): the logger counted and dropped them.
    WriteFailed,
}

impl GapCause {
    /// snake_case name.
    pub fn as_str(self) -> &'static str {
        match self {
            GapCause::QueueOverflow => "queue_overflow",
            GapCause::NotReceived => "not_received",
            GapCause::Mixed => "mixed",
            GapCause::WriteFailed => "write_failed",
        }
    }

    /// Parses [`GapCause::as_str`].
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "queue_overflow" => Some(GapCause::QueueOverflow),
            "not_received" => Some(GapCause::NotReceived),
            "mixed" => Some(GapCause::Mixed),
            "write_failed" => Some(GapCause::WriteFailed),
            _ => None,
        }
    }
}

/// A range of missing cycles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gap {
    /// First missing cycle.
    pub first_missing: u64,
    /// Last missing cycle.
    pub last_missing: u64,
    /// Missing cycles (`last − first + 1`).
    pub count: u64,
    /// Of these, dropped by the logger's queue.
    pub dropped_by_logger: u64,
    /// Cause.
    pub cause: GapCause,
    /// Time of the last sample before the gap, s since the first sample.
    pub after_s: f64,
    /// Timestamp of the sample after the gap, ns (`None` for a gap at the end of the log).
    pub next_timestamp_ns: Option<u64>,
}

/// A state change or a change of the latched fault bits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultEvent {
    /// Cycle of the first sample with the new state/faults.
    pub cycle: u64,
    /// s since the first sample.
    pub t_s: f64,
    /// Previous state (`None` for the first sample).
    pub from_state: Option<String>,
    /// New state.
    pub to_state: String,
    /// Latched fault bits.
    pub fault_bits: u32,
    /// Names of the latched faults.
    pub faults: Vec<String>,
    /// Names of faults that were not latched before.
    pub new_faults: Vec<String>,
}

/// A drive-reported motor fault bit ([`hiprehab_shm::motor_fault`]) that appeared in the
/// feedback of one motor. Also the ones the daemon tolerates (a drive that stopped itself for one
/// sample and resumed with the next command): nothing the drives report goes unrecorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotorFaultEvent {
    /// Cycle of the first sample with the new bits.
    pub cycle: u64,
    /// s since the first sample.
    pub t_s: f64,
    /// Motor (`right1` …).
    pub motor: String,
    /// Daemon state in that sample.
    pub state: String,
    /// The motor's fault bits in that sample.
    pub bits: u32,
    /// Names of the bits that were not set in the previous sample.
    pub new_faults: Vec<String>,
}

/// One stretch of constant state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateRun {
    /// State name.
    pub state: String,
    /// First cycle.
    pub first_cycle: u64,
    /// Last cycle.
    pub last_cycle: u64,
    /// Start, s since the first sample.
    pub start_s: f64,
    /// End (last sample), s since the first sample.
    pub end_s: f64,
}

/// Percentiles of one timing quantity, ns.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TimingStats {
    /// Samples (round trip: only cycles with a round trip, i.e. non-zero).
    pub count: u64,
    /// Minimum.
    pub min_ns: u64,
    /// Mean.
    pub mean_ns: f64,
    /// Median.
    pub p50_ns: u64,
    /// 90th percentile.
    pub p90_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// 99.9th percentile.
    pub p999_ns: u64,
    /// 99.99th percentile.
    pub p9999_ns: u64,
    /// Maximum.
    pub max_ns: u64,
}

impl TimingStats {
    /// From an HdrHistogram (3 significant digits: values within 0.1 %).
    pub fn from_histogram(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return TimingStats::default();
        }
        TimingStats {
            count: h.len(),
            min_ns: h.min(),
            mean_ns: h.mean(),
            p50_ns: h.value_at_quantile(0.5),
            p90_ns: h.value_at_quantile(0.9),
            p99_ns: h.value_at_quantile(0.99),
            p999_ns: h.value_at_quantile(0.999),
            p9999_ns: h.value_at_quantile(0.9999),
            max_ns: h.max(),
        }
    }
}

/// The three timing distributions of the daemon's cycles.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Actual − scheduled wake-up.
    pub wake_latency_ns: TimingStats,
    /// Wake-up → command published.
    pub compute_ns: TimingStats,
    /// Command published → feedback received (non-zero samples only).
    pub round_trip_ns: TimingStats,
    /// Feedback age: wake-up − the drives' sampling time of the feedback used (non-zero samples
    /// only).
    #[serde(default)]
    pub feedback_age_ns: TimingStats,
}

/// Table-4 metrics of one motor in one segment (definitions: module docs, `sim::motor_metrics`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MotorMetrics {
    /// Largest |e| (deg).
    pub max_error_deg: f64,
    /// Stable convergence value: mean |e| over the second period (deg).
    pub stable_deg: f64,
    /// Convergence time (s); `None` if |e| never falls to the stable value after the peak.
    #[serde(with = "nan_none")]
    pub convergence_s: f64,
    /// Largest |e| after the first period (deg).
    pub max_error_after_first_period_deg: f64,
}

mod nan_none {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// The Table-4 metrics over samples `(t_s from the motion start, |e| in deg)` of a reference
/// with period `period_s`: the same definitions, loop and tie-breaking as
/// `hiprehab_core::sim::motor_metrics` (daemon/core/src/sim.rs).
pub fn motor_metrics(
    samples: impl Iterator<Item = (f64, f64)> + Clone,
    period_s: f64,
) -> MotorMetrics {
    let mut out = MotorMetrics::default();
    let (mut sum, mut count) = (0.0, 0usize);
    let mut peak_t = 0.0;
    for (t, e) in samples.clone() {
        if e > out.max_error_deg {
            out.max_error_deg = e;
            if t < period_s {
                peak_t = t;
            }
        }
        if t >= period_s && t < 2.0 * period_s {
            sum += e;
            count += 1;
        }
        if t >= period_s {
            out.max_error_after_first_period_deg = out.max_error_after_first_period_deg.max(e);
        }
    }
    out.stable_deg = if count > 0 { sum / count as f64 } else { 0.0 };
    out.convergence_s = samples
        .filter(|(t, e)| *t >= peak_t && *e <= out.stable_deg)
        .map(|(t, _)| {
            if out.max_error_deg <= out.stable_deg {
                0.0
            } else {
                t
            }
        })
        .next()
        .unwrap_or(f64::NAN);
    out
}

/// Our tracking figure against the paper's Table-4 max-error cell (`hiprehab_core::quality::compare_deg`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PaperComparison {
    /// The paper's max error of this motor in this motion (deg).
    pub paper_max_error_deg: f64,
    /// The bound: the cell, 0.05° for a 0 cell (deg).
    pub bound_deg: f64,
    /// tracking figure / bound.
    pub ratio: f64,
    /// tracking figure ≤ bound.
    pub within: bool,
    /// tracking figure ≤ bound / 2.
    pub within_half: bool,
}

/// Control-quality figures of one motor in a segment (module docs, `hiprehab_core::quality`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SegmentQuality {
    /// Median over the whole periods after the first of each period's max |e| (deg).
    pub tracking_deg: Option<f64>,
    /// Against the paper's cell (named Table-4 motions only).
    pub paper: Option<PaperComparison>,
    /// Share of the moving samples at the rail.
    pub saturation_frac: Option<f64>,
    /// RMS current of the moving samples (A).
    pub rms_current_moving_a: Option<f64>,
    /// Spectral power of `u_v` above 50 Hz over its total.
    pub hf_power_frac: Option<f64>,
    /// Largest `i2t_frac` in the segment.
    pub max_i2t_frac: Option<f64>,
    /// Moving samples.
    pub moving_samples: usize,
}

/// Metrics of one motor in a segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentMotor {
    /// Motor slot (0..6).
    pub slot: usize,
    /// JSON name (`right1`).
    pub name: String,
    /// Table-4 metrics.
    #[serde(flatten)]
    pub metrics: MotorMetrics,
    /// Control-quality figures.
    #[serde(default)]
    pub quality: SegmentQuality,
}

/// Pose tracking of one leg in a segment: max |pose_ref − pose_fk| per axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentPose {
    /// Leg name.
    pub leg: String,
    /// Max |α_ref − α_fk|, |β_ref − β_fk|, |γ_ref − γ_fk| (deg).
    pub max_pose_error_deg: [f64; 3],
    /// Peak-to-peak/2 of the reference per axis (deg).
    pub amplitude_deg: [f64; 3],
}

/// One exercise segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// 1-based index in the log.
    pub index: usize,
    /// `flexion`, `abduction`, `rotation`, `mixed`, or the mark's name.
    pub name: String,
    /// Dominant axis (`alpha`, `beta`, `gamma`).
    pub dominant_axis: String,
    /// Share of |Δ pose_ref| on the dominant axis.
    pub dominant_share: f64,
    /// `motion` (detected) or `mark` (from --exercise-marks).
    pub source: String,
    /// First cycle.
    pub first_cycle: u64,
    /// Last cycle.
    pub last_cycle: u64,
    /// Samples in the segment.
    pub samples: usize,
    /// Start, s since the first sample.
    pub start_s: f64,
    /// Duration, s.
    pub duration_s: f64,
    /// Period of the reference used for the metrics, s.
    pub period_s: f64,
    /// `crossings` (estimated) or `half_segment` (assumed).
    pub period_source: String,
    /// Periods covered (duration / period).
    pub periods: f64,
    /// Whether the segment contains the full second period.
    pub second_period_complete: bool,
    /// Per motor.
    pub motors: Vec<SegmentMotor>,
    /// Per leg.
    pub pose: Vec<SegmentPose>,
}

/// The name of a segment whose dominant axis is `axis` (0 α, 1 β, 2 γ).
pub fn axis_motion_name(axis: usize) -> &'static str {
    ["flexion", "abduction", "rotation"][axis]
}

/// Counts of what the log holds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SampleCounts {
    /// Samples analysed (= written to the log).
    pub samples: u64,
    /// First cycle.
    pub first_cycle: Option<u64>,
    /// Last cycle.
    pub last_cycle: Option<u64>,
    /// Cycles expected between first and last (per daemon run, summed over restarts).
    pub expected: u64,
    /// Missing cycles (sum over gaps).
    pub missing: u64,
    /// Gaps.
    pub gaps: u64,
    /// Samples whose cycle repeated the previous one.
    pub repeats: u64,
    /// Times the cycle counter went back (daemon restarts).
    pub restarts: u64,
    /// Duration covered, s (first → last timestamp).
    pub duration_s: f64,
}

/// Daemon counters at the first and last sample.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CounterSummary {
    /// At the first sample.
    pub first: CountersOut,
    /// At the last sample.
    pub last: CountersOut,
    /// `true` if some counter went down (a ResetStats or restart in between: use `last`).
    pub reset_seen: bool,
}

/// [`Counters`] for the summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct CountersOut {
    pub cycles: u64,
    pub deadline_misses: u64,
    pub overruns: u64,
    pub rejected_setpoints: u64,
    pub stale_feedback: u64,
    pub accepted_setpoints: u64,
    pub feedback_received: u64,
    pub fault_events: u64,
}

impl From<&Counters> for CountersOut {
    fn from(c: &Counters) -> Self {
        CountersOut {
            cycles: c.cycles,
            deadline_misses: c.deadline_misses,
            overruns: c.overruns,
            rejected_setpoints: c.rejected_setpoints,
            stale_feedback: c.stale_feedback,
            accepted_setpoints: c.accepted_setpoints,
            feedback_received: c.feedback_received,
            fault_events: c.fault_events,
        }
    }
}

/// Most gap / event / state-run entries listed (all are counted).
pub const MAX_LISTED: usize = 10_000;

/// The analysis part of a summary.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Analysis {
    /// Sample and gap counts.
    pub counts: SampleCounts,
    /// Gap ranges (at most [`MAX_LISTED`]).
    pub gaps: Vec<Gap>,
    /// Timing percentiles.
    pub timing: Timing,
    /// State changes and fault changes (at most [`MAX_LISTED`]).
    pub fault_events: Vec<FaultEvent>,
    /// State timeline (at most [`MAX_LISTED`]).
    pub state_runs: Vec<StateRun>,
    /// Onsets of drive-reported motor fault bits, per motor (at most [`MAX_LISTED`]).
    #[serde(default)]
    pub motor_fault_events: Vec<MotorFaultEvent>,
    /// Number of such onsets (all counted, also beyond [`MAX_LISTED`]).
    #[serde(default)]
    pub motor_fault_onsets: u64,
    /// Exercise segments with their Table-4 metrics.
    pub segments: Vec<Segment>,
    /// Daemon counters.
    pub counters: CounterSummary,
    /// Leg mask of the last sample.
    pub leg_mask: u8,
    /// CLOCK_MONOTONIC timestamp of the first sample (t = 0 of every `*_s` field), ns.
    pub t0_ns: u64,
    /// The segmentation thresholds used.
    pub config: AnalyzerConfig,
}

#[derive(Debug, Clone, Copy)]
struct RunRec {
    cycle: u64,
    t_s: f64,
    e_rad: [f32; MAX_MOTORS],
    u_v: [f32; MAX_MOTORS],
    u_unsat_v: [f32; MAX_MOTORS],
    current_a: [f32; MAX_MOTORS],
    ref_vel_rad_s: [f32; MAX_MOTORS],
    i2t_frac: [f32; MAX_MOTORS],
    pose_ref: [[f64; 3]; 2],
    pose_fk: [[f32; 3]; 2],
}

/// Streaming analyser: [`Analyzer::push`] every sample in log order, then [`Analyzer::finish`].
pub struct Analyzer {
    cfg: AnalyzerConfig,
    marks: Vec<ExerciseMark>,
    out: Analysis,
    last: Option<Telemetry>,
    run_start_cycle: u64,
    run: Vec<RunRec>,
    run_leg_mask: u8,
    hist: [Histogram<u64>; 3],
    age_hist: Histogram<u64>,
    known_drops: Vec<(u64, u64)>,
    known_causes: HashMap<u64, GapCause>,
    counter_first: Option<Counters>,
}

fn t_rel(ts: u64, t0: u64) -> f64 {
    ts.saturating_sub(t0) as f64 * 1e-9
}

impl Analyzer {
    /// A new analyser.
    pub fn new(cfg: AnalyzerConfig, marks: Vec<ExerciseMark>) -> Self {
        let h = || Histogram::<u64>::new(3).expect("histogram");
        Analyzer {
            out: Analysis {
                config: cfg.clone(),
                ..Default::default()
            },
            cfg,
            marks,
            last: None,
            run_start_cycle: 0,
            run: Vec::new(),
            run_leg_mask: 0,
            hist: [h(), h(), h()],
            age_hist: h(),
            known_drops: Vec::new(),
            known_causes: HashMap::new(),
            counter_first: None,
        }
    }

    /// Records that the logger dropped cycles `first..=last` itself (queue overflow); must be
    /// called before the first sample after them is pushed.
    pub fn note_dropped(&mut self, first: u64, last: u64) {
        match self.known_drops.last_mut() {
            // contiguous with or overlapping the last range (the logger re-notes a growing one)
            Some((f, l)) if first >= *f && first <= *l + 1 => *l = (*l).max(last),
            _ => self.known_drops.push((first, last)),
        }
    }

    /// Records the cause of the gap starting at `first_missing` as written by the logger (used
    /// when re-analysing a log that has the logger's gap events).
    pub fn note_gap_cause(&mut self, first_missing: u64, cause: GapCause) {
        self.known_causes.insert(first_missing, cause);
    }

    /// The timing histograms (wake latency, compute, round trip), ns.
    pub fn histograms(&self) -> &[Histogram<u64>; 3] {
        &self.hist
    }

    /// t = 0 of the analysis (timestamp of the first sample), ns; 0 before the first sample.
    pub fn t0_ns(&self) -> u64 {
        self.out.t0_ns
    }

    /// Gaps found so far (the logger prints and logs each new one).
    pub fn gaps(&self) -> &[Gap] {
        &self.out.gaps
    }

    /// Samples pushed.
    pub fn samples(&self) -> u64 {
        self.out.counts.samples
    }

    fn dropped_in(&self, first: u64, last: u64) -> u64 {
        self.known_drops
            .iter()
            .map(|&(a, b)| {
                let lo = a.max(first);
                let hi = b.min(last);
                if hi >= lo {
                    hi - lo + 1
                } else {
                    0
                }
            })
            .sum()
    }

    fn record_gap(&mut self, first: u64, last: u64, after_s: f64, next_ts: Option<u64>) -> Gap {
        let count = last - first + 1;
        let dropped = self.dropped_in(first, last);
        let cause = if let Some(c) = self.known_causes.get(&first) {
            *c
        } else if dropped == count {
            GapCause::QueueOverflow
        } else if dropped == 0 {
            GapCause::NotReceived
        } else {
            GapCause::Mixed
        };
        let gap = Gap {
            first_missing: first,
            last_missing: last,
            count,
            dropped_by_logger: dropped,
            cause,
            after_s,
            next_timestamp_ns: next_ts,
        };
        self.out.counts.gaps += 1;
        self.out.counts.missing += count;
        if self.out.gaps.len() < MAX_LISTED {
            self.out.gaps.push(gap.clone());
        }
        gap
    }

    /// Analyses one sample. Returns the gap that ends at this sample, if any.
    pub fn push(&mut self, t: &Telemetry) -> Option<Gap> {
        let mut gap = None;
        let first = self.last.is_none();
        if first {
            self.out.t0_ns = t.timestamp_ns;
            self.out.counts.first_cycle = Some(t.cycle);
            self.out.counts.expected = 1;
            self.counter_first = Some(t.counters);
        }
        let t_s = t_rel(t.timestamp_ns, self.out.t0_ns);
        let mut restart = false;
        if let Some(prev) = self.last {
            if t.cycle == prev.cycle {
                self.out.counts.repeats += 1;
                self.out.counts.samples += 1;
                return None;
            } else if t.cycle < prev.cycle {
                self.out.counts.restarts += 1;
                self.out.counts.expected += 1;
                restart = true;
            } else {
                self.out.counts.expected += t.cycle - prev.cycle;
                if t.cycle > prev.cycle + 1 {
                    let after_s = t_rel(prev.timestamp_ns, self.out.t0_ns);
                    gap = Some(self.record_gap(
                        prev.cycle + 1,
                        t.cycle - 1,
                        after_s,
                        Some(t.timestamp_ns),
                    ));
                }
            }
        }
        self.out.counts.samples += 1;
        self.out.counts.last_cycle = Some(t.cycle);
        self.out.counts.duration_s = t_s;
        self.out.leg_mask = t.leg_mask;

        // timing
        let _ = self.hist[0].record(t.wake_latency_ns);
        let _ = self.hist[1].record(t.compute_ns);
        if t.round_trip_ns != 0 {
            let _ = self.hist[2].record(t.round_trip_ns);
        }
        if t.feedback_age_ns != 0 {
            let _ = self.age_hist.record(t.feedback_age_ns);
        }

        // counters
        if let Some(prev) = &self.last {
            let (a, b) = (&prev.counters, &t.counters);
            if b.cycles < a.cycles
                || b.deadline_misses < a.deadline_misses
                || b.fault_events < a.fault_events
            {
                self.out.counters.reset_seen = true;
            }
        }

        // state and faults
        let state_changed = self.last.is_none_or(|p| p.state != t.state || restart);
        let faults_changed = self.last.is_some_and(|p| p.fault_bits != t.fault_bits);
        if state_changed || faults_changed {
            let prev_bits = self.last.map_or(FaultBits::empty(), |p| p.fault_bits);
            let ev = FaultEvent {
                cycle: t.cycle,
                t_s,
                from_state: self.last.map(|p| state_name(p.state).to_owned()),
                to_state: state_name(t.state).to_owned(),
                fault_bits: t.fault_bits.bits(),
                faults: fault_names(t.fault_bits).map(str::to_owned).collect(),
                new_faults: fault_names(t.fault_bits.difference(prev_bits))
                    .map(str::to_owned)
                    .collect(),
            };
            // record the first sample only if it is not a plain Disabled/Enabled without faults
            let interesting = !first || !t.fault_bits.is_empty() || t.state >= State::Fault as u8;
            if interesting && self.out.fault_events.len() < MAX_LISTED {
                self.out.fault_events.push(ev);
            }
        }
        // drive-reported motor faults: every onset, per motor
        for slot in active_motor_slots(t.leg_mask) {
            let prev = if restart {
                MotorFaultBits::empty()
            } else {
                self.last
                    .map_or(MotorFaultBits::empty(), |p| p.motors[slot].fault)
            };
            let bits = t.motors[slot].fault;
            let new = bits.difference(prev);
            if !new.is_empty() {
                self.out.motor_fault_onsets += 1;
                if self.out.motor_fault_events.len() < MAX_LISTED {
                    self.out.motor_fault_events.push(MotorFaultEvent {
                        cycle: t.cycle,
                        t_s,
                        motor: MOTOR_NAMES[slot].to_owned(),
                        state: state_name(t.state).to_owned(),
                        bits: bits.bits(),
                        new_faults: motor_fault::names(new).map(str::to_owned).collect(),
                    });
                }
            }
        }

        if state_changed {
            if self.out.state_runs.len() < MAX_LISTED {
                self.out.state_runs.push(StateRun {
                    state: state_name(t.state).to_owned(),
                    first_cycle: t.cycle,
                    last_cycle: t.cycle,
                    start_s: t_s,
                    end_s: t_s,
                });
            }
        } else if let Some(r) = self.out.state_runs.last_mut() {
            r.last_cycle = t.cycle;
            r.end_s = t_s;
        }

        // Enabled runs → segments
        let enabled = t.state == State::Enabled as u8;
        let run_broken = restart
            || !enabled
            || t.leg_mask != self.run_leg_mask
            || self
                .run
                .last()
                .is_some_and(|r| t_s - r.t_s > self.cfg.min_pause_s)
            || (self.run.len() as f64) * self.cfg.period_s >= self.cfg.max_run_s;
        if run_broken && !self.run.is_empty() {
            self.flush_run();
        }
        if enabled {
            if self.run.is_empty() {
                self.run_start_cycle = t.cycle;
                self.run_leg_mask = t.leg_mask;
            }
            let per_motor = |f: fn(&hiprehab_shm::MotorTelemetry) -> f64| {
                t.motors.each_ref().map(|m| f(m) as f32)
            };
            let e = per_motor(|m| m.e_rad);
            let mut pr = [[0f64; 3]; 2];
            let mut pf = [[0f32; 3]; 2];
            for leg in 0..2 {
                pr[leg] = t.legs[leg].pose_ref_rad;
                for a in 0..3 {
                    pf[leg][a] = t.legs[leg].pose_fk_rad[a] as f32;
                }
            }
            self.run.push(RunRec {
                cycle: t.cycle,
                t_s,
                e_rad: e,
                u_v: per_motor(|m| m.u_v),
                u_unsat_v: per_motor(|m| m.u_unsat_v),
                current_a: per_motor(|m| m.current_a),
                ref_vel_rad_s: per_motor(|m| m.ref_vel_rad_s),
                i2t_frac: per_motor(|m| m.i2t_frac),
                pose_ref: pr,
                pose_fk: pf,
            });
        }
        self.last = Some(*t);
        gap
    }

    fn flush_run(&mut self) {
        let run = std::mem::take(&mut self.run);
        let segs = if self.marks.is_empty() {
            segment_run(&run, self.run_leg_mask, &self.cfg)
        } else {
            mark_segments(
                &run,
                self.run_leg_mask,
                &self.marks,
                self.cfg.period_s,
                self.cfg.u_max_v,
            )
        };
        for mut s in segs {
            s.index = self.out.segments.len() + 1;
            self.out.segments.push(s);
        }
        let _ = self.run_start_cycle;
    }

    /// Ends the analysis. `trailing_drops`: cycles the logger dropped after the last sample it
    /// wrote (queue overflow at the very end) as `(first, last)`, reported as a final gap.
    pub fn finish(mut self, trailing_drops: Option<(u64, u64)>) -> (Analysis, [Histogram<u64>; 3]) {
        if !self.run.is_empty() {
            self.flush_run();
        }
        if let Some((a, b)) = trailing_drops {
            let after_s = self.out.counts.duration_s;
            self.record_gap(a, b, after_s, None);
            self.out.counts.expected += b - a + 1;
        }
        self.out.timing = Timing {
            wake_latency_ns: TimingStats::from_histogram(&self.hist[0]),
            compute_ns: TimingStats::from_histogram(&self.hist[1]),
            round_trip_ns: TimingStats::from_histogram(&self.hist[2]),
            feedback_age_ns: TimingStats::from_histogram(&self.age_hist),
        };
        if let (Some(f), Some(l)) = (self.counter_first, self.last) {
            self.out.counters.first = (&f).into();
            self.out.counters.last = (&l.counters).into();
        }
        (self.out, self.hist)
    }
}

/// Mid-line crossing period estimate of `x` sampled at `t`: `(period, "crossings")` or `None`.
fn estimate_period(t: &[f64], x: &[f64]) -> Option<f64> {
    let (lo, hi) = x
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(*v), h.max(*v))
        });
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let mid = 0.5 * (hi + lo);
    let hyst = 0.1 * 0.5 * (hi - lo);
    let mut sign = 0i8;
    let mut crossings = Vec::new();
    for (ti, xi) in t.iter().zip(x) {
        let d = xi - mid;
        let s = if d > hyst {
            1
        } else if d < -hyst {
            -1
        } else {
            0
        };
        if s != 0 && s != sign {
            if sign != 0 {
                crossings.push(*ti);
            }
            sign = s;
        }
    }
    if crossings.len() < 2 {
        return None;
    }
    let mut iv: Vec<f64> = crossings.windows(2).map(|w| w[1] - w[0]).collect();
    iv.sort_by(|a, b| a.total_cmp(b));
    let half = iv[iv.len() / 2];
    (half > 0.0).then_some(2.0 * half)
}

/// The control-quality figures of motor `slot` over a segment's samples at scheduled times `t`
/// (module docs); `period` only when estimated from crossings; `name` the segment's name.
fn segment_quality(
    recs: &[RunRec],
    t: &[f64],
    slot: usize,
    period: Option<f64>,
    name: &str,
    cfg_period_s: f64,
    u_max_v: f64,
) -> SegmentQuality {
    let col = |f: &dyn Fn(&RunRec) -> f32| recs.iter().map(|r| f(r) as f64).collect::<Vec<f64>>();
    let leg = slot / hiprehab_shm::MOTORS_PER_LEG * hiprehab_shm::MOTORS_PER_LEG;
    let speed: Vec<f64> = recs
        .iter()
        .map(|r| {
            let v = [0, 1, 2].map(|j| r.ref_vel_rad_s[leg + j] as f64);
            quality::motion_ref_speed_rad_s(&v)
        })
        .collect();
    let (e, u, uu, i) = (
        col(&|r| r.e_rad[slot]),
        col(&|r| r.u_v[slot]),
        col(&|r| r.u_unsat_v[slot]),
        col(&|r| r.current_a[slot]),
    );
    let q = quality::motor_quality(
        &MotorSignals {
            t_s: t,
            e_rad: &e,
            u_v: &u,
            u_unsat_v: &uu,
            current_a: &i,
            speed_rad_s: &speed,
        },
        period,
        cfg_period_s,
        u_max_v,
    );
    let paper = PaperMotion::from_name(name)
        .zip(q.tracking_deg)
        .map(|(m, fig)| {
            let c = quality::compare_deg(
                fig,
                m.paper()[slot % hiprehab_shm::MOTORS_PER_LEG].max_error_deg,
            );
            PaperComparison {
                paper_max_error_deg: c.paper_deg,
                bound_deg: c.bound_deg,
                ratio: c.ratio,
                within: c.within,
                within_half: c.within_half,
            }
        });
    let max_i2t = recs
        .iter()
        .map(|r| r.i2t_frac[slot] as f64)
        .filter(|x| x.is_finite())
        .reduce(f64::max);
    SegmentQuality {
        tracking_deg: q.tracking_deg,
        paper,
        saturation_frac: q.saturation_frac,
        rms_current_moving_a: q.rms_current_moving_a,
        hf_power_frac: q.hf_power_frac,
        max_i2t_frac: max_i2t,
        moving_samples: q.moving_samples,
    }
}

fn build_segment(
    recs: &[RunRec],
    leg_mask: u8,
    name: Option<&str>,
    source: &str,
    period_s: f64,
    u_max_v: f64,
) -> Option<Segment> {
    if recs.len() < 2 {
        return None;
    }
    let t0 = recs[0].t_s;
    // Metric time is the scheduled time of the cycle, (cycle − first cycle) × period, as in the
    // simulation (t = k·dt): the wake-up jitter in the timestamps does not move samples across
    // the period boundaries.
    let c0 = recs[0].cycle;
    let t: Vec<f64> = recs
        .iter()
        .map(|r| r.cycle.saturating_sub(c0) as f64 * period_s)
        .collect();
    let duration = *t.last().unwrap();
    // dominant axis by total |Δref|
    let mut tot = [0f64; 3];
    for w in recs.windows(2) {
        for leg in active_legs(leg_mask) {
            for a in 0..3 {
                tot[a] += (w[1].pose_ref[leg as usize][a] - w[0].pose_ref[leg as usize][a]).abs();
            }
        }
    }
    let sum: f64 = tot.iter().sum();
    let axis = (0..3).max_by(|&a, &b| tot[a].total_cmp(&tot[b])).unwrap();
    let share = if sum > 0.0 { tot[axis] / sum } else { 0.0 };
    // leg with the largest range on that axis
    let range = |leg: usize| {
        let (lo, hi) = recs
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), r| {
                (l.min(r.pose_ref[leg][axis]), h.max(r.pose_ref[leg][axis]))
            });
        hi - lo
    };
    let leg = active_legs(leg_mask)
        .max_by(|&a, &b| range(a as usize).total_cmp(&range(b as usize)))
        .unwrap_or(0) as usize;
    let x: Vec<f64> = recs.iter().map(|r| r.pose_ref[leg][axis]).collect();
    let (period, period_source) = match estimate_period(&t, &x) {
        Some(p) => (p, "crossings"),
        None => (0.5 * duration, "half_segment"),
    };
    let dt = if recs.len() > 1 {
        duration / (recs.len() - 1) as f64
    } else {
        0.0
    };
    let default_name = if share >= 0.0 && sum > 0.0 {
        axis_motion_name(axis)
    } else {
        "hold"
    };
    let seg_name = name.unwrap_or(default_name);
    let quality_period = (period_source == "crossings").then_some(period);
    let motors = active_motor_slots(leg_mask)
        .map(|slot| SegmentMotor {
            slot,
            name: MOTOR_NAMES[slot].to_owned(),
            metrics: motor_metrics(
                t.iter()
                    .zip(recs)
                    .map(move |(ti, r)| (*ti, (r.e_rad[slot] as f64).abs().to_degrees())),
                period,
            ),
            quality: segment_quality(recs, &t, slot, quality_period, seg_name, period_s, u_max_v),
        })
        .collect();
    let pose = active_legs(leg_mask)
        .map(|leg| {
            let l = leg as usize;
            let mut err = [0f64; 3];
            let mut amp = [0f64; 3];
            for a in 0..3 {
                let (lo, hi) = recs
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), r| {
                        (lo.min(r.pose_ref[l][a]), hi.max(r.pose_ref[l][a]))
                    });
                amp[a] = (0.5 * (hi - lo)).to_degrees();
                err[a] = recs
                    .iter()
                    .map(|r| {
                        (r.pose_ref[l][a] - r.pose_fk[l][a] as f64)
                            .abs()
                            .to_degrees()
                    })
                    .fold(0.0, f64::max);
            }
            SegmentPose {
                leg: LEG_NAMES[l].to_owned(),
                max_pose_error_deg: err,
                amplitude_deg: amp,
            }
        })
        .collect();
    Some(Segment {
        index: 0,
        name: seg_name.to_owned(),
        dominant_axis: AXIS_NAMES[axis].to_owned(),
        dominant_share: share,
        source: source.to_owned(),
        first_cycle: recs[0].cycle,
        last_cycle: recs.last().unwrap().cycle,
        samples: recs.len(),
        start_s: t0,
        duration_s: duration,
        period_s: period,
        period_source: period_source.to_owned(),
        periods: if period > 0.0 { duration / period } else { 0.0 },
        second_period_complete: duration + dt >= 2.0 * period - 1e-9,
        motors,
        pose,
    })
}

/// Motion segments of one Enabled run (module docs).
fn segment_run(run: &[RunRec], leg_mask: u8, cfg: &AnalyzerConfig) -> Vec<Segment> {
    let n = run.len();
    if n < 2 {
        return Vec::new();
    }
    // per-sample |Δref| per axis (summed over legs)
    let step: Vec<[f64; 3]> = (0..n)
        .map(|i| {
            let mut s = [0f64; 3];
            if i > 0 {
                for leg in active_legs(leg_mask) {
                    for a in 0..3 {
                        s[a] += (run[i].pose_ref[leg as usize][a]
                            - run[i - 1].pose_ref[leg as usize][a])
                            .abs();
                    }
                }
            }
            s
        })
        .collect();
    let moving = |i: usize| step[i].iter().sum::<f64>() > cfg.motion_eps_rad;
    // moving intervals [start, end] as indices; start = the sample before the first step
    let mut intervals: Vec<(usize, usize)> = Vec::new();
    for i in 1..n {
        if !moving(i) {
            continue;
        }
        match intervals.last_mut() {
            Some((_, e)) if run[i - 1].t_s - run[*e].t_s < cfg.min_pause_s => *e = i,
            _ => intervals.push((i - 1, i)),
        }
    }
    intervals.retain(|(s, e)| run[*e].t_s - run[*s].t_s >= cfg.min_motion_s);

    let mut out = Vec::new();
    for (s, e) in intervals {
        // dominant axis per block
        let mut blocks: Vec<(usize, usize, Option<usize>)> = Vec::new(); // (start, end, axis)
        let mut b0 = s;
        while b0 <= e {
            let mut b1 = b0;
            while b1 < e && run[b1 + 1].t_s - run[b0].t_s < cfg.axis_block_s {
                b1 += 1;
            }
            let mut tot = [0f64; 3];
            for i in b0..=b1 {
                for a in 0..3 {
                    tot[a] += step[i][a];
                }
            }
            let sum: f64 = tot.iter().sum();
            let axis =
                (sum > 0.0).then(|| (0..3).max_by(|&x, &y| tot[x].total_cmp(&tot[y])).unwrap());
            blocks.push((b0, b1, axis));
            b0 = b1 + 1;
        }
        // fill blocks without motion with the previous axis (or the next)
        let mut last_axis = blocks.iter().find_map(|b| b.2);
        for b in blocks.iter_mut() {
            match b.2 {
                Some(a) => last_axis = Some(a),
                None => b.2 = last_axis,
            }
        }
        // runs of equal axis
        let mut runs: Vec<(usize, usize, usize)> = Vec::new();
        for (b0, b1, a) in blocks {
            let a = a.unwrap_or(0);
            match runs.last_mut() {
                Some((_, re, ra)) if *ra == a => *re = b1,
                _ => runs.push((b0, b1, a)),
            }
        }
        // merge short runs into a neighbour (repeat until stable)
        loop {
            let short = runs
                .iter()
                .position(|(r0, r1, _)| run[*r1].t_s - run[*r0].t_s < cfg.min_axis_run_s);
            match short {
                Some(i) if runs.len() > 1 => {
                    let (r0, r1, _) = runs.remove(i);
                    if i > 0 {
                        runs[i - 1].1 = r1;
                    } else {
                        runs[0].0 = r0;
                    }
                    // merge equal neighbours
                    let mut j = 1;
                    while j < runs.len() {
                        if runs[j].2 == runs[j - 1].2 {
                            runs[j - 1].1 = runs[j].1;
                            runs.remove(j);
                        } else {
                            j += 1;
                        }
                    }
                }
                _ => break,
            }
        }
        for (r0, r1, _) in runs {
            if let Some(mut seg) = build_segment(
                &run[r0..=r1],
                leg_mask,
                None,
                "motion",
                cfg.period_s,
                cfg.u_max_v,
            ) {
                if seg.dominant_share < cfg.dominant_share {
                    seg.name = "mixed".to_owned();
                    // Not one of the paper's motions: no Table-4 cell to compare with.
                    for m in &mut seg.motors {
                        m.quality.paper = None;
                    }
                }
                out.push(seg);
            }
        }
    }
    out
}

fn mark_segments(
    run: &[RunRec],
    leg_mask: u8,
    marks: &[ExerciseMark],
    period_s: f64,
    u_max_v: f64,
) -> Vec<Segment> {
    let mut out = Vec::new();
    for m in marks {
        let s = run.partition_point(|r| r.t_s < m.start_s);
        let e = run.partition_point(|r| r.t_s <= m.end_s);
        if e > s + 1 {
            if let Some(seg) = build_segment(
                &run[s..e],
                leg_mask,
                Some(&m.name),
                "mark",
                period_s,
                u_max_v,
            ) {
                out.push(seg);
            }
        }
    }
    out
}

/// Human label of a motor slot (re-export for the report).
pub fn motor_name(slot: usize) -> String {
    motor_label(slot)
}

#[cfg(test)]
#[allow(clippy::field_reassign_with_default)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn tel(cycle: u64, t_s: f64) -> Telemetry {
        let mut t = Telemetry::default();
        t.cycle = cycle;
        t.timestamp_ns = 5_000_000_000 + (t_s * 1e9).round() as u64;
        t.state = State::Enabled as u8;
        t
    }

    #[test]
    fn gaps_are_detected_with_ranges_and_causes() {
        let mut a = Analyzer::new(AnalyzerConfig::default(), vec![]);
        let mut gaps = Vec::new();
        for c in 1..=1000u64 {
            if (100..=109).contains(&c) || c == 500 || (700..=702).contains(&c) {
                continue; // injected missing cycles
            }
            if c == 703 {
                a.note_dropped(700, 702); // the logger's queue dropped these
            }
            if let Some(g) = a.push(&tel(c, c as f64 * 1e-3)) {
                gaps.push(g);
            }
        }
        let (an, _) = a.finish(Some((1001, 1004)));
        assert_eq!(gaps.len(), 3);
        assert_eq!(
            (gaps[0].first_missing, gaps[0].last_missing, gaps[0].count),
            (100, 109, 10)
        );
        assert_eq!(gaps[0].cause, GapCause::NotReceived);
        assert_eq!((gaps[1].first_missing, gaps[1].last_missing), (500, 500));
        assert_eq!(gaps[2].cause, GapCause::QueueOverflow);
        assert_eq!(an.counts.gaps, 4, "three inside plus the trailing one");
        assert_eq!(an.counts.missing, 10 + 1 + 3 + 4);
        assert_eq!(an.counts.samples, 1000 - 14);
        assert_eq!(an.counts.expected, 1004);
        assert_eq!(an.gaps[3].cause, GapCause::NotReceived);
        assert_eq!(an.gaps[3].next_timestamp_ns, None);
    }

    #[test]
    fn every_onset_of_a_drive_reported_motor_fault_is_counted_and_listed() {
        let mut a = Analyzer::new(AnalyzerConfig::default(), vec![]);
        for c in 1..=100u64 {
            let mut t = tel(c, c as f64 * 1e-3);
            t.leg_mask = 1;
            // right2: a one-sample drive stop at 10, another at 50; right3: CommTimeout 60..=70,
            // with Encoder joining at 65.
            if c == 10 || c == 50 {
                t.motors[1].fault = motor_fault::COMMAND_TIMEOUT;
            }
            if (60..=70).contains(&c) {
                t.motors[2].fault = motor_fault::COMM_TIMEOUT;
            }
            if (65..=70).contains(&c) {
                t.motors[2].fault |= motor_fault::ENCODER;
            }
            a.push(&t);
        }
        let (an, _) = a.finish(None);
        assert_eq!(an.motor_fault_onsets, 4);
        let got: Vec<_> = an
            .motor_fault_events
            .iter()
            .map(|e| (e.cycle, e.motor.as_str(), e.new_faults.join("|")))
            .collect();
        assert_eq!(
            got,
            [
                (10, "right2", "CommandTimeout".to_owned()),
                (50, "right2", "CommandTimeout".to_owned()),
                (60, "right3", "CommTimeout".to_owned()),
                (65, "right3", "Encoder".to_owned()),
            ]
        );
        assert!(an.motor_fault_events.iter().all(|e| e.state == "enabled"));
    }

    #[test]
    fn repeats_and_restarts_are_not_gaps() {
        let mut a = Analyzer::new(AnalyzerConfig::default(), vec![]);
        for c in [1, 2, 3, 3, 4, 1, 2, 3] {
            assert!(a.push(&tel(c, 0.0)).is_none());
        }
        let (an, _) = a.finish(None);
        assert_eq!(an.counts.gaps, 0);
        assert_eq!(an.counts.repeats, 1);
        assert_eq!(an.counts.restarts, 1);
    }

    /// The metric loop is the one of `hiprehab_core::sim::motor_metrics` (copied test case: the same
    /// numbers come out as for the core's Record-based version).
    #[test]
    fn motor_metrics_match_the_table4_definitions() {
        // e = 1° decaying to a 0.1° ripple: peak at t = 0, stable = mean over [1, 2)
        let dt = 1e-3;
        let pts: Vec<(f64, f64)> = (0..2000)
            .map(|k| {
                let t = k as f64 * dt;
                (t, 0.1 + 0.9 * (-t / 0.05).exp())
            })
            .collect();
        let m = motor_metrics(pts.iter().copied(), 1.0);
        assert!((m.max_error_deg - 1.0).abs() < 1e-12);
        assert!((m.stable_deg - 0.1).abs() < 1e-9);
        // |e| falls to 0.1 + 0.9 exp(-t/0.05) ≤ stable only when the exponential is ~0
        assert!(
            m.convergence_s > 0.5 && m.convergence_s < 1.5,
            "{}",
            m.convergence_s
        );
        // never above the stable value → 0
        let flat: Vec<(f64, f64)> = (0..2000).map(|k| (k as f64 * dt, 0.5)).collect();
        assert_eq!(motor_metrics(flat.iter().copied(), 1.0).convergence_s, 0.0);
    }

    /// Synthetic Table-4 motion: 30°·sin(2πt) about X for two periods while Enabled, with a
    /// known motor error e(t) = 0.2°·exp(−t/0.1) + 0.05°·|sin(2πt)| on motor 1; then 0.5 s
    /// hold, then the same about Y.
    #[test]
    fn summary_metrics_of_a_synthetic_sine() {
        let mut a = Analyzer::new(AnalyzerConfig::default(), vec![]);
        let dt = 1e-3;
        let mut cycle = 0u64;
        let mut push = |a: &mut Analyzer, t_abs: f64, axis: usize, tm: f64, enabled: bool| {
            cycle += 1;
            let mut s = tel(cycle, t_abs);
            if !enabled {
                s.state = State::Disabled as u8;
            }
            let amp = 30f64.to_radians();
            if let Some(tm) = (tm >= 0.0).then_some(tm) {
                s.legs[0].pose_ref_rad[axis] = amp * (2.0 * PI * tm).sin();
                s.legs[0].pose_fk_rad[axis] = s.legs[0].pose_ref_rad[axis] - 0.001;
                let e_deg = 0.2 * (-tm / 0.1).exp() + 0.05 * (2.0 * PI * tm).sin().abs();
                s.motors[0].e_rad = e_deg.to_radians();
                s.motors[1].e_rad = -0.01f64.to_radians();
            }
            a.push(&s);
        };
        let mut t = 0.0;
        for _ in 0..200 {
            push(&mut a, t, 0, -1.0, false); // disabled before
            t += dt;
        }
        for k in 0..=2000 {
            push(&mut a, t, 0, k as f64 * dt, true);
            t += dt;
        }
        for _ in 0..1000 {
            push(&mut a, t, 0, -1.0, true); // hold (reference not moving, back at 0)
            t += dt;
        }
        for k in 0..=2000 {
            push(&mut a, t, 1, k as f64 * dt, true);
            t += dt;
        }
        let (an, _) = a.finish(None);
        assert_eq!(
            an.segments.len(),
            2,
            "{:#?}",
            an.segments
                .iter()
                .map(|s| (&s.name, s.start_s, s.duration_s))
                .collect::<Vec<_>>()
        );
        let s = &an.segments[0];
        assert_eq!(s.name, "flexion");
        assert_eq!(an.segments[1].name, "abduction");
        assert!((s.period_s - 1.0).abs() < 0.01, "period {}", s.period_s);
        assert!(
            (s.duration_s - 2.0).abs() < 0.01,
            "duration {}",
            s.duration_s
        );
        assert!(s.second_period_complete);
        let m = &s.motors[0].metrics;
        // max at t = 0: 0.2°; second period mean of 0.2 e^{-t/0.1} (≈ 0 there) + 0.05·2/π
        assert!((m.max_error_deg - 0.2).abs() < 1e-4, "{m:?}");
        let expected_stable = 0.05 * 2.0 / PI + 0.2 * 0.1 * ((-10f64).exp() - (-20f64).exp());
        assert!(
            (m.stable_deg - expected_stable).abs() < 2e-4,
            "{} vs {expected_stable}",
            m.stable_deg
        );
        // convergence: first t with 0.2 e^{-t/0.1} + 0.05|sin 2πt| ≤ 0.0318
        let conv = (0..2000)
            .map(|k| k as f64 * dt)
            .find(|&t| 0.2 * (-t / 0.1).exp() + 0.05 * (2.0 * PI * t).sin().abs() <= m.stable_deg)
            .unwrap();
        assert!(
            (m.convergence_s - conv).abs() < 2e-3,
            "{} vs {conv}",
            m.convergence_s
        );
        // constant error motor
        let m2 = &s.motors[1].metrics;
        assert!((m2.max_error_deg - 0.01).abs() < 1e-6 && m2.convergence_s == 0.0);
        assert!((s.pose[0].max_pose_error_deg[0] - 0.001f64.to_degrees()).abs() < 1e-3);
        assert!((s.pose[0].amplitude_deg[0] - 30.0).abs() < 0.01);
        // states: disabled then enabled
        assert_eq!(an.state_runs.len(), 2);
    }

    #[test]
    fn marks_replace_motion_detection() {
        let marks = parse_marks("name,start_s,end_s\n# c\nlift, 0.5, 1.5\n").unwrap();
        let doctored =
            "\u{feff}\"name\",\"start_s\",\"end_s\"\r\n# c\r\n\r\n\"lift\", 0.5, 1.5\r\n";
        assert_eq!(parse_marks(doctored).unwrap(), marks);
        let e = parse_marks("a,1\n").unwrap_err().to_string();
        assert!(e.contains("line 1"), "{e}");
        let e = parse_marks("# c\na,2,x\n").unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("\"x\""), "{e}");
        let mut a = Analyzer::new(AnalyzerConfig::default(), marks);
        for k in 0..2000u64 {
            let mut s = tel(k + 1, k as f64 * 1e-3);
            s.motors[0].e_rad = 1e-3;
            a.push(&s);
        }
        let (an, _) = a.finish(None);
        assert_eq!(an.segments.len(), 1);
        assert_eq!(an.segments[0].name, "lift");
        assert!((an.segments[0].duration_s - 1.0).abs() < 2e-3);
    }

    #[test]
    fn faults_are_listed_with_names() {
        let mut a = Analyzer::new(AnalyzerConfig::default(), vec![]);
        for c in 1..=10u64 {
            let mut s = tel(c, c as f64 * 1e-3);
            if c >= 5 {
                s.state = State::Fault as u8;
                s.fault_bits = hiprehab_shm::fault::TRACKING_ERROR;
            }
            if c >= 8 {
                s.state = State::EStop as u8;
                s.fault_bits |= hiprehab_shm::fault::ESTOP;
            }
            a.push(&s);
        }
        let (an, _) = a.finish(None);
        assert_eq!(an.fault_events.len(), 2);
        assert_eq!(an.fault_events[0].to_state, "fault");
        assert_eq!(an.fault_events[0].faults, vec!["TrackingError"]);
        assert_eq!(an.fault_events[1].new_faults, vec!["EStop"]);
        assert_eq!(an.fault_events[1].faults, vec!["TrackingError", "EStop"]);
    }
}
