//! `report`: plots and summary of a recorded log, and the fuzzy-surface plot (PNG and SVG, with
//! plotters; text in the DejaVu Sans shipped in `assets/`, so no system font is needed).
//!
//! Figures (per leg present, `<leg>` = `right`/`left`):
//! * `angles_<leg>`: desired θ_ref vs measured θ_meas of motors 1–3, three stacked panels (the
//!   paper's Fig. 12);
//! * `error_<leg>`: tracking error e = θ_ref − θ_meas of motors 1–3 (Fig. 13), with the limits:
//!   per exercise the ± Table-4 bound its tracking figure is judged against (the paper's cell),
//!   and the daemon's fault limit ±`limits.max_tracking_error_deg` (named in the caption when it
//!   is far off the scale of the error);
//! * `command_<leg>`: per motor the command u (V) with its model feed-forward part and the rail
//!   ±`controller.u_max_v`, and the measured current against ± the current the daemon allows
//!   (A): a loop that tracks by saturating shows here, not in the error;
//! * `pose_<leg>`: pose reference vs forward kinematics of the measured angles, α β γ;
//! * `latency`: as cyclictest/OSADL show it — a count histogram of the wake-up latency (and
//!   compute time, round trip) with a log count axis and the deadline (one period) marked, with
//!   `cyclictest -h` output of the same run overlaid when given ([`ReportOptions::cyclictest`]);
//!   the percentiles on a `1/(1 − p)` axis (HdrHistogram style); the wake-up latency over time
//!   (max per pixel column) against the deadline;
//! * `summary.md` / `summary.json`: the summary of the log ([`crate::summary`]).
//!
//! [`plot_sim_fig9`] draws `hiprehab sim`'s Fig. 9/10 (PD vs fuzzy adaptive PD: angle, error,
//! command with the rail, current with the drive's limit).
//!
//! Exercise segments are shaded and named in the time plots. Long logs are decimated to a
//! min/max envelope per pixel column; lines break at gaps. Every trace is clipped to its panel
//! (plotters does not clip), and the PNG draws wide lines segment by segment: plotters' bitmap
//! backend fills a wide polyline as one polygon whose mitres spike across panels at the
//! envelope's reversals (the SVG strokes it natively). Tick labels are rounded to the tick step
//! ([`TickFormat`]), so a tick at −5.6e-17 reads `0`.

use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{anyhow, bail, Context, Result};
use hdrhistogram::Histogram;
use hiprehab_shm::{active_legs, active_motor_slots, Telemetry, MAX_MOTORS, MOTORS_PER_LEG};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::analysis::{Analyzer, AnalyzerConfig, GapCause, Segment};
use crate::mcap_io::{
    read_log_file, read_mcap_events, session_of, session_parts, LogEvent, PartInfo,
};
use crate::record::LEG_NAMES;
use crate::summary::Summary;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
pub(crate) const FONT_NAME: &str = "sans-serif";

pub(crate) fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // SAFETY-free: a static, valid TTF; the only failure is a corrupt asset.
        if plotters::style::register_font(FONT_NAME, FontStyle::Normal, FONT).is_err() {
            panic!("assets/DejaVuSans.ttf is not a valid font");
        }
    });
}

/// Files written by [`report`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReportPaths {
    /// PNG images.
    pub png: Vec<PathBuf>,
    /// SVG images (same figures).
    pub svg: Vec<PathBuf>,
    /// Markdown summary.
    pub summary_md: PathBuf,
    /// JSON summary.
    pub summary_json: PathBuf,
}

impl ReportPaths {
    /// Every file.
    pub fn all(&self) -> Vec<&Path> {
        self.png
            .iter()
            .chain(&self.svg)
            .map(PathBuf::as_path)
            .chain([self.summary_md.as_path(), self.summary_json.as_path()])
            .collect()
    }
}

/// `<session>_report` next to the log (`<log stem>_report` for a file not named like a part).
pub fn default_report_dir(log: &Path) -> PathBuf {
    let base = session_of(log).unwrap_or_else(|| log.with_extension(""));
    let mut s = base.into_os_string();
    s.push("_report");
    PathBuf::from(s)
}

/// Columns of a log kept for plotting (degrees, f32).
#[derive(Default)]
struct Columns {
    t: Vec<f64>,
    cycle: Vec<u64>,
    leg_mask: u8,
    ref_deg: [Vec<f32>; MAX_MOTORS],
    meas_deg: [Vec<f32>; MAX_MOTORS],
    e_deg: [Vec<f32>; MAX_MOTORS],
    u_v: [Vec<f32>; MAX_MOTORS],
    u_ff_v: [Vec<f32>; MAX_MOTORS],
    current_a: [Vec<f32>; MAX_MOTORS],
    current_limit_a: [Vec<f32>; MAX_MOTORS],
    pose_ref_deg: [[Vec<f32>; 3]; 2],
    pose_fk_deg: [[Vec<f32>; 3]; 2],
    /// Wake-up latency, µs.
    wake_us: Vec<f32>,
}

impl Columns {
    fn push(&mut self, t: &Telemetry, t0: u64) {
        self.t.push(t.timestamp_ns.saturating_sub(t0) as f64 * 1e-9);
        self.cycle.push(t.cycle);
        self.leg_mask |= t.leg_mask;
        self.wake_us.push(t.wake_latency_ns as f32 * 1e-3);
        for s in 0..MAX_MOTORS {
            self.ref_deg[s].push(t.motors[s].ref_rad.to_degrees() as f32);
            self.meas_deg[s].push(t.motors[s].meas_rad.to_degrees() as f32);
            self.e_deg[s].push(t.motors[s].e_rad.to_degrees() as f32);
            self.u_v[s].push(t.motors[s].u_v as f32);
            self.u_ff_v[s].push(t.motors[s].u_ff_v as f32);
            self.current_a[s].push(t.motors[s].current_a as f32);
            self.current_limit_a[s].push(t.motors[s].current_limit_a as f32);
        }
        for l in 0..2 {
            for a in 0..3 {
                self.pose_ref_deg[l][a].push(t.legs[l].pose_ref_rad[a].to_degrees() as f32);
                self.pose_fk_deg[l][a].push(t.legs[l].pose_fk_rad[a].to_degrees() as f32);
            }
        }
    }

    /// Indices where a new piece starts (a gap in the cycle counter), with 0 and `len`.
    fn bounds(&self) -> Vec<usize> {
        let n = self.t.len();
        let mut bounds = vec![0usize];
        for i in 1..n {
            if self.cycle[i] != self.cycle[i - 1] + 1 {
                bounds.push(i);
            }
        }
        bounds.push(n);
        bounds
    }
}

/// Options of [`report_with`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReportOptions {
    /// `cyclictest -h N` output of the same run, overlaid on the latency histogram.
    pub cyclictest: Option<PathBuf>,
}

/// Reads the log (all parts of its session), analyses it and renders every figure and the
/// summary into `out_dir`.
pub fn report(log: &Path, out_dir: &Path) -> Result<ReportPaths> {
    report_with(log, out_dir, &ReportOptions::default())
}

