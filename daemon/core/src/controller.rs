//! Per-motor fuzzy adaptive PD controller, eqs. (12), (14), (15) of the paper, and the plain PD.
//!
//! # Units (project convention)
//!
//! - Error `e = θ_ref − θ_meas` in **rad at the joint (gearbox output)**; `ė` in rad/s.
//! - Command `u` in **V** (motor terminal voltage), saturated at ±[`ControllerConfig::u_max_v`].
//! - `Kp` in V/rad, `Kd` in V/(rad/s).
//! - The fuzzy quantisation factors carry the unit conversion into the fuzzy universe, which is in
//!   degrees of error: `E = Ke · e_deg` with `Ke` in 1/deg, `Ec = Kec · ė_deg_s` with `Kec` in
//!   1/(deg/s) (eq. 14).
//! - The fuzzy outputs scale to gain corrections: `ΔKp = Kkp · U_kp` (`Kkp` in V/rad per fuzzy unit),
//!   `ΔKd = Kkd · U_kd` (`Kkd` in V·s/rad per fuzzy unit) (eq. 15).
//! - Control law (eq. 12) plus optional velocity feed-forward:
//!   `u = (Kp0 + ΔKp)·e + (Kd0 + ΔKd)·ė + K_ff·θ̇_ref`, where the effective gains are clamped to
//!   `[kp_min, kp_max]` / `[kd_min, kd_max]` and never negative.
//!
//! # Derivative
//!
//! `ė` is the backward difference of `e` passed through a first-order low-pass with cut-off
//! [`ControllerConfig::derivative_cutoff_hz`], discretised exactly (zero-order hold):
//! `y_k = a·y_{k−1} + (1−a)·x_k`, `a = exp(−2π·f_c·dt)` (unit DC gain, stable for every `dt`).
//! A cut-off of 0 or ≥ the Nyquist frequency `1/(2·dt)` means unfiltered. The first step after
//! [`MotorController::new`] / [`MotorController::reset`] uses `ė = 0` (no derivative kick).
//!
//! # Faults
//!
//! A sample with any non-finite input (or a non-finite intermediate result) is rejected: the
//! returned [`ControlOutput`] is all zero (`u_v = 0`, `saturated = false`) and the state is left
//! untouched; the next valid sample differentiates over the real elapsed time (number of steps
//! since the last valid sample × `dt`). A controller built by [`MotorController::new`] from a
//! configuration that fails [`ControllerConfig::validate`], or with a `dt_s` that is not finite and
//! positive, outputs zero on every step ([`MotorController::try_new`] reports the error instead).
//! Nothing here allocates and nothing panics.

use crate::fuzzy;
use crate::plant::PlantConfig;

/// Which control law the controller runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlMode {
    /// Fuzzy adaptive PD (eq. 12 with ΔKp, ΔKd from the fuzzy engine).
    #[default]
    FuzzyPd,
    /// Plain PD with the fixed gains `kp0`, `kd0`.
    Pd,
}

/// How the controller estimates the rate of the measured joint angle (the `ė` of eq. 12).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum VelocityEstimatorKind {
    /// The paper's: backward difference of `e` over the nominal period, low-passed at
    /// `derivative_cutoff_hz`.
    #[default]
    Difference,
    /// A second-order tracking observer (α–β filter) of the measured angle, updated with each
    /// sample's true time; `ė = θ̇_ref − ω̂`. Bandwidth `velocity_observer_hz`.
    Observer,
}

/// The velocity estimator with its parameter (for the loop analysis, [`crate::analysis`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum VelocityEstimator {
    /// Backward difference low-passed at `cutoff_hz` (0 = unfiltered).
    Difference {
        /// Cut-off, Hz.
        cutoff_hz: f64,
    },
    /// α–β observer with a critically damped double pole at `bandwidth_hz`.
    Observer {
        /// Bandwidth, Hz.
        bandwidth_hz: f64,
    },
}

/// Pole of the exact (ZOH) first-order low-pass at `cutoff_hz` sampled every `dt_s`; 0 (no
/// filtering) for a cut-off of 0 or at/above the Nyquist frequency.
pub fn lowpass_pole(cutoff_hz: f64, dt_s: f64) -> f64 {
    if cutoff_hz > 0.0 && cutoff_hz < 0.5 / dt_s {
        (-core::f64::consts::TAU * cutoff_hz * dt_s).exp()
    } else {
        0.0
    }
}

/// Gains `(α, β)` of the α–β observer whose error dynamics have a double pole at
/// `p = exp(−2π·f·dt)`: `α = 1 − p²`, `β = (1 − p)²`.
pub fn alpha_beta_gains(bandwidth_hz: f64, dt_s: f64) -> (f64, f64) {
    let p = (-core::f64::consts::TAU * bandwidth_hz * dt_s).exp();
    (1.0 - p * p, (1.0 - p) * (1.0 - p))
}

