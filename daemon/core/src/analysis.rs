//! Linearised, discrete-time analysis of one motor's position loop: gain and phase margins,
//! crossover frequencies, closed-loop bandwidth and stability, for frozen controller gains.
//!
//! # Model (docs/CONTROL.md has the derivation and the figures)
//!
//! Plant, eqs. (16)–(17) of the paper with the gear and the inertia of [`PlantConfig`], linearised
//! (Coulomb friction and the drive's clamps left out), states `x = (I, ω_motor, θ_joint)`:
//!
//! ```text
//! L·dI/dt = U − R·I − Ke·ω        J·dω/dt = Ct·I − b·ω        dθ/dt = ω / N
//! ```
//!
//! Timing, per control period `T`: the drives sample the encoder at `t_k`; the command computed
//! from that sample is applied at the drive `τ = feedback_age + command_delay` later and held
//! (zero-order hold) until the next one. With `τ = m·T + τ'`, `0 ≤ τ' < T`, the exact discrete
//! model at the sampling instants is
//!
//! ```text
//! x_{k+1} = Φ(T)·x_k + Γ(T−τ')·u_{k−m} + Φ(T−τ')·Γ(τ')·u_{k−m−1},   y_k = θ_k
//! ```
//!
//! with `Φ(h) = e^{A·h}`, `Γ(h) = ∫₀ʰ e^{A·s} ds · B` (one matrix exponential of the augmented
//! matrix `[[A, B], [0, 0]]`). Past inputs are states of a shift register.
//!
//! Controller, the stack's: `u_k = Kp·e_k + Kd·ė_k` with `e = r − y` and `ė` from the configured
//! velocity estimator ([`VelocityEstimator`]), a linear filter of `y`. Breaking the loop at the
//! plant input gives the loop transfer `L(z) = (Kp + Kd·V(z))·P(z)`, `V` the estimator's `y → ẏ`
//! transfer. Margins are read off `L(e^{jωT})` for `0 < ω < π/T`; stability is decided by the
//! closed-loop poles (all inside the unit circle), not by the margins alone.
//!
//! The fuzzy controller is a gain-scheduled PD: the analysis freezes `(Kp, Kd)` and covers the
//! whole range the fuzzy engine can produce (`Kp0 ± 3·Kkp`, `Kd0 ± 3·Kkd`, then the configured
//! clamps) on a grid ([`analyze_range`]). Frozen-gain margins are the standard engineering check
//! of a slowly scheduled controller; they do not prove stability of arbitrarily fast switching.
//!
//! Nothing here runs in the 1 kHz loop; it allocates freely.

use nalgebra::{Complex, DMatrix, DVector};

use crate::controller::{ControlMode, ControllerConfig, VelocityEstimator};
use crate::fuzzy::{UNIVERSE_MAX, UNIVERSE_MIN};
use crate::plant::PlantConfig;

/// When the drives sample and when the command acts, relative to the control period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopTiming {
    /// Control period `T`, s.
    pub period_s: f64,
    /// Age of the measurement the daemon computes on: wake-up minus the drives' sample time, s.
    pub feedback_age_s: f64,
    /// Wake-up to the command acting at the drive (compute, motor-io, link), s.
    pub command_delay_s: f64,
}

/// The stack's measured command delay (wake-up → command acting at the drive), s: compute
/// ≈ 50 µs, motor-io and the serial link ≈ 0.25 ms (BENCHMARKS.md, round trip).
pub const STACK_COMMAND_DELAY_S: f64 = 0.3e-3;

/// The stack's measured feedback age at the wake-up, s: motor-io asks the drives to sample
/// `motor_io.sample_lead_us` = 500 µs before each wake-up and the sample is taken when the request
/// arrives, so the daemon computes on a measurement ≈ 0.43–0.46 ms old (p50 over the serial link,
/// BENCHMARKS.md § control quality; it was ≈ 0.93 ms when the drives answered each command).
pub const STACK_FEEDBACK_AGE_S: f64 = 0.45e-3;

impl LoopTiming {
    /// The stack's measured timing at `period_s` (the simulation's and the analysis' default).
    pub fn stack(period_s: f64) -> Self {
        Self {
            period_s,
            feedback_age_s: STACK_FEEDBACK_AGE_S,
            command_delay_s: STACK_COMMAND_DELAY_S,
        }
    }

