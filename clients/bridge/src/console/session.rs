//! Sessions from the console: the `*.toml` files of `console.sessions_dir`, and at most one
//! `console.planner_bin --session <file> [--config <console.robot_config>]` child at a time.
//! Stop sends it SIGINT (the planner's smooth stop: its plan brought to rest on the checked
//! path, then it exits 130). Its exit status and the last lines it printed are shown.

use std::collections::VecDeque;
use std::io::BufRead;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};

use super::{bump, refusal, Shared};

/// Lines of the planner's output kept for the page.
pub const OUTPUT_LINES: usize = 20;
/// Characters kept of one output line.
const LINE_CHARS: usize = 300;
/// How often the reaper looks for the planner's exit.
const REAP_PERIOD: Duration = Duration::from_millis(100);

struct Run {
    name: String,
    pid: u32,
    child: Option<Child>,
    exit: Option<String>,
    stop_requested: bool,
    output: Arc<Mutex<VecDeque<String>>>,
}

impl Run {
    /// Reap the child if it has exited (under the lock, so a pid is never signalled after it
    /// was reaped and could be reused).
    fn poll(&mut self) {
        let Some(child) = &mut self.child else { return };
        match child.try_wait() {
            Ok(None) => {}
            Ok(Some(status)) => {
                use std::os::unix::process::ExitStatusExt;
                let what = match (status.code(), status.signal()) {
                    (Some(code), _) => format!("exit code {code}"),
                    (None, Some(sig)) => format!("killed by signal {sig}"),
                    _ => status.to_string(),
                };
                self.exit = Some(if self.stop_requested {
                    format!("{what}, stopped from the console")
                } else {
                    what
                });
                self.child = None;
            }
            Err(e) => {
                self.exit = Some(format!("waiting for the planner: {e}"));
                self.child = None;
            }
        }
    }
}

/// The console's session (the last one, running or finished).
#[derive(Default)]
pub(crate) struct Sessions {
    run: Mutex<Option<Run>>,
}

impl Sessions {
    /// Whether a planner runs now.
    pub fn running(&self) -> bool {
        let mut run = self.run.lock().expect("session lock");
        run.as_mut().is_some_and(|r| {
            r.poll();
            r.child.is_some()
        })
    }

    /// SIGINT to the running planner; `false` when none runs.
    pub fn interrupt(&self) -> bool {
        let mut run = self.run.lock().expect("session lock");
        let Some(r) = run.as_mut() else { return false };
        r.poll();
        if r.child.is_none() {
            return false;
        }
        r.stop_requested = true;
        // SAFETY: kill(2) on our own unreaped child (the lock is held, so its pid is not reused)
        unsafe { libc::kill(r.pid as libc::pid_t, libc::SIGINT) };
        true
    }

    /// Interrupt the running planner and wait up to `wait` for it; `None` when none ran, else
    /// how it ended.
    pub async fn stop_and_wait(&self, wait: Duration) -> Option<String> {
        if !self.interrupt() {
            return None;
        }
        let deadline = tokio::time::Instant::now() + wait;
        while tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
            if !self.running() {
                let run = self.run.lock().expect("session lock");
                return run.as_ref().and_then(|r| r.exit.clone());
            }
        }
        Some(format!(
            "the planner was still running {} ms after SIGINT",
            wait.as_millis()
        ))
    }

    /// The session's state for the page (`null` before the first).
    pub fn to_json(&self) -> Value {
        let mut run = self.run.lock().expect("session lock");
        let Some(r) = run.as_mut() else {
            return Value::Null;
        };
        r.poll();
        let output: Vec<String> = r
            .output
            .lock()
            .expect("output lock")
            .iter()
            .cloned()
            .collect();
        json!({
            "name": r.name,
            "pid": r.pid,
            "running": r.child.is_some(),
            "exit": r.exit,
            "output": output,
        })
    }
}

/// The reaper: notices the planner's exit within [`REAP_PERIOD`] until `shutdown`.
pub(crate) async fn reap(c: Shared, mut shutdown: crate::Shutdown) {
    let mut tick = tokio::time::interval(REAP_PERIOD);
    loop {
        tokio::select! {
            _ = shutdown.wait_for(|s| *s) => return,
            _ = tick.tick() => { c.session.running(); }
        }
    }
}

