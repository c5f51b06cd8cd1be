//! A session laid out in time for the configured legs: approach → exercises (with automatic
//! transitions, dwells and repetitions) → return to neutral; sampled as one pose per leg.
//!
//! Every segment starts and ends at rest and the next one starts where the previous ended, so
//! the whole plan is continuous in position and rate ([`Plan::sample`]). [`StopRamp`] brings a
//! running plan to rest smoothly along its own (already checked) path; [`Plan::reentry`] brings
//! the robot back onto a plan after a stall (docs/SETPOINT_API.md §7): a min-jerk re-approach
//! from where the daemon's reference came to rest to the pose where the plan's clock paused,
//! then the plan's clock ramps up from standstill ([`StartRamp`], the mirror of [`StopRamp`]).

use std::sync::Arc;

use hiprehab_core::kinematics::Leg;
use hiprehab_core::trajectory::min_jerk;
use hiprehab_shm::MAX_LEGS;

use crate::motion::{Hold, MinJerkMove, Motion, PoseSample};
use crate::session::{LegFrame, Session};

/// Poses closer than this (rad, every axis) count as the same: no transition move is inserted.
pub const SAME_POSE_RAD: f64 = 1e-9;
/// Peak acceleration of automatic moves = this × their peak rate (1/s): 30°/s → 120°/s².
pub const TRANSITION_ACCEL_PER_S: f64 = 4.0;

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
    /// After a stall: min-jerk move from where the daemon's reference came to rest back to the
    /// pose where the plan's clock paused ([`Plan::reentry`]).
    Reapproach,
    /// After a re-approach: the plan's clock ramps from standstill to full speed ([`StartRamp`]).
    Resume,
}

#[derive(Debug, Clone, PartialEq)]
enum Content {
    /// In exercise coordinates; the left leg gets it through the session's [`LegFrame`].
    Shared(Motion),
    /// One motion per leg index, in that leg's own pose coordinates (approach, re-approach).
    PerLeg([Option<Motion>; MAX_LEGS]),
    /// `base` under a clock that ramps up from standstill (the start of a re-entry).
    Resume { base: Arc<Plan>, ramp: StartRamp },
    /// `base` from its time `from_s` on (the rest of a plan after a re-entry).
    Tail { base: Arc<Plan>, from_s: f64 },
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

/// Poses of both leg slots (index [`hiprehab_shm::LEG_RIGHT`], [`hiprehab_shm::LEG_LEFT`]); only configured legs are
/// meaningful, the others are at rest at zero.
pub type LegSamples = [PoseSample; MAX_LEGS];

/// A whole session in time.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    legs: Vec<Leg>,
    left_frame: LegFrame,
    segments: Vec<Segment>,
    duration_s: f64,
    /// Peak rate, peak acceleration and shortest duration of automatic moves (rad/s, rad/s², s):
    /// the session's `transition_rate_deg_s`, × [`TRANSITION_ACCEL_PER_S`], `transition_min_s`.
    auto_move: (f64, f64, f64),
}

fn same_pose(a: [f64; 3], b: [f64; 3]) -> bool {
    (0..3).all(|k| (a[k] - b[k]).abs() <= SAME_POSE_RAD)
}

