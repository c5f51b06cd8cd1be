//! The TOML configuration shared by every process (`config/hiprehab.toml`).
//!
//! Every section has documented defaults; unknown keys are errors; [`Config::validate`] checks
//! every value and names the offending key. Nothing here allocates after start-up.
//!
//! The file carries a schema version (`version`, [`CONFIG_VERSION`]); every binary finds the
//! file by one search order, [`locate`] (docs/CONFIG.md).

use crate::controller::ControllerConfig;
use crate::gravity::GravityConfig;
use crate::kinematics::{FkMethod, GeometryConfig, Leg, Mechanism, Pose};
use crate::plant::PlantConfig;
use crate::thermal::ThermalConfig;
use serde::{Deserialize, Serialize};
use std::ffi::OsString;
use std::path::{Path, PathBuf};

/// The schema version this build reads (`version` at the top of the file). A file without the
/// key is read as version 1 (the first versioned schema is the unversioned one, so every
/// configuration written before the key existed is version 1); any other value is refused with
/// the version this build reads, before a key of the file is looked at. An incompatible change
/// of the schema raises this number, and a file of an older version is refused with what to
/// change (docs/CONFIG.md).
pub const CONFIG_VERSION: u32 = 1;

/// Environment variable naming the configuration file (second in [`locate`]'s order).
pub const ENV_CONFIG: &str = "HIPREHAB_CONFIG";

/// The installed configuration (a conffile of the Debian package; last in [`locate`]'s order).
pub const SYSTEM_CONFIG: &str = "/etc/hiprehab/hiprehab.toml";

/// The configuration of a source checkout, relative to the checkout's root.
pub const CHECKOUT_CONFIG: &str = "config/hiprehab.toml";

/// Where [`locate`] found the configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfigSource {
    /// `--config FILE`.
    Flag,
    /// `$HIPREHAB_CONFIG`.
    Env,
    /// `<checkout>/config/hiprehab.toml` of the checkout whose `target/` holds the executable.
    Checkout,
    /// [`SYSTEM_CONFIG`].
    System,
}

impl ConfigSource {
    /// How the source is named in messages.
    pub fn as_str(self) -> &'static str {
        match self {
            ConfigSource::Flag => "--config",
            ConfigSource::Env => ENV_CONFIG,
            ConfigSource::Checkout => "the checkout of the executable",
            ConfigSource::System => "the installed configuration",
        }
    }
}

/// The configuration file [`locate`] chose, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigLocation {
    /// The file.
    pub path: PathBuf,
    /// Which rule of the search order chose it.
    pub source: ConfigSource,
}

/// The one search order of the configuration file, used by every binary (hiprehabd,
/// hiprehab-motor-io, hiprehab-emulator, hiprehab-planner, hiprehab-logger, hiprehab):
///
/// 1. `--config FILE` (`flag`), whether or not it exists (a missing file is then an error);
/// 2. `$HIPREHAB_CONFIG`, if set and not empty (likewise);
/// 3. `<root>/config/hiprehab.toml` when the executable lies under `<root>/target/` of a source
///    checkout (`<root>/Cargo.toml` and that file exist): `cargo run`, `cargo test` and
///    `target/release/…` use the checkout's configuration from any working directory;
/// 4. [`SYSTEM_CONFIG`] (`/etc/hiprehab/hiprehab.toml`), if it exists.
///
/// Nothing found is [`ConfigError::NotFound`], naming every place looked at. The working
/// directory is never searched: an installed binary started from `/` (systemd) or from any
/// directory reads the installed file.
pub fn locate(flag: Option<&Path>) -> Result<ConfigLocation, ConfigError> {
    locate_with(
        flag,
        std::env::var_os(ENV_CONFIG),
        std::env::current_exe().ok().as_deref(),
        Path::new(SYSTEM_CONFIG),
    )
}

/// [`locate`] with its inputs given (tests).
pub fn locate_with(
    flag: Option<&Path>,
    env: Option<OsString>,
    exe: Option<&Path>,
    system: &Path,
) -> Result<ConfigLocation, ConfigError> {
    if let Some(p) = flag {
        return Ok(ConfigLocation {
            path: p.to_owned(),
            source: ConfigSource::Flag,
        });
    }
    if let Some(e) = env.filter(|e| !e.is_empty()) {
        return Ok(ConfigLocation {
            path: PathBuf::from(e),
            source: ConfigSource::Env,
        });
    }
    let mut tried = vec![
        format!("--config (not given)"),
        format!("${ENV_CONFIG} (not set)"),
    ];
    match exe.and_then(checkout_of) {
        Some(root) => {
            return Ok(ConfigLocation {
                path: root.join(CHECKOUT_CONFIG),
                source: ConfigSource::Checkout,
            });
        }
        None => tried.push(format!(
            "{CHECKOUT_CONFIG} of a checkout ({} is not under a checkout's target/)",
            exe.map_or_else(|| "the executable".to_owned(), |e| e.display().to_string())
        )),
    }
    if system.is_file() {
        return Ok(ConfigLocation {
            path: system.to_owned(),
            source: ConfigSource::System,
        });
    }
    tried.push(format!("{} (absent)", system.display()));
    Err(ConfigError::NotFound { tried })
}

/// The checkout root whose `target/` holds `exe`: the parent of the nearest ancestor directory
/// named `target` that has a `Cargo.toml` and a [`CHECKOUT_CONFIG`].
fn checkout_of(exe: &Path) -> Option<PathBuf> {
    exe.ancestors()
        .skip(1)
        .filter(|a| a.file_name().is_some_and(|n| n == "target"))
        .filter_map(Path::parent)
        .find(|root| root.join("Cargo.toml").is_file() && root.join(CHECKOUT_CONFIG).is_file())
        .map(Path::to_owned)
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Schema version of the file ([`CONFIG_VERSION`]; checked before the rest is parsed).
    #[serde(default = "config_version")]
    pub version: u32,
    /// Which legs, the control period.
    pub robot: RobotConfig,
    /// Mechanism geometry (right-leg coordinates; the left leg is mirrored).
    pub geometry: GeometryConfig,
    /// Fuzzy adaptive PD, per motor (the same for every motor).
    pub controller: ControllerConfig,
    /// The motor model (simulation and emulator).
    pub plant: PlantConfig,
    /// Range of motion and safety bounds.
    pub limits: LimitsConfig,
    /// Motor thermal protection (I²t estimator, derating, trip) and the winding time constant
    /// the emulator models too.
    pub thermal: ThermalConfig,
    /// The daemon's model of the leg's gravity, for the feed-forward (off by default).
    pub gravity: GravityConfig,
    /// Real-time daemon settings.
    pub daemon: DaemonConfig,
    /// Motor I/O process settings.
    pub motor_io: MotorIoConfig,
    /// The recorder (`hiprehab-logger`): sessions, idle rate, rotation and pruning.
    pub logger: LoggerConfig,
}

fn config_version() -> u32 {
    CONFIG_VERSION
}

impl Default for Config {
    fn default() -> Self {
        Self {
            version: CONFIG_VERSION,
            robot: RobotConfig::default(),
            geometry: GeometryConfig::default(),
            controller: ControllerConfig::default(),
            plant: PlantConfig::default(),
            limits: LimitsConfig::default(),
            thermal: ThermalConfig::default(),
            gravity: GravityConfig::default(),
            daemon: DaemonConfig::default(),
            motor_io: MotorIoConfig::default(),
            logger: LoggerConfig::default(),
        }
    }
}

/// What `hiprehab-logger` records outside a therapy session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordMode {
    /// One recording per therapy session, named `<UTC start>_<session>`; between sessions the
    /// idle recording at `logger.idle_rate_hz` (docs/RECORDINGS.md).
    Sessions,
    /// One recording for the whole run of the logger, every sample (tests, the demo, benches).
    Continuous,
}