/// [`report`] with options.
pub fn report_with(log: &Path, out_dir: &Path, opts: &ReportOptions) -> Result<ReportPaths> {
    let cyclictest = opts
        .cyclictest
        .as_deref()
        .map(|p| {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            parse_cyclictest(&text).with_context(|| format!("{}", p.display()))
        })
        .transpose()?;
    let parts = session_parts(log);
    let is_csv = |p: &Path| p.extension().is_some_and(|e| e == "csv");
    // first pass: the logger's events (gap causes) and metadata (control period, limits)
    let mut events: Vec<LogEvent> = Vec::new();
    let mut period_s = 0.001;
    let mut u_max_v = crate::analysis::default_u_max_v();
    let mut max_tracking_error_deg = hiprehab_core::config::Config::default()
        .limits
        .max_tracking_error_deg;
    for part in parts.iter().filter(|p| !is_csv(p)) {
        let (ev, stats) =
            read_mcap_events(part).with_context(|| format!("reading {}", part.display()))?;
        events.extend(ev);
        let meta = |k: &str| stats.metadata.get(k).and_then(|v| v.parse::<f64>().ok());
        if let Some(p) = meta("period_s") {
            period_s = p;
        }
        if let Some(u) = meta("u_max_v") {
            u_max_v = u;
        }
        if let Some(e) = meta("max_tracking_error_deg") {
            max_tracking_error_deg = e;
        }
    }
    let mut analyzer = Analyzer::new(
        AnalyzerConfig {
            period_s,
            u_max_v,
            ..Default::default()
        },
        Vec::new(),
    );
    for e in events.iter().filter(|e| e.kind == "gap") {
        if let Some(c) = e.cause.as_deref().and_then(GapCause::parse) {
            analyzer.note_gap_cause(e.first_cycle, c);
        }
    }
    let mut cols = Columns::default();
    let mut files = Vec::new();
    let mut t0: Option<u64> = None;
    for part in &parts {
        let mut samples = 0u64;
        let (mut first, mut last) = (None, None);
        read_log_file(
            part,
            |t| {
                let base = *t0.get_or_insert(t.timestamp_ns);
                analyzer.push(&t);
                cols.push(&t, base);
                samples += 1;
                first.get_or_insert(t.cycle);
                last = Some(t.cycle);
                Ok(())
            },
            |_| {},
        )
        .with_context(|| format!("reading {}", part.display()))?;
        let bytes = std::fs::metadata(part).map(|m| m.len()).unwrap_or(0);
        files.push(PartInfo {
            mcap: part.clone(),
            csv: None,
            mcap_bytes: if is_csv(part) { 0 } else { bytes },
            csv_bytes: if is_csv(part) { bytes } else { 0 },
            samples,
            first_cycle: first,
            last_cycle: last,
        });
    }
    if cols.t.is_empty() {
        bail!("{}: no telemetry samples", log.display());
    }
    // a gap the logger logged after the last sample (its queue overflowed at the very end)
    let last_cycle = *cols.cycle.last().expect("samples");
    let trailing = events
        .iter()
        .filter(|e| e.kind == "gap" && e.first_cycle > last_cycle)
        .map(|e| (e.first_cycle, e.last_cycle.unwrap_or(e.first_cycle)))
        .next_back();
    let (analysis, hist) = analyzer.finish(trailing);
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;
    let summary = Summary {
        logger: None,
        files,
        analysis,
    };
    let summary_md = out_dir.join("summary.md");
    let summary_json = out_dir.join("summary.json");
    summary.write(
        &summary_md,
        &summary_json,
        &format!("hiprehab report: {}", log.display()),
    )?;

    register_font();
    let mut out = ReportPaths {
        summary_md,
        summary_json,
        ..Default::default()
    };
    let segs = &summary.analysis.segments;
    let x_range = (0.0, cols.t.last().copied().unwrap_or(1.0).max(1e-3));
    let bounds = cols.bounds();
    let series = |y: &[f32]| envelope(&cols.t, &bounds, |i| y[i] as f64);
    let negated = |y: &[f32]| envelope(&cols.t, &bounds, |i| -(y[i] as f64));
    let across = |v: f64| {
        vec![
            vec![(x_range.0, v), (x_range.1, v)],
            vec![(x_range.0, -v), (x_range.1, -v)],
        ]
    };
    for leg in active_legs(cols.leg_mask) {
        let l = leg as usize;
        let name = LEG_NAMES[l];
        let slots: Vec<usize> = active_motor_slots(1 << leg).collect();
        let angle = Figure {
            title: format!("Motor angles, {name} leg: desired vs measured"),
            x_range,
            segments: segs,
            panels: slots
                .iter()
                .map(|&s| Panel {
                    caption: format!(
                        "motor {} (θ{}1)",
                        s % MOTORS_PER_LEG + 1,
                        s % MOTORS_PER_LEG + 1
                    ),
                    y_label: "angle (°)".into(),
                    lines: vec![
                        Line::new("measured θ_meas", RED, false, series(&cols.meas_deg[s])),
                        Line::new("desired θ_ref", BLUE, true, series(&cols.ref_deg[s])),
                    ],
                })
                .collect(),
        };
        push_both(
            &mut out,
            render(
                &out_dir.join(format!("angles_{name}")),
                (1400, 1050),
                &angle,
            )?,
        );
        let error = Figure {
            title: format!("Tracking error e = θ_ref − θ_meas, {name} leg"),
            x_range,
            segments: segs,
            panels: slots
                .iter()
                .map(|&s| {
                    let e = series(&cols.e_deg[s]);
                    let peak = e.iter().flatten().map(|p| p.1.abs()).fold(0.0, f64::max);
                    // the Table-4 bound of each exercise, over the exercise
                    let table4: Vec<Vec<(f64, f64)>> = segs
                        .iter()
                        .filter_map(|g| {
                            let b = g
                                .motors
                                .iter()
                                .find(|m| m.slot == s)
                                .and_then(|m| m.quality.paper.as_ref())?
                                .bound_deg;
                            let (a, z) = (g.start_s, g.start_s + g.duration_s);
                            Some([vec![(a, b), (z, b)], vec![(a, -b), (z, -b)]])
                        })
                        .flatten()
                        .collect();
                    let mut caption = format!("motor {}", s % MOTORS_PER_LEG + 1);
                    let mut lines = vec![Line::new(
                        "tracking error e",
                        RGBColor(0, 110, 60),
                        false,
                        e,
                    )];
                    if !table4.is_empty() {
                        lines.push(Line::limit(
                            "± Table-4 bound (paper's max error)",
                            RGBColor(200, 120, 0),
                            table4,
                        ));
                    }
                    // the fault limit, drawn when it does not flatten the error to a line
                    if max_tracking_error_deg <= 4.0 * peak.max(0.05) {
                        lines.push(Line::limit(
                            &format!("± fault limit {}°", format_value(max_tracking_error_deg)),
                            RGBColor(200, 0, 0),
                            across(max_tracking_error_deg),
                        ));
                    } else {
                        caption.push_str(&format!(
                            "   (fault limit ±{}°, limits.max_tracking_error_deg, off scale: {:.0}× the peak)",
                            format_value(max_tracking_error_deg),
                            max_tracking_error_deg / peak.max(1e-9)
                        ));
                    }
                    Panel {
                        caption,
                        y_label: "error (°)".into(),
                        lines,
                    }
                })
                .collect(),
        };
        push_both(
            &mut out,
            render(&out_dir.join(format!("error_{name}")), (1400, 1050), &error)?,
        );
        let command = Figure {
            title: format!("Command and current, {name} leg: u (V) within the rail, current (A) within the allowed current"),
            x_range,
            segments: segs,
            panels: slots
                .iter()
                .flat_map(|&s| {
                    let m = s % MOTORS_PER_LEG + 1;
                    let mut allowed = series(&cols.current_limit_a[s]);
                    allowed.extend(negated(&cols.current_limit_a[s]));
                    [
                        Panel {
                            caption: format!("motor {m}: command"),
                            y_label: "u (V)".into(),
                            lines: vec![
                                Line::new("u", RGBColor(20, 20, 20), false, series(&cols.u_v[s])),
                                Line::new("model feed-forward u_ff", RGBColor(255, 130, 0), true, series(&cols.u_ff_v[s])),
                                Line::limit(&format!("± rail u_max {} V", format_value(u_max_v)), RGBColor(200, 0, 0), across(u_max_v)),
                            ],
                        },
                        Panel {
                            caption: format!("motor {m}: current"),
                            y_label: "I (A)".into(),
                            lines: vec![
                                Line::new("measured current", RED, false, series(&cols.current_a[s])),
                                Line::limit("± allowed current (I²t)", RGBColor(110, 110, 110), allowed),
                            ],
                        },
                    ]
                })
                .collect(),
        };
        push_both(
            &mut out,
            render(
                &out_dir.join(format!("command_{name}")),
                (1400, 1800),
                &command,
            )?,
        );
        let axis_caption = [
            "α: flexion (+) / extension, about X",
            "β: about Y (right leg: + = adduction)",
            "γ: about Z (right leg: + = internal rotation)",
        ];
        let pose = Figure {
            title: format!(
                "Pose, {name} leg: reference vs forward kinematics of the measured angles"
            ),
            x_range,
            segments: segs,
            panels: (0..3)
                .map(|a| Panel {
                    caption: if l == 0 {
                        axis_caption[a].to_owned()
                    } else {
                        ["α, about X", "β, about Y", "γ, about Z"][a].to_owned()
                    },
                    y_label: "angle (°)".into(),
                    lines: vec![
                        Line::new(
                            "FK of measured",
                            RED,
                            false,
                            series(&cols.pose_fk_deg[l][a]),
                        ),
                        Line::new("reference", BLUE, true, series(&cols.pose_ref_deg[l][a])),
                    ],
                })
                .collect(),
        };
        push_both(
            &mut out,
            render(&out_dir.join(format!("pose_{name}")), (1400, 1050), &pose)?,
        );
    }
    let latency = Latency {
        hist: &hist,
        cyclictest: cyclictest.as_ref(),
        cyclictest_name: opts
            .cyclictest
            .as_deref()
            .and_then(Path::file_name)
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        deadline_us: period_s * 1e6,
        wake_over_time: envelope(&cols.t, &bounds, |i| cols.wake_us[i] as f64),
        x_range,
    };
    push_both(
        &mut out,
        render_latency(&out_dir.join("latency"), &latency)?,
    );
    Ok(out)
}

