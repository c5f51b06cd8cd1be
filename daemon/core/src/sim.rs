//! Closed-loop simulation without processes, faster than real time:
//! pose trajectory → IK → controller at the control period → plant (sub-stepped) → encoder → FK.
//!
//! The same [`crate::plant::MotorPlant`] is what the emulator runs, and the same
//! [`crate::controller::MotorController`] is what the daemon runs.

use crate::analysis::LoopTiming;
use crate::config::Config;
use crate::controller::{
    reference_at_sample, ControlMode, ControllerConfig, FeedForward, MotorController, StepInput,
};
use crate::kinematics::{Leg, Mechanism, Pose};
use crate::plant::MotorPlant;
use crate::trajectory::{Axis, Sine};

/// One control cycle of a simulated leg (3 motors).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Record {
    /// Time (s).
    pub t_s: f64,
    /// Motor references (rad, joint side).
    pub ref_rad: [f64; 3],
    /// Measured (encoder) joint angles (rad).
    pub meas_rad: [f64; 3],
    /// Tracking errors ref − meas (rad).
    pub err_rad: [f64; 3],
    /// Motor reference rates (rad/s, joint side).
    pub ref_vel_rad_s: [f64; 3],
    /// Commanded voltages (V, after saturation).
    pub u_v: [f64; 3],
    /// Controller output before saturation (V).
    pub u_unsat_v: [f64; 3],
    /// Feed-forward part of the command (V).
    pub u_ff_v: [f64; 3],
    /// The command was clamped at the voltage limit.
    pub saturated: [bool; 3],
    /// Effective gains.
    pub kp_v_per_rad: [f64; 3],
    /// Effective gains.
    pub kd_v_per_rad_s: [f64; 3],
    /// Motor currents (A).
    pub current_a: [f64; 3],
    /// Reference pose (rad), zero for joint-space scenarios.
    pub pose_ref: [f64; 3],
    /// FK pose of the measured joints (rad), zero for joint-space scenarios.
    pub pose_fk: [f64; 3],
}

/// Table-4 style metrics of one motor.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotorMetrics {
    /// Largest |e| over the run (deg).
    pub max_error_deg: f64,
    /// "Stable convergence value": mean |e| over the second period (deg).
    pub stable_deg: f64,
    /// "Convergence time": first time after the initial error peak at which |e| falls to the
    /// stable value (s); 0 when the error never exceeds it.
    pub convergence_s: f64,
    /// Largest |e| after the first period (deg).
    pub max_error_after_first_period_deg: f64,
}

/// Metrics of a step-like start (the paper's Fig. 9/10 comparison).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ResponseMetrics {
    /// Peak tracking error while the motor catches up (deg).
    pub peak_error_deg: f64,
    /// Overshoot: the largest error of the opposite sign after the first zero crossing (deg).
    pub overshoot_deg: f64,
    /// Response time: the first time the motor catches up with the reference, i.e. the first zero
    /// crossing of e after the error has left the band `band_deg` (s); ∞ if it never does.
    pub catch_up_s: f64,
    /// The band that marks the start of the transient (deg).
    pub band_deg: f64,
    /// Integral of |e| over the run (deg·s).
    pub iae_deg_s: f64,
}

/// Errors of a simulation run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// IK refused a reference pose.
    #[error("t = {t_s:.3} s: IK failed: {source}")]
    Ik {
        t_s: f64,
        source: crate::kinematics::IkError,
    },
    /// FK of the measured joints failed.
    #[error("t = {t_s:.3} s: FK failed: {source}")]
    Fk {
        t_s: f64,
        source: crate::kinematics::FkError,
    },
}

/// Sub-steps per control period of the simulation's timing grid (50 µs at 1 kHz): feedback age
/// and command delay are resolved to this grid.
pub const SIM_SUBSTEPS_PER_PERIOD: usize = 20;

/// Ring of past encoder readings, long enough for a 20-period feedback age.
const HISTORY: usize = SIM_SUBSTEPS_PER_PERIOD * 21;

/// A leg of three motors with their controllers, on the stack's timing: the drives sample
/// `feedback_age` before the cycle, the command acts `command_delay` after it (both from
/// [`LoopTiming`]), exactly as `hiprehabd` sees them.
struct Leg3 {
    plants: [MotorPlant; 3],
    ctrls: [MotorController; 3],
    ffs: [FeedForward; 3],
    dt_s: f64,
    age_steps: usize,
    delay_steps: usize,
    /// Encoder angle at every sub-step (ring), for the aged measurement.
    history: Vec<[f64; 3]>,
    /// Commands waiting for their actuation sub-step.
    pending: std::collections::VecDeque<(usize, [f64; 3])>,
    u_applied: [f64; 3],
    substep: usize,
}