    /// No delay at all: sampled at the wake-up, acting at once (the paper's MCU at 1 µs).
    pub fn ideal(period_s: f64) -> Self {
        Self {
            period_s,
            feedback_age_s: 0.0,
            command_delay_s: 0.0,
        }
    }

    /// Sample-to-actuation delay `τ`, s.
    pub fn loop_delay_s(&self) -> f64 {
        self.feedback_age_s + self.command_delay_s
    }
}

/// Why an analysis could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AnalysisError {
    /// A timing value is not finite, or negative, or the period not positive.
    #[error("loop timing: {what} must be finite and {rule} (got {value})")]
    Timing {
        /// Which value.
        what: &'static str,
        /// The rule it broke.
        rule: &'static str,
        /// The value.
        value: f64,
    },
    /// The loop delay is unreasonably long (more than 20 periods).
    #[error("loop delay {delay_s} s is more than 20 control periods")]
    DelayTooLong {
        /// The delay.
        delay_s: f64,
    },
    /// The plant configuration is invalid.
    #[error(transparent)]
    Plant(#[from] crate::plant::PlantConfigError),
}

/// A discrete-time single-input single-output state-space system.
#[derive(Debug, Clone)]
pub struct Ss {
    /// State matrix.
    pub a: DMatrix<f64>,
    /// Input column.
    pub b: DVector<f64>,
    /// Output row (as a column vector).
    pub c: DVector<f64>,
    /// Feed-through.
    pub d: f64,
}

impl Ss {
    /// Frequency response at `z` (complex).
    pub fn response(&self, z: Complex<f64>) -> Complex<f64> {
        let n = self.a.nrows();
        if n == 0 {
            return Complex::new(self.d, 0.0);
        }
        let m = DMatrix::<Complex<f64>>::from_fn(n, n, |i, j| {
            let diag = if i == j { z } else { Complex::new(0.0, 0.0) };
            diag - Complex::new(self.a[(i, j)], 0.0)
        });
        let b = DVector::<Complex<f64>>::from_fn(n, |i, _| Complex::new(self.b[i], 0.0));
        match m.lu().solve(&b) {
            Some(x) => {
                let mut acc = Complex::new(self.d, 0.0);
                for i in 0..n {
                    acc += x[i] * self.c[i];
                }
                acc
            }
            None => Complex::new(f64::INFINITY, 0.0),
        }
    }
}

/// The plant `u [V] → θ_joint [rad]` sampled at the drives' sample instants, with the loop delay
/// of `timing` (see the module docs).
pub fn plant_discrete(plant: &PlantConfig, timing: &LoopTiming) -> Result<Ss, AnalysisError> {
    plant.validate()?;
    check_timing(timing)?;
    let t = timing.period_s;
    let tau = timing.loop_delay_s();
    let mut m = (tau / t).floor() as usize;
    let mut tau_frac = tau - m as f64 * t;
    if tau_frac >= t * (1.0 - 1e-12) {
        m += 1;
        tau_frac = 0.0;
    }
    let (ac, bc) = plant_continuous(plant);
    let (phi_t, _) = zoh(&ac, &bc, t);
    let (phi_rest, gamma_rest) = zoh(&ac, &bc, t - tau_frac);
    let (_, gamma_frac) = zoh(&ac, &bc, tau_frac);
    let gamma0 = gamma_rest;
    let gamma1 = &phi_rest * gamma_frac;
    // States: x (3) then the past inputs u_{k-1} .. u_{k-q}, q = m + 1.
    let q = m + 1;
    let n = 3 + q;
    let mut a = DMatrix::<f64>::zeros(n, n);
    let mut b = DVector::<f64>::zeros(n);
    a.view_mut((0, 0), (3, 3)).copy_from(&phi_t);
    // u_{k-m}: the current input when m = 0, else the register slot m-1.
    for i in 0..3 {
        if m == 0 {
            b[i] += gamma0[i];
        } else {
            a[(i, 3 + m - 1)] += gamma0[i];
        }
        a[(i, 3 + m)] += gamma1[i];
    }
    // Shift register: w_{k+1}[0] = u_k, w_{k+1}[j] = w_k[j-1].
    b[3] = 1.0;
    for j in 1..q {
        a[(3 + j, 3 + j - 1)] = 1.0;
    }
    let mut c = DVector::<f64>::zeros(n);
    c[2] = 1.0;
    Ok(Ss { a, b, c, d: 0.0 })
}

