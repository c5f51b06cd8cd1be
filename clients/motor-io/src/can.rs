//! The `can` backend: SocketCAN, one classic CAN bus per leg, the CANopen-style protocol of
//! docs/PROTOCOL.md §2 (one RPDO1 command frame for the leg's three motors, SYNC on motor-io's
//! sample grid answered by every drive's TPDO1, TPDO2 every 100th command, heartbeat, EMCY, NMT).
//!
//! # Start-up ([`CanBackend::open`])
//!
//! 1. Per bus the budget is checked ([`check_can_budget`]: 135 command + 55 SYNC + 3 × (135 +
//!    135/100 + 65 × p/100 ms) bits per cycle ≤ 70 % of the bit rate) and the sample lead
//!    ([`check_can_sample_lead`]: the SYNC's last answer arrives within `motor_io.sample_lead_us`
//!    in the worst case); a bus that does not fit is refused with the numbers.
//! 2. The sockets are opened (a kernel without CAN fails here: "this kernel has no CAN
//!    (modprobe can-raw / vcan?)"; a missing interface names `ip link`), with receive filters
//!    for the bus's node ids (EMCY, TPDO1, TPDO2, heartbeat) and the error frames, non-blocking.
//! 3. The PROTOCOL.md §2.8 sequence: a heartbeat from every node within 1 s, NMT start per node,
//!    heartbeat `0x05` (operational) from every node within 3 heartbeat periods; otherwise the
//!    start is refused, naming the node.
//!
//! # Per cycle
//!
//! * `write`: first drains what arrived (late answers, heartbeats, EMCY, error frames), then one
//!   RPDO1 per bus carrying its three motors, numbered by motor-io (one number per write, the
//!   low byte as sequence; the daemon's cycle it carried kept for the echo). The drives do
//!   not answer it. A full transmit queue (`ENOBUFS` / `EAGAIN`) is counted (`bus.tx_errors`) and
//!   not waited for: the next cycle sends a fresh command. A bus with a drive whose heartbeat is
//!   lost, or that is bus-off, gets mode 0 for every motor (§2.5).
//! * `request_sample` (on motor-io's sample grid, `motor_io.sample_lead_us` before the daemon's
//!   wake-up, docs/PROTOCOL.md §7): drains late answers, then one SYNC per bus. Every drive
//!   samples when the SYNC arrives and answers with TPDO1, echoing the sequence of the last
//!   command it applied.
//! * `read`: `ppoll`s the sockets until every drive answered this SYNC (its TPDO1 echo mapped back
//!   to the newest number sent with that low byte, and so to its cycle; the oldest of the drives' is
//!   [`MotorBackend::answered_cycle`]) or `[motor_io] feedback_timeout_s` after the SYNC. Missing
//!   answers count as `bus.dropped_frames`; what is published when is the feedback gate
//!   of [`crate::link`] (every drive answered → one feedback). The sample time is the SYNC's send
//!   time plus its wire time (47 bits at the bit rate), capped at the first answer's arrival.
//!
//! # Faults reported in the feedback
//!
//! | cause | reported as |
//! |-------|-------------|
//! | drive status bits (TPDO1) | [`crate::link::status_faults`] |
//! | EMCY (latched until EMCY `0x0000` of that drive) | `0x2310` → `OVERCURRENT`, `0x3210` → `OVERVOLTAGE`, `0x3220` → `UNDERVOLTAGE`, `0x4210` → `OVERTEMPERATURE`, `0x7305` → `ENCODER`, `0x8130` → `COMMAND_TIMEOUT`, `0x8110` → counted in `dropped_frames` only, any other → `DRIVER` |
//! | heartbeat older than `motor_io.heartbeat_timeout_ms` ([`CanSettings::heartbeat_timeout_ns`]) | `COMM_TIMEOUT` on that motor, mode 0 for its leg |
//! | `daemon.feedback_timeout_cycles` SYNCs in a row unanswered, and no answer for as many periods | `COMM_TIMEOUT` on that motor ([`BackendError::Timeout`]) |
//! | error frame bus-off | `bus.bus_off_count` +1 (the daemon latches `BusFault`), `COMM_TIMEOUT` on every motor of the bus until the controller reports it restarted |
//! | error frame error-passive (RX or TX) | `COMM_TIMEOUT` on every motor of the bus until error-active again |
//! | error frames controller overflow / protocol / ACK / TX timeout | `dropped_frames` / `rx_errors` / `tx_errors` |
//!
//! # Drive-side guarding
//!
//! A drive that got no command for 5 ms latches `FAULT | COMMAND_TIMEOUT` (EMCY `0x8130`),
//! e.g. while motor-io's watchdog commands only every 10 ms before the daemon runs. That is
//! reported as `COMMAND_TIMEOUT` (not a motor fault for the daemon) and, while motor-io commands
//! that drive's leg with mode 0, recovered automatically (§2.8 fault reset): NMT reset node (at
//! most once per [`RECOVERY_PERIOD_NS`]), then NMT start once it reports pre-operational.
//!
//! The frame-level logic runs over the [`CanPort`] trait, so the tests drive it with a fake
//! port (the emulator's drives behind it) without sockets.

use std::os::fd::{AsRawFd, RawFd};

use hiprehab_bus::budget::{
    check_can_budget, check_can_sample_lead, classic_frame_bits_unstuffed, BusLoad,
    DEFAULT_MAX_LOAD,
};
use hiprehab_bus::can::{
    CanCommand, CanDecoder, CanFrame, CanMessage, EmcyCode, Nmt, NmtCommand, NmtState, NodeId,
    NodeSet, COB_EMCY, COB_HEARTBEAT, COB_TPDO1, COB_TPDO2, HEARTBEAT_PERIOD_MS, SYNC_DLC,
};
use hiprehab_bus::{DriveStatus, WireCommand};
use hiprehab_core::config::Config;
use hiprehab_shm::{
    backend, motor_fault, BusCounters, MotorFaultBits, MotorFeedback, MAX_MOTORS, MOTORS_PER_LEG,
};

