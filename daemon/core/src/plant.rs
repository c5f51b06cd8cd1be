//! Geared DC motor plant of the paper's section 4.1 (eqs. 16-18, Table 3).
//!
//! This is the single source of truth for the motor dynamics, used both by
//! the closed-loop simulation ([`crate::sim`]) and by the emulator client.
//!
//! # Model
//!
//! Paper, with `n` the motor speed:
//!
//! ```text
//! (16)  U = R·I + L·dI/dt + Ce·n
//! (17)  J·dn/dt = Te − T1,            Te = Ct·I
//! (18)  T1 = Te                       if n = 0 and |Te| ≤ |Tm + Th|   (stiction)
//!       T1 = (Tm + Th)·sign(n)        otherwise                      (Coulomb)
//! ```
//!
//! Internally everything is SI, the speed is `ω` in rad/s at the motor shaft.
//! Table 3 gives `Ce = 0.0026 V/rpm`; since `n[rpm] = ω[rad/s]·60/(2π)`,
//! `Ke = Ce·60/(2π) = 0.024828 V·s/rad`, and in SI the torque constant equals
//! the back-EMF constant, `Ct = Ke = 0.024828 N·m/A`.
//!
//! Additions to the paper's model (all configurable, see [`PlantConfig`]):
//!
//! - a gearbox of ratio `N` (joint angle = motor angle / N) and efficiency
//!   `η`; every torque that passes through the gear from the joint side, the
//!   inertial one included, is seen at the motor as `τ_joint/(N·η)`. This is the
//!   simple "losses scale the load" model: exact for `η = 1`, pessimistic when
//!   the load back-drives the motor;
//! - the motor-side inertia `J = J_rotor + J_joint/(N²·η)`;
//! - a viscous friction `b·ω` at the motor shaft;
//! - an external joint-side load torque (for instance gravity mapped through
//!   the mechanism Jacobian) added to `T1` after reflection through the gear;
//! - the drive: terminal voltage clamped to ±rated and a current limit
//!   implemented by clamping the applied voltage (see [`MotorPlant::step`]);
//! - a quadrature encoder at the motor shaft, quantised by floor.
//!
//! The mechanism load of the paper ("load current 0.2 A, the mechanism's own
//! load") is `Tm = Ct·load_current_a` at the motor shaft and `Th` is
//! `disturbance_torque_nm` (also at the motor shaft). Their sum is the Coulomb
//! / breakaway level `Fc = Tm + Th ≥ 0` of eq. (18). With the external load
//! `τx = external_joint_torque_nm/(N·η)` (an active load, not a friction),
//! eq. (18) is generalised as: at `ω = 0` the rotor stays stuck while
//! `|Te − τx| ≤ Fc`; otherwise it breaks away in the direction of
//! `sign(Te − τx)`, and while moving `T1 = Fc·sign(ω) + τx + b·ω`.
//!
//! # Sign conventions
//!
//! Positive voltage produces positive current, positive torque and positive
//! rotation. `external_joint_torque_nm` is a *load* (same sign convention as
//! `T1` in eq. 17): a positive value opposes positive joint rotation.
//!
//! # Integration
//!
//! [`MotorPlant::step`] splits `dt_s` into `n = ⌈dt_s/substep_s⌉` equal
//! sub-steps `h ≤ substep_s`. In each sub-step:
//!
//! 1. **Electrical, exact.** With the back-EMF `e = Ke·ω` frozen over the
//!    sub-step, eq. (16) is linear with constant coefficients and has the exact
//!    solution `I⁺ = a·I + (1 − a)·(U − e)/R`, `a = exp(−h·R/L)`. This treats the
//!    stiff electrical pole (`R/L ≈ 1352 1/s`) without any step-size stability
//!    limit and is exact when the rotor is stuck (the time-constant test relies
//!    on that). The coupling error from freezing `e` is `O(h)` relative to the
//!    mechanical time constant (`≈ 34 ms`), negligible at `h ≤ 50 µs`.
//! 2. **Mechanical, semi-implicit Euler.** The speed is updated first with the
//!    new torque `Ct·I⁺`, the viscous term implicit,
//!    `ω⁺ = (ω + h·(Te − τx − Fc·s)/J)/(1 + h·b/J)`, then the angle with the new
//!    speed, `θ⁺ = θ + h·ω⁺`. Semi-implicit (symplectic) Euler does not pump
//!    energy into the oscillatory electromechanical mode and the implicit
//!    viscous term is unconditionally damping.
//! 3. **Stiction without chatter.** If the speed would change sign (or reach
//!    zero) within the sub-step, the crossing is resolved exactly: if at zero
//!    speed `|Te − τx| ≤ Fc` the rotor stops at exactly `ω = 0` and becomes
//!    stuck (no sign-flipping Coulomb torque around zero); otherwise it
//!    reverses, with the Coulomb torque of the new direction applied for the
//!    remainder of the sub-step. While stuck, the speed and angle are exactly
//!    constant.
//!
//! `step` is allocation-free and never panics; non-finite inputs are sanitised
//! and counted ([`MotorPlant::input_fault_count`]).

