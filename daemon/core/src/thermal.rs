//! Motor thermal protection: a per-motor I²t (first-order winding temperature) estimator, the
//! derated current limit that follows from it, and the voltage clamp that enforces that limit.
//!
//! Plain functions over plain data: no allocation, never panics, every non-finite input has a
//! documented, conservative meaning. The daemon runs [`step`] once per control cycle on the
//! measured current of every motor (in every state: a motor cools while disabled) and
//! [`limit_voltage`] on every voltage it commands; the emulator models the winding with the same
//! time constant (`thermal.winding_time_constant_s`). docs/THERMAL.md explains the design.
//!
//! # Model
//!
//! With `I_r = plant.rated_current_a` (Table 3: 2.3 A, the continuous current) and the winding
//! thermal time constant `τ = thermal.winding_time_constant_s`, the state `x` is the estimated
//! winding temperature rise over the rise that the rated current gives in steady state:
//!
//! ```text
//! dx/dt = ((I/I_r)² − x)/τ        x = 1 ⇔ the steady rise at the rated current
//! ```
//!
//! integrated exactly for a current held over the step, `x⁺ = s + (x − s)·exp(−Δt/τ)` with
//! `s = (I/I_r)²` (so a long gap between cycles is no error). The published load is
//! `i2t_frac = x / thermal.trip_rise_frac` (0 cold, 1 trip):
//!
//! * `i2t_frac ≥ i2t_warn_frac`: warning (`warning::THERMAL`);
//! * `i2t_frac > i2t_derate_frac`: the allowed current falls linearly from the drive's peak
//!   (`plant.current_limit_a`, 4.6 A) at `i2t_derate_frac` to the rated current at 1
//!   (`warning::THERMAL_DERATE`);
//! * `i2t_frac ≥ 1`: trip (`fault::THERMAL_OVERLOAD`, latched by the supervisor). The trip's
//!   cause stays active until the load has fallen to `i2t_reset_frac`, so a reset is refused
//!   while the winding is still hot.

use crate::plant::PlantConfig;

/// Largest current magnitude used as heat input, A: keeps a bogus finite input (1e300) from
/// overflowing the state. Far above any drive's current.
pub const MAX_HEAT_CURRENT_A: f64 = 1e4;

/// Thermal protection settings (`[thermal]` of the configuration).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ThermalConfig {
    /// Winding thermal time constant `τ`, s: the time the winding takes to reach 63 % of its
    /// steady temperature rise after a current step. Default 30 s: datasheet winding time
    /// constants of 30–60 W brushed DC motors of this size lie between about 15 and 45 s. The
    /// estimator models the winding alone: the housing's much slower rise (minutes) is taken as
    /// already reached, so a short overload is estimated hotter than it is (conservative).
    pub winding_time_constant_s: f64,
    /// `i2t_frac` from which the warning `Thermal` is raised (default 0.7).
    pub i2t_warn_frac: f64,
    /// `i2t_frac` above which the allowed current is derated (default 0.8): from the drive's
    /// peak here linearly to the rated current at 1.
    pub i2t_derate_frac: f64,
    /// The trip level as a fraction of the rated steady rise `x = 1` (default 1.0: trip when the
    /// estimated winding reaches the temperature that the rated current gives in steady state,
    /// the permitted continuous load). At most 1; lower leaves margin for a warmer ambient.
    pub trip_rise_frac: f64,
    /// A tripped motor's cause stays active (reset refused) until its `i2t_frac` has fallen to
    /// this (default 0.5: with the default time constant about 21 s of cooling at 0 A after a
    /// trip).
    pub i2t_reset_frac: f64,
}

impl Default for ThermalConfig {
    fn default() -> Self {
        Self {
            winding_time_constant_s: 30.0,
            i2t_warn_frac: 0.7,
            i2t_derate_frac: 0.8,
            trip_rise_frac: 1.0,
            i2t_reset_frac: 0.5,
        }
    }
}

/// Shortest accepted winding time constant, s (test configurations shorten it; a real winding
/// is slower).
pub const MIN_WINDING_TIME_CONSTANT_S: f64 = 0.1;
/// Longest accepted winding time constant, s.
pub const MAX_WINDING_TIME_CONSTANT_S: f64 = 3600.0;