impl Plan {
    /// Lay out `session` for `legs`. `current_rad` (per leg index, that leg's own coordinates):
    /// the robot's pose now; `Some` prepends an approach move to the first exercise's start pose,
    /// `None` starts directly at it (`--no-approach`; the caller verifies the robot is there).
    pub fn build(
        session: &Session,
        legs: &[Leg],
        current_rad: Option<[[f64; 3]; MAX_LEGS]>,
    ) -> Plan {
        assert!(!legs.is_empty(), "a plan needs at least one leg");
        let o = &session.options;
        let rate = o.transition_rate_deg_s.to_radians();
        let accel = rate * TRANSITION_ACCEL_PER_S;
        let auto_move = |from: [f64; 3], to: [f64; 3]| {
            MinJerkMove::within(from, to, rate, accel, o.transition_min_s)
        };
        let mut plan = Plan {
            legs: legs.to_vec(),
            left_frame: o.left_leg,
            segments: Vec::new(),
            duration_s: 0.0,
            auto_move: (rate, accel, o.transition_min_s),
        };

        let first = session
            .exercises
            .iter()
            .find_map(|e| e.start_pose_rad())
            .unwrap_or([0.0; 3]);
        let mut cursor = first;
        let n_ex = session.exercises.len();
        for round in 0..o.repeat {
            for (i, ex) in session.exercises.iter().enumerate() {
                for rep in 0..ex.repeat {
                    let motion = ex.motion(cursor);
                    let start = motion.start_pose_rad();
                    if !same_pose(cursor, start) {
                        let m = auto_move(cursor, start);
                        plan.push(
                            format!("transition to {}", ex.name),
                            SegmentKind::Transition,
                            Some(i),
                            Content::Shared(Motion::Move(m)),
                        );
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
                    plan.push(
                        label,
                        SegmentKind::Exercise,
                        Some(i),
                        Content::Shared(motion),
                    );
                    if ex.dwell_s > 0.0 {
                        let hold = Motion::Hold(Hold {
                            pose_rad: cursor,
                            duration_s: ex.dwell_s,
                        });
                        plan.push(
                            format!("dwell after {}", ex.name),
                            SegmentKind::Dwell,
                            Some(i),
                            Content::Shared(hold),
                        );
                    }
                }
            }
        }
        if o.return_to_neutral && !same_pose(cursor, [0.0; 3]) {
            plan.push(
                "return to neutral".into(),
                SegmentKind::Return,
                None,
                Content::Shared(Motion::Move(auto_move(cursor, [0.0; 3]))),
            );
        }

        if let Some(current) = current_rad {
            let target = plan
                .map_to_legs(&PoseSample::at_rest(first))
                .map(|p| p.pos_rad);
            if let Some(approach) =
                plan.synchronised_move("approach".into(), SegmentKind::Approach, current, target)
            {
                let duration_s = approach.duration_s;
                for s in &mut plan.segments {
                    s.start_s += duration_s;
                }
                plan.segments.insert(0, approach);
                plan.duration_s += duration_s;
            }
        }
        plan
    }

    /// A min-jerk move of every configured leg from `from_rad` to `to_rad` (per leg index), one
    /// duration for all legs so they stay synchronised (the slowest leg's within the automatic
    /// moves' rate and acceleration), starting at plan time 0; `None` when every leg is there.
    fn synchronised_move(
        &self,
        label: String,
        kind: SegmentKind,
        from_rad: [[f64; 3]; MAX_LEGS],
        to_rad: [[f64; 3]; MAX_LEGS],
    ) -> Option<Segment> {
        let (rate, accel, min_s) = self.auto_move;
        let mut moves: [Option<MinJerkMove>; MAX_LEGS] = [None, None];
        let mut duration_s: f64 = 0.0;
        let mut needed = false;
        for &leg in &self.legs {
            let li = leg.index();
            let m = MinJerkMove::within(from_rad[li], to_rad[li], rate, accel, min_s);
            needed |= !same_pose(from_rad[li], to_rad[li]);
            duration_s = duration_s.max(m.duration_s);
            moves[li] = Some(m);
        }
        let per_leg = moves.map(|m| m.map(|m| Motion::Move(MinJerkMove { duration_s, ..m })));
        needed.then(|| Segment {
            label,
            kind,
            exercise: None,
            start_s: 0.0,
            duration_s,
            content: Content::PerLeg(per_leg),
        })
    }

    /// Back onto this plan after a stall (docs/SETPOINT_API.md §7). The plan's clock paused at
    /// `at_s` (the last setpoint published before the stream went stale: the motion the stall
    /// took is not skipped); `current_rad` (per leg index) is where the daemon's reference came to
    /// rest. The re-entry plan is: a synchronised min-jerk **re-approach** from `current_rad` to
    /// the plan's pose at `at_s` (the automatic moves' rate and acceleration, like the approach),
    /// then the plan from `at_s` with its clock ramped up from standstill by the shortest
    /// [`StartRamp`] within `max_accel_rad_s2`, then the rest of the plan unchanged. Position,
    /// rate and acceleration are continuous throughout; its first pose is `current_rad`, at rest.
    pub fn reentry(
        self: &Arc<Self>,
        at_s: f64,
        current_rad: [[f64; 3]; MAX_LEGS],
        max_accel_rad_s2: f64,
    ) -> Reentry {
        let at_s = at_s.clamp(0.0, self.duration_s);
        let target = self.sample(at_s).map(|p| p.pos_rad);
        let ramp = StartRamp::choose(self, at_s, max_accel_rad_s2);
        let mut plan = Plan {
            legs: self.legs.clone(),
            left_frame: self.left_frame,
            segments: Vec::new(),
            duration_s: 0.0,
            auto_move: self.auto_move,
        };
        let label_at = |t: f64| {
            self.segments
                .get(self.segment_index_at(t))
                .map(|s| s.label.clone())
                .unwrap_or_default()
        };
        if let Some(m) = plan.synchronised_move(
            format!("re-approach to {}", label_at(at_s)),
            SegmentKind::Reapproach,
            current_rad,
            target,
        ) {
            plan.duration_s = m.duration_s;
            plan.segments.push(m);
        }
        let seg = &self.segments[self.segment_index_at(at_s)];
        plan.push(
            format!("resume {}", seg.label),
            SegmentKind::Resume,
            seg.exercise,
            Content::Resume {
                base: Arc::clone(self),
                ramp,
            },
        );
        // The rest of the plan, segment by segment (labels and kinds kept); a base that is itself
        // a re-entry is looked through, so re-entries never nest deeper than one level.
        let resume_at_s = ramp.warp(ramp.duration_s).0;
        for s in &self.segments {
            let end_s = s.start_s + s.duration_s;
            if end_s <= resume_at_s {
                continue;
            }
            let from_local = (resume_at_s - s.start_s).max(0.0);
            let content = match &s.content {
                Content::Tail { base, from_s } => Content::Tail {
                    base: Arc::clone(base),
                    from_s: from_s + from_local,
                },
                _ => Content::Tail {
                    base: Arc::clone(self),
                    from_s: s.start_s + from_local,
                },
            };
            plan.segments.push(Segment {
                label: s.label.clone(),
                kind: s.kind,
                exercise: s.exercise,
                start_s: plan.duration_s,
                duration_s: end_s - s.start_s - from_local,
                content,
            });
            plan.duration_s += end_s - s.start_s - from_local;
        }
        let checked_until_s = plan
            .segments
            .iter()
            .find(|s| s.kind == SegmentKind::Resume)
            .map(|s| s.start_s + s.duration_s)
            .unwrap_or(plan.duration_s);
        Reentry {
            plan,
            paused_at_s: at_s,
            new_motion_s: checked_until_s,
        }
    }

    fn push(
        &mut self,
        label: String,
        kind: SegmentKind,
        exercise: Option<usize>,
        content: Content,
    ) {
        let duration_s = match &content {
            Content::Shared(m) => m.duration_s(),
            Content::PerLeg(ms) => ms
                .iter()
                .flatten()
                .map(Motion::duration_s)
                .fold(0.0, f64::max),
            Content::Resume { ramp, .. } => ramp.duration_s,
            Content::Tail { base, from_s } => base.duration_s - from_s,
        };
        self.segments.push(Segment {
            label,
            kind,
            exercise,
            start_s: self.duration_s,
            duration_s,
            content,
        });
        self.duration_s += duration_s;
    }

    fn map_to_legs(&self, s: &PoseSample) -> LegSamples {
        let mut out = [PoseSample::default(); MAX_LEGS];
        for &leg in &self.legs {
            let li = leg.index();
            out[li] = if leg == Leg::Left && self.left_frame == LegFrame::Mirror {
                s.mirrored()
            } else {
                *s
            };
        }
        out
    }

    /// The configured legs.
    pub fn legs(&self) -> &[Leg] {
        &self.legs
    }

    /// `leg_mask` of the setpoints (bit `1 << leg index` per configured leg).
    pub fn leg_mask(&self) -> u8 {
        Leg::mask_of(&self.legs)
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
        self.segments
            .partition_point(|s| s.start_s <= t_s)
            .saturating_sub(1)
            .min(self.segments.len().saturating_sub(1))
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
            Content::Resume { base, ramp } => warped(base, ramp.warp(local)),
            Content::Tail { base, from_s } => base.sample(from_s + local),
        }
    }
}

