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
//! | setpoint older than `daemon.setpoint_hold_s` | the source stalled so long that the stream went stale: the daemon stops the leg, the source re-approaches (docs/SETPOINT_API.md §7) |
//! | telemetry cycles missing before the sample | this test (it could not read them) |
//!
//! From each disturbed sample on, [`RECOVERY_CYCLES`] cycles are not judged (the loop needs that
//! long to catch up). A stale stream is a late setpoint in every sample until the source's new
//! stream arrives, so its window runs from the stall through the stale stop and the wait for
//! rest to [`RECOVERY_CYCLES`] into the re-approach; each such re-approach is counted
//! ([`Tracking::reapproaches`]). Everything else is judged: the percentile bound of the test and
//! [`crate::STALL_SPIKE_BOUND_DEG`] per sample.
//!
//! A run in which less than [`MIN_JUDGED_FRACTION`] of the samples escaped every recovery window
//! (a machine that stalls for minutes on end, as CI's sometimes does: 2–5 % of the wake-ups late)
//! is still judged on its undisturbed samples if they are enough for a percentile and cover the
//! motion ([`MIN_JUDGED_SAMPLES`], [`MIN_JUDGED_MOVING_FRACTION`] of the moving samples). With
//! fewer it is not passed by default and does not fail for the machine's sake either: its figures are
//! taken over **every** sample after the settling time, the disturbed ones included, and each is
//! the larger of that and the undisturbed samples' own ([`Tracking::disturbed_included`]). A stall
//! only adds error, saturation and high-frequency content, so the test's bounds are then harder
//! to meet, never easier. The counts are in [`Tracking`] for the test's output.

use hiprehab_shm::{motor_fault, State, Telemetry};

/// Feedback normally answers the previous cycle's command (age 1); one lost frame makes age 2
/// (tolerated and judged: the lossy-link test injects exactly that). Older is a stall.
pub const MAX_FEEDBACK_AGE_CYCLES: u64 = 2;
/// A setpoint older than two setpoint periods plus this was late: its source was frozen (its
/// sleep overslept by more than the scheduler's normal jitter on this machine, ~2 ms).
pub const SETPOINT_AGE_MARGIN_NS: u64 = 3_000_000;
/// The cause of a setpoint older than `daemon.setpoint_hold_s`: the stream went stale.
pub const STREAM_STALE: &str = "setpoint stream stale (the source stalled; re-approach)";
/// Cycles after a disturbance that are not judged.
pub const RECOVERY_CYCLES: u64 = 100;
/// At least this fraction of the samples after the settling time must be judged, or else
/// [`MIN_JUDGED_SAMPLES`] of which [`MIN_JUDGED_MOVING_FRACTION`] of the moving ones.
pub const MIN_JUDGED_FRACTION: f64 = 0.5;
/// A run with fewer than [`MIN_JUDGED_FRACTION`] judged is still judged on its undisturbed
/// samples if there are at least this many (one second at 1 kHz: its p99 rests on ten samples)…
pub const MIN_JUDGED_SAMPLES: usize = 1000;
/// …and they hold at least this share of the run's moving samples (a judgment on the rest
/// phases alone would say nothing about tracking).
pub const MIN_JUDGED_MOVING_FRACTION: f64 = 0.1;

/// A wake-up later than one period is a stall: of the daemon's CPU in its telemetry
/// (`wake_latency_ns`), of the host in an independent witness's (bench/soak.sh runs cyclictest with
/// `--spike` at one period). One rule for both.
pub fn is_late_wake(latency_ns: u64, period_ns: u64) -> bool {
    latency_ns > period_ns
}

/// `true` if `t_ns` lies within the recovery window of a stall that lasted from `stall_start_ns`
/// to `stall_end_ns` (the late wake-up that revealed it): during the stall, or less than
/// [`RECOVERY_CYCLES`] periods after it — [`TrackingJudge::disturbed_at`]'s window on
/// CLOCK_MONOTONIC instead of in cycles, for a witness outside the daemon (the soak's
/// `hiprehab-soak-judge`).
pub fn within_stall_window(
    stall_start_ns: u64,
    stall_end_ns: u64,
    t_ns: u64,
    period_ns: u64,
) -> bool {
    (stall_start_ns..stall_end_ns.saturating_add(RECOVERY_CYCLES * period_ns)).contains(&t_ns)
}

