//! The daemon process: three threads.
//!
//! - **real-time thread** (SCHED_FIFO, pinned, memory locked, TLSF allocator): the 1 kHz loop —
//!   wait on the absolute grid → drain feedback and setpoints, take one operator request →
//!   [`Cycle::step`] (everything decided) → publish the command and notify motor-io →
//!   [`Cycle::command_sent`] → publish the telemetry → push a [`CycleReport`].
//!   It never prints, logs, locks or blocks on a peer; its only I/O are its iceoryx2 samples.
//! - **service thread** (normal priority): the operator request-response server, histograms,
//!   motor-io liveness (iceoryx2 node list, dead-node clean-up), systemd watchdog.
//! - **main thread**: start-up, signals, shutdown summary.
//!
//! The threads talk through wait-free SPSC rings (rtrb) and atomics only.

use crate::cycle::{Cycle, CycleInputs, RequestOutcome};
use crate::timing::{Histograms, TimingSample};
use anyhow::{bail, Context, Result};
use hiprehab_core::config::{Config, RtPolicy};
use hiprehab_rt::{self as rt, Grid, RtAllocator};
use hiprehab_shm::iceoryx2::node::NodeView;
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::{
    error_code, qos, ControlCommand, ControlResponse, Counters, FaultBits, MotorCommand,
    MotorFaultBits, MotorFeedback, PoseSetpoint, State, PROTOCOL_VERSION,
};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Name of the daemon's real-time node (motor-io and tests look for it).
pub const NODE_RT: &str = "hiprehabd";
/// Name of the daemon's service node.
pub const NODE_SERVICE: &str = "hiprehabd-service";
/// Node name prefix of motor-io processes: only for its *dead* nodes (a crashed process'
/// executable can no longer be read; counting a rogue's dead node only faults, the safe side).
/// A live node counts as motor-io only if its process runs the motor-io executable
/// ([`motor_io_census`]).
pub const MOTOR_IO_NODE_PREFIX: &str = "hiprehab-motor-io";
/// The motor-io executable's file name (the default `--motor-io-exe` is this one next to the
/// daemon's own executable).
pub const MOTOR_IO_EXE_NAME: &str = "hiprehab-motor-io";

/// Run-time options beyond the config file.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Override `daemon.rt_policy`.
    pub rt_policy: Option<RtPolicy>,
    /// Stop after this long (benchmarks); `None` = until SIGINT/SIGTERM.
    pub duration: Option<Duration>,
    /// Write `.hgrm` files here at shutdown (overrides `daemon.hgrm_dir`).
    pub hgrm_dir: Option<std::path::PathBuf>,
    /// Print the summary as JSON.
    pub json_summary: bool,
    /// The motor-io executable (canonical) whose live nodes alone count as motor-io alive;
    /// `None`: [`MOTOR_IO_EXE_NAME`] next to this process' executable ([`motor_io_exe`]).
    pub motor_io_exe: Option<std::path::PathBuf>,
}

/// The motor-io executable the liveness watch identifies motor-io by: `path`, by default
/// [`MOTOR_IO_EXE_NAME`] next to this process' own executable, canonical.
pub fn motor_io_exe(path: Option<&std::path::Path>) -> Result<std::path::PathBuf> {
    hiprehab_shm::peer::sibling_executable(
        path,
        MOTOR_IO_EXE_NAME,
        "the motor-io executable (whose nodes alone count as motor-io alive)",
    )
    .map_err(|e| anyhow::anyhow!("{e}: pass --motor-io-exe"))
}

/// An operator request received on the control service, answered once a cycle has acted on it.
type PendingRequest = hiprehab_shm::iceoryx2::active_request::ActiveRequest<
    ipc::Service,
    hiprehab_shm::ControlRequest,
    (),
    ControlResponse,
    (),
>;

/// motor-io's nodes in the domain: `(alive, dead)`. A live node counts only if its process runs
/// `motor_io_exe` (`/proc/<pid>/exe`, [`hiprehab_shm::peer`]: a process that merely takes
/// motor-io's node name is not motor-io); a dead node counts by its name (its process is gone)
/// and its stale resources are removed.
pub fn motor_io_census(
    iox: &hiprehab_shm::iceoryx2::config::Config,
    motor_io_exe: &std::path::Path,
) -> (usize, usize) {
    let (mut alive, mut dead) = (0usize, 0usize);
    let _ = Node::<ipc::Service>::list(iox, |state| {
        match state {
            NodeState::Alive(v) if hiprehab_shm::peer::node_runs(v.id(), motor_io_exe).is_ok() => {
                alive += 1;
            }
            NodeState::Dead(v) => {
                if v.details()
                    .as_ref()
                    .is_some_and(|d| d.name().as_str().starts_with(MOTOR_IO_NODE_PREFIX))
                {
                    dead += 1;
                }
                // Only with its details: without them iceoryx2 cleans up with its global default
                // config (another domain's paths) and logs "Config::global_config() No config
                // file was loaded"; a node whose details are gone is being removed already.
                if v.details().is_some() {
                    let _ = v.try_remove_stale_resources();
                }
            }
            _ => {}
        }
        CallbackProgression::Continue
    });
    (alive, dead)
}