use core::f64::consts::TAU;

use crate::units::rad_s_to_rpm;

/// Largest allowed integration sub-step, s.
pub const MAX_SUBSTEP_S: f64 = 50e-6;

/// Smallest allowed integration sub-step, s: bounds the work of one
/// [`MotorPlant::step`] to `MAX_STEP_S/MIN_SUBSTEP_S = 1e7` sub-steps.
pub const MIN_SUBSTEP_S: f64 = 1e-7;

/// Largest `dt_s` integrated by one [`MotorPlant::step`] call, s. Longer
/// requests are truncated to this (and counted as an input fault) so that a
/// bogus `dt_s` cannot stall a real-time loop.
pub const MAX_STEP_S: f64 = 1.0;

/// The sub-step must be at most this fraction of the electrical (`L/R`) and
/// mechanical (`J·R/(Ke·Ct)`) time constants.
pub const SUBSTEP_TIME_CONSTANT_FRACTION: f64 = 0.1;

/// Magnitude bound of `step`'s external joint torque, N·m. Far above any
/// human-limb load; it only keeps a bogus finite input (say 1e300) from
/// overflowing the state. Larger inputs are saturated and counted.
pub const MAX_EXTERNAL_JOINT_TORQUE_NM: f64 = 1e4;

/// Joint speed over which [`PlantConfig::feedforward_v`] smooths the Coulomb friction's sign
/// (tanh), rad/s: 0.005 rad/s is 0.3 °/s, passed in well under a millisecond at a reversal of
/// the paper's motions.
pub const FEEDFORWARD_COULOMB_SMOOTHING_RAD_S: f64 = 0.005;

/// Quadrature decoding: counts per encoder line.
pub const QUADRATURE_FACTOR: u32 = 4;

/// Configuration of one geared DC motor with its drive and encoder.
///
/// Defaults: Table 3 of the paper for the motor, the paper's 0.2 A mechanism
/// load, and documented assumptions for the rest (see each field).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    /// Rated terminal voltage, V (Table 3: 24 V). The drive clamps the applied
    /// voltage to ±this.
    pub rated_voltage_v: f64,
    /// Rated (continuous) current, A (Table 3: 2.3 A).
    pub rated_current_a: f64,
    /// Winding resistance `R`, Ω (Table 3: 3.42 Ω).
    pub resistance_ohm: f64,
    /// Winding inductance `L`, H (Table 3: 2.53 mH).
    pub inductance_h: f64,
    /// Electromechanical constant `Ce`, **V/rpm** as in Table 3 (0.0026 V/rpm
    /// = 0.024828 V·s/rad = 0.024828 N·m/A, see [`PlantConfig::ke_v_s_per_rad`]).
    pub ce_v_per_rpm: f64,
    /// Rotor inertia, kg·m². Not in the paper; 1.2e-6 kg·m² is a typical value
    /// for a 24 V, ~50 W brushed gearmotor rotor (assumption).
    pub rotor_inertia_kg_m2: f64,
    /// Joint-side inertia carried by one motor, kg·m², reflected to the motor as
    /// `J_joint/(N²·η)`. Not in the paper; 0.05 kg·m² is an assumption for the
    /// strap, links and the share of the leg carried by one motor.
    pub joint_inertia_kg_m2: f64,
    /// Gear ratio `N` (motor turns per joint turn), default 100:1 (assumption).
    pub gear_ratio: f64,
    /// Gearbox efficiency `η` in (0, 1], default 1.0 (ideal; assumption).
    pub gear_efficiency: f64,
    /// Viscous friction at the motor shaft, N·m·s/rad, default 1e-6 (small:
    /// ≈0.9 mN·m at no-load speed, ≈19 % of the 0.2 A mechanism load).
    pub viscous_nm_s_per_rad: f64,
    /// Mechanism load expressed as a motor current, A: `Tm = Ct·load_current_a`
    /// at the motor shaft (paper §4.2: 0.2 A, "the mechanism's own load").
    pub load_current_a: f64,
    /// Other disturbance torque `Th` at the motor shaft, N·m (default 0). It
    /// acts like the mechanism load, as a Coulomb/breakaway level (eq. 18);
    /// signed, active loads go through `step`'s external torque instead.
    pub disturbance_torque_nm: f64,
    /// Drive current limit, A, default 4.6 A = 2 × rated (assumption: a typical
    /// peak/continuous ratio of a small servo drive).
    pub current_limit_a: f64,
    /// Encoder lines per motor revolution (default 2000); quadrature decoding
    /// gives `4 × encoder_cpr` counts per motor revolution.
    pub encoder_cpr: u32,
    /// Integration sub-step, s (default 10 µs; must be in [0.1 µs, 50 µs] and
    /// ≤ 1/10 of the electrical and mechanical time constants).
    pub substep_s: f64,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            rated_voltage_v: 24.0,
            rated_current_a: 2.3,
            resistance_ohm: 3.42,
            inductance_h: 2.53e-3,
            ce_v_per_rpm: 0.0026,
            rotor_inertia_kg_m2: 1.2e-6,
            joint_inertia_kg_m2: 0.05,
            gear_ratio: 100.0,
            gear_efficiency: 1.0,
            viscous_nm_s_per_rad: 1e-6,
            load_current_a: 0.2,
            disturbance_torque_nm: 0.0,
            current_limit_a: 4.6,
            encoder_cpr: 2000,
            substep_s: 10e-6,
        }
    }
}

