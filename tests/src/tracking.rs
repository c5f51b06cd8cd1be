//! Judging tracking from telemetry on a machine that stalls.
//!
//! This shared 2-core VM freezes single vCPUs, or all of them, for 4–25 ms several times a
//! minute (BENCHMARKS.md: cyclictest's own maximum). A frozen motor-io, emulator or setpoint
//! source is not a broken control loop, but it does make the tracking error jump: the drive
//! stops (guarding) or the plant does not advance while the reference does. Widening the bounds
//! until such a jump fits would hide a real regression, so a [`TrackingJudge`] instead *detects*
//! each disturbance in the telemetry itself and judges the bounds on the samples the disturbance
//! could not have touched:
//!
//! | detected in a telemetry sample | what stalled |
//! |---|---|
//! | `wake_latency_ns` above one period | the daemon's CPU |
//! | feedback older than [`MAX_FEEDBACK_AGE_CYCLES`] cycles | motor-io, the link or the drives |
//! | a drive reports `CommandTimeout` | motor-io (the drive stopped itself) |
//! | setpoint older than two of its periods plus [`SETPOINT_AGE_MARGIN_NS`] | the setpoint source (this test, a planner) |
//! | telemetry cycles missing before the sample | this test (it could not read them) |
//!
//! From each disturbed sample on, [`RECOVERY_CYCLES`] cycles are not judged (the loop needs that
//! long to catch up). Everything else is judged: the percentile bound of the test and
//! [`crate::STALL_SPIKE_BOUND_DEG`] per sample. A run in which less than
//! [`MIN_JUDGED_FRACTION`] of the samples could be judged fails: too disturbed to say anything,
//! never a pass by default. The counts are in [`Tracking`] for the test's output.

use hiprehab_shm::{motor_fault, State, Telemetry};

/// Feedback normally answers the previous cycle's command (age 1); one lost frame makes age 2
/// (tolerated and judged: the lossy-link test injects exactly that). Older is a stall.
pub const MAX_FEEDBACK_AGE_CYCLES: u64 = 2;
/// A setpoint older than two setpoint periods plus this was late: its source was frozen (its
/// sleep overslept by more than the scheduler's normal jitter on this machine, ~2 ms).
pub const SETPOINT_AGE_MARGIN_NS: u64 = 3_000_000;
/// Cycles after a disturbance that are not judged.
pub const RECOVERY_CYCLES: u64 = 100;
/// At least this fraction of the samples after the settling time must be judged.
pub const MIN_JUDGED_FRACTION: f64 = 0.5;

/// Telemetry samples kept for the report of a spike.
const CONTEXT: usize = 24;

/// What a [`TrackingJudge`] found.
#[derive(Debug, Clone, Default)]
pub struct Tracking {
    /// 99th percentile over the judged samples of the largest motor |e| of leg 0, deg.
    pub p99_e_deg: f64,
    /// 99th percentile over the judged samples of |FK − reference pose| of leg 0, deg.
    pub p99_fk_deg: f64,
    /// Largest judged |e|, deg.
    pub max_e_deg: f64,
    /// Largest |e| in a sample that was not judged, deg (reported, bounded by the daemon's own
    /// `TrackingError` limit, which latches a fault the test sees).
    pub max_unjudged_e_deg: f64,
    /// Samples judged.
    pub judged: usize,
    /// Samples not judged (inside a disturbance's recovery window).
    pub unjudged: usize,
    /// Disturbances detected (each starts or extends a recovery window).
    pub disturbances: usize,
    /// The disturbances by cause (the table of the module documentation), in order of first
    /// appearance.
    pub causes: Vec<(&'static str, usize)>,
    /// Faults explained by a disturbance that were reset and streamed again
    /// (`Stack::track_sine`).
    pub retries: usize,
}

impl core::fmt::Display for Tracking {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "p99 |e| {:.3}°, p99 |FK − ref| {:.3}°, max judged |e| {:.3}° over {} samples; {} disturbance(s), {} samples not judged (max |e| {:.3}°)",
            self.p99_e_deg, self.p99_fk_deg, self.max_e_deg, self.judged, self.disturbances, self.unjudged, self.max_unjudged_e_deg
        )?;
        for (i, (why, n)) in self.causes.iter().enumerate() {
            write!(f, "{} {n}× {why}", if i == 0 { ":" } else { "," })?;
        }
        if self.retries > 0 {
            write!(
                f,
                "; after {} stall-explained fault(s), reset and streamed again",
                self.retries
            )?;
        }
        Ok(())
    }
}

