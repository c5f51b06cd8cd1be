//! The paper's simulation results, qualitatively: fuzzy PD beats PD (Fig. 9/10), every motor's
//! error after the first period is under 0.5° (Table 4), motor 2 does not move in flexion.

use hiprehab::config::Config;
use hiprehab::kinematics::Leg;
use hiprehab::sim;
use hiprehab::trajectory::Axis;

#[test]
fn fig9_fuzzy_pd_responds_faster_with_less_overshoot_than_pd() {
    let cfg = Config::default();
    let r = sim::fig9(&cfg, 4.0);
    eprintln!("PD    {:?}", r.pd_metrics);
    eprintln!("fuzzy {:?}", r.fuzzy_metrics);
    assert!(r.fuzzy_metrics.overshoot_deg < r.pd_metrics.overshoot_deg);
    assert!(r.fuzzy_metrics.catch_up_s < r.pd_metrics.catch_up_s);
    assert!(r.fuzzy_metrics.peak_error_deg < r.pd_metrics.peak_error_deg);
    assert!(r.fuzzy_metrics.iae_deg_s < r.pd_metrics.iae_deg_s);
}

#[test]
fn table4_errors_after_the_first_period_are_under_half_a_degree() {
    let cfg = Config::default();
    for leg in [Leg::Right, Leg::Left] {
        let motions = sim::table4(&cfg, leg).unwrap();
        for m in &motions {
            for (i, mm) in m.metrics.iter().enumerate() {
                eprintln!("{leg:?} {:?} motor {}: {:?}", m.axis, i + 1, mm);
                assert!(mm.max_error_after_first_period_deg < 0.5, "{leg:?} {:?} motor {}: {mm:?}", m.axis, i + 1);
            }
            if m.axis == Axis::X {
                assert_eq!(m.metrics[1].max_error_deg, 0.0, "motor 2 must not move in flexion");
            }
            // FK of the measured joints follows the reference pose.
            for r in &m.records[1000..] {
                for k in 0..3 {
                    assert!((r.pose_fk[k] - r.pose_ref[k]).abs().to_degrees() < 1.0);
                }
            }
        }
    }
}
