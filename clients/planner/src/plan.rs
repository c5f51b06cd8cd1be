//! A session laid out in time for the configured legs: approach → exercises (with automatic
//! transitions, dwells and repetitions) → return to neutral; sampled as one pose per leg.
//!
//! Every segment starts and ends at rest and the next one starts where the previous ended, so
//! the whole plan is continuous in position and rate ([`Plan::sample`]). [`StopRamp`] brings a
//! running plan to rest smoothly along its own (already checked) path.

use hiprehab::kinematics::Leg;
use hiprehab::trajectory::min_jerk;
use hiprehab_shm::{LEG_LEFT, LEG_RIGHT, MAX_LEGS};

use crate::motion::{Hold, MinJerkMove, Motion, PoseSample};
use crate::session::{LegFrame, Session};

/// Poses closer than this (rad, every axis) count as the same: no transition move is inserted.
pub const SAME_POSE_RAD: f64 = 1e-9;
/// Peak acceleration of automatic moves = this × their peak rate (1/s): 30°/s → 120°/s².
pub const TRANSITION_ACCEL_PER_S: f64 = 4.0;

/// Shared-memory leg index of a leg ([`LEG_RIGHT`] / [`LEG_LEFT`]).
pub fn leg_index(leg: Leg) -> usize {
    match leg {
        Leg::Right => LEG_RIGHT as usize,
        Leg::Left => LEG_LEFT as usize,
    }
}

/// `right` / `left`.
pub fn leg_name(leg: Leg) -> &'static str {
    match leg {
        Leg::Right => "right",
        Leg::Left => "left",
    }
}

/// What a segment is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentKind {
    /// Min-jerk move from the robot's current pose to the first exercise's start pose.
    Approach,
    /// Min-jerk move between exercises whose end and start poses differ.
    Transition,
    /// An exercise repetition.
    Exercise,
    /// Hold after an exercise repetition.
    Dwell,
    /// Final min-jerk move to the neutral pose.
    Return,
}

#[derive(Debug, Clone, PartialEq)]
enum Content {
    /// In exercise coordinates; the left leg gets it through the session's [`LegFrame`].
    Shared(Motion),
    /// One motion per leg index, in that leg's own pose coordinates (approach).
    PerLeg([Option<Motion>; MAX_LEGS]),
}

/// One piece of the plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Human label, e.g. `flexion (2/3)` or `approach`.
    pub label: String,
    /// Role.
    pub kind: SegmentKind,
    /// Index of the exercise in the session (exercise, dwell, transition into it).
    pub exercise: Option<usize>,
    /// Start time in the plan, s.
    pub start_s: f64,
    /// Duration, s.
    pub duration_s: f64,
    content: Content,
}

/// Poses of both leg slots (index [`LEG_RIGHT`], [`LEG_LEFT`]); only configured legs are
/// meaningful, the others are at rest at zero.
pub type LegSamples = [PoseSample; MAX_LEGS];

/// A whole session in time.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    legs: Vec<Leg>,
    left_frame: LegFrame,
    segments: Vec<Segment>,
    duration_s: f64,
}

fn same_pose(a: [f64; 3], b: [f64; 3]) -> bool {
    (0..3).all(|k| (a[k] - b[k]).abs() <= SAME_POSE_RAD)
}

