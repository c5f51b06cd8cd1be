//! Control-quality figures: plain functions over plain slices, one definition shared by the
//! process-free simulation (`hiprehab sim`), the logger's summary (`hiprehab report`, the demo)
//! and the stack tests.
//!
//! # Definitions
//!
//! * **Moving.** A sample is *moving* when the speed of the motion's reference exceeds
//!   [`MOVING_REF_SPEED_RAD_S`]. The motion's reference speed of a leg's sample is the largest
//!   |reference velocity| of the leg's three motors ([`motion_ref_speed_rad_s`]), so every motor of
//!   a leg, including one that holds still while the others move (motor 2 in flexion), has the
//!   same moving samples, and only the turning points of a sine (≈ 0.2 % of a 30°·sin(2πt)
//!   motion) and the holds are left out.
//! * **Table-4 tracking figure** ([`tracking_figure_deg`]): the median, over the whole periods
//!   after the first, of each period's largest |e|. Period k covers `[k·P, (k+1)·P)` from the first
//!   sample; it is whole when the samples reach `(k+1)·P − dt`. The first period holds the
//!   start-up transient; the median keeps a single disturbed period from deciding the figure.
//! * **The paper's Table 4** ([`PAPER_TABLE4`]) with [`PAPER_ZERO_BOUND_DEG`] as the bound of a cell
//!   the paper reports as 0 ([`compare_deg`]).
//! * **Saturation fraction** ([`saturation_fraction`]): of the moving samples, the share whose
//!   command is at the rail: `|u| ≥ u_max − SATURATION_EPS_V` or `|u_unsat| > u_max`.
//! * **RMS current while moving** ([`rms_while_moving`]): `sqrt(mean(i²))` over the moving samples, A.
//! * **HF power fraction** ([`hf_power_fraction`]): the command's spectral power above
//!   [`HF_CUTOFF_HZ`] as a fraction of its total power: mean removed, Hann window over all the
//!   samples given (one contiguous stretch at a fixed sample period), one-sided power spectrum
//!   `|X_k|²` of bins `k = 1 … n/2`; the fraction is the sum over bins with `f_k > 50 Hz` over the
//!   sum over all of them. A smooth tracking command (≤ a few Hz) gives ≈ 0, a limit cycle at
//!   the rail (a square wave of tens to hundreds of Hz) a large fraction.
//! * **Feedback age** ([`FeedbackAge`]): nearest-rank percentiles of the non-zero
//!   `Telemetry.feedback_age_ns` values (0 means "no feedback yet", docs/SHM.md).

use rustfft::{num_complex::Complex, FftPlanner};

/// A sample is moving when the motion's reference speed exceeds this (rad/s, ≈ 0.57 °/s).
pub const MOVING_REF_SPEED_RAD_S: f64 = 0.01;

/// A command within this of the rail counts as saturated (V).
pub const SATURATION_EPS_V: f64 = 1e-3;

/// The HF power fraction counts the spectral power above this frequency (Hz).
pub const HF_CUTOFF_HZ: f64 = 50.0;

/// The bound of a Table-4 cell the paper reports as 0 (deg): "≈ 0" is read as below 0.05°.
pub const PAPER_ZERO_BOUND_DEG: f64 = 0.05;

/// Fewest samples of which [`hf_power_fraction`] computes a spectrum.
pub const HF_MIN_SAMPLES: usize = 16;

/// The motion's reference speed of one leg's sample: the largest |reference velocity| of its
/// motors (rad/s). Non-finite velocities count as not moving.
pub fn motion_ref_speed_rad_s(ref_vel_rad_s: &[f64]) -> f64 {
    ref_vel_rad_s
        .iter()
        .filter(|v| v.is_finite())
        .fold(0.0, |a, v| a.max(v.abs()))
}

/// Whether a sample whose motion's reference speed is `speed_rad_s` is moving.
pub fn is_moving(speed_rad_s: f64) -> bool {
    speed_rad_s > MOVING_REF_SPEED_RAD_S
}

