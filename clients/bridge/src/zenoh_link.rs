//! Telemetry out and setpoints in over Zenoh (docs/BRIDGE.md §3).
//!
//! One peer session on `zenoh.listen` / `zenoh.connect`, multicast scouting off (a peer is
//! reached by its configured endpoint, never discovered). Only the services in `zenoh.allow` are
//! declared at all:
//!
//! * `<prefix>/telemetry` (`"telemetry"`): the JSON of the MCAP recordings
//!   ([`hiprehab_log::record::encode_json`]), the newest sample of each period of
//!   `zenoh.telemetry_rate_hz`. Samples replaced within a period are counted as decimated,
//!   samples this link lost behind the hub's ring as lagged.
//! * `<prefix>/setpoint` (`"setpoint"`): a [`SetpointMsg`], decoded strictly (unknown fields,
//!   wrong lengths, non-finite values: refused and counted, never forwarded); a remote sequence
//!   that does not rise within a live stream is refused, a gap counted; then a token bucket of
//!   `zenoh.setpoint_max_rate_hz` with a burst of [`burst_tokens`] drops (and counts) the excess;
//!   what is left goes to [`crate::Hub::submit_setpoint`], which re-stamps it.
//! * `<prefix>/bridge/stats` (always): a queryable answering [`crate::Bridge::stats`].
//!
//! Zenoh's callbacks never wait: the setpoint callback does its bounded work under a lock that
//! is only ever held for that work or for reading the counters, and hands the setpoint on with
//! `try_send`; the stats callback hands the query to a bounded queue (full: dropped, counted).
//!
//! Latency: the bridge's CLOCK_MONOTONIC at the setpoint's arrival minus its `sent_ns`
//! (meaningful only when the sender shares the clock, i.e. runs on this machine, network
//! namespaces included), and the arrival jitter against the sender's own period (interval
//! between two consecutive arrivals minus the interval between their `sent_ns`), each as
//! p50/p99/p99.9/max, for every setpoint since start and for the current stream.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{anyhow, Context, Result};
use hdrhistogram::Histogram;
use hiprehab_shm::PoseSetpoint;
use zenoh::qos::CongestionControl;

/// The wire format, shared with the SDK that speaks it.
pub use hiprehab_planner::remote::{
    decode_setpoint, Keys, LegMsg, SetpointMsg, SETPOINT_KEY, SETPOINT_MAX_BYTES, STATS_KEY,
    TELEMETRY_KEY,
};

use crate::config::ZenohConfig;

/// A remote stream silent this long is over: the next setpoint starts a new stream, whatever
/// its sequence (a restarted planner numbers from 1 again), ns.
pub const NEW_STREAM_AFTER_NS: u64 = 200_000_000;
/// The token bucket holds the setpoints of this long at the limit (at least
/// [`MIN_BURST_TOKENS`]): the arrivals a short network or scheduling stall bunches up, s.
pub const BURST_S: f64 = 0.02;
/// The smallest burst, setpoints.
pub const MIN_BURST_TOKENS: f64 = 4.0;
/// Stats queries that may wait for an answer.
const QUERY_QUEUE: usize = 8;
/// Largest latency or jitter the histograms hold (larger values are clamped), ns.
const HIST_MAX_NS: u64 = 60_000_000_000;

/// The token bucket's capacity at `rate_hz`.
pub fn burst_tokens(rate_hz: f64) -> f64 {
    (rate_hz * BURST_S).max(MIN_BURST_TOKENS)
}

/// A token bucket: `rate_hz` tokens a second, at most `capacity` held.
#[derive(Debug, Clone)]
pub struct TokenBucket {
    rate_per_ns: f64,
    capacity: f64,
    tokens: f64,
    last_ns: u64,
}

impl TokenBucket {
    /// A full bucket at `now_ns`.
    pub fn new(rate_hz: f64, capacity: f64, now_ns: u64) -> Self {
        TokenBucket {
            rate_per_ns: rate_hz * 1e-9,
            capacity,
            tokens: capacity,
            last_ns: now_ns,
        }
    }

