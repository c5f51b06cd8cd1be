//! Tests of the geared DC motor plant (`hiprehab_core::plant`).

use core::f64::consts::TAU;

use hiprehab_core::plant::{
    counts_to_joint_rad, joint_rad_to_counts, MotorPlant, PlantConfig, PlantConfigError, MAX_STEP_S,
};
use proptest::prelude::*;

const DT_S: f64 = 1e-3;

fn no_viscous() -> PlantConfig {
    PlantConfig {
        viscous_nm_s_per_rad: 0.0,
        ..PlantConfig::default()
    }
}

fn run(p: &mut MotorPlant, voltage_v: f64, duration_s: f64, dt_s: f64, torque_nm: f64) {
    let n = (duration_s / dt_s).round() as usize;
    for _ in 0..n {
        p.step(voltage_v, dt_s, torque_nm);
    }
}

/// The paper's steady state: `U = R·I_load + Ke·ω` (no viscous friction).
#[test]
fn steady_state_no_load_speed_matches_paper_formula() {
    let cfg = no_viscous();
    let ke = cfg.ke_v_s_per_rad();
    for u_v in [24.0, 12.0, -6.0] {
        let mut p = MotorPlant::new(cfg);
        // 0.6 s ≈ 17 mechanical time constants.
        run(&mut p, u_v, 0.6, DT_S, 0.0);
        let expected_motor_rad_s =
            (u_v - u_v.signum() * cfg.resistance_ohm * cfg.load_current_a) / ke;
        let got = p.joint_velocity_rad_s() * cfg.gear_ratio;
        let rel = (got - expected_motor_rad_s).abs() / expected_motor_rad_s.abs();
        eprintln!(
            "steady state U={u_v} V: {got:.6} rad/s vs {expected_motor_rad_s:.6}, rel {rel:.2e}"
        );
        assert!(
            rel < 0.005,
            "U={u_v}: {got} vs {expected_motor_rad_s} rad/s ({rel})"
        );
        // Much tighter in fact: the model has no other term.
        assert!(rel < 1e-6, "U={u_v}: rel {rel}");
        // Steady current = the load current.
        assert!((p.current_a() - u_v.signum() * cfg.load_current_a).abs() < 1e-6);
        // Eq. (16) in the paper's units: U = R·I + Ce[V/rpm]·n[rpm].
        let u_paper = cfg.resistance_ohm * p.current_a() + cfg.ce_v_per_rpm * p.motor_speed_rpm();
        assert!((u_paper - u_v).abs() < 1e-5, "{u_paper} vs {u_v}");
        assert!((p.motor_speed_rpm() - got * 60.0 / TAU).abs() < 1e-9);
    }
}

#[test]
fn steady_state_with_viscous_matches_helper() {
    let cfg = PlantConfig::default();
    let mut p = MotorPlant::new(cfg);
    run(&mut p, cfg.rated_voltage_v, 0.6, DT_S, 0.0);
    let expected = cfg.no_load_joint_speed_rad_s();
    let rel = (p.joint_velocity_rad_s() - expected).abs() / expected;
    assert!(
        rel < 1e-6,
        "{} vs {expected} ({rel})",
        p.joint_velocity_rad_s()
    );
    // Sanity of the default numbers: 9.339 rad/s at the joint, 8918 rpm.
    assert!((expected - 9.339).abs() < 1e-3, "{expected}");
    assert!(
        (p.motor_speed_rpm() - 8918.0).abs() < 1.0,
        "{}",
        p.motor_speed_rpm()
    );
    // Viscous friction lowers it below the frictionless formula.
    let frictionless = no_viscous().no_load_joint_speed_rad_s();
    assert!(expected < frictionless);
}

#[test]
fn gear_ratio_scales_joint_speed_and_angle() {
    let c100 = no_viscous();
    let c50 = PlantConfig {
        gear_ratio: 50.0,
        ..no_viscous()
    };
    let mut p100 = MotorPlant::new(c100);
    let mut p50 = MotorPlant::new(c50);
    // N = 50 reflects 4× the joint inertia (τm ≈ 118 ms): run 2.5 s.
    run(&mut p100, 24.0, 2.5, DT_S, 0.0);
    run(&mut p50, 24.0, 2.5, DT_S, 0.0);
    let ratio = p50.joint_velocity_rad_s() / p100.joint_velocity_rad_s();
    assert!((ratio - 2.0).abs() < 1e-6, "{ratio}");
    // Joint angle is motor angle / N.
    let motor_angle_rad = p100.joint_angle_rad() * 100.0;
    assert!(motor_angle_rad > 100.0);
}

