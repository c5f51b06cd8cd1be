//! Waypoint trajectories from CSV: `t_s,alpha_deg,beta_deg,gamma_deg`.
//!
//! File format (one header line, then one waypoint per line):
//!
//! ```text
//! # comments and blank lines are ignored
//! t_s,alpha_deg,beta_deg,gamma_deg
//! 0.0, 0, 0, 0
//! 1.5, 20, 0, 0
//! 3.0, 20, -10, 5
//! 4.5, 0, 0, 0
//! ```
//!
//! * times in seconds from the exercise's start: the first row is at `t_s = 0`, then strictly
//!   increasing; angles in degrees ([`crate::motion::AXIS_NAMES`] order α, β, γ);
//! * at least two rows; every value a finite number; errors name the file and line.
//!
//! Interpolation ([`Interp`]):
//! * `min_jerk`: a quintic minimum-jerk segment between consecutive waypoints, at rest (zero
//!   rate and acceleration) at every waypoint — point-to-point moves with stops.
//! * `cubic`: one C² cubic spline through all waypoints, **clamped** (zero rate at the first and
//!   last waypoint) rather than natural: a natural spline has a non-zero end slope, i.e. the
//!   exercise would start with a velocity step. Rate and acceleration are continuous inside;
//!   at the two ends the rate is zero and the acceleration jumps from/to zero (finite).

use std::path::Path;

use hiprehab_core::trajectory::min_jerk;
use serde::{Deserialize, Serialize};

use crate::motion::PoseSample;

/// Interpolation between waypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Interp {
    /// Minimum-jerk segments, at rest at every waypoint.
    #[default]
    MinJerk,
    /// Clamped cubic spline (C², zero rate at both ends).
    Cubic,
}

impl Interp {
    /// Name as written in session files.
    pub fn as_str(self) -> &'static str {
        match self {
            Interp::MinJerk => "min_jerk",
            Interp::Cubic => "cubic",
        }
    }
}

/// The header every waypoint CSV starts with.
pub const CSV_HEADER: [&str; 4] = ["t_s", "alpha_deg", "beta_deg", "gamma_deg"];

/// A waypoint file that cannot be used; the message names the file and line.
#[derive(Debug, thiserror::Error)]
pub enum WaypointError {
    /// The file could not be read.
    #[error("waypoints {origin}: cannot read: {source}")]
    Io {
        /// File name.
        origin: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A line is malformed.
    #[error("waypoints {origin}:{line}: {message}")]
    Line {
        /// File name.
        origin: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The file as a whole is unusable (too few rows).
    #[error("waypoints {origin}: {message}")]
    File {
        /// File name.
        origin: String,
        /// What is wrong.
        message: String,
    },
}

/// One row of a waypoint file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Time from the exercise's start, s.
    pub t_s: f64,
    /// `[α, β, γ]`, degrees.
    pub pose_deg: [f64; 3],
    /// Line number in the file (1-based).
    pub line: usize,
}

/// Parse the CSV text of a waypoint file; `origin` names it in errors.
pub fn parse_csv(text: &str, origin: &str) -> Result<Vec<Waypoint>, WaypointError> {
    let err = |line: usize, message: String| WaypointError::Line {
        origin: origin.to_owned(),
        line,
        message,
    };
    let mut rows: Vec<Waypoint> = Vec::new();
    let mut header_seen = false;
    // One record per line through the csv crate: a spreadsheet's BOM and quoted header pass.
    for (line, fields) in hiprehab_core::csv_text::lines(text, Some('#')) {
        let fields = fields.map_err(|e| err(line, format!("not CSV: {e}")))?;
        if !header_seen {
            if fields != CSV_HEADER {
                return Err(err(
                    line,
                    format!(
                        "expected the header `{}`, found `{}`",
                        CSV_HEADER.join(","),
                        fields.join(",")
                    ),
                ));
            }
            header_seen = true;
            continue;
        }
        if fields.len() != 4 {
            return Err(err(line, format!("expected 4 comma-separated values (t_s, alpha_deg, beta_deg, gamma_deg), found {}", fields.len())));
        }
        let mut v = [0.0f64; 4];
        for (j, f) in fields.iter().enumerate() {
            v[j] = f
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    err(
                        line,
                        format!("{}: `{f}` is not a finite number", CSV_HEADER[j]),
                    )
                })?;
        }
        let t_s = v[0];
        match rows.last() {
            None if t_s != 0.0 => {
                return Err(err(line, format!("t_s: the first waypoint must be at t_s = 0 (the exercise's start), found {t_s}")));
            }
            Some(prev) if t_s <= prev.t_s => {
                return Err(err(
                    line,
                    format!("t_s: {t_s} s is not after the previous waypoint's {} s (line {}): times must strictly increase", prev.t_s, prev.line),
                ));
            }
            _ => {}
        }
        for (k, name) in CSV_HEADER[1..].iter().enumerate() {
            if v[k + 1].abs() > 90.0 {
                return Err(err(
                    line,
                    format!("{name}: {}° is beyond ±90°, not a hip pose", v[k + 1]),
                ));
            }
        }
        rows.push(Waypoint {
            t_s,
            pose_deg: [v[1], v[2], v[3]],
            line,
        });
    }
    if !header_seen {
        return Err(WaypointError::File {
            origin: origin.to_owned(),
            message: format!(
                "empty: expected the header `{}` and at least two waypoints",
                CSV_HEADER.join(",")
            ),
        });
    }
    if rows.len() < 2 {
        return Err(WaypointError::File {
            origin: origin.to_owned(),
            message: format!("need at least two waypoints, found {}", rows.len()),
        });
    }
    Ok(rows)
}

