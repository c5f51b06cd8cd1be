//! Session files (TOML) and the `--exercise` quick form.
//!
//! The format is documented in the crate docs ([`crate`]) and `docs/SETPOINT_API.md`. Parsing
//! is strict: unknown keys, keys that do not apply to an exercise's `kind`, and out-of-range
//! numbers are errors that name the file, the line and the exercise.

use std::f64::consts::FRAC_PI_2;
use std::path::{Path, PathBuf};

use hiprehab_core::trajectory::{Axis, Sine};
use serde::{Deserialize, Serialize};

use crate::motion::{Component, Hold, Motion, Periodic};
use crate::waypoints::{Interp, WaypointError, Waypoints};

/// How the left leg follows the exercise's pose coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LegFrame {
    /// The left leg gets the mirror image `(α, −β, −γ)`: both legs perform the same anatomical
    /// motion (e.g. both abduct). Exercises are written in right-leg coordinates.
    #[default]
    Mirror,
    /// The left leg gets the same pose angles as the right leg.
    Same,
}

/// Session-wide settings (`[session]` table).
#[derive(Debug, Clone, PartialEq)]
pub struct SessionOptions {
    /// Left-leg mapping.
    pub left_leg: LegFrame,
    /// End with a min-jerk move to the neutral pose (0, 0, 0).
    pub return_to_neutral: bool,
    /// Peak rate of the automatic moves (approach, transitions, return), deg/s.
    pub transition_rate_deg_s: f64,
    /// Shortest automatic move, s.
    pub transition_min_s: f64,
    /// Times the whole exercise list is run.
    pub repeat: u32,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            left_leg: LegFrame::Mirror,
            return_to_neutral: true,
            transition_rate_deg_s: 30.0,
            transition_min_s: 1.0,
            repeat: 1,
        }
    }
}

/// What an exercise does.
#[derive(Debug, Clone, PartialEq)]
pub enum ExerciseKind {
    /// `sine`, `circumduction`, `combined`: sinusoids with min-jerk amplitude ramps.
    Periodic(Periodic),
    /// `waypoints`: an interpolated CSV path.
    Waypoints {
        /// The interpolated path.
        path: Waypoints,
        /// The CSV file it came from.
        file: PathBuf,
    },
    /// `hold`: stay at `pose_rad` (or where the previous exercise ended) for `duration_s`.
    Hold {
        /// Pose to hold; `None` = where the session is at that point.
        pose_rad: Option<[f64; 3]>,
        /// Duration, s.
        duration_s: f64,
    },
    /// A trajectory of your own ([`crate::custom::Trajectory`], [`Session::custom`]).
    Custom(crate::custom::CustomMotion),
}

/// One validated exercise.
#[derive(Debug, Clone, PartialEq)]
pub struct Exercise {
    /// Name (given, or derived from the kind).
    pub name: String,
    /// One-line description of the parameters, for summaries.
    pub summary: String,
    /// The motion.
    pub kind: ExerciseKind,
    /// Hold at the end pose after each repetition, s.
    pub dwell_s: f64,
    /// Repetitions (≥ 1).
    pub repeat: u32,
}

impl Exercise {
    /// The motion of one repetition; `cursor_rad` is where the session is when it starts (used by
    /// a `hold` without a pose).
    pub fn motion(&self, cursor_rad: [f64; 3]) -> Motion {
        match &self.kind {
            ExerciseKind::Periodic(p) => Motion::Periodic(p.clone()),
            ExerciseKind::Waypoints { path, .. } => Motion::Waypoints(path.clone()),
            ExerciseKind::Hold {
                pose_rad,
                duration_s,
            } => Motion::Hold(Hold {
                pose_rad: pose_rad.unwrap_or(cursor_rad),
                duration_s: *duration_s,
            }),
            ExerciseKind::Custom(c) => Motion::Custom(c.clone()),
        }
    }

    /// Pose at the start of a repetition, if it does not depend on where the session is.
    pub fn start_pose_rad(&self) -> Option<[f64; 3]> {
        match &self.kind {
            ExerciseKind::Hold { pose_rad, .. } => *pose_rad,
            _ => Some(self.motion([0.0; 3]).start_pose_rad()),
        }
    }
}

/// A validated session.
#[derive(Debug, Clone, PartialEq)]
pub struct Session {
    /// Name.
    pub name: String,
    /// Free text.
    pub description: String,
    /// Session-wide settings.
    pub options: SessionOptions,
    /// The exercises, in order.
    pub exercises: Vec<Exercise>,
}

