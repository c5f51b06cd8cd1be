//! Setpoint validation and shaping: the daemon never passes an external setpoint straight to the
//! motors. Every setpoint is checked (finite, range of motion, rate, jump), and the reference the
//! controllers see is a rate- and acceleration-limited trajectory that follows the accepted
//! setpoints. A stale stream holds the last pose and brings the motion smoothly to rest.
//!
//! Pure code over plain data: no I/O, no allocation, no clock reads (time comes in as arguments).

use hiprehab::config::LimitsConfig;

/// Why a setpoint was rejected (counted; never moves a motor).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SetpointReject {
    /// NaN or infinite angle or rate.
    #[error("setpoint not finite")]
    NonFinite,
    /// Outside the range of motion.
    #[error("axis {axis}: {value_deg:.2}° outside the range of motion")]
    RangeOfMotion { axis: usize, value_deg: f64 },
    /// Rate above the configured maximum.
    #[error("axis {axis}: rate {rate_deg_s:.1}°/s above the limit")]
    Rate { axis: usize, rate_deg_s: f64 },
    /// A jump larger than the rate limit allows since the previous accepted setpoint.
    #[error("axis {axis}: jump of {jump_deg:.2}° (at most {allowed_deg:.2}° allowed)")]
    Jump { axis: usize, jump_deg: f64, allowed_deg: f64 },
    /// Received while the robot is not enabled (the reference re-anchors on enable).
    #[error("robot not enabled")]
    NotEnabled,
    /// The sample's legs or structure do not match the configuration.
    #[error("setpoint structure invalid (legs, timestamp)")]
    Structure,
    /// Sequence number not newer than the last accepted one.
    #[error("sequence {seq} not newer than {last}")]
    OldSequence { seq: u64, last: u64 },
}

/// Shaping parameters (from `[limits]` and `[daemon]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShaperParams {
    /// Range of motion per axis [min, max], rad.
    pub rom_rad: [[f64; 2]; 3],
    /// Maximum rate per axis, rad/s.
    pub max_rate_rad_s: f64,
    /// Maximum acceleration per axis, rad/s².
    pub max_accel_rad_s2: f64,
    /// Extra jump tolerance on top of rate × elapsed time, rad.
    pub jump_tolerance_rad: f64,
    /// Stale after this long without a new setpoint, s.
    pub hold_s: f64,
    /// Time constant pulling the reference onto the setpoint, s.
    pub tau_s: f64,
    /// A stale stream's motion comes to rest over this time (deceleration = |v| / stop_s, at most
    /// the acceleration limit), s.
    pub stop_s: f64,
}

impl ShaperParams {
    /// From the configuration.
    pub fn from_limits(l: &LimitsConfig, jump_tolerance_deg: f64, hold_s: f64, stop_s: f64) -> Self {
        Self {
            rom_rad: l.rom_rad(),
            max_rate_rad_s: l.max_rate_deg_s.to_radians(),
            max_accel_rad_s2: l.max_accel_deg_s2.to_radians(),
            jump_tolerance_rad: jump_tolerance_deg.to_radians(),
            hold_s,
            tau_s: 0.01,
            stop_s,
        }
    }
}

/// The shaped reference of one leg.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shaper {
    p: ShaperParams,
    /// Shaped reference pose and rate (what the controllers track), rad, rad/s.
    pos_rad: [f64; 3],
    vel_rad_s: [f64; 3],
    /// Last accepted setpoint.
    target_rad: [f64; 3],
    target_rate_rad_s: [f64; 3],
    target_time_ns: u64,
    last_seq: u64,
    has_target: bool,
    stale: bool,
    /// Deceleration of the current stale stop, per axis, rad/s².
    stop_decel_rad_s2: [f64; 3],
}

/// What happened to the stream this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ShaperStatus {
    /// The stream is stale (no setpoint for `hold_s`): holding the last pose.
    pub stale: bool,
    /// The shaped reference differs from the setpoint because of rate/acceleration limits.
    pub limited: bool,
}

