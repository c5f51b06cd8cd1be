//! Offline commands: kinematics, fuzzy inference, simulation. Formatting only.

use anyhow::{bail, Context, Result};
use hiprehab_core::config::Config;
use hiprehab_core::kinematics::{FkMethod, Leg, Mechanism, Pose};
use hiprehab_core::quality::{self, MotorQuality, PaperMotion};
use hiprehab_core::sim::{self, Record};
use hiprehab_core::{
    fuzzy,
    trajectory::{Axis, Sine},
};
use serde_json::json;
use std::fmt::Write as _;
use std::io::Write;
use std::path::Path;

fn deg3(x: [f64; 3]) -> [f64; 3] {
    x.map(f64::to_degrees)
}

pub fn ik_pose(cfg: &Config, leg: Leg, pose_deg: [f64; 3], as_json: bool) -> Result<()> {
    let mech = Mechanism::new(&cfg.geometry, leg);
    let pose = Pose::from_deg(pose_deg[0], pose_deg[1], pose_deg[2]);
    cfg.limits
        .check_pose(pose.to_array(), 0.0)
        .with_context(|| format!("pose {pose_deg:?} deg refused"))?;
    let s = mech
        .ik(&pose)
        .with_context(|| format!("pose {pose_deg:?} deg is not reachable"))?;
    cfg.limits
        .check_joints(&s.theta_rad, 1)
        .with_context(|| format!("pose {pose_deg:?} deg refused"))?;
    if as_json {
        let v = json!({
            "leg": leg,
            "pose_deg": pose_deg,
            "joints_rad": s.theta_rad,
            "joints_deg": deg3(s.theta_rad),
            "passive_rad": s.passive_rad,
            "passive_deg": deg3(s.passive_rad),
            "prismatic_m": s.prismatic_m,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let d = deg3(s.theta_rad);
        let p = deg3(s.passive_rad);
        println!(
            "θ11 = {:10.6}°  θ21 = {:10.6}°  θ31 = {:10.6}°",
            d[0], d[1], d[2]
        );
        println!(
            "θ12 = {:10.6}°  θ22 = {:10.6}°  θ32 = {:10.6}°  (passive)",
            p[0], p[1], p[2]
        );
        println!(
            "|C1D1| = {:.6} m  |C2D2| = {:.6} m  |C3D3| = {:.6} m  (prismatic)",
            s.prismatic_m[0], s.prismatic_m[1], s.prismatic_m[2]
        );
    }
    Ok(())
}

/// Offline IK of a CSV trajectory `t_s,alpha_deg,beta_deg,gamma_deg` → `t_s,theta1_deg,theta2_deg,theta3_deg`.
pub fn ik_trajectory(cfg: &Config, leg: Leg, path: &Path, output: Option<&Path>) -> Result<()> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let out = ik_trajectory_text(cfg, leg, &text)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    match output {
        Some(o) => {
            std::fs::write(o, out).with_context(|| format!("cannot write {}", o.display()))?
        }
        None => std::io::stdout().write_all(out.as_bytes())?,
    }
    Ok(())
}

/// The pure part of [`ik_trajectory`]: errors name the row (1-based line number).
pub fn ik_trajectory_text(cfg: &Config, leg: Leg, text: &str) -> Result<String> {
    let mech = Mechanism::new(&cfg.geometry, leg);
    // the csv crate's reading of each line: a BOM, quoted fields, CRLF accepted
    let mut lines = hiprehab_log::record::csv_lines(text, None);
    let Some((_, header)) = lines.next() else {
        bail!("empty file: expected header t_s,alpha_deg,beta_deg,gamma_deg")
    };
    let cols = header?;
    if cols != ["t_s", "alpha_deg", "beta_deg", "gamma_deg"] {
        bail!(
            "line 1: header must be t_s,alpha_deg,beta_deg,gamma_deg, got {:?}",
            cols.join(",")
        );
    }
    let mut out = String::from("t_s,theta1_deg,theta2_deg,theta3_deg\n");
    let mut last_t = f64::NEG_INFINITY;
    for (row, f) in lines {
        let f = f?;
        if f.len() != 4 {
            bail!("line {row}: expected 4 fields, got {}", f.len());
        }
        let mut v = [0.0; 4];
        for (k, s) in f.iter().enumerate() {
            v[k] = s.parse::<f64>().map_err(|_| {
                anyhow::anyhow!("line {row}: field {} ({s:?}) is not a number", k + 1)
            })?;
            if !v[k].is_finite() {
                bail!("line {row}: field {} ({s:?}) is not finite", k + 1);
            }
        }
        if v[0] <= last_t {
            bail!(
                "line {row}: time {} s does not increase (previous {} s)",
                v[0],
                last_t
            );
        }
        last_t = v[0];
        let pose = Pose::from_deg(v[1], v[2], v[3]);
        let bad = |e: &dyn std::fmt::Display| {
            anyhow::anyhow!("line {row}: pose ({}, {}, {}) deg: {e}", v[1], v[2], v[3])
        };
        cfg.limits
            .check_pose(pose.to_array(), 0.0)
            .map_err(|e| bad(&e))?;
        let s = mech.ik(&pose).map_err(|e| bad(&e))?;
        cfg.limits
            .check_joints(&s.theta_rad, 1)
            .map_err(|e| bad(&e))?;
        let d = deg3(s.theta_rad);
        writeln!(out, "{},{:.9},{:.9},{:.9}", v[0], d[0], d[1], d[2]).expect("write to String");
    }
    Ok(out)
}

pub fn fk(
    cfg: &Config,
    leg: Leg,
    joints_deg: [f64; 3],
    guess_deg: [f64; 3],
    method: FkMethod,
    as_json: bool,
) -> Result<()> {
    let mech = Mechanism::new(&cfg.geometry, leg);
    let joints = joints_deg.map(f64::to_radians);
    let guess = Pose::from_deg(guess_deg[0], guess_deg[1], guess_deg[2]);
    let s = mech
        .fk(&joints, &guess, method)
        .with_context(|| format!("joints {joints_deg:?} deg"))?;
    if as_json {
        let v = json!({
            "leg": leg,
            "joints_deg": joints_deg,
            "pose_rad": s.pose.to_array(),
            "pose_deg": s.pose.to_deg(),
            "iterations": s.iterations,
            "residual_m": s.residual_m,
            "condition": s.condition,
            "method": method,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let d = s.pose.to_deg();
        println!("α = {:10.6}°  β = {:10.6}°  γ = {:10.6}°", d[0], d[1], d[2]);
        println!(
            "{} iterations ({method:?}), residual {:.1e} m, Jacobian condition {:.2}",
            s.iterations, s.residual_m, s.condition
        );
    }
    Ok(())
}

pub fn fuzzy_point(e: f64, ec: f64, as_json: bool) -> Result<()> {
    let o = fuzzy::infer(e, ec);
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"e": e, "ec": ec, "u_kp": o.u_kp, "u_kd": o.u_kd})
            )?
        );
    } else {
        println!("U_kp = {:.9}  U_kd = {:.9}", o.u_kp, o.u_kd);
    }
    Ok(())
}