/// The recorder's settings (`[logger]`; docs/RECORDINGS.md). The directory is the logger's
/// `--out-dir` (the unit's `/var/lib/hiprehab/recordings`), not a key: one file serves the
/// checkout and the robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoggerConfig {
    /// `sessions` (production) or `continuous`; the logger's `--continuous` overrides.
    pub record: RecordMode,
    /// Samples per second recorded while no session runs (0 = none); a change of state or
    /// fault bits is always recorded.
    pub idle_rate_hz: f64,
    /// A session ends this long after the daemon last was Enabled (a fault, reset and enable
    /// within it stay in the same recording), s.
    pub session_end_s: f64,
    /// An idle recording is closed and a new one opened after this long, s.
    pub idle_recording_s: f64,
    /// A recording is split into parts of at most about this size, MB (10⁶ bytes).
    pub part_max_mb: f64,
    /// The oldest recordings are removed while all of them together exceed this, GB (10⁹ bytes).
    pub max_total_gb: f64,
    /// Recordings older than this are removed, days.
    pub max_age_days: f64,
    /// After a failed write (disk full, I/O error) the logger drops samples and tries again this
    /// often, s.
    pub retry_s: f64,
}

impl Default for LoggerConfig {
    fn default() -> Self {
        Self {
            record: RecordMode::Sessions,
            idle_rate_hz: 1.0,
            session_end_s: 30.0,
            idle_recording_s: 3600.0,
            part_max_mb: 256.0,
            max_total_gb: 20.0,
            max_age_days: 365.0,
            retry_s: 1.0,
        }
    }
}

/// Robot-level settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// The legs driven by this controller, one or both (`["right"]`, `["left"]`, `["right", "left"]`).
    pub legs: Vec<Leg>,
    /// Control period (s); 0.001 = 1 kHz.
    pub period_s: f64,
    /// Forward-kinematics method.
    pub fk_method: FkMethod,
}

impl RobotConfig {
    /// The control period in whole nanoseconds, rounded to the nearest: the one conversion every
    /// process uses (the clock, the watchdogs, the histograms, the SYNC producer).
    pub fn period_ns(&self) -> u64 {
        (self.period_s * 1e9).round() as u64
    }

    /// The configured legs' mask ([`Leg::bit`] of each), as in every message's `leg_mask`.
    pub fn leg_mask(&self) -> u8 {
        Leg::mask_of(&self.legs)
    }
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            legs: vec![Leg::Right],
            period_s: 0.001,
            fk_method: FkMethod::Newton,
        }
    }
}

/// Range of motion, rate limits and safety bounds. Angles in degrees for readability.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// Flexion (+)/extension (−) range [min, max] (deg).
    pub alpha_deg: [f64; 2],
    /// Abduction/adduction range about Y [min, max] (deg).
    pub beta_deg: [f64; 2],
    /// Internal/external rotation range about Z [min, max] (deg).
    pub gamma_deg: [f64; 2],
    /// Largest pose rate on any axis (deg/s).
    pub max_rate_deg_s: f64,
    /// Largest pose acceleration on any axis (deg/s²).
    pub max_accel_deg_s2: f64,
    /// Actuated joint range [min, max] (deg), every motor.
    pub joint_deg: [f64; 2],
    /// Tracking error above which the daemon faults (deg, any motor).
    pub max_tracking_error_deg: f64,
    /// Forward-kinematics Jacobian condition number above which a pose is refused (near-singular).
    pub max_condition: f64,
    /// Largest difference between the FK pose of the measured joints and the range of motion (deg).
    pub pose_margin_deg: f64,
    /// A setpoint may differ from the previous accepted one by rate × elapsed time plus this (deg);
    /// a larger jump is rejected and counted.
    pub setpoint_jump_deg: f64,
    /// Motor current above which the daemon faults (A).
    pub max_current_a: f64,
    /// Admissible supply voltage [min, max] (V), checked when the drives report it (> 0).
    pub supply_v: [f64; 2],
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            alpha_deg: [-35.0, 35.0],
            beta_deg: [-35.0, 35.0],
            gamma_deg: [-35.0, 35.0],
            max_rate_deg_s: 250.0,
            max_accel_deg_s2: 2500.0,
            joint_deg: [-60.0, 60.0],
            max_tracking_error_deg: 5.0,
            max_condition: 100.0,
            pose_margin_deg: 3.0,
            setpoint_jump_deg: 2.0,
            max_current_a: 5.0,
            supply_v: [12.0, 30.0],
        }
    }
}

/// A pose or joint outside its configured range.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum LimitError {
    /// A pose angle is outside the range of motion.
    #[error("{axis} = {value_deg:.3}° outside the range of motion [{min_deg}°, {max_deg}°]")]
    RangeOfMotion {
        axis: &'static str,
        value_deg: f64,
        min_deg: f64,
        max_deg: f64,
    },
    /// An actuated joint is outside its range.
    #[error("motor {motor} = {value_deg:.3}° outside the joint range [{min_deg}°, {max_deg}°]")]
    Joint {
        motor: usize,
        value_deg: f64,
        min_deg: f64,
        max_deg: f64,
    },
}

impl LimitsConfig {
    /// Check a pose (rad) against the range of motion widened by `margin_deg`.
    pub fn check_pose(&self, pose_rad: [f64; 3], margin_deg: f64) -> Result<(), LimitError> {
        let names = ["α", "β", "γ"];
        let ranges = [self.alpha_deg, self.beta_deg, self.gamma_deg];
        for k in 0..3 {
            let v = pose_rad[k].to_degrees();
            let (lo, hi) = (ranges[k][0] - margin_deg, ranges[k][1] + margin_deg);
            if !(v >= lo && v <= hi) {
                return Err(LimitError::RangeOfMotion {
                    axis: names[k],
                    value_deg: v,
                    min_deg: lo,
                    max_deg: hi,
                });
            }
        }
        Ok(())
    }

    /// Check actuated joints (rad); `first_motor` numbers the motors in the message.
    pub fn check_joints(&self, joints_rad: &[f64], first_motor: usize) -> Result<(), LimitError> {
        for (i, j) in joints_rad.iter().enumerate() {
            let v = j.to_degrees();
            if !(v >= self.joint_deg[0] && v <= self.joint_deg[1]) {
                return Err(LimitError::Joint {
                    motor: first_motor + i,
                    value_deg: v,
                    min_deg: self.joint_deg[0],
                    max_deg: self.joint_deg[1],
                });
            }
        }
        Ok(())
    }

    /// Range of motion per axis in rad, [min, max].
    pub fn rom_rad(&self) -> [[f64; 2]; 3] {
        let c = |r: [f64; 2]| [r[0].to_radians(), r[1].to_radians()];
        [c(self.alpha_deg), c(self.beta_deg), c(self.gamma_deg)]
    }
}

/// What a real-time process does when it lacks real-time rights: `daemon.rt_policy`, and `--rt`
/// of hiprehabd and hiprehab-motor-io (a clap `ValueEnum` with this crate's `clap` feature).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum RtPolicy {
    /// Refuse to start without SCHED_FIFO, CPU pinning and mlockall (production: the robot must
    /// not run on a best-effort thread).
    Require,
    /// Run without them, with a loud warning (development, CI, demos without root).
    Degrade,
}

/// The motor backend of hiprehab-motor-io: `motor_io.backend`, and motor-io's `--backend` (a clap
/// `ValueEnum` with this crate's `clap` feature). A name outside [`BackendKind::ALL`] is refused
/// when the file is read, naming the key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(try_from = "String", into = "&'static str")]
pub enum BackendKind {
    /// The core's plant in-process, paced by real time.
    Sim,
    /// MCU serial link, COBS + CRC-16.
    Serial,
    /// SocketCAN, one bus per leg, the project's CANopen-style drives.
    Can,
    /// SocketCAN, one bus per leg, CiA 402 servo drives.
    #[cfg_attr(feature = "clap", value(name = "can_cia402"))]
    CanCia402,
}

