//! Remote planners: the wire format of `hiprehab-bridge`'s Zenoh link (docs/BRIDGE.md §3), and,
//! with the crate's `zenoh` feature, the [`crate::stream::Transport`] that streams a checked plan
//! through it from another computer (`ZenohTransport`).
//!
//! The bridge serves, under its `zenoh.key_prefix`:
//!
//! * `<prefix>/telemetry`: the JSON of the MCAP recordings (`hiprehab_log::record`), the newest
//!   sample of each period of the bridge's `zenoh.telemetry_rate_hz`;
//! * `<prefix>/setpoint`: a [`SetpointMsg`], decoded strictly by [`decode_setpoint`] (the bridge
//!   refuses and counts anything else), rate-limited, re-stamped and handed to the daemon, whose
//!   own validation is the last word;
//! * `<prefix>/bridge/stats`: a queryable with the bridge's counters; [`REFUSAL_COUNTERS`] of
//!   its `zenoh.setpoint` object are the setpoints that did not reach the daemon.
//!
//! Both ends use these types: the bridge to decode, the SDK to encode.

use hiprehab_shm::{PoseSetpoint, LEG_MASK_BOTH, MAX_LEGS};
use serde::{Deserialize, Serialize};

#[cfg(feature = "zenoh")]
mod transport;
#[cfg(feature = "zenoh")]
pub use transport::{RemoteArgs, ZenohTransport, CONNECT_TIMEOUT_S, MATCH_TIMEOUT_S};

/// Key of the telemetry, after the prefix.
pub const TELEMETRY_KEY: &str = "telemetry";
/// Key of the setpoints, after the prefix.
pub const SETPOINT_KEY: &str = "setpoint";
/// Key of the stats queryable, after the prefix.
pub const STATS_KEY: &str = "bridge/stats";
/// The bridge's default `zenoh.key_prefix`.
pub const DEFAULT_KEY_PREFIX: &str = "hiprehab";
/// A setpoint message longer than this is refused unread, bytes.
pub const SETPOINT_MAX_BYTES: usize = 4096;
/// The counters of the bridge's stats (`zenoh.setpoint`) that count a setpoint which did not
/// reach the daemon: refused by the decoder, a sequence not rising, above the rate limit, refused
/// by the bridge's hub (its structural check, its full queue).
pub const REFUSAL_COUNTERS: [&str; 4] = ["malformed", "repeated", "rate_limited", "hub_refused"];

/// The keys of a prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    /// `<prefix>/telemetry`.
    pub telemetry: String,
    /// `<prefix>/setpoint`.
    pub setpoint: String,
    /// `<prefix>/bridge/stats`.
    pub stats: String,
}

impl Keys {
    /// The keys under `prefix` (`zenoh.key_prefix`).
    pub fn new(prefix: &str) -> Self {
        Keys {
            telemetry: format!("{prefix}/{TELEMETRY_KEY}"),
            setpoint: format!("{prefix}/{SETPOINT_KEY}"),
            stats: format!("{prefix}/{STATS_KEY}"),
        }
    }
}

/// One leg's pose in a [`SetpointMsg`] (the fields of `LegPose`, docs/SETPOINT_API.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LegMsg {
    /// `[α, β, γ]`, rad.
    pub angle_rad: [f64; 3],
    /// `[α̇, β̇, γ̇]`, rad/s.
    pub rate_rad_s: [f64; 3],
}

/// The setpoint message on `<prefix>/setpoint` (JSON; docs/BRIDGE.md §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetpointMsg {
    /// Legs present (bit 0 right, bit 1 left).
    pub leg_mask: u8,
    /// One pose per bit of `leg_mask`, lowest bit first.
    pub legs: Vec<LegMsg>,
    /// The remote's sequence number, +1 per message.
    pub sequence: u64,
    /// When the remote sent it, its CLOCK_MONOTONIC ns (latency only; the bridge re-stamps).
    pub sent_ns: u64,
}

