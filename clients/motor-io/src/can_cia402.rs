//! The `can_cia402` backend: SocketCAN, one classic CAN bus per leg, off-the-shelf CiA 402 servo
//! drives in cyclic synchronous torque (docs/PROTOCOL.md §9). The same [`CanPort`] as the `can`
//! backend ([`crate::can`]); the codecs and the master's pure state machines are
//! `hiprehab_bus::cia402` and `hiprehab_bus::canopen`.
//!
//! # Start-up ([`Cia402Backend::open`])
//!
//! 1. Per bus the budget ([`check_cia402_budget`]: 632.1 bits per 1 ms cycle at 1 Mbit/s,
//!    63.2 %, must be ≤ 70 %) and the sample lead ([`check_can_sample_lead`], as for `can`);
//!    a bus that does not fit is refused with the numbers.
//! 2. The sockets (the `can` filters plus every node's SDO response `0x580 + node`).
//! 3. Every drive with an EDS/DCF file (`motor_io.eds_files`) is checked against it
//!    ([`Cia402Settings::check_eds`], docs/PROTOCOL.md §9.10): every object of its
//!    `cia402::boot_writes`, their read-backs, the objects those writes map and
//!    [`SCALE_READS`]; any problem refuses the start naming the bus, the node, the file and
//!    each object, before the first frame to any drive.
//! 4. Per drive, one after the other, [`DriveBoot`]: NMT reset node, the boot-up message within
//!    [`BOOT_TIMEOUT_NS`], the 31 SDO writes of `cia402::boot_writes` and the 25 read-backs,
//!    each answer within [`SDO_TIMEOUT_NS`]; then the drive's rated current `0x6075`, rated
//!    torque `0x6076` and max torque `0x6072` are read (the units of its ‰ values, for
//!    [`TorqueScale`] with `[plant]`'s k_t, k_e, R and gear). A failure refuses the start,
//!    naming the bus, the node, the object and the abort code.
//! 5. NMT start per node, heartbeat `0x05` from every node within 3 heartbeat periods; the
//!    master's own heartbeat (`0x700 +` [`MASTER_NODE`], every 100 ms) starts, which each drive
//!    consumes (`0x1016:01`, `motor_io.heartbeat_timeout_ms`).
//!
//! # Per cycle
//!
//! * `write`: drains what arrived, then one [`LegRpdo`] per bus: the leg's controlword from
//!   [`LegPower`] (the daemon's enabled command → toward Operation enabled; all off → disable
//!   voltage; a brake (E-stop) → quick stop) and each slot's target torque from the daemon's
//!   volts through [`TorqueScale`] at the last measured joint speed (clamped to the rated
//!   voltage first, and to `0x6072`: both reported `SATURATED`). A bus with a lost heartbeat or
//!   bus-off gets disable voltage. A full queue is counted as in `can`.
//! * `request_sample`: one SYNC per bus (the RPDO acts on arrival, the SYNC samples every TPDO).
//! * `read`: waits until every drive's TPDO1 (statusword, position, current) answered this SYNC,
//!   bounded by `motor_io.feedback_timeout_s`; misses are counted in `bus.dropped_frames`, the
//!   feedback gate ([`MotorBackend::publishable`]) is the `can` backend's. Position in joint rad through
//!   [`DriveUnits`](crate::units::DriveUnits) (`[plant]`'s encoder and gear), velocity the difference of consecutive
//!   samples ([`MotorLink`]), current `0x6078` ‰ of `0x6075`. The answered cycle is the daemon
//!   cycle of the last RPDO sent before the SYNC.
//!
//! # Faults reported in the feedback
//!
//! | cause | reported as |
//! |-------|-------------|
//! | EMCY (latched until EMCY `0x0000` of that drive) | [`crate::can::emcy_faults`]; `0x8250` (RPDO deadline: the drive's command watchdog) → `COMMAND_TIMEOUT` |
//! | statusword Fault / Fault reaction active without an EMCY cause | `DRIVER` |
//! | a drive that left Operation enabled by itself while enabled ([`LegPower::left_enabled`], latched until the operator's reset) | `DRIVER` |
//! | statusword with undefined state bits | `DRIVER`, `rx_errors` +1 |
//! | a boot-up message (the drive rebooted and lost its configuration; not reconfigured at run time) | `DRIVER`, `COMM_TIMEOUT` |
//! | heartbeat older than `motor_io.heartbeat_timeout_ms` | `COMM_TIMEOUT`, disable voltage for its leg |
//! | SYNCs unanswered (`daemon.feedback_timeout_cycles`) | `COMM_TIMEOUT` ([`BackendError::Timeout`]) |
//! | bus-off, error-passive, error frames | as `can` |
//!
//! # Fault reset
//!
//! A Fault is left only by the rising edge of controlword bit 7, which lands in Switch on
//! disabled and never enables. It is sent (i) on the operator's reset (`hiprehab reset` signals
//! motor-io as for an E-stop release, docs/PROTOCOL.md §8; [`MotorBackend::operator_reset`]: at
//! the first command within 1 s that enables no leg, else dropped and counted) and
//! (ii) by itself only for a drive whose only fault is its own command watchdog (EMCY `0x8250` or
//! `0x8130`: motor-io's slow watchdog rate, or a stall), while the leg is commanded off and no
//! drive of the leg is latched as having left Operation enabled — the `can` backend's §2.8
//! guarding recovery, at most once per [`RECOVERY_PERIOD_NS`].

