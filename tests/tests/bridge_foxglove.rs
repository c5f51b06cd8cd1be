//! The bridge's Foxglove live view (docs/BRIDGE.md §4) against a running stack, through a plain
//! WebSocket client speaking the Foxglove protocol (`foxglove.sdk.v1`, the SDK's name of
//! `foxglove.websocket.v1`): the advertised channel is the recordings' (topic, encoding, schema
//! name and schema), its messages decode with the logger's decoder, advance, come at about
//! `rate_hz`, carry Unix-epoch `log_time`s, and reach two clients at once. And the shipped
//! layout (config/foxglove/hiprehab.layout.json) names only message paths of the schema.

use std::net::TcpStream;
use std::time::{Duration, Instant};

use hiprehab_log::mcap_io::clock_pair;
use hiprehab_log::record::{
    decode_json, telemetry_json_schema, LEG_NAMES, MOTOR_NAMES, TELEMETRY_SCHEMA_NAME,
    TELEMETRY_TOPIC,
};
use hiprehab_shm::Telemetry;
use hiprehab_tests::{repo_root, test_config, Probe, Stack};
use serde_json::{json, Value};
use tungstenite::client::IntoClientRequest;
use tungstenite::Message;

const RATE_HZ: f64 = 50.0;
const LISTEN_S: f64 = 4.0;
/// The subprotocol of the `foxglove` SDK's server (it refuses `foxglove.websocket.v1`).
const SUBPROTOCOL: &str = "foxglove.sdk.v1";

// ---------------------------------------------------------------------------------------------
// The layout against the schema
// ---------------------------------------------------------------------------------------------

/// Every string of `v` (keys excluded), with the JSON pointer where it is.
fn strings<'a>(v: &'a Value, at: String, out: &mut Vec<(String, &'a str)>) {
    match v {
        Value::String(s) => out.push((at, s)),
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                strings(x, format!("{at}/{i}"), out);
            }
        }
        Value::Object(o) => {
            for (k, x) in o {
                strings(x, format!("{at}/{k}"), out);
            }
        }
        _ => {}
    }
}

/// The schema of the field at message path `path` (`a.b.c`), if the schema has it.
fn field<'a>(schema: &'a Value, path: &str) -> Option<&'a Value> {
    path.split('.')
        .try_fold(schema, |s, name| s.get("properties")?.get(name))
}

