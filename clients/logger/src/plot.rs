//! `report`: plots and summary of a recorded log, and the fuzzy-surface plot (PNG and SVG, with
//! plotters; text in the DejaVu Sans shipped in `assets/`, so no system font is needed).
//!
//! Figures (per leg present, `<leg>` = `right`/`left`):
//! * `angles_<leg>`: desired θ_ref vs measured θ_meas of motors 1–3, three stacked panels (the
//!   paper's Fig. 12);
//! * `error_<leg>`: tracking error e = θ_ref − θ_meas of motors 1–3 (Fig. 13);
//! * `command_<leg>`: per motor the command u (V), its model feed-forward part, and the measured
//!   current against the current the daemon allows (A): a loop that tracks by saturating shows
//!   here, not in the error;
//! * `pose_<leg>`: pose reference vs forward kinematics of the measured angles, α β γ;
//! * `latency`: wake latency, compute time and round trip against the percentile on a
//!   `1/(1 − p)` log axis (HdrHistogram style), µs;
//! * `summary.md` / `summary.json`: the summary of the log ([`crate::summary`]).
//!
//! Exercise segments are shaded and named in the time plots. Long logs are decimated to a
//! min/max envelope per pixel column; lines break at gaps.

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
}

impl Columns {
    fn push(&mut self, t: &Telemetry, t0: u64) {
        self.t.push(t.timestamp_ns.saturating_sub(t0) as f64 * 1e-9);
        self.cycle.push(t.cycle);
        self.leg_mask |= t.leg_mask;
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
}

/// Reads the log (all parts of its session), analyses it and renders every figure and the
/// summary into `out_dir`.
pub fn report(log: &Path, out_dir: &Path) -> Result<ReportPaths> {
    let parts = session_parts(log);
    let is_csv = |p: &Path| p.extension().is_some_and(|e| e == "csv");
    // first pass: the logger's events (gap causes) and metadata (control period)
    let mut events: Vec<LogEvent> = Vec::new();
    let mut period_s = 0.001;
    let mut u_max_v = crate::analysis::default_u_max_v();
    for part in parts.iter().filter(|p| !is_csv(p)) {
        let (ev, stats) =
            read_mcap_events(part).with_context(|| format!("reading {}", part.display()))?;
        events.extend(ev);
        if let Some(p) = stats
            .metadata
            .get("period_s")
            .and_then(|v| v.parse::<f64>().ok())
        {
            period_s = p;
        }
        if let Some(u) = stats
            .metadata
            .get("u_max_v")
            .and_then(|v| v.parse::<f64>().ok())
        {
            u_max_v = u;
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
                        Line::new(
                            "measured θ_meas",
                            RED,
                            false,
                            pieces(&cols, &cols.meas_deg[s]),
                        ),
                        Line::new("desired θ_ref", BLUE, true, pieces(&cols, &cols.ref_deg[s])),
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
                .map(|&s| Panel {
                    caption: format!("motor {}", s % MOTORS_PER_LEG + 1),
                    y_label: "error (°)".into(),
                    lines: vec![Line::new(
                        "tracking error e",
                        RGBColor(0, 110, 60),
                        false,
                        pieces(&cols, &cols.e_deg[s]),
                    )],
                })
                .collect(),
        };
        push_both(
            &mut out,
            render(&out_dir.join(format!("error_{name}")), (1400, 1050), &error)?,
        );
        let command = Figure {
            title: format!("Command and current, {name} leg: u (V) with its feed-forward, current (A) within the allowed current"),
            x_range,
            segments: segs,
            panels: slots
                .iter()
                .flat_map(|&s| {
                    let m = s % MOTORS_PER_LEG + 1;
                    [
                        Panel {
                            caption: format!("motor {m}: command"),
                            y_label: "u (V)".into(),
                            lines: vec![
                                Line::new("u", RGBColor(20, 20, 20), false, pieces(&cols, &cols.u_v[s])),
                                Line::new("model feed-forward u_ff", BLUE, true, pieces(&cols, &cols.u_ff_v[s])),
                            ],
                        },
                        Panel {
                            caption: format!("motor {m}: current"),
                            y_label: "I (A)".into(),
                            lines: vec![
                                Line::new("measured current", RED, false, pieces(&cols, &cols.current_a[s])),
                                Line::new("allowed current (I²t)", RGBColor(120, 120, 120), true, pieces(&cols, &cols.current_limit_a[s])),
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
                            pieces(&cols, &cols.pose_fk_deg[l][a]),
                        ),
                        Line::new(
                            "reference",
                            BLUE,
                            true,
                            pieces(&cols, &cols.pose_ref_deg[l][a]),
                        ),
                    ],
                })
                .collect(),
        };
        push_both(
            &mut out,
            render(&out_dir.join(format!("pose_{name}")), (1400, 1050), &pose)?,
        );
    }
    push_both(&mut out, render_latency(&out_dir.join("latency"), &hist)?);
    Ok(out)
}

fn push_both(out: &mut ReportPaths, (png, svg): (PathBuf, PathBuf)) {
    out.png.push(png);
    out.svg.push(svg);
}

/// Line pieces of `y` against time, broken at gaps, decimated to a min/max envelope.
fn pieces(cols: &Columns, y: &[f32]) -> Vec<Vec<(f64, f64)>> {
    const MAX_POINTS: usize = 3000;
    let n = cols.t.len();
    let mut bounds = vec![0usize];
    for i in 1..n {
        if cols.cycle[i] != cols.cycle[i - 1] + 1 {
            bounds.push(i);
        }
    }
    bounds.push(n);
    let mut out = Vec::new();
    for w in bounds.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = b - a;
        let budget = ((MAX_POINTS as f64 * len as f64 / n as f64).ceil() as usize).max(4);
        if len <= budget {
            out.push((a..b).map(|i| (cols.t[i], y[i] as f64)).collect());
            continue;
        }
        let bucket = (2 * len).div_ceil(budget);
        let mut piece = Vec::with_capacity(budget + 2);
        let mut i = a;
        while i < b {
            let e = (i + bucket).min(b);
            let (mut lo, mut hi) = (i, i);
            for j in i..e {
                if y[j] < y[lo] {
                    lo = j;
                }
                if y[j] > y[hi] {
                    hi = j;
                }
            }
            for j in if lo <= hi { [lo, hi] } else { [hi, lo] } {
                piece.push((cols.t[j], y[j] as f64));
            }
            i = e;
        }
        out.push(piece);
    }
    out
}

struct Line {
    label: String,
    color: RGBColor,
    dashed: bool,
    pieces: Vec<Vec<(f64, f64)>>,
}

impl Line {
    fn new(label: &str, color: RGBColor, dashed: bool, pieces: Vec<Vec<(f64, f64)>>) -> Self {
        Line {
            label: label.to_owned(),
            color,
            dashed,
            pieces,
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

fn draw_figure<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fig: &Figure) -> Result<()>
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
        let mut mesh = chart.configure_mesh();
        mesh.y_desc(p.y_label.as_str())
            .label_style((FONT_NAME, 15))
            .axis_desc_style((FONT_NAME, 17))
            .light_line_style(RGBColor(246, 246, 246))
            .bold_line_style(RGBColor(210, 210, 210))
            .x_labels(12)
            .y_labels(6)
            .y_label_formatter(&|v| format_tick(*v));
        if k == last {
            mesh.x_desc("time (s)");
        }
        mesh.draw().map_err(de)?;
        for s in fig.segments {
            let (xa, xb) = (s.start_s, s.start_s + s.duration_s);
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
        for l in &p.lines {
            let style = ShapeStyle {
                color: l.color.to_rgba(),
                filled: false,
                stroke_width: 2,
            };
            let mut labelled = false;
            for pc in &l.pieces {
                let anno = if l.dashed {
                    chart
                        .draw_series(DashedLineSeries::new(pc.iter().copied(), 10, 6, style))
                        .map_err(de)?
                } else {
                    chart
                        .draw_series(LineSeries::new(pc.iter().copied(), style))
                        .map_err(de)?
                };
                if !labelled {
                    anno.label(l.label.as_str())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 28, y)], style));
                    labelled = true;
                }
            }
        }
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

