//! `SpeedPredictor`: the speed the CiA 402 master's back-EMF term is evaluated at
//! (docs/PROTOCOL.md §9.5), checked on the sampled loop it exists for: a drive in cyclic
//! synchronous torque (an ideal current loop: the commanded torque held from one SYNC to the
//! next) on the motor + load inertia, the master converting a held voltage into that torque from
//! the answers' speed (the difference of the last two positions, one SYNC old).

use hiprehab_bus::cia402::{SpeedPredictor, TorqueScale};

// The configured motor (config/hiprehab.toml [plant], Table 3): k_t = k_e = 0.0026 V/rpm in SI,
// R = 3.42 Ω, J_m = 1.2e-6 + 0.05/100² kg·m², gear 100: τ_mech = J_m·R/(k_t·k_e) ≈ 34.4 ms.
const K: f64 = 0.0026 * 60.0 / (2.0 * std::f64::consts::PI);
const R_OHM: f64 = 3.42;
const J_M: f64 = 1.2e-6 + 0.05 / 1e4;
const GEAR: f64 = 100.0;

fn scale() -> TorqueScale {
    TorqueScale {
        rated_torque_mnm: 57,
        rated_current_ma: 2300,
        max_torque_permille: 30_000,
        torque_constant_nm_per_a: K,
        back_emf_v_s_per_rad: K,
        resistance_ohm: R_OHM,
        gear_ratio: GEAR,
    }
}

/// The motor speed (rad/s, motor side) at every SYNC of `periods` periods of `period_s`, the
/// master commanding `volts` throughout; answers are lost at the SYNCs in `lost` (the master
/// then still sees the last answer). `predict`: evaluate the back-EMF at the predictor's speed,
/// else at the last measured one (the conversion without it).
fn run(period_s: f64, periods: usize, volts: f64, lost: &[usize], predict: bool) -> Vec<f64> {
    let s = scale();
    let mut p = SpeedPredictor::new(period_s, J_M, GEAR);
    assert!(p.is_valid());
    let (mut omega, mut theta) = (0.0_f64, 0.0_f64); // motor side, at the SYNC
    let mut answered: Option<(u64, f64, f64)> = None; // (sample, joint angle, joint speed)
    let mut torque = 0.0_f64;
    let mut out = Vec::with_capacity(periods);
    for n in 0..periods {
        // SYNC n: the drive takes the command sent before it and answers its position (unless
        // lost).
        p.on_sync(n as u64);
        if !lost.contains(&n) {
            // As motor-io's link: the angle difference over the cycles between the two answers.
            let joint = theta / GEAR;
            let v = answered.map_or(0.0, |(k, prev, _)| {
                (joint - prev) / ((n as u64 - k) as f64 * period_s)
            });
            answered = Some((n as u64, joint, v));
        }
        // Between SYNC n and n+1 the master computes the torque that acts from SYNC n+1 on.
        let (sample, measured) = answered.map_or((None, 0.0), |(k, _, v)| (Some(k), v));
        let w = if predict {
            p.joint_velocity_rad_s(sample, measured)
        } else {
            measured
        };
        let (permille, _) = s.volts_to_target_torque(volts, w);
        let next = s.torque_nm(permille);
        p.commanded(next);
        // The period [n, n+1] runs on the torque sent before SYNC n.
        theta += omega * period_s + 0.5 * torque / J_M * period_s * period_s;
        omega += torque / J_M * period_s;
        torque = next;
        out.push(omega);
    }
    out
}

fn no_load_speed(volts: f64) -> f64 {
    volts / K
}

#[test]
fn at_twenty_hertz_the_sampled_back_emf_diverges_without_the_prediction_and_settles_with_it() {
    // T = 50 ms > τ_mech: the measured speed's 1.5 periods of delay make the back-EMF term a
    // loop of its own (the canopen VM test's 10 Hz oscillation).
    let w0 = no_load_speed(2.0);
    let without = run(0.05, 60, 2.0, &[], false);
    let peak = without.iter().fold(0.0_f64, |m, w| m.max(w.abs()));
    assert!(peak > 3.0 * w0, "without prediction peak {peak} vs {w0}");
    let with = run(0.05, 60, 2.0, &[], true);
    let last = with[with.len() - 1];
    assert!(
        (last - w0).abs() < 0.01 * w0,
        "with prediction ends at {last}, the voltage motor's {w0}"
    );
    let peak = with.iter().fold(0.0_f64, |m, w| m.max(w.abs()));
    assert!(peak < 1.5 * w0, "with prediction peak {peak}");
}