/// Median of `values` (mean of the two middle values for an even count); `None` when empty.
/// NaNs are left out.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// Each whole period's largest |e| (deg): period k covers `[k·P, (k+1)·P)` of `t_s − t_s[0]`,
/// whole when the samples reach `(k+1)·P − dt_s`. `t_s` and `e_rad` have equal lengths.
pub fn period_max_abs_error_deg(t_s: &[f64], e_rad: &[f64], period_s: f64, dt_s: f64) -> Vec<f64> {
    assert_eq!(t_s.len(), e_rad.len(), "one time per error");
    if t_s.is_empty() || period_s <= 0.0 || !period_s.is_finite() {
        return Vec::new();
    }
    let t0 = t_s[0];
    let span_s = t_s[t_s.len() - 1] - t0 + dt_s;
    // Tolerance of a millionth of a sample period for times accumulated in floating point.
    let whole = ((span_s + 1e-6 * dt_s) / period_s).floor().max(0.0) as usize;
    let mut out = vec![0.0f64; whole];
    for (t, e) in t_s.iter().zip(e_rad) {
        let k = ((t - t0 + 1e-6 * dt_s) / period_s).floor();
        if k >= 0.0 && (k as usize) < whole && e.is_finite() {
            let k = k as usize;
            out[k] = out[k].max(e.abs().to_degrees());
        }
    }
    out
}

/// The Table-4 tracking figure (deg): the median over the whole periods after the first of each
/// period's largest |e|; `None` with fewer than two whole periods.
pub fn tracking_figure_deg(t_s: &[f64], e_rad: &[f64], period_s: f64, dt_s: f64) -> Option<f64> {
    let per = period_max_abs_error_deg(t_s, e_rad, period_s, dt_s);
    median(per.get(1..).unwrap_or(&[]))
}

/// Whether a command is at the rail `u_max_v` (see the module docs).
pub fn is_saturated(u_v: f64, u_unsat_v: f64, u_max_v: f64) -> bool {
    u_v.abs() >= u_max_v - SATURATION_EPS_V || u_unsat_v.abs() > u_max_v
}

/// Share of the moving samples whose command is at the rail; `None` without moving samples.
/// All slices have equal lengths; `speed_rad_s` is the motion's reference speed per sample.
pub fn saturation_fraction(
    u_v: &[f64],
    u_unsat_v: &[f64],
    speed_rad_s: &[f64],
    u_max_v: f64,
) -> Option<f64> {
    assert!(
        u_v.len() == u_unsat_v.len() && u_v.len() == speed_rad_s.len(),
        "one speed per command"
    );
    let (mut moving, mut sat) = (0usize, 0usize);
    for ((u, uu), s) in u_v.iter().zip(u_unsat_v).zip(speed_rad_s) {
        if is_moving(*s) {
            moving += 1;
            sat += usize::from(is_saturated(*u, *uu, u_max_v));
        }
    }
    (moving > 0).then(|| sat as f64 / moving as f64)
}

/// RMS of `x` over the moving samples (e.g. the current, A); `None` without moving samples.
/// Non-finite values are left out.
pub fn rms_while_moving(x: &[f64], speed_rad_s: &[f64]) -> Option<f64> {
    assert_eq!(x.len(), speed_rad_s.len(), "one speed per sample");
    let (mut sum, mut n) = (0.0, 0usize);
    for (v, s) in x.iter().zip(speed_rad_s) {
        if is_moving(*s) && v.is_finite() {
            sum += v * v;
            n += 1;
        }
    }
    (n > 0).then(|| (sum / n as f64).sqrt())
}