/// What the real-time thread reports every cycle.
#[derive(Debug, Clone, Copy, Default)]
pub struct CycleReport {
    /// Timing.
    pub timing: TimingSample,
    /// Executed cycle number.
    pub cycle: u64,
    /// State after the cycle.
    pub state: u8,
    /// Latched faults.
    pub faults: FaultBits,
    /// Counters.
    pub counters: Counters,
    /// The last setpoint rejection (shown by `status`).
    pub last_reject: Option<crate::setpoint::SetpointReject>,
    /// The drives' [`hiprehab_shm::motor_fault`] bits of the cycle, ORed over the motors.
    pub motor_faults: MotorFaultBits,
    /// Active [`hiprehab_shm::warning`] bits of the cycle.
    pub warnings: u32,
    /// Each motor slot's I²t load (`MotorTelemetry::i2t_frac`), for the journal.
    pub i2t_frac: [f64; hiprehab_shm::MAX_MOTORS],
}

/// An operator command forwarded to the real-time thread.
#[derive(Debug, Clone, Copy)]
struct CommandMsg {
    request_id: u64,
    command: ControlCommand,
}

/// Its result.
#[derive(Debug, Clone, Copy)]
struct CommandResult {
    request_id: u64,
    outcome: RequestOutcome,
    state: State,
    faults: FaultBits,
    last_reject: [u8; 64],
}

struct Shared {
    stop: AtomicBool,
    rt_ready: AtomicBool,
    rt_failed: AtomicBool,
    motor_io_alive: AtomicBool,
    cycles: AtomicU64,
    /// System-allocator allocations of the real-time thread after its warm-up (must be 0).
    rt_system_allocs_steady: AtomicU64,
    /// Pool allocations minus frees over the steady window (bounded: samples in flight).
    rt_pool_balance_steady: AtomicU64,
    /// Cycles in the steady window.
    rt_steady_cycles: AtomicU64,
    /// Longest run of late wake-ups in a row (`daemon.max_late_cycles_in_row` is the limit).
    late_cycles_in_row_max: AtomicU64,
    /// Setpoints accepted, rejected, and never received (sequence gaps), at the end of the run.
    setpoint_counts: [AtomicU64; 3],
    /// Largest `i2t_frac` per motor slot over the run (`f64::to_bits`).
    i2t_frac_max: [AtomicU64; hiprehab_shm::MAX_MOTORS],
}

/// Cycles after which the real-time thread is in steady state (services connected, pools warm).
pub const WARMUP_CYCLES: u64 = 1000;

