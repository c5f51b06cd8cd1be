//! `--profile cia402`: the drives of one bus as CiA 402 servo drives (docs/PROTOCOL.md §9), one
//! node per motor of a leg, on the core plant through the [`Rig`].
//!
//! Pure: frames in, frames out; the process ([`crate::run`]) moves them to and from the socket.
//!
//! * **CiA 301**: boot-up message, then pre-operational; heartbeat producer `0x1017` (default
//!   100 ms, 0 = off); NMT start / stop / pre-operational / reset node (the object dictionary
//!   back to its defaults) / reset communication; an SDO server ([`SdoServer`], expedited and
//!   segmented) on the object dictionary below, with the CiA 301 abort codes for a missing
//!   object or sub-index, a read-only object, a wrong length, an invalid value, an object that
//!   cannot be mapped, a mapping longer than 64 bits, and a mapping changed while it is valid.
//! * **PDOs as the master maps them**: RPDO1 (`0x1400`/`0x1600`; the mapped objects written on
//!   arrival, dummies skipped — transmission type 255 applies at once, 0..=240 at the next SYNC)
//!   and TPDO1/TPDO2 (`0x1800`/`0x1A00`, `0x1801`/`0x1A01`; transmission type *n* in 1..=240:
//!   sampled and sent at every *n*th SYNC). A PDO with bit 31 of its COB-ID set is not valid.
//! * **CiA 402**: the power state machine ([`PowerState::next`]) on every controlword; the output
//!   stage only in Operation enabled; quick stop brakes the motor (phases shorted) until it
//!   stands, then Switch on disabled; a fault (injected over-current, over-temperature, EMCY
//!   injection, deadline or heartbeat loss with `0x6007` = 1) → Fault reaction active → Fault
//!   (output off), cleared only by a rising edge of controlword bit 7 when the rig reports no
//!   fault left (then EMCY `0x0000`).
//! * **Cyclic synchronous torque** (`0x6060` = 10, the only mode it supports: `0x6502` says so and
//!   any other value is aborted with `0x06090030`): the drive's current loop is modelled as
//!   ideal: for a target torque τ (‰ of
//!   `0x6076`) it applies `u = R · τ / k_t + k_e · ω_m` (clamped to the rated voltage) to the
//!   plant, recomputed on every RPDO and SYNC — the inverse of the master's
//!   [`TorqueScale::volts_to_target_torque`].
//! * **The drive's own watchdogs**: RPDO deadline monitoring (`0x1400:05`, ms: no RPDO for that
//!   long while operational → EMCY `0x8250`) and the heartbeat consumer (`0x1016:01` =
//!   master node << 16 | ms → EMCY `0x8130`), each acted on by the abort connection option code
//!   `0x6007` (0 nothing, 1 fault, 2 disable voltage, 3 quick stop).
//! * **Fault injection** ([`Cia402Faults`]): an SDO abort on writes of one index, a slow boot,
//!   missed SYNCs, an EMCY with a fault, heartbeat loss, bus-off (the node stops sending and
//!   receiving).

use hiprehab_bus::can::{
    decode, CanFrame, CanMessage, EmcyCode, Emergency, ErrorRegister, Heartbeat, NmtCommand,
    NmtState, NodeId, NodeSet, COB_HEARTBEAT, COB_NMT, COB_RPDO1, COB_SYNC, COB_TPDO1, COB_TPDO2,
};
use hiprehab_bus::canopen::{
    classify, Cob, EmcyClass, ObjectAddress, ObjectDictionary, PdoMapping, SdoAbortCode, SdoServer,
    COB_SDO_RX,
};
use hiprehab_bus::cia402::{
    Controlword, OperationMode, PowerState, Statusword, TorqueScale, OBJ_ABORT_CONNECTION,
    OBJ_CONTROLWORD, OBJ_CURRENT_ACTUAL, OBJ_ERROR_CODE, OBJ_INTERPOLATION_PERIOD, OBJ_MAX_TORQUE,
    OBJ_MODES_DISPLAY, OBJ_MODES_OF_OPERATION, OBJ_POSITION_ACTUAL, OBJ_RATED_CURRENT,
    OBJ_RATED_TORQUE, OBJ_STATUSWORD, OBJ_SUPPORTED_MODES, OBJ_TARGET_TORQUE, OBJ_TARGET_VELOCITY,
    OBJ_TORQUE_ACTUAL, OBJ_VELOCITY_ACTUAL,
};
use hiprehab_bus::{DriveMode, WireCommand};

use crate::can_drives::CanDriveStats;
use crate::inject::{Injector, Verdict};
use crate::rig::Rig;

/// `0x1000` device type: CiA 402 (profile 402 = 0x0192), servo drive (type 0x02).
pub const DEVICE_TYPE: u32 = 0x0002_0192;
/// `0x1008` manufacturer device name.
pub const DEVICE_NAME: &[u8] = b"hiprehab-emulator CiA 402";
/// Default heartbeat producer time `0x1017`, ms.
pub const DEFAULT_HEARTBEAT_MS: u16 = 100;
/// A quick stop ends (Switch on disabled) when the joint is slower than this, rad/s.
pub const STANDSTILL_RAD_S: f64 = 0.01;

/// Injected faults of the CiA 402 drives.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Cia402Faults {
    /// Every SDO write of this index is aborted with `0x06090030` (invalid value).
    pub sdo_abort_index: Option<u16>,
    /// The boot-up message comes this long after power-up / reset, ms.
    pub boot_delay_ms: u64,
    /// Every this many-th SYNC is not received (no TPDO answers it); 0 = none.
    pub miss_sync_every: u32,
    /// SYNCs are missed (`miss_sync_every`) only from this many seconds after start; `None`:
    /// from the start.
    pub miss_sync_after_s: Option<f64>,
    /// EMCY `0x1000` (generic) with a fault on this rig motor this many seconds after start.
    pub emcy: Option<(usize, f64)>,
    /// Heartbeats stop this many seconds after start (every node of the bus).
    pub heartbeat_stop_after_s: Option<f64>,
    /// Bus-off this many seconds after start: the nodes neither send nor receive any more.
    pub bus_off_after_s: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Pdo {
    cob_id: u32,
    transmission: u8,
    event_timer_ms: u16,
    count: u8,
    map: [u32; 8],
}

impl Pdo {
    fn valid(&self) -> bool {
        self.cob_id & 0x8000_0000 == 0
    }
    fn id(&self) -> u16 {
        (self.cob_id & 0x7FF) as u16
    }
    fn entries(&self) -> impl Iterator<Item = PdoMapping> + '_ {
        self.map
            .iter()
            .take(usize::from(self.count))
            .map(|&r| PdoMapping::from_raw(r))
    }
}

/// The object dictionary of one drive (the values the SDO server and the PDOs read and write).
#[derive(Debug, Clone)]
struct Od {
    node: NodeId,
    error_register: u8,
    heartbeat_ms: u16,
    consumer: u32,
    rpdo: Pdo,
    tpdo: [Pdo; 2],
    controlword: u16,
    statusword: u16,
    abort_connection: i16,
    error_code: u16,
    mode: i8,
    target_torque: i16,
    target_velocity: i32,
    max_torque: u16,
    rated_current_ma: u32,
    rated_torque_mnm: u32,
    interpolation: (u8, i8),
    position: i32,
    velocity: i32,
    torque_actual: i16,
    current_actual: i16,
    sdo_abort_index: Option<u16>,
    /// Objects written by the last RPDO (a controlword to act on).
    rpdo_written: bool,
}

const ABORT_INVALID: SdoAbortCode = SdoAbortCode::INVALID_VALUE;

impl Od {
    fn defaults(node: NodeId, scale: &TorqueScale, sdo_abort_index: Option<u16>) -> Self {
        let n = u32::from(node.get());
        Self {
            node,
            error_register: 0,
            heartbeat_ms: DEFAULT_HEARTBEAT_MS,
            consumer: 0,
            rpdo: Pdo {
                cob_id: u32::from(COB_RPDO1) + n,
                transmission: 255,
                event_timer_ms: 0,
                count: 0,
                map: [0; 8],
            },
            tpdo: [
                Pdo {
                    cob_id: u32::from(COB_TPDO1) + n,
                    transmission: 1,
                    event_timer_ms: 0,
                    count: 0,
                    map: [0; 8],
                },
                Pdo {
                    cob_id: 0x8000_0000 | (u32::from(COB_TPDO2) + n),
                    transmission: 1,
                    event_timer_ms: 0,
                    count: 0,
                    map: [0; 8],
                },
            ],
            controlword: 0,
            statusword: PowerState::SwitchOnDisabled.statusword_bits(false),
            abort_connection: 1,
            error_code: 0,
            mode: 0,
            target_torque: 0,
            target_velocity: 0,
            max_torque: scale.max_torque_permille,
            rated_current_ma: scale.rated_current_ma,
            rated_torque_mnm: scale.rated_torque_mnm,
            interpolation: (1, -3),
            position: 0,
            velocity: 0,
            torque_actual: 0,
            current_actual: 0,
            sdo_abort_index,
            rpdo_written: false,
        }
    }