fn layout() -> Value {
    let path = repo_root().join("config/foxglove/hiprehab.layout.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn the_layout_names_only_fields_of_the_telemetry_schema() {
    let layout = layout();
    let schema = telemetry_json_schema();
    let mut all = Vec::new();
    strings(&layout, String::new(), &mut all);
    let mut paths = Vec::new();
    for (at, s) in all.iter().filter(|(_, s)| s.starts_with("/hiprehab")) {
        if *s == TELEMETRY_TOPIC {
            // a whole message (the raw-messages panel)
            assert!(
                at.ends_with("/topicPath"),
                "{at}: the topic alone is not a plotted path"
            );
            continue;
        }
        let rest = s
            .strip_prefix(TELEMETRY_TOPIC)
            .and_then(|r| r.strip_prefix('.'))
            .unwrap_or_else(|| panic!("{at}: {s:?} is not a path of {TELEMETRY_TOPIC}"));
        let f = field(&schema, rest)
            .unwrap_or_else(|| panic!("{at}: {s:?}: no field {rest:?} in {TELEMETRY_SCHEMA_NAME}"));
        assert_ne!(
            f["type"], "object",
            "{at}: {s:?} is an object, not a value to plot"
        );
        paths.push(rest);
    }
    // every panel of the tree (and of its tabs) is configured
    let configs = layout["configById"].as_object().expect("configById");
    for (at, s) in &all {
        let in_tree =
            at.starts_with("/layout") || (at.contains("/tabs/") && at.contains("/layout"));
        if in_tree && s.contains('!') {
            assert!(
                configs.contains_key(*s),
                "{at}: panel {s} has no configById entry"
            );
        }
    }
    // what the layout is for: every motor's reference and measured angle, command and current;
    // every leg's pose against its FK; state, faults and wake latency
    for m in MOTOR_NAMES {
        for f in ["ref_rad", "meas_rad", "u_v", "current_a"] {
            let p = format!("motors.{m}.{f}");
            assert!(paths.contains(&p.as_str()), "the layout lacks {p}");
        }
    }
    for leg in LEG_NAMES {
        for a in ["alpha", "beta", "gamma"] {
            for pose in ["pose_ref_rad", "pose_fk_rad"] {
                let p = format!("legs.{leg}.{pose}.{a}");
                assert!(paths.contains(&p.as_str()), "the layout lacks {p}");
            }
        }
    }
    for p in ["state_name", "faults", "wake_latency_ns"] {
        assert!(paths.contains(&p), "the layout lacks {p}");
    }
    // and the check itself sees a wrong path
    assert!(field(&schema, "motors.right1.ref_deg").is_none());
    assert!(field(&schema, "motors.right1.ref_rad").is_some());
}

// ---------------------------------------------------------------------------------------------
// The live view
// ---------------------------------------------------------------------------------------------

type Ws = tungstenite::WebSocket<TcpStream>;

fn connect(port: u16) -> Ws {
    let stream = TcpStream::connect(("127.0.0.1", port)).expect("connect to the view");
    stream
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    let mut req = format!("ws://127.0.0.1:{port}/")
        .into_client_request()
        .unwrap();
    req.headers_mut()
        .insert("Sec-WebSocket-Protocol", SUBPROTOCOL.parse().unwrap());
    let (ws, resp) = tungstenite::client(req, stream).expect("WebSocket handshake");
    assert_eq!(
        resp.headers()
            .get("Sec-WebSocket-Protocol")
            .and_then(|v| v.to_str().ok()),
        Some(SUBPROTOCOL)
    );
    ws
}

/// The next JSON (text) message.
fn next_json(ws: &mut Ws) -> Value {
    loop {
        match ws.read().expect("read from the view") {
            Message::Text(t) => return serde_json::from_str(t.as_str()).expect("JSON"),
            Message::Binary(_) => panic!("binary before subscribing"),
            _ => {}
        }
    }
}

/// What one client saw after subscribing.
struct Seen {
    /// `(log_time, sample)` of every messageData frame.
    messages: Vec<(u64, Telemetry)>,
    elapsed_s: f64,
}

/// Check the handshake's serverInfo and advertise, subscribe, and collect messages for `LISTEN_S`.
fn watch(port: u16) -> Seen {
    let mut ws = connect(port);
    let info = next_json(&mut ws);
    assert_eq!(info["op"], "serverInfo", "{info}");
    assert_eq!(info["name"], "hiprehab-bridge", "{info}");
    let caps = info["capabilities"].as_array().expect("capabilities");
    assert!(
        caps.is_empty(),
        "a view only: no client publishing, services, parameters: {info}"
    );
    let adv = next_json(&mut ws);
    assert_eq!(adv["op"], "advertise", "{adv}");
    let channels = adv["channels"].as_array().unwrap();
    assert_eq!(
        channels.len(),
        1,
        "exactly the recordings' telemetry channel: {adv}"
    );
    let ch = &channels[0];
    // the channel of the MCAP recordings (clients/logger/src/mcap_io.rs writes the same)
    assert_eq!(ch["topic"], TELEMETRY_TOPIC);
    assert_eq!(ch["encoding"], "json");
    assert_eq!(ch["schemaName"], TELEMETRY_SCHEMA_NAME);
    assert_eq!(ch["schemaEncoding"], "jsonschema");
    let schema = ch["schema"].as_str().expect("schema text");
    assert_eq!(
        schema.as_bytes(),
        serde_json::to_vec(&telemetry_json_schema()).unwrap(),
        "the schema is the recordings' byte for byte"
    );
    let channel_id = ch["id"].as_u64().unwrap();
    let sub = json!({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel_id}]});
    ws.send(Message::Text(sub.to_string().into())).unwrap();
    let mut messages = Vec::new();
    let mut first: Option<Instant> = None;
    let start = Instant::now();
    while first.map_or(start.elapsed().as_secs_f64() < 10.0, |f| {
        f.elapsed().as_secs_f64() < LISTEN_S
    }) {
        match ws.read().expect("read from the view") {
            Message::Binary(b) => {
                // messageData: opcode 1, u32 subscription id, u64 log_time, the message
                assert!(b.len() > 13, "short frame");
                assert_eq!(b[0], 1, "opcode {}", b[0]);
                let sub_id = u32::from_le_bytes(b[1..5].try_into().unwrap());
                assert_eq!(sub_id, 7);
                let log_time = u64::from_le_bytes(b[5..13].try_into().unwrap());
                let t = decode_json(&b[13..]).expect("the logger's decoder reads it");
                first.get_or_insert_with(Instant::now);
                messages.push((log_time, t));
            }
            Message::Text(t) => panic!("unexpected after subscribing: {t}"),
            _ => {}
        }
    }
    let elapsed_s = first.map_or(0.0, |f| f.elapsed().as_secs_f64());
    let _ = ws.close(None);
    Seen {
        messages,
        elapsed_s,
    }
}