fn check_timing(t: &LoopTiming) -> Result<(), AnalysisError> {
    if !(t.period_s.is_finite() && t.period_s > 0.0) {
        return Err(AnalysisError::Timing {
            what: "period_s",
            rule: "> 0",
            value: t.period_s,
        });
    }
    for (what, v) in [
        ("feedback_age_s", t.feedback_age_s),
        ("command_delay_s", t.command_delay_s),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(AnalysisError::Timing {
                what,
                rule: ">= 0",
                value: v,
            });
        }
    }
    if t.loop_delay_s() > 20.0 * t.period_s {
        return Err(AnalysisError::DelayTooLong {
            delay_s: t.loop_delay_s(),
        });
    }
    Ok(())
}

/// Continuous plant `(A, B)`, states `(I, ω_motor, θ_joint)`.
pub fn plant_continuous(p: &PlantConfig) -> (DMatrix<f64>, DVector<f64>) {
    let r = p.resistance_ohm;
    let l = p.inductance_h;
    let ke = p.ke_v_s_per_rad();
    let ct = p.ct_nm_per_a();
    let j = p.motor_side_inertia_kg_m2();
    let b = p.viscous_nm_s_per_rad;
    let n = p.gear_ratio;
    let a = DMatrix::from_row_slice(
        3,
        3,
        &[-r / l, -ke / l, 0.0, ct / j, -b / j, 0.0, 0.0, 1.0 / n, 0.0],
    );
    let bv = DVector::from_column_slice(&[1.0 / l, 0.0, 0.0]);
    (a, bv)
}

/// Zero-order-hold discretisation over `h`: `(Φ(h), Γ(h))`.
fn zoh(a: &DMatrix<f64>, b: &DVector<f64>, h: f64) -> (DMatrix<f64>, DVector<f64>) {
    let n = a.nrows();
    if h <= 0.0 {
        return (DMatrix::identity(n, n), DVector::zeros(n));
    }
    let mut m = DMatrix::<f64>::zeros(n + 1, n + 1);
    m.view_mut((0, 0), (n, n)).copy_from(&(a * h));
    m.view_mut((0, n), (n, 1)).copy_from(&(b * h));
    let e = m.exp();
    let phi = e.view((0, 0), (n, n)).into_owned();
    let gamma = e.view((0, n), (n, 1)).column(0).into_owned();
    (phi, gamma)
}

/// The velocity estimator `y → ẏ` as a discrete system at the nominal period.
pub fn velocity_filter(est: VelocityEstimator, period_s: f64) -> Ss {
    let t = period_s;
    match est {
        VelocityEstimator::Difference { cutoff_hz } => {
            // v_k = a·v_{k-1} + (1-a)·(y_k − y_{k-1})/T; states (v_{k-1}, y_{k-1}).
            let a = crate::controller::lowpass_pole(cutoff_hz, t);
            let g = (1.0 - a) / t;
            Ss {
                a: DMatrix::from_row_slice(2, 2, &[a, -g, 0.0, 0.0]),
                b: DVector::from_column_slice(&[g, 1.0]),
                c: DVector::from_column_slice(&[a, -g]),
                d: g,
            }
        }
        VelocityEstimator::Observer { bandwidth_hz } => {
            // s_k = (I − K·H)·P·s_{k-1} + K·y_k, s = (θ̂, ω̂), P = [[1, T], [0, 1]], H = [1, 0].
            let (alpha, beta) = crate::controller::alpha_beta_gains(bandwidth_hz, t);
            let k = [alpha, beta / t];
            // (I − K H) P = [[1−α, (1−α)T], [−β/T, 1 − β]]
            let mm = DMatrix::from_row_slice(
                2,
                2,
                &[1.0 - k[0], (1.0 - k[0]) * t, -k[1], 1.0 - k[1] * t],
            );
            Ss {
                c: DVector::from_column_slice(&[mm[(1, 0)], mm[(1, 1)]]),
                a: mm,
                b: DVector::from_column_slice(&k),
                d: k[1],
            }
        }
    }
}

