//! `hiprehab analyze`: the discrete-time loop analysis of one motor ([`hiprehab_core::analysis`]) for
//! a controller preset at the stack's timing — margins, crossovers, bandwidth, closed-loop poles,
//! over the whole fuzzy gain range — with a Bode plot PNG and a JSON report.

use std::path::Path;

use anyhow::{Context, Result};
use hiprehab_core::analysis::{self, LoopTiming, RangeReport};
use hiprehab_core::config::Config;
use hiprehab_core::controller::ControllerConfig;
use hiprehab_log::bode::{plot_bode, BodeCurve};

/// Margin requirement of the 1 kHz loop (issue 10): gain margin, dB.
pub const REQUIRED_GAIN_MARGIN_DB: f64 = 6.0;
/// Margin requirement of the 1 kHz loop: phase margin, degrees.
pub const REQUIRED_PHASE_MARGIN_DEG: f64 = 45.0;

/// Which controller to analyse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// The `[controller]` section of the configuration.
    Configured,
    /// The paper's preset taken literally (Kp0 2200, Kd0 200, …).
    PaperLiteral,
    /// The paper's plain PD taken literally.
    PaperPd,
}

impl Preset {
    fn controller(self, cfg: &Config) -> ControllerConfig {
        match self {
            Preset::Configured => cfg.controller,
            Preset::PaperLiteral => ControllerConfig::paper_literal(),
            Preset::PaperPd => ControllerConfig::paper_pd(),
        }
    }
}

fn fmt_margin(v: f64, unit: &str) -> String {
    if v.is_infinite() {
        "∞".into()
    } else {
        format!("{v:.1} {unit}")
    }
}

fn row(name: &str, m: &analysis::LoopMargins) -> String {
    format!(
        "  {name:<18} Kp {:>7.1} Kd {:>6.2}  {:<8} GM {:>8} @ {:>6.1} Hz  PM {:>7} @ {:>5.1} Hz  bw {:>5.1} Hz  Ms {:.2}  |p|max {:.3}",
        m.kp_v_per_rad,
        m.kd_v_per_rad_s,
        if m.stable { "stable" } else { "UNSTABLE" },
        fmt_margin(m.gain_margin_db, "dB"),
        m.phase_crossover_hz,
        fmt_margin(m.phase_margin_deg, "°"),
        m.gain_crossover_hz,
        m.bandwidth_hz,
        m.sensitivity_peak,
        m.max_pole_radius
    )
}

/// Runs the analysis, prints it, writes `bode.png` and `analysis.json` into `out`. Returns
/// whether the requirement holds.
pub fn analyze(
    cfg: &Config,
    preset: Preset,
    timing: LoopTiming,
    out: &Path,
    as_json: bool,
) -> Result<bool> {
    let ctrl = preset.controller(cfg);
    ctrl.validate().context("controller")?;
    let report: RangeReport = analysis::analyze_range(&ctrl, &cfg.plant, &timing)?;
    let ok = report.meets(REQUIRED_GAIN_MARGIN_DB, REQUIRED_PHASE_MARGIN_DEG);
    let vpc = analysis::kd_volts_per_count(&ctrl, &cfg.plant, timing.period_s);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    // Bode: nominal and the four corners of the gain range.
    let p = analysis::plant_discrete(&cfg.plant, &timing)?;
    let v = analysis::velocity_filter(ctrl.velocity_estimator(), timing.period_s);
    let f = analysis::frequency_grid(timing.period_s, 0.1, 1500);
    let (kp_lo, kp_hi, kd_lo, kd_hi) = report.range;
    let sets = [
        (
            "nominal",
            report.nominal.kp_v_per_rad,
            report.nominal.kd_v_per_rad_s,
        ),
        ("Kp min, Kd min", kp_lo, kd_lo),
        ("Kp min, Kd max", kp_lo, kd_hi),
        ("Kp max, Kd min", kp_hi, kd_lo),
        ("Kp max, Kd max", kp_hi, kd_hi),
    ];
    let pts: Vec<Vec<analysis::BodePoint>> = sets
        .iter()
        .map(|(_, kp, kd)| analysis::bode(&p, &v, *kp, *kd, timing.period_s, &f))
        .collect();
    let curves: Vec<BodeCurve> = sets
        .iter()
        .zip(&pts)
        .map(|((name, kp, kd), pts)| BodeCurve {
            label: format!("{name}: Kp {kp:.1} V/rad, Kd {kd:.2} V/(rad/s)"),
            points: pts,
        })
        .collect();
    let png = out.join("bode.png");
    let title = format!(
        "Loop L = (Kp + Kd·V)·P, {:?}, T = {} ms, feedback age {:.0} µs, command delay {:.0} µs",
        preset,
        timing.period_s * 1e3,
        timing.feedback_age_s * 1e6,
        timing.command_delay_s * 1e6
    );
    plot_bode(&png, &title, &curves, 0.5 / timing.period_s)?;
    let js = serde_json::json!({
        "preset": format!("{preset:?}"),
        "timing": { "period_s": timing.period_s, "feedback_age_s": timing.feedback_age_s, "command_delay_s": timing.command_delay_s },
        "required": { "gain_margin_db": REQUIRED_GAIN_MARGIN_DB, "phase_margin_deg": REQUIRED_PHASE_MARGIN_DEG },
        "meets_requirement": ok,
        "kd_volts_per_encoder_count": vpc,
        "report": report,
    });
    let json_path = out.join("analysis.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&js)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&js)?);
        return Ok(ok);
    }
    println!(
        "Loop analysis, {preset:?}: T = {} ms, feedback age {:.0} µs, command delay {:.0} µs (loop delay {:.0} µs)",
        timing.period_s * 1e3,
        timing.feedback_age_s * 1e6,
        timing.command_delay_s * 1e6,
        timing.loop_delay_s() * 1e6
    );
    println!(
        "  velocity estimator {:?}; one encoder count puts {:.3} V on u through Kd0",
        ctrl.velocity_estimator(),
        vpc
    );
    println!("  gain range: Kp {kp_lo:.1}..{kp_hi:.1} V/rad, Kd {kd_lo:.2}..{kd_hi:.2} V/(rad/s) ({} points)", report.grid.len());
    println!("{}", row("nominal", &report.nominal));
    println!("{}", row("worst gain margin", &report.worst_gain_margin));
    println!("{}", row("worst phase margin", &report.worst_phase_margin));
    println!(
        "  requirement ≥ {REQUIRED_GAIN_MARGIN_DB} dB / ≥ {REQUIRED_PHASE_MARGIN_DEG}° over the whole range: {}",
        if ok { "met" } else { "NOT met" }
    );
    println!("  wrote {} and {}", png.display(), json_path.display());
    Ok(ok)
}