fn push_both(out: &mut ReportPaths, (png, svg): (PathBuf, PathBuf)) {
    out.png.push(png);
    out.svg.push(svg);
}

/// Line pieces of `y(i)` against `t[i]`: one per run `bounds[k]..bounds[k + 1]` (the gaps break
/// the line), each decimated to a min/max envelope (about 3000 points in all).
fn envelope(t: &[f64], bounds: &[usize], y: impl Fn(usize) -> f64) -> Vec<Vec<(f64, f64)>> {
    const MAX_POINTS: usize = 3000;
    let n = t.len().max(1);
    let mut out = Vec::new();
    for w in bounds.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = b - a;
        if len == 0 {
            continue;
        }
        let budget = ((MAX_POINTS as f64 * len as f64 / n as f64).ceil() as usize).max(4);
        if len <= budget {
            out.push((a..b).map(|i| (t[i], y(i))).collect());
            continue;
        }
        let bucket = (2 * len).div_ceil(budget);
        let mut piece = Vec::with_capacity(budget + 2);
        let mut i = a;
        while i < b {
            let e = (i + bucket).min(b);
            let (mut lo, mut hi) = (i, i);
            for j in i..e {
                if y(j) < y(lo) {
                    lo = j;
                }
                if y(j) > y(hi) {
                    hi = j;
                }
            }
            for j in if lo <= hi { [lo, hi] } else { [hi, lo] } {
                piece.push((t[j], y(j)));
            }
            i = e;
        }
        out.push(piece);
    }
    out
}

/// Clips the polyline `pts` to the box `x × y` (Liang–Barsky per segment): the pieces inside,
/// a new piece wherever the line leaves the box. Non-finite points break the line.
fn clip_polyline(pts: &[(f64, f64)], x: (f64, f64), y: (f64, f64)) -> Vec<Vec<(f64, f64)>> {
    let inside = |p: (f64, f64)| p.0 >= x.0 && p.0 <= x.1 && p.1 >= y.0 && p.1 <= y.1;
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    let flush = |cur: &mut Vec<(f64, f64)>, out: &mut Vec<Vec<(f64, f64)>>| {
        if !cur.is_empty() {
            out.push(std::mem::take(cur));
        }
    };
    if pts.len() == 1 && inside(pts[0]) {
        return vec![pts.to_vec()];
    }
    for w in pts.windows(2) {
        let (p, q) = (w[0], w[1]);
        if !(p.0.is_finite() && p.1.is_finite() && q.0.is_finite() && q.1.is_finite()) {
            flush(&mut cur, &mut out);
            continue;
        }
        let (dx, dy) = (q.0 - p.0, q.1 - p.1);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        let mut visible = true;
        for (pk, qk) in [
            (-dx, p.0 - x.0),
            (dx, x.1 - p.0),
            (-dy, p.1 - y.0),
            (dy, y.1 - p.1),
        ] {
            if pk == 0.0 {
                if qk < 0.0 {
                    visible = false;
                    break;
                }
            } else {
                let r = qk / pk;
                if pk < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
            }
        }
        if !visible || t0 > t1 {
            flush(&mut cur, &mut out);
            continue;
        }
        let a = if t0 > 0.0 {
            (p.0 + t0 * dx, p.1 + t0 * dy)
        } else {
            p
        };
        let b = if t1 < 1.0 {
            (p.0 + t1 * dx, p.1 + t1 * dy)
        } else {
            q
        };
        if t0 > 0.0 || cur.is_empty() {
            flush(&mut cur, &mut out);
            cur.push(a);
        }
        cur.push(b);
        if t1 < 1.0 {
            flush(&mut cur, &mut out);
        }
    }
    flush(&mut cur, &mut out);
    out
}

struct Line {
    label: String,
    color: RGBColor,
    dashed: bool,
    /// A limit: drawn thinner, never the data.
    limit: bool,
    pieces: Vec<Vec<(f64, f64)>>,
}

impl Line {
    fn new(label: &str, color: RGBColor, dashed: bool, pieces: Vec<Vec<(f64, f64)>>) -> Self {
        Line {
            label: label.to_owned(),
            color,
            dashed,
            limit: false,
            pieces,
        }
    }

    /// A limit line (dashed, thin).
    fn limit(label: &str, color: RGBColor, pieces: Vec<Vec<(f64, f64)>>) -> Self {
        Line {
            limit: true,
            ..Line::new(label, color, true, pieces)
        }
    }
}

struct Panel {
    caption: String,
    y_label: String,
    lines: Vec<Line>,
}

struct Figure<'a> {
    title: String,
    x_range: (f64, f64),
    segments: &'a [Segment],
    panels: Vec<Panel>,
}

fn y_range(p: &Panel) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for l in &p.lines {
        for pc in &l.pieces {
            for (_, y) in pc {
                if y.is_finite() {
                    lo = lo.min(*y);
                    hi = hi.max(*y);
                }
            }
        }
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let span = (hi - lo).max(1e-6 * hi.abs().max(lo.abs())).max(1e-9);
    // room on top for the legend
    (lo - 0.08 * span, hi + 0.25 * span)
}

fn de<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> anyhow::Error {
    anyhow!("plotting: {e}")
}

const SEGMENT_COLORS: [RGBColor; 4] = [
    RGBColor(255, 170, 0),
    RGBColor(0, 160, 255),
    RGBColor(170, 0, 255),
    RGBColor(120, 120, 120),
];

fn segment_color(name: &str) -> RGBColor {
    match name {
        "flexion" => SEGMENT_COLORS[0],
        "abduction" => SEGMENT_COLORS[1],
        "rotation" => SEGMENT_COLORS[2],
        _ => SEGMENT_COLORS[3],
    }
}

type Chart2d<'a, DB, X, Y> = ChartContext<'a, DB, Cartesian2d<X, Y>>;

/// Draws one line piece, already clipped to the chart. `bitmap`: wide solid lines segment by
/// segment and dashed ones 1 px wide, never plotters' polygon of a wide polyline (see the module
/// docs).
fn draw_piece<DB, X, Y>(
    chart: &mut Chart2d<'_, DB, X, Y>,
    pc: &[(f64, f64)],
    style: ShapeStyle,
    dashed: bool,
    bitmap: bool,
) -> Result<()>
where
    DB: DrawingBackend,
    DB::ErrorType: 'static,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    match (dashed, bitmap && style.stroke_width > 1) {
        (true, wide_bitmap) => {
            let style = if wide_bitmap {
                style.stroke_width(1)
            } else {
                style
            };
            chart
                .draw_series(DashedLineSeries::new(pc.iter().copied(), 10, 6, style))
                .map_err(de)?;
        }
        (false, true) => {
            chart
                .draw_series(
                    pc.windows(2)
                        .map(|w| PathElement::new(vec![w[0], w[1]], style)),
                )
                .map_err(de)?;
        }
        (false, false) => {
            chart
                .draw_series(LineSeries::new(pc.iter().copied(), style))
                .map_err(de)?;
        }
    }
    Ok(())
}

/// Draws `lines` on `chart` (clipped to `x` × `y`), each with its legend entry.
fn draw_lines<DB, X, Y>(
    chart: &mut Chart2d<'_, DB, X, Y>,
    lines: &[Line],
    x: (f64, f64),
    y: (f64, f64),
    bitmap: bool,
) -> Result<()>
where
    DB: DrawingBackend,
    DB::ErrorType: 'static,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    for l in lines {
        let style = ShapeStyle {
            color: l.color.to_rgba(),
            filled: false,
            stroke_width: if l.limit { 1 } else { 2 },
        };
        for pc in &l.pieces {
            for c in clip_polyline(pc, x, y) {
                draw_piece(chart, &c, style, l.dashed, bitmap)?;
            }
        }
        let legend_style = style.stroke_width(2);
        chart
            .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())
            .map_err(de)?
            .label(l.label.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 28, y)], legend_style));
    }
    Ok(())
}