/// Why a [`PlantConfig`] is invalid. Every message names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlantConfigError {
    /// A field is NaN or infinite.
    #[error("plant.{field} must be finite (got {value})")]
    NotFinite { field: &'static str, value: f64 },
    /// A field must be strictly positive.
    #[error("plant.{field} must be > 0 (got {value})")]
    NotPositive { field: &'static str, value: f64 },
    /// A field must be non-negative.
    #[error("plant.{field} must be >= 0 (got {value})")]
    Negative { field: &'static str, value: f64 },
    /// The gear efficiency must lie in (0, 1].
    #[error("plant.gear_efficiency must be in (0, 1] (got {value})")]
    EfficiencyOutOfRange { value: f64 },
    /// The encoder needs at least one line.
    #[error("plant.encoder_cpr must be >= 1 (got 0)")]
    EncoderCprZero,
    /// The drive could never overcome the breakaway torque.
    #[error(
        "plant.current_limit_a ({limit_a} A) must exceed the breakaway current \
         load_current_a + disturbance_torque_nm/Ct ({breakaway_a} A), or the motor can never move"
    )]
    CurrentLimitBelowBreakaway { limit_a: f64, breakaway_a: f64 },
    /// The sub-step is below the minimum (it would make `step` too slow).
    #[error("plant.substep_s must be >= {min_s} s (got {value} s)")]
    SubstepTooSmall { value: f64, min_s: f64 },
    /// The sub-step is larger than the absolute maximum.
    #[error("plant.substep_s must be <= {max_s} s (got {value} s)")]
    SubstepTooLarge { value: f64, max_s: f64 },
    /// The sub-step is not small against a time constant of the plant.
    #[error(
        "plant.substep_s ({value} s) must be <= {fraction} × the {which} time constant ({tau_s} s)"
    )]
    SubstepTooCoarse {
        value: f64,
        which: &'static str,
        tau_s: f64,
        fraction: f64,
    },
}

fn check_finite(field: &'static str, value: f64) -> Result<(), PlantConfigError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(PlantConfigError::NotFinite { field, value })
    }
}

fn check_positive(field: &'static str, value: f64) -> Result<(), PlantConfigError> {
    check_finite(field, value)?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(PlantConfigError::NotPositive { field, value })
    }
}

fn check_non_negative(field: &'static str, value: f64) -> Result<(), PlantConfigError> {
    check_finite(field, value)?;
    if value >= 0.0 {
        Ok(())
    } else {
        Err(PlantConfigError::Negative { field, value })
    }
}

