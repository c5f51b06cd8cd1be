//! Trajectories: pure functions of time returning position, velocity and acceleration.
//!
//! Used by the simulation, the planner and the emulator's tests. Angles in rad, time in s.

use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// Position, velocity and acceleration of one coordinate at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sample {
    /// Position (rad).
    pub pos_rad: f64,
    /// Velocity (rad/s).
    pub vel_rad_s: f64,
    /// Acceleration (rad/s²).
    pub acc_rad_s2: f64,
}

impl Sample {
    /// Scale position, velocity and acceleration.
    pub fn scaled(self, k: f64) -> Self {
        Self {
            pos_rad: self.pos_rad * k,
            vel_rad_s: self.vel_rad_s * k,
            acc_rad_s2: self.acc_rad_s2 * k,
        }
    }
}

/// The pose axis a motion acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    /// α, flexion/extension about X.
    X,
    /// β, abduction/adduction about Y.
    Y,
    /// γ, internal/external rotation about Z.
    Z,
}

impl Axis {
    /// Index into (α, β, γ).
    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }
}

/// A·sin(2πft + φ).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sine {
    /// Amplitude (rad).
    pub amplitude_rad: f64,
    /// Frequency (Hz).
    pub frequency_hz: f64,
    /// Phase (rad).
    pub phase_rad: f64,
}

impl Sine {
    /// The paper's motor reference of Fig. 9: 15°·sin(0.5πt).
    pub fn paper_motor_reference() -> Self {
        Self {
            amplitude_rad: 15f64.to_radians(),
            frequency_hz: 0.25,
            phase_rad: 0.0,
        }
    }

    /// The paper's pose motion of Table 4: 30°·sin(2πt).
    pub fn paper_pose_motion() -> Self {
        Self {
            amplitude_rad: 30f64.to_radians(),
            frequency_hz: 1.0,
            phase_rad: 0.0,
        }
    }

    /// Period (s).
    pub fn period_s(&self) -> f64 {
        1.0 / self.frequency_hz
    }

    /// Sample at time `t_s`.
    pub fn sample(&self, t_s: f64) -> Sample {
        let w = TAU * self.frequency_hz;
        let (s, c) = (w * t_s + self.phase_rad).sin_cos();
        Sample {
            pos_rad: self.amplitude_rad * s,
            vel_rad_s: self.amplitude_rad * w * c,
            acc_rad_s2: -self.amplitude_rad * w * w * s,
        }
    }
}

/// A smooth amplitude envelope: 0 → 1 over `ramp_in_s`, 1 for the body, 1 → 0 over `ramp_out_s`,
/// using the quintic minimum-jerk blend so position, velocity and acceleration start and end at 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Envelope {
    /// Duration of the ramp-in (s).
    pub ramp_in_s: f64,
    /// Duration at full amplitude (s).
    pub hold_s: f64,
    /// Duration of the ramp-out (s).
    pub ramp_out_s: f64,
}

/// Minimum-jerk blend s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and its first two derivatives with respect to τ.
pub fn min_jerk(tau: f64) -> (f64, f64, f64) {
    let t = tau.clamp(0.0, 1.0);
    let t2 = t * t;
    let t3 = t2 * t;
    (
        t3 * (10.0 - 15.0 * t + 6.0 * t2),
        30.0 * t2 * (1.0 - 2.0 * t + t2),
        60.0 * t * (1.0 - 3.0 * t + 2.0 * t2),
    )
}

impl Envelope {
    /// Total duration (s).
    pub fn duration_s(&self) -> f64 {
        self.ramp_in_s + self.hold_s + self.ramp_out_s
    }

    /// Envelope value and its first and second time derivatives.
    pub fn eval(&self, t_s: f64) -> (f64, f64, f64) {
        if t_s <= 0.0 || t_s >= self.duration_s() {
            return (0.0, 0.0, 0.0);
        }
        if t_s < self.ramp_in_s {
            let (s, ds, dds) = min_jerk(t_s / self.ramp_in_s);
            return (
                s,
                ds / self.ramp_in_s,
                dds / (self.ramp_in_s * self.ramp_in_s),
            );
        }
        let t_out = t_s - self.ramp_in_s - self.hold_s;
        if t_out > 0.0 {
            let (s, ds, dds) = min_jerk(t_out / self.ramp_out_s);
            return (
                1.0 - s,
                -ds / self.ramp_out_s,
                -dds / (self.ramp_out_s * self.ramp_out_s),
            );
        }
        (1.0, 0.0, 0.0)
    }

    /// Apply the envelope to a sample by the product rule: (e·x)' = e'x + ex', (e·x)'' = e''x + 2e'x' + ex''.
    pub fn apply(&self, t_s: f64, x: Sample) -> Sample {
        let (e, de, dde) = self.eval(t_s);
        Sample {
            pos_rad: e * x.pos_rad,
            vel_rad_s: de * x.pos_rad + e * x.vel_rad_s,
            acc_rad_s2: dde * x.pos_rad + 2.0 * de * x.vel_rad_s + e * x.acc_rad_s2,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sine_derivatives_match_finite_differences() {
        let s = Sine::paper_pose_motion();
        let h = 1e-6;
        for k in 0..50 {
            let t = k as f64 * 0.037;
            let d = (s.sample(t + h).pos_rad - s.sample(t - h).pos_rad) / (2.0 * h);
            let dd = (s.sample(t + h).vel_rad_s - s.sample(t - h).vel_rad_s) / (2.0 * h);
            assert!((d - s.sample(t).vel_rad_s).abs() < 1e-6);
            assert!((dd - s.sample(t).acc_rad_s2).abs() < 1e-4);
        }
    }

    #[test]
    fn envelope_is_smooth_at_both_ends() {
        let e = Envelope {
            ramp_in_s: 1.0,
            hold_s: 2.0,
            ramp_out_s: 0.5,
        };
        assert_eq!(e.eval(0.0), (0.0, 0.0, 0.0));
        let (v, dv, ddv) = e.eval(1e-9);
        assert!(v.abs() < 1e-20 && dv.abs() < 1e-12 && ddv.abs() < 1e-6);
        assert_eq!(e.eval(1.5), (1.0, 0.0, 0.0));
        let (v, dv, _) = e.eval(3.5 - 1e-9);
        assert!(v.abs() < 1e-12 && dv.abs() < 1e-8);
        // Continuity of the product with a sine at the seams.
        let s = Sine::paper_pose_motion();
        let h = 1e-7;
        for t in [1.0, 3.0] {
            let a = e.apply(t - h, s.sample(t - h));
            let b = e.apply(t + h, s.sample(t + h));
            assert!((a.pos_rad - b.pos_rad).abs() < 1e-5);
            assert!((a.vel_rad_s - b.vel_rad_s).abs() < 1e-4);
        }
    }

    #[test]
    fn min_jerk_endpoints() {
        assert_eq!(min_jerk(0.0), (0.0, 0.0, 0.0));
        let (s, ds, dds) = min_jerk(1.0);
        assert!((s - 1.0).abs() < 1e-15 && ds.abs() < 1e-12 && dds.abs() < 1e-12);
        assert!((min_jerk(0.5).0 - 0.5).abs() < 1e-15);
    }
}
