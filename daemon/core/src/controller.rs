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
}

impl Default for ControllerConfig {
    fn default() -> Self {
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
        }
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
    /// The paper's plain PD (section 4.2): Kp = 2200 V/rad, Kd = 200 V/(rad/s), other fields as
    /// [`Default`].
    pub fn paper_pd() -> Self {
        Self {
            mode: ControlMode::Pd,
            kp0_v_per_rad: 2200.0,
            kd0_v_per_rad_s: 200.0,
            ..Self::default()
        }
    }

    /// Checks that every field is finite, gains / factors / clamps / cut-off / feed-forward are
    /// ≥ 0, each min ≤ its max and `u_max_v > 0`. Reports the first problem found.
    pub fn validate(&self) -> Result<(), ControllerConfigError> {
        let non_negative: [(&'static str, f64); 13] = [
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
        let fc = cfg.derivative_cutoff_hz;
        let filter_pole = if operational && fc > 0.0 && fc < 0.5 / dt_s {
            (-core::f64::consts::TAU * fc * dt_s).exp()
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
    }

    /// One control period: reference angle and velocity, measured angle (joint side, rad, rad/s).
    /// Non-finite inputs give an all-zero output and leave the state untouched.
    pub fn step(&mut self, ref_rad: f64, ref_vel_rad_s: f64, meas_rad: f64) -> ControlOutput {
        if !self.operational {
            return ControlOutput::default();
        }
        let e_rad = ref_rad - meas_rad;
        if !(e_rad.is_finite() && ref_vel_rad_s.is_finite()) {
            // (also catches non-finite ref_rad / meas_rad)
            self.steps_since_valid = self.steps_since_valid.saturating_add(1);
            return ControlOutput::default();
        }
        let edot_rad_s = if self.initialised {
            let raw = (e_rad - self.e_prev_rad) / (self.dt_s * f64::from(self.steps_since_valid));
            let a = self.filter_pole;
            a * self.edot_filt_rad_s + (1.0 - a) * raw
        } else {
            0.0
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
        let u_unsat_v = kp_v_per_rad * e_rad
            + kd_v_per_rad_s * edot_rad_s
            + c.velocity_ff_v_per_rad_s * ref_vel_rad_s;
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
            ..ControllerConfig::default()
        }
    }

    #[test]
    fn defaults_are_valid_and_paper_values() {
        let d = ControllerConfig::default();
        d.validate().unwrap();
        assert_eq!(d.mode, ControlMode::FuzzyPd);
        assert_eq!((d.kp0_v_per_rad, d.kd0_v_per_rad_s), (2200.0, 200.0));
        assert_eq!((d.kkp_v_per_rad, d.kkd_v_s_per_rad), (1.0, 200.0));
        assert_eq!((d.ke_per_deg, d.kec_per_deg_s), (1.0, 1.0));
        assert_eq!(d.u_max_v, 24.0);
        let p = ControllerConfig::paper_pd();
        p.validate().unwrap();
        assert_eq!(p.mode, ControlMode::Pd);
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
            ..ControllerConfig::default()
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
            ..ControllerConfig::default()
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
            ..ControllerConfig::default()
        };
        let mut c = MotorController::new(bad, 1e-3);
        assert!(!c.is_operational());
        assert_eq!(c.step(1.0, 0.0, 0.0), ControlOutput::default());
        for dt in [0.0, -1e-3, f64::NAN, f64::INFINITY] {
            let mut c = MotorController::new(ControllerConfig::default(), dt);
            assert!(!c.is_operational());
            assert_eq!(c.step(1.0, 0.0, 0.0), ControlOutput::default());
            assert_eq!(
                MotorController::try_new(ControllerConfig::default(), dt)
                    .unwrap_err()
                    .field(),
                "dt_s"
            );
        }
        assert!(MotorController::try_new(ControllerConfig::default(), 1e-3)
            .unwrap()
            .is_operational());
    }

    #[test]
    fn filter_coefficient() {
        let cfg = ControllerConfig {
            derivative_cutoff_hz: 50.0,
            ..ControllerConfig::default()
        };
        let c = MotorController::new(cfg, 1e-3);
        assert!((c.filter_pole - (-core::f64::consts::TAU * 0.05).exp()).abs() < 1e-15);
        // At or above Nyquist: unfiltered.
        let cfg = ControllerConfig {
            derivative_cutoff_hz: 500.0,
            ..ControllerConfig::default()
        };
        assert_eq!(MotorController::new(cfg, 1e-3).filter_pole, 0.0);
    }
}