    /// Take a token at `now_ns`; `false`: none left (the caller drops what it was for).
    pub fn take(&mut self, now_ns: u64) -> bool {
        let dt = now_ns.saturating_sub(self.last_ns) as f64;
        self.last_ns = self.last_ns.max(now_ns);
        self.tokens = (self.tokens + dt * self.rate_per_ns).min(self.capacity);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// What happened to one setpoint message.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Handed to the hub.
    Forwarded,
    /// Did not decode or failed the structural check.
    Malformed(String),
    /// Its sequence did not rise within a live stream.
    Repeated,
    /// Above the rate limit.
    RateLimited,
    /// The hub refused it (counted there).
    Refused(String),
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, HIST_MAX_NS, 3).expect("valid histogram bounds")
}

fn figures(h: &Histogram<u64>) -> serde_json::Value {
    serde_json::json!({
        "count": h.len(),
        "p50": h.value_at_quantile(0.5),
        "p99": h.value_at_quantile(0.99),
        "p99_9": h.value_at_quantile(0.999),
        "max": h.max(),
    })
}

/// The setpoint path's state: sequence, rate limit and latency of the remote stream.
pub struct Inbound {
    bucket: TokenBucket,
    /// (sequence, sent_ns, arrival ns) of the last message that passed the sequence check.
    last: Option<(u64, u64, u64)>,
    latency: Histogram<u64>,
    jitter: Histogram<u64>,
    stream_latency: Histogram<u64>,
    stream_jitter: Histogram<u64>,
    stream_first_sequence: u64,
    last_refusal: String,
    /// Messages received on the key.
    pub received: u64,
    /// Refused by the decoder or the structural check.
    pub malformed: u64,
    /// Refused: sequence not rising within a live stream.
    pub repeated: u64,
    /// Sequence numbers skipped by the remote (messages it numbered but that never arrived).
    pub sequence_gaps: u64,
    /// Dropped above the rate limit.
    pub rate_limited: u64,
    /// Handed to the hub and queued there.
    pub forwarded: u64,
    /// Refused by the hub (queue full, stopped; counted by the hub too).
    pub hub_refused: u64,
    /// Remote streams seen (the first message, or one after [`NEW_STREAM_AFTER_NS`] of silence).
    pub streams: u64,
    /// Messages whose `sent_ns` lies after their arrival (another machine's clock).
    pub sent_in_future: u64,
}

impl Inbound {
    /// A fresh state for `rate_hz` at `now_ns`.
    pub fn new(rate_hz: f64, now_ns: u64) -> Self {
        Inbound {
            bucket: TokenBucket::new(rate_hz, burst_tokens(rate_hz), now_ns),
            last: None,
            latency: histogram(),
            jitter: histogram(),
            stream_latency: histogram(),
            stream_jitter: histogram(),
            stream_first_sequence: 0,
            last_refusal: String::new(),
            received: 0,
            malformed: 0,
            repeated: 0,
            sequence_gaps: 0,
            rate_limited: 0,
            forwarded: 0,
            hub_refused: 0,
            streams: 0,
            sent_in_future: 0,
        }
    }