/// A session that cannot be used; the message names where.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The file could not be read.
    #[error("session {origin}: cannot read: {source}")]
    Io {
        /// File name.
        origin: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// TOML syntax, type or unknown-key error (the message carries line and column).
    #[error("session {origin}: {message}")]
    Parse {
        /// File name.
        origin: String,
        /// toml's message.
        message: String,
    },
    /// The `[session]` table has an invalid value.
    #[error("session {origin}:{line}: [session] {message}")]
    Header {
        /// File name.
        origin: String,
        /// Line of the `[session]` table.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// An exercise is invalid.
    #[error("session {origin}:{line}: exercise {index} ({name}): {message}")]
    Exercise {
        /// File name (or `--exercise "…"`).
        origin: String,
        /// Line of the exercise's table (1 for the quick form).
        line: usize,
        /// 1-based exercise number.
        index: usize,
        /// Exercise name.
        name: String,
        /// What is wrong.
        message: String,
    },
    /// A waypoint file of an exercise is invalid.
    #[error("session {origin}:{line}: exercise {index} ({name}): {source}")]
    Waypoints {
        /// Session file name.
        origin: String,
        /// Line of the exercise's table.
        line: usize,
        /// 1-based exercise number.
        index: usize,
        /// Exercise name.
        name: String,
        /// The waypoint error (file and line of the CSV).
        source: WaypointError,
    },
    /// No exercise at all.
    #[error("session {origin}: no exercise (add at least one [[exercise]] table)")]
    Empty {
        /// File name.
        origin: String,
    },
}

// ---------------------------------------------------------------------------------------------
// Raw TOML shape
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SessionFile {
    session: Option<toml::Spanned<HeaderSpec>>,
    #[serde(default)]
    exercise: Vec<toml::Spanned<ExerciseSpec>>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct HeaderSpec {
    name: Option<String>,
    description: Option<String>,
    left_leg: Option<LegFrame>,
    return_to_neutral: Option<bool>,
    transition_rate_deg_s: Option<f64>,
    transition_min_s: Option<f64>,
    repeat: Option<i64>,
}

/// One sinusoid of a `combined` exercise.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ComponentSpec {
    axis: Axis,
    #[serde(alias = "amp_deg")]
    amplitude_deg: f64,
    phase_deg: Option<f64>,
}

/// Every key an `[[exercise]]` table may have; which apply depends on `kind`.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ExerciseSpec {
    kind: String,
    name: Option<String>,
    axis: Option<Axis>,
    #[serde(alias = "amp_deg")]
    amplitude_deg: Option<f64>,
    alpha_amplitude_deg: Option<f64>,
    beta_amplitude_deg: Option<f64>,
    #[serde(alias = "freq_hz")]
    frequency_hz: Option<f64>,
    cycles: Option<f64>,
    phase_deg: Option<f64>,
    reverse: Option<bool>,
    components: Option<Vec<ComponentSpec>>,
    center_deg: Option<[f64; 3]>,
    ramp_s: Option<f64>,
    ramp_in_s: Option<f64>,
    ramp_out_s: Option<f64>,
    file: Option<String>,
    interp: Option<Interp>,
    pose_deg: Option<[f64; 3]>,
    duration_s: Option<f64>,
    dwell_s: Option<f64>,
    repeat: Option<i64>,
}

/// Exercise kinds and the keys each accepts (besides `kind`, `name`, `dwell_s`, `repeat`).
const KINDS: &[(&str, &[&str])] = &[
    (
        "sine",
        &[
            "axis",
            "amplitude_deg",
            "frequency_hz",
            "cycles",
            "phase_deg",
            "center_deg",
            "ramp_s",
            "ramp_in_s",
            "ramp_out_s",
        ],
    ),
    (
        "circumduction",
        &[
            "amplitude_deg",
            "alpha_amplitude_deg",
            "beta_amplitude_deg",
            "frequency_hz",
            "cycles",
            "phase_deg",
            "reverse",
            "center_deg",
            "ramp_s",
            "ramp_in_s",
            "ramp_out_s",
        ],
    ),
    (
        "combined",
        &[
            "components",
            "frequency_hz",
            "cycles",
            "center_deg",
            "ramp_s",
            "ramp_in_s",
            "ramp_out_s",
        ],
    ),
    ("waypoints", &["file", "interp"]),
    ("hold", &["pose_deg", "duration_s"]),
];