/// In a [`Tracking`]'s text whenever a figure had to include the disturbed samples (and so in
/// the message of a test that failed on it): [`crate::retry_while_too_disturbed`] looks for it.
pub const DISTURBED_INCLUDED: &str = "the disturbed ones included";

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
    /// Stale streams followed by a new one (a source that stalled and re-approached).
    pub reapproaches: usize,
    /// Faults explained by a disturbance that were reset and streamed again
    /// (`Stack::track_sine`).
    pub retries: usize,
    /// The command signal of leg 0's motors over the judged samples ([`CommandFigures`]).
    pub command: [CommandFigures; 3],
    /// `Some(needed)`: fewer than `needed` samples escaped the recovery windows, so the
    /// percentiles and the command figures were taken over every sample, the disturbed ones
    /// included (each the larger of that and the undisturbed samples' own: stricter, see the
    /// module documentation).
    pub disturbed_included: Option<usize>,
    /// Moving samples (reference speed above `hiprehab_core::quality::is_moving`'s threshold) after
    /// the settling time, and how many of them were judged.
    pub moving: usize,
    /// See [`Tracking::moving`].
    pub moving_judged: usize,
}

/// Limit-cycle figures of one motor's command over the judged samples (`hiprehab_core::quality`'s
/// definitions): saturated share of the moving samples, RMS current while moving, and the
/// spectral power above 50 Hz over the longest run of consecutive judged samples.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CommandFigures {
    /// Share of the moving judged samples at the voltage rail.
    pub saturation_frac: f64,
    /// RMS current over the moving judged samples, A.
    pub rms_current_a: f64,
    /// Share of the command's power above 50 Hz, over the runs of at least [`MIN_HF_RUN`]
    /// consecutive judged samples (power-weighted: Σ HF power / Σ power).
    pub hf_power_frac: f64,
    /// RMS of the command's part above 50 Hz over those runs, V (√(HF share × variance)).
    pub hf_rms_v: f64,
    /// Samples in those runs.
    pub hf_samples: usize,
    /// Fewer than [`MIN_HF_SAMPLES`] judged samples were in such runs: the spectrum figures are
    /// the larger of theirs and those over every sample's runs, the disturbed ones included (a
    /// stall only adds high-frequency content), and `hf_samples` counts the latter.
    pub hf_disturbed_included: bool,
}

/// Limit-cycle bounds of issue 10 (the same as the simulation's): saturated moving samples.
pub const MAX_SATURATION_FRAC: f64 = 0.01;
/// RMS current while moving, A (the motor's rated current, paper Table 3).
pub const MAX_RMS_CURRENT_A: f64 = 2.3;
/// Share of the command's power above 50 Hz.
pub const MAX_HF_POWER_FRAC: f64 = 0.05;
/// A motor whose command above 50 Hz stays below this RMS is not oscillating, whatever its share
/// of a near-zero total (a motor that barely moves: only encoder quantisation is left), V.
pub const HF_RMS_FLOOR_V: f64 = 0.1;
/// Fewest judged samples in runs for the spectrum (one second at 1 kHz).
pub const MIN_HF_SAMPLES: usize = 1000;
/// Shortest run of consecutive judged samples whose spectrum counts (4 Hz resolution at 1 kHz,
/// far below the 50 Hz cut-off).
pub const MIN_HF_RUN: usize = 250;

impl Tracking {
    /// Panics unless every motor's command stays off the rail (saturated moving samples below
    /// 1 %) and its RMS current while moving within the rated current. For a run whose sample
    /// series is broken by design (a lossy link): the spectrum needs consecutive samples, this
    /// does not.
    pub fn assert_command_within_rating(&self) {
        for (j, c) in self.command.iter().enumerate() {
            assert!(
                c.saturation_frac < MAX_SATURATION_FRAC,
                "motor {}: {:.2} % of the moving samples saturated: {self}",
                j + 1,
                c.saturation_frac * 100.0
            );
            assert!(
                c.rms_current_a <= MAX_RMS_CURRENT_A,
                "motor {}: RMS current {:.2} A while moving: {self}",
                j + 1,
                c.rms_current_a
            );
        }
    }