impl Plan {
    /// Lay out `session` for `legs`. `current_rad` (per leg index, that leg's own coordinates):
    /// the robot's pose now; `Some` prepends an approach move to the first exercise's start pose,
    /// `None` starts directly at it (`--no-approach`; the caller verifies the robot is there).
    pub fn build(session: &Session, legs: &[Leg], current_rad: Option<[[f64; 3]; MAX_LEGS]>) -> Plan {
        assert!(!legs.is_empty(), "a plan needs at least one leg");
        let o = &session.options;
        let rate = o.transition_rate_deg_s.to_radians();
        let accel = rate * TRANSITION_ACCEL_PER_S;
        let auto_move = |from: [f64; 3], to: [f64; 3]| MinJerkMove::within(from, to, rate, accel, o.transition_min_s);
        let mut plan = Plan { legs: legs.to_vec(), left_frame: o.left_leg, segments: Vec::new(), duration_s: 0.0 };

        let first = session.exercises.iter().find_map(|e| e.start_pose_rad()).unwrap_or([0.0; 3]);
        let mut cursor = first;
        let n_ex = session.exercises.len();
        for round in 0..o.repeat {
            for (i, ex) in session.exercises.iter().enumerate() {
                for rep in 0..ex.repeat {
                    let motion = ex.motion(cursor);
                    let start = motion.start_pose_rad();
                    if !same_pose(cursor, start) {
                        let m = auto_move(cursor, start);
                        plan.push(format!("transition to {}", ex.name), SegmentKind::Transition, Some(i), Content::Shared(Motion::Move(m)));
                    }
                    let mut label = ex.name.clone();
                    if ex.repeat > 1 {
                        label.push_str(&format!(" ({}/{})", rep + 1, ex.repeat));
                    }
                    if o.repeat > 1 {
                        label.push_str(&format!(" [round {}/{}]", round + 1, o.repeat));
                    }
                    if n_ex > 1 {
                        label = format!("{}/{n_ex} {label}", i + 1);
                    }
                    cursor = motion.end_pose_rad();
                    plan.push(label, SegmentKind::Exercise, Some(i), Content::Shared(motion));
                    if ex.dwell_s > 0.0 {
                        let hold = Motion::Hold(Hold { pose_rad: cursor, duration_s: ex.dwell_s });
                        plan.push(format!("dwell after {}", ex.name), SegmentKind::Dwell, Some(i), Content::Shared(hold));
                    }
                }
            }
        }
        if o.return_to_neutral && !same_pose(cursor, [0.0; 3]) {
            plan.push("return to neutral".into(), SegmentKind::Return, None, Content::Shared(Motion::Move(auto_move(cursor, [0.0; 3]))));
        }

        if let Some(current) = current_rad {
            let target = plan.map_to_legs(&PoseSample::at_rest(first));
            let mut moves: [Option<MinJerkMove>; MAX_LEGS] = [None, None];
            let mut duration_s: f64 = 0.0;
            let mut needed = false;
            for &leg in legs {
                let li = leg_index(leg);
                let m = auto_move(current[li], target[li].pos_rad);
                needed |= !same_pose(current[li], target[li].pos_rad);
                duration_s = duration_s.max(m.duration_s);
                moves[li] = Some(m);
            }
            if needed {
                // One duration for every leg, so the legs stay synchronised.
                let per_leg = moves.map(|m| m.map(|m| Motion::Move(MinJerkMove { duration_s, ..m })));
                let approach = Segment { label: "approach".into(), kind: SegmentKind::Approach, exercise: None, start_s: 0.0, duration_s, content: Content::PerLeg(per_leg) };
                for s in &mut plan.segments {
                    s.start_s += duration_s;
                }
                plan.segments.insert(0, approach);
                plan.duration_s += duration_s;
            }
        }
        plan
    }

    fn push(&mut self, label: String, kind: SegmentKind, exercise: Option<usize>, content: Content) {
        let duration_s = match &content {
            Content::Shared(m) => m.duration_s(),
            Content::PerLeg(ms) => ms.iter().flatten().map(Motion::duration_s).fold(0.0, f64::max),
        };
        self.segments.push(Segment { label, kind, exercise, start_s: self.duration_s, duration_s, content });
        self.duration_s += duration_s;
    }

    fn map_to_legs(&self, s: &PoseSample) -> LegSamples {
        let mut out = [PoseSample::default(); MAX_LEGS];
        for &leg in &self.legs {
            let li = leg_index(leg);
            out[li] = if leg == Leg::Left && self.left_frame == LegFrame::Mirror { s.mirrored() } else { *s };
        }
        out
    }

    /// The configured legs.
    pub fn legs(&self) -> &[Leg] {
        &self.legs
    }