fn wait_for_port(s: &Stack) -> u16 {
    let marker = "Foxglove live view on ws://127.0.0.1:";
    let start = Instant::now();
    loop {
        let log = s.logs("bridge");
        if let Some(rest) = log.split(marker).nth(1) {
            let port: String = rest.chars().take_while(char::is_ascii_digit).collect();
            return port.parse().expect("port");
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the bridge did not start its view:\n{log}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn two_clients_see_the_recordings_channel_live_at_the_rate() {
    let mut s = Stack::new("foxview", test_config());
    s.start_daemon();
    s.start_motor_io();
    let mut p = Probe::new(&s, false);
    p.wait_for(Duration::from_secs(10), "telemetry", |t| t.cycle > 100);
    let cfg = s.tmp.path().join("bridge.toml");
    std::fs::write(
        &cfg,
        format!("[foxglove]\nenabled = true\nlisten = \"127.0.0.1:0\"\nrate_hz = {RATE_HZ}\n"),
    )
    .unwrap();
    s.spawn(
        "bridge",
        "hiprehab-bridge",
        &["--config", cfg.to_str().unwrap()],
    );
    let port = wait_for_port(&s);

    let from = clock_pair();
    let clients: Vec<_> = (0..2)
        .map(|_| std::thread::spawn(move || watch(port)))
        .collect();
    let seen: Vec<Seen> = clients.into_iter().map(|c| c.join().unwrap()).collect();
    let to = clock_pair();

    for (i, c) in seen.iter().enumerate() {
        let n = c.messages.len();
        let hz = n as f64 / c.elapsed_s;
        eprintln!(
            "client {i}: {n} messages in {:.2} s = {hz:.1} Hz",
            c.elapsed_s
        );
        assert!(n > 10, "client {i}: {n} messages");
        // about rate_hz, generously: the machine is shared and the daemon runs degraded
        assert!(
            (0.4 * RATE_HZ..=1.3 * RATE_HZ).contains(&hz),
            "client {i}: {hz:.1} Hz, asked for {RATE_HZ}"
        );
        let offset = c.messages[0].0 as i128 - c.messages[0].1.timestamp_ns as i128;
        for w in c.messages.windows(2) {
            let (a, b) = (&w[0].1, &w[1].1);
            // the values change: the cycle advances, decimated (about 1000 / rate_hz apart)
            assert!(b.cycle > a.cycle + 1, "cycles {} then {}", a.cycle, b.cycle);
            assert!(b.timestamp_ns > a.timestamp_ns);
        }
        for (log_time, t) in &c.messages {
            // log_time: Unix-epoch ns within the test's wall-clock time (1 s slack for a step)
            let slack = 1_000_000_000;
            assert!(
                (from.0 - slack..=to.0 + slack).contains(&u128::from(*log_time)),
                "log_time {log_time} outside {from:?}..{to:?}"
            );
            // timestamp_ns stays CLOCK_MONOTONIC (the daemon's stamp, just before it was sent)
            assert!(
                t.timestamp_ns <= to.1 && t.timestamp_ns + 2_000_000_000 >= from.1,
                "timestamp_ns {} not near CLOCK_MONOTONIC {from:?}..{to:?}",
                t.timestamp_ns
            );
            // one mapping for the whole view (the logger's EpochClock)
            assert_eq!(*log_time as i128 - t.timestamp_ns as i128, offset);
        }
    }
    // the two clients were served at the same time
    let overlap = seen[0]
        .messages
        .iter()
        .filter(|(_, t)| seen[1].messages.iter().any(|(_, u)| u.cycle == t.cycle));
    assert!(
        overlap.count() > 10,
        "the two clients did not get the same messages"
    );

    // the counters printed at exit add up: every received sample was sent, decimated or not watched
    drop(p);
    for (name, st) in s.shutdown() {
        assert!(st.success(), "{name} exited with {st}: {}", s.logs(&name));
    }
    let log = s.logs("bridge");
    let counters: Value = log
        .split("counters ")
        .nth(1)
        .and_then(|r| serde_json::from_str(r.lines().next()?).ok())
        .unwrap_or_else(|| panic!("no counters at exit:\n{log}"));
    let f = &counters["foxglove"];
    let g = |k: &str| f[k].as_u64().unwrap_or_else(|| panic!("no {k} in {f}"));
    eprintln!("foxglove counters: {f}");
    assert!(g("sent") as usize >= seen[0].messages.len(), "{f}");
    assert!(g("decimated") > 10 * g("sent"), "{f}");
    let accounted = g("sent") + g("decimated") + g("unwatched");
    assert!(
        (accounted..=accounted + 1).contains(&g("received")),
        "every sample counted once (one may be pending at exit): {f}"
    );
    assert_eq!((g("clients"), g("subscriptions")), (0, 0), "{f}");
}