/// The command's spectral power above [`HF_CUTOFF_HZ`] as a fraction of its total (see the module
/// docs for mean removal, window and bins). `None` with fewer than [`HF_MIN_SAMPLES`] samples, a
/// non-finite sample, or no power at all (a constant command).
pub fn hf_power_fraction(u_v: &[f64], dt_s: f64) -> Option<f64> {
    let n = u_v.len();
    if n < HF_MIN_SAMPLES || dt_s.is_nan() || dt_s <= 0.0 || u_v.iter().any(|u| !u.is_finite()) {
        return None;
    }
    let mean = u_v.iter().sum::<f64>() / n as f64;
    let mut buf: Vec<Complex<f64>> = u_v
        .iter()
        .enumerate()
        .map(|(i, u)| {
            let w = 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / n as f64).cos();
            Complex::new((u - mean) * w, 0.0)
        })
        .collect();
    FftPlanner::new().plan_fft_forward(n).process(&mut buf);
    let df_hz = 1.0 / (n as f64 * dt_s);
    let (mut total, mut high) = (0.0, 0.0);
    for (k, x) in buf.iter().enumerate().take(n / 2 + 1).skip(1) {
        let p = x.norm_sqr();
        total += p;
        if k as f64 * df_hz > HF_CUTOFF_HZ {
            high += p;
        }
    }
    (total > 0.0).then(|| high / total)
}

/// Table-4 figures of one motor over one stretch of samples (a Table-4 run, an exercise segment).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotorQuality {
    /// [`tracking_figure_deg`] (deg); `None` without a period or with fewer than two whole periods.
    pub tracking_deg: Option<f64>,
    /// [`saturation_fraction`] (0…1).
    pub saturation_frac: Option<f64>,
    /// [`rms_while_moving`] of the current (A).
    pub rms_current_moving_a: Option<f64>,
    /// [`hf_power_fraction`] of the applied command `u_v` (0…1).
    pub hf_power_frac: Option<f64>,
    /// Samples given.
    pub samples: usize,
    /// Moving samples among them.
    pub moving_samples: usize,
}

/// One motor's signals over a contiguous stretch at sample period `dt_s`; slices of equal length.
#[derive(Debug, Clone, Copy)]
pub struct MotorSignals<'a> {
    /// Sample times (s).
    pub t_s: &'a [f64],
    /// Tracking error ref − meas (rad).
    pub e_rad: &'a [f64],
    /// Applied command (V).
    pub u_v: &'a [f64],
    /// Command before saturation (V).
    pub u_unsat_v: &'a [f64],
    /// Motor current (A).
    pub current_a: &'a [f64],
    /// The motion's reference speed per sample ([`motion_ref_speed_rad_s`], rad/s).
    pub speed_rad_s: &'a [f64],
}

/// Every figure of [`MotorQuality`] for one motor; `period_s` is the reference's period (`None`
/// for a motion without one), `u_max_v` the rail.
pub fn motor_quality(
    s: &MotorSignals,
    period_s: Option<f64>,
    dt_s: f64,
    u_max_v: f64,
) -> MotorQuality {
    MotorQuality {
        tracking_deg: period_s.and_then(|p| tracking_figure_deg(s.t_s, s.e_rad, p, dt_s)),
        saturation_frac: saturation_fraction(s.u_v, s.u_unsat_v, s.speed_rad_s, u_max_v),
        rms_current_moving_a: rms_while_moving(s.current_a, s.speed_rad_s),
        hf_power_frac: hf_power_fraction(s.u_v, dt_s),
        samples: s.t_s.len(),
        moving_samples: s.speed_rad_s.iter().filter(|v| is_moving(**v)).count(),
    }
}

/// One cell row of the paper's Table 4 (section 4.3): one motor in one motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperCell {
    /// Largest tracking error (deg).
    pub max_error_deg: f64,
    /// Stable convergence value: mean |e| over the second period (deg).
    pub stable_deg: f64,
    /// Convergence time (s).
    pub convergence_s: f64,
}