    /// `leg_mask` of the setpoints (bit `1 << leg index` per configured leg).
    pub fn leg_mask(&self) -> u8 {
        self.legs.iter().fold(0u8, |m, &l| m | 1 << leg_index(l))
    }

    /// The segments in time order.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// Index of the segment running at `t_s` (the last one after the end).
    pub fn segment_index_at(&self, t_s: f64) -> usize {
        self.segments.partition_point(|s| s.start_s <= t_s).saturating_sub(1).min(self.segments.len().saturating_sub(1))
    }

    /// Poses of every configured leg at `t_s` (clamped to the plan: at rest at the ends).
    pub fn sample(&self, t_s: f64) -> LegSamples {
        if self.segments.is_empty() {
            return [PoseSample::default(); MAX_LEGS];
        }
        let seg = &self.segments[self.segment_index_at(t_s)];
        let local = (t_s - seg.start_s).clamp(0.0, seg.duration_s);
        match &seg.content {
            Content::Shared(m) => self.map_to_legs(&m.sample(local)),
            Content::PerLeg(ms) => {
                let mut out = [PoseSample::default(); MAX_LEGS];
                for (li, m) in ms.iter().enumerate() {
                    if let Some(m) = m {
                        out[li] = m.sample(local);
                    }
                }
                out
            }
        }
    }
}

/// A minimum-jerk stop along the plan's own path: the plan's clock is slowed from full speed to
/// a standstill over `duration_s`, ṡ(τ) = 1 − s_mj(τ/T), so the poses are the plan's (already
/// checked against the range of motion and the kinematics), the rates only shrink, and position,
/// rate and acceleration stay continuous. The robot comes to rest T/2 of plan time after the
/// stop began.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopRamp {
    /// Plan time when the stop began, s.
    pub from_s: f64,
    /// Duration of the stop, s.
    pub duration_s: f64,
}

/// Stop durations tried by [`StopRamp::choose`], s (the first whose accelerations fit wins).
pub const STOP_DURATIONS_S: [f64; 6] = [0.5, 0.75, 1.0, 1.5, 2.0, 3.0];

impl StopRamp {
    /// Plan time s(τ), ds/dτ and d²s/dτ² at `tau_s` after the stop began.
    pub fn warp(&self, tau_s: f64) -> (f64, f64, f64) {
        let t = self.duration_s;
        let x = (tau_s / t).clamp(0.0, 1.0);
        // ∫ s_mj = T·(2.5x⁴ − 3x⁵ + x⁶); past the end the clock stands still.
        let integral = t * x.powi(4) * (2.5 - 3.0 * x + x * x);
        let (s, ds, _) = min_jerk(x);
        (self.from_s + x * t - integral, 1.0 - s, -ds / t)
    }

    /// True once the robot is at rest.
    pub fn done(&self, tau_s: f64) -> bool {
        tau_s >= self.duration_s
    }

    /// Poses `tau_s` after the stop began: the plan at s(τ), rate × ṡ, acceleration × ṡ² + rate × s̈.
    pub fn sample(&self, plan: &Plan, tau_s: f64) -> LegSamples {
        let (s, sd, sdd) = self.warp(tau_s);
        let mut out = plan.sample(s);
        for p in &mut out {
            for k in 0..3 {
                p.acc_rad_s2[k] = p.acc_rad_s2[k] * sd * sd + p.vel_rad_s[k] * sdd;
                p.vel_rad_s[k] *= sd;
            }
        }
        out
    }

