//! The operator console in the browser (docs/BRIDGE.md §5): one page, its live stream and a small
//! HTTP API on `console.listen`, every action through the daemon's control service.
//!
//! | route | token | what |
//! | --- | --- | --- |
//! | `GET /`, `/console.js`, `/console.css` | no | the page (embedded in the binary, no build step) |
//! | `GET /api/state` | no | the newest telemetry (`view.rs`) and the console's own state |
//! | `GET /api/live` | no | WebSocket: the same JSON at `console.rate_hz` (`live.rs`) |
//! | `GET /api/sessions` | no | the `*.toml` files of `console.sessions_dir` |
//! | `GET /api/stats` | no | every service's counters ([`crate::Bridge::stats`]) |
//! | `POST /api/enable`, `/api/disable`, `/api/reset`, `/api/estop` | yes | one control request each (`control.rs`) |
//! | `POST /api/heartbeat` | yes | the dead-man heartbeat (`deadman.rs`) |
//! | `POST /api/session/start` (`{"session": "<file>.toml"}`), `/api/session/stop` | yes | the planner child (`session.rs`) |
//!
//! Control needs `Authorization: Bearer <token>`, the scheme in any case (RFC 7235), the token
//! exactly ([`crate::Bridge::token_matches`]): a missing or wrong token is answered 401 and
//! counted, and with no token configured every control request is answered 403. The token
//! travels in a header, never in a cookie, so another web page the operator's browser opens
//! cannot send a request with it.

mod control;
mod deadman;
mod live;
mod session;
mod view;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::{json, Value};

pub use live::MAX_LIVE_CLIENTS;

/// The console's counters (`/api/stats` under `"console"`).
#[derive(Debug, Default)]
pub struct ConsoleCounters {
    /// Control requests (enable, disable, reset, E-stop, heartbeat, session) refused for a
    /// missing or wrong token (401).
    pub auth_refused: AtomicU64,
    /// Control requests refused because no token is configured (403).
    pub control_forbidden: AtomicU64,
    /// Control requests sent to the daemon.
    pub control_requests: AtomicU64,
    /// Of those, refused by the daemon's rules.
    pub control_refused_by_daemon: AtomicU64,
    /// Of those, not answered (no daemon, queue full, time-out).
    pub control_unanswered: AtomicU64,
    /// E-stops also sent to motor-io's E-stop socket because the daemon did not answer in time.
    pub estop_direct: AtomicU64,
    /// Heartbeats received from an authenticated console.
    pub heartbeats: AtomicU64,
    /// Dead-man trips (session stopped and Disable sent for want of a heartbeat).
    pub deadman_trips: AtomicU64,
    /// Sessions started (planner spawned).
    pub sessions_started: AtomicU64,
    /// Session starts refused (one running, unknown file, spawn failed).
    pub sessions_refused: AtomicU64,
    /// Live clients connected now.
    pub live_clients: AtomicU64,
    /// Live connections refused because [`MAX_LIVE_CLIENTS`] live clients were connected.
    pub live_refused: AtomicU64,
    /// Live frames sent.
    pub live_frames_sent: AtomicU64,
    /// Live frames not sent because a client's previous frame was still being written.
    pub live_frames_dropped: AtomicU64,
    /// Telemetry samples a live client lost because it fell behind the hub's ring.
    pub live_telemetry_lagged: AtomicU64,
}

impl ConsoleCounters {
    fn to_json(&self) -> Value {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        json!({
            "auth_refused": g(&self.auth_refused),
            "control_forbidden": g(&self.control_forbidden),
            "control_requests": g(&self.control_requests),
            "control_refused_by_daemon": g(&self.control_refused_by_daemon),
            "control_unanswered": g(&self.control_unanswered),
            "estop_direct": g(&self.estop_direct),
            "heartbeats": g(&self.heartbeats),
            "deadman_trips": g(&self.deadman_trips),
            "sessions_started": g(&self.sessions_started),
            "sessions_refused": g(&self.sessions_refused),
            "live_clients": g(&self.live_clients),
            "live_refused": g(&self.live_refused),
            "live_frames_sent": g(&self.live_frames_sent),
            "live_frames_dropped": g(&self.live_frames_dropped),
            "live_telemetry_lagged": g(&self.live_telemetry_lagged),
        })
    }
}