/// Run the daemon until SIGINT/SIGTERM (or `opts.duration`). Returns the shutdown summary text.
pub fn run(cfg: Config, opts: Options) -> Result<String> {
    let policy = opts.rt_policy.unwrap_or(cfg.daemon.rt_policy);
    let motor_io_exe = motor_io_exe(opts.motor_io_exe.as_deref())?;
    let iox = hiprehab_shm::config_from_env().context("iceoryx2 configuration")?;
    let cleaned =
        hiprehab_shm::cleanup_dead_nodes::<ipc::Service>(&iox).context("dead-node clean-up")?;
    if cleaned.cleaned > 0 {
        eprintln!(
            "hiprehabd: removed the stale resources of {} dead iceoryx2 node(s)",
            cleaned.cleaned
        );
    }
    RtAllocator::init();

    let shared = Arc::new(Shared {
        stop: AtomicBool::new(false),
        rt_ready: AtomicBool::new(false),
        rt_failed: AtomicBool::new(false),
        motor_io_alive: AtomicBool::new(true),
        cycles: AtomicU64::new(0),
        rt_system_allocs_steady: AtomicU64::new(0),
        rt_pool_balance_steady: AtomicU64::new(0),
        rt_steady_cycles: AtomicU64::new(0),
        late_cycles_in_row_max: AtomicU64::new(0),
        setpoint_counts: std::array::from_fn(|_| AtomicU64::new(0)),
        i2t_frac_max: std::array::from_fn(|_| AtomicU64::new(0f64.to_bits())),
    });
    {
        let s = shared.clone();
        ctrlc::set_handler(move || s.stop.store(true, Ordering::SeqCst))
            .context("installing the SIGINT/SIGTERM handler")?;
    }

    let (report_tx, report_rx) = rtrb::RingBuffer::<CycleReport>::new(16_384);
    let (cmd_tx, cmd_rx) = rtrb::RingBuffer::<CommandMsg>::new(64);
    let (res_tx, res_rx) = rtrb::RingBuffer::<CommandResult>::new(64);

    // Real-time set-up happens inside the thread; its result comes back on this channel.
    let (setup_tx, setup_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let rt_cfg = cfg.clone();
    let rt_shared = shared.clone();
    let rt_thread = std::thread::Builder::new()
        .name("hiprehabd-rt".into())
        .stack_size(2 << 20)
        .spawn(move || {
            rt_main(
                rt_cfg, policy, rt_shared, report_tx, cmd_rx, res_tx, setup_tx,
            )
        })
        .context("spawning the real-time thread")?;
    match setup_rx.recv_timeout(Duration::from_secs(20)) {
        Ok(Ok(())) => {}
        Ok(Err(e)) => {
            let _ = rt_thread.join();
            bail!("{e}");
        }
        Err(_) => bail!("the real-time thread did not start within 20 s"),
    }

    let svc_cfg = cfg.clone();
    let svc_shared = shared.clone();
    let started = Instant::now();
    let svc_thread = std::thread::Builder::new()
        .name("hiprehabd-svc".into())
        .spawn(move || {
            service_main(
                svc_cfg,
                svc_shared,
                report_rx,
                cmd_tx,
                res_rx,
                started,
                motor_io_exe,
            )
        })
        .context("spawning the service thread")?;

    let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
    eprintln!(
        "hiprehabd: ready — {} leg(s), {} Hz, cpu {}, SCHED_FIFO {} ({}), state disabled",
        cfg.robot.legs.len(),
        (1.0 / cfg.robot.period_s).round(),
        cfg.daemon.cpu,
        cfg.daemon.priority,
        match policy {
            RtPolicy::Require => "required",
            RtPolicy::Degrade => "degrade allowed",
        }
    );
    let deadline = opts.duration.map(|d| Instant::now() + d);
    while !shared.stop.load(Ordering::SeqCst) && !shared.rt_failed.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(20));
        if deadline.is_some_and(|d| Instant::now() >= d) {
            shared.stop.store(true, Ordering::SeqCst);
        }
    }
    shared.stop.store(true, Ordering::SeqCst);
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    let rt_result = rt_thread
        .join()
        .map_err(|_| anyhow::anyhow!("real-time thread panicked"))?;
    let hist = svc_thread
        .join()
        .map_err(|_| anyhow::anyhow!("service thread panicked"))?;
    rt_result?;

    let mut out = String::new();
    if opts.json_summary {
        let s = |h: &hdrhistogram::Histogram<u64>| {
            let st = Histograms::stats(h);
            serde_json::json!({"count": st.count, "p50_ns": st.p50_ns, "p99_ns": st.p99_ns, "p999_ns": st.p999_ns, "p9999_ns": st.p9999_ns, "max_ns": st.max_ns})
        };
        out = serde_json::to_string_pretty(&serde_json::json!({
            "cycles": shared.cycles.load(Ordering::SeqCst),
            "wake_latency": s(&hist.wake), "compute": s(&hist.compute), "round_trip": s(&hist.round_trip),
            "feedback_age": s(&hist.feedback_age),
            "late_wakeups": hist.late_wakeups, "dropped_samples": hist.dropped,
            "late_cycles_in_row_max": shared.late_cycles_in_row_max.load(Ordering::SeqCst),
            "setpoints_accepted": shared.setpoint_counts[0].load(Ordering::SeqCst),
            "setpoints_rejected": shared.setpoint_counts[1].load(Ordering::SeqCst),
            "setpoints_missed": shared.setpoint_counts[2].load(Ordering::SeqCst),
            "rt_steady_cycles": shared.rt_steady_cycles.load(Ordering::SeqCst),
            "rt_system_allocs_steady": shared.rt_system_allocs_steady.load(Ordering::SeqCst),
            "rt_pool_balance_steady": shared.rt_pool_balance_steady.load(Ordering::SeqCst),
            "rt_pool_allocs": RtAllocator::stats().pool_allocs,
            "rt_pool_fallbacks": RtAllocator::stats().pool_fallbacks,
            "i2t_frac_max": i2t_frac_max(&cfg, &shared).iter().map(|(m, f)| serde_json::json!({"motor": m, "i2t_frac_max": f})).collect::<Vec<_>>(),
        }))?;
    } else {
        out.push_str(&format!(
            "hiprehabd: {} cycles\n",
            shared.cycles.load(Ordering::SeqCst)
        ));
        out.push_str(&hist.summary());
        out.push_str(&format!(
            "longest run of late wake-ups in a row: {} (limit daemon.max_late_cycles_in_row = {})\n",
            shared.late_cycles_in_row_max.load(Ordering::SeqCst),
            cfg.daemon.max_late_cycles_in_row
        ));
        out.push_str(&format!(
            "real-time thread after warm-up: {} system allocations, {} TLSF allocations outstanding, over {} cycles\n",
            shared.rt_system_allocs_steady.load(Ordering::SeqCst),
            shared.rt_pool_balance_steady.load(Ordering::SeqCst),
            shared.rt_steady_cycles.load(Ordering::SeqCst)
        ));
        let [acc, rej, missed] = shared
            .setpoint_counts
            .each_ref()
            .map(|a| a.load(Ordering::SeqCst));
        out.push_str(&format!(
            "setpoints: {acc} accepted, {rej} rejected, {missed} never received (sequence gaps: overwritten in the 4-sample subscriber buffer or lost)\n"
        ));
        out.push_str(&thermal_summary(&i2t_frac_max(&cfg, &shared)));
    }
    let dir = opts
        .hgrm_dir
        .or_else(|| (!cfg.daemon.hgrm_dir.is_empty()).then(|| cfg.daemon.hgrm_dir.clone().into()));
    if let Some(dir) = dir {
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for (name, h) in [
            ("wake_latency", &hist.wake),
            ("compute", &hist.compute),
            ("round_trip", &hist.round_trip),
            ("feedback_age", &hist.feedback_age),
        ] {
            let p = dir.join(format!("{name}.hgrm"));
            std::fs::write(&p, crate::timing::hgrm(h))
                .with_context(|| format!("writing {}", p.display()))?;
        }
    }
    Ok(out)
}