    /// Judge one message that arrived at `now_ns`; `submit` hands a pose on (to the hub).
    pub fn handle(
        &mut self,
        bytes: &[u8],
        now_ns: u64,
        submit: impl FnOnce(PoseSetpoint) -> Result<(), String>,
    ) -> Verdict {
        self.received += 1;
        let (msg, sp) = match decode_setpoint(bytes) {
            Ok(x) => x,
            Err(e) => {
                self.malformed += 1;
                self.last_refusal = e.clone();
                return Verdict::Malformed(e);
            }
        };
        let new_stream = match self.last {
            None => true,
            Some((_, _, at)) => now_ns.saturating_sub(at) > NEW_STREAM_AFTER_NS,
        };
        if new_stream {
            self.streams += 1;
            self.stream_first_sequence = msg.sequence;
            self.stream_latency.reset();
            self.stream_jitter.reset();
        } else if let Some((seq, sent, at)) = self.last {
            if msg.sequence <= seq {
                self.repeated += 1;
                self.last_refusal = format!("sequence {} after {seq}", msg.sequence);
                return Verdict::Repeated;
            }
            self.sequence_gaps += msg.sequence - seq - 1;
            if msg.sequence == seq + 1 {
                let arrival = now_ns.saturating_sub(at) as i128;
                let sent_gap = msg.sent_ns as i128 - sent as i128;
                let j = (arrival - sent_gap).unsigned_abs().min(HIST_MAX_NS as u128) as u64;
                self.jitter.saturating_record(j);
                self.stream_jitter.saturating_record(j);
            }
        }
        if msg.sent_ns > now_ns {
            self.sent_in_future += 1;
        } else {
            let l = now_ns - msg.sent_ns;
            self.latency.saturating_record(l);
            self.stream_latency.saturating_record(l);
        }
        self.last = Some((msg.sequence, msg.sent_ns, now_ns));
        if !self.bucket.take(now_ns) {
            self.rate_limited += 1;
            return Verdict::RateLimited;
        }
        match submit(sp) {
            Ok(()) => {
                self.forwarded += 1;
                Verdict::Forwarded
            }
            Err(e) => {
                self.hub_refused += 1;
                self.last_refusal = e.clone();
                Verdict::Refused(e)
            }
        }
    }

    /// The counters and figures as JSON.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "received": self.received,
            "malformed": self.malformed,
            "repeated": self.repeated,
            "sequence_gaps": self.sequence_gaps,
            "rate_limited": self.rate_limited,
            "forwarded": self.forwarded,
            "hub_refused": self.hub_refused,
            "streams": self.streams,
            "sent_in_future": self.sent_in_future,
            "last_refusal": self.last_refusal,
            "latency_ns": figures(&self.latency),
            "jitter_ns": figures(&self.jitter),
            "stream": {
                "first_sequence": self.stream_first_sequence,
                "latency_ns": figures(&self.stream_latency),
                "jitter_ns": figures(&self.stream_jitter),
            },
        })
    }
}

/// The telemetry side's counters.
#[derive(Debug, Default)]
struct Outbound {
    published: AtomicU64,
    decimated: AtomicU64,
    lagged: AtomicU64,
    publish_failed: AtomicU64,
    stats_answered: AtomicU64,
    stats_dropped: AtomicU64,
}

impl Outbound {
    fn to_json(&self) -> serde_json::Value {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        serde_json::json!({
            "published": g(&self.published),
            "decimated": g(&self.decimated),
            "lagged": g(&self.lagged),
            "publish_failed": g(&self.publish_failed),
            "stats_answered": g(&self.stats_answered),
            "stats_dropped": g(&self.stats_dropped),
        })
    }
}

/// The Zenoh session's configuration: peer mode, the endpoints, no multicast scouting.
pub fn session_config(z: &ZenohConfig) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|e| anyhow!("zenoh setting {key} = {value}: {e}"))
    };
    set(&mut c, "mode", "\"peer\"".into())?;
    set(
        &mut c,
        "listen/endpoints",
        serde_json::to_string(&z.listen)?,
    )?;
    set(
        &mut c,
        "connect/endpoints",
        serde_json::to_string(&z.connect)?,
    )?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    Ok(c)
}