/// A re-entry after a stall ([`Plan::reentry`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Reentry {
    /// Re-approach, resume ramp, the rest of the plan: stream it from time 0 as a new stream.
    pub plan: Plan,
    /// Plan time of the original plan where its clock paused, s.
    pub paused_at_s: f64,
    /// The new motion (re-approach and resume ramp) ends here; the rest was checked with the
    /// original plan, s.
    pub new_motion_s: f64,
}

/// The plan at clock `s` moving at `sd` (and `sdd`): poses of the plan at `s`, rate × ṡ,
/// acceleration × ṡ² + rate × s̈ (the chain rule of a time warp).
fn warped(plan: &Plan, (s, sd, sdd): (f64, f64, f64)) -> LegSamples {
    let mut out = plan.sample(s);
    for p in &mut out {
        for k in 0..3 {
            p.acc_rad_s2[k] = p.acc_rad_s2[k] * sd * sd + p.vel_rad_s[k] * sdd;
            p.vel_rad_s[k] *= sd;
        }
    }
    out
}

/// The shortest of [`STOP_DURATIONS_S`] for which `sample(duration, τ)` stays within
/// `max_accel_rad_s2` on every axis of every configured leg (sampled every 0.5 ms); the longest
/// one if none does.
fn shortest_within(
    plan: &Plan,
    max_accel_rad_s2: f64,
    sample: impl Fn(f64, f64) -> LegSamples,
) -> f64 {
    for &duration_s in &STOP_DURATIONS_S {
        let n = (duration_s / 0.0005).ceil() as usize;
        let fits = (0..=n).all(|i| {
            let smp = sample(duration_s, duration_s * i as f64 / n as f64);
            plan.legs().iter().all(|&l| {
                smp[l.index()]
                    .acc_rad_s2
                    .iter()
                    .all(|a| a.abs() <= max_accel_rad_s2)
            })
        });
        if fits {
            return duration_s;
        }
    }
    *STOP_DURATIONS_S.last().expect("non-empty")
}

