//! The pre-flight check: the whole plan, sampled exactly as it will be published (every
//! `1/rate_hz` s) and [`ACCEL_OVERSAMPLING`] times finer for accelerations, against the `[limits]`
//! of the configuration and the kinematics of every configured leg.
//!
//! At every setpoint sample and leg: finite values; the range of motion (what the daemon rejects
//! setpoints outside of); |rate| ≤ `max_rate_deg_s` (daemon rejection); the change from the
//! previous setpoint ≤ `setpoint_jump_deg` (so a sample is accepted even when two arrive in the
//! same daemon cycle); [`Mechanism::ik`] solvable; [`LimitsConfig::check_joints`]; Jacobian
//! condition ≤ `max_condition` (the daemon faults with `Singularity` above it). At every fine
//! sample: |acceleration| ≤ `max_accel_deg_s2`, and the finite-difference rate and acceleration
//! between fine samples within the limits (catches steps at segment seams).
//!
//! The planner keeps a small [`Guard`] band inside each limit so that the trajectory also stays
//! within the limits *between* the checked samples (the property test samples finer and checks
//! the configured limits). The first violation in time is reported with its time, segment,
//! leg, axis, value and limit.

use hiprehab_core::config::{Config, LimitError, LimitsConfig};
use hiprehab_core::kinematics::{IkError, Leg, Mechanism, Pose};
use serde::Serialize;

use crate::motion::AXIS_NAMES;
use crate::plan::{Plan, SegmentKind};

/// Fine samples per setpoint period for the acceleration checks.
pub const ACCEL_OVERSAMPLING: u32 = 10;

/// How far inside each configured limit the planner stays.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Guard {
    /// Range of motion shrunk by this on both sides, deg.
    pub rom_deg: f64,
    /// Rate limit reduced by this fraction.
    pub rate_frac: f64,
    /// Acceleration limit reduced by this fraction.
    pub accel_frac: f64,
    /// Joint range shrunk by this on both sides, deg.
    pub joint_deg: f64,
    /// Condition-number limit reduced by this fraction.
    pub condition_frac: f64,
    /// Setpoint-to-setpoint change limit reduced by this fraction.
    pub step_frac: f64,
}

impl Default for Guard {
    fn default() -> Self {
        Self {
            rom_deg: 0.05,
            rate_frac: 0.005,
            accel_frac: 0.005,
            joint_deg: 0.1,
            condition_frac: 0.01,
            step_frac: 0.005,
        }
    }
}