use hiprehab_bus::budget::{check_can_sample_lead, check_cia402_budget, BusLoad, DEFAULT_MAX_LOAD};
use hiprehab_bus::can::{
    CanFrame, CanMessage, EmcyCode, Heartbeat, Nmt, NmtCommand, NmtState, NodeId,
    HEARTBEAT_PERIOD_MS,
};
use hiprehab_bus::canopen::{classify, Cob, ObjectAddress, SdoClient, SdoStep, COB_SDO_TX};
use hiprehab_bus::cia402::{
    boot_writes, BootConfig, BootStep, Controlword, DriveBoot, DriveTpdo1, DriveTpdo2,
    InterpolationPeriod, LegPower, LegRequest, LegRpdo, PowerState, SpeedPredictor, TorqueScale,
    OBJ_MAX_TORQUE, OBJ_RATED_CURRENT, OBJ_RATED_TORQUE,
};
use hiprehab_bus::DriveStatus;
use hiprehab_core::config::Config;
use hiprehab_core::plant::PlantConfig;
use hiprehab_shm::{
    backend, motor_fault, BusCounters, MotorFaultBits, MotorFeedback, MOTORS_PER_LEG,
};

use crate::backend::{BackendError, MotorBackend};
use crate::can::{
    apply_error_frame, clock_ns, emcy_faults, gate_feedback, master_filter_ids, poll_ports,
    send_counted, CanPort, CanSettings, RxFrame, SocketPort, TxError, RECOVERY_PERIOD_NS,
    START_WAIT_NS,
};
use crate::command::{Drive, ValidatedCommand};
use crate::eds::{check_drive, Eds, ObjectRead};
use crate::link::{add_wrapping, MotorLink};

/// The master's node id: its heartbeat `0x700 + 127` is what the drives consume. No drive may
/// use it.
pub const MASTER_NODE: u8 = 127;
/// The master's and the drives' heartbeat period, ms (the budget counts 4 per 100 ms).
pub const HEARTBEAT_MS: u16 = HEARTBEAT_PERIOD_MS as u16;
/// Boot: the boot-up message after NMT reset node within this, ns.
pub const BOOT_TIMEOUT_NS: u64 = 2_000_000_000;
/// Boot: every SDO answer within this, ns.
pub const SDO_TIMEOUT_NS: u64 = 100_000_000;
/// What the master reads from every drive after its boot, in this order: rated current
/// `0x6075` (mA, UNSIGNED32), rated torque `0x6076` (mN·m, UNSIGNED32), max torque `0x6072`
/// (‰, UNSIGNED16), the units of its ‰ values ([`TorqueScale`]). The boot reads these and the
/// EDS check checks these.
pub const SCALE_READS: [ObjectRead; 3] = [
    ObjectRead::new(OBJ_RATED_CURRENT, 0, 4),
    ObjectRead::new(OBJ_RATED_TORQUE, 0, 4),
    ObjectRead::new(OBJ_MAX_TORQUE, 0, 2),
];

/// A drive's EDS/DCF file (`motor_io.eds_files`), parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DriveEds {
    /// The file.
    pub path: String,
    /// Its object dictionary.
    pub eds: Eds,
}

impl DriveEds {
    /// Reads and parses `path`; the error names the key and the file.
    pub fn load(path: &str) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("motor_io.eds_files: cannot read {path}: {e}"))?;
        let eds =
            crate::eds::parse(&text).map_err(|e| format!("motor_io.eds_files: {path}: {e}"))?;
        Ok(Self {
            path: path.to_string(),
            eds,
        })
    }
}

/// EMCY `0x8250`: RPDO time-out (the drive's deadline monitoring, `0x1400:05`).
pub const EMCY_RPDO_TIMEOUT: EmcyCode = EmcyCode(0x8250);

/// The EMCY codes of a CiA 402 drive as fault bits: [`emcy_faults`], and the RPDO time-out
/// `0x8250` as `COMMAND_TIMEOUT` (the drive stopped for lack of commands).
pub fn cia402_emcy_faults(code: EmcyCode) -> Option<MotorFaultBits> {
    if code == EMCY_RPDO_TIMEOUT {
        return Some(motor_fault::COMMAND_TIMEOUT);
    }
    emcy_faults(code)
}

/// The CAN ids the master receives from CiA 402 drives `nodes`: those of [`master_filter_ids`]
/// and each node's SDO response.
pub fn cia402_filter_ids(nodes: &[NodeId]) -> Vec<u16> {
    let mut ids = master_filter_ids(nodes);
    ids.extend(nodes.iter().map(|n| COB_SDO_TX + u16::from(n.get())));
    ids
}

/// Settings of the `can_cia402` backend: the `can` backend's, the plant (the motor the daemon's
/// volts refer to) and the drives' own command watchdog.
#[derive(Debug, Clone, PartialEq)]
pub struct Cia402Settings {
    /// Buses, bit rate, period, time-outs, units (as `can`).
    pub can: CanSettings,
    /// k_t, k_e, R, gear, rated voltage of the motors.
    pub plant: PlantConfig,
    /// RPDO deadline monitoring `0x1400:05`, ms (`motor_io.drive_command_timeout_ms`).
    pub command_timeout_ms: u16,
    /// The drives' heartbeat consumer time of the master's heartbeat, ms
    /// (`motor_io.heartbeat_timeout_ms`).
    pub heartbeat_consumer_ms: u16,
    /// Boot-up wait, ns.
    pub boot_timeout_ns: u64,
    /// SDO answer wait, ns.
    pub sdo_timeout_ns: u64,
    /// Per bus and slot the drive's EDS/DCF file, if one is given (`motor_io.eds_files`).
    pub eds: Vec<[Option<DriveEds>; MOTORS_PER_LEG]>,
    /// The drives' interpolation period `0x60C2`: `robot.period_s`, the SYNC period.
    pub interpolation: InterpolationPeriod,
}

