//! The process: configuration, iceoryx2 ports, real-time set-up, the event-driven loop and a
//! clean shutdown.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context};
use hiprehab_core::config::{Config, RtPolicy};
use hiprehab_rt::{apply_realtime, Grid, RtAllocator};
use hiprehab_shm::iceoryx2::port::listener::{Listener, ListenerWaitError};
use hiprehab_shm::iceoryx2::port::notifier::Notifier;
use hiprehab_shm::iceoryx2::port::publisher::PublisherCreateError;
use hiprehab_shm::iceoryx2::prelude::{ipc, FileDescriptorBased, Node, SignalHandlingMode};
use hiprehab_shm::iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use hiprehab_shm::qos::{self, HiPublisher, HiSubscriber};
use hiprehab_shm::{
    backend, cleanup_dead_nodes, config_from_env, create_node, now_ns, MotorCommand, MotorFeedback,
    ShmError, ENV_PREFIX, PROTOCOL_VERSION,
};

use crate::backend::MotorBackend;
use crate::can::{budget_text, CanBackend, CanSettings};
use crate::can_cia402::{Cia402Backend, Cia402Settings};
use crate::cli::{Args, BackendKind};
use crate::edge::EdgeLimits;
use crate::engine::{EngineConfig, MotorIo, Stats, DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS};
use crate::estop_input;
use crate::legs_text;
use crate::serial::{SerialBackend, SerialSettings};
use crate::sim::SimBackend;
use crate::source::{self, SourceGate};

/// iceoryx2 node name of motor-io.
pub const NODE_NAME: &str = "hiprehab-motor-io";

/// Longest single wait: SIGINT/SIGTERM delivered to the handler's thread do not interrupt the
/// wait, so the shutdown flag is seen within this time whatever the command timeout. An idle
/// wake-up costs one drain and one watchdog check.
const MAX_WAIT_NS: u64 = 10_000_000;

/// Blocks until the command event fires or `timeout_ns` passed, then consumes the pending
/// notifications without blocking.
///
/// `Listener::timed_wait` would block in `recvfrom` with `SO_RCVTIMEO`, whose timeout the kernel
/// rounds to scheduler ticks (10 ms became 16–20 ms on the development machine, too coarse for
/// a 20 ms watchdog). Instead this `ppoll`s the listener's file descriptor (the synchronous
/// multiplexing iceoryx2's own WaitSet relies on; hrtimer precision, no timer slack for
/// `SCHED_FIFO`) and then calls `try_wait`, which empties the socket and the event bit set. A
/// notification racing with the drain leaves a datagram behind and makes the next `ppoll`
/// return at once, so none is lost; the loop drains the subscriber after every wake-up anyway.
fn wait_for_command_event(
    listener: &Listener<ipc::Service>,
    timeout_ns: u64,
) -> anyhow::Result<()> {
    // SAFETY: the descriptor is owned by `listener`, which outlives this call; it is only polled.
    let fd = unsafe { listener.file_descriptor().native_handle() };
    let mut pfd = [hiprehab_rt::poll_in(fd)];
    // A signal ends the wait with Ok(0): the caller looks at the shutdown flag.
    hiprehab_rt::ppoll_ns(&mut pfd, timeout_ns)
        .map_err(|err| anyhow!("polling the command event: {err}"))?;
    let pfd = pfd[0];
    if pfd.revents & (libc::POLLERR | libc::POLLNVAL) != 0 {
        // would make every ppoll return at once: never spin on it
        return Err(anyhow!(
            "command event descriptor failed (revents {:#x})",
            pfd.revents
        ));
    }
    match listener.try_wait(|_| {}) {
        Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
        Err(e) => Err(anyhow!("consuming the command event: {e}")),
    }
}