pub fn fuzzy_surface(n: usize, output: Option<&Path>) -> Result<()> {
    if n < 2 {
        bail!("--n must be at least 2");
    }
    let mut out = String::from("e,ec,u_kp,u_kd\n");
    fuzzy::surface(n, |e, ec, kp, kd| {
        writeln!(out, "{e:.6},{ec:.6},{kp:.9},{kd:.9}").expect("write to String");
    });
    match output {
        Some(o) => {
            std::fs::write(o, out).with_context(|| format!("cannot write {}", o.display()))?
        }
        None => std::io::stdout().write_all(out.as_bytes())?,
    }
    Ok(())
}

fn write_records(path: &Path, records: &[Record]) -> Result<()> {
    let mut s = String::with_capacity(records.len() * 200);
    s.push_str("t_s");
    for m in 1..=3 {
        write!(
            s,
            ",ref{m}_deg,meas{m}_deg,err{m}_deg,u{m}_v,kp{m},kd{m},i{m}_a"
        )
        .unwrap();
    }
    s.push_str(",alpha_ref_deg,beta_ref_deg,gamma_ref_deg,alpha_fk_deg,beta_fk_deg,gamma_fk_deg\n");
    for r in records {
        write!(s, "{:.4}", r.t_s).unwrap();
        for m in 0..3 {
            write!(
                s,
                ",{:.6},{:.6},{:.6},{:.4},{:.2},{:.2},{:.4}",
                r.ref_rad[m].to_degrees(),
                r.meas_rad[m].to_degrees(),
                r.err_rad[m].to_degrees(),
                r.u_v[m],
                r.kp_v_per_rad[m],
                r.kd_v_per_rad_s[m],
                r.current_a[m]
            )
            .unwrap();
        }
        for k in 0..3 {
            write!(s, ",{:.6}", r.pose_ref[k].to_degrees()).unwrap();
        }
        for k in 0..3 {
            write!(s, ",{:.6}", r.pose_fk[k].to_degrees()).unwrap();
        }
        s.push('\n');
    }
    std::fs::write(path, s).with_context(|| format!("cannot write {}", path.display()))
}