impl ThermalConfig {
    /// Check every field; the message names the key (`thermal.…`).
    pub fn validate(&self) -> Result<(), String> {
        let tau = self.winding_time_constant_s;
        if !(MIN_WINDING_TIME_CONSTANT_S..=MAX_WINDING_TIME_CONSTANT_S).contains(&tau) {
            return Err(format!(
                "thermal.winding_time_constant_s: must be in [{MIN_WINDING_TIME_CONSTANT_S}, \
                 {MAX_WINDING_TIME_CONSTANT_S}] s, got {tau}"
            ));
        }
        let (r, w, d) = (
            self.i2t_reset_frac,
            self.i2t_warn_frac,
            self.i2t_derate_frac,
        );
        for (key, v) in [
            ("thermal.i2t_reset_frac", r),
            ("thermal.i2t_warn_frac", w),
            ("thermal.i2t_derate_frac", d),
        ] {
            if !(v > 0.0 && v < 1.0) {
                return Err(format!("{key}: must be in (0, 1), got {v}"));
            }
        }
        // (0, 1) is checked above: no NaN here.
        if r >= w {
            return Err(format!(
                "thermal.i2t_reset_frac: {r} must be below thermal.i2t_warn_frac ({w})"
            ));
        }
        if w > d {
            return Err(format!(
                "thermal.i2t_warn_frac: {w} must not exceed thermal.i2t_derate_frac ({d}): the \
                 operator is warned before the current is derated"
            ));
        }
        let t = self.trip_rise_frac;
        if !(0.5..=1.0).contains(&t) {
            return Err(format!(
                "thermal.trip_rise_frac: must be in [0.5, 1] (above 1 the winding could pass the \
                 temperature of its rated continuous load), got {t}"
            ));
        }
        Ok(())
    }
}

/// Everything [`step`] needs, derived once from the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThermalParams {
    /// Winding time constant, s.
    pub tau_s: f64,
    /// Warning level of `i2t_frac`.
    pub warn_frac: f64,
    /// Derating start of `i2t_frac`.
    pub derate_frac: f64,
    /// Level of `i2t_frac` at which a trip's cause ends.
    pub reset_frac: f64,
    /// Trip level of the state `x` (fraction of the rated steady rise).
    pub trip_rise_frac: f64,
    /// Rated (continuous) current, A.
    pub rated_current_a: f64,
    /// The drive's peak current, A: the allowed current while cool.
    pub peak_current_a: f64,
}

impl ThermalParams {
    /// From validated configurations.
    pub fn new(t: &ThermalConfig, plant: &PlantConfig) -> Self {
        Self {
            tau_s: t.winding_time_constant_s,
            warn_frac: t.i2t_warn_frac,
            derate_frac: t.i2t_derate_frac,
            reset_frac: t.i2t_reset_frac,
            trip_rise_frac: t.trip_rise_frac,
            rated_current_a: plant.rated_current_a,
            peak_current_a: plant.current_limit_a,
        }
    }
}

/// One motor's estimator state. Starts cold (the daemon cannot know better at start-up: see
/// docs/THERMAL.md).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ThermalState {
    /// Estimated winding rise over the rated steady rise (`x`), ≥ 0.
    pub rise_frac: f64,
    /// Tripped and not yet cooled to the reset level: the trip's cause is active.
    pub tripped: bool,
}

/// What one [`step`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThermalStatus {
    /// `x / trip_rise_frac` (0 cold, 1 trip).
    pub i2t_frac: f64,
    /// The current allowed now, A.
    pub current_limit_a: f64,
    /// At or above the warning level.
    pub warn: bool,
    /// The allowed current is below the drive's peak.
    pub derate: bool,
    /// The trip's cause is active (tripped, not yet cooled to the reset level).
    pub overload: bool,
}

/// The current allowed at load `i2t_frac`, A: the drive's peak up to `derate_frac`, then
/// linearly down to the rated current at 1 (and the rated current beyond). A non-finite load
/// allows the rated current only.
pub fn allowed_current_a(i2t_frac: f64, p: &ThermalParams) -> f64 {
    if !i2t_frac.is_finite() || i2t_frac >= 1.0 {
        return p.rated_current_a;
    }
    if i2t_frac <= p.derate_frac {
        return p.peak_current_a;
    }
    let k = (i2t_frac - p.derate_frac) / (1.0 - p.derate_frac);
    p.peak_current_a - (p.peak_current_a - p.rated_current_a) * k
}

/// The published load of a state: `x / trip_rise_frac`.
pub fn i2t_frac(s: &ThermalState, p: &ThermalParams) -> f64 {
    s.rise_frac / p.trip_rise_frac
}