/// Controller parameters of one motor. `Default` is the paper preset of section 4.2
/// (fuzzy adaptive PD, Kp0 = 2200, Kd0 = 200, Kkp = 1, Kkd = 200, Ke = Kec = 1).
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// Control law.
    pub mode: ControlMode,
    /// Base proportional gain Kp0, V/rad.
    pub kp0_v_per_rad: f64,
    /// Base derivative gain Kd0, V/(rad/s).
    pub kd0_v_per_rad_s: f64,
    /// Output scale Kkp: ΔKp = Kkp · U_kp, V/rad per fuzzy unit.
    pub kkp_v_per_rad: f64,
    /// Output scale Kkd: ΔKd = Kkd · U_kd, V·s/rad per fuzzy unit.
    pub kkd_v_s_per_rad: f64,
    /// Quantisation factor Ke: E = Ke · e_deg, 1/deg.
    pub ke_per_deg: f64,
    /// Quantisation factor Kec: Ec = Kec · ė_deg_s, 1/(deg/s).
    pub kec_per_deg_s: f64,
    /// Lower clamp of the effective Kp, V/rad (≥ 0).
    pub kp_min_v_per_rad: f64,
    /// Upper clamp of the effective Kp, V/rad.
    pub kp_max_v_per_rad: f64,
    /// Lower clamp of the effective Kd, V/(rad/s) (≥ 0).
    pub kd_min_v_per_rad_s: f64,
    /// Upper clamp of the effective Kd, V/(rad/s).
    pub kd_max_v_per_rad_s: f64,
    /// Cut-off of the first-order low-pass on ė, Hz; 0 or ≥ Nyquist = unfiltered.
    pub derivative_cutoff_hz: f64,
    /// Output saturation (rated motor voltage), V; > 0.
    pub u_max_v: f64,
    /// Velocity feed-forward gain on θ̇_ref, V/(rad/s); 0 = off (paper).
    pub velocity_ff_v_per_rad_s: f64,
    /// How `ė` is estimated (paper: `difference`).
    pub velocity_estimator: VelocityEstimatorKind,
    /// Bandwidth of the `observer` velocity estimator, Hz (> 0, below Nyquist).
    pub velocity_observer_hz: f64,
    /// Cut-off of the low-pass on the feed-forward's reference acceleration, Hz (0 = unfiltered).
    pub feedforward_acc_cutoff_hz: f64,
    /// How far ahead of the wake-up the model feed-forward is evaluated, s (≈ the command delay
    /// plus half a period: the command acts from then on and is held for a period).
    pub feedforward_lead_s: f64,
    /// Add the model feed-forward (back-EMF, inertia, friction, load from the shaped reference;
    /// [`crate::plant::PlantConfig::feedforward_v`]) to the PD output (paper: off).
    pub model_feedforward: bool,
}

impl Default for ControllerConfig {
    /// The 1 kHz preset ([`ControllerConfig::tuned_1khz`]).
    fn default() -> Self {
        Self::tuned_1khz()
    }
}

