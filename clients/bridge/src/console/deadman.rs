//! The dead-man rule (docs/BRIDGE.md §5): a robot enabled, or a session started, from the console
//! stays under an authenticated console's heartbeat.
//!
//! The console **arms** on an accepted Enable and on a session start (either resets the
//! heartbeat clock). While armed, an authenticated `POST /api/heartbeat` must arrive at least
//! every `console.deadman_timeout_ms` (the page sends one every 250 ms; any authenticated console
//! counts). When none has, the bridge **trips**: it stops the session's planner (SIGINT: its
//! smooth stop, waited for up to [`SESSION_STOP_WAIT`]), then sends Disable, counts the trip
//! and keeps its report for the page. It **disarms** after a trip, and when no session of the
//! console runs and the daemon is seen not Enabled after the arming (disabled, faulted, E-stop,
//! from anywhere). A console that stops (the bridge exits) trips an armed dead-man first.

use std::time::Duration;

use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use axum::Json;
use hiprehab_shm::{ControlCommand, State as DaemonState};
use serde_json::{json, Value};
use tokio::time::Instant;

use super::{bump, Shared};

/// How often the watcher checks the rule.
pub const CHECK_PERIOD: Duration = Duration::from_millis(50);
/// How long a trip waits for the session's planner to finish its smooth stop before Disable.
pub const SESSION_STOP_WAIT: Duration = Duration::from_secs(2);

#[derive(Debug, Clone, Copy)]
struct Arm {
    by: &'static str,
    after_cycle: u64,
}

/// What the rule asks for now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Nothing.
    Idle,
    /// The daemon left Enabled and no session runs: stop watching.
    Disarm,
    /// No heartbeat for the time-out: stop the session, disable.
    Trip,
}

/// The rule's state (pure: the caller gives the time).
#[derive(Debug)]
pub struct Deadman {
    timeout: Duration,
    armed: Option<Arm>,
    last_heartbeat: Option<Instant>,
    trips: u64,
    last_trip: Option<String>,
}

impl Deadman {
    /// A disarmed rule with `timeout`.
    pub fn new(timeout: Duration) -> Self {
        Deadman {
            timeout,
            armed: None,
            last_heartbeat: None,
            trips: 0,
            last_trip: None,
        }
    }

    /// Arm (`by`: "enable" or "session"); the daemon's answer came at `cycle`. The arming
    /// request counts as a heartbeat.
    pub fn arm(&mut self, by: &'static str, now: Instant, cycle: u64) {
        self.armed = Some(Arm {
            by,
            after_cycle: cycle,
        });
        self.last_heartbeat = Some(now);
    }

    /// An authenticated heartbeat.
    pub fn heartbeat(&mut self, now: Instant) {
        self.last_heartbeat = Some(now);
    }

    /// The verdict at `now`, given the newest telemetry `(cycle, state)` and whether the
    /// console's session runs.
    pub fn check(
        &self,
        now: Instant,
        daemon: Option<(u64, Option<DaemonState>)>,
        session_running: bool,
    ) -> Verdict {
        let Some(arm) = self.armed else {
            return Verdict::Idle;
        };
        let silent = self
            .last_heartbeat
            .is_none_or(|h| now.saturating_duration_since(h) > self.timeout);
        if silent {
            return Verdict::Trip;
        }
        match daemon {
            Some((cycle, state))
                if !session_running
                    && cycle > arm.after_cycle
                    && state != Some(DaemonState::Enabled) =>
            {
                Verdict::Disarm
            }
            _ => Verdict::Idle,
        }
    }

    /// Stop watching.
    pub fn disarm(&mut self) {
        self.armed = None;
    }

    /// A trip begins (`why`): disarmed and counted at once, so the page sees it while the
    /// session stops; [`Deadman::trip_done`] adds what the stop did.
    pub fn trip_begins(&mut self, why: &str) {
        self.armed = None;
        self.trips += 1;
        self.last_trip = Some(format!("{why}; stopping the session and disabling"));
    }

    /// The trip's full report.
    pub fn trip_done(&mut self, report: String) {
        self.last_trip = Some(report);
    }

    /// The rule's state for the page.
    pub fn to_json(&self, now: Instant) -> Value {
        json!({
            "armed": self.armed.is_some(),
            "armed_by": self.armed.map(|a| a.by),
            "timeout_ms": self.timeout.as_millis() as u64,
            "heartbeat_age_ms": self.last_heartbeat.map(|h| now.saturating_duration_since(h).as_millis() as u64),
            "trips": self.trips,
            "last_trip": self.last_trip,
        })
    }
}

