//! Public-API tests of the fuzzy engine and the per-motor controller.

use hiprehab_core::controller::{
    ControlMode, ControlOutput, ControllerConfig, ControllerConfigError, MotorController,
};
use hiprehab_core::fuzzy::{self, RuleTable, Term, KD_RULES, KP_RULES};

// ---------------------------------------------------------------------------------------------
// Fuzzy engine
// ---------------------------------------------------------------------------------------------

/// Tables 1 and 2 exactly as printed in the paper (rows E = NB..PB, columns Ec = NB..PB;
/// the paper's "ZE" written as ZO).
const TABLE1_TEXT: [&str; 7] = [
    "PB PB PM PM PS PM PB",
    "PB PB PM PM PS PM PM",
    "PM PM PS PS ZO PS PM",
    "NS NS NS NS NS NS NS",
    "PM PS ZO PS PS PM PM",
    "PM PM PS PS PM PM PB",
    "PB PM PS PM PM PB PB",
];
const TABLE2_TEXT: [&str; 7] = [
    "PB PM PS PB PS ZO NB",
    "PB PB PM PS ZO NS NB",
    "PB PM PM PS ZO NM NB",
    "ZO ZO ZO ZO ZO ZO ZO",
    "NB NM ZO PS PM PM PB",
    "NB NS ZO PS PM PB PB",
    "NB ZO PS PM PS PM PB",
];

fn parse_term(s: &str) -> Term {
    match s {
        "NB" => Term::NB,
        "NM" => Term::NM,
        "NS" => Term::NS,
        "ZO" | "ZE" => Term::ZO,
        "PS" => Term::PS,
        "PM" => Term::PM,
        "PB" => Term::PB,
        other => panic!("unknown term {other}"),
    }
}

fn assert_table_matches(table: &RuleTable, text: &[&str; 7]) {
    for (i, row) in text.iter().enumerate() {
        let cells: Vec<Term> = row.split_whitespace().map(parse_term).collect();
        assert_eq!(cells.len(), 7);
        for (k, cell) in cells.iter().enumerate() {
            assert_eq!(table[i][k], *cell, "row {i} column {k}");
        }
    }
}

#[test]
fn rule_tables_match_the_paper() {
    assert_table_matches(&KP_RULES, &TABLE1_TEXT);
    assert_table_matches(&KD_RULES, &TABLE2_TEXT);
}

fn mirrored_row(table: &RuleTable, row: usize) -> [Term; 7] {
    let mut r = table[row];
    r.reverse();
    r
}

#[test]
fn mirror_symmetry_facts_from_the_tables() {
    // Facts read off the tables: for ΔKd, rows NS/PS and NM/PM are mirror images (column order
    // reversed); for ΔKp, rows NS/PS and NB/PB are.
    assert_eq!(mirrored_row(&KD_RULES, 1), KD_RULES[5]);
    assert_eq!(mirrored_row(&KD_RULES, 2), KD_RULES[4]);
    assert_eq!(mirrored_row(&KP_RULES, 2), KP_RULES[4]);
    assert_eq!(mirrored_row(&KP_RULES, 0), KP_RULES[6]);
    // ... and one that does not hold (so the checks below are not vacuous): ΔKp NM vs PM.
    assert_ne!(mirrored_row(&KP_RULES, 1), KP_RULES[5]);

    // Hence u_kd(E, Ec) = u_kd(-E, -Ec) for |E| <= 2, u_kp(E, Ec) = u_kp(-E, -Ec) for |E| <= 1
    // and for |E| = 3 (the output sets are symmetric, the centroid is exact).
    let mut checked = 0;
    let n = 61;
    for i in 0..n {
        for k in 0..n {
            let e = -3.0 + 6.0 * i as f64 / (n - 1) as f64;
            let ec = -3.0 + 6.0 * k as f64 / (n - 1) as f64 + 0.0123;
            let a = fuzzy::infer(e, ec);
            let b = fuzzy::infer(-e, -ec);
            if e.abs() <= 2.0 {
                assert!(
                    (a.u_kd - b.u_kd).abs() < 1e-12,
                    "kd at ({e},{ec}): {} vs {}",
                    a.u_kd,
                    b.u_kd
                );
                checked += 1;
            }
            if e.abs() <= 1.0 || e.abs() == 3.0 {
                assert!(
                    (a.u_kp - b.u_kp).abs() < 1e-12,
                    "kp at ({e},{ec}): {} vs {}",
                    a.u_kp,
                    b.u_kp
                );
                checked += 1;
            }
        }
    }
    assert!(checked > 2000);
    // Where the tables are not mirror-symmetric the outputs do differ.
    let (a, b) = (fuzzy::infer(-2.0, 0.0), fuzzy::infer(2.0, 0.0));
    assert!((a.u_kp - b.u_kp).abs() > 0.1, "{} vs {}", a.u_kp, b.u_kp);
}