fn draw_figure<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    fig: &Figure,
    bitmap: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(de)?;
    let root = root.titled(&fig.title, (FONT_NAME, 28)).map_err(de)?;
    let areas = root.split_evenly((fig.panels.len().max(1), 1));
    let last = fig.panels.len().saturating_sub(1);
    for (k, (area, p)) in areas.iter().zip(&fig.panels).enumerate() {
        let (y0, y1) = y_range(p);
        let mut chart = ChartBuilder::on(area)
            .caption(&p.caption, (FONT_NAME, 20))
            .margin_left(12)
            .margin_right(24)
            .margin_top(4)
            .margin_bottom(4)
            .x_label_area_size(if k == last { 48 } else { 30 })
            .y_label_area_size(90)
            .build_cartesian_2d(fig.x_range.0..fig.x_range.1, y0..y1)
            .map_err(de)?;
        let (x_ticks, y_ticks) = (12, 6);
        let x_fmt = TickFormat::new(fig.x_range.0, fig.x_range.1, x_ticks);
        let y_fmt = TickFormat::new(y0, y1, y_ticks);
        let x_label = |v: &f64| x_fmt.format(*v);
        let y_label = |v: &f64| y_fmt.format(*v);
        let mut mesh = chart.configure_mesh();
        mesh.y_desc(p.y_label.as_str())
            .label_style((FONT_NAME, 15))
            .axis_desc_style((FONT_NAME, 17))
            .light_line_style(RGBColor(246, 246, 246))
            .bold_line_style(RGBColor(210, 210, 210))
            .x_labels(x_ticks)
            .y_labels(y_ticks)
            .x_label_formatter(&x_label)
            .y_label_formatter(&y_label);
        if k == last {
            mesh.x_desc("time (s)");
        }
        mesh.draw().map_err(de)?;
        for s in fig.segments {
            let xa = s.start_s.clamp(fig.x_range.0, fig.x_range.1);
            let xb = (s.start_s + s.duration_s).clamp(fig.x_range.0, fig.x_range.1);
            let c = segment_color(&s.name);
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(xa, y0), (xb, y1)],
                    c.mix(0.10).filled(),
                )))
                .map_err(de)?;
            if k == 0 {
                chart
                    .draw_series(std::iter::once(
                        EmptyElement::at((xa, y1))
                            + Text::new(
                                format!("{}. {}", s.index, s.name),
                                (4, 4),
                                (FONT_NAME, 15).into_font().color(&c.mix(0.9)),
                            ),
                    ))
                    .map_err(de)?;
            }
        }
        draw_lines(&mut chart, &p.lines, fig.x_range, (y0, y1), bitmap)?;
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(RGBColor(160, 160, 160))
            .label_font((FONT_NAME, 15))
            .draw()
            .map_err(de)?;
    }
    Ok(())
}

/// Tick labels of an axis over `lo..hi` with about `n` ticks: the decimals of the tick step, and
/// `0` for a tick within a thousandth of a step of zero (a float sum such as −5.6e-17).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickFormat {
    step: f64,
    decimals: usize,
}

impl TickFormat {
    /// The format of an axis `lo..hi` with about `n` ticks.
    pub fn new(lo: f64, hi: f64, n: usize) -> Self {
        let span = (hi - lo).abs();
        let step = if span.is_finite() && span > 0.0 {
            span / n.max(1) as f64
        } else {
            1.0
        };
        // a step of 0.04 is labelled like ticks at 0.05 (2 decimals), 0.5 with 1, 2 with 0
        let decimals = (-step.log10() - 1e-9).ceil().clamp(0.0, 9.0) as usize;
        TickFormat { step, decimals }
    }

    /// The label of the tick at `v`.
    pub fn format(&self, v: f64) -> String {
        if !v.is_finite() {
            return format!("{v}");
        }
        if v.abs() < 1e-3 * self.step {
            return "0".into();
        }
        let d = self.decimals;
        let s = format!("{v:.d$}");
        // never "-0.00"
        if s.trim_start_matches('-')
            .chars()
            .all(|c| c == '0' || c == '.')
        {
            "0".into()
        } else {
            s
        }
    }
}

/// A value in a label: at most 3 significant decimals, no trailing zeros (`5`, `12`, `0.05`).
pub(crate) fn format_value(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_owned()
    }
}

fn render(base: &Path, size: (u32, u32), fig: &Figure) -> Result<(PathBuf, PathBuf)> {
    let png = base.with_extension("png");
    let svg = base.with_extension("svg");
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        draw_figure(&root, fig, true)?;
        root.present()
            .map_err(de)
            .with_context(|| format!("writing {}", png.display()))?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        draw_figure(&root, fig, false)?;
        root.present()
            .map_err(de)
            .with_context(|| format!("writing {}", svg.display()))?;
    }
    Ok((png, svg))
}

// ---------------------------------------------------------------------------------------------
// Latency
// ---------------------------------------------------------------------------------------------

/// A `cyclictest -h N` histogram (`-q`: the histogram and its `#` summary lines): one row per
/// µs bin, `bin count(thread 0) count(thread 1) …`, then `# Total:`, `# Min Latencies:`,
/// `# Avg Latencies:`, `# Max Latencies:`, `# Histogram Overflows:` with one field per thread.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CyclictestHist {
    /// Measuring threads (count columns).
    pub threads: usize,
    /// Per µs bin (the index), the count summed over the threads.
    pub bins: Vec<u64>,
    /// `# Total:` per thread (samples measured).
    pub totals: Vec<u64>,
    /// `# Min Latencies:` per thread, µs.
    pub min_us: Vec<u64>,
    /// `# Avg Latencies:` per thread, µs.
    pub avg_us: Vec<u64>,
    /// `# Max Latencies:` per thread, µs.
    pub max_us: Vec<u64>,
    /// `# Histogram Overflows:` per thread: samples at or beyond the last bin.
    pub overflows: Vec<u64>,
}

impl CyclictestHist {
    /// Samples in the bins and the overflows.
    pub fn samples(&self) -> u64 {
        self.bins.iter().sum::<u64>() + self.overflows.iter().sum::<u64>()
    }

    /// The same distribution as an HdrHistogram in ns (a bin `k` is `k` µs; an overflow is
    /// recorded at the largest `# Max Latencies:`, at least the first value past the bins).
    pub fn to_histogram(&self) -> Histogram<u64> {
        let mut h = Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid bounds");
        for (k, &c) in self.bins.iter().enumerate() {
            if c > 0 {
                h.saturating_record_n(k as u64 * 1000, c);
            }
        }
        let over: u64 = self.overflows.iter().sum();
        if over > 0 {
            let max = self.max_us.iter().copied().max().unwrap_or(0);
            h.saturating_record_n(max.max(self.bins.len() as u64) * 1000, over);
        }
        h
    }
}

/// Parses `cyclictest -h N` output ([`CyclictestHist`]).
pub fn parse_cyclictest(text: &str) -> Result<CyclictestHist> {
    let mut h = CyclictestHist::default();
    let numbers = |s: &str, line: usize| -> Result<Vec<u64>> {
        s.split_whitespace()
            .map(|f| {
                f.parse::<u64>()
                    .map_err(|_| anyhow!("line {line}: {f:?} is not a count"))
            })
            .collect()
    };
    for (n, raw) in text.lines().enumerate() {
        let line = raw.trim();
        let lineno = n + 1;
        if let Some(rest) = line.strip_prefix('#') {
            let rest = rest.trim();
            let Some((key, values)) = rest.split_once(':') else {
                continue;
            };
            let slot = match key.trim() {
                "Total" => &mut h.totals,
                "Min Latencies" => &mut h.min_us,
                "Avg Latencies" => &mut h.avg_us,
                "Max Latencies" => &mut h.max_us,
                "Histogram Overflows" => &mut h.overflows,
                _ => continue,
            };
            *slot = numbers(values, lineno)?;
            continue;
        }
        if line.is_empty() || !line.starts_with(|c: char| c.is_ascii_digit()) {
            continue;
        }
        let v = numbers(line, lineno)?;
        if v.len() < 2 {
            bail!("line {lineno}: a histogram row is `bin count…`, got {line:?}");
        }
        if h.threads == 0 {
            h.threads = v.len() - 1;
        } else if v.len() - 1 != h.threads {
            bail!(
                "line {lineno}: {} count columns, earlier rows have {}",
                v.len() - 1,
                h.threads
            );
        }
        let bin = v[0] as usize;
        if bin > 10_000_000 {
            bail!("line {lineno}: bin {bin} µs is implausible");
        }
        if h.bins.len() <= bin {
            h.bins.resize(bin + 1, 0);
        }
        h.bins[bin] += v[1..].iter().sum::<u64>();
    }
    if h.threads == 0 {
        bail!("no histogram rows: not `cyclictest -h N` output");
    }
    Ok(h)
}