impl PlantConfig {
    /// Check every field; the first problem found is returned.
    pub fn validate(&self) -> Result<(), PlantConfigError> {
        check_positive("rated_voltage_v", self.rated_voltage_v)?;
        check_positive("rated_current_a", self.rated_current_a)?;
        check_positive("resistance_ohm", self.resistance_ohm)?;
        check_positive("inductance_h", self.inductance_h)?;
        check_positive("ce_v_per_rpm", self.ce_v_per_rpm)?;
        check_positive("rotor_inertia_kg_m2", self.rotor_inertia_kg_m2)?;
        check_non_negative("joint_inertia_kg_m2", self.joint_inertia_kg_m2)?;
        check_positive("gear_ratio", self.gear_ratio)?;
        check_finite("gear_efficiency", self.gear_efficiency)?;
        if !(self.gear_efficiency > 0.0 && self.gear_efficiency <= 1.0) {
            return Err(PlantConfigError::EfficiencyOutOfRange {
                value: self.gear_efficiency,
            });
        }
        check_non_negative("viscous_nm_s_per_rad", self.viscous_nm_s_per_rad)?;
        check_non_negative("load_current_a", self.load_current_a)?;
        check_non_negative("disturbance_torque_nm", self.disturbance_torque_nm)?;
        check_positive("current_limit_a", self.current_limit_a)?;
        if self.encoder_cpr == 0 {
            return Err(PlantConfigError::EncoderCprZero);
        }
        check_positive("substep_s", self.substep_s)?;
        // Derived quantities: every input above is finite and positive where it
        // divides, so these are finite.
        let breakaway_a = self.breakaway_torque_nm() / self.ct_nm_per_a();
        if !(self.current_limit_a > breakaway_a) || !breakaway_a.is_finite() {
            return Err(PlantConfigError::CurrentLimitBelowBreakaway {
                limit_a: self.current_limit_a,
                breakaway_a,
            });
        }
        if self.substep_s < MIN_SUBSTEP_S {
            return Err(PlantConfigError::SubstepTooSmall {
                value: self.substep_s,
                min_s: MIN_SUBSTEP_S,
            });
        }
        if self.substep_s > MAX_SUBSTEP_S {
            return Err(PlantConfigError::SubstepTooLarge {
                value: self.substep_s,
                max_s: MAX_SUBSTEP_S,
            });
        }
        for (which, tau_s) in [
            ("electrical", self.electrical_time_constant_s()),
            ("mechanical", self.mechanical_time_constant_s()),
        ] {
            if !(self.substep_s <= SUBSTEP_TIME_CONSTANT_FRACTION * tau_s) {
                return Err(PlantConfigError::SubstepTooCoarse {
                    value: self.substep_s,
                    which,
                    tau_s,
                    fraction: SUBSTEP_TIME_CONSTANT_FRACTION,
                });
            }
        }
        Ok(())
    }

    /// Back-EMF constant in SI, V·s/rad: `Ce[V/rpm]·60/(2π)`.
    #[inline]
    pub fn ke_v_s_per_rad(&self) -> f64 {
        self.ce_v_per_rpm * 60.0 / TAU
    }

    /// Torque constant, N·m/A; equal to [`Self::ke_v_s_per_rad`] in SI units.
    #[inline]
    pub fn ct_nm_per_a(&self) -> f64 {
        self.ke_v_s_per_rad()
    }

    /// Electrical time constant `L/R`, s (default 0.740 ms).
    #[inline]
    pub fn electrical_time_constant_s(&self) -> f64 {
        self.inductance_h / self.resistance_ohm
    }

    /// Total inertia seen at the motor shaft, kg·m²:
    /// `J_rotor + J_joint/(N²·η)` (default 6.2e-6 kg·m²).
    #[inline]
    pub fn motor_side_inertia_kg_m2(&self) -> f64 {
        self.rotor_inertia_kg_m2
            + self.joint_inertia_kg_m2 / (self.gear_ratio * self.gear_ratio * self.gear_efficiency)
    }

    /// Mechanical time constant `J·R/(Ke·Ct)`, s (default ≈ 34 ms).
    #[inline]
    pub fn mechanical_time_constant_s(&self) -> f64 {
        self.motor_side_inertia_kg_m2() * self.resistance_ohm
            / (self.ke_v_s_per_rad() * self.ct_nm_per_a())
    }

    /// Breakaway / Coulomb torque level at the motor shaft,
    /// `Fc = Tm + Th = Ct·load_current_a + disturbance_torque_nm`, N·m.
    #[inline]
    pub fn breakaway_torque_nm(&self) -> f64 {
        self.ct_nm_per_a() * self.load_current_a + self.disturbance_torque_nm
    }