impl SetpointMsg {
    /// The message of `sp`'s legs.
    pub fn from_pose(sp: &PoseSetpoint, sequence: u64, sent_ns: u64) -> Self {
        SetpointMsg {
            leg_mask: sp.leg_mask,
            legs: hiprehab_shm::active_legs(sp.leg_mask)
                .map(|l| {
                    let p = &sp.legs[l as usize];
                    LegMsg {
                        angle_rad: p.angle_rad,
                        rate_rad_s: p.rate_rad_s,
                    }
                })
                .collect(),
            sequence,
            sent_ns,
        }
    }

    /// The pose setpoint (sequence and timestamp 0: the hub stamps them), or why not.
    pub fn to_pose(&self) -> Result<PoseSetpoint, String> {
        if self.leg_mask == 0 || self.leg_mask & !LEG_MASK_BOTH != 0 {
            return Err(format!(
                "leg_mask {:#04x}: known legs are 0x01 and 0x02",
                self.leg_mask
            ));
        }
        let legs: Vec<u8> = hiprehab_shm::active_legs(self.leg_mask).collect();
        if legs.len() != self.legs.len() {
            return Err(format!(
                "{} leg(s) for leg_mask {:#04x}, which names {}",
                self.legs.len(),
                self.leg_mask,
                legs.len()
            ));
        }
        let mut sp = PoseSetpoint::new(0, 0);
        for (&leg, pose) in legs.iter().zip(&self.legs) {
            if !pose
                .angle_rad
                .iter()
                .chain(&pose.rate_rad_s)
                .all(|v| v.is_finite())
            {
                return Err(format!("leg {leg}: a non-finite angle or rate"));
            }
            debug_assert!((leg as usize) < MAX_LEGS);
            sp.set_leg(leg, pose.angle_rad, pose.rate_rad_s);
        }
        Ok(sp)
    }
}

/// Decode a message of `<prefix>/setpoint` strictly: its [`SetpointMsg`] and pose, or why not.
pub fn decode_setpoint(bytes: &[u8]) -> Result<(SetpointMsg, PoseSetpoint), String> {
    if bytes.len() > SETPOINT_MAX_BYTES {
        return Err(format!(
            "{} bytes; at most {SETPOINT_MAX_BYTES}",
            bytes.len()
        ));
    }
    let msg: SetpointMsg = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
    let sp = msg.to_pose()?;
    Ok((msg, sp))
}

/// The sequence numbers a remote stream is supervised on.
///
/// The bridge re-stamps every setpoint (docs/BRIDGE.md §3), so the daemon's `setpoint_sequence`
/// is the bridge's numbering, not ours. The supervision ([`crate::Streamer`]) compares it with
/// its own, so the remote transport reports, as the telemetry's `setpoint_sequence`, our newest
/// sequence as of the last sample in which the daemon's advanced; before we sent anything, the
/// daemon's own number (where the streamer continues from). "The accepted sequence lags ours"
/// then means: the daemon accepted nothing for a while we sent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SequenceMap {
    sent: Option<u64>,
    daemon: Option<u64>,
    acked: u64,
}

impl SequenceMap {
    /// We sent `sequence`.
    pub fn sent(&mut self, sequence: u64) {
        self.sent = Some(sequence);
    }

    /// The daemon's `setpoint_sequence` in a new sample; the sequence to report in its place.
    pub fn observe(&mut self, daemon_sequence: u64) -> u64 {
        match (self.sent, self.daemon) {
            (None, _) => self.acked = daemon_sequence,
            (Some(ours), Some(prev)) if daemon_sequence > prev => self.acked = ours,
            _ => {}
        }
        self.daemon = Some(daemon_sequence);
        self.acked
    }
}