/// Feeds on every telemetry sample in order (see the module documentation).
#[derive(Debug)]
pub struct TrackingJudge {
    period_ns: u64,
    spike_check: bool,
    max_setpoint_age_ns: u64,
    judge_from_ns: Option<u64>,
    settle_s: f64,
    start_ns: Option<u64>,
    last_cycle: Option<u64>,
    quiet_from_cycle: u64,
    last_disturbance: Option<u64>,
    errs: Vec<f64>,
    fks: Vec<f64>,
    out: Tracking,
    context: std::collections::VecDeque<String>,
}

impl TrackingJudge {
    /// A judge for a `period_ns` loop whose first `settle_s` seconds (from the first sample) are
    /// not judged, fed a setpoint every period (see [`TrackingJudge::setpoint_period_ns`]).
    pub fn new(period_ns: u64, settle_s: f64) -> Self {
        Self {
            period_ns,
            spike_check: true,
            max_setpoint_age_ns: 2 * period_ns + SETPOINT_AGE_MARGIN_NS,
            judge_from_ns: None,
            settle_s,
            start_ns: None,
            last_cycle: None,
            quiet_from_cycle: 0,
            last_disturbance: None,
            errs: Vec::with_capacity(8192),
            fks: Vec::with_capacity(8192),
            out: Tracking::default(),
            context: std::collections::VecDeque::with_capacity(CONTEXT + 1),
        }
    }

    /// The setpoint source publishes every `ns` (a planner at `--rate-hz`).
    pub fn setpoint_period_ns(mut self, ns: u64) -> Self {
        self.max_setpoint_age_ns = 2 * ns + SETPOINT_AGE_MARGIN_NS;
        self
    }

    /// Detects disturbances only: no sample is held to [`crate::STALL_SPIKE_BOUND_DEG`] (a test
    /// whose error grows on purpose, e.g. a frozen encoder).
    pub fn detect_only(mut self) -> Self {
        self.spike_check = false;
        self
    }