/// The status of a state without advancing it.
pub fn status(s: &ThermalState, p: &ThermalParams) -> ThermalStatus {
    let f = i2t_frac(s, p);
    let limit = allowed_current_a(f, p);
    ThermalStatus {
        i2t_frac: f,
        current_limit_a: limit,
        warn: f >= p.warn_frac,
        derate: limit < p.peak_current_a,
        overload: s.tripped,
    }
}

/// Advance `s` by `dt_s` with the measured current `current_a` held over the interval, then
/// update the trip (set at `i2t_frac ≥ 1`, cleared at `i2t_frac ≤ reset_frac`).
///
/// Non-finite inputs: a non-finite current heats like the drive's peak current (the worst a
/// working drive delivers); a non-finite or negative `dt_s` advances nothing. A non-finite or
/// negative state (never produced here) is taken as tripped-hot (`x = trip_rise_frac`).
pub fn step(s: &mut ThermalState, p: &ThermalParams, current_a: f64, dt_s: f64) -> ThermalStatus {
    if !(s.rise_frac.is_finite() && s.rise_frac >= 0.0) {
        s.rise_frac = p.trip_rise_frac;
        s.tripped = true;
    }
    let i = if current_a.is_finite() {
        current_a.abs().min(MAX_HEAT_CURRENT_A)
    } else {
        p.peak_current_a
    };
    if dt_s.is_finite() && dt_s > 0.0 {
        let r = i / p.rated_current_a;
        let target = r * r;
        let decay = (-dt_s / p.tau_s).exp();
        s.rise_frac = target + (s.rise_frac - target) * decay;
    }
    let f = i2t_frac(s, p);
    if f >= 1.0 {
        s.tripped = true;
    } else if f <= p.reset_frac {
        s.tripped = false;
    }
    status(s, p)
}