/// Margins and bandwidth of one frozen-gain loop.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LoopMargins {
    /// Proportional gain analysed, V/rad.
    pub kp_v_per_rad: f64,
    /// Derivative gain analysed, V/(rad/s).
    pub kd_v_per_rad_s: f64,
    /// Closed-loop poles all strictly inside the unit circle.
    pub stable: bool,
    /// Largest closed-loop pole radius.
    pub max_pole_radius: f64,
    /// Gain margin, dB (∞ when the phase never crosses −180° below Nyquist).
    pub gain_margin_db: f64,
    /// Frequency of the phase crossover that sets the gain margin, Hz (NaN if none).
    pub phase_crossover_hz: f64,
    /// Phase margin, degrees (the smallest over all gain crossovers).
    pub phase_margin_deg: f64,
    /// Gain crossover frequency of the phase margin, Hz.
    pub gain_crossover_hz: f64,
    /// Closed-loop −3 dB bandwidth of `L/(1+L)`, Hz (NaN if it never drops 3 dB below Nyquist).
    pub bandwidth_hz: f64,
    /// Peak of the sensitivity `|1/(1+L)|` (1/Ms is the distance of the Nyquist curve from −1).
    pub sensitivity_peak: f64,
}

/// One point of a Bode diagram of the loop transfer `L`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct BodePoint {
    /// Frequency, Hz.
    pub f_hz: f64,
    /// |L|, dB.
    pub mag_db: f64,
    /// arg L, degrees, unwrapped from the low-frequency end.
    pub phase_deg: f64,
}

/// Log-spaced frequencies from `f_lo_hz` to just below the Nyquist frequency.
pub fn frequency_grid(period_s: f64, f_lo_hz: f64, n: usize) -> Vec<f64> {
    let f_hi = 0.4999 / period_s;
    let (l0, l1) = (f_lo_hz.ln(), f_hi.ln());
    (0..n)
        .map(|i| (l0 + (l1 - l0) * i as f64 / (n - 1) as f64).exp())
        .collect()
}

/// Loop transfer `L(e^{jωT}) = (Kp + Kd·V)·P` over `f_hz`, unwrapped phase.
pub fn bode(plant: &Ss, vel: &Ss, kp: f64, kd: f64, period_s: f64, f_hz: &[f64]) -> Vec<BodePoint> {
    let mut out = Vec::with_capacity(f_hz.len());
    let mut prev_phase: Option<f64> = None;
    for &f in f_hz {
        let l = loop_at(plant, vel, kp, kd, period_s, f);
        let raw = l.arg().to_degrees();
        let phase = match prev_phase {
            None => raw,
            Some(p) => raw + 360.0 * ((p - raw) / 360.0).round(),
        };
        prev_phase = Some(phase);
        out.push(BodePoint {
            f_hz: f,
            mag_db: 20.0 * l.norm().log10(),
            phase_deg: phase,
        });
    }
    out
}

fn loop_at(plant: &Ss, vel: &Ss, kp: f64, kd: f64, period_s: f64, f: f64) -> Complex<f64> {
    let w = core::f64::consts::TAU * f * period_s;
    let z = Complex::new(w.cos(), w.sin());
    (Complex::new(kp, 0.0) + vel.response(z) * kd) * plant.response(z)
}

/// Closed-loop state matrix of `plant` under `u = −(Kp·y + Kd·V(y))`.
pub fn closed_loop_matrix(plant: &Ss, vel: &Ss, kp: f64, kd: f64) -> DMatrix<f64> {
    // Controller K: input y, output u; A_k = V.a, B_k = V.b, C_k = −Kd·V.c, D_k = −(Kp + Kd·V.d).
    let np = plant.a.nrows();
    let nk = vel.a.nrows();
    let dk = -(kp + kd * vel.d);
    let mut a = DMatrix::<f64>::zeros(np + nk, np + nk);
    // A_p + B_p·D_k·C_p
    let bdc = &plant.b * plant.c.transpose() * dk;
    a.view_mut((0, 0), (np, np)).copy_from(&(&plant.a + bdc));
    // B_p·C_k
    let bck = &plant.b * vel.c.transpose() * (-kd);
    a.view_mut((0, np), (np, nk)).copy_from(&bck);
    // B_k·C_p
    let bkc = &vel.b * plant.c.transpose();
    a.view_mut((np, 0), (nk, np)).copy_from(&bkc);
    a.view_mut((np, np), (nk, nk)).copy_from(&vel.a);
    a
}

