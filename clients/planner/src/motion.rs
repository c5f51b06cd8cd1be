//! Motion primitives: pure functions of time `t_s` (from the primitive's own start) returning the
//! pose `[α, β, γ]` with its rate and acceleration.
//!
//! Every primitive starts and ends **at rest** (zero velocity; zero acceleration except at the
//! ends of a cubic spline), so primitives can be chained without a velocity step. Angles in rad,
//! time in s; conventions of `docs/CONVENTIONS.md` (pose = Z-Y-X Euler angles of the strap).

use hiprehab_core::trajectory::{min_jerk, Axis, Envelope, Sine};

use crate::waypoints::Waypoints;

/// Human name of pose axis `k` (0 α about X, 1 β about Y, 2 γ about Z), for messages.
pub const AXIS_NAMES: [&str; 3] = ["α (x)", "β (y)", "γ (z)"];

/// Peak of the min-jerk blend's first derivative, ds/dτ at τ = 0.5.
pub const MIN_JERK_PEAK_VEL: f64 = 1.875;
/// Peak of the min-jerk blend's second derivative |d²s/dτ²| = 10/√3, at τ = (3 − √3)/6.
pub const MIN_JERK_PEAK_ACC: f64 = 5.773_502_691_896_258;

/// Pose, rate and acceleration of one leg at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PoseSample {
    /// `[α, β, γ]`, rad.
    pub pos_rad: [f64; 3],
    /// `[α̇, β̇, γ̇]`, rad/s.
    pub vel_rad_s: [f64; 3],
    /// `[α̈, β̈, γ̈]`, rad/s².
    pub acc_rad_s2: [f64; 3],
}

impl PoseSample {
    /// At rest at `pos_rad`.
    pub const fn at_rest(pos_rad: [f64; 3]) -> Self {
        Self {
            pos_rad,
            vel_rad_s: [0.0; 3],
            acc_rad_s2: [0.0; 3],
        }
    }

    /// The mirror image in the YZ plane: `(α, −β, −γ)` for position, rate and acceleration.
    /// Applied to the left leg so that both legs perform the same anatomical motion
    /// (`docs/CONVENTIONS.md`: θ^L(α, β, γ) = mirrored θ^R(α, −β, −γ)).
    pub fn mirrored(self) -> Self {
        let m = |v: [f64; 3]| [v[0], -v[1], -v[2]];
        Self {
            pos_rad: m(self.pos_rad),
            vel_rad_s: m(self.vel_rad_s),
            acc_rad_s2: m(self.acc_rad_s2),
        }
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.pos_rad
            .iter()
            .chain(&self.vel_rad_s)
            .chain(&self.acc_rad_s2)
            .all(|x| x.is_finite())
    }
}

/// One sinusoid of a [`Periodic`] motion: `amplitude·sin(2πft + phase)` on `axis`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Component {
    /// The pose axis.
    pub axis: Axis,
    /// Amplitude, frequency (the motion's common frequency) and phase.
    pub sine: Sine,
}

/// A sum of sinusoids of one frequency about a centre pose, multiplied by a minimum-jerk
/// amplitude envelope (core's [`Envelope`]): the amplitude grows from 0 over `ramp_in_s`, stays
/// full for `cycles` periods, and shrinks to 0 over `ramp_out_s`. Position, rate and acceleration
/// are exactly the centre pose / 0 / 0 at both ends, so the motion never starts with a step.
///
/// Per-axis sine: one component. Circumduction: α = A·sin(ωt), β = A·cos(ωt) (β leads by 90°).
#[derive(Debug, Clone, PartialEq)]
pub struct Periodic {
    /// The pose the motion oscillates about, rad.
    pub center_rad: [f64; 3],
    /// The sinusoids (all at `frequency_hz`).
    pub components: Vec<Component>,
    /// Common frequency, Hz.
    pub frequency_hz: f64,
    /// Periods at full amplitude (between the ramps).
    pub cycles: f64,
    envelope: Envelope,
}