/// A bin width (µs, 1-2-5 steps) giving at most `max_bins` bins up to `x_max_us`.
fn bin_width_us(x_max_us: f64, max_bins: usize) -> f64 {
    let mut w = 1.0;
    loop {
        for m in [1.0, 2.0, 5.0] {
            if x_max_us / (w * m) <= max_bins as f64 {
                return w * m;
            }
        }
        w *= 10.0;
    }
}

/// Counts of `h` (values in ns) in bins of `bin_us` µs from 0: `n_bins` bins and the count at
/// or beyond their end.
fn bin_counts(h: &Histogram<u64>, bin_us: f64, n_bins: usize) -> (Vec<u64>, u64) {
    let mut bins = vec![0u64; n_bins];
    let mut over = 0;
    for v in h.iter_recorded() {
        let value_ns = h.median_equivalent(v.value_iterated_to());
        let k = (value_ns as f64 / 1000.0 / bin_us).floor() as usize;
        match bins.get_mut(k) {
            Some(b) => *b += v.count_at_value(),
            None => over += v.count_at_value(),
        }
    }
    (bins, over)
}

/// The step outline of `counts` in bins of `bin_us` for a log count axis: an empty bin is drawn
/// at `floor` (the bottom of the axis), so the outline drops to it instead of to log(0).
fn step_points(counts: &[u64], bin_us: f64, floor: f64) -> Vec<(f64, f64)> {
    let mut pts = Vec::with_capacity(2 * counts.len());
    for (k, &c) in counts.iter().enumerate() {
        let y = if c == 0 { floor } else { c as f64 };
        pts.push((k as f64 * bin_us, y));
        pts.push(((k + 1) as f64 * bin_us, y));
    }
    pts
}

/// Samples of `h` (ns) later than `deadline_us`.
fn late_count(h: &Histogram<u64>, deadline_us: f64) -> u64 {
    let d = (deadline_us * 1000.0) as u64;
    h.iter_recorded()
        .filter(|v| h.lowest_equivalent(v.value_iterated_to()) > d)
        .map(|v| v.count_at_value())
        .sum()
}

/// What the latency figure shows.
struct Latency<'a> {
    /// Wake-up latency, compute, round trip of the recording (ns).
    hist: &'a [Histogram<u64>; 3],
    cyclictest: Option<&'a CyclictestHist>,
    cyclictest_name: String,
    /// One control period, µs: a later wake-up misses its slot.
    deadline_us: f64,
    /// Wake-up latency (µs) over time (s), min/max envelope.
    wake_over_time: Vec<Vec<(f64, f64)>>,
    x_range: (f64, f64),
}

const LATENCY_COLORS: [RGBColor; 4] = [
    BLUE,
    RGBColor(0, 140, 70),
    RGBColor(230, 120, 0),
    RGBColor(40, 40, 40),
];
const DEADLINE_COLOR: RGBColor = RGBColor(170, 0, 140);

impl Latency<'_> {
    /// Named distributions: the three of the recording, then cyclictest's.
    fn series(&self) -> Vec<(String, Histogram<u64>)> {
        let mut v: Vec<(String, Histogram<u64>)> = ["wake latency", "compute", "round trip"]
            .iter()
            .zip(self.hist.iter())
            .map(|(n, h)| (n.to_string(), h.clone()))
            .collect();
        if let Some(c) = self.cyclictest {
            v.push((
                format!("cyclictest ({})", self.cyclictest_name),
                c.to_histogram(),
            ));
        }
        v
    }
}

/// Points `(1/(1−p), value µs)` of a histogram, HdrHistogram style (20 per decade).
fn percentile_points(h: &Histogram<u64>, x_max: f64) -> Vec<(f64, f64)> {
    if h.is_empty() {
        return Vec::new();
    }
    let mut pts = Vec::new();
    let decades = x_max.log10();
    let steps = (decades * 20.0).ceil() as usize;
    for k in 0..=steps {
        let x = 10f64.powf(k as f64 / 20.0).min(x_max);
        let q = 1.0 - 1.0 / x;
        pts.push((x, h.value_at_quantile(q) as f64 / 1000.0));
    }
    // the maximum at the right edge (never below the last percentile point)
    let last = pts.last().map_or(0.0, |p| p.1);
    pts.push((x_max, (h.max() as f64 / 1000.0).max(last)));
    pts
}

fn legend_of(name: &str, h: &Histogram<u64>) -> String {
    format!(
        "{name}: p50 {:.1}, p99 {:.1}, p99.9 {:.1}, max {:.1} µs (n = {})",
        h.value_at_quantile(0.5) as f64 / 1000.0,
        h.value_at_quantile(0.99) as f64 / 1000.0,
        h.value_at_quantile(0.999) as f64 / 1000.0,
        h.max() as f64 / 1000.0,
        h.len()
    )
}

/// The count histogram, log count axis, with the deadline.
fn draw_count_histogram<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    lat: &Latency,
    series: &[(String, Histogram<u64>)],
    bitmap: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let max_us = series
        .iter()
        .map(|(_, h)| h.max() as f64 / 1000.0)
        .fold(0.0, f64::max);
    let x_max = (max_us.max(lat.deadline_us) * 1.05).max(10.0);
    let bin_us = bin_width_us(x_max, 600);
    let n_bins = (x_max / bin_us).ceil() as usize;
    let x_max = n_bins as f64 * bin_us;
    let floor = 0.5;
    let mut lines = Vec::new();
    let mut c_max = 1u64;
    for (i, (name, h)) in series.iter().enumerate() {
        if h.is_empty() {
            continue;
        }
        let (counts, over) = bin_counts(h, bin_us, n_bins);
        c_max = c_max.max(counts.iter().copied().max().unwrap_or(0));
        let label = format!(
            "{name}: n = {}{}",
            h.len(),
            if over > 0 {
                format!(", {over} beyond the axis")
            } else {
                String::new()
            }
        );
        lines.push(Line::new(
            &label,
            LATENCY_COLORS[i % LATENCY_COLORS.len()],
            false,
            vec![step_points(&counts, bin_us, floor)],
        ));
    }
    let y_max = 10f64.powf((c_max as f64 * 3.0).log10().ceil());
    lines.push(Line::limit(
        &format!(
            "deadline: one period, {} µs (a later wake-up misses its slot)",
            format_value(lat.deadline_us)
        ),
        DEADLINE_COLOR,
        vec![vec![(lat.deadline_us, floor), (lat.deadline_us, y_max)]],
    ));
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!(
                "Latency histogram ({} µs bins, log count axis)",
                format_value(bin_us)
            ),
            (FONT_NAME, 22),
        )
        .margin(15)
        .margin_right(40)
        .x_label_area_size(50)
        .y_label_area_size(90)
        .build_cartesian_2d(0.0..x_max, (floor..y_max).log_scale())
        .map_err(de)?;
    let x_fmt = TickFormat::new(0.0, x_max, 12);
    let x_label = |v: &f64| x_fmt.format(*v);
    let y_label = |v: &f64| {
        if *v < 1.0 {
            String::new()
        } else {
            format_value(*v)
        }
    };
    chart
        .configure_mesh()
        .x_desc("latency (µs)")
        .y_desc("samples per bin (log)")
        .label_style((FONT_NAME, 16))
        .axis_desc_style((FONT_NAME, 18))
        .x_labels(12)
        .x_label_formatter(&x_label)
        .y_label_formatter(&y_label)
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(210, 210, 210))
        .draw()
        .map_err(de)?;
    draw_lines(&mut chart, &lines, (0.0, x_max), (floor, y_max), bitmap)?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.9))
        .border_style(RGBColor(160, 160, 160))
        .label_font((FONT_NAME, 16))
        .draw()
        .map_err(de)?;
    Ok(())
}