use crate::backend::{BackendError, MotorBackend};
use crate::command::{Drive, ValidatedCommand};
use crate::link::{add_wrapping, MotorLink};
use crate::units::DriveUnits;

/// SocketCAN error classes (`linux/can/error.h`, in the CAN id of an error frame).
pub mod err {
    /// TX timeout (by netdevice driver).
    pub const TX_TIMEOUT: u32 = 0x001;
    /// Lost arbitration.
    pub const LOSTARB: u32 = 0x002;
    /// Controller problems (details in data\[1\]).
    pub const CRTL: u32 = 0x004;
    /// Protocol violations.
    pub const PROT: u32 = 0x008;
    /// Transceiver status.
    pub const TRX: u32 = 0x010;
    /// No ACK on transmission.
    pub const ACK: u32 = 0x020;
    /// Bus off.
    pub const BUSOFF: u32 = 0x040;
    /// Bus error.
    pub const BUSERROR: u32 = 0x080;
    /// Controller restarted.
    pub const RESTARTED: u32 = 0x100;
    /// Error counters in data\[6..8\].
    pub const CNT: u32 = 0x200;
    /// data\[1\]: RX buffer overflow.
    pub const CRTL_RX_OVERFLOW: u8 = 0x01;
    /// data\[1\]: TX buffer overflow.
    pub const CRTL_TX_OVERFLOW: u8 = 0x02;
    /// data\[1\]: reached error-passive for RX.
    pub const CRTL_RX_PASSIVE: u8 = 0x10;
    /// data\[1\]: reached error-passive for TX.
    pub const CRTL_TX_PASSIVE: u8 = 0x20;
    /// data\[1\]: back to error-active.
    pub const CRTL_ACTIVE: u8 = 0x40;
    /// The error classes motor-io subscribes to.
    pub const SUBSCRIBED: u32 =
        TX_TIMEOUT | CRTL | PROT | TRX | ACK | BUSOFF | BUSERROR | RESTARTED;
}

/// A NMT reset of a drive stuck in a guarding fault is retried at most this often, ns.
pub const RECOVERY_PERIOD_NS: u64 = 1_000_000_000;
const HEARTBEAT_PERIOD_NS: u64 = HEARTBEAT_PERIOD_MS as u64 * 1_000_000;
/// Start-up: wait this long for a heartbeat of every node.
pub const BOOT_WAIT_NS: u64 = 1_000_000_000;
/// Start-up: wait this long for every node to report operational after NMT start.
pub const START_WAIT_NS: u64 = 3 * HEARTBEAT_PERIOD_NS;

/// One received frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RxFrame {
    /// A classic data frame with an 11-bit id.
    Data(CanFrame),
    /// An error frame: class bits (CAN id without the flag) and data.
    Error {
        /// [`err`] class bits.
        class: u32,
        /// Details.
        data: [u8; 8],
    },
    /// Remote or extended frame (not used by the protocol: ignored).
    Other,
}

/// Why a send failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TxError {
    /// The transmit queue is full (`ENOBUFS`, `EAGAIN`): nobody takes frames off the bus.
    QueueFull,
    /// Any other failure.
    Io(std::io::ErrorKind),
}

/// One CAN bus as the backend needs it: non-blocking send and receive, and a descriptor to
/// `ppoll` (`None` for a fake that answers synchronously).
pub trait CanPort {
    /// Queue one frame without blocking.
    fn send(&mut self, frame: &CanFrame) -> Result<(), TxError>;
    /// The next received frame, `None` when nothing is pending.
    fn recv(&mut self) -> Result<Option<RxFrame>, std::io::ErrorKind>;
    /// Descriptor to wait on.
    fn raw_fd(&self) -> Option<RawFd>;
}

/// A SocketCAN raw socket.
pub struct SocketPort {
    sock: socketcan::CanSocket,
}

/// `Err` with the reason when this kernel cannot open a raw CAN socket at all.
pub use hiprehab_rt::kernel::probe_can_raw as probe_kernel_can;

impl SocketPort {
    /// Opens `iface` with the master's filters for `nodes` (see the module documentation).
    pub fn open(iface: &str, nodes: &[NodeId]) -> Result<Self, String> {
        Self::open_filtered(iface, &master_filter_ids(nodes))
    }

    /// Opens `iface` receiving the CAN ids `ids` (exact matches) and the error frames,
    /// non-blocking.
    pub fn open_filtered(iface: &str, ids: &[u16]) -> Result<Self, String> {
        use socketcan::{CanFilter, Socket, SocketOptions};
        probe_kernel_can()?;
        let sock = socketcan::CanSocket::open(iface).map_err(|e| {
            format!(
                "opening CAN interface {iface:?}: {e} (does it exist and is it up? e.g. `ip link add dev {iface} type vcan && ip link set up {iface}`, or `ip link set {iface} up type can bitrate 1000000`)"
            )
        })?;
        let filters: Vec<CanFilter> = ids
            .iter()
            .map(|&id| CanFilter::new(u32::from(id), 0x7FF))
            .collect();
        sock.set_filters(&filters)
            .map_err(|e| format!("CAN {iface}: receive filters: {e}"))?;
        sock.set_error_filter(err::SUBSCRIBED)
            .map_err(|e| format!("CAN {iface}: error filter: {e}"))?;
        sock.set_nonblocking(true)
            .map_err(|e| format!("CAN {iface}: non-blocking: {e}"))?;
        Ok(Self { sock })
    }
}

/// The CAN ids the master receives from the drives `nodes` (its socket's filters, besides the
/// error frames): EMCY, TPDO1, TPDO2 and heartbeat of every node.
pub fn master_filter_ids(nodes: &[NodeId]) -> Vec<u16> {
    nodes
        .iter()
        .flat_map(|n| {
            [COB_EMCY, COB_TPDO1, COB_TPDO2, COB_HEARTBEAT].map(|base| base + u16::from(n.get()))
        })
        .collect()
}

