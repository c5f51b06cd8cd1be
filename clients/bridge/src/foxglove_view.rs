//! The Foxglove live view (docs/BRIDGE.md §4): a WebSocket server of the Foxglove protocol (the
//! `foxglove` SDK's, subprotocol `foxglove.sdk.v1`, the successor of `foxglove.websocket.v1`) on
//! `foxglove.listen`, with exactly the channel of the MCAP recordings: topic [`TELEMETRY_TOPIC`],
//! schema [`TELEMETRY_SCHEMA_NAME`] ([`telemetry_json_schema`], `jsonschema`), messages
//! [`encode_json`] (`json`). A layout made for a recording shows the live robot unchanged
//! (config/foxglove/hiprehab.layout.json).
//!
//! * **Rate**: the newest sample of every period of `1 / foxglove.rate_hz` is sent at the
//!   period's end (latency at most one period); the older ones of the period are counted as
//!   `decimated`. Samples lost because the view fell behind the hub's ring are `lagged`, apart.
//!   Nothing is encoded while no client subscribes (`unwatched`).
//! * **Time**: `log_time` is Unix-epoch ns, mapped from the sample's CLOCK_MONOTONIC
//!   `timestamp_ns` by [`EpochClock`] (taken once at start), as the logger stamps its recordings;
//!   `timestamp_ns` stays monotonic in the message.
//! * **Bounded**: each client's queue holds [`BACKLOG_S`] of messages; the SDK drops a slow
//!   client's oldest messages (not counted here: the SDK does not report them) and never blocks
//!   the view. The view only sends: no client publishing, no services, no parameters.
//! * **No events channel**: the logger's events ([`hiprehab_log::record::EVENTS_TOPIC`]) are its
//!   own gaps and restarts, which have no live equivalent; state and faults are fields of the
//!   telemetry (`state_name`, `faults`), plotted from it.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{PartialMetadata, RawChannel, Schema};
use hiprehab_log::mcap_io::EpochClock;
use hiprehab_log::record::{
    encode_json, telemetry_json_schema, TELEMETRY_SCHEMA_NAME, TELEMETRY_TOPIC,
};
use hiprehab_shm::Telemetry;

/// Seconds of messages at `rate_hz` a client's queue holds.
pub const BACKLOG_S: f64 = 2.0;

/// The view's counters (`/api/stats` under `foxglove`, and the exit report).
#[derive(Debug, Default)]
pub struct ViewCounters {
    /// Samples received from the hub.
    pub received: AtomicU64,
    /// Messages sent (each to every subscribed client).
    pub sent: AtomicU64,
    /// Samples left out by the rate: a newer one came in the same period.
    pub decimated: AtomicU64,
    /// Samples due while no client subscribed (not encoded).
    pub unwatched: AtomicU64,
    /// Samples lost because the view fell behind the hub's ring.
    pub lagged: AtomicU64,
    /// Connected clients.
    pub clients: AtomicU64,
    /// Subscriptions to the telemetry channel.
    pub subscriptions: AtomicU64,
}

impl ViewCounters {
    /// The counters as JSON.
    pub fn to_json(&self) -> serde_json::Value {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        serde_json::json!({
            "received": g(&self.received),
            "sent": g(&self.sent),
            "decimated": g(&self.decimated),
            "unwatched": g(&self.unwatched),
            "lagged": g(&self.lagged),
            "clients": g(&self.clients),
            "subscriptions": g(&self.subscriptions),
        })
    }
}

/// Keeps the clients and subscriptions gauges.
struct Gauges(Arc<ViewCounters>);

/// One less, never below 0 (a client refused while the server stops is unregistered without
/// having been registered).
fn decrement(a: &AtomicU64) {
    let _ = a.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |n| n.checked_sub(1));
}

impl ServerListener for Gauges {
    fn on_client_connect(&self) {
        self.0.clients.fetch_add(1, Ordering::Relaxed);
    }
    fn on_client_disconnect(&self) {
        decrement(&self.0.clients);
    }
    fn on_subscribe(&self, _client: Client, _channel: ChannelView<'_>) {
        self.0.subscriptions.fetch_add(1, Ordering::Relaxed);
    }
    fn on_unsubscribe(&self, _client: Client, _channel: ChannelView<'_>) {
        decrement(&self.0.subscriptions);
    }
}

/// The newest sample of the current period.
#[derive(Default)]
struct Decimator {
    pending: Option<Telemetry>,
}

impl Decimator {
    /// A sample came in; returns whether it replaced an unsent one (decimated).
    fn offer(&mut self, t: Telemetry) -> bool {
        self.pending.replace(t).is_some()
    }