fn fixed_text(s: &str) -> [u8; 64] {
    let mut b = [0u8; 64];
    let n = s.len().min(63);
    b[..n].copy_from_slice(&s.as_bytes()[..n]);
    b
}

/// The real-time thread. Set-up errors go back on `setup`; afterwards nothing here prints.
fn rt_main(
    cfg: Config,
    policy: RtPolicy,
    shared: Arc<Shared>,
    mut reports: rtrb::Producer<CycleReport>,
    mut commands: rtrb::Consumer<CommandMsg>,
    mut results: rtrb::Producer<CommandResult>,
    setup: std::sync::mpsc::Sender<Result<(), String>>,
) -> Result<()> {
    let fail = |e: String| {
        let _ = setup.send(Err(e.clone()));
        anyhow::anyhow!(e)
    };
    // Memory locked, pinned, SCHED_FIFO: the one set-up of every real-time process (refuse or
    // degrade, per policy), then the loop thread's deeper stack pre-faulted.
    rt::apply_realtime(
        "hiprehabd",
        Some(cfg.daemon.cpu),
        Some(cfg.daemon.priority),
        policy == RtPolicy::Require,
    )
    .map_err(fail)?;
    rt::prefault_stack(512 * 1024);
    let iox = hiprehab_shm::config_from_env().map_err(|e| fail(e.to_string()))?;
    let node =
        hiprehab_shm::create_node::<ipc::Service>(NODE_RT, &iox, SignalHandlingMode::Disabled)
            .map_err(|e| fail(format!("{e}")))?;
    let sp_service = qos::open_setpoint_service(&node).map_err(|e| fail(format!("{e}")))?;
    let cmd_service = qos::open_command_service(&node).map_err(|e| fail(format!("{e}")))?;
    let fb_service = qos::open_feedback_service(&node).map_err(|e| fail(format!("{e}")))?;
    let tel_service = qos::open_telemetry_service(&node).map_err(|e| fail(format!("{e}")))?;
    let cmd_event = qos::open_command_event(&node).map_err(|e| fail(format!("{e}")))?;
    let tel_event = qos::open_telemetry_event(&node).map_err(|e| fail(format!("{e}")))?;
    let sp_sub = qos::subscriber(&sp_service, None)
        .map_err(|e| fail(format!("setpoint subscriber: {e}")))?;
    let fb_sub = qos::subscriber(&fb_service, None)
        .map_err(|e| fail(format!("feedback subscriber: {e}")))?;
    let cmd_pub = qos::publisher(&cmd_service, &qos::MOTOR_COMMAND)
        .map_err(|e| fail(format!("motor command publisher: {e} (is another hiprehabd running with the same iceoryx2 prefix?)")))?;
    let tel_pub = qos::publisher(&tel_service, &qos::TELEMETRY)
        .map_err(|e| fail(format!("telemetry publisher: {e}")))?;
    let cmd_notifier =
        qos::notifier(&cmd_event).map_err(|e| fail(format!("command notifier: {e}")))?;
    let tel_notifier =
        qos::notifier(&tel_event).map_err(|e| fail(format!("telemetry notifier: {e}")))?;

    let mut cycle = Cycle::new(&cfg);
    let mut feedback = [MotorFeedback::default(); DRAIN_SAMPLES];
    let mut setpoints = [PoseSetpoint::default(); DRAIN_SAMPLES];
    let period_ns = cfg.robot.period_ns();
    // Slots at multiples of the period on CLOCK_MONOTONIC: motor-io samples the drives
    // `motor_io.sample_lead_us` before each of them on its own aligned grid (PROTOCOL.md §7).
    let mut grid = Grid::aligned(period_ns, 0, rt::now_ns());
    let _ = setup.send(Ok(()));
    shared.rt_ready.store(true, Ordering::SeqCst);

    // From here on: no print, no log, no lock, heap only from the TLSF pool.
    RtAllocator::enter_rt();
    let mut executed: u64 = 0;
    let mut overran = false;
    let mut steady_start = (0u64, 0u64, 0u64);
    while !shared.stop.load(Ordering::Relaxed) {
        let wake = grid.wait();
        executed += 1;
        if executed == WARMUP_CYCLES {
            let st = RtAllocator::stats();
            steady_start = (
                RtAllocator::thread_system_allocs(),
                st.pool_allocs,
                st.pool_frees,
            );
        }
        // read: everything received since the last cycle, one operator request
        let n_fb = drain(&mut feedback, || {
            fb_sub.receive().ok().flatten().map(|s| *s.payload())
        });
        let n_sp = drain(&mut setpoints, || {
            sp_sub.receive().ok().flatten().map(|s| *s.payload())
        });
        let request = commands.pop().ok();
        let out = cycle.step(&CycleInputs {
            scheduled_ns: wake.scheduled_ns,
            woke_ns: wake.woke_ns,
            missed: wake.missed,
            previous_overran: overran,
            motor_io_alive: shared.motor_io_alive.load(Ordering::Relaxed),
            feedback: &feedback[..n_fb],
            setpoints: &setpoints[..n_sp],
            request: request.map(|m| m.command),
        });
        if let (Some(m), Some(r)) = (request, out.request) {
            let _ = results.push(CommandResult {
                request_id: m.request_id,
                outcome: r.outcome,
                state: r.state,
                faults: r.faults,
                last_reject: refusal_text(r.outcome),
            });
        }
        let rtt = out.round_trip_ns;

        // write
        if let Ok(sample) = cmd_pub.loan_uninit() {
            let _ = sample.write_payload(out.command).send();
        }
        let tel = *cycle.command_sent(rt::now_ns());
        let _ = cmd_notifier.notify();

        // post
        if let Ok(sample) = tel_pub.loan_uninit() {
            let _ = sample.write_payload(tel).send();
        }
        let _ = tel_notifier.notify();
        overran = rt::now_ns() > grid.next_ns();
        let report = CycleReport {
            timing: TimingSample {
                wake_latency_ns: tel.wake_latency_ns,
                compute_ns: tel.compute_ns,
                round_trip_ns: rtt,
                feedback_age_ns: tel.feedback_age_ns,
                missed: wake.missed,
                overrun: overran,
            },
            cycle: executed,
            state: tel.state,
            faults: tel.fault_bits,
            counters: tel.counters,
            last_reject: cycle.last_reject(),
            motor_faults: tel
                .motors
                .iter()
                .fold(MotorFaultBits::empty(), |acc, m| acc | m.fault),
            warnings: tel.warning_bits,
            i2t_frac: std::array::from_fn(|k| tel.motors[k].i2t_frac),
        };
        let _ = reports.push(report);
        shared.cycles.store(executed, Ordering::Relaxed);
    }
    if executed >= WARMUP_CYCLES {
        let st = RtAllocator::stats();
        let sys = RtAllocator::thread_system_allocs() - steady_start.0;
        let allocs = st.pool_allocs - steady_start.1;
        let frees = st.pool_frees - steady_start.2;
        shared.rt_system_allocs_steady.store(sys, Ordering::SeqCst);
        shared
            .rt_pool_balance_steady
            .store(allocs.saturating_sub(frees), Ordering::SeqCst);
        shared
            .rt_steady_cycles
            .store(executed - WARMUP_CYCLES, Ordering::SeqCst);
    }
    shared
        .late_cycles_in_row_max
        .store(u64::from(cycle.late_cycles_in_row_max()), Ordering::SeqCst);
    let c = cycle.counters();
    for (a, n) in shared.setpoint_counts.iter().zip([
        c.accepted_setpoints,
        c.rejected_setpoints,
        cycle.setpoints_missed(),
    ]) {
        a.store(n, Ordering::SeqCst);
    }
    for (a, f) in shared.i2t_frac_max.iter().zip(cycle.i2t_frac_max()) {
        a.store(f.to_bits(), Ordering::SeqCst);
    }
    // Shutdown: a last zero command, so motor-io stops driving at once.
    let mut cmd = MotorCommand::disabled(executed + 1, rt::now_ns(), cycle.leg_mask());
    cmd.motor_count = hiprehab_shm::motor_count_for_mask(cycle.leg_mask());
    if let Ok(sample) = cmd_pub.loan_uninit() {
        let _ = sample.write_payload(cmd).send();
    }
    let _ = cmd_notifier.notify();
    RtAllocator::leave_rt();
    Ok(())
}