impl Shaper {
    /// A shaper at rest at `pose_rad`.
    pub fn new(p: ShaperParams, pose_rad: [f64; 3]) -> Self {
        Self {
            p,
            pos_rad: pose_rad,
            vel_rad_s: [0.0; 3],
            target_rad: pose_rad,
            target_rate_rad_s: [0.0; 3],
            target_time_ns: 0,
            last_seq: 0,
            has_target: false,
            stale: false,
            stop_decel_rad_s2: [0.0; 3],
        }
    }

    /// Restart at rest at `pose_rad` and forget the stream (its sequence numbers too): the next
    /// setpoint must be near this pose. Called while not enabled and on enable, so every enabled
    /// session starts a fresh stream (a planner may number from 1).
    pub fn reset(&mut self, pose_rad: [f64; 3]) {
        *self = Self::new(self.p, pose_rad);
    }

    /// The shaped reference pose (rad).
    pub fn pos_rad(&self) -> [f64; 3] {
        self.pos_rad
    }

    /// The shaped reference rate (rad/s).
    pub fn vel_rad_s(&self) -> [f64; 3] {
        self.vel_rad_s
    }

    /// Offer a setpoint received at `now_ns`; accepted ones become the target.
    pub fn offer(&mut self, seq: u64, angle_rad: [f64; 3], rate_rad_s: [f64; 3], now_ns: u64) -> Result<(), SetpointReject> {
        if angle_rad.iter().chain(rate_rad_s.iter()).any(|x| !x.is_finite()) {
            return Err(SetpointReject::NonFinite);
        }
        if seq <= self.last_seq {
            return Err(SetpointReject::OldSequence { seq, last: self.last_seq });
        }
        for k in 0..3 {
            let [lo, hi] = self.p.rom_rad[k];
            if !(angle_rad[k] >= lo && angle_rad[k] <= hi) {
                return Err(SetpointReject::RangeOfMotion { axis: k, value_deg: angle_rad[k].to_degrees() });
            }
            if rate_rad_s[k].abs() > self.p.max_rate_rad_s {
                return Err(SetpointReject::Rate { axis: k, rate_deg_s: rate_rad_s[k].to_degrees() });
            }
        }
        // Jump check against the last accepted setpoint (or, for the first one after enable,
        // against the reference, which starts at the robot's pose).
        let (from, dt_s) = if self.has_target {
            (self.target_rad, now_ns.saturating_sub(self.target_time_ns) as f64 * 1e-9)
        } else {
            (self.pos_rad, 0.0)
        };
        for k in 0..3 {
            let allowed = self.p.max_rate_rad_s * dt_s + self.p.jump_tolerance_rad;
            let jump = (angle_rad[k] - from[k]).abs();
            if jump > allowed {
                return Err(SetpointReject::Jump { axis: k, jump_deg: jump.to_degrees(), allowed_deg: allowed.to_degrees() });
            }
        }
        self.target_rad = angle_rad;
        self.target_rate_rad_s = rate_rad_s;
        self.target_time_ns = now_ns;
        self.last_seq = seq;
        self.has_target = true;
        Ok(())
    }