/// The quality figures ([`hiprehab_core::quality`]) of motor `m` of a simulated run. The simulation's
/// command is the controller's output clamped at `u_max_v`, so the rail test on `u_v` is its
/// saturation test (`u_unsat_v` = `u_v`); the motion's reference speed is that of the leg's
/// three motor references.
fn record_quality(records: &[Record], m: usize, period_s: f64, cfg: &Config) -> MotorQuality {
    sim::motor_quality(
        records,
        m,
        Some(period_s),
        cfg.robot.period_s,
        cfg.controller.u_max_v,
    )
}

/// `x` with `decimals`, "—" for `None`.
fn opt(x: Option<f64>, decimals: usize) -> String {
    x.map_or_else(|| "—".to_owned(), |v| format!("{v:.decimals$}"))
}

fn quality_json(q: &MotorQuality) -> serde_json::Value {
    json!({"tracking_deg": q.tracking_deg, "saturation_frac": q.saturation_frac,
           "rms_current_moving_a": q.rms_current_moving_a, "hf_power_frac": q.hf_power_frac,
           "samples": q.samples, "moving_samples": q.moving_samples})
}

fn axis_name(a: Axis) -> &'static str {
    match a {
        Axis::X => "Flexion/extension (X)",
        Axis::Y => "Abduction/adduction (Y)",
        Axis::Z => "Internal/external rotation (Z)",
    }
}