/// The motions of Table 4, in its row order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PaperMotion {
    /// Flexion/extension, about X (α).
    Flexion,
    /// Abduction/adduction, about Y (β).
    Abduction,
    /// Internal/external rotation, about Z (γ).
    Rotation,
}

impl PaperMotion {
    /// All motions in the paper's order.
    pub const ALL: [PaperMotion; 3] = [
        PaperMotion::Flexion,
        PaperMotion::Abduction,
        PaperMotion::Rotation,
    ];

    /// The motion about pose axis `index` (0 α, 1 β, 2 γ).
    pub fn from_axis_index(index: usize) -> Option<Self> {
        Self::ALL.get(index).copied()
    }

    /// The motion named like the logger's segments (`flexion`, `abduction`, `rotation`).
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Short name, as the logger names segments.
    pub fn name(self) -> &'static str {
        match self {
            PaperMotion::Flexion => "flexion",
            PaperMotion::Abduction => "abduction",
            PaperMotion::Rotation => "rotation",
        }
    }

    /// The paper's cells of motors 1–3 in this motion.
    pub fn paper(self) -> &'static [PaperCell; 3] {
        &PAPER_TABLE4[self as usize]
    }
}

const fn cell(max_error_deg: f64, stable_deg: f64, convergence_s: f64) -> PaperCell {
    PaperCell {
        max_error_deg,
        stable_deg,
        convergence_s,
    }
}

/// The paper's Table 4 ("motor motion error information in the experiment", section 4.3, the
/// left leg, 30°·sin(2πt) about X, Y, Z): `[motion][motor 1–3]` in [`PaperMotion`] order.
pub const PAPER_TABLE4: [[PaperCell; 3]; 3] = [
    [
        cell(0.386, 0.1360, 0.022),
        cell(0.0, 0.0, 0.0),
        cell(0.390, 0.1430, 0.154),
    ],
    [
        cell(0.048, 0.016, 0.035),
        cell(0.421, 0.1407, 0.021),
        cell(0.033, 0.0142, 0.45),
    ],
    [
        cell(0.086, 0.0423, 0.033),
        cell(0.294, 0.0836, 0.155),
        cell(0.090, 0.0380, 0.185),
    ],
];

/// Our figure against one of the paper's cells in degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellComparison {
    /// Our figure (deg).
    pub ours_deg: f64,
    /// The paper's cell (deg).
    pub paper_deg: f64,
    /// The bound: the paper's cell, [`PAPER_ZERO_BOUND_DEG`] where it reports 0 (deg).
    pub bound_deg: f64,
    /// ours / bound.
    pub ratio: f64,
    /// ours ≤ bound.
    pub within: bool,
    /// ours ≤ bound / 2.
    pub within_half: bool,
}

/// Compares our figure with a cell of the paper in degrees (see [`CellComparison`]).
pub fn compare_deg(ours_deg: f64, paper_deg: f64) -> CellComparison {
    let bound_deg = if paper_deg == 0.0 {
        PAPER_ZERO_BOUND_DEG
    } else {
        paper_deg
    };
    CellComparison {
        ours_deg,
        paper_deg,
        bound_deg,
        ratio: ours_deg / bound_deg,
        within: ours_deg <= bound_deg,
        within_half: ours_deg <= 0.5 * bound_deg,
    }
}

/// Distribution of the feedback age (ns) of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FeedbackAge {
    /// Median (nearest rank), ns.
    pub p50_ns: u64,
    /// 99th percentile (nearest rank), ns.
    pub p99_ns: u64,
    /// Largest, ns.
    pub max_ns: u64,
    /// Values counted (the non-zero ones).
    pub count: usize,
}

/// Nearest-rank percentile `p` (0 < p ≤ 1) of sorted values: the value at rank ⌈p·n⌉.
pub fn nearest_rank(sorted: &[u64], p: f64) -> Option<u64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = (p * sorted.len() as f64)
        .ceil()
        .clamp(1.0, sorted.len() as f64) as usize;
    Some(sorted[rank - 1])
}

