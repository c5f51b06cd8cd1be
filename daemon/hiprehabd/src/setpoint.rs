//! Setpoint validation and shaping: the daemon never passes an external setpoint straight to the
//! motors. Every setpoint is checked (finite, sequence, range of motion, rate, jump), and the
//! reference the controllers see is a rate- and acceleration-limited trajectory that follows the
//! accepted setpoints. The rules are written once, in docs/SETPOINT_API.md §5–6:
//!
//! - **Range-of-motion envelope** (any stream, any state of the stream): per axis and edge the
//!   reference never moves towards an edge faster than it can still stop before it at the
//!   acceleration limit, `v²/(2a) + v·dt ≤ distance to the edge` (so `v² ≤ 2·a·d`).
//! - **Stale stream** (no accepted setpoint for `hold_s`): the stream is over. Each axis
//!   decelerates from its velocity v₀ at `|v₀| / stop_s` (at most the acceleration limit) to rest
//!   where that brings it, never reversing; the envelope applies on top.
//! - **Jump**: while the stream is live, within `max_rate × Δt + tolerance` of the last accepted
//!   setpoint (Δt ≤ `hold_s`, since a longer pause makes the stream stale); a new stream (the
//!   first after enable, or after a stale pause) within `tolerance` of the shaped reference.
//! - **Sequence**: strictly increasing within a live stream; a new stream may start anywhere
//!   (a restarted planner numbers from 1, a sequence of 2⁶⁴−1 blocks only its own stream).
//!
//! Pure code over plain data: no I/O, no allocation, no clock reads (time comes in as arguments).

use hiprehab_core::config::LimitsConfig;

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
    /// A jump larger than allowed: from the last accepted setpoint of a live stream, or from the
    /// shaped reference for the first setpoint of a new stream.
    #[error("axis {axis}: jump of {jump_deg:.2}° (at most {allowed_deg:.2}° allowed)")]
    Jump {
        axis: usize,
        jump_deg: f64,
        allowed_deg: f64,
    },
    /// Received while the robot is not enabled (the reference re-anchors on enable).
    #[error("robot not enabled")]
    NotEnabled,
    /// The sample's legs or structure do not match the configuration.
    #[error("setpoint structure invalid (legs, timestamp)")]
    Structure,
    /// Sequence number not newer than the last accepted one of the live stream (or 0).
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
    /// Jump tolerance, rad: on top of rate × elapsed time within a live stream; the whole
    /// allowance for the first setpoint of a new stream.
    pub jump_tolerance_rad: f64,
    /// A stream without an accepted setpoint for longer than this is stale (over), s.
    pub hold_s: f64,
    /// Time constant pulling the reference onto the setpoint, s.
    pub tau_s: f64,
    /// A stale stream's motion comes to rest in this time: each axis decelerates at
    /// |v₀| / stop_s, at most `max_accel_rad_s2` (docs/SETPOINT_API.md §6), s.
    pub stop_s: f64,
}

