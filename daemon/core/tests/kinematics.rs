//! Kinematics properties: IK→FK round trips, weak coupling, symmetry, the paper's closed form.

use hiprehab_core::kinematics::{ik_paper_eq6, FkMethod, GeometryConfig, Leg, Mechanism, Pose};
use proptest::prelude::*;

fn mech(leg: Leg) -> Mechanism {
    Mechanism::new(&GeometryConfig::default(), leg)
}

const DEG30: f64 = 30.0 * std::f64::consts::PI / 180.0;

fn round_trip(m: &Mechanism, pose: Pose, method: FkMethod, guess: Pose) -> f64 {
    let ik = m
        .ik(&pose)
        .unwrap_or_else(|e| panic!("IK failed at {:?}: {e}", pose.to_deg()));
    let fk = m
        .fk(&ik.theta_rad, &guess, method)
        .unwrap_or_else(|e| panic!("FK failed at {:?}: {e}", pose.to_deg()));
    let d = [
        fk.pose.alpha_rad - pose.alpha_rad,
        fk.pose.beta_rad - pose.beta_rad,
        fk.pose.gamma_rad - pose.gamma_rad,
    ];
    d.iter().fold(0.0f64, |acc, x| acc.max(x.abs()))
}

#[test]
fn dense_grid_round_trip_newton_and_broyden_both_legs() {
    // ±30° on every axis and every combination, 5° steps (13³ = 2197 poses per leg and method),
    // warm-started from a neighbour 1° away on every axis as the daemon does.
    for leg in [Leg::Right, Leg::Left] {
        let m = mech(leg);
        for method in [FkMethod::Newton, FkMethod::Broyden] {
            let mut worst = 0.0f64;
            for i in -6..=6 {
                for j in -6..=6 {
                    for k in -6..=6 {
                        let pose = Pose::from_deg(5.0 * i as f64, 5.0 * j as f64, 5.0 * k as f64);
                        let guess = Pose::new(
                            pose.alpha_rad - 0.0175,
                            pose.beta_rad + 0.0175,
                            pose.gamma_rad - 0.0175,
                        );
                        worst = worst.max(round_trip(&m, pose, method, guess));
                    }
                }
            }
            assert!(
                worst <= 1e-10,
                "{leg:?} {method:?}: worst round-trip error {worst:e} rad"
            );
        }
    }
}

#[test]
fn fk_from_cold_start_over_the_grid() {
    // The daemon's first FK starts from the initial pose.
    let m = mech(Leg::Right);
    for i in -6..=6 {
        for j in -6..=6 {
            for k in -6..=6 {
                let pose = Pose::from_deg(5.0 * i as f64, 5.0 * j as f64, 5.0 * k as f64);
                let e = round_trip(&m, pose, FkMethod::Newton, Pose::ZERO);
                assert!(e <= 1e-10, "cold start at {:?}: {e:e}", pose.to_deg());
            }
        }
    }
}