    /// Advance the shaped reference by one period `dt_s` at time `now_ns`.
    pub fn advance(&mut self, dt_s: f64, now_ns: u64) -> ShaperStatus {
        let mut status = ShaperStatus::default();
        let age_s = now_ns.saturating_sub(self.target_time_ns) as f64 * 1e-9;
        let was_stale = self.stale;
        self.stale = self.has_target && age_s > self.p.hold_s;
        status.stale = self.stale;
        if self.stale && !was_stale {
            for k in 0..3 {
                // Over stop_s, but never so gently that the stop would cross the range of motion.
                let v = self.vel_rad_s[k];
                let [lo, hi] = self.p.rom_rad[k];
                let room = if v > 0.0 { hi - self.pos_rad[k] } else { self.pos_rad[k] - lo };
                let needed = if room > 1e-9 { 1.2 * v * v / (2.0 * room) } else { self.p.max_accel_rad_s2 };
                self.stop_decel_rad_s2[k] = (v.abs() / self.p.stop_s).max(needed).clamp(1e-3, self.p.max_accel_rad_s2);
            }
        }
        let a_lim = self.p.max_accel_rad_s2;
        let v_max = self.p.max_rate_rad_s;
        for k in 0..3 {
            let a_max = if self.stale { self.stop_decel_rad_s2[k] } else { a_lim };
            // Target: the setpoint extrapolated by its rate while fresh; held (rate 0) when stale.
            let (tp, tv) = if !self.has_target {
                (self.pos_rad[k], 0.0)
            } else if self.stale {
                (self.target_rad[k], 0.0)
            } else {
                let tp = self.target_rad[k] + self.target_rate_rad_s[k] * age_s.min(self.p.hold_s);
                (tp.clamp(self.p.rom_rad[k][0], self.p.rom_rad[k][1]), self.target_rate_rad_s[k])
            };
            let d = tp - self.pos_rad[k];
            // Feedback velocity: first order towards the target, but never faster than what still
            // allows stopping at the target with the acceleration limit.
            let v_p = d / self.p.tau_s;
            let v_brake = (2.0 * a_max * d.abs()).sqrt();
            let v_fb = v_p.clamp(-v_brake, v_brake);
            let v_cmd = (tv + v_fb).clamp(-v_max, v_max);
            let dv = (v_cmd - self.vel_rad_s[k]).clamp(-a_max * dt_s, a_max * dt_s);
            if (v_cmd - self.vel_rad_s[k]).abs() > a_max * dt_s + 1e-12 || (tv + v_fb).abs() > v_max {
                status.limited = true;
            }
            self.vel_rad_s[k] += dv;
            self.pos_rad[k] += self.vel_rad_s[k] * dt_s;
            // Never leave the range of motion, whatever the stream did.
            let [lo, hi] = self.p.rom_rad[k];
            if self.pos_rad[k] < lo || self.pos_rad[k] > hi {
                self.pos_rad[k] = self.pos_rad[k].clamp(lo, hi);
                self.vel_rad_s[k] = 0.0;
            }
        }
        status
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> ShaperParams {
        ShaperParams::from_limits(&LimitsConfig::default(), 2.0, 0.1, 0.5)
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn bad_setpoints_are_rejected_and_do_not_move_the_reference() {
        let mut s = Shaper::new(params(), [0.0; 3]);
        assert_eq!(s.offer(1, [f64::NAN, 0.0, 0.0], [0.0; 3], MS), Err(SetpointReject::NonFinite));
        assert!(matches!(s.offer(2, [1.0, 0.0, 0.0], [0.0; 3], MS), Err(SetpointReject::RangeOfMotion { axis: 0, .. })));
        assert!(matches!(s.offer(3, [0.0, 0.0, 0.0], [0.0, 10.0, 0.0], MS), Err(SetpointReject::Rate { axis: 1, .. })));
        // A 30° jump from rest.
        assert!(matches!(s.offer(4, [30f64.to_radians(), 0.0, 0.0], [0.0; 3], MS), Err(SetpointReject::Jump { axis: 0, .. })));
        for k in 0..1000 {
            s.advance(0.001, MS * (k + 1));
        }
        assert_eq!(s.pos_rad(), [0.0; 3]);
        assert_eq!(s.vel_rad_s(), [0.0; 3]);
    }

    #[test]
    fn old_sequence_rejected() {
        let mut s = Shaper::new(params(), [0.0; 3]);
        s.offer(5, [0.0; 3], [0.0; 3], MS).unwrap();
        assert!(matches!(s.offer(5, [0.0; 3], [0.0; 3], 2 * MS), Err(SetpointReject::OldSequence { .. })));
    }

    #[test]
    fn tracks_a_feasible_sine_closely() {
        let mut s = Shaper::new(params(), [0.0; 3]);
        let mut worst: f64 = 0.0;
        for k in 1..3000u64 {
            let t = k as f64 * 0.001;
            let a = 30f64.to_radians() * (std::f64::consts::TAU * t).sin();
            let v = 30f64.to_radians() * std::f64::consts::TAU * (std::f64::consts::TAU * t).cos();
            // The paper's motion starts with a velocity step (188°/s): accept it only via ramp-in;
            // here it starts at rest by using the ramped amplitude.
            let ramp = (t / 0.5).min(1.0);
            s.offer(k, [a * ramp, 0.0, 0.0], [v * ramp, 0.0, 0.0], k * MS).unwrap();
            s.advance(0.001, k * MS);
            if t > 1.0 {
                worst = worst.max((s.pos_rad()[0] - a).abs());
            }
        }
        assert!(worst.to_degrees() < 0.2, "worst {}", worst.to_degrees());
    }

    #[test]
    fn respects_rate_and_acceleration_limits_on_a_step_within_tolerance() {
        let p = params();
        let mut s = Shaper::new(p, [0.0; 3]);
        s.offer(1, [2f64.to_radians() * 0.99, 0.0, 0.0], [0.0; 3], MS).unwrap();
        let mut prev_v = 0.0;
        let mut max_pos: f64 = 0.0;
        for k in 1..2000u64 {
            // keep the stream fresh
            if k % 50 == 0 {
                s.offer(1 + k, [2f64.to_radians() * 0.99, 0.0, 0.0], [0.0; 3], k * MS).unwrap();
            }
            s.advance(0.001, k * MS);
            let v = s.vel_rad_s()[0];
            assert!(v.abs() <= p.max_rate_rad_s + 1e-12);
            assert!((v - prev_v).abs() <= p.max_accel_rad_s2 * 0.001 + 1e-12);
            prev_v = v;
            max_pos = max_pos.max(s.pos_rad()[0]);
        }
        assert!((s.pos_rad()[0] - 2f64.to_radians() * 0.99).abs() < 1e-6);
        assert!(max_pos <= 2f64.to_radians() * 0.99 * 1.02, "overshoot {}", max_pos.to_degrees());
    }

    #[test]
    fn stale_stream_holds_and_comes_to_rest_smoothly() {
        let p = params();
        let mut s = Shaper::new(p, [0.0; 3]);
        // Stream a ramp at 60°/s, then stop sending.
        let rate = 60f64.to_radians();
        for k in 1..=300u64 {
            let t = k as f64 * 0.001;
            s.offer(k, [rate * t, 0.0, 0.0], [rate, 0.0, 0.0], k * MS).unwrap();
            s.advance(0.001, k * MS);
        }
        let last_target = rate * 0.3;
        let mut prev_v = s.vel_rad_s()[0];
        let mut saw_stale = false;
        for k in 301..2000u64 {
            let st = s.advance(0.001, k * MS);
            saw_stale |= st.stale;
            let v = s.vel_rad_s()[0];
            assert!((v - prev_v).abs() <= p.max_accel_rad_s2 * 0.001 + 1e-12, "acceleration step at k={k}: {prev_v} -> {v}, stale {}", st.stale);
            prev_v = v;
        }
        assert!(saw_stale);
        assert!(s.vel_rad_s()[0].abs() < 1e-9);
        // It held near the last pose (extrapolated at most hold_s).
        assert!((s.pos_rad()[0] - last_target).abs() < rate * p.hold_s + 1e-3, "{}", s.pos_rad()[0].to_degrees());
    }

    #[test]
    fn reference_never_leaves_the_range_of_motion() {
        let p = params();
        let mut s = Shaper::new(p, [0.0; 3]);
        let hi = p.rom_rad[0][1];
        // Approach the limit at full rate with an extrapolating rate pointing outwards.
        let mut k = 1u64;
        let mut a = 0.0;
        while a < hi {
            a = (a + 0.002).min(hi);
            s.offer(k, [a, 0.0, 0.0], [p.max_rate_rad_s, 0.0, 0.0], k * MS).unwrap();
            s.advance(0.001, k * MS);
            k += 1;
        }
        for j in 0..500 {
            s.advance(0.001, (k + j) * MS);
            assert!(s.pos_rad()[0] <= hi);
        }
    }
}
