//! Closed-loop simulation without processes, faster than real time:
//! pose trajectory → IK → controller at the control period → plant (sub-stepped) → encoder → FK.
//!
//! The same [`crate::plant::MotorPlant`] is what the emulator runs, and the same
//! [`crate::controller::MotorController`] is what the daemon runs.

use crate::config::Config;
use crate::controller::{ControlMode, ControllerConfig, MotorController};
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
    /// Applied voltages (V).
    pub u_v: [f64; 3],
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
    Ik { t_s: f64, source: crate::kinematics::IkError },
    /// FK of the measured joints failed.
    #[error("t = {t_s:.3} s: FK failed: {source}")]
    Fk { t_s: f64, source: crate::kinematics::FkError },
}

/// A leg of three motors with their controllers.
struct Leg3 {
    plants: [MotorPlant; 3],
    ctrls: [MotorController; 3],
}

impl Leg3 {
    fn new(cfg: &Config, ctrl: ControllerConfig) -> Self {
        let dt = cfg.robot.period_s;
        Self {
            plants: [MotorPlant::new(cfg.plant), MotorPlant::new(cfg.plant), MotorPlant::new(cfg.plant)],
            ctrls: [MotorController::new(ctrl, dt), MotorController::new(ctrl, dt), MotorController::new(ctrl, dt)],
        }
    }

    /// One control cycle: read encoders → controller → apply voltage over one period.
    fn cycle(&mut self, dt_s: f64, t_s: f64, refs: [(f64, f64); 3], rec: &mut Record) {
        rec.t_s = t_s;
        for i in 0..3 {
            let meas = self.plants[i].encoder_joint_angle_rad();
            let out = self.ctrls[i].step(refs[i].0, refs[i].1, meas);
            rec.ref_rad[i] = refs[i].0;
            rec.ref_vel_rad_s[i] = refs[i].1;
            rec.meas_rad[i] = meas;
            rec.err_rad[i] = out.e_rad;
            rec.u_v[i] = out.u_v;
            rec.kp_v_per_rad[i] = out.kp_v_per_rad;
            rec.kd_v_per_rad_s[i] = out.kd_v_per_rad_s;
            rec.current_a[i] = self.plants[i].current_a();
            self.plants[i].step(out.u_v, dt_s, 0.0);
        }
    }
}

/// Simulate every motor of one leg tracking the same joint-space reference (Fig. 9).
pub fn run_joint_reference(cfg: &Config, ctrl: ControllerConfig, reference: Sine, duration_s: f64) -> Vec<Record> {
    let dt = cfg.robot.period_s;
    let n = (duration_s / dt).round() as usize;
    let mut leg = Leg3::new(cfg, ctrl);
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let t = k as f64 * dt;
        let s = reference.sample(t);
        let mut rec = Record::default();
        leg.cycle(dt, t, [(s.pos_rad, s.vel_rad_s); 3], &mut rec);
        out.push(rec);
    }
    out
}

/// Simulate a pose motion `A·sin(2πft)` about one axis through IK, the controllers, the plants and
/// FK of the encoder angles (Table 4).
pub fn run_pose_sine(
    cfg: &Config,
    leg: Leg,
    ctrl: ControllerConfig,
    axis: Axis,
    motion: Sine,
    duration_s: f64,
) -> Result<Vec<Record>, SimError> {
    let dt = cfg.robot.period_s;
    let mech = Mechanism::new(&cfg.geometry, leg);
    let n = (duration_s / dt).round() as usize;
    let mut legs = Leg3::new(cfg, ctrl);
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
        let ik = mech.ik(&pose).map_err(|source| SimError::Ik { t_s: t, source })?;
        // Joint reference velocity by the pose-to-joint Jacobian (exact): θ̇ = J·q̇.
        let jac = mech.joint_jacobian(&pose).map_err(|source| SimError::Ik { t_s: t, source })?;
        let mut qd = nalgebra::Vector3::zeros();
        qd[axis.index()] = motion.sample(t).vel_rad_s;
        let thd = jac * qd;
        let refs = [(ik.theta_rad[0], thd[0]), (ik.theta_rad[1], thd[1]), (ik.theta_rad[2], thd[2])];
        let mut rec = Record::default();
        legs.cycle(dt, t, refs, &mut rec);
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
        .map(|r| if out.max_error_deg <= out.stable_deg { 0.0 } else { r.t_s })
        .unwrap_or(f64::NAN);
    out
}

/// Fig. 9/10 metrics of motor 0 of a joint-reference run.
pub fn response_metrics(records: &[Record], band_deg: f64, dt_s: f64) -> ResponseMetrics {
    let mut out = ResponseMetrics { band_deg, catch_up_s: f64::INFINITY, ..Default::default() };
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

/// The paper's Fig. 9/10: 15°·sin(0.5πt), plain PD (Kp 2200, Kd 200) against the configured fuzzy PD.
pub fn fig9(cfg: &Config, duration_s: f64) -> Fig9Result {
    let reference = Sine::paper_motor_reference();
    let mut fuzzy_cfg = cfg.controller;
    fuzzy_cfg.mode = ControlMode::FuzzyPd;
    let mut pd_cfg = ControllerConfig::paper_pd();
    pd_cfg.u_max_v = cfg.controller.u_max_v;
    pd_cfg.derivative_cutoff_hz = cfg.controller.derivative_cutoff_hz;
    let pd = run_joint_reference(cfg, pd_cfg, reference, duration_s);
    let fuzzy = run_joint_reference(cfg, fuzzy_cfg, reference, duration_s);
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
        let records = run_pose_sine(cfg, leg, cfg.controller, axis, motion, 2.0 * period)?;
        let metrics = [0, 1, 2].map(|m| motor_metrics(&records, m, period));
        out.push(Table4Motion { axis, records, metrics });
    }
    Ok(out)
}