#[test]
fn paper_single_rule_case() {
    let o = fuzzy::infer(0.0, 0.0);
    assert_eq!(o.u_kp, -1.0);
    assert_eq!(o.u_kd, 0.0);
}

#[test]
fn infer_with_uses_the_given_tables() {
    let all_pm: RuleTable = [[Term::PM; 7]; 7];
    let all_ns: RuleTable = [[Term::NS; 7]; 7];
    for &(e, ec) in &[(0.3, -2.2), (-2.9, 1.7), (1.0, 1.0), (10.0, f64::NAN)] {
        let o = fuzzy::infer_with(&all_pm, &all_ns, e, ec);
        assert!((o.u_kp - 2.0).abs() < 1e-12);
        assert!((o.u_kd + 1.0).abs() < 1e-12);
    }
    assert_eq!(
        fuzzy::infer_with(&KP_RULES, &KD_RULES, 1.7, -0.4),
        fuzzy::infer(1.7, -0.4)
    );
}

#[test]
fn surface_covers_universe_and_stays_bounded() {
    let mut n = 0;
    fuzzy::surface(31, |e, ec, kp, kd| {
        assert!((-3.0..=3.0).contains(&e) && (-3.0..=3.0).contains(&ec));
        assert!((-3.0..=3.0).contains(&kp) && (-3.0..=3.0).contains(&kd));
        n += 1;
    });
    assert_eq!(n, 31 * 31);
}

// ---------------------------------------------------------------------------------------------
// Controller configuration
// ---------------------------------------------------------------------------------------------

#[test]
fn toml_round_trip() {
    let cfg = ControllerConfig {
        mode: ControlMode::Pd,
        kp0_v_per_rad: 1234.5,
        kd0_v_per_rad_s: 0.1 + 0.2,
        derivative_cutoff_hz: 0.0,
        velocity_ff_v_per_rad_s: 1.0 / 3.0,
        ..ControllerConfig::paper_literal()
    };
    let text = toml::to_string(&cfg).unwrap();
    assert!(text.contains("mode = \"pd\""), "{text}");
    let back: ControllerConfig = toml::from_str(&text).unwrap();
    assert_eq!(back, cfg);

    let d = ControllerConfig::paper_literal();
    let back: ControllerConfig = toml::from_str(&toml::to_string(&d).unwrap()).unwrap();
    assert_eq!(back, d);
}

#[test]
fn toml_partial_defaults_and_unknown_fields() {
    let c: ControllerConfig = toml::from_str("mode = \"fuzzy_pd\"\nu_max_v = 12.0\n").unwrap();
    assert_eq!(
        c,
        ControllerConfig {
            u_max_v: 12.0,
            ..ControllerConfig::default()
        }
    );
    let c: ControllerConfig = toml::from_str("").unwrap();
    assert_eq!(c, ControllerConfig::default());
    assert!(
        toml::from_str::<ControllerConfig>("kp0 = 1.0\n").is_err(),
        "unknown field accepted"
    );
    assert!(toml::from_str::<ControllerConfig>("mode = \"FuzzyPd\"\n").is_err());
}

