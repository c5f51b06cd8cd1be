//! The paper's simulation results on the stack's timing (feedback age, command delay):
//! - the 1 kHz preset tracks Table 4 within half of every paper cell, without a limit cycle
//!   (saturation, RMS current, spectral power above 50 Hz bounded), motor 2 still in flexion;
//! - the literal preset is the limit cycle the loop analysis predicts, and these figures show it;
//! - Fig. 9/10: the fuzzy adaptation beats plain PD with the same gains, in both presets.

use hiprehab_core::analysis::LoopTiming;
use hiprehab_core::config::Config;
use hiprehab_core::controller::ControllerConfig;
use hiprehab_core::kinematics::Leg;
use hiprehab_core::quality::{compare_deg, PaperMotion};
use hiprehab_core::sim;
use hiprehab_core::trajectory::{Axis, Sine};

/// Table 4's motion period, s.
const PERIOD_S: f64 = 1.0;

/// Limit-cycle bounds of issue 10: saturated moving samples, RMS current while moving (rated
/// current, Table 3), spectral power of the command above 50 Hz.
const MAX_SATURATION_FRAC: f64 = 0.01;
const MAX_RMS_CURRENT_A: f64 = 2.3;
const MAX_HF_POWER_FRAC: f64 = 0.05;

fn cfg_with(ctrl: ControllerConfig) -> Config {
    Config {
        controller: ctrl,
        ..Default::default()
    }
}

#[test]
fn tuned_preset_tracks_table4_within_half_the_paper_cells_without_a_limit_cycle() {
    let cfg = Config::default();
    let dt = cfg.robot.period_s;
    for leg in [Leg::Right, Leg::Left] {
        let motions = sim::table4(&cfg, leg).unwrap();
        for m in &motions {
            let which = PaperMotion::from_axis_index(m.axis.index()).unwrap();
            for i in 0..3 {
                let q =
                    sim::motor_quality(&m.records, i, Some(PERIOD_S), dt, cfg.controller.u_max_v);
                let tracking = q.tracking_deg.expect("two whole periods");
                let cell = compare_deg(tracking, which.paper()[i].max_error_deg);
                eprintln!(
                    "{leg:?} {} motor {}: {tracking:.4}° vs paper {} → {:?}; {q:?}",
                    which.name(),
                    i + 1,
                    cell.paper_deg,
                    cell.ratio
                );
                assert!(
                    cell.within_half,
                    "{leg:?} {} motor {}: {tracking}° not within half of {}°",
                    which.name(),
                    i + 1,
                    cell.bound_deg
                );
                if m.axis == Axis::X && i == 1 {
                    assert_eq!(
                        m.metrics[1].max_error_deg, 0.0,
                        "motor 2 must not move in flexion"
                    );
                    continue;
                }
                // The paper's motion starts at full speed (a step of the reference rate at t = 0,
                // which no motor follows): the first 25 ms may saturate; after them, nothing may
                // beyond the bound. (The stack's shaper limits acceleration, so its tests count
                // every moving sample.)
                let start_sat = m
                    .records
                    .iter()
                    .filter(|r| r.saturated[i])
                    .map(|r| r.t_s)
                    .fold(0.0, f64::max);
                let steady: Vec<_> = m
                    .records
                    .iter()
                    .filter(|r| r.t_s >= 0.025)
                    .copied()
                    .collect();
                let sat =
                    sim::motor_quality(&steady, i, Some(PERIOD_S), dt, cfg.controller.u_max_v)
                        .saturation_frac
                        .unwrap();
                assert!(
                    start_sat < 0.025 || sat > 0.0,
                    "{leg:?} {} motor {}: saturated at {start_sat} s",
                    which.name(),
                    i + 1
                );
                let rms = q.rms_current_moving_a.unwrap();
                let hf = q.hf_power_frac.unwrap();
                assert!(
                    sat < MAX_SATURATION_FRAC,
                    "{leg:?} {} motor {}: saturated {:.2} %",
                    which.name(),
                    i + 1,
                    sat * 100.0
                );
                assert!(
                    rms <= MAX_RMS_CURRENT_A,
                    "{leg:?} {} motor {}: RMS current {rms} A",
                    which.name(),
                    i + 1
                );
                assert!(
                    hf < MAX_HF_POWER_FRAC,
                    "{leg:?} {} motor {}: {:.2} % of the command's power above 50 Hz",
                    which.name(),
                    i + 1,
                    hf * 100.0
                );
            }
            // FK of the measured joints follows the pose reference (the measurement is the
            // feedback age older than the reference: 188 °/s × 0.7 ms ≈ 0.13° of lag).
            for r in m.records.iter().filter(|r| r.t_s > PERIOD_S) {
                for k in 0..3 {
                    assert!((r.pose_fk[k] - r.pose_ref[k]).abs().to_degrees() < 0.3);
                }
            }
        }
    }
}