/// `POST /api/heartbeat` (token required): answers the rule's state.
pub(crate) async fn heartbeat(State(c): State<Shared>, headers: HeaderMap) -> Response {
    if let Err(r) = c.authorize(&headers) {
        return r;
    }
    bump(&c.counters.heartbeats);
    let now = Instant::now();
    let mut d = c.deadman.lock().expect("deadman lock");
    d.heartbeat(now);
    Json(d.to_json(now)).into_response()
}

fn daemon_now(c: &Shared) -> Option<(u64, Option<DaemonState>)> {
    let latest = *c.bridge.hub.latest().borrow();
    latest.map(|t| (t.cycle, t.state()))
}

/// Stop the session (smoothly, bounded), then Disable; the report, kept for the page, says what
/// happened.
async fn trip(c: &Shared, why: &str) {
    bump(&c.counters.deadman_trips);
    c.deadman.lock().expect("deadman lock").trip_begins(why);
    let mut report = why.to_string();
    if let Some(exit) = c.session.stop_and_wait(SESSION_STOP_WAIT).await {
        report.push_str(&format!("; session stopped ({exit})"));
    }
    match super::control::ask(c, ControlCommand::Disable).await {
        Ok(r) if r.is_accepted() => report.push_str("; Disable accepted"),
        Ok(r) => report.push_str(&format!(
            "; Disable refused ({}: {})",
            hiprehab_shm::error_code::name(r.error_code),
            r.message()
        )),
        Err(e) => report.push_str(&format!("; Disable not answered: {e:#}")),
    }
    eprintln!("hiprehab-bridge: console dead-man: {report}");
    c.deadman.lock().expect("deadman lock").trip_done(report);
}

/// The watcher: applies the rule every [`CHECK_PERIOD`] until `shutdown`.
pub(crate) async fn watch(c: Shared, mut shutdown: crate::Shutdown) {
    let mut tick = tokio::time::interval(CHECK_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = shutdown.wait_for(|s| *s) => return,
            _ = tick.tick() => {}
        }
        let now = Instant::now();
        let verdict =
            c.deadman
                .lock()
                .expect("deadman lock")
                .check(now, daemon_now(&c), c.session.running());
        match verdict {
            Verdict::Idle => {}
            Verdict::Disarm => c.deadman.lock().expect("deadman lock").disarm(),
            Verdict::Trip => {
                let timeout = c.bridge.config.console.deadman_timeout_ms;
                let why = format!("no heartbeat from an authenticated console for {timeout} ms");
                trip(&c, &why).await;
            }
        }
    }
}

/// The bridge is stopping: an armed dead-man trips now (nobody will watch after this).
pub(crate) async fn on_exit(c: &Shared) {
    let armed = c.deadman.lock().expect("deadman lock").armed.is_some();
    if armed || c.session.running() {
        trip(c, "the bridge is stopping").await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arms_trips_and_disarms_by_the_rule() {
        let t0 = Instant::now();
        let ms = |n| t0 + Duration::from_millis(n);
        let enabled = Some((100, Some(DaemonState::Enabled)));
        let mut d = Deadman::new(Duration::from_millis(500));
        assert_eq!(
            d.check(ms(10_000), enabled, false),
            Verdict::Idle,
            "disarmed: no rule"
        );
        d.arm("enable", t0, 90);
        assert_eq!(d.check(ms(400), enabled, false), Verdict::Idle);
        d.heartbeat(ms(400));
        assert_eq!(
            d.check(ms(800), enabled, false),
            Verdict::Idle,
            "the heartbeat renewed it"
        );
        assert_eq!(d.check(ms(901), enabled, false), Verdict::Trip);
        // the daemon's answer predates the state change: an older Disabled sample does not disarm
        let old = Some((90, Some(DaemonState::Disabled)));
        assert_eq!(d.check(ms(800), old, false), Verdict::Idle);
        let left = Some((101, Some(DaemonState::Fault)));
        assert_eq!(d.check(ms(800), left, false), Verdict::Disarm);
        // a running session keeps it armed whatever the daemon does
        assert_eq!(d.check(ms(800), left, true), Verdict::Idle);
        assert_eq!(d.check(ms(901), left, true), Verdict::Trip);
        d.trip_begins("no heartbeat");
        assert_eq!(
            d.check(ms(5_000), enabled, true),
            Verdict::Idle,
            "a trip disarms"
        );
        d.trip_done("no heartbeat; Disable accepted".into());
        let v = d.to_json(ms(1_000));
        assert_eq!(
            (v["armed"].clone(), v["trips"].clone()),
            (json!(false), json!(1))
        );
        assert_eq!(v["last_trip"], "no heartbeat; Disable accepted");
        assert_eq!(v["heartbeat_age_ms"], 600);
    }
}