fn format_tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if a >= 10.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.1}")
    } else if a >= 0.1 {
        format!("{v:.2}")
    } else if a >= 0.001 {
        format!("{v:.3}")
    } else {
        format!("{v:.1e}")
    }
}

fn render(base: &Path, size: (u32, u32), fig: &Figure) -> Result<(PathBuf, PathBuf)> {
    let png = base.with_extension("png");
    let svg = base.with_extension("svg");
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        draw_figure(&root, fig)?;
        root.present()
            .map_err(de)
            .with_context(|| format!("writing {}", png.display()))?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        draw_figure(&root, fig)?;
        root.present()
            .map_err(de)
            .with_context(|| format!("writing {}", svg.display()))?;
    }
    Ok((png, svg))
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

fn draw_latency<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    hist: &[Histogram<u64>; 3],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(de)?;
    let n = hist.iter().map(|h| h.len()).max().unwrap_or(1).max(10);
    // the last meaningful percentile is 1 − 1/n; round the axis up to a decade
    let x_max = 10f64.powf((n as f64).log10().ceil()).max(10.0);
    let names = ["wake latency", "compute", "round trip"];
    let colors = [BLUE, RGBColor(0, 140, 70), RED];
    let series: Vec<Vec<(f64, f64)>> = hist.iter().map(|h| percentile_points(h, x_max)).collect();
    let y_max = series
        .iter()
        .flatten()
        .map(|p| p.1)
        .fold(0.0, f64::max)
        .max(1.0);
    // a log time axis when the quantities differ by more than ~30× (e.g. µs compute next to a
    // ms wake-latency tail), else linear as HdrHistogram plots usually are
    let y_min_pos = series
        .iter()
        .flatten()
        .map(|p| p.1)
        .filter(|v| *v > 0.0)
        .fold(f64::INFINITY, f64::min);
    let log_y = y_min_pos.is_finite() && y_max / y_min_pos > 30.0;
    let decades = x_max.log10().round() as usize;
    let x_fmt = |x: &f64| {
        let p = 100.0 * (1.0 - 1.0 / x);
        let digits = (x.log10().round() as i32 - 2).max(0) as usize;
        format!("{p:.digits$}%")
    };
    let legend = |name: &str, h: &Histogram<u64>| {
        format!(
            "{name}: p50 {:.1}, p99 {:.1}, p99.9 {:.1}, max {:.1} µs (n = {})",
            h.value_at_quantile(0.5) as f64 / 1000.0,
            h.value_at_quantile(0.99) as f64 / 1000.0,
            h.value_at_quantile(0.999) as f64 / 1000.0,
            h.max() as f64 / 1000.0,
            h.len()
        )
    };
    macro_rules! chart_with_y {
        ($y:expr, $floor:expr) => {{
            let mut chart = ChartBuilder::on(root)
                .caption(
                    "Cycle timing by percentile (HdrHistogram style)",
                    (FONT_NAME, 28),
                )
                .margin(20)
                .margin_right(60)
                .x_label_area_size(60)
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
                .y_label_formatter(&|v| format_tick(*v))
                .light_line_style(RGBColor(235, 235, 235))
                .bold_line_style(RGBColor(205, 205, 205))
                .draw()
                .map_err(de)?;
            for (i, pts) in series.iter().enumerate() {
                if pts.is_empty() {
                    continue;
                }
                let style = ShapeStyle {
                    color: colors[i].to_rgba(),
                    filled: false,
                    stroke_width: 3,
                };
                let floor: f64 = $floor;
                chart
                    .draw_series(LineSeries::new(
                        pts.iter().map(|&(x, y)| (x, y.max(floor))),
                        style,
                    ))
                    .map_err(de)?
                    .label(legend(names[i], &hist[i]))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 28, y)], style));
            }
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
        let lo = 10f64.powf((y_min_pos * 0.8).log10().floor());
        let hi = 10f64.powf((y_max * 1.5).log10().ceil());
        chart_with_y!((lo..hi).log_scale(), lo);
    } else {
        chart_with_y!(0.0..y_max * 1.15, 0.0);
    }
    Ok(())
}

fn render_latency(base: &Path, hist: &[Histogram<u64>; 3]) -> Result<(PathBuf, PathBuf)> {
    let png = base.with_extension("png");
    let svg = base.with_extension("svg");
    {
        let root = BitMapBackend::new(&png, (1300, 800)).into_drawing_area();
        draw_latency(&root, hist)?;
        root.present().map_err(de)?;
    }
    {
        let root = SVGBackend::new(&svg, (1300, 800)).into_drawing_area();
        draw_latency(&root, hist)?;
        root.present().map_err(de)?;
    }
    Ok((png, svg))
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