/// A raw frame as an [`RxFrame`].
pub fn classify_raw(raw: &libc::can_frame) -> RxFrame {
    if raw.can_id & libc::CAN_ERR_FLAG != 0 {
        return RxFrame::Error {
            class: raw.can_id & libc::CAN_ERR_MASK,
            data: raw.data,
        };
    }
    if raw.can_id & (libc::CAN_EFF_FLAG | libc::CAN_RTR_FLAG) != 0 {
        return RxFrame::Other;
    }
    RxFrame::Data(CanFrame {
        id: (raw.can_id & 0x7FF) as u16,
        len: raw.can_dlc.min(8),
        data: raw.data,
    })
}

impl CanPort for SocketPort {
    fn send(&mut self, frame: &CanFrame) -> Result<(), TxError> {
        use socketcan::{EmbeddedFrame, Socket, StandardId};
        let id = StandardId::new(frame.id).ok_or(TxError::Io(std::io::ErrorKind::InvalidInput))?;
        let f = socketcan::CanDataFrame::new(id, frame.payload())
            .ok_or(TxError::Io(std::io::ErrorKind::InvalidInput))?;
        match self.sock.write_frame(&f) {
            Ok(()) => Ok(()),
            Err(e)
                if e.raw_os_error() == Some(libc::ENOBUFS)
                    || e.kind() == std::io::ErrorKind::WouldBlock =>
            {
                Err(TxError::QueueFull)
            }
            Err(e) => Err(TxError::Io(e.kind())),
        }
    }

    fn recv(&mut self) -> Result<Option<RxFrame>, std::io::ErrorKind> {
        match self.sock.read_raw_frame() {
            Ok(raw) => Ok(Some(classify_raw(&raw))),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => Ok(None),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => Ok(None),
            Err(e) => Err(e.kind()),
        }
    }

    fn raw_fd(&self) -> Option<RawFd> {
        Some(self.sock.as_raw_fd())
    }
}

/// One bus of the backend: interface, node ids (in motor order) and their shm slots.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BusSpec {
    /// Interface name.
    pub iface: String,
    /// Node ids of the leg's three motors.
    pub nodes: [NodeId; MOTORS_PER_LEG],
    /// The shm slot of the leg's first motor (`leg · 3`).
    pub first_slot: usize,
}

/// Settings of the CAN backend.
#[derive(Debug, Clone, PartialEq)]
pub struct CanSettings {
    /// One bus per leg.
    pub buses: Vec<BusSpec>,
    /// Bit rate, for the budget.
    pub bitrate_bps: u32,
    /// Control period, s.
    pub period_s: f64,
    /// Bound on the wait for the answers of one SYNC, ns.
    pub feedback_timeout_ns: u64,
    /// The SYNC goes out this long before the daemon's wake-up, µs (`motor_io.sample_lead_us`;
    /// its answers must fit, [`check_can_sample_lead`]).
    pub sample_lead_us: u32,
    /// No answer for this long → `COMM_TIMEOUT`, ns ...
    pub link_timeout_ns: u64,
    /// ... and this many commands in a row unanswered.
    pub link_timeout_misses: u32,
    /// No heartbeat for this long → the drive is lost, ns (`motor_io.heartbeat_timeout_ms`).
    pub heartbeat_timeout_ns: u64,
    /// Motor units.
    pub units: DriveUnits,
}

impl CanSettings {
    /// From the configuration: leg *i* of `robot.legs` is on `motor_io.can_ifaces[i]` (or the
    /// `--iface` override, one leg only) with nodes `motor_io.node_ids[i]`.
    pub fn from_config(config: &Config, iface: Option<&str>) -> Result<Self, String> {
        let legs = &config.robot.legs;
        let ifaces: Vec<String> = match iface {
            Some(i) if legs.len() == 1 => vec![i.to_string()],
            Some(i) => {
                return Err(format!(
                    "--iface {i} names one bus, but {} legs are configured: one bus per leg, set motor_io.can_ifaces",
                    legs.len()
                ))
            }
            None if config.motor_io.can_ifaces.len() >= legs.len() => {
                config.motor_io.can_ifaces[..legs.len()].to_vec()
            }
            None => {
                return Err(format!(
                    "motor_io.can_ifaces {:?}: {} legs need one CAN interface each",
                    config.motor_io.can_ifaces,
                    legs.len()
                ))
            }
        };
        let mut buses = Vec::new();
        for (i, (leg, iface)) in legs.iter().zip(ifaces).enumerate() {
            let ids = config
                .motor_io
                .node_ids
                .get(i)
                .ok_or("motor_io.node_ids: one [id, id, id] per leg")?;
            let mut nodes = [NodeId::new(1).unwrap_or_else(|| unreachable!()); MOTORS_PER_LEG];
            for (k, &id) in ids.iter().enumerate() {
                nodes[k] = NodeId::new(id)
                    .ok_or_else(|| format!("motor_io.node_ids: {id} is not 1..=127"))?;
            }
            buses.push(BusSpec {
                iface,
                nodes,
                first_slot: leg.index() * MOTORS_PER_LEG,
            });
        }
        let period_ns = config.robot.period_ns();
        Ok(Self {
            buses,
            bitrate_bps: config.motor_io.can_bitrate_bps,
            period_s: config.robot.period_s,
            feedback_timeout_ns: (config.motor_io.feedback_timeout_s * 1e9).round() as u64,
            sample_lead_us: config.motor_io.sample_lead_us,
            link_timeout_ns: u64::from(config.daemon.feedback_timeout_cycles) * period_ns,
            link_timeout_misses: config.daemon.feedback_timeout_cycles,
            heartbeat_timeout_ns: u64::from(config.motor_io.heartbeat_timeout_ms) * 1_000_000,
            units: DriveUnits::new(config.plant),
        })
    }

