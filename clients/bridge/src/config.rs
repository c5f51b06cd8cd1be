//! The bridge's configuration (`config/bridge.toml`), validated as a whole before anything is
//! bound or opened.
//!
//! The rule of exposure (docs/BRIDGE.md §Security): every listener binds a loopback address
//! unless the config says `exposure = "network"`, which states that what is in front of it
//! protects it — for HTTP and Foxglove the documented TLS-terminating reverse proxy, for Zenoh a
//! network the deployer trusts (a WireGuard or SSH tunnel, or the lab's isolated segment); a
//! non-loopback address without it is refused with an error naming the setting. Control needs
//! the token; viewing does not.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The TOML did not parse or had unknown/mistyped fields.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What toml said.
        message: String,
    },
    /// A value is out of range or contradicts another.
    #[error("{setting}: {message}")]
    Invalid {
        /// The setting, as `section.key`.
        setting: &'static str,
        /// What is wrong and what is allowed.
        message: String,
    },
}

fn invalid(setting: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        setting,
        message: message.into(),
    }
}

/// How far the listeners may be reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Exposure {
    /// Loopback addresses only (the default).
    #[default]
    Loopback,
    /// Any address: TLS or a trusted network is in front (docs/BRIDGE.md §Security).
    Network,
}

/// The whole file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeConfig {
    /// How far the listeners may be reached.
    #[serde(default)]
    pub exposure: Exposure,
    /// The operator token's file (one line, at least 16 characters); without it control is
    /// refused everywhere and the console is view-only.
    #[serde(default)]
    pub token_file: Option<PathBuf>,
    /// Zenoh: telemetry out, setpoints in.
    #[serde(default)]
    pub zenoh: ZenohConfig,
    /// The Foxglove WebSocket live view.
    #[serde(default)]
    pub foxglove: FoxgloveConfig,
    /// The operator console (HTTP).
    #[serde(default)]
    pub console: ConsoleConfig,
}

/// `[zenoh]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohConfig {
    /// Run the Zenoh link.
    #[serde(default)]
    pub enabled: bool,
    /// Zenoh endpoints to listen on (`tcp/<ip>:<port>`).
    #[serde(default = "default_zenoh_listen")]
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Key prefix: keys are `<prefix>/telemetry`, `<prefix>/setpoint`, …
    #[serde(default = "default_key_prefix")]
    pub key_prefix: String,
    /// The services relayed (allow-list): `"telemetry"` (out), `"setpoint"` (in).
    #[serde(default = "default_allow")]
    pub allow: Vec<String>,
    /// Telemetry published at most this often (decimated from 1 kHz), Hz; at least
    /// [`MIN_TELEMETRY_HZ_WITH_SETPOINTS`] when `"setpoint"` is allowed.
    #[serde(default = "default_zenoh_telemetry_hz")]
    pub telemetry_rate_hz: f64,
    /// Setpoints accepted at most this often; faster ones are dropped and counted, Hz.
    #[serde(default = "default_setpoint_max_hz")]
    pub setpoint_max_rate_hz: f64,
}

/// `[foxglove]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FoxgloveConfig {
    /// Run the Foxglove WebSocket server.
    #[serde(default)]
    pub enabled: bool,
    /// Address of the foxglove.websocket.v1 server.
    #[serde(default = "default_foxglove_listen")]
    pub listen: SocketAddr,
    /// Telemetry sent at most this often (decimated), Hz.
    #[serde(default = "default_view_hz")]
    pub rate_hz: f64,
}

/// `[console]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConsoleConfig {
    /// Serve the operator console.
    #[serde(default)]
    pub enabled: bool,
    /// Address of the HTTP server.
    #[serde(default = "default_console_listen")]
    pub listen: SocketAddr,
    /// Live values pushed to each browser at most this often, Hz.
    #[serde(default = "default_view_hz")]
    pub rate_hz: f64,
    /// A robot enabled from the console is disabled when no authenticated console has sent a
    /// heartbeat for this long, ms (the dead-man rule, docs/BRIDGE.md).
    #[serde(default = "default_deadman_ms")]
    pub deadman_timeout_ms: u64,
    /// Session files the console offers (`*.toml`).
    #[serde(default)]
    pub sessions_dir: Option<PathBuf>,
    /// The planner binary the console starts a session with.
    #[serde(default = "default_planner_bin")]
    pub planner_bin: PathBuf,
    /// The robot config the planner is started with.
    #[serde(default)]
    pub robot_config: Option<PathBuf>,
}