/// Margins of the loop with frozen gains `(kp, kd)`.
pub fn margins(plant: &Ss, vel: &Ss, kp: f64, kd: f64, period_s: f64) -> LoopMargins {
    let f = frequency_grid(period_s, 0.01, 6000);
    let pts = bode(plant, vel, kp, kd, period_s, &f);
    let mut gm_db = f64::INFINITY;
    let mut pc_hz = f64::NAN;
    let mut pm = f64::INFINITY;
    let mut gc_hz = f64::NAN;
    for w in pts.windows(2) {
        let (p0, p1) = (w[0], w[1]);
        // Gain crossover: |L| passes 0 dB.
        if (p0.mag_db >= 0.0) != (p1.mag_db >= 0.0) {
            let s = p0.mag_db / (p0.mag_db - p1.mag_db);
            let ph = p0.phase_deg + s * (p1.phase_deg - p0.phase_deg);
            // Phase margin = 180° + arg L, brought into (−180°, 180°].
            let margin = (180.0 + ph).rem_euclid(360.0);
            let margin = if margin > 180.0 {
                margin - 360.0
            } else {
                margin
            };
            if margin.abs() < pm.abs() || pm.is_infinite() {
                pm = margin;
                gc_hz = p0.f_hz + s * (p1.f_hz - p0.f_hz);
            }
        }
        // Phase crossover: the phase passes an odd multiple of −180°.
        let k0 = ((p0.phase_deg + 180.0) / 360.0).floor();
        let k1 = ((p1.phase_deg + 180.0) / 360.0).floor();
        if k0 != k1 {
            let target = 360.0 * k0.max(k1) - 180.0;
            let s = (target - p0.phase_deg) / (p1.phase_deg - p0.phase_deg);
            let mag = p0.mag_db + s * (p1.mag_db - p0.mag_db);
            if mag < 0.0 && -mag < gm_db {
                gm_db = -mag;
                pc_hz = p0.f_hz + s * (p1.f_hz - p0.f_hz);
            }
        }
    }
    // At the Nyquist frequency L is real: a negative value is a phase crossover.
    let ln = {
        let z = Complex::new(-1.0, 0.0);
        (Complex::new(kp, 0.0) + vel.response(z) * kd) * plant.response(z)
    };
    if ln.re < 0.0 && ln.norm() < 1.0 {
        let g = -20.0 * ln.norm().log10();
        if g < gm_db {
            gm_db = g;
            pc_hz = 0.5 / period_s;
        }
    }
    // Bandwidth and sensitivity peak.
    let mut bw = f64::NAN;
    let mut ms: f64 = 0.0;
    for (p, fh) in pts.iter().zip(&f) {
        let l = Complex::from_polar(10f64.powf(p.mag_db / 20.0), p.phase_deg.to_radians());
        let one = Complex::new(1.0, 0.0);
        let s = one / (one + l);
        ms = ms.max(s.norm());
        let tcl = l * s;
        if bw.is_nan() && tcl.norm() < core::f64::consts::FRAC_1_SQRT_2 {
            bw = *fh;
        }
    }
    let acl = closed_loop_matrix(plant, vel, kp, kd);
    let radius = acl
        .complex_eigenvalues()
        .iter()
        .map(|e| e.norm())
        .fold(0.0, f64::max);
    LoopMargins {
        kp_v_per_rad: kp,
        kd_v_per_rad_s: kd,
        stable: radius < 1.0 - 1e-9,
        max_pole_radius: radius,
        gain_margin_db: gm_db,
        phase_crossover_hz: pc_hz,
        phase_margin_deg: pm,
        gain_crossover_hz: gc_hz,
        bandwidth_hz: bw,
        sensitivity_peak: ms,
    }
}