/// Clamp a voltage command so that the steady current stays within `±current_limit_a`:
/// `u ∈ [e − R·I_lim, e + R·I_lim]` with the back-EMF `e = Ke·N·ω_joint` (`Ke` from
/// [`PlantConfig::ke_v_s_per_rad`], `N = plant.gear_ratio`, `R = plant.resistance_ohm`; at
/// steady state `I = (u − e)/R`). Returns the voltage and whether it was changed.
///
/// Non-finite inputs: a non-finite `u_v` becomes the back-EMF (zero current, reported as
/// limited); a non-finite velocity counts as 0 rad/s (the window is then ±R·I_lim around 0 V);
/// a non-finite or negative limit allows zero current.
pub fn limit_voltage(
    u_v: f64,
    joint_velocity_rad_s: f64,
    current_limit_a: f64,
    plant: &PlantConfig,
) -> (f64, bool) {
    let w = if joint_velocity_rad_s.is_finite() {
        joint_velocity_rad_s
    } else {
        0.0
    };
    let emf_v = plant.ke_v_s_per_rad() * plant.gear_ratio * w;
    let i_lim = if current_limit_a.is_finite() && current_limit_a > 0.0 {
        current_limit_a
    } else {
        0.0
    };
    let span_v = plant.resistance_ohm * i_lim;
    let (lo, hi) = (emf_v - span_v, emf_v + span_v);
    if !u_v.is_finite() {
        return (emf_v, true);
    }
    if u_v > hi {
        (hi, true)
    } else if u_v < lo {
        (lo, true)
    } else {
        (u_v, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> ThermalParams {
        ThermalParams::new(&ThermalConfig::default(), &PlantConfig::default())
    }

    /// Runs `step` at 1 kHz for `t_s` with `current_a`.
    fn run(s: &mut ThermalState, p: &ThermalParams, current_a: f64, t_s: f64) -> ThermalStatus {
        let n = (t_s * 1000.0).round() as usize;
        let mut st = status(s, p);
        for _ in 0..n {
            st = step(s, p, current_a, 1e-3);
        }
        st
    }

    #[test]
    fn defaults_are_valid_and_each_bad_value_names_its_key() {
        ThermalConfig::default().validate().unwrap();
        let d = ThermalConfig::default();
        for (c, key) in [
            (
                ThermalConfig {
                    winding_time_constant_s: 0.0,
                    ..d
                },
                "thermal.winding_time_constant_s",
            ),
            (
                ThermalConfig {
                    winding_time_constant_s: f64::NAN,
                    ..d
                },
                "thermal.winding_time_constant_s",
            ),
            (
                ThermalConfig {
                    i2t_warn_frac: 1.0,
                    ..d
                },
                "thermal.i2t_warn_frac",
            ),
            (
                ThermalConfig {
                    i2t_warn_frac: 0.9,
                    ..d
                },
                "thermal.i2t_warn_frac",
            ),
            (
                ThermalConfig {
                    i2t_derate_frac: f64::INFINITY,
                    ..d
                },
                "thermal.i2t_derate_frac",
            ),
            (
                ThermalConfig {
                    i2t_reset_frac: 0.75,
                    ..d
                },
                "thermal.i2t_reset_frac",
            ),
            (
                ThermalConfig {
                    i2t_reset_frac: 0.0,
                    ..d
                },
                "thermal.i2t_reset_frac",
            ),
            (
                ThermalConfig {
                    trip_rise_frac: 1.1,
                    ..d
                },
                "thermal.trip_rise_frac",
            ),
            (
                ThermalConfig {
                    trip_rise_frac: f64::NAN,
                    ..d
                },
                "thermal.trip_rise_frac",
            ),
        ] {
            let e = c.validate().unwrap_err();
            assert!(e.starts_with(key), "{c:?} → {e}");
        }
    }

    #[test]
    fn steady_state_is_the_square_of_the_current_over_the_rated_current() {
        let p = params();
        for (i, x) in [(2.3, 1.0), (-2.3, 1.0), (1.15, 0.25), (0.0, 0.0)] {
            let mut s = ThermalState::default();
            // 20 τ: e⁻²⁰ ≈ 2e-9 of the step remains.
            step(&mut s, &p, i, 20.0 * p.tau_s);
            assert!((s.rise_frac - x).abs() < 1e-8, "{i} A → {}", s.rise_frac);
        }
        // The rated current is the permitted continuous load: it never trips (x → 1 from below).
        let mut s = ThermalState::default();
        let st = run(&mut s, &p, 2.3, 10.0 * p.tau_s);
        assert!(
            !st.overload && st.i2t_frac < 1.0 && st.i2t_frac > 0.9999,
            "{st:?}"
        );
    }

    #[test]
    fn time_constant_one_tau_reaches_63_percent_and_steps_compose() {
        let p = params();
        let mut s = ThermalState::default();
        // From cold at the rated current: x(τ) = 1 − e⁻¹ = 0.632121.
        run(&mut s, &p, 2.3, p.tau_s);
        assert!(
            (s.rise_frac - (1.0 - (-1.0f64).exp())).abs() < 1e-9,
            "{}",
            s.rise_frac
        );
        // One long step equals many short ones (exact integration).
        let mut a = ThermalState::default();
        let mut b = ThermalState::default();
        step(&mut a, &p, 3.0, 7.0);
        run(&mut b, &p, 3.0, 7.0);
        assert!((a.rise_frac - b.rise_frac).abs() < 1e-9);
        // At the drive's peak (2× rated, 4 × the heat) from cold: x = 4(1 − e^(−t/τ)) reaches 1
        // (the trip) at t = τ·ln(4/3) = 8.63 s.
        let mut s = ThermalState::default();
        let t_trip = p.tau_s * (4.0f64 / 3.0).ln();
        assert!(!run(&mut s, &p, 4.6, t_trip - 0.01).overload);
        assert!(run(&mut s, &p, 4.6, 0.02).overload);
    }

    #[test]
    fn warn_derate_and_trip_thresholds() {
        let p = params();
        let at = |f: f64| {
            let s = ThermalState {
                rise_frac: f * p.trip_rise_frac,
                tripped: false,
            };
            status(&s, &p)
        };
        assert!(!at(0.69).warn && at(0.7).warn);
        // Peak up to the derating start, rated at 1, linear in between (hand computed).
        assert_eq!((at(0.8).current_limit_a, at(0.8).derate), (4.6, false));
        assert!((at(0.9).current_limit_a - 3.45).abs() < 1e-12 && at(0.9).derate);
        assert!((at(0.95).current_limit_a - 2.875).abs() < 1e-12);
        assert_eq!(at(1.0).current_limit_a, 2.3);
        assert_eq!(at(1.5).current_limit_a, 2.3);
        assert_eq!(allowed_current_a(f64::NAN, &p), 2.3);
        // The trip latches at 1 in step and its cause lasts down to the reset level.
        let mut s = ThermalState {
            rise_frac: 0.999_999,
            tripped: false,
        };
        assert!(!step(&mut s, &p, 2.3, 0.0).overload);
        let st = step(&mut s, &p, 4.6, 1e-3);
        assert!(st.overload && st.i2t_frac >= 1.0);
        // A lower trip level scales the published load.
        let q = ThermalParams {
            trip_rise_frac: 0.9,
            ..p
        };
        let s = ThermalState {
            rise_frac: 0.9,
            tripped: false,
        };
        assert!((status(&s, &q).i2t_frac - 1.0).abs() < 1e-12);
    }

    #[test]
    fn cooling_releases_the_trip_only_at_the_reset_level() {
        let p = params();
        let mut s = ThermalState {
            rise_frac: 1.0,
            tripped: true,
        };
        // Cooling at 0 A: x = e^(−t/τ) reaches 0.5 at τ·ln 2 = 20.79 s.
        let t_reset = p.tau_s * 2f64.ln();
        let st = run(&mut s, &p, 0.0, t_reset - 0.01);
        assert!(st.overload && st.i2t_frac < 0.51, "{st:?}");
        let st = run(&mut s, &p, 0.0, 0.02);
        assert!(!st.overload && !st.warn && !st.derate, "{st:?}");
    }

    #[test]
    fn non_finite_inputs_are_handled() {
        let p = params();
        let mut s = ThermalState::default();
        // NaN current heats like the peak; NaN/negative dt advances nothing.
        step(&mut s, &p, f64::NAN, p.tau_s);
        let mut r = ThermalState::default();
        step(&mut r, &p, 4.6, p.tau_s);
        assert_eq!(s, r);
        let before = s;
        step(&mut s, &p, 1.0, f64::NAN);
        step(&mut s, &p, 1.0, -1.0);
        assert_eq!(s.rise_frac, before.rise_frac);
        // Huge currents saturate instead of overflowing.
        let mut s = ThermalState::default();
        let st = step(&mut s, &p, 1e300, 1.0);
        assert!(st.i2t_frac.is_finite() && st.overload);
        // A corrupted state is taken as hot.
        let mut s = ThermalState {
            rise_frac: f64::NAN,
            tripped: false,
        };
        assert!(step(&mut s, &p, 0.0, 0.0).overload);
    }

    #[test]
    fn limit_voltage_matches_hand_computations() {
        let c = PlantConfig::default();
        // Ke·N = 0.0026·60/(2π)·100 = 2.48282 V·s/rad; R·I = 3.42 Ω · 2.3 A = 7.866 V.
        let ke_n = 0.0026 * 60.0 / (2.0 * std::f64::consts::PI) * 100.0;
        assert!((c.ke_v_s_per_rad() * c.gear_ratio - ke_n).abs() < 1e-12);
        // At rest: ±7.866 V.
        assert_eq!(limit_voltage(20.0, 0.0, 2.3, &c), (3.42 * 2.3, true));
        assert_eq!(limit_voltage(-20.0, 0.0, 2.3, &c), (-3.42 * 2.3, true));
        assert_eq!(limit_voltage(5.0, 0.0, 2.3, &c), (5.0, false));
        // At 2 rad/s joint: back-EMF 4.96564 V, window [−2.90036, 12.83164] V.
        let (u, lim) = limit_voltage(20.0, 2.0, 2.3, &c);
        assert!(lim && (u - (2.0 * ke_n + 7.866)).abs() < 1e-9, "{u}");
        let (u, lim) = limit_voltage(-20.0, 2.0, 2.3, &c);
        assert!(lim && (u - (2.0 * ke_n - 7.866)).abs() < 1e-9, "{u}");
        // The steady current of the clamped voltage is the limit.
        let (u, _) = limit_voltage(24.0, 1.0, 4.6, &c);
        assert!(((u - ke_n) / 3.42 - 4.6).abs() < 1e-12);
        // Non-finite inputs.
        assert_eq!(limit_voltage(f64::NAN, 1.0, 2.3, &c), (ke_n, true));
        assert_eq!(
            limit_voltage(20.0, f64::INFINITY, 2.3, &c),
            (3.42 * 2.3, true)
        );
        assert_eq!(limit_voltage(1.0, 0.0, f64::NAN, &c), (0.0, true));
        assert_eq!(limit_voltage(-1.0, 0.0, -3.0, &c), (0.0, true));
    }
}