/// Why a [`ControllerConfig`] (or a time step) was rejected. Every variant names the field.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ControllerConfigError {
    /// The field is NaN or infinite.
    #[error("{field} must be finite, got {value}")]
    NonFinite {
        /// Offending field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// The field must be ≥ 0.
    #[error("{field} must not be negative, got {value}")]
    Negative {
        /// Offending field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// The field must be > 0.
    #[error("{field} must be > 0, got {value}")]
    NotPositive {
        /// Offending field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// A lower clamp exceeds its upper clamp.
    #[error("{min_field} ({min}) must not exceed {max_field} ({max})")]
    MinAboveMax {
        /// The lower-bound field.
        min_field: &'static str,
        /// The upper-bound field.
        max_field: &'static str,
        /// Lower-bound value.
        min: f64,
        /// Upper-bound value.
        max: f64,
    },
}

impl ControllerConfigError {
    /// Name of the offending field (the lower bound's for [`Self::MinAboveMax`]).
    pub fn field(&self) -> &'static str {
        match *self {
            Self::NonFinite { field, .. }
            | Self::Negative { field, .. }
            | Self::NotPositive { field, .. } => field,
            Self::MinAboveMax { min_field, .. } => min_field,
        }
    }
}

impl ControllerConfig {
    /// The paper's preset taken literally (section 4.2): fuzzy adaptive PD, Kp0 = 2200 V/rad,
    /// Kd0 = 200 V/(rad/s), Kkp = 1, Kkd = 200, Ke = Kec = 1, backward-difference derivative
    /// low-passed at 200 Hz, no feed-forward. At 1 kHz with the stack's loop delay it is
    /// unstable (closed-loop pole radius ≈ 1.35): it tracks by a saturated limit cycle
    /// (docs/CONTROL.md has the analysis and the measured figures).
    pub fn paper_literal() -> Self {
        Self {
            mode: ControlMode::FuzzyPd,
            kp0_v_per_rad: 2200.0,
            kd0_v_per_rad_s: 200.0,
            kkp_v_per_rad: 1.0,
            kkd_v_s_per_rad: 200.0,
            ke_per_deg: 1.0,
            kec_per_deg_s: 1.0,
            kp_min_v_per_rad: 0.0,
            kp_max_v_per_rad: 10_000.0,
            kd_min_v_per_rad_s: 0.0,
            kd_max_v_per_rad_s: 2000.0,
            derivative_cutoff_hz: 200.0,
            u_max_v: 24.0,
            velocity_ff_v_per_rad_s: 0.0,
            velocity_estimator: VelocityEstimatorKind::Difference,
            velocity_observer_hz: 50.0,
            feedforward_lead_s: 0.0,
            feedforward_acc_cutoff_hz: 0.0,
            model_feedforward: false,
        }
    }

    /// The paper's plain PD taken literally (section 4.2): Kp = 2200 V/rad, Kd = 200 V/(rad/s),
    /// other fields as [`ControllerConfig::paper_literal`].
    pub fn paper_pd() -> Self {
        Self {
            mode: ControlMode::Pd,
            ..Self::paper_literal()
        }
    }

    /// The preset for the stack at 1 kHz (the default; docs/CONTROL.md): the paper's structure
    /// (Tables 1/2, eq. 12, eq. 15) with gains the discrete loop can hold — Kd0 from the
    /// velocity-loop crossover, Kp0 from the PD zero, the fuzzy corrections scaled to ±50 % of
    /// the base gains (the paper's ±300 % on Kd reaches Kd = 0 and 4·Kd0, both outside the
    /// margins) — an α–β velocity observer on the true sample times, the reference aligned with
    /// the measurement's age, and the model feed-forward. Margins ≥ 6 dB / 45° over the whole
    /// fuzzy range at the stack's timing (checked by `hiprehab analyze` and the tests).
    pub fn tuned_1khz() -> Self {
        Self {
            mode: ControlMode::FuzzyPd,
            kp0_v_per_rad: 150.0,
            kd0_v_per_rad_s: 8.0,
            kkp_v_per_rad: 25.0,
            kkd_v_s_per_rad: 4.0 / 3.0,
            ke_per_deg: 10.0,
            kec_per_deg_s: 1.0,
            velocity_estimator: VelocityEstimatorKind::Observer,
            velocity_observer_hz: 80.0,
            feedforward_lead_s: 0.8e-3,
            feedforward_acc_cutoff_hz: 20.0,
            model_feedforward: true,
            // The clamps, the rail and the difference's cut-off (unused by the observer) stay
            // the paper's.
            ..Self::paper_literal()
        }
    }

    /// The velocity estimator with its parameter.
    pub fn velocity_estimator(&self) -> VelocityEstimator {
        match self.velocity_estimator {
            VelocityEstimatorKind::Difference => VelocityEstimator::Difference {
                cutoff_hz: self.derivative_cutoff_hz,
            },
            VelocityEstimatorKind::Observer => VelocityEstimator::Observer {
                bandwidth_hz: self.velocity_observer_hz,
            },
        }
    }

    /// Checks that every field is finite, gains / factors / clamps / cut-off / feed-forward are
    /// ≥ 0, each min ≤ its max and `u_max_v > 0`. Reports the first problem found.
    pub fn validate(&self) -> Result<(), ControllerConfigError> {
        let non_negative: [(&'static str, f64); 16] = [
            ("kp0_v_per_rad", self.kp0_v_per_rad),
            ("kd0_v_per_rad_s", self.kd0_v_per_rad_s),
            ("kkp_v_per_rad", self.kkp_v_per_rad),
            ("kkd_v_s_per_rad", self.kkd_v_s_per_rad),
            ("ke_per_deg", self.ke_per_deg),
            ("kec_per_deg_s", self.kec_per_deg_s),
            ("kp_min_v_per_rad", self.kp_min_v_per_rad),
            ("kp_max_v_per_rad", self.kp_max_v_per_rad),
            ("kd_min_v_per_rad_s", self.kd_min_v_per_rad_s),
            ("kd_max_v_per_rad_s", self.kd_max_v_per_rad_s),
            ("derivative_cutoff_hz", self.derivative_cutoff_hz),
            ("u_max_v", self.u_max_v),
            ("velocity_ff_v_per_rad_s", self.velocity_ff_v_per_rad_s),
            ("velocity_observer_hz", self.velocity_observer_hz),
            ("feedforward_lead_s", self.feedforward_lead_s),
            ("feedforward_acc_cutoff_hz", self.feedforward_acc_cutoff_hz),
        ];
        for (field, value) in non_negative {
            if !value.is_finite() {
                return Err(ControllerConfigError::NonFinite { field, value });
            }
        }
        for (field, value) in non_negative {
            if value < 0.0 {
                return Err(ControllerConfigError::Negative { field, value });
            }
        }
        if self.u_max_v <= 0.0 {
            return Err(ControllerConfigError::NotPositive {
                field: "u_max_v",
                value: self.u_max_v,
            });
        }
        if self.velocity_estimator == VelocityEstimatorKind::Observer
            && self.velocity_observer_hz <= 0.0
        {
            return Err(ControllerConfigError::NotPositive {
                field: "velocity_observer_hz",
                value: self.velocity_observer_hz,
            });
        }
        if self.kp_min_v_per_rad > self.kp_max_v_per_rad {
            return Err(ControllerConfigError::MinAboveMax {
                min_field: "kp_min_v_per_rad",
                max_field: "kp_max_v_per_rad",
                min: self.kp_min_v_per_rad,
                max: self.kp_max_v_per_rad,
            });
        }
        if self.kd_min_v_per_rad_s > self.kd_max_v_per_rad_s {
            return Err(ControllerConfigError::MinAboveMax {
                min_field: "kd_min_v_per_rad_s",
                max_field: "kd_max_v_per_rad_s",
                min: self.kd_min_v_per_rad_s,
                max: self.kd_max_v_per_rad_s,
            });
        }
        Ok(())
    }
}

/// Result of one controller step. All fields are finite.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlOutput {
    /// Command after saturation, V.
    pub u_v: f64,
    /// Command before saturation, V.
    pub u_unsat_v: f64,
    /// Tracking error θ_ref − θ_meas, rad.
    pub e_rad: f64,
    /// Filtered error derivative, rad/s.
    pub edot_rad_s: f64,
    /// Effective (clamped) proportional gain, V/rad.
    pub kp_v_per_rad: f64,
    /// Effective (clamped) derivative gain, V/(rad/s).
    pub kd_v_per_rad_s: f64,
    /// Fuzzy output U_kp (0 in PD mode).
    pub u_kp: f64,
    /// Fuzzy output U_kd (0 in PD mode).
    pub u_kd: f64,
    /// `|u_unsat_v| > u_max_v`.
    pub saturated: bool,
    /// Feed-forward part of `u_unsat_v` (velocity gain and model), V.
    pub u_ff_v: f64,
}

/// Fuzzy adaptive PD (or plain PD) controller of one motor, fixed-step.
#[derive(Debug, Clone)]
pub struct MotorController {
    cfg: ControllerConfig,
    dt_s: f64,
    /// Low-pass pole `a` in [0, 1); 0 = unfiltered.
    filter_pole: f64,
    /// Config and `dt_s` passed validation.
    operational: bool,
    initialised: bool,
    e_prev_rad: f64,
    edot_filt_rad_s: f64,
    /// Steps since the last accepted sample (≥ 1), for the backward difference.
    steps_since_valid: u32,
    /// Observer state: estimated angle (rad), rate (rad/s), time of the last sample (ns), and
    /// whether it has seen a sample.
    obs_theta_rad: f64,
    obs_omega_rad_s: f64,
    obs_t_ns: u64,
    obs_init: bool,
    /// Nominal sample clock of [`MotorController::step`] (ns), for callers without sample times.
    nominal_t_ns: u64,
}

/// Model feed-forward of one motor from its shaped joint reference: the reference acceleration
/// is the difference of consecutive reference rates, and the voltage is the plant model's
/// ([`PlantConfig::feedforward_v`]) for the rate `lead_s` ahead — the command computed now acts
/// from the command delay on and is held for a period, so `lead_s` ≈ command delay + T/2.
#[derive(Debug, Clone)]
pub struct FeedForward {
    plant: PlantConfig,
    dt_s: f64,
    /// Pole of the acceleration's low-pass.
    acc_pole: f64,
    prev_vel_rad_s: Option<f64>,
    acc_rad_s2: f64,
}

impl FeedForward {
    /// For the motor model `plant`, updated every `dt_s`; the acceleration (a difference of
    /// consecutive rates, which amplifies the jitter of a setpoint stream) is low-passed at
    /// `acc_cutoff_hz` (0 = unfiltered).
    pub fn new(plant: PlantConfig, dt_s: f64, acc_cutoff_hz: f64) -> Self {
        Self {
            plant,
            dt_s,
            acc_pole: lowpass_pole(acc_cutoff_hz, dt_s),
            prev_vel_rad_s: None,
            acc_rad_s2: 0.0,
        }
    }

    /// Forgets the previous reference rate (the next update has zero acceleration).
    pub fn reset(&mut self) {
        self.prev_vel_rad_s = None;
        self.acc_rad_s2 = 0.0;
    }

    /// The reference acceleration of the last update, rad/s².
    pub fn acc_rad_s2(&self) -> f64 {
        self.acc_rad_s2
    }

    /// One period: the joint reference rate, the joint load torque (a load: positive opposes
    /// positive rotation; 0 without a load model) and the lead. Returns the voltage, V (0 for
    /// non-finite inputs).
    pub fn update(&mut self, vel_rad_s: f64, load_joint_nm: f64, lead_s: f64) -> f64 {
        if !(vel_rad_s.is_finite() && load_joint_nm.is_finite() && lead_s.is_finite()) {
            return 0.0;
        }
        self.acc_rad_s2 = match self.prev_vel_rad_s {
            Some(p) if self.dt_s > 0.0 => {
                let raw = (vel_rad_s - p) / self.dt_s;
                self.acc_pole * self.acc_rad_s2 + (1.0 - self.acc_pole) * raw
            }
            _ => 0.0,
        };
        self.prev_vel_rad_s = Some(vel_rad_s);
        self.plant.feedforward_v(
            vel_rad_s + self.acc_rad_s2 * lead_s,
            self.acc_rad_s2,
            load_joint_nm,
        )
    }
}

/// The reference at the measurement's sample time: the daemon's reference is for its wake-up,
/// the measurement is `age_s` older, so the error compares like with like (a first-order
/// extrapolation back: `θ − θ̇·age`, `θ̇ − θ̈·age`). Returns `(angle, rate)`.
pub fn reference_at_sample(
    pos_rad: f64,
    vel_rad_s: f64,
    acc_rad_s2: f64,
    age_s: f64,
) -> (f64, f64) {
    (pos_rad - vel_rad_s * age_s, vel_rad_s - acc_rad_s2 * age_s)
}

/// One sample's inputs of [`MotorController::step_at`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepInput {
    /// Reference joint angle, rad.
    pub ref_rad: f64,
    /// Reference joint rate, rad/s.
    pub ref_vel_rad_s: f64,
    /// Measured joint angle, rad.
    pub meas_rad: f64,
    /// When the drive sampled `meas_rad`, ns on any monotonic clock. The observer uses the true
    /// interval between samples; a repeated time (no new sample) does not update it.
    pub meas_sample_ns: u64,
    /// Reference joint acceleration, rad/s²: the observer's prediction uses it, so a motor that
    /// follows an accelerating reference is estimated without the α–β filter's lag.
    pub ref_acc_rad_s2: f64,
    /// Model feed-forward, V (added when `model_feedforward` is on, else ignored).
    pub u_ff_v: f64,
}