/// Run the link until `shutdown`.
pub async fn serve(bridge: Arc<crate::Bridge>, mut shutdown: crate::Shutdown) -> Result<()> {
    let z = bridge.config.zenoh.clone();
    let keys = Keys::new(&z.key_prefix);
    let session = zenoh::open(session_config(&z)?)
        .await
        .map_err(|e| anyhow!("opening the Zenoh session on {:?}: {e}", z.listen))?;
    let out = Arc::new(Outbound::default());
    let inbound = bridge.config.zenoh_allows("setpoint").then(|| {
        Arc::new(Mutex::new(Inbound::new(
            z.setpoint_max_rate_hz,
            hiprehab_shm::now_ns(),
        )))
    });
    {
        // held by the stats too: the counters printed at exit include the setpoint path's
        let (out, inbound) = (out.clone(), inbound.clone());
        bridge.register_stats(
            "zenoh",
            Box::new(move || {
                let mut v = serde_json::json!({ "telemetry": out.to_json() });
                if let Some(i) = &inbound {
                    v["setpoint"] = i.lock().expect("zenoh inbound lock").to_json();
                }
                v
            }),
        );
    }

    // not allowed: not subscribed at all (a remote's setpoints have nowhere to go)
    let _setpoints = if let Some(inbound) = inbound.clone() {
        let b = Arc::downgrade(&bridge);
        Some(
            session
                .declare_subscriber(&keys.setpoint)
                .callback(move |sample| {
                    let now = hiprehab_shm::now_ns();
                    let Some(bridge) = b.upgrade() else { return };
                    let bytes = sample.payload().to_bytes();
                    let mut i = inbound.lock().expect("zenoh inbound lock");
                    i.handle(&bytes, now, |sp| {
                        bridge.hub.submit_setpoint(sp).map_err(|e| e.to_string())
                    });
                })
                .await
                .map_err(|e| anyhow!("subscribing to {}: {e}", keys.setpoint))?,
        )
    } else {
        None
    };

    let publisher = if bridge.config.zenoh_allows("telemetry") {
        Some(
            session
                .declare_publisher(&keys.telemetry)
                .congestion_control(CongestionControl::Drop)
                .await
                .map_err(|e| anyhow!("declaring {}: {e}", keys.telemetry))?,
        )
    } else {
        None
    };

    let (query_tx, mut queries) = tokio::sync::mpsc::channel(QUERY_QUEUE);
    let _stats = {
        let out = out.clone();
        session
            .declare_queryable(&keys.stats)
            .callback(move |q| {
                if query_tx.try_send(q).is_err() {
                    out.stats_dropped.fetch_add(1, Ordering::Relaxed);
                }
            })
            .await
            .map_err(|e| anyhow!("declaring {}: {e}", keys.stats))?
    };
    eprintln!(
        "hiprehab-bridge: zenoh on {:?} (connect {:?}): {}",
        z.listen,
        z.connect,
        [TELEMETRY_KEY, SETPOINT_KEY]
            .iter()
            .filter(|s| bridge.config.zenoh_allows(s))
            .map(|s| format!("{}/{s}", z.key_prefix))
            .chain([keys.stats.clone()])
            .collect::<Vec<_>>()
            .join(", ")
    );

    let mut telemetry = bridge.hub.subscribe();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / z.telemetry_rate_hz));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut pending = None;
    let mut buf = Vec::new();
    let relay = publisher.is_some();
    let mut hub_open = true;
    while !*shutdown.borrow() {
        tokio::select! {
            r = shutdown.changed() => if r.is_err() { break },
            t = telemetry.recv(), if relay && hub_open => {
                match t {
                    Some(t) => {
                        if pending.replace(t).is_some() {
                            out.decimated.fetch_add(1, Ordering::Relaxed);
                        }
                        out.lagged.store(telemetry.lagged, Ordering::Relaxed);
                    }
                    None => hub_open = false,
                }
            }
            _ = tick.tick(), if relay => {
                if let (Some(t), Some(p)) = (pending.take(), &publisher) {
                    hiprehab_log::record::encode_json(&t, &mut buf);
                    let counter = match p.put(buf.clone()).await {
                        Ok(()) => &out.published,
                        Err(_) => &out.publish_failed,
                    };
                    counter.fetch_add(1, Ordering::Relaxed);
                }
            }
            Some(q) = queries.recv() => {
                let stats = bridge.stats().to_string();
                if q.reply(&keys.stats, stats).await.is_ok() {
                    out.stats_answered.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }
    session
        .close()
        .await
        .map_err(|e| anyhow!("closing the Zenoh session: {e}"))
        .context("stopping the Zenoh link")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(seq: u64, sent_ns: u64) -> Vec<u8> {
        let sp = PoseSetpoint::new(0, 0).with_leg(0, [0.1, 0.0, 0.0], [0.0; 3]);
        serde_json::to_vec(&SetpointMsg::from_pose(&sp, seq, sent_ns)).unwrap()
    }

    #[test]
    fn the_bucket_admits_the_rate_and_a_small_burst() {
        let mut b = TokenBucket::new(100.0, burst_tokens(100.0), 0);
        assert_eq!(burst_tokens(100.0), MIN_BURST_TOKENS);
        assert_eq!(burst_tokens(1000.0), 20.0);
        let burst = (0..100).filter(|_| b.take(0)).count();
        assert_eq!(burst, 4, "a full bucket admits its burst at once");
        // one second at 1 kHz offered: 100 admitted (the rate), the rest dropped
        let admitted = (1..=1000).filter(|k| b.take(k * 1_000_000)).count();
        assert!((99..=101).contains(&admitted), "{admitted}");
    }

    #[test]
    fn inbound_counts_every_refusal_and_forwards_only_the_rest() {
        let mut i = Inbound::new(1000.0, 0);
        let mut sent = Vec::new();
        let mut submit = |sp: PoseSetpoint| {
            sent.push(sp);
            Ok(())
        };
        let ms = 1_000_000;
        assert_eq!(
            i.handle(&msg(1, 10), 10 + 50_000, &mut submit),
            Verdict::Forwarded
        );
        assert_eq!(
            i.handle(&msg(2, ms + 10), ms + 10 + 70_000, &mut submit),
            Verdict::Forwarded
        );
        assert_eq!(
            i.handle(&msg(2, 2 * ms), 2 * ms + 1, &mut submit),
            Verdict::Repeated
        );
        assert_eq!(
            i.handle(&msg(5, 3 * ms), 3 * ms + 1, &mut submit),
            Verdict::Forwarded
        );
        assert!(matches!(
            i.handle(b"{}", 4 * ms, &mut submit),
            Verdict::Malformed(_)
        ));
        assert_eq!((i.repeated, i.sequence_gaps, i.malformed), (1, 2, 1));
        // a restarted remote numbers from 1 again once the old stream is over
        let t = 3 * ms + NEW_STREAM_AFTER_NS + 1;
        assert_eq!(i.handle(&msg(1, t), t + 1, &mut submit), Verdict::Forwarded);
        assert_eq!(i.streams, 2);
        // a burst far above the rate: the bucket's capacity passes, the rest is dropped
        let verdicts: Vec<_> = (2..200)
            .map(|s| i.handle(&msg(s, t), t + 2, &mut submit))
            .collect();
        let through = verdicts
            .iter()
            .filter(|v| **v == Verdict::Forwarded)
            .count();
        assert!(through < 22, "{through} passed the bucket");
        assert_eq!(i.rate_limited as usize, 198 - through);
        assert_eq!(sent.len() as u64, i.forwarded);
        assert!(sent
            .iter()
            .all(|sp| sp.leg_mask == 1 && sp.legs[0].angle_rad[0] == 0.1));
        // latency 50 µs and 70 µs; jitter |(ms + 20 µs) − ms| = 20 µs between 1 and 2, the
        // largest (the burst's arrive as they were sent)
        let j = i.to_json();
        assert_eq!(j["latency_ns"]["count"], 1 + 1 + 1 + 1 + 198);
        let latency = j["latency_ns"]["max"].as_u64().unwrap();
        assert!((69_990..=70_100).contains(&latency), "{j}");
        let jitter = j["jitter_ns"]["max"].as_u64().unwrap();
        assert!((19_990..=20_030).contains(&jitter), "{j}");
        assert_eq!(j["stream"]["first_sequence"], 1);
    }
}
