//! `hiprehab demo`: the whole stack on the motor emulator, as child processes, in a private
//! iceoryx2 domain — emulator (pty) → motor-io (serial backend) → hiprehabd → logger → planner.
//! Enables, runs the session, disables, shuts everything down, prints the Table-4 style summary,
//! the timing percentiles and the paths of the log and the plots.
//!
//! * **Ctrl-C (SIGINT) or SIGTERM at any time** stops the motion safely, then every process:
//!   before the robot is enabled it only stops the processes; while the session runs, the
//!   planner ramps the motion down to rest, the daemon is disabled (0 V), then the planner,
//!   logger, hiprehabd, motor-io and the emulator are stopped in that order. The children run in
//!   their own process groups, so a terminal's Ctrl-C reaches only the demo (which orders the
//!   shutdown) and not every process at once; each child gets SIGTERM if the demo itself dies
//!   (`PR_SET_PDEATHSIG`). The log written so far and its summary are kept.
//! * **Exit status**: 0 when the session completed; 130 after SIGINT, 143 after SIGTERM; 1 on
//!   any failure (a process failed, the daemon left Enabled, …).
//! * **Private iceoryx2 domain**: prefix `hrdemo<pid>_` and root directory `/tmp/hrdemo<pid>`
//!   (`HIPREHAB_IOX2_PREFIX` / `HIPREHAB_IOX2_ROOT` for every child, printed at start so operator
//!   commands can join it); a production stack on the same machine is never touched, and the
//!   domain's shared memory and root directory are removed at the end (anything left behind by a
//!   process is named in a warning).
//! * **Real-time privileges**: with them (root, or CAP_SYS_NICE + CAP_IPC_LOCK / RLIMIT_RTPRIO +
//!   unlimited RLIMIT_MEMLOCK) every process runs with `--rt require`; without them (checked by
//!   trying SCHED_FIFO, not by the user id, so root in a container without CAP_SYS_NICE counts as
//!   without) the demo prints a WARNING and runs every process with `--rt degrade`.
//!
//! `hiprehab stack` is the same code without the planner ([`DemoOptions::session`] `None`): the
//! emulator, motor-io, hiprehabd and the logger in a private domain (prefix `hrstack<pid>_`, root
//! `/tmp/hrstack<pid>`), then it prints the domain's variables and the commands that point a
//! planner at it, and waits — printing the daemon's state changes — until Ctrl-C or SIGTERM,
//! which disables the daemon and stops every process in the same order (exit 0; 1 when a process
//! of the stack failed). `--enable` enables the daemon once it has feedback (an operator's
//! request, as `hiprehab enable` would be); without it the stack waits Disabled.

use anyhow::{bail, Context, Result};
use hiprehab_shm::{ControlCommand, State};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicI32, Ordering};
use std::time::{Duration, Instant};

/// Options of the demo.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Config file for every process.
    pub config: PathBuf,
    /// The planner's session; `None`: a bare stack (`hiprehab stack`), no planner, runs until a
    /// signal.
    pub session: Option<Session>,
    /// Bare stack only: enable the daemon once it has motor feedback.
    pub enable: bool,
    /// Output directory (logs, plots, process logs).
    pub out: PathBuf,
    /// Motor side: `serial` (emulator over a pty, default) or `sim` (plant inside motor-io).
    pub backend: String,
    /// The patient's leg weighs on the motors: the emulator loads them with the leg's gravity
    /// and the daemon's feed-forward models it (`[gravity]` of the config, switched on).
    pub gravity: bool,
    /// Bare stack only: also run `hiprehab-bridge` with this configuration (docs/BRIDGE.md:
    /// the operator console, the Foxglove live view, Zenoh), in the stack's domain.
    pub bridge: Option<PathBuf>,
}

/// The session the demo runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Session {
    /// A session file.
    File(PathBuf),
    /// The paper's session (config/sessions/paper.toml), compiled in.
    BuiltIn,
}

/// config/sessions/paper.toml, compiled in ([`Session::BuiltIn`]).
const BUILT_IN_SESSION: &str = include_str!("../../../config/sessions/paper.toml");
/// The file it is written to in the output directory.
const BUILT_IN_SESSION_NAME: &str = "session-paper.toml";

/// The demo was stopped by a signal; the process exits with [`Interrupted::exit_code`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interrupted {
    /// The signal (SIGINT or SIGTERM).
    pub signal: i32,
}

impl Interrupted {
    /// `128 + signal`: 130 for SIGINT, 143 for SIGTERM.
    pub fn exit_code(&self) -> i32 {
        128 + self.signal
    }
}

impl Interrupted {
    /// "SIGINT (Ctrl-C)", "SIGTERM".
    pub fn signal_name(&self) -> String {
        match self.signal {
            libc::SIGINT => "SIGINT (Ctrl-C)".into(),
            libc::SIGTERM => "SIGTERM".into(),
            s => format!("signal {s}"),
        }
    }
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "stopped by {}", self.signal_name())
    }
}

impl std::error::Error for Interrupted {}

/// First SIGINT/SIGTERM received (0 = none). Written only by the signal handler.
static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    // Async-signal-safe: one atomic operation. Keeps the first signal.
    let _ = SIGNAL.compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst);
}

fn install_signal_handlers() -> Result<()> {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction with a handler that only does an atomic store; SA_RESTART
        // so that system calls of the orchestration are not interrupted.
        let rc = unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as usize;
            sa.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut sa.sa_mask);
            libc::sigaction(sig, &sa, std::ptr::null_mut())
        };
        if rc != 0 {
            bail!(
                "installing the handler of signal {sig}: {}",
                std::io::Error::last_os_error()
            );
        }
    }
    Ok(())
}