impl Periodic {
    /// A periodic motion. `components` all get `frequency_hz`; callers validate the numbers
    /// (the session parser does).
    pub fn new(
        center_rad: [f64; 3],
        components: Vec<Component>,
        frequency_hz: f64,
        cycles: f64,
        ramp_in_s: f64,
        ramp_out_s: f64,
    ) -> Self {
        let components = components
            .into_iter()
            .map(|c| Component {
                axis: c.axis,
                sine: Sine {
                    frequency_hz,
                    ..c.sine
                },
            })
            .collect();
        let envelope = Envelope {
            ramp_in_s,
            hold_s: cycles / frequency_hz,
            ramp_out_s,
        };
        Self {
            center_rad,
            components,
            frequency_hz,
            cycles,
            envelope,
        }
    }

    /// The amplitude envelope.
    pub fn envelope(&self) -> Envelope {
        self.envelope
    }

    /// Total duration: ramp-in + `cycles` periods + ramp-out, s.
    pub fn duration_s(&self) -> f64 {
        self.envelope.duration_s()
    }

    /// Sample at `t_s` (clamped to the motion: before/after it is the centre at rest).
    pub fn sample(&self, t_s: f64) -> PoseSample {
        let mut out = PoseSample::at_rest(self.center_rad);
        for c in &self.components {
            let s = self.envelope.apply(t_s, c.sine.sample(t_s));
            let k = c.axis.index();
            out.pos_rad[k] += s.pos_rad;
            out.vel_rad_s[k] += s.vel_rad_s;
            out.acc_rad_s2[k] += s.acc_rad_s2;
        }
        out
    }
}

/// A point-to-point minimum-jerk move: `from + (to − from)·s(t/T)` with
/// s(τ) = 10τ³ − 15τ⁴ + 6τ⁵; at rest (zero rate and acceleration) at both ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MinJerkMove {
    /// Start pose, rad.
    pub from_rad: [f64; 3],
    /// End pose, rad.
    pub to_rad: [f64; 3],
    /// Duration, s (> 0).
    pub duration_s: f64,
}

impl MinJerkMove {
    /// The shortest move of at least `min_s` whose peak rate is at most `peak_rate_rad_s` and
    /// whose peak acceleration is at most `peak_accel_rad_s2` on every axis
    /// (peak rate = 1.875·Δ/T, peak acceleration = 5.77·Δ/T²).
    pub fn within(
        from_rad: [f64; 3],
        to_rad: [f64; 3],
        peak_rate_rad_s: f64,
        peak_accel_rad_s2: f64,
        min_s: f64,
    ) -> Self {
        let d = (0..3)
            .map(|k| (to_rad[k] - from_rad[k]).abs())
            .fold(0.0, f64::max);
        let t_rate = MIN_JERK_PEAK_VEL * d / peak_rate_rad_s;
        let t_acc = (MIN_JERK_PEAK_ACC * d / peak_accel_rad_s2).sqrt();
        Self {
            from_rad,
            to_rad,
            duration_s: min_s.max(t_rate).max(t_acc),
        }
    }

    /// Sample at `t_s` (clamped to [0, T]).
    pub fn sample(&self, t_s: f64) -> PoseSample {
        let t = self.duration_s;
        let (s, ds, dds) = min_jerk(t_s / t);
        let mut out = PoseSample::default();
        for k in 0..3 {
            let d = self.to_rad[k] - self.from_rad[k];
            out.pos_rad[k] = self.from_rad[k] + d * s;
            out.vel_rad_s[k] = d * ds / t;
            out.acc_rad_s2[k] = d * dds / (t * t);
        }
        out
    }
}

/// Hold a pose at rest (dwell).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hold {
    /// The pose, rad.
    pub pose_rad: [f64; 3],
    /// Duration, s.
    pub duration_s: f64,
}