fn set_field(cfg: &mut ControllerConfig, field: &str, v: f64) {
    match field {
        "kp0_v_per_rad" => cfg.kp0_v_per_rad = v,
        "kd0_v_per_rad_s" => cfg.kd0_v_per_rad_s = v,
        "kkp_v_per_rad" => cfg.kkp_v_per_rad = v,
        "kkd_v_s_per_rad" => cfg.kkd_v_s_per_rad = v,
        "ke_per_deg" => cfg.ke_per_deg = v,
        "kec_per_deg_s" => cfg.kec_per_deg_s = v,
        "kp_min_v_per_rad" => cfg.kp_min_v_per_rad = v,
        "kp_max_v_per_rad" => cfg.kp_max_v_per_rad = v,
        "kd_min_v_per_rad_s" => cfg.kd_min_v_per_rad_s = v,
        "kd_max_v_per_rad_s" => cfg.kd_max_v_per_rad_s = v,
        "derivative_cutoff_hz" => cfg.derivative_cutoff_hz = v,
        "u_max_v" => cfg.u_max_v = v,
        "velocity_ff_v_per_rad_s" => cfg.velocity_ff_v_per_rad_s = v,
        _ => unreachable!(),
    }
}

const FIELDS: [&str; 13] = [
    "kp0_v_per_rad",
    "kd0_v_per_rad_s",
    "kkp_v_per_rad",
    "kkd_v_s_per_rad",
    "ke_per_deg",
    "kec_per_deg_s",
    "kp_min_v_per_rad",
    "kp_max_v_per_rad",
    "kd_min_v_per_rad_s",
    "kd_max_v_per_rad_s",
    "derivative_cutoff_hz",
    "u_max_v",
    "velocity_ff_v_per_rad_s",
];

#[test]
fn validation_errors_name_the_field() {
    for field in FIELDS {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut c = ControllerConfig::paper_literal();
            set_field(&mut c, field, bad);
            let err = c.validate().unwrap_err();
            assert!(
                matches!(err, ControllerConfigError::NonFinite { .. }),
                "{field}: {err:?}"
            );
            assert_eq!(err.field(), field);
            assert!(err.to_string().contains(field), "{err}");
            assert!(err.to_string().contains("finite"), "{err}");
        }
        let mut c = ControllerConfig::paper_literal();
        set_field(&mut c, field, -1.0);
        let err = c.validate().unwrap_err();
        assert!(
            matches!(err, ControllerConfigError::Negative { .. }),
            "{field}: {err:?}"
        );
        assert_eq!(err.field(), field);
        assert!(
            err.to_string().contains(field) && err.to_string().contains("negative"),
            "{err}"
        );
    }

    let c = ControllerConfig {
        u_max_v: 0.0,
        ..ControllerConfig::paper_literal()
    };
    assert_eq!(
        c.validate().unwrap_err(),
        ControllerConfigError::NotPositive {
            field: "u_max_v",
            value: 0.0
        }
    );

    let c = ControllerConfig {
        kp_min_v_per_rad: 5.0,
        kp_max_v_per_rad: 4.0,
        ..ControllerConfig::paper_literal()
    };
    let err = c.validate().unwrap_err();
    assert_eq!(err.field(), "kp_min_v_per_rad");
    assert!(err.to_string().contains("kp_max_v_per_rad"), "{err}");

    let c = ControllerConfig {
        kd_min_v_per_rad_s: 5.0,
        kd_max_v_per_rad_s: 4.0,
        ..ControllerConfig::paper_literal()
    };
    let err = c.validate().unwrap_err();
    assert_eq!(err.field(), "kd_min_v_per_rad_s");
    assert!(err.to_string().contains("kd_max_v_per_rad_s"), "{err}");

    // Boundary values are accepted.
    let c = ControllerConfig {
        kp_min_v_per_rad: 4.0,
        kp_max_v_per_rad: 4.0,
        derivative_cutoff_hz: 0.0,
        ..ControllerConfig::paper_literal()
    };
    c.validate().unwrap();
    assert!(MotorController::try_new(c, 1e-3).is_ok());
    let bad = ControllerConfig {
        kd0_v_per_rad_s: -3.0,
        ..ControllerConfig::paper_literal()
    };
    assert_eq!(
        MotorController::try_new(bad, 1e-3).unwrap_err().field(),
        "kd0_v_per_rad_s"
    );
}