impl Cia402Settings {
    /// From the configuration (the buses as [`CanSettings::from_config`]).
    pub fn from_config(config: &Config, iface: Option<&str>) -> Result<Self, String> {
        let can = CanSettings::from_config(config, iface)?;
        for b in &can.buses {
            if b.nodes.iter().any(|n| n.get() == MASTER_NODE) {
                return Err(format!(
                    "motor_io.node_ids: node {MASTER_NODE} is the master's (can_cia402 backend)"
                ));
            }
        }
        let mut eds = Vec::new();
        for i in 0..can.buses.len() {
            let mut files: [Option<DriveEds>; MOTORS_PER_LEG] = Default::default();
            if let Some(paths) = config.motor_io.eds_files.get(i) {
                for (f, path) in files.iter_mut().zip(paths) {
                    if !path.is_empty() {
                        *f = Some(DriveEds::load(path)?);
                    }
                }
            }
            eds.push(files);
        }
        let interpolation = InterpolationPeriod::from_ns(config.robot.period_ns()).ok_or_else(|| {
            format!(
                "robot.period_s: {} s cannot be the drives' interpolation period 0x60C2 (value 1..255 × 10^index s, index -6..0: a whole number of µs, e.g. 0.001 or 0.004)",
                config.robot.period_s
            )
        })?;
        let ms = |v: u32, key: &str| {
            u16::try_from(v).map_err(|_| format!("motor_io.{key}: {v} ms does not fit a u16"))
        };
        Ok(Self {
            can,
            plant: config.plant,
            command_timeout_ms: ms(
                config.motor_io.drive_command_timeout_ms,
                "drive_command_timeout_ms",
            )?,
            heartbeat_consumer_ms: ms(
                config.motor_io.heartbeat_timeout_ms,
                "heartbeat_timeout_ms",
            )?,
            boot_timeout_ns: BOOT_TIMEOUT_NS,
            sdo_timeout_ns: SDO_TIMEOUT_NS,
            eds,
            interpolation,
        })
    }

    /// What the drive in `slot` (0..3) of bus `bus` is configured with at boot; `None` for a
    /// bus or slot that does not exist.
    pub fn boot_config(&self, bus: usize, slot: usize) -> Option<BootConfig> {
        let nodes = &self.can.buses.get(bus)?.nodes;
        Some(BootConfig {
            interpolation: self.interpolation,
            node: *nodes.get(slot)?,
            slot,
            leg_first_node: nodes[0],
            master_node: NodeId::new(MASTER_NODE)?,
            command_timeout_ms: self.command_timeout_ms,
            heartbeat_ms: HEARTBEAT_MS,
            heartbeat_consumer_ms: self.heartbeat_consumer_ms,
        })
    }

    /// Every drive with an EDS/DCF file checked against it (docs/PROTOCOL.md §9.10,
    /// [`check_drive`]): its [`boot_writes`] (the writes, their read-backs, the objects they
    /// map) and [`SCALE_READS`]. `Err` names the bus, the node, the file and every problem of
    /// the first drive that has any.
    pub fn check_eds(&self) -> Result<(), String> {
        for (b, files) in self.eds.iter().enumerate() {
            for (k, file) in files.iter().enumerate() {
                let Some(file) = file else { continue };
                let iface = &self.can.buses[b].iface;
                let cfg = self
                    .boot_config(b, k)
                    .ok_or_else(|| format!("CAN {iface}: slot {k} invalid"))?;
                let writes = boot_writes(&cfg)
                    .ok_or_else(|| format!("CAN {iface}: node {}: slot {k} invalid", cfg.node))?;
                let problems = check_drive(&file.eds, cfg.node, &writes, &SCALE_READS);
                if !problems.is_empty() {
                    let list: Vec<String> = problems.iter().map(|p| p.to_string()).collect();
                    return Err(format!(
                        "CAN {iface}: node {}: its EDS {} does not allow what the master does, no drive \
                         booted: {}",
                        cfg.node,
                        file.path,
                        list.join("; ")
                    ));
                }
            }
        }
        Ok(())
    }

    /// The budget of every bus (docs/PROTOCOL.md §9.6) and its sample lead; `Err` with the
    /// arithmetic of the first bus that does not fit.
    pub fn check_budget(&self) -> Result<Vec<BusLoad>, String> {
        let c = &self.can;
        c.buses
            .iter()
            .map(|b| {
                check_can_sample_lead(c.bitrate_bps, b.nodes.len(), c.sample_lead_us)
                    .map_err(|e| format!("CAN bus {}: motor_io.sample_lead_us: {e}", b.iface))?;
                check_cia402_budget(
                    c.bitrate_bps,
                    b.nodes.len(),
                    c.period_s,
                    f64::from(HEARTBEAT_MS) * 1e-3,
                    DEFAULT_MAX_LOAD,
                )
                .map_err(|e| format!("CAN bus {} does not fit the cycle: {e}", b.iface))
            })
            .collect()
    }

    /// The torque scale of a drive with rated current `0x6075`, rated torque `0x6076` and max
    /// torque `0x6072` (read from it at boot) and the plant's motor constants.
    pub fn scale(
        &self,
        rated_current_ma: u32,
        rated_torque_mnm: u32,
        max_torque: u16,
    ) -> TorqueScale {
        let p = &self.plant;
        TorqueScale {
            rated_torque_mnm,
            rated_current_ma,
            max_torque_permille: max_torque,
            torque_constant_nm_per_a: p.ct_nm_per_a(),
            back_emf_v_s_per_rad: p.ke_v_s_per_rad(),
            resistance_ohm: p.resistance_ohm,
            gear_ratio: p.gear_ratio,
        }
    }