/// An interpolated waypoint trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoints {
    times_s: Vec<f64>,
    poses_rad: Vec<[f64; 3]>,
    interp: Interp,
    /// Second derivatives at the knots (cubic only), rad/s².
    second_rad_s2: Vec<[f64; 3]>,
}

impl Waypoints {
    /// From parsed rows (as [`parse_csv`] returns them: t₀ = 0, strictly increasing, ≥ 2).
    pub fn new(rows: &[Waypoint], interp: Interp) -> Self {
        assert!(
            rows.len() >= 2 && rows[0].t_s == 0.0,
            "Waypoints::new needs parse_csv's guarantees"
        );
        let times_s: Vec<f64> = rows.iter().map(|r| r.t_s).collect();
        let poses_rad: Vec<[f64; 3]> = rows
            .iter()
            .map(|r| r.pose_deg.map(f64::to_radians))
            .collect();
        let second_rad_s2 = match interp {
            Interp::MinJerk => Vec::new(),
            Interp::Cubic => clamped_spline_second_derivatives(&times_s, &poses_rad),
        };
        Self {
            times_s,
            poses_rad,
            interp,
            second_rad_s2,
        }
    }

    /// Parse CSV text and interpolate.
    pub fn from_csv_str(text: &str, origin: &str, interp: Interp) -> Result<Self, WaypointError> {
        Ok(Self::new(&parse_csv(text, origin)?, interp))
    }

    /// Read a CSV file and interpolate.
    pub fn load(path: &Path, interp: Interp) -> Result<Self, WaypointError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| WaypointError::Io {
            origin: origin.clone(),
            source,
        })?;
        Self::from_csv_str(&text, &origin, interp)
    }

    /// Interpolation in use.
    pub fn interp(&self) -> Interp {
        self.interp
    }

    /// Waypoint times, s.
    pub fn times_s(&self) -> &[f64] {
        &self.times_s
    }

    /// Waypoint poses, rad.
    pub fn poses_rad(&self) -> &[[f64; 3]] {
        &self.poses_rad
    }

    /// Duration: the last waypoint's time, s.
    pub fn duration_s(&self) -> f64 {
        *self.times_s.last().expect("at least two waypoints")
    }

    /// Sample at `t_s` (clamped to [0, duration]).
    pub fn sample(&self, t_s: f64) -> PoseSample {
        let n = self.times_s.len() - 1; // segments
        let t = t_s.clamp(0.0, self.duration_s());
        let i = self
            .times_s
            .partition_point(|&ti| ti <= t)
            .saturating_sub(1)
            .min(n - 1);
        let (t0, t1) = (self.times_s[i], self.times_s[i + 1]);
        let h = t1 - t0;
        let (y0, y1) = (self.poses_rad[i], self.poses_rad[i + 1]);
        let mut out = PoseSample::default();
        match self.interp {
            Interp::MinJerk => {
                let (s, ds, dds) = min_jerk((t - t0) / h);
                for k in 0..3 {
                    let d = y1[k] - y0[k];
                    out.pos_rad[k] = y0[k] + d * s;
                    out.vel_rad_s[k] = d * ds / h;
                    out.acc_rad_s2[k] = d * dds / (h * h);
                }
            }
            Interp::Cubic => {
                let (m0, m1) = (self.second_rad_s2[i], self.second_rad_s2[i + 1]);
                let (a, b) = (t - t0, t1 - t); // a: since t0, b: until t1
                for k in 0..3 {
                    let c0 = y0[k] / h - m0[k] * h / 6.0;
                    let c1 = y1[k] / h - m1[k] * h / 6.0;
                    out.pos_rad[k] = m0[k] * b * b * b / (6.0 * h)
                        + m1[k] * a * a * a / (6.0 * h)
                        + c0 * b
                        + c1 * a;
                    out.vel_rad_s[k] =
                        -m0[k] * b * b / (2.0 * h) + m1[k] * a * a / (2.0 * h) - c0 + c1;
                    out.acc_rad_s2[k] = m0[k] * b / h + m1[k] * a / h;
                }
            }
        }
        out
    }
}