/// Stuck rotor (voltage below breakaway): the current is a pure RL step with
/// time constant L/R.
#[test]
fn electrical_time_constant_from_current_step() {
    let cfg = PlantConfig::default();
    let tau_s = cfg.electrical_time_constant_s();
    assert!((tau_s - 2.53e-3 / 3.42).abs() < 1e-15);
    let u_v = 0.5; // I_ss = 0.146 A < 0.2 A breakaway
    let i_ss = u_v / cfg.resistance_ohm;
    let target = (1.0 - (-1.0f64).exp()) * i_ss;
    let mut p = MotorPlant::new(cfg);
    let dt = 1e-6;
    let mut t = 0.0;
    let mut prev_i = 0.0;
    let mut t_cross = None;
    for _ in 0..10_000 {
        p.step(u_v, dt, 0.0);
        t += dt;
        let i = p.current_a();
        if prev_i < target && i >= target {
            // Linear interpolation inside the sample.
            t_cross = Some(t - dt + dt * (target - prev_i) / (i - prev_i));
        }
        prev_i = i;
        assert!(p.is_stuck());
        assert_eq!(p.joint_angle_rad(), 0.0);
    }
    let t_cross = t_cross.expect("current never reached 63 %");
    let rel = (t_cross - tau_s).abs() / tau_s;
    eprintln!("63 % of current step at {t_cross:.6e} s, L/R = {tau_s:.6e} s, rel {rel:.2e}");
    assert!(rel < 0.02, "63 % at {t_cross} s vs L/R = {tau_s} s ({rel})");
    assert!(rel < 1e-3, "exact update should be much better: {rel}");
    assert!((p.current_a() - i_ss).abs() < 1e-3 * i_ss);
}

#[test]
fn stiction_holds_below_breakaway_exactly() {
    let cfg = PlantConfig::default();
    let breakaway_v = cfg.resistance_ohm * cfg.load_current_a; // 0.684 V
    for u_v in [0.95 * breakaway_v, -0.95 * breakaway_v, 0.3 * breakaway_v] {
        let mut p = MotorPlant::new(cfg);
        p.set_joint_angle_rad(0.3);
        let angle0 = p.joint_angle_rad();
        let count0 = p.encoder_count();
        for _ in 0..2000 {
            p.step(u_v, DT_S, 0.0);
            assert_eq!(p.joint_velocity_rad_s(), 0.0);
            assert_eq!(p.joint_angle_rad(), angle0);
            assert!(p.is_stuck());
        }
        assert_eq!(p.encoder_count(), count0);
        assert!((p.current_a() - u_v / cfg.resistance_ohm).abs() < 1e-9);
    }
    // Just above breakaway it moves, in the direction of the voltage.
    for u_v in [1.05 * breakaway_v, -1.05 * breakaway_v] {
        let mut p = MotorPlant::new(cfg);
        run(&mut p, u_v, 1.0, DT_S, 0.0);
        assert!(!p.is_stuck());
        assert!(
            p.joint_angle_rad() * u_v > 0.0,
            "{u_v}: {}",
            p.joint_angle_rad()
        );
        assert!(p.joint_velocity_rad_s() * u_v > 0.0);
    }
}