/// The signal received so far, if any.
fn signal() -> Option<Interrupted> {
    match SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        signal => Some(Interrupted { signal }),
    }
}

/// `Err(Interrupted)` once a signal arrived: the start-up steps stop there.
fn check_signal() -> Result<()> {
    match signal() {
        Some(i) => Err(i.into()),
        None => Ok(()),
    }
}

fn cap_effective(bit: u32) -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("CapEff:").map(|v| v.trim().to_string()))
        })
        .and_then(|hex| u64::from_str_radix(&hex, 16).ok())
        .is_some_and(|caps| caps & (1u64 << bit) != 0)
}

/// Whether this process — and so its children, which inherit credentials and limits — may run
/// SCHED_FIFO at `priority` and lock its memory. `Err` names what is missing.
pub(crate) fn rt_privileges(priority: i32) -> std::result::Result<(), String> {
    let mut missing = Vec::new();
    // SCHED_FIFO, tried on a short-lived thread: covers CAP_SYS_NICE, RLIMIT_RTPRIO and a cgroup
    // without a real-time budget alike.
    let fifo = std::thread::spawn(move || {
        // SAFETY: sched_setscheduler(0, …) changes only the calling (throwaway) thread.
        let rc = unsafe {
            let mut p: libc::sched_param = std::mem::zeroed();
            p.sched_priority = priority;
            libc::sched_setscheduler(0, libc::SCHED_FIFO, &p)
        };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error())
        }
    })
    .join();
    match fifo {
        Ok(Ok(())) => {}
        Ok(Err(e)) => missing.push(format!("SCHED_FIFO {priority} refused ({e}; needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority})")),
        Err(_) => missing.push("SCHED_FIFO check failed".into()),
    }
    // Memory locking of a whole process: CAP_IPC_LOCK or no RLIMIT_MEMLOCK.
    const CAP_IPC_LOCK: u32 = 14;
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `lim` is a valid, writable rlimit.
    let unlimited = unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) } == 0
        && lim.rlim_cur == libc::RLIM_INFINITY;
    if !cap_effective(CAP_IPC_LOCK) && !unlimited {
        missing.push(format!(
            "no memory locking (no CAP_IPC_LOCK, RLIMIT_MEMLOCK {} KiB)",
            lim.rlim_cur / 1024
        ));
    }
    if missing.is_empty() {
        Ok(())
    } else {
        Err(missing.join("; "))
    }
}

/// The private iceoryx2 domain of one demo run (prefix + root directory), removed at the end.
struct Domain {
    prefix: String,
    root: PathBuf,
}

impl Domain {
    /// Creates the root directory and sets both variables for this process and its children.
    fn new(tag: &str) -> Result<Self> {
        let pid = std::process::id();
        let prefix = format!("{tag}{pid}_");
        let mut base = std::env::temp_dir();
        if base.as_os_str().len() > 24 {
            base = PathBuf::from("/tmp"); // root + prefix must fit a Unix socket path
        }
        let root = base.join(format!("{tag}{pid}"));
        // Same pid, same name: a leftover of a demo that was killed; nothing else uses it.
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root)
            .with_context(|| format!("creating the iceoryx2 root {}", root.display()))?;
        std::env::set_var(hiprehab_shm::ENV_PREFIX, &prefix);
        std::env::set_var(hiprehab_shm::ENV_ROOT, &root);
        Ok(Self { prefix, root })
    }

    fn env(&self) -> Vec<(String, String)> {
        vec![
            (hiprehab_shm::ENV_PREFIX.to_string(), self.prefix.clone()),
            (
                hiprehab_shm::ENV_ROOT.to_string(),
                self.root.display().to_string(),
            ),
        ]
    }

    /// Removes everything of the domain; returns what a process left behind (stale resources).
    /// The per-domain `.global_mgmt` segment, which iceoryx2 keeps on purpose, is not stale.
    fn cleanup(&self) -> Vec<String> {
        if let Ok(iox) = hiprehab_shm::config_from_env() {
            let _ = hiprehab_shm::cleanup_dead_nodes::<hiprehab_shm::iceoryx2::prelude::ipc::Service>(
                &iox,
            );
        }
        let mut stale = Vec::new();
        let shm: Vec<String> = std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with(&self.prefix))
                    .collect()
            })
            .unwrap_or_default();
        for n in shm {
            if !n.ends_with(hiprehab_shm::testing::GLOBAL_MGMT_SUFFIX) {
                stale.push(format!("/dev/shm/{n}"));
            }
            let _ = std::fs::remove_file(Path::new("/dev/shm").join(&n));
        }
        let mut dirs = vec![self.root.clone()];
        while let Some(d) = dirs.pop() {
            for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
                match e.file_type() {
                    Ok(t) if t.is_dir() => dirs.push(e.path()),
                    _ => stale.push(e.path().display().to_string()),
                }
            }
        }
        let _ = std::fs::remove_dir_all(&self.root);
        stale
    }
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

/// Stop order and patience: motion source first, the motor side last.
const STOP_ORDER: [(&str, Duration); 6] = [
    ("planner", Duration::from_secs(3)),
    ("bridge", Duration::from_secs(5)),
    ("logger", Duration::from_secs(20)),
    ("hiprehabd", Duration::from_secs(10)),
    ("motor-io", Duration::from_secs(5)),
    ("emulator", Duration::from_secs(5)),
];