/// Clamps without ever panicking (`f64::clamp` panics when `lo > hi`) and never below 0.
#[inline]
fn clamp_gain(x: f64, lo: f64, hi: f64) -> f64 {
    x.min(hi).max(lo).max(0.0)
}

impl MotorController {
    /// Controller with sample period `dt_s`. Does not fail: an invalid `cfg` or `dt_s` yields a
    /// controller that outputs zero on every step (see [`Self::is_operational`], [`Self::try_new`]).
    pub fn new(cfg: ControllerConfig, dt_s: f64) -> Self {
        let operational = cfg.validate().is_ok() && dt_s.is_finite() && dt_s > 0.0;
        let filter_pole = if operational {
            lowpass_pole(cfg.derivative_cutoff_hz, dt_s)
        } else {
            0.0
        };
        Self {
            cfg,
            dt_s,
            filter_pole,
            operational,
            initialised: false,
            e_prev_rad: 0.0,
            edot_filt_rad_s: 0.0,
            steps_since_valid: 1,
            obs_theta_rad: 0.0,
            obs_omega_rad_s: 0.0,
            obs_t_ns: 0,
            obs_init: false,
            nominal_t_ns: 0,
        }
    }

    /// Like [`Self::new`] but reports an invalid configuration or time step
    /// (`dt_s` is reported as a [`ControllerConfigError::NonFinite`] / `NotPositive` on `"dt_s"`).
    pub fn try_new(cfg: ControllerConfig, dt_s: f64) -> Result<Self, ControllerConfigError> {
        cfg.validate()?;
        if !dt_s.is_finite() {
            return Err(ControllerConfigError::NonFinite {
                field: "dt_s",
                value: dt_s,
            });
        }
        if dt_s <= 0.0 {
            return Err(ControllerConfigError::NotPositive {
                field: "dt_s",
                value: dt_s,
            });
        }
        Ok(Self::new(cfg, dt_s))
    }