    /// The budget of every bus (3 motors each) and its sample lead; `Err` with the
    /// explanation of the first bus that does not fit.
    pub fn check_budget(&self) -> Result<Vec<BusLoad>, String> {
        self.buses
            .iter()
            .map(|b| {
                check_can_sample_lead(self.bitrate_bps, b.nodes.len(), self.sample_lead_us)
                    .map_err(|e| format!("CAN bus {}: motor_io.sample_lead_us: {e}", b.iface))?;
                check_can_budget(
                    self.bitrate_bps,
                    b.nodes.len(),
                    self.period_s,
                    DEFAULT_MAX_LOAD,
                )
                .map_err(|e| format!("CAN bus {} does not fit the cycle: {e}", b.iface))
            })
            .collect()
    }

    /// Wire time of the SYNC at the bit rate (unstuffed), ns: the drives sample once it is
    /// received whole.
    pub fn sync_wire_ns(&self) -> u64 {
        (u64::from(classic_frame_bits_unstuffed(SYNC_DLC)) * 1_000_000_000)
            .div_ceil(u64::from(self.bitrate_bps.max(1)))
    }
}

#[derive(Debug, Clone, Copy)]
struct Node {
    id: NodeId,
    slot: usize,
    link: MotorLink,
    last_heartbeat_ns: Option<u64>,
    nmt: Option<NmtState>,
    emcy_faults: MotorFaultBits,
    /// The command number (motor-io's, extended) the drive's last TPDO1 echoed.
    answered_seq: Option<u64>,
    /// Constant offset master command number − drive extended counter (TPDO2 cross-check).
    tpdo2_offset: Option<u64>,
    last_reset_ns: Option<u64>,
    last_start_ns: Option<u64>,
}

/// Counters beyond [`BusCounters`] (exit summary).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CanStats {
    /// RPDO1 (leg command frames) sent.
    pub frames_tx: u64,
    /// SYNC sent.
    pub syncs_tx: u64,
    /// TPDO1 accepted.
    pub answers: u64,
    /// Answers missing at the feedback timeout (per drive and SYNC).
    pub timeouts: u64,
    /// Answers that came after their SYNC's timeout.
    pub late: u64,
    /// TPDO1 received before any SYNC was sent (not taken).
    pub unsolicited: u64,
    /// Sends refused with a full queue (ENOBUFS).
    pub queue_full: u64,
    /// EMCY received.
    pub emcy: u64,
    /// TPDO2 whose extended cycle disagreed with the TPDO1 mapping.
    pub tpdo2_mismatch: u64,
    /// NMT reset-node recoveries sent.
    pub recoveries: u64,
    /// Heartbeat losses (transitions).
    pub heartbeat_losses: u64,
}

struct Bus<P> {
    spec: BusSpec,
    port: P,
    nodes: [Node; MOTORS_PER_LEG],
    decoder: CanDecoder,
    counters: BusCounters,
    bus_off: bool,
    passive: bool,
    supply_mv: Option<u16>,
}

/// The CAN backend over ports `P` ([`SocketPort`] in the process).
pub struct CanBackend<P: CanPort> {
    settings: CanSettings,
    buses: Vec<Bus<P>>,
    /// Leg command frames numbered so far (the number of the latest, 0 before the first): one
    /// number per write, so motor-io's own brake and zero commands, which repeat the daemon's
    /// last cycle, are newer to the drives' replay guard than what they replace.
    tx_seq: u64,
    /// The daemon's cycle each of the last 256 numbers carried (index: the number's low byte).
    sent_cycles: [u64; 256],
    /// SYNCs sent: the sample number of the answers to the latest one.
    syncs: u64,
    /// The answers to the latest SYNC were judged by a read (misses counted once per SYNC).
    judged: bool,
    /// When the latest SYNC was sent, ns.
    sync_ns: u64,
    /// The first answer to the latest SYNC arrived, ns.
    first_answer_ns: Option<u64>,
    /// The sample time of the last read's data, ns.
    sampled_ns: Option<u64>,
    started_ns: u64,
    stats: CanStats,
    publish: bool,
    answered: Option<u64>,
    hb_lost_prev: u8,
}

pub(crate) fn clock_ns() -> u64 {
    hiprehab_shm::now_ns()
}

/// Waits up to `timeout_ns` for input on the ports' descriptors (at most 4; `None`: a
/// synchronous fake port, then a short sleep instead of a spin). Shared by both CAN backends.
pub(crate) fn poll_ports(fds: impl Iterator<Item = Option<RawFd>>, timeout_ns: u64) {
    let mut pfds = [libc::pollfd {
        fd: -1,
        events: libc::POLLIN,
        revents: 0,
    }; 4];
    let mut n = 0;
    for fd in fds.flatten() {
        if n < pfds.len() {
            pfds[n].fd = fd;
            n += 1;
        }
    }
    if n == 0 {
        // A synchronous fake port: nothing to wait on, do not spin.
        std::thread::sleep(std::time::Duration::from_nanos(timeout_ns.min(200_000)));
        return;
    }
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: valid pollfd array of n entries and timespec.
    unsafe { libc::ppoll(pfds.as_mut_ptr(), n as libc::nfds_t, &ts, core::ptr::null()) };
}

/// An error frame (`class`, `data`) on a bus: bus-off (counted once per episode in
/// `bus_off_count`) until the controller reports it restarted, error-passive until error-active
/// again, overflows counted as dropped frames, protocol / transceiver errors as `rx_errors`,
/// ACK / TX time-out as `tx_errors`. Shared by the `can` and `can_cia402` backends.
pub(crate) fn apply_error_frame(
    bus_off: &mut bool,
    passive: &mut bool,
    counters: &mut BusCounters,
    class: u32,
    data: [u8; 8],
) {
    if class & err::BUSOFF != 0 {
        if !*bus_off {
            add_wrapping(&mut counters.bus_off_count, 1);
        }
        *bus_off = true;
    }
    if class & err::RESTARTED != 0 {
        *bus_off = false;
    }
    if class & err::CRTL != 0 {
        let d = data[1];
        if d & (err::CRTL_RX_PASSIVE | err::CRTL_TX_PASSIVE) != 0 {
            *passive = true;
        }
        if d & err::CRTL_ACTIVE != 0 {
            *passive = false;
        }
        if d & (err::CRTL_RX_OVERFLOW | err::CRTL_TX_OVERFLOW) != 0 {
            add_wrapping(&mut counters.dropped_frames, 1);
        }
    }
    if class & (err::PROT | err::BUSERROR | err::TRX) != 0 {
        add_wrapping(&mut counters.rx_errors, 1);
    }
    if class & (err::ACK | err::TX_TIMEOUT) != 0 {
        add_wrapping(&mut counters.tx_errors, 1);
    }
}