    /// Why `t` shows a disturbance, if it does.
    pub fn disturbance(&self, t: &Telemetry) -> Option<&'static str> {
        if let Some(last) = self.last_cycle {
            if t.cycle > last + 1 {
                return Some("telemetry cycles missed by the test");
            }
        }
        if t.wake_latency_ns > self.period_ns {
            return Some("daemon woke late");
        }
        if t.cycle.saturating_sub(t.feedback_cycle) > MAX_FEEDBACK_AGE_CYCLES {
            return Some("feedback late");
        }
        if t.motors[..3]
            .iter()
            .any(|m| m.fault & motor_fault::COMMAND_TIMEOUT != 0)
        {
            return Some("a drive stopped (CommandTimeout)");
        }
        if t.setpoint_sequence != 0
            && t.timestamp_ns.saturating_sub(t.setpoint_timestamp_ns) > self.max_setpoint_age_ns
        {
            return Some("setpoint late");
        }
        None
    }

    /// One sample. Panics if a judged sample exceeds [`crate::STALL_SPIKE_BOUND_DEG`], with the
    /// samples before it.
    pub fn observe(&mut self, t: &Telemetry) {
        let start = *self.start_ns.get_or_insert(t.timestamp_ns);
        let judge_from = *self
            .judge_from_ns
            .get_or_insert(start + (self.settle_s * 1e9) as u64);
        let why = self.disturbance(t);
        self.last_cycle = Some(t.cycle);
        if why.is_some() {
            self.quiet_from_cycle = t.cycle + RECOVERY_CYCLES;
            self.last_disturbance = Some(t.cycle);
        }
        let e = t.motors[..3]
            .iter()
            .map(|m| m.e_rad.abs().to_degrees())
            .fold(0.0, f64::max);
        let l = &t.legs[0];
        let fk = (0..3)
            .map(|k| (l.pose_fk_rad[k] - l.pose_ref_rad[k]).abs().to_degrees())
            .fold(0.0, f64::max);
        self.context.push_back(format!(
            "cycle {} wake {} µs fb age {} sp age {} µs |e| {e:.3}° |FK−ref| {fk:.3}° state {:?}{}",
            t.cycle,
            t.wake_latency_ns / 1000,
            t.cycle.saturating_sub(t.feedback_cycle),
            t.timestamp_ns.saturating_sub(t.setpoint_timestamp_ns) / 1000,
            t.state(),
            why.map(|w| format!(" ← {w}")).unwrap_or_default()
        ));
        if self.context.len() > CONTEXT {
            self.context.pop_front();
        }
        if t.timestamp_ns < judge_from || t.state != State::Enabled as u8 {
            return;
        }
        if let Some(w) = why {
            self.out.disturbances += 1;
            match self.out.causes.iter_mut().find(|(c, _)| *c == w) {
                Some((_, n)) => *n += 1,
                None => self.out.causes.push((w, 1)),
            }
        }
        if t.cycle < self.quiet_from_cycle {
            self.out.unjudged += 1;
            self.out.max_unjudged_e_deg = self.out.max_unjudged_e_deg.max(e);
            return;
        }
        let bound = crate::STALL_SPIKE_BOUND_DEG;
        if self.spike_check && !(e < bound && fk < bound) {
            let ctx: Vec<&str> = self.context.iter().map(String::as_str).collect();
            panic!("tracking spike |e| {e}°, |FK − ref| {fk}° (bound {bound}°) in an undisturbed sample; the samples before it:\n{}", ctx.join("\n"));
        }
        self.out.judged += 1;
        self.out.max_e_deg = self.out.max_e_deg.max(e);
        self.errs.push(e);
        self.fks.push(fk);
    }

    /// Samples judged so far.
    pub fn judged(&self) -> usize {
        self.out.judged
    }

    /// `true` if `cycle` lies within the recovery window of the latest disturbance seen so far
    /// (at or after it, less than [`RECOVERY_CYCLES`] later).
    pub fn disturbed_at(&self, cycle: u64) -> bool {
        self.last_disturbance
            .is_some_and(|d| (d..d + RECOVERY_CYCLES).contains(&cycle))
    }

    /// The counts so far (no percentiles), for a report.
    pub fn so_far(&self) -> Tracking {
        self.out.clone()
    }

    /// The result. Panics if less than [`MIN_JUDGED_FRACTION`] of the samples after the settling
    /// time could be judged.
    pub fn finish(self) -> Tracking {
        let total = self.out.judged + self.out.unjudged;
        let min = (MIN_JUDGED_FRACTION * total as f64).ceil() as usize;
        self.finish_with(min.max(1))
    }

    /// The result. Panics if fewer than `min_judged` samples could be judged.
    pub fn finish_with(mut self, min_judged: usize) -> Tracking {
        let total = self.out.judged + self.out.unjudged;
        assert!(total > 0, "no Enabled telemetry after the settling time");
        assert!(
            self.out.judged >= min_judged,
            "too disturbed to judge tracking: {} samples judged, {min_judged} needed; {} of {total} inside a disturbance's recovery window ({} disturbance(s): {:?}); the machine stalled too often",
            self.out.judged,
            self.out.unjudged,
            self.out.disturbances,
            self.out.causes
        );
        self.out.p99_e_deg = crate::p99(std::mem::take(&mut self.errs));
        self.out.p99_fk_deg = crate::p99(std::mem::take(&mut self.fks));
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(cycle: u64, e_deg: f64) -> Telemetry {
        let mut t = Telemetry::zeroed();
        t.cycle = cycle;
        t.timestamp_ns = cycle * 1_000_000;
        t.feedback_cycle = cycle - 1;
        t.setpoint_sequence = cycle;
        t.setpoint_timestamp_ns = t.timestamp_ns - 300_000;
        t.state = State::Enabled as u8;
        t.motors[0].e_rad = e_deg.to_radians();
        t
    }

    #[test]
    fn a_clean_run_is_judged_whole() {
        let mut j = TrackingJudge::new(1_000_000, 0.0);
        for c in 1..=1000 {
            j.observe(&sample(c, 0.1 + (c % 7) as f64 * 0.01));
        }
        let r = j.finish();
        assert_eq!((r.judged, r.unjudged, r.disturbances), (1000, 0, 0));
        assert!(
            (r.p99_e_deg - 0.16).abs() < 1e-9 && (r.max_e_deg - 0.16).abs() < 1e-9,
            "{r}"
        );
    }

    /// A detector's name and how to make a sample trip it.
    type Case = (&'static str, fn(&mut Telemetry));

    #[test]
    fn each_detector_opens_a_recovery_window() {
        let cases: [Case; 4] = [
            ("daemon woke late", |t| t.wake_latency_ns = 3_000_000),
            ("feedback late", |t| t.feedback_cycle = t.cycle - 5),
            ("a drive stopped (CommandTimeout)", |t| {
                t.motors[2].fault = motor_fault::COMMAND_TIMEOUT
            }),
            ("setpoint late", |t| {
                t.setpoint_timestamp_ns = t.timestamp_ns - 5_100_000
            }),
        ];
        for (what, disturb) in cases {
            let mut j = TrackingJudge::new(1_000_000, 0.0);
            for c in 1..=1000 {
                let mut t = sample(c, if (500..520).contains(&c) { 2.9 } else { 0.1 });
                if c == 500 {
                    disturb(&mut t);
                    assert_eq!(j.disturbance(&t), Some(what));
                }
                j.observe(&t);
            }
            let r = j.finish();
            assert_eq!(
                (r.judged, r.unjudged, r.disturbances),
                (900, 100, 1),
                "{what}: {r}"
            );
            assert_eq!(r.causes, [(what, 1)]);
            assert!(
                (r.max_e_deg - 0.1).abs() < 1e-9 && (r.max_unjudged_e_deg - 2.9).abs() < 1e-9,
                "{what}: {r}"
            );
        }
        // A slower setpoint source has a proportionally later limit.
        let j = TrackingJudge::new(1_000_000, 0.0).setpoint_period_ns(5_000_000);
        let mut t = sample(100, 0.1);
        t.setpoint_timestamp_ns = t.timestamp_ns - 12_900_000;
        assert_eq!(j.disturbance(&t), None);
        t.setpoint_timestamp_ns = t.timestamp_ns - 13_100_000;
        assert_eq!(j.disturbance(&t), Some("setpoint late"));
        // Samples the test never saw are a disturbance of their own.
        let mut j = TrackingJudge::new(1_000_000, 0.0);
        j.observe(&sample(1, 0.1));
        assert_eq!(
            j.disturbance(&sample(40, 0.1)),
            Some("telemetry cycles missed by the test")
        );
    }

    #[test]
    #[should_panic(expected = "tracking spike")]
    fn an_undisturbed_spike_fails() {
        let mut j = TrackingJudge::new(1_000_000, 0.0);
        for c in 1..=1000 {
            j.observe(&sample(c, if c == 700 { 3.5 } else { 0.1 }));
        }
    }

    #[test]
    #[should_panic(expected = "too disturbed to judge")]
    fn a_run_that_is_mostly_disturbed_fails() {
        let mut j = TrackingJudge::new(1_000_000, 0.0);
        for c in 1..=1000 {
            let mut t = sample(c, 0.1);
            if c % 90 == 0 {
                t.wake_latency_ns = 5_000_000;
            }
            j.observe(&t);
        }
        j.finish();
    }

    #[test]
    fn settling_time_and_other_states_are_not_judged() {
        let mut j = TrackingJudge::new(1_000_000, 0.2);
        for c in 1..=1000 {
            let mut t = sample(c, if c < 200 { 4.0 } else { 0.1 });
            if c > 900 {
                t.state = State::Disabled as u8;
                t.motors[0].e_rad = 0.5;
            }
            j.observe(&t);
        }
        let r = j.finish();
        assert_eq!((r.judged, r.unjudged), (700, 0), "{r}");
    }

    #[test]
    fn a_fault_is_explained_only_inside_a_recovery_window() {
        let mut j = TrackingJudge::new(1_000_000, 0.0);
        for c in 1..=300 {
            let mut t = sample(c, 0.1);
            if c == 150 {
                t.feedback_cycle = c - 10;
            }
            j.observe(&t);
        }
        assert!(
            !j.disturbed_at(149)
                && j.disturbed_at(150)
                && j.disturbed_at(249)
                && !j.disturbed_at(250)
        );
        assert_eq!(j.judged(), 200);
        // Enough judged samples is a count: 200 judged of 300 passes for 200, fails for 201.
        assert_eq!(j.so_far().judged, 200);
        let r = std::panic::catch_unwind(|| {
            let mut j = TrackingJudge::new(1_000_000, 0.0);
            for c in 1..=300 {
                j.observe(&sample(c, 0.1));
            }
            j.finish_with(301)
        });
        assert!(r.is_err());
        assert_eq!(j.finish_with(200).judged, 200);
    }
}