    /// Whether the configuration and time step were valid (otherwise every output is zero).
    pub fn is_operational(&self) -> bool {
        self.operational
    }

    /// The configuration in use.
    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// Sample period, s.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// Forgets the error history: the next step has `ė = 0`.
    pub fn reset(&mut self) {
        self.initialised = false;
        self.e_prev_rad = 0.0;
        self.edot_filt_rad_s = 0.0;
        self.steps_since_valid = 1;
        self.obs_init = false;
        self.obs_omega_rad_s = 0.0;
    }

    /// The observer's rate estimate ω̂ of the measured angle, rad/s (0 before a sample, and in
    /// `difference` mode).
    pub fn velocity_estimate_rad_s(&self) -> f64 {
        self.obs_omega_rad_s
    }

    /// α–β update with the sample's true time, the prediction driven by the reference
    /// acceleration `acc_rad_s2`.
    fn observe(&mut self, meas_rad: f64, t_ns: u64, acc_rad_s2: f64) {
        if !self.obs_init {
            self.obs_theta_rad = meas_rad;
            self.obs_omega_rad_s = 0.0;
            self.obs_t_ns = t_ns;
            self.obs_init = true;
            return;
        }
        if t_ns <= self.obs_t_ns {
            return; // the same sample again (or a clock step back): nothing new to learn
        }
        let dt = (t_ns - self.obs_t_ns) as f64 * 1e-9;
        let (alpha, beta) = alpha_beta_gains(self.cfg.velocity_observer_hz, dt);
        let predicted = self.obs_theta_rad + dt * self.obs_omega_rad_s + 0.5 * acc_rad_s2 * dt * dt;
        let omega_predicted = self.obs_omega_rad_s + acc_rad_s2 * dt;
        let r = meas_rad - predicted;
        self.obs_theta_rad = predicted + alpha * r;
        self.obs_omega_rad_s = omega_predicted + beta / dt * r;
        self.obs_t_ns = t_ns;
    }

    /// One control period: reference angle and velocity, measured angle (joint side, rad, rad/s),
    /// sampled on the nominal period, no model feed-forward.
    /// Non-finite inputs give an all-zero output and leave the state untouched.
    pub fn step(&mut self, ref_rad: f64, ref_vel_rad_s: f64, meas_rad: f64) -> ControlOutput {
        let period_ns = (self.dt_s * 1e9).round() as u64;
        self.nominal_t_ns = self.nominal_t_ns.saturating_add(period_ns.max(1));
        self.step_at(&StepInput {
            ref_rad,
            ref_vel_rad_s,
            meas_rad,
            meas_sample_ns: self.nominal_t_ns,
            ref_acc_rad_s2: 0.0,
            u_ff_v: 0.0,
        })
    }