/// The external joint torque is a load (positive opposes positive rotation)
/// reflected through the gear as /(N·η); the breakaway level at the joint is
/// Fc·N·η.
#[test]
fn external_joint_torque_breakaway_through_gear() {
    for eta in [1.0, 0.6] {
        let cfg = PlantConfig {
            gear_efficiency: eta,
            ..PlantConfig::default()
        };
        let joint_breakaway_nm = cfg.breakaway_torque_nm() * cfg.gear_ratio * eta;
        let mut held = MotorPlant::new(cfg);
        run(&mut held, 0.0, 1.0, DT_S, 0.98 * joint_breakaway_nm);
        assert!(held.is_stuck(), "eta {eta}");
        assert_eq!(held.joint_angle_rad(), 0.0);

        let mut pushed = MotorPlant::new(cfg);
        run(&mut pushed, 0.0, 1.0, DT_S, 1.05 * joint_breakaway_nm);
        assert!(!pushed.is_stuck(), "eta {eta}");
        // A positive load drives the joint negative.
        assert!(pushed.joint_angle_rad() < 0.0);

        // The motor can hold a gravity-like load of 3 × breakaway with the
        // current I = τx/Ct: the joint sags while the current builds up
        // (τe ≈ 0.74 ms), then sticks and stays exactly still.
        let load_nm = 3.0 * joint_breakaway_nm;
        let hold_a = load_nm / (cfg.gear_ratio * eta) / cfg.ct_nm_per_a();
        let mut comp = MotorPlant::new(cfg);
        run(&mut comp, hold_a * cfg.resistance_ohm, 0.5, DT_S, load_nm);
        assert!(comp.is_stuck(), "eta {eta}");
        let sag_rad = comp.joint_angle_rad();
        assert!(sag_rad < 0.0 && sag_rad > -1e-3, "eta {eta}: sag {sag_rad}");
        run(&mut comp, hold_a * cfg.resistance_ohm, 0.5, DT_S, load_nm);
        assert_eq!(comp.joint_angle_rad(), sag_rad);
        assert!((comp.current_a() - hold_a).abs() < 1e-9);
    }
}

/// Spin up, then command 0 V: the motor coasts down, stops exactly once and
/// stays at exactly 0 (no chatter around the zero crossing).
#[test]
fn stops_without_chatter() {
    let cfg = PlantConfig::default();
    let mut p = MotorPlant::new(cfg);
    run(&mut p, 24.0, 0.3, DT_S, 0.0);
    assert!(p.joint_velocity_rad_s() > 5.0);
    let mut prev = p.joint_velocity_rad_s();
    let mut stopped_at = None;
    for k in 0..3000 {
        // Sample each sub-step to see any sign flip.
        for _ in 0..100 {
            p.step(0.0, 10e-6, 0.0);
            let v = p.joint_velocity_rad_s();
            assert!(v >= 0.0, "speed went negative: {v}");
            assert!(v <= prev, "speed increased while coasting: {prev} -> {v}");
            prev = v;
        }
        if stopped_at.is_none() && p.is_stuck() {
            stopped_at = Some(k);
        }
    }
    let k = stopped_at.expect("never stopped");
    eprintln!("coast-down from 24 V steady state stopped after {k} ms");
    assert!(k < 1000, "took {k} ms to stop");
    assert_eq!(p.joint_velocity_rad_s(), 0.0);
    assert!(p.is_stuck());
    let a = p.joint_angle_rad();
    run(&mut p, 0.0, 0.5, DT_S, 0.0);
    assert_eq!(p.joint_angle_rad(), a);
}

/// A slow sinusoid around the breakaway band: the motor alternates between
/// stuck and moving, and every stuck interval has exactly zero velocity.
#[test]
fn stick_slip_under_slow_sinusoid() {
    let cfg = PlantConfig::default();
    let mut p = MotorPlant::new(cfg);
    let mut stuck_samples = 0;
    let mut moving_samples = 0;
    let mut sign_changes = 0;
    let mut prev_sign = 0.0f64;
    for k in 0..4000 {
        let t = k as f64 * DT_S;
        let u = 2.0 * (TAU * 0.5 * t).sin();
        p.step(u, DT_S, 0.0);
        let v = p.joint_velocity_rad_s();
        if p.is_stuck() {
            stuck_samples += 1;
            assert_eq!(v, 0.0);
        } else {
            moving_samples += 1;
        }
        if v != 0.0 {
            if prev_sign != 0.0 && v.signum() != prev_sign {
                sign_changes += 1;
            }
            prev_sign = v.signum();
        }
    }
    eprintln!("stick-slip: {stuck_samples} stuck ms, {moving_samples} moving ms, {sign_changes} reversals");
    assert!(stuck_samples > 50, "{stuck_samples}");
    assert!(moving_samples > 2000, "{moving_samples}");
    // Two periods of the sinusoid: about 3 to 4 reversals, not chatter.
    assert!(
        (2..=5).contains(&sign_changes),
        "{sign_changes} sign changes"
    );
}

