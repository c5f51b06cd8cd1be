//! `hiprehab stack --bridge FILE` as a user runs it (README's "the stack + bridge"): a bridge
//! file of their own with the console on a free loopback port and no `token_file`. The stack
//! starts emulator, motor-io, hiprehabd, the logger and hiprehab-bridge in one private domain,
//! writes a fresh operator token (mode 0600) and the derived bridge configuration (the console's
//! planner is the stack's binary with the stack's config, the sessions are config/sessions),
//! and prints the console's address and the token. Over HTTP: the console shows live state, a
//! control request without the token is refused (401), with it Enable is accepted and the
//! daemon becomes Enabled (the console's view and the stack's own state line), the session list
//! is the derived one; Ctrl-C stops every process (exit 0), nothing of the domain is left.
//! A bridge file with an unknown key fails before any process starts, naming the key.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use hiprehab_tests::{
    assert_running_in_domain, bin, bin_dir, domain_processes, iceoryx2_leftovers, repo_root,
};
use serde_json::Value;

/// One stack at a time on the 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

/// A generous bound for each step (the stack starts within seconds).
const T: Duration = Duration::from_secs(30);

/// `hiprehab stack --bridge <bridge>` with its stdout and stderr in files of `dir`.
struct StackRun {
    child: Child,
    dir: PathBuf,
    out: PathBuf,
}

impl StackRun {
    fn start(dir: &Path, bridge: &Path) -> Self {
        let out = dir.join("out");
        let child = Command::new(bin("hiprehab"))
            .args(["stack", "--config"])
            .arg(repo_root().join("config/hiprehab.toml"))
            .arg("--out")
            .arg(&out)
            .arg("--bridge")
            .arg(bridge)
            .current_dir(repo_root())
            // The binaries are built: not under cargo, so the stack builds nothing (sdk.rs).
            .env_remove("CARGO")
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(dir.join("stack.stdout")).unwrap())
            .stderr(std::fs::File::create(dir.join("stack.stderr")).unwrap())
            // Its own process group: the test's Ctrl-C goes to the group, as a terminal's would.
            .process_group(0)
            .spawn()
            .expect("spawn hiprehab stack");
        StackRun {
            child,
            dir: dir.to_path_buf(),
            out,
        }
    }

    /// The stack's private domain prefix (its pid's, see clients/cli/src/demo.rs).
    fn prefix(&self) -> String {
        format!("hrstack{}_", self.child.id())
    }

    fn root(&self) -> PathBuf {
        PathBuf::from(format!("/tmp/hrstack{}", self.child.id()))
    }

    fn stdout(&self) -> String {
        std::fs::read_to_string(self.dir.join("stack.stdout")).unwrap_or_default()
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(self.dir.join("stack.stderr")).unwrap_or_default()
    }

    fn dump(&self) -> String {
        let mut d = format!(
            "--- stack stdout\n{}\n--- stack stderr\n{}",
            self.stdout(),
            self.stderr()
        );
        for n in ["bridge", "hiprehabd", "motor-io", "emulator", "logger"] {
            d.push_str(&format!(
                "\n--- {n}.log\n{}",
                std::fs::read_to_string(self.out.join(format!("{n}.log"))).unwrap_or_default()
            ));
        }
        d
    }

    /// Waits for the stack to exit (SIGKILL to its group after `timeout`, then a panic).
    fn wait(&mut self, timeout: Duration, what: &str) -> ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                return st;
            }
            if start.elapsed() > timeout {
                let _ = nix::sys::signal::killpg(
                    nix::unistd::Pid::from_raw(self.child.id() as i32),
                    nix::sys::signal::Signal::SIGKILL,
                );
                hiprehab_tests::kill_domain_processes(&self.prefix());
                panic!(
                    "the stack did not exit within {timeout:?} {what}\n{}",
                    self.dump()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Nothing of the stack's domain runs or is left in shared memory.
    fn assert_nothing_left(&self) {
        let procs = domain_processes(&self.prefix());
        assert!(procs.is_empty(), "processes left in the domain: {procs:?}");
        let left = iceoryx2_leftovers(&self.prefix(), &self.root());
        assert!(left.is_empty(), "iceoryx2 resources left behind: {left:?}");
    }
}

impl Drop for StackRun {
    /// A failed test leaves no stack behind.
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = nix::sys::signal::killpg(
                nix::unistd::Pid::from_raw(self.child.id() as i32),
                nix::sys::signal::Signal::SIGKILL,
            );
            let _ = self.child.wait();
        }
        hiprehab_tests::kill_domain_processes(&self.prefix());
    }
}