/// Bits a received EMCY sets (cleared by `0x0000`); `None` for codes that are not faults.
pub fn emcy_faults(code: EmcyCode) -> Option<MotorFaultBits> {
    Some(match code {
        EmcyCode::NO_ERROR => MotorFaultBits::empty(),
        EmcyCode::OVER_CURRENT => motor_fault::OVERCURRENT,
        EmcyCode::OVER_VOLTAGE => motor_fault::OVERVOLTAGE,
        EmcyCode::UNDER_VOLTAGE => motor_fault::UNDERVOLTAGE,
        EmcyCode::OVER_TEMPERATURE => motor_fault::OVERTEMPERATURE,
        EmcyCode::ENCODER => motor_fault::ENCODER,
        EmcyCode::GUARDING => motor_fault::COMMAND_TIMEOUT,
        EmcyCode::CAN_OVERRUN => return None,
        _ => motor_fault::DRIVER,
    })
}

impl CanBackend<SocketPort> {
    /// Checks the budget, opens the sockets and runs the start-up sequence (see the module
    /// documentation).
    pub fn open(settings: CanSettings) -> Result<Self, String> {
        settings.check_budget()?;
        let mut ports = Vec::new();
        for b in &settings.buses {
            ports.push(SocketPort::open(&b.iface, &b.nodes)?);
        }
        Self::with_ports(settings, ports)
    }
}

impl<P: CanPort> CanBackend<P> {
    /// The backend over `ports` (one per bus of `settings`, in order), after the start-up
    /// sequence.
    pub fn with_ports(settings: CanSettings, ports: Vec<P>) -> Result<Self, String> {
        settings.check_budget()?;
        if ports.len() != settings.buses.len() {
            return Err(format!(
                "{} ports for {} buses",
                ports.len(),
                settings.buses.len()
            ));
        }
        let buses = settings
            .buses
            .iter()
            .cloned()
            .zip(ports)
            .map(|(spec, port)| {
                let set = spec.nodes.iter().fold(NodeSet::EMPTY, |s, &n| s.with(n));
                let nodes = core::array::from_fn(|k| Node {
                    id: spec.nodes[k],
                    slot: spec.first_slot + k,
                    link: MotorLink::default(),
                    last_heartbeat_ns: None,
                    nmt: None,
                    emcy_faults: MotorFaultBits::empty(),
                    answered_seq: None,
                    tpdo2_offset: None,
                    last_reset_ns: None,
                    last_start_ns: None,
                });
                Bus {
                    spec,
                    port,
                    nodes,
                    decoder: CanDecoder::new(set),
                    counters: BusCounters::zeroed(),
                    bus_off: false,
                    passive: false,
                    supply_mv: None,
                }
            })
            .collect();
        let t = clock_ns();
        let mut b = Self {
            settings,
            buses,
            tx_seq: 0,
            sent_cycles: [0; 256],
            syncs: 0,
            judged: true,
            sync_ns: t,
            first_answer_ns: None,
            sampled_ns: None,
            started_ns: t,
            stats: CanStats::default(),
            publish: false,
            answered: None,
            hb_lost_prev: 0,
        };
        b.start_up()?;
        Ok(b)
    }

    fn start_up(&mut self) -> Result<(), String> {
        let t0 = clock_ns();
        self.wait_until(t0 + BOOT_WAIT_NS, |n| n.nmt.is_some());
        for bus in &self.buses {
            for n in &bus.nodes {
                if n.nmt.is_none() {
                    return Err(format!(
                        "CAN {}: node {} sent no heartbeat within {} s (is the drive powered, or `hiprehab-emulator --can {}` running?)",
                        bus.spec.iface,
                        n.id,
                        BOOT_WAIT_NS as f64 * 1e-9,
                        bus.spec.iface
                    ));
                }
            }
        }
        for b in 0..self.buses.len() {
            for k in 0..MOTORS_PER_LEG {
                let id = self.buses[b].nodes[k].id;
                self.nmt(b, NmtCommand::Start, id)
                    .map_err(|e| format!("CAN {}: NMT start: {e:?}", self.buses[b].spec.iface))?;
            }
        }
        let t1 = clock_ns();
        self.wait_until(t1 + START_WAIT_NS, |n| n.nmt == Some(NmtState::Operational));
        for bus in &self.buses {
            for n in &bus.nodes {
                if n.nmt != Some(NmtState::Operational) {
                    return Err(format!(
                        "CAN {}: node {} did not become operational after NMT start (state {:?})",
                        bus.spec.iface, n.id, n.nmt
                    ));
                }
            }
        }
        self.started_ns = clock_ns();
        Ok(())
    }

    fn wait_until(&mut self, deadline: u64, done: impl Fn(&Node) -> bool) {
        loop {
            self.drain_all();
            if self.buses.iter().all(|b| b.nodes.iter().all(&done)) {
                return;
            }
            let t = clock_ns();
            if t >= deadline {
                return;
            }
            self.poll((deadline - t).min(10_000_000));
        }
    }

    fn nmt(&mut self, b: usize, command: NmtCommand, node: NodeId) -> Result<(), TxError> {
        let f = CanMessage::from(Nmt {
            command,
            target: Some(node),
        })
        .encode();
        let r = self.buses[b].port.send(&f);
        if r.is_err() {
            add_wrapping(&mut self.buses[b].counters.tx_errors, 1);
        }
        r
    }