fn default_zenoh_listen() -> Vec<String> {
    vec!["tcp/127.0.0.1:7447".into()]
}
fn default_key_prefix() -> String {
    "hiprehab".into()
}
fn default_allow() -> Vec<String> {
    vec!["telemetry".into()]
}
fn default_zenoh_telemetry_hz() -> f64 {
    100.0
}
fn default_setpoint_max_hz() -> f64 {
    1000.0
}
fn default_foxglove_listen() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 8765))
}
fn default_console_listen() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 8080))
}
fn default_view_hz() -> f64 {
    50.0
}
fn default_deadman_ms() -> u64 {
    1000
}
fn default_planner_bin() -> PathBuf {
    PathBuf::from("hiprehab-planner")
}

impl Default for ZenohConfig {
    fn default() -> Self {
        toml::from_str("").expect("the defaults parse")
    }
}
impl Default for FoxgloveConfig {
    fn default() -> Self {
        toml::from_str("").expect("the defaults parse")
    }
}
impl Default for ConsoleConfig {
    fn default() -> Self {
        toml::from_str("").expect("the defaults parse")
    }
}
impl Default for BridgeConfig {
    fn default() -> Self {
        toml::from_str("").expect("the defaults parse")
    }
}

/// The services the Zenoh link may relay.
pub const ZENOH_SERVICES: [&str; 2] = ["telemetry", "setpoint"];

/// How long a remote planner goes without telemetry before it ends its stream, s: the SDK's
/// supervision time-out (Python's `TELEMETRY_TIMEOUT_S` of clients/python/hiprehab/robot.py is
/// the same, checked by clients/planner/tests/python_layout.rs).
pub use hiprehab_planner::stream::TELEMETRY_TIMEOUT_S as REMOTE_TELEMETRY_TIMEOUT_S;

/// The least `zenoh.telemetry_rate_hz` when `"setpoint"` is allowed, Hz: 5 samples in every
/// [`REMOTE_TELEMETRY_TIMEOUT_S`], so one late or lost sample does not end a remote planner's
/// stream. With only `"telemetry"` allowed any rate is accepted (nobody's supervision hangs on
/// it).
pub const MIN_TELEMETRY_HZ_WITH_SETPOINTS: f64 = 5.0 / REMOTE_TELEMETRY_TIMEOUT_S;

/// The least token length accepted, characters.
pub const MIN_TOKEN_LEN: usize = 16;

/// Whether a Zenoh endpoint (`tcp/<host>:<port>`) names a loopback address.
fn zenoh_endpoint_is_loopback(endpoint: &str) -> bool {
    let Some(addr) = endpoint.strip_prefix("tcp/") else {
        return false;
    };
    let addr = addr.split('#').next().unwrap_or(addr);
    match addr.parse::<SocketAddr>() {
        Ok(a) => a.ip().is_loopback(),
        Err(_) => addr.starts_with("localhost:"),
    }
}

fn check_rate(setting: &'static str, hz: f64, max: f64) -> Result<(), ConfigError> {
    if !(hz.is_finite() && hz > 0.0 && hz <= max) {
        return Err(invalid(
            setting,
            format!("{hz} Hz; allowed: above 0, at most {max}"),
        ));
    }
    Ok(())
}

