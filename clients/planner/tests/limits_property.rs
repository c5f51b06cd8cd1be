//! Property: a plan the check accepts never exceeds the configured limits (no guard band) when
//! sampled finer than the check and at other times (random offset, 7× the setpoint rate), and
//! a smooth stop at any time stays within them too.

use hiprehab_core::config::Config;
use hiprehab_core::kinematics::{Leg, Mechanism, Pose};
use hiprehab_core::trajectory::{Axis, Sine};
use hiprehab_planner::motion::{Component, Periodic};
use hiprehab_planner::plan::{StopRamp, STOP_DURATIONS_S};
use hiprehab_planner::session::{Exercise, ExerciseKind, LegFrame, SessionOptions};
use hiprehab_planner::waypoints::{Interp, Waypoint, Waypoints};
use hiprehab_planner::{Checker, Plan, Session};
use proptest::prelude::*;

fn axis() -> impl Strategy<Value = Axis> {
    prop_oneof![Just(Axis::X), Just(Axis::Y), Just(Axis::Z)]
}

fn pose_deg(max: f64) -> impl Strategy<Value = [f64; 3]> {
    [-max..max, -max..max, -max..max]
}

fn periodic() -> impl Strategy<Value = ExerciseKind> {
    (
        prop::collection::vec((axis(), 1.0..40.0f64, 0.0..360.0f64), 1..3),
        0.2..2.5f64,
        0.5..3.0f64,
        pose_deg(15.0),
        0.2..2.0f64,
        0.2..2.0f64,
    )
        .prop_map(|(comps, f, cycles, centre, rin, rout)| {
            let components = comps
                .into_iter()
                .map(|(axis, a, ph)| Component {
                    axis,
                    sine: Sine {
                        amplitude_rad: a.to_radians(),
                        frequency_hz: f,
                        phase_rad: ph.to_radians(),
                    },
                })
                .collect();
            ExerciseKind::Periodic(Periodic::new(
                centre.map(f64::to_radians),
                components,
                f,
                cycles,
                rin,
                rout,
            ))
        })
}

fn waypoints() -> impl Strategy<Value = ExerciseKind> {
    (
        prop::collection::vec((0.1..2.0f64, pose_deg(38.0)), 2..5),
        prop_oneof![Just(Interp::MinJerk), Just(Interp::Cubic)],
    )
        .prop_map(|(rows, interp)| {
            let mut t = 0.0;
            let rows: Vec<Waypoint> = rows
                .into_iter()
                .enumerate()
                .map(|(i, (dt, p))| {
                    if i > 0 {
                        t += dt;
                    }
                    Waypoint {
                        t_s: t,
                        pose_deg: p,
                        line: i + 2,
                    }
                })
                .collect();
            ExerciseKind::Waypoints {
                path: Waypoints::new(&rows, interp),
                file: "generated.csv".into(),
            }
        })
}

fn hold() -> impl Strategy<Value = ExerciseKind> {
    (prop::option::of(pose_deg(38.0)), 0.05..1.0f64).prop_map(|(p, d)| ExerciseKind::Hold {
        pose_rad: p.map(|p| p.map(f64::to_radians)),
        duration_s: d,
    })
}

fn exercise() -> impl Strategy<Value = Exercise> {
    (
        prop_oneof![3 => periodic(), 2 => waypoints(), 1 => hold()],
        0.0..0.5f64,
        1u32..3,
    )
        .prop_map(|(kind, dwell_s, repeat)| Exercise {
            name: "generated".into(),
            summary: String::new(),
            kind,
            dwell_s,
            repeat,
        })
}