    /// The settings.
    pub fn settings(&self) -> &CanSettings {
        &self.settings
    }

    /// Counters beyond the bus counters.
    pub fn stats(&self) -> CanStats {
        self.stats
    }

    /// The bus counters summed over every bus.
    pub fn counters(&self) -> BusCounters {
        let mut c = BusCounters::zeroed();
        for b in &self.buses {
            c.rx_errors = c.rx_errors.wrapping_add(b.counters.rx_errors);
            c.tx_errors = c.tx_errors.wrapping_add(b.counters.tx_errors);
            c.crc_errors = c.crc_errors.wrapping_add(b.counters.crc_errors);
            c.dropped_frames = c.dropped_frames.wrapping_add(b.counters.dropped_frames);
            c.bus_off_count = c.bus_off_count.wrapping_add(b.counters.bus_off_count);
        }
        c
    }

    /// The port of bus `b` (tests).
    pub fn port_mut(&mut self, b: usize) -> Option<&mut P> {
        self.buses.get_mut(b).map(|bus| &mut bus.port)
    }

    fn poll(&self, timeout_ns: u64) {
        poll_ports(self.buses.iter().map(|b| b.port.raw_fd()), timeout_ns);
    }

    fn drain_all(&mut self) {
        for b in 0..self.buses.len() {
            // Bounded: at most 64 frames per bus per drain (a babbling bus cannot stall the loop).
            for _ in 0..64 {
                match self.buses[b].port.recv() {
                    Ok(Some(f)) => self.on_frame(b, f),
                    Ok(None) => break,
                    Err(_) => {
                        add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
                        break;
                    }
                }
            }
        }
    }

    /// The echoed sequence byte → (the extended command number, the daemon's cycle it carried);
    /// `None` for a number never sent.
    fn map_seq(&self, seq_echo: u8) -> Option<(u64, u64)> {
        let latest = self.tx_seq;
        let behind = u64::from((latest as u8).wrapping_sub(seq_echo));
        (behind < latest).then(|| (latest - behind, self.sent_cycles[usize::from(seq_echo)]))
    }

    fn on_frame(&mut self, b: usize, frame: RxFrame) {
        let t = clock_ns();
        let frame = match frame {
            RxFrame::Data(f) => f,
            RxFrame::Error { class, data } => return self.on_error_frame(b, class, data),
            RxFrame::Other => return,
        };
        let msg = match self.buses[b].decoder.decode(&frame) {
            Ok(m) => m,
            Err(_) => {
                add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
                return;
            }
        };
        let Some(k) = msg
            .node()
            .and_then(|id| self.buses[b].nodes.iter().position(|n| n.id == id))
        else {
            return;
        };
        match msg {
            CanMessage::Feedback(fb) => {
                if self.syncs == 0 {
                    self.stats.unsolicited += 1;
                    add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
                    return;
                }
                let Some((seq, cycle)) = self.map_seq(fb.seq_echo) else {
                    add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
                    return;
                };
                self.stats.answers += 1;
                if self.judged {
                    self.stats.late += 1;
                }
                self.first_answer_ns.get_or_insert(t);
                let units = self.settings.units;
                let period = self.settings.period_s;
                // Answers are attributed to the latest SYNC: a drive answers a SYNC before the
                // next one (PROTOCOL.md §7), and late ones were drained before it was sent.
                let sample = self.syncs;
                let node = &mut self.buses[b].nodes[k];
                node.answered_seq = Some(seq);
                node.link
                    .on_sample(&units, &fb.feedback, sample, cycle, t, period);
            }
            CanMessage::FeedbackExt(ext) => {
                let node = &mut self.buses[b].nodes[k];
                if let Some(c) = node.answered_seq {
                    let offset = c.wrapping_sub(u64::from(ext.cycle_echo));
                    let consistent = c as u8 == ext.cycle_echo as u8
                        && node.tpdo2_offset.is_none_or(|o| o == offset);
                    if !consistent {
                        self.stats.tpdo2_mismatch += 1;
                    }
                    node.tpdo2_offset = Some(offset);
                }
                self.buses[b].supply_mv = Some(ext.bus_voltage_mv);
            }
            CanMessage::Heartbeat(hb) => {
                let node = &mut self.buses[b].nodes[k];
                node.last_heartbeat_ns = Some(t);
                node.nmt = Some(hb.state);
            }
            CanMessage::Emergency(e) => {
                self.stats.emcy += 1;
                match emcy_faults(e.code) {
                    Some(bits) if bits.is_empty() => {
                        self.buses[b].nodes[k].emcy_faults = MotorFaultBits::empty()
                    }
                    Some(bits) => self.buses[b].nodes[k].emcy_faults |= bits,
                    None => add_wrapping(&mut self.buses[b].counters.dropped_frames, 1),
                }
            }
            CanMessage::Command(_) | CanMessage::Nmt(_) | CanMessage::Sync => {}
        }
    }

    fn on_error_frame(&mut self, b: usize, class: u32, data: [u8; 8]) {
        let bus = &mut self.buses[b];
        apply_error_frame(
            &mut bus.bus_off,
            &mut bus.passive,
            &mut bus.counters,
            class,
            data,
        );
    }

    fn heartbeat_lost(&self, node: &Node, t: u64) -> bool {
        t.saturating_sub(node.last_heartbeat_ns.unwrap_or(self.started_ns))
            > self.settings.heartbeat_timeout_ns
    }