/// Samples the real-time thread takes from one subscriber per cycle: twice a subscriber's buffer
/// (4, `qos.rs`; more arrive only while it drains).
const DRAIN_SAMPLES: usize = 8;

/// Receive every waiting sample into `buf`, the newest `N` kept in arrival order (a flood beyond
/// `N` drops the oldest, as a full subscriber buffer does). Returns how many are kept.
fn drain<T: Copy, const N: usize>(buf: &mut [T; N], mut next: impl FnMut() -> Option<T>) -> usize {
    let mut n = 0;
    while let Some(x) = next() {
        if n == N {
            buf.rotate_left(1);
            buf[N - 1] = x;
        } else {
            buf[n] = x;
            n += 1;
        }
    }
    n
}

/// The operator's text for a refused request (`ControlResponse::message`).
fn refusal_text(outcome: RequestOutcome) -> [u8; 64] {
    match outcome {
        RequestOutcome::Refused(r) => fixed_text(match r {
            crate::supervisor::Refusal::FaultLatched => "faults latched: reset first",
            crate::supervisor::Refusal::CauseActive => "a fault cause is still active",
            crate::supervisor::Refusal::InvalidState(_) => "not allowed in this state",
        }),
        RequestOutcome::NoFeedback => {
            fixed_text("no motor feedback yet: is hiprehab-motor-io running?")
        }
        RequestOutcome::DrivesNotReady(_) => {
            fixed_text("drive stopped (CommandTimeout): motor-io recovers it, retry")
        }
        _ => [0; 64],
    }
}