    /// Steady-state joint speed at +rated voltage with no external load, rad/s:
    /// the mechanism load (`Fc`) and viscous friction are included,
    /// `ω_m = (U − R·Fc/Ct)/(Ke + R·b/Ct)`, divided by `N`. With `b = 0` this is
    /// the textbook `(U − R·I_load)/Ke` (9.391 rad/s at the joint, 8968 rpm at
    /// the motor, for the default motor; the default viscous friction lowers it
    /// to 9.339 rad/s, 8918 rpm). Zero if the load cannot be overcome. The
    /// current limit does not matter in steady state since `I = Fc/Ct + b·ω/Ct`
    /// is below it for valid configurations.
    pub fn no_load_joint_speed_rad_s(&self) -> f64 {
        let ct = self.ct_nm_per_a();
        let w = (self.rated_voltage_v - self.resistance_ohm * self.breakaway_torque_nm() / ct)
            / (self.ke_v_s_per_rad() + self.resistance_ohm * self.viscous_nm_s_per_rad / ct);
        if w > 0.0 {
            w / self.gear_ratio
        } else {
            0.0
        }
    }

    /// Model feed-forward voltage for a joint motion, V: the terminal voltage that makes this
    /// motor follow `vel_joint_rad_s`, `acc_joint_rad_s2` against `load_joint_nm` (a load in the
    /// sense of [`MotorPlant::step`]'s external torque: positive opposes positive rotation):
    ///
    /// ```text
    /// ω = N·θ̇,  I = (J·N·θ̈ + b·ω + Fc·tanh(θ̇/v_c) + τ_load/(N·η)) / Ct,  U = R·I + Ke·ω
    /// ```
    ///
    /// with `v_c` = [`FEEDFORWARD_COULOMB_SMOOTHING_RAD_S`] (Coulomb friction smoothed through
    /// zero speed, so a reversal does not step the command) and the inductive term `L·dI/dt` left
    /// out (the electrical time constant, 0.74 ms, is below the control period). Non-finite
    /// inputs give 0.
    pub fn feedforward_v(
        &self,
        vel_joint_rad_s: f64,
        acc_joint_rad_s2: f64,
        load_joint_nm: f64,
    ) -> f64 {
        let n = self.gear_ratio;
        let w = n * vel_joint_rad_s;
        let torque = self.motor_side_inertia_kg_m2() * n * acc_joint_rad_s2
            + self.viscous_nm_s_per_rad * w
            + self.breakaway_torque_nm()
                * (vel_joint_rad_s / FEEDFORWARD_COULOMB_SMOOTHING_RAD_S).tanh()
            + load_joint_nm / (n * self.gear_efficiency);
        let u = self.resistance_ohm * torque / self.ct_nm_per_a() + self.ke_v_s_per_rad() * w;
        if u.is_finite() {
            u
        } else {
            0.0
        }
    }

    /// Encoder counts per motor revolution (quadrature: `4 × encoder_cpr`).
    #[inline]
    pub fn counts_per_motor_rev(&self) -> u64 {
        u64::from(self.encoder_cpr) * u64::from(QUADRATURE_FACTOR)
    }

    /// Encoder counts per radian of *joint* angle: `4·cpr·N/(2π)`.
    #[inline]
    fn counts_per_joint_rad(&self) -> f64 {
        self.counts_per_motor_rev() as f64 * self.gear_ratio / TAU
    }
}

/// Joint angle (rad) of the lower edge of encoder count `count`:
/// `count·2π/(4·cpr·N)`. The encoder is referenced to joint angle 0 (as after
/// homing). This is the one place where counts become radians (bus codecs,
/// emulator, simulation).
#[inline]
pub fn counts_to_joint_rad(cfg: &PlantConfig, count: i64) -> f64 {
    count as f64 / cfg.counts_per_joint_rad()
}

/// Encoder count of a joint angle (rad): `floor(rad·4·cpr·N/(2π))`, the count
/// a real encoder shows at that angle (negative angles floor towards −∞).
///
/// A relative tolerance of 4 ulps (the rounding of the two multiplications
/// involved) absorbs the rounding of [`counts_to_joint_rad`], so
/// `joint_rad_to_counts(counts_to_joint_rad(c)) == c` for every `|c| ≤ 2⁴⁷`
/// (≈ 1.8e8 joint revolutions at the defaults); the tolerance is below 1/8
/// count there. NaN maps to 0 and ±∞ saturate to `i64::MIN/MAX` (Rust's
/// saturating float-to-int cast); never panics.
#[inline]
pub fn joint_rad_to_counts(cfg: &PlantConfig, rad: f64) -> i64 {
    let x = rad * cfg.counts_per_joint_rad();
    if !x.is_finite() {
        return x as i64;
    }
    let tol = 4.0 * f64::EPSILON * x.abs();
    (x + tol).floor() as i64
}