/// What is violated.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ViolationKind {
    /// NaN or infinite value (a bug or absurd input).
    #[error("{axis} is not finite")]
    NonFinite {
        /// Axis name.
        axis: &'static str,
    },
    /// Outside the range of motion.
    #[error("{axis} = {value_deg:.3}° outside the range of motion [{min_deg:.2}°, {max_deg:.2}°] (limits.{key} = [{configured_min_deg}, {configured_max_deg}] less the planner's {guard_deg}° guard band)")]
    RangeOfMotion {
        /// Axis name.
        axis: &'static str,
        /// Config key.
        key: &'static str,
        /// Value, deg.
        value_deg: f64,
        /// Checked range, deg.
        min_deg: f64,
        /// Checked range, deg.
        max_deg: f64,
        /// Configured range, deg.
        configured_min_deg: f64,
        /// Configured range, deg.
        configured_max_deg: f64,
        /// Guard band, deg.
        guard_deg: f64,
    },
    /// Rate above the limit.
    #[error("{axis} rate {value_deg_s:.2}°/s exceeds {limit_deg_s:.2}°/s (limits.max_rate_deg_s = {configured_deg_s} less the planner's {guard_pct}% guard)")]
    Rate {
        /// Axis name.
        axis: &'static str,
        /// |rate|, deg/s.
        value_deg_s: f64,
        /// Checked limit, deg/s.
        limit_deg_s: f64,
        /// Configured limit, deg/s.
        configured_deg_s: f64,
        /// Guard, %.
        guard_pct: f64,
    },
    /// Acceleration above the limit.
    #[error("{axis} acceleration {value_deg_s2:.1}°/s² exceeds {limit_deg_s2:.1}°/s² (limits.max_accel_deg_s2 = {configured_deg_s2} less the planner's {guard_pct}% guard)")]
    Accel {
        /// Axis name.
        axis: &'static str,
        /// |acceleration|, deg/s².
        value_deg_s2: f64,
        /// Checked limit, deg/s².
        limit_deg_s2: f64,
        /// Configured limit, deg/s².
        configured_deg_s2: f64,
        /// Guard, %.
        guard_pct: f64,
    },
    /// The rate changes faster than the acceleration limit allows between two fine samples
    /// (a velocity step).
    #[error("{axis} rate changes by {delta_deg_s:.2}°/s within {dt_ms:.3} ms (a velocity step: more than limits.max_accel_deg_s2 = {configured_deg_s2} allows)")]
    RateStep {
        /// Axis name.
        axis: &'static str,
        /// Change of rate, deg/s.
        delta_deg_s: f64,
        /// Interval, ms.
        dt_ms: f64,
        /// Configured acceleration limit, deg/s².
        configured_deg_s2: f64,
    },
    /// The pose moves faster than the rate limit allows between two fine samples (a jump).
    #[error("{axis} moves by {delta_deg:.4}° within {dt_ms:.3} ms (a position jump: more than limits.max_rate_deg_s = {configured_deg_s} allows)")]
    PositionStep {
        /// Axis name.
        axis: &'static str,
        /// Change, deg.
        delta_deg: f64,
        /// Interval, ms.
        dt_ms: f64,
        /// Configured rate limit, deg/s.
        configured_deg_s: f64,
    },
    /// Consecutive setpoints differ by more than the daemon's jump tolerance.
    #[error("{axis} changes by {step_deg:.3}° between consecutive setpoints at {rate_hz} Hz, more than {limit_deg:.3}° (limits.setpoint_jump_deg = {configured_deg} less the planner's guard): raise --rate-hz")]
    Step {
        /// Axis name.
        axis: &'static str,
        /// Change, deg.
        step_deg: f64,
        /// Checked limit, deg.
        limit_deg: f64,
        /// Configured limit, deg.
        configured_deg: f64,
        /// Setpoint rate, Hz.
        rate_hz: f64,
    },
    /// No inverse-kinematics solution.
    #[error("inverse kinematics has no solution at pose ({alpha_deg:.3}°, {beta_deg:.3}°, {gamma_deg:.3}°): {error}")]
    Ik {
        /// The kinematics' reason.
        error: IkError,
        /// Pose, deg.
        alpha_deg: f64,
        /// Pose, deg.
        beta_deg: f64,
        /// Pose, deg.
        gamma_deg: f64,
    },
    /// An actuated joint outside its range.
    #[error("motor {motor} = {value_deg:.3}° outside the joint range [{min_deg:.2}°, {max_deg:.2}°] (limits.joint_deg = [{configured_min_deg}, {configured_max_deg}] less the planner's {guard_deg}° guard band)")]
    Joint {
        /// Motor number of the leg (1..=3).
        motor: usize,
        /// Value, deg.
        value_deg: f64,
        /// Checked range, deg.
        min_deg: f64,
        /// Checked range, deg.
        max_deg: f64,
        /// Configured range, deg.
        configured_min_deg: f64,
        /// Configured range, deg.
        configured_max_deg: f64,
        /// Guard band, deg.
        guard_deg: f64,
    },
    /// Near a singularity.
    #[error("Jacobian condition number {value:.1} exceeds {limit:.1} (limits.max_condition = {configured} less the planner's guard): too close to a singularity")]
    Condition {
        /// Condition number.
        value: f64,
        /// Checked limit.
        limit: f64,
        /// Configured limit.
        configured: f64,
    },
}

/// The first point of the plan that violates a limit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("trajectory refused: at t = {t_s:.4} s ({segment}, {leg} leg): {kind}")]
pub struct Violation {
    /// Plan time, s.
    pub t_s: f64,
    /// Segment label.
    pub segment: String,
    /// `right` / `left`.
    pub leg: &'static str,
    /// What.
    pub kind: ViolationKind,
}

/// Peak of a quantity and when it occurs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct Peak {
    /// Value.
    pub value: f64,
    /// Plan time, s.
    pub t_s: f64,
}

impl Peak {
    fn update(&mut self, v: f64, t_s: f64) {
        if v > self.value {
            *self = Peak { value: v, t_s };
        }
    }
}

