//! The process: configuration, the link (pty, serial port or CAN sockets), the real-time loop,
//! signals and the exit summary.
//!
//! The loop `ppoll`s the link's descriptors with a timeout up to the next 1 ms tick (or the next
//! delayed frame). A received command is answered at once (after stepping the plant to its
//! arrival); at every tick the plant is stepped (0 V or the last command, the drive-side guarding
//! applies) and the CAN drives send their heartbeats. SIGINT/SIGTERM end the loop within a tick.

use std::collections::VecDeque;
use std::os::fd::{AsFd, AsRawFd, OwnedFd, RawFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context};
use hiprehab_bus::can::{CanFrame, NodeId};
use hiprehab_core::config::Config;

use crate::can_drives::{CanDriveStats, CanDrives};
use crate::cia402::{Cia402Drives, Cia402Faults};
use crate::cli::Args;
use crate::cli::CanProfile;
use crate::gravity::LegGravity;
use crate::inject::{Injector, LinkFaults};
use crate::rig::{Guarding, MotorFaults, Rig};
use crate::serial_mcu::SerialMcu;

/// Tick of the plant stepping, ns (1 kHz).
pub const TICK_NS: u64 = 1_000_000;

/// `CLOCK_MONOTONIC`, ns (the one clock of every hiprehab process).
pub use hiprehab_rt::now_ns;

/// What one run did.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    /// Seconds the loop ran.
    pub runtime_s: f64,
    /// Frames received and accepted.
    pub frames_rx: u64,
    /// Frames sent.
    pub frames_tx: u64,
    /// Frames received and rejected.
    pub frames_bad: u64,
    /// Commands not applied because they were not newer than the last applied one (duplicated,
    /// delayed, replayed) or not addressed to the leg's command id (CAN drives, per drive; the
    /// serial MCU: frames, commands and sample requests, neither applied nor answered).
    pub replayed_commands: Option<u64>,
    /// Frames the port / socket refused (full buffer: the peer is not reading).
    pub tx_overflow: u64,
    /// Injected: dropped, corrupted, silenced frames.
    pub injected: crate::inject::InjectStats,
    /// Injected motor faults that fired.
    pub faults_injected: u64,
    /// Drive-side command timeouts.
    pub command_timeouts: u64,
    /// Plant steps clamped (the emulator was descheduled > 10 ms).
    pub clamped_steps: u64,
    /// The hottest winding of each motor, °C (rig order; `crate::rig` documents the model).
    pub winding_max_c: Vec<f64>,
    /// Windings that passed the insulation limit.
    pub overtemperature_trips: u64,
}

impl core::fmt::Display for Summary {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "hiprehab-emulator: stopped after {:.1} s: frames rx {} / tx {} / bad {}{}, {} tx overflow; \
             injected: {} dropped, {} corrupted, {} silenced, {} motor faults; {} drive command timeouts, \
             {} clamped plant steps",
            self.runtime_s,
            self.frames_rx,
            self.frames_tx,
            self.frames_bad,
            match self.replayed_commands {
                Some(n) => format!(" ({n} replayed or misaddressed commands not applied)"),
                None => String::new(),
            },
            self.tx_overflow,
            self.injected.dropped,
            self.injected.corrupted,
            self.injected.silenced,
            self.faults_injected,
            self.command_timeouts,
            self.clamped_steps,
        )?;
        let hottest: Vec<String> = self
            .winding_max_c
            .iter()
            .enumerate()
            .map(|(i, t)| format!("motor {} {t:.1} °C", i + 1))
            .collect();
        write!(
            f,
            "; hottest winding: {} (insulation limit {} °C, {} over-temperature trips)",
            hottest.join(", "),
            crate::rig::INSULATION_LIMIT_C,
            self.overtemperature_trips
        )
    }
}

/// `ppoll` on `fds` for at most `timeout_ns`; returns which are readable (or failed: the read
/// then reports why).
fn wait_readable(fds: &[RawFd], timeout_ns: u64, readable: &mut [bool]) -> std::io::Result<()> {
    let mut pfds: Vec<libc::pollfd> = fds.iter().map(|&fd| hiprehab_rt::poll_in(fd)).collect();
    hiprehab_rt::ppoll_ns(&mut pfds, timeout_ns)?;
    for (r, p) in readable.iter_mut().zip(&pfds) {
        *r = p.revents & (libc::POLLIN | libc::POLLERR | libc::POLLHUP) != 0;
    }
    Ok(())
}