    /// One control period with the measurement's sample time and the model feed-forward.
    /// Non-finite inputs give an all-zero output and leave the state untouched.
    pub fn step_at(&mut self, input: &StepInput) -> ControlOutput {
        if !self.operational {
            return ControlOutput::default();
        }
        let StepInput {
            ref_rad,
            ref_vel_rad_s,
            meas_rad,
            meas_sample_ns,
            ref_acc_rad_s2,
            u_ff_v,
        } = *input;
        let ref_acc_rad_s2 = if ref_acc_rad_s2.is_finite() {
            ref_acc_rad_s2
        } else {
            0.0
        };
        let e_rad = ref_rad - meas_rad;
        let u_ff_v = if self.cfg.model_feedforward {
            u_ff_v
        } else {
            0.0
        };
        if !(e_rad.is_finite() && ref_vel_rad_s.is_finite() && u_ff_v.is_finite()) {
            // (also catches non-finite ref_rad / meas_rad)
            self.steps_since_valid = self.steps_since_valid.saturating_add(1);
            return ControlOutput::default();
        }
        let edot_rad_s = match self.cfg.velocity_estimator {
            VelocityEstimatorKind::Difference => {
                if self.initialised {
                    let raw =
                        (e_rad - self.e_prev_rad) / (self.dt_s * f64::from(self.steps_since_valid));
                    let a = self.filter_pole;
                    a * self.edot_filt_rad_s + (1.0 - a) * raw
                } else {
                    0.0
                }
            }
            VelocityEstimatorKind::Observer => {
                self.observe(meas_rad, meas_sample_ns, ref_acc_rad_s2);
                if self.initialised {
                    ref_vel_rad_s - self.obs_omega_rad_s
                } else {
                    0.0
                }
            }
        };

        let c = &self.cfg;
        let (u_kp, u_kd) = match c.mode {
            ControlMode::FuzzyPd => {
                let o = fuzzy::infer(
                    c.ke_per_deg * e_rad.to_degrees(),
                    c.kec_per_deg_s * edot_rad_s.to_degrees(),
                );
                (o.u_kp, o.u_kd)
            }
            ControlMode::Pd => (0.0, 0.0),
        };
        let kp_v_per_rad = clamp_gain(
            c.kp0_v_per_rad + c.kkp_v_per_rad * u_kp,
            c.kp_min_v_per_rad,
            c.kp_max_v_per_rad,
        );
        let kd_v_per_rad_s = clamp_gain(
            c.kd0_v_per_rad_s + c.kkd_v_s_per_rad * u_kd,
            c.kd_min_v_per_rad_s,
            c.kd_max_v_per_rad_s,
        );
        let u_ff_total_v = c.velocity_ff_v_per_rad_s * ref_vel_rad_s + u_ff_v;
        let u_unsat_v = kp_v_per_rad * e_rad + kd_v_per_rad_s * edot_rad_s + u_ff_total_v;
        if !(edot_rad_s.is_finite() && u_unsat_v.is_finite()) {
            self.steps_since_valid = self.steps_since_valid.saturating_add(1);
            return ControlOutput::default();
        }
        let u_v = u_unsat_v.clamp(-c.u_max_v, c.u_max_v);
        let saturated = u_unsat_v.abs() > c.u_max_v;

        self.initialised = true;
        self.e_prev_rad = e_rad;
        self.edot_filt_rad_s = edot_rad_s;
        self.steps_since_valid = 1;

        ControlOutput {
            u_v,
            u_unsat_v,
            e_rad,
            edot_rad_s,
            kp_v_per_rad,
            kd_v_per_rad_s,
            u_kp,
            u_kd,
            saturated,
            u_ff_v: u_ff_total_v,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pd(kp: f64, kd: f64) -> ControllerConfig {
        ControllerConfig {
            mode: ControlMode::Pd,
            kp0_v_per_rad: kp,
            kd0_v_per_rad_s: kd,
            derivative_cutoff_hz: 0.0,
            u_max_v: 1e9,
            ..ControllerConfig::paper_literal()
        }
    }

    #[test]
    fn presets_are_valid_and_the_literal_one_has_the_paper_values() {
        let d = ControllerConfig::default();
        d.validate().unwrap();
        assert_eq!(d, ControllerConfig::tuned_1khz());
        assert_eq!(d.velocity_estimator, VelocityEstimatorKind::Observer);
        assert!(d.model_feedforward);
        let l = ControllerConfig::paper_literal();
        l.validate().unwrap();
        assert_eq!(l.mode, ControlMode::FuzzyPd);
        assert_eq!((l.kp0_v_per_rad, l.kd0_v_per_rad_s), (2200.0, 200.0));
        assert_eq!((l.kkp_v_per_rad, l.kkd_v_s_per_rad), (1.0, 200.0));
        assert_eq!((l.ke_per_deg, l.kec_per_deg_s), (1.0, 1.0));
        assert_eq!(l.u_max_v, 24.0);
        assert_eq!(l.velocity_estimator, VelocityEstimatorKind::Difference);
        assert!(!l.model_feedforward);
        let p = ControllerConfig::paper_pd();
        p.validate().unwrap();
        assert_eq!(p.mode, ControlMode::Pd);
    }

    fn observer_pd(kp: f64, kd: f64, hz: f64) -> ControllerConfig {
        ControllerConfig {
            velocity_estimator: VelocityEstimatorKind::Observer,
            velocity_observer_hz: hz,
            ..pd(kp, kd)
        }
    }

    /// α–β gains: the error dynamics' characteristic polynomial z² − (2 − α − β)z + (1 − α) has
    /// the double root p.
    #[test]
    fn alpha_beta_gains_place_a_double_pole() {
        let (a, b) = alpha_beta_gains(80.0, 1e-3);
        let p = (-core::f64::consts::TAU * 0.08f64).exp();
        assert!(((2.0 - a - b) - 2.0 * p).abs() < 1e-12);
        assert!(((1.0 - a) - p * p).abs() < 1e-12);
    }

    /// The observer uses the true sample interval: the same ramp sampled with irregular times
    /// converges to its true rate; a repeated sample time does not update the estimate.
    #[test]
    fn observer_tracks_a_ramp_with_irregular_sample_times() {
        let mut c = MotorController::new(observer_pd(0.0, 0.0, 60.0), 1e-3);
        let rate = 0.7; // rad/s
        let mut t_ns = 1_000_000u64;
        for k in 0..400u64 {
            // 0.6 .. 1.4 ms intervals
            t_ns += 600_000 + (k * 7919 % 9) * 100_000;
            let theta = rate * t_ns as f64 * 1e-9;
            c.step_at(&StepInput {
                ref_rad: 0.0,
                ref_vel_rad_s: 0.0,
                meas_rad: theta,
                meas_sample_ns: t_ns,
                ..Default::default()
            });
        }
        assert!(
            (c.velocity_estimate_rad_s() - rate).abs() < 1e-6,
            "{}",
            c.velocity_estimate_rad_s()
        );
        // Nominal-period differences would be wrong by the interval ratio.
        let before = c.velocity_estimate_rad_s();
        c.step_at(&StepInput {
            meas_rad: 5.0,
            meas_sample_ns: t_ns,
            ..Default::default()
        });
        assert_eq!(
            c.velocity_estimate_rad_s(),
            before,
            "same sample time: no update"
        );
    }

    /// One encoder count (the default encoder: 2π/(8000·100) rad at the joint) steps the Kd term
    /// by Kd·count/T through the paper's difference, and by Kd·β·count/T through the observer.
    #[test]
    fn volts_per_count_through_the_derivative_term() {
        let count = core::f64::consts::TAU / (4.0 * 2000.0 * 100.0);
        let dt = 1e-3;
        let paper = ControllerConfig::paper_pd();
        let mut c = MotorController::new(paper, dt);
        c.step(0.0, 0.0, 0.0);
        let o = c.step(0.0, 0.0, count);
        let a = lowpass_pole(200.0, dt);
        let expect = 200.0 * (1.0 - a) * count / dt; // ≈ 1.12 V
        assert!(
            (o.u_v.abs() - (expect + 2200.0 * count)).abs() < 1e-9,
            "{}",
            o.u_v
        );
        let tuned = ControllerConfig {
            mode: ControlMode::Pd,
            kp0_v_per_rad: 0.0,
            ..ControllerConfig::tuned_1khz()
        };
        let mut c = MotorController::new(tuned, dt);
        c.step(0.0, 0.0, 0.0);
        c.step(0.0, 0.0, 0.0);
        let o = c.step(0.0, 0.0, count);
        let (_, beta) = alpha_beta_gains(tuned.velocity_observer_hz, dt);
        let expect_obs = tuned.kd0_v_per_rad_s * beta * count / dt;
        assert!(
            (o.u_v.abs() - expect_obs).abs() < 1e-9,
            "{} vs {expect_obs}",
            o.u_v
        );
        assert!(
            expect_obs < expect / 100.0,
            "{expect_obs} V vs {expect} V per count"
        );
    }

    /// The model feed-forward adds the plant's voltage for the reference, and only when on.
    #[test]
    fn model_feedforward_is_added_only_when_enabled() {
        let on = ControllerConfig {
            model_feedforward: true,
            ..pd(10.0, 0.0)
        };
        let mut c = MotorController::new(on, 1e-3);
        let o = c.step_at(&StepInput {
            ref_rad: 0.1,
            meas_rad: 0.0,
            meas_sample_ns: 1,
            u_ff_v: 3.5,
            ..Default::default()
        });
        assert!((o.u_v - (1.0 + 3.5)).abs() < 1e-12 && (o.u_ff_v - 3.5).abs() < 1e-12);
        let mut c = MotorController::new(pd(10.0, 0.0), 1e-3);
        let o = c.step_at(&StepInput {
            ref_rad: 0.1,
            meas_rad: 0.0,
            meas_sample_ns: 1,
            u_ff_v: 3.5,
            ..Default::default()
        });
        assert!((o.u_v - 1.0).abs() < 1e-12 && o.u_ff_v == 0.0);
    }

    /// FeedForward: acceleration by difference of the reference rates, the plant model ahead by
    /// the lead.
    #[test]
    fn feedforward_matches_the_plant_model() {
        let plant = PlantConfig::default();
        let mut ff = FeedForward::new(plant, 1e-3, 0.0);
        assert_eq!(
            ff.update(1.0, 0.0, 0.8e-3),
            plant.feedforward_v(1.0, 0.0, 0.0)
        );
        let u = ff.update(1.02, 0.0, 0.8e-3);
        assert!((ff.acc_rad_s2() - 20.0).abs() < 1e-9);
        assert!((u - plant.feedforward_v(1.02 + 20.0 * 0.8e-3, 20.0, 0.0)).abs() < 1e-12);
        ff.reset();
        assert_eq!(ff.update(2.0, 0.0, 0.0), plant.feedforward_v(2.0, 0.0, 0.0));
        assert_eq!(ff.update(f64::NAN, 0.0, 0.0), 0.0);
    }

    #[test]
    fn pd_matches_hand_computation() {
        let dt = 1e-3;
        let mut c = MotorController::new(pd(50.0, 2.0), dt);
        let o0 = c.step(0.10, 0.0, 0.02);
        assert!((o0.e_rad - 0.08).abs() < 1e-15);
        assert_eq!(o0.edot_rad_s, 0.0, "first step: no derivative kick");
        assert!((o0.u_v - 50.0 * 0.08).abs() < 1e-12);
        let o1 = c.step(0.11, 0.0, 0.02);
        let edot = (0.09 - 0.08) / dt;
        assert!((o1.edot_rad_s - edot).abs() < 1e-9);
        assert!((o1.u_v - (50.0 * 0.09 + 2.0 * edot)).abs() < 1e-9);
        assert_eq!((o1.u_kp, o1.u_kd), (0.0, 0.0));
        assert_eq!((o1.kp_v_per_rad, o1.kd_v_per_rad_s), (50.0, 2.0));
        assert!(!o1.saturated);
    }

    #[test]
    fn velocity_feed_forward_adds() {
        let cfg = ControllerConfig {
            velocity_ff_v_per_rad_s: 3.0,
            ..pd(10.0, 0.0)
        };
        let mut c = MotorController::new(cfg, 1e-3);
        let o = c.step(0.5, 2.0, 0.4);
        assert!((o.u_v - (10.0 * 0.1 + 3.0 * 2.0)).abs() < 1e-12);
    }

    #[test]
    fn fuzzy_gains_follow_eq15() {
        let cfg = ControllerConfig {
            derivative_cutoff_hz: 0.0,
            u_max_v: 1e9,
            ..ControllerConfig::paper_literal()
        };
        let dt = 1e-3;
        let mut c = MotorController::new(cfg, dt);
        let e1 = 1.3f64.to_radians();
        let o = c.step(e1, 0.0, 0.0);
        let f = fuzzy::infer(1.3, 0.0);
        assert_eq!((o.u_kp, o.u_kd), (f.u_kp, f.u_kd));
        assert!((o.kp_v_per_rad - (2200.0 + f.u_kp)).abs() < 1e-9);
        assert!((o.kd_v_per_rad_s - (200.0 + 200.0 * f.u_kd).clamp(0.0, 2000.0)).abs() < 1e-9);
        let e2 = 1.3005f64.to_radians();
        let o = c.step(e2, 0.0, 0.0);
        let edot_deg_s = (e2 - e1).to_degrees() / dt;
        let f = fuzzy::infer(1.3005, edot_deg_s);
        assert!((o.u_kp - f.u_kp).abs() < 1e-9 && (o.u_kd - f.u_kd).abs() < 1e-9);
        let expect = o.kp_v_per_rad * e2 + o.kd_v_per_rad_s * o.edot_rad_s;
        assert!((o.u_v - expect).abs() < 1e-9);
    }

    #[test]
    fn gains_clamped_and_never_negative() {
        // Kkd large enough that ΔKd = Kkd·U_kd reaches far below zero and above the max.
        let cfg = ControllerConfig {
            kkd_v_s_per_rad: 1e5,
            kkp_v_per_rad: 1e5,
            kd_max_v_per_rad_s: 500.0,
            kp_max_v_per_rad: 3000.0,
            derivative_cutoff_hz: 0.0,
            ..ControllerConfig::paper_literal()
        };
        let mut c = MotorController::new(cfg, 1e-3);
        let (mut saw_kd_floor, mut saw_kd_ceiling, mut saw_kp_floor) = (false, false, false);
        for i in 0..4000 {
            let t = i as f64 * 1e-3;
            let o = c.step(0.05 * (7.0 * t).sin() + 0.03 * (23.0 * t).cos(), 0.0, 0.0);
            assert!(o.kd_v_per_rad_s >= 0.0 && o.kd_v_per_rad_s <= 500.0);
            assert!(o.kp_v_per_rad >= 0.0 && o.kp_v_per_rad <= 3000.0);
            saw_kd_floor |= o.kd_v_per_rad_s == 0.0;
            saw_kd_ceiling |= o.kd_v_per_rad_s == 500.0;
            saw_kp_floor |= o.kp_v_per_rad == 0.0;
        }
        assert!(
            saw_kd_floor && saw_kd_ceiling && saw_kp_floor,
            "the clamps must have been exercised"
        );
    }

    #[test]
    fn output_saturates() {
        let mut c = MotorController::new(ControllerConfig::paper_pd(), 1e-3);
        let o = c.step(1.0, 0.0, 0.0);
        assert_eq!(o.u_v, 24.0);
        assert!((o.u_unsat_v - 2200.0).abs() < 1e-9);
        assert!(o.saturated);
        let o = c.step(-1.0, 0.0, 0.0);
        assert_eq!(o.u_v, -24.0);
        assert!(o.saturated);
        c.reset();
        let o = c.step(0.001, 0.0, 0.0);
        assert!(!o.saturated && (o.u_v - 2.2).abs() < 1e-12);
    }

    #[test]
    fn reset_removes_derivative_kick() {
        let mut c = MotorController::new(pd(1.0, 1.0), 1e-3);
        c.step(0.0, 0.0, 0.0);
        c.reset();
        let o = c.step(0.5, 0.0, 0.0);
        assert_eq!(o.edot_rad_s, 0.0);
        assert_eq!(o.u_v, 0.5);
    }

    #[test]
    fn non_finite_inputs_rejected_without_corrupting_state() {
        let dt = 1e-3;
        let mut c = MotorController::new(pd(10.0, 1.0), dt);
        c.step(0.1, 0.0, 0.0);
        for bad in [
            (f64::NAN, 0.0, 0.0),
            (0.0, f64::INFINITY, 0.0),
            (0.0, 0.0, f64::NEG_INFINITY),
            (1e308, 0.0, -1e308),
        ] {
            let o = c.step(bad.0, bad.1, bad.2);
            assert_eq!(o, ControlOutput::default());
        }
        // Four rejected samples: the difference spans 5 periods.
        let o = c.step(0.2, 0.0, 0.0);
        assert!(
            (o.edot_rad_s - 0.1 / (5.0 * dt)).abs() < 1e-9,
            "{}",
            o.edot_rad_s
        );
        assert!(o.u_v.is_finite());
    }

    #[test]
    fn invalid_config_or_dt_outputs_zero() {
        let bad = ControllerConfig {
            kp0_v_per_rad: f64::NAN,
            ..ControllerConfig::paper_literal()
        };
        let mut c = MotorController::new(bad, 1e-3);
        assert!(!c.is_operational());
        assert_eq!(c.step(1.0, 0.0, 0.0), ControlOutput::default());
        for dt in [0.0, -1e-3, f64::NAN, f64::INFINITY] {
            let mut c = MotorController::new(ControllerConfig::paper_literal(), dt);
            assert!(!c.is_operational());
            assert_eq!(c.step(1.0, 0.0, 0.0), ControlOutput::default());
            assert_eq!(
                MotorController::try_new(ControllerConfig::paper_literal(), dt)
                    .unwrap_err()
                    .field(),
                "dt_s"
            );
        }
        assert!(
            MotorController::try_new(ControllerConfig::paper_literal(), 1e-3)
                .unwrap()
                .is_operational()
        );
    }

    #[test]
    fn filter_coefficient() {
        let cfg = ControllerConfig {
            derivative_cutoff_hz: 50.0,
            ..ControllerConfig::paper_literal()
        };
        let c = MotorController::new(cfg, 1e-3);
        assert!((c.filter_pole - (-core::f64::consts::TAU * 0.05).exp()).abs() < 1e-15);
        // At or above Nyquist: unfiltered.
        let cfg = ControllerConfig {
            derivative_cutoff_hz: 500.0,
            ..ControllerConfig::paper_literal()
        };
        assert_eq!(MotorController::new(cfg, 1e-3).filter_pole, 0.0);
    }
}