/// Default ramp-in/ramp-out of periodic exercises, s.
pub const DEFAULT_RAMP_S: f64 = 1.0;
/// Highest frequency accepted for a periodic exercise, Hz (a sanity bound; the limit check
/// decides what the robot can do).
pub const MAX_FREQUENCY_HZ: f64 = 10.0;

impl ExerciseSpec {
    fn present(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        macro_rules! p {
            ($($f:ident),*) => { $( if self.$f.is_some() { v.push(stringify!($f)); } )* };
        }
        p!(
            axis,
            amplitude_deg,
            alpha_amplitude_deg,
            beta_amplitude_deg,
            frequency_hz,
            cycles,
            phase_deg,
            reverse,
            components,
            center_deg,
            ramp_s,
            ramp_in_s,
            ramp_out_s,
            file,
            interp,
            pose_deg,
            duration_s
        );
        v
    }
}

fn line_of(text: &str, byte: usize) -> usize {
    text.as_bytes()[..byte.min(text.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// Where an exercise came from, for its error messages.
struct Ctx<'a> {
    origin: &'a str,
    line: usize,
    index: usize,
    name: String,
}

impl Ctx<'_> {
    fn err(&self, message: impl Into<String>) -> SessionError {
        SessionError::Exercise {
            origin: self.origin.to_owned(),
            line: self.line,
            index: self.index,
            name: self.name.clone(),
            message: message.into(),
        }
    }

    fn number(
        &self,
        key: &str,
        v: f64,
        lo: f64,
        hi: f64,
        lo_inclusive: bool,
    ) -> Result<f64, SessionError> {
        let ok = v.is_finite() && (if lo_inclusive { v >= lo } else { v > lo }) && v <= hi;
        if ok {
            Ok(v)
        } else {
            let op = if lo_inclusive { "≥" } else { ">" };
            Err(self.err(format!(
                "{key} = {v}: must be a finite number {op} {lo} and ≤ {hi}"
            )))
        }
    }

    fn required<T: Copy>(&self, key: &str, kind: &str, v: Option<T>) -> Result<T, SessionError> {
        v.ok_or_else(|| self.err(format!("kind \"{kind}\" needs `{key}`")))
    }

    fn pose(&self, key: &str, v: [f64; 3]) -> Result<[f64; 3], SessionError> {
        for (k, x) in v.iter().enumerate() {
            if !(x.is_finite() && x.abs() <= 90.0) {
                return Err(self.err(format!(
                    "{key}[{k}] = {x}: every angle must be finite and within ±90°"
                )));
            }
        }
        Ok(v.map(f64::to_radians))
    }
}

fn validate_exercise(
    spec: &ExerciseSpec,
    ctx: &mut Ctx,
    base_dir: &Path,
) -> Result<Exercise, SessionError> {
    let kind = spec.kind.as_str();
    let Some((_, allowed)) = KINDS.iter().find(|(k, _)| *k == kind) else {
        let names: Vec<&str> = KINDS.iter().map(|(k, _)| *k).collect();
        return Err(ctx.err(format!(
            "unknown kind \"{kind}\" (one of {})",
            names.join(", ")
        )));
    };
    let default_name = match (kind, spec.axis) {
        ("sine", Some(a)) => format!("sine-{}", axis_letter(a)),
        _ => kind.to_owned(),
    };
    ctx.name = match &spec.name {
        Some(n) if n.trim().is_empty() => return Err(ctx.err("name must not be empty")),
        Some(n) => n.clone(),
        None => default_name,
    };
    for key in spec.present() {
        if !allowed.contains(&key) {
            return Err(ctx.err(format!(
                "`{key}` does not apply to kind \"{kind}\" (it takes: {}, dwell_s, repeat, name)",
                allowed.join(", ")
            )));
        }
    }
    let dwell_s = ctx.number("dwell_s", spec.dwell_s.unwrap_or(0.0), 0.0, 3600.0, true)?;
    let repeat = match spec.repeat.unwrap_or(1) {
        r @ 1..=10_000 => r as u32,
        r => return Err(ctx.err(format!("repeat = {r}: must be an integer 1..=10000"))),
    };
    let (kind, summary) = match kind {
        "sine" | "circumduction" | "combined" => {
            let f = ctx.number(
                "frequency_hz",
                ctx.required("frequency_hz", kind, spec.frequency_hz)?,
                0.0,
                MAX_FREQUENCY_HZ,
                false,
            )?;
            let cycles = ctx.number(
                "cycles",
                ctx.required("cycles", kind, spec.cycles)?,
                0.0,
                100_000.0,
                false,
            )?;
            if spec.ramp_s.is_some() && (spec.ramp_in_s.is_some() || spec.ramp_out_s.is_some()) {
                return Err(ctx.err(
                    "give either `ramp_s` (both ramps) or `ramp_in_s`/`ramp_out_s`, not both",
                ));
            }
            let ramp = |key: &str, v: Option<f64>| -> Result<f64, SessionError> {
                let v = v.or(spec.ramp_s).unwrap_or(DEFAULT_RAMP_S);
                if v.is_finite() && v <= 0.0 {
                    return Err(ctx.err(format!("{key} = {v}: a periodic exercise needs a ramp > 0 s, or it would start or stop with a velocity step")));
                }
                ctx.number(key, v, 0.0, 600.0, false)
            };
            let ramp_in_s = ramp("ramp_in_s", spec.ramp_in_s)?;
            let ramp_out_s = ramp("ramp_out_s", spec.ramp_out_s)?;
            let center_rad = ctx.pose("center_deg", spec.center_deg.unwrap_or([0.0; 3]))?;
            let amp = |key: &str, v: f64| ctx.number(key, v, 0.0, 90.0, false);
            let phase = |key: &str, v: Option<f64>| {
                ctx.number(key, v.unwrap_or(0.0), -3600.0, 3600.0, true)
            };
            let sine = |amplitude_deg: f64, phase_deg: f64| Sine {
                amplitude_rad: amplitude_deg.to_radians(),
                frequency_hz: f,
                phase_rad: phase_deg.to_radians(),
            };
            let (components, what) = match kind {
                "sine" => {
                    let axis = ctx.required("axis", kind, spec.axis)?;
                    let a = amp(
                        "amplitude_deg",
                        ctx.required("amplitude_deg", kind, spec.amplitude_deg)?,
                    )?;
                    let ph = phase("phase_deg", spec.phase_deg)?;
                    (
                        vec![Component {
                            axis,
                            sine: sine(a, ph),
                        }],
                        format!("sine {} {a}°", axis_letter(axis)),
                    )
                }
                "circumduction" => {
                    let (aa, ab) = match (spec.amplitude_deg, spec.alpha_amplitude_deg, spec.beta_amplitude_deg) {
                        (Some(a), None, None) => (amp("amplitude_deg", a)?, amp("amplitude_deg", a)?),
                        (None, Some(x), Some(y)) => (amp("alpha_amplitude_deg", x)?, amp("beta_amplitude_deg", y)?),
                        _ => return Err(ctx.err("kind \"circumduction\" needs either `amplitude_deg` or both `alpha_amplitude_deg` and `beta_amplitude_deg`")),
                    };
                    let ph = phase("phase_deg", spec.phase_deg)?;
                    let sign = if spec.reverse.unwrap_or(false) {
                        -1.0
                    } else {
                        1.0
                    };
                    // α = Aα·sin(ωt + φ), β = ±Aβ·cos(ωt + φ) = ±Aβ·sin(ωt + φ + 90°).
                    let beta = Sine {
                        amplitude_rad: sign * ab.to_radians(),
                        frequency_hz: f,
                        phase_rad: ph.to_radians() + FRAC_PI_2,
                    };
                    let dir = if sign > 0.0 { "" } else { " reverse" };
                    (
                        vec![
                            Component {
                                axis: Axis::X,
                                sine: sine(aa, ph),
                            },
                            Component {
                                axis: Axis::Y,
                                sine: beta,
                            },
                        ],
                        format!("circumduction{dir} α {aa}° β {ab}°"),
                    )
                }
                _ => {
                    let comps = spec.components.as_ref().filter(|c| !c.is_empty()).ok_or_else(|| ctx.err("kind \"combined\" needs a non-empty `components = [{ axis = \"x\", amplitude_deg = …, phase_deg = … }, …]`"))?;
                    let mut out = Vec::new();
                    let mut parts = Vec::new();
                    for (i, c) in comps.iter().enumerate() {
                        let a = amp(&format!("components[{i}].amplitude_deg"), c.amplitude_deg)?;
                        let ph = phase(&format!("components[{i}].phase_deg"), c.phase_deg)?;
                        out.push(Component {
                            axis: c.axis,
                            sine: sine(a, ph),
                        });
                        parts.push(format!("{} {a}°@{ph}°", axis_letter(c.axis)));
                    }
                    (out, format!("combined {}", parts.join(" + ")))
                }
            };
            let p = Periodic::new(center_rad, components, f, cycles, ramp_in_s, ramp_out_s);
            let summary = format!(
                "{what}, {f} Hz, {cycles} cycles, ramps {ramp_in_s}/{ramp_out_s} s, {:.2} s",
                p.duration_s()
            );
            (ExerciseKind::Periodic(p), summary)
        }
        "waypoints" => {
            let file = spec.file.as_ref().ok_or_else(|| ctx.err("kind \"waypoints\" needs `file` (a CSV t_s,alpha_deg,beta_deg,gamma_deg, relative to the session file)"))?;
            let path = if Path::new(file).is_absolute() {
                PathBuf::from(file)
            } else {
                base_dir.join(file)
            };
            let interp = spec.interp.unwrap_or_default();
            let w = Waypoints::load(&path, interp).map_err(|source| SessionError::Waypoints {
                origin: ctx.origin.to_owned(),
                line: ctx.line,
                index: ctx.index,
                name: ctx.name.clone(),
                source,
            })?;
            let summary = format!(
                "waypoints {} ({} points, {}), {:.2} s",
                path.display(),
                w.times_s().len(),
                interp.as_str(),
                w.duration_s()
            );
            (
                ExerciseKind::Waypoints {
                    path: w,
                    file: path,
                },
                summary,
            )
        }
        _ => {
            let duration_s = ctx.number(
                "duration_s",
                ctx.required("duration_s", "hold", spec.duration_s)?,
                0.0,
                3600.0,
                false,
            )?;
            let pose_rad = spec.pose_deg.map(|p| ctx.pose("pose_deg", p)).transpose()?;
            let at = match spec.pose_deg {
                Some(p) => format!("at ({}°, {}°, {}°)", p[0], p[1], p[2]),
                None => "where the previous exercise ended".to_owned(),
            };
            (
                ExerciseKind::Hold {
                    pose_rad,
                    duration_s,
                },
                format!("hold {at} for {duration_s} s"),
            )
        }
    };
    Ok(Exercise {
        name: ctx.name.clone(),
        summary,
        kind,
        dwell_s,
        repeat,
    })
}

/// `x`, `y` or `z`.
pub fn axis_letter(a: Axis) -> &'static str {
    match a {
        Axis::X => "x",
        Axis::Y => "y",
        Axis::Z => "z",
    }
}