/// What one run did (printed by the binary on exit).
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Backend name.
    pub backend: &'static str,
    /// Wall time of the loop.
    pub runtime: Duration,
    /// The loop's counters.
    pub stats: Stats,
    /// Feedback samples sent.
    pub feedback_published: u64,
    /// Feedback sends that failed.
    pub publish_errors: u64,
    /// Feedback notifications that failed.
    pub notify_errors: u64,
    /// Command receive errors.
    pub receive_errors: u64,
    /// System-allocator allocations of the loop thread while the loop ran (start-up and
    /// shutdown feedback excluded; must be 0); `None` when the TLSF pool did not serve the loop
    /// thread (the binary's [`hiprehab_rt::RtAllocator`] not installed), so nothing was proven.
    pub loop_allocations: Option<u64>,
    /// Allocations of the loop thread served by the TLSF pool while the loop ran (iceoryx2's
    /// bookkeeping, one per published sample).
    pub loop_pool_allocations: u64,
    /// Reads whose result was not published (a bus answer missing within the timeout).
    pub unpublished_reads: u64,
    /// Samples taken on the sample grid (`motor_io.sample_lead_us` before the daemon's slots).
    pub grid_samples: u64,
    /// Slots of the sample grid skipped because motor-io woke a period or more late.
    pub missed_sample_slots: u64,
    /// The backend's own counters (bus backends).
    pub backend_summary: Option<String>,
    /// The E-stop socket's datagrams: trips, release requests, ignored (neither).
    pub estop_socket: (u64, u64, u64),
}

impl core::fmt::Display for Summary {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let s = &self.stats;
        write!(
            f,
            "hiprehab-motor-io: stopped after {:.1} s ({}): {} commands received ({} applied, {} invalid \
             of which {} stale, {} superseded), {} watchdog timeouts, {} feedback published, \
             {} publish/{} notify/{} receive errors, {} backend errors",
            self.runtime.as_secs_f64(),
            self.backend,
            s.commands_received,
            s.commands_applied,
            s.invalid_commands,
            s.stale_commands,
            s.commands_superseded,
            s.timeouts,
            self.feedback_published,
            self.publish_errors,
            self.notify_errors,
            self.receive_errors,
            s.backend_errors,
        )?;
        write!(
            f,
            ", {} commands not from the daemon (refused), edge limits: {} joint-range stops, {} voltage clamps, \
             {} rises limited, E-stop: {} trips, {} commands braked, {} releases ({} refused), \
             E-stop socket: {} trip and {} release datagrams, {} ignored",
            s.foreign_commands,
            s.joint_limit_stops,
            s.voltage_clamps,
            s.rise_limited,
            s.estop_trips,
            s.commands_during_estop,
            s.estop_releases,
            s.estop_releases_refused,
            self.estop_socket.0,
            self.estop_socket.1,
            self.estop_socket.2,
        )?;
        if let Some(n) = self.loop_allocations {
            write!(
                f,
                ", {n} system allocations in the loop ({} from the TLSF pool)",
                self.loop_pool_allocations
            )?;
        }
        write!(
            f,
            ", {} samples on the grid ({} slots missed)",
            self.grid_samples, self.missed_sample_slots
        )?;
        if self.unpublished_reads > 0 {
            write!(
                f,
                ", {} reads without a new answer (not published)",
                self.unpublished_reads
            )?;
        }
        if let Some(b) = &self.backend_summary {
            write!(f, "; {b}")?;
        }
        if let Some(e) = s.last_invalid {
            write!(f, "; last invalid command: {e}")?;
        }
        if let Some(e) = s.last_backend_error {
            write!(f, "; last backend error: {e}")?;
        }
        Ok(())
    }
}

/// The iceoryx2 side. Fields drop in declaration order: ports, then services, then the node.
struct Ports {
    commands: HiSubscriber<MotorCommand>,
    feedback: HiPublisher<MotorFeedback>,
    command_event: Listener<ipc::Service>,
    feedback_event: Notifier<ipc::Service>,
    _services: (
        qos::MotorCommandService,
        qos::MotorFeedbackService,
        qos::EventService,
        qos::EventService,
    ),
    _node: Node<ipc::Service>,
}

