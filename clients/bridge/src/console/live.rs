//! `GET /api/live`: a WebSocket of JSON frames at `console.rate_hz`, one per period that brought
//! telemetry (and one at least every [`KEEPALIVE`], so the console's own state still arrives
//! without a daemon). Each client drains its own [`crate::hub::TelemetryRx`] every period and
//! sends the newest sample ([`super::view::telemetry_json`]) with what the period's samples had
//! at worst (`period`: samples, the largest wake-up latency and |tracking error|).
//!
//! Bounded: at most [`MAX_LIVE_CLIENTS`] at once (more are answered 503, counted); one frame in
//! flight per client — a period whose frame cannot be written because the previous one still is
//! is dropped and counted, and a client that takes longer than [`SEND_TIMEOUT`] for one frame is
//! disconnected. Samples a client loses to the hub's ring are counted too.

use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde_json::json;

use super::{bump, refusal, Shared};

/// Live clients served at once.
pub const MAX_LIVE_CLIENTS: u64 = 8;
/// The longest a frame may take to be written before the client is dropped.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(2);
/// A frame at least this often, telemetry or not.
pub const KEEPALIVE: Duration = Duration::from_millis(500);

/// One place of [`MAX_LIVE_CLIENTS`], given back when dropped (also when the upgrade never
/// completes and the connection's closure is dropped unrun).
struct Place(Shared);

impl Drop for Place {
    fn drop(&mut self) {
        self.0.counters.live_clients.fetch_sub(1, Ordering::Relaxed);
    }
}

/// `GET /api/live`.
pub(crate) async fn upgrade(State(c): State<Shared>, ws: WebSocketUpgrade) -> Response {
    let counters = &c.counters;
    let now = counters.live_clients.fetch_add(1, Ordering::Relaxed);
    let place = Place(c.clone());
    if now >= MAX_LIVE_CLIENTS {
        drop(place);
        bump(&counters.live_refused);
        return refusal(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("{MAX_LIVE_CLIENTS} live clients are connected already"),
        );
    }
    ws.on_upgrade(move |socket| async move {
        serve_client(&place.0, socket).await;
        drop(place);
    })
    .into_response()
}

async fn serve_client(c: &Shared, mut socket: WebSocket) {
    let mut shutdown = c.shutdown.clone();
    let mut rx = c.bridge.hub.subscribe();
    let period = Duration::from_secs_f64(1.0 / c.bridge.config.console.rate_hz);
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_sent = tokio::time::Instant::now();
    let mut last_tick = tokio::time::Instant::now();
    loop {
        tokio::select! {
            _ = shutdown.wait_for(|s| *s) => break,
            m = socket.recv() => match m {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => break,
                Some(Ok(_)) => continue,
            },
            _ = tick.tick() => {
                // periods that passed while the previous frame was being written
                let now = tokio::time::Instant::now();
                let periods = (now.saturating_duration_since(last_tick).as_secs_f64()
                    / period.as_secs_f64())
                .round() as u64;
                if periods > 1 {
                    c.counters.live_frames_dropped.fetch_add(periods - 1, Ordering::Relaxed);
                }
                last_tick = now;
            }
        }
        let mut newest = None;
        let (mut samples, mut wake_max_ns, mut e_max_rad) = (0u64, 0u64, 0f64);
        let lagged_before = rx.lagged;
        while let Some(t) = rx.try_recv() {
            samples += 1;
            wake_max_ns = wake_max_ns.max(t.wake_latency_ns);
            for slot in hiprehab_shm::active_motor_slots(t.leg_mask) {
                e_max_rad = e_max_rad.max(t.motors[slot].e_rad.abs());
            }
            newest = Some(t);
        }
        if rx.lagged > lagged_before {
            c.counters
                .live_telemetry_lagged
                .fetch_add(rx.lagged - lagged_before, Ordering::Relaxed);
        }
        if newest.is_none() && last_sent.elapsed() < KEEPALIVE {
            continue;
        }
        let frame = json!({
            "telemetry": newest.map(|t| super::view::telemetry_json(&t, hiprehab_shm::now_ns())),
            "period": {
                "samples": samples,
                "wake_latency_max_us": wake_max_ns as f64 / 1e3,
                "e_max_deg": e_max_rad.to_degrees(),
            },
            "console": c.status_json(),
        });
        match tokio::time::timeout(
            SEND_TIMEOUT,
            socket.send(Message::Text(frame.to_string().into())),
        )
        .await
        {
            Ok(Ok(())) => bump(&c.counters.live_frames_sent),
            // closed, or too slow for SEND_TIMEOUT: drop the client
            _ => break,
        }
        last_sent = tokio::time::Instant::now();
    }
}