/// One segment in the summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentSummary {
    /// Label.
    pub label: String,
    /// Role.
    pub kind: SegmentKind,
    /// Start, s.
    pub start_s: f64,
    /// Duration, s.
    pub duration_s: f64,
}

/// The limits the plan was checked against (configured values).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CheckedLimits {
    /// Range of motion per axis [min, max], deg.
    pub rom_deg: [[f64; 2]; 3],
    /// deg/s.
    pub max_rate_deg_s: f64,
    /// deg/s².
    pub max_accel_deg_s2: f64,
    /// Joint range [min, max], deg.
    pub joint_deg: [f64; 2],
    /// Condition-number limit.
    pub max_condition: f64,
    /// Setpoint jump tolerance, deg.
    pub setpoint_jump_deg: f64,
    /// The planner's guard band.
    pub guard: Guard,
}

/// What a passed check found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckSummary {
    /// Plan duration, s.
    pub duration_s: f64,
    /// Setpoint rate, Hz.
    pub rate_hz: f64,
    /// Setpoints that will be published.
    pub setpoints: u64,
    /// Legs checked.
    pub legs: Vec<&'static str>,
    /// The segments.
    pub segments: Vec<SegmentSummary>,
    /// Lowest pose per axis over all legs, deg.
    pub pose_min_deg: [f64; 3],
    /// Highest pose per axis over all legs, deg.
    pub pose_max_deg: [f64; 3],
    /// Peak |rate| per axis, deg/s.
    pub peak_rate_deg_s: [Peak; 3],
    /// Peak |acceleration| per axis, deg/s².
    pub peak_accel_deg_s2: [Peak; 3],
    /// Largest change between consecutive setpoints, deg.
    pub max_step_deg: f64,
    /// Lowest actuated joint angle, deg.
    pub joint_min_deg: f64,
    /// Highest actuated joint angle, deg.
    pub joint_max_deg: f64,
    /// Largest Jacobian condition number.
    pub max_condition: f64,
    /// The configured limits.
    pub limits: CheckedLimits,
}

impl std::fmt::Display for CheckSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let l = &self.limits;
        writeln!(
            f,
            "plan: {:.3} s, {} setpoints at {} Hz, legs: {}",
            self.duration_s,
            self.setpoints,
            self.rate_hz,
            self.legs.join(", ")
        )?;
        for s in &self.segments {
            writeln!(
                f,
                "  {:>8.3} s  {:>8.3} s  {:<10}  {}",
                s.start_s,
                s.duration_s,
                format!("{:?}", s.kind).to_lowercase(),
                s.label
            )?;
        }
        writeln!(f, "  axis      pose range [deg]         ROM [deg]        peak rate [deg/s] (limit)   peak accel [deg/s^2] (limit)")?;
        for (k, axis) in AXIS_NAMES.iter().enumerate() {
            writeln!(
                f,
                "  {:<6} [{:>8.3}, {:>8.3}]   [{:>6.1}, {:>6.1}]   {:>8.2} @ {:>7.3} s ({:>6.1})   {:>9.1} @ {:>7.3} s ({:>7.1})",
                axis,
                self.pose_min_deg[k],
                self.pose_max_deg[k],
                l.rom_deg[k][0],
                l.rom_deg[k][1],
                self.peak_rate_deg_s[k].value,
                self.peak_rate_deg_s[k].t_s,
                l.max_rate_deg_s,
                self.peak_accel_deg_s2[k].value,
                self.peak_accel_deg_s2[k].t_s,
                l.max_accel_deg_s2
            )?;
        }
        writeln!(f, "  joints [{:.3}, {:.3}]° (limit [{}, {}]°), max condition {:.2} (limit {}), max setpoint step {:.4}° (limit {}°)", self.joint_min_deg, self.joint_max_deg, l.joint_deg[0], l.joint_deg[1], self.max_condition, l.max_condition, self.max_step_deg, l.setpoint_jump_deg)?;
        write!(
            f,
            "  OK: within every limit (guard band: ROM {}°, rate/accel {}%, joints {}°)",
            l.guard.rom_deg,
            l.guard.rate_frac * 100.0,
            l.guard.joint_deg
        )
    }
}