    /// Panics unless every motor's command is free of a limit cycle: saturation, RMS current and
    /// spectral power above 50 Hz within the bounds above (issue 10: a loop that tracks by
    /// saturating is a defect).
    pub fn assert_no_limit_cycle(&self) {
        self.assert_command_within_rating();
        for (j, c) in self.command.iter().enumerate() {
            assert!(
                c.hf_samples >= MIN_HF_SAMPLES,
                "motor {}: too few samples to judge the command's spectrum: {} samples in runs of ≥ {MIN_HF_RUN} consecutive cycles (disturbed ones included: {}), {MIN_HF_SAMPLES} needed: {self}",
                j + 1,
                c.hf_samples,
                c.hf_disturbed_included
            );
            assert!(
                c.hf_power_frac < MAX_HF_POWER_FRAC || c.hf_rms_v < HF_RMS_FLOOR_V,
                "motor {}: {:.1} % of the command's power ({:.3} V RMS) above 50 Hz — a limit cycle: {self}",
                j + 1,
                c.hf_power_frac * 100.0,
                c.hf_rms_v
            );
        }
    }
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
        for (j, c) in self.command.iter().enumerate() {
            write!(
                f,
                "; motor {}: {:.2} % saturated, {:.2} A RMS, {:.2} % ({:.3} V RMS) above 50 Hz{}",
                j + 1,
                c.saturation_frac * 100.0,
                c.rms_current_a,
                c.hf_power_frac * 100.0,
                c.hf_rms_v,
                if c.hf_disturbed_included {
                    " (spectrum over every sample, the disturbed ones included)"
                } else {
                    ""
                }
            )?;
        }
        if self.reapproaches > 0 {
            write!(
                f,
                "; {} re-approach(es) after a stale stream",
                self.reapproaches
            )?;
        }
        if self.retries > 0 {
            write!(
                f,
                "; after {} stall-explained fault(s), reset and streamed again",
                self.retries
            )?;
        }
        if self.moving > 0 {
            write!(
                f,
                "; {} of {} moving samples judged",
                self.moving_judged, self.moving
            )?;
        }
        if let Some(needed) = self.disturbed_included {
            write!(
                f,
                "; only {} undisturbed samples ({needed} needed): percentiles and command figures over all {} samples, {DISTURBED_INCLUDED}",
                self.judged,
                self.judged + self.unjudged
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
    stale_setpoint_age_ns: u64,
    stale: bool,
    judge_from_ns: Option<u64>,
    settle_s: f64,
    start_ns: Option<u64>,
    last_cycle: Option<u64>,
    quiet_from_cycle: u64,
    last_disturbance: Option<u64>,
    /// |e| and |FK − ref| of every Enabled sample after the settling time, and whether it was
    /// judged (outside every recovery window).
    errs: Vec<(bool, f64, f64)>,
    /// The same samples' command: (cycle, judged, moving, [u, u_unsat, current] per motor of
    /// leg 0).
    cmds: Vec<(u64, bool, bool, [[f64; 3]; 3])>,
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
            stale_setpoint_age_ns: (hiprehab_core::config::Config::default()
                .daemon
                .setpoint_hold_s
                * 1e9) as u64,
            stale: false,
            judge_from_ns: None,
            settle_s,
            start_ns: None,
            last_cycle: None,
            quiet_from_cycle: 0,
            last_disturbance: None,
            errs: Vec::with_capacity(8192),
            cmds: Vec::with_capacity(8192),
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
        if is_late_wake(t.wake_latency_ns, self.period_ns) {
            return Some("daemon woke late");
        }
        if t.cycle.saturating_sub(t.feedback_cycle) > MAX_FEEDBACK_AGE_CYCLES {
            return Some("feedback late");
        }
        if t.motors[..3]
            .iter()
            .any(|m| m.fault.intersects(motor_fault::COMMAND_TIMEOUT))
        {
            return Some("a drive stopped (CommandTimeout)");
        }
        if t.setpoint_sequence != 0 {
            let age_ns = t.timestamp_ns.saturating_sub(t.setpoint_timestamp_ns);
            if age_ns > self.stale_setpoint_age_ns {
                return Some(STREAM_STALE);
            }
            if age_ns > self.max_setpoint_age_ns {
                return Some("setpoint late");
            }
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
        let stale = why == Some(STREAM_STALE);
        if self.stale && !stale && t.state == State::Enabled as u8 {
            self.out.reapproaches += 1;
        }
        self.stale = stale;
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
        let judged = t.cycle >= self.quiet_from_cycle;
        let v = [0, 1, 2].map(|j| t.motors[j].ref_vel_rad_s);
        let moving =
            hiprehab_core::quality::is_moving(hiprehab_core::quality::motion_ref_speed_rad_s(&v));
        self.errs.push((judged, e, fk));
        self.cmds.push((
            t.cycle,
            judged,
            moving,
            [0, 1, 2].map(|j| {
                [
                    t.motors[j].u_v,
                    t.motors[j].u_unsat_v,
                    t.motors[j].current_a,
                ]
            }),
        ));
        if !judged {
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
    }

    /// [`CommandFigures`] of every motor over the judged samples (`all`: over every sample,
    /// the disturbed ones included), at the rail `u_max_v`.
    fn command_figures(&self, u_max_v: f64, all: bool) -> [CommandFigures; 3] {
        let cmds: Vec<(u64, bool, [[f64; 3]; 3])> = self
            .cmds
            .iter()
            .filter(|c| all || c.1)
            .map(|c| (c.0, c.2, c.3))
            .collect();
        // The runs of consecutive cycles among those samples, the short ones left out.
        let mut runs = Vec::new();
        let mut start = 0usize;
        for i in 1..=cmds.len() {
            if i == cmds.len() || cmds[i].0 != cmds[i - 1].0 + 1 {
                if i - start >= MIN_HF_RUN {
                    runs.push((start, i));
                }
                start = i;
            }
        }
        let dt_s = self.period_ns as f64 * 1e-9;
        [0, 1, 2].map(|j| {
            let moving: Vec<_> = cmds.iter().filter(|c| c.1).map(|c| c.2[j]).collect();
            let n = moving.len().max(1) as f64;
            let sat = moving
                .iter()
                .filter(|m| hiprehab_core::quality::is_saturated(m[0], m[1], u_max_v))
                .count() as f64
                / n;
            let rms = (moving.iter().map(|m| m[2] * m[2]).sum::<f64>() / n).sqrt();
            // Power-weighted over the runs: Σ (share × variance × n) / Σ (variance × n).
            let (mut hf_power, mut power, mut n_runs) = (0.0, 0.0, 0usize);
            for &(a, b) in &runs {
                let run: Vec<f64> = cmds[a..b].iter().map(|c| c.2[j][0]).collect();
                let mean = run.iter().sum::<f64>() / run.len() as f64;
                let var =
                    run.iter().map(|u| (u - mean) * (u - mean)).sum::<f64>() / run.len() as f64;
                let share = hiprehab_core::quality::hf_power_fraction(&run, dt_s).unwrap_or(0.0);
                hf_power += share * var * run.len() as f64;
                power += var * run.len() as f64;
                n_runs += run.len();
            }
            let hf = if power > 0.0 { hf_power / power } else { 0.0 };
            let hf_rms_v = if n_runs > 0 {
                (hf_power / n_runs as f64).sqrt()
            } else {
                0.0
            };
            CommandFigures {
                saturation_frac: sat,
                rms_current_a: rms,
                hf_power_frac: hf,
                hf_rms_v,
                hf_samples: n_runs,
                hf_disturbed_included: all,
            }
        })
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

    /// The result; if less than [`MIN_JUDGED_FRACTION`] of the samples after the settling time
    /// could be judged, and not [`MIN_JUDGED_SAMPLES`] covering the motion either, over every
    /// sample ([`Tracking::disturbed_included`]).
    pub fn finish(self) -> Tracking {
        let total = self.out.judged + self.out.unjudged;
        let min = (MIN_JUDGED_FRACTION * total as f64).ceil() as usize;
        self.finish_with(min.max(1))
    }

    /// The result: the percentiles and command figures of the judged samples; if fewer than
    /// `min_judged` were judged (and not [`MIN_JUDGED_SAMPLES`] holding
    /// [`MIN_JUDGED_MOVING_FRACTION`] of the moving samples), the larger of those and the same over every sample, the
    /// disturbed ones included ([`Tracking::disturbed_included`]). Panics without any Enabled
    /// sample after the settling time.
    pub fn finish_with(mut self, min_judged: usize) -> Tracking {
        let total = self.out.judged + self.out.unjudged;
        assert!(total > 0, "no Enabled telemetry after the settling time");
        let u_max_v = hiprehab_core::controller::ControllerConfig::default().u_max_v;
        let p99_of = |errs: &[(bool, f64, f64)], all: bool| {
            let (e, fk): (Vec<f64>, Vec<f64>) = errs
                .iter()
                .filter(|x| all || x.0)
                .map(|x| (x.1, x.2))
                .unzip();
            if e.is_empty() {
                (0.0, 0.0)
            } else {
                (crate::p99(e), crate::p99(fk))
            }
        };
        let judged = self.command_figures(u_max_v, false);
        let all = self.command_figures(u_max_v, true);
        let (p99_e, p99_fk) = p99_of(&self.errs, false);
        let moving = self.cmds.iter().filter(|c| c.2).count();
        let moving_judged = self.cmds.iter().filter(|c| c.1 && c.2).count();
        (self.out.moving, self.out.moving_judged) = (moving, moving_judged);
        let enough = self.out.judged >= min_judged
            || (self.out.judged >= MIN_JUDGED_SAMPLES
                && moving_judged as f64 >= MIN_JUDGED_MOVING_FRACTION * moving as f64);
        // Each figure over the judged samples, or (too few of them) the larger of that and the
        // same over every sample.
        self.out.command = [0, 1, 2].map(|j| {
            let (a, u) = (all[j], judged[j]);
            let mut c = if enough {
                u
            } else {
                CommandFigures {
                    saturation_frac: a.saturation_frac.max(u.saturation_frac),
                    rms_current_a: a.rms_current_a.max(u.rms_current_a),
                    ..u
                }
            };
            if u.hf_samples < MIN_HF_SAMPLES {
                c.hf_power_frac = a.hf_power_frac.max(u.hf_power_frac);
                c.hf_rms_v = a.hf_rms_v.max(u.hf_rms_v);
                c.hf_samples = a.hf_samples;
                c.hf_disturbed_included = true;
            }
            c
        });
        if enough {
            (self.out.p99_e_deg, self.out.p99_fk_deg) = (p99_e, p99_fk);
            return self.out;
        }
        let (all_e, all_fk) = p99_of(&self.errs, true);
        self.out.p99_e_deg = p99_e.max(all_e);
        self.out.p99_fk_deg = p99_fk.max(all_fk);
        self.out.disturbed_included = Some(min_judged);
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

    /// A smooth command passes the limit-cycle check; a ±24 V square wave at 125 Hz (the literal
    /// preset's hold) fails it on saturation and on power above 50 Hz.
    #[test]
    fn the_limit_cycle_check_tells_a_smooth_command_from_a_saturated_oscillation() {
        let run = |u: &dyn Fn(u64) -> f64| {
            let mut j = TrackingJudge::new(1_000_000, 0.0);
            for c in 1..=3000u64 {
                let mut t = sample(c, 0.01);
                t.motors[0].ref_vel_rad_s = 0.5;
                for m in 0..3 {
                    t.motors[m].u_v = u(c);
                    t.motors[m].u_unsat_v = u(c) * 1.5;
                    t.motors[m].current_a = u(c) / 24.0 * 4.6;
                }
                j.observe(&t);
            }
            j.finish()
        };
        let smooth = run(&|c| 3.0 * (c as f64 * 1e-3 * std::f64::consts::TAU).sin());
        smooth.assert_no_limit_cycle();
        assert_eq!(smooth.command[0].hf_samples, 3000);
        let limit_cycle = run(&|c| if (c / 4) % 2 == 0 { 24.0 } else { -24.0 });
        let c = limit_cycle.command[0];
        assert!(
            c.saturation_frac > 0.99 && c.rms_current_a > 4.5 && c.hf_power_frac > 0.9,
            "{c:?}"
        );
        assert!(std::panic::catch_unwind(|| limit_cycle.assert_no_limit_cycle()).is_err());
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

    /// A source silent for longer than the hold: the stale stream, the stop and the wait for
    /// rest are one disturbance's window (every sample of it a stale setpoint) that runs
    /// RECOVERY_CYCLES into the new stream, and it counts as one re-approach.
    #[test]
    fn a_stale_stream_and_its_reapproach_are_left_out_and_counted() {
        let mut j = TrackingJudge::new(1_000_000, 0.0);
        for c in 1..=2000u64 {
            let mut t = sample(c, if (400..999).contains(&c) { 2.9 } else { 0.1 });
            if (300..900).contains(&c) {
                // The last setpoint arrived at cycle 299; the new stream starts at cycle 900.
                t.setpoint_timestamp_ns = 299 * 1_000_000 - 300_000;
                t.setpoint_sequence = 299;
            }
            j.observe(&t);
        }
        let r = j.finish();
        assert_eq!(r.reapproaches, 1, "{r}");
        // Late from cycle 304 (5.3 ms old), stale from 399 (100.3 ms), judged again from 999,
        // RECOVERY_CYCLES after the last stale sample.
        assert_eq!((r.judged, r.unjudged), (1305, 695), "{r}");
        assert_eq!(
            r.causes,
            [("setpoint late", 95), (STREAM_STALE, 501)],
            "{r}"
        );
        assert!((r.max_e_deg - 0.1).abs() < 1e-9, "{r}");
    }

    #[test]
    #[should_panic(expected = "tracking spike")]
    fn an_undisturbed_spike_fails() {
        let mut j = TrackingJudge::new(1_000_000, 0.0);
        for c in 1..=1000 {
            j.observe(&sample(c, if c == 700 { 3.5 } else { 0.1 }));
        }
    }

    /// A machine that stalls every 90 ms leaves no sample outside a recovery window: the run is
    /// not passed by default, it is judged on every sample, the disturbed ones included — so the
    /// error a stall brings counts against the test's bound instead of being left out.
    #[test]
    fn a_run_that_is_mostly_disturbed_is_judged_on_every_sample() {
        let run = |stall_e_deg: f64| {
            let mut j = TrackingJudge::new(1_000_000, 0.0);
            for c in 1..=1000u64 {
                let mut t = sample(c, if c % 90 < 30 { stall_e_deg } else { 0.1 });
                t.motors[0].ref_vel_rad_s = 0.5;
                t.motors[0].u_v = if c % 90 < 30 && stall_e_deg > 1.0 {
                    24.0
                } else {
                    1.0
                };
                t.motors[0].u_unsat_v = t.motors[0].u_v * 2.0;
                if c % 90 == 0 {
                    t.wake_latency_ns = 5_000_000;
                }
                j.observe(&t);
            }
            j.finish()
        };
        let calm = run(0.1);
        assert_eq!(
            (calm.judged, calm.disturbed_included),
            (89, Some(500)),
            "{calm}"
        );
        assert!((calm.p99_e_deg - 0.1).abs() < 1e-9, "{calm}");
        assert!(
            calm.to_string().contains("the disturbed ones included"),
            "{calm}"
        );
        // A stall that costs 2° for 30 ms in every 90: the p99 shows it, and the rail too.
        let rough = run(2.0);
        assert!((rough.p99_e_deg - 2.0).abs() < 1e-9, "{rough}");
        assert!(rough.command[0].saturation_frac > 0.3, "{rough}");
        assert!(std::panic::catch_unwind(|| rough.assert_command_within_rating()).is_err());
    }

    /// Fewer than half judged, but a thousand and more, spread over the motion: judged on them.
    /// The same count taken from the rest phases only is not enough.
    #[test]
    fn a_thousand_undisturbed_samples_over_the_motion_are_enough() {
        let run = |stall_while_moving_only: bool| {
            let mut j = TrackingJudge::new(1_000_000, 0.0);
            for c in 1..=4000u64 {
                let moving = c % 1000 < 600; // 600 cycles moving, 400 at rest
                let mut t = sample(c, if c % 300 < 100 { 0.1 } else { 0.3 });
                t.motors[0].ref_vel_rad_s = if moving { 0.5 } else { 0.0 };
                // a stall every 150 cycles (its window: 100 of them), or every 50 while moving
                if (!stall_while_moving_only && c % 150 == 0)
                    || (stall_while_moving_only && moving && c % 50 == 0)
                {
                    t.wake_latency_ns = 3_000_000;
                }
                j.observe(&t);
            }
            j.finish()
        };
        let spread = run(false);
        assert!(
            spread.judged >= MIN_JUDGED_SAMPLES && spread.judged < 2000,
            "{spread}"
        );
        assert_eq!(spread.disturbed_included, None, "{spread}");
        assert!(spread.moving_judged * 10 >= spread.moving, "{spread}");
        let rest_only = run(true);
        assert!(rest_only.judged >= MIN_JUDGED_SAMPLES, "{rest_only}");
        assert!(
            rest_only.moving_judged * 10 < rest_only.moving,
            "{rest_only}"
        );
        assert!(rest_only.disturbed_included.is_some(), "{rest_only}");
    }

    /// Runs of judged samples too short for the spectrum: it is taken over every sample's runs,
    /// which a stall's chatter then counts against.
    #[test]
    fn a_spectrum_short_of_judged_runs_includes_the_disturbed_samples() {
        let run = |chatter: bool| {
            let mut j = TrackingJudge::new(1_000_000, 0.0);
            for c in 1..=3000u64 {
                let mut t = sample(c, 0.1);
                t.motors[0].ref_vel_rad_s = 0.5;
                let smooth = 3.0 * (c as f64 * 1e-3 * std::f64::consts::TAU).sin();
                // every 200 cycles a late wake-up; chatter (±3 V at 250 Hz) in its window
                t.motors[0].u_v = if chatter && c % 200 < 100 {
                    smooth + if c % 4 < 2 { 3.0 } else { -3.0 }
                } else {
                    smooth
                };
                if c % 200 == 0 {
                    t.wake_latency_ns = 2_000_000;
                }
                j.observe(&t);
            }
            j.finish()
        };
        let clean = run(false);
        let c = clean.command[0];
        assert_eq!(clean.disturbed_included, None, "{clean}");
        assert!(
            c.hf_disturbed_included && c.hf_samples == 3000 && c.hf_power_frac < MAX_HF_POWER_FRAC,
            "{c:?}"
        );
        clean.assert_no_limit_cycle();
        let chattering = run(true);
        assert!(
            chattering.command[0].hf_power_frac > MAX_HF_POWER_FRAC,
            "{chattering}"
        );
        assert!(std::panic::catch_unwind(|| chattering.assert_no_limit_cycle()).is_err());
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

    /// The witness's rule in time is the judge's in cycles: a stall's window runs from its start
    /// through RECOVERY_CYCLES periods after the late wake-up that ended it, and no further.
    #[test]
    fn a_stall_window_covers_the_stall_and_its_recovery_only() {
        let p = 1_000_000;
        assert!(!is_late_wake(p, p) && is_late_wake(p + 1, p));
        // a 14 ms stall ending at t = 10 s
        let (a, b) = (10_000_000_000 - 14_000_000, 10_000_000_000);
        assert!(!within_stall_window(a, b, a - 1, p));
        assert!(within_stall_window(a, b, a, p));
        assert!(within_stall_window(a, b, b, p));
        assert!(within_stall_window(a, b, b + RECOVERY_CYCLES * p - 1, p));
        assert!(!within_stall_window(a, b, b + RECOVERY_CYCLES * p, p));
        // the same bound as disturbed_at, in cycles
        let mut j = TrackingJudge::new(p, 0.0);
        let mut t = sample(10_000, 0.1);
        t.wake_latency_ns = 14_000_000;
        j.observe(&t);
        assert!(
            j.disturbed_at(10_000 + RECOVERY_CYCLES - 1)
                && !j.disturbed_at(10_000 + RECOVERY_CYCLES)
        );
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
        let mut k = TrackingJudge::new(1_000_000, 0.0);
        for c in 1..=300 {
            k.observe(&sample(c, 0.1));
        }
        assert_eq!(k.finish_with(301).disturbed_included, Some(301));
        let r = j.finish_with(200);
        assert_eq!((r.judged, r.disturbed_included), (200, None));
    }
}