    /// Size in bytes and whether the object is mappable into an RPDO (`Some(true)`) / TPDO
    /// (`Some(false)`); `None`: not mappable.
    fn pdo_kind(a: ObjectAddress) -> Option<(u8, bool)> {
        match (a.index, a.sub) {
            (OBJ_CONTROLWORD, 0) => Some((16, true)),
            (OBJ_TARGET_TORQUE, 0) => Some((16, true)),
            (OBJ_TARGET_VELOCITY, 0) => Some((32, true)),
            (OBJ_STATUSWORD, 0) => Some((16, false)),
            (OBJ_POSITION_ACTUAL, 0) => Some((32, false)),
            (OBJ_VELOCITY_ACTUAL, 0) => Some((32, false)),
            (OBJ_TORQUE_ACTUAL, 0) => Some((16, false)),
            (OBJ_CURRENT_ACTUAL, 0) => Some((16, false)),
            (OBJ_MODES_DISPLAY, 0) => Some((8, false)),
            _ => None,
        }
    }

    fn check_mapping(raw: u32, rx: bool) -> Result<(), SdoAbortCode> {
        let e = PdoMapping::from_raw(raw);
        if e.is_dummy() {
            return if rx && matches!(e.bits, 8 | 16 | 32) {
                Ok(())
            } else {
                Err(SdoAbortCode::NOT_MAPPABLE)
            };
        }
        match Self::pdo_kind(e.address) {
            Some((bits, is_rx)) if is_rx == rx && bits == e.bits => Ok(()),
            Some(_) | None if Self::exists(e.address) => Err(SdoAbortCode::NOT_MAPPABLE),
            _ => Err(SdoAbortCode::NO_OBJECT),
        }
    }

    fn exists(a: ObjectAddress) -> bool {
        let mut tmp = Od::defaults(
            NodeId::new(1).unwrap_or_else(|| unreachable!()),
            &TorqueScale {
                rated_torque_mnm: 1,
                rated_current_ma: 1,
                max_torque_permille: 1,
                torque_constant_nm_per_a: 1.0,
                back_emf_v_s_per_rad: 1.0,
                resistance_ohm: 1.0,
                gear_ratio: 1.0,
            },
            None,
        );
        let mut buf = [0u8; 64];
        tmp.read(a, &mut buf).is_ok()
    }

    fn write_map(pdo: &mut Pdo, sub: u8, data: &[u8], rx: bool) -> Result<(), SdoAbortCode> {
        if sub == 0 {
            let n = *data.first().ok_or(SdoAbortCode::LENGTH_MISMATCH)?;
            if data.len() != 1 {
                return Err(SdoAbortCode::LENGTH_MISMATCH);
            }
            if n > 8 {
                return Err(SdoAbortCode::VALUE_TOO_HIGH);
            }
            if pdo.valid() {
                return Err(SdoAbortCode::DEVICE_STATE);
            }
            let mut bits = 0u32;
            for &raw in pdo.map.iter().take(usize::from(n)) {
                Self::check_mapping(raw, rx)?;
                bits += raw & 0xFF;
            }
            if bits > 64 {
                return Err(SdoAbortCode::PDO_TOO_LONG);
            }
            pdo.count = n;
            return Ok(());
        }
        if sub > 8 {
            return Err(SdoAbortCode::NO_SUB_INDEX);
        }
        let raw = u32_of(data)?;
        if pdo.count != 0 || pdo.valid() {
            return Err(SdoAbortCode::DEVICE_STATE);
        }
        Self::check_mapping(raw, rx)?;
        pdo.map[usize::from(sub - 1)] = raw;
        Ok(())
    }

    fn write_comm(pdo: &mut Pdo, sub: u8, data: &[u8]) -> Result<(), SdoAbortCode> {
        match sub {
            1 => {
                let v = u32_of(data)?;
                // Only the 11-bit id and the valid bit; the id may change only while invalid.
                if v & 0x7FFF_F800 != 0 {
                    return Err(ABORT_INVALID);
                }
                if pdo.valid() && v & 0x8000_0000 == 0 && (v & 0x7FF) != u32::from(pdo.id()) {
                    return Err(ABORT_INVALID);
                }
                pdo.cob_id = v;
            }
            2 => {
                let t = u8_of(data)?;
                if (241..=253).contains(&t) || t == 0 {
                    return Err(ABORT_INVALID);
                }
                pdo.transmission = t;
            }
            5 => pdo.event_timer_ms = u16_of(data)?,
            0 | 3 => return Err(SdoAbortCode::READ_ONLY),
            _ => return Err(SdoAbortCode::NO_SUB_INDEX),
        }
        Ok(())
    }
}

fn u8_of(d: &[u8]) -> Result<u8, SdoAbortCode> {
    match d {
        [a] => Ok(*a),
        _ => Err(SdoAbortCode::LENGTH_MISMATCH),
    }
}
fn u16_of(d: &[u8]) -> Result<u16, SdoAbortCode> {
    match d {
        [a, b] => Ok(u16::from_le_bytes([*a, *b])),
        _ => Err(SdoAbortCode::LENGTH_MISMATCH),
    }
}
fn u32_of(d: &[u8]) -> Result<u32, SdoAbortCode> {
    match d {
        [a, b, c, e] => Ok(u32::from_le_bytes([*a, *b, *c, *e])),
        _ => Err(SdoAbortCode::LENGTH_MISMATCH),
    }
}

fn put(out: &mut [u8], bytes: &[u8]) -> Result<usize, SdoAbortCode> {
    out.get_mut(..bytes.len())
        .ok_or(SdoAbortCode::OUT_OF_MEMORY)?
        .copy_from_slice(bytes);
    Ok(bytes.len())
}