fn trajectory(substep_s: f64) -> Vec<(f64, f64, f64)> {
    let cfg = PlantConfig {
        substep_s,
        ..PlantConfig::default()
    };
    let mut p = MotorPlant::new(cfg);
    let mut out = Vec::with_capacity(2000);
    for k in 0..2000 {
        let t = k as f64 * DT_S;
        // Voltage reversals (exercise the current limit) and a load.
        let u = 24.0 * (TAU * 1.5 * t).sin() + 3.0;
        let load = 2.0 * (TAU * 0.7 * t).cos();
        p.step(u, DT_S, load);
        out.push((p.joint_angle_rad(), p.joint_velocity_rad_s(), p.current_a()));
    }
    out
}

#[test]
fn substep_independence() {
    let a = trajectory(10e-6);
    let b = trajectory(5e-6);
    let c = trajectory(2.5e-6);
    let max_diff = |x: &[(f64, f64, f64)], y: &[(f64, f64, f64)]| {
        x.iter().zip(y).fold((0.0f64, 0.0f64, 0.0f64), |m, (p, q)| {
            (
                m.0.max((p.0 - q.0).abs()),
                m.1.max((p.1 - q.1).abs()),
                m.2.max((p.2 - q.2).abs()),
            )
        })
    };
    let (da, dv, di) = max_diff(&a, &b);
    let (da2, _, _) = max_diff(&b, &c);
    let range = a.iter().map(|s| s.0.abs()).fold(0.0, f64::max);
    eprintln!("10 vs 5 µs: angle {da:.3e} rad (range {range:.3}), speed {dv:.3e} rad/s, current {di:.3e} A; 5 vs 2.5 µs angle {da2:.3e}");
    assert!(range > 0.5, "trajectory too small: {range}");
    // 10 µs vs 5 µs: angle within 1e-4 of its range, speed 1e-3 rad/s, current 10 mA.
    assert!(da < 1e-4 * range, "angle diff {da} (range {range})");
    assert!(dv < 1e-3, "velocity diff {dv}");
    assert!(di < 1e-2, "current diff {di}");
    // First-order convergence: halving again roughly halves the difference.
    assert!(da2 < 0.75 * da, "no convergence: {da} then {da2}");
}

/// With 0 V commanded and no external load, the stored energy (kinetic +
/// magnetic) never increases, and the energy balance closes.
#[test]
fn energy_never_increases_with_zero_voltage() {
    let cfg = PlantConfig::default();
    let mut p = MotorPlant::new(cfg);
    run(&mut p, 24.0, 0.3, DT_S, 0.0);
    let e0 = p.stored_energy_j();
    assert!(e0 > 1e-3, "{e0}");
    let mut e_prev = e0;
    let h = cfg.substep_s;
    let j = cfg.motor_side_inertia_kg_m2();
    let fc = cfg.breakaway_torque_nm();
    let b = cfg.viscous_nm_s_per_rad;
    // Energy flows, integrated at the sub-step rate (one sub-step per call).
    let mut drive_in_j = 0.0;
    let mut dissipated_j = 0.0;
    for _ in 0..100_000 {
        let w0 = p.motor_speed_rad_s();
        let i0 = p.current_a();
        p.step(0.0, h, 0.0);
        let (w1, i1) = (p.motor_speed_rad_s(), p.current_a());
        let e = p.stored_energy_j();
        assert!(
            e <= e_prev * (1.0 + 1e-12) + 1e-18,
            "energy rose {e_prev} -> {e}"
        );
        e_prev = e;
        let i_mid = 0.5 * (i0 + i1);
        let w_mid = 0.5 * (w0 + w1);
        drive_in_j += p.applied_voltage_v() * i_mid * h;
        dissipated_j += (cfg.resistance_ohm * 0.5 * (i0 * i0 + i1 * i1)
            + b * 0.5 * (w0 * w0 + w1 * w1)
            + fc * w_mid.abs())
            * h;
    }
    assert!(p.stored_energy_j() < 1e-6 * e0);
    // The drive at 0 V command can only absorb (regenerative braking while
    // current-limited), never inject.
    assert!(drive_in_j <= 0.0, "{drive_in_j}");
    let balance = e0 + drive_in_j - dissipated_j - p.stored_energy_j();
    eprintln!("energy: E0 {e0:.4e} J, drive {drive_in_j:.4e} J, dissipated {dissipated_j:.4e} J, residual {balance:.3e} J");
    assert!(
        balance.abs() < 0.01 * e0,
        "energy balance off by {balance} J of {e0} J"
    );
    let _ = j;
}