/// The percentiles on a `1/(1 − p)` axis (HdrHistogram style).
fn draw_percentiles<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    series: &[(String, Histogram<u64>)],
    bitmap: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let n = series
        .iter()
        .map(|(_, h)| h.len())
        .max()
        .unwrap_or(1)
        .max(10);
    // the last meaningful percentile is 1 − 1/n; round the axis up to a decade
    let x_max = 10f64.powf((n as f64).log10().ceil()).max(10.0);
    let pts: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|(_, h)| percentile_points(h, x_max))
        .collect();
    let y_max = pts
        .iter()
        .flatten()
        .map(|p| p.1)
        .fold(0.0, f64::max)
        .max(1.0);
    let y_min_pos = pts
        .iter()
        .flatten()
        .map(|p| p.1)
        .filter(|v| *v > 0.0)
        .fold(f64::INFINITY, f64::min);
    // a log time axis when the quantities differ by more than ~30× (µs compute next to a ms
    // wake-latency tail), else linear as HdrHistogram plots usually are
    let log_y = y_min_pos.is_finite() && y_max / y_min_pos > 30.0;
    let (lo, hi) = if log_y {
        (
            10f64.powf((y_min_pos * 0.8).log10().floor()),
            10f64.powf((y_max * 1.5).log10().ceil()),
        )
    } else {
        (0.0, y_max * 1.15)
    };
    let lines: Vec<Line> = series
        .iter()
        .zip(&pts)
        .enumerate()
        .filter(|(_, (_, p))| !p.is_empty())
        .map(|(i, ((name, h), p))| {
            Line::new(
                &legend_of(name, h),
                LATENCY_COLORS[i % LATENCY_COLORS.len()],
                false,
                vec![p.iter().map(|&(x, y)| (x, y.max(lo))).collect()],
            )
        })
        .collect();
    let decades = x_max.log10().round() as usize;
    let x_fmt = |x: &f64| {
        let p = 100.0 * (1.0 - 1.0 / x);
        let digits = (x.log10().round() as i32 - 2).max(0) as usize;
        format!("{p:.digits$}%")
    };
    let y_fmt = TickFormat::new(lo, hi, 8);
    let y_label = |v: &f64| {
        if log_y {
            format_value(*v)
        } else {
            y_fmt.format(*v)
        }
    };
    macro_rules! chart_with_y {
        ($y:expr) => {{
            let mut chart = ChartBuilder::on(area)
                .caption(
                    "Cycle timing by percentile (HdrHistogram style)",
                    (FONT_NAME, 22),
                )
                .margin(15)
                .margin_right(40)
                .x_label_area_size(50)
                .y_label_area_size(90)
                .build_cartesian_2d((1.0..x_max).log_scale(), $y)
                .map_err(de)?;
            chart
                .configure_mesh()
                .x_desc("percentile")
                .y_desc(if log_y {
                    "time (µs, log scale)"
                } else {
                    "time (µs)"
                })
                .label_style((FONT_NAME, 16))
                .axis_desc_style((FONT_NAME, 18))
                .x_labels(decades + 1)
                .x_label_formatter(&x_fmt)
                .y_label_formatter(&y_label)
                .light_line_style(RGBColor(240, 240, 240))
                .bold_line_style(RGBColor(210, 210, 210))
                .draw()
                .map_err(de)?;
            draw_lines(&mut chart, &lines, (1.0, x_max), (lo, hi), bitmap)?;
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.9))
                .border_style(RGBColor(160, 160, 160))
                .label_font((FONT_NAME, 16))
                .draw()
                .map_err(de)?;
        }};
    }
    if log_y {
        chart_with_y!((lo..hi).log_scale());
    } else {
        chart_with_y!(lo..hi);
    }
    Ok(())
}

/// The wake-up latency over time (max per pixel column, log axis) against the deadline.
fn draw_latency_strip<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    lat: &Latency,
    bitmap: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let vals = lat.wake_over_time.iter().flatten().map(|p| p.1);
    let max = vals.clone().fold(0.0, f64::max).max(lat.deadline_us);
    let min_pos = vals.filter(|v| *v > 0.0).fold(f64::INFINITY, f64::min);
    let lo = if min_pos.is_finite() {
        10f64.powf(min_pos.log10().floor())
    } else {
        1.0
    };
    let hi = 10f64.powf((max * 2.0).log10().ceil());
    let late = late_count(&lat.hist[0], lat.deadline_us);
    let (x0, x1) = lat.x_range;
    let lines = vec![
        Line::new(
            "wake latency (min/max per pixel column)",
            BLUE,
            false,
            lat.wake_over_time
                .iter()
                .map(|pc| pc.iter().map(|&(t, y)| (t, y.max(lo))).collect())
                .collect(),
        ),
        Line::limit(
            &format!("deadline {} µs", format_value(lat.deadline_us)),
            DEADLINE_COLOR,
            vec![vec![(x0, lat.deadline_us), (x1, lat.deadline_us)]],
        ),
    ];
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!(
                "Wake-up latency over time: {late} of {} wake-ups past the deadline",
                lat.hist[0].len()
            ),
            (FONT_NAME, 22),
        )
        .margin(15)
        .margin_right(40)
        .x_label_area_size(50)
        .y_label_area_size(90)
        .build_cartesian_2d(x0..x1, (lo..hi).log_scale())
        .map_err(de)?;
    let x_fmt = TickFormat::new(x0, x1, 12);
    let x_label = |v: &f64| x_fmt.format(*v);
    let y_label = |v: &f64| format_value(*v);
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("wake latency (µs, log)")
        .label_style((FONT_NAME, 16))
        .axis_desc_style((FONT_NAME, 18))
        .x_labels(12)
        .x_label_formatter(&x_label)
        .y_label_formatter(&y_label)
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(210, 210, 210))
        .draw()
        .map_err(de)?;
    draw_lines(&mut chart, &lines, (x0, x1), (lo, hi), bitmap)?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.9))
        .border_style(RGBColor(160, 160, 160))
        .label_font((FONT_NAME, 16))
        .draw()
        .map_err(de)?;
    Ok(())
}

fn draw_latency<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    lat: &Latency,
    bitmap: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(de)?;
    let root = root
        .titled("Cycle timing of the recording", (FONT_NAME, 28))
        .map_err(de)?;
    let series = lat.series();
    let (top, rest) = root.split_vertically(560);
    let (middle, bottom) = rest.split_vertically(520);
    draw_count_histogram(&top, lat, &series, bitmap)?;
    draw_percentiles(&middle, &series, bitmap)?;
    draw_latency_strip(&bottom, lat, bitmap)?;
    Ok(())
}

fn render_latency(base: &Path, lat: &Latency) -> Result<(PathBuf, PathBuf)> {
    let png = base.with_extension("png");
    let svg = base.with_extension("svg");
    let size = (1400, 1500);
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        draw_latency(&root, lat, true)?;
        root.present().map_err(de)?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        draw_latency(&root, lat, false)?;
        root.present().map_err(de)?;
    }
    Ok((png, svg))
}

// ---------------------------------------------------------------------------------------------
// The simulation's Fig. 9/10
// ---------------------------------------------------------------------------------------------