/// The service thread; returns the histograms at shutdown.
fn service_main(
    cfg: Config,
    shared: Arc<Shared>,
    mut reports: rtrb::Consumer<CycleReport>,
    mut commands: rtrb::Producer<CommandMsg>,
    mut results: rtrb::Consumer<CommandResult>,
    started: Instant,
    motor_io_exe: std::path::PathBuf,
) -> Histograms {
    let mut hist = Histograms::new();
    let period_ns = cfg.robot.period_ns();
    let iox = match hiprehab_shm::config_from_env() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("hiprehabd: service thread: {e}");
            return hist;
        }
    };
    let node = match hiprehab_shm::create_node::<ipc::Service>(
        NODE_SERVICE,
        &iox,
        SignalHandlingMode::Disabled,
    ) {
        Ok(n) => n,
        Err(e) => {
            eprintln!("hiprehabd: service thread: {e}");
            shared.rt_failed.store(true, Ordering::SeqCst);
            return hist;
        }
    };
    let server = match qos::open_control_service(&node).and_then(|s| qos::control_server(&s)) {
        Ok(s) => Some(s),
        Err(e) => {
            eprintln!("hiprehabd: WARNING: operator control unavailable: {e}");
            None
        }
    };
    let mut last = CycleReport::default();
    let mut last_watchdog = Instant::now();
    let mut last_watchdog_cycle = 0u64;
    let mut last_scan = Instant::now() - Duration::from_secs(1);
    let mut seen_motor_io = false;
    let dead_after = Duration::from_secs_f64(cfg.daemon.motor_io_dead_s.max(0.01));
    let mut missing_since: Option<Instant> = None;
    // operator requests in flight: (id, the request awaiting the cycle's answer)
    let mut pending: Vec<(u64, PendingRequest)> = Vec::new();
    let mut next_id = 1u64;
    while !shared.stop.load(Ordering::SeqCst) {
        while let Ok(r) = reports.pop() {
            hist.record(&r.timing, period_ns);
            if let Some(line) = transition_text(&last, &r) {
                eprintln!("hiprehabd: {line}");
            }
            last = r;
        }
        // motor-io liveness: a motor-io node that is dead (crashed), or none at all after one was
        // seen; "motor-io" is a process running its executable, not a node name.
        if last_scan.elapsed() >= Duration::from_millis(20) {
            last_scan = Instant::now();
            let (alive, dead) = motor_io_census(&iox, &motor_io_exe);
            if alive > 0 {
                seen_motor_io = true;
                missing_since = None;
                shared.motor_io_alive.store(true, Ordering::SeqCst);
            } else if dead > 0 || seen_motor_io {
                let since = *missing_since.get_or_insert_with(Instant::now);
                if dead > 0 || since.elapsed() >= dead_after {
                    shared.motor_io_alive.store(false, Ordering::SeqCst);
                }
            }
        }
        // systemd watchdog: only while the loop makes progress.
        if last_watchdog.elapsed() >= Duration::from_millis(100) {
            let c = shared.cycles.load(Ordering::Relaxed);
            if c > last_watchdog_cycle {
                let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
            }
            last_watchdog_cycle = c;
            last_watchdog = Instant::now();
        }
        // Operator requests.
        if let Some(server) = &server {
            while let Ok(Some(req)) = server.receive() {
                let r = *req.payload();
                let mut resp = ControlResponse::answering(&r);
                resp.protocol_version = PROTOCOL_VERSION;
                resp.leg_mask = cfg.robot.leg_mask();
                let fill = |resp: &mut ControlResponse, last: &CycleReport| {
                    resp.uptime_ns = started.elapsed().as_nanos() as u64;
                    resp.cycle = last.cycle;
                    resp.state = last.state;
                    resp.fault_bits = last.faults;
                    resp.counters = last.counters;
                };
                if r.protocol_version != PROTOCOL_VERSION {
                    fill(&mut resp, &last);
                    resp.error_code = error_code::PROTOCOL_MISMATCH;
                    resp.set_message(&format!(
                        "protocol {} not supported (daemon speaks {PROTOCOL_VERSION})",
                        r.protocol_version
                    ));
                    let _ = req.send_copy(resp);
                    continue;
                }
                match r.command() {
                    Some(ControlCommand::Status) => {
                        fill(&mut resp, &last);
                        resp.accepted = 1;
                        resp.set_message(&status_text(&last));
                        let _ = req.send_copy(resp);
                    }
                    Some(ControlCommand::Stats) => {
                        fill(&mut resp, &last);
                        resp.accepted = 1;
                        resp.wake_latency = Histograms::stats(&hist.wake);
                        resp.compute = Histograms::stats(&hist.compute);
                        resp.round_trip = Histograms::stats(&hist.round_trip);
                        // The response has no feedback-age field (SHM.md): its median and p99 in the text.
                        let age = Histograms::stats(&hist.feedback_age);
                        resp.set_message(&format!(
                            "late wake-ups {} dropped samples {} feedback age p50 {:.1} µs p99 {:.1} µs",
                            hist.late_wakeups,
                            hist.dropped,
                            age.p50_ns as f64 / 1000.0,
                            age.p99_ns as f64 / 1000.0
                        ));
                        let _ = req.send_copy(resp);
                    }
                    Some(ControlCommand::ResetStats) => {
                        hist.reset();
                        fill(&mut resp, &last);
                        resp.accepted = 1;
                        let _ = req.send_copy(resp);
                    }
                    Some(
                        c @ (ControlCommand::Enable
                        | ControlCommand::Disable
                        | ControlCommand::EStop
                        | ControlCommand::Reset),
                    ) => {
                        let id = next_id;
                        next_id += 1;
                        if commands
                            .push(CommandMsg {
                                request_id: id,
                                command: c,
                            })
                            .is_ok()
                        {
                            pending.push((id, req));
                        } else {
                            fill(&mut resp, &last);
                            resp.error_code = error_code::INTERNAL;
                            resp.set_message("command queue full");
                            let _ = req.send_copy(resp);
                        }
                    }
                    None => {
                        fill(&mut resp, &last);
                        resp.error_code = error_code::UNKNOWN_COMMAND;
                        resp.set_message(&format!("unknown command code {}", r.command));
                        let _ = req.send_copy(resp);
                    }
                }
            }
            while let Ok(res) = results.pop() {
                if let Some(pos) = pending.iter().position(|(id, _)| *id == res.request_id) {
                    let (_, req) = pending.swap_remove(pos);
                    let r = *req.payload();
                    let mut resp = ControlResponse::answering(&r);
                    resp.protocol_version = PROTOCOL_VERSION;
                    resp.leg_mask = cfg.robot.leg_mask();
                    resp.uptime_ns = started.elapsed().as_nanos() as u64;
                    resp.cycle = last.cycle;
                    resp.counters = last.counters;
                    resp.state = res.state.as_u8();
                    resp.fault_bits = res.faults;
                    match res.outcome {
                        RequestOutcome::Accepted | RequestOutcome::NotApplicable => {
                            resp.accepted = 1;
                            resp.set_message(&format!("state {}", res.state));
                        }
                        RequestOutcome::Refused(_)
                        | RequestOutcome::NoFeedback
                        | RequestOutcome::DrivesNotReady(_) => {
                            resp.error_code = if matches!(
                                res.outcome,
                                RequestOutcome::NoFeedback | RequestOutcome::DrivesNotReady(_)
                            ) {
                                error_code::NOT_READY
                            } else {
                                error_code::FAULT_ACTIVE
                            };
                            let n = res.last_reject.iter().position(|b| *b == 0).unwrap_or(64);
                            let why = String::from_utf8_lossy(&res.last_reject[..n]).to_string();
                            let faults = hiprehab_shm::codes::join_names(
                                hiprehab_shm::fault_names(res.faults),
                            );
                            resp.set_message(&format!("refused: {why}; faults: {faults}"));
                        }
                    }
                    let _ = req.send_copy(resp);
                }
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    while let Ok(r) = reports.pop() {
        hist.record(&r.timing, period_ns);
    }
    hist
}

/// The configured motors (1-based, config leg order as in the emulator) with their largest
/// `i2t_frac` of the run.
fn i2t_frac_max(cfg: &Config, shared: &Shared) -> Vec<(usize, f64)> {
    let mut out = Vec::new();
    for leg in &cfg.robot.legs {
        let base = leg.index() * 3;
        for j in 0..3 {
            out.push((
                out.len() + 1,
                f64::from_bits(shared.i2t_frac_max[base + j].load(Ordering::SeqCst)),
            ));
        }
    }
    out
}

/// The exit summary's thermal line.
fn thermal_summary(max: &[(usize, f64)]) -> String {
    let per: Vec<String> = max
        .iter()
        .map(|(m, f)| format!("motor {m} {f:.3}"))
        .collect();
    format!(
        "thermal: largest I²t load i2t_frac (1 = trip): {}\n",
        per.join(", ")
    )
}

/// The journal line for a change of state, of the latched faults or of the warnings between two
/// reports (the operator's record of why the robot stopped or derated; the real-time thread
/// never prints).
fn transition_text(prev: &CycleReport, now: &CycleReport) -> Option<String> {
    if prev.state == now.state && prev.faults == now.faults {
        return warning_text(prev, now).map(|w| format!("cycle {}: {w}", now.cycle));
    }
    let line = state_text(prev, now);
    Some(match warning_text(prev, now) {
        Some(w) => format!("{line}; {w}"),
        None => line,
    })
}

/// The warnings that came or went between two reports, with every motor's I²t load.
fn warning_text(prev: &CycleReport, now: &CycleReport) -> Option<String> {
    if prev.warnings == now.warnings {
        return None;
    }
    let names = |b: u32| hiprehab_shm::codes::join_names(hiprehab_shm::warning::names(b));
    let on = now.warnings & !prev.warnings;
    let off = prev.warnings & !now.warnings;
    let mut parts = Vec::new();
    if on != 0 {
        parts.push(format!("warning on: {}", names(on)));
    }
    if off != 0 {
        parts.push(format!("warning off: {}", names(off)));
    }
    let loads: Vec<String> = now
        .i2t_frac
        .iter()
        .enumerate()
        .filter(|(_, f)| **f > 0.0)
        .map(|(k, f)| format!("slot {k} {f:.3}"))
        .collect();
    if !loads.is_empty() {
        parts.push(format!("i2t_frac {}", loads.join(", ")));
    }
    Some(parts.join("; "))
}

fn state_text(prev: &CycleReport, now: &CycleReport) -> String {
    let name = |s: u8| State::from_u8(s).map(|s| s.as_str()).unwrap_or("?");
    let mut line = format!("cycle {}: state {}", now.cycle, name(now.state));
    if prev.state != now.state {
        line = format!(
            "cycle {}: state {} → {}",
            now.cycle,
            name(prev.state),
            name(now.state)
        );
    }
    let new = now.faults.difference(prev.faults);
    if !new.is_empty() {
        line.push_str(&format!(
            "; fault latched: {}",
            hiprehab_shm::codes::join_names(hiprehab_shm::fault_names(new))
        ));
        if !now.motor_faults.is_empty() {
            line.push_str(&format!(
                " (drives report: {})",
                hiprehab_shm::codes::join_names(now.motor_faults.names())
            ));
        }
    } else if now.faults.is_empty() && !prev.faults.is_empty() {
        line.push_str("; faults cleared");
    }
    line
}

fn status_text(last: &CycleReport) -> String {
    let state = State::from_u8(last.state)
        .map(|s| s.as_str())
        .unwrap_or("?");
    let faults = hiprehab_shm::codes::join_names(hiprehab_shm::fault_names(last.faults));
    let reject = match last.last_reject {
        Some(r) => format!("; last rejected setpoint: {r}"),
        None => String::new(),
    };
    format!(
        "state {state}; faults: {}{reject}",
        if last.faults.is_empty() {
            "none".to_string()
        } else {
            faults
        }
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use hiprehab_shm::{fault, motor_fault};

    const NO_FAULT: FaultBits = FaultBits::empty();
    const DRIVES_OK: MotorFaultBits = MotorFaultBits::empty();

    fn report(
        cycle: u64,
        state: State,
        faults: FaultBits,
        motor_faults: MotorFaultBits,
    ) -> CycleReport {
        CycleReport {
            cycle,
            state: state.as_u8(),
            faults,
            motor_faults,
            ..CycleReport::default()
        }
    }

    #[test]
    fn the_journal_names_each_transition_and_the_faults_it_latched() {
        let disabled = report(10, State::Disabled, NO_FAULT, DRIVES_OK);
        assert_eq!(
            transition_text(&disabled, &report(11, State::Disabled, NO_FAULT, DRIVES_OK)),
            None
        );
        let enabled = report(20, State::Enabled, NO_FAULT, DRIVES_OK);
        assert_eq!(
            transition_text(&disabled, &enabled).as_deref(),
            Some("cycle 20: state disabled → enabled")
        );
        let fault = report(
            30,
            State::Fault,
            fault::MOTOR_FAULT | fault::OVERCURRENT,
            motor_fault::OVERCURRENT,
        );
        assert_eq!(
            transition_text(&enabled, &fault).as_deref(),
            Some("cycle 30: state enabled → fault; fault latched: Overcurrent|MotorFault (drives report: Overcurrent)")
        );
        // A further cause while already in Fault: only the new bit.
        let more = report(
            31,
            State::Fault,
            fault::MOTOR_FAULT | fault::OVERCURRENT | fault::FEEDBACK_STALE,
            DRIVES_OK,
        );
        assert_eq!(
            transition_text(&fault, &more).as_deref(),
            Some("cycle 31: state fault; fault latched: FeedbackStale")
        );
        let reset = report(40, State::Disabled, NO_FAULT, DRIVES_OK);
        assert_eq!(
            transition_text(&more, &reset).as_deref(),
            Some("cycle 40: state fault → disabled; faults cleared")
        );
    }

    #[test]
    fn the_journal_names_thermal_warnings_derating_and_the_trip() {
        use hiprehab_shm::warning;
        let thermal = |cycle, state, faults, warnings, i2t: f64| CycleReport {
            warnings,
            i2t_frac: [i2t, 0.01, 0.0, 0.0, 0.0, 0.0],
            ..report(cycle, state, faults, DRIVES_OK)
        };
        let cool = thermal(1, State::Enabled, NO_FAULT, 0, 0.5);
        let warm = thermal(2, State::Enabled, NO_FAULT, warning::THERMAL, 0.7);
        assert_eq!(
            transition_text(&cool, &warm).as_deref(),
            Some("cycle 2: warning on: Thermal; i2t_frac slot 0 0.700, slot 1 0.010")
        );
        let derate = thermal(
            3,
            State::Enabled,
            NO_FAULT,
            warning::THERMAL | warning::THERMAL_DERATE,
            0.8001,
        );
        assert_eq!(
            transition_text(&warm, &derate).as_deref(),
            Some("cycle 3: warning on: ThermalDerate; i2t_frac slot 0 0.800, slot 1 0.010")
        );
        assert_eq!(
            transition_text(
                &derate,
                &thermal(4, State::Enabled, NO_FAULT, derate.warnings, 0.9)
            ),
            None
        );
        let trip = thermal(
            5,
            State::Fault,
            fault::THERMAL_OVERLOAD,
            derate.warnings,
            1.0,
        );
        assert_eq!(
            transition_text(&derate, &trip).as_deref(),
            Some("cycle 5: state enabled → fault; fault latched: ThermalOverload")
        );
        let cooled = thermal(6, State::Fault, fault::THERMAL_OVERLOAD, 0, 0.69);
        assert_eq!(
            transition_text(&trip, &cooled).as_deref(),
            Some(
                "cycle 6: warning off: Thermal|ThermalDerate; i2t_frac slot 0 0.690, slot 1 0.010"
            )
        );
        assert_eq!(
            thermal_summary(&[(1, 1.0), (2, 0.0123), (3, 0.0)]),
            "thermal: largest I²t load i2t_frac (1 = trip): motor 1 1.000, motor 2 0.012, motor 3 0.000\n"
        );
    }
}