/// One geared DC motor with drive and encoder; see the module documentation.
#[derive(Debug, Clone)]
pub struct MotorPlant {
    cfg: PlantConfig,
    // Derived constants.
    ke_v_s_per_rad: f64,
    ct_nm_per_a: f64,
    inertia_kg_m2: f64,
    breakaway_torque_nm: f64,
    viscous_nm_s_per_rad: f64,
    joint_to_motor_torque: f64,
    // Cache of the electrical decay factor for the last sub-step length.
    cached_h_s: f64,
    cached_decay: f64,
    // State.
    motor_angle_rad: f64,
    motor_speed_rad_s: f64,
    current_a: f64,
    stuck: bool,
    applied_voltage_v: f64,
    input_fault_count: u64,
}

impl MotorPlant {
    /// A plant at rest at joint angle 0 with zero current.
    ///
    /// `cfg` should have passed [`PlantConfig::validate`]; an invalid config is
    /// replaced by [`PlantConfig::default`] so that construction can never
    /// produce a plant that emits NaN. Use [`MotorPlant::try_new`] to get the
    /// error instead, and [`MotorPlant::config`] to see the effective config.
    pub fn new(cfg: PlantConfig) -> Self {
        Self::try_new(cfg).unwrap_or_else(|_| Self::build(PlantConfig::default()))
    }

    /// A plant at rest at joint angle 0, or the validation error.
    pub fn try_new(cfg: PlantConfig) -> Result<Self, PlantConfigError> {
        cfg.validate()?;
        Ok(Self::build(cfg))
    }

    fn build(cfg: PlantConfig) -> Self {
        let mut p = Self {
            cfg,
            ke_v_s_per_rad: cfg.ke_v_s_per_rad(),
            ct_nm_per_a: cfg.ct_nm_per_a(),
            inertia_kg_m2: cfg.motor_side_inertia_kg_m2(),
            breakaway_torque_nm: cfg.breakaway_torque_nm(),
            viscous_nm_s_per_rad: cfg.viscous_nm_s_per_rad,
            joint_to_motor_torque: 1.0 / (cfg.gear_ratio * cfg.gear_efficiency),
            cached_h_s: 0.0,
            cached_decay: 1.0,
            motor_angle_rad: 0.0,
            motor_speed_rad_s: 0.0,
            current_a: 0.0,
            stuck: true,
            applied_voltage_v: 0.0,
            input_fault_count: 0,
        };
        p.decay_for(cfg.substep_s);
        p
    }

    /// The effective configuration.
    #[inline]
    pub fn config(&self) -> &PlantConfig {
        &self.cfg
    }

    /// Initial condition: put the joint at `rad`, at rest, with zero current.
    /// A non-finite angle is ignored (state unchanged) and counted as an input
    /// fault.
    pub fn set_joint_angle_rad(&mut self, rad: f64) {
        if !rad.is_finite() {
            self.input_fault_count = self.input_fault_count.saturating_add(1);
            return;
        }
        self.motor_angle_rad = rad * self.cfg.gear_ratio;
        self.motor_speed_rad_s = 0.0;
        self.current_a = 0.0;
        self.applied_voltage_v = 0.0;
        self.stuck = true;
    }

    /// `exp(−h·R/L)` for sub-step `h`, cached (one `exp` per distinct `h`).
    #[inline]
    fn decay_for(&mut self, h_s: f64) -> f64 {
        if h_s != self.cached_h_s {
            self.cached_h_s = h_s;
            self.cached_decay = (-h_s * self.cfg.resistance_ohm / self.cfg.inductance_h).exp();
        }
        self.cached_decay
    }