/// Second derivatives M_i of the cubic spline through `(t_i, y_i)` with zero first derivative at
/// both ends (clamped), per axis, by the Thomas algorithm on the tridiagonal system
/// `h_{i−1} M_{i−1} + 2(h_{i−1} + h_i) M_i + h_i M_{i+1} = 6(Δ_i/h_i − Δ_{i−1}/h_{i−1})`.
fn clamped_spline_second_derivatives(t: &[f64], y: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let n = t.len();
    let h: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    let mut out = vec![[0.0; 3]; n];
    for k in 0..3 {
        let slope: Vec<f64> = (0..n - 1).map(|i| (y[i + 1][k] - y[i][k]) / h[i]).collect();
        // Rows: sub a_i, diag b_i, super c_i, rhs d_i.
        let mut a = vec![0.0; n];
        let mut b = vec![0.0; n];
        let mut c = vec![0.0; n];
        let mut d = vec![0.0; n];
        b[0] = 2.0 * h[0];
        c[0] = h[0];
        d[0] = 6.0 * slope[0]; // y'(t0) = 0
        for i in 1..n - 1 {
            a[i] = h[i - 1];
            b[i] = 2.0 * (h[i - 1] + h[i]);
            c[i] = h[i];
            d[i] = 6.0 * (slope[i] - slope[i - 1]);
        }
        a[n - 1] = h[n - 2];
        b[n - 1] = 2.0 * h[n - 2];
        d[n - 1] = -6.0 * slope[n - 2]; // y'(tn) = 0
                                        // Forward sweep (diagonally dominant: no pivoting needed).
        for i in 1..n {
            let w = a[i] / b[i - 1];
            b[i] -= w * c[i - 1];
            d[i] -= w * d[i - 1];
        }
        let mut m = vec![0.0; n];
        m[n - 1] = d[n - 1] / b[n - 1];
        for i in (0..n - 1).rev() {
            m[i] = (d[i] - c[i] * m[i + 1]) / b[i];
        }
        for i in 0..n {
            out[i][k] = m[i];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const CSV: &str = "# a test path\nt_s,alpha_deg,beta_deg,gamma_deg\n0,0,0,0\n1.0, 20, 0, 0\n\n2.5, 20, -10, 5\n4.0, 0, 0, 0\n";

    #[test]
    fn both_interpolations_pass_through_every_waypoint() {
        for interp in [Interp::MinJerk, Interp::Cubic] {
            let w = Waypoints::from_csv_str(CSV, "t.csv", interp).unwrap();
            assert_eq!(w.duration_s(), 4.0);
            for (t, p) in w.times_s().iter().zip(w.poses_rad()) {
                let s = w.sample(*t);
                for k in 0..3 {
                    assert!(
                        (s.pos_rad[k] - p[k]).abs() < 1e-12,
                        "{interp:?} t {t}: {s:?} vs {p:?}"
                    );
                }
            }
            // At rest at both ends.
            for t in [0.0, 4.0] {
                let s = w.sample(t);
                assert!(
                    s.vel_rad_s.iter().all(|v| v.abs() < 1e-12),
                    "{interp:?} {s:?}"
                );
            }
        }
    }

    #[test]
    fn a_spreadsheets_file_with_a_bom_quotes_and_crlf_reads_the_same() {
        let excel = "\u{feff}\"t_s\",\"alpha_deg\",\"beta_deg\",\"gamma_deg\"\r\n0,0,0,0\r\n\"1.0\", 20, 0, 0\r\n2.5, 20, -10, 5\r\n4.0,0,0,0\r\n";
        let a = Waypoints::from_csv_str(CSV, "t.csv", Interp::MinJerk).unwrap();
        let b = Waypoints::from_csv_str(excel, "excel.csv", Interp::MinJerk).unwrap();
        assert_eq!(a.times_s(), b.times_s());
        assert_eq!(a.poses_rad(), b.poses_rad());
        // A line that is not CSV (an unclosed quote) names its line.
        let bad = "t_s,alpha_deg,beta_deg,gamma_deg\n0,0,0,0\n\"1.0, 20, 0, 0\n";
        let e = Waypoints::from_csv_str(bad, "bad.csv", Interp::MinJerk).unwrap_err();
        assert!(
            e.to_string().contains("bad.csv") && e.to_string().contains('3'),
            "{e}"
        );
    }

    #[test]
    fn min_jerk_stops_at_every_waypoint() {
        let w = Waypoints::from_csv_str(CSV, "t.csv", Interp::MinJerk).unwrap();
        for t in [1.0, 2.5] {
            for tt in [t - 1e-9, t, t + 1e-9] {
                let s = w.sample(tt);
                assert!(s.vel_rad_s.iter().all(|v| v.abs() < 1e-6), "t {tt}: {s:?}");
            }
        }
    }

    #[test]
    fn cubic_is_c2_inside_and_consistent() {
        let w = Waypoints::from_csv_str(CSV, "t.csv", Interp::Cubic).unwrap();
        // Continuity of position, rate and acceleration across interior knots.
        for t in [1.0, 2.5] {
            let (a, b) = (w.sample(t - 1e-9), w.sample(t + 1e-9));
            for k in 0..3 {
                assert!((a.pos_rad[k] - b.pos_rad[k]).abs() < 1e-8);
                assert!((a.vel_rad_s[k] - b.vel_rad_s[k]).abs() < 1e-6);
                assert!((a.acc_rad_s2[k] - b.acc_rad_s2[k]).abs() < 1e-5);
            }
        }
        // Analytic derivatives agree with finite differences.
        let h = 1e-6;
        for i in 1..400 {
            let t = 4.0 * i as f64 / 400.0;
            let (a, s, b) = (w.sample(t - h), w.sample(t), w.sample(t + h));
            for k in 0..3 {
                assert!(((b.pos_rad[k] - a.pos_rad[k]) / (2.0 * h) - s.vel_rad_s[k]).abs() < 1e-6);
                assert!(
                    ((b.vel_rad_s[k] - a.vel_rad_s[k]) / (2.0 * h) - s.acc_rad_s2[k]).abs() < 1e-4
                );
            }
        }
        // Two waypoints: the clamped spline is the cubic 3τ² − 2τ³.
        let two = Waypoints::from_csv_str(
            "t_s,alpha_deg,beta_deg,gamma_deg\n0,0,0,0\n2,10,0,0\n",
            "two",
            Interp::Cubic,
        )
        .unwrap();
        let tau: f64 = 0.3;
        let want = 10f64.to_radians() * (3.0 * tau * tau - 2.0 * tau.powi(3));
        assert!((two.sample(0.6).pos_rad[0] - want).abs() < 1e-12);
    }

    fn line_error(text: &str) -> (usize, String) {
        match parse_csv(text, "w.csv").unwrap_err() {
            WaypointError::Line {
                line,
                message,
                origin,
            } => {
                assert_eq!(origin, "w.csv");
                (line, message)
            }
            e => panic!("expected a line error, got {e}"),
        }
    }

    #[test]
    fn csv_errors_name_the_line() {
        let h = "t_s,alpha_deg,beta_deg,gamma_deg\n";
        let (l, m) = line_error("# c\ntime,a,b,c\n0,0,0,0\n");
        assert_eq!(l, 2);
        assert!(m.contains("header"), "{m}");
        let (l, m) = line_error(&format!("{h}0,0,0,0\n1,2,3\n"));
        assert_eq!(l, 3);
        assert!(m.contains("4 comma-separated"), "{m}");
        let (l, m) = line_error(&format!("{h}0,0,0,0\n1,abc,0,0\n"));
        assert_eq!(l, 3);
        assert!(m.contains("alpha_deg") && m.contains("abc"), "{m}");
        let (l, m) = line_error(&format!("{h}0,0,0,0\n\n# x\n1,0,0,0\n1,5,0,0\n"));
        assert_eq!(l, 6);
        assert!(
            m.contains("strictly increase") && m.contains("line 5"),
            "{m}"
        );
        let (l, m) = line_error(&format!("{h}0.5,0,0,0\n1,0,0,0\n"));
        assert_eq!(l, 2);
        assert!(m.contains("t_s = 0"), "{m}");
        let (l, m) = line_error(&format!("{h}0,0,0,0\n1,0,NaN,0\n"));
        assert_eq!(l, 3);
        assert!(m.contains("beta_deg"), "{m}");
        let (l, m) = line_error(&format!("{h}0,0,0,0\n1,0,0,120\n"));
        assert_eq!(l, 3);
        assert!(m.contains("gamma_deg") && m.contains("90"), "{m}");
        let e = parse_csv(&format!("{h}0,0,0,0\n"), "w.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("w.csv") && e.contains("at least two"), "{e}");
        let e = parse_csv("", "w.csv").unwrap_err().to_string();
        assert!(e.contains("header"), "{e}");
        let e = Waypoints::load(Path::new("/nonexistent/w.csv"), Interp::Cubic)
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/w.csv"), "{e}");
    }
}