/// Error text for an iceoryx2 helper failure, with the likely cause spelled out.
fn explain(e: ShmError) -> anyhow::Error {
    let hint = match &e {
        ShmError::Publisher(PublisherCreateError::ExceedsMaxSupportedPublishers) => Some(
            "another process (a second motor-io or the emulator) already publishes motor feedback \
             in this iceoryx2 domain",
        ),
        ShmError::PublishSubscribe {
            source:
                PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(PublishSubscribeOpenError::IncompatibleTypes),
            ..
        } => Some("protocol mismatch: the service was created by a process of another hiprehab protocol version"),
        ShmError::PublishSubscribe { .. } | ShmError::Event { .. } => {
            Some("the service exists with another QoS or is corrupted (a process of another version?)")
        }
        _ => None,
    };
    match hint {
        Some(h) => anyhow!("{e}: {h} (protocol v{PROTOCOL_VERSION})"),
        None => anyhow!(e),
    }
}

fn open_ports() -> anyhow::Result<(Ports, usize)> {
    let config = config_from_env().map_err(explain)?;
    let cleaned = cleanup_dead_nodes::<ipc::Service>(&config)
        .map_err(explain)?
        .cleaned;
    let node = create_node::<ipc::Service>(NODE_NAME, &config, SignalHandlingMode::Disabled)
        .map_err(explain)?;
    let command_service = qos::open_command_service(&node).map_err(explain)?;
    let feedback_service = qos::open_feedback_service(&node).map_err(explain)?;
    let command_event_service = qos::open_command_event(&node).map_err(explain)?;
    let feedback_event_service = qos::open_feedback_event(&node).map_err(explain)?;
    let commands = qos::subscriber(&command_service, None).map_err(explain)?;
    let feedback = qos::publisher(&feedback_service, &qos::MOTOR_FEEDBACK).map_err(explain)?;
    let command_event = qos::listener(&command_event_service).map_err(explain)?;
    let feedback_event = qos::notifier(&feedback_event_service).map_err(explain)?;
    Ok((
        Ports {
            commands,
            feedback,
            command_event,
            feedback_event,
            _services: (
                command_service,
                feedback_service,
                command_event_service,
                feedback_event_service,
            ),
            _node: node,
        },
        cleaned,
    ))
}

#[derive(Debug, Default)]
struct IoCounters {
    published: u64,
    publish_errors: u64,
    notify_errors: u64,
    receive_errors: u64,
    unpublished: u64,
    samples: u64,
    missed_slots: u64,
}

impl Ports {
    /// Sends `fb` (stamped by the engine with the drives' sample time), then wakes the daemon.
    /// Never blocks: the publisher discards on a full receiver and the service overwrites the
    /// oldest sample.
    fn publish(&self, fb: &MotorFeedback, io: &mut IoCounters) {
        match self.feedback.send_copy(*fb) {
            Ok(_) => io.published += 1,
            Err(_) => io.publish_errors += 1,
        }
        if self.feedback_event.notify().is_err() {
            io.notify_errors += 1;
        }
    }

    /// Publishes `fb` (just produced by the engine from `backend`) if the backend's
    /// [`MotorBackend::publishable`] says there is something new, with the cycle the data answers.
    fn publish_gated<B: MotorBackend>(&self, backend: &B, fb: &MotorFeedback, io: &mut IoCounters) {
        if !backend.publishable() {
            io.unpublished += 1;
            return;
        }
        match backend.answered_cycle() {
            Some(cycle) if cycle != fb.cycle => {
                let mut sample = *fb;
                sample.cycle = cycle;
                self.publish(&sample, io);
            }
            _ => self.publish(fb, io),
        }
    }

    /// Drains the command buffer: the newest sample of the authorised publisher (the daemon,
    /// [`crate::source`]) and how many there were, then the same for every other publisher.
    fn drain_commands(&self, authorised: u128, io: &mut IoCounters) -> Drained {
        let mut d = Drained::default();
        loop {
            match self.commands.receive() {
                Ok(Some(sample)) => {
                    let from = sample.header().publisher_id().value();
                    if authorised != 0 && from == authorised {
                        d.newest = Some(*sample.payload());
                        d.received += 1;
                    } else {
                        d.foreign = Some(*sample.payload());
                        d.foreign_received += 1;
                    }
                }
                Ok(None) => break,
                Err(_) => {
                    io.receive_errors += 1;
                    break;
                }
            }
        }
        d
    }
}