    /// Budget lines for the start-up message: `"vcan0 63.2 %"`.
    pub fn budget_text(&self) -> String {
        match self.check_budget() {
            Ok(loads) => self
                .can
                .buses
                .iter()
                .zip(loads)
                .map(|(b, l)| format!("{} {:.1} %", b.iface, l.load * 100.0))
                .collect::<Vec<_>>()
                .join(", "),
            Err(e) => e,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Node {
    id: NodeId,
    slot: usize,
    link: MotorLink,
    scale: TorqueScale,
    /// The speed the back-EMF term is evaluated at (PROTOCOL §9.5).
    speed: SpeedPredictor,
    last_heartbeat_ns: Option<u64>,
    nmt: Option<NmtState>,
    emcy_faults: MotorFaultBits,
    state: Option<PowerState>,
    undefined_status: bool,
    rebooted: bool,
}

/// Counters beyond [`BusCounters`] (exit summary).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Cia402Stats {
    /// Leg RPDOs sent.
    pub rpdos_tx: u64,
    /// SYNCs sent.
    pub syncs_tx: u64,
    /// Master heartbeats sent.
    pub heartbeats_tx: u64,
    /// TPDO1 taken.
    pub answers: u64,
    /// TPDO1 missing at the feedback timeout (per drive and SYNC).
    pub timeouts: u64,
    /// TPDO1 after their SYNC's timeout.
    pub late: u64,
    /// TPDO1 before any SYNC (not taken).
    pub unsolicited: u64,
    /// TPDO2 received.
    pub tpdo2: u64,
    /// Sends refused with a full queue.
    pub queue_full: u64,
    /// EMCY received.
    pub emcy: u64,
    /// Fault resets sent (rising edges of bit 7), operator's and automatic.
    pub fault_resets: u64,
    /// Heartbeat losses (transitions).
    pub heartbeat_losses: u64,
    /// Drives that left Operation enabled by themselves (transitions).
    pub left_enabled: u64,
    /// Operator resets dropped: no command without enable within the window.
    pub resets_dropped: u64,
}

struct Bus<P> {
    iface: String,
    port: P,
    nodes: [Node; MOTORS_PER_LEG],
    power: LegPower,
    counters: BusCounters,
    bus_off: bool,
    passive: bool,
    last_master_hb_ns: u64,
    last_auto_reset_ns: Option<u64>,
    left_prev: u8,
}

/// The CiA 402 backend over ports `P` ([`SocketPort`] in the process).
pub struct Cia402Backend<P: CanPort> {
    settings: Cia402Settings,
    buses: Vec<Bus<P>>,
    master: NodeId,
    /// The daemon cycle of the last RPDO sent (the drives apply it on arrival).
    last_sent_cycle: Option<u64>,
    /// ... as of the latest SYNC: what its answers show applied.
    sync_cycle: Option<u64>,
    syncs: u64,
    judged: bool,
    sync_ns: u64,
    first_answer_ns: Option<u64>,
    sampled_ns: Option<u64>,
    started_ns: u64,
    stats: Cia402Stats,
    publish: bool,
    answered: Option<u64>,
    hb_lost_prev: u8,
    /// The operator's reset, pending since (ns).
    reset_requested_ns: Option<u64>,
    /// Per bus and slot: the drive's boot and configuration time (NMT reset to the last
    /// `TorqueScale` read), ns; measured at start ([`Cia402Backend::boot_times_ns`]).
    boot_ns: Vec<[u64; MOTORS_PER_LEG]>,
}

impl Cia402Backend<SocketPort> {
    /// Checks the budget, opens the sockets, boots and starts every drive (see the module
    /// documentation).
    pub fn open(settings: Cia402Settings) -> Result<Self, String> {
        settings.check_budget()?;
        let mut ports = Vec::new();
        for b in &settings.can.buses {
            ports.push(SocketPort::open_filtered(
                &b.iface,
                &cia402_filter_ids(&b.nodes),
            )?);
        }
        Self::with_ports(settings, ports)
    }
}

/// The leg's request from its three drives' commands: a brake (E-stop) quick-stops the leg, a
/// voltage enables it, all off disables it.
pub fn leg_request(drives: &[Drive]) -> LegRequest {
    if drives.iter().any(|d| matches!(d, Drive::Brake)) {
        LegRequest::QuickStop
    } else if drives.iter().any(|d| matches!(d, Drive::Voltage(_))) {
        LegRequest::Enable
    } else {
        LegRequest::Off
    }
}

impl<P: CanPort> Cia402Backend<P> {
    /// The backend over `ports` (one per bus, in order), after boot and NMT start.
    pub fn with_ports(settings: Cia402Settings, ports: Vec<P>) -> Result<Self, String> {
        settings.check_budget()?;
        if ports.len() != settings.can.buses.len() {
            return Err(format!(
                "{} ports for {} buses",
                ports.len(),
                settings.can.buses.len()
            ));
        }
        let master = NodeId::new(MASTER_NODE).ok_or("master node id")?;
        let placeholder = settings.scale(1, 1, 1);
        let speed = SpeedPredictor::new(
            settings.can.period_s,
            settings.plant.motor_side_inertia_kg_m2(),
            settings.plant.gear_ratio,
        );
        if !speed.is_valid() {
            return Err("can_cia402: period, motor inertia and gear must be positive".into());
        }
        let buses = settings
            .can
            .buses
            .iter()
            .zip(ports)
            .map(|(spec, port)| Bus {
                iface: spec.iface.clone(),
                port,
                nodes: core::array::from_fn(|k| Node {
                    id: spec.nodes[k],
                    slot: spec.first_slot + k,
                    link: MotorLink::default(),
                    scale: placeholder,
                    speed,
                    last_heartbeat_ns: None,
                    nmt: None,
                    emcy_faults: MotorFaultBits::empty(),
                    state: None,
                    undefined_status: false,
                    rebooted: false,
                }),
                power: LegPower::new(),
                counters: BusCounters::zeroed(),
                bus_off: false,
                passive: false,
                last_master_hb_ns: 0,
                last_auto_reset_ns: None,
                left_prev: 0,
            })
            .collect();
        let t = clock_ns();
        let mut b = Self {
            settings,
            buses,
            master,
            last_sent_cycle: None,
            sync_cycle: None,
            syncs: 0,
            judged: true,
            sync_ns: t,
            first_answer_ns: None,
            sampled_ns: None,
            started_ns: t,
            stats: Cia402Stats::default(),
            publish: false,
            answered: None,
            hb_lost_prev: 0,
            reset_requested_ns: None,
            boot_ns: Vec::new(),
        };
        b.boot()?;
        Ok(b)
    }

    fn boot(&mut self) -> Result<(), String> {
        // Before the first frame to any drive.
        self.settings.check_eds()?;
        for b in 0..self.buses.len() {
            for k in 0..MOTORS_PER_LEG {
                let node = self.buses[b].nodes[k].id;
                let iface = self.buses[b].iface.clone();
                let cfg = self
                    .settings
                    .boot_config(b, k)
                    .ok_or_else(|| format!("CAN {iface}: node {node}: slot {k} invalid"))?;
                let t0 = clock_ns();
                let mut boot = DriveBoot::new(
                    &cfg,
                    self.settings.boot_timeout_ns,
                    self.settings.sdo_timeout_ns,
                )
                .ok_or_else(|| format!("CAN {iface}: node {node}: slot {k} invalid"))?;
                self.run_boot(b, &mut boot)
                    .map_err(|e| format!("CAN {iface}: boot of node {node} failed: {e}"))?;
                let mut rated = [0u32; SCALE_READS.len()];
                for (v, r) in rated.iter_mut().zip(SCALE_READS) {
                    *v = self.sdo_read(b, node, r.address)?;
                }
                let [current, torque, max] = rated;
                let scale =
                    self.settings
                        .scale(current, torque, max.min(u32::from(u16::MAX)) as u16);
                scale.validate().map_err(|e| {
                    format!(
                        "CAN {iface}: node {node}: 0x6075 = {current} mA, 0x6076 = {torque} mN·m, 0x6072 = {max} ‰ with [plant]: {e}"
                    )
                })?;
                self.buses[b].nodes[k].scale = scale;
                if self.boot_ns.len() <= b {
                    self.boot_ns.push([0; MOTORS_PER_LEG]);
                }
                self.boot_ns[b][k] = clock_ns().saturating_sub(t0);
            }
        }
        for b in 0..self.buses.len() {
            for k in 0..MOTORS_PER_LEG {
                let id = self.buses[b].nodes[k].id;
                self.buses[b].nodes[k].nmt = None;
                self.nmt(b, NmtCommand::Start, id)
                    .map_err(|e| format!("CAN {}: NMT start: {e:?}", self.buses[b].iface))?;
            }
        }
        let t1 = clock_ns();
        self.send_master_heartbeats(t1, true);
        let deadline = t1 + START_WAIT_NS;
        loop {
            self.drain_all();
            let all = self
                .buses
                .iter()
                .all(|b| b.nodes.iter().all(|n| n.nmt == Some(NmtState::Operational)));
            let t = clock_ns();
            if all || t >= deadline {
                break;
            }
            self.send_master_heartbeats(t, false);
            poll_ports(
                self.buses.iter().map(|b| b.port.raw_fd()),
                (deadline - t).min(10_000_000),
            );
        }
        for bus in &self.buses {
            for n in &bus.nodes {
                if n.nmt != Some(NmtState::Operational) {
                    return Err(format!(
                        "CAN {}: node {} did not become operational after NMT start (state {:?})",
                        bus.iface, n.id, n.nmt
                    ));
                }
            }
        }
        self.started_ns = clock_ns();
        Ok(())
    }

    /// Runs one drive's [`DriveBoot`] over bus `b` to its end.
    fn run_boot(&mut self, b: usize, boot: &mut DriveBoot) -> Result<(), String> {
        let mut step = boot.poll(clock_ns());
        loop {
            match step {
                BootStep::Done => return Ok(()),
                BootStep::Failed { error, abort } => {
                    if let Some(f) = abort {
                        let _ = self.buses[b].port.send(&f);
                    }
                    return Err(error.to_string());
                }
                BootStep::Send(f) => {
                    self.buses[b]
                        .port
                        .send(&f)
                        .map_err(|e| format!("send: {e:?}"))?;
                    step = BootStep::Wait;
                    continue;
                }
                BootStep::Wait => {}
            }
            match self.buses[b].port.recv() {
                Ok(Some(RxFrame::Data(f))) => {
                    step = boot.on_frame(&f, clock_ns());
                    if let BootStep::Wait = step {
                        self.on_data(b, &f, clock_ns());
                        // A busy bus must not hold off the time-outs.
                        step = boot.poll(clock_ns());
                    }
                }
                Ok(Some(_)) => {}
                Ok(None) => {
                    poll_ports(core::iter::once(self.buses[b].port.raw_fd()), 1_000_000);
                    step = boot.poll(clock_ns());
                }
                Err(e) => return Err(format!("receive: {e:?}")),
            }
        }
    }

    /// One SDO upload at boot (at most 4 bytes, little-endian), the answer within the SDO
    /// time-out.
    fn sdo_read(&mut self, b: usize, node: NodeId, address: ObjectAddress) -> Result<u32, String> {
        let iface = self.buses[b].iface.clone();
        let mut client = SdoClient::new(node);
        let mut req = client
            .upload(address)
            .map_err(|e| format!("CAN {iface}: {e}"))?;
        loop {
            self.buses[b]
                .port
                .send(&req)
                .map_err(|e| format!("CAN {iface}: node {node}: send: {e:?}"))?;
            let since = clock_ns();
            let next = loop {
                match self.buses[b].port.recv() {
                    Ok(Some(RxFrame::Data(f))) => match client.on_frame(&f) {
                        SdoStep::Ignored => self.on_data(b, &f, clock_ns()),
                        other => break other,
                    },
                    Ok(Some(_)) => {}
                    Ok(None) => {
                        if clock_ns().saturating_sub(since) > self.settings.sdo_timeout_ns {
                            if let Some((e, abort)) = client.timeout() {
                                let _ = self.buses[b].port.send(&abort);
                                return Err(format!("CAN {iface}: {e}"));
                            }
                        }
                        poll_ports(core::iter::once(self.buses[b].port.raw_fd()), 1_000_000);
                    }
                    Err(e) => return Err(format!("CAN {iface}: receive: {e:?}")),
                }
            };
            match next {
                SdoStep::Send(f) => req = f,
                SdoStep::Done => {
                    return hiprehab_bus::canopen::le_u32(client.data()).ok_or_else(|| {
                        format!(
                            "CAN {iface}: node {node}: {address}: {} bytes, not 1..=4",
                            client.data().len()
                        )
                    })
                }
                SdoStep::Failed { error, abort } => {
                    if let Some(f) = abort {
                        let _ = self.buses[b].port.send(&f);
                    }
                    return Err(format!("CAN {iface}: {error}"));
                }
                SdoStep::Ignored => {}
            }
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

    /// The master's heartbeat on every bus when due (or `now`).
    fn send_master_heartbeats(&mut self, t: u64, now: bool) {
        let period = u64::from(HEARTBEAT_MS) * 1_000_000;
        let f = CanMessage::from(Heartbeat {
            node: self.master,
            state: NmtState::Operational,
        })
        .encode();
        for b in 0..self.buses.len() {
            if now || t.saturating_sub(self.buses[b].last_master_hb_ns) >= period {
                self.buses[b].last_master_hb_ns = t;
                if let Ok(true) = self.send_counted(b, &f) {
                    self.stats.heartbeats_tx += 1;
                }
            }
        }
    }

    /// The settings.
    pub fn settings(&self) -> &Cia402Settings {
        &self.settings
    }

    /// Counters beyond the bus counters.
    pub fn stats(&self) -> Cia402Stats {
        self.stats
    }

    /// The torque scale of the drive in shm slot `slot` (read at boot).
    pub fn scale(&self, slot: usize) -> Option<TorqueScale> {
        self.buses
            .iter()
            .flat_map(|b| b.nodes.iter())
            .find(|n| n.slot == slot)
            .map(|n| n.scale)
    }

    /// The last power state the drive in shm slot `slot` reported.
    pub fn power_state(&self, slot: usize) -> Option<PowerState> {
        self.buses
            .iter()
            .flat_map(|b| b.nodes.iter())
            .find(|n| n.slot == slot)
            .and_then(|n| n.state)
    }

    /// Each drive's boot and configuration time at start, ns: `(interface, node, ns)` in bus
    /// and slot order (for the start-up message; BENCHMARKS.md §4).
    pub fn boot_times_ns(&self) -> impl Iterator<Item = (&str, u8, u64)> + '_ {
        self.buses.iter().zip(&self.boot_ns).flat_map(|(b, t)| {
            b.nodes
                .iter()
                .zip(t)
                .map(move |(n, ns)| (b.iface.as_str(), n.id.get(), *ns))
        })
    }

    /// The operator's reset: the next controlword of every leg not enabled carries the rising
    /// edge of bit 7 (a Fault → Switch on disabled; never enables), and the latched "left
    /// Operation enabled" bits are cleared.
    pub fn request_fault_reset(&mut self) {
        for b in &mut self.buses {
            b.power.request_reset();
            self.stats.fault_resets += 1;
        }
    }

    /// The operator's reset at `now_ns` ([`MotorBackend::operator_reset`]): a
    /// [`Cia402Backend::request_fault_reset`] at the first command within
    /// [`crate::engine::ESTOP_RELEASE_WINDOW_NS`] that enables no leg, dropped after it (a
    /// reset never waits for a later disable).
    fn pending_reset(&mut self, cmd: &ValidatedCommand, now_ns: u64) {
        let Some(since) = self.reset_requested_ns else {
            return;
        };
        if now_ns.saturating_sub(since) > crate::engine::ESTOP_RELEASE_WINDOW_NS {
            self.reset_requested_ns = None;
            self.stats.resets_dropped += 1;
        } else if !cmd.drives().iter().any(|d| matches!(d, Drive::Voltage(_))) {
            self.reset_requested_ns = None;
            self.request_fault_reset();
        }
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

    fn drain_all(&mut self) {
        for b in 0..self.buses.len() {
            // Bounded: at most 64 frames per bus per drain.
            for _ in 0..64 {
                match self.buses[b].port.recv() {
                    Ok(Some(RxFrame::Data(f))) => self.on_data(b, &f, clock_ns()),
                    Ok(Some(RxFrame::Error { class, data })) => {
                        let bus = &mut self.buses[b];
                        apply_error_frame(
                            &mut bus.bus_off,
                            &mut bus.passive,
                            &mut bus.counters,
                            class,
                            data,
                        );
                    }
                    Ok(Some(RxFrame::Other)) => {}
                    Ok(None) => break,
                    Err(_) => {
                        add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
                        break;
                    }
                }
            }
        }
    }

    fn on_data(&mut self, b: usize, f: &CanFrame, t: u64) {
        let Some(cob) = classify(f.id) else {
            add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
            return;
        };
        let node_of = |id: NodeId, bus: &Bus<P>| bus.nodes.iter().position(|n| n.id == id);
        match cob {
            Cob::Tpdo(1, id) => {
                let Some(k) = node_of(id, &self.buses[b]) else {
                    return;
                };
                let Some(pdo) = DriveTpdo1::decode(f) else {
                    add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
                    return;
                };
                if self.syncs == 0 {
                    self.stats.unsolicited += 1;
                    return;
                }
                self.stats.answers += 1;
                if self.judged {
                    self.stats.late += 1;
                }
                self.first_answer_ns.get_or_insert(t);
                let bus = &mut self.buses[b];
                let undefined = bus.power.on_status(k, pdo.statusword).is_err();
                if undefined {
                    add_wrapping(&mut bus.counters.rx_errors, 1);
                }
                let node = &mut bus.nodes[k];
                node.undefined_status = undefined;
                node.state = pdo.statusword.state();
                let powered = matches!(
                    node.state,
                    Some(PowerState::OperationEnabled) | Some(PowerState::QuickStopActive)
                );
                let fb = hiprehab_bus::WireFeedback {
                    encoder_counts: pdo.position_counts,
                    current_ma: 0,
                    status: if powered {
                        DriveStatus::ENABLED
                    } else {
                        DriveStatus::EMPTY
                    },
                };
                let units = self.settings.can.units;
                let period = self.settings.can.period_s;
                let cycle = self.sync_cycle.unwrap_or(0);
                if node
                    .link
                    .on_sample(&units, &fb, self.syncs, cycle, t, period)
                {
                    node.link.current_a = node.scale.current_actual_a(pdo.current_permille);
                }
            }
            Cob::Tpdo(2, _) => {
                if DriveTpdo2::decode(f).is_some() {
                    self.stats.tpdo2 += 1;
                } else {
                    add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
                }
            }
            Cob::Heartbeat(id) => {
                let Some(k) = node_of(id, &self.buses[b]) else {
                    return;
                };
                let Some(state) = (f.len == 1).then(|| NmtState::from_u8(f.data[0])).flatten()
                else {
                    add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
                    return;
                };
                let running = self.syncs > 0;
                let bus = &mut self.buses[b];
                let node = &mut bus.nodes[k];
                node.last_heartbeat_ns = Some(t);
                node.nmt = Some(state);
                if state == NmtState::BootUp && running {
                    // Rebooted: its configuration is gone (not redone at run time).
                    node.rebooted = true;
                    node.state = None;
                    bus.power.forget(k);
                }
            }
            Cob::Emcy(id) => {
                let Some(k) = node_of(id, &self.buses[b]) else {
                    return;
                };
                if f.len < 2 {
                    add_wrapping(&mut self.buses[b].counters.rx_errors, 1);
                    return;
                }
                self.stats.emcy += 1;
                let code = EmcyCode(u16::from_le_bytes([f.data[0], f.data[1]]));
                match cia402_emcy_faults(code) {
                    Some(bits) if bits.is_empty() => {
                        self.buses[b].nodes[k].emcy_faults = MotorFaultBits::empty()
                    }
                    Some(bits) => self.buses[b].nodes[k].emcy_faults |= bits,
                    None => add_wrapping(&mut self.buses[b].counters.dropped_frames, 1),
                }
            }
            _ => {}
        }
    }

    fn heartbeat_lost(&self, node: &Node, t: u64) -> bool {
        t.saturating_sub(node.last_heartbeat_ns.unwrap_or(self.started_ns))
            > self.settings.can.heartbeat_timeout_ns
    }

    fn send_counted(&mut self, b: usize, f: &CanFrame) -> Result<bool, BackendError> {
        let bus = &mut self.buses[b];
        send_counted(
            &mut bus.port,
            f,
            &mut bus.counters,
            &mut self.stats.queue_full,
        )
    }

    /// The automatic fault reset of §2.8's guarding recovery: every drive of the leg that is in
    /// Fault is so only by its own command watchdog, the leg is commanded off, nothing is
    /// latched as having left Operation enabled.
    fn auto_reset_due(&self, b: usize, request: LegRequest, t: u64) -> bool {
        let bus = &self.buses[b];
        let faulted = bus
            .nodes
            .iter()
            .filter(|n| n.state == Some(PowerState::Fault));
        let mut any = false;
        for n in faulted {
            any = true;
            if !n
                .emcy_faults
                .difference(motor_fault::COMMAND_TIMEOUT)
                .is_empty()
                || n.emcy_faults.is_empty()
            {
                return false;
            }
        }
        any && request == LegRequest::Off
            && bus.power.left_enabled() == 0
            && bus
                .last_auto_reset_ns
                .is_none_or(|l| t.saturating_sub(l) >= RECOVERY_PERIOD_NS)
    }
}

impl<P: CanPort> MotorBackend for Cia402Backend<P> {
    fn name(&self) -> &'static str {
        "can_cia402"
    }

    fn backend_id(&self) -> u32 {
        backend::SOCKETCAN
    }

    fn write(&mut self, cmd: &ValidatedCommand, now_ns: u64) -> Result<(), BackendError> {
        self.drain_all();
        self.pending_reset(cmd, now_ns);
        let t = now_ns.max(self.started_ns);
        self.send_master_heartbeats(t, false);
        let rated = self.settings.plant.rated_voltage_v;
        let mut result = Ok(());
        for b in 0..self.buses.len() {
            let stop_leg = self.buses[b].bus_off
                || self.buses[b]
                    .nodes
                    .iter()
                    .any(|n| self.heartbeat_lost(n, t) || n.rebooted);
            let mut drives = [Drive::Off; MOTORS_PER_LEG];
            for (k, d) in drives.iter_mut().enumerate() {
                if !stop_leg {
                    *d = cmd.drive(self.buses[b].nodes[k].slot);
                }
            }
            let request = leg_request(&drives);
            if self.auto_reset_due(b, request, t) {
                self.buses[b].power.request_reset();
                self.buses[b].last_auto_reset_ns = Some(t);
                self.stats.fault_resets += 1;
            }
            let mut torque = [0i16; MOTORS_PER_LEG];
            for k in 0..MOTORS_PER_LEG {
                let node = &mut self.buses[b].nodes[k];
                let omega = node
                    .speed
                    .joint_velocity_rad_s(node.link.sample, node.link.velocity_rad_s);
                let (tq, saturated) = match (request, drives[k]) {
                    (LegRequest::Enable, Drive::Voltage(v)) => {
                        let clamped = v.clamp(-rated, rated);
                        let (tq, cut) = node.scale.volts_to_target_torque(clamped, omega);
                        (tq, cut || v.abs() > rated)
                    }
                    _ => (0, false),
                };
                torque[k] = tq;
                node.link.commanded = match request {
                    LegRequest::Enable => drives[k],
                    LegRequest::QuickStop => Drive::Brake,
                    LegRequest::Off => Drive::Off,
                };
                node.link.saturated = saturated;
            }
            let bus = &mut self.buses[b];
            let controlword = bus.power.controlword(request);
            if controlword != Controlword::CMD_ENABLE_OPERATION {
                // Not (yet, or any more) enable operation: the leg's drives get no torque, even for
                // the cycle in which one of them left Operation enabled by itself (EMCY, fault)
                // while the daemon still commands Enable.
                torque = [0; MOTORS_PER_LEG];
            }
            for (node, &tq) in bus.nodes.iter_mut().zip(&torque) {
                node.speed.commanded(node.scale.torque_nm(tq));
            }
            let f = LegRpdo {
                controlword,
                torque_permille: torque,
            }
            .encode(bus.nodes[0].id);
            match self.send_counted(b, &f) {
                Ok(true) => {
                    self.stats.rpdos_tx += 1;
                    self.last_sent_cycle = Some(cmd.cycle());
                }
                Ok(false) => {}
                Err(e) => result = Err(e),
            }
        }
        result
    }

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
        for bus in &mut self.buses {
            for node in &mut bus.nodes {
                node.speed.on_sync(self.syncs);
            }
        }
        self.judged = false;
        self.sync_ns = now_ns;
        self.sync_cycle = self.last_sent_cycle;
        self.first_answer_ns = None;
        result
    }

    fn sample_time_ns(&self) -> Option<u64> {
        self.sampled_ns
    }

    fn operator_reset(&mut self, now_ns: u64) {
        self.reset_requested_ns = Some(now_ns);
    }

    fn read(&mut self, now_ns: u64, out: &mut MotorFeedback) -> Result<(), BackendError> {
        let deadline = self
            .sync_ns
            .saturating_add(self.settings.can.feedback_timeout_ns);
        let answered = |n: &Node, sample: u64| n.link.fresh && n.link.sample == Some(sample);
        self.drain_all();
        if self.syncs > 0 && !self.judged {
            self.judged = true;
            loop {
                self.drain_all();
                let s = self.syncs;
                if self
                    .buses
                    .iter()
                    .all(|b| b.nodes.iter().all(|n| answered(n, s)))
                {
                    break;
                }
                let t = clock_ns().max(now_ns);
                if t >= deadline {
                    break;
                }
                poll_ports(self.buses.iter().map(|b| b.port.raw_fd()), deadline - t);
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
                let wire_end = self
                    .sync_ns
                    .saturating_add(self.settings.can.sync_wire_ns());
                self.sampled_ns = Some(wire_end.min(first).max(self.sync_ns));
            }
        }
        let t = clock_ns().max(now_ns);
        let mut missing = 0u8;
        let mut hb_lost = 0u8;
        let mut bus_fault = false;
        for bi in 0..self.buses.len() {
            let left = self.buses[bi].power.left_enabled();
            let new_left = left & !self.buses[bi].left_prev;
            self.stats.left_enabled += u64::from(new_left.count_ones());
            self.buses[bi].left_prev = left;
            let bus = &self.buses[bi];
            let bus_bits = if bus.bus_off || bus.passive {
                motor_fault::COMM_TIMEOUT
            } else {
                MotorFaultBits::empty()
            };
            bus_fault |= !bus_bits.is_empty();
            for (k, n) in bus.nodes.iter().enumerate() {
                let lost_hb = self.heartbeat_lost(n, t);
                let lost = n.link.is_lost(
                    t,
                    self.started_ns,
                    self.settings.can.link_timeout_ns,
                    self.settings.can.link_timeout_misses,
                );
                if lost_hb {
                    hb_lost |= 1 << n.slot;
                }
                if lost || lost_hb || n.rebooted {
                    missing |= 1 << n.slot;
                }
                let online = !(lost || lost_hb || n.rebooted) && bus_bits.is_empty();
                let mut s = n.link.state(online);
                let faulted = matches!(
                    n.state,
                    Some(PowerState::Fault) | Some(PowerState::FaultReactionActive)
                );
                let mut bits = n.emcy_faults | bus_bits;
                if faulted && n.emcy_faults.is_empty() {
                    bits |= motor_fault::DRIVER;
                }
                if left & (1 << k) != 0 || n.undefined_status {
                    bits |= motor_fault::DRIVER;
                }
                if n.rebooted {
                    bits |= motor_fault::DRIVER | motor_fault::COMM_TIMEOUT;
                }
                if lost_hb {
                    bits |= motor_fault::COMM_TIMEOUT;
                }
                s.fault |= bits;
                out.motors[n.slot] = s;
            }
        }
        if hb_lost & !self.hb_lost_prev != 0 {
            self.stats.heartbeat_losses += u64::from((hb_lost & !self.hb_lost_prev).count_ones());
        }
        self.hb_lost_prev = hb_lost;
        for bi in 0..self.buses.len() {
            for k in 0..MOTORS_PER_LEG {
                let slot = self.buses[bi].nodes[k].slot;
                if hb_lost & (1 << slot) != 0 {
                    self.buses[bi].power.forget(k);
                }
            }
        }
        out.supply_voltage_v = 0.0;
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
        let ifaces: Vec<&str> = self.buses.iter().map(|b| b.iface.as_str()).collect();
        Some(format!(
            "CAN CiA 402 {}: {} RPDO sent, {} SYNC sent, {} master heartbeats, {} TPDO1 received, \
             {} answers missing in time ({} late, {} unsolicited), {} TPDO2, {} ENOBUFS, {} EMCY, \
             {} fault resets ({} operator resets dropped), {} left Operation enabled, {} heartbeat losses; bus counters rx {} \
             tx {} dropped {} bus-off {}",
            ifaces.join(", "),
            s.rpdos_tx,
            s.syncs_tx,
            s.heartbeats_tx,
            s.answers,
            s.timeouts,
            s.late,
            s.unsolicited,
            s.tpdo2,
            s.queue_full,
            s.emcy,
            s.fault_resets,
            s.resets_dropped,
            s.left_enabled,
            s.heartbeat_losses,
            c.rx_errors,
            c.tx_errors,
            c.dropped_frames,
            c.bus_off_count,
        ))
    }
}