fn validate_header(
    h: &HeaderSpec,
    origin: &str,
    line: usize,
) -> Result<SessionOptions, SessionError> {
    let err = |message: String| SessionError::Header {
        origin: origin.to_owned(),
        line,
        message,
    };
    let d = SessionOptions::default();
    let rate = h.transition_rate_deg_s.unwrap_or(d.transition_rate_deg_s);
    if !(rate.is_finite() && rate > 0.0 && rate <= 1000.0) {
        return Err(err(format!(
            "transition_rate_deg_s = {rate}: must be a finite number > 0 and ≤ 1000"
        )));
    }
    let min_s = h.transition_min_s.unwrap_or(d.transition_min_s);
    if !(min_s.is_finite() && min_s > 0.0 && min_s <= 60.0) {
        return Err(err(format!(
            "transition_min_s = {min_s}: must be a finite number > 0 and ≤ 60"
        )));
    }
    let repeat = match h.repeat.unwrap_or(1) {
        r @ 1..=10_000 => r as u32,
        r => return Err(err(format!("repeat = {r}: must be an integer 1..=10000"))),
    };
    if let Some(n) = &h.name {
        if n.trim().is_empty() {
            return Err(err("name must not be empty".into()));
        }
    }
    Ok(SessionOptions {
        left_leg: h.left_leg.unwrap_or_default(),
        return_to_neutral: h.return_to_neutral.unwrap_or(d.return_to_neutral),
        transition_rate_deg_s: rate,
        transition_min_s: min_s,
        repeat,
    })
}