impl Leg3 {
    fn new(cfg: &Config, ctrl: ControllerConfig, timing: &LoopTiming) -> Self {
        let dt = cfg.robot.period_s;
        let h = dt / SIM_SUBSTEPS_PER_PERIOD as f64;
        let steps = |s: f64| ((s / h).round().max(0.0) as usize).min(HISTORY - 1);
        Self {
            plants: [
                MotorPlant::new(cfg.plant),
                MotorPlant::new(cfg.plant),
                MotorPlant::new(cfg.plant),
            ],
            ctrls: [
                MotorController::new(ctrl, dt),
                MotorController::new(ctrl, dt),
                MotorController::new(ctrl, dt),
            ],
            ffs: [0, 1, 2].map(|_| FeedForward::new(cfg.plant, dt, ctrl.feedforward_acc_cutoff_hz)),
            dt_s: dt,
            age_steps: steps(timing.feedback_age_s),
            delay_steps: steps(timing.command_delay_s),
            history: vec![[0.0; 3]; HISTORY],
            pending: std::collections::VecDeque::new(),
            u_applied: [0.0; 3],
            substep: 0,
        }
    }

    /// One control cycle at `t_s`: read the aged encoders → controller → queue the command, then
    /// run the plants over one period (the command acting after the delay).
    fn cycle(&mut self, t_s: f64, refs: [(f64, f64); 3], rec: &mut Record) {
        rec.t_s = t_s;
        let h = self.dt_s / SIM_SUBSTEPS_PER_PERIOD as f64;
        let sample_step = self.substep.saturating_sub(self.age_steps);
        let meas_all = self.history[sample_step % HISTORY];
        let age_s = (self.substep - sample_step) as f64 * h;
        let sample_ns = (sample_step as f64 * h * 1e9).round() as u64;
        let mut u = [0.0; 3];
        for i in 0..3 {
            let meas = if self.substep == 0 {
                self.plants[i].encoder_joint_angle_rad()
            } else {
                meas_all[i]
            };
            let cfg = *self.ctrls[i].config();
            let u_ff = self.ffs[i].update(refs[i].1, 0.0, cfg.feedforward_lead_s);
            let (r_s, v_s) =
                reference_at_sample(refs[i].0, refs[i].1, self.ffs[i].acc_rad_s2(), age_s);
            let out = self.ctrls[i].step_at(&StepInput {
                ref_rad: r_s,
                ref_vel_rad_s: v_s,
                meas_rad: meas,
                meas_sample_ns: sample_ns,
                ref_acc_rad_s2: self.ffs[i].acc_rad_s2(),
                u_ff_v: u_ff,
            });
            rec.ref_rad[i] = refs[i].0;
            rec.ref_vel_rad_s[i] = refs[i].1;
            rec.meas_rad[i] = meas;
            rec.err_rad[i] = out.e_rad;
            rec.u_v[i] = out.u_v;
            rec.u_ff_v[i] = out.u_ff_v;
            rec.u_unsat_v[i] = out.u_unsat_v;
            rec.saturated[i] = out.saturated;
            rec.kp_v_per_rad[i] = out.kp_v_per_rad;
            rec.kd_v_per_rad_s[i] = out.kd_v_per_rad_s;
            rec.current_a[i] = self.plants[i].current_a();
            u[i] = out.u_v;
        }
        self.pending.push_back((self.substep + self.delay_steps, u));
        for _ in 0..SIM_SUBSTEPS_PER_PERIOD {
            while let Some(&(at, cmd)) = self.pending.front() {
                if at > self.substep {
                    break;
                }
                self.u_applied = cmd;
                self.pending.pop_front();
            }
            for i in 0..3 {
                self.plants[i].step(self.u_applied[i], h, 0.0);
            }
            self.substep += 1;
            let enc = [0, 1, 2].map(|i| self.plants[i].encoder_joint_angle_rad());
            self.history[self.substep % HISTORY] = enc;
        }
    }
}

