//! Bode diagram of the loop transfer `L(e^{jωT})` ([`hiprehab_core::analysis`]) as a PNG: magnitude
//! (dB) and unwrapped phase (deg) over a log frequency axis, one curve per set of frozen gains,
//! with the 0 dB and −180° lines and the Nyquist frequency.

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use hiprehab_core::analysis::BodePoint;
use plotters::prelude::*;

use crate::plot::{format_value, register_font, TickFormat, FONT_NAME};

/// One curve: its legend and its points (ascending frequency).
pub struct BodeCurve<'a> {
    /// Legend text.
    pub label: String,
    /// The points.
    pub points: &'a [BodePoint],
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(127, 127, 127),
];

/// Writes `curves` to `out` (PNG, 1400×1000) under `title`; `nyquist_hz` is marked.
pub fn plot_bode(out: &Path, title: &str, curves: &[BodeCurve], nyquist_hz: f64) -> Result<()> {
    register_font();
    if curves.is_empty() || curves.iter().any(|c| c.points.is_empty()) {
        return Err(anyhow!("a Bode plot needs at least one non-empty curve"));
    }
    let f_lo = curves
        .iter()
        .map(|c| c.points[0].f_hz)
        .fold(f64::INFINITY, f64::min);
    let f_hi = curves
        .iter()
        .map(|c| c.points[c.points.len() - 1].f_hz)
        .fold(0.0, f64::max)
        .max(nyquist_hz);
    let finite = |v: f64| v.is_finite();
    let mag: Vec<f64> = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.mag_db))
        .filter(|v| finite(*v))
        .collect();
    let ph: Vec<f64> = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.phase_deg))
        .filter(|v| finite(*v))
        .collect();
    let (m_lo, m_hi) = (
        mag.iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .max(-120.0),
        mag.iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
            .min(160.0),
    );
    let (p_lo, p_hi) = (
        ph.iter().copied().fold(f64::INFINITY, f64::min).max(-720.0),
        ph.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    let root = BitMapBackend::new(out, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let root = root
        .titled(title, (FONT_NAME, 26))
        .map_err(|e| anyhow!("{e}"))?;
    let (top, bottom) = root.split_vertically(470);
    let draw = |area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
                y: (f64, f64),
                y_desc: &str,
                pick: &dyn Fn(&BodePoint) -> f64,
                line: f64,
                legend: bool|
     -> Result<()> {
        let mut chart = ChartBuilder::on(area)
            .margin(15)
            .margin_right(40)
            .x_label_area_size(50)
            .y_label_area_size(80)
            .build_cartesian_2d((f_lo..f_hi).log_scale(), (y.0 - 5.0)..(y.1 + 5.0))
            .map_err(|e| anyhow!("{e}"))?;
        // tick labels at the step's decimals (`40`, not `40.0`); frequencies as `0.1`, `10`
        let y_fmt = TickFormat::new(y.0 - 5.0, y.1 + 5.0, 10);
        let y_label = |v: &f64| y_fmt.format(*v);
        let x_label = |v: &f64| format_value(*v);
        chart
            .configure_mesh()
            .x_desc("frequency (Hz)")
            .y_desc(y_desc)
            .x_label_formatter(&x_label)
            .y_label_formatter(&y_label)
            .label_style((FONT_NAME, 16))
            .axis_desc_style((FONT_NAME, 18))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .draw_series(LineSeries::new(
                [(f_lo, line), (f_hi, line)],
                BLACK.stroke_width(1),
            ))
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .draw_series(LineSeries::new(
                [(nyquist_hz, y.0 - 5.0), (nyquist_hz, y.1 + 5.0)],
                RGBColor(120, 120, 120).stroke_width(1),
            ))
            .map_err(|e| anyhow!("{e}"))?
            .label(format!("Nyquist {nyquist_hz:.0} Hz"))
            .legend(|(x, yy)| PathElement::new([(x, yy), (x + 20, yy)], RGBColor(120, 120, 120)));
        for (i, c) in curves.iter().enumerate() {
            let col = COLOURS[i % COLOURS.len()];
            let s = chart
                .draw_series(LineSeries::new(
                    c.points
                        .iter()
                        .filter(|p| pick(p).is_finite())
                        .map(|p| (p.f_hz, pick(p).clamp(y.0 - 5.0, y.1 + 5.0))),
                    col.stroke_width(2),
                ))
                .map_err(|e| anyhow!("{e}"))?;
            if legend {
                s.label(c.label.clone()).legend(move |(x, yy)| {
                    PathElement::new([(x, yy), (x + 20, yy)], col.stroke_width(2))
                });
            }
        }
        if legend {
            chart
                .configure_series_labels()
                .label_font((FONT_NAME, 15))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::LowerLeft)
                .draw()
                .map_err(|e| anyhow!("{e}"))?;
        }
        Ok(())
    };
    draw(&top, (m_lo, m_hi), "|L| (dB)", &|p| p.mag_db, 0.0, true)?;
    draw(
        &bottom,
        (p_lo, p_hi),
        "arg L (deg)",
        &|p| p.phase_deg,
        -180.0,
        false,
    )?;
    root.present()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}