/// Sets `O_NONBLOCK` on `fd`.
pub fn set_nonblocking(fd: RawFd) -> std::io::Result<()> {
    // SAFETY: fcntl on a descriptor we own.
    unsafe {
        let flags = libc::fcntl(fd, libc::F_GETFL);
        if flags < 0 || libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK) < 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// A serial endpoint: the pty master (with the slave kept open so the master never sees a
/// hang-up while motor-io restarts), or a real port.
pub enum SerialEndpoint {
    /// Pseudo-terminal pair.
    Pty {
        /// The emulator's end.
        master: OwnedFd,
        /// Held open; motor-io opens the slave by path.
        _slave: OwnedFd,
        /// Slave path.
        path: PathBuf,
    },
    /// A serial port opened by path.
    Port(serialport::TTYPort),
}

impl SerialEndpoint {
    /// Descriptor to poll, read and write.
    pub fn fd(&self) -> RawFd {
        match self {
            Self::Pty { master, .. } => master.as_raw_fd(),
            Self::Port(p) => p.as_raw_fd(),
        }
    }

    /// Human description.
    pub fn describe(&self) -> String {
        match self {
            Self::Pty { path, .. } => format!("pty {}", path.display()),
            Self::Port(p) => format!(
                "serial {}",
                serialport::SerialPort::name(p).unwrap_or_default()
            ),
        }
    }
}

/// Create a pty pair in raw mode; the master is non-blocking.
pub fn open_pty() -> anyhow::Result<SerialEndpoint> {
    let (master, slave, path) = open_pty_parts()?;
    Ok(SerialEndpoint::Pty {
        master,
        _slave: slave,
        path,
    })
}

/// [`open_pty`] as plain parts, for a test that plays one side: the master (non-blocking), the
/// slave (keep it open while the other side uses the path) and the slave's path.
pub fn open_pty_parts() -> anyhow::Result<(OwnedFd, OwnedFd, PathBuf)> {
    use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};
    let pty = nix::pty::openpty(None, None).context("openpty")?;
    let mut t = tcgetattr(pty.slave.as_fd()).context("tcgetattr on the pty slave")?;
    cfmakeraw(&mut t);
    tcsetattr(pty.slave.as_fd(), SetArg::TCSANOW, &t).context("raw mode on the pty slave")?;
    let path = nix::unistd::ttyname(pty.slave.as_fd()).context("name of the pty slave")?;
    set_nonblocking(pty.master.as_raw_fd()).context("non-blocking pty master")?;
    Ok((pty.master, pty.slave, path))
}

/// Open a serial port 8N1 raw at `baud`, non-blocking.
pub fn open_serial(path: &Path, baud: u32) -> anyhow::Result<SerialEndpoint> {
    let port = serialport::new(path.to_string_lossy(), baud)
        .data_bits(serialport::DataBits::Eight)
        .parity(serialport::Parity::None)
        .stop_bits(serialport::StopBits::One)
        .flow_control(serialport::FlowControl::None)
        .open_native()
        .with_context(|| format!("opening serial port {} at {baud} baud", path.display()))?;
    set_nonblocking(port.as_raw_fd()).context("non-blocking serial port")?;
    Ok(SerialEndpoint::Port(port))
}

fn write_link_file(file: &Path, target: &Path) -> anyhow::Result<()> {
    let tmp = file.with_extension("tmp");
    std::fs::write(&tmp, format!("{}\n", target.display()))
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, file).with_context(|| format!("renaming to {}", file.display()))?;
    Ok(())
}

/// Writes `bytes` without blocking; `false` if the peer's buffer is full (nothing or part
/// written: a partial frame is resynchronised by the receiver at the next delimiter).
fn write_nonblocking(fd: RawFd, bytes: &[u8]) -> bool {
    // SAFETY: valid buffer.
    let n = unsafe { libc::write(fd, bytes.as_ptr().cast(), bytes.len()) };
    n == bytes.len() as isize
}