impl Session {
    /// Parse and validate session TOML. `origin` names it in errors; relative waypoint files are
    /// resolved against `base_dir`.
    pub fn from_toml_str(text: &str, origin: &str, base_dir: &Path) -> Result<Self, SessionError> {
        let file: SessionFile = toml::from_str(text).map_err(|e| SessionError::Parse {
            origin: origin.to_owned(),
            message: e.to_string(),
        })?;
        let (options, name, description) = match &file.session {
            Some(h) => {
                let line = line_of(text, h.span().start);
                let opts = validate_header(h.get_ref(), origin, line)?;
                (
                    opts,
                    h.get_ref().name.clone(),
                    h.get_ref().description.clone(),
                )
            }
            None => (SessionOptions::default(), None, None),
        };
        if file.exercise.is_empty() {
            return Err(SessionError::Empty {
                origin: origin.to_owned(),
            });
        }
        let mut exercises = Vec::new();
        for (i, spanned) in file.exercise.iter().enumerate() {
            let mut ctx = Ctx {
                origin,
                line: line_of(text, spanned.span().start),
                index: i + 1,
                name: spanned.get_ref().kind.clone(),
            };
            exercises.push(validate_exercise(spanned.get_ref(), &mut ctx, base_dir)?);
        }
        let name = name.unwrap_or_else(|| {
            Path::new(origin)
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "session".into())
        });
        Ok(Session {
            name,
            description: description.unwrap_or_default(),
            options,
            exercises,
        })
    }

    /// Read and validate a session file.
    pub fn load(path: &Path) -> Result<Self, SessionError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| SessionError::Io {
            origin: origin.clone(),
            source,
        })?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Self::from_toml_str(&text, &origin, &base)
    }

    /// A session of quick-form exercises (`--exercise "sine:axis=x,amp_deg=30,freq_hz=1,cycles=3"`)
    /// with the default [`SessionOptions`]; relative waypoint files are resolved against `base_dir`.
    pub fn from_quick(specs: &[String], base_dir: &Path) -> Result<Self, SessionError> {
        let mut exercises = Vec::new();
        for (i, spec) in specs.iter().enumerate() {
            let origin = format!("--exercise \"{spec}\"");
            let toml_text = quick_to_toml(spec).map_err(|message| SessionError::Exercise {
                origin: origin.clone(),
                line: 1,
                index: i + 1,
                name: spec.split(':').next().unwrap_or("").to_owned(),
                message,
            })?;
            let parsed: ExerciseSpec =
                toml::from_str(&toml_text).map_err(|e| SessionError::Parse {
                    origin: origin.clone(),
                    message: e.message().to_owned(),
                })?;
            let mut ctx = Ctx {
                origin: &origin,
                line: 1,
                index: i + 1,
                name: parsed.kind.clone(),
            };
            exercises.push(validate_exercise(&parsed, &mut ctx, base_dir)?);
        }
        if exercises.is_empty() {
            return Err(SessionError::Empty {
                origin: "--exercise".into(),
            });
        }
        let name = exercises
            .iter()
            .map(|e| e.name.as_str())
            .collect::<Vec<_>>()
            .join("+");
        Ok(Session {
            name,
            description: "from the command line".into(),
            options: SessionOptions::default(),
            exercises,
        })
    }
}

