//! [`ZenohTransport`]: a [`Transport`] through `hiprehab-bridge` (the crate's `zenoh` feature).

use std::cell::{Cell, RefCell};
use std::io::Write;
use std::time::{Duration, Instant};

use hiprehab_shm::{PoseSetpoint, Telemetry};
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;
use zenoh::Wait;

use super::{refusals, Keys, SequenceMap, SetpointMsg, DEFAULT_KEY_PREFIX};
use crate::stream::{RunError, Transport, TELEMETRY_BUFFER};

/// How long [`ZenohTransport::connect`] tries to reach the bridge, s.
pub const CONNECT_TIMEOUT_S: f64 = 5.0;
/// How long a run waits for the bridge's setpoint subscriber to match ours, and for each answer
/// of its stats, s.
pub const MATCH_TIMEOUT_S: f64 = 2.0;

/// The flags of a planner program that may stream through a bridge ([`crate::custom::run_main`]).
#[derive(clap::Args, Debug, Clone)]
pub struct RemoteArgs {
    /// Stream through hiprehab-bridge at this Zenoh endpoint (`tcp/<address>:<port>`, its
    /// `zenoh.listen`) instead of iceoryx2 on this machine.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Option<String>,
    /// The bridge's `zenoh.key_prefix` (with --connect).
    #[arg(long, default_value = DEFAULT_KEY_PREFIX, requires = "connect")]
    pub key_prefix: String,
}

/// A Zenoh peer session to `hiprehab-bridge`: telemetry from `<prefix>/telemetry` (a ring of
/// the newest [`TELEMETRY_BUFFER`] samples), setpoints to `<prefix>/setpoint` (congestion
/// control drop: a late setpoint is worth less than the next one; express).
///
/// * The setpoint sequence in the telemetry it hands on is mapped by [`SequenceMap`] (the
///   bridge re-stamps).
/// * [`Transport::begin`] refuses (exit 1, nothing sent) when the bridge does not subscribe to
///   setpoints (`"setpoint"` not in its `zenoh.allow`, or another prefix), and reads the
///   bridge's stats; [`Transport::end`] reads them again and prints what the bridge refused
///   (`bridge: refused nothing`, or each counter and the bridge's last reason).
/// * The supervision needs telemetry more often than `stream::TELEMETRY_TIMEOUT_S`: the
///   bridge refuses a `zenoh.telemetry_rate_hz` too low for it when setpoints are allowed.
pub struct ZenohTransport {
    session: zenoh::Session,
    telemetry: Subscriber<RingChannelHandler<Sample>>,
    publisher: Publisher<'static>,
    keys: Keys,
    endpoint: String,
    sequences: Cell<SequenceMap>,
    decode_errors: Cell<u64>,
    stats_before: RefCell<serde_json::Value>,
}

fn runtime(what: impl std::fmt::Display) -> RunError {
    RunError::Runtime(what.to_string())
}

impl ZenohTransport {
    /// Open a peer session to the bridge at `endpoint` (multicast scouting off, as the bridge:
    /// a peer is reached by its endpoint, never discovered), subscribe to its telemetry and
    /// declare the setpoint publisher under `key_prefix`. [`RunError::Runtime`] (exit 1) when
    /// the bridge cannot be reached within [`CONNECT_TIMEOUT_S`].
    pub fn connect(endpoint: &str, key_prefix: &str) -> Result<Self, RunError> {
        let mut config = zenoh::Config::default();
        let endpoints = serde_json::to_string(&[endpoint]).expect("a string list serialises");
        for (key, value) in [
            ("mode", "\"peer\"".to_string()),
            ("connect/endpoints", endpoints),
            ("listen/endpoints", "[]".into()),
            ("scouting/multicast/enabled", "false".into()),
            ("connect/exit_on_failure", "true".into()),
            (
                "connect/timeout_ms",
                ((CONNECT_TIMEOUT_S * 1e3) as u64).to_string(),
            ),
        ] {
            config
                .insert_json5(key, &value)
                .map_err(|e| runtime(format!("zenoh setting {key} = {value}: {e}")))?;
        }
        let session = zenoh::open(config)
            .wait()
            .map_err(|e| runtime(format!("cannot reach hiprehab-bridge at {endpoint}: {e}")))?;
        let keys = Keys::new(key_prefix);
        let telemetry = session
            .declare_subscriber(keys.telemetry.clone())
            .with(RingChannel::new(TELEMETRY_BUFFER))
            .wait()
            .map_err(|e| runtime(format!("subscribing to {}: {e}", keys.telemetry)))?;
        let publisher = session
            .declare_publisher(keys.setpoint.clone())
            .congestion_control(CongestionControl::Drop)
            .express(true)
            .wait()
            .map_err(|e| runtime(format!("declaring {}: {e}", keys.setpoint)))?;
        Ok(Self {
            session,
            telemetry,
            publisher,
            keys,
            endpoint: endpoint.to_string(),
            sequences: Cell::new(SequenceMap::default()),
            decode_errors: Cell::new(0),
            stats_before: RefCell::new(serde_json::Value::Null),
        })
    }