/// One drain of the command buffer, split by source.
#[derive(Debug, Default)]
struct Drained {
    newest: Option<MotorCommand>,
    received: u64,
    foreign: Option<MotorCommand>,
    foreign_received: u64,
}

/// Runs motor-io until SIGINT/SIGTERM (or a fatal middleware error). Prints the one-line
/// start-up message; the caller prints the returned summary.
pub fn run(args: &Args) -> anyhow::Result<Summary> {
    let (config, _) = Config::find_and_load(args.config.as_deref()).map_err(|e| anyhow!(e))?;
    let kind = args.backend.unwrap_or(config.motor_io.backend);
    let period_ns = config.robot.period_ns();
    let command_timeout_ns = args.command_timeout_ms * 1_000_000;
    if command_timeout_ns < 2 * period_ns {
        bail!(
            "--command-timeout-ms {} must be at least two control periods ({} ms)",
            args.command_timeout_ms,
            2.0 * config.robot.period_s * 1e3
        );
    }
    let engine_cfg = EngineConfig {
        leg_mask: config.robot.leg_mask(),
        command_timeout_ns,
        timeout_feedback_period_ns: DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS,
        edge: EdgeLimits::from_config(&config),
    };
    match kind {
        BackendKind::Sim => {
            let sim = SimBackend::from_config(&config).map_err(|e| anyhow!("config: {e}"))?;
            run_with(args, &config, engine_cfg, sim)
        }
        BackendKind::Serial => {
            let settings =
                SerialSettings::from_config(&config, args.serial_device.as_deref(), args.baud);
            let load = settings.check_budget().map_err(|e| anyhow!(e))?;
            let serial = SerialBackend::open(settings, now_ns()).map_err(|e| anyhow!(e))?;
            eprintln!(
                "hiprehab-motor-io: serial {} at {} baud, {} motors, link load {:.1} % of the cycle, \
                 feedback timeout {} µs",
                serial.settings().device,
                serial.settings().baud,
                serial.settings().motors(),
                load.load * 100.0,
                serial.settings().feedback_timeout_ns / 1000,
            );
            run_with(args, &config, engine_cfg, serial)
        }
        BackendKind::Can => {
            let settings =
                CanSettings::from_config(&config, args.iface.as_deref()).map_err(|e| anyhow!(e))?;
            settings.check_budget().map_err(|e| anyhow!(e))?;
            let text = budget_text(&settings);
            let can = CanBackend::open(settings).map_err(|e| anyhow!(e))?;
            eprintln!("hiprehab-motor-io: CAN bus load (worst case) {text}");
            run_with(args, &config, engine_cfg, can)
        }
        BackendKind::CanCia402 => {
            let mut settings = Cia402Settings::from_config(&config, args.iface.as_deref())
                .map_err(|e| anyhow!(e))?;
            settings.sdo_timeout_ns = args.sdo_timeout_ms * 1_000_000;
            settings.check_budget().map_err(|e| anyhow!(e))?;
            let text = settings.budget_text();
            let can = Cia402Backend::open(settings).map_err(|e| anyhow!(e))?;
            eprintln!("hiprehab-motor-io: CAN CiA 402 bus load (worst case) {text}");
            let boots: Vec<String> = can
                .boot_times_ns()
                .map(|(iface, node, ns)| format!("{iface} node {node} {:.1} ms", ns as f64 / 1e6))
                .collect();
            eprintln!(
                "hiprehab-motor-io: CiA 402 boot and configuration per drive: {}",
                boots.join(", ")
            );
            run_with(args, &config, engine_cfg, can)
        }
    }
}

/// motor-io's sample grid: one slot `motor_io.sample_lead_us` before each slot of the daemon's
/// grid (both [`Grid::aligned`] on `CLOCK_MONOTONIC`, docs/PROTOCOL.md §7), the first after
/// `now_ns`.
pub fn sample_grid(config: &Config, now_ns: u64) -> Grid {
    let period_ns = config.robot.period_ns();
    let lead_ns = u64::from(config.motor_io.sample_lead_us) * 1000;
    Grid::aligned(period_ns, period_ns - lead_ns % period_ns, now_ns)
}