pub fn sim(
    cfg: &Config,
    leg: Leg,
    fig9: bool,
    table4: bool,
    out: &Path,
    as_json: bool,
) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut md = String::new();
    let mut js = serde_json::Map::new();
    if fig9 {
        let r = sim::fig9(cfg, 4.0);
        let pd_name = format!(
            "PD (fuzzy off: Kp {}, Kd {})",
            cfg.controller.kp0_v_per_rad, cfg.controller.kd0_v_per_rad_s
        );
        let pd_name = pd_name.as_str();
        write_records(&out.join("fig9_pd.csv"), &r.pd)?;
        write_records(&out.join("fig9_fuzzy.csv"), &r.fuzzy)?;
        hiprehab_log::plot_sim_fig9(
            &out.join("fig9"),
            "PD (fuzzy off)",
            &r.pd,
            &r.fuzzy,
            0,
            cfg.controller.u_max_v,
            cfg.plant.current_limit_a,
        )?;
        writeln!(
            md,
            "## Fig. 9/10: motor reference 15°·sin(0.5πt), one period\n"
        )
        .unwrap();
        writeln!(
            md,
            "| controller | peak error (°) | overshoot (°) | catch-up time (s) | IAE (°·s) |"
        )
        .unwrap();
        writeln!(md, "|---|---|---|---|---|").unwrap();
        for (name, m) in [
            (pd_name, r.pd_metrics),
            ("fuzzy adaptive PD", r.fuzzy_metrics),
        ] {
            writeln!(
                md,
                "| {name} | {:.4} | {:.4} | {:.3} | {:.4} |",
                m.peak_error_deg, m.overshoot_deg, m.catch_up_s, m.iae_deg_s
            )
            .unwrap();
            js.insert(
                if name.starts_with("PD") {
                    "fig9_pd".into()
                } else {
                    "fig9_fuzzy".into()
                },
                json!({"peak_error_deg": m.peak_error_deg, "overshoot_deg": m.overshoot_deg,
                       "catch_up_s": m.catch_up_s, "iae_deg_s": m.iae_deg_s}),
            );
        }
        let period_s = Sine::paper_motor_reference().period_s();
        writeln!(md, "\nControl quality of motor 1 ([`hiprehab_core::quality`]; moving = reference speed > {} rad/s):\n", quality::MOVING_REF_SPEED_RAD_S).unwrap();
        writeln!(md, "| controller | saturated while moving (%) | RMS current while moving (A) | command power > {} Hz (fraction) |", quality::HF_CUTOFF_HZ).unwrap();
        writeln!(md, "|---|---|---|---|").unwrap();
        for (name, key, recs) in [
            (pd_name, "fig9_pd", &r.pd),
            ("fuzzy adaptive PD", "fig9_fuzzy", &r.fuzzy),
        ] {
            let q = record_quality(recs, 0, period_s, cfg);
            writeln!(
                md,
                "| {name} | {} | {} | {} |",
                opt(q.saturation_frac.map(|f| 100.0 * f), 1),
                opt(q.rms_current_moving_a, 3),
                opt(q.hf_power_frac, 3)
            )
            .unwrap();
            js[key]["quality"] = quality_json(&q);
        }
        md.push('\n');
    }
    if table4 {
        let motions = sim::table4(cfg, leg).context("table 4 simulation")?;
        writeln!(
            md,
            "## Table 4: pose 30°·sin(2πt), {leg:?} leg, fuzzy adaptive PD\n"
        )
        .unwrap();
        writeln!(md, "| motion | motor | max error (°) | stable value (°) | convergence time (s) | max error after 1st period (°) |").unwrap();
        writeln!(md, "|---|---|---|---|---|---|").unwrap();
        let mut rows = Vec::new();
        for m in &motions {
            let file = match m.axis {
                Axis::X => "table4_flexion.csv",
                Axis::Y => "table4_abduction.csv",
                Axis::Z => "table4_rotation.csv",
            };
            write_records(&out.join(file), &m.records)?;
            for (i, mm) in m.metrics.iter().enumerate() {
                writeln!(
                    md,
                    "| {} | motor {} | {:.3} | {:.4} | {:.3} | {:.3} |",
                    axis_name(m.axis),
                    i + 1,
                    mm.max_error_deg,
                    mm.stable_deg,
                    mm.convergence_s,
                    mm.max_error_after_first_period_deg
                )
                .unwrap();
                rows.push(
                    json!({"axis": m.axis, "motor": i + 1, "max_error_deg": mm.max_error_deg,
                    "stable_deg": mm.stable_deg, "convergence_s": mm.convergence_s,
                    "max_error_after_first_period_deg": mm.max_error_after_first_period_deg}),
                );
            }
        }
        js.insert("table4".into(), serde_json::Value::Array(rows));
        let period_s = Sine::paper_pose_motion().period_s();
        writeln!(md, "\nControl quality ([`hiprehab_core::quality`]): tracking figure = median over the periods after the first of each period's max |e|, against the paper's max error (a 0 cell is bounded by {}°); moving = reference speed > {} rad/s:\n", quality::PAPER_ZERO_BOUND_DEG, quality::MOVING_REF_SPEED_RAD_S).unwrap();
        writeln!(md, "| motion | motor | tracking figure (°) | paper max error (°) | ours / paper | within | within half | saturated while moving (%) | RMS current while moving (A) | command power > {} Hz (fraction) |", quality::HF_CUTOFF_HZ).unwrap();
        writeln!(md, "|---|---|---|---|---|---|---|---|---|---|").unwrap();
        let mut qrows = Vec::new();
        for m in &motions {
            let motion =
                PaperMotion::from_axis_index(m.axis.index()).expect("three axes, three motions");
            for (i, paper) in motion.paper().iter().enumerate() {
                let q = record_quality(&m.records, i, period_s, cfg);
                let c = q
                    .tracking_deg
                    .map(|f| quality::compare_deg(f, paper.max_error_deg));
                let yes = |b: bool| if b { "yes" } else { "no" };
                writeln!(
                    md,
                    "| {} | motor {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                    axis_name(m.axis),
                    i + 1,
                    opt(q.tracking_deg, 4),
                    paper.max_error_deg,
                    opt(c.map(|c| c.ratio), 2),
                    c.map_or("—", |c| yes(c.within)),
                    c.map_or("—", |c| yes(c.within_half)),
                    opt(q.saturation_frac.map(|f| 100.0 * f), 1),
                    opt(q.rms_current_moving_a, 3),
                    opt(q.hf_power_frac, 3)
                )
                .unwrap();
                let mut row = quality_json(&q);
                row["axis"] = json!(m.axis);
                row["motion"] = json!(motion.name());
                row["motor"] = json!(i + 1);
                row["paper"] = json!({"max_error_deg": paper.max_error_deg, "stable_deg": paper.stable_deg, "convergence_s": paper.convergence_s});
                if let Some(c) = c {
                    row["comparison"] = json!({"bound_deg": c.bound_deg, "ratio": c.ratio, "within": c.within, "within_half": c.within_half});
                }
                qrows.push(row);
            }
        }
        js.insert("table4_quality".into(), serde_json::Value::Array(qrows));
    }
    std::fs::write(out.join("summary.md"), &md)?;
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::Value::Object(js))?
        );
    } else {
        print!("{md}");
        println!(
            "CSV files, {}summary.md written to {}",
            if fig9 {
                "fig9.png/.svg (Figs. 9/10), "
            } else {
                ""
            },
            out.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trajectory_rows_are_checked_with_line_numbers() {
        let cfg = Config::default();
        let ok = ik_trajectory_text(
            &cfg,
            Leg::Right,
            "t_s,alpha_deg,beta_deg,gamma_deg\n0,0,0,0\n0.1,10,0,0\n",
        )
        .unwrap();
        let lines: Vec<_> = ok.lines().collect();
        assert_eq!(lines[0], "t_s,theta1_deg,theta2_deg,theta3_deg");
        assert_eq!(lines.len(), 3);
        let f: Vec<f64> = lines[2].split(',').map(|x| x.parse().unwrap()).collect();
        assert!(f[1] > 0.0 && f[2].abs() < 1e-12 && (f[1] - f[3]).abs() < 1e-9);
        let doctored =
            "\u{feff}\"t_s\",\"alpha_deg\",\"beta_deg\",\"gamma_deg\"\r\n0,0,0,0\r\n0.1,10,0,0\r\n";
        assert_eq!(ik_trajectory_text(&cfg, Leg::Right, doctored).unwrap(), ok);
        for (text, needle) in [
            (
                "t_s,alpha_deg,beta_deg,gamma_deg\n0,0,0,0\n0.1,abc,0,0\n",
                "line 3",
            ),
            ("t_s,alpha_deg,beta_deg,gamma_deg\n0,0,0\n", "line 2"),
            ("t_s,alpha_deg,beta_deg,gamma_deg\n0,NaN,0,0\n", "line 2"),
            (
                "t_s,alpha_deg,beta_deg,gamma_deg\n0,0,0,0\n0,1,0,0\n",
                "line 3",
            ),
            ("t_s,alpha_deg,beta_deg,gamma_deg\n0,150,0,0\n", "line 2"),
            ("time,a,b,c\n", "header"),
            ("\u{feff}time,a,b,c\n", "header"),
        ] {
            let e = ik_trajectory_text(&cfg, Leg::Right, text)
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle), "{text:?}: {e}");
        }
    }
}