impl BackendKind {
    /// Every backend, in the order of the docs.
    pub const ALL: [Self; 4] = [Self::Sim, Self::Serial, Self::Can, Self::CanCia402];

    /// The name in the config file and on the command line.
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::Sim => "sim",
            Self::Serial => "serial",
            Self::Can => "can",
            Self::CanCia402 => "can_cia402",
        }
    }
}

impl From<BackendKind> for &'static str {
    fn from(kind: BackendKind) -> Self {
        kind.as_str()
    }
}

impl TryFrom<String> for BackendKind {
    type Error = String;
    fn try_from(name: String) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|k| k.as_str() == name)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|k| k.as_str()).collect();
                format!(
                    "motor_io.backend: one of {}; got {name:?}",
                    names.join(", ")
                )
            })
    }
}

/// Real-time daemon settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaemonConfig {
    /// CPU core the control thread is pinned to.
    pub cpu: usize,
    /// SCHED_FIFO priority of the control thread (1..=99).
    pub priority: u8,
    /// Refuse or degrade when real-time rights are missing.
    pub rt_policy: RtPolicy,
    /// Feedback older than this many executed cycles faults the robot.
    pub feedback_timeout_cycles: u32,
    /// More than this many executed cycles in a row that woke one period or more late latch
    /// `DeadlineMiss`: the machine cannot keep the rate. One long stall is one late cycle (its
    /// skipped periods are counted in `deadline_misses`, never caught up).
    pub max_late_cycles_in_row: u32,
    /// A setpoint stream silent for this long (s) is stale: hold the last pose ...
    pub setpoint_hold_s: f64,
    /// ... then ramp the velocity to zero over this time (s) (a smooth stop).
    pub setpoint_stop_s: f64,
    /// Motor-io liveness: no feedback for this long (s) while its node is gone means it is dead.
    pub motor_io_dead_s: f64,
    /// Directory for `.hgrm` percentile files at shutdown (empty = none).
    pub hgrm_dir: String,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        Self {
            cpu: 1,
            priority: 80,
            rt_policy: RtPolicy::Require,
            feedback_timeout_cycles: 3,
            max_late_cycles_in_row: 10,
            setpoint_hold_s: 0.1,
            setpoint_stop_s: 0.5,
            motor_io_dead_s: 0.05,
            hgrm_dir: String::new(),
        }
    }
}

/// Longest `motor_io.sample_lead_us`, as a fraction of the period: the rest of the period is the
/// daemon's wake-up, compute and the command's way to the drives before the next sample.
pub const MAX_SAMPLE_LEAD_FRAC: f64 = 0.7;

/// Motor-I/O process settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotorIoConfig {
    /// Backend: `sim`, `serial`, `can` (the project's CANopen-style drives) or `can_cia402`
    /// (CiA 402 servo drives, docs/PROTOCOL.md §9).
    pub backend: BackendKind,
    /// CPU core of the motor-io thread.
    pub cpu: usize,
    /// SCHED_FIFO priority of the motor-io thread.
    pub priority: u8,
    /// Serial device (`serial` backend).
    pub serial_device: String,
    /// Serial baud rate.
    pub serial_baud: u32,
    /// CAN interface per leg (`can` backend): one bus per leg.
    pub can_ifaces: Vec<String>,
    /// CAN bitrate (bit/s), for the bus-load budget.
    pub can_bitrate_bps: u32,
    /// CANopen node ids of the three motors of each leg (right: 1–3, left: 4–6).
    pub node_ids: Vec<[u8; 3]>,
    /// `can_cia402` backend: the EDS/DCF file (CiA 306) of each drive, shaped as `node_ids`
    /// (one `[path, path, path]` per leg, absolute paths; `""`: no file for that drive). Every
    /// object the master writes, reads or maps is checked against a drive's file before the
    /// first frame to any drive (docs/PROTOCOL.md §9.10). Empty (the default): no check.
    pub eds_files: Vec<[String; 3]>,
    /// How long to wait for the feedback of one command inside the cycle (s).
    pub feedback_timeout_s: f64,
    /// A drive (or the emulator playing it) with no command for this long stops its motor and
    /// raises a command-timeout fault (ms). CANopen drives latch it until an NMT reset.
    pub drive_command_timeout_ms: u32,
    /// motor-io declares a CAN drive lost after no heartbeat for this long (ms; heartbeats come
    /// every 100 ms).
    pub heartbeat_timeout_ms: u32,
    /// How long before each daemon wake-up motor-io has the drives sampled (µs): the phase of
    /// the sample request on the shared aligned grid (docs/PROTOCOL.md §7), the feedback age the
    /// daemon computes on. Must cover the link's request → answer → publish time.
    pub sample_lead_us: u32,
    /// motor-io's own rate limit at the hardware edge: the magnitude of a motor's commanded
    /// voltage rises by at most this much per millisecond (V/ms; falling toward zero, and so
    /// braking, is never limited). Independent of the daemon; at most `plant.rated_voltage_v`.
    pub max_voltage_rise_v_per_ms: f64,
}

impl Default for MotorIoConfig {
    fn default() -> Self {
        Self {
            backend: BackendKind::Sim,
            cpu: 0,
            priority: 70,
            serial_device: "/dev/ttyUSB0".into(),
            serial_baud: 2_000_000,
            can_ifaces: vec!["can0".into(), "can1".into()],
            can_bitrate_bps: 1_000_000,
            node_ids: vec![[1, 2, 3], [4, 5, 6]],
            eds_files: Vec::new(),
            feedback_timeout_s: 0.0005,
            drive_command_timeout_ms: 5,
            heartbeat_timeout_ms: 250,
            sample_lead_us: 500,
            max_voltage_rise_v_per_ms: 6.0,
        }
    }
}

/// The exit code of every hiprehab process that refuses its configuration (a [`ConfigError`]:
/// not found, unreadable, not TOML, a value out of its bounds), as for bad arguments (clap's 2);
/// nothing was started.
pub const EXIT_CONFIG_INVALID: i32 = 2;

/// A configuration error: which key, what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// TOML syntax or type error (the message names the key and line).
    #[error("config {path}: {message}")]
    Parse { path: String, message: String },
    /// A value is out of range.
    #[error("config: {0}")]
    Invalid(String),
    /// The file's `version` is not the one this build reads.
    #[error("config {path}: version {found} — this build reads version {CONFIG_VERSION} (docs/CONFIG.md: what changed and how to update the file)")]
    Version { path: String, found: String },
    /// [`locate`] found no file.
    #[error("no configuration file found; looked at: {}. Give --config FILE or set HIPREHAB_CONFIG", tried.join("; "))]
    NotFound { tried: Vec<String> },
}

fn check_range(key: &str, r: [f64; 2]) -> Result<(), ConfigError> {
    if !(r[0].is_finite() && r[1].is_finite()) || r[0] >= r[1] {
        return Err(ConfigError::Invalid(format!(
            "{key}: need finite [min, max] with min < max, got {r:?}"
        )));
    }
    Ok(())
}

fn check_positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if !v.is_finite() || v <= 0.0 {
        return Err(ConfigError::Invalid(format!(
            "{key}: must be a finite number > 0, got {v}"
        )));
    }
    Ok(())
}

