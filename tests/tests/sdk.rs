//! External planners against the bare stack, as a user runs them: `hiprehab stack --enable`
//! (emulator, motor-io, hiprehabd, logger; no planner), then, in its printed domain and with its
//! printed config, every Rust example of `hiprehab-planner` (`external_planner`, the custom
//! `Trajectory` on the planner's check/pacing/supervision; `setpoint_monitor` checking every
//! setpoint it publishes) and the Python package's ~20-line custom planner
//! (clients/python/examples/custom_planner.py). Each completes (exit 0), the daemon rejected
//! nothing and stayed Enabled; Ctrl-C stops the stack (exit 0), nothing of the domain is left.
//!
//! Needs the examples built (`cargo build --workspace --examples`, tests/run-all.sh does) and
//! the Python venv of tests/python_planner.sh (created on first use from PyPI).

use hiprehab_tests::{
    assert_running_in_domain, bin, bin_dir, domain_processes, iceoryx2_leftovers, repo_root,
};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

struct BareStack {
    child: Child,
    stdout: PathBuf,
    out: PathBuf,
    prefix: String,
    root: PathBuf,
    _tmp: tempfile::TempDir,
}

impl BareStack {
    fn start() -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("out");
        let stdout = tmp.path().join("stack.stdout");
        let repo = repo_root();
        let child = Command::new(bin("hiprehab"))
            .args(["stack", "--enable", "--config"])
            .arg(repo.join("config/hiprehab.toml"))
            .arg("--out")
            .arg(&out)
            .current_dir(&repo)
            // The binaries are built (the harness requires it, tests/src/lib.rs): not under
            // cargo, so `hiprehab stack` does not rebuild them itself (a `cargo build --bins`
            // resolves features without the examples' dev-dependencies and recompiles half the
            // tree: 90 s in CI's fresh clone), as tests/demo.rs does.
            .env_remove("CARGO")
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout).unwrap())
            .stderr(std::fs::File::create(tmp.path().join("stack.stderr")).unwrap())
            // Its own process group: the test's Ctrl-C goes to the group, as a terminal's would.
            .process_group(0)
            .spawn()
            .expect("spawn hiprehab stack");
        let mut s = BareStack {
            child,
            stdout,
            out,
            prefix: String::new(),
            root: PathBuf::new(),
            _tmp: tmp,
        };
        let start = Instant::now();
        while !s.text().contains("hiprehab stack: ready") {
            if let Some(st) = s.child.try_wait().unwrap() {
                panic!("hiprehab stack exited at start ({st})\n{}", s.dump());
            }
            assert!(
                start.elapsed() < Duration::from_secs(90),
                "hiprehab stack not ready within 90 s\n{}",
                s.dump()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        let text = s.text();
        let field = |key: &str| -> String {
            let line = text
                .lines()
                .find(|l| l.trim_start().starts_with("export "))
                .unwrap_or_else(|| panic!("no export line:\n{text}"));
            let at = line
                .find(&format!("{key}="))
                .unwrap_or_else(|| panic!("no {key}= in {line:?}"))
                + key.len()
                + 1;
            line[at..].split_whitespace().next().unwrap().to_string()
        };
        s.prefix = field(hiprehab_shm::ENV_PREFIX);
        s.root = PathBuf::from(field(hiprehab_shm::ENV_ROOT));
        assert_eq!(
            s.prefix,
            format!("hrstack{}_", s.child.id()),
            "the stack's prefix is its pid's"
        );
        let procs = assert_running_in_domain(
            &s.prefix,
            &[
                "hiprehab-emulator",
                "hiprehab-motor-io",
                "hiprehabd",
                "hiprehab-logger",
            ],
        );
        assert!(
            !procs.iter().any(|p| p == "hiprehab-planner"),
            "a bare stack runs no planner: {procs:?}"
        );
        s
    }

    fn text(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    fn dump(&self) -> String {
        let mut d = format!(
            "--- stack stdout\n{}\n--- stack stderr\n{}",
            self.text(),
            std::fs::read_to_string(self.stdout.with_extension("stderr")).unwrap_or_default()
        );
        for n in ["hiprehabd", "motor-io", "emulator", "logger"] {
            d.push_str(&format!(
                "\n--- {n}.log\n{}",
                std::fs::read_to_string(self.out.join(format!("{n}.log"))).unwrap_or_default()
            ));
        }
        d
    }

    fn config(&self) -> PathBuf {
        let c = self.out.join("stack-config.toml");
        assert!(
            self.text().contains(&format!("--config {}", c.display())),
            "the stack prints its config {}:\n{}",
            c.display(),
            self.text()
        );
        c
    }

    /// `program` in the stack's domain, as the printed `export` line sets it up.
    fn command(&self, program: &Path) -> Command {
        let mut c = Command::new(program);
        c.env(hiprehab_shm::ENV_PREFIX, &self.prefix)
            .env(hiprehab_shm::ENV_ROOT, &self.root)
            .current_dir(repo_root())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        c
    }

    fn status(&self) -> serde_json::Value {
        let o = self
            .command(&bin("hiprehab"))
            .args(["status", "--json"])
            .output()
            .unwrap();
        serde_json::from_slice(&o.stdout)
            .unwrap_or_else(|e| panic!("status: {e}: {}", String::from_utf8_lossy(&o.stderr)))
    }

    /// Runs `cmd` to completion (killed after `timeout`); asserts exit 0, the daemon still
    /// Enabled and nothing rejected.
    fn run_planner(&self, what: &str, mut cmd: Command, timeout: Duration) -> Output {
        let child = cmd.spawn().unwrap_or_else(|e| panic!("{what}: {e}"));
        let pid = child.id() as i32;
        let h = std::thread::spawn(move || child.wait_with_output().unwrap());
        let start = Instant::now();
        while !h.is_finished() {
            if start.elapsed() > timeout {
                let _ = nix::sys::signal::kill(
                    nix::unistd::Pid::from_raw(pid),
                    nix::sys::signal::Signal::SIGKILL,
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let o = h.join().unwrap();
        let (so, se) = (
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr),
        );
        assert!(
            o.status.success(),
            "{what} failed ({}):\n{so}\n{se}\n{}",
            o.status,
            self.dump()
        );
        assert!(
            so.contains("completed: "),
            "{what}: no completion line:\n{so}"
        );
        let st = self.status();
        assert_eq!(
            st["state"], "enabled",
            "{what}: the daemon left Enabled: {st}"
        );
        assert_eq!(
            st["counters"]["rejected_setpoints"], 0,
            "{what}: the daemon rejected setpoints: {st}"
        );
        eprintln!("{what}:\n{so}");
        o
    }

    /// Ctrl-C to the stack's process group: it disables, stops everything, exits 0.
    fn stop(mut self) {
        let pid = self.child.id() as i32;
        nix::sys::signal::killpg(
            nix::unistd::Pid::from_raw(pid),
            nix::sys::signal::Signal::SIGINT,
        )
        .unwrap();
        let start = Instant::now();
        let st = loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                break st;
            }
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "the stack did not stop within 60 s of SIGINT\n{}",
                self.dump()
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        assert!(
            st.success(),
            "hiprehab stack after Ctrl-C: {st}\n{}",
            self.dump()
        );
        assert!(
            self.text().contains("== stack stopped in"),
            "{}",
            self.text()
        );
        assert!(
            domain_processes(&self.prefix).is_empty(),
            "processes left in the domain: {:?}",
            domain_processes(&self.prefix)
        );
        let left = iceoryx2_leftovers(&self.prefix, &self.root);
        assert!(left.is_empty(), "iceoryx2 resources left behind: {left:?}");
    }
}

fn example(name: &str) -> PathBuf {
    let p = bin_dir().join("examples").join(name);
    assert!(
        p.exists(),
        "{} not built: run `cargo build --workspace --examples`",
        p.display()
    );
    p
}

#[test]
fn external_planners_run_against_the_bare_stack() {
    let s = BareStack::start();
    let cfg = s.config();
    let cfg_s = cfg.display().to_string();

    // The Rust custom trajectory, with the setpoint monitor checking every setpoint it sends.
    let mut monitor = s.command(&example("setpoint_monitor"));
    monitor.args([
        "--seconds",
        "120",
        "--idle-s",
        "3",
        "--every",
        "0",
        "--json",
    ]);
    let monitor = monitor.spawn().unwrap();
    let mut ext = s.command(&example("external_planner"));
    ext.args(["--config", &cfg_s, "--rate-hz", "200"]);
    let out = s.run_planner(
        "external_planner (Rust Trajectory)",
        ext,
        Duration::from_secs(120),
    );
    let so = String::from_utf8_lossy(&out.stdout);
    assert!(
        so.contains("figure-eight") && so.contains("re-approaches 0"),
        "{so}"
    );
    let m = monitor.wait_with_output().unwrap();
    assert!(
        m.status.success(),
        "setpoint_monitor: {}\n{}",
        String::from_utf8_lossy(&m.stdout),
        String::from_utf8_lossy(&m.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(m.stdout.trim_ascii())
        .unwrap_or_else(|e| panic!("monitor JSON: {e}: {}", String::from_utf8_lossy(&m.stdout)));
    eprintln!("setpoint_monitor: {summary}");

    // The same trajectory checked only (no stream), then refused when it cannot fit.
    let o = s
        .command(&example("external_planner"))
        .args(["--config", &cfg_s, "--check"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("figure-eight"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );

    // The Python package's custom planner (pip-installed into the test venv).
    let setup = Command::new(repo_root().join("tests/python_planner.sh"))
        .arg("--setup")
        .output()
        .unwrap();
    assert!(
        setup.status.success(),
        "venv: {}",
        String::from_utf8_lossy(&setup.stderr)
    );
    let mut py = s.command(&repo_root().join("tests/python_planner.sh"));
    py.arg(repo_root().join("clients/python/examples/custom_planner.py"))
        .args(["--config", &cfg_s, "--rate-hz", "200"]);
    let out = s.run_planner(
        "custom_planner.py (Python package)",
        py,
        Duration::from_secs(120),
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("re-approaches 0"));

    s.stop();
}