/// The CAN ids the drives of `nodes` receive (their socket's filters): NMT, SYNC and every
/// node's RPDO1 id (the leg's command comes at its first node's; a frame at another's is counted
/// as misaddressed).
pub fn drive_filter_ids(nodes: &[NodeId]) -> Vec<u16> {
    let mut ids = vec![hiprehab_bus::can::COB_NMT, hiprehab_bus::can::COB_SYNC];
    ids.extend(
        nodes
            .iter()
            .map(|n| hiprehab_bus::can::COB_RPDO1 + u16::from(n.get())),
    );
    ids
}

/// Opens a raw CAN socket on `iface` with the drive-side filters of `nodes` (NMT, SYNC and their
/// RPDO1 ids: the leg's command at its first node's, the others' counted as misaddressed),
/// non-blocking. Fails clearly without kernel CAN support or without the interface.
pub fn open_can(iface: &str, nodes: &[NodeId]) -> anyhow::Result<socketcan::CanSocket> {
    let filters: Vec<(u16, u16)> = drive_filter_ids(nodes)
        .into_iter()
        .map(|id| (id, 0x7FF))
        .collect();
    open_can_filtered(iface, &filters)
}

/// The drives of one bus, in either profile.
#[derive(Debug)]
pub enum BusDrives {
    /// The project's protocol (docs/PROTOCOL.md §2).
    Mcu(CanDrives),
    /// CiA 402 (docs/PROTOCOL.md §9).
    Cia402(Cia402Drives),
}

impl BusDrives {
    /// One received frame.
    pub fn on_frame(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        f: &CanFrame,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        match self {
            Self::Mcu(d) => d.on_frame(rig, inj, f, now_ns, out),
            Self::Cia402(d) => d.on_frame(rig, inj, f, now_ns, out),
        }
    }
    /// Periodic work.
    pub fn tick(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        match self {
            Self::Mcu(d) => d.tick(rig, inj, now_ns, out),
            Self::Cia402(d) => d.tick(rig, inj, now_ns, out),
        }
    }
    /// Arms the held timed faults (CiA 402, `--arm-on-sigusr1`); nothing for the MCU profile.
    pub fn arm_faults(&mut self, now_ns: u64) {
        if let Self::Cia402(d) = self {
            d.arm_faults(now_ns);
        }
    }
    /// Frame counters.
    pub fn stats(&self) -> CanDriveStats {
        match self {
            Self::Mcu(d) => d.stats(),
            Self::Cia402(d) => d.stats(),
        }
    }
}

/// [`open_can`] with explicit `(id, mask)` receive filters.
pub fn open_can_filtered(
    iface: &str,
    filters: &[(u16, u16)],
) -> anyhow::Result<socketcan::CanSocket> {
    use socketcan::{CanFilter, Socket, SocketOptions};
    probe_kernel_can()?;
    let sock = socketcan::CanSocket::open(iface).map_err(|e| {
        anyhow!(
            "opening CAN interface {iface:?}: {e} (does it exist and is it up? e.g. `ip link add dev {iface} type vcan && ip link set up {iface}`)"
        )
    })?;
    let filters: Vec<CanFilter> = filters
        .iter()
        .map(|&(id, mask)| CanFilter::new(u32::from(id), u32::from(mask)))
        .collect();
    sock.set_filters(&filters).context("CAN receive filters")?;
    sock.set_nonblocking(true)
        .context("non-blocking CAN socket")?;
    // Kernel arrival time of every frame (SO_TIMESTAMPNS): a drive handles a frame when it
    // arrives, so the emulator judges guarding and samples the plant at that time, not at the
    // time this process got round to reading it (it may be descheduled, e.g. under TCG).
    sock.set_recv_timestamp(true)
        .context("SO_TIMESTAMPNS on the CAN socket")?;
    // Room for ~1 s of commands at 1 kHz, so a descheduled emulator reads late but loses nothing
    // (a lost frame would look like a silent master to the guarding).
    set_rcvbuf(sock.as_raw_fd(), CAN_RCVBUF_BYTES);
    Ok(sock)
}

/// Receive buffer asked for on every CAN socket, bytes (a classic frame's socket buffer costs
/// ~1 KiB of it).
pub const CAN_RCVBUF_BYTES: libc::c_int = 8 << 20;

