//! `hiprehab demo`: the whole stack on the motor emulator, as child processes, in a private
//! iceoryx2 domain — emulator (pty) → motor-io (serial backend) → hiprehabd → logger → planner.
//! Enables, runs the session, disables, shuts everything down, prints the Table-4 style summary,
//! the timing percentiles and the paths of the log and the plots. Ctrl-C at any time ramps the
//! motion down (planner), disables, then stops every process.

use anyhow::{bail, Context, Result};
use hiprehab_shm::{ControlCommand, State};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Options of the demo.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Config file for every process.
    pub config: PathBuf,
    /// Session file for the planner.
    pub session: PathBuf,
    /// Output directory (logs, plots, process logs).
    pub out: PathBuf,
    /// Motor side: `serial` (emulator over a pty, default) or `sim` (plant inside motor-io).
    pub backend: String,
}

struct Proc {
    name: &'static str,
    child: Child,
}

struct Procs {
    list: Vec<Proc>,
    dir: PathBuf,
    env: Vec<(String, String)>,
    bin_dir: PathBuf,
}

impl Procs {
    fn spawn(&mut self, name: &'static str, bin: &str, args: &[String]) -> Result<()> {
        let path = self.bin_dir.join(bin);
        if !path.exists() {
            bail!("{} not found: build the workspace first (cargo build --release)", path.display());
        }
        let log = std::fs::File::create(self.dir.join(format!("{name}.log")))?;
        let log2 = log.try_clone()?;
        let child = Command::new(&path)
            .args(args)
            .envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log2)
            .spawn()
            .with_context(|| format!("starting {bin}"))?;
        self.list.push(Proc { name, child });
        Ok(())
    }

    fn alive(&mut self, name: &str) -> bool {
        self.list.iter_mut().find(|p| p.name == name).is_some_and(|p| matches!(p.child.try_wait(), Ok(None)))
    }

    fn exit_status(&mut self, name: &str) -> Option<std::process::ExitStatus> {
        self.list.iter_mut().find(|p| p.name == name).and_then(|p| p.child.try_wait().ok().flatten())
    }

    fn signal(&mut self, name: &str, sig: libc::c_int) {
        if let Some(p) = self.list.iter_mut().find(|p| p.name == name) {
            // SAFETY: plain kill(2) on our own child.
            unsafe { libc::kill(p.child.id() as libc::pid_t, sig) };
        }
    }

    fn stop(&mut self, name: &str, timeout: Duration) -> Option<std::process::ExitStatus> {
        self.signal(name, libc::SIGTERM);
        let start = Instant::now();
        let p = self.list.iter_mut().find(|p| p.name == name)?;
        loop {
            if let Ok(Some(st)) = p.child.try_wait() {
                return Some(st);
            }
            if start.elapsed() > timeout {
                let _ = p.child.kill();
                return p.child.wait().ok();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }
}

impl Drop for Procs {
    fn drop(&mut self) {
        for p in self.list.iter_mut().rev() {
            if matches!(p.child.try_wait(), Ok(None)) {
                // SAFETY: kill(2) on our own child.
                unsafe { libc::kill(p.child.id() as libc::pid_t, libc::SIGTERM) };
            }
        }
        for p in self.list.iter_mut().rev() {
            let start = Instant::now();
            while matches!(p.child.try_wait(), Ok(None)) && start.elapsed() < Duration::from_secs(5) {
                std::thread::sleep(Duration::from_millis(10));
            }
            let _ = p.child.kill();
            let _ = p.child.wait();
        }
    }
}

fn request(cmd: ControlCommand) -> Result<hiprehab_shm::ControlResponse> {
    crate::control::request(cmd, Duration::from_secs(2))
}

fn wait_until(what: &str, timeout: Duration, mut f: impl FnMut() -> Result<bool>) -> Result<()> {
    let start = Instant::now();
    loop {
        if f()? {
            return Ok(());
        }
        if start.elapsed() > timeout {
            bail!("timed out after {:?} waiting for {what}", timeout);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Run the demo.
pub fn run(opts: DemoOptions) -> Result<()> {
    let root = unsafe { libc::geteuid() } == 0;
    let rt = if root { "require" } else { "degrade" };
    if !root {
        eprintln!("hiprehab demo: WARNING: not root — no SCHED_FIFO, no pinning, no memory locking: running DEGRADED (timing figures will be worse)");
    }
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let out = std::fs::canonicalize(&opts.out)?;
    let user_cfg = std::fs::canonicalize(&opts.config).with_context(|| format!("config {}", opts.config.display()))?;
    let session = std::fs::canonicalize(&opts.session).with_context(|| format!("session {}", opts.session.display()))?;
    let mut demo_cfg = hiprehab::config::Config::load(&user_cfg)?;
    // The demo runs on an unprepared desktop or VM, where one process can stall for 4–20 ms
    // while the others run: a 3-cycle feedback watchdog (the production default, for a
    // PREEMPT_RT controller) would fault on such a stall. The demo widens it, says so, and
    // leaves config/hiprehab.toml strict.
    let widened = demo_cfg.daemon.feedback_timeout_cycles.max(50);
    if widened != demo_cfg.daemon.feedback_timeout_cycles {
        println!(
            "hiprehab demo: feedback watchdog widened from {} to {widened} cycles for this non-RT machine (production default unchanged)",
            demo_cfg.daemon.feedback_timeout_cycles
        );
        demo_cfg.daemon.feedback_timeout_cycles = widened;
    }
    let cfg = out.join("demo-config.toml");
    std::fs::write(&cfg, toml::to_string(&demo_cfg)?).with_context(|| format!("writing {}", cfg.display()))?;
    let bin_dir = std::env::current_exe()?.parent().map(Path::to_path_buf).context("binary directory")?;
    // A private iceoryx2 domain: a production stack on the same machine is never touched.
    let prefix = format!("hrdemo{}_", std::process::id());
    std::env::set_var(hiprehab_shm::ENV_PREFIX, &prefix);
    let env = vec![(hiprehab_shm::ENV_PREFIX.to_string(), prefix.clone())];
    let mut procs = Procs { list: Vec::new(), dir: out.clone(), env, bin_dir };

    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let f = interrupted.clone();
        ctrlc::set_handler(move || f.store(true, Ordering::SeqCst)).context("Ctrl-C handler")?;
    }
    let c = cfg.display().to_string();
    println!("hiprehab demo: private iceoryx2 domain {prefix:?}, output in {}", out.display());

    // Motor side.
    let mut mio_args = vec!["--config".into(), c.clone(), "--rt".into(), rt.into()];
    if opts.backend == "serial" {
        let link = out.join("emulator.pty");
        let _ = std::fs::remove_file(&link);
        procs.spawn("emulator", "hiprehab-emulator", &["--config".into(), c.clone(), "--pty".into(), "--pty-link".into(), link.display().to_string()])?;
        wait_until("the emulator's pty", Duration::from_secs(10), || Ok(link.exists() && !std::fs::read_to_string(&link)?.trim().is_empty()))
            .map_err(|e| anyhow::anyhow!("{e}\nemulator log:\n{}", procs.log("emulator")))?;
        let pty = std::fs::read_to_string(&link)?.trim().to_string();
        println!("  emulator on {pty}");
        mio_args.extend(["--backend".into(), "serial".into(), "--serial-device".into(), pty]);
    } else {
        mio_args.extend(["--backend".into(), "sim".into()]);
    }
    procs.spawn("hiprehabd", "hiprehabd", &["--config".into(), c.clone(), "--rt".into(), rt.into(), "--hgrm-dir".into(), out.join("timing").display().to_string()])?;
    wait_until("hiprehabd", Duration::from_secs(10), || Ok(request(ControlCommand::Status).is_ok()))
        .map_err(|e| anyhow::anyhow!("{e}\nhiprehabd log:\n{}", procs.log("hiprehabd")))?;
    procs.spawn("motor-io", "hiprehab-motor-io", &mio_args)?;
    wait_until("motor feedback", Duration::from_secs(10), || Ok(request(ControlCommand::Status)?.counters.feedback_received > 100))
        .map_err(|e| anyhow::anyhow!("{e}\nmotor-io log:\n{}", procs.log("motor-io")))?;
    let logs = out.join("logs");
    procs.spawn("logger", "hiprehab-logger", &["--config".into(), c.clone(), "--out-dir".into(), logs.display().to_string(), "--name".into(), "demo".into()])?;
    std::thread::sleep(Duration::from_millis(300));
    if !procs.alive("logger") {
        bail!("the logger exited at start:\n{}", procs.log("logger"));
    }
    let r = request(ControlCommand::Enable)?;
    if !r.is_accepted() {
        bail!("enable refused: {}", r.message());
    }
    println!("  enabled; running session {}", session.display());
    procs.spawn("planner", "hiprehab-planner", &["--config".into(), c.clone(), "--session".into(), session.display().to_string()])?;

    // Run until the planner finishes, the daemon leaves Enabled, or Ctrl-C.
    let started = Instant::now();
    let mut outcome = Ok(());
    loop {
        if interrupted.load(Ordering::SeqCst) {
            println!("\n  Ctrl-C: ramping the motion down, then stopping every process");
            procs.signal("planner", libc::SIGINT);
            let t = Instant::now();
            while procs.alive("planner") && t.elapsed() < Duration::from_secs(3) {
                std::thread::sleep(Duration::from_millis(20));
            }
            outcome = Err(anyhow::anyhow!("interrupted"));
            break;
        }
        if let Some(st) = procs.exit_status("planner") {
            if !st.success() {
                outcome = Err(anyhow::anyhow!("the planner failed ({st}):\n{}", procs.log("planner")));
            }
            break;
        }
        if let Ok(s) = request(ControlCommand::Status) {
            if s.state() != Some(State::Enabled) {
                outcome = Err(anyhow::anyhow!("the daemon left Enabled: {}", s.message()));
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = request(ControlCommand::Disable);
    let stats = request(ControlCommand::Stats).ok();
    let final_status = request(ControlCommand::Status).ok();
    let run_s = started.elapsed().as_secs_f64();
    procs.stop("planner", Duration::from_secs(3));
    let logger_st = procs.stop("logger", Duration::from_secs(20));
    let daemon_st = procs.stop("hiprehabd", Duration::from_secs(10));
    procs.stop("motor-io", Duration::from_secs(5));
    procs.stop("emulator", Duration::from_secs(5));
    drop(procs);

    // Summary.
    println!("\n== session done in {run_s:.1} s ==");
    if let Some(s) = &final_status {
        let faults: Vec<&str> = s.fault_names().collect();
        println!("final state {}, faults: {}", s.state().map(|s| s.as_str()).unwrap_or("?"), if faults.is_empty() { "none".into() } else { faults.join(", ") });
        let c = &s.counters;
        println!("cycles {}  deadline misses {}  overruns {}  setpoints accepted {} rejected {}", c.cycles, c.deadline_misses, c.overruns, c.accepted_setpoints, c.rejected_setpoints);
    }
    if let Some(st) = &stats {
        println!("\ntiming (µs)      count       p50       p99     p99.9    p99.99       max");
        for (n, s) in [("wake-up", st.wake_latency), ("compute", st.compute), ("round trip", st.round_trip)] {
            let us = |x: u64| x as f64 / 1000.0;
            println!("{:<12} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}", n, s.count, us(s.p50_ns), us(s.p99_ns), us(s.p999_ns), us(s.p9999_ns), us(s.max_ns));
        }
    }
    match logger_st {
        Some(st) if st.success() => {}
        other => eprintln!("warning: the logger exited with {other:?}"),
    }
    if daemon_st.is_some_and(|s| !s.success()) {
        eprintln!("warning: hiprehabd exited with {daemon_st:?}");
    }
    let summary = find_with_ext(&logs, "md");
    if let Some(md) = &summary {
        println!("\n{}", std::fs::read_to_string(md).unwrap_or_default());
    }
    if let Some(log) = find_with_ext(&logs, "mcap") {
        println!("log: {}", log.display());
        let plots = out.join("plots");
        match hiprehab_log::report(&log, &plots) {
            Ok(paths) => {
                for p in &paths.png {
                    println!("plot: {}", p.display());
                }
                println!("report summary: {}", paths.summary_md.display());
            }
            Err(e) => eprintln!("warning: report failed: {e:#}"),
        }
    } else {
        eprintln!("warning: no MCAP log found in {}", logs.display());
    }
    println!("timing histograms (.hgrm): {}", out.join("timing").display());
    println!("process logs: {}/*.log", out.display());
    // No stale iceoryx2 resources of the demo domain may remain.
    let iox = hiprehab_shm::config_from_env()?;
    let _ = hiprehab_shm::cleanup_dead_nodes::<hiprehab_shm::iceoryx2::prelude::ipc::Service>(&iox);
    let leftovers: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with(&prefix)).collect())
        .unwrap_or_default();
    for n in &leftovers {
        // The per-domain management segment iceoryx2 keeps on purpose; nothing else should be here.
        if !n.ends_with(".global_mgmt") {
            eprintln!("warning: stale iceoryx2 object {n}");
        }
        let _ = std::fs::remove_file(Path::new("/dev/shm").join(n));
    }
    outcome
}

fn find_with_ext(dir: &Path, ext: &str) -> Option<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir).ok()?.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == ext)).collect();
    v.sort();
    v.pop()
}