/// `hiprehab sim`'s Fig. 9/10 of motor `motor` (0-based): the reference and the measured angle
/// of the PD (fuzzy adaptation off) and the fuzzy adaptive PD (Fig. 9), their errors (Fig. 10),
/// the commands with the rail ±`u_max_v`, the currents with the drive's limit
/// ±`current_limit_a`. Writes `<base>.png` and `<base>.svg`.
pub fn plot_sim_fig9(
    base: &Path,
    pd_label: &str,
    pd: &[hiprehab_core::sim::Record],
    fuzzy: &[hiprehab_core::sim::Record],
    motor: usize,
    u_max_v: f64,
    current_limit_a: f64,
) -> Result<(PathBuf, PathBuf)> {
    register_font();
    let t_end = pd
        .last()
        .into_iter()
        .chain(fuzzy.last())
        .map(|r| r.t_s)
        .fold(1e-3, f64::max);
    let x_range = (0.0, t_end);
    let m = motor;
    let line = |recs: &[hiprehab_core::sim::Record],
                y: &dyn Fn(&hiprehab_core::sim::Record) -> f64| {
        let t: Vec<f64> = recs.iter().map(|r| r.t_s).collect();
        envelope(&t, &[0, recs.len()], |i| y(&recs[i]))
    };
    let across = |v: f64| {
        vec![
            vec![(x_range.0, v), (x_range.1, v)],
            vec![(x_range.0, -v), (x_range.1, -v)],
        ]
    };
    let (c_pd, c_fz) = (RGBColor(230, 120, 0), RGBColor(0, 110, 60));
    let fig = Figure {
        title: format!(
            "Simulation, motor {}: {pd_label} vs fuzzy adaptive PD (Figs. 9/10)",
            m + 1
        ),
        x_range,
        segments: &[],
        panels: vec![
            Panel {
                caption: "Fig. 9: angle".into(),
                y_label: "angle (°)".into(),
                lines: vec![
                    Line::new(
                        "reference",
                        BLUE,
                        true,
                        line(fuzzy, &|r| r.ref_rad[m].to_degrees()),
                    ),
                    Line::new(
                        pd_label,
                        c_pd,
                        false,
                        line(pd, &|r| r.meas_rad[m].to_degrees()),
                    ),
                    Line::new(
                        "fuzzy adaptive PD",
                        c_fz,
                        false,
                        line(fuzzy, &|r| r.meas_rad[m].to_degrees()),
                    ),
                ],
            },
            Panel {
                caption: "Fig. 10: tracking error e = θ_ref − θ".into(),
                y_label: "error (°)".into(),
                lines: vec![
                    Line::new(
                        pd_label,
                        c_pd,
                        false,
                        line(pd, &|r| r.err_rad[m].to_degrees()),
                    ),
                    Line::new(
                        "fuzzy adaptive PD",
                        c_fz,
                        false,
                        line(fuzzy, &|r| r.err_rad[m].to_degrees()),
                    ),
                ],
            },
            Panel {
                caption: "command".into(),
                y_label: "u (V)".into(),
                lines: vec![
                    Line::new(pd_label, c_pd, false, line(pd, &|r| r.u_v[m])),
                    Line::new("fuzzy adaptive PD", c_fz, false, line(fuzzy, &|r| r.u_v[m])),
                    Line::limit(
                        &format!("± rail u_max {} V", format_value(u_max_v)),
                        RGBColor(200, 0, 0),
                        across(u_max_v),
                    ),
                ],
            },
            Panel {
                caption: "current".into(),
                y_label: "I (A)".into(),
                lines: vec![
                    Line::new(pd_label, c_pd, false, line(pd, &|r| r.current_a[m])),
                    Line::new(
                        "fuzzy adaptive PD",
                        c_fz,
                        false,
                        line(fuzzy, &|r| r.current_a[m]),
                    ),
                    Line::limit(
                        &format!("± drive limit {} A", format_value(current_limit_a)),
                        RGBColor(110, 110, 110),
                        across(current_limit_a),
                    ),
                ],
            },
        ],
    };
    render(base, (1400, 1400), &fig)
}

// ---------------------------------------------------------------------------------------------
// Fuzzy surfaces (Fig. 4)
// ---------------------------------------------------------------------------------------------

struct Grid {
    es: Vec<f64>,
    ecs: Vec<f64>,
    /// `[i_ec][i_e]`
    kp: Vec<Vec<f64>>,
    kd: Vec<Vec<f64>>,
}

fn parse_surface(text: &str) -> Result<Grid> {
    let mut lines = text.lines();
    let header = lines.next().context("empty surface CSV")?;
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let idx = |n: &str| {
        cols.iter()
            .position(|c| *c == n)
            .ok_or_else(|| anyhow!("surface CSV: no column {n}"))
    };
    let (ie, iec, ikp, ikd) = (idx("e")?, idx("ec")?, idx("u_kp")?, idx("u_kd")?);
    let mut rows = Vec::new();
    for (n, l) in lines.enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        let v: Vec<f64> = l
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("surface CSV line {}", n + 2))?;
        rows.push((v[ie], v[iec], v[ikp], v[ikd]));
    }
    let uniq = |f: fn(&(f64, f64, f64, f64)) -> f64| {
        let mut v: Vec<f64> = rows.iter().map(f).collect();
        v.sort_by(|a, b| a.total_cmp(b));
        v.dedup_by(|a, b| (*a - *b).abs() < 1e-12);
        v
    };
    let es = uniq(|r| r.0);
    let ecs = uniq(|r| r.1);
    if es.len() < 2 || ecs.len() < 2 {
        bail!("surface CSV: need a grid of at least 2 × 2 points");
    }
    let mut kp = vec![vec![f64::NAN; es.len()]; ecs.len()];
    let mut kd = kp.clone();
    let find = |v: &[f64], x: f64| {
        v.iter()
            .position(|a| (a - x).abs() < 1e-12)
            .expect("grid value")
    };
    for r in &rows {
        let (i, j) = (find(&ecs, r.1), find(&es, r.0));
        kp[i][j] = r.2;
        kd[i][j] = r.3;
    }
    Ok(Grid { es, ecs, kp, kd })
}

/// Viridis-like colour of `v` in [0, 1].
fn colormap(v: f64) -> RGBColor {
    const STOPS: [(f64, (f64, f64, f64)); 5] = [
        (0.0, (68.0, 1.0, 84.0)),
        (0.25, (59.0, 82.0, 139.0)),
        (0.5, (33.0, 145.0, 140.0)),
        (0.75, (94.0, 201.0, 98.0)),
        (1.0, (253.0, 231.0, 37.0)),
    ];
    let v = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    };
    for w in STOPS.windows(2) {
        let ((a, ca), (b, cb)) = (w[0], w[1]);
        if v <= b {
            let f = (v - a) / (b - a);
            let mix = |x: f64, y: f64| (x + f * (y - x)).round() as u8;
            return RGBColor(mix(ca.0, cb.0), mix(ca.1, cb.1), mix(ca.2, cb.2));
        }
    }
    RGBColor(253, 231, 37)
}

fn draw_heatmap<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    g: &Grid,
    z: &[Vec<f64>],
    title: &str,
    z_label: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let (zmin, zmax) = z
        .iter()
        .flatten()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(*v), b.max(*v))
        });
    let span = if zmax > zmin { zmax - zmin } else { 1.0 };
    let (plot, bar) = area.split_horizontally(area.dim_in_pixel().0 as i32 - 130);
    let cell = |v: &[f64], i: usize| {
        let lo = if i == 0 {
            v[0] - 0.5 * (v[1] - v[0])
        } else {
            0.5 * (v[i - 1] + v[i])
        };
        let hi = if i + 1 == v.len() {
            v[i] + 0.5 * (v[i] - v[i - 1])
        } else {
            0.5 * (v[i] + v[i + 1])
        };
        (lo, hi)
    };
    let x0 = cell(&g.es, 0).0;
    let x1 = cell(&g.es, g.es.len() - 1).1;
    let y0 = cell(&g.ecs, 0).0;
    let y1 = cell(&g.ecs, g.ecs.len() - 1).1;
    let mut chart = ChartBuilder::on(&plot)
        .caption(title, (FONT_NAME, 22))
        .margin(10)
        .x_label_area_size(55)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(de)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("E (fuzzy units; Ke·e, e in °)")
        .y_desc("Ec (fuzzy units; Kec·ė, ė in °/s)")
        .label_style((FONT_NAME, 15))
        .axis_desc_style((FONT_NAME, 16))
        .draw()
        .map_err(de)?;
    let mut rects = Vec::with_capacity(g.es.len() * g.ecs.len());
    for (i, _) in g.ecs.iter().enumerate() {
        let (ya, yb) = cell(&g.ecs, i);
        for (j, _) in g.es.iter().enumerate() {
            let (xa, xb) = cell(&g.es, j);
            let c = colormap((z[i][j] - zmin) / span);
            rects.push(Rectangle::new([(xa, ya), (xb, yb)], c.filled()));
        }
    }
    chart.draw_series(rects).map_err(de)?;
    // colour bar
    let mut cb = ChartBuilder::on(&bar)
        .margin_top(40)
        .margin_bottom(65)
        .margin_right(10)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..1.0, zmin..zmin + span)
        .map_err(de)?;
    cb.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_desc(z_label)
        .label_style((FONT_NAME, 14))
        .axis_desc_style((FONT_NAME, 16))
        .y_label_formatter(&|v| format!("{v:.2}"))
        .draw()
        .map_err(de)?;
    let steps = 100;
    cb.draw_series((0..steps).map(|k| {
        let a = zmin + span * k as f64 / steps as f64;
        let b = zmin + span * (k + 1) as f64 / steps as f64;
        Rectangle::new(
            [(0.0, a), (1.0, b)],
            colormap((k as f64 + 0.5) / steps as f64).filled(),
        )
    }))
    .map_err(de)?;
    Ok(())
}