pub(crate) fn bump(a: &AtomicU64) {
    a.fetch_add(1, Ordering::Relaxed);
}

/// What every handler of the console shares.
pub(crate) struct Console {
    bridge: Arc<crate::Bridge>,
    counters: Arc<ConsoleCounters>,
    deadman: Mutex<deadman::Deadman>,
    session: session::Sessions,
    shutdown: crate::Shutdown,
}

type Shared = Arc<Console>;

impl Console {
    /// The console's own state, for `/api/state` and every live frame.
    fn status_json(&self) -> Value {
        let c = &self.bridge.config.console;
        json!({
            "token_configured": self.bridge.token.is_some(),
            "rate_hz": c.rate_hz,
            "deadman": self.deadman.lock().expect("deadman lock").to_json(tokio::time::Instant::now()),
            "session": self.session.to_json(),
        })
    }

    /// `/api/state`'s body: the newest telemetry (`null` before the first) and the console.
    fn state_json(&self) -> Value {
        let latest = *self.bridge.hub.latest().borrow();
        json!({
            "telemetry": latest.map(|t| view::telemetry_json(&t, hiprehab_shm::now_ns())),
            "console": self.status_json(),
        })
    }

    /// The token rule of every control route: `Err(response)` when the request may not control.
    fn authorize(&self, headers: &HeaderMap) -> Result<(), Response> {
        if self.bridge.token.is_none() {
            bump(&self.counters.control_forbidden);
            return Err(refusal(
                StatusCode::FORBIDDEN,
                "this bridge has no operator token (token_file is not set in its configuration): the console is view-only",
            ));
        }
        let Some(what) = token_refusal(headers, |t| self.bridge.token_matches(t)) else {
            return Ok(());
        };
        bump(&self.counters.auth_refused);
        let mut r = refusal(StatusCode::UNAUTHORIZED, what);
        r.headers_mut()
            .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        Err(r)
    }
}

/// Why `headers` may not control (`None`: they may), `matches` judging the presented token.
fn token_refusal(headers: &HeaderMap, matches: impl Fn(&str) -> bool) -> Option<&'static str> {
    let presented = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(bearer_token);
    match presented {
        Some(t) if matches(t) => None,
        Some(_) => Some("the operator token is wrong"),
        None => Some("control needs the operator token (Authorization: Bearer <token>)"),
    }
}

/// The token of an `Authorization` value `Bearer <token>`: the scheme in any case (RFC 7235
/// §2.1), one or more spaces, the token as sent (RFC 6750 §2.1). `None` for another scheme or
/// no token.
fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.split_once(' ')?;
    let token = token.trim_start_matches(' ');
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

/// A refusal as JSON: `{"accepted": false, "error": <status>, "message": …}`.
pub(crate) fn refusal(status: StatusCode, message: impl Into<String>) -> Response {
    (
        status,
        Json(json!({
            "accepted": false,
            "error": status.canonical_reason().unwrap_or("refused"),
            "message": message.into(),
        })),
    )
        .into_response()
}

const INDEX_HTML: &str = include_str!("../web/index.html");
const CONSOLE_JS: &str = include_str!("../web/console.js");
const CONSOLE_CSS: &str = include_str!("../web/console.css");

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-store"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
            // the page may not be framed (a hidden Enable under another site's button)
            (header::X_FRAME_OPTIONS, "DENY"),
            (
                header::CONTENT_SECURITY_POLICY,
                "default-src 'self'; frame-ancestors 'none'",
            ),
        ],
        body,
    )
        .into_response()
}