impl FeedbackAge {
    /// The distribution of the non-zero values (0 = no feedback yet); `None` when there are none.
    pub fn from_ns(values: impl IntoIterator<Item = u64>) -> Option<Self> {
        let mut v: Vec<u64> = values.into_iter().filter(|x| *x != 0).collect();
        v.sort_unstable();
        Some(FeedbackAge {
            p50_ns: nearest_rank(&v, 0.50)?,
            p99_ns: nearest_rank(&v, 0.99)?,
            max_ns: *v.last()?,
            count: v.len(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const DT: f64 = 1e-3;

    fn times(n: usize) -> Vec<f64> {
        (0..n).map(|k| k as f64 * DT).collect()
    }

    #[test]
    fn median_of_odd_even_and_empty() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(&[f64::NAN, 5.0]), Some(5.0));
        assert_eq!(median(&[]), None);
    }

    /// Four 1-s periods of |e| = (k+1)·0.1° rising inside each period, and one spike in period 2:
    /// per-period maxima 0.1, 0.2, 5, 0.4 (deg); after the first: 0.2, 5, 0.4 → median 0.4.
    #[test]
    fn tracking_figure_is_the_median_of_per_period_maxima_after_the_first() {
        let n = 4000;
        let t = times(n);
        let mut e: Vec<f64> = t
            .iter()
            .map(|&t| {
                let k = (t + 1e-9).floor();
                let frac = t - k;
                // Sign alternates, so |e| is what counts.
                let s = if (t * 10.0) as i64 % 2 == 0 {
                    1.0
                } else {
                    -1.0
                };
                s * ((k + 1.0) * 0.1 * frac).to_radians()
            })
            .collect();
        e[2500] = 5.0f64.to_radians();
        let per = period_max_abs_error_deg(&t, &e, 1.0, DT);
        assert_eq!(per.len(), 4);
        assert!((per[0] - 0.1 * 0.999).abs() < 1e-9, "{per:?}");
        assert!((per[2] - 5.0).abs() < 1e-9, "{per:?}");
        let fig = tracking_figure_deg(&t, &e, 1.0, DT).unwrap();
        assert!((fig - 0.4 * 0.999).abs() < 1e-9, "{fig}");
        // An incomplete last period is not counted: 3.5 periods → whole periods 0, 1, 2.
        let fig = tracking_figure_deg(&t[..3500], &e[..3500], 1.0, DT).unwrap();
        assert!((fig - 0.5 * (0.2 * 0.999 + 5.0)).abs() < 1e-9, "{fig}");
        // One whole period only: no figure.
        assert_eq!(tracking_figure_deg(&t[..1999], &e[..1999], 1.0, DT), None);
        assert!(tracking_figure_deg(&t[..2000], &e[..2000], 1.0, DT).is_some());
    }

    #[test]
    fn tracking_figure_counts_from_the_first_sample() {
        // The same signal shifted by 100 s gives the same figure.
        let t: Vec<f64> = times(3000).iter().map(|t| t + 100.0).collect();
        let e: Vec<f64> = (0..3000)
            .map(|k| {
                if k / 1000 == 2 {
                    0.3f64.to_radians()
                } else {
                    0.1f64.to_radians()
                }
            })
            .collect();
        let fig = tracking_figure_deg(&t, &e, 1.0, DT).unwrap();
        assert!((fig - 0.2).abs() < 1e-9, "median of 0.1 and 0.3: {fig}");
    }

    #[test]
    fn saturation_counts_rail_and_unsaturated_overshoot_of_moving_samples_only() {
        let u_max = 24.0;
        let u = [24.0, -23.9995, 10.0, 23.0, 24.0, 0.0];
        let uu = [30.0, -23.9995, 10.0, 25.0, 24.0, 0.0];
        let moving = [1.0, 1.0, 1.0, 1.0, 0.0, 1.0];
        // Moving: 0 (rail), 1 (within 1 mV of it), 2, 3 (u_unsat beyond), 5 → 3 of 5.
        assert_eq!(saturation_fraction(&u, &uu, &moving, u_max), Some(0.6));
        assert_eq!(saturation_fraction(&u, &uu, &[0.0; 6], u_max), None);
        assert!(!is_saturated(23.99, 23.99, u_max));
        assert!(is_saturated(-24.0, 0.0, u_max));
    }

    #[test]
    fn moving_is_the_largest_reference_speed_of_the_leg_above_the_threshold() {
        assert_eq!(motion_ref_speed_rad_s(&[0.0, -0.3, 0.2]), 0.3);
        assert_eq!(motion_ref_speed_rad_s(&[f64::NAN, 0.0, 0.0]), 0.0);
        assert!(is_moving(0.011));
        assert!(!is_moving(MOVING_REF_SPEED_RAD_S));
    }

    #[test]
    fn rms_current_while_moving() {
        // Moving samples 3, −4 → sqrt((9 + 16)/2); the held 100 A sample is left out.
        let r = rms_while_moving(&[3.0, -4.0, 100.0], &[1.0, 1.0, 0.0]).unwrap();
        assert!((r - (12.5f64).sqrt()).abs() < 1e-12);
        assert_eq!(rms_while_moving(&[1.0], &[0.0]), None);
    }

    #[test]
    fn hf_fraction_of_a_slow_sine_is_about_zero() {
        let u: Vec<f64> = times(2000)
            .iter()
            .map(|t| 5.0 + 12.0 * (2.0 * PI * 10.0 * t).sin())
            .collect();
        let f = hf_power_fraction(&u, DT).unwrap();
        assert!(f < 1e-6, "{f}");
        // A 1 Hz tracking command over two periods.
        let u: Vec<f64> = times(2000)
            .iter()
            .map(|t| 8.0 * (2.0 * PI * t).sin())
            .collect();
        assert!(hf_power_fraction(&u, DT).unwrap() < 1e-6);
    }

    #[test]
    fn hf_fraction_of_a_120_hz_square_wave_is_large() {
        let u: Vec<f64> = times(2000)
            .iter()
            .map(|t| {
                if (2.0 * PI * 120.0 * t).sin() >= 0.0 {
                    24.0
                } else {
                    -24.0
                }
            })
            .collect();
        let f = hf_power_fraction(&u, DT).unwrap();
        assert!(f > 0.99, "{f}");
    }

    /// Power, not amplitude: a 10 Hz sine of amplitude 1 plus a 125 Hz sine of amplitude 0.5
    /// has 0.25 / 1.25 = 0.2 of its power above 50 Hz (an amplitude ratio would give 1/3).
    #[test]
    fn hf_fraction_is_a_power_ratio() {
        let u: Vec<f64> = times(2000)
            .iter()
            .map(|t| (2.0 * PI * 10.0 * t).sin() + 0.5 * (2.0 * PI * 125.0 * t).sin())
            .collect();
        let f = hf_power_fraction(&u, DT).unwrap();
        assert!((f - 0.2).abs() < 1e-6, "{f}");
        assert_eq!(
            hf_power_fraction(&[3.0; 100], DT),
            None,
            "a constant has no spectrum"
        );
        assert_eq!(hf_power_fraction(&u[..HF_MIN_SAMPLES - 1], DT), None);
    }

    #[test]
    fn motor_quality_combines_the_figures() {
        let t = times(3000);
        let e: Vec<f64> = t
            .iter()
            .map(|t| 0.2f64.to_radians() * (2.0 * PI * t).sin())
            .collect();
        let u: Vec<f64> = t
            .iter()
            .map(|t| {
                if (t * 1000.0).round() as i64 % 2 == 0 {
                    24.0
                } else {
                    -24.0
                }
            })
            .collect();
        let i: Vec<f64> = vec![2.0; 3000];
        let speed: Vec<f64> = (0..3000)
            .map(|k| if k < 1500 { 1.0 } else { 0.0 })
            .collect();
        let q = motor_quality(
            &MotorSignals {
                t_s: &t,
                e_rad: &e,
                u_v: &u,
                u_unsat_v: &u,
                current_a: &i,
                speed_rad_s: &speed,
            },
            Some(1.0),
            DT,
            24.0,
        );
        assert!((q.tracking_deg.unwrap() - 0.2).abs() < 1e-6);
        assert_eq!(q.saturation_frac, Some(1.0));
        assert_eq!(q.rms_current_moving_a, Some(2.0));
        assert!(q.hf_power_frac.unwrap() > 0.99, "a 500 Hz square wave");
        assert_eq!((q.samples, q.moving_samples), (3000, 1500));
        let q = motor_quality(
            &MotorSignals {
                t_s: &t,
                e_rad: &e,
                u_v: &u,
                u_unsat_v: &u,
                current_a: &i,
                speed_rad_s: &speed,
            },
            None,
            DT,
            24.0,
        );
        assert_eq!(q.tracking_deg, None);
    }

    #[test]
    fn paper_table4_cells_and_comparison() {
        let f = PaperMotion::Flexion.paper();
        assert_eq!(f[0].max_error_deg, 0.386);
        assert_eq!(f[1], cell(0.0, 0.0, 0.0));
        assert_eq!(PaperMotion::Abduction.paper()[1].max_error_deg, 0.421);
        assert_eq!(PaperMotion::Abduction.paper()[2].convergence_s, 0.45);
        assert_eq!(PaperMotion::Rotation.paper()[1].stable_deg, 0.0836);
        // The largest error of the experiment is 0.421° and the largest stable value 0.143°.
        let cells = || PAPER_TABLE4.iter().flatten();
        assert_eq!(cells().map(|c| c.max_error_deg).fold(0.0, f64::max), 0.421);
        assert_eq!(cells().map(|c| c.stable_deg).fold(0.0, f64::max), 0.1430);
        assert_eq!(
            PaperMotion::from_axis_index(1),
            Some(PaperMotion::Abduction)
        );
        assert_eq!(
            PaperMotion::from_name("rotation"),
            Some(PaperMotion::Rotation)
        );
        assert_eq!(PaperMotion::from_name("mixed"), None);

        let c = compare_deg(0.2, 0.386);
        assert!(c.within && !c.within_half && (c.ratio - 0.2 / 0.386).abs() < 1e-12);
        let c = compare_deg(0.1, 0.386);
        assert!(c.within && c.within_half);
        let c = compare_deg(0.5, 0.386);
        assert!(!c.within && !c.within_half);
        // A zero cell is bounded by 0.05°.
        let c = compare_deg(0.03, 0.0);
        assert_eq!(c.bound_deg, PAPER_ZERO_BOUND_DEG);
        assert!(c.within && !c.within_half && (c.ratio - 0.6).abs() < 1e-12);
    }

    #[test]
    fn feedback_age_percentiles_by_nearest_rank() {
        // 0 (no feedback yet) is left out; 1..=100 µs remain.
        let a = FeedbackAge::from_ns(
            [0u64, 0]
                .into_iter()
                .chain((1..=100).rev().map(|k| k * 1000)),
        )
        .unwrap();
        assert_eq!(
            a,
            FeedbackAge {
                p50_ns: 50_000,
                p99_ns: 99_000,
                max_ns: 100_000,
                count: 100
            }
        );
        let a = FeedbackAge::from_ns([7u64]).unwrap();
        assert_eq!((a.p50_ns, a.p99_ns, a.max_ns), (7, 7, 7));
        assert_eq!(FeedbackAge::from_ns([0u64, 0]), None);
        assert_eq!(nearest_rank(&[1, 2, 3], 0.5), Some(2));
    }
}