/// Any motion primitive.
#[derive(Debug, Clone, PartialEq)]
pub enum Motion {
    /// Sinusoids with a min-jerk amplitude envelope.
    Periodic(Periodic),
    /// Point-to-point min-jerk move.
    Move(MinJerkMove),
    /// Hold a pose.
    Hold(Hold),
    /// Interpolated waypoints (min-jerk or cubic spline).
    Waypoints(Waypoints),
    /// A trajectory of your own ([`crate::custom::Trajectory`]), validated by
    /// [`crate::custom::CustomMotion::new`].
    Custom(crate::custom::CustomMotion),
}

impl Motion {
    /// Duration, s.
    pub fn duration_s(&self) -> f64 {
        match self {
            Motion::Periodic(p) => p.duration_s(),
            Motion::Move(m) => m.duration_s,
            Motion::Hold(h) => h.duration_s,
            Motion::Waypoints(w) => w.duration_s(),
            Motion::Custom(c) => c.duration_s(),
        }
    }

    /// Sample at `t_s` from the motion's start (clamped to the motion).
    pub fn sample(&self, t_s: f64) -> PoseSample {
        match self {
            Motion::Periodic(p) => p.sample(t_s),
            Motion::Move(m) => m.sample(t_s),
            Motion::Hold(h) => PoseSample::at_rest(h.pose_rad),
            Motion::Waypoints(w) => w.sample(t_s),
            Motion::Custom(c) => c.sample(t_s),
        }
    }

    /// Pose at the start, rad.
    pub fn start_pose_rad(&self) -> [f64; 3] {
        self.sample(0.0).pos_rad
    }