fn router(console: Shared) -> Router {
    Router::new()
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", INDEX_HTML) }),
        )
        .route(
            "/console.js",
            get(|| async { asset("text/javascript; charset=utf-8", CONSOLE_JS) }),
        )
        .route(
            "/console.css",
            get(|| async { asset("text/css; charset=utf-8", CONSOLE_CSS) }),
        )
        // the browser asks for it; nothing to show
        .route("/favicon.ico", get(|| async { StatusCode::NO_CONTENT }))
        .route(
            "/api/state",
            get(|c: axum::extract::State<Shared>| async move { Json(c.state_json()) }),
        )
        .route(
            "/api/stats",
            get(|c: axum::extract::State<Shared>| async move { Json(c.bridge.stats()) }),
        )
        .route("/api/sessions", get(session::list))
        .route("/api/live", get(live::upgrade))
        .route("/api/enable", post(control::enable))
        .route("/api/disable", post(control::disable))
        .route("/api/reset", post(control::reset))
        .route("/api/estop", post(control::estop))
        .route("/api/heartbeat", post(deadman::heartbeat))
        .route("/api/session/start", post(session::start))
        .route("/api/session/stop", post(session::stop))
        .with_state(console)
}

/// Serve the console on `console.listen` until `shutdown`. On the way out an armed dead-man
/// acts as if the heartbeats had stopped (the session's planner stopped, Disable sent): a robot
/// enabled from the console is never left running without it.
pub async fn serve(
    bridge: Arc<crate::Bridge>,
    mut shutdown: crate::Shutdown,
) -> anyhow::Result<()> {
    let counters = Arc::new(ConsoleCounters::default());
    {
        let counters = counters.clone();
        bridge.register_stats("console", Box::new(move || counters.to_json()));
    }
    let cfg = &bridge.config.console;
    let console = Arc::new(Console {
        deadman: Mutex::new(deadman::Deadman::new(Duration::from_millis(
            cfg.deadman_timeout_ms,
        ))),
        session: session::Sessions::default(),
        counters,
        bridge: bridge.clone(),
        shutdown: shutdown.clone(),
    });
    let listener = tokio::net::TcpListener::bind(cfg.listen)
        .await
        .with_context(|| format!("binding console.listen {}", cfg.listen))?;
    let addr = listener.local_addr().context("the console's address")?;
    eprintln!("hiprehab-bridge: console on http://{addr}/");
    let watcher = tokio::spawn(deadman::watch(console.clone(), shutdown.clone()));
    let reaper = tokio::spawn(session::reap(console.clone(), shutdown.clone()));
    let served = axum::serve(listener, router(console.clone()))
        .with_graceful_shutdown(async move {
            let _ = shutdown.wait_for(|stop| *stop).await;
        })
        .await
        .context("serving the console");
    let _ = watcher.await;
    let _ = reaper.await;
    deadman::on_exit(&console).await;
    served
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refusal_of(authorization: Option<&str>) -> Option<&'static str> {
        let mut headers = HeaderMap::new();
        if let Some(v) = authorization {
            headers.insert(header::AUTHORIZATION, HeaderValue::from_str(v).unwrap());
        }
        token_refusal(&headers, |t| t == "s3cret")
    }

    #[test]
    fn the_scheme_is_case_insensitive_and_the_token_exact() {
        for ok in [
            "Bearer s3cret",
            "bearer s3cret",
            "BEARER s3cret",
            "bEaReR   s3cret",
        ] {
            assert_eq!(refusal_of(Some(ok)), None, "{ok}");
        }
        for wrong in [
            "Bearer S3CRET",
            "bearer s3cre",
            "Bearer s3cret ",
            "Bearer s3cret2",
        ] {
            let why = refusal_of(Some(wrong)).unwrap_or_else(|| panic!("{wrong} accepted"));
            assert!(why.contains("wrong"), "{wrong}: {why}");
        }
        let missing = [
            None,
            Some("s3cret"),
            Some("Bearer"),
            Some("Bearer "),
            Some("Bearers3cret"),
            Some("Basic s3cret"),
            Some("Basic czNjcmV0"),
        ];
        for m in missing {
            let why = refusal_of(m).unwrap_or_else(|| panic!("{m:?} accepted"));
            assert!(why.contains("needs the operator token"), "{m:?}: {why}");
        }
    }
}
