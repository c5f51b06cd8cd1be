//! Enable, disable, reset and E-stop: each one request to the daemon's control service
//! ([`crate::Hub::control`]), answered with the daemon's own verdict (accepted, state, faults,
//! error, message), so its rules hold and the page shows a refusal as the daemon gave it.
//!
//! The E-stop is never blocked by a rule of the console: it needs only the token. When the
//! daemon has not answered within [`ESTOP_DAEMON_WAIT`] (frozen, gone, the control queue full),
//! the trip also goes to motor-io's E-stop socket ([`hiprehab_shm::estop::send`], as
//! `hiprehab estop` does), which brakes every motor without the daemon.

use std::time::Duration;

use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use hiprehab_shm::estop::EstopRequest;
use hiprehab_shm::{error_code, ControlCommand, ControlResponse};
use serde_json::{json, Value};

use super::{bump, Shared};

/// How long the E-stop waits for the daemon before it also uses motor-io's E-stop socket.
pub const ESTOP_DAEMON_WAIT: Duration = Duration::from_millis(200);
/// The longest wait for any daemon answer (the hub's queue plus its own time-out).
const ANSWER_WAIT: Duration = Duration::from_secs(2);
/// Between motor-io's release request and the daemon's Reset (motor-io releases at the daemon's
/// next command and the daemon sees it in the feedback after; `hiprehab reset` waits the same).
const RELEASE_SETTLE: Duration = Duration::from_millis(30);

/// The daemon's answer as the page's JSON.
pub(crate) fn answer_json(command: ControlCommand, r: &ControlResponse) -> Value {
    json!({
        "command": command.as_str(),
        "accepted": r.is_accepted(),
        "state": hiprehab_log::record::state_name(r.state),
        "faults": r.fault_names().collect::<Vec<_>>(),
        "error": (r.error_code != error_code::NONE).then(|| error_code::name(r.error_code)),
        "message": r.message(),
        "cycle": r.cycle,
    })
}

/// One request to the daemon, counted; `Err` when it was not answered.
pub(crate) async fn ask(c: &Shared, command: ControlCommand) -> anyhow::Result<ControlResponse> {
    bump(&c.counters.control_requests);
    let answer = match tokio::time::timeout(ANSWER_WAIT, c.bridge.hub.control(command)).await {
        Ok(a) => a,
        Err(_) => Err(anyhow::anyhow!(
            "hiprehabd did not answer within {} ms",
            ANSWER_WAIT.as_millis()
        )),
    };
    match &answer {
        Ok(r) if !r.is_accepted() => bump(&c.counters.control_refused_by_daemon),
        Ok(_) => {}
        Err(_) => bump(&c.counters.control_unanswered),
    }
    answer
}

fn respond(command: ControlCommand, answer: anyhow::Result<ControlResponse>) -> Response {
    match answer {
        Ok(r) => {
            let status = if r.is_accepted() {
                StatusCode::OK
            } else {
                StatusCode::CONFLICT
            };
            (status, Json(answer_json(command, &r))).into_response()
        }
        Err(e) => (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(json!({
                "command": command.as_str(),
                "accepted": false,
                "error": "NoAnswer",
                "message": format!("{e:#}"),
            })),
        )
            .into_response(),
    }
}

pub(crate) async fn enable(State(c): State<Shared>, headers: HeaderMap) -> Response {
    if let Err(r) = c.authorize(&headers) {
        return r;
    }
    let answer = ask(&c, ControlCommand::Enable).await;
    if let Ok(r) = &answer {
        if r.is_accepted() {
            c.deadman.lock().expect("deadman lock").arm(
                "enable",
                tokio::time::Instant::now(),
                r.cycle,
            );
        }
    }
    respond(ControlCommand::Enable, answer)
}

pub(crate) async fn disable(State(c): State<Shared>, headers: HeaderMap) -> Response {
    if let Err(r) = c.authorize(&headers) {
        return r;
    }
    respond(
        ControlCommand::Disable,
        ask(&c, ControlCommand::Disable).await,
    )
}

/// motor-io's E-stop socket of this domain.
fn tell_motor_io(request: EstopRequest) -> anyhow::Result<std::path::PathBuf> {
    let config = hiprehab_shm::config_from_env()?;
    Ok(hiprehab_shm::estop::send(request, &config)?)
}

/// As `hiprehab reset`: motor-io is asked to release its own E-stop latch (it does only at a
/// fresh, not-enabled command of the daemon; nothing happens when it is not latched), then the
/// daemon gets its one Reset.
pub(crate) async fn reset(State(c): State<Shared>, headers: HeaderMap) -> Response {
    if let Err(r) = c.authorize(&headers) {
        return r;
    }
    if tell_motor_io(EstopRequest::ReleaseRequest).is_ok() {
        tokio::time::sleep(RELEASE_SETTLE).await;
    }
    respond(ControlCommand::Reset, ask(&c, ControlCommand::Reset).await)
}

pub(crate) async fn estop(State(c): State<Shared>, headers: HeaderMap) -> Response {
    if let Err(r) = c.authorize(&headers) {
        return r;
    }
    let daemon = ask(&c, ControlCommand::EStop);
    tokio::pin!(daemon);
    let (answer, direct) = match tokio::time::timeout(ESTOP_DAEMON_WAIT, &mut daemon).await {
        Ok(Ok(r)) => (Ok(r), None),
        Ok(Err(e)) => (Err(e), Some(tell_motor_io(EstopRequest::Trip))),
        Err(_) => {
            let direct = tell_motor_io(EstopRequest::Trip);
            (daemon.await, Some(direct))
        }
    };
    if direct.is_some() {
        bump(&c.counters.estop_direct);
    }
    // the session's planner has nothing left to do (after the stop, never before it)
    c.session.interrupt();
    let direct_ok = matches!(direct, Some(Ok(_)));
    let mut body = match &answer {
        Ok(r) => answer_json(ControlCommand::EStop, r),
        Err(e) => json!({
            "command": "estop",
            "accepted": false,
            "error": "NoAnswer",
            "message": format!("{e:#}"),
        }),
    };
    match &direct {
        None => {}
        Some(Ok(path)) => {
            body["accepted"] = json!(true);
            body["direct"] = json!(format!(
                "motor-io's E-stop socket {} took the stop: every motor braked and latched until reset",
                path.display()
            ));
        }
        Some(Err(e)) => {
            body["direct"] = json!(format!("motor-io's E-stop socket not reached: {e:#}"))
        }
    }
    let status = match (&answer, direct_ok) {
        (Ok(r), _) if r.is_accepted() => StatusCode::OK,
        (_, true) => StatusCode::OK,
        (Ok(_), false) => StatusCode::CONFLICT,
        (Err(_), false) => StatusCode::SERVICE_UNAVAILABLE,
    };
    (status, Json(body)).into_response()
}