/// Physical bounds of the numeric keys that the sections' own checks bound from below only:
/// `(key, value, min, max, why)`, inclusive. A value outside is a configuration no hip
/// rehabilitation robot of this kind has (a watchdog that no longer watches, a voltage above the
/// 60 V DC of a safety extra-low voltage, a rate no hip exercise needs): refused at start with
/// the key named, before any process moves a motor. Keys not listed are bounded where they are
/// checked: `robot.period_s`, `daemon.priority`, `motor_io.priority`, `node_ids`,
/// `feedback_timeout_s`, `sample_lead_us` and `max_voltage_rise_v_per_ms` in
/// [`Config::validate`], `plant.gear_efficiency` and `substep_s` in plant.rs, `thermal.*` in
/// thermal.rs, `gravity.*` in gravity.rs.
fn physical_bounds(c: &Config) -> Vec<(&'static str, f64, f64, f64, &'static str)> {
    let (g, k, p, l, d, m) = (
        &c.geometry,
        &c.controller,
        &c.plant,
        &c.limits,
        &c.daemon,
        &c.motor_io,
    );
    let period_s = c.robot.period_s;
    const MECH: &str = "m: a hip mechanism fits within a metre";
    const SELV: &str = "V: the 60 V DC limit of a safety extra-low voltage";
    const DRIVE_A: &str = "A: a drive of this robot's size";
    vec![
        ("geometry.a_m", g.a_m, 0.0, 1.0, MECH),
        ("geometry.b_m", g.b_m, 0.0, 1.0, MECH),
        ("geometry.c_m", g.c_m, -1.0, 1.0, MECH),
        ("geometry.h_m", g.h_m, -1.0, 1.0, MECH),
        ("geometry.r_m", g.r_m, 0.0, 1.0, MECH),
        ("geometry.l_m", g.l_m, 0.0, 1.0, MECH),
        (
            "geometry.hip_centre_m[0]",
            g.hip_centre_m[0],
            -1.0,
            1.0,
            MECH,
        ),
        (
            "geometry.hip_centre_m[1]",
            g.hip_centre_m[1],
            -1.0,
            1.0,
            MECH,
        ),
        (
            "geometry.hip_centre_m[2]",
            g.hip_centre_m[2],
            -1.0,
            1.0,
            MECH,
        ),
        (
            "geometry.prismatic_min_m",
            g.prismatic_min_m,
            0.0,
            1.0,
            MECH,
        ),
        (
            "geometry.prismatic_max_m",
            g.prismatic_max_m,
            0.0,
            1.0,
            MECH,
        ),
        (
            "geometry.min_axis_distance_m",
            g.min_axis_distance_m,
            0.0,
            1.0,
            MECH,
        ),
        (
            "controller.kp0_v_per_rad",
            k.kp0_v_per_rad,
            0.0,
            1e5,
            "V/rad: 1e5 V/rad saturates a 24 V drive at 0.014° of error",
        ),
        (
            "controller.kp_min_v_per_rad",
            k.kp_min_v_per_rad,
            0.0,
            1e5,
            "V/rad: as controller.kp0_v_per_rad",
        ),
        (
            "controller.kp_max_v_per_rad",
            k.kp_max_v_per_rad,
            0.0,
            1e5,
            "V/rad: as controller.kp0_v_per_rad",
        ),
        (
            "controller.kkp_v_per_rad",
            k.kkp_v_per_rad,
            0.0,
            1e5,
            "V/rad per fuzzy unit: as controller.kp0_v_per_rad",
        ),
        (
            "controller.kd0_v_per_rad_s",
            k.kd0_v_per_rad_s,
            0.0,
            1e4,
            "V/(rad/s): 1e4 saturates a 24 V drive at 0.14°/s of error rate",
        ),
        (
            "controller.kd_min_v_per_rad_s",
            k.kd_min_v_per_rad_s,
            0.0,
            1e4,
            "V/(rad/s): as controller.kd0_v_per_rad_s",
        ),
        (
            "controller.kd_max_v_per_rad_s",
            k.kd_max_v_per_rad_s,
            0.0,
            1e4,
            "V/(rad/s): as controller.kd0_v_per_rad_s",
        ),
        (
            "controller.kkd_v_s_per_rad",
            k.kkd_v_s_per_rad,
            0.0,
            1e4,
            "V·s/rad per fuzzy unit: as controller.kd0_v_per_rad_s",
        ),
        (
            "controller.ke_per_deg",
            k.ke_per_deg,
            0.0,
            1e3,
            "1/deg: the fuzzy universe ±3 spans at least ±0.003°",
        ),
        (
            "controller.kec_per_deg_s",
            k.kec_per_deg_s,
            0.0,
            1e3,
            "1/(deg/s): the fuzzy universe ±3 spans at least ±0.003°/s",
        ),
        (
            "controller.derivative_cutoff_hz",
            k.derivative_cutoff_hz,
            0.0,
            1e5,
            "Hz: beyond any sampling rate (≥ Nyquist is unfiltered)",
        ),
        (
            "controller.velocity_observer_hz",
            k.velocity_observer_hz,
            0.0,
            0.5 / period_s,
            "Hz: at most the Nyquist frequency of robot.period_s",
        ),
        (
            "controller.feedforward_acc_cutoff_hz",
            k.feedforward_acc_cutoff_hz,
            0.0,
            0.5 / period_s,
            "Hz: at most the Nyquist frequency of robot.period_s",
        ),
        (
            "controller.feedforward_lead_s",
            k.feedforward_lead_s,
            0.0,
            10.0 * period_s,
            "s: at most ten control periods",
        ),
        (
            "controller.velocity_ff_v_per_rad_s",
            k.velocity_ff_v_per_rad_s,
            0.0,
            100.0,
            "V/(rad/s): far above a motor's back-EMF through its gear",
        ),
        ("controller.u_max_v", k.u_max_v, 0.0, 60.0, SELV),
        ("plant.rated_voltage_v", p.rated_voltage_v, 0.0, 60.0, SELV),
        (
            "plant.rated_current_a",
            p.rated_current_a,
            0.0,
            50.0,
            DRIVE_A,
        ),
        (
            "plant.current_limit_a",
            p.current_limit_a,
            0.0,
            50.0,
            DRIVE_A,
        ),
        ("plant.load_current_a", p.load_current_a, 0.0, 50.0, DRIVE_A),
        (
            "plant.resistance_ohm",
            p.resistance_ohm,
            0.0,
            1e3,
            "Ω: a motor winding",
        ),
        (
            "plant.inductance_h",
            p.inductance_h,
            0.0,
            1.0,
            "H: a motor winding",
        ),
        (
            "plant.ce_v_per_rpm",
            p.ce_v_per_rpm,
            0.0,
            1.0,
            "V/rpm: a small DC motor",
        ),
        (
            "plant.rotor_inertia_kg_m2",
            p.rotor_inertia_kg_m2,
            0.0,
            1e-2,
            "kg·m²: a small DC motor's rotor",
        ),
        (
            "plant.joint_inertia_kg_m2",
            p.joint_inertia_kg_m2,
            0.0,
            10.0,
            "kg·m²: a whole leg about the hip is below 2 kg·m²",
        ),
        ("plant.gear_ratio", p.gear_ratio, 0.0, 1e4, "a gearbox"),
        (
            "plant.viscous_nm_s_per_rad",
            p.viscous_nm_s_per_rad,
            0.0,
            1.0,
            "N·m·s/rad at a small motor's shaft",
        ),
        (
            "plant.disturbance_torque_nm",
            p.disturbance_torque_nm,
            -10.0,
            10.0,
            "N·m at a small motor's shaft",
        ),
        (
            "plant.encoder_cpr",
            f64::from(p.encoder_cpr),
            1.0,
            f64::from(1u32 << 24),
            "lines per revolution",
        ),
        (
            "limits.max_rate_deg_s",
            l.max_rate_deg_s,
            0.0,
            500.0,
            "°/s: above any hip exercise",
        ),
        (
            "limits.max_accel_deg_s2",
            l.max_accel_deg_s2,
            0.0,
            10_000.0,
            "°/s²: four times the shipped limit",
        ),
        (
            "limits.max_tracking_error_deg",
            l.max_tracking_error_deg,
            0.0,
            20.0,
            "°: a larger error is no longer tracking",
        ),
        (
            "limits.pose_margin_deg",
            l.pose_margin_deg,
            0.0,
            10.0,
            "°: that far past the range of motion is an injury",
        ),
        (
            "limits.setpoint_jump_deg",
            l.setpoint_jump_deg,
            0.0,
            10.0,
            "°: a step, not a stream",
        ),
        ("limits.max_current_a", l.max_current_a, 0.0, 50.0, DRIVE_A),
        (
            "limits.max_condition",
            l.max_condition,
            1.0,
            1e6,
            "a Jacobian that badly conditioned is singular",
        ),
        ("limits.supply_v", l.supply_v[1], 0.0, 60.0, SELV),
        (
            "daemon.feedback_timeout_cycles",
            f64::from(d.feedback_timeout_cycles),
            1.0,
            (0.5 / period_s).round(),
            "cycles: a dead motor-io faults within 0.5 s",
        ),
        (
            "daemon.max_late_cycles_in_row",
            f64::from(d.max_late_cycles_in_row),
            1.0,
            (1.0 / period_s).round(),
            "cycles: at most 1 s of control periods",
        ),
        (
            "daemon.setpoint_hold_s",
            d.setpoint_hold_s,
            0.0,
            1.0,
            "s: a lost planner is noticed within 1 s",
        ),
        (
            "daemon.setpoint_stop_s",
            d.setpoint_stop_s,
            0.0,
            5.0,
            "s: a lost planner's motion stops within 5 s",
        ),
        (
            "daemon.motor_io_dead_s",
            d.motor_io_dead_s,
            0.0,
            1.0,
            "s: a dead motor-io is noticed within 1 s",
        ),
        (
            "daemon.cpu",
            d.cpu as f64,
            0.0,
            1023.0,
            "a CPU index (CPU_SETSIZE)",
        ),
        (
            "motor_io.cpu",
            m.cpu as f64,
            0.0,
            1023.0,
            "a CPU index (CPU_SETSIZE)",
        ),
        (
            "motor_io.drive_command_timeout_ms",
            f64::from(m.drive_command_timeout_ms),
            0.0,
            1000.0,
            "ms: a drive without commands stops within 1 s",
        ),
        (
            "motor_io.heartbeat_timeout_ms",
            f64::from(m.heartbeat_timeout_ms),
            0.0,
            5000.0,
            "ms: a lost CAN drive is noticed within 5 s",
        ),
        (
            "motor_io.serial_baud",
            f64::from(m.serial_baud),
            1.0,
            12e6,
            "baud: a USB serial link",
        ),
        (
            "motor_io.can_bitrate_bps",
            f64::from(m.can_bitrate_bps),
            1.0,
            1e6,
            "bit/s: classical CAN",
        ),
        (
            "logger.idle_rate_hz",
            c.logger.idle_rate_hz,
            0.0,
            1.0 / period_s,
            "Hz: at most the control rate",
        ),
        (
            "logger.session_end_s",
            c.logger.session_end_s,
            0.0,
            3600.0,
            "s: a pause of an hour ends a session",
        ),
        (
            "logger.idle_recording_s",
            c.logger.idle_recording_s,
            60.0,
            86_400.0,
            "s: a minute to a day per idle recording",
        ),
        (
            "logger.part_max_mb",
            c.logger.part_max_mb,
            1.0,
            4096.0,
            "MB: a part a viewer opens (≤ 4 GB)",
        ),
        (
            "logger.max_total_gb",
            c.logger.max_total_gb,
            0.01,
            100_000.0,
            "GB: 10 MB to 100 TB of recordings",
        ),
        (
            "logger.max_age_days",
            c.logger.max_age_days,
            1.0 / 24.0,
            36_500.0,
            "days: an hour to a century",
        ),
        (
            "logger.retry_s",
            c.logger.retry_s,
            0.1,
            60.0,
            "s: a freed disk is noticed within a minute",
        ),
    ]
}