    /// Pose at the end, rad.
    pub fn end_pose_rad(&self) -> [f64; 3] {
        self.sample(self.duration_s()).pos_rad
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::TAU;

    fn paper_flexion() -> Periodic {
        Periodic::new(
            [0.0; 3],
            vec![Component {
                axis: Axis::X,
                sine: Sine::paper_pose_motion(),
            }],
            1.0,
            5.0,
            1.0,
            1.0,
        )
    }

    /// Central differences of position and velocity agree with the analytic rate and
    /// acceleration everywhere inside the motion.
    fn assert_derivatives_consistent(m: &Motion, tol_vel: f64, tol_acc: f64) {
        let h = 1e-6;
        let n = 2000;
        for i in 1..n {
            let t = m.duration_s() * i as f64 / n as f64;
            let (a, b, c) = (m.sample(t - h), m.sample(t), m.sample(t + h));
            for k in 0..3 {
                let v = (c.pos_rad[k] - a.pos_rad[k]) / (2.0 * h);
                let acc = (c.vel_rad_s[k] - a.vel_rad_s[k]) / (2.0 * h);
                assert!(
                    (v - b.vel_rad_s[k]).abs() < tol_vel,
                    "t {t} axis {k}: fd vel {v} vs {}",
                    b.vel_rad_s[k]
                );
                assert!(
                    (acc - b.acc_rad_s2[k]).abs() < tol_acc,
                    "t {t} axis {k}: fd acc {acc} vs {}",
                    b.acc_rad_s2[k]
                );
            }
        }
    }

    #[test]
    fn periodic_ramp_starts_and_ends_at_rest_at_the_centre() {
        let p = Periodic::new(
            [0.1, -0.05, 0.02],
            paper_flexion().components,
            1.0,
            5.0,
            1.0,
            1.0,
        );
        assert_eq!(p.duration_s(), 7.0);
        for t in [0.0, 1e-9, p.duration_s() - 1e-9, p.duration_s()] {
            let s = p.sample(t);
            for k in 0..3 {
                assert!(
                    (s.pos_rad[k] - p.center_rad[k]).abs() < 1e-9,
                    "t {t}: {s:?}"
                );
                assert!(s.vel_rad_s[k].abs() < 1e-6, "t {t}: velocity {s:?}");
                assert!(s.acc_rad_s2[k].abs() < 1e-3, "t {t}: acceleration {s:?}");
            }
        }
        // Full amplitude in the body: exactly the paper's 30°·sin(2πt).
        for t in [1.25, 2.0, 3.6, 5.9] {
            let s = p.sample(t);
            let want = 30f64.to_radians() * (TAU * t).sin();
            assert!((s.pos_rad[0] - p.center_rad[0] - want).abs() < 1e-12);
        }
    }

    #[test]
    fn periodic_derivatives_are_consistent() {
        let circ = Periodic::new(
            [0.0; 3],
            vec![
                Component {
                    axis: Axis::X,
                    sine: Sine {
                        amplitude_rad: 0.3,
                        frequency_hz: 0.0,
                        phase_rad: 0.0,
                    },
                },
                Component {
                    axis: Axis::Y,
                    sine: Sine {
                        amplitude_rad: 0.2,
                        frequency_hz: 0.0,
                        phase_rad: TAU / 4.0,
                    },
                },
            ],
            0.5,
            2.0,
            1.5,
            0.7,
        );
        assert_derivatives_consistent(&Motion::Periodic(circ), 1e-5, 1e-3);
        assert_derivatives_consistent(&Motion::Periodic(paper_flexion()), 1e-5, 2e-3);
    }

    #[test]
    fn min_jerk_move_peaks_match_the_formulas() {
        let m = MinJerkMove::within([0.0; 3], [0.5, -0.2, 0.1], 1.0, 100.0, 0.1);
        // Rate-bound: T = 1.875·0.5/1.
        assert!((m.duration_s - 0.9375).abs() < 1e-12);
        let mut peak_v: f64 = 0.0;
        let mut peak_a: f64 = 0.0;
        for i in 0..=10_000 {
            let s = m.sample(m.duration_s * i as f64 / 10_000.0);
            peak_v = peak_v.max(s.vel_rad_s[0].abs());
            peak_a = peak_a.max(s.acc_rad_s2[0].abs());
        }
        assert!((peak_v - 1.0).abs() < 1e-6, "{peak_v}");
        assert!((peak_a - MIN_JERK_PEAK_ACC * 0.5 / (m.duration_s * m.duration_s)).abs() < 1e-3);
        // Acceleration-bound.
        let m = MinJerkMove::within([0.0; 3], [0.5, 0.0, 0.0], 100.0, 1.0, 0.1);
        assert!((m.duration_s - (MIN_JERK_PEAK_ACC * 0.5f64).sqrt()).abs() < 1e-12);
        // Minimum duration.
        let m = MinJerkMove::within([0.0; 3], [1e-6, 0.0, 0.0], 1.0, 1.0, 0.75);
        assert_eq!(m.duration_s, 0.75);
        assert_derivatives_consistent(&Motion::Move(m), 1e-6, 1e-4);
        let e = Motion::Move(MinJerkMove::within(
            [0.1, 0.2, 0.3],
            [-0.1, 0.0, 0.4],
            1.0,
            10.0,
            0.5,
        ));
        assert_eq!(e.start_pose_rad(), [0.1, 0.2, 0.3]);
        let end = e.end_pose_rad();
        assert!(
            (end[0] + 0.1).abs() < 1e-15 && end[1].abs() < 1e-15 && (end[2] - 0.4).abs() < 1e-15
        );
    }

    #[test]
    fn mirror_flips_beta_and_gamma_only() {
        let s = PoseSample {
            pos_rad: [1.0, 2.0, 3.0],
            vel_rad_s: [4.0, 5.0, 6.0],
            acc_rad_s2: [7.0, 8.0, 9.0],
        };
        let m = s.mirrored();
        assert_eq!(m.pos_rad, [1.0, -2.0, -3.0]);
        assert_eq!(m.vel_rad_s, [4.0, -5.0, -6.0]);
        assert_eq!(m.acc_rad_s2, [7.0, -8.0, -9.0]);
        assert_eq!(m.mirrored(), s);
    }
}
