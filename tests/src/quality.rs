//! The control-quality figures of `hiprehab_core::quality` over telemetry samples a stack test
//! collected: the same definitions as `hiprehab sim` and the logger's summary. This module
//! computes and reports; the bounds belong to the tests that call it.

use hiprehab_core::quality::{self, FeedbackAge, MotorQuality, MotorSignals};
use hiprehab_shm::{Telemetry, MOTORS_PER_LEG};

/// The quality figures of one leg over a stretch of samples.
#[derive(Debug, Clone, Default)]
pub struct StackQuality {
    /// Per motor of the leg (motors 1–3).
    pub motors: [MotorQuality; MOTORS_PER_LEG],
    /// Largest `i2t_frac` per motor (`None` without samples).
    pub max_i2t_frac: [Option<f64>; MOTORS_PER_LEG],
    /// Feedback age over the samples (`None` when no sample had feedback).
    pub feedback_age: Option<FeedbackAge>,
}

/// The figures of leg `leg` (0 right, 1 left) over `samples` (in cycle order, e.g. the Enabled
/// samples of one motion): t is the scheduled time `(cycle − first cycle) × period_s`, as in the
/// logger; `reference_period_s` is the period of the motion's reference (`None`: no tracking
/// figure), `u_max_v` the rail (`controller.u_max_v`).
pub fn stack_quality(
    samples: &[Telemetry],
    leg: usize,
    reference_period_s: Option<f64>,
    period_s: f64,
    u_max_v: f64,
) -> StackQuality {
    let c0 = samples.first().map_or(0, |t| t.cycle);
    let t: Vec<f64> = samples
        .iter()
        .map(|s| s.cycle.saturating_sub(c0) as f64 * period_s)
        .collect();
    let slot0 = leg * MOTORS_PER_LEG;
    let speed: Vec<f64> = samples
        .iter()
        .map(|s| {
            let v = [0, 1, 2].map(|j| s.motors[slot0 + j].ref_vel_rad_s);
            quality::motion_ref_speed_rad_s(&v)
        })
        .collect();
    let mut out = StackQuality {
        feedback_age: FeedbackAge::from_ns(samples.iter().map(|s| s.feedback_age_ns)),
        ..Default::default()
    };
    for j in 0..MOTORS_PER_LEG {
        let col = |f: fn(&hiprehab_shm::MotorTelemetry) -> f64| {
            samples
                .iter()
                .map(|s| f(&s.motors[slot0 + j]))
                .collect::<Vec<f64>>()
        };
        let (e, u, uu, i) = (
            col(|m| m.e_rad),
            col(|m| m.u_v),
            col(|m| m.u_unsat_v),
            col(|m| m.current_a),
        );
        out.motors[j] = quality::motor_quality(
            &MotorSignals {
                t_s: &t,
                e_rad: &e,
                u_v: &u,
                u_unsat_v: &uu,
                current_a: &i,
                speed_rad_s: &speed,
            },
            reference_period_s,
            period_s,
            u_max_v,
        );
        out.max_i2t_frac[j] = col(|m| m.i2t_frac)
            .into_iter()
            .filter(|x| x.is_finite())
            .reduce(f64::max);
    }
    out
}

impl std::fmt::Display for StackQuality {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let o =
            |x: Option<f64>, k: f64| x.map_or_else(|| "—".to_owned(), |v| format!("{:.4}", v * k));
        for (j, q) in self.motors.iter().enumerate() {
            writeln!(
                f,
                "motor {}: tracking {} °, saturated {} %, RMS current {} A, HF power {}, max I²t {}",
                j + 1,
                o(q.tracking_deg, 1.0),
                o(q.saturation_frac, 100.0),
                o(q.rms_current_moving_a, 1.0),
                o(q.hf_power_frac, 1.0),
                o(self.max_i2t_frac[j], 1.0)
            )?;
        }
        match &self.feedback_age {
            Some(a) => writeln!(
                f,
                "feedback age: p50 {} µs, p99 {} µs, max {} µs",
                a.p50_ns / 1000,
                a.p99_ns / 1000,
                a.max_ns / 1000
            ),
            None => writeln!(f, "feedback age: no feedback"),
        }
    }
}

#[cfg(test)]
#[allow(clippy::field_reassign_with_default)]
mod tests {
    use super::*;

    /// Three 1-s periods of the right leg: motor 1 tracks with |e| = 0.1° in period 1 and 0.3° in
    /// period 2 (tracking figure = median of 0.1 and 0.3 = 0.2°), commands +24/−24 V alternately
    /// (at the rail, a 500 Hz square wave), draws 2 A; the leg moves in the first half only; the
    /// left leg's slots hold garbage that must not count.
    #[test]
    fn figures_of_collected_telemetry() {
        let samples: Vec<Telemetry> = (0..3000u64)
            .map(|k| {
                let mut t = Telemetry::default();
                t.cycle = 500 + k;
                t.feedback_age_ns = if k == 0 { 0 } else { 100_000 + k };
                let m = &mut t.motors[0];
                m.e_rad = [0.05f64, 0.1, 0.3][(k / 1000) as usize].to_radians();
                m.u_v = if k % 2 == 0 { 24.0 } else { -24.0 };
                m.u_unsat_v = m.u_v * 2.0;
                m.current_a = 2.0;
                m.i2t_frac = k as f64 * 1e-4;
                t.motors[1].ref_vel_rad_s = if k < 1500 { 0.5 } else { 0.0 };
                t.motors[3].ref_vel_rad_s = 9.0;
                t.motors[3].e_rad = 1.0;
                t
            })
            .collect();
        let q = stack_quality(&samples, 0, Some(1.0), 1e-3, 24.0);
        let m1 = &q.motors[0];
        assert!((m1.tracking_deg.unwrap() - 0.2).abs() < 1e-9, "{m1:?}");
        assert_eq!(m1.saturation_frac, Some(1.0));
        assert_eq!(m1.rms_current_moving_a, Some(2.0));
        assert!(m1.hf_power_frac.unwrap() > 0.99);
        assert_eq!(m1.moving_samples, 1500);
        assert!((q.max_i2t_frac[0].unwrap() - 0.2999).abs() < 1e-12);
        // motor 2 is still and commands nothing: no error, no saturation, no spectrum
        assert_eq!(q.motors[1].tracking_deg, Some(0.0));
        assert_eq!(q.motors[1].saturation_frac, Some(0.0));
        assert_eq!(q.motors[1].hf_power_frac, None);
        let a = q.feedback_age.unwrap();
        assert_eq!((a.count, a.max_ns), (2999, 102_999));
        assert!(q
            .to_string()
            .contains("motor 1: tracking 0.2000 °, saturated 100.0000 %"));
    }
}
