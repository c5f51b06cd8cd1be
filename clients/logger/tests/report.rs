//! `report()` on a synthetic log made from the core's closed-loop Table-4 simulation (30°·sin(2πt)
//! about X, Y, Z, two periods each, separated by holds), with a gap and a fault at the end:
//! every figure is a real, non-trivial PNG (and SVG), the summary finds the three exercises and
//! its Table-4 metrics equal those of `hiprehab_core::sim::motor_metrics` on the same records.
//!
//! `HIPREHAB_LOGGER_TEST_OUT=DIR` keeps the rendered files in DIR for a look.

#![allow(clippy::field_reassign_with_default)]

use std::path::{Path, PathBuf};

use hiprehab_core::config::Config;
use hiprehab_core::kinematics::Leg;
use hiprehab_core::sim::{table4, Record, Table4Motion};
use hiprehab_log::mcap_io::{LogOptions, LogWriter};
use hiprehab_log::summary::Summary;
use hiprehab_shm::{fault, FaultBits, State, Telemetry};

/// A plausible feedback age of cycle `c` (ns): 150–450 µs with a rare 2 ms tail.
fn feedback_age_ns(c: u64) -> u64 {
    150_000 + c * 7919 % 300_000 + if c.is_multiple_of(1009) { 2_000_000 } else { 0 }
}

/// A made-up I²t load of motor `m` in cycle `c`, rising with the cycle.
fn i2t_frac(c: u64, m: usize) -> f64 {
    (c % 10_000) as f64 * 1e-5 + 0.1 * m as f64
}

struct Synth {
    w: LogWriter,
    cycle: u64,
    t_ns: u64,
}

impl Synth {
    fn push(&mut self, state: State, fault_bits: hiprehab_shm::FaultBits, rec: Option<&Record>) {
        self.cycle += 1;
        self.t_ns += 1_000_000;
        let c = self.cycle;
        let mut t = Telemetry::default();
        t.cycle = c;
        t.timestamp_ns = self.t_ns + (c * 7919 % 9000);
        t.state = state.as_u8();
        t.fault_bits = fault_bits;
        t.counters.cycles = c;
        // a plausible timing distribution with a rare tail
        t.wake_latency_ns =
            8_000 + c * 7919 % 14_000 + if c.is_multiple_of(997) { 90_000 } else { 0 };
        t.compute_ns = 6_000 + c * 104_729 % 5_000;
        t.round_trip_ns = if c.is_multiple_of(50) {
            0
        } else {
            60_000 + c * 15_485_863 % 40_000 + if c.is_multiple_of(4999) { 300_000 } else { 0 }
        };
        t.supply_voltage_v = 24.0;
        t.feedback_age_ns = if c.is_multiple_of(40) {
            0
        } else {
            feedback_age_ns(c)
        };
        if let Some(r) = rec {
            for m in 0..3 {
                let x = &mut t.motors[m];
                x.ref_rad = r.ref_rad[m];
                x.meas_rad = r.meas_rad[m];
                x.e_rad = r.err_rad[m];
                x.u_v = r.u_v[m];
                // The simulation's command is the clamp of the controller output.
                x.u_unsat_v = r.u_v[m];
                x.ref_vel_rad_s = r.ref_vel_rad_s[m];
                x.i2t_frac = i2t_frac(c, m);
                x.kp_v_per_rad = r.kp_v_per_rad[m];
                x.kd_v_per_rad_s = r.kd_v_per_rad_s[m];
                x.current_a = r.current_a[m];
            }
            t.legs[0].pose_ref_rad = r.pose_ref;
            t.legs[0].pose_fk_rad = r.pose_fk;
        }
        self.w.write(&t).unwrap();
    }

    fn skip(&mut self, n: u64) {
        self.cycle += n;
        self.t_ns += n * 1_000_000;
    }
}