impl ObjectDictionary for Od {
    fn read(&mut self, a: ObjectAddress, out: &mut [u8]) -> Result<usize, SdoAbortCode> {
        let pdo_comm = |p: &Pdo, sub: u8, out: &mut [u8]| match sub {
            0 => put(out, &[5]),
            1 => put(out, &p.cob_id.to_le_bytes()),
            2 => put(out, &[p.transmission]),
            3 => put(out, &0u16.to_le_bytes()),
            5 => put(out, &p.event_timer_ms.to_le_bytes()),
            _ => Err(SdoAbortCode::NO_SUB_INDEX),
        };
        let pdo_map = |p: &Pdo, sub: u8, out: &mut [u8]| match sub {
            0 => put(out, &[p.count]),
            1..=8 => put(out, &p.map[usize::from(sub - 1)].to_le_bytes()),
            _ => Err(SdoAbortCode::NO_SUB_INDEX),
        };
        let only0 = |sub: u8| {
            if sub == 0 {
                Ok(())
            } else {
                Err(SdoAbortCode::NO_SUB_INDEX)
            }
        };
        match a.index {
            0x1000 => only0(a.sub).and_then(|()| put(out, &DEVICE_TYPE.to_le_bytes())),
            0x1001 => only0(a.sub).and_then(|()| put(out, &[self.error_register])),
            0x1008 => only0(a.sub).and_then(|()| put(out, DEVICE_NAME)),
            0x1016 => match a.sub {
                0 => put(out, &[1]),
                1 => put(out, &self.consumer.to_le_bytes()),
                _ => Err(SdoAbortCode::NO_SUB_INDEX),
            },
            0x1017 => only0(a.sub).and_then(|()| put(out, &self.heartbeat_ms.to_le_bytes())),
            0x1018 => match a.sub {
                0 => put(out, &[1]),
                1 => put(out, &0x0000_0DEDu32.to_le_bytes()),
                _ => Err(SdoAbortCode::NO_SUB_INDEX),
            },
            0x1400 => pdo_comm(&self.rpdo, a.sub, out),
            0x1600 => pdo_map(&self.rpdo, a.sub, out),
            0x1800 | 0x1801 => pdo_comm(&self.tpdo[usize::from(a.index - 0x1800)], a.sub, out),
            0x1A00 | 0x1A01 => pdo_map(&self.tpdo[usize::from(a.index - 0x1A00)], a.sub, out),
            OBJ_ERROR_CODE => only0(a.sub).and_then(|()| put(out, &self.error_code.to_le_bytes())),
            OBJ_CONTROLWORD => {
                only0(a.sub).and_then(|()| put(out, &self.controlword.to_le_bytes()))
            }
            OBJ_STATUSWORD => only0(a.sub).and_then(|()| put(out, &self.statusword.to_le_bytes())),
            OBJ_ABORT_CONNECTION => {
                only0(a.sub).and_then(|()| put(out, &self.abort_connection.to_le_bytes()))
            }
            OBJ_MODES_OF_OPERATION => {
                only0(a.sub).and_then(|()| put(out, &self.mode.to_le_bytes()))
            }
            OBJ_MODES_DISPLAY => only0(a.sub).and_then(|()| put(out, &self.mode.to_le_bytes())),
            OBJ_POSITION_ACTUAL => {
                only0(a.sub).and_then(|()| put(out, &self.position.to_le_bytes()))
            }
            OBJ_VELOCITY_ACTUAL => {
                only0(a.sub).and_then(|()| put(out, &self.velocity.to_le_bytes()))
            }
            OBJ_TARGET_TORQUE => {
                only0(a.sub).and_then(|()| put(out, &self.target_torque.to_le_bytes()))
            }
            OBJ_MAX_TORQUE => only0(a.sub).and_then(|()| put(out, &self.max_torque.to_le_bytes())),
            OBJ_RATED_CURRENT => {
                only0(a.sub).and_then(|()| put(out, &self.rated_current_ma.to_le_bytes()))
            }
            OBJ_RATED_TORQUE => {
                only0(a.sub).and_then(|()| put(out, &self.rated_torque_mnm.to_le_bytes()))
            }
            OBJ_TORQUE_ACTUAL => {
                only0(a.sub).and_then(|()| put(out, &self.torque_actual.to_le_bytes()))
            }
            OBJ_CURRENT_ACTUAL => {
                only0(a.sub).and_then(|()| put(out, &self.current_actual.to_le_bytes()))
            }
            OBJ_INTERPOLATION_PERIOD => match a.sub {
                0 => put(out, &[2]),
                1 => put(out, &[self.interpolation.0]),
                2 => put(out, &self.interpolation.1.to_le_bytes()),
                _ => Err(SdoAbortCode::NO_SUB_INDEX),
            },
            OBJ_TARGET_VELOCITY => {
                only0(a.sub).and_then(|()| put(out, &self.target_velocity.to_le_bytes()))
            }
            OBJ_SUPPORTED_MODES => only0(a.sub).and_then(|()| {
                let m = OperationMode::CyclicSyncTorque.supported_bit();
                put(out, &m.to_le_bytes())
            }),
            _ => Err(SdoAbortCode::NO_OBJECT),
        }
    }

    fn write(&mut self, a: ObjectAddress, data: &[u8]) -> Result<(), SdoAbortCode> {
        if self.sdo_abort_index == Some(a.index) {
            return Err(ABORT_INVALID);
        }
        let only0 = |sub: u8| {
            if sub == 0 {
                Ok(())
            } else {
                Err(SdoAbortCode::NO_SUB_INDEX)
            }
        };
        match a.index {
            0x1000 | 0x1001 | 0x1008 | 0x1018 | OBJ_STATUSWORD | OBJ_ERROR_CODE
            | OBJ_MODES_DISPLAY | OBJ_POSITION_ACTUAL | OBJ_VELOCITY_ACTUAL | OBJ_TORQUE_ACTUAL
            | OBJ_CURRENT_ACTUAL | OBJ_SUPPORTED_MODES | OBJ_RATED_CURRENT | OBJ_RATED_TORQUE => {
                let mut buf = [0u8; 64];
                self.read(a, &mut buf)?;
                Err(SdoAbortCode::READ_ONLY)
            }
            0x1016 => match a.sub {
                1 => {
                    self.consumer = u32_of(data)?;
                    Ok(())
                }
                0 => Err(SdoAbortCode::READ_ONLY),
                _ => Err(SdoAbortCode::NO_SUB_INDEX),
            },
            0x1017 => {
                only0(a.sub)?;
                self.heartbeat_ms = u16_of(data)?;
                Ok(())
            }
            0x1400 => Od::write_comm(&mut self.rpdo, a.sub, data),
            0x1600 => Od::write_map(&mut self.rpdo, a.sub, data, true),
            0x1800 | 0x1801 => {
                Od::write_comm(&mut self.tpdo[usize::from(a.index - 0x1800)], a.sub, data)
            }
            0x1A00 | 0x1A01 => Od::write_map(
                &mut self.tpdo[usize::from(a.index - 0x1A00)],
                a.sub,
                data,
                false,
            ),
            OBJ_CONTROLWORD => {
                only0(a.sub)?;
                self.controlword = u16_of(data)?;
                self.rpdo_written = true;
                Ok(())
            }
            OBJ_ABORT_CONNECTION => {
                only0(a.sub)?;
                let v = u16_of(data)? as i16;
                if !(0..=3).contains(&v) {
                    return Err(ABORT_INVALID);
                }
                self.abort_connection = v;
                Ok(())
            }
            OBJ_MODES_OF_OPERATION => {
                only0(a.sub)?;
                let m = u8_of(data)? as i8;
                if OperationMode::from_code(m) != Some(OperationMode::CyclicSyncTorque) {
                    return Err(ABORT_INVALID);
                }
                self.mode = m;
                Ok(())
            }
            OBJ_TARGET_TORQUE => {
                only0(a.sub)?;
                self.target_torque = u16_of(data)? as i16;
                Ok(())
            }
            OBJ_TARGET_VELOCITY => {
                only0(a.sub)?;
                self.target_velocity = u32_of(data)? as i32;
                Ok(())
            }
            OBJ_MAX_TORQUE => {
                only0(a.sub)?;
                self.max_torque = u16_of(data)?;
                Ok(())
            }
            OBJ_INTERPOLATION_PERIOD => match a.sub {
                1 => {
                    self.interpolation.0 = u8_of(data)?;
                    Ok(())
                }
                2 => {
                    let i = u8_of(data)? as i8;
                    if !(-6..=0).contains(&i) {
                        return Err(ABORT_INVALID);
                    }
                    self.interpolation.1 = i;
                    Ok(())
                }
                0 => Err(SdoAbortCode::READ_ONLY),
                _ => Err(SdoAbortCode::NO_SUB_INDEX),
            },
            _ => Err(SdoAbortCode::NO_OBJECT),
        }
    }
}

#[derive(Debug, Clone)]
struct Node {
    motor: usize,
    nmt: NmtState,
    power: PowerState,
    prev_cw: Controlword,
    od: Od,
    sdo: SdoServer,
    boot_at_ns: Option<u64>,
    next_heartbeat_ns: u64,
    syncs: u32,
    last_rpdo_ns: Option<u64>,
    master_heartbeat_ns: Option<u64>,
    /// Deadline / heartbeat loss already reported (once per arming).
    deadline_tripped: bool,
    consumer_tripped: bool,
    emcy_injected: bool,
}

/// Counters of the CiA 402 drives beyond [`CanDriveStats`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Cia402Stats {
    /// SDO requests answered (responses and aborts).
    pub sdo_responses: u64,
    /// SDO aborts sent.
    pub sdo_aborts: u64,
    /// SYNCs not received on purpose (injection).
    pub syncs_missed: u64,
    /// RPDO deadline monitoring trips (EMCY 0x8250).
    pub rpdo_timeouts: u64,
    /// Heartbeat consumer trips (EMCY 0x8130).
    pub heartbeat_losses: u64,
    /// Transitions into Fault.
    pub faults: u64,
    /// Fault resets that cleared a Fault.
    pub fault_resets: u64,
}