fn session() -> impl Strategy<Value = Session> {
    (
        prop::collection::vec(exercise(), 1..4),
        10.0..150.0f64,
        0.2..1.5f64,
        any::<bool>(),
        any::<bool>(),
    )
        .prop_map(|(exercises, rate, min_s, mirror, ret)| Session {
            name: "generated".into(),
            description: String::new(),
            options: SessionOptions {
                left_leg: if mirror {
                    LegFrame::Mirror
                } else {
                    LegFrame::Same
                },
                return_to_neutral: ret,
                transition_rate_deg_s: rate,
                transition_min_s: min_s,
                repeat: 1,
            },
            exercises,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, max_global_rejects: 4096, ..ProptestConfig::default() })]

    #[test]
    fn accepted_plans_stay_within_the_limits_between_samples(
        s in session(),
        start in pose_deg(30.0),
        both_legs in any::<bool>(),
        rate_hz in prop_oneof![Just(100.0), Just(250.0), Just(500.0), Just(1000.0)],
        offset in 0.0..1.0f64,
        stop_at in 0.0..1.0f64,
    ) {
        let mut cfg = Config::default();
        cfg.robot.legs = if both_legs { vec![Leg::Right, Leg::Left] } else { vec![Leg::Right] };
        let start_rad = start.map(f64::to_radians);
        let plan = Plan::build(&s, &cfg.robot.legs, Some([start_rad; 2]));
        let checker = Checker::new(&cfg, rate_hz);
        prop_assume!(checker.check(&plan).is_ok());

        let l = cfg.limits;
        let rom = [l.alpha_deg, l.beta_deg, l.gamma_deg];
        let mechs: Vec<(Leg, Mechanism)> = cfg.robot.legs.iter().map(|&g| (g, Mechanism::new(&cfg.geometry, g))).collect();
        let within = |t: f64, smp: &hiprehab_planner::plan::LegSamples, check_acc: bool| -> Result<(), TestCaseError> {
            for (leg, mech) in &mechs {
                let p = &smp[leg.index()];
                for (k, range) in rom.iter().enumerate() {
                    let v = p.pos_rad[k].to_degrees();
                    prop_assert!(v >= range[0] && v <= range[1], "t {t}: axis {k} = {v}° outside {range:?}");
                    prop_assert!(p.vel_rad_s[k].to_degrees().abs() <= l.max_rate_deg_s, "t {t}: axis {k} rate {}", p.vel_rad_s[k].to_degrees());
                    if check_acc {
                        prop_assert!(p.acc_rad_s2[k].to_degrees().abs() <= l.max_accel_deg_s2, "t {t}: axis {k} accel {}", p.acc_rad_s2[k].to_degrees());
                    }
                }
                let pose = Pose::new(p.pos_rad[0], p.pos_rad[1], p.pos_rad[2]);
                let ik = mech.ik(&pose);
                prop_assert!(ik.is_ok(), "t {t}: IK {ik:?}");
                let ik = ik.unwrap();
                prop_assert!(l.check_joints(&ik.theta_rad, 1).is_ok(), "t {t}: joints {:?}", ik.theta_rad);
                prop_assert!(mech.condition_at(&pose, &ik.theta_rad) <= l.max_condition);
            }
            Ok(())
        };

        // 7× finer than the setpoints, shifted by a random fraction of a fine step.
        let fine_hz = rate_hz * 7.0;
        let n = (plan.duration_s() * fine_hz).ceil() as u64;
        let mut prev: Option<(f64, hiprehab_planner::plan::LegSamples)> = None;
        for i in 0..=n {
            let t = ((i as f64 + offset) / fine_hz).min(plan.duration_s());
            let smp = plan.sample(t);
            within(t, &smp, true)?;
            if let Some((tp, q)) = prev {
                for &leg in plan.legs() {
                    let (a, b) = (&q[leg.index()], &smp[leg.index()]);
                    for k in 0..3 {
                        // No jump: the pose moves at most max_rate × Δt.
                        prop_assert!((b.pos_rad[k] - a.pos_rad[k]).to_degrees().abs() <= l.max_rate_deg_s * (t - tp) + 1e-9, "jump at {t}");
                    }
                }
            }
            prev = Some((t, smp));
        }
        // Ends at rest.
        let end = plan.sample(plan.duration_s());
        for &leg in plan.legs() {
            prop_assert!(end[leg.index()].vel_rad_s.iter().all(|v| v.abs() < 1e-9));
        }

        // A smooth stop at a random time: on the path, rates within the limit, at rest at the end,
        // accelerations within the limit unless even the longest stop could not achieve it.
        let t_sig = stop_at * plan.duration_s();
        let ramp = StopRamp::choose(&plan, t_sig, checker.accel_limit_rad_s2());
        let check_acc = ramp.duration_s < *STOP_DURATIONS_S.last().unwrap();
        let m = (ramp.duration_s * 2000.0).ceil() as u64;
        for i in 0..=m {
            let tau = ramp.duration_s * i as f64 / m as f64;
            within(t_sig + tau, &ramp.sample(&plan, tau), check_acc)?;
        }
        let rest = ramp.sample(&plan, ramp.duration_s);
        for &leg in plan.legs() {
            prop_assert!(rest[leg.index()].vel_rad_s.iter().all(|v| v.abs() < 1e-12));
        }
    }
}