#[test]
fn current_limit_respected() {
    let cfg = PlantConfig::default();
    let lim = cfg.current_limit_a;
    let mut p = MotorPlant::new(cfg);
    let mut max_abs = 0.0f64;
    // Stall start at +24 V (7 A unlimited), then a hard reversal at speed.
    for (u, dur) in [(24.0, 0.3), (-24.0, 0.3), (24.0, 0.05), (0.0, 0.1)] {
        for _ in 0..((dur / 10e-6) as usize) {
            p.step(u, 10e-6, 0.0);
            max_abs = max_abs.max(p.current_a().abs());
            assert!(p.applied_voltage_v().abs() <= cfg.rated_voltage_v);
        }
    }
    eprintln!("max |I| = {max_abs} A (limit {lim} A)");
    assert!(max_abs <= lim * (1.0 + 1e-12), "{max_abs} > {lim}");
    assert!(max_abs > 0.999 * lim, "limit never active: {max_abs}");
    // While limiting at stall the drive applies U = R·I_lim, not 24 V.
    let mut s = MotorPlant::new(cfg);
    s.step(24.0, 10e-6, 0.0);
    s.step(24.0, 2e-3, 0.0);
    assert!(s.current_a() > 0.99 * lim);
    assert!(s.applied_voltage_v() < 24.0);
}

#[test]
fn voltage_clamped_to_rated() {
    let cfg = no_viscous();
    let mut a = MotorPlant::new(cfg);
    let mut b = MotorPlant::new(cfg);
    for _ in 0..600 {
        a.step(1000.0, DT_S, 0.0);
        b.step(cfg.rated_voltage_v, DT_S, 0.0);
    }
    assert_eq!(a.joint_angle_rad(), b.joint_angle_rad());
    assert_eq!(a.applied_voltage_v(), cfg.rated_voltage_v);
}

#[test]
fn encoder_counts_and_conversions() {
    let cfg = PlantConfig::default();
    assert_eq!(cfg.counts_per_motor_rev(), 8000);
    // One joint revolution = N motor revolutions = 800 000 counts.
    assert_eq!(joint_rad_to_counts(&cfg, TAU), 800_000);
    assert_eq!(joint_rad_to_counts(&cfg, -TAU), -800_000);
    assert!((counts_to_joint_rad(&cfg, 800_000) - TAU).abs() < 1e-12);
    let one_count_rad = counts_to_joint_rad(&cfg, 1);
    assert!((one_count_rad - TAU / 800_000.0).abs() < 1e-18);
    // Floor semantics.
    assert_eq!(joint_rad_to_counts(&cfg, 0.0), 0);
    assert_eq!(joint_rad_to_counts(&cfg, 0.4 * one_count_rad), 0);
    assert_eq!(joint_rad_to_counts(&cfg, 0.999 * one_count_rad), 0);
    assert_eq!(joint_rad_to_counts(&cfg, 1.001 * one_count_rad), 1);
    assert_eq!(joint_rad_to_counts(&cfg, -0.001 * one_count_rad), -1);
    assert_eq!(joint_rad_to_counts(&cfg, -one_count_rad), -1);
    assert_eq!(joint_rad_to_counts(&cfg, -1.001 * one_count_rad), -2);
    // Round trip on edges, including negative and large counts.
    for c in [
        -1_000_000_007i64,
        -800_001,
        -3,
        -1,
        0,
        1,
        2,
        12_345,
        799_999,
        1 << 40,
        -(1 << 47),
        1 << 47,
    ] {
        assert_eq!(
            joint_rad_to_counts(&cfg, counts_to_joint_rad(&cfg, c)),
            c,
            "count {c}"
        );
    }
    // Non-finite never panics.
    assert_eq!(joint_rad_to_counts(&cfg, f64::NAN), 0);
    assert_eq!(joint_rad_to_counts(&cfg, f64::INFINITY), i64::MAX);
    assert_eq!(joint_rad_to_counts(&cfg, f64::NEG_INFINITY), i64::MIN);
    // Other encoder resolution.
    let coarse = PlantConfig {
        encoder_cpr: 500,
        gear_ratio: 10.0,
        ..cfg
    };
    assert_eq!(joint_rad_to_counts(&coarse, TAU), 20_000);

    // The plant's encoder.
    let mut p = MotorPlant::new(cfg);
    for angle in [0.3, -0.3, -1e-9, 1.234_567, -2.5] {
        p.set_joint_angle_rad(angle);
        let c = p.encoder_count();
        assert_eq!(c, (angle * 800_000.0 / TAU).floor() as i64, "{angle}");
        let q = p.encoder_joint_angle_rad();
        assert!(q <= p.joint_angle_rad() && p.joint_angle_rad() - q < one_count_rad);
    }
}