// ---------------------------------------------------------------------------------------------
// Controller behaviour
// ---------------------------------------------------------------------------------------------

/// PD with Kp = 0, Kd = 1, no saturation: `u_v` equals the (filtered) error derivative.
fn derivative_probe(cutoff_hz: f64, dt_s: f64) -> MotorController {
    let cfg = ControllerConfig {
        mode: ControlMode::Pd,
        kp0_v_per_rad: 0.0,
        kd0_v_per_rad_s: 1.0,
        derivative_cutoff_hz: cutoff_hz,
        u_max_v: 1e12,
        ..ControllerConfig::paper_literal()
    };
    MotorController::try_new(cfg, dt_s).unwrap()
}

#[test]
fn first_step_has_no_derivative_kick() {
    let mut c = MotorController::new(ControllerConfig::paper_literal(), 1e-3);
    let o = c.step(0.002, 0.0, 0.0);
    assert_eq!(o.edot_rad_s, 0.0);
    let o2 = c.step(0.002, 0.0, 0.0);
    assert_eq!(o2.edot_rad_s, 0.0);
    // A jump on the second step does produce a derivative.
    let o3 = c.step(0.004, 0.0, 0.0);
    assert!(o3.edot_rad_s > 0.0);
}

#[test]
fn derivative_filter_dc_gain_is_one() {
    let dt = 1e-3;
    let mut c = derivative_probe(20.0, dt);
    let slope = 0.37; // rad/s
    let mut last = ControlOutput::default();
    for k in 0..2000 {
        last = c.step(slope * k as f64 * dt, 0.0, 0.0);
    }
    assert!(
        (last.edot_rad_s - slope).abs() < 1e-9,
        "{}",
        last.edot_rad_s
    );
    assert!((last.u_v - slope).abs() < 1e-9);
}

/// Amplitude of the component at `theta` rad/sample of `y` (integer number of periods).
fn amplitude(y: &[f64], theta: f64) -> f64 {
    let (mut s, mut c) = (0.0, 0.0);
    for (k, v) in y.iter().enumerate() {
        s += v * (theta * k as f64).sin();
        c += v * (theta * k as f64).cos();
    }
    2.0 * (s * s + c * c).sqrt() / y.len() as f64
}

fn filtered_vs_raw(cutoff_hz: f64, f_hz: f64, dt: f64) -> f64 {
    let mut filt = derivative_probe(cutoff_hz, dt);
    let mut raw = derivative_probe(0.0, dt);
    let theta = core::f64::consts::TAU * f_hz * dt;
    let per = (1.0 / (f_hz * dt)).round() as usize;
    let settle = 20 * per;
    let n = 20 * per;
    let (mut yf, mut yr) = (Vec::new(), Vec::new());
    for k in 0..settle + n {
        let meas = -1e-3 * (theta * k as f64).sin();
        let a = filt.step(0.0, 0.0, meas);
        let b = raw.step(0.0, 0.0, meas);
        if k >= settle {
            yf.push(a.u_v);
            yr.push(b.u_v);
        }
    }
    // Phase reference is shifted by `settle`, irrelevant for the amplitude.
    amplitude(&yf, theta) / amplitude(&yr, theta)
}

#[test]
fn derivative_filter_attenuates_above_cutoff() {
    let dt = 1e-4;
    let fc = 200.0;
    let a = (-core::f64::consts::TAU * fc * dt).exp();
    let expect = |f_hz: f64| {
        let th = core::f64::consts::TAU * f_hz * dt;
        (1.0 - a) / (1.0 - 2.0 * a * th.cos() + a * a).sqrt()
    };
    let low = filtered_vs_raw(fc, 20.0, dt);
    let at = filtered_vs_raw(fc, 200.0, dt);
    let high = filtered_vs_raw(fc, 2000.0, dt);
    assert!(low > 0.99, "{low}");
    assert!((at - core::f64::consts::FRAC_1_SQRT_2).abs() < 0.02, "{at}");
    assert!(high < 0.12, "{high}");
    for (got, f) in [(low, 20.0), (at, 200.0), (high, 2000.0)] {
        assert!(
            (got - expect(f)).abs() < 2e-3 * expect(f).max(0.1),
            "{f} Hz: {got} vs {}",
            expect(f)
        );
    }
}

