//! The bridge's operator console against a live stack (hiprehabd + motor-io, docs/BRIDGE.md §5):
//! its token rule, control through the daemon's own rules, the dead-man rule and a session, over
//! HTTP; then a real browser (headless Chromium driven by tests/browser/console-test.js) that
//! sees live values, enters the token, presses Enable, starts a session and presses E-STOP
//! while this test checks the daemon's state by its own means after each step. Its screenshots are kept in
//! `target/tmp/bridge_console/` (the paths are printed).
//!
//! The browser test needs `node`, `/usr/bin/chromium` (or `$HIPREHAB_CHROMIUM`) and
//! `tests/browser/node_modules` (all from tests/setup.sh); without them it fails naming what is
//! missing, unless `HIPREHAB_SKIP_BROWSER_TEST=1` skips it explicitly.

use std::io::{BufRead, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use hiprehab_shm::State;
use hiprehab_tests::{bin, repo_root, test_config, Probe, Stack};
use serde_json::{json, Value};

const T: Duration = Duration::from_secs(10);
const TOKEN: &str = "console-test-token-0123456789";

/// One stack at a time: the dead-man's timing is judged on a 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

/// A session that runs long enough to be stopped (5° about x, 0.5 Hz, 20 cycles).
const SESSION: &str = "[session]\nname = \"console-test\"\n\n[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 5.0\nfrequency_hz = 0.5\ncycles = 20\n";

fn start_stack(tag: &str) -> (Stack, Probe) {
    let mut s = Stack::new(tag, test_config());
    s.start_daemon();
    s.start_motor_io();
    let mut p = Probe::new(&s, false);
    p.wait_for(T, "motor feedback in telemetry", |t| {
        t.counters.feedback_received > 10
    });
    (s, p)
}

/// Start a bridge serving only the console (port chosen by the kernel) as child `name`;
/// returns its address.
fn start_bridge(s: &mut Stack, name: &str, token: bool, deadman_ms: u64) -> String {
    let dir = s.tmp.path().to_path_buf();
    let sessions = dir.join("sessions");
    std::fs::create_dir_all(&sessions).unwrap();
    std::fs::write(sessions.join("short.toml"), SESSION).unwrap();
    std::fs::write(sessions.join("notes.txt"), "not a session").unwrap();
    let token_line = if token {
        std::fs::write(dir.join("token"), format!("{TOKEN}\n")).unwrap();
        format!("token_file = {:?}\n", dir.join("token").to_str().unwrap())
    } else {
        String::new()
    };
    let cfg = format!(
        "{token_line}[console]\nenabled = true\nlisten = \"127.0.0.1:0\"\nrate_hz = 50.0\ndeadman_timeout_ms = {deadman_ms}\nsessions_dir = {:?}\nplanner_bin = {:?}\nrobot_config = {:?}\n",
        sessions.to_str().unwrap(),
        bin("hiprehab-planner").to_str().unwrap(),
        s.cfg_path.to_str().unwrap(),
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, cfg).unwrap();
    s.spawn(
        name,
        "hiprehab-bridge",
        &["--config", path.to_str().unwrap()],
    );
    let start = Instant::now();
    loop {
        let log = s.logs(name);
        if let Some(rest) = log.split("console on http://").nth(1) {
            return rest.split('/').next().unwrap().to_string();
        }
        assert!(
            start.elapsed() < T,
            "the bridge did not start its console:\n{log}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// One HTTP/1.1 request (`Connection: close`); returns the status and the body as JSON (a
/// non-JSON body as a JSON string).
fn http(
    addr: &str,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<&Value>,
) -> (u16, Value) {
    let mut c = TcpStream::connect(addr).expect("connect to the console");
    c.set_read_timeout(Some(T)).unwrap();
    let body = body.map(|b| b.to_string()).unwrap_or_default();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if let Some(t) = token {
        req.push_str(&format!("Authorization: Bearer {t}\r\n"));
    }
    if !body.is_empty() {
        req.push_str("Content-Type: application/json\r\n");
    }
    req.push_str("\r\n");
    req.push_str(&body);
    c.write_all(req.as_bytes()).unwrap();
    let mut raw = Vec::new();
    c.read_to_end(&mut raw).unwrap();
    let text = String::from_utf8_lossy(&raw);
    let (head, body) = text.split_once("\r\n\r\n").expect("an HTTP answer");
    assert!(
        !head
            .to_ascii_lowercase()
            .contains("transfer-encoding: chunked"),
        "{head}"
    );
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    let v = serde_json::from_str(body).unwrap_or_else(|_| Value::String(body.to_string()));
    (status, v)
}

fn get(addr: &str, path: &str) -> Value {
    let (status, v) = http(addr, "GET", path, None, None);
    assert_eq!(status, 200, "GET {path}: {v}");
    v
}

fn post(addr: &str, path: &str, token: Option<&str>) -> (u16, Value) {
    http(addr, "POST", path, token, None)
}

fn console_stat(addr: &str, key: &str) -> u64 {
    get(addr, "/api/stats")["console"][key]
        .as_u64()
        .unwrap_or_else(|| panic!("no console counter {key}"))
}

/// The state stays `state` for `d` (polled every 10 ms).
fn stays(p: &mut Probe, state: State, d: Duration, why: &str) {
    let start = Instant::now();
    while start.elapsed() < d {
        p.poll();
        assert_eq!(
            p.state(),
            Some(state),
            "{why} (after {:?})",
            start.elapsed()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn control_needs_the_token_and_the_daemon_rules_hold() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (mut s, mut p) = start_stack("console-auth");
    let addr = start_bridge(&mut s, "bridge", true, 1000);

    // the view needs no token
    let page = get(&addr, "/");
    assert!(page.as_str().unwrap().contains("E-STOP"), "{page}");
    let state = get(&addr, "/api/state");
    assert_eq!(state["telemetry"]["state"], "disabled", "{state}");
    assert_eq!(state["console"]["token_configured"], true);
    assert_eq!(state["telemetry"]["motors"][0]["name"], "right1", "{state}");
    assert_eq!(
        get(&addr, "/api/sessions")["sessions"],
        json!(["short.toml"])
    );

    // no token, a wrong one: refused, counted, the daemon untouched (E-stop included)
    for (path, token) in [
        ("/api/enable", None),
        ("/api/enable", Some("console-test-token-0123456780")),
        ("/api/estop", None),
        ("/api/estop", Some("short")),
        ("/api/heartbeat", None),
    ] {
        let (status, v) = post(&addr, path, token);
        assert_eq!(status, 401, "{path} with {token:?}: {v}");
        assert_eq!(v["accepted"], false);
    }
    assert_eq!(console_stat(&addr, "auth_refused"), 5);
    assert_eq!(
        console_stat(&addr, "control_requests"),
        0,
        "nothing reached the daemon"
    );
    stays(
        &mut p,
        State::Disabled,
        Duration::from_millis(300),
        "refused requests changed the daemon",
    );

    // with the token: through the daemon, and its answer comes back
    let (status, v) = post(&addr, "/api/enable", Some(TOKEN));
    assert_eq!(status, 200, "{v}");
    assert_eq!(
        (v["accepted"].clone(), v["state"].clone()),
        (json!(true), json!("enabled"))
    );
    p.wait_for(T, "Enabled by the console", |t| {
        t.state == State::Enabled as u8
    });
    let (status, v) = post(&addr, "/api/estop", Some(TOKEN));
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["state"], "estop", "{v}");
    p.wait_for(T, "EStop by the console", |t| t.state == State::EStop as u8);
    // the daemon's rule: no Enable out of EStop; the refusal is shown as the daemon gave it
    let (status, v) = post(&addr, "/api/enable", Some(TOKEN));
    assert_eq!(status, 409, "{v}");
    assert_eq!(
        (v["accepted"].clone(), v["state"].clone()),
        (json!(false), json!("estop")),
        "{v}"
    );
    assert!(v["error"].is_string() && v["message"].is_string(), "{v}");
    stays(
        &mut p,
        State::EStop,
        Duration::from_millis(200),
        "a refused Enable changed the daemon",
    );
    let (status, v) = post(&addr, "/api/reset", Some(TOKEN));
    assert_eq!(status, 200, "{v}");
    p.wait_for(T, "Disabled after the console's reset", |t| {
        t.state == State::Disabled as u8
    });
    let (ok, v) = s.cli_json(&["status"]);
    assert!(ok && v["state"] == "disabled", "{v}");
    assert_eq!(console_stat(&addr, "control_refused_by_daemon"), 1);

    // a bridge without a token is view-only: every control request 403, with the reason
    let viewonly = start_bridge(&mut s, "bridge-viewonly", false, 1000);
    for path in [
        "/api/enable",
        "/api/estop",
        "/api/heartbeat",
        "/api/session/start",
    ] {
        let (status, v) = post(&viewonly, path, Some(TOKEN));
        assert_eq!(status, 403, "{path}: {v}");
        assert!(v["message"].as_str().unwrap().contains("token_file"), "{v}");
    }
    assert_eq!(console_stat(&viewonly, "control_forbidden"), 4);
    stays(
        &mut p,
        State::Disabled,
        Duration::from_millis(200),
        "a view-only bridge changed the daemon",
    );
}

#[test]
fn the_dead_man_disables_when_the_heartbeats_stop_and_a_session_runs_and_stops() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (mut s, mut p) = start_stack("console-deadman");
    const DEADMAN_MS: u64 = 400;
    let addr = start_bridge(&mut s, "bridge", true, DEADMAN_MS);

    assert_eq!(post(&addr, "/api/enable", Some(TOKEN)).0, 200);
    p.wait_for(T, "Enabled by the console", |t| {
        t.state == State::Enabled as u8
    });
    // heartbeats keep it enabled well past the time-out
    let start = Instant::now();
    let mut last_heartbeat = Instant::now();
    while start.elapsed() < Duration::from_millis(4 * DEADMAN_MS) {
        last_heartbeat = Instant::now();
        let (status, v) = post(&addr, "/api/heartbeat", Some(TOKEN));
        assert_eq!((status, v["armed"].clone()), (200, json!(true)), "{v}");
        p.poll();
        assert_eq!(
            p.state(),
            Some(State::Enabled),
            "disabled although the heartbeats came"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // …and without them it is disabled after the time-out, within the watcher's period and a
    // margin for this machine
    p.wait_for(T, "Disabled by the dead-man", |t| {
        t.state == State::Disabled as u8
    });
    let took = last_heartbeat.elapsed();
    eprintln!("dead-man: Disabled {took:?} after the last heartbeat (time-out {DEADMAN_MS} ms)");
    assert!(
        took >= Duration::from_millis(DEADMAN_MS) && took < Duration::from_millis(DEADMAN_MS + 600),
        "Disabled {took:?} after the last heartbeat; time-out {DEADMAN_MS} ms"
    );
    assert_eq!(console_stat(&addr, "deadman_trips"), 1);
    let dm = &get(&addr, "/api/state")["console"]["deadman"];
    assert_eq!(dm["armed"], false, "{dm}");
    assert!(
        dm["last_trip"].as_str().unwrap().contains("no heartbeat"),
        "the page is told why: {dm}"
    );

    // a session, with a console's heartbeat meanwhile: started, refused twice, streamed once
    // enabled, stopped smoothly (SIGINT: exit 130, the daemon holds the pose)
    let beating = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let heart = {
        let (addr, beating) = (addr.clone(), beating.clone());
        std::thread::spawn(move || {
            while beating.load(std::sync::atomic::Ordering::Relaxed) {
                assert_eq!(post(&addr, "/api/heartbeat", Some(TOKEN)).0, 200);
                std::thread::sleep(Duration::from_millis(50));
            }
        })
    };
    let start_session = |session: &str| {
        let body = json!({ "session": session });
        http(
            &addr,
            "POST",
            "/api/session/start",
            Some(TOKEN),
            Some(&body),
        )
    };
    let (status, v) = start_session("short.toml");
    assert_eq!(status, 200, "{v}");
    let (status, v) = start_session("short.toml");
    assert_eq!(status, 409, "at most one session: {v}");
    let (status, v) = start_session("../hiprehab.toml");
    assert_eq!(status, 404, "only an offered name: {v}");
    assert_eq!(post(&addr, "/api/enable", Some(TOKEN)).0, 200);
    p.wait_for(T, "Enabled for the session", |t| {
        t.state == State::Enabled as u8
    });
    p.wait_for(T, "the session's setpoints accepted", |t| {
        t.counters.accepted_setpoints > 500
    });
    assert_eq!(
        get(&addr, "/api/state")["console"]["session"]["running"],
        true
    );
    assert_eq!(post(&addr, "/api/session/stop", Some(TOKEN)).0, 200);
    let start = Instant::now();
    let session = loop {
        let session = get(&addr, "/api/state")["console"]["session"].clone();
        if session["running"] == false {
            break session;
        }
        assert!(start.elapsed() < T, "the planner did not stop: {session}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(
        session["exit"], "exit code 130, stopped from the console",
        "{session}"
    );
    assert_eq!(
        p.state(),
        Some(State::Enabled),
        "the smooth stop leaves the daemon holding the pose"
    );
    assert_eq!(console_stat(&addr, "sessions_started"), 1);
    assert_eq!(console_stat(&addr, "sessions_refused"), 2);
    assert_eq!(post(&addr, "/api/disable", Some(TOKEN)).0, 200);
    p.wait_for(T, "Disabled", |t| t.state == State::Disabled as u8);
    beating.store(false, std::sync::atomic::Ordering::Relaxed);
    heart.join().expect("every heartbeat accepted");
    assert_eq!(
        console_stat(&addr, "deadman_trips"),
        1,
        "no trip while the heartbeats came"
    );
}

#[test]
fn the_estop_reaches_motor_io_when_the_daemon_is_frozen_and_reset_releases_it() {
    use hiprehab_shm::{motor_fault, motor_status, qos};
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (mut s, mut p) = start_stack("console-frozen");
    // no heartbeat in this test: the dead-man stays out of it
    let addr = start_bridge(&mut s, "bridge", true, 10_000);
    let node = s.dom.node("console-feedback");
    let fb_service = qos::open_feedback_service(&node).expect("feedback service");
    let fb = qos::subscriber(&fb_service, None).expect("feedback subscriber");
    let newest = || {
        let mut last = None;
        while let Ok(Some(f)) = fb.receive() {
            last = Some(*f.payload());
        }
        last
    };
    assert_eq!(post(&addr, "/api/enable", Some(TOKEN)).0, 200);
    p.wait_for(T, "Enabled by the console", |t| {
        t.state == State::Enabled as u8
    });

    s.signal("hiprehabd", nix::sys::signal::Signal::SIGSTOP);
    std::thread::sleep(Duration::from_millis(100));
    let sent = Instant::now();
    let request = {
        let addr = addr.clone();
        std::thread::spawn(move || {
            let answer = post(&addr, "/api/estop", Some(TOKEN));
            (answer, Instant::now())
        })
    };
    let braked = loop {
        if let Some(f) = newest() {
            if f.motors[..3].iter().all(|m| {
                m.fault.intersects(motor_fault::ESTOP) && m.status & motor_status::BRAKE != 0
            }) {
                break sent.elapsed();
            }
        }
        assert!(
            sent.elapsed() < T,
            "motor-io did not brake with the daemon frozen\n{}",
            s.logs("motor-io")
        );
        std::thread::sleep(Duration::from_micros(500));
    };
    let ((status, v), answered_at) = request.join().unwrap();
    let answered = answered_at - sent;
    eprintln!("console E-stop, daemon frozen: motors braked (feedback seen) {braked:?} after the request, answered after {answered:?}");
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["accepted"], true, "{v}");
    assert!(
        v["direct"].as_str().unwrap().contains("took the stop"),
        "motor-io's socket took it: {v}"
    );
    assert_eq!(console_stat(&addr, "estop_direct"), 1);
    // the console waits 200 ms for the daemon before it uses motor-io's socket
    assert!(
        braked < Duration::from_millis(200 + 250),
        "braked {braked:?} after the console's E-stop"
    );
    s.signal("hiprehabd", nix::sys::signal::Signal::SIGCONT);
    p.wait_for(T, "the daemon left Enabled on motor-io's EStop", |t| {
        t.state != State::Enabled as u8
    });
    // the console's reset releases motor-io's latch and resets the daemon (retried while the
    // daemon still sees the latched feedback)
    let start = Instant::now();
    loop {
        let (status, v) = post(&addr, "/api/reset", Some(TOKEN));
        if status == 200 {
            break;
        }
        assert!(
            start.elapsed() < T,
            "the console's reset never succeeded: {v}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    p.wait_for(T, "Disabled after the console's reset", |t| {
        t.state == State::Disabled as u8
    });
    std::thread::sleep(Duration::from_millis(50));
    let f = newest().expect("feedback");
    assert!(
        f.motors[..3]
            .iter()
            .all(|m| !m.fault.intersects(motor_fault::ESTOP)),
        "motor-io released: {f:?}"
    );

    // a bridge that stops while the robot is enabled from its console disables it first
    assert_eq!(post(&addr, "/api/enable", Some(TOKEN)).0, 200);
    p.wait_for(T, "Enabled by the console", |t| {
        t.state == State::Enabled as u8
    });
    s.signal("bridge", nix::sys::signal::Signal::SIGTERM);
    let st = s.wait("bridge", T);
    assert!(st.success(), "the bridge exited {st}: {}", s.logs("bridge"));
    p.wait_for(T, "Disabled by the stopping bridge", |t| {
        t.state == State::Disabled as u8
    });
    assert!(
        s.logs("bridge")
            .contains("dead-man: the bridge is stopping; Disable accepted"),
        "{}",
        s.logs("bridge")
    );
}

type Ws = tungstenite::WebSocket<TcpStream>;

/// A live client, or the HTTP status that refused it.
fn live(addr: &str) -> Result<Ws, u16> {
    let stream = TcpStream::connect(addr).expect("connect to the console");
    stream.set_read_timeout(Some(T)).unwrap();
    match tungstenite::client(format!("ws://{addr}/api/live"), stream) {
        Ok((ws, _)) => Ok(ws),
        Err(tungstenite::HandshakeError::Failure(tungstenite::Error::Http(resp))) => {
            Err(resp.status().as_u16())
        }
        Err(e) => panic!("live connection: {e}"),
    }
}

fn frame(ws: &mut Ws) -> Value {
    loop {
        if let tungstenite::Message::Text(t) = ws.read().expect("a live frame") {
            return serde_json::from_str(t.as_str()).expect("JSON");
        }
    }
}

#[test]
fn the_live_stream_is_decimated_to_the_rate_and_its_clients_are_bounded() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (mut s, _p) = start_stack("console-live");
    let addr = start_bridge(&mut s, "bridge", true, 1000);
    let mut ws = live(&addr).expect("a live client");
    // 50 Hz from 1 kHz telemetry: about 20 samples per frame, the newest with its period's worst
    let first = frame(&mut ws);
    let start = Instant::now();
    let mut frames = 0u32;
    let mut samples = 0u64;
    let mut last_cycle = first["telemetry"]["cycle"].as_u64().unwrap();
    while start.elapsed() < Duration::from_secs(2) {
        let f = frame(&mut ws);
        let cycle = f["telemetry"]["cycle"]
            .as_u64()
            .expect("telemetry in every frame");
        assert!(
            cycle > last_cycle,
            "frames carry newer samples: {cycle} after {last_cycle}"
        );
        last_cycle = cycle;
        samples += f["period"]["samples"].as_u64().unwrap();
        assert!(
            f["period"]["wake_latency_max_us"].as_f64().unwrap()
                >= f["telemetry"]["timing"]["wake_latency_us"]
                    .as_f64()
                    .unwrap()
        );
        assert_eq!(f["console"]["token_configured"], true);
        frames += 1;
    }
    let rate_hz = f64::from(frames) / start.elapsed().as_secs_f64();
    eprintln!(
        "live: {rate_hz:.1} frames/s, {:.1} samples per frame",
        samples as f64 / f64::from(frames)
    );
    assert!(
        (35.0..=52.0).contains(&rate_hz),
        "{rate_hz:.1} frames/s at rate_hz 50"
    );
    assert!(
        samples as f64 / f64::from(frames) > 10.0,
        "decimated: {samples} samples in {frames} frames"
    );
    // at most 8 clients: the ninth is refused and counted; a place given back is taken again
    let mut more: Vec<Ws> = (0..7).map(|_| live(&addr).expect("clients 2..8")).collect();
    assert_eq!(live(&addr).err(), Some(503), "a ninth client");
    assert_eq!(console_stat(&addr, "live_refused"), 1);
    assert_eq!(console_stat(&addr, "live_clients"), 8);
    more.pop().unwrap().close(None).unwrap();
    let start = Instant::now();
    while console_stat(&addr, "live_clients") != 7 {
        assert!(start.elapsed() < T, "a closed client kept its place");
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut again = live(&addr).expect("the place given back");
    assert!(frame(&mut again)["telemetry"]["cycle"].as_u64().unwrap() > 0);
}

/// What the browser test needs, or why it cannot run.
fn browser_tools() -> Result<(PathBuf, PathBuf), String> {
    let node = Command::new("node").arg("--version").output();
    if !node.is_ok_and(|o| o.status.success()) {
        return Err("node is not installed (tests/setup.sh installs it)".into());
    }
    let chromium = std::env::var_os("HIPREHAB_CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/bin/chromium"));
    if !chromium.exists() {
        return Err(format!(
            "{} is missing (tests/setup.sh installs Debian's chromium)",
            chromium.display()
        ));
    }
    let script = repo_root().join("tests/browser/console-test.js");
    if !repo_root()
        .join("tests/browser/node_modules/playwright-core")
        .exists()
    {
        return Err("tests/browser/node_modules/playwright-core is missing (tests/setup.sh runs npm ci there)".into());
    }
    Ok((chromium, script))
}

#[test]
fn a_browser_sees_live_values_enables_and_stops() {
    if std::env::var_os("HIPREHAB_SKIP_BROWSER_TEST").is_some_and(|v| v == "1") {
        eprintln!("SKIPPED: HIPREHAB_SKIP_BROWSER_TEST=1");
        return;
    }
    let (chromium, script) = browser_tools().unwrap_or_else(|why| {
        panic!("the browser test cannot run: {why}; HIPREHAB_SKIP_BROWSER_TEST=1 skips it")
    });
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (mut s, mut p) = start_stack("console-browser");
    // the time-out leaves room for a browser stalled by its screenshots on this loaded machine
    const DEADMAN_MS: u64 = 2000;
    let addr = start_bridge(&mut s, "bridge", true, DEADMAN_MS);
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("bridge_console");
    std::fs::create_dir_all(&out).unwrap();
    let stderr = std::fs::File::create(s.tmp.path().join("browser.err")).unwrap();
    let mut node = Command::new("node")
        .arg(&script)
        .args(["--url", &format!("http://{addr}/"), "--token", TOKEN])
        .arg("--out")
        .arg(&out)
        .arg("--chromium")
        .arg(&chromium)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .expect("start node");
    let (tx, rx) = std::sync::mpsc::channel();
    let stdout = node.stdout.take().unwrap();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut stdin = node.stdin.take().unwrap();
    let mut shots = Vec::new();
    let browser_log =
        |s: &Stack| std::fs::read_to_string(s.tmp.path().join("browser.err")).unwrap_or_default();
    let mut step = |s: &Stack, name: &str| -> Value {
        loop {
            let line = rx
                .recv_timeout(Duration::from_secs(60))
                .unwrap_or_else(|_| {
                    panic!(
                        "the browser script said nothing for 60 s before step {name}\n{}",
                        browser_log(s)
                    )
                });
            eprintln!("browser: {line}");
            if let Some(p) = line.strip_prefix("SHOT ") {
                shots.push(PathBuf::from(p));
            } else if let Some(rest) = line.strip_prefix(&format!("STEP {name} ")) {
                return serde_json::from_str(rest).unwrap();
            } else {
                assert!(
                    !line.starts_with("FAIL") && !line.starts_with("STEP"),
                    "browser: {line}\n{}\nbridge: {}",
                    browser_log(s),
                    s.logs("bridge")
                );
            }
        }
    };

    let live = step(&s, "live");
    assert!(live["second"].as_u64() > live["first"].as_u64(), "{live}");
    p.poll();
    assert_eq!(
        p.state(),
        Some(State::Disabled),
        "loading the page changed the daemon"
    );
    writeln!(stdin, "next").unwrap();

    let enabled = step(&s, "enabled");
    eprintln!("the page after Enable: {enabled}");
    p.wait_for(T, "Enabled by the page", |t| {
        t.state == State::Enabled as u8
    });
    // the page's heartbeat keeps the dead-man quiet for twice its time-out
    stays(
        &mut p,
        State::Enabled,
        Duration::from_millis(2 * DEADMAN_MS),
        "the page's heartbeats did not keep it enabled",
    );
    assert_eq!(console_stat(&addr, "deadman_trips"), 0);
    assert!(console_stat(&addr, "heartbeats") >= 2 * DEADMAN_MS / 250 / 2);
    writeln!(stdin, "next").unwrap();

    let session = step(&s, "session");
    eprintln!("the page's session: {session}");
    p.poll();
    assert_eq!(
        p.state(),
        Some(State::Enabled),
        "the session's start changed the state"
    );
    let accepted = p.last.counters.accepted_setpoints;
    assert!(
        accepted > 1000,
        "the session streamed only {accepted} setpoints"
    );
    // the largest |α| of the reference over one second of the 0.5 Hz, 5° sine
    let mut moved: f64 = 0.0;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(1) {
        for t in p.poll_all() {
            moved = moved.max(t.legs[0].pose_ref_rad[0].abs().to_degrees());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(
        moved > 1.0,
        "the session does not move the reference (|α| ≤ {moved}° for 1 s)"
    );
    writeln!(stdin, "next").unwrap();

    let estop = step(&s, "estop");
    eprintln!("the page after E-STOP: {estop}");
    p.wait_for(T, "EStop by the page", |t| t.state == State::EStop as u8);
    let (_, v) = s.cli_json(&["status"]);
    assert_eq!(v["state"], "estop", "{v}");
    // the E-stop also ended the session (the planner stopped, its exit shown)
    let start = Instant::now();
    while get(&addr, "/api/state")["console"]["session"]["running"] != false {
        assert!(
            start.elapsed() < T,
            "the session still runs after the E-stop"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    writeln!(stdin, "next").unwrap();

    let refused = step(&s, "refused");
    let text = refused["answer"].as_str().unwrap();
    // the verdict, the state and the daemon's error and message as it gave them
    assert!(
        text.starts_with("enable: REFUSED — state estop") && text.matches(" — ").count() >= 2,
        "the page shows the daemon's refusal: {text}"
    );
    stays(
        &mut p,
        State::EStop,
        Duration::from_millis(200),
        "a refused Enable from the page changed the daemon",
    );
    writeln!(stdin, "next").unwrap();
    let st = node.wait().unwrap();
    assert!(
        st.success(),
        "the browser script exited {st}\n{}",
        browser_log(&s)
    );
    while let Ok(line) = rx.try_recv() {
        if let Some(p) = line.strip_prefix("SHOT ") {
            shots.push(PathBuf::from(p));
        }
    }
    assert_eq!(shots.len(), 3, "{shots:?}");
    for shot in &shots {
        let len = std::fs::metadata(shot).map(|m| m.len()).unwrap_or(0);
        assert!(len > 10_000, "{}: {len} bytes", shot.display());
        println!("screenshot: {}", shot.display());
    }
    assert!(console_stat(&addr, "live_frames_sent") > 10);
}