/// Simulate every motor of one leg tracking the same joint-space reference (Fig. 9) on `timing`
/// (the stack's: [`LoopTiming::stack`]).
pub fn run_joint_reference(
    cfg: &Config,
    ctrl: ControllerConfig,
    reference: Sine,
    duration_s: f64,
    timing: &LoopTiming,
) -> Vec<Record> {
    let dt = cfg.robot.period_s;
    let n = (duration_s / dt).round() as usize;
    let mut leg = Leg3::new(cfg, ctrl, timing);
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let t = k as f64 * dt;
        let s = reference.sample(t);
        let mut rec = Record::default();
        leg.cycle(t, [(s.pos_rad, s.vel_rad_s); 3], &mut rec);
        out.push(rec);
    }
    out
}

/// Simulate a pose motion `A·sin(2πft)` about one axis through IK, the controllers, the plants and
/// FK of the encoder angles (Table 4) on `timing` (the stack's: [`LoopTiming::stack`]).
pub fn run_pose_sine(
    cfg: &Config,
    leg: Leg,
    ctrl: ControllerConfig,
    axis: Axis,
    motion: Sine,
    duration_s: f64,
    timing: &LoopTiming,
) -> Result<Vec<Record>, SimError> {
    let dt = cfg.robot.period_s;
    let mech = Mechanism::new(&cfg.geometry, leg);
    let n = (duration_s / dt).round() as usize;
    let mut legs = Leg3::new(cfg, ctrl, timing);
    let mut out = Vec::with_capacity(n);
    let mut fk_guess = Pose::ZERO;
    for k in 0..n {
        let t = k as f64 * dt;
        let pose_at = |t: f64| {
            let mut q = [0.0; 3];
            q[axis.index()] = motion.sample(t).pos_rad;
            Pose::new(q[0], q[1], q[2])
        };
        let pose = pose_at(t);
        // Joint reference velocity by the pose-to-joint Jacobian (exact): θ̇ = J·q̇.
        let mut qd = [0.0; 3];
        qd[axis.index()] = motion.sample(t).vel_rad_s;
        let r = mech
            .reference(&pose, &qd)
            .map_err(|source| SimError::Ik { t_s: t, source })?;
        let refs = std::array::from_fn(|j| (r.ik.theta_rad[j], r.rate_rad_s[j]));
        let mut rec = Record::default();
        legs.cycle(t, refs, &mut rec);
        rec.pose_ref = pose.to_array();
        let fk = mech
            .fk(&rec.meas_rad, &fk_guess, cfg.robot.fk_method)
            .map_err(|source| SimError::Fk { t_s: t, source })?;
        fk_guess = fk.pose;
        rec.pose_fk = fk.pose.to_array();
        out.push(rec);
    }
    Ok(out)
}

/// The control-quality figures ([`crate::quality`]) of motor `m` over `records`, for a reference
/// of period `period_s` (`None`: no period, no tracking figure).
pub fn motor_quality(
    records: &[Record],
    m: usize,
    period_s: Option<f64>,
    dt_s: f64,
    u_max_v: f64,
) -> crate::quality::MotorQuality {
    let col = |f: &dyn Fn(&Record) -> f64| records.iter().map(f).collect::<Vec<f64>>();
    let t = col(&|r| r.t_s);
    let e = col(&|r| r.err_rad[m]);
    let u = col(&|r| r.u_v[m]);
    let uu = col(&|r| r.u_unsat_v[m]);
    let i = col(&|r| r.current_a[m]);
    let speed: Vec<f64> = records
        .iter()
        .map(|r| crate::quality::motion_ref_speed_rad_s(&r.ref_vel_rad_s))
        .collect();
    crate::quality::motor_quality(
        &crate::quality::MotorSignals {
            t_s: &t,
            e_rad: &e,
            u_v: &u,
            u_unsat_v: &uu,
            current_a: &i,
            speed_rad_s: &speed,
        },
        period_s,
        dt_s,
        u_max_v,
    )
}

/// Table-4 metrics of motor `m` for a run whose reference has period `period_s`.
pub fn motor_metrics(records: &[Record], m: usize, period_s: f64) -> MotorMetrics {
    let mut out = MotorMetrics::default();
    let (mut sum, mut count) = (0.0, 0usize);
    let mut peak_t = 0.0;
    for r in records {
        let e = r.err_rad[m].abs().to_degrees();
        if e > out.max_error_deg {
            out.max_error_deg = e;
            if r.t_s < period_s {
                peak_t = r.t_s;
            }
        }
        if r.t_s >= period_s && r.t_s < 2.0 * period_s {
            sum += e;
            count += 1;
        }
        if r.t_s >= period_s {
            out.max_error_after_first_period_deg = out.max_error_after_first_period_deg.max(e);
        }
    }
    out.stable_deg = if count > 0 { sum / count as f64 } else { 0.0 };
    out.convergence_s = records
        .iter()
        .find(|r| r.t_s >= peak_t && r.err_rad[m].abs().to_degrees() <= out.stable_deg)
        .map(|r| {
            if out.max_error_deg <= out.stable_deg {
                0.0
            } else {
                r.t_s
            }
        })
        .unwrap_or(f64::NAN);
    out
}