    /// The shortest stop of [`STOP_DURATIONS_S`] starting at plan time `from_s` whose
    /// acceleration stays within `max_accel_rad_s2` on every axis of every leg (sampled every
    /// 0.5 ms); the longest one if none does (its rates are still within the plan's).
    pub fn choose(plan: &Plan, from_s: f64, max_accel_rad_s2: f64) -> StopRamp {
        for &duration_s in &STOP_DURATIONS_S {
            let r = StopRamp { from_s, duration_s };
            let n = (duration_s / 0.0005).ceil() as usize;
            let fits = (0..=n).all(|i| {
                let smp = r.sample(plan, duration_s * i as f64 / n as f64);
                plan.legs().iter().all(|&l| smp[leg_index(l)].acc_rad_s2.iter().all(|a| a.abs() <= max_accel_rad_s2))
            });
            if fits {
                return r;
            }
        }
        StopRamp { from_s, duration_s: *STOP_DURATIONS_S.last().expect("non-empty") }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::Session;
    use std::path::Path;

    fn session(text: &str) -> Session {
        Session::from_toml_str(text, "t.toml", Path::new(".")).unwrap()
    }

    const TWO: &str = r#"
[session]
transition_rate_deg_s = 40
[[exercise]]
name = "flex"
kind = "sine"
axis = "x"
amplitude_deg = 20
frequency_hz = 1
cycles = 2
center_deg = [5, 0, 0]
dwell_s = 0.5
repeat = 2
[[exercise]]
name = "abd"
kind = "sine"
axis = "y"
amplitude_deg = 10
frequency_hz = 0.5
cycles = 1
center_deg = [0, -5, 0]
"#;

    fn assert_continuous(plan: &Plan) {
        for s in plan.segments().iter().skip(1) {
            let (a, b) = (plan.sample(s.start_s - 1e-9), plan.sample(s.start_s + 1e-9));
            for &leg in plan.legs() {
                let li = leg_index(leg);
                for k in 0..3 {
                    assert!((a[li].pos_rad[k] - b[li].pos_rad[k]).abs() < 1e-7, "{}: position seam {a:?} {b:?}", s.label);
                    assert!((a[li].vel_rad_s[k] - b[li].vel_rad_s[k]).abs() < 1e-5, "{}: rate seam", s.label);
                }
            }
        }
    }

    #[test]
    fn layout_has_approach_transitions_dwells_and_return() {
        let s = session(TWO);
        let current = [[0.2, 0.1, -0.1], [0.0; 3]];
        let plan = Plan::build(&s, &[Leg::Right], Some(current));
        let kinds: Vec<SegmentKind> = plan.segments().iter().map(|s| s.kind).collect();
        use SegmentKind::*;
        assert_eq!(kinds, vec![Approach, Exercise, Dwell, Exercise, Dwell, Transition, Exercise, Return]);
        let labels: Vec<&str> = plan.segments().iter().map(|s| s.label.as_str()).collect();
        assert_eq!(labels[1], "1/2 flex (1/2)");
        assert_eq!(labels[5], "transition to abd");
        // Starts exactly at the robot's pose, at rest; ends at neutral, at rest.
        let start = plan.sample(0.0)[0];
        assert_eq!(start, PoseSample::at_rest(current[0]));
        let end = plan.sample(plan.duration_s())[0];
        assert!(end.pos_rad.iter().all(|p| p.abs() < 1e-12) && end.vel_rad_s.iter().all(|v| v.abs() < 1e-12));
        // The approach ends at the first exercise's centre.
        let a = &plan.segments()[0];
        let at = plan.sample(a.duration_s)[0].pos_rad;
        assert!((at[0] - 5f64.to_radians()).abs() < 1e-12 && at[1].abs() < 1e-12);
        // Durations add up.
        let sum: f64 = plan.segments().iter().map(|s| s.duration_s).sum();
        assert!((sum - plan.duration_s()).abs() < 1e-9);
        assert_continuous(&plan);
    }

    #[test]
    fn no_approach_starts_at_the_first_exercise() {
        let plan = Plan::build(&session(TWO), &[Leg::Right], None);
        assert_eq!(plan.segments()[0].kind, SegmentKind::Exercise);
        assert!((plan.sample(0.0)[0].pos_rad[0] - 5f64.to_radians()).abs() < 1e-12);
        // Already at the start pose: no approach either.
        let p2 = Plan::build(&session(TWO), &[Leg::Right], Some([[5f64.to_radians(), 0.0, 0.0], [0.0; 3]]));
        assert_eq!(p2.segments()[0].kind, SegmentKind::Exercise);
    }

    #[test]
    fn both_legs_mirror_and_approach_in_sync() {
        let s = session(TWO);
        let current = [[0.1, 0.0, 0.0], [-0.2, 0.05, 0.0]];
        let plan = Plan::build(&s, &[Leg::Right, Leg::Left], Some(current));
        assert_eq!(plan.leg_mask(), 0x03);
        let a = &plan.segments()[0];
        assert_eq!(a.kind, SegmentKind::Approach);
        let mid = plan.sample(a.duration_s * 0.5);
        assert!(mid[0].vel_rad_s[0].abs() > 0.0 && mid[1].vel_rad_s[0].abs() > 0.0);
        let end = plan.sample(a.duration_s);
        assert!(end.iter().all(|p| p.vel_rad_s.iter().all(|v| v.abs() < 1e-12)));
        // In the abduction exercise the left leg mirrors β.
        let abd = plan.segments().iter().find(|s| s.label.ends_with("abd")).unwrap();
        let t = abd.start_s + 1.3;
        let smp = plan.sample(t);
        assert!(smp[0].pos_rad[1].abs() > 1e-3);
        assert_eq!(smp[1].pos_rad[1], -smp[0].pos_rad[1]);
        assert_eq!(smp[1].pos_rad[0], smp[0].pos_rad[0]);
        assert_continuous(&plan);
        let mut same = s.clone();
        same.options.left_leg = LegFrame::Same;
        let p = Plan::build(&same, &[Leg::Right, Leg::Left], None);
        let smp = p.sample(abd.start_s - a.duration_s + 1.3);
        assert_eq!(smp[1], smp[0]);
    }

    #[test]
    fn stop_ramp_comes_to_rest_smoothly_on_the_path() {
        let s = session("[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 1\ncycles = 5\n");
        let plan = Plan::build(&s, &[Leg::Right], None);
        let t_sig = 2.37; // mid-motion, full amplitude
        let r = StopRamp::choose(&plan, t_sig, 2500f64.to_radians());
        let s0 = r.sample(&plan, 0.0)[0];
        let p0 = plan.sample(t_sig)[0];
        assert!((s0.pos_rad[0] - p0.pos_rad[0]).abs() < 1e-12 && (s0.vel_rad_s[0] - p0.vel_rad_s[0]).abs() < 1e-12);
        let end = r.sample(&plan, r.duration_s)[0];
        assert!(end.vel_rad_s[0].abs() < 1e-12 && end.acc_rad_s2[0].abs() < 1e-9);
        assert!((r.warp(r.duration_s).0 - (t_sig + r.duration_s / 2.0)).abs() < 1e-12);
        // Rates never grow; every pose is one of the plan's; the warp's derivatives are right.
        let h = 1e-6;
        for i in 1..1000 {
            let tau = r.duration_s * i as f64 / 1000.0;
            let (sa, sda, _) = r.warp(tau - h);
            let (s, sd, sdd) = r.warp(tau);
            let (sb, sdb, _) = r.warp(tau + h);
            assert!(((sb - sa) / (2.0 * h) - sd).abs() < 1e-6);
            assert!(((sdb - sda) / (2.0 * h) - sdd).abs() < 1e-4);
            let smp = r.sample(&plan, tau)[0];
            assert!(smp.vel_rad_s[0].abs() <= plan.sample(s)[0].vel_rad_s[0].abs() + 1e-12);
            assert_eq!(smp.pos_rad, plan.sample(s)[0].pos_rad);
        }
        // A stop near the end never runs past it.
        let r = StopRamp::choose(&plan, plan.duration_s() - 0.01, 2500f64.to_radians());
        let end = r.sample(&plan, r.duration_s)[0];
        assert!(end.vel_rad_s[0] == 0.0 && end.pos_rad[0].abs() < 1e-12);
    }
}