/// The CiA 402 drives of one bus.
#[derive(Debug)]
pub struct Cia402Drives {
    nodes: Vec<Node>,
    set: NodeSet,
    scale: TorqueScale,
    rated_voltage_v: f64,
    counts_per_joint_rad: f64,
    faults: Cia402Faults,
    /// What the injected faults' times count from: the start, or the arming
    /// ([`Cia402Drives::hold_faults`], [`Cia402Drives::arm_faults`]); `None`: not armed yet.
    faults_t0_ns: Option<u64>,
    stats: CanDriveStats,
    cia_stats: Cia402Stats,
}

impl Cia402Drives {
    /// Drives `ids[k]` for rig motors `first_motor + k`, powered up at `now_ns`; rated values
    /// from the rig's plant (`0x6075` its rated current, `0x6076` = k_t · rated current,
    /// `0x6072` its current limit in ‰ of the rated current).
    pub fn new(
        ids: &[NodeId],
        first_motor: usize,
        rig: &Rig,
        faults: Cia402Faults,
        now_ns: u64,
    ) -> Self {
        let p = rig.plant_config();
        let kt = p.ct_nm_per_a();
        let rated_current_ma = (p.rated_current_a * 1000.0).round() as u32;
        let scale = TorqueScale {
            rated_current_ma,
            rated_torque_mnm: (kt * p.rated_current_a * 1000.0).round().max(1.0) as u32,
            max_torque_permille: (p.current_limit_a / p.rated_current_a * 1000.0).round() as u16,
            torque_constant_nm_per_a: kt,
            back_emf_v_s_per_rad: p.ke_v_s_per_rad(),
            resistance_ohm: p.resistance_ohm,
            gear_ratio: p.gear_ratio,
        };
        let counts_per_joint_rad = hiprehab_core::plant::joint_rad_to_counts(p, 1.0) as f64;
        let nodes = ids
            .iter()
            .enumerate()
            .map(|(k, &id)| Node {
                motor: first_motor + k,
                nmt: NmtState::BootUp,
                power: PowerState::SwitchOnDisabled,
                prev_cw: Controlword(0),
                od: Od::defaults(id, &scale, faults.sdo_abort_index),
                sdo: SdoServer::new(id),
                boot_at_ns: Some(now_ns + faults.boot_delay_ms * 1_000_000),
                next_heartbeat_ns: now_ns,
                syncs: 0,
                last_rpdo_ns: None,
                master_heartbeat_ns: None,
                deadline_tripped: false,
                consumer_tripped: false,
                emcy_injected: false,
            })
            .collect();
        Self {
            nodes,
            set: ids.iter().fold(NodeSet::EMPTY, |s, &n| s.with(n)),
            scale,
            rated_voltage_v: p.rated_voltage_v,
            counts_per_joint_rad,
            faults,
            faults_t0_ns: Some(now_ns),
            stats: CanDriveStats::default(),
            cia_stats: Cia402Stats::default(),
        }
    }

    /// The drives' torque scale (rated values as in their object dictionary).
    pub fn scale(&self) -> TorqueScale {
        self.scale
    }

    /// Frame counters (the same as the project-protocol drives').
    pub fn stats(&self) -> CanDriveStats {
        self.stats
    }

    /// CiA 402 counters.
    pub fn cia402_stats(&self) -> Cia402Stats {
        self.cia_stats
    }

    /// NMT state of `node`.
    pub fn state(&self, node: NodeId) -> Option<NmtState> {
        self.node(node).map(|n| n.nmt)
    }

    /// Power state of `node`.
    pub fn power_state(&self, node: NodeId) -> Option<PowerState> {
        self.node(node).map(|n| n.power)
    }

    fn node(&self, id: NodeId) -> Option<&Node> {
        self.nodes.iter().find(|n| n.od.node == id)
    }

    fn bus_off(&self, now_ns: u64) -> bool {
        self.after(self.faults.bus_off_after_s, now_ns)
    }

    fn after(&self, s: Option<f64>, now_ns: u64) -> bool {
        match (s, self.faults_t0_ns) {
            (Some(s), Some(t0)) => now_ns.saturating_sub(t0) as f64 * 1e-9 >= s,
            _ => false,
        }
    }

    /// The timed injections (EMCY, heartbeat stop, bus-off, missed SYNCs from
    /// `miss_sync_after_s`) wait for [`Cia402Drives::arm_faults`] instead of counting from the
    /// start (`--arm-on-sigusr1`). The SDO abort, the slow boot and SYNCs missed without
    /// `miss_sync_after_s` are not timed and stay as configured.
    pub fn hold_faults(&mut self) {
        self.faults_t0_ns = None;
    }

    /// The timed injections count from `now_ns` (the first call only; later calls change nothing).
    pub fn arm_faults(&mut self, now_ns: u64) {
        if self.faults_t0_ns.is_none() {
            self.faults_t0_ns = Some(now_ns);
        }
    }

    fn send(&mut self, inj: &mut Injector, mut f: CanFrame, now_ns: u64, out: &mut Vec<CanFrame>) {
        if self.bus_off(now_ns) {
            return;
        }
        match inj.outgoing(now_ns) {
            Verdict::Drop => return,
            Verdict::Corrupt => f.len = if f.len == 8 { 7 } else { f.len + 1 },
            Verdict::Send => {}
        }
        self.stats.frames_tx += 1;
        out.push(f);
    }

    fn emcy(
        &mut self,
        inj: &mut Injector,
        k: usize,
        code: EmcyCode,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        let reg = match EmcyClass::of(code.0) {
            EmcyClass::NoError => ErrorRegister::NONE,
            EmcyClass::Current => ErrorRegister::GENERIC.union(ErrorRegister::CURRENT),
            EmcyClass::Voltage => ErrorRegister::GENERIC.union(ErrorRegister::VOLTAGE),
            EmcyClass::Temperature => ErrorRegister::GENERIC.union(ErrorRegister::TEMPERATURE),
            EmcyClass::HeartbeatLoss
            | EmcyClass::RpdoTimeout
            | EmcyClass::CanOverrun
            | EmcyClass::CanBus => ErrorRegister::GENERIC.union(ErrorRegister::COMMUNICATION),
            EmcyClass::Sensor => ErrorRegister::GENERIC.union(ErrorRegister::DEVICE_PROFILE),
            _ => ErrorRegister::GENERIC,
        };
        let n = &mut self.nodes[k];
        n.od.error_register = reg.bits();
        n.od.error_code = code.0;
        let sw = n.od.statusword.to_le_bytes();
        let msg = Emergency {
            node: n.od.node,
            code,
            error_register: reg,
            // Manufacturer bytes: the statusword at the event, then zeros.
            manufacturer: [sw[0], sw[1], 0, 0, 0],
        };
        self.stats.emcy_tx += 1;
        self.send(inj, CanMessage::from(msg).encode(), now_ns, out);
    }

    /// Enter Fault reaction with `code` (EMCY), unless already faulted.
    fn fault(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        k: usize,
        code: EmcyCode,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        let n = &mut self.nodes[k];
        if matches!(n.power, PowerState::Fault | PowerState::FaultReactionActive) {
            return;
        }
        n.power = n.power.on_fault();
        self.cia_stats.faults += 1;
        rig.apply(n.motor, WireCommand::DISABLED, now_ns);
        self.refresh(rig, k, now_ns);
        self.emcy(inj, k, code, now_ns, out);
    }

    /// The abort connection option code (`0x6007`) acting on a lost master.
    fn abort_connection(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        k: usize,
        code: EmcyCode,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        match self.nodes[k].od.abort_connection {
            1 => self.fault(rig, inj, k, code, now_ns, out),
            2 => {
                self.emcy(inj, k, code, now_ns, out);
                let n = &mut self.nodes[k];
                n.power = n.power.next(Controlword::CMD_DISABLE_VOLTAGE, n.prev_cw);
            }
            3 => {
                self.emcy(inj, k, code, now_ns, out);
                let n = &mut self.nodes[k];
                n.power = n.power.next(Controlword::CMD_QUICK_STOP, n.prev_cw);
            }
            _ => self.emcy(inj, k, code, now_ns, out),
        }
        self.drive(rig, k, now_ns);
    }