fn run_with<B: MotorBackend>(
    args: &Args,
    config: &Config,
    engine_cfg: EngineConfig,
    backend_impl: B,
) -> anyhow::Result<Summary> {
    // The E-stop signals go to the loop thread only: blocked here (inherited by every thread
    // started below), unblocked on this thread just before the loop.
    estop_input::block_in_this_thread();
    estop_input::install().context("installing the E-stop signal handlers")?;
    // The signal handler's thread first, so it does not inherit SCHED_FIFO.
    let shutdown = Arc::new(AtomicBool::new(false));
    {
        let flag = Arc::clone(&shutdown);
        ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
            .context("installing the SIGINT/SIGTERM handler")?;
    }

    let (ports, cleaned) = open_ports()?;
    let daemon_exe = source::daemon_exe(args.daemon_exe.as_deref())?;

    // After the shared memory is mapped, so mlockall(MCL_CURRENT) locks it too.
    let cpu = args.cpu.unwrap_or(config.motor_io.cpu);
    let priority = args.priority.unwrap_or(config.motor_io.priority);
    let rt = apply_realtime(
        "hiprehab-motor-io",
        Some(cpu),
        Some(priority),
        args.rt == RtPolicy::Require,
    )
    .map_err(|e| anyhow!(e))?;

    // Pre-fault the pool after mlockall (MCL_FUTURE locks it too); the loop thread uses it below.
    RtAllocator::init();

    // The source check and the E-stop pidfile last: nothing after them can fail before the
    // loop, which stops and removes both.
    let gate = Arc::new(SourceGate::default());
    let source_thread =
        source::spawn(daemon_exe.clone(), Arc::clone(&gate), Arc::clone(&shutdown))?;
    let iox_config = config_from_env().map_err(explain)?;
    let pidfile_path = hiprehab_shm::estop::motor_io_pidfile(&iox_config);
    let pidfile = estop_input::Pidfile::create(&pidfile_path)
        .with_context(|| format!("writing the E-stop pidfile {}", pidfile_path.display()))?;
    // The operators' E-stop input: its own thread (at this thread's priority, set above) reads
    // the socket and raises the E-stop signal in this thread, which runs the loop.
    let socket_path = hiprehab_shm::estop::estop_socket(&iox_config);
    let socket = estop_input::EstopSocket::bind(&socket_path)
        .with_context(|| format!("creating the E-stop socket {}", socket_path.display()))?;
    let socket_counters = Arc::new(estop_input::SocketCounters::default());
    let socket_thread = estop_input::spawn_socket_thread(
        socket,
        estop_input::this_thread_tid(),
        Arc::clone(&socket_counters),
        Arc::clone(&shutdown),
    )
    .context("starting the E-stop socket's thread")?;

    let start_ns = now_ns();
    let mut engine = MotorIo::new(backend_impl, engine_cfg, start_ns);
    let prefix = std::env::var(ENV_PREFIX)
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| hiprehab_shm::DEFAULT_PREFIX.into());
    println!(
        "hiprehab-motor-io: backend {} ({}), legs {} ({} motors), command timeout {} ms, {}; iceoryx2 prefix {:?}{}",
        engine.backend().name(),
        backend::name(engine.backend().backend_id()),
        legs_text(engine_cfg.leg_mask),
        hiprehab_shm::motor_count_for_mask(engine_cfg.leg_mask),
        args.command_timeout_ms,
        rt.summary(),
        prefix,
        if cleaned > 0 { format!(", {cleaned} dead node(s) cleaned") } else { String::new() },
    );

    let mut io = IoCounters::default();
    let started = Instant::now();
    let fb = *engine.startup(now_ns());
    ports.publish_gated(engine.backend(), &fb, &mut io);
    // From here until the loop ends, this thread's heap comes from the TLSF pool: the
    // steady-state cycle makes no system allocation.
    RtAllocator::enter_rt();
    let pool_serves_loop = RtAllocator::serves_this_thread();
    let system_before = RtAllocator::thread_system_allocs();
    let pool_before = RtAllocator::stats().pool_allocs;

    let mut fatal = None;
    let mut grid = sample_grid(config, now_ns());
    estop_input::unblock_in_this_thread();
    while !shutdown.load(Ordering::SeqCst) {
        let now_ns = hiprehab_rt::now_ns();
        let budget_ns = engine
            .wait_budget_ns(now_ns)
            .min(MAX_WAIT_NS)
            .min(grid.next_ns().saturating_sub(now_ns));
        if let Err(e) = wait_for_command_event(&ports.command_event, budget_ns) {
            fatal = Some(e);
            break;
        }
        // Commands are forwarded at once; a command and a due sample in the same wake-up: the
        // command first, so the sample shows it applied.
        let now_ns = hiprehab_rt::now_ns();
        // The E-stop input first: nothing after it in this wake-up can move a motor.
        if estop_input::take_trip() {
            let fb = *engine.trip_estop(now_ns);
            ports.publish_gated(engine.backend(), &fb, &mut io);
        }
        if estop_input::take_release() {
            engine.request_estop_release(now_ns);
        }
        let drained = ports.drain_commands(gate.authorised(), &mut io);
        let now_ns = hiprehab_rt::now_ns();
        if let Some(cmd) = drained.foreign {
            engine.on_foreign_command(&cmd, drained.foreign_received, now_ns);
        }
        if let Some(cmd) = drained.newest {
            engine.on_command(&cmd, drained.received, now_ns);
        }
        if now_ns >= grid.next_ns() {
            let wake = grid.account(now_ns);
            io.missed_slots += wake.missed;
            if engine.sample_due() {
                io.samples += 1;
                let fb = *engine.sample(now_ns);
                ports.publish_gated(engine.backend(), &fb, &mut io);
            }
        }
        if let Some(fb) = engine.poll(hiprehab_rt::now_ns()).copied() {
            ports.publish_gated(engine.backend(), &fb, &mut io);
        }
    }

    let system_after = RtAllocator::thread_system_allocs();
    let loop_pool_allocations = RtAllocator::stats().pool_allocs - pool_before;
    RtAllocator::leave_rt();
    let loop_allocations = pool_serves_loop.then(|| system_after - system_before);
    // Motors off and a last feedback before the ports go.
    let fb = *engine.shutdown(now_ns());
    ports.publish_gated(engine.backend(), &fb, &mut io);
    let runtime = started.elapsed();
    estop_input::block_in_this_thread();
    drop(pidfile);
    shutdown.store(true, Ordering::SeqCst);
    let _ = source_thread.join();
    let _ = socket_thread.join();
    drop(ports);

    if let Some(e) = fatal {
        return Err(e);
    }
    Ok(Summary {
        backend: engine.backend().name(),
        runtime,
        stats: *engine.stats(),
        feedback_published: io.published,
        publish_errors: io.publish_errors,
        notify_errors: io.notify_errors,
        receive_errors: io.receive_errors,
        loop_allocations,
        loop_pool_allocations,
        unpublished_reads: io.unpublished,
        grid_samples: io.samples,
        missed_sample_slots: io.missed_slots,
        backend_summary: engine.backend().summary(),
        estop_socket: socket_counters.snapshot(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sample_grid_leads_the_daemons_grid_by_the_configured_lead() {
        let mut config = Config::default();
        config.motor_io.sample_lead_us = 400;
        let period_ns = 1_000_000;
        for now_ns in [0, 999_999, 1_000_000, 123_456_789_012] {
            let mut grid = sample_grid(&config, now_ns);
            let daemon = Grid::aligned(period_ns, 0, now_ns);
            assert!(grid.next_ns() > now_ns && grid.next_ns() - now_ns <= period_ns);
            // Every sample slot is 400 µs before a slot of the daemon's grid.
            for _ in 0..3 {
                let t = grid.account(grid.next_ns()).scheduled_ns;
                assert_eq!((t + 400_000) % period_ns, daemon.t0_ns() % period_ns);
            }
        }
        // 250 Hz with a 1.5 ms lead: 2.5 ms after each multiple of 4 ms.
        config.robot.period_s = 0.004;
        config.motor_io.sample_lead_us = 1500;
        let grid = sample_grid(&config, 10_000_000);
        assert_eq!(grid.next_ns(), 10_500_000);
        assert_eq!(grid.period_ns(), 4_000_000);
    }
}