/// Writes the synthetic session into `dir`; returns its first part and the Table-4 motions.
fn synthetic_log(dir: &Path) -> (PathBuf, Vec<Table4Motion>) {
    let motions = table4(&Config::default(), Leg::Right).expect("table4 simulation");
    let mut opts = LogOptions::new(dir);
    opts.csv = true;
    let w = LogWriter::create(opts, "20250102T030405Z").unwrap();
    let session = w.session().to_owned();
    let mut s = Synth {
        w,
        cycle: 0,
        t_ns: 100_000_000_000,
    };
    for _ in 0..300 {
        s.push(State::Disabled, FaultBits::empty(), None);
    }
    for (i, m) in motions.iter().enumerate() {
        for _ in 0..700 {
            s.push(State::Enabled, FaultBits::empty(), None); // hold at the initial pose
        }
        for r in &m.records {
            s.push(State::Enabled, FaultBits::empty(), Some(r));
        }
        for _ in 0..600 {
            s.push(State::Enabled, FaultBits::empty(), m.records.last()); // hold where the motion ended
        }
        if i == 0 {
            s.skip(5); // a gap of 5 cycles between the first and second exercise
        }
    }
    for _ in 0..200 {
        s.push(State::Fault, fault::TRACKING_ERROR, None);
    }
    for _ in 0..100 {
        s.push(State::EStop, fault::TRACKING_ERROR | fault::ESTOP, None);
    }
    let parts = s.w.finish().unwrap();
    assert_eq!(parts.len(), 1);
    let _ = session;
    (parts[0].mcap.clone(), motions)
}

fn png_size(path: &Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(
        &b[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        path.display()
    );
    assert_eq!(&b[12..16], b"IHDR");
    let w = u32::from_be_bytes(b[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(b[20..24].try_into().unwrap());
    (w, h)
}

fn out_dir(tmp: &Path, name: &str) -> PathBuf {
    match std::env::var_os("HIPREHAB_LOGGER_TEST_OUT") {
        Some(d) => PathBuf::from(d).join(name),
        None => tmp.join(name),
    }
}

#[test]
fn report_renders_the_figures_and_the_table4_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let (log, motions) = synthetic_log(tmp.path());
    let out = out_dir(tmp.path(), "report");
    let paths = hiprehab_log::report(&log, &out).unwrap();

    let names: Vec<String> = paths
        .png
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "angles_right.png",
            "error_right.png",
            "command_right.png",
            "pose_right.png",
            "latency.png"
        ]
    );
    // The command figure plots u, its feed-forward and the current against the allowed current.
    let command = std::fs::read_to_string(out.join("command_right.svg")).unwrap();
    for label in [
        "model feed-forward u_ff",
        "measured current",
        "allowed current (I²t)",
        "motor 3: current",
    ] {
        assert!(
            command.contains(label),
            "{label} missing from command_right.svg"
        );
    }
    for png in &paths.png {
        let (w, h) = png_size(png);
        assert!(w >= 1200 && h >= 700, "{}: {w}×{h}", png.display());
        let bytes = std::fs::metadata(png).unwrap().len();
        assert!(bytes > 30_000, "{}: only {bytes} bytes", png.display());
    }
    for svg in &paths.svg {
        let text = std::fs::read_to_string(svg).unwrap();
        assert!(
            text.starts_with("<svg") && text.len() > 5_000,
            "{}: {} bytes",
            svg.display(),
            text.len()
        );
    }
    let angles = std::fs::read_to_string(out.join("angles_right.svg")).unwrap();
    assert!(
        angles.contains("desired θ_ref")
            && angles.contains("time (s)")
            && angles.contains("flexion")
    );
    let latency = std::fs::read_to_string(out.join("latency.svg")).unwrap();
    assert!(
        latency.contains("99.9%") && latency.contains("round trip") && latency.contains("time (µs")
    );

    // the summary
    let summary: Summary =
        serde_json::from_str(&std::fs::read_to_string(&paths.summary_json).unwrap()).unwrap();
    let a = &summary.analysis;
    assert_eq!(a.counts.gaps, 1);
    assert_eq!(a.gaps[0].count, 5);
    let names: Vec<&str> = a.segments.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["flexion", "abduction", "rotation"]);
    for (seg, motion) in a.segments.iter().zip(&motions) {
        assert_eq!(seg.samples, motion.records.len(), "{}", seg.name);
        assert!(
            (seg.period_s - 1.0).abs() < 2e-3,
            "{}: period {}",
            seg.name,
            seg.period_s
        );
        assert!(seg.second_period_complete);
        for (m, core) in seg.motors.iter().zip(&motion.metrics) {
            let mine = &m.metrics;
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * b.abs().max(1e-3);
            assert!(
                close(mine.max_error_deg, core.max_error_deg),
                "{} {}: {mine:?} vs {core:?}",
                seg.name,
                m.name
            );
            assert!(
                close(mine.stable_deg, core.stable_deg),
                "{} {}: {mine:?} vs {core:?}",
                seg.name,
                m.name
            );
            assert!(close(
                mine.max_error_after_first_period_deg,
                core.max_error_after_first_period_deg
            ));
            let both_nan = mine.convergence_s.is_nan() && core.convergence_s.is_nan();
            assert!(
                both_nan || (mine.convergence_s - core.convergence_s).abs() <= 2e-3,
                "{} {}: {mine:?} vs {core:?}",
                seg.name,
                m.name
            );
        }
    }
    assert!(a
        .fault_events
        .iter()
        .any(|e| e.to_state == "fault" && e.faults == ["TrackingError"]));
    assert!(a
        .fault_events
        .iter()
        .any(|e| e.to_state == "estop" && e.new_faults == ["EStop"]));
    assert!(a.timing.wake_latency_ns.max_ns >= 98_000);
    let md = std::fs::read_to_string(&paths.summary_md).unwrap();
    assert!(md.contains("stable convergence value") && md.contains("| right motor 1 |"));
    assert!(md.contains("tracking figure") && md.contains("| feedback age |"));
}