/// The range of effective gains the controller can produce: `(kp_lo, kp_hi, kd_lo, kd_hi)`.
pub fn gain_range(c: &ControllerConfig) -> (f64, f64, f64, f64) {
    let clamp = |x: f64, lo: f64, hi: f64| x.min(hi).max(lo).max(0.0);
    match c.mode {
        ControlMode::Pd => {
            let kp = clamp(c.kp0_v_per_rad, c.kp_min_v_per_rad, c.kp_max_v_per_rad);
            let kd = clamp(
                c.kd0_v_per_rad_s,
                c.kd_min_v_per_rad_s,
                c.kd_max_v_per_rad_s,
            );
            (kp, kp, kd, kd)
        }
        ControlMode::FuzzyPd => {
            let kp = |u: f64| {
                clamp(
                    c.kp0_v_per_rad + c.kkp_v_per_rad * u,
                    c.kp_min_v_per_rad,
                    c.kp_max_v_per_rad,
                )
            };
            let kd = |u: f64| {
                clamp(
                    c.kd0_v_per_rad_s + c.kkd_v_s_per_rad * u,
                    c.kd_min_v_per_rad_s,
                    c.kd_max_v_per_rad_s,
                )
            };
            (
                kp(UNIVERSE_MIN),
                kp(UNIVERSE_MAX),
                kd(UNIVERSE_MIN),
                kd(UNIVERSE_MAX),
            )
        }
    }
}

/// The analysis of a controller over its whole gain range.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RangeReport {
    /// The nominal gains (Kp0, Kd0 after the clamps).
    pub nominal: LoopMargins,
    /// The point of the range with the smallest gain margin.
    pub worst_gain_margin: LoopMargins,
    /// The point of the range with the smallest phase margin.
    pub worst_phase_margin: LoopMargins,
    /// Every point analysed (a grid over the range, corners included).
    pub grid: Vec<LoopMargins>,
    /// Every point of the grid closed-loop stable.
    pub all_stable: bool,
    /// Effective gain range `(kp_lo, kp_hi, kd_lo, kd_hi)`.
    pub range: (f64, f64, f64, f64),
}

impl RangeReport {
    /// Whether every point meets `gm_db` and `pm_deg` and is stable.
    pub fn meets(&self, gm_db: f64, pm_deg: f64) -> bool {
        self.all_stable
            && self
                .grid
                .iter()
                .all(|m| m.gain_margin_db >= gm_db && m.phase_margin_deg >= pm_deg)
    }
}

/// Volts that one encoder count (`2π/(4·cpr·N)` rad at the joint) puts on the command through
/// the derivative term in the first sample after it, at the nominal Kd0: `Kd0·g·count` with
/// `g = (1−a)/T` for the low-passed difference and `g = β/T` for the α–β observer.
pub fn kd_volts_per_count(ctrl: &ControllerConfig, plant: &PlantConfig, period_s: f64) -> f64 {
    let count_rad =
        core::f64::consts::TAU / (plant.counts_per_motor_rev() as f64 * plant.gear_ratio);
    let g = match ctrl.velocity_estimator() {
        VelocityEstimator::Difference { cutoff_hz } => {
            (1.0 - crate::controller::lowpass_pole(cutoff_hz, period_s)) / period_s
        }
        VelocityEstimator::Observer { bandwidth_hz } => {
            crate::controller::alpha_beta_gains(bandwidth_hz, period_s).1 / period_s
        }
    };
    ctrl.kd0_v_per_rad_s * g * count_rad
}

/// Points per gain axis of [`analyze_range`]'s grid.
pub const RANGE_GRID: usize = 5;