proptest! {
    // Integration tests have no lib.rs next to them for the regression file.
    #![proptest_config(ProptestConfig { failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn count_round_trip(c in -(1i64 << 47)..=(1i64 << 47), cpr in 1u32..20_000, n in 1.0f64..500.0) {
        let cfg = PlantConfig { encoder_cpr: cpr, gear_ratio: n, ..PlantConfig::default() };
        prop_assert_eq!(joint_rad_to_counts(&cfg, counts_to_joint_rad(&cfg, c)), c);
    }

    #[test]
    fn rad_to_count_is_floor(rad in -50.0f64..50.0) {
        let cfg = PlantConfig::default();
        let c = joint_rad_to_counts(&cfg, rad);
        let lo = counts_to_joint_rad(&cfg, c);
        let hi = counts_to_joint_rad(&cfg, c + 1);
        // Within a few ulps of the bin [lo, hi).
        prop_assert!(lo <= rad + 1e-14 * rad.abs().max(1.0));
        prop_assert!(rad < hi);
    }

    /// Arbitrary inputs, non-finite included: never panics, state finite,
    /// current within the limit whenever the load cannot over-drive the motor.
    #[test]
    fn arbitrary_inputs_keep_state_finite(
        seq in proptest::collection::vec(
            (prop_oneof![
                4 => -40.0f64..40.0,
                1 => Just(f64::NAN),
                1 => Just(f64::INFINITY),
                1 => Just(f64::NEG_INFINITY),
                1 => any::<f64>(),
            ],
            prop_oneof![4 => 0.0f64..5e-3, 1 => Just(-1.0), 1 => Just(f64::NAN), 1 => Just(0.0)],
            -5.0f64..5.0),
            1..200)
    ) {
        let cfg = PlantConfig::default();
        let mut p = MotorPlant::new(cfg);
        for (u, dt, tq) in seq {
            p.step(u, dt, tq);
            prop_assert!(p.joint_angle_rad().is_finite());
            prop_assert!(p.joint_velocity_rad_s().is_finite());
            prop_assert!(p.current_a().is_finite());
            prop_assert!(p.current_a().abs() <= cfg.current_limit_a * (1.0 + 1e-12));
            prop_assert!(p.applied_voltage_v().abs() <= cfg.rated_voltage_v);
            if p.is_stuck() { prop_assert_eq!(p.joint_velocity_rad_s(), 0.0); }
        }
    }

    #[test]
    fn huge_finite_inputs_keep_state_finite(u in any::<f64>(), tq in any::<f64>(), dt in any::<f64>()) {
        let mut p = MotorPlant::new(PlantConfig::default());
        for _ in 0..3 {
            p.step(u, dt, tq);
        }
        prop_assert!(p.joint_angle_rad().is_finite());
        prop_assert!(p.joint_velocity_rad_s().is_finite());
        prop_assert!(p.current_a().is_finite());
    }
}