/// A loopback port nobody listens on now (the kernel's choice, released for the bridge).
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// One HTTP/1.1 request (`Connection: close`): the status and the body as JSON.
fn http(addr: &str, method: &str, path: &str, token: Option<&str>) -> (u16, Value) {
    let mut c = TcpStream::connect(addr).expect("connect to the console");
    c.set_read_timeout(Some(T)).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: 0\r\n"
    );
    if let Some(t) = token {
        req.push_str(&format!("Authorization: Bearer {t}\r\n"));
    }
    req.push_str("\r\n");
    c.write_all(req.as_bytes()).unwrap();
    let mut raw = Vec::new();
    c.read_to_end(&mut raw).unwrap();
    let text = String::from_utf8_lossy(&raw);
    let (head, body) = text.split_once("\r\n\r\n").expect("an HTTP answer");
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    let v = serde_json::from_str(body).unwrap_or_else(|_| Value::String(body.to_string()));
    (status, v)
}

fn get(addr: &str, path: &str) -> Value {
    let (status, v) = http(addr, "GET", path, None);
    assert_eq!(status, 200, "GET {path}: {v}");
    v
}

/// The text after `marker` on the first stdout line that has it, up to `end`.
fn printed(text: &str, marker: &str, end: char) -> Option<String> {
    let rest = text.lines().find_map(|l| l.split_once(marker))?.1;
    Some(rest.split(end).next()?.trim().to_string())
}