/// Points per axis of the grid over the range of motion on which [`Config::validate`] checks
/// the kinematics (edges included).
pub const ROM_GRID_POINTS: usize = 7;

impl Config {
    /// Parse TOML text and validate it. `origin` names the source in error messages.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let parse = |e: toml::de::Error| ConfigError::Parse {
            path: origin.to_string(),
            message: e.to_string(),
        };
        // The version first: a file of another schema is refused as such, not by the first key
        // this build does not know.
        let table: toml::Table = toml::from_str(text).map_err(parse)?;
        match table.get("version") {
            None => {}
            Some(toml::Value::Integer(v)) if *v == i64::from(CONFIG_VERSION) => {}
            Some(v) => {
                return Err(ConfigError::Version {
                    path: origin.to_string(),
                    found: v.to_string(),
                })
            }
        }
        let cfg: Config = toml::from_str(text).map_err(parse)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// [`locate`] the file (`flag` = `--config`), then [`Config::load`] it.
    pub fn find_and_load(flag: Option<&Path>) -> Result<(Self, ConfigLocation), ConfigError> {
        let loc = locate(flag)?;
        Ok((Self::load(&loc.path)?, loc))
    }

    /// Read, parse and validate a file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Number of motors driven (3 per leg).
    pub fn motor_count(&self) -> usize {
        3 * self.robot.legs.len()
    }

    /// Check every value; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.robot;
        if r.legs.is_empty() || r.legs.len() > 2 {
            return Err(ConfigError::Invalid(format!(
                "robot.legs: need one or two legs, got {}",
                r.legs.len()
            )));
        }
        if r.legs.len() == 2 && r.legs[0] == r.legs[1] {
            return Err(ConfigError::Invalid(
                "robot.legs: the same leg is listed twice".into(),
            ));
        }
        check_positive("robot.period_s", r.period_s)?;
        if r.period_s > 0.1 {
            return Err(ConfigError::Invalid(format!(
                "robot.period_s: {} s is not a control period (max 0.1 s)",
                r.period_s
            )));
        }
        // First, so that the error names the key (a length of 3 m would otherwise fail as an
        // unreachable initial pose). The comparison also refuses NaN.
        for (key, v, lo, hi, why) in physical_bounds(self) {
            if !(v >= lo && v <= hi) {
                return Err(ConfigError::Invalid(format!(
                    "{key}: {v} outside [{lo}, {hi}] ({why})"
                )));
            }
        }
        self.geometry
            .validate()
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        self.controller
            .validate()
            .map_err(|e| ConfigError::Invalid(format!("controller: {e}")))?;
        self.plant
            .validate()
            .map_err(|e| ConfigError::Invalid(format!("plant: {e}")))?;
        self.thermal.validate().map_err(ConfigError::Invalid)?;
        self.gravity.validate().map_err(ConfigError::Invalid)?;
        // Both finite and positive: the plant is validated above.
        if self.plant.current_limit_a < self.plant.rated_current_a {
            return Err(ConfigError::Invalid(format!(
                "plant.current_limit_a: the drive's peak ({} A) must be at least the rated current \
                 plant.rated_current_a ({} A): the thermal derating runs from the one to the other",
                self.plant.current_limit_a, self.plant.rated_current_a
            )));
        }
        let l = &self.limits;
        check_range("limits.alpha_deg", l.alpha_deg)?;
        check_range("limits.beta_deg", l.beta_deg)?;
        check_range("limits.gamma_deg", l.gamma_deg)?;
        check_range("limits.joint_deg", l.joint_deg)?;
        for (k, v) in [
            ("limits.alpha_deg", l.alpha_deg),
            ("limits.beta_deg", l.beta_deg),
            ("limits.gamma_deg", l.gamma_deg),
        ] {
            if v[0] < -90.0 || v[1] > 90.0 {
                return Err(ConfigError::Invalid(format!(
                    "{k}: range of motion beyond ±90° ({v:?}) is not a hip motion"
                )));
            }
        }
        check_positive("limits.max_rate_deg_s", l.max_rate_deg_s)?;
        check_positive("limits.max_accel_deg_s2", l.max_accel_deg_s2)?;
        check_positive("limits.max_tracking_error_deg", l.max_tracking_error_deg)?;
        check_positive("limits.pose_margin_deg", l.pose_margin_deg)?;
        check_positive("limits.setpoint_jump_deg", l.setpoint_jump_deg)?;
        check_positive("limits.max_current_a", l.max_current_a)?;
        check_range("limits.supply_v", l.supply_v)?;
        if !l.max_condition.is_finite() || l.max_condition < 1.0 {
            return Err(ConfigError::Invalid(format!(
                "limits.max_condition: must be ≥ 1, got {}",
                l.max_condition
            )));
        }
        let d = &self.daemon;
        if d.priority == 0 || d.priority > 99 {
            return Err(ConfigError::Invalid(format!(
                "daemon.priority: SCHED_FIFO priority must be 1..=99, got {}",
                d.priority
            )));
        }
        if d.feedback_timeout_cycles == 0 {
            return Err(ConfigError::Invalid(
                "daemon.feedback_timeout_cycles: must be ≥ 1".into(),
            ));
        }
        if d.max_late_cycles_in_row == 0 {
            return Err(ConfigError::Invalid(
                "daemon.max_late_cycles_in_row: must be ≥ 1".into(),
            ));
        }
        check_positive("daemon.setpoint_hold_s", d.setpoint_hold_s)?;
        check_positive("daemon.setpoint_stop_s", d.setpoint_stop_s)?;
        check_positive("daemon.motor_io_dead_s", d.motor_io_dead_s)?;
        let m = &self.motor_io;
        if m.priority == 0 || m.priority > 99 {
            return Err(ConfigError::Invalid(format!(
                "motor_io.priority: must be 1..=99, got {}",
                m.priority
            )));
        }
        check_positive("motor_io.feedback_timeout_s", m.feedback_timeout_s)?;
        if m.feedback_timeout_s >= r.period_s {
            return Err(ConfigError::Invalid(format!(
                "motor_io.feedback_timeout_s: {} s must be shorter than the period {} s",
                m.feedback_timeout_s, r.period_s
            )));
        }
        let min_cmd_ms = (2.0 * r.period_s * 1000.0).ceil() as u32;
        if m.drive_command_timeout_ms < min_cmd_ms {
            return Err(ConfigError::Invalid(format!(
                "motor_io.drive_command_timeout_ms: {} ms must be at least two control periods ({min_cmd_ms} ms)",
                m.drive_command_timeout_ms
            )));
        }
        if m.heartbeat_timeout_ms <= 100 {
            return Err(ConfigError::Invalid(format!(
                "motor_io.heartbeat_timeout_ms: {} ms must exceed the 100 ms heartbeat period",
                m.heartbeat_timeout_ms
            )));
        }
        if m.node_ids.len() < r.legs.len() {
            return Err(ConfigError::Invalid(format!(
                "motor_io.node_ids: need one [id, id, id] per leg ({} legs)",
                r.legs.len()
            )));
        }
        let mut seen = [false; 128];
        for ids in &m.node_ids {
            for &id in ids {
                if id == 0 || id > 127 {
                    return Err(ConfigError::Invalid(format!(
                        "motor_io.node_ids: CANopen node id must be 1..=127, got {id}"
                    )));
                }
                if seen[id as usize] {
                    return Err(ConfigError::Invalid(format!(
                        "motor_io.node_ids: node id {id} used twice"
                    )));
                }
                seen[id as usize] = true;
            }
        }
        if !m.eds_files.is_empty() && m.eds_files.len() < r.legs.len() {
            return Err(ConfigError::Invalid(format!(
                "motor_io.eds_files: one [path, path, path] per leg, as motor_io.node_ids ({} legs, {} given)",
                r.legs.len(),
                m.eds_files.len()
            )));
        }
        for path in m.eds_files.iter().flatten().filter(|p| !p.is_empty()) {
            if !Path::new(path).is_absolute() {
                return Err(ConfigError::Invalid(format!(
                    "motor_io.eds_files: {path:?} must be an absolute path (\"\" for no file)"
                )));
            }
        }
        let period_us = r.period_s * 1e6;
        if m.sample_lead_us == 0 || f64::from(m.sample_lead_us) > period_us * MAX_SAMPLE_LEAD_FRAC {
            return Err(ConfigError::Invalid(format!(
                "motor_io.sample_lead_us: {} µs must be > 0 and at most {:.0} % of the period \
                 ({} µs): the rest is the daemon's wake-up, compute and the command's way to the \
                 drives before the next sample",
                m.sample_lead_us,
                MAX_SAMPLE_LEAD_FRAC * 100.0,
                period_us * MAX_SAMPLE_LEAD_FRAC
            )));
        }
        if m.serial_baud == 0 || m.can_bitrate_bps == 0 {
            return Err(ConfigError::Invalid(
                "motor_io.serial_baud / can_bitrate_bps: must be > 0".into(),
            ));
        }
        if !(m.max_voltage_rise_v_per_ms > 0.0
            && m.max_voltage_rise_v_per_ms <= self.plant.rated_voltage_v)
        {
            return Err(ConfigError::Invalid(format!(
                "motor_io.max_voltage_rise_v_per_ms: {} V/ms must be > 0 and at most plant.rated_voltage_v ({} V)",
                m.max_voltage_rise_v_per_ms, self.plant.rated_voltage_v
            )));
        }
        self.check_kinematics_over_the_range_of_motion()
    }

    /// The neutral pose (α = β = γ = 0, every joint at 0 by definition) lies in the joint range,
    /// and every pose of a [`ROM_GRID_POINTS`]³ grid over the range of motion, edges included, is
    /// fit for every configured leg: inverse kinematics succeeds, every joint is in
    /// `limits.joint_deg`, and the Jacobian condition is at most `limits.max_condition` — what
    /// the daemon would otherwise find only at run time (IkFailure, JointLimit, Singularity).
    fn check_kinematics_over_the_range_of_motion(&self) -> Result<(), ConfigError> {
        let l = &self.limits;
        if !(l.joint_deg[0] <= 0.0 && l.joint_deg[1] >= 0.0) {
            return Err(ConfigError::Invalid(format!(
                "limits.joint_deg: {:?} excludes the neutral pose (every joint at 0°)",
                l.joint_deg
            )));
        }
        let ranges = [l.alpha_deg, l.beta_deg, l.gamma_deg];
        let at =
            |r: [f64; 2], i: usize| r[0] + (r[1] - r[0]) * i as f64 / (ROM_GRID_POINTS - 1) as f64;
        for &leg in &self.robot.legs {
            let mech = Mechanism::new(&self.geometry, leg);
            for i in 0..ROM_GRID_POINTS {
                for j in 0..ROM_GRID_POINTS {
                    for k in 0..ROM_GRID_POINTS {
                        let deg = [at(ranges[0], i), at(ranges[1], j), at(ranges[2], k)];
                        let pose = Pose::from_deg(deg[0], deg[1], deg[2]);
                        let fail = |what: String| {
                            ConfigError::Invalid(format!(
                                "limits.alpha_deg/beta_deg/gamma_deg: the {leg:?} leg's pose (α, β, γ) = \
                                 ({:.1}°, {:.1}°, {:.1}°) in the range of motion {what} (with [geometry])",
                                deg[0], deg[1], deg[2]
                            ))
                        };
                        let ik = mech
                            .ik(&pose)
                            .map_err(|e| fail(format!("is not reachable: {e}")))?;
                        for (n, th) in ik.theta_rad.iter().enumerate() {
                            let th_deg = th.to_degrees();
                            if !(th_deg >= l.joint_deg[0] && th_deg <= l.joint_deg[1]) {
                                return Err(fail(format!(
                                    "needs motor {} at {th_deg:.1}°, outside limits.joint_deg {:?}",
                                    n + 1,
                                    l.joint_deg
                                )));
                            }
                        }
                        let cond = mech.condition_at(&pose, &ik.theta_rad);
                        if !(cond <= l.max_condition) {
                            return Err(fail(format!(
                                "has a Jacobian condition of {cond:.1}, above limits.max_condition ({})",
                                l.max_condition
                            )));
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_is_valid_and_equals_the_defaults_where_documented() {
        let text = include_str!("../../../config/hiprehab.toml");
        let cfg = Config::from_toml_str(text, "config/hiprehab.toml").unwrap();
        assert_eq!(cfg.geometry, GeometryConfig::default());
        assert_eq!(cfg.controller, ControllerConfig::default());
        assert_eq!(cfg.thermal, ThermalConfig::default());
        assert_eq!(cfg.gravity, GravityConfig::default());
        assert_eq!(cfg.robot.legs, vec![Leg::Right]);
    }

    /// The VM harness's config (widened watchdogs for an emulated CPU) stays within the bounds.
    #[test]
    fn vm_stack_config_is_valid() {
        let text = include_str!("../../../tests/vm/stack-config/hiprehab.toml");
        Config::from_toml_str(text, "tests/vm/stack-config/hiprehab.toml").unwrap();
    }

    /// The version is checked before anything else: a missing key is version 1, another value
    /// is refused with the version this build reads, even when the file has keys this build
    /// does not know (a newer schema).
    #[test]
    fn the_version_is_checked_first() {
        assert_eq!(
            Config::from_toml_str("", "t").unwrap().version,
            CONFIG_VERSION
        );
        assert_eq!(
            Config::from_toml_str("version = 1\n", "t").unwrap(),
            Config::default()
        );
        for text in [
            "version = 2\n",
            "version = 0\n",
            "version = \"1\"\n",
            "version = 2\n[logger]\nnew_key = 1\n",
        ] {
            let e = Config::from_toml_str(text, "f.toml").unwrap_err();
            assert!(matches!(e, ConfigError::Version { .. }), "{text:?} → {e}");
            let m = e.to_string();
            assert!(
                m.contains("f.toml") && m.contains(&format!("reads version {CONFIG_VERSION}")),
                "{m}"
            );
        }
        // the shipped files carry the key
        for text in [
            include_str!("../../../config/hiprehab.toml"),
            include_str!("../../../tests/vm/stack-config/hiprehab.toml"),
        ] {
            assert!(
                text.lines()
                    .any(|l| l.trim_start().starts_with("version = 1")),
                "no `version = 1` line"
            );
        }
    }

    #[test]
    fn logger_keys_are_bounded() {
        for (text, key) in [
            ("[logger]\nidle_rate_hz = -1.0\n", "logger.idle_rate_hz"),
            ("[logger]\nidle_rate_hz = 1001.0\n", "logger.idle_rate_hz"),
            ("[logger]\nmax_total_gb = 0.0\n", "logger.max_total_gb"),
            ("[logger]\nmax_age_days = 0.0\n", "logger.max_age_days"),
            ("[logger]\npart_max_mb = 0.5\n", "logger.part_max_mb"),
            ("[logger]\nretry_s = nan\n", "logger.retry_s"),
            (
                "[logger]\nidle_recording_s = 10.0\n",
                "logger.idle_recording_s",
            ),
            ("[logger]\nrecord = \"sometimes\"\n", "record"),
        ] {
            let e = Config::from_toml_str(text, "t").unwrap_err().to_string();
            assert!(e.contains(key), "{text:?} → {e}");
        }
        let c = Config::from_toml_str(
            "[logger]\nrecord = \"continuous\"\nidle_rate_hz = 0.0\n",
            "t",
        )
        .unwrap();
        assert_eq!(
            (c.logger.record, c.logger.idle_rate_hz),
            (RecordMode::Continuous, 0.0)
        );
    }

    /// The search order of every binary: --config, $HIPREHAB_CONFIG, the checkout of the
    /// executable, /etc/hiprehab/hiprehab.toml; nothing found names every place looked at.
    #[test]
    fn the_config_search_order() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("checkout");
        std::fs::create_dir_all(root.join("config")).unwrap();
        std::fs::create_dir_all(root.join("target/debug/deps")).unwrap();
        std::fs::write(root.join("Cargo.toml"), "[workspace]\n").unwrap();
        std::fs::write(root.join(CHECKOUT_CONFIG), "").unwrap();
        let system = tmp.path().join("etc/hiprehab.toml");
        std::fs::create_dir_all(system.parent().unwrap()).unwrap();
        std::fs::write(&system, "").unwrap();
        let in_checkout = root.join("target/debug/deps/hiprehabd-0123");
        let installed = tmp.path().join("usr/bin/hiprehabd");
        let flag = Path::new("/x/flag.toml");
        let env = || Some(OsString::from("/x/env.toml"));
        let at = |f, e, x: &Path| locate_with(f, e, Some(x), &system).unwrap();
        assert_eq!(
            at(Some(flag), env(), &in_checkout),
            ConfigLocation {
                path: flag.into(),
                source: ConfigSource::Flag
            }
        );
        assert_eq!(
            at(None, env(), &in_checkout),
            ConfigLocation {
                path: "/x/env.toml".into(),
                source: ConfigSource::Env
            }
        );
        assert_eq!(
            at(None, Some(OsString::new()), &in_checkout).source,
            ConfigSource::Checkout
        );
        assert_eq!(
            at(None, None, &in_checkout),
            ConfigLocation {
                path: root.join(CHECKOUT_CONFIG),
                source: ConfigSource::Checkout
            }
        );
        assert_eq!(
            at(None, None, &root.join("target/release/hiprehab")).source,
            ConfigSource::Checkout
        );
        assert_eq!(
            at(None, None, &installed),
            ConfigLocation {
                path: system.clone(),
                source: ConfigSource::System
            }
        );
        // a `target/` that is not a checkout's (no Cargo.toml beside it) is not one
        std::fs::remove_file(root.join("Cargo.toml")).unwrap();
        assert_eq!(at(None, None, &in_checkout).source, ConfigSource::System);
        std::fs::remove_file(&system).unwrap();
        let e = locate_with(None, None, Some(&installed), &system)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("HIPREHAB_CONFIG")
                && e.contains(&system.display().to_string())
                && e.contains("--config"),
            "{e}"
        );
        // this test binary itself runs from the repository's target/
        let here = locate_with(
            None,
            None,
            std::env::current_exe().ok().as_deref(),
            Path::new("/nonexistent"),
        )
        .unwrap();
        assert_eq!(here.source, ConfigSource::Checkout);
        Config::load(&here.path).unwrap();
    }

    #[test]
    fn empty_file_is_the_defaults() {
        let cfg = Config::from_toml_str("", "empty").unwrap();
        assert_eq!(cfg, Config::default());
    }

    #[test]
    fn unknown_key_is_named() {
        let e = Config::from_toml_str("[geometry]\nfoo_m = 1.0\n", "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("foo_m"), "{e}");
    }

    /// Issue 11, finding 9: a watchdog of 2³²−1 cycles, 1000 V, 10⁹ A and 10⁹ °/s were accepted.
    /// Every key of the bounds table, set above its bound, is refused with the key named.
    #[test]
    fn every_numeric_key_has_a_physical_upper_bound_named_in_the_error() {
        for (text, key) in [
            (
                "[daemon]\nfeedback_timeout_cycles = 4294967295\n",
                "daemon.feedback_timeout_cycles",
            ),
            ("[limits]\nsupply_v = [12.0, 1000.0]\n", "limits.supply_v"),
            ("[controller]\nu_max_v = 1000.0\n", "controller.u_max_v"),
            ("[limits]\nmax_current_a = 1e9\n", "limits.max_current_a"),
            ("[limits]\nmax_rate_deg_s = 1e9\n", "limits.max_rate_deg_s"),
            (
                "[daemon]\nmotor_io_dead_s = 1e9\n",
                "daemon.motor_io_dead_s",
            ),
        ] {
            let e = Config::from_toml_str(text, "t").unwrap_err().to_string();
            assert!(e.contains(key) && e.contains("outside"), "{text:?} → {e}");
        }
        let integer = [
            "plant.encoder_cpr",
            "daemon.feedback_timeout_cycles",
            "daemon.max_late_cycles_in_row",
            "daemon.cpu",
            "motor_io.cpu",
            "motor_io.drive_command_timeout_ms",
            "motor_io.heartbeat_timeout_ms",
            "motor_io.serial_baud",
            "motor_io.can_bitrate_bps",
        ];
        let table = physical_bounds(&Config::default());
        assert!(table.len() >= 55);
        for (key, _, _, hi, _) in table {
            let (section, field) = key.split_once('.').unwrap();
            let over = hi.abs() * 2.0 + 1.0;
            let value = if integer.contains(&key) {
                format!("{}", over.min(f64::from(u32::MAX)) as u64)
            } else {
                format!("{over:e}")
            };
            let line = match field {
                "supply_v" => format!("supply_v = [12.0, {value}]"),
                f if f.starts_with("hip_centre_m[") => {
                    let i: usize = f[13..14].parse().unwrap();
                    let mut v = ["0.0", "-0.12", "0.0"].map(String::from);
                    v[i] = value.clone();
                    format!("hip_centre_m = [{}]", v.join(", "))
                }
                f => format!("{f} = {value}"),
            };
            let text = format!("[{section}]\n{line}\n");
            let e = Config::from_toml_str(&text, "t").unwrap_err().to_string();
            assert!(e.contains(key.split('[').next().unwrap()), "{text:?} → {e}");
        }
    }

    /// Issue 11, finding 9: a joint range that excludes the neutral pose, and a geometry whose
    /// IK fails inside the range of motion, were accepted and failed only at run time.
    #[test]
    fn the_kinematics_are_checked_over_the_whole_range_of_motion() {
        let e = Config::from_toml_str("[limits]\njoint_deg = [5.0, 60.0]\n", "t")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("limits.joint_deg") && e.contains("neutral"),
            "{e}"
        );
        // A joint range the range of motion needs more of.
        let e = Config::from_toml_str("[limits]\njoint_deg = [-20.0, 20.0]\n", "t")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("limits.alpha_deg/beta_deg/gamma_deg")
                && e.contains("limits.joint_deg")
                && e.contains("motor"),
            "{e}"
        );
        // A prismatic stroke that only just holds the neutral pose: IK fails inside the range.
        let g = GeometryConfig::default();
        let neutral = Mechanism::new(&g, Leg::Right)
            .ik(&Pose::ZERO)
            .unwrap()
            .prismatic_m;
        let longest = neutral.iter().copied().fold(0.0, f64::max);
        let text = format!("[geometry]\nprismatic_max_m = {}\n", longest + 1e-3);
        let e = Config::from_toml_str(&text, "t").unwrap_err().to_string();
        assert!(e.contains("not reachable") && e.contains("Right"), "{e}");
        // The left leg is checked too (its own IK, the mirror image).
        let text = format!(
            "[robot]\nlegs = [\"left\"]\n[geometry]\nprismatic_max_m = {}\n",
            longest + 1e-3
        );
        let e = Config::from_toml_str(&text, "t").unwrap_err().to_string();
        assert!(e.contains("not reachable") && e.contains("Left"), "{e}");
        // A condition bound the range of motion exceeds.
        let e = Config::from_toml_str("[limits]\nmax_condition = 1.0\n", "t")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("limits.max_condition") && e.contains("condition of"),
            "{e}"
        );
        // Both legs of the shipped range pass.
        Config::from_toml_str("[robot]\nlegs = [\"right\", \"left\"]\n", "t").unwrap();
    }

    /// `motor_io.eds_files`: none by default; per drive an absolute path or `""`.
    #[test]
    fn eds_files_are_shaped_as_node_ids() {
        assert!(Config::default().motor_io.eds_files.is_empty());
        let c = Config::from_toml_str(
            "[motor_io]\neds_files = [[\"/etc/hiprehab/a.eds\", \"\", \"/etc/hiprehab/b.dcf\"]]\n",
            "t",
        )
        .unwrap();
        assert_eq!(c.motor_io.eds_files[0][2], "/etc/hiprehab/b.dcf");
    }

    #[test]
    fn bad_values_name_the_key() {
        for (text, key) in [
            ("[robot]\nperiod_s = -1.0\n", "robot.period_s"),
            ("[robot]\nlegs = []\n", "robot.legs"),
            ("[limits]\nalpha_deg = [10.0, -10.0]\n", "limits.alpha_deg"),
            ("[daemon]\npriority = 0\n", "daemon.priority"),
            ("[geometry]\nr_m = -0.09\n", "geometry.r_m"),
            ("[motor_io]\nbackend = \"usb\"\n", "motor_io.backend"),
            ("[motor_io]\nnode_ids = [[1, 2, 2]]\n", "motor_io.node_ids"),
            ("[motor_io]\neds_files = [[\"drive.eds\", \"\", \"\"]]\n", "motor_io.eds_files"),
            ("[robot]\nlegs = [\"right\", \"left\"]\n[motor_io]\neds_files = [[\"/a.eds\", \"/a.eds\", \"/a.eds\"]]\n", "motor_io.eds_files"),
            ("[motor_io]\neds_files = [[\"/a.eds\", \"/a.eds\"]]\n", "eds_files"),
            ("[thermal]\nwinding_time_constant_s = 0.0\n", "thermal.winding_time_constant_s"),
            ("[gravity]\nleg_support = 1.5\n", "gravity.leg_support"),
            ("[gravity]\nleg_mass_kg = nan\n", "gravity.leg_mass_kg"),
            ("[thermal]\ni2t_derate_frac = 0.6\n", "thermal.i2t_warn_frac"),
            ("[plant]\ncurrent_limit_a = 2.0\n", "plant.current_limit_a"),
            ("[motor_io]\nsample_lead_us = 0\n", "motor_io.sample_lead_us"),
            ("[motor_io]\nsample_lead_us = 701\n", "motor_io.sample_lead_us"),
            ("[motor_io]\nmax_voltage_rise_v_per_ms = 0.0\n", "motor_io.max_voltage_rise_v_per_ms"),
            ("[motor_io]\nmax_voltage_rise_v_per_ms = 25.0\n", "motor_io.max_voltage_rise_v_per_ms"),
        ] {
            let e = Config::from_toml_str(text, "t").unwrap_err().to_string();
            assert!(e.contains(key), "{text:?} → {e}");
        }
        let e = Config::from_toml_str("[robot]\nperiod_s = \"fast\"\n", "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("period_s"), "{e}");
    }
}