/// The session files offered: the `*.toml` in `console.sessions_dir`, by name.
fn session_files(c: &Shared) -> Result<Vec<String>, String> {
    let Some(dir) = &c.bridge.config.console.sessions_dir else {
        return Err("console.sessions_dir is not set: no sessions to offer".into());
    };
    let entries = std::fs::read_dir(dir).map_err(|e| format!("reading {}: {e}", dir.display()))?;
    let mut names: Vec<String> = entries
        .flatten()
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| n.ends_with(".toml"))
        .collect();
    names.sort();
    Ok(names)
}

/// `GET /api/sessions`.
pub(crate) async fn list(State(c): State<Shared>) -> Response {
    match session_files(&c) {
        Ok(names) => Json(json!({ "sessions": names })).into_response(),
        Err(message) => Json(json!({ "sessions": [], "message": message })).into_response(),
    }
}

fn keep_lines(from: impl std::io::Read + Send + 'static, into: Arc<Mutex<VecDeque<String>>>) {
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(from).lines() {
            let Ok(line) = line else { break };
            let mut out = into.lock().expect("output lock");
            if out.len() == OUTPUT_LINES {
                out.pop_front();
            }
            out.push_back(line.chars().take(LINE_CHARS).collect());
        }
    });
}

/// `POST /api/session/start` with `{"session": "<file>.toml"}` (token required).
pub(crate) async fn start(State(c): State<Shared>, headers: HeaderMap, body: Bytes) -> Response {
    if let Err(r) = c.authorize(&headers) {
        return r;
    }
    let refuse = |status, message: String| {
        bump(&c.counters.sessions_refused);
        refusal(status, message)
    };
    let name = match serde_json::from_slice::<Value>(&body) {
        Ok(v) => match v["session"].as_str() {
            Some(n) => n.to_string(),
            None => {
                return refuse(
                    StatusCode::BAD_REQUEST,
                    "expected {\"session\": \"<file>.toml\"}".into(),
                )
            }
        },
        Err(e) => return refuse(StatusCode::BAD_REQUEST, format!("not JSON: {e}")),
    };
    let files = match session_files(&c) {
        Ok(f) => f,
        Err(m) => return refuse(StatusCode::NOT_FOUND, m),
    };
    // only a name the list offers: never a path
    if !files.contains(&name) {
        return refuse(
            StatusCode::NOT_FOUND,
            format!("{name:?} is not one of the sessions offered"),
        );
    }
    let cfg = &c.bridge.config.console;
    let path: PathBuf = cfg.sessions_dir.as_ref().expect("listed").join(&name);
    let mut run = c.session.run.lock().expect("session lock");
    if let Some(r) = run.as_mut() {
        r.poll();
        if r.child.is_some() {
            return refuse(
                StatusCode::CONFLICT,
                format!("session {:?} is running: stop it first", r.name),
            );
        }
    }
    let mut cmd = Command::new(&cfg.planner_bin);
    cmd.arg("--session").arg(&path);
    if let Some(robot) = &cfg.robot_config {
        cmd.arg("--config").arg(robot);
    }
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = match cmd.spawn() {
        Ok(ch) => ch,
        Err(e) => {
            return refuse(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("starting {}: {e}", cfg.planner_bin.display()),
            )
        }
    };
    let output = Arc::new(Mutex::new(VecDeque::with_capacity(OUTPUT_LINES)));
    if let Some(out) = child.stdout.take() {
        keep_lines(out, output.clone());
    }
    if let Some(err) = child.stderr.take() {
        keep_lines(err, output.clone());
    }
    let pid = child.id();
    *run = Some(Run {
        name: name.clone(),
        pid,
        child: Some(child),
        exit: None,
        stop_requested: false,
        output,
    });
    drop(run);
    bump(&c.counters.sessions_started);
    let cycle = c.bridge.hub.latest().borrow().map(|t| t.cycle).unwrap_or(0);
    c.deadman
        .lock()
        .expect("deadman lock")
        .arm("session", tokio::time::Instant::now(), cycle);
    eprintln!("hiprehab-bridge: console started session {name:?} (planner pid {pid})");
    Json(json!({
        "accepted": true,
        "message": format!("session {name} started (planner pid {pid}); it waits for Enabled"),
    }))
    .into_response()
}

/// `POST /api/session/stop` (token required): SIGINT to the planner.
pub(crate) async fn stop(State(c): State<Shared>, headers: HeaderMap) -> Response {
    if let Err(r) = c.authorize(&headers) {
        return r;
    }
    if c.session.interrupt() {
        Json(json!({
            "accepted": true,
            "message": "SIGINT sent: the planner brings the plan to rest and exits",
        }))
        .into_response()
    } else {
        refusal(StatusCode::CONFLICT, "no session is running")
    }
}