/// `SO_RCVBUFFORCE` (root: beyond `net.core.rmem_max`), else `SO_RCVBUF` (capped by the
/// kernel); a refusal keeps the default and says so.
fn set_rcvbuf(fd: RawFd, bytes: libc::c_int) {
    let set = |opt| {
        // SAFETY: setsockopt with a valid int option value.
        unsafe {
            libc::setsockopt(
                fd,
                libc::SOL_SOCKET,
                opt,
                (&bytes as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            )
        }
    };
    if set(libc::SO_RCVBUFFORCE) != 0 && set(libc::SO_RCVBUF) != 0 {
        eprintln!(
            "hiprehab-emulator: warning: cannot enlarge the CAN receive buffer: {}",
            std::io::Error::last_os_error()
        );
    }
}

/// `CLOCK_MONOTONIC` time of a frame that arrived at wall-clock time `arrived`, given a pair of
/// readings of both clocks taken together (`wall_now`, `mono_now_ns`). Never later than
/// `mono_now_ns`; a wall clock stepped backwards gives `mono_now_ns`.
pub fn arrival_mono_ns(
    arrived: std::time::SystemTime,
    wall_now: std::time::SystemTime,
    mono_now_ns: u64,
) -> u64 {
    let age = wall_now.duration_since(arrived).unwrap_or_default();
    mono_now_ns.saturating_sub(u64::try_from(age.as_nanos()).unwrap_or(u64::MAX))
}

/// A received socketcan frame as a protocol frame: `None` for extended, remote and error frames.
pub fn from_socketcan(frame: &socketcan::CanFrame) -> Option<CanFrame> {
    use socketcan::{EmbeddedFrame, Id};
    let socketcan::CanFrame::Data(d) = frame else {
        return None;
    };
    let Id::Standard(id) = d.id() else {
        return None;
    };
    let payload = d.data();
    let mut data = [0u8; 8];
    let len = payload.len().min(8);
    data[..len].copy_from_slice(&payload[..len]);
    Some(CanFrame {
        id: id.as_raw(),
        len: len as u8,
        data,
    })
}

/// `Err` with the reason when this kernel cannot open a raw CAN socket at all.
pub fn probe_kernel_can() -> anyhow::Result<()> {
    hiprehab_rt::kernel::probe_can_raw().map_err(|e| anyhow!(e))
}

fn send_can(sock: &socketcan::CanSocket, f: &CanFrame) -> std::io::Result<()> {
    use socketcan::{EmbeddedFrame, Socket, StandardId};
    let id = StandardId::new(f.id).ok_or_else(|| std::io::Error::other("CAN id beyond 11 bits"))?;
    let frame = socketcan::CanDataFrame::new(id, f.payload())
        .ok_or_else(|| std::io::Error::other("CAN payload beyond 8 bytes"))?;
    sock.write_frame(&frame)
}

/// Sends `f`, counting a refused send (ENOBUFS: the queue is full, nobody acknowledges).
fn send(sock: &socketcan::CanSocket, f: &CanFrame, tx_overflow: &mut u64) {
    if send_can(sock, f).is_err() {
        *tx_overflow += 1;
    }
}

/// Runs the emulator until SIGINT/SIGTERM (or `--duration-s`).
pub fn run(args: &Args) -> anyhow::Result<Summary> {
    let (config, _) = Config::find_and_load(args.config.as_deref()).map_err(|e| anyhow!(e))?;
    if args.pty_link.is_some() && !args.pty {
        bail!("--pty-link needs --pty");
    }
    let shutdown = Arc::new(AtomicBool::new(false));
    {
        let flag = Arc::clone(&shutdown);
        ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
            .context("installing the signal handler")?;
    }
    let gravity = args.gravity.then_some(LegGravity {
        mass_kg: args.leg_mass_kg,
        com_m: args.leg_com_m,
        support: args.leg_support,
    });
    let motors = config.robot.legs.len() * 3;
    let stuck_encoder = match args.stuck_encoder {
        Some(s) if s.motor > motors => bail!(
            "--stuck-encoder {}: the config has {motors} motors",
            s.motor
        ),
        Some(s) => Some((s.motor - 1, s.after_s)),
        None => None,
    };
    if args.overcurrent_motor as usize > motors {
        bail!(
            "--overcurrent-motor {}: the config has {motors} motors",
            args.overcurrent_motor
        );
    }
    let end_stop = match args.end_stop {
        Some(s) if s.motor > motors => {
            bail!("--end-stop {}: the config has {motors} motors", s.motor)
        }
        Some(s) => Some((s.motor - 1, s.angle_deg.to_radians())),
        None => None,
    };
    let motor_faults = MotorFaults {
        stuck_encoder,
        overcurrent: args
            .overcurrent_after
            .map(|s| (args.overcurrent_motor as usize - 1, s)),
        end_stop,
    };
    let link_faults = LinkFaults {
        drop_rate: args.drop_rate,
        corrupt_rate: args.corrupt_rate,
        delay_us: args.delay_us,
        silent_after_s: args.silent_after,
        seed: args.seed,
    };
    let legs_text: Vec<String> = config
        .robot
        .legs
        .iter()
        .map(|l| format!("{l:?}").to_lowercase())
        .collect();
    let gravity_text = match gravity {
        Some(g) => format!(
            "gravity {} kg, COM {} m, {:.0} % supported",
            g.mass_kg,
            g.com_m,
            g.support * 100.0
        ),
        None => "no gravity".into(),
    };
    let faults_text = describe_faults(&link_faults, &motor_faults);
    // `--cpu` / `--priority`, each step only when asked for; a failure is a warning naming the
    // missing right (the emulator is a test tool and runs without it).
    let _ = hiprehab_rt::apply_realtime("hiprehab-emulator", args.cpu, args.priority, false);
    let start_ns = now_ns();
    let is_can = !args.can.is_empty();
    let guarding = if is_can && args.profile == CanProfile::Mcu {
        Guarding::Latched
    } else {
        Guarding::UntilNextCommand
    };
    let mut rig = Rig::from_config(&config, gravity, guarding, motor_faults, start_ns)
        .map_err(|e| anyhow!("config: {e}"))?;
    let mut inj = Injector::new(link_faults, start_ns);
    let deadline_ns = args.duration_s.map(|d| start_ns + (d * 1e9) as u64);
    if is_can {
        if args.can.len() != config.robot.legs.len() {
            bail!(
                "{} --can interface(s) for {} configured leg(s): one bus per leg (config order)",
                args.can.len(),
                config.robot.legs.len()
            );
        }
        let emcy = match args.emcy {
            Some(e) if e.motor > motors => {
                bail!("--emcy {}: the config has {motors} motors", e.motor)
            }
            Some(e) => Some((e.motor - 1, e.after_s)),
            None => None,
        };
        let cia402_faults = Cia402Faults {
            sdo_abort_index: args.sdo_abort_index,
            boot_delay_ms: args.boot_delay_ms,
            miss_sync_every: args.miss_sync_every,
            miss_sync_after_s: args.miss_sync_after,
            emcy,
            heartbeat_stop_after_s: args.heartbeat_stop_after,
            bus_off_after_s: args.bus_off_after,
        };
        if args.profile == CanProfile::Mcu
            && (cia402_faults != Cia402Faults::default() || args.arm_on_sigusr1)
        {
            bail!("--sdo-abort-index, --boot-delay-ms, --miss-sync-every, --miss-sync-after, --emcy, --heartbeat-stop-after, --bus-off-after and --arm-on-sigusr1 need --profile cia402");
        }
        let mut buses = Vec::new();
        for (leg_i, iface) in args.can.iter().enumerate() {
            let ids: Vec<NodeId> = config.motor_io.node_ids[leg_i]
                .iter()
                .map(|&i| NodeId::new(i).ok_or_else(|| anyhow!("node id {i}")))
                .collect::<anyhow::Result<_>>()?;
            let drives = match args.profile {
                CanProfile::Mcu => BusDrives::Mcu(CanDrives::new(&ids, leg_i * 3, start_ns)),
                CanProfile::Cia402 => {
                    let mut d = Cia402Drives::new(&ids, leg_i * 3, &rig, cia402_faults, start_ns);
                    if args.arm_on_sigusr1 {
                        d.hold_faults();
                    }
                    BusDrives::Cia402(d)
                }
            };
            let sock = match args.profile {
                CanProfile::Mcu => open_can(iface, &ids)?,
                CanProfile::Cia402 => {
                    open_can_filtered(iface, &crate::cia402::drive_filters(&ids))?
                }
            };
            buses.push((iface.clone(), sock, drives));
        }
        println!(
            "hiprehab-emulator: CAN {} ({:?} profile, {} motors, legs {}), {}, faults: {}",
            args.can.join(", "),
            args.profile,
            motors,
            legs_text.join("+"),
            gravity_text,
            faults_text
        );
        if args.arm_on_sigusr1 {
            install_arm_signal()?;
        }
        run_can(
            &mut rig,
            &mut inj,
            &mut buses,
            &shutdown,
            deadline_ns,
            start_ns,
        )
    } else {
        let ep = if args.pty {
            open_pty()?
        } else {
            let path = args
                .serial
                .as_ref()
                .ok_or_else(|| anyhow!("--serial PATH, --pty or --can IFACE"))?;
            open_serial(path, args.baud.unwrap_or(config.motor_io.serial_baud))?
        };
        if let (SerialEndpoint::Pty { path, .. }, Some(link)) = (&ep, &args.pty_link) {
            write_link_file(link, path)?;
        }
        println!(
            "hiprehab-emulator: {} ({} motors, legs {}), {}, faults: {}",
            ep.describe(),
            motors,
            legs_text.join("+"),
            gravity_text,
            faults_text
        );
        serve_serial(
            &mut rig,
            &mut inj,
            ep.fd(),
            &shutdown,
            deadline_ns,
            start_ns,
        )
    }
}

fn describe_faults(l: &LinkFaults, m: &MotorFaults) -> String {
    let mut parts = Vec::new();
    if l.drop_rate > 0.0 {
        parts.push(format!("drop {}", l.drop_rate));
    }
    if l.corrupt_rate > 0.0 {
        parts.push(format!("corrupt {}", l.corrupt_rate));
    }
    if l.delay_us > 0 {
        parts.push(format!("delay {} µs", l.delay_us));
    }
    if let Some(s) = l.silent_after_s {
        parts.push(format!("silent after {s} s"));
    }
    if let Some((i, s)) = m.stuck_encoder {
        parts.push(format!("encoder {} stuck after {s} s", i + 1));
    }
    if let Some((i, s)) = m.overcurrent {
        parts.push(format!("over-current on motor {} after {s} s", i + 1));
    }
    if parts.is_empty() {
        "none".into()
    } else {
        format!("{} (seed {})", parts.join(", "), l.seed)
    }
}

/// The serial MCU loop on the non-blocking descriptor `fd` (a pty master or a port) until
/// `shutdown` is set or `deadline_ns` passes; the rig and injector started at `start_ns`.
pub fn serve_serial(
    rig: &mut Rig,
    inj: &mut Injector,
    fd: RawFd,
    shutdown: &AtomicBool,
    deadline_ns: Option<u64>,
    start_ns: u64,
) -> anyhow::Result<Summary> {
    let mut mcu = SerialMcu::new();
    let delay_ns = inj.config().delay_us * 1000;
    let mut delayed: VecDeque<(u64, Vec<u8>)> = VecDeque::new();
    let mut out = Vec::with_capacity(256);
    let mut buf = [0u8; 4096];
    let mut readable = [false];
    let mut next_tick = start_ns + TICK_NS;
    let mut tx_overflow = 0u64;
    // A sender that opens its port first sends one delimiter (PROTOCOL.md §3.1).
    write_nonblocking(fd, &[0]);
    while !shutdown.load(Ordering::SeqCst) {
        let now = now_ns();
        if deadline_ns.is_some_and(|d| now >= d) {
            break;
        }
        let mut wake = next_tick;
        if let Some((due, _)) = delayed.front() {
            wake = wake.min(*due);
        }
        wait_readable(&[fd], wake.saturating_sub(now), &mut readable).context("ppoll")?;
        let now = now_ns();
        if readable[0] {
            loop {
                // SAFETY: valid buffer; non-blocking descriptor.
                let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
                if n <= 0 {
                    // EAGAIN: drained; EIO on a pty master: no slave open (cannot happen while
                    // we hold it), treated as nothing to read.
                    break;
                }
                out.clear();
                mcu.on_bytes(rig, inj, &buf[..n as usize], now, &mut out);
                if !out.is_empty() {
                    if delay_ns == 0 {
                        if !write_nonblocking(fd, &out) {
                            tx_overflow += 1;
                        }
                    } else {
                        delayed.push_back((now + delay_ns, out.clone()));
                    }
                }
            }
        }
        while delayed.front().is_some_and(|(due, _)| *due <= now) {
            if let Some((_, bytes)) = delayed.pop_front() {
                if !write_nonblocking(fd, &bytes) {
                    tx_overflow += 1;
                }
            }
        }
        if now >= next_tick {
            rig.step_to(now);
            // The link is drained: judge the drives' guarding now (see crate::rig).
            rig.guard(now);
            // Drain events (serial has no EMCY; the status bits carry them).
            rig.take_events().for_each(drop);
            next_tick = if now - next_tick > TICK_NS {
                now + TICK_NS
            } else {
                next_tick + TICK_NS
            };
        }
    }
    let s = mcu.stats();
    let r = rig.stats();
    Ok(Summary {
        runtime_s: (now_ns() - start_ns) as f64 * 1e-9,
        frames_rx: s.frames_rx,
        frames_tx: s.frames_tx,
        frames_bad: s.frames_bad,
        replayed_commands: Some(s.replayed_frames),
        tx_overflow,
        injected: inj.stats(),
        faults_injected: r.faults_injected,
        command_timeouts: r.command_timeouts,
        clamped_steps: r.clamped_steps,
        winding_max_c: rig.winding_max_c(),
        overtemperature_trips: r.overtemperature_trips,
    })
}

/// Set by SIGUSR1 (`--arm-on-sigusr1`).
static ARM_REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigusr1(_: libc::c_int) {
    ARM_REQUESTED.store(true, Ordering::SeqCst);
}

/// SIGUSR1 arms the held CiA 402 faults (the handler only stores a flag; the loop acts on it).
fn install_arm_signal() -> anyhow::Result<()> {
    let handler: extern "C" fn(libc::c_int) = on_sigusr1;
    // SAFETY: the handler is async-signal-safe (one atomic store); no SA_RESTART needed, the
    // loop's ppoll treats EINTR as a timeout.
    let old = unsafe { libc::signal(libc::SIGUSR1, handler as libc::sighandler_t) };
    if old == libc::SIG_ERR {
        bail!(
            "installing the SIGUSR1 handler: {}",
            std::io::Error::last_os_error()
        );
    }
    Ok(())
}

fn run_can(
    rig: &mut Rig,
    inj: &mut Injector,
    buses: &mut [(String, socketcan::CanSocket, BusDrives)],
    shutdown: &AtomicBool,
    deadline_ns: Option<u64>,
    start_ns: u64,
) -> anyhow::Result<Summary> {
    let fds: Vec<RawFd> = buses.iter().map(|(_, s, _)| s.as_raw_fd()).collect();
    let delay_ns = inj.config().delay_us * 1000;
    let mut delayed: VecDeque<(u64, usize, CanFrame)> = VecDeque::new();
    let mut readable = vec![false; fds.len()];
    let mut out = Vec::with_capacity(16);
    let mut next_tick = start_ns;
    let mut tx_overflow = 0u64;
    let mut armed = false;
    while !shutdown.load(Ordering::SeqCst) {
        let now = now_ns();
        if deadline_ns.is_some_and(|d| now >= d) {
            break;
        }
        if !armed && ARM_REQUESTED.load(Ordering::SeqCst) {
            armed = true;
            for (_, _, d) in buses.iter_mut() {
                d.arm_faults(now);
            }
            println!(
                "hiprehab-emulator: faults armed (SIGUSR1) {:.3} s after start",
                (now - start_ns) as f64 * 1e-9
            );
        }
        let mut wake = next_tick;
        if let Some((due, _, _)) = delayed.front() {
            wake = wake.min(*due);
        }
        wait_readable(&fds, wake.saturating_sub(now), &mut readable).context("ppoll")?;
        let now = now_ns();
        let wall_now = std::time::SystemTime::now();
        for b in 0..buses.len() {
            if !readable[b] {
                continue;
            }
            // Until EAGAIN: drained. Each frame is handled at its kernel arrival time.
            while let Ok((frame, ts)) = socketcan::Socket::read_frame_with_timestamps(&buses[b].1) {
                let Some(frame) = from_socketcan(&frame) else {
                    continue;
                };
                let at = ts.socket.map_or(now, |t| arrival_mono_ns(t, wall_now, now));
                out.clear();
                let (_, sock, drives) = &mut buses[b];
                drives.on_frame(rig, inj, &frame, at, &mut out);
                for f in &out {
                    if delay_ns == 0 {
                        send(sock, f, &mut tx_overflow);
                    } else {
                        delayed.push_back((now + delay_ns, b, *f));
                    }
                }
            }
        }
        while delayed.front().is_some_and(|(due, _, _)| *due <= now) {
            if let Some((_, b, f)) = delayed.pop_front() {
                send(&buses[b].1, &f, &mut tx_overflow);
            }
        }
        if now >= next_tick {
            rig.step_to(now);
            // The link is drained: judge the drives' guarding now (see crate::rig).
            rig.guard(now);
            for (b, (_, sock, drives)) in buses.iter_mut().enumerate() {
                out.clear();
                drives.tick(rig, inj, now, &mut out);
                for f in &out {
                    if delay_ns == 0 {
                        send(sock, f, &mut tx_overflow);
                    } else {
                        delayed.push_back((now + delay_ns, b, *f));
                    }
                }
            }
            next_tick = if now - next_tick > TICK_NS {
                now + TICK_NS
            } else {
                next_tick + TICK_NS
            };
        }
    }
    let mut s = Summary {
        runtime_s: (now_ns() - start_ns) as f64 * 1e-9,
        tx_overflow,
        injected: inj.stats(),
        ..Summary::default()
    };
    for (_, _, d) in buses.iter() {
        let st = d.stats();
        s.frames_rx += st.frames_rx;
        s.frames_tx += st.frames_tx;
        s.frames_bad += st.frames_bad;
        *s.replayed_commands.get_or_insert(0) += st.replayed_commands + st.misaddressed_commands;
    }
    let r = rig.stats();
    s.faults_injected = r.faults_injected;
    s.command_timeouts = r.command_timeouts;
    s.clamped_steps = r.clamped_steps;
    s.winding_max_c = rig.winding_max_c();
    s.overtemperature_trips = r.overtemperature_trips;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, SystemTime};

    #[test]
    fn arrival_time_maps_the_wall_clock_age_onto_the_monotonic_clock() {
        let wall = SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000);
        let mono = 5_000_000_000;
        assert_eq!(
            arrival_mono_ns(wall - Duration::from_millis(250), wall, mono),
            4_750_000_000
        );
        assert_eq!(arrival_mono_ns(wall, wall, mono), mono);
        // Never in the future (wall clock stepped back), never below zero.
        assert_eq!(
            arrival_mono_ns(wall + Duration::from_secs(3), wall, mono),
            mono
        );
        assert_eq!(arrival_mono_ns(SystemTime::UNIX_EPOCH, wall, mono), 0);
    }

    #[test]
    fn only_standard_data_frames_become_protocol_frames() {
        use socketcan::{EmbeddedFrame, ExtendedId, StandardId};
        let d =
            socketcan::CanDataFrame::new(StandardId::new(0x201).unwrap(), &[1, 2, 3, 4]).unwrap();
        let f = from_socketcan(&socketcan::CanFrame::Data(d)).unwrap();
        assert_eq!((f.id, f.len, &f.data[..4]), (0x201, 4, &[1u8, 2, 3, 4][..]));
        let e = socketcan::CanDataFrame::new(ExtendedId::new(0x201).unwrap(), &[1]).unwrap();
        assert!(from_socketcan(&socketcan::CanFrame::Data(e)).is_none());
        let r = socketcan::CanRemoteFrame::new_remote(StandardId::new(0x201).unwrap(), 0).unwrap();
        assert!(from_socketcan(&socketcan::CanFrame::Remote(r)).is_none());
    }
}