    /// Applies the power state and target to the rig motor (the ideal current loop).
    fn drive(&mut self, rig: &mut Rig, k: usize, now_ns: u64) {
        let n = &self.nodes[k];
        let cmd = match n.power {
            PowerState::OperationEnabled => {
                let omega = rig.plant(n.motor).map_or(0.0, |p| p.joint_velocity_rad_s());
                let target = if OperationMode::from_code(n.od.mode)
                    == Some(OperationMode::CyclicSyncTorque)
                {
                    n.od.target_torque.clamp(
                        -(n.od.max_torque.min(i16::MAX as u16) as i16),
                        n.od.max_torque.min(i16::MAX as u16) as i16,
                    )
                } else {
                    0
                };
                let i = self.scale.torque_to_current_a(target);
                let u = self.scale.resistance_ohm * i
                    + self.scale.back_emf_v_s_per_rad * self.scale.gear_ratio * omega;
                let u = u.clamp(-self.rated_voltage_v, self.rated_voltage_v);
                WireCommand::voltage((u * 1000.0).round() as i16)
            }
            PowerState::QuickStopActive => WireCommand {
                voltage_mv: 0,
                mode: DriveMode::Brake,
            },
            _ => WireCommand::DISABLED,
        };
        rig.apply(n.motor, cmd, now_ns);
    }

    /// Actual values into the object dictionary (statusword, position, velocity, torque, current).
    fn refresh(&mut self, rig: &Rig, k: usize, _now_ns: u64) {
        let cpr = self.counts_per_joint_rad;
        let scale = self.scale;
        let n = &mut self.nodes[k];
        let fb = rig.sample(n.motor);
        let omega = rig.plant(n.motor).map_or(0.0, |p| p.joint_velocity_rad_s());
        let amps = rig.current_a(n.motor);
        n.od.position = fb.encoder_counts;
        n.od.velocity = (omega * cpr).round() as i32;
        n.od.current_actual = scale.amps_to_current_permille(amps);
        n.od.torque_actual = n.od.current_actual;
        let mut sw = n.power.statusword_bits(true) | Statusword::REMOTE;
        if n.power == PowerState::OperationEnabled {
            sw |= Statusword::FOLLOWS_TARGET;
        }
        n.od.statusword = sw;
    }

    fn tpdo_frame(&mut self, rig: &Rig, k: usize, t: usize, now_ns: u64) -> Option<CanFrame> {
        self.refresh(rig, k, now_ns);
        let n = &mut self.nodes[k];
        let pdo = n.od.tpdo[t];
        if !pdo.valid() || pdo.count == 0 {
            return None;
        }
        let mut data = [0u8; 8];
        let mut pos = 0usize;
        for e in pdo.entries() {
            let mut buf = [0u8; 64];
            let len = n.od.read(e.address, &mut buf).ok()?;
            let bytes = usize::from(e.bits / 8);
            if len != bytes {
                return None;
            }
            data.get_mut(pos..pos + bytes)?
                .copy_from_slice(buf.get(..bytes)?);
            pos += bytes;
        }
        Some(CanFrame {
            id: pdo.id(),
            len: pos as u8,
            data,
        })
    }

    fn apply_rpdo(&mut self, k: usize, frame: &CanFrame) -> bool {
        let n = &mut self.nodes[k];
        let pdo = n.od.rpdo;
        let bytes: usize = pdo.entries().map(|e| usize::from(e.bits / 8)).sum();
        if usize::from(frame.len) < bytes || pdo.count == 0 {
            return false;
        }
        let mut pos = 0usize;
        for e in pdo.entries() {
            let len = usize::from(e.bits / 8);
            if !e.is_dummy() {
                let Some(d) = frame.data.get(pos..pos + len) else {
                    return false;
                };
                if n.od.write(e.address, d).is_err() {
                    return false;
                }
            }
            pos += len;
        }
        true
    }

    /// Handle one received frame at `now_ns`; answers are appended to `out`.
    pub fn on_frame(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        frame: &CanFrame,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        if self.bus_off(now_ns) {
            return;
        }
        let Some(cob) = classify(frame.id) else {
            self.stats.frames_bad += 1;
            return;
        };
        rig.step_to(now_ns);
        match cob {
            Cob::Nmt => {
                let Ok(CanMessage::Nmt(nmt)) = decode(frame, self.set) else {
                    self.stats.frames_bad += 1;
                    return;
                };
                self.stats.frames_rx += 1;
                for k in 0..self.nodes.len() {
                    if nmt.target.is_none_or(|t| t == self.nodes[k].od.node) {
                        self.nmt(rig, inj, k, nmt.command, now_ns, out);
                    }
                }
            }
            Cob::Sync => {
                self.stats.frames_rx += 1;
                self.stats.syncs += 1;
                for k in 0..self.nodes.len() {
                    if self.nodes[k].nmt != NmtState::Operational
                        || self.nodes[k].boot_at_ns.is_some()
                    {
                        continue;
                    }
                    self.nodes[k].syncs = self.nodes[k].syncs.wrapping_add(1);
                    let every = self.faults.miss_sync_every;
                    let missing = self
                        .faults
                        .miss_sync_after_s
                        .is_none_or(|s| self.after(Some(s), now_ns));
                    if every > 0 && missing && self.nodes[k].syncs.is_multiple_of(every) {
                        self.cia_stats.syncs_missed += 1;
                        continue;
                    }
                    // Synchronous RPDO: its data acts now.
                    if self.nodes[k].od.rpdo.transmission <= 240 && self.nodes[k].od.rpdo_written {
                        self.on_controlword(rig, inj, k, now_ns, out);
                    }
                    self.drive(rig, k, now_ns);
                    for t in 0..2 {
                        let tt = self.nodes[k].od.tpdo[t].transmission;
                        if (1..=240).contains(&tt)
                            && self.nodes[k].syncs.is_multiple_of(u32::from(tt))
                        {
                            if let Some(f) = self.tpdo_frame(rig, k, t, now_ns) {
                                self.send(inj, f, now_ns, out);
                            }
                        }
                    }
                }
            }
            Cob::SdoRequest(id) => {
                let Some(k) = self.nodes.iter().position(|n| n.od.node == id) else {
                    return;
                };
                if self.nodes[k].boot_at_ns.is_some() {
                    return;
                }
                self.stats.frames_rx += 1;
                self.refresh(rig, k, now_ns);
                let n = &mut self.nodes[k];
                if let Some(resp) = n.sdo.on_frame(&mut n.od, frame) {
                    self.cia_stats.sdo_responses += 1;
                    if resp.data[0] == 0x80 {
                        self.cia_stats.sdo_aborts += 1;
                    }
                    // An SDO write of the controlword acts like the RPDO's.
                    if self.nodes[k].od.rpdo_written && self.nodes[k].nmt == NmtState::Operational {
                        self.on_controlword(rig, inj, k, now_ns, out);
                    }
                    self.send(inj, resp, now_ns, out);
                }
            }
            Cob::Heartbeat(id) => {
                for n in &mut self.nodes {
                    if n.od.consumer != 0 && (n.od.consumer >> 16) & 0x7F == u32::from(id.get()) {
                        n.master_heartbeat_ns = Some(now_ns);
                        n.consumer_tripped = false;
                    }
                }
            }
            Cob::Rpdo(_, _) => {
                let mut any = false;
                for k in 0..self.nodes.len() {
                    let n = &self.nodes[k];
                    if !n.od.rpdo.valid() || n.od.rpdo.id() != frame.id {
                        continue;
                    }
                    any = true;
                    if n.nmt != NmtState::Operational || n.boot_at_ns.is_some() {
                        self.stats.ignored_commands += 1;
                        continue;
                    }
                    if !self.apply_rpdo(k, frame) {
                        self.stats.frames_bad += 1;
                        continue;
                    }
                    let n = &mut self.nodes[k];
                    n.last_rpdo_ns = Some(now_ns);
                    n.deadline_tripped = false;
                    if n.od.rpdo.transmission > 240 {
                        self.on_controlword(rig, inj, k, now_ns, out);
                        self.drive(rig, k, now_ns);
                    }
                }
                if any {
                    self.stats.frames_rx += 1;
                } else {
                    self.stats.misaddressed_commands += 1;
                }
            }
            Cob::Emcy(_) | Cob::Tpdo(_, _) | Cob::SdoResponse(_) => {}
        }
        self.events(rig, inj, now_ns, out);
    }