#[test]
fn at_one_kilohertz_both_settle_at_the_voltage_motors_speed() {
    let w0 = no_load_speed(3.0);
    for predict in [false, true] {
        let w = run(0.001, 400, 3.0, &[], predict);
        let last = w[w.len() - 1];
        assert!((last - w0).abs() < 0.01 * w0, "{predict}: {last} vs {w0}");
    }
}

#[test]
fn a_gap_of_answers_decays_the_torque_as_the_voltage_motors_current_would() {
    // 250 Hz, the answers lost for 30 periods (120 ms) from the start: held at the last measured
    // speed (rest), the torque of 6 V would stay at its stall value and the motor would pass the
    // voltage motor's no-load speed; predicted, it approaches it from below.
    let w0 = no_load_speed(6.0);
    let lost: Vec<usize> = (2..32).collect();
    let without = run(0.004, 32, 6.0, &lost, false);
    assert!(
        without[31] > 1.5 * w0,
        "without prediction {} vs {w0}",
        without[31]
    );
    let with = run(0.004, 32, 6.0, &lost, true);
    assert!(
        with.iter().all(|&w| w <= 1.001 * w0),
        "with prediction {with:?}"
    );
    // After 120 ms ≈ 3.5 τ_mech, within 10 % of the no-load speed (the exact motor: 97 %).
    assert!(with[31] > 0.9 * w0, "with prediction {}", with[31]);
}

#[test]
fn the_prediction_adds_the_torques_the_drive_held_since_the_measurement() {
    let mut p = SpeedPredictor::new(0.001, J_M, GEAR);
    // Before any SYNC there is nothing to add.
    assert_eq!(p.joint_velocity_rad_s(Some(0), 0.5), 0.5);
    let per = |nm: f64| 0.001 / J_M * nm / GEAR; // joint rad/s per N·m held for a period
    p.commanded(0.01);
    p.on_sync(1); // the drive holds 0.01 N·m over [1, 2]
    let a = p.joint_velocity_rad_s(Some(1), 0.5);
    // Half of [0, 1] (nothing held) and [1, 2].
    assert!((a - (0.5 + per(0.01))).abs() < 1e-12, "{a}");
    p.commanded(0.02);
    p.on_sync(2);
    // No answer since SYNC 1: [1, 2] and [2, 3] on top of it.
    let b = p.joint_velocity_rad_s(Some(1), 0.5);
    assert!((b - (0.5 + per(0.03))).abs() < 1e-12, "{b}");
    // The answer of SYNC 2: half of [1, 2], then [2, 3].
    let c = p.joint_velocity_rad_s(Some(2), -0.25);
    assert!((c - (-0.25 + per(0.5 * 0.01 + 0.02))).abs() < 1e-12, "{c}");
    // A SYNC without a new command: the drive holds the last one again; two commands in one
    // period: only the last counts.
    p.on_sync(3);
    p.commanded(0.5);
    p.commanded(-0.04);
    p.on_sync(4);
    let d = p.joint_velocity_rad_s(Some(4), 0.0);
    assert!((d - per(0.5 * 0.02 - 0.04)).abs() < 1e-12, "{d}");
    // SYNCs not recorded (6, 7) held the same torque as the one recorded after them.
    p.on_sync(8);
    let e = p.joint_velocity_rad_s(Some(4), 0.0);
    assert!((e - per(0.5 * 0.02 - 0.04 * 5.0)).abs() < 1e-12, "{e}");
    // An answer older than the history counts the history only.
    for s in 9..(SpeedPredictor::HISTORY as u64 + 40) {
        p.on_sync(s);
    }
    let f = p.joint_velocity_rad_s(Some(1), 0.0);
    let n = (SpeedPredictor::HISTORY - 1) as f64; // the last HISTORY - 1 SYNCs, all at -0.04
    assert!(
        (f - per(-0.04 * n)).abs() < 1e-9,
        "{f} vs {}",
        per(-0.04 * n)
    );
    p.reset();
    assert_eq!(p.joint_velocity_rad_s(Some(1), 0.25), 0.25);
    assert!(!SpeedPredictor::new(0.0, J_M, GEAR).is_valid());
    assert!(!SpeedPredictor::new(0.001, f64::NAN, GEAR).is_valid());
}