    /// The period ended: the sample to send, if one came in it.
    fn take(&mut self) -> Option<Telemetry> {
        self.pending.take()
    }
}

/// The telemetry channel of the recordings, in `ctx`.
fn telemetry_channel(ctx: &Arc<foxglove::Context>) -> Result<Arc<RawChannel>> {
    let schema = serde_json::to_vec(&telemetry_json_schema())?;
    ctx.channel_builder(TELEMETRY_TOPIC)
        .message_encoding("json")
        .schema(Schema::new(TELEMETRY_SCHEMA_NAME, "jsonschema", schema))
        .build_raw()
        .context("the telemetry channel")
}

/// Serve the live view on `foxglove.listen` until `shutdown`.
pub async fn serve(bridge: Arc<crate::Bridge>, mut shutdown: crate::Shutdown) -> Result<()> {
    let cfg = bridge.config.foxglove.clone();
    let counters = Arc::new(ViewCounters::default());
    {
        let c = counters.clone();
        bridge.register_stats("foxglove", Box::new(move || c.to_json()));
    }
    // a context of its own: nothing else of the process logs into the view
    let ctx = foxglove::Context::new();
    let channel = telemetry_channel(&ctx)?;
    let host = match cfg.listen {
        std::net::SocketAddr::V4(a) => a.ip().to_string(),
        std::net::SocketAddr::V6(a) => format!("[{}]", a.ip()),
    };
    let backlog = (cfg.rate_hz * BACKLOG_S).ceil().clamp(16.0, 1024.0) as usize;
    let server = ctx
        .websocket_server()
        .name("hiprehab-bridge")
        .bind(host, cfg.listen.port())
        .message_backlog_size(backlog)
        .listener(Arc::new(Gauges(counters.clone())))
        .start()
        .await
        .with_context(|| format!("foxglove.listen: cannot serve on {}", cfg.listen))?;
    eprintln!(
        "hiprehab-bridge: Foxglove live view on ws://{}:{} ({} Hz)",
        cfg.listen.ip(),
        server.port(),
        cfg.rate_hz
    );
    let epoch = EpochClock::now();
    let mut rx = bridge.hub.subscribe();
    let mut period = tokio::time::interval(Duration::from_secs_f64(1.0 / cfg.rate_hz));
    period.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut decimator = Decimator::default();
    let mut json = Vec::with_capacity(8192);
    loop {
        tokio::select! {
            _ = shutdown.wait_for(|stop| *stop) => break,
            t = rx.recv() => {
                counters.lagged.store(rx.lagged, Ordering::Relaxed);
                let Some(t) = t else { break };
                counters.received.fetch_add(1, Ordering::Relaxed);
                if decimator.offer(t) {
                    counters.decimated.fetch_add(1, Ordering::Relaxed);
                }
            }
            _ = period.tick() => {
                let Some(t) = decimator.take() else { continue };
                if !channel.has_sinks() {
                    counters.unwatched.fetch_add(1, Ordering::Relaxed);
                    continue;
                }
                encode_json(&t, &mut json);
                channel.log_with_meta(
                    &json,
                    PartialMetadata::with_log_time(epoch.epoch_ns(t.timestamp_ns)),
                );
                counters.sent.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
    server.stop().wait().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_sample_of_a_period_is_sent_the_others_counted() {
        let mut d = Decimator::default();
        let s = |cycle| Telemetry {
            cycle,
            ..Telemetry::default()
        };
        assert!(d.take().is_none(), "nothing came: nothing to send");
        assert!(!d.offer(s(1)));
        assert!(d.offer(s(2)));
        assert!(d.offer(s(3)));
        assert_eq!(d.take().map(|t| t.cycle), Some(3));
        assert!(d.take().is_none(), "a sample is sent once");
        assert!(!d.offer(s(4)));
        assert_eq!(d.take().map(|t| t.cycle), Some(4));
    }

    #[test]
    fn the_channel_is_the_recordings() {
        let ctx = foxglove::Context::new();
        let ch = telemetry_channel(&ctx).unwrap();
        assert_eq!(ch.topic(), TELEMETRY_TOPIC);
        assert_eq!(ch.message_encoding(), "json");
        let schema = ch.schema().unwrap();
        assert_eq!(
            (schema.name.as_str(), schema.encoding.as_str()),
            (TELEMETRY_SCHEMA_NAME, "jsonschema")
        );
        let v: serde_json::Value = serde_json::from_slice(&schema.data).unwrap();
        assert_eq!(v, telemetry_json_schema());
    }
}