    /// Advance by `dt_s` with commanded terminal voltage `voltage_v` and an
    /// external joint-side load torque `external_joint_torque_nm` (positive
    /// opposes positive rotation; reflected to the motor as `/(N·η)`), both
    /// held constant over `dt_s`.
    ///
    /// Drive model, per sub-step: the command is first clamped to the voltage
    /// window that keeps the end-of-sub-step current within
    /// `±current_limit_a` (the exact electrical update is linear in `U`, so
    /// the window is exact and, the update being a monotone exponential, the
    /// current stays within the limit during the whole sub-step), then to
    /// `±rated_voltage_v`. The rated clamp wins: only when the back-EMF exceeds
    /// `rated + R·limit` (a load over-driving the motor) can `|I|` exceed the
    /// limit.
    ///
    /// Input sanitising (each counted by [`Self::input_fault_count`]):
    /// non-finite `voltage_v` → 0 V; non-finite external torque → 0 N·m, and
    /// `|torque| > MAX_EXTERNAL_JOINT_TORQUE_NM` → saturated;
    /// non-finite or negative `dt_s` → no motion; `dt_s > MAX_STEP_S` →
    /// truncated to [`MAX_STEP_S`]. `dt_s == 0` is a no-op.
    pub fn step(&mut self, voltage_v: f64, dt_s: f64, external_joint_torque_nm: f64) {
        let voltage_v = if voltage_v.is_finite() {
            voltage_v
        } else {
            self.input_fault_count = self.input_fault_count.saturating_add(1);
            0.0
        };
        let external_joint_torque_nm = if !external_joint_torque_nm.is_finite() {
            self.input_fault_count = self.input_fault_count.saturating_add(1);
            0.0
        } else if external_joint_torque_nm.abs() > MAX_EXTERNAL_JOINT_TORQUE_NM {
            self.input_fault_count = self.input_fault_count.saturating_add(1);
            external_joint_torque_nm
                .clamp(-MAX_EXTERNAL_JOINT_TORQUE_NM, MAX_EXTERNAL_JOINT_TORQUE_NM)
        } else {
            external_joint_torque_nm
        };
        let dt_s = if !(dt_s >= 0.0) {
            // NaN or negative.
            self.input_fault_count = self.input_fault_count.saturating_add(1);
            return;
        } else if dt_s > MAX_STEP_S {
            self.input_fault_count = self.input_fault_count.saturating_add(1);
            MAX_STEP_S
        } else {
            dt_s
        };
        if dt_s == 0.0 {
            return;
        }

        // Equal sub-steps no longer than substep_s; the 1e-9 slack keeps e.g.
        // 1 ms / 10 µs at 100 sub-steps despite rounding. n ≤ 1e7 + 1.
        let n = ((dt_s / self.cfg.substep_s) - 1e-9).ceil().max(1.0) as u32;
        let h = dt_s / f64::from(n);
        let a = self.decay_for(h);
        let one_minus_a = 1.0 - a;

        let r = self.cfg.resistance_ohm;
        let v_max = self.cfg.rated_voltage_v;
        let i_lim = self.cfg.current_limit_a;
        let ke = self.ke_v_s_per_rad;
        let ct = self.ct_nm_per_a;
        let j = self.inertia_kg_m2;
        let b = self.viscous_nm_s_per_rad;
        let fc = self.breakaway_torque_nm;
        let tau_x = external_joint_torque_nm * self.joint_to_motor_torque;
        // Reciprocals hoisted out of the serial sub-step chain.
        let inv_r = 1.0 / r;
        let visc_factor = 1.0 / (1.0 + h * b / j);
        let h_over_j_visc = h / j * visc_factor;
        // Window half-width R·I_lim/(1 − a). For a sub-normal h, 1 − a rounds
        // to 0: the current cannot change, so the window is unbounded.
        let limit_window = one_minus_a > 0.0;
        let r_over = if limit_window { r / one_minus_a } else { 0.0 };

        for _ in 0..n {
            // 1. Drive: current-limit window, then rated clamp.
            let e = ke * self.motor_speed_rad_s;
            let u = if limit_window {
                let base = e - r_over * a * self.current_a;
                voltage_v
                    .max(base - r_over * i_lim)
                    .min(base + r_over * i_lim)
                    .clamp(-v_max, v_max)
            } else {
                voltage_v.clamp(-v_max, v_max)
            };
            self.applied_voltage_v = u;

            // 2. Electrical, exact for frozen back-EMF.
            self.current_a = a * self.current_a + one_minus_a * (u - e) * inv_r;

            // 3. Mechanical, semi-implicit Euler with stiction.
            let drive = ct * self.current_a - tau_x; // Te − τx
            let w = self.motor_speed_rad_s;
            if w == 0.0 {
                if drive.abs() <= fc {
                    self.stuck = true;
                    continue; // exactly no motion
                }
                let s = drive.signum();
                self.motor_speed_rad_s = h_over_j_visc * (drive - fc * s);
                self.stuck = false;
            } else {
                let s = w.signum();
                // (w + h·(drive − fc·s)/J)/(1 + h·b/J)
                let w_trial = w * visc_factor + h_over_j_visc * (drive - fc * s);
                if w_trial * s > 0.0 {
                    self.motor_speed_rad_s = w_trial;
                    self.stuck = false;
                } else if drive.abs() <= fc {
                    // Reaches zero within the sub-step and sticks there.
                    self.motor_speed_rad_s = 0.0;
                    self.stuck = true;
                } else {
                    // Reverses: zero at t0 = h·w/(w − w_trial) (0 < t0 ≤ h),
                    // then accelerates the other way with the Coulomb torque of
                    // the new direction (−s) for the remaining h − t0.
                    let t0 = h * w / (w - w_trial);
                    let h_rem = (h - t0).max(0.0);
                    let s2 = -s;
                    self.motor_speed_rad_s = h_rem * (drive - fc * s2) / (j + h_rem * b);
                    self.stuck = false;
                }
            }
            self.motor_angle_rad += h * self.motor_speed_rad_s;
        }
    }