/// Margins for the nominal gains and over the fuzzy gain range of `ctrl`.
pub fn analyze_range(
    ctrl: &ControllerConfig,
    plant: &PlantConfig,
    timing: &LoopTiming,
) -> Result<RangeReport, AnalysisError> {
    let p = plant_discrete(plant, timing)?;
    let v = velocity_filter(ctrl.velocity_estimator(), timing.period_s);
    let range = gain_range(ctrl);
    let clamp = |x: f64, lo: f64, hi: f64| x.min(hi).max(lo).max(0.0);
    let kp0 = clamp(
        ctrl.kp0_v_per_rad,
        ctrl.kp_min_v_per_rad,
        ctrl.kp_max_v_per_rad,
    );
    let kd0 = clamp(
        ctrl.kd0_v_per_rad_s,
        ctrl.kd_min_v_per_rad_s,
        ctrl.kd_max_v_per_rad_s,
    );
    let nominal = margins(&p, &v, kp0, kd0, timing.period_s);
    let mut grid = Vec::with_capacity(RANGE_GRID * RANGE_GRID);
    let lerp = |a: f64, b: f64, i: usize| a + (b - a) * i as f64 / (RANGE_GRID - 1) as f64;
    for i in 0..RANGE_GRID {
        for j in 0..RANGE_GRID {
            let kp = lerp(range.0, range.1, i);
            let kd = lerp(range.2, range.3, j);
            grid.push(margins(&p, &v, kp, kd, timing.period_s));
        }
    }
    let worst_gain_margin = *grid
        .iter()
        .min_by(|a, b| a.gain_margin_db.total_cmp(&b.gain_margin_db))
        .expect("grid is not empty");
    let worst_phase_margin = *grid
        .iter()
        .min_by(|a, b| a.phase_margin_deg.total_cmp(&b.phase_margin_deg))
        .expect("grid is not empty");
    let all_stable = grid.iter().all(|m| m.stable) && nominal.stable;
    Ok(RangeReport {
        nominal,
        worst_gain_margin,
        worst_phase_margin,
        grid,
        all_stable,
        range,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn timing(age: f64, cmd: f64) -> LoopTiming {
        LoopTiming {
            period_s: 1e-3,
            feedback_age_s: age,
            command_delay_s: cmd,
        }
    }

    /// Hand-checked case: a pure integrator `θ̇ = g·u` under P control with no delay is the
    /// first-order loop `L(z) = Kp·g·T/(z − 1)`; its closed-loop pole is `1 − Kp·g·T`.
    #[test]
    fn integrator_under_p_control_matches_hand_computation() {
        let t = 1e-3;
        let g = 2.0;
        let plant = Ss {
            a: DMatrix::from_row_slice(1, 1, &[1.0]),
            b: DVector::from_column_slice(&[g * t]),
            c: DVector::from_column_slice(&[1.0]),
            d: 0.0,
        };
        let none = Ss {
            a: DMatrix::zeros(0, 0),
            b: DVector::zeros(0),
            c: DVector::zeros(0),
            d: 0.0,
        };
        // Kp·g·T = 0.5: pole at 0.5. |L| = 1 where |z − 1| = 0.5, i.e. 2 sin(ωT/2) = 0.5.
        let kp = 250.0;
        let m = margins(&plant, &none, kp, 0.0, t);
        assert!(m.stable && (m.max_pole_radius - 0.5).abs() < 1e-9, "{m:?}");
        let wc = 2.0 * (0.25f64).asin() / t;
        assert!(
            (m.gain_crossover_hz - wc / core::f64::consts::TAU).abs() < 0.05,
            "{m:?}"
        );
        // arg L = −arg(z − 1) = −(π/2 + ωT/2): PM = 90° − ωT/2.
        let pm = 90.0 - (wc * t / 2.0).to_degrees();
        assert!(
            (m.phase_margin_deg - pm).abs() < 0.05,
            "{} vs {pm}",
            m.phase_margin_deg
        );
        // Phase reaches −180° at Nyquist, where |L| = 0.5/2: GM = 20·log10(4).
        assert!(
            (m.gain_margin_db - 20.0 * 4f64.log10()).abs() < 1e-6,
            "{m:?}"
        );
        // Kp·g·T = 2.5: pole at −1.5, unstable and no gain margin left.
        let m = margins(&plant, &none, 1250.0, 0.0, t);
        assert!(!m.stable && (m.max_pole_radius - 1.5).abs() < 1e-9);
    }

    /// The discretisation matches a fine simulation of the continuous plant with a delayed step.
    #[test]
    fn discrete_plant_matches_fine_integration_with_fractional_delay() {
        let plant = PlantConfig::default();
        let tm = timing(0.3e-3, 0.45e-3); // τ = 0.75 T
        let ss = plant_discrete(&plant, &tm).unwrap();
        // Step of 1 V at k = 0 on the discrete model.
        let n = ss.a.nrows();
        let mut x = DVector::<f64>::zeros(n);
        let mut y_d = Vec::new();
        for _ in 0..20 {
            y_d.push(x.dot(&ss.c));
            x = &ss.a * &x + &ss.b * 1.0;
        }
        // Fine explicit integration of the linear continuous model, input 1 V from t = τ.
        let (a, b) = plant_continuous(&plant);
        let h = 1e-7;
        let per_period = 10_000usize; // T / h
        let delay_steps = (tm.loop_delay_s() / h).round() as usize;
        let mut xc = DVector::<f64>::zeros(3);
        let mut y_c = Vec::new();
        let mut i = 0usize;
        for k in 0..20 {
            y_c.push(xc[2]);
            while i < (k + 1) * per_period {
                let u = if i >= delay_steps { 1.0 } else { 0.0 };
                // RK2 (midpoint)
                let k1 = &a * &xc + &b * u;
                let mid = &xc + &k1 * (h / 2.0);
                let k2 = &a * &mid + &b * u;
                xc += k2 * h;
                i += 1;
            }
        }
        for (k, (d, c)) in y_d.iter().zip(&y_c).enumerate() {
            assert!(
                (d - c).abs() <= 1e-4 * c.abs().max(1e-9) + 1e-12,
                "k={k}: {d} vs {c}"
            );
        }
        assert!(
            y_d[1].abs() > 0.0,
            "a 0.75-period delay acts within the first period"
        );
    }

    #[test]
    fn more_delay_means_less_phase_margin() {
        let plant = PlantConfig::default();
        let v = velocity_filter(VelocityEstimator::Observer { bandwidth_hz: 60.0 }, 1e-3);
        let mut last = f64::INFINITY;
        for age in [0.0, 0.2e-3, 0.5e-3, 1.0e-3, 1.5e-3] {
            let p = plant_discrete(&plant, &timing(age, 0.3e-3)).unwrap();
            let m = margins(&p, &v, 400.0, 8.0, 1e-3);
            assert!(m.phase_margin_deg < last, "age {age}: {m:?}");
            last = m.phase_margin_deg;
        }
    }

    #[test]
    fn velocity_filters_have_unit_gain_as_differentiators_at_low_frequency() {
        let t = 1e-3;
        for est in [
            VelocityEstimator::Difference { cutoff_hz: 200.0 },
            VelocityEstimator::Difference { cutoff_hz: 0.0 },
            VelocityEstimator::Observer { bandwidth_hz: 50.0 },
        ] {
            let v = velocity_filter(est, t);
            let f = 0.1;
            let w = core::f64::consts::TAU * f;
            let z = Complex::new((w * t).cos(), (w * t).sin());
            let r = v.response(z);
            // Ideal differentiator: jω.
            assert!(
                (r.re).abs() < 0.01 * w && (r.im - w).abs() < 0.01 * w,
                "{est:?}: {r}"
            );
        }
    }

    /// The shipped 1 kHz preset holds ≥ 6 dB / 45° over its whole fuzzy gain range, at the
    /// stack's timing and at a pessimistic one (a full period of feedback age plus 0.5 ms); the
    /// literal paper preset is unstable at both.
    #[test]
    fn presets_against_the_margin_requirement() {
        let plant = PlantConfig::default();
        let tuned = ControllerConfig::tuned_1khz();
        let literal = ControllerConfig::paper_literal();
        for t in [LoopTiming::stack(1e-3), timing(1.0e-3, 0.5e-3)] {
            let r = analyze_range(&tuned, &plant, &t).unwrap();
            assert!(
                r.meets(6.0, 45.0),
                "{t:?}: worst GM {:?}, worst PM {:?}",
                r.worst_gain_margin,
                r.worst_phase_margin
            );
            assert_eq!(r.grid.len(), RANGE_GRID * RANGE_GRID);
            assert_eq!(r.range, (75.0, 225.0, 4.0, 12.0));
            let l = analyze_range(&literal, &plant, &t).unwrap();
            assert!(
                !l.nominal.stable && !l.all_stable && !l.meets(6.0, 45.0),
                "{t:?}: {:?}",
                l.nominal
            );
        }
        // With no delay at all (the paper's 1 µs MCU) the literal PD is closer but still not at
        // 1 kHz sampling: the sampling itself costs the phase.
        let ideal = analyze_range(
            &ControllerConfig::paper_pd(),
            &plant,
            &LoopTiming::ideal(1e-3),
        )
        .unwrap();
        assert!(!ideal.meets(6.0, 45.0));
    }

    #[test]
    fn timing_is_validated() {
        let p = PlantConfig::default();
        assert!(plant_discrete(&p, &timing(-1e-3, 0.0)).is_err());
        assert!(plant_discrete(&p, &timing(f64::NAN, 0.0)).is_err());
        assert!(plant_discrete(
            &p,
            &LoopTiming {
                period_s: 0.0,
                feedback_age_s: 0.0,
                command_delay_s: 0.0
            }
        )
        .is_err());
        assert!(plant_discrete(&p, &timing(0.1, 0.0)).is_err());
    }
}