const ROM_KEYS: [&str; 3] = ["alpha_deg", "beta_deg", "gamma_deg"];

/// Checks plans against one configuration at one setpoint rate.
#[derive(Debug, Clone)]
pub struct Checker {
    limits: LimitsConfig,
    mechs: Vec<(Leg, Mechanism)>,
    rate_hz: f64,
    guard: Guard,
}

impl Checker {
    /// For the legs, geometry and limits of `cfg` (validated), publishing at `rate_hz`.
    pub fn new(cfg: &Config, rate_hz: f64) -> Self {
        Self::with_guard(cfg, rate_hz, Guard::default())
    }

    /// As [`Checker::new`] with another guard band.
    pub fn with_guard(cfg: &Config, rate_hz: f64, guard: Guard) -> Self {
        let mechs = cfg
            .robot
            .legs
            .iter()
            .map(|&l| (l, Mechanism::new(&cfg.geometry, l)))
            .collect();
        Self {
            limits: cfg.limits,
            mechs,
            rate_hz,
            guard,
        }
    }

    /// The setpoint rate, Hz.
    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    /// Where a plan may start from the robot's pose `pose_rad` (the daemon's reference, one leg):
    /// each axis moved into the guarded range of motion. The daemon keeps its reference within
    /// the configured range, at its edge at most (a robot enabled at a pose beyond the edge, within
    /// the pose margin, is anchored there); a plan starting at that edge would be refused by the
    /// guard band, so the approach starts up to [`Guard::rom_deg`] inside it, a first setpoint
    /// that far from the reference (well within `limits.setpoint_jump_deg`). A pose beyond the
    /// configured range is not moved more than the guard band and is refused by [`Checker::check`].
    pub fn start_within_rom(&self, pose_rad: [f64; 3]) -> [f64; 3] {
        let rom = [
            self.limits.alpha_deg,
            self.limits.beta_deg,
            self.limits.gamma_deg,
        ];
        let g = self.guard.rom_deg;
        let mut out = pose_rad;
        for k in 0..3 {
            let (lo, hi) = ((rom[k][0] + g).to_radians(), (rom[k][1] - g).to_radians());
            let (edge_lo, edge_hi) = (rom[k][0].to_radians(), rom[k][1].to_radians());
            if pose_rad[k] < lo && pose_rad[k] >= edge_lo {
                out[k] = lo;
            } else if pose_rad[k] > hi && pose_rad[k] <= edge_hi {
                out[k] = hi;
            }
        }
        out
    }

    /// Acceleration limit with the guard, rad/s² (also the bound for stop ramps).
    pub fn accel_limit_rad_s2(&self) -> f64 {
        (self.limits.max_accel_deg_s2 * (1.0 - self.guard.accel_frac)).to_radians()
    }

    /// Number of setpoints a plan of `duration_s` is published as: `k = 0..=n`, t = min(k/rate, duration).
    pub fn setpoint_count(&self, duration_s: f64) -> u64 {
        (duration_s * self.rate_hz - 1e-9).ceil().max(0.0) as u64 + 1
    }

    /// Check the plan; the first violation in time is returned.
    #[allow(clippy::result_large_err)] // returned once per run, carries the full diagnosis
    pub fn check(&self, plan: &Plan) -> Result<CheckSummary, Violation> {
        self.check_until(plan, plan.duration_s())
    }