#[test]
fn pd_mode_equals_hand_computation_with_saturation() {
    let dt = 1e-3;
    let cfg = ControllerConfig {
        derivative_cutoff_hz: 0.0,
        ..ControllerConfig::paper_pd()
    };
    let mut c = MotorController::try_new(cfg, dt).unwrap();
    let refs = [0.0, 0.001, 0.003, 0.004, 0.0045, 0.02, 0.02];
    let meas = [0.0, 0.0, 0.001, 0.003, 0.0045, 0.004, 0.02];
    let mut e_prev: Option<f64> = None;
    for (r, m) in refs.iter().zip(meas) {
        let o = c.step(*r, 0.0, m);
        let e = r - m;
        let edot = e_prev.map_or(0.0, |p| (e - p) / dt);
        let u = 2200.0 * e + 200.0 * edot;
        assert!((o.u_unsat_v - u).abs() < 1e-9, "{} vs {u}", o.u_unsat_v);
        assert!((o.u_v - u.clamp(-24.0, 24.0)).abs() < 1e-9);
        assert_eq!(o.saturated, u.abs() > 24.0);
        e_prev = Some(e);
    }
}

#[test]
fn effective_gains_stay_in_bounds_for_any_input() {
    let mut c = MotorController::new(ControllerConfig::paper_literal(), 1e-3);
    let mut seed = 0x1234_5678_9abc_def0u64;
    let mut next = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let cfg = *c.config();
    let mut kd_hit_zero = false;
    for _ in 0..20_000 {
        let o = c.step(0.2 * next(), 5.0 * next(), 0.2 * next());
        assert!(o.u_v.abs() <= cfg.u_max_v);
        assert!(o.kp_v_per_rad >= cfg.kp_min_v_per_rad && o.kp_v_per_rad <= cfg.kp_max_v_per_rad);
        assert!(o.kd_v_per_rad_s >= 0.0 && o.kd_v_per_rad_s <= cfg.kd_max_v_per_rad_s);
        kd_hit_zero |= o.kd_v_per_rad_s == 0.0;
    }
    // With Kkd = 200 and U_kd down to -8/3, Kd0 + ΔKd goes below zero: the clamp is exercised.
    assert!(kd_hit_zero);
}

// ---------------------------------------------------------------------------------------------
// Closed-loop smoke check: double integrator with input delay
// ---------------------------------------------------------------------------------------------

/// `θ'' = b·u(t − delay)` (rad/s² per V), semi-implicit Euler with sub-steps, zero-order hold on u.
struct DelayedDoubleIntegrator {
    b_rad_s2_per_v: f64,
    theta_rad: f64,
    omega_rad_s: f64,
    delay: [f64; 8],
    delay_steps: usize,
    head: usize,
}

impl DelayedDoubleIntegrator {
    fn new(b_rad_s2_per_v: f64, delay_steps: usize) -> Self {
        assert!(delay_steps < 8);
        Self {
            b_rad_s2_per_v,
            theta_rad: 0.0,
            omega_rad_s: 0.0,
            delay: [0.0; 8],
            delay_steps,
            head: 0,
        }
    }

    fn advance(&mut self, u_v: f64, dt_s: f64) {
        self.delay[self.head] = u_v;
        let applied = self.delay[(self.head + 8 - self.delay_steps) % 8];
        self.head = (self.head + 1) % 8;
        let sub = 10;
        let h = dt_s / sub as f64;
        for _ in 0..sub {
            self.omega_rad_s += self.b_rad_s2_per_v * applied * h;
            self.theta_rad += self.omega_rad_s * h;
        }
    }
}

struct RunStats {
    max_abs_e_rad: f64,
    max_abs_e_late_rad: f64,
    max_abs_theta_rad: f64,
    saturated_steps: usize,
}