    /// The controlword in the OD acts on the state machine.
    fn on_controlword(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        k: usize,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        let n = &mut self.nodes[k];
        n.od.rpdo_written = false;
        let cw = Controlword(n.od.controlword);
        let before = n.power;
        let mut next = n.power.next(cw, n.prev_cw);
        // Enabling needs a supported mode of operation.
        if next == PowerState::OperationEnabled
            && before != next
            && OperationMode::from_code(n.od.mode).is_none()
        {
            next = before;
        }
        n.prev_cw = cw;
        if before == PowerState::Fault && next != PowerState::Fault {
            // Fault reset: only when the rig has no fault left.
            if rig.reset(n.motor) {
                n.power = next;
                n.od.error_register = 0;
                n.od.error_code = 0;
                self.cia_stats.fault_resets += 1;
                self.emcy(inj, k, EmcyCode::NO_ERROR, now_ns, out);
            }
        } else {
            n.power = next;
        }
        self.refresh(rig, k, now_ns);
    }

    fn nmt(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        k: usize,
        command: NmtCommand,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        if self.nodes[k].boot_at_ns.is_some() {
            return;
        }
        match command {
            NmtCommand::Start => self.nodes[k].nmt = NmtState::Operational,
            NmtCommand::Stop | NmtCommand::EnterPreOperational => {
                let was_driving = self.nodes[k].power.drives();
                self.nodes[k].nmt = if command == NmtCommand::Stop {
                    NmtState::Stopped
                } else {
                    NmtState::PreOperational
                };
                self.nodes[k].last_rpdo_ns = None;
                if was_driving {
                    self.abort_connection(rig, inj, k, EmcyCode(0x8130), now_ns, out);
                }
            }
            NmtCommand::ResetNode | NmtCommand::ResetCommunication => {
                let n = &mut self.nodes[k];
                let id = n.od.node;
                if command == NmtCommand::ResetNode {
                    n.od = Od::defaults(id, &self.scale, self.faults.sdo_abort_index);
                    n.power = PowerState::SwitchOnDisabled;
                    n.prev_cw = Controlword(0);
                    rig.apply(n.motor, WireCommand::DISABLED, now_ns);
                } else {
                    let keep = n.od.clone();
                    n.od = Od::defaults(id, &self.scale, self.faults.sdo_abort_index);
                    // Reset communication: the 0x6000 area stays.
                    n.od.controlword = keep.controlword;
                    n.od.mode = keep.mode;
                    n.od.abort_connection = keep.abort_connection;
                    n.od.max_torque = keep.max_torque;
                }
                n.sdo = SdoServer::new(id);
                n.nmt = NmtState::BootUp;
                n.boot_at_ns = Some(now_ns + self.faults.boot_delay_ms * 1_000_000);
                n.last_rpdo_ns = None;
                n.master_heartbeat_ns = None;
                n.syncs = 0;
                self.tick(rig, inj, now_ns, out);
            }
        }
    }

    fn events(&mut self, rig: &mut Rig, inj: &mut Injector, now_ns: u64, out: &mut Vec<CanFrame>) {
        let events: Vec<_> = rig.take_events().collect();
        for e in events {
            let Some(k) = self.nodes.iter().position(|n| n.motor == e.motor) else {
                continue;
            };
            // The rig's own guarding is not this profile's watchdog (deadline monitoring is).
            if e.code == EmcyCode::GUARDING {
                continue;
            }
            self.fault(rig, inj, k, e.code, now_ns, out);
        }
    }

    /// Periodic work at `now_ns`: boot-up, heartbeats, the watchdogs, quick stop and fault
    /// reaction ends, injected EMCY.
    pub fn tick(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        if self.bus_off(now_ns) {
            return;
        }
        let hb_stopped = self.after(self.faults.heartbeat_stop_after_s, now_ns);
        let emcy_due = self
            .faults
            .emcy
            .filter(|&(_, s)| self.after(Some(s), now_ns));
        for k in 0..self.nodes.len() {
            let id = self.nodes[k].od.node;
            if let Some(at) = self.nodes[k].boot_at_ns {
                if now_ns < at {
                    continue;
                }
                let n = &mut self.nodes[k];
                n.boot_at_ns = None;
                n.nmt = NmtState::PreOperational;
                n.next_heartbeat_ns = now_ns + u64::from(n.od.heartbeat_ms) * 1_000_000;
                let f = CanMessage::from(Heartbeat {
                    node: id,
                    state: NmtState::BootUp,
                })
                .encode();
                self.send(inj, f, now_ns, out);
                continue;
            }
            let n = &mut self.nodes[k];
            if n.od.heartbeat_ms > 0 && now_ns >= n.next_heartbeat_ns {
                n.next_heartbeat_ns = now_ns + u64::from(n.od.heartbeat_ms) * 1_000_000;
                let state = n.nmt;
                if !hb_stopped {
                    let f = CanMessage::from(Heartbeat { node: id, state }).encode();
                    self.send(inj, f, now_ns, out);
                }
            }
            // Deadline monitoring of the RPDO.
            let n = &self.nodes[k];
            let timer_ns = u64::from(n.od.rpdo.event_timer_ms) * 1_000_000;
            if n.nmt == NmtState::Operational
                && timer_ns > 0
                && !n.deadline_tripped
                && n.last_rpdo_ns
                    .is_some_and(|t| now_ns.saturating_sub(t) > timer_ns)
            {
                self.nodes[k].deadline_tripped = true;
                self.cia_stats.rpdo_timeouts += 1;
                self.abort_connection(rig, inj, k, EmcyCode(0x8250), now_ns, out);
            }
            // Heartbeat consumer.
            let n = &self.nodes[k];
            let consumer_ns = u64::from(n.od.consumer & 0xFFFF) * 1_000_000;
            if consumer_ns > 0
                && !n.consumer_tripped
                && n.master_heartbeat_ns
                    .is_some_and(|t| now_ns.saturating_sub(t) > consumer_ns)
            {
                self.nodes[k].consumer_tripped = true;
                self.cia_stats.heartbeat_losses += 1;
                self.abort_connection(rig, inj, k, EmcyCode(0x8130), now_ns, out);
            }
            // Injected EMCY.
            if let Some((m, _)) = emcy_due {
                if self.nodes[k].motor == m && !self.nodes[k].emcy_injected {
                    self.nodes[k].emcy_injected = true;
                    self.fault(rig, inj, k, EmcyCode::GENERIC, now_ns, out);
                }
            }
            // The ends of quick stop and fault reaction.
            let motor = self.nodes[k].motor;
            let still = rig
                .plant(motor)
                .is_none_or(|p| p.joint_velocity_rad_s().abs() < STANDSTILL_RAD_S);
            let n = &mut self.nodes[k];
            if n.power == PowerState::FaultReactionActive
                || (n.power == PowerState::QuickStopActive && still)
            {
                n.power = n.power.stopped();
                self.drive(rig, k, now_ns);
            } else if n.power == PowerState::OperationEnabled {
                // Keep the current loop's back-EMF term up to date between RPDOs.
                self.drive(rig, k, now_ns);
            }
            self.refresh(rig, k, now_ns);
        }
        self.events(rig, inj, now_ns, out);
    }
}