    /// The bridge's counters (`<prefix>/bridge/stats`), `Null` without an answer within
    /// [`MATCH_TIMEOUT_S`].
    pub fn bridge_stats(&self) -> serde_json::Value {
        let Ok(replies) = self
            .session
            .get(&self.keys.stats)
            .timeout(Duration::from_secs_f64(MATCH_TIMEOUT_S))
            .wait()
        else {
            return serde_json::Value::Null;
        };
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                if let Ok(v) = serde_json::from_slice(&sample.payload().to_bytes()) {
                    return v;
                }
            }
        }
        serde_json::Value::Null
    }

    /// Telemetry samples that could not be decoded (counted, skipped).
    pub fn decode_errors(&self) -> u64 {
        self.decode_errors.get()
    }
}

impl Transport for ZenohTransport {
    fn receive(&self, f: &mut dyn FnMut(Telemetry)) -> Result<(), RunError> {
        loop {
            let sample = match self.telemetry.try_recv() {
                Ok(Some(s)) => s,
                Ok(None) => return Ok(()),
                Err(e) => return Err(runtime(format!("receiving telemetry: {e}"))),
            };
            match hiprehab_log::record::decode_json(&sample.payload().to_bytes()) {
                Ok(mut t) => {
                    let mut map = self.sequences.get();
                    t.setpoint_sequence = map.observe(t.setpoint_sequence);
                    self.sequences.set(map);
                    f(t);
                }
                Err(_) => self.decode_errors.set(self.decode_errors.get() + 1),
            }
        }
    }

    fn send(&self, sp: &PoseSetpoint) -> Result<(), RunError> {
        let msg = SetpointMsg::from_pose(sp, sp.sequence, sp.timestamp_ns);
        let bytes = serde_json::to_vec(&msg).expect("a setpoint message serialises");
        self.publisher
            .put(bytes)
            .wait()
            .map_err(|e| runtime(format!("sending a setpoint to {}: {e}", self.keys.setpoint)))?;
        let mut map = self.sequences.get();
        map.sent(sp.sequence);
        self.sequences.set(map);
        Ok(())
    }

    fn begin(&self, _out: &mut dyn Write) -> Result<(), RunError> {
        let start = Instant::now();
        loop {
            let matched = self
                .publisher
                .matching_status()
                .wait()
                .map_err(|e| runtime(format!("the setpoint key's matching status: {e}")))?
                .matching();
            if matched {
                break;
            }
            if start.elapsed().as_secs_f64() > MATCH_TIMEOUT_S {
                return Err(runtime(format!(
                    "hiprehab-bridge at {} does not subscribe to {} (\"setpoint\" not in its zenoh.allow, or another key_prefix): nothing was sent",
                    self.endpoint, self.keys.setpoint
                )));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        *self.stats_before.borrow_mut() = self.bridge_stats();
        Ok(())
    }

    fn end(&self, out: &mut dyn Write) {
        let after = self.bridge_stats();
        let said = match refusals(&self.stats_before.borrow(), &after) {
            None => "no stats".to_string(),
            Some(r) if r.iter().all(|(_, n)| *n == 0) => "refused nothing".to_string(),
            Some(r) => {
                let mut s = r
                    .iter()
                    .filter(|(_, n)| *n > 0)
                    .map(|(k, n)| format!("{k} {n}"))
                    .collect::<Vec<_>>()
                    .join(", ");
                let why = after["zenoh"]["setpoint"]["last_refusal"].as_str();
                if let Some(why) = why.filter(|w| !w.is_empty()) {
                    s += &format!(" (the bridge's last reason: {why})");
                }
                s
            }
        };
        let decode = match self.decode_errors() {
            0 => String::new(),
            n => format!("; {n} telemetry samples not decoded"),
        };
        let _ = writeln!(out, "bridge: {said}{decode}");
        let _ = out.flush();
    }
}