    /// [`Checker::check`] of the plan's first `until_s` seconds (a re-entry's new motion: the
    /// rest of it was checked with the original plan).
    #[allow(clippy::result_large_err)]
    pub fn check_until(&self, plan: &Plan, until_s: f64) -> Result<CheckSummary, Violation> {
        let l = &self.limits;
        let g = &self.guard;
        let rom = [l.alpha_deg, l.beta_deg, l.gamma_deg];
        let rate_lim = l.max_rate_deg_s * (1.0 - g.rate_frac);
        let acc_lim = l.max_accel_deg_s2 * (1.0 - g.accel_frac);
        let step_lim = l.setpoint_jump_deg * (1.0 - g.step_frac);
        let cond_lim = l.max_condition * (1.0 - g.condition_frac);
        let mut joint_limits = *l;
        joint_limits.joint_deg = [l.joint_deg[0] + g.joint_deg, l.joint_deg[1] - g.joint_deg];

        let dur = until_s.clamp(0.0, plan.duration_s());
        let n = self.setpoint_count(dur) - 1;
        let fine_rate = self.rate_hz * f64::from(ACCEL_OVERSAMPLING);
        let n_fine = n * u64::from(ACCEL_OVERSAMPLING);

        let mut sum = CheckSummary {
            duration_s: dur,
            rate_hz: self.rate_hz,
            setpoints: n + 1,
            legs: self.mechs.iter().map(|(l, _)| l.name()).collect(),
            segments: plan
                .segments()
                .iter()
                .map(|s| SegmentSummary {
                    label: s.label.clone(),
                    kind: s.kind,
                    start_s: s.start_s,
                    duration_s: s.duration_s,
                })
                .collect(),
            pose_min_deg: [f64::INFINITY; 3],
            pose_max_deg: [f64::NEG_INFINITY; 3],
            peak_rate_deg_s: [Peak::default(); 3],
            peak_accel_deg_s2: [Peak::default(); 3],
            max_step_deg: 0.0,
            joint_min_deg: f64::INFINITY,
            joint_max_deg: f64::NEG_INFINITY,
            max_condition: 0.0,
            limits: CheckedLimits {
                rom_deg: rom,
                max_rate_deg_s: l.max_rate_deg_s,
                max_accel_deg_s2: l.max_accel_deg_s2,
                joint_deg: l.joint_deg,
                max_condition: l.max_condition,
                setpoint_jump_deg: l.setpoint_jump_deg,
                guard: *g,
            },
        };
        let violation = |t_s: f64, leg: Leg, kind: ViolationKind| Violation {
            t_s,
            segment: plan.segments()[plan.segment_index_at(t_s)].label.clone(),
            leg: leg.name(),
            kind,
        };

        let mut prev_coarse: Option<crate::plan::LegSamples> = None;
        let mut prev_fine: Option<(f64, crate::plan::LegSamples)> = None;
        for j in 0..=n_fine {
            // Fine sample: accelerations and finite differences.
            let tf = (j as f64 / fine_rate).min(dur);
            let sf = plan.sample(tf);
            for (leg, _) in &self.mechs {
                let p = &sf[leg.index()];
                for (k, &axis) in AXIS_NAMES.iter().enumerate() {
                    if !(p.pos_rad[k].is_finite()
                        && p.vel_rad_s[k].is_finite()
                        && p.acc_rad_s2[k].is_finite())
                    {
                        return Err(violation(tf, *leg, ViolationKind::NonFinite { axis }));
                    }
                    let a = p.acc_rad_s2[k].to_degrees().abs();
                    sum.peak_accel_deg_s2[k].update(a, tf);
                    if a > acc_lim {
                        return Err(violation(
                            tf,
                            *leg,
                            ViolationKind::Accel {
                                axis,
                                value_deg_s2: a,
                                limit_deg_s2: acc_lim,
                                configured_deg_s2: l.max_accel_deg_s2,
                                guard_pct: g.accel_frac * 100.0,
                            },
                        ));
                    }
                    if let Some((tp, prev)) = &prev_fine {
                        let h = tf - tp;
                        if h > 0.0 {
                            let q = &prev[leg.index()];
                            let dv = (p.vel_rad_s[k] - q.vel_rad_s[k]).to_degrees().abs();
                            if dv > l.max_accel_deg_s2 * h {
                                return Err(violation(
                                    tf,
                                    *leg,
                                    ViolationKind::RateStep {
                                        axis,
                                        delta_deg_s: dv,
                                        dt_ms: h * 1e3,
                                        configured_deg_s2: l.max_accel_deg_s2,
                                    },
                                ));
                            }
                            let dp = (p.pos_rad[k] - q.pos_rad[k]).to_degrees().abs();
                            if dp > l.max_rate_deg_s * h {
                                return Err(violation(
                                    tf,
                                    *leg,
                                    ViolationKind::PositionStep {
                                        axis,
                                        delta_deg: dp,
                                        dt_ms: h * 1e3,
                                        configured_deg_s: l.max_rate_deg_s,
                                    },
                                ));
                            }
                        }
                    }
                }
            }
            prev_fine = Some((tf, sf));
            if j % u64::from(ACCEL_OVERSAMPLING) != 0 {
                continue;
            }
            // Setpoint sample, exactly as published.
            let t = ((j / u64::from(ACCEL_OVERSAMPLING)) as f64 / self.rate_hz).min(dur);
            let s = plan.sample(t);
            for (leg, mech) in &self.mechs {
                let p = &s[leg.index()];
                for (k, &axis) in AXIS_NAMES.iter().enumerate() {
                    let v = p.pos_rad[k].to_degrees();
                    sum.pose_min_deg[k] = sum.pose_min_deg[k].min(v);
                    sum.pose_max_deg[k] = sum.pose_max_deg[k].max(v);
                    let (lo, hi) = (rom[k][0] + g.rom_deg, rom[k][1] - g.rom_deg);
                    if !(v >= lo && v <= hi) {
                        return Err(violation(
                            t,
                            *leg,
                            ViolationKind::RangeOfMotion {
                                axis,
                                key: ROM_KEYS[k],
                                value_deg: v,
                                min_deg: lo,
                                max_deg: hi,
                                configured_min_deg: rom[k][0],
                                configured_max_deg: rom[k][1],
                                guard_deg: g.rom_deg,
                            },
                        ));
                    }
                    let r = p.vel_rad_s[k].to_degrees().abs();
                    sum.peak_rate_deg_s[k].update(r, t);
                    if r > rate_lim {
                        return Err(violation(
                            t,
                            *leg,
                            ViolationKind::Rate {
                                axis,
                                value_deg_s: r,
                                limit_deg_s: rate_lim,
                                configured_deg_s: l.max_rate_deg_s,
                                guard_pct: g.rate_frac * 100.0,
                            },
                        ));
                    }
                    if let Some(prev) = &prev_coarse {
                        let step = (p.pos_rad[k] - prev[leg.index()].pos_rad[k])
                            .to_degrees()
                            .abs();
                        sum.max_step_deg = sum.max_step_deg.max(step);
                        if step > step_lim {
                            return Err(violation(
                                t,
                                *leg,
                                ViolationKind::Step {
                                    axis,
                                    step_deg: step,
                                    limit_deg: step_lim,
                                    configured_deg: l.setpoint_jump_deg,
                                    rate_hz: self.rate_hz,
                                },
                            ));
                        }
                    }
                }
                let pose = Pose::new(p.pos_rad[0], p.pos_rad[1], p.pos_rad[2]);
                let ik = mech.ik(&pose).map_err(|error| {
                    let d = pose.to_deg();
                    violation(
                        t,
                        *leg,
                        ViolationKind::Ik {
                            error,
                            alpha_deg: d[0],
                            beta_deg: d[1],
                            gamma_deg: d[2],
                        },
                    )
                })?;
                for th in ik.theta_rad {
                    sum.joint_min_deg = sum.joint_min_deg.min(th.to_degrees());
                    sum.joint_max_deg = sum.joint_max_deg.max(th.to_degrees());
                }
                if let Err(LimitError::Joint {
                    motor,
                    value_deg,
                    min_deg,
                    max_deg,
                }) = joint_limits.check_joints(&ik.theta_rad, 1)
                {
                    return Err(violation(
                        t,
                        *leg,
                        ViolationKind::Joint {
                            motor,
                            value_deg,
                            min_deg,
                            max_deg,
                            configured_min_deg: l.joint_deg[0],
                            configured_max_deg: l.joint_deg[1],
                            guard_deg: g.joint_deg,
                        },
                    ));
                }
                let c = mech.condition_at(&pose, &ik.theta_rad);
                sum.max_condition = sum.max_condition.max(c);
                if c.is_nan() || c > cond_lim {
                    return Err(violation(
                        t,
                        *leg,
                        ViolationKind::Condition {
                            value: c,
                            limit: cond_lim,
                            configured: l.max_condition,
                        },
                    ));
                }
            }
            prev_coarse = Some(s);
        }
        Ok(sum)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::Session;
    use std::path::Path;

    fn plan(text: &str, legs: &[Leg]) -> Plan {
        Plan::build(
            &Session::from_toml_str(text, "t.toml", Path::new(".")).unwrap(),
            legs,
            None,
        )
    }

    fn sine(axis: &str, amp: f64, f: f64, extra: &str) -> String {
        format!("[[exercise]]\nkind = \"sine\"\naxis = \"{axis}\"\namplitude_deg = {amp}\nfrequency_hz = {f}\ncycles = 2\n{extra}\n")
    }

    fn cfg() -> Config {
        Config::default()
    }

    /// A robot whose reference sits at the edge of the range of motion (the daemon anchors it
    /// there when enabled just beyond it; the systemd VM test met it, 2026-12-17) can start a
    /// session: the approach starts inside the guard band. Beyond the configured edge it stays
    /// refused.
    #[test]
    fn a_session_starts_from_the_edge_of_the_range_of_motion() {
        let c = Checker::new(&cfg(), 250.0);
        let session =
            Session::from_toml_str(&sine("x", 10.0, 0.5, ""), "t.toml", Path::new(".")).unwrap();
        let lo_deg = cfg().limits.alpha_deg[0];
        let build = |alpha_rad: f64| {
            Plan::build(
                &session,
                &[Leg::Right],
                Some([[alpha_rad, 0.0, 0.0], [0.0; 3]]),
            )
        };
        let at_edge = [lo_deg.to_radians(), 0.0, 0.0];
        let e = c.check(&build(at_edge[0])).unwrap_err();
        assert!(
            matches!(e.kind, ViolationKind::RangeOfMotion { axis: "α (x)", .. }),
            "{e}"
        );
        let start = c.start_within_rom(at_edge);
        assert!(
            (start[0].to_degrees() - (lo_deg + Guard::default().rom_deg)).abs() < 1e-9,
            "{start:?}"
        );
        assert_eq!(&start[1..], &at_edge[1..]);
        c.check(&build(start[0])).unwrap();
        // Inside the guard band already: unchanged; the upper edge too.
        assert_eq!(c.start_within_rom([0.1, -0.2, 0.3]), [0.1, -0.2, 0.3]);
        let hi = cfg().limits.gamma_deg[1];
        assert!(
            (c.start_within_rom([0.0, 0.0, hi.to_radians()])[2].to_degrees()
                - (hi - Guard::default().rom_deg))
                .abs()
                < 1e-9
        );
        // Beyond the configured edge: not moved in, still refused.
        let beyond = [(lo_deg - 1.0).to_radians(), 0.0, 0.0];
        assert_eq!(c.start_within_rom(beyond), beyond);
        assert!(c.check(&build(beyond[0])).is_err());
    }

    #[test]
    fn the_papers_motions_pass_with_their_peaks() {
        let c = Checker::new(&cfg(), 1000.0);
        for axis in ["x", "y", "z"] {
            let s = c
                .check(&plan(&sine(axis, 30.0, 1.0, ""), &[Leg::Right]))
                .unwrap_or_else(|e| panic!("{axis}: {e}"));
            let k = ["x", "y", "z"].iter().position(|a| *a == axis).unwrap();
            // Full amplitude: peak rate 30·2π = 188.5°/s, peak position 30°.
            assert!((s.peak_rate_deg_s[k].value - 188.5).abs() < 0.5, "{s}");
            assert!((s.pose_max_deg[k] - 30.0).abs() < 0.01, "{s}");
            // Ramps 1 + 2 cycles + 1 s = 4 s at 1 kHz, both ends included.
            assert_eq!(s.setpoints, 4001);
        }
    }

    #[test]
    fn refuses_with_the_first_time_axis_value_and_limit() {
        let c = Checker::new(&cfg(), 1000.0);
        // β beyond the ±35° range of motion. With a 1 s ramp, 40°·e(t)·sin(πt) stays below 23°
        // in the first (ramped) half period and first passes −34.95° at 1.339 s, at full
        // amplitude: 40·sin(1.339π) = −34.99°.
        let e = c
            .check(&plan(&sine("y", 40.0, 0.5, ""), &[Leg::Right]))
            .unwrap_err();
        match e.kind {
            ViolationKind::RangeOfMotion {
                axis,
                value_deg,
                min_deg,
                ..
            } => {
                assert_eq!(axis, "β (y)");
                assert!(value_deg < min_deg && value_deg > min_deg - 0.1, "{e}");
                assert_eq!(min_deg, -34.95);
            }
            k => panic!("{k:?}"),
        }
        assert!((e.t_s - 1.339).abs() < 0.0015, "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("t = ")
                && msg.contains("sine-y")
                && msg.contains("right leg")
                && msg.contains("limits.beta_deg"),
            "{msg}"
        );

        // 33° at 1.25 Hz: peak rate 259°/s > 250°/s on γ, peak acceleration 2035°/s² (plus
        // < 350°/s² from the slow 3 s ramps) is fine.
        let e = c
            .check(&plan(&sine("z", 33.0, 1.25, "ramp_s = 3"), &[Leg::Right]))
            .unwrap_err();
        assert!(
            matches!(e.kind, ViolationKind::Rate { axis: "γ (z)", .. }),
            "{e}"
        );
        assert!(e.to_string().contains("limits.max_rate_deg_s = 250"), "{e}");

        // 10° at 3 Hz: peak acceleration 10·(6π)² = 3553°/s² > 2500 (rate 188°/s is fine).
        let e = c
            .check(&plan(&sine("x", 10.0, 3.0, ""), &[Leg::Right]))
            .unwrap_err();
        assert!(
            matches!(e.kind, ViolationKind::Accel { axis: "α (x)", .. }),
            "{e}"
        );

        // Tighter joint range than the motion needs.
        let mut c2 = cfg();
        c2.limits.joint_deg = [-10.0, 10.0];
        let e = Checker::new(&c2, 1000.0)
            .check(&plan(&sine("x", 30.0, 1.0, ""), &[Leg::Right]))
            .unwrap_err();
        assert!(matches!(e.kind, ViolationKind::Joint { .. }), "{e}");
        assert!(e.to_string().contains("limits.joint_deg"), "{e}");

        // At 100 Hz the paper's 188°/s move 1.9° per setpoint: fine; 240°/s moves 2.4° > 2°.
        assert!(Checker::new(&cfg(), 100.0)
            .check(&plan(&sine("x", 30.0, 1.0, ""), &[Leg::Right]))
            .is_ok());
        let e = Checker::new(&cfg(), 100.0)
            .check(&plan(&sine("x", 30.0, 1.27, ""), &[Leg::Right]))
            .unwrap_err();
        assert!(matches!(e.kind, ViolationKind::Step { .. }), "{e}");
        assert!(e.to_string().contains("--rate-hz"), "{e}");
    }

    #[test]
    fn left_leg_is_checked_in_its_own_coordinates() {
        // Asymmetric β range: the mirrored left leg reaches −β where the right leg reaches +β.
        let mut c = cfg();
        c.robot.legs = vec![Leg::Right, Leg::Left];
        c.limits.beta_deg = [-35.0, 20.0];
        let text = "[[exercise]]\nkind = \"hold\"\npose_deg = [0, -25, 0]\nduration_s = 1\n";
        let p = plan(text, &[Leg::Right, Leg::Left]);
        let e = Checker::new(&c, 500.0).check(&p).unwrap_err();
        assert_eq!(e.leg, "left", "{e}");
        assert!(
            matches!(e.kind, ViolationKind::RangeOfMotion { axis: "β (y)", .. }),
            "{e}"
        );
    }

    #[test]
    fn velocity_and_position_steps_at_seams_are_caught() {
        use crate::motion::{Component, Periodic};
        use hiprehab_core::trajectory::{Axis, Sine};
        // A "sine" built without ramps starts with a 188°/s velocity step: the session parser
        // refuses that, the check refuses it too if it is built directly.
        let mut s = Session::from_toml_str(&sine("x", 30.0, 1.0, ""), "t", Path::new(".")).unwrap();
        let p = Periodic::new(
            [0.0; 3],
            vec![Component {
                axis: Axis::X,
                sine: Sine::paper_pose_motion(),
            }],
            1.0,
            2.0,
            1e-9,
            1e-9,
        );
        s.exercises[0].kind = crate::session::ExerciseKind::Periodic(p);
        let e = Checker::new(&cfg(), 1000.0)
            .check(&Plan::build(&s, &[Leg::Right], None))
            .unwrap_err();
        assert!(
            matches!(
                e.kind,
                ViolationKind::RateStep { .. } | ViolationKind::Accel { .. }
            ),
            "{e}"
        );
        assert!(e.t_s < 0.001, "{e}");
    }
}