fn draw_surfaces<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, g: &Grid) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(de)?;
    let root = root
        .titled("Fuzzy inference surfaces (Fig. 4)", (FONT_NAME, 28))
        .map_err(de)?;
    let halves = root.split_evenly((1, 2));
    draw_heatmap(&halves[0], g, &g.kp, "U_kp(E, Ec): ΔKp = Kkp·U_kp", "U_kp")?;
    draw_heatmap(&halves[1], g, &g.kd, "U_kd(E, Ec): ΔKd = Kkd·U_kd", "U_kd")?;
    Ok(())
}

/// The paper's Fig. 4: heatmaps of U_kp(E, Ec) and U_kd(E, Ec) from the CSV `e,ec,u_kp,u_kd`
/// (`hiprehab fuzzy surface`). `out`: a `.png` or `.svg` file (the other format is written next
/// to it) or a directory (`fuzzy_surface.png` / `.svg` in it). Returns the files written.
pub fn plot_fuzzy_surface(csv: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    let text =
        std::fs::read_to_string(csv).with_context(|| format!("cannot read {}", csv.display()))?;
    let g = parse_surface(&text)?;
    let base = match out.extension().and_then(|e| e.to_str()) {
        Some("png") | Some("svg") => out.with_extension(""),
        _ => {
            std::fs::create_dir_all(out)
                .with_context(|| format!("cannot create {}", out.display()))?;
            out.join("fuzzy_surface")
        }
    };
    if let Some(dir) = base.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    register_font();
    let png = base.with_extension("png");
    let svg = base.with_extension("svg");
    let size = (1600, 720);
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        draw_surfaces(&root, &g)?;
        root.present().map_err(de)?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        draw_surfaces(&root, &g)?;
        root.present().map_err(de)?;
    }
    Ok(vec![png, svg])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_follow_the_step_and_near_zero_is_zero() {
        // −5.6e-17: a tick that plotters computed as a float sum of steps
        let f = TickFormat::new(-0.12, 0.13, 6);
        assert_eq!(f.format(-5.6e-17), "0");
        assert_eq!(f.format(1.4e-17), "0");
        assert_eq!(f.format(0.05), "0.05");
        assert_eq!(f.format(-0.1), "-0.10");
        let f = TickFormat::new(-25.0, 30.0, 6);
        assert_eq!(f.format(10.0), "10");
        assert_eq!(f.format(-20.0), "-20");
        assert_eq!(f.format(-3.5e-15), "0");
        let f = TickFormat::new(0.0, 3.99, 12);
        assert_eq!(f.format(0.5), "0.5");
        assert_eq!(f.format(2.0), "2.0");
        // never a negative zero
        let f = TickFormat::new(-1.0, 1.0, 5);
        assert_eq!(f.format(-0.0001), "0");
        assert_eq!(format_value(24.0), "24");
        assert_eq!(format_value(0.05), "0.05");
        assert_eq!(format_value(4.6), "4.6");
    }

    #[test]
    fn traces_are_clipped_to_the_panel() {
        let (x, y) = ((0.0, 10.0), (-1.0, 1.0));
        // inside: unchanged
        let pts = vec![(0.0, 0.0), (5.0, 0.5), (10.0, -0.5)];
        assert_eq!(clip_polyline(&pts, x, y), vec![pts.clone()]);
        // a spike through the top: cut at y = 1, two pieces
        let spike = vec![(0.0, 0.0), (1.0, 3.0), (2.0, 0.0)];
        let c = clip_polyline(&spike, x, y);
        assert_eq!(c.len(), 2);
        let close =
            |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12;
        assert!(close(c[0][0], (0.0, 0.0)) && close(c[0][1], (1.0 / 3.0, 1.0)));
        assert!(close(c[1][0], (5.0 / 3.0, 1.0)) && close(c[1][1], (2.0, 0.0)));
        // every clipped point is inside
        let wild: Vec<(f64, f64)> = (0..200)
            .map(|i| (i as f64 * 0.07 - 1.0, ((i * 7919) % 13) as f64 - 6.0))
            .collect();
        for piece in clip_polyline(&wild, x, y) {
            assert!(piece.len() >= 2);
            for p in piece {
                assert!(p.0 >= x.0 - 1e-12 && p.0 <= x.1 + 1e-12, "{p:?}");
                assert!(p.1 >= y.0 - 1e-12 && p.1 <= y.1 + 1e-12, "{p:?}");
            }
        }
        // entirely outside, and a NaN break
        assert!(clip_polyline(&[(0.0, 5.0), (10.0, 5.0)], x, y).is_empty());
        let c = clip_polyline(
            &[
                (0.0, 0.0),
                (1.0, 0.0),
                (2.0, f64::NAN),
                (3.0, 0.0),
                (4.0, 0.0),
            ],
            x,
            y,
        );
        assert_eq!(
            c,
            vec![vec![(0.0, 0.0), (1.0, 0.0)], vec![(3.0, 0.0), (4.0, 0.0)]]
        );
    }

    #[test]
    fn histogram_bins_count_and_empty_bins_sit_on_the_log_floor() {
        let mut h = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).unwrap();
        h.record_n(12_000, 5).unwrap(); // 12 µs
        h.record_n(14_999, 2).unwrap(); // still the 10–15 µs bin
        h.record(1_500_000).unwrap(); // 1.5 ms: beyond 20 bins of 5 µs
        let (bins, over) = bin_counts(&h, 5.0, 20);
        assert_eq!(bins[2], 7);
        assert_eq!(bins.iter().sum::<u64>(), 7);
        assert_eq!(over, 1);
        let pts = step_points(&bins[..4], 5.0, 0.5);
        assert_eq!(
            pts,
            [
                (0.0, 0.5),
                (5.0, 0.5),
                (5.0, 0.5),
                (10.0, 0.5),
                (10.0, 7.0),
                (15.0, 7.0),
                (15.0, 0.5),
                (20.0, 0.5)
            ]
        );
        assert_eq!(bin_width_us(100.0, 600), 1.0);
        assert_eq!(bin_width_us(1685.0, 600), 5.0);
        assert_eq!(bin_width_us(20_000.0, 600), 50.0);
        assert_eq!(late_count(&h, 1000.0), 1);
        assert_eq!(late_count(&h, 10.0), 8);
    }

    /// `cyclictest -m -p 80 -a 1 -i 1000 -l 2000 -h 2000 -q`, run here as root (rt-tests).
    #[test]
    fn parses_real_cyclictest_histogram_output() {
        let text = include_str!("../testdata/cyclictest-h2000.txt");
        let c = parse_cyclictest(text).unwrap();
        assert_eq!(c.threads, 1);
        assert_eq!(c.bins.len(), 2000);
        assert_eq!(c.totals, [2000]);
        assert_eq!(c.overflows, [0]);
        assert_eq!(c.samples(), 2000);
        let (min, max) = (c.min_us[0] as usize, c.max_us[0] as usize);
        assert!(min <= max && max < 2000);
        // the bins agree with the summary lines
        assert_eq!(c.bins.iter().position(|&n| n > 0), Some(min));
        assert_eq!(c.bins.iter().rposition(|&n| n > 0), Some(max));
        let h = c.to_histogram();
        assert_eq!(h.len(), 2000);
        assert_eq!(h.max() / 1000, max as u64);
        // two threads, an overflow, and junk
        let two =
            "# Histogram\n000000 000000 000001\n000001 000003 000002\n# Total: 000004 000004\n\
                   # Max Latencies: 00001 00150\n# Histogram Overflows: 00001 00001\n";
        let c = parse_cyclictest(two).unwrap();
        assert_eq!((c.threads, c.bins.clone()), (2, vec![1, 5]));
        assert_eq!(c.samples(), 8);
        assert_eq!(c.to_histogram().max() / 1000, 150);
        assert!(parse_cyclictest(
            "T: 0 ( 1234) P:80 I:1000 C: 2000 Min: 5 Act: 9 Avg: 10 Max: 30\n"
        )
        .is_err());
        assert!(parse_cyclictest("000000 000001\n000001 000001 000002\n").is_err());
    }
}