/// The summary's control-quality figures are `hiprehab_core::quality`'s on the same samples: per
/// segment and motor the tracking figure (with the segment's period), its comparison with the
/// paper's cell, saturation, RMS current while moving, HF power fraction and the largest I²t;
/// per run the feedback-age percentiles (HdrHistogram, within its 0.1 %).
#[test]
fn summary_has_the_quality_figures_of_hiprehab_quality() {
    use hiprehab_core::quality::{self, MotorSignals, PaperMotion};
    let tmp = tempfile::tempdir().unwrap();
    let (log, motions) = synthetic_log(tmp.path());
    let paths = hiprehab_log::report(&log, &out_dir(tmp.path(), "quality")).unwrap();
    let summary: Summary =
        serde_json::from_str(&std::fs::read_to_string(&paths.summary_json).unwrap()).unwrap();
    let a = &summary.analysis;
    let u_max_v = Config::default().controller.u_max_v;
    assert_eq!(a.config.u_max_v, u_max_v);
    assert_eq!(a.segments.len(), 3);
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-5 * y.abs().max(1e-3);
    for (seg, motion) in a.segments.iter().zip(&motions) {
        let recs = &motion.records;
        let paper = PaperMotion::from_name(&seg.name).expect("a Table-4 motion");
        // the cycle of the segment's first sample
        let c0 = seg.first_cycle;
        for (k, m) in seg.motors.iter().enumerate() {
            let col = |f: &dyn Fn(&Record) -> f64| recs.iter().map(f).collect::<Vec<f64>>();
            let t: Vec<f64> = (0..recs.len()).map(|i| i as f64 * 1e-3).collect();
            let (e, u, i) = (
                col(&|r| r.err_rad[k]),
                col(&|r| r.u_v[k]),
                col(&|r| r.current_a[k]),
            );
            let speed = col(&|r| quality::motion_ref_speed_rad_s(&r.ref_vel_rad_s));
            let want = quality::motor_quality(
                &MotorSignals {
                    t_s: &t,
                    e_rad: &e,
                    u_v: &u,
                    u_unsat_v: &u,
                    current_a: &i,
                    speed_rad_s: &speed,
                },
                Some(seg.period_s),
                1e-3,
                u_max_v,
            );
            let q = &m.quality;
            let name = format!("{} {}", seg.name, m.name);
            let same = |x: Option<f64>, y: Option<f64>| match (x, y) {
                (Some(x), Some(y)) => close(x, y),
                (None, None) => true,
                _ => false,
            };
            assert!(
                same(q.tracking_deg, want.tracking_deg),
                "{name}: {q:?} vs {want:?}"
            );
            assert!(
                same(q.saturation_frac, want.saturation_frac),
                "{name}: {q:?} vs {want:?}"
            );
            assert!(
                same(q.rms_current_moving_a, want.rms_current_moving_a),
                "{name}: {q:?} vs {want:?}"
            );
            assert!(
                same(q.hf_power_frac, want.hf_power_frac),
                "{name}: {q:?} vs {want:?}"
            );
            assert_eq!(q.moving_samples, want.moving_samples, "{name}");
            assert!(
                q.moving_samples > recs.len() * 9 / 10,
                "{name}: the motion moves"
            );
            let fig = want.tracking_deg.expect("two periods");
            let cmp = quality::compare_deg(fig, paper.paper()[k].max_error_deg);
            let p = q.paper.expect("a Table-4 motion has a paper cell");
            assert_eq!(
                (p.paper_max_error_deg, p.bound_deg, p.within, p.within_half),
                (cmp.paper_deg, cmp.bound_deg, cmp.within, cmp.within_half),
                "{name}"
            );
            let want_i2t = (c0..c0 + recs.len() as u64)
                .map(|c| i2t_frac(c, k))
                .fold(f64::NAN, f64::max);
            assert!(
                close(q.max_i2t_frac.unwrap(), want_i2t),
                "{name}: {:?} vs {want_i2t}",
                q.max_i2t_frac
            );
        }
    }
    // feedback age over every sample of the log (zero = no feedback yet is left out)
    let last = a.counts.last_cycle.unwrap();
    let logged = 1..=last;
    let gap = &a.gaps[0];
    let ages = logged
        .filter(|c| !(gap.first_missing..=gap.last_missing).contains(c))
        .map(|c| {
            if c.is_multiple_of(40) {
                0
            } else {
                feedback_age_ns(c)
            }
        });
    let want = quality::FeedbackAge::from_ns(ages).unwrap();
    let got = &a.timing.feedback_age_ns;
    assert_eq!(got.count as usize, want.count);
    let within_hdr = |x: u64, y: u64| (x as f64 - y as f64).abs() <= 1e-3 * y as f64;
    assert!(
        within_hdr(got.p50_ns, want.p50_ns)
            && within_hdr(got.p99_ns, want.p99_ns)
            && within_hdr(got.max_ns, want.max_ns),
        "{got:?} vs {want:?}"
    );
    assert!(want.max_ns >= 2_000_000, "the tail is in the log");
    // the demo's console table: one row per segment and motor, then the feedback age
    let text = summary.quality_text();
    let rows: Vec<&str> = text
        .lines()
        .filter(|l| l.contains(" right motor "))
        .collect();
    assert_eq!(rows.len(), 9, "{text}");
    assert!(
        rows[0].starts_with("1. flexion") && rows[0].contains("0.386"),
        "{text}"
    );
    assert!(
        text.contains(&format!(
            "feedback age (µs): p50 {:.1} ",
            got.p50_ns as f64 / 1000.0
        )),
        "{text}"
    );
}