#[test]
fn non_finite_inputs_are_sanitised_and_counted() {
    let cfg = PlantConfig::default();
    let mut reference = MotorPlant::new(cfg);
    let mut p = MotorPlant::new(cfg);
    run(&mut reference, 12.0, 0.1, DT_S, 0.0);
    run(&mut p, 12.0, 0.1, DT_S, 0.0);
    assert_eq!(p.input_fault_count(), 0);
    for (k, bad) in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY]
        .into_iter()
        .enumerate()
    {
        reference.step(0.0, DT_S, 0.0);
        p.step(bad, DT_S, 0.0);
        assert_eq!(p.joint_angle_rad(), reference.joint_angle_rad());
        assert_eq!(p.current_a(), reference.current_a());
        assert_eq!(p.input_fault_count(), k as u64 + 1);
    }
    // Non-finite torque → 0 N·m.
    reference.step(0.0, DT_S, 0.0);
    p.step(0.0, DT_S, f64::NAN);
    assert_eq!(p.joint_angle_rad(), reference.joint_angle_rad());
    assert_eq!(p.input_fault_count(), 4);
    // Invalid dt → no motion.
    let before = (p.joint_angle_rad(), p.current_a());
    p.step(5.0, f64::NAN, 0.0);
    p.step(5.0, -1e-3, 0.0);
    assert_eq!((p.joint_angle_rad(), p.current_a()), before);
    assert_eq!(p.input_fault_count(), 6);
    // dt = 0 is a legal no-op.
    p.step(5.0, 0.0, 0.0);
    assert_eq!((p.joint_angle_rad(), p.current_a()), before);
    assert_eq!(p.input_fault_count(), 6);
    // Too long dt is truncated (and counted), not integrated for hours.
    let mut long = MotorPlant::new(cfg);
    let mut capped = MotorPlant::new(cfg);
    long.step(3.0, 3600.0, 0.0);
    capped.step(3.0, MAX_STEP_S, 0.0);
    assert_eq!(long.joint_angle_rad(), capped.joint_angle_rad());
    assert_eq!(long.input_fault_count(), 1);
    // Non-finite initial angle ignored.
    p.set_joint_angle_rad(f64::NAN);
    assert!(p.joint_angle_rad().is_finite());
    assert_eq!(p.input_fault_count(), 7);
}

#[test]
fn step_splitting_is_consistent() {
    // One 1 ms call = ten 0.1 ms calls (same 10 µs sub-steps).
    let cfg = PlantConfig::default();
    let mut a = MotorPlant::new(cfg);
    let mut b = MotorPlant::new(cfg);
    for k in 0..200 {
        let u = if k % 50 < 25 { 20.0 } else { -20.0 };
        a.step(u, 1e-3, 1.0);
        for _ in 0..10 {
            b.step(u, 1e-4, 1.0);
        }
    }
    assert!((a.joint_angle_rad() - b.joint_angle_rad()).abs() < 1e-12);
    assert!((a.current_a() - b.current_a()).abs() < 1e-9);
}