/// Fig. 9/10 metrics of motor 0 of a joint-reference run.
pub fn response_metrics(records: &[Record], band_deg: f64, dt_s: f64) -> ResponseMetrics {
    let mut out = ResponseMetrics {
        band_deg,
        catch_up_s: f64::INFINITY,
        ..Default::default()
    };
    let mut first_sign = 0.0;
    let mut crossed = false;
    for r in records {
        let e = r.err_rad[0].to_degrees();
        out.iae_deg_s += e.abs() * dt_s;
        if first_sign == 0.0 && e.abs() > band_deg {
            first_sign = e.signum();
        }
        if first_sign != 0.0 {
            if !crossed {
                out.peak_error_deg = out.peak_error_deg.max(e * first_sign);
                if e * first_sign <= 0.0 {
                    crossed = true;
                    out.catch_up_s = r.t_s;
                }
            }
            if crossed {
                out.overshoot_deg = out.overshoot_deg.max(-e * first_sign);
            }
        }
    }
    out
}

/// Result of the Fig. 9/10 comparison.
#[derive(Debug, Clone)]
pub struct Fig9Result {
    /// Plain PD run.
    pub pd: Vec<Record>,
    /// Fuzzy adaptive PD run.
    pub fuzzy: Vec<Record>,
    /// Metrics of the PD run.
    pub pd_metrics: ResponseMetrics,
    /// Metrics of the fuzzy run.
    pub fuzzy_metrics: ResponseMetrics,
}

/// Settling band of the Fig. 9 comparison (deg).
pub const FIG9_BAND_DEG: f64 = 0.01;

/// The paper's Fig. 9/10: 15°·sin(0.5πt), the configured controller as plain PD (fuzzy off) against the same controller with the fuzzy adaptation.
pub fn fig9(cfg: &Config, duration_s: f64) -> Fig9Result {
    let reference = Sine::paper_motor_reference();
    let mut fuzzy_cfg = cfg.controller;
    fuzzy_cfg.mode = ControlMode::FuzzyPd;
    // The same controller with the fuzzy adaptation off (the paper's comparison, eq. 12 with
    // ΔKp = ΔKd = 0).
    let mut pd_cfg = cfg.controller;
    pd_cfg.mode = ControlMode::Pd;
    let timing = LoopTiming::stack(cfg.robot.period_s);
    let pd = run_joint_reference(cfg, pd_cfg, reference, duration_s, &timing);
    let fuzzy = run_joint_reference(cfg, fuzzy_cfg, reference, duration_s, &timing);
    let dt = cfg.robot.period_s;
    Fig9Result {
        pd_metrics: response_metrics(&pd, FIG9_BAND_DEG, dt),
        fuzzy_metrics: response_metrics(&fuzzy, FIG9_BAND_DEG, dt),
        pd,
        fuzzy,
    }
}

/// One motion of Table 4.
#[derive(Debug, Clone)]
pub struct Table4Motion {
    /// Axis of the motion.
    pub axis: Axis,
    /// The records.
    pub records: Vec<Record>,
    /// Metrics per motor.
    pub metrics: [MotorMetrics; 3],
}

/// The paper's Table 4: 30°·sin(2πt) about X, then Y, then Z, two periods each.
pub fn table4(cfg: &Config, leg: Leg) -> Result<Vec<Table4Motion>, SimError> {
    let motion = Sine::paper_pose_motion();
    let period = motion.period_s();
    let mut out = Vec::with_capacity(3);
    for axis in [Axis::X, Axis::Y, Axis::Z] {
        let records = run_pose_sine(
            cfg,
            leg,
            cfg.controller,
            axis,
            motion,
            2.0 * period,
            &LoopTiming::stack(cfg.robot.period_s),
        )?;
        let metrics = [0, 1, 2].map(|m| motor_metrics(&records, m, period));
        out.push(Table4Motion {
            axis,
            records,
            metrics,
        });
    }
    Ok(out)
}