#[test]
fn report_reads_the_csv_too() {
    let tmp = tempfile::tempdir().unwrap();
    let (log, _) = synthetic_log(tmp.path());
    let csv = log.with_extension("csv");
    let out = out_dir(tmp.path(), "report_csv");
    let paths = hiprehab_log::report(&csv, &out).unwrap();
    assert_eq!(paths.png.len(), 5);
    let summary: Summary =
        serde_json::from_str(&std::fs::read_to_string(&paths.summary_json).unwrap()).unwrap();
    assert_eq!(summary.analysis.segments.len(), 3);
    assert_eq!(summary.analysis.counts.gaps, 1);
}

/// The limits are drawn (Table-4 bound, fault limit named, rail, allowed current), the latency
/// figure has the count histogram with the deadline and the time strip, and a `cyclictest -h`
/// file given is overlaid; a file that is not cyclictest output is refused.
#[test]
fn report_draws_the_limits_and_overlays_cyclictest() {
    let tmp = tempfile::tempdir().unwrap();
    let (log, _) = synthetic_log(tmp.path());
    let out = out_dir(tmp.path(), "report_limits");
    let ct = tmp.path().join("ct.txt");
    std::fs::write(&ct, include_str!("../testdata/cyclictest-h2000.txt")).unwrap();
    let opts = hiprehab_log::ReportOptions {
        cyclictest: Some(ct.clone()),
    };
    hiprehab_log::report_with(&log, &out, &opts).unwrap();
    let svg = |name: &str| std::fs::read_to_string(out.join(name)).unwrap();
    let error = svg("error_right.svg");
    assert!(error.contains("Table-4 bound") && error.contains("fault limit"));
    let command = svg("command_right.svg");
    assert!(command.contains("rail u_max") && command.contains("allowed current"));
    let latency = svg("latency.svg");
    for label in [
        "Latency histogram",
        "log count axis",
        "deadline: one period, 1000 µs",
        "cyclictest (ct.txt): n = 2000",
        "Wake-up latency over time",
        "99.9%",
    ] {
        assert!(latency.contains(label), "{label} missing from latency.svg");
    }
    // no tick label in scientific notation anywhere (the old −5.6e-17)
    for name in [
        "error_right.svg",
        "angles_right.svg",
        "command_right.svg",
        "pose_right.svg",
    ] {
        let text = svg(name);
        assert!(
            !text.contains("e-1") && !text.contains("-0<") && !text.contains(">-0.0<"),
            "{name}"
        );
    }
    std::fs::write(&ct, "not a histogram\n").unwrap();
    let e = hiprehab_log::report_with(&log, &out, &opts).unwrap_err();
    assert!(format!("{e:#}").contains("cyclictest"), "{e:#}");
}