    /// Fault reset of drives in a guarding fault while commanded off, NMT start of drives that
    /// rebooted (§2.8).
    fn recover(&mut self, b: usize, t: u64) {
        for k in 0..MOTORS_PER_LEG {
            let n = self.buses[b].nodes[k];
            if !n.link.commanded.is_off() {
                continue;
            }
            let guarding_only = n
                .link
                .status
                .contains(DriveStatus::FAULT | DriveStatus::COMMAND_TIMEOUT)
                && !n.link.status.contains(DriveStatus::OVER_CURRENT)
                && !n.link.status.contains(DriveStatus::ENCODER_ERROR)
                && !n.link.status.contains(DriveStatus::OVER_VOLTAGE)
                && !n.link.status.contains(DriveStatus::OVER_TEMPERATURE);
            let due =
                |last: Option<u64>, period: u64| last.is_none_or(|l| t.saturating_sub(l) >= period);
            if guarding_only
                && n.nmt == Some(NmtState::Operational)
                && due(n.last_reset_ns, RECOVERY_PERIOD_NS)
            {
                if self.nmt(b, NmtCommand::ResetNode, n.id).is_ok() {
                    self.stats.recoveries += 1;
                    let node = &mut self.buses[b].nodes[k];
                    node.last_reset_ns = Some(t);
                    // Until it answers again, its status is unknown: no longer the old fault.
                    node.link.status = DriveStatus::EMPTY;
                    node.emcy_faults.remove(motor_fault::COMMAND_TIMEOUT);
                }
            } else if matches!(
                n.nmt,
                Some(NmtState::PreOperational) | Some(NmtState::BootUp)
            ) && due(n.last_start_ns, HEARTBEAT_PERIOD_NS)
                && self.nmt(b, NmtCommand::Start, n.id).is_ok()
            {
                self.buses[b].nodes[k].last_start_ns = Some(t);
            }
        }
    }

    /// Sends `f` on bus `b`: `Ok(true)` sent, `Ok(false)` a full queue (counted in `queue_full`
    /// and the bus's `tx_errors`, not waited for), `Err` a socket error (counted in `tx_errors`).
    fn send_counted(&mut self, b: usize, f: &CanFrame) -> Result<bool, BackendError> {
        let bus = &mut self.buses[b];
        send_counted(
            &mut bus.port,
            f,
            &mut bus.counters,
            &mut self.stats.queue_full,
        )
    }
}

impl<P: CanPort> MotorBackend for CanBackend<P> {
    fn name(&self) -> &'static str {
        "can"
    }

    fn backend_id(&self) -> u32 {
        backend::SOCKETCAN
    }

    fn write(&mut self, cmd: &ValidatedCommand, now_ns: u64) -> Result<(), BackendError> {
        self.drain_all();
        let cycle = cmd.cycle();
        self.tx_seq += 1;
        let seq = self.tx_seq;
        self.sent_cycles[usize::from(seq as u8)] = cycle;
        let mut result = Ok(());
        for b in 0..self.buses.len() {
            let t = now_ns.max(self.started_ns);
            let stop_leg = self.buses[b].bus_off
                || self.buses[b]
                    .nodes
                    .iter()
                    .any(|n| self.heartbeat_lost(n, t));
            let mut motors = [WireCommand::DISABLED; MOTORS_PER_LEG];
            for (k, wire_cmd) in motors.iter_mut().enumerate() {
                let slot = self.buses[b].nodes[k].slot;
                let drive = if stop_leg {
                    Drive::Off
                } else {
                    cmd.drive(slot)
                };
                let (wire, saturated) = self.settings.units.command(drive);
                let node = &mut self.buses[b].nodes[k];
                node.link.commanded = drive;
                node.link.saturated = saturated;
                *wire_cmd = wire;
            }
            let address = self.buses[b].nodes[0].id;
            let f = CanMessage::from(CanCommand::numbered(address, seq, motors)).encode();
            match self.send_counted(b, &f) {
                Ok(true) => self.stats.frames_tx += 1,
                Ok(false) => {}
                Err(e) => result = Err(e),
            }
            self.recover(b, t);
        }
        result
    }

    /// One SYNC per bus, after taking what arrived (late answers to the previous SYNC).
    fn request_sample(&mut self, now_ns: u64) -> Result<(), BackendError> {
        self.drain_all();
        let sync = CanMessage::Sync.encode();
        let mut result = Ok(());
        for b in 0..self.buses.len() {
            match self.send_counted(b, &sync) {
                Ok(true) => self.stats.syncs_tx += 1,
                Ok(false) => {}
                Err(e) => result = Err(e),
            }
        }
        self.syncs += 1;
        self.judged = false;
        self.sync_ns = now_ns;
        self.first_answer_ns = None;
        result
    }

    /// The SYNC's send time plus its wire time (the drives sample once it is received whole),
    /// capped at the first answer's arrival; `None` before any answer.
    fn sample_time_ns(&self) -> Option<u64> {
        self.sampled_ns
    }

    fn read(&mut self, now_ns: u64, out: &mut MotorFeedback) -> Result<(), BackendError> {
        let deadline = self
            .sync_ns
            .saturating_add(self.settings.feedback_timeout_ns);
        // Answered the latest SYNC: a new answer since the last publish, with its sample number.
        let answered = |n: &Node, sample: u64| n.link.fresh && n.link.sample == Some(sample);
        let all_answered = |s: &Self| {
            s.buses
                .iter()
                .all(|b| b.nodes.iter().all(|n| answered(n, s.syncs)))
        };
        self.drain_all();
        if self.syncs > 0 && !self.judged {
            self.judged = true;
            loop {
                self.drain_all();
                if all_answered(self) {
                    break;
                }
                let t = clock_ns().max(now_ns);
                if t >= deadline {
                    break;
                }
                self.poll(deadline - t);
            }
            for b in 0..self.buses.len() {
                for k in 0..MOTORS_PER_LEG {
                    if !answered(&self.buses[b].nodes[k], self.syncs) {
                        let m = &mut self.buses[b].nodes[k].link.misses;
                        *m = m.saturating_add(1);
                        self.stats.timeouts += 1;
                        add_wrapping(&mut self.buses[b].counters.dropped_frames, 1);
                    }
                }
            }
            if let Some(first) = self.first_answer_ns {
                let wire_end = self.sync_ns.saturating_add(self.settings.sync_wire_ns());
                self.sampled_ns = Some(wire_end.min(first).max(self.sync_ns));
            }
        }
        let t = clock_ns().max(now_ns);
        let mut missing = 0u8;
        let mut hb_lost = 0u8;
        let mut bus_fault = false;
        let mut supply_mv: Option<u16> = None;
        for bus in &self.buses {
            let bus_bits = if bus.bus_off || bus.passive {
                motor_fault::COMM_TIMEOUT
            } else {
                MotorFaultBits::empty()
            };
            bus_fault |= !bus_bits.is_empty();
            if let Some(mv) = bus.supply_mv {
                supply_mv = Some(supply_mv.map_or(mv, |s| s.min(mv)));
            }
            for n in &bus.nodes {
                let lost_hb = self.heartbeat_lost(n, t);
                let lost = n.link.is_lost(
                    t,
                    self.started_ns,
                    self.settings.link_timeout_ns,
                    self.settings.link_timeout_misses,
                );
                if lost_hb {
                    hb_lost |= 1 << n.slot;
                }
                if lost || lost_hb {
                    missing |= 1 << n.slot;
                }
                let mut s = n.link.state(!(lost || lost_hb) && bus_bits.is_empty());
                s.fault |= n.emcy_faults
                    | bus_bits
                    | if lost_hb {
                        motor_fault::COMM_TIMEOUT
                    } else {
                        MotorFaultBits::empty()
                    };
                out.motors[n.slot] = s;
            }
        }
        if hb_lost & !self.hb_lost_prev != 0 {
            self.stats.heartbeat_losses += u64::from((hb_lost & !self.hb_lost_prev).count_ones());
        }
        self.hb_lost_prev = hb_lost;
        out.supply_voltage_v = supply_mv.map_or(0.0, |mv| f64::from(mv) / 1000.0);
        out.bus = self.counters();
        let links = self
            .buses
            .iter_mut()
            .flat_map(|b| b.nodes.iter_mut().map(|n| &mut n.link));
        let (result, publish, answered) = gate_feedback(links, missing, bus_fault);
        (self.publish, self.answered) = (publish, answered);
        result
    }

    fn answered_cycle(&self) -> Option<u64> {
        self.answered
    }

    fn publishable(&self) -> bool {
        self.publish
    }

    fn summary(&self) -> Option<String> {
        let s = &self.stats;
        let c = self.counters();
        let ifaces: Vec<&str> = self.buses.iter().map(|b| b.spec.iface.as_str()).collect();
        Some(format!(
            "CAN {}: {} RPDO1 sent, {} SYNC sent, {} TPDO1 received, {} answers missing in time ({} late, \
             {} unsolicited), {} ENOBUFS, {} EMCY, {} TPDO2 mismatches, {} fault resets, {} heartbeat losses; \
             bus counters rx {} tx {} dropped {} bus-off {}",
            ifaces.join(", "),
            s.frames_tx,
            s.syncs_tx,
            s.answers,
            s.timeouts,
            s.late,
            s.unsolicited,
            s.queue_full,
            s.emcy,
            s.tpdo2_mismatch,
            s.recoveries,
            s.heartbeat_losses,
            c.rx_errors,
            c.tx_errors,
            c.dropped_frames,
            c.bus_off_count,
        ))
    }
}