impl ShaperParams {
    /// From the configuration.
    pub fn from_limits(
        l: &LimitsConfig,
        jump_tolerance_deg: f64,
        hold_s: f64,
        stop_s: f64,
    ) -> Self {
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

    /// The fastest the reference may move towards an edge `distance_rad` away and still stop
    /// before it at the acceleration limit, with the velocity-then-position update of
    /// [`Shaper::advance`] (period `dt_s`): the largest v ≥ 0 with v²/(2a) + v·dt ≤ d. Stepping
    /// at most `a·dt` per period keeps a reference below this envelope below it (the envelope
    /// shrinks by less than `a·dt` per period along it), so it never reaches the edge moving.
    pub fn edge_speed_rad_s(&self, distance_rad: f64, dt_s: f64) -> f64 {
        if !(distance_rad > 0.0) {
            return 0.0;
        }
        let a = self.max_accel_rad_s2;
        let adt = a * dt_s;
        (adt * adt + 2.0 * a * distance_rad).sqrt() - adt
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
    /// A setpoint has been accepted since the last reset (the stream may be stale by now).
    has_target: bool,
    stale: bool,
    /// Deceleration of the current stale stop, per axis, rad/s².
    stop_decel_rad_s2: [f64; 3],
}

/// What happened to the stream this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ShaperStatus {
    /// The stream is stale (no setpoint for `hold_s`): coming to rest, then holding.
    pub stale: bool,
    /// The shaped reference differs from the setpoint because of rate/acceleration limits or the
    /// range-of-motion envelope.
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
    /// setpoint starts a new stream near this pose. Called while not enabled and on enable.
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

    /// The stream is live at `now_ns`: a setpoint was accepted at most `hold_s` ago. Otherwise
    /// the next setpoint starts a new stream.
    pub fn stream_live(&self, now_ns: u64) -> bool {
        self.has_target && self.age_s(now_ns) <= self.p.hold_s
    }

    fn age_s(&self, now_ns: u64) -> f64 {
        now_ns.saturating_sub(self.target_time_ns) as f64 * 1e-9
    }

    /// Offer a setpoint received at `now_ns`; accepted ones become the target.
    pub fn offer(
        &mut self,
        seq: u64,
        angle_rad: [f64; 3],
        rate_rad_s: [f64; 3],
        now_ns: u64,
    ) -> Result<(), SetpointReject> {
        if angle_rad
            .iter()
            .chain(rate_rad_s.iter())
            .any(|x| !x.is_finite())
        {
            return Err(SetpointReject::NonFinite);
        }
        let live = self.stream_live(now_ns);
        let last = if live { self.last_seq } else { 0 };
        if seq <= last {
            return Err(SetpointReject::OldSequence { seq, last });
        }
        for k in 0..3 {
            let [lo, hi] = self.p.rom_rad[k];
            if !(angle_rad[k] >= lo && angle_rad[k] <= hi) {
                return Err(SetpointReject::RangeOfMotion {
                    axis: k,
                    value_deg: angle_rad[k].to_degrees(),
                });
            }
            if rate_rad_s[k].abs() > self.p.max_rate_rad_s {
                return Err(SetpointReject::Rate {
                    axis: k,
                    rate_deg_s: rate_rad_s[k].to_degrees(),
                });
            }
        }
        // Live stream: against the last accepted setpoint, rate × Δt (Δt ≤ hold_s) + tolerance.
        // New stream: against the shaped reference (where the robot is), tolerance only.
        let (from, allowed) = if live {
            (
                self.target_rad,
                self.p.max_rate_rad_s * self.age_s(now_ns) + self.p.jump_tolerance_rad,
            )
        } else {
            (self.pos_rad, self.p.jump_tolerance_rad)
        };
        for k in 0..3 {
            let jump = (angle_rad[k] - from[k]).abs();
            if jump > allowed {
                return Err(SetpointReject::Jump {
                    axis: k,
                    jump_deg: jump.to_degrees(),
                    allowed_deg: allowed.to_degrees(),
                });
            }
        }
        self.target_rad = angle_rad;
        self.target_rate_rad_s = rate_rad_s;
        self.target_time_ns = now_ns;
        self.last_seq = seq;
        self.has_target = true;
        self.stale = false;
        Ok(())
    }

    /// Advance the shaped reference by one period `dt_s` at time `now_ns`.
    pub fn advance(&mut self, dt_s: f64, now_ns: u64) -> ShaperStatus {
        let mut status = ShaperStatus::default();
        let age_s = self.age_s(now_ns);
        let was_stale = self.stale;
        self.stale = self.has_target && age_s > self.p.hold_s;
        status.stale = self.stale;
        let a_lim = self.p.max_accel_rad_s2;
        if self.stale && !was_stale {
            for k in 0..3 {
                self.stop_decel_rad_s2[k] = (self.vel_rad_s[k].abs() / self.p.stop_s).min(a_lim);
            }
        }
        let v_max = self.p.max_rate_rad_s;
        for k in 0..3 {
            let v = self.vel_rad_s[k];
            let [lo, hi] = self.p.rom_rad[k];
            let v_want = if self.stale {
                // The stream is over: slow down towards rest, never reversing.
                let dv = self.stop_decel_rad_s2[k] * dt_s;
                if v > dv {
                    v - dv
                } else if v < -dv {
                    v + dv
                } else {
                    0.0
                }
            } else {
                // Target: the setpoint extrapolated by its rate (at most hold_s); no setpoint yet:
                // rest where the reference is.
                let (tp, tv) = if self.has_target {
                    let tp =
                        self.target_rad[k] + self.target_rate_rad_s[k] * age_s.min(self.p.hold_s);
                    (tp.clamp(lo, hi), self.target_rate_rad_s[k])
                } else {
                    (self.pos_rad[k], 0.0)
                };
                let d = tp - self.pos_rad[k];
                // Feedback velocity: first order towards the target, discretised exactly (the
                // share 1 − e^(−dt/τ) of the gap closed per period, never more than the gap:
                // d/τ itself overshoots once dt > 2τ, and the reference alternated about the
                // target at every cycle, at 20 Hz against τ = 10 ms), and never faster than
                // what still allows stopping at the target with the acceleration limit in this
                // velocity-then-position update (the edges' discrete bound).
                let pull_per_s = -(-dt_s / self.p.tau_s).exp_m1() / dt_s;
                let v_brake = self.p.edge_speed_rad_s(d.abs(), dt_s);
                tv + (d * pull_per_s).clamp(-v_brake, v_brake)
            };
            // Rate limit, then the range-of-motion envelope (both edges).
            let v_cmd = v_want.clamp(-v_max, v_max).clamp(
                -self.p.edge_speed_rad_s(self.pos_rad[k] - lo, dt_s),
                self.p.edge_speed_rad_s(hi - self.pos_rad[k], dt_s),
            );
            let dv = (v_cmd - v).clamp(-a_lim * dt_s, a_lim * dt_s);
            if !self.stale && (v_cmd != v_want || (v_cmd - v).abs() > a_lim * dt_s + 1e-12) {
                status.limited = true;
            }
            self.vel_rad_s[k] = v + dv;
            self.pos_rad[k] += self.vel_rad_s[k] * dt_s;
            // Last guard (the envelope keeps the reference inside; a reference anchored outside
            // the range, at a measured pose within the pose margin, is brought to its edge).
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
        assert_eq!(
            s.offer(1, [f64::NAN, 0.0, 0.0], [0.0; 3], MS),
            Err(SetpointReject::NonFinite)
        );
        assert!(matches!(
            s.offer(2, [1.0, 0.0, 0.0], [0.0; 3], MS),
            Err(SetpointReject::RangeOfMotion { axis: 0, .. })
        ));
        assert!(matches!(
            s.offer(3, [0.0, 0.0, 0.0], [0.0, 10.0, 0.0], MS),
            Err(SetpointReject::Rate { axis: 1, .. })
        ));
        // A 30° jump from rest.
        assert!(matches!(
            s.offer(4, [30f64.to_radians(), 0.0, 0.0], [0.0; 3], MS),
            Err(SetpointReject::Jump { axis: 0, .. })
        ));
        for k in 0..1000 {
            s.advance(0.001, MS * (k + 1));
        }
        assert_eq!(s.pos_rad(), [0.0; 3]);
        assert_eq!(s.vel_rad_s(), [0.0; 3]);
    }

    /// A step of the target (a held setpoint 1° away), then a ramp like the canopen VM test's
    /// 20 Hz cycle against a 100 Hz stream: at every period from 1 kHz to 20 Hz the reference
    /// approaches without overshoot and never alternates about the target (the plain d/τ pull
    /// overshot by 4× the gap per period at 20 Hz, τ = 10 ms: a limit cycle).
    #[test]
    fn the_reference_approaches_without_overshoot_at_any_period() {
        for period_s in [0.001, 0.004, 0.008, 0.02, 0.05] {
            let mut s = Shaper::new(params(), [0.0; 3]);
            let step_rad = 1f64.to_radians();
            s.offer(1, [step_rad, 0.0, 0.0], [0.0; 3], MS).unwrap();
            let period_ns = (period_s * 1e9) as u64;
            let mut prev_gap = step_rad;
            let mut t_ns = MS;
            // a stream of held steps every 50 ms (the setpoint stays fresh)
            for k in 0..(1.0 / period_s) as u64 {
                t_ns += period_ns;
                if k % ((0.05f64 / period_s).ceil() as u64).max(1) == 0 {
                    s.offer(2 + k, [step_rad, 0.0, 0.0], [0.0; 3], t_ns)
                        .unwrap();
                }
                s.advance(period_s, t_ns);
                let gap = step_rad - s.pos_rad()[0];
                assert!(
                    gap >= -1e-12 && gap <= prev_gap + 1e-12,
                    "{period_s} s: gap {:.4}° after {:.4}° (overshoot or divergence) at cycle {k}",
                    gap.to_degrees(),
                    prev_gap.to_degrees()
                );
                prev_gap = gap;
            }
            assert!(
                prev_gap.to_degrees() < 0.01,
                "{period_s} s: {:.4}° left after 1 s",
                prev_gap.to_degrees()
            );
            // a ramp to 15°/s sampled by the cycle: the reference's rate keeps one sign
            let mut s = Shaper::new(params(), [0.0; 3]);
            let rate = 15f64.to_radians();
            let mut t_ns = MS;
            let mut flips = 0;
            let mut last_v = 0.0f64;
            for k in 1..(2.0 / period_s) as u64 {
                t_ns += period_ns;
                let t = k as f64 * period_s;
                // rate·t/0.5 up to 0.5 s, then rate: the pose its integral
                let (pos, vel) = if t < 0.5 {
                    (rate * t * t, rate * t / 0.5)
                } else {
                    (rate * (t - 0.25), rate)
                };
                s.offer(k, [pos, 0.0, 0.0], [vel, 0.0, 0.0], t_ns).unwrap();
                s.advance(period_s, t_ns);
                let v = s.vel_rad_s()[0];
                if v * last_v < 0.0 {
                    flips += 1;
                }
                last_v = v;
            }
            assert_eq!(
                flips, 0,
                "{period_s} s: the reference's rate changed sign {flips} times"
            );
        }
    }

    #[test]
    fn old_sequence_rejected() {
        let mut s = Shaper::new(params(), [0.0; 3]);
        s.offer(5, [0.0; 3], [0.0; 3], MS).unwrap();
        assert!(matches!(
            s.offer(5, [0.0; 3], [0.0; 3], 2 * MS),
            Err(SetpointReject::OldSequence { .. })
        ));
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
            s.offer(k, [a * ramp, 0.0, 0.0], [v * ramp, 0.0, 0.0], k * MS)
                .unwrap();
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
        s.offer(1, [2f64.to_radians() * 0.99, 0.0, 0.0], [0.0; 3], MS)
            .unwrap();
        let mut prev_v = 0.0;
        let mut max_pos: f64 = 0.0;
        for k in 1..2000u64 {
            // keep the stream fresh
            if k % 50 == 0 {
                s.offer(
                    1 + k,
                    [2f64.to_radians() * 0.99, 0.0, 0.0],
                    [0.0; 3],
                    k * MS,
                )
                .unwrap();
            }
            s.advance(0.001, k * MS);
            let v = s.vel_rad_s()[0];
            assert!(v.abs() <= p.max_rate_rad_s + 1e-12);
            assert!((v - prev_v).abs() <= p.max_accel_rad_s2 * 0.001 + 1e-12);
            prev_v = v;
            max_pos = max_pos.max(s.pos_rad()[0]);
        }
        assert!((s.pos_rad()[0] - 2f64.to_radians() * 0.99).abs() < 1e-6);
        assert!(
            max_pos <= 2f64.to_radians() * 0.99 * 1.02,
            "overshoot {}",
            max_pos.to_degrees()
        );
    }

    /// Stream `[rate·t, 0, 0]` from rest for `n` ms (seq 1..=n), then return the shaper.
    fn ramp(p: ShaperParams, rate_rad_s: f64, n: u64) -> Shaper {
        let mut s = Shaper::new(p, [0.0; 3]);
        for k in 1..=n {
            let t = k as f64 * 0.001;
            s.offer(
                k,
                [rate_rad_s * t, 0.0, 0.0],
                [rate_rad_s, 0.0, 0.0],
                k * MS,
            )
            .unwrap();
            s.advance(0.001, k * MS);
        }
        s
    }

    /// Issue 11, finding 5: after SIGKILL of the planner mid-motion at 25°/s the reference ran
    /// 8.75° past the last setpoint, then came back. Now: it keeps its extrapolation until the
    /// stream is stale, then decelerates at |v₀|/stop_s to rest, never reversing.
    #[test]
    fn a_lost_planner_decelerates_to_rest_without_reversing() {
        let p = params();
        let rate = 25f64.to_radians();
        let mut s = ramp(p, rate, 300);
        let last_setpoint = rate * 0.3;
        let mut prev = (s.pos_rad()[0], s.vel_rad_s()[0]);
        let mut stale_at = None;
        let mut rest_at = None;
        let mut v_at_stale = 0.0;
        for k in 301..3000u64 {
            let st = s.advance(0.001, k * MS);
            let (x, v) = (s.pos_rad()[0], s.vel_rad_s()[0]);
            if st.stale && stale_at.is_none() {
                stale_at = Some(k);
                v_at_stale = prev.1;
            }
            assert!(
                v >= 0.0 && x >= prev.0,
                "reversed at k={k}: {prev:?} -> ({x}, {v})"
            );
            assert!(
                (v - prev.1).abs() <= p.max_accel_rad_s2 * 0.001 + 1e-12,
                "acceleration step at k={k}"
            );
            if v == 0.0 && rest_at.is_none() {
                rest_at = Some(k);
            }
            prev = (x, v);
        }
        let stale_at = stale_at.expect("went stale");
        let rest_at = rest_at.expect("came to rest");
        assert_eq!(stale_at, 401, "stale after hold_s");
        // The stop takes stop_s and covers v₀·stop_s/2.
        let stop_ms = (rest_at - stale_at) as f64;
        assert!(
            (stop_ms - p.stop_s * 1000.0).abs() <= 2.0,
            "stop took {stop_ms} ms"
        );
        let travel = s.pos_rad()[0] - last_setpoint;
        let expected = rate * p.hold_s + v_at_stale * p.stop_s / 2.0;
        assert!(
            (travel - expected).abs() < 0.05f64.to_radians(),
            "travel {}° past the last setpoint, expected {}°",
            travel.to_degrees(),
            expected.to_degrees()
        );
        assert!(s.vel_rad_s()[0] == 0.0);
    }

    /// The stale stop is bounded by the acceleration limit too (a stop_s shorter than
    /// rate / acceleration), and a reversal is impossible on every axis.
    #[test]
    fn a_stale_stop_never_exceeds_the_acceleration_limit() {
        let p = ShaperParams {
            stop_s: 0.001,
            ..params()
        };
        let rate = 200f64.to_radians();
        let mut s = ramp(p, rate, 100);
        let mut prev_v = s.vel_rad_s()[0];
        for k in 101..1000u64 {
            s.advance(0.001, k * MS);
            let v = s.vel_rad_s()[0];
            assert!(
                (v - prev_v).abs() <= p.max_accel_rad_s2 * 0.001 + 1e-12,
                "acceleration step at k={k}"
            );
            assert!(v >= 0.0);
            prev_v = v;
        }
        assert_eq!(s.vel_rad_s()[0], 0.0);
    }

    /// Issue 11, finding 2: a stream valid sample by sample, at the rate limit into the edge
    /// (its rate still pointing outwards at the edge, and stopped there), made the reference stop
    /// at the edge within one cycle. Now it brakes ahead: v² ≤ 2·a·(distance to the edge) at every
    /// cycle, both edges, at most the acceleration limit, and it comes to rest inside the range.
    #[test]
    fn any_stream_brakes_ahead_of_the_range_edge_at_the_acceleration_limit() {
        let p = params();
        let dt = 0.001;
        for (sign, rate_at_edge) in [(1.0, true), (1.0, false), (-1.0, true), (-1.0, false)] {
            let mut s = Shaper::new(p, [0.0; 3]);
            let edge = if sign > 0.0 {
                p.rom_rad[0][1]
            } else {
                p.rom_rad[0][0]
            };
            let v_max = p.max_rate_rad_s;
            let mut prev_v = 0.0;
            let mut x_sp: f64 = 0.0;
            let mut v_sp: f64 = 0.0;
            for k in 1..2000u64 {
                // A valid stream: accelerate at the limit to the rate limit, run into the edge.
                if x_sp != edge {
                    v_sp = (v_sp + p.max_accel_rad_s2 * dt).min(v_max);
                    x_sp += sign * v_sp * dt;
                    if sign * (x_sp - edge) >= 0.0 {
                        x_sp = edge;
                    }
                }
                let rate = if x_sp == edge && !rate_at_edge {
                    0.0
                } else {
                    sign * v_sp
                };
                s.offer(k, [x_sp, 0.0, 0.0], [rate, 0.0, 0.0], k * MS)
                    .unwrap();
                s.advance(dt, k * MS);
                let (x, v) = (s.pos_rad()[0], s.vel_rad_s()[0]);
                let [lo, hi] = p.rom_rad[0];
                assert!(x >= lo && x <= hi, "left the range: {}°", x.to_degrees());
                for (towards, d) in [(v.max(0.0), hi - x), ((-v).max(0.0), x - lo)] {
                    assert!(
                        towards * towards <= 2.0 * p.max_accel_rad_s2 * d + 1e-12,
                        "k={k}: {:.1}°/s with {:.3}° to the edge (stop needs {:.3}°)",
                        towards.to_degrees(),
                        d.to_degrees(),
                        (towards * towards / (2.0 * p.max_accel_rad_s2)).to_degrees()
                    );
                }
                assert!(
                    (v - prev_v).abs() <= p.max_accel_rad_s2 * dt + 1e-12,
                    "acceleration step at k={k}"
                );
                prev_v = v;
            }
            assert!(s.vel_rad_s()[0].abs() < 1e-6);
            assert!(
                (s.pos_rad()[0] - edge).abs() < 0.01f64.to_radians(),
                "rests at {}°",
                s.pos_rad()[0].to_degrees()
            );
        }
    }

    /// Issue 11, finding 6: after 0.6 s of silence one 25° step was accepted. The jump allowance
    /// of a live stream is rate × Δt + tolerance with Δt ≤ hold_s; after a longer pause the stream
    /// is stale and a new one must start within the tolerance of the reference.
    #[test]
    fn the_jump_allowance_does_not_grow_with_the_pause() {
        let p = params();
        let tol_deg = p.jump_tolerance_rad.to_degrees();
        let mut s = Shaper::new(p, [0.0; 3]);
        s.offer(1, [0.0; 3], [0.0; 3], MS).unwrap();
        for k in 1..=600u64 {
            s.advance(0.001, k * MS);
        }
        let step = [25f64.to_radians(), 0.0, 0.0];
        assert!(
            matches!(s.offer(2, step, [0.0; 3], 601 * MS), Err(SetpointReject::Jump { axis: 0, allowed_deg, .. }) if (allowed_deg - tol_deg).abs() < 1e-9)
        );
        // Within the tolerance of the reference: a new stream.
        let near = [(tol_deg * 0.9).to_radians(), 0.0, 0.0];
        s.offer(2, near, [0.0; 3], 601 * MS).unwrap();
        // A live stream: 50 ms after the last setpoint, rate × 50 ms + tolerance.
        let allowed = p.max_rate_rad_s * 0.05 + p.jump_tolerance_rad;
        let far = [near[0] + allowed * 1.01, 0.0, 0.0];
        assert!(matches!(
            s.offer(3, far, [0.0; 3], 651 * MS),
            Err(SetpointReject::Jump { .. })
        ));
        s.offer(3, [near[0] + allowed * 0.99, 0.0, 0.0], [0.0; 3], 651 * MS)
            .unwrap();
    }

    /// Issue 11, finding 10: a setpoint with sequence 2⁶⁴−1 locked the stream out until
    /// disable/enable. Now it blocks only its own stream: once that is stale, a new stream
    /// starts at any sequence.
    #[test]
    fn a_sequence_of_u64_max_blocks_only_its_own_stream() {
        let p = params();
        let mut s = Shaper::new(p, [0.0; 3]);
        s.offer(u64::MAX, [0.0; 3], [0.0; 3], MS).unwrap();
        let hold_ms = (p.hold_s * 1000.0) as u64;
        for k in 2..=(1 + hold_ms) {
            assert!(matches!(
                s.offer(1, [0.0; 3], [0.0; 3], k * MS),
                Err(SetpointReject::OldSequence { .. })
            ));
            s.advance(0.001, k * MS);
        }
        let k = 2 + hold_ms;
        s.advance(0.001, k * MS);
        s.offer(1, [0.0; 3], [0.0; 3], k * MS).unwrap();
        s.offer(2, [0.0; 3], [0.0; 3], (k + 1) * MS).unwrap();
    }

    /// A planner restarted mid-stream numbers from 1 again: refused while the old stream is
    /// live (a replay of old samples is refused the same way), accepted as a new stream, from
    /// where the reference is, once the old one is stale; the reference never reverses.
    #[test]
    fn a_restarted_planner_is_a_new_stream_after_the_hold() {
        let p = params();
        let rate = 20f64.to_radians();
        let mut s = ramp(p, rate, 500);
        // The old planner's samples replayed, and the new planner from 1: refused while live.
        assert!(matches!(
            s.offer(400, [rate * 0.4, 0.0, 0.0], [rate, 0.0, 0.0], 501 * MS),
            Err(SetpointReject::OldSequence { .. })
        ));
        assert!(matches!(
            s.offer(1, [rate * 0.5, 0.0, 0.0], [0.0; 3], 501 * MS),
            Err(SetpointReject::OldSequence { .. })
        ));
        let mut k = 501;
        while s.stream_live(k * MS) {
            s.advance(0.001, k * MS);
            k += 1;
        }
        // The old stream's stop is under way; the new planner waits for the reference to rest
        // (docs/SETPOINT_API.md §7) and starts from it (Telemetry.pose_ref_rad).
        assert!(s.vel_rad_s()[0] > 0.0);
        while s.vel_rad_s()[0] != 0.0 {
            assert!(s.vel_rad_s()[0] > 0.0, "reversed");
            s.advance(0.001, k * MS);
            k += 1;
        }
        let here = s.pos_rad();
        for j in 0..1000 {
            s.offer(1 + j, here, [0.0; 3], (k + j) * MS).unwrap();
            s.advance(0.001, (k + j) * MS);
        }
        assert_eq!(s.pos_rad(), here);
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
            s.offer(k, [a, 0.0, 0.0], [p.max_rate_rad_s, 0.0, 0.0], k * MS)
                .unwrap();
            s.advance(0.001, k * MS);
            k += 1;
        }
        for j in 0..500 {
            s.advance(0.001, (k + j) * MS);
            assert!(s.pos_rad()[0] <= hi);
        }
    }
}