#[test]
fn fuzzy_surface_heatmaps() {
    let tmp = tempfile::tempdir().unwrap();
    // the CSV `hiprehab fuzzy surface` prints, from the core's inference
    let n = 41;
    let mut csv = String::from("e,ec,u_kp,u_kd\n");
    hiprehab_core::fuzzy::surface(n, |e, ec, kp, kd| {
        csv.push_str(&format!("{e:.6},{ec:.6},{kp:.9},{kd:.9}\n"))
    });
    let csv_path = tmp.path().join("surface.csv");
    std::fs::write(&csv_path, csv).unwrap();
    let out = out_dir(tmp.path(), "fuzzy");
    let files = hiprehab_log::plot_fuzzy_surface(&csv_path, &out).unwrap();
    assert_eq!(files.len(), 2);
    let (w, h) = png_size(&files[0]);
    assert_eq!((w, h), (1600, 720));
    assert!(std::fs::metadata(&files[0]).unwrap().len() > 30_000);
    // a file target writes both formats next to it
    let files = hiprehab_log::plot_fuzzy_surface(&csv_path, &out.join("fig4.png")).unwrap();
    assert!(files[1].ends_with("fig4.svg") && files[1].exists());
}

/// `hiprehab export csv` of an MCAP recording is byte for byte the CSV the logger wrote beside
/// it with `--csv` (same header, rows and number formats), and reads back to the same samples;
/// a CSV given instead of the MCAP and a file that is not MCAP are refused with the reason.
#[test]
fn export_csv_of_the_mcap_is_the_loggers_own_csv() {
    let tmp = tempfile::tempdir().unwrap();
    let (log, _) = synthetic_log(tmp.path());
    let own_csv = std::fs::read_to_string(log.with_extension("csv")).unwrap();
    let mut out = Vec::new();
    let stats = hiprehab_log::export::export_csv(&log, &mut out).unwrap();
    let exported = String::from_utf8(out).unwrap();
    assert_eq!(stats.parts, 1);
    assert_eq!(stats.rows as usize, own_csv.lines().count() - 1);
    assert!(stats.rows > 1000, "{stats:?}");
    assert_eq!(exported, own_csv);
    let back = hiprehab_log::record::parse_csv(&exported).unwrap();
    assert_eq!(back.len() as u64, stats.rows);

    let e = hiprehab_log::export::export_csv(&log.with_extension("csv"), &mut Vec::new())
        .unwrap_err()
        .to_string();
    assert!(e.contains("not an .mcap recording"), "{e}");
    let fake = tmp.path().join("x.mcap");
    std::fs::write(&fake, b"not mcap at all").unwrap();
    let e = format!(
        "{:#}",
        hiprehab_log::export::export_csv(&fake, &mut Vec::new()).unwrap_err()
    );
    assert!(e.contains("is not an MCAP file"), "{e}");
}