    /// Joint angle, rad (motor angle / N).
    #[inline]
    pub fn joint_angle_rad(&self) -> f64 {
        self.motor_angle_rad / self.cfg.gear_ratio
    }

    /// Joint velocity, rad/s (motor speed / N).
    #[inline]
    pub fn joint_velocity_rad_s(&self) -> f64 {
        self.motor_speed_rad_s / self.cfg.gear_ratio
    }

    /// Motor shaft speed, rad/s.
    #[inline]
    pub fn motor_speed_rad_s(&self) -> f64 {
        self.motor_speed_rad_s
    }

    /// Motor shaft speed `n`, rpm (the unit of Table 3's `Ce`).
    #[inline]
    pub fn motor_speed_rpm(&self) -> f64 {
        rad_s_to_rpm(self.motor_speed_rad_s)
    }

    /// Winding current, A.
    #[inline]
    pub fn current_a(&self) -> f64 {
        self.current_a
    }

    /// Terminal voltage actually applied by the drive in the last sub-step
    /// (after the current limit and the rated clamp), V.
    #[inline]
    pub fn applied_voltage_v(&self) -> f64 {
        self.applied_voltage_v
    }

    /// Quadrature encoder count, referenced to joint angle 0:
    /// `joint_rad_to_counts(cfg, joint_angle_rad())`.
    #[inline]
    pub fn encoder_count(&self) -> i64 {
        joint_rad_to_counts(&self.cfg, self.joint_angle_rad())
    }

    /// The quantised joint angle the encoder reports, rad.
    #[inline]
    pub fn encoder_joint_angle_rad(&self) -> f64 {
        counts_to_joint_rad(&self.cfg, self.encoder_count())
    }

    /// True while the rotor is held by stiction (speed exactly 0).
    #[inline]
    pub fn is_stuck(&self) -> bool {
        self.stuck
    }

    /// How many inputs were sanitised so far (non-finite voltage, torque or
    /// angle, invalid or truncated `dt_s`).
    #[inline]
    pub fn input_fault_count(&self) -> u64 {
        self.input_fault_count
    }

    /// Stored energy, J: kinetic `½·J·ω²` (motor side, joint inertia included)
    /// plus magnetic `½·L·I²`.
    #[inline]
    pub fn stored_energy_j(&self) -> f64 {
        0.5 * self.inertia_kg_m2 * self.motor_speed_rad_s * self.motor_speed_rad_s
            + 0.5 * self.cfg.inductance_h * self.current_a * self.current_a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table3_constants_in_si() {
        let c = PlantConfig::default();
        assert!((c.ke_v_s_per_rad() - 0.024828).abs() < 1e-6);
        assert_eq!(c.ct_nm_per_a(), c.ke_v_s_per_rad());
        assert!((c.electrical_time_constant_s() - 7.3977e-4).abs() < 1e-7);
        assert!((c.motor_side_inertia_kg_m2() - 6.2e-6).abs() < 1e-15);
        assert_eq!(c.counts_per_motor_rev(), 8000);
        c.validate().unwrap();
    }

    #[test]
    fn substep_count_exact_for_nominal_cycle() {
        // 1 ms at 10 µs must be 100 sub-steps, not 101: the cached h is 10 µs.
        let mut p = MotorPlant::new(PlantConfig::default());
        p.step(1.0, 1e-3, 0.0);
        assert!((p.cached_h_s - 10e-6).abs() < 1e-18, "h = {}", p.cached_h_s);
        p.step(1.0, 1.05e-3, 0.0);
        assert!(p.cached_h_s <= 10e-6 && p.cached_h_s > 9.5e-6);
    }

    #[test]
    fn invalid_config_falls_back_to_default() {
        let cfg = PlantConfig {
            resistance_ohm: 0.0,
            ..PlantConfig::default()
        };
        assert!(MotorPlant::try_new(cfg).is_err());
        let p = MotorPlant::new(cfg);
        assert_eq!(*p.config(), PlantConfig::default());
    }
}