/// Split `s` at `sep` outside `[…]` and `{…}`.
fn split_top_level(s: &str, sep: char) -> Vec<&str> {
    let mut out = Vec::new();
    let (mut depth, mut start) = (0i32, 0usize);
    for (i, c) in s.char_indices() {
        match c {
            '[' | '{' => depth += 1,
            ']' | '}' => depth -= 1,
            c if c == sep && depth == 0 => {
                out.push(&s[start..i]);
                start = i + c.len_utf8();
            }
            _ => {}
        }
    }
    out.push(&s[start..]);
    out
}

/// `kind:key=value,key=value` → the equivalent TOML table text. Values that are valid TOML
/// (numbers, booleans, arrays such as `center_deg=[0,10,0]`) are kept, anything else becomes a
/// string (`axis=x`, `file=path.csv`).
fn quick_to_toml(spec: &str) -> Result<String, String> {
    let (kind, rest) = spec.split_once(':').unwrap_or((spec, ""));
    let kind = kind.trim();
    if kind.is_empty() || !kind.chars().all(|c| c.is_ascii_lowercase() || c == '_') {
        return Err(format!("expected `kind:key=value,…` with kind one of sine, circumduction, combined, waypoints, hold; found kind `{kind}`"));
    }
    let mut out = format!("kind = \"{kind}\"\n");
    for item in split_top_level(rest, ',') {
        let item = item.trim();
        if item.is_empty() {
            continue;
        }
        let (key, value) = item
            .split_once('=')
            .ok_or_else(|| format!("expected key=value, found `{item}`"))?;
        let (key, value) = (key.trim(), value.trim());
        if key.is_empty()
            || !key
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
        {
            return Err(format!("invalid key `{key}` in `{item}`"));
        }
        let literal = if toml::from_str::<toml::Table>(&format!("v = {value}")).is_ok() {
            value.to_owned()
        } else {
            format!("\"{}\"", value.replace('\\', "\\\\").replace('"', "\\\""))
        };
        out.push_str(&format!("{key} = {literal}\n"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Session, SessionError> {
        Session::from_toml_str(text, "s.toml", Path::new("."))
    }

    fn err(text: &str) -> String {
        parse(text).unwrap_err().to_string()
    }

    #[test]
    fn minimal_sine_session_with_defaults() {
        let s = parse("[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 1\ncycles = 5\n").unwrap();
        assert_eq!(s.name, "s");
        assert_eq!(s.options, SessionOptions::default());
        let e = &s.exercises[0];
        assert_eq!(e.name, "sine-x");
        let ExerciseKind::Periodic(p) = &e.kind else {
            panic!()
        };
        assert_eq!(p.envelope().ramp_in_s, DEFAULT_RAMP_S);
        assert_eq!(p.duration_s(), 7.0);
        assert_eq!(e.repeat, 1);
        assert_eq!(e.dwell_s, 0.0);
    }

    #[test]
    fn errors_name_file_line_exercise_and_key() {
        let text = "[session]\nname = \"x\"\n\n[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 1\ncycles = 2\n\n[[exercise]]\nname = \"abd\"\nkind = \"sine\"\naxis = \"y\"\namplitude_deg = -3\nfrequency_hz = 1\ncycles = 2\n";
        let e = err(text);
        assert!(
            e.contains("s.toml:11")
                && e.contains("exercise 2 (abd)")
                && e.contains("amplitude_deg = -3"),
            "{e}"
        );

        let e = err(
            "[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 1\n",
        );
        assert!(
            e.contains("s.toml:1") && e.contains("needs `cycles`"),
            "{e}"
        );
        let e = err("[[exercise]]\nkind = \"spiral\"\n");
        assert!(e.contains("unknown kind \"spiral\""), "{e}");
        let e = err("[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 1\ncycles = 2\nfile = \"a.csv\"\n");
        assert!(e.contains("`file` does not apply to kind \"sine\""), "{e}");
        let e = err("[[exercise]]\nkind = \"sine\"\naxis = \"w\"\n");
        assert!(e.contains("line 3") && e.contains("`x`, `y`"), "{e}");
        let e = err("[[exercise]]\nkind = \"sine\"\nspeed = 3\n");
        assert!(e.contains("speed") && e.contains("line 3"), "{e}");
        let e = err("[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 1\ncycles = 2\nramp_in_s = 0\n");
        assert!(
            e.contains("ramp_in_s = 0") && e.contains("velocity step"),
            "{e}"
        );
        let e = err("[[exercise]]\nkind = \"hold\"\nduration_s = 1\nrepeat = 0\n");
        assert!(e.contains("repeat = 0"), "{e}");
        let e = err("[session]\ntransition_rate_deg_s = -1\n[[exercise]]\nkind = \"hold\"\nduration_s = 1\n");
        assert!(
            e.contains("s.toml:1: [session] transition_rate_deg_s = -1"),
            "{e}"
        );
        let e = err("[session]\nname = \"x\"\n");
        assert!(e.contains("no exercise"), "{e}");
        let e = err("[[exercise]]\nkind = \"circumduction\"\namplitude_deg = 10\nalpha_amplitude_deg = 5\nfrequency_hz = 1\ncycles = 1\n");
        assert!(e.contains("either `amplitude_deg` or both"), "{e}");
        let e = err("[[exercise]]\nkind = \"hold\"\nduration_s = 1\npose_deg = [0, 100, 0]\n");
        assert!(e.contains("pose_deg[1] = 100"), "{e}");
        let e = err("[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 50\ncycles = 2\n");
        assert!(e.contains("frequency_hz = 50"), "{e}");
        let e = err("[[exercise]]\nkind = \"waypoints\"\nfile = \"does-not-exist.csv\"\n");
        assert!(
            e.contains("s.toml:1") && e.contains("does-not-exist.csv"),
            "{e}"
        );
    }

    #[test]
    fn waypoint_errors_carry_both_files_and_lines() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("p.csv"),
            "t_s,alpha_deg,beta_deg,gamma_deg\n0,0,0,0\n1,x,0,0\n",
        )
        .unwrap();
        let e = Session::from_toml_str(
            "\n[[exercise]]\nkind = \"waypoints\"\nfile = \"p.csv\"\ninterp = \"cubic\"\n",
            "s.toml",
            dir.path(),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("s.toml:2") && e.contains("p.csv:3") && e.contains("alpha_deg"),
            "{e}"
        );
        std::fs::write(
            dir.path().join("p.csv"),
            "t_s,alpha_deg,beta_deg,gamma_deg\n0,0,0,0\n1,10,0,0\n",
        )
        .unwrap();
        let s = Session::from_toml_str(
            "[[exercise]]\nkind = \"waypoints\"\nfile = \"p.csv\"\ninterp = \"cubic\"\n",
            "s.toml",
            dir.path(),
        )
        .unwrap();
        let ExerciseKind::Waypoints { path, .. } = &s.exercises[0].kind else {
            panic!()
        };
        assert_eq!(path.interp(), Interp::Cubic);
        let e = Session::from_toml_str(
            "[[exercise]]\nkind = \"waypoints\"\nfile = \"p.csv\"\ninterp = \"linear\"\n",
            "s.toml",
            dir.path(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("linear") && e.contains("min_jerk"), "{e}");
    }

    #[test]
    fn circumduction_is_sine_and_cosine() {
        let s = parse("[[exercise]]\nkind = \"circumduction\"\namplitude_deg = 20\nfrequency_hz = 0.5\ncycles = 2\nramp_s = 2\n").unwrap();
        let ExerciseKind::Periodic(p) = &s.exercises[0].kind else {
            panic!()
        };
        let t = 2.0 + 0.3; // in the body
        let w = std::f64::consts::TAU * 0.5;
        let smp = p.sample(t);
        assert!((smp.pos_rad[0] - 20f64.to_radians() * (w * t).sin()).abs() < 1e-12);
        assert!((smp.pos_rad[1] - 20f64.to_radians() * (w * t).cos()).abs() < 1e-12);
        assert_eq!(smp.pos_rad[2], 0.0);
        let r = parse("[[exercise]]\nkind = \"circumduction\"\nalpha_amplitude_deg = 20\nbeta_amplitude_deg = 10\nreverse = true\nfrequency_hz = 0.5\ncycles = 2\n").unwrap();
        let ExerciseKind::Periodic(p) = &r.exercises[0].kind else {
            panic!()
        };
        // reverse: β = −Aβ·cos(ωt), the circle the other way round.
        assert!((p.sample(t).pos_rad[1] + 10f64.to_radians() * (w * t).cos()).abs() < 1e-12);
    }

    #[test]
    fn quick_form_parses_like_the_file_form() {
        let q = Session::from_quick(
            &["sine:axis=x,amp_deg=30,freq_hz=1,cycles=3".into()],
            Path::new("."),
        )
        .unwrap();
        let f = parse("[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 1\ncycles = 3\n").unwrap();
        assert_eq!(q.exercises[0].kind, f.exercises[0].kind);
        let q = Session::from_quick(
            &[
                "circumduction:amp_deg=10,freq_hz=0.5,cycles=1,center_deg=[5,0,0],ramp_s=0.5"
                    .into(),
                "hold:duration_s=1".into(),
            ],
            Path::new("."),
        )
        .unwrap();
        assert_eq!(q.exercises.len(), 2);
        let ExerciseKind::Periodic(p) = &q.exercises[0].kind else {
            panic!()
        };
        assert_eq!(p.center_rad[0], 5f64.to_radians());
        for (spec, want) in [
            ("sine:axis=x,amp=30", "amp"),
            ("sine:axis=x amp_deg=30", "axis"),
            ("Sine:axis=x", "kind"),
            (
                "sine:axis=x,amp_deg=30,freq_hz=1,cycles=3,cycles=4",
                "cycles",
            ),
            ("sine:axis=x,amp_deg=30,freq_hz=1", "needs `cycles`"),
        ] {
            let e = Session::from_quick(&[spec.into()], Path::new("."))
                .unwrap_err()
                .to_string();
            assert!(e.contains("--exercise") && e.contains(want), "{spec}: {e}");
        }
    }

    #[test]
    fn shipped_sessions_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sessions");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let p = entry.unwrap().path();
            if p.extension().is_some_and(|e| e == "toml") {
                Session::load(&p).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n >= 3, "expected the shipped sessions in {}", dir.display());
        // The waypoint example: both interpolations of one CSV.
        let ex = Session::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/waypoints/hip-path.toml"),
        )
        .unwrap();
        let interps: Vec<Interp> = ex
            .exercises
            .iter()
            .map(|e| match &e.kind {
                ExerciseKind::Waypoints { path, .. } => path.interp(),
                k => panic!("{k:?}"),
            })
            .collect();
        assert_eq!(interps, [Interp::MinJerk, Interp::Cubic]);
    }
}