/// The plan's clock ramped from standstill to full speed over `duration_s` from plan time
/// `from_s`: ṡ(τ) = s_mj(τ/T), the mirror of [`StopRamp`]. Poses are the plan's, rates grow
/// from 0 to the plan's; at τ = T the clock is at `from_s + T/2` moving at full speed, and runs
/// on at full speed after that.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartRamp {
    /// Plan time where the clock starts from standstill, s.
    pub from_s: f64,
    /// Duration of the ramp, s.
    pub duration_s: f64,
}

impl StartRamp {
    /// Plan time s(τ), ds/dτ and d²s/dτ² at `tau_s` after the ramp began.
    pub fn warp(&self, tau_s: f64) -> (f64, f64, f64) {
        let t = self.duration_s;
        if tau_s >= t {
            return (self.from_s + t / 2.0 + (tau_s - t), 1.0, 0.0);
        }
        let x = (tau_s / t).max(0.0);
        // ∫ s_mj = T·(2.5x⁴ − 3x⁵ + x⁶).
        let (s, ds, _) = min_jerk(x);
        (
            self.from_s + t * x.powi(4) * (2.5 - 3.0 * x + x * x),
            s,
            ds / t,
        )
    }

    /// Poses `tau_s` after the ramp began.
    pub fn sample(&self, plan: &Plan, tau_s: f64) -> LegSamples {
        warped(plan, self.warp(tau_s))
    }

    /// The shortest ramp of [`STOP_DURATIONS_S`] from plan time `from_s` whose acceleration stays
    /// within `max_accel_rad_s2` (the policy of [`StopRamp::choose`]).
    pub fn choose(plan: &Plan, from_s: f64, max_accel_rad_s2: f64) -> StartRamp {
        let duration_s = shortest_within(plan, max_accel_rad_s2, |duration_s, tau| {
            StartRamp { from_s, duration_s }.sample(plan, tau)
        });
        StartRamp { from_s, duration_s }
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
        warped(plan, self.warp(tau_s))
    }