#[test]
fn config_validation_names_the_field() {
    PlantConfig::default().validate().unwrap();
    let d = PlantConfig::default();
    let cases: Vec<(PlantConfig, &str)> = vec![
        (
            PlantConfig {
                rated_voltage_v: 0.0,
                ..d
            },
            "rated_voltage_v",
        ),
        (
            PlantConfig {
                rated_current_a: -1.0,
                ..d
            },
            "rated_current_a",
        ),
        (
            PlantConfig {
                resistance_ohm: f64::NAN,
                ..d
            },
            "resistance_ohm",
        ),
        (
            PlantConfig {
                inductance_h: 0.0,
                ..d
            },
            "inductance_h",
        ),
        (
            PlantConfig {
                ce_v_per_rpm: f64::INFINITY,
                ..d
            },
            "ce_v_per_rpm",
        ),
        (
            PlantConfig {
                rotor_inertia_kg_m2: 0.0,
                ..d
            },
            "rotor_inertia_kg_m2",
        ),
        (
            PlantConfig {
                joint_inertia_kg_m2: -0.1,
                ..d
            },
            "joint_inertia_kg_m2",
        ),
        (
            PlantConfig {
                gear_ratio: 0.0,
                ..d
            },
            "gear_ratio",
        ),
        (
            PlantConfig {
                gear_efficiency: 1.2,
                ..d
            },
            "gear_efficiency",
        ),
        (
            PlantConfig {
                gear_efficiency: 0.0,
                ..d
            },
            "gear_efficiency",
        ),
        (
            PlantConfig {
                viscous_nm_s_per_rad: -1e-6,
                ..d
            },
            "viscous_nm_s_per_rad",
        ),
        (
            PlantConfig {
                load_current_a: -0.2,
                ..d
            },
            "load_current_a",
        ),
        (
            PlantConfig {
                disturbance_torque_nm: -0.01,
                ..d
            },
            "disturbance_torque_nm",
        ),
        (
            PlantConfig {
                current_limit_a: 0.0,
                ..d
            },
            "current_limit_a",
        ),
        (
            PlantConfig {
                current_limit_a: 0.15,
                ..d
            },
            "current_limit_a",
        ),
        (
            PlantConfig {
                disturbance_torque_nm: 1.0,
                ..d
            },
            "current_limit_a",
        ),
        (
            PlantConfig {
                encoder_cpr: 0,
                ..d
            },
            "encoder_cpr",
        ),
        (
            PlantConfig {
                substep_s: 0.0,
                ..d
            },
            "substep_s",
        ),
        (
            PlantConfig {
                substep_s: 60e-6,
                ..d
            },
            "substep_s",
        ),
        (
            PlantConfig {
                substep_s: 1e-12,
                ..d
            },
            "substep_s",
        ),
        (
            PlantConfig {
                inductance_h: 1e-4,
                ..d
            },
            "substep_s",
        ),
    ];
    for (cfg, field) in cases {
        let err = cfg.validate().expect_err(field);
        let msg = err.to_string();
        assert!(msg.contains(field), "{field}: {msg}");
        assert!(MotorPlant::try_new(cfg).is_err());
    }
    let msg = PlantConfig {
        substep_s: 60e-6,
        ..d
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(msg.contains("0.00005"), "{msg}");
    let err = PlantConfig {
        inductance_h: 1e-4,
        ..d
    }
    .validate()
    .unwrap_err();
    assert!(
        matches!(
            err,
            PlantConfigError::SubstepTooCoarse {
                which: "electrical",
                ..
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("electrical"));
    // Boundary values that are valid.
    PlantConfig {
        substep_s: 50e-6,
        ..d
    }
    .validate()
    .unwrap();
    PlantConfig {
        gear_efficiency: 1.0,
        joint_inertia_kg_m2: 0.0,
        viscous_nm_s_per_rad: 0.0,
        ..d
    }
    .validate()
    .unwrap();
}

#[test]
fn toml_round_trip_and_strictness() {
    let cfg = PlantConfig {
        gear_ratio: 73.5,
        encoder_cpr: 1024,
        load_current_a: 0.25,
        ..PlantConfig::default()
    };
    let text = toml::to_string(&cfg).unwrap();
    let back: PlantConfig = toml::from_str(&text).unwrap();
    assert_eq!(back, cfg);
    // Missing fields take the defaults.
    let partial: PlantConfig = toml::from_str("gear_ratio = 50.0\n").unwrap();
    assert_eq!(
        partial,
        PlantConfig {
            gear_ratio: 50.0,
            ..PlantConfig::default()
        }
    );
    let empty: PlantConfig = toml::from_str("").unwrap();
    assert_eq!(empty, PlantConfig::default());
    // Unknown fields are rejected (typos must not silently use defaults).
    let err = toml::from_str::<PlantConfig>("gear_ration = 50.0\n").unwrap_err();
    assert!(err.to_string().contains("gear_ration"), "{err}");
}

/// Real-time budget of one 1 ms control step (100 sub-steps). Run in release:
/// `cargo test --release -p hiprehab-core --test plant -- --ignored --nocapture`.
#[test]
#[ignore = "timing; run in release"]
fn timing_one_ms_step() {
    let mut p = MotorPlant::new(PlantConfig::default());
    let n = 20_000;
    let t0 = std::time::Instant::now();
    for k in 0..n {
        let u = if (k / 500) % 2 == 0 { 18.0 } else { -18.0 };
        p.step(std::hint::black_box(u), DT_S, std::hint::black_box(0.5));
    }
    let per_step_ns = t0.elapsed().as_nanos() as f64 / n as f64;
    println!("MotorPlant::step(1 ms, 100 sub-steps): {per_step_ns:.0} ns/step");
    assert!(p.joint_angle_rad().is_finite());
    assert!(per_step_ns < 1e6, "slower than real time: {per_step_ns} ns");
}
