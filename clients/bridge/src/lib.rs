//! # hiprehab-bridge
//!
//! The stack's door to the world beyond its box, as one process that is never real-time and can
//! never slow the daemon (docs/BRIDGE.md):
//!
//! * [`hub`]: the one seam to the stack — telemetry in (bounded fan-out, drops counted), the
//!   daemon's control service, and (when allowed) the single setpoint publisher.
//! * [`zenoh_link`]: telemetry out and setpoints in over Zenoh, allow-listed and rate-limited.
//! * [`foxglove_view`]: the live view for Foxglove/Lichtblick (the Foxglove WebSocket protocol, `foxglove.sdk.v1`), with the
//!   channels and JSON schemas of the MCAP recordings.
//! * [`console`]: the operator console in the browser; every action through the daemon's
//!   control service, control only with the token, a dead-man heartbeat while enabled.
//! * [`config`]: the TOML file and its rules (loopback unless a reverse proxy is declared).

#![warn(missing_docs)]

pub mod config;
pub mod console;
pub mod foxglove_view;
pub mod hub;
pub mod zenoh_link;

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

pub use config::BridgeConfig;
pub use hub::Hub;

/// A service's counters as JSON, registered with [`Bridge::register_stats`].
pub type StatsFn = Box<dyn Fn() -> serde_json::Value + Send + Sync>;

/// What every service of the bridge shares.
pub struct Bridge {
    /// The connection to the stack.
    pub hub: Hub,
    /// The validated configuration.
    pub config: BridgeConfig,
    /// The operator token (`None`: control is refused everywhere).
    pub token: Option<String>,
    stats: Mutex<BTreeMap<&'static str, StatsFn>>,
}

impl Bridge {
    /// Bundle the parts.
    pub fn new(hub: Hub, config: BridgeConfig, token: Option<String>) -> Arc<Self> {
        let bridge = Arc::new(Bridge {
            hub,
            config,
            token,
            stats: Mutex::new(BTreeMap::new()),
        });
        let b = Arc::downgrade(&bridge);
        bridge.register_stats(
            "hub",
            Box::new(move || {
                b.upgrade()
                    .map(|b| b.hub.counters().to_json())
                    .unwrap_or_default()
            }),
        );
        bridge
    }

    /// Add a service's counters to [`Bridge::stats`] under `name`.
    pub fn register_stats(&self, name: &'static str, f: StatsFn) {
        self.stats.lock().expect("stats lock").insert(name, f);
    }

    /// Every service's counters, by service.
    pub fn stats(&self) -> serde_json::Value {
        let stats = self.stats.lock().expect("stats lock");
        serde_json::Value::Object(
            stats
                .iter()
                .map(|(name, f)| (name.to_string(), f()))
                .collect(),
        )
    }

    /// Whether `presented` is the operator token (constant time in the token's length).
    pub fn token_matches(&self, presented: &str) -> bool {
        let Some(token) = &self.token else {
            return false;
        };
        let (a, b) = (token.as_bytes(), presented.as_bytes());
        let mut diff = (a.len() != b.len()) as u8;
        for (i, x) in a.iter().enumerate() {
            diff |= x ^ b.get(i).copied().unwrap_or(0);
        }
        diff == 0
    }
}

/// The shutdown signal every service waits on (`true` once the bridge stops).
pub type Shutdown = tokio::sync::watch::Receiver<bool>;