    /// The shortest stop of [`STOP_DURATIONS_S`] starting at plan time `from_s` whose
    /// acceleration stays within `max_accel_rad_s2` on every axis of every leg (sampled every
    /// 0.5 ms); the longest one if none does (its rates are still within the plan's).
    pub fn choose(plan: &Plan, from_s: f64, max_accel_rad_s2: f64) -> StopRamp {
        let duration_s = shortest_within(plan, max_accel_rad_s2, |duration_s, tau| {
            StopRamp { from_s, duration_s }.sample(plan, tau)
        });
        StopRamp { from_s, duration_s }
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
                let li = leg.index();
                for k in 0..3 {
                    assert!(
                        (a[li].pos_rad[k] - b[li].pos_rad[k]).abs() < 1e-7,
                        "{}: position seam {a:?} {b:?}",
                        s.label
                    );
                    assert!(
                        (a[li].vel_rad_s[k] - b[li].vel_rad_s[k]).abs() < 1e-5,
                        "{}: rate seam",
                        s.label
                    );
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
        assert_eq!(
            kinds,
            vec![Approach, Exercise, Dwell, Exercise, Dwell, Transition, Exercise, Return]
        );
        let labels: Vec<&str> = plan.segments().iter().map(|s| s.label.as_str()).collect();
        assert_eq!(labels[1], "1/2 flex (1/2)");
        assert_eq!(labels[5], "transition to abd");
        // Starts exactly at the robot's pose, at rest; ends at neutral, at rest.
        let start = plan.sample(0.0)[0];
        assert_eq!(start, PoseSample::at_rest(current[0]));
        let end = plan.sample(plan.duration_s())[0];
        assert!(
            end.pos_rad.iter().all(|p| p.abs() < 1e-12)
                && end.vel_rad_s.iter().all(|v| v.abs() < 1e-12)
        );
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
        let p2 = Plan::build(
            &session(TWO),
            &[Leg::Right],
            Some([[5f64.to_radians(), 0.0, 0.0], [0.0; 3]]),
        );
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
        assert!(end
            .iter()
            .all(|p| p.vel_rad_s.iter().all(|v| v.abs() < 1e-12)));
        // In the abduction exercise the left leg mirrors β.
        let abd = plan
            .segments()
            .iter()
            .find(|s| s.label.ends_with("abd"))
            .unwrap();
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
        assert!(
            (s0.pos_rad[0] - p0.pos_rad[0]).abs() < 1e-12
                && (s0.vel_rad_s[0] - p0.vel_rad_s[0]).abs() < 1e-12
        );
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

    /// A re-entry mid-sine: starts at the reference at rest, re-approaches the paused pose,
    /// ramps the clock up and then is the original plan shifted in time; continuous throughout,
    /// within the limits, and a second re-entry looks through the first.
    #[test]
    fn reentry_reapproaches_ramps_up_and_continues_the_plan() {
        let s = session("[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 1\ncycles = 5\n");
        let base = Arc::new(Plan::build(&s, &[Leg::Right], None));
        let (at_s, accel) = (2.37, 2500f64.to_radians());
        let rest = [
            [
                base.sample(at_s)[0].pos_rad[0] + 8f64.to_radians(),
                0.01,
                0.0,
            ],
            [0.0; 3],
        ];
        let re = base.reentry(at_s, rest, accel);
        let kinds: Vec<SegmentKind> = re.plan.segments().iter().map(|s| s.kind).collect();
        assert_eq!(
            kinds[..3],
            [
                SegmentKind::Reapproach,
                SegmentKind::Resume,
                SegmentKind::Exercise
            ]
        );
        assert_eq!(re.plan.sample(0.0)[0], PoseSample::at_rest(rest[0]));
        let approach_s = re.plan.segments()[0].duration_s;
        assert_eq!(
            re.plan.sample(approach_s)[0].pos_rad,
            base.sample(at_s)[0].pos_rad
        );
        assert!(re.plan.sample(approach_s)[0]
            .vel_rad_s
            .iter()
            .all(|v| *v == 0.0));
        let ramp_s = re.plan.segments()[1].duration_s;
        assert!((re.new_motion_s - (approach_s + ramp_s)).abs() < 1e-12);
        // After the ramp: the original plan, ramp_s/2 after the pause, shifted by the re-entry.
        let shift = approach_s + ramp_s - (at_s + ramp_s / 2.0);
        for t in [
            re.new_motion_s + 0.001,
            re.new_motion_s + 0.5,
            re.plan.duration_s(),
        ] {
            let (a, b) = (re.plan.sample(t)[0], base.sample(t - shift)[0]);
            assert!(
                (0..3).all(|k| (a.pos_rad[k] - b.pos_rad[k]).abs() < 1e-9
                    && (a.vel_rad_s[k] - b.vel_rad_s[k]).abs() < 1e-9),
                "{t}: {a:?} {b:?}"
            );
        }
        assert!((re.plan.duration_s() - (base.duration_s() + shift)).abs() < 1e-9);
        assert_continuous(&re.plan);
        let cfg = hiprehab_core::config::Config::default();
        crate::check::Checker::new(&cfg, 1000.0)
            .check(&re.plan)
            .expect("a re-entry stays within the limits");
        // A stall during the re-entry's resume ramp: the second re-entry's tail is the original
        // plan's (no nesting), and the second re-entry is as continuous.
        let first = Arc::new(re.plan);
        let re2 = first.reentry(
            approach_s + 0.2,
            [[base.sample(at_s)[0].pos_rad[0], 0.0, 0.0], [0.0; 3]],
            accel,
        );
        assert_continuous(&re2.plan);
        let tail = re2
            .plan
            .segments()
            .iter()
            .find(|s| s.kind == SegmentKind::Exercise)
            .unwrap();
        assert!(matches!(&tail.content, Content::Tail { base: b, .. } if Arc::ptr_eq(b, &base)));
        crate::check::Checker::new(&cfg, 1000.0)
            .check(&re2.plan)
            .expect("within the limits");
    }
}