/// The literal preset: what the issue measured (a saturated limit cycle), caught by the figures.
#[test]
fn literal_preset_is_a_saturated_limit_cycle_and_the_figures_catch_it() {
    let cfg = cfg_with(ControllerConfig::paper_literal());
    let dt = cfg.robot.period_s;
    let motions = sim::table4(&cfg, Leg::Right).unwrap();
    let flexion = &motions[0];
    let q = sim::motor_quality(&flexion.records, 0, Some(PERIOD_S), dt, 24.0);
    eprintln!("literal flexion motor 1: {q:?}");
    assert!(q.saturation_frac.unwrap() > 0.3, "{q:?}");
    assert!(q.rms_current_moving_a.unwrap() > MAX_RMS_CURRENT_A, "{q:?}");
    assert!(q.hf_power_frac.unwrap() > MAX_HF_POWER_FRAC, "{q:?}");
}

/// Holding still after a motion: no oscillation (the literal preset's hold was ±24 V at
/// 90–140 Hz).
#[test]
fn tuned_preset_holds_still_after_a_motion_quietly() {
    let cfg = Config::default();
    let dt = cfg.robot.period_s;
    // One period of the paper's motor reference, then hold at its end value: a sine whose
    // amplitude is zero after 4 s is the same as holding 0 rad.
    let motion = Sine::paper_motor_reference();
    let timing = LoopTiming::stack(dt);
    let recs = sim::run_joint_reference(&cfg, cfg.controller, motion, 4.0, &timing);
    let hold = sim::run_joint_reference(
        &cfg,
        cfg.controller,
        Sine {
            amplitude_rad: 0.0,
            ..motion
        },
        2.0,
        &timing,
    );
    for recs in [&recs[..], &hold[..]] {
        let tail = &recs[recs.len() / 2..];
        let u_rms =
            (tail.iter().map(|r| r.u_v[0] * r.u_v[0]).sum::<f64>() / tail.len() as f64).sqrt();
        let i_rms = (tail
            .iter()
            .map(|r| r.current_a[0] * r.current_a[0])
            .sum::<f64>()
            / tail.len() as f64)
            .sqrt();
        assert!(
            tail.iter().all(|r| !r.saturated[0]),
            "saturated while holding"
        );
        assert!(i_rms < MAX_RMS_CURRENT_A, "{i_rms} A");
        eprintln!("u rms {u_rms:.3} V, i rms {i_rms:.3} A");
    }
    let q = sim::motor_quality(&hold, 0, None, dt, 24.0);
    assert!(
        q.hf_power_frac.is_none_or(|f| f < MAX_HF_POWER_FRAC),
        "{q:?}"
    );
}

#[test]
fn fig9_fuzzy_adaptation_beats_plain_pd_with_the_same_gains() {
    for (name, ctrl) in [
        ("tuned", ControllerConfig::tuned_1khz()),
        ("literal", ControllerConfig::paper_literal()),
    ] {
        let cfg = cfg_with(ctrl);
        let r = sim::fig9(&cfg, 8.0);
        eprintln!("{name}: PD    {:?}", r.pd_metrics);
        eprintln!("{name}: fuzzy {:?}", r.fuzzy_metrics);
        assert!(r.fuzzy_metrics.iae_deg_s < r.pd_metrics.iae_deg_s, "{name}");
        assert!(
            r.fuzzy_metrics.peak_error_deg < r.pd_metrics.peak_error_deg,
            "{name}"
        );
        assert!(
            r.fuzzy_metrics.catch_up_s <= r.pd_metrics.catch_up_s,
            "{name}"
        );
        assert!(
            r.fuzzy_metrics.overshoot_deg <= r.pd_metrics.overshoot_deg,
            "{name}"
        );
    }
}