#[test]
fn the_stack_runs_the_bridge_with_a_fresh_token_and_stops_it_on_ctrl_c() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let bridge = tmp.path().join("my-bridge.toml");
    // No token_file, no sessions_dir, placeholder planner paths: the stack fills them in.
    std::fs::write(
        &bridge,
        format!(
            "[console]\nenabled = true\nlisten = \"127.0.0.1:{port}\"\nrate_hz = 20.0\n\
             deadman_timeout_ms = 10000\nplanner_bin = \"/nonexistent/hiprehab-planner\"\n\n\
             [foxglove]\nenabled = false\n\n[zenoh]\nenabled = false\n"
        ),
    )
    .unwrap();
    let mut s = StackRun::start(tmp.path(), &bridge);

    let start = Instant::now();
    while !s.stdout().contains("hiprehab stack: ready") {
        if let Some(st) = s.child.try_wait().unwrap() {
            panic!("hiprehab stack exited at start ({st})\n{}", s.dump());
        }
        assert!(start.elapsed() < T, "not ready within {T:?}\n{}", s.dump());
        std::thread::sleep(Duration::from_millis(50));
    }
    let text = s.stdout();
    eprintln!("{text}");
    let addr = printed(&text, "operator console: http://", '/')
        .unwrap_or_else(|| panic!("no console address printed:\n{text}"));
    assert_eq!(addr, format!("127.0.0.1:{port}"), "{text}");
    let token_line = printed(&text, "the console's operator token (in ", '\n')
        .unwrap_or_else(|| panic!("no token printed:\n{text}"));
    let (token_file, token) = token_line
        .split_once("): ")
        .unwrap_or_else(|| panic!("token line {token_line:?}"));
    let (token_file, token) = (PathBuf::from(token_file), token.to_string());
    assert!(token.len() >= 16, "a short token {token:?}");

    // The token file: only its owner reads it, and it holds the printed token.
    let meta = std::fs::metadata(&token_file).unwrap();
    assert_eq!(
        meta.permissions().mode() & 0o777,
        0o600,
        "{}",
        token_file.display()
    );
    assert_eq!(
        std::fs::read_to_string(&token_file).unwrap().trim_end(),
        token
    );

    // The derived configuration: the stack's planner and config, the token, the sessions.
    let derived: toml::Table = std::fs::read_to_string(s.out.join("bridge-config.toml"))
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(
        derived["token_file"].as_str(),
        token_file.to_str(),
        "{derived}"
    );
    let console = derived["console"].as_table().unwrap();
    assert_eq!(
        console["planner_bin"].as_str().map(PathBuf::from),
        Some(bin_dir().join("hiprehab-planner")),
        "{derived}"
    );
    assert_eq!(
        console["robot_config"].as_str().map(PathBuf::from),
        Some(s.out.join("stack-config.toml")),
        "{derived}"
    );

    // Every process in the stack's one domain, the bridge included.
    assert_running_in_domain(
        &s.prefix(),
        &[
            "hiprehab-emulator",
            "hiprehab-motor-io",
            "hiprehabd",
            "hiprehab-logger",
            "hiprehab-bridge",
        ],
    );

    // Live state: the daemon's telemetry through the console, the token configured.
    let start = Instant::now();
    let state = loop {
        let st = get(&addr, "/api/state");
        if st["telemetry"]["state"] == "disabled" {
            break st;
        }
        assert!(start.elapsed() < T, "no live state: {st}\n{}", s.dump());
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(state["console"]["token_configured"], true, "{state}");
    assert_eq!(state["telemetry"]["motors"][0]["name"], "right1", "{state}");

    // The sessions the console offers: the derived config's (config/sessions).
    let sessions = get(&addr, "/api/sessions");
    let list = sessions["sessions"].as_array().cloned().unwrap_or_default();
    assert!(!list.is_empty(), "no sessions offered: {sessions}");
    for name in &list {
        let name = name.as_str().unwrap();
        assert!(
            repo_root().join("config/sessions").join(name).is_file(),
            "{name} is not in config/sessions: {sessions}"
        );
    }

    // Control: refused without the token, Enable accepted with it.
    let (status, v) = http(&addr, "POST", "/api/enable", None);
    assert_eq!(status, 401, "enable without the token: {v}");
    let (status, v) = http(&addr, "POST", "/api/enable", Some(&token));
    assert_eq!(status, 200, "enable with the token: {v}");
    assert_eq!(v["accepted"], true, "{v}");
    let start = Instant::now();
    loop {
        // the dead-man's heartbeat, as the console's page sends it
        assert_eq!(
            http(&addr, "POST", "/api/heartbeat", Some(&token)).0,
            200,
            "heartbeat"
        );
        let st = get(&addr, "/api/state");
        if st["telemetry"]["state"] == "enabled" && s.stdout().contains("hiprehabd enabled") {
            break;
        }
        assert!(
            start.elapsed() < T,
            "not Enabled by the console: {st}\n{}",
            s.dump()
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // Ctrl-C: disabled, every process stopped, exit 0.
    nix::sys::signal::killpg(
        nix::unistd::Pid::from_raw(s.child.id() as i32),
        nix::sys::signal::Signal::SIGINT,
    )
    .unwrap();
    let st = s.wait(Duration::from_secs(60), "after SIGINT");
    assert!(
        st.success(),
        "hiprehab stack after Ctrl-C: {st}\n{}",
        s.dump()
    );
    assert!(s.stdout().contains("== stack stopped in"), "{}", s.dump());
    s.assert_nothing_left();
    assert!(
        TcpStream::connect(&addr).is_err(),
        "the console still answers on {addr}"
    );
}

#[test]
fn a_bad_bridge_file_fails_before_anything_starts_naming_the_key() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let bridge = tmp.path().join("bad-bridge.toml");
    std::fs::write(
        &bridge,
        format!(
            "[console]\nenabled = true\nlisten = \"127.0.0.1:{}\"\nlisten_port = 8080\n",
            free_port()
        ),
    )
    .unwrap();
    let mut s = StackRun::start(tmp.path(), &bridge);
    let st = s.wait(T, "with a bad bridge file");
    assert_eq!(st.code(), Some(1), "{}", s.dump());
    assert!(
        s.stderr().contains("listen_port"),
        "the error does not name the key:\n{}",
        s.dump()
    );
    assert!(
        !s.out.join("emulator.log").exists() && !s.out.join("hiprehabd.log").exists(),
        "the stack started before checking the bridge file:\n{}",
        s.dump()
    );
    // no token is told, and none is left on disk, for a configuration that never ran
    assert!(
        !s.stdout().contains("operator token") && !s.out.join("bridge.token").exists(),
        "a token for a refused configuration:\n{}",
        s.dump()
    );
    s.assert_nothing_left();
}