/// The CAN filters of CiA 402 drives `nodes` (id, mask): NMT, SYNC, every node's RPDO1 and SDO
/// request, and every heartbeat (the master's, for the heartbeat consumer).
pub fn drive_filters(nodes: &[NodeId]) -> Vec<(u16, u16)> {
    let mut f = vec![(COB_NMT, 0x7FF), (COB_SYNC, 0x7FF), (COB_HEARTBEAT, 0x780)];
    for n in nodes {
        f.push((COB_RPDO1 + u16::from(n.get()), 0x7FF));
        f.push((COB_SDO_RX + u16::from(n.get()), 0x7FF));
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inject::LinkFaults;
    use crate::rig::{Guarding, MotorFaults};
    use hiprehab_bus::can::Nmt;
    use hiprehab_bus::canopen::{SdoClient, SdoError, SdoStep};
    use hiprehab_bus::cia402::{boot_writes, BootConfig, DriveTpdo1, LegRpdo};
    use hiprehab_core::config::Config;

    const MS: u64 = 1_000_000;

    fn ids() -> [NodeId; 3] {
        [1, 2, 3].map(|i| NodeId::new(i).unwrap())
    }

    struct Bench {
        rig: Rig,
        inj: Injector,
        d: Cia402Drives,
        out: Vec<CanFrame>,
        t: u64,
    }

    impl Bench {
        fn new(faults: Cia402Faults, motor: MotorFaults) -> Self {
            let rig = Rig::from_config(
                &Config::default(),
                None,
                Guarding::UntilNextCommand,
                motor,
                0,
            )
            .unwrap();
            let d = Cia402Drives::new(&ids(), 0, &rig, faults, 0);
            let mut b = Self {
                rig,
                inj: Injector::new(LinkFaults::default(), 0),
                d,
                out: Vec::new(),
                t: 0,
            };
            b.tick();
            b
        }
        fn frame(&mut self, f: CanFrame) -> Vec<CanFrame> {
            self.out.clear();
            self.d
                .on_frame(&mut self.rig, &mut self.inj, &f, self.t, &mut self.out);
            std::mem::take(&mut self.out)
        }
        fn tick(&mut self) -> Vec<CanFrame> {
            self.out.clear();
            self.d
                .tick(&mut self.rig, &mut self.inj, self.t, &mut self.out);
            std::mem::take(&mut self.out)
        }
        fn sdo(
            &mut self,
            node: NodeId,
            write: Option<(ObjectAddress, &[u8])>,
            read: Option<ObjectAddress>,
        ) -> Result<Vec<u8>, SdoError> {
            let mut c = SdoClient::new(node);
            let mut req = match (write, read) {
                (Some((a, d)), _) => c.download(a, d)?,
                (None, Some(a)) => c.upload(a)?,
                _ => unreachable!(),
            };
            loop {
                let answers = self.frame(req);
                let resp = answers
                    .iter()
                    .find(|f| f.id == 0x580 + u16::from(node.get()))
                    .copied();
                let Some(resp) = resp else {
                    return Err(c.timeout().unwrap().0);
                };
                match c.on_frame(&resp) {
                    SdoStep::Send(n) => req = n,
                    SdoStep::Done => return Ok(c.data().to_vec()),
                    SdoStep::Failed { error, .. } => return Err(error),
                    SdoStep::Ignored => unreachable!(),
                }
            }
        }
        /// The master's configuration of the backend (docs/PROTOCOL.md §9.3), for every node.
        fn configure(&mut self) {
            for (slot, node) in ids().into_iter().enumerate() {
                let c = BootConfig {
                    interpolation: hiprehab_bus::cia402::InterpolationPeriod::from_ns(4_000_000)
                        .unwrap(),
                    node,
                    slot,
                    leg_first_node: ids()[0],
                    master_node: NodeId::new(127).unwrap(),
                    command_timeout_ms: 5,
                    heartbeat_ms: 100,
                    heartbeat_consumer_ms: 250,
                };
                let writes = boot_writes(&c).unwrap();
                for w in &writes {
                    let bytes = w.value.to_le_bytes();
                    self.sdo(node, Some((w.address, &bytes[..usize::from(w.len)])), None)
                        .unwrap_or_else(|e| panic!("{e}"));
                }
                for w in writes.iter().filter(|w| w.verify) {
                    let got = self.sdo(node, None, Some(w.address)).unwrap();
                    assert_eq!(
                        got,
                        w.value.to_le_bytes()[..usize::from(w.len)],
                        "{}",
                        w.address
                    );
                }
            }
        }
        fn nmt(&mut self, command: NmtCommand) {
            self.frame(
                CanMessage::from(Nmt {
                    command,
                    target: None,
                })
                .encode(),
            );
        }
        fn cycle(&mut self, cw: Controlword, torque: i16) -> Vec<DriveTpdo1> {
            self.t += MS / 2;
            self.frame(
                LegRpdo {
                    controlword: cw,
                    torque_permille: [torque; 3],
                }
                .encode(ids()[0]),
            );
            self.t += MS / 2;
            self.tick();
            self.frame(CanMessage::Sync.encode())
                .iter()
                .filter(|f| (0x181..=0x183).contains(&f.id))
                .filter_map(DriveTpdo1::decode)
                .collect()
        }
    }

    #[test]
    fn boot_configure_enable_drive_disable() {
        let mut b = Bench::new(Cia402Faults::default(), MotorFaults::default());
        // Boot-up at power-up, pre-operational.
        assert_eq!(b.d.state(ids()[0]), Some(NmtState::PreOperational));
        b.configure();
        // Read-back of what was written.
        let m = b
            .sdo(ids()[1], None, Some(ObjectAddress::new(0x1600, 3)))
            .unwrap();
        assert_eq!(m, 0x6071_0010u32.to_le_bytes());
        // Only cyclic synchronous torque: CSV (9) is refused.
        assert!(matches!(
            b.sdo(ids()[0], Some((ObjectAddress::new(0x6060, 0), &[9])), None),
            Err(SdoError::Aborted {
                code: SdoAbortCode::INVALID_VALUE,
                ..
            })
        ));
        let name = b
            .sdo(ids()[0], None, Some(ObjectAddress::new(0x1008, 0)))
            .unwrap();
        assert_eq!(name, DEVICE_NAME);
        b.nmt(NmtCommand::Start);
        // Disabled: statusword Switch on disabled, no motion.
        let fb = b.cycle(Controlword::CMD_DISABLE_VOLTAGE, 500);
        assert_eq!(fb.len(), 3);
        assert!(fb
            .iter()
            .all(|f| f.statusword.state() == Some(PowerState::SwitchOnDisabled)));
        // The master's path: shutdown, switch on, enable operation.
        for (cw, state) in [
            (Controlword::CMD_SHUTDOWN, PowerState::ReadyToSwitchOn),
            (Controlword::CMD_SWITCH_ON, PowerState::SwitchedOn),
            (
                Controlword::CMD_ENABLE_OPERATION,
                PowerState::OperationEnabled,
            ),
        ] {
            let fb = b.cycle(cw, 0);
            assert!(
                fb.iter().all(|f| f.statusword.state() == Some(state)),
                "{fb:?}"
            );
        }
        // Torque: the joints turn, the current follows the target (500 ‰ of rated torque → 500 ‰
        // of rated current with a consistent k_t).
        let mut last = Vec::new();
        for _ in 0..50 {
            last = b.cycle(Controlword::CMD_ENABLE_OPERATION, 300);
        }
        assert!(last[0].position_counts > 0, "{last:?}");
        assert!((last[0].current_permille - 300).abs() < 60, "{last:?}");
        // Quick stop: brake, then Switch on disabled once still.
        let fb = b.cycle(Controlword::CMD_QUICK_STOP, 300);
        assert!(fb.iter().all(|f| matches!(
            f.statusword.state(),
            Some(PowerState::QuickStopActive) | Some(PowerState::SwitchOnDisabled)
        )));
        let mut fb = Vec::new();
        for _ in 0..500 {
            fb = b.cycle(Controlword::CMD_QUICK_STOP, 300);
        }
        assert!(
            fb.iter()
                .all(|f| f.statusword.state() == Some(PowerState::SwitchOnDisabled)),
            "{fb:?}"
        );
        let p0 = fb[0].position_counts;
        let fb = b.cycle(Controlword::CMD_ENABLE_OPERATION, 300);
        // Enable operation from Switch on disabled does nothing (the path starts with shutdown).
        assert!(fb
            .iter()
            .all(|f| f.statusword.state() == Some(PowerState::SwitchOnDisabled)));
        assert!((fb[0].position_counts - p0).abs() < 50);
    }

    #[test]
    fn sdo_aborts_of_the_dictionary() {
        let mut b = Bench::new(
            Cia402Faults {
                sdo_abort_index: Some(0x6060),
                ..Default::default()
            },
            MotorFaults::default(),
        );
        let n = ids()[0];
        let code = |r: Result<Vec<u8>, SdoError>| match r {
            Err(SdoError::Aborted { code, .. }) => code,
            other => panic!("{other:?}"),
        };
        assert_eq!(
            code(b.sdo(n, Some((ObjectAddress::new(0x6060, 0), &[10])), None)),
            SdoAbortCode::INVALID_VALUE
        );
        assert_eq!(
            code(b.sdo(n, None, Some(ObjectAddress::new(0x2222, 0)))),
            SdoAbortCode::NO_OBJECT
        );
        assert_eq!(
            code(b.sdo(n, Some((ObjectAddress::new(0x6041, 0), &[0, 0])), None)),
            SdoAbortCode::READ_ONLY
        );
        assert_eq!(
            code(b.sdo(n, Some((ObjectAddress::new(0x1017, 0), &[1])), None)),
            SdoAbortCode::LENGTH_MISMATCH
        );
        // Mapping a valid PDO, mapping a non-mappable object, a too-long mapping.
        assert_eq!(
            code(b.sdo(
                n,
                Some((ObjectAddress::new(0x1A00, 1), &0x6041_0010u32.to_le_bytes())),
                None
            )),
            SdoAbortCode::DEVICE_STATE
        );
        b.sdo(
            n,
            Some((ObjectAddress::new(0x1800, 1), &0x8000_0181u32.to_le_bytes())),
            None,
        )
        .unwrap();
        assert_eq!(
            code(b.sdo(
                n,
                Some((ObjectAddress::new(0x1A00, 1), &0x1017_0010u32.to_le_bytes())),
                None
            )),
            SdoAbortCode::NOT_MAPPABLE
        );
        assert_eq!(
            code(b.sdo(
                n,
                Some((ObjectAddress::new(0x1A00, 1), &0x6071_0010u32.to_le_bytes())),
                None
            )),
            SdoAbortCode::NOT_MAPPABLE,
            "an RPDO object in a TPDO"
        );
        for s in 1..=3u8 {
            b.sdo(
                n,
                Some((ObjectAddress::new(0x1A00, s), &0x6064_0020u32.to_le_bytes())),
                None,
            )
            .unwrap();
        }
        assert_eq!(
            code(b.sdo(n, Some((ObjectAddress::new(0x1A00, 0), &[3])), None)),
            SdoAbortCode::PDO_TOO_LONG
        );
    }

    #[test]
    fn faults_latch_until_a_rising_edge_of_bit_7() {
        let mut b = Bench::new(
            Cia402Faults {
                emcy: Some((1, 0.02)),
                ..Default::default()
            },
            MotorFaults::default(),
        );
        b.configure();
        b.nmt(NmtCommand::Start);
        for cw in [
            Controlword::CMD_SHUTDOWN,
            Controlword::CMD_SWITCH_ON,
            Controlword::CMD_ENABLE_OPERATION,
        ] {
            b.cycle(cw, 0);
        }
        // 20 ms: node 2 faults, sends EMCY 0x1000 with the error register (commands go on, so
        // the deadline monitoring does not trip).
        let mut emcy = None;
        for _ in 0..30 {
            b.t += MS;
            let rpdo = LegRpdo {
                controlword: Controlword::CMD_ENABLE_OPERATION,
                torque_permille: [0; 3],
            };
            let mut frames = b.frame(rpdo.encode(ids()[0]));
            frames.extend(b.tick());
            emcy = emcy.or(frames.into_iter().find(|f| f.id == 0x082));
        }
        let e = emcy.expect("EMCY of node 2");
        assert_eq!(&e.data[..3], &[0x00, 0x10, 0x01]);
        let fb = b.cycle(Controlword::CMD_ENABLE_OPERATION, 0);
        assert_eq!(fb[1].statusword.state(), Some(PowerState::Fault));
        assert_eq!(fb[0].statusword.state(), Some(PowerState::OperationEnabled));
        let err = b
            .sdo(ids()[1], None, Some(ObjectAddress::new(0x603F, 0)))
            .unwrap();
        assert_eq!(err, 0x1000u16.to_le_bytes());
        // Bit 7 held: one edge resets; the reset itself never enables.
        let fb = b.cycle(Controlword::CMD_FAULT_RESET, 0);
        assert_eq!(fb[1].statusword.state(), Some(PowerState::SwitchOnDisabled));
        assert_eq!(
            fb[0].statusword.state(),
            Some(PowerState::SwitchOnDisabled),
            "0x0080 is disable voltage for the others"
        );
        assert_eq!(b.d.cia402_stats().fault_resets, 1);
    }

    #[test]
    fn deadline_monitoring_stops_a_silent_master() {
        let mut b = Bench::new(Cia402Faults::default(), MotorFaults::default());
        b.configure();
        b.nmt(NmtCommand::Start);
        for cw in [
            Controlword::CMD_SHUTDOWN,
            Controlword::CMD_SWITCH_ON,
            Controlword::CMD_ENABLE_OPERATION,
        ] {
            b.cycle(cw, 200);
        }
        // No RPDO for 6 ms (> 0x1400:05 = 5 ms): EMCY 0x8250 and Fault (0x6007 = 1).
        let mut codes = Vec::new();
        for _ in 0..6 {
            b.t += MS;
            for f in b.tick() {
                if (0x81..=0x83).contains(&f.id) {
                    codes.push(u16::from_le_bytes([f.data[0], f.data[1]]));
                }
            }
        }
        assert_eq!(codes, [0x8250; 3]);
        assert!(ids()
            .iter()
            .all(|&n| b.d.power_state(n) == Some(PowerState::Fault)));
        assert_eq!(b.d.cia402_stats().rpdo_timeouts, 3);
    }

    #[test]
    fn injected_link_faults() {
        // Missed SYNCs: every 4th SYNC unanswered.
        let mut b = Bench::new(
            Cia402Faults {
                miss_sync_every: 4,
                ..Default::default()
            },
            MotorFaults::default(),
        );
        b.configure();
        b.nmt(NmtCommand::Start);
        let answered: Vec<usize> = (0..8).map(|_| b.cycle(Controlword(0), 0).len()).collect();
        assert_eq!(answered, [3, 3, 3, 0, 3, 3, 3, 0]);
        // Every SYNC missed, only from 5 ms after start (1 ms per cycle).
        let mut b = Bench::new(
            Cia402Faults {
                miss_sync_every: 1,
                miss_sync_after_s: Some(0.005),
                ..Default::default()
            },
            MotorFaults::default(),
        );
        b.configure();
        b.nmt(NmtCommand::Start);
        let answered: Vec<(bool, usize)> = (0..12)
            .map(|_| {
                let n = b.cycle(Controlword(0), 0).len();
                (b.t < 5 * MS, n)
            })
            .collect();
        assert!(
            answered.iter().any(|&(before, n)| before && n == 3),
            "{answered:?}"
        );
        assert!(
            answered
                .iter()
                .all(|&(before, n)| n == if before { 3 } else { 0 }),
            "{answered:?}"
        );
        assert!(answered.iter().any(|&(_, n)| n == 0));
        // Held faults fire only after arming, counted from it.
        let mut b = Bench::new(
            Cia402Faults {
                miss_sync_every: 1,
                miss_sync_after_s: Some(0.002),
                ..Default::default()
            },
            MotorFaults::default(),
        );
        b.d.hold_faults();
        b.configure();
        b.nmt(NmtCommand::Start);
        let held: Vec<usize> = (0..8).map(|_| b.cycle(Controlword(0), 0).len()).collect();
        assert_eq!(held, [3; 8]);
        let armed_at = b.t;
        b.d.arm_faults(armed_at);
        let armed: Vec<(u64, usize)> = (0..6)
            .map(|_| {
                let n = b.cycle(Controlword(0), 0).len();
                (b.t - armed_at, n)
            })
            .collect();
        assert!(
            armed
                .iter()
                .all(|&(dt, n)| n == if dt < 2 * MS { 3 } else { 0 }),
            "{armed:?}"
        );
        assert!(
            armed.iter().any(|&(_, n)| n == 3) && armed.iter().any(|&(_, n)| n == 0),
            "{armed:?}"
        );
        // Slow boot: no boot-up, no SDO answer before the delay.
        let mut b = Bench::new(
            Cia402Faults {
                boot_delay_ms: 50,
                ..Default::default()
            },
            MotorFaults::default(),
        );
        assert_eq!(b.d.state(ids()[0]), Some(NmtState::BootUp));
        assert!(b
            .sdo(ids()[0], None, Some(ObjectAddress::new(0x1000, 0)))
            .is_err());
        b.t = 50 * MS;
        let boot = b.tick();
        assert_eq!(
            boot.iter().filter(|f| f.len == 1 && f.data[0] == 0).count(),
            3
        );
        // Heartbeat loss and bus-off: nothing more from the drives.
        let mut b = Bench::new(
            Cia402Faults {
                heartbeat_stop_after_s: Some(0.0),
                bus_off_after_s: Some(0.5),
                ..Default::default()
            },
            MotorFaults::default(),
        );
        b.t = 200 * MS;
        assert!(b.tick().is_empty());
        assert!(b
            .sdo(ids()[0], None, Some(ObjectAddress::new(0x1000, 0)))
            .is_ok());
        b.t = 600 * MS;
        assert!(b
            .sdo(ids()[0], None, Some(ObjectAddress::new(0x1000, 0)))
            .is_err());
    }
}