/// Sends `f` on `port`, the same for both CAN backends: `Ok(true)` sent, `Ok(false)` a full
/// queue (counted in `queue_full` and the bus's `tx_errors`, not waited for), `Err` a socket
/// error (counted in `tx_errors`).
pub(crate) fn send_counted<P: CanPort>(
    port: &mut P,
    f: &CanFrame,
    counters: &mut BusCounters,
    queue_full: &mut u64,
) -> Result<bool, BackendError> {
    match port.send(f) {
        Ok(()) => Ok(true),
        Err(TxError::QueueFull) => {
            *queue_full += 1;
            add_wrapping(&mut counters.tx_errors, 1);
            Ok(false)
        }
        Err(TxError::Io(kind)) => {
            add_wrapping(&mut counters.tx_errors, 1);
            Err(BackendError::Io(kind))
        }
    }
}

/// The feedback gate at the end of a CAN read, the same for both CAN backends ([`MotorBackend::publishable`]):
/// publish when every drive answered this SYNC (each link fresh), on a time-out (`missing`: bit
/// `1 << slot` per drive without an answer) or on a bus fault; what is published consumes the
/// links' fresh marks; the answered cycle is the oldest of the drives'. Returns the read's result,
/// whether to publish and the answered cycle. No allocation (at most [`MAX_MOTORS`] links).
pub(crate) fn gate_feedback<'a>(
    links: impl Iterator<Item = &'a mut MotorLink>,
    missing: u8,
    bus_fault: bool,
) -> (Result<(), BackendError>, bool, Option<u64>) {
    let mut set: [Option<&'a mut MotorLink>; MAX_MOTORS] = core::array::from_fn(|_| None);
    for (slot, link) in set.iter_mut().zip(links) {
        *slot = Some(link);
    }
    let result = if missing != 0 {
        Err(BackendError::Timeout {
            missing_slots: missing,
        })
    } else {
        Ok(())
    };
    let publish = set.iter().flatten().all(|l| l.fresh) || result.is_err() || bus_fault;
    if publish {
        for l in set.iter_mut().flatten() {
            l.fresh = false;
        }
    }
    let answered = set
        .iter()
        .flatten()
        .map(|l| l.answered_cycle)
        .try_fold(u64::MAX, |m, c| c.map(|c| m.min(c)));
    (result, publish, answered)
}

/// Budget lines for the start-up message: `"vcan0 69.6 %"`.
pub fn budget_text(settings: &CanSettings) -> String {
    match settings.check_budget() {
        Ok(loads) => settings
            .buses
            .iter()
            .zip(loads)
            .map(|(b, l)| format!("{} {:.1} %", b.iface, l.load * 100.0))
            .collect::<Vec<_>>()
            .join(", "),
        Err(e) => e,
    }
}

const _: () = assert!(MAX_MOTORS == 2 * MOTORS_PER_LEG);