/// `{counter: increase}` of [`REFUSAL_COUNTERS`] between two answers of the bridge's stats
/// queryable; `None` when either is missing or has no such counters.
pub fn refusals(
    before: &serde_json::Value,
    after: &serde_json::Value,
) -> Option<Vec<(&'static str, u64)>> {
    REFUSAL_COUNTERS
        .iter()
        .map(|&k| {
            let at = |v: &serde_json::Value| v["zenoh"]["setpoint"][k].as_u64();
            Some((k, at(after)?.saturating_sub(at(before)?)))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_message_round_trips_and_strays_are_refused() {
        let sp = PoseSetpoint::new(0, 0)
            .with_leg(0, [0.1, -0.2, 0.3], [1.0, 2.0, 3.0])
            .with_leg(1, [0.4, 0.5, 0.6], [0.0; 3]);
        let bytes = serde_json::to_vec(&SetpointMsg::from_pose(&sp, 7, 11)).unwrap();
        let (m, back) = decode_setpoint(&bytes).unwrap();
        assert_eq!((m.sequence, m.sent_ns), (7, 11));
        assert_eq!(back.leg_mask, sp.leg_mask);
        assert_eq!(back.legs, sp.legs);
        let leg = r#"{"angle_rad":[0,0,0],"rate_rad_s":[0,0,0]}"#;
        for (bad, why) in [
            (format!(r#"{{"leg_mask":1,"legs":[{leg}],"sequence":1,"sent_ns":1,"x":0}}"#), "unknown field"),
            (r#"{"leg_mask":1,"legs":[{"angle_rad":[0,0],"rate_rad_s":[0,0,0]}],"sequence":1,"sent_ns":1}"#.into(), "length"),
            (r#"{"leg_mask":1,"legs":[{"angle_rad":[1e999,0,0],"rate_rad_s":[0,0,0]}],"sequence":1,"sent_ns":1}"#.into(), "number"),
            (format!(r#"{{"leg_mask":3,"legs":[{leg}],"sequence":1,"sent_ns":1}}"#), "names 2"),
            (format!(r#"{{"leg_mask":4,"legs":[{leg}],"sequence":1,"sent_ns":1}}"#), "known legs"),
            (format!(r#"{{"leg_mask":1,"legs":[{leg}],"sent_ns":1}}"#), "missing field"),
            (format!(r#"{{"leg_mask":1,"legs":[{leg}],"sequence":-1,"sent_ns":1}}"#), "invalid value"),
            ("not json".into(), "expected"),
            (" ".repeat(SETPOINT_MAX_BYTES + 1), "bytes"),
        ] {
            let e = decode_setpoint(bad.as_bytes()).unwrap_err();
            assert!(e.contains(why), "{bad}: {e}");
        }
        let mut m = SetpointMsg::from_pose(&sp, 1, 1);
        m.legs[1].rate_rad_s[2] = f64::NAN;
        assert!(m.to_pose().unwrap_err().contains("non-finite"));
    }

    #[test]
    fn the_reported_sequence_is_ours_as_of_the_daemons_last_advance() {
        let mut m = SequenceMap::default();
        // before we send: the daemon's own number, so the stream continues after it
        assert_eq!(m.observe(41), 41);
        assert_eq!(m.observe(41), 41);
        m.sent(42);
        m.sent(43);
        // the daemon has not advanced since we started: nothing of ours accepted yet
        assert_eq!(m.observe(41), 41);
        // it advanced (the bridge's numbering): ours as of now
        assert_eq!(m.observe(42), 43);
        m.sent(44);
        m.sent(45);
        // silent at the daemon while we send: stays at 43, so the streamer sees the lag
        assert_eq!(m.observe(42), 43);
        assert_eq!(m.observe(42), 43);
        assert_eq!(m.observe(44), 45);
    }

    #[test]
    fn refusals_are_the_counters_increase_and_none_without_stats() {
        let stats = |n: u64| {
            serde_json::json!({"zenoh": {"setpoint": {
                "malformed": n, "repeated": 0, "rate_limited": 2 * n, "hub_refused": 1, "forwarded": 99
            }}})
        };
        let r = refusals(&stats(1), &stats(4)).unwrap();
        assert_eq!(
            r,
            [
                ("malformed", 3),
                ("repeated", 0),
                ("rate_limited", 6),
                ("hub_refused", 0)
            ]
        );
        assert_eq!(refusals(&serde_json::Value::Null, &stats(4)), None);
        assert_eq!(refusals(&stats(1), &serde_json::json!({"zenoh": {}})), None);
    }
}