impl BridgeConfig {
    /// Parse and validate `text` (`path` names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let cfg: BridgeConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Read, parse and validate a file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Every rule that does not need the network or the token file.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let loopback_only = self.exposure == Exposure::Loopback;
        let z = &self.zenoh;
        for s in &z.allow {
            if !ZENOH_SERVICES.contains(&s.as_str()) {
                return Err(invalid(
                    "zenoh.allow",
                    format!("unknown service {s:?}; known: {ZENOH_SERVICES:?}"),
                ));
            }
        }
        if z.key_prefix.is_empty()
            || z.key_prefix.starts_with('/')
            || z.key_prefix.ends_with('/')
            || z.key_prefix.contains(['*', '$', '?', '#'])
        {
            return Err(invalid(
                "zenoh.key_prefix",
                format!(
                    "{:?}: a plain key (no leading/trailing '/', no wildcards)",
                    z.key_prefix
                ),
            ));
        }
        check_rate("zenoh.telemetry_rate_hz", z.telemetry_rate_hz, 1000.0)?;
        if z.allow.iter().any(|s| s == "setpoint")
            && z.telemetry_rate_hz < MIN_TELEMETRY_HZ_WITH_SETPOINTS
        {
            return Err(invalid(
                "zenoh.telemetry_rate_hz",
                format!(
                    "{} Hz with \"setpoint\" in zenoh.allow; a remote planner streaming through this bridge ends its stream after {REMOTE_TELEMETRY_TIMEOUT_S} s without telemetry, so at least {MIN_TELEMETRY_HZ_WITH_SETPOINTS} Hz (any rate when only \"telemetry\" is allowed)",
                    z.telemetry_rate_hz
                ),
            ));
        }
        check_rate("zenoh.setpoint_max_rate_hz", z.setpoint_max_rate_hz, 1000.0)?;
        for e in z.listen.iter().chain(&z.connect) {
            if !e.starts_with("tcp/") {
                return Err(invalid(
                    "zenoh.listen/connect",
                    format!("{e:?}: only tcp/<address>:<port> endpoints are built in"),
                ));
            }
        }
        if loopback_only {
            if let Some(e) = z.listen.iter().find(|e| !zenoh_endpoint_is_loopback(e)) {
                return Err(invalid(
                    "zenoh.listen",
                    format!("{e:?} is not a loopback address; listening beyond the machine needs exposure = \"network\" and a tunnel or trusted network (docs/BRIDGE.md)"),
                ));
            }
        }
        check_rate("foxglove.rate_hz", self.foxglove.rate_hz, 1000.0)?;
        check_rate("console.rate_hz", self.console.rate_hz, 200.0)?;
        if loopback_only {
            if self.foxglove.enabled && !self.foxglove.listen.ip().is_loopback() {
                return Err(invalid(
                    "foxglove.listen",
                    format!("{} is not a loopback address; that needs exposure = \"network\" behind the TLS proxy of docs/BRIDGE.md", self.foxglove.listen),
                ));
            }
            if self.console.enabled && !self.console.listen.ip().is_loopback() {
                return Err(invalid(
                    "console.listen",
                    format!("{} is not a loopback address; that needs exposure = \"network\" behind the TLS proxy of docs/BRIDGE.md", self.console.listen),
                ));
            }
        }
        if !(100..=10_000).contains(&self.console.deadman_timeout_ms) {
            return Err(invalid(
                "console.deadman_timeout_ms",
                format!(
                    "{} ms; allowed 100..=10000",
                    self.console.deadman_timeout_ms
                ),
            ));
        }
        Ok(())
    }

    /// Whether the Zenoh link relays `service` (one of [`ZENOH_SERVICES`]).
    pub fn zenoh_allows(&self, service: &str) -> bool {
        self.zenoh.enabled && self.zenoh.allow.iter().any(|s| s == service)
    }

    /// The operator token, read from `token_file` (trailing newline trimmed). `None` when no
    /// file is configured; an error when it cannot be read or is shorter than
    /// [`MIN_TOKEN_LEN`].
    pub fn token(&self) -> Result<Option<String>, ConfigError> {
        let Some(path) = &self.token_file else {
            return Ok(None);
        };
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.clone(),
            source,
        })?;
        let token = text.trim_end_matches(['\n', '\r']).to_string();
        if token.chars().count() < MIN_TOKEN_LEN || token.chars().any(char::is_whitespace) {
            return Err(invalid(
                "token_file",
                format!(
                    "{}: the token must be one line of at least {MIN_TOKEN_LEN} characters without spaces",
                    path.display()
                ),
            ));
        }
        Ok(Some(token))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<BridgeConfig, ConfigError> {
        BridgeConfig::parse(text, Path::new("t.toml"))
    }

    #[test]
    fn defaults_are_loopback_and_view_only() {
        let c = parse("").unwrap();
        assert_eq!(c.exposure, Exposure::Loopback);
        assert!(c.token_file.is_none());
        assert!(c.console.listen.ip().is_loopback());
        assert!(c.foxglove.listen.ip().is_loopback());
        assert!(
            !c.zenoh_allows("setpoint"),
            "setpoints in must be asked for"
        );
        assert!(c.token().unwrap().is_none());
    }

    #[test]
    fn the_shipped_example_is_valid() {
        let c = parse(include_str!("../../../config/bridge.toml")).unwrap();
        assert!(c.console.enabled && c.foxglove.enabled && !c.zenoh.enabled);
        assert_eq!(c.exposure, Exposure::Loopback);
    }

    #[test]
    fn non_loopback_needs_the_network_exposure() {
        let e = parse("[console]\nenabled = true\nlisten = \"0.0.0.0:8080\"\n").unwrap_err();
        assert!(e.to_string().starts_with("console.listen:"), "{e}");
        let e = parse("[foxglove]\nenabled = true\nlisten = \"10.0.0.1:8765\"\n").unwrap_err();
        assert!(e.to_string().starts_with("foxglove.listen:"), "{e}");
        let e = parse("[zenoh]\nenabled = true\nlisten = [\"tcp/0.0.0.0:7447\"]\n").unwrap_err();
        assert!(e.to_string().starts_with("zenoh.listen:"), "{e}");
        parse("exposure = \"network\"\n[console]\nenabled = true\nlisten = \"0.0.0.0:8080\"\n")
            .unwrap();
        parse("[zenoh]\nlisten = [\"tcp/[::1]:7447\", \"tcp/127.0.0.1:7448\"]\n").unwrap();
    }

    #[test]
    fn bad_values_name_their_setting() {
        for (text, setting) in [
            ("[zenoh]\nallow = [\"motor_command\"]\n", "zenoh.allow"),
            ("[zenoh]\nkey_prefix = \"a/*\"\n", "zenoh.key_prefix"),
            (
                "[zenoh]\ntelemetry_rate_hz = 0.0\n",
                "zenoh.telemetry_rate_hz",
            ),
            (
                "[zenoh]\nsetpoint_max_rate_hz = 5000.0\n",
                "zenoh.setpoint_max_rate_hz",
            ),
            (
                "[zenoh]\nlisten = [\"udp/127.0.0.1:7447\"]\n",
                "zenoh.listen/connect",
            ),
            ("[console]\nrate_hz = nan\n", "console.rate_hz"),
            (
                "[console]\ndeadman_timeout_ms = 50\n",
                "console.deadman_timeout_ms",
            ),
        ] {
            let e = parse(text).unwrap_err();
            assert!(e.to_string().starts_with(setting), "{text}: {e}");
        }
        let e = parse("[console]\nlisten_port = 1\n").unwrap_err();
        assert!(e.to_string().contains("unknown field"), "{e}");
    }

    #[test]
    fn setpoints_in_need_telemetry_fast_enough_for_the_remote_supervision() {
        let zenoh = |allow: &str, hz: f64| {
            parse(&format!(
                "[zenoh]\nallow = {allow}\ntelemetry_rate_hz = {hz:?}\n"
            ))
        };
        let low = MIN_TELEMETRY_HZ_WITH_SETPOINTS * 0.9;
        let e = zenoh("[\"telemetry\", \"setpoint\"]", low).unwrap_err();
        assert!(
            e.to_string().starts_with("zenoh.telemetry_rate_hz:")
                && e.to_string().contains("without telemetry"),
            "{e}"
        );
        assert!(zenoh("[\"setpoint\"]", low).is_err());
        zenoh("[\"setpoint\"]", MIN_TELEMETRY_HZ_WITH_SETPOINTS).unwrap();
        zenoh("[\"telemetry\"]", 1.0).unwrap();
    }

    #[test]
    fn the_token_is_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("token");
        let cfg = |p: &Path| parse(&format!("token_file = {:?}\n", p.to_str().unwrap())).unwrap();
        std::fs::write(&p, "short\n").unwrap();
        assert!(cfg(&p)
            .token()
            .unwrap_err()
            .to_string()
            .starts_with("token_file"));
        std::fs::write(&p, "0123456789abcdef0123\n").unwrap();
        assert_eq!(
            cfg(&p).token().unwrap().as_deref(),
            Some("0123456789abcdef0123")
        );
        let missing = dir.path().join("none");
        assert!(matches!(
            cfg(&missing).token(),
            Err(ConfigError::Read { .. })
        ));
    }
}