#[test]
fn fk_reports_iterations_and_condition() {
    let m = mech(Leg::Right);
    let pose = Pose::from_deg(20.0, -10.0, 15.0);
    let ik = m.ik(&pose).unwrap();
    let warm = m.fk(&ik.theta_rad, &pose, FkMethod::Newton).unwrap();
    let cold = m.fk(&ik.theta_rad, &Pose::ZERO, FkMethod::Newton).unwrap();
    assert!(
        warm.iterations < cold.iterations,
        "warm {} cold {}",
        warm.iterations,
        cold.iterations
    );
    assert!(
        warm.condition >= 1.0 && warm.condition < 100.0,
        "condition {}",
        warm.condition
    );
    assert!(warm.residual_m < 1e-14);
    let broyden = m.fk(&ik.theta_rad, &Pose::ZERO, FkMethod::Broyden).unwrap();
    assert!(broyden.iterations >= cold.iterations);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn random_round_trip(a in -DEG30..DEG30, b in -DEG30..DEG30, c in -DEG30..DEG30,
                         left in any::<bool>(), broyden in any::<bool>()) {
        let m = mech(if left { Leg::Left } else { Leg::Right });
        let method = if broyden { FkMethod::Broyden } else { FkMethod::Newton };
        let pose = Pose::new(a, b, c);
        let e = round_trip(&m, pose, method, Pose::new(a * 0.9, b * 0.9, c * 0.9));
        prop_assert!(e <= 1e-10, "error {e:e} at {:?}", pose.to_deg());
    }

    #[test]
    fn pure_flexion_is_weakly_coupled(a in -DEG30..DEG30) {
        // Eq. (8): flexion moves only motors 1 and 3, and both by the same angle.
        for leg in [Leg::Right, Leg::Left] {
            let s = mech(leg).ik(&Pose::new(a, 0.0, 0.0)).unwrap();
            prop_assert!(s.theta_rad[1].abs() < 1e-15, "θ21 = {}", s.theta_rad[1]);
            prop_assert!((s.theta_rad[0] - s.theta_rad[2]).abs() < 1e-14);
        }
    }

    #[test]
    fn abduction_about_the_chain_2_axis_drives_motor_2_one_to_one(b in -DEG30..DEG30) {
        // The default hip centre O = (0, −0.12, 0) lies on the chain-2 axis (x = 0, z = 0).
        let s = mech(Leg::Right).ik(&Pose::new(0.0, b, 0.0)).unwrap();
        prop_assert!((s.theta_rad[1] - b).abs() < 1e-14, "θ21 {} β {}", s.theta_rad[1], b);
        // And with O moved off the axis, it is no longer exact.
        let g = GeometryConfig {
            hip_centre_m: [0.0, -0.12, -0.03],
            ..Default::default()
        };
        if b.abs() > 0.05 {
            let s = Mechanism::new(&g, Leg::Right).ik(&Pose::new(0.0, b, 0.0)).unwrap();
            prop_assert!((s.theta_rad[1] - b).abs() > 1e-6);
        }
    }

    #[test]
    fn left_leg_is_the_mirror_image(a in -DEG30..DEG30, b in -DEG30..DEG30, c in -DEG30..DEG30) {
        // Mirroring x → −x maps Rx(α) to itself and Ry(β), Rz(γ) to Ry(−β), Rz(−γ); the chain-2
        // plane angle about +Y changes sign, the chain-1/3 angles about +X do not.
        let right = mech(Leg::Right).ik(&Pose::new(a, -b, -c)).unwrap();
        let left = mech(Leg::Left).ik(&Pose::new(a, b, c)).unwrap();
        prop_assert!((left.theta_rad[0] - right.theta_rad[0]).abs() < 1e-14);
        prop_assert!((left.theta_rad[1] + right.theta_rad[1]).abs() < 1e-14);
        prop_assert!((left.theta_rad[2] - right.theta_rad[2]).abs() < 1e-14);
        // The passive angle runs towards +s_i1; along +X (chains 1, 3) the mirror flips it.
        let sign = [-1.0, 1.0, -1.0];
        for i in 0..3 {
            prop_assert!((left.prismatic_m[i] - right.prismatic_m[i]).abs() < 1e-14);
            prop_assert!((left.passive_rad[i] - sign[i] * right.passive_rad[i]).abs() < 1e-13);
        }
    }

    #[test]
    fn paper_closed_form_agrees_with_vector_form(a in -DEG30..DEG30, b in -DEG30..DEG30, c in -DEG30..DEG30,
                                                 xo in -0.02f64..0.02, zo in -0.03f64..0.03) {
        let g = GeometryConfig {
            hip_centre_m: [xo, -0.12, zo],
            ..Default::default()
        };
        let pose = Pose::new(a, b, c);
        let vector = Mechanism::new(&g, Leg::Right).ik(&pose).unwrap();
        let paper = ik_paper_eq6(&g, &pose);
        for i in 0..3 {
            prop_assert!((vector.theta_rad[i] - paper[i]).abs() < 1e-12,
                "chain {}: vector {} paper {}", i + 1, vector.theta_rad[i], paper[i]);
        }
    }

    #[test]
    fn ik_never_returns_nan(a in -10.0f64..10.0, b in -10.0f64..10.0, c in -10.0f64..10.0) {
        let m = mech(Leg::Right);
        if let Ok(s) = m.ik(&Pose::new(a, b, c)) {
            prop_assert!(s.theta_rad.iter().chain(&s.passive_rad).chain(&s.prismatic_m).all(|x| x.is_finite()));
        }
        if let Ok(f) = m.fk(&[a, b, c], &Pose::ZERO, FkMethod::Newton) {
            prop_assert!(f.pose.is_finite());
        }
    }

    #[test]
    fn joint_jacobian_matches_finite_differences(a in -DEG30..DEG30, b in -DEG30..DEG30, c in -DEG30..DEG30) {
        let m = mech(Leg::Right);
        let pose = Pose::new(a, b, c);
        let jac = m.joint_jacobian(&pose).unwrap();
        let h = 1e-6;
        for k in 0..3 {
            let mut p = pose.to_array();
            let mut q = pose.to_array();
            p[k] += h;
            q[k] -= h;
            let tp = m.ik(&Pose::new(p[0], p[1], p[2])).unwrap().theta_rad;
            let tq = m.ik(&Pose::new(q[0], q[1], q[2])).unwrap().theta_rad;
            for i in 0..3 {
                let fd = (tp[i] - tq[i]) / (2.0 * h);
                prop_assert!((jac[(i, k)] - fd).abs() < 1e-6, "J[{i},{k}] {} fd {}", jac[(i, k)], fd);
            }
        }
    }
}