fn run_closed_loop(
    cfg: ControllerConfig,
    reference: impl Fn(f64) -> (f64, f64),
    t_end_s: f64,
    late_from_s: f64,
) -> RunStats {
    let dt = 1e-3;
    let mut ctl = MotorController::try_new(cfg, dt).unwrap();
    let mut plant = DelayedDoubleIntegrator::new(0.5, 2);
    let steps = (t_end_s / dt).round() as usize;
    let mut st = RunStats {
        max_abs_e_rad: 0.0,
        max_abs_e_late_rad: 0.0,
        max_abs_theta_rad: 0.0,
        saturated_steps: 0,
    };
    for k in 0..steps {
        let t = k as f64 * dt;
        let (r, rv) = reference(t);
        let o = ctl.step(r, rv, plant.theta_rad);
        assert!(o.u_v.is_finite() && o.u_v.abs() <= cfg.u_max_v);
        plant.advance(o.u_v, dt);
        st.max_abs_e_rad = st.max_abs_e_rad.max(o.e_rad.abs());
        if t >= late_from_s {
            st.max_abs_e_late_rad = st.max_abs_e_late_rad.max(o.e_rad.abs());
        }
        st.max_abs_theta_rad = st.max_abs_theta_rad.max(plant.theta_rad.abs());
        st.saturated_steps += o.saturated as usize;
    }
    st
}

/// The paper's reference: 15° sin(0.5πt).
fn paper_sine(t: f64) -> (f64, f64) {
    let a = 15f64.to_radians();
    let w = 0.5 * core::f64::consts::PI;
    (a * (w * t).sin(), a * w * (w * t).cos())
}

#[test]
fn fuzzy_pd_tracks_the_paper_sine_on_a_delayed_double_integrator() {
    let fz = run_closed_loop(ControllerConfig::paper_literal(), paper_sine, 12.0, 2.0);
    let pd = run_closed_loop(ControllerConfig::paper_pd(), paper_sine, 12.0, 2.0);
    for (name, st) in [("fuzzy", &fz), ("pd", &pd)] {
        // Initial transient: the plant starts at rest while θ̇_ref(0) = 23.6 °/s.
        assert!(
            st.max_abs_e_rad < 1f64.to_radians(),
            "{name}: |e| {}°",
            st.max_abs_e_rad.to_degrees()
        );
        assert!(
            st.max_abs_theta_rad < 1.2 * 15f64.to_radians(),
            "{name}: |θ| {}",
            st.max_abs_theta_rad
        );
        assert!(
            st.max_abs_e_late_rad < 0.1f64.to_radians(),
            "{name}: late |e| {}°",
            st.max_abs_e_late_rad.to_degrees()
        );
    }
}

#[test]
fn fuzzy_pd_step_response_settles() {
    // Smoke check only: bounded and settling. On this undamped plant the paper rules overshoot a
    // large step: while E is large and Ec = NB (error shrinking fast) table 2 gives ΔKd = NB, and
    // with Kkd = 200 V·s/rad this drives Kd to its floor (0), so braking only starts near E = ZO.
    let target = 5f64.to_radians();
    let fz = run_closed_loop(
        ControllerConfig::paper_literal(),
        |_| (target, 0.0),
        4.0,
        2.0,
    );
    let pd = run_closed_loop(ControllerConfig::paper_pd(), |_| (target, 0.0), 4.0, 2.0);
    for (name, st) in [("fuzzy", &fz), ("pd", &pd)] {
        assert!(
            st.saturated_steps > 0,
            "{name}: a 5° step must saturate the 24 V output"
        );
        assert!(
            st.max_abs_theta_rad < 2.0 * target,
            "{name}: overshoot {}°",
            st.max_abs_theta_rad.to_degrees()
        );
        assert!(
            st.max_abs_e_late_rad < 0.01f64.to_radians(),
            "{name}: late |e| {}°",
            st.max_abs_e_late_rad.to_degrees()
        );
    }
    assert!(
        pd.max_abs_theta_rad < 1.01 * target,
        "pd overshoot {}°",
        pd.max_abs_theta_rad.to_degrees()
    );
}