impl Procs {
    fn spawn(&mut self, name: &'static str, bin: &str, args: &[String]) -> Result<()> {
        let path = self.bin_dir.join(bin);
        if !path.exists() {
            bail!(
                "{} not found: build the workspace first (cargo build --release)",
                path.display()
            );
        }
        let log = std::fs::File::create(self.dir.join(format!("{name}.log")))?;
        let log2 = log.try_clone()?;
        // SAFETY: getpid has no preconditions.
        let parent = unsafe { libc::getpid() };
        let mut cmd = Command::new(&path);
        cmd.args(args)
            .envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log2)
            // Own process group: a terminal's Ctrl-C reaches only the demo, which stops the
            // children in order (ramp down, disable, then the processes).
            .process_group(0);
        // SAFETY: only async-signal-safe calls (prctl, getppid) between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                // If the demo dies without stopping its children, they get SIGTERM.
                if libc::prctl(
                    libc::PR_SET_PDEATHSIG,
                    libc::SIGTERM as libc::c_ulong,
                    0,
                    0,
                    0,
                ) != 0
                {
                    return Err(std::io::Error::last_os_error());
                }
                if libc::getppid() != parent {
                    return Err(std::io::Error::other("the demo exited during the start"));
                }
                Ok(())
            });
        }
        let child = cmd.spawn().with_context(|| format!("starting {bin}"))?;
        self.list.push(Proc { name, child });
        Ok(())
    }

    fn alive(&mut self, name: &str) -> bool {
        self.list
            .iter_mut()
            .find(|p| p.name == name)
            .is_some_and(|p| matches!(p.child.try_wait(), Ok(None)))
    }

    fn exit_status(&mut self, name: &str) -> Option<ExitStatus> {
        self.list
            .iter_mut()
            .find(|p| p.name == name)
            .and_then(|p| p.child.try_wait().ok().flatten())
    }

    /// kill(2) on a child that has not been reaped yet (its pid cannot have been reused).
    fn signal(&mut self, name: &str, sig: libc::c_int) {
        if let Some(p) = self.list.iter_mut().find(|p| p.name == name) {
            if matches!(p.child.try_wait(), Ok(None)) {
                // SAFETY: plain kill(2) on our own, still unreaped child.
                unsafe { libc::kill(p.child.id() as libc::pid_t, sig) };
            }
        }
    }

    /// SIGTERM, wait up to `timeout`, then SIGKILL; the child is forgotten afterwards.
    fn stop(&mut self, name: &str, timeout: Duration) -> Option<ExitStatus> {
        self.signal(name, libc::SIGTERM);
        let i = self.list.iter().position(|p| p.name == name)?;
        let mut p = self.list.remove(i);
        let start = Instant::now();
        loop {
            if let Ok(Some(st)) = p.child.try_wait() {
                return Some(st);
            }
            if start.elapsed() > timeout {
                eprintln!("warning: {name} did not stop within {timeout:?} after SIGTERM: killed");
                let _ = p.child.kill();
                return p.child.wait().ok();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Stops every child still listed, in [`STOP_ORDER`]; disables the daemon once the planner
    /// is gone (it is already disabled on the normal path). Returns the exit statuses.
    fn stop_all(&mut self) -> Vec<(&'static str, Option<ExitStatus>)> {
        let mut out = Vec::new();
        for (name, timeout) in STOP_ORDER {
            if name == "hiprehabd" && self.alive("hiprehabd") {
                let _ = request(ControlCommand::Disable);
            }
            if self.list.iter().any(|p| p.name == name) {
                out.push((name, self.stop(name, timeout)));
            }
        }
        // Anything not in the order (none today) goes last.
        while let Some(p) = self.list.last() {
            let name = p.name;
            out.push((name, self.stop(name, Duration::from_secs(5))));
        }
        out
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }
}

impl Drop for Procs {
    /// Error paths: the same orderly stop (planner ramps down, disable, then the rest).
    fn drop(&mut self) {
        if !self.list.is_empty() {
            self.stop_all();
        }
    }
}

fn request(cmd: ControlCommand) -> Result<hiprehab_shm::ControlResponse> {
    crate::control::request(cmd, Duration::from_secs(2))
}

/// Polls `f` every 20 ms; gives up after `timeout` or at a signal.
fn wait_until(what: &str, timeout: Duration, mut f: impl FnMut() -> Result<bool>) -> Result<()> {
    let start = Instant::now();
    loop {
        check_signal()?;
        if f()? {
            return Ok(());
        }
        if start.elapsed() > timeout {
            bail!("timed out after {:?} waiting for {what}", timeout);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Run the demo. `Err(Interrupted)` (see [`Interrupted::exit_code`]) after SIGINT/SIGTERM.
pub fn run(opts: DemoOptions) -> Result<()> {
    install_signal_handlers()?;
    // Inputs first: nothing is created for a run that cannot start.
    let user_cfg = std::fs::canonicalize(&opts.config)
        .with_context(|| format!("config {}", opts.config.display()))?;
    let session_file = match &opts.session {
        Some(Session::File(s)) => {
            Some(std::fs::canonicalize(s).with_context(|| format!("session {}", s.display()))?)
        }
        Some(Session::BuiltIn) | None => None,
    };
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let out = std::fs::canonicalize(&opts.out)?;
    let session = match (&opts.session, session_file) {
        (Some(Session::BuiltIn), _) => {
            // The planner reads a file: the compiled-in session, written where the run's other
            // files go, so the demo runs from any directory (an installed package too).
            let p = out.join(BUILT_IN_SESSION_NAME);
            std::fs::write(&p, BUILT_IN_SESSION)
                .with_context(|| format!("writing {}", p.display()))?;
            Some(p)
        }
        (_, file) => file,
    };
    let (me, tag) = if session.is_some() {
        ("hiprehab demo", "hrdemo")
    } else {
        ("hiprehab stack", "hrstack")
    };
    let mut demo_cfg = hiprehab_core::config::Config::load(&user_cfg)?;
    let priority = demo_cfg.daemon.priority.max(demo_cfg.motor_io.priority);
    let degraded = rt_privileges(i32::from(priority)).err();
    let rt = match &degraded {
        None => "require",
        Some(why) => {
            eprintln!(
                "{me}: WARNING: no real-time privileges ({why}): running DEGRADED — every process \
                 starts with --rt degrade (no SCHED_FIFO, no memory locking), timing figures will be worse. \
                 Run as root (or with CAP_SYS_NICE and CAP_IPC_LOCK) for real-time scheduling."
            );
            "degrade"
        }
    };
    // The demo runs on an unprepared desktop or VM, where one process can stall for 4–20 ms
    // while the others run and the emulator plays the drives as an ordinary process on the same
    // cores: the production bounds (for a PREEMPT_RT controller with real drives) would fault on
    // such a stall. The demo widens them, says so, and leaves config/hiprehab.toml strict.
    let d = &mut demo_cfg.daemon;
    widen(
        "feedback watchdog",
        "cycles",
        &mut d.feedback_timeout_cycles,
        DEMO_FEEDBACK_TIMEOUT_CYCLES,
    );
    // Without SCHED_FIFO (a degraded run) the loop can come late several cycles in a row.
    widen(
        "late-cycle limit",
        "cycles in a row",
        &mut d.max_late_cycles_in_row,
        DEMO_MAX_LATE_CYCLES_IN_ROW,
    );
    // The drives' guarding keeps its production value (5 ms): a drive that holds the last,
    // often saturated, voltage through a stall of the daemon is what makes the leg jerk. With
    // 50 ms, a 16 ms stall of this VM drove the emulated leg past its range of motion
    // (PoseLimit, TrackingError) in 1 of 5 noisy runs; with 5 ms the drive stops and the daemon
    // resumes from rest (0 of 5). The emulator judges guarding after draining its link, so a
    // command it read late is not a master silence.
    if opts.gravity {
        if opts.backend != "serial" {
            anyhow::bail!("--gravity needs --backend serial (the emulator carries the leg's load)");
        }
        demo_cfg.gravity.feedforward = true;
        let g = &demo_cfg.gravity;
        println!(
            "hiprehab demo: the leg's gravity loads the emulated motors ({} kg, COM {} m, {:.0} % supported) and the daemon's feed-forward models it",
            g.leg_mass_kg, g.leg_com_m, g.leg_support * 100.0
        );
    }
    let cfg = out.join(if session.is_some() {
        "demo-config.toml"
    } else {
        "stack-config.toml"
    });
    std::fs::write(&cfg, toml::to_string(&demo_cfg)?)
        .with_context(|| format!("writing {}", cfg.display()))?;
    let bin_dir = std::env::current_exe()?
        .parent()
        .map(Path::to_path_buf)
        .context("binary directory")?;
    build_siblings_under_cargo(&bin_dir, opts.bridge.is_some())?;
    // The bridge's file is derived and checked before any process starts: a mistake in it
    // fails here, naming the setting, not after the stack came up.
    if let Some(file) = &opts.bridge {
        stack_bridge_config(file, &cfg, &opts.config, &bin_dir, &out)?;
    }
    // A private iceoryx2 domain: a production stack on the same machine is never touched.
    let domain = Domain::new(tag)?;
    println!(
        "{me}: private iceoryx2 domain {}={} {}={}, output in {}",
        hiprehab_shm::ENV_PREFIX,
        domain.prefix,
        hiprehab_shm::ENV_ROOT,
        domain.root.display(),
        out.display()
    );
    let procs = Procs {
        list: Vec::new(),
        dir: out.clone(),
        env: domain.env(),
        bin_dir,
    };
    let mut outcome = run_stack(procs, &opts, rt, &cfg, &out, session.as_deref(), &domain);

    // No stale iceoryx2 resources of the demo domain may remain.
    for n in domain.cleanup() {
        eprintln!("warning: stale iceoryx2 resource {n} (removed)");
    }
    if let Some(why) = &degraded {
        eprintln!("{me}: WARNING: this run was DEGRADED, without real-time privileges ({why})");
    }
    // A signal during the summary still makes the demo an interrupted one (a bare stack is
    // meant to be stopped by one).
    if outcome.is_ok() && session.is_some() {
        if let Some(i) = signal() {
            outcome = Err(i.into());
        }
    }
    outcome
}

/// SCHED_FIFO priority of the demo's emulator when the demo has real-time rights.
const DEMO_EMULATOR_PRIORITY: u8 = 60;

/// Raises `value` to at least `min` and says so (a demo bound, see `run`).
fn widen(what: &str, unit: &str, value: &mut u32, min: u32) {
    if *value < min {
        println!("hiprehab demo: {what} widened from {value} to {min} {unit} for this non-RT machine (production default unchanged)");
        *value = min;
    }
}

/// The demo's `daemon.feedback_timeout_cycles` (see `run`).
const DEMO_FEEDBACK_TIMEOUT_CYCLES: u32 = 50;

/// The demo's `daemon.max_late_cycles_in_row` (see `run`).
const DEMO_MAX_LATE_CYCLES_IN_ROW: u32 = 100;

/// The binaries the demo starts, next to its own.
const STACK_BINS: [&str; 5] = [
    "hiprehabd",
    "hiprehab-motor-io",
    "hiprehab-emulator",
    "hiprehab-logger",
    "hiprehab-planner",
];

/// The bridge's binary (`hiprehab stack --bridge`).
const BRIDGE_BIN: &str = "hiprehab-bridge";

/// The bridge's configuration `hiprehab stack --bridge` derives, in the output directory.
const STACK_BRIDGE_CONFIG: &str = "bridge-config.toml";

/// Under `cargo run` (README's main command), `cargo` built only this binary: build the stack's
/// other binaries with the same profile first, so a fresh clone works and a changed
/// tree never runs stale processes. Outside cargo (an installed stack) nothing is built; missing
/// binaries are reported when they are started.
fn build_siblings_under_cargo(bin_dir: &Path, with_bridge: bool) -> Result<()> {
    let Some(cargo) = std::env::var_os("CARGO") else {
        return Ok(());
    };
    let profile = bin_dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or_default();
    // Only the stack's packages (each binary's package has the binary's name) and this one,
    // not `--workspace`: the workspace's test crate turns on other features of shared
    // dependencies (bitflags' std, rustix through tempfile), which rebuilt the whole dependency
    // graph a second time on a fresh clone. With this selection the features are the ones
    // `cargo run -p hiprehab-cli` resolved, so only the five binaries are compiled.
    let mut cmd = Command::new(cargo);
    cmd.args(["build", "--bins", "-p", "hiprehab-cli"]);
    for b in STACK_BINS {
        cmd.args(["-p", b]);
    }
    // only when asked for: the bridge's Zenoh and HTTP stacks are the largest build of the
    // workspace, and the demo does not need them
    if with_bridge {
        cmd.args(["-p", BRIDGE_BIN]);
    }
    match profile {
        "release" => {
            cmd.arg("--release");
        }
        "debug" => {}
        // Another profile or layout: leave it to the user.
        _ => return Ok(()),
    }
    if let Some(manifest_dir) = option_env!("CARGO_MANIFEST_DIR") {
        cmd.current_dir(manifest_dir);
    }
    println!(
        "hiprehab demo: building the stack's binaries ({}) …",
        STACK_BINS.join(", ")
    );
    let status = cmd
        .status()
        .context("running cargo build for the stack's binaries")?;
    if !status.success() {
        bail!(
            "cargo build of the stack's binaries failed ({status}): the demo needs {}",
            STACK_BINS.join(", ")
        );
    }
    Ok(())
}

/// Starts the stack, runs the session, stops everything (also on every error path, through
/// `Procs`' `Drop`) and prints the summary.
fn run_stack(
    mut procs: Procs,
    opts: &DemoOptions,
    rt: &str,
    cfg: &Path,
    out: &Path,
    session: Option<&Path>,
    domain: &Domain,
) -> Result<()> {
    let c = cfg.display().to_string();

    // Motor side.
    let mut mio_args = vec!["--config".into(), c.clone(), "--rt".into(), rt.into()];
    if opts.backend == "serial" {
        let link = out.join("emulator.pty");
        let _ = std::fs::remove_file(&link);
        let mut emu_args = vec![
            "--config".into(),
            c.clone(),
            "--pty".into(),
            "--pty-link".into(),
            link.display().to_string(),
        ];
        if opts.gravity {
            // The emulated patient: the same leg as the daemon's model (demo-config.toml's
            // [gravity]); a real patient differs, and the PD corrects what the model misses.
            let g = hiprehab_core::config::Config::load(cfg)?.gravity;
            emu_args.extend([
                "--gravity".into(),
                "--leg-mass-kg".into(),
                g.leg_mass_kg.to_string(),
                "--leg-com-m".into(),
                g.leg_com_m.to_string(),
                "--leg-support".into(),
                g.leg_support.to_string(),
            ]);
        }
        if rt == "require" {
            // Real-time rights: the emulated drives run as real-time as the drives they play,
            // below motor-io on its core.
            emu_args.extend(["--priority".into(), DEMO_EMULATOR_PRIORITY.to_string()]);
        }
        procs.spawn("emulator", "hiprehab-emulator", &emu_args)?;
        wait_until("the emulator's pty", Duration::from_secs(10), || {
            running(&mut procs, "emulator")?;
            Ok(link.exists() && !std::fs::read_to_string(&link)?.trim().is_empty())
        })
        .map_err(|e| with_log(e, "emulator", &procs))?;
        let pty = std::fs::read_to_string(&link)?.trim().to_string();
        println!("  emulator on {pty}");
        mio_args.extend([
            "--backend".into(),
            "serial".into(),
            "--serial-device".into(),
            pty,
        ]);
    } else {
        mio_args.extend(["--backend".into(), "sim".into()]);
    }
    procs.spawn(
        "hiprehabd",
        "hiprehabd",
        &[
            "--config".into(),
            c.clone(),
            "--rt".into(),
            rt.into(),
            "--hgrm-dir".into(),
            out.join("timing").display().to_string(),
        ],
    )?;
    wait_until("hiprehabd", Duration::from_secs(10), || {
        running(&mut procs, "hiprehabd")?;
        Ok(request(ControlCommand::Status).is_ok())
    })
    .map_err(|e| with_log(e, "hiprehabd", &procs))?;
    procs.spawn("motor-io", "hiprehab-motor-io", &mio_args)?;
    wait_until("motor feedback", Duration::from_secs(10), || {
        running(&mut procs, "motor-io")?;
        Ok(request(ControlCommand::Status)?.counters.feedback_received > 100)
    })
    .map_err(|e| with_log(e, "motor-io", &procs))?;
    let logs = out.join("logs");
    procs.spawn(
        "logger",
        "hiprehab-logger",
        &[
            "--config".into(),
            c.clone(),
            "--out-dir".into(),
            logs.display().to_string(),
            "--name".into(),
            "demo".into(),
            "--continuous".into(),
        ],
    )?;
    std::thread::sleep(Duration::from_millis(300));
    if !procs.alive("logger") {
        bail!("the logger exited at start:\n{}", procs.log("logger"));
    }
    // No enable after a Ctrl-C during the start-up.
    check_signal()?;
    let Some(session) = session else {
        if opts.bridge.is_some() {
            let derived = out.join(STACK_BRIDGE_CONFIG);
            procs.spawn(
                "bridge",
                BRIDGE_BIN,
                &["--config".into(), derived.display().to_string()],
            )?;
            wait_until("the bridge", Duration::from_secs(10), || {
                running(&mut procs, "bridge")?;
                Ok(procs.log("bridge").contains("hiprehab-bridge: running"))
            })
            .map_err(|e| with_log(e, "bridge", &procs))?;
        }
        return bare_stack(procs, opts, cfg, out, &logs, domain);
    };
    let r = request(ControlCommand::Enable)?;
    if !r.is_accepted() {
        bail!("enable refused: {}", r.message());
    }
    check_signal()?; // `Drop` disables
    println!("  enabled; running session {}", session.display());
    procs.spawn(
        "planner",
        "hiprehab-planner",
        &[
            "--config".into(),
            c.clone(),
            "--session".into(),
            session.display().to_string(),
        ],
    )?;

    // Run until the planner finishes, the daemon leaves Enabled, or a signal. On a terminal, one
    // line of progress rewritten in place: the session's time and the planner's latest segment
    // line (exercise, its duration, the tracking error then); nothing extra when not a terminal.
    let started = Instant::now();
    let mut outcome = Ok(());
    let mut progress = Progress::new();
    loop {
        progress.show(started, &procs.log("planner"));
        if let Some(i) = signal() {
            println!(
                "\n  {}: ramping the motion down, disabling, then stopping every process",
                i.signal_name()
            );
            procs.signal("planner", libc::SIGINT);
            let t = Instant::now();
            while procs.alive("planner") && t.elapsed() < Duration::from_secs(3) {
                std::thread::sleep(Duration::from_millis(20));
            }
            outcome = Err(i.into());
            break;
        }
        if let Some(st) = procs.exit_status("planner") {
            if !st.success() {
                outcome = Err(anyhow::anyhow!(
                    "the planner failed ({st}):\n{}",
                    procs.log("planner")
                ));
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
    progress.end();
    finish(procs, started, "session done", "planner", out, &logs)?;
    outcome
}

/// The demo's live line on a terminal while the session runs: rewritten at most twice a second.
struct Progress {
    tty: bool,
    last: Option<Instant>,
    shown: bool,
}

impl Progress {
    fn new() -> Self {
        use std::io::IsTerminal;
        Self {
            tty: std::io::stdout().is_terminal(),
            last: None,
            shown: false,
        }
    }

    fn show(&mut self, started: Instant, planner_log: &str) {
        if !self.tty
            || self
                .last
                .is_some_and(|t| t.elapsed() < Duration::from_millis(500))
        {
            return;
        }
        self.last = Some(Instant::now());
        let line = progress_line(started.elapsed().as_secs_f64(), planner_log);
        use std::io::Write;
        print!("\r\x1b[2K{line}");
        let _ = std::io::stdout().flush();
        self.shown = true;
    }

    fn end(&mut self) {
        if self.shown {
            println!();
        }
    }
}

/// `  12.3 s  [   4.000 s] flexion (5.00 s), tracking error 0.12°`: the planner's latest
/// segment line (they start with `[`), at most 100 characters.
fn progress_line(elapsed_s: f64, planner_log: &str) -> String {
    let seg = planner_log
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('['))
        .map(str::trim)
        .unwrap_or("starting");
    let mut line = format!("  {elapsed_s:5.1} s  {seg}");
    if let Some((i, _)) = line.char_indices().nth(100) {
        line.truncate(i);
    }
    line
}

/// `hiprehab stack`: the stack is up (no planner); print how to point a planner at it, enable
/// when asked, then wait for a signal, printing the daemon's state changes. A process of the
/// stack that exits is a failure.
fn bare_stack(
    mut procs: Procs,
    opts: &DemoOptions,
    cfg: &Path,
    out: &Path,
    logs: &Path,
    domain: &Domain,
) -> Result<()> {
    let c = cfg.display().to_string();
    if opts.enable {
        let r = request(ControlCommand::Enable)?;
        if !r.is_accepted() {
            bail!("enable refused: {}", r.message());
        }
    }
    let env = domain
        .env()
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join(" ");
    println!(
        "hiprehab stack: ready ({}); Ctrl-C disables and stops it",
        if opts.enable {
            "Enabled"
        } else {
            "Disabled: enable with the command below"
        }
    );
    println!("  point a planner at it (another shell):");
    println!("    export {env}");
    if !opts.enable {
        println!("    hiprehab --config {c} enable");
    }
    println!(
        "    hiprehab-planner --config {c} --exercise sine:axis=x,amp_deg=10,freq_hz=0.5,cycles=3"
    );
    println!("    cargo run -p hiprehab-planner --example external_planner -- --config {c}");
    println!("    python3 clients/python/examples/custom_planner.py --config {c}");
    if let Some(bridge_cfg) = &opts.bridge {
        println!("  the bridge runs with {}:", bridge_cfg.display());
        for line in bridge_addresses(bridge_cfg) {
            println!("    {line}");
        }
    }
    let started = Instant::now();
    let watched: Vec<&'static str> = procs.list.iter().map(|p| p.name).collect();
    let mut shown: Option<(Option<State>, hiprehab_shm::FaultBits)> = None;
    let mut outcome = Ok(());
    'wait: loop {
        if let Some(i) = signal() {
            println!(
                "\n  {}: disabling, then stopping every process",
                i.signal_name()
            );
            break;
        }
        for name in &watched {
            if let Some(st) = procs.exit_status(name) {
                outcome = Err(anyhow::anyhow!(
                    "{name} exited ({st}):\n{}",
                    procs.log(name)
                ));
                break 'wait;
            }
        }
        if let Ok(s) = request(ControlCommand::Status) {
            let now = (s.state(), s.fault_bits);
            if shown != Some(now) {
                let faults: Vec<&str> = s.fault_names().collect();
                println!(
                    "  [{:7.1} s] hiprehabd {}, faults: {}",
                    started.elapsed().as_secs_f64(),
                    s.state().map(|s| s.as_str()).unwrap_or("?"),
                    if faults.is_empty() {
                        "none".into()
                    } else {
                        faults.join(", ")
                    }
                );
                shown = Some(now);
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    finish(procs, started, "stack stopped", "", out, logs)?;
    outcome
}

/// The bridge's configuration for this stack: `file` with the console's planner pointed at
/// this stack (its config `stack_cfg`, the planner binary next to this one), its sessions
/// `<dir of robot_cfg>/sessions` when the file names no existing directory, and, when the file
/// names no token, a new random token in `out/bridge.token` (mode 0600) so the console can
/// control. Written to `out/`[`STACK_BRIDGE_CONFIG`], then checked by the bridge itself
/// (`--check`: its error names the setting); what was set is printed.
fn stack_bridge_config(
    file: &Path,
    stack_cfg: &Path,
    robot_cfg: &Path,
    bin_dir: &Path,
    out: &Path,
) -> Result<()> {
    use std::io::{Read, Write};
    let text = std::fs::read_to_string(file)
        .with_context(|| format!("reading the bridge configuration {}", file.display()))?;
    let mut t: toml::Table = text
        .parse()
        .with_context(|| format!("parsing the bridge configuration {}", file.display()))?;
    let abs = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    // the fresh token is told only once the derived configuration passed the bridge's check
    let mut fresh_token = None;
    if t.get("token_file").is_none() {
        let mut raw = [0u8; 24];
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| f.read_exact(&mut raw))
            .context("reading /dev/urandom for the console's token")?;
        let token: String = raw.iter().map(|b| format!("{b:02x}")).collect();
        let path = abs(&out.join("bridge.token"));
        {
            use std::os::unix::fs::OpenOptionsExt;
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(true)
                .mode(0o600)
                .open(&path)
                .with_context(|| format!("writing {}", path.display()))?;
            writeln!(f, "{token}")?;
        }
        t.insert("token_file".into(), path.display().to_string().into());
        fresh_token = Some((token, path));
    }
    if let Some(console) = t.get_mut("console").and_then(|c| c.as_table_mut()) {
        console.insert(
            "robot_config".into(),
            abs(stack_cfg).display().to_string().into(),
        );
        console.insert(
            "planner_bin".into(),
            abs(&bin_dir.join("hiprehab-planner"))
                .display()
                .to_string()
                .into(),
        );
        let has_dir = console
            .get("sessions_dir")
            .and_then(|d| d.as_str())
            .is_some_and(|d| Path::new(d).is_dir());
        if !has_dir {
            let dir = robot_cfg
                .parent()
                .unwrap_or(Path::new("."))
                .join("sessions");
            if dir.is_dir() {
                console.insert(
                    "sessions_dir".into(),
                    abs(&dir).display().to_string().into(),
                );
            }
        }
    }
    let derived = out.join(STACK_BRIDGE_CONFIG);
    std::fs::write(&derived, toml::to_string(&t)?)
        .with_context(|| format!("writing {}", derived.display()))?;
    let bridge = bin_dir.join(BRIDGE_BIN);
    let check = Command::new(&bridge)
        .arg("--check")
        .arg("--config")
        .arg(&derived)
        .output()
        .with_context(|| format!("running {} --check", bridge.display()))?;
    if !check.status.success() {
        if let Some((_, path)) = &fresh_token {
            let _ = std::fs::remove_file(path);
        }
        bail!(
            "the bridge configuration {} is refused: {}",
            file.display(),
            String::from_utf8_lossy(&check.stderr).trim()
        );
    }
    if let Some((token, path)) = fresh_token {
        println!(
            "  the console's operator token (in {}): {token}",
            path.display()
        );
    }
    Ok(())
}

/// What a newcomer opens: the enabled listeners of a bridge configuration (its own defaults
/// when a key is absent are the bridge's; only what the file says is shown).
fn bridge_addresses(path: &Path) -> Vec<String> {
    let Ok(v) = std::fs::read_to_string(path)
        .map_err(|e| e.to_string())
        .and_then(|t| t.parse::<toml::Table>().map_err(|e| e.to_string()))
    else {
        return vec![];
    };
    let on = |s: &str| {
        v.get(s)
            .and_then(|t| t.get("enabled"))
            .and_then(|e| e.as_bool())
            == Some(true)
    };
    let at = |s: &str| {
        v.get(s)
            .and_then(|t| t.get("listen"))
            .and_then(|l| l.as_str())
            .map(str::to_string)
    };
    let mut out = vec![];
    if on("console") {
        if let Some(a) = at("console") {
            out.push(format!("operator console: http://{a}/"));
        }
    }
    if on("foxglove") {
        if let Some(a) = at("foxglove") {
            out.push(format!(
                "Foxglove live view: ws://{a} (layout config/foxglove/hiprehab.layout.json)"
            ));
        }
    }
    if on("zenoh") {
        out.push("Zenoh: see [zenoh] in the file".into());
    }
    out
}

/// Disables the daemon, stops every process and prints the summary: final state and counters,
/// the timing percentiles, the logger's summary, the log, its plots. `judged`: the child whose
/// exit status the caller has judged already (not warned about here).
fn finish(
    mut procs: Procs,
    started: Instant,
    title: &str,
    judged: &str,
    out: &Path,
    logs: &Path,
) -> Result<()> {
    let disabled = request(ControlCommand::Disable);
    if let Err(e) = &disabled {
        eprintln!("warning: disable request failed: {e:#}");
    }
    let stats = request(ControlCommand::Stats).ok();
    let final_status = request(ControlCommand::Status).ok();
    let run_s = started.elapsed().as_secs_f64();
    let statuses = procs.stop_all();
    drop(procs);

    // Summary.
    println!("\n== {title} in {run_s:.1} s ==");
    if let Some(s) = &final_status {
        let faults: Vec<&str> = s.fault_names().collect();
        println!(
            "final state {}, faults: {}",
            s.state().map(|s| s.as_str()).unwrap_or("?"),
            if faults.is_empty() {
                "none".into()
            } else {
                faults.join(", ")
            }
        );
        let c = &s.counters;
        println!(
            "cycles {}  deadline misses {}  overruns {}  setpoints accepted {} rejected {}",
            c.cycles, c.deadline_misses, c.overruns, c.accepted_setpoints, c.rejected_setpoints
        );
    } else {
        eprintln!("warning: no final status from hiprehabd");
    }
    if let Some(st) = &stats {
        println!("\ntiming (µs)      count       p50       p99     p99.9    p99.99       max");
        for (n, s) in [
            ("wake-up", st.wake_latency),
            ("compute", st.compute),
            ("round trip", st.round_trip),
        ] {
            let us = |x: u64| x as f64 / 1000.0;
            println!(
                "{:<12} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
                n,
                s.count,
                us(s.p50_ns),
                us(s.p99_ns),
                us(s.p999_ns),
                us(s.p9999_ns),
                us(s.max_ns)
            );
        }
    }
    // The planner's status was judged by the caller (and is 130/143 after a signal).
    for (name, st) in statuses.iter().filter(|(n, _)| *n != judged) {
        match st {
            Some(st) if st.success() => {}
            other => eprintln!("warning: {name} exited with {other:?}"),
        }
    }
    let summary = find_with_ext(logs, "md");
    if let Some(md) = &summary {
        println!("\n{}", std::fs::read_to_string(md).unwrap_or_default());
    }
    match find_with_ext(logs, "json").map(|p| {
        std::fs::read_to_string(&p)
            .map(|t| serde_json::from_str::<hiprehab_log::summary::Summary>(&t))
    }) {
        Some(Ok(Ok(s))) => println!("{}", s.quality_text()),
        Some(Ok(Err(e))) => eprintln!("warning: the logger's JSON summary does not parse: {e}"),
        Some(Err(e)) => eprintln!("warning: cannot read the logger's JSON summary: {e}"),
        None => eprintln!("warning: no JSON summary in {}", logs.display()),
    }
    if let Some(log) = find_with_ext(logs, "mcap") {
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
    println!(
        "timing histograms (.hgrm): {}",
        out.join("timing").display()
    );
    println!("process logs: {}/*.log", out.display());
    Ok(())
}

/// `Err` if the child `name` has exited (a start-up wait need not run into its timeout).
fn running(procs: &mut Procs, name: &str) -> Result<()> {
    match procs.exit_status(name) {
        Some(st) => bail!("{name} exited at start ({st})"),
        None => Ok(()),
    }
}

fn with_log(e: anyhow::Error, name: &str, procs: &Procs) -> anyhow::Error {
    if e.is::<Interrupted>() {
        e
    } else {
        anyhow::anyhow!("{e}\n{name} log:\n{}", procs.log(name))
    }
}

fn find_with_ext(dir: &Path, ext: &str) -> Option<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == ext))
        .collect();
    v.sort();
    v.pop()
}

#[cfg(test)]
mod progress_tests {
    use super::progress_line;

    #[test]
    fn the_latest_segment_line_of_the_planner() {
        let log = "right leg at (0.00°, 0.00°, 0.00°)\n[   0.000 s] approach (0.50 s), tracking error 0.00°\n[   0.500 s] flexion (5.00 s), tracking error 0.02°\nsomething else\n";
        assert_eq!(
            progress_line(3.04, log),
            "    3.0 s  [   0.500 s] flexion (5.00 s), tracking error 0.02°"
        );
        assert_eq!(progress_line(0.0, ""), "    0.0 s  starting");
        assert_eq!(
            progress_line(1.0, &format!("[{}]\n", "é".repeat(300)))
                .chars()
                .count(),
            100
        );
    }
}
