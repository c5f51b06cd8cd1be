//! Classic CAN 2.0A codec following CANopen (CiA 301) conventions.
//!
//! Every per-node message lives at `function base + node id` (the CiA 301
//! pre-defined connection set), all multi-byte fields are little-endian:
//!
//! | message | COB-ID | DLC | direction | when |
//! |---------|--------|-----|-----------|------|
//! | [`Nmt`] | `0x000` | 2 | master → drives | start-up / shutdown |
//! | SYNC ([`CanMessage::Sync`]) | `0x080` | 0 | master → drives | once per cycle, `motor_io.sample_lead_us` before the daemon's wake-up |
//! | [`Emergency`] | `0x080 + node` | 8 | drive → master | on fault set / clear |
//! | [`CanFeedback`] (TPDO1) | `0x180 + node` | 8 | drive → master | every SYNC, sampled on its arrival |
//! | [`CanCommand`] (RPDO1, the leg's three motors) | `0x200 + the leg's first node` | 8 | master → drives | every cycle |
//! | [`CanFeedbackExt`] (TPDO2) | `0x280 + node` | 8 | drive → master | after TPDO1, every [`TPDO2_EVERY_N_CYCLES`]th applied command |
//! | [`Heartbeat`] | `0x700 + node` | 1 | drive → master | every [`HEARTBEAT_PERIOD_MS`] |
//!
//! One command frame carries the three motors of a leg (slot *k* = the leg's
//! joint *k*, each drive configured with its slot, as a CANopen RPDO mapping
//! is), so that one leg at 1 kHz fits the 70 % bus budget with a SYNC and one
//! TPDO1 per motor (see [`crate::budget`]). The command's sequence byte is,
//! by definition, the low byte of its cycle number. The drive echoes the
//! sequence byte of the last command it had applied in every TPDO1, so
//! [`CanFeedback::answered_cycle`] maps any feedback to the exact command
//! cycle it shows without state on the master side. The drive extends the
//! sequence bytes it receives to 32 bits ([`DriveCycleCounter`]; a command
//! that is not newer is a replay and is not applied) and echoes that in TPDO2
//! every [`TPDO2_EVERY_N_CYCLES`]th applied command as a cross-check (the
//! master sees a constant offset to its own cycle; a change means a loss of
//! more than 127 consecutive commands).
//!
//! [`CanFrame`] is a plain value; the `motor-io` process converts it to and
//! from socketcan frames and drops remote, error and extended frames before
//! they get here.

use core::fmt;

use crate::motor::{DriveMode, DriveStatus, WireCommand, WireFeedback};
use crate::seq::{Admission, ReplayGuard};
use crate::wire::{Reader, Writer};

/// Largest 11-bit identifier.
pub const CAN_MAX_STANDARD_ID: u16 = 0x7FF;
/// COB-ID of NMT module control.
pub const COB_NMT: u16 = 0x000;
/// COB-ID of SYNC (DLC 0): every drive samples on its arrival and answers with TPDO1.
pub const COB_SYNC: u16 = 0x080;
/// COB-ID base of emergency messages.
pub const COB_EMCY: u16 = 0x080;
/// COB-ID base of TPDO1 (feedback).
pub const COB_TPDO1: u16 = 0x180;
/// COB-ID base of RPDO1 (the leg's command, at `COB_RPDO1 +` the leg's first node).
pub const COB_RPDO1: u16 = 0x200;
/// COB-ID base of TPDO2 (echoed cycle and drive diagnostics).
pub const COB_TPDO2: u16 = 0x280;
/// COB-ID base of heartbeat (NMT error control).
pub const COB_HEARTBEAT: u16 = 0x700;

/// Heartbeat producer period of every drive, milliseconds.
pub const HEARTBEAT_PERIOD_MS: u32 = 100;
/// The master declares a drive lost when no heartbeat arrived for this long,
/// milliseconds (2.5 producer periods).
pub const HEARTBEAT_TIMEOUT_MS: u32 = 250;
/// A drive that receives no valid command for this long disables its output,
/// sets [`DriveStatus::COMMAND_TIMEOUT`] and sends EMCY
/// [`EmcyCode::GUARDING`], milliseconds.
pub const COMMAND_TIMEOUT_MS: u32 = 5;
/// The drive sends TPDO2 after TPDO1 when its extended cycle of the last
/// applied command ([`DriveCycleCounter`]) is a multiple of this and was not
/// reported yet (every 100 ms at 1 kHz).
pub const TPDO2_EVERY_N_CYCLES: u32 = 100;
/// Data length of RPDO1 (the leg's command).
pub const RPDO1_DLC: u8 = 8;
/// Data length of SYNC (no counter).
pub const SYNC_DLC: u8 = 0;
/// Motor slots of one command frame: the three motors of a leg.
pub const COMMAND_SLOTS: usize = 3;
/// Bits of the mode byte per slot (slot *k* at bits `2k..2k+2`; bits 6–7 reserved, 0).
const MODE_BITS_PER_SLOT: u32 = 2;
const MODE_RESERVED_MASK: u8 = 0xC0;

/// A classic CAN data frame with an 11-bit identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct CanFrame {
    /// 11-bit identifier (COB-ID), `0..=0x7FF`.
    pub id: u16,
    /// Data length code, `0..=8`.
    pub len: u8,
    /// Payload; bytes at and beyond `len` are not part of the frame.
    pub data: [u8; 8],
}

impl CanFrame {
    /// Frame with `payload` (zero padded), `None` if `id` is not 11-bit or
    /// the payload is longer than 8 bytes.
    pub fn new(id: u16, payload: &[u8]) -> Option<Self> {
        if id > CAN_MAX_STANDARD_ID {
            return None;
        }
        let len = u8::try_from(payload.len()).ok().filter(|&l| l <= 8)?;
        let mut data = [0u8; 8];
        data.get_mut(..payload.len())?.copy_from_slice(payload);
        Some(Self { id, len, data })
    }

    /// The `len` payload bytes (at most 8).
    pub fn payload(&self) -> &[u8] {
        let len = usize::from(self.len).min(self.data.len());
        self.data.get(..len).unwrap_or(&[])
    }
}

/// A CANopen node id, `1..=127`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId(u8);

impl NodeId {
    /// Node id, `None` outside `1..=127`.
    pub const fn new(id: u8) -> Option<Self> {
        if id >= 1 && id <= 127 {
            Some(Self(id))
        } else {
            None
        }
    }

    /// The id.
    pub const fn get(self) -> u8 {
        self.0
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// The set of node ids configured on one bus.
///
/// Default assignment: nodes 1–3 are the right leg's motors, 4–6 the left
/// leg's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct NodeSet(u128);

/// Why a list of node ids is not a valid [`NodeSet`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum NodeSetError {
    /// Outside `1..=127`.
    #[error("node id {0} is outside 1..=127")]
    InvalidNodeId(u8),
    /// Listed twice (two motors on one id).
    #[error("node id {0} is listed twice")]
    Duplicate(u8),
}

impl NodeSet {
    /// No node.
    pub const EMPTY: Self = Self(0);
    /// Default right-leg nodes 1, 2, 3.
    pub const RIGHT_LEG: Self = Self(0b1110);
    /// Default left-leg nodes 4, 5, 6.
    pub const LEFT_LEG: Self = Self(0b111_0000);
    /// Default nodes 1..=6 of both legs on one bus.
    pub const BOTH_LEGS: Self = Self(0b111_1110);

    /// The set plus `node`.
    pub const fn with(self, node: NodeId) -> Self {
        Self(self.0 | 1u128 << node.0)
    }

    /// True if `node` is in the set.
    pub const fn contains(self, node: NodeId) -> bool {
        self.contains_raw(node.0)
    }

    const fn contains_raw(self, id: u8) -> bool {
        id >= 1 && id <= 127 && self.0 & (1u128 << id) != 0
    }

    /// Number of nodes.
    pub const fn len(self) -> u32 {
        self.0.count_ones()
    }

    /// True if no node is configured.
    pub const fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// The nodes in ascending order.
    pub fn iter(self) -> impl Iterator<Item = NodeId> {
        (1u8..=127)
            .filter_map(NodeId::new)
            .filter(move |&n| self.contains(n))
    }

    /// Set from raw ids, rejecting invalid and duplicate ids.
    pub fn from_ids(ids: &[u8]) -> Result<Self, NodeSetError> {
        let mut set = Self::EMPTY;
        for &id in ids {
            let node = NodeId::new(id).ok_or(NodeSetError::InvalidNodeId(id))?;
            if set.contains(node) {
                return Err(NodeSetError::Duplicate(id));
            }
            set = set.with(node);
        }
        Ok(set)
    }
}

/// RPDO1: the command of one cycle for the three motors of a leg. COB-ID
/// `0x200 +` the leg's first node (its joint 1), DLC 8; every drive of the leg
/// receives it and applies its own slot (the joint index of its motor).
///
/// | byte | field |
/// |------|-------|
/// | 0–1 | slot 0 `voltage_mv` i16 LE |
/// | 2–3 | slot 1 `voltage_mv` i16 LE |
/// | 4–5 | slot 2 `voltage_mv` i16 LE |
/// | 6 | modes: slot *k*'s [`DriveMode`] in bits `2k..2k+2`; bits 6–7 reserved, 0 |
/// | 7 | sequence u8 = `cycle & 0xFF` |
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanCommand {
    /// The node the frame is addressed to: the leg's first node.
    pub node: NodeId,
    /// The wrapping sequence byte: the low byte of the master's command number (one per
    /// command frame sent, brakes and zero commands included, so each is newer than the last).
    pub seq: u8,
    /// What each slot's drive applies.
    pub motors: [WireCommand; COMMAND_SLOTS],
}

impl CanCommand {
    /// The command numbered `number` by the master (only its low byte goes on the wire).
    pub const fn numbered(node: NodeId, number: u64, motors: [WireCommand; COMMAND_SLOTS]) -> Self {
        Self {
            node,
            seq: number as u8,
            motors,
        }
    }
}

/// The drive side's 32-bit extension of the received 8-bit sequence bytes:
/// the low byte is the last sequence, the upper 24 bits count the wraps since
/// [`DriveCycleCounter::new`] (start-up or NMT reset). Exact while fewer than
/// 128 consecutive commands are lost. It is the `cycle_echo` of TPDO2.
///
/// [`DriveCycleCounter::accept`] is the drive's replay guard: a command whose
/// sequence is not newer than the last applied one (the same byte, or up to
/// 128 behind: a duplicated, delayed or replayed frame) is not applied. A
/// master that restarted its numbering is followed once
/// [`RESYNC_AFTER_CONSECUTIVE`] refused commands in a row carry consecutive
/// sequence bytes (3 ms at 1 kHz, within the drive's 5 ms guarding time).
/// The guard's rule is [`crate::seq::ReplayGuard`], the serial MCU's too.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriveCycleCounter {
    last: Option<u32>,
    guard: ReplayGuard<u8>,
}

/// Refused commands in a row with consecutive sequence bytes after which a
/// drive follows a master that restarted its numbering (the rule of
/// [`ReplayGuard`]).
pub use crate::seq::RESYNC_AFTER_CONSECUTIVE;

impl DriveCycleCounter {
    /// A counter that has seen no command.
    pub const fn new() -> Self {
        Self {
            last: None,
            guard: ReplayGuard::new(),
        }
    }

    /// Extends `seq` (the sequence byte of a received command) and returns the
    /// extended cycle. A sequence up to 128 behind the last one (a late or
    /// repeated frame) maps to the past without moving the counter.
    pub fn extend(&mut self, seq: u8) -> u32 {
        let Some(last) = self.last else {
            self.last = Some(u32::from(seq));
            return u32::from(seq);
        };
        let d = seq.wrapping_sub(last as u8);
        if d < 128 {
            let next = last.wrapping_add(u32::from(d));
            self.last = Some(next);
            next
        } else {
            last.wrapping_sub(u32::from(d.wrapping_neg()))
        }
    }

    /// The replay guard: `Some(extended cycle)` when a command with `seq` is to
    /// be applied (newer than the last applied one, or the
    /// [`RESYNC_AFTER_CONSECUTIVE`]th consecutive sequence of a restarted
    /// master), `None` when it must not be (see the type's documentation).
    pub fn accept(&mut self, seq: u8) -> Option<u32> {
        match self.guard.admit(self.last.map(|l| l as u8), seq) {
            Admission::Newer => Some(self.extend(seq)),
            Admission::Resync => {
                // A restarted master: its numbering from here on, the wrap count kept.
                let last = self.last.unwrap_or(0);
                self.last = Some((last & !0xFF).wrapping_add(0x100) | u32::from(seq));
                self.last
            }
            Admission::Refused => None,
        }
    }

    /// The newest extended cycle, `None` before the first command.
    pub const fn last(&self) -> Option<u32> {
        self.last
    }
}

/// TPDO1: one motor's feedback, answering one SYNC: sampled when the SYNC
/// arrived. COB-ID `0x180 + node`, DLC 8. A drive answers SYNC only once it
/// has applied a command since its start or reset (before that it has no
/// sequence to echo).
///
/// | byte | field |
/// |------|-------|
/// | 0–3 | `encoder_counts` i32 LE |
/// | 4–5 | `current_ma` i16 LE |
/// | 6 | status u8 ([`DriveStatus`]) |
/// | 7 | `seq_echo` u8: sequence byte of the last command the drive had applied when it sampled |
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFeedback {
    /// Sending drive.
    pub node: NodeId,
    /// Sequence byte of the last command applied when sampled.
    pub seq_echo: u8,
    /// Measured state.
    pub feedback: WireFeedback,
}

impl CanFeedback {
    /// The cycle of the command this feedback shows applied, given the latest
    /// cycle the master has sent to this node: the newest cycle
    /// `<= latest_sent_cycle` whose low byte is `seq_echo` (wrapping). Exact
    /// as long as the answer is less than 256 cycles late; anything older is
    /// stale anyway.
    pub const fn answered_cycle(&self, latest_sent_cycle: u32) -> u32 {
        let behind = (latest_sent_cycle as u8).wrapping_sub(self.seq_echo);
        latest_sent_cycle.wrapping_sub(behind as u32)
    }
}

/// TPDO2: the drive's extended cycle plus slow drive diagnostics. COB-ID
/// `0x280 + node`, DLC 8. Sent right after TPDO1 when the drive's extended
/// cycle of the last applied command ([`DriveCycleCounter`]) is a multiple of
/// [`TPDO2_EVERY_N_CYCLES`] and was not reported in a TPDO2 yet.
///
/// | byte | field |
/// |------|-------|
/// | 0–3 | `cycle_echo` u32 LE |
/// | 4–5 | `drive_temp_decidegc` i16 LE (0.1 °C) |
/// | 6–7 | `bus_voltage_mv` u16 LE |
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFeedbackExt {
    /// Sending drive.
    pub node: NodeId,
    /// The drive's extended cycle of the last applied command
    /// ([`DriveCycleCounter`]): its low byte is TPDO1's `seq_echo`.
    pub cycle_echo: u32,
    /// Power-stage temperature, 0.1 °C.
    pub drive_temp_decidegc: i16,
    /// DC-link voltage, millivolts.
    pub bus_voltage_mv: u16,
}

/// NMT state of a node as reported by its heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum NmtState {
    /// Boot-up message: the node just (re)started (0x00).
    BootUp = 0x00,
    /// Stopped: no PDOs (0x04).
    Stopped = 0x04,
    /// Operational: PDOs exchanged (0x05).
    Operational = 0x05,
    /// Pre-operational: no PDOs, configuration allowed (0x7F).
    PreOperational = 0x7F,
}

impl NmtState {
    /// State for a wire value, `None` for undefined values.
    pub const fn from_u8(value: u8) -> Option<Self> {
        match value {
            0x00 => Some(Self::BootUp),
            0x04 => Some(Self::Stopped),
            0x05 => Some(Self::Operational),
            0x7F => Some(Self::PreOperational),
            _ => None,
        }
    }
}

/// Heartbeat of a drive. COB-ID `0x700 + node`, DLC 1: the [`NmtState`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Heartbeat {
    /// Sending drive.
    pub node: NodeId,
    /// Its NMT state.
    pub state: NmtState,
}

/// A CiA 301 emergency error code. Any value can appear on the wire; the
/// constants are the ones this protocol's drives use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct EmcyCode(pub u16);

impl EmcyCode {
    /// Error reset: every previously reported error is gone.
    pub const NO_ERROR: Self = Self(0x0000);
    /// Generic error.
    pub const GENERIC: Self = Self(0x1000);
    /// Continuous over-current (device output side).
    pub const OVER_CURRENT: Self = Self(0x2310);
    /// DC-link over-voltage.
    pub const OVER_VOLTAGE: Self = Self(0x3210);
    /// DC-link under-voltage.
    pub const UNDER_VOLTAGE: Self = Self(0x3220);
    /// Excess device temperature.
    pub const OVER_TEMPERATURE: Self = Self(0x4210);
    /// Incremental encoder fault.
    pub const ENCODER: Self = Self(0x7305);
    /// CAN overrun: the drive lost received frames.
    pub const CAN_OVERRUN: Self = Self(0x8110);
    /// Life guarding / heartbeat error: no valid command for
    /// [`COMMAND_TIMEOUT_MS`].
    pub const GUARDING: Self = Self(0x8130);

    /// Short description of the known codes.
    pub const fn description(self) -> Option<&'static str> {
        Some(match self.0 {
            0x0000 => "error reset / no error",
            0x1000 => "generic error",
            0x2310 => "continuous over-current",
            0x3210 => "DC-link over-voltage",
            0x3220 => "DC-link under-voltage",
            0x4210 => "excess device temperature",
            0x7305 => "incremental encoder fault",
            0x8110 => "CAN overrun (frames lost)",
            0x8130 => "life guard / heartbeat error (command timeout)",
            _ => return None,
        })
    }
}

/// CiA 301 error register (object 0x1001) carried in every EMCY.
///
/// Bits: 0 generic, 1 current, 2 voltage, 3 temperature, 4 communication,
/// 5 device-profile specific, 6 reserved (must be 0), 7 manufacturer specific.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct ErrorRegister(u8);

impl ErrorRegister {
    /// No error.
    pub const NONE: Self = Self(0);
    /// Generic error (set whenever any error is present).
    pub const GENERIC: Self = Self(1 << 0);
    /// Current.
    pub const CURRENT: Self = Self(1 << 1);
    /// Voltage.
    pub const VOLTAGE: Self = Self(1 << 2);
    /// Temperature.
    pub const TEMPERATURE: Self = Self(1 << 3);
    /// Communication error (overrun, error state, guarding).
    pub const COMMUNICATION: Self = Self(1 << 4);
    /// Device-profile specific.
    pub const DEVICE_PROFILE: Self = Self(1 << 5);
    /// Manufacturer specific.
    pub const MANUFACTURER: Self = Self(1 << 7);
    /// Reserved bits, must be zero.
    pub const RESERVED_MASK: u8 = 1 << 6;

    /// Register from wire bits, `None` if the reserved bit is set.
    pub const fn from_bits(bits: u8) -> Option<Self> {
        if bits & Self::RESERVED_MASK != 0 {
            None
        } else {
            Some(Self(bits))
        }
    }

    /// Wire bits.
    pub const fn bits(self) -> u8 {
        self.0
    }

    /// Bitwise union.
    pub const fn union(self, other: Self) -> Self {
        Self(self.0 | other.0)
    }

    /// True if every bit of `other` is set in `self`.
    pub const fn contains(self, other: Self) -> bool {
        self.0 & other.0 == other.0
    }
}

/// Emergency message. COB-ID `0x080 + node`, DLC 8.
///
/// | byte | field |
/// |------|-------|
/// | 0–1 | `code` u16 LE ([`EmcyCode`]) |
/// | 2 | `error_register` u8 ([`ErrorRegister`]) |
/// | 3–7 | `manufacturer` bytes |
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Emergency {
    /// Sending drive.
    pub node: NodeId,
    /// Error code.
    pub code: EmcyCode,
    /// Error register after the event.
    pub error_register: ErrorRegister,
    /// Manufacturer-specific bytes (our drives: 0–1 = motor current in mA
    /// i16 LE at the event, 2–3 = DC-link voltage in mV u16 LE, 4 = drive
    /// status bits at the event).
    pub manufacturer: [u8; 5],
}

/// NMT command specifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum NmtCommand {
    /// Start remote node → operational (0x01).
    Start = 0x01,
    /// Stop remote node → stopped (0x02).
    Stop = 0x02,
    /// Enter pre-operational (0x80).
    EnterPreOperational = 0x80,
    /// Reset node: full application reset, then boot-up (0x81).
    ResetNode = 0x81,
    /// Reset communication, then boot-up (0x82).
    ResetCommunication = 0x82,
}

impl NmtCommand {
    /// Command for a wire value, `None` for undefined values.
    pub const fn from_u8(value: u8) -> Option<Self> {
        match value {
            0x01 => Some(Self::Start),
            0x02 => Some(Self::Stop),
            0x80 => Some(Self::EnterPreOperational),
            0x81 => Some(Self::ResetNode),
            0x82 => Some(Self::ResetCommunication),
            _ => None,
        }
    }
}

/// NMT module control. COB-ID `0x000`, DLC 2: `[command, node]`, node 0
/// addresses all nodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Nmt {
    /// What to do.
    pub command: NmtCommand,
    /// Addressed node, `None` = all nodes (wire value 0).
    pub target: Option<NodeId>,
}

/// Any message of the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CanMessage {
    /// SYNC: sample now and answer with TPDO1.
    Sync,
    /// RPDO1 command of a leg.
    Command(CanCommand),
    /// TPDO1 feedback.
    Feedback(CanFeedback),
    /// TPDO2 echoed cycle and diagnostics.
    FeedbackExt(CanFeedbackExt),
    /// Heartbeat.
    Heartbeat(Heartbeat),
    /// Emergency.
    Emergency(Emergency),
    /// NMT module control.
    Nmt(Nmt),
}

/// Field of a CAN message that held an impossible value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CanField {
    /// Command mode byte (a slot's mode undefined, or a reserved bit set).
    Mode,
    /// Feedback status byte (reserved bit set).
    Status,
    /// Heartbeat NMT state.
    NmtState,
    /// EMCY error register (reserved bit set).
    ErrorRegister,
    /// NMT command specifier.
    NmtCommand,
    /// NMT target node (> 127).
    NmtNode,
}

impl fmt::Display for CanField {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Mode => "mode",
            Self::Status => "status (reserved bit)",
            Self::NmtState => "NMT state",
            Self::ErrorRegister => "error register (reserved bit)",
            Self::NmtCommand => "NMT command",
            Self::NmtNode => "NMT node",
        })
    }
}

/// Why a frame was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CanDecodeError {
    /// The identifier does not fit in 11 bits.
    #[error("CAN id {id:#x} is not an 11-bit identifier")]
    NotStandardId {
        /// Received id.
        id: u16,
    },
    /// The identifier is not used by this protocol (includes node 0 of the
    /// per-node functions other than SYNC 0x080).
    #[error("CAN id {id:#05x} is not used by the protocol")]
    UnknownId {
        /// Received id.
        id: u16,
    },
    /// A per-node message (or an NMT command) for a node not configured on
    /// this bus.
    #[error("CAN id {id:#05x}: node {node} is not configured on this bus")]
    NodeNotConfigured {
        /// Received id.
        id: u16,
        /// Node id from the COB-ID or the NMT payload.
        node: u8,
    },
    /// The data length code does not match the message.
    #[error("CAN id {id:#05x}: DLC {got}, expected {expected}")]
    BadDlc {
        /// Received id.
        id: u16,
        /// DLC the message has.
        expected: u8,
        /// DLC received.
        got: u8,
    },
    /// A field holds a value the protocol does not define.
    #[error("CAN id {id:#05x}: {field} has impossible value {value:#x}")]
    BadValue {
        /// Received id.
        id: u16,
        /// Offending field.
        field: CanField,
        /// Its raw value.
        value: u32,
    },
}

/// Outcome counters of a [`CanDecoder`]. Every decoded frame increments
/// exactly one field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CanDecodeStats {
    /// Frames decoded.
    pub frames_ok: u64,
    /// [`CanDecodeError::NotStandardId`].
    pub not_standard_id: u64,
    /// [`CanDecodeError::UnknownId`].
    pub unknown_id: u64,
    /// [`CanDecodeError::NodeNotConfigured`].
    pub node_not_configured: u64,
    /// [`CanDecodeError::BadDlc`].
    pub bad_dlc: u64,
    /// [`CanDecodeError::BadValue`].
    pub bad_value: u64,
}

impl CanDecodeStats {
    /// Frames rejected, all kinds.
    pub fn errors(&self) -> u64 {
        self.not_standard_id
            .saturating_add(self.unknown_id)
            .saturating_add(self.node_not_configured)
            .saturating_add(self.bad_dlc)
            .saturating_add(self.bad_value)
    }

    fn record(&mut self, result: &Result<CanMessage, CanDecodeError>) {
        let counter = match result {
            Ok(_) => &mut self.frames_ok,
            Err(CanDecodeError::NotStandardId { .. }) => &mut self.not_standard_id,
            Err(CanDecodeError::UnknownId { .. }) => &mut self.unknown_id,
            Err(CanDecodeError::NodeNotConfigured { .. }) => &mut self.node_not_configured,
            Err(CanDecodeError::BadDlc { .. }) => &mut self.bad_dlc,
            Err(CanDecodeError::BadValue { .. }) => &mut self.bad_value,
        };
        *counter = counter.saturating_add(1);
    }
}

/// Decoder for one bus: [`decode`] against the bus's configured nodes, with
/// every outcome counted.
///
/// A drive configures only its own node (and should filter in hardware to
/// `0x000` and `0x200 + node`); the master configures all drives of the bus.
#[derive(Debug, Clone)]
pub struct CanDecoder {
    nodes: NodeSet,
    stats: CanDecodeStats,
}

impl CanDecoder {
    /// Decoder accepting messages of `nodes`.
    pub const fn new(nodes: NodeSet) -> Self {
        Self {
            nodes,
            stats: CanDecodeStats {
                frames_ok: 0,
                not_standard_id: 0,
                unknown_id: 0,
                node_not_configured: 0,
                bad_dlc: 0,
                bad_value: 0,
            },
        }
    }

    /// Decode one frame and count the outcome.
    pub fn decode(&mut self, frame: &CanFrame) -> Result<CanMessage, CanDecodeError> {
        let result = decode(frame, self.nodes);
        self.stats.record(&result);
        result
    }

    /// Outcome counters since construction.
    pub fn stats(&self) -> &CanDecodeStats {
        &self.stats
    }

    /// The configured nodes.
    pub fn nodes(&self) -> NodeSet {
        self.nodes
    }
}

impl CanMessage {
    /// The node this message comes from or is addressed to; `None` for NMT
    /// broadcast and SYNC.
    pub fn node(&self) -> Option<NodeId> {
        match self {
            Self::Sync => None,
            Self::Command(m) => Some(m.node),
            Self::Feedback(m) => Some(m.node),
            Self::FeedbackExt(m) => Some(m.node),
            Self::Heartbeat(m) => Some(m.node),
            Self::Emergency(m) => Some(m.node),
            Self::Nmt(m) => m.target,
        }
    }

    /// The frame carrying this message. Infallible: every field value of the
    /// typed message is encodable.
    pub fn encode(&self) -> CanFrame {
        let mut data = [0u8; 8];
        let mut w = Writer::new(&mut data);
        let id = match self {
            Self::Sync => COB_SYNC,
            Self::Command(m) => {
                let mut modes = 0u8;
                for (k, c) in m.motors.iter().enumerate() {
                    w.i16(c.voltage_mv);
                    modes |= c.mode.as_u8() << (MODE_BITS_PER_SLOT * k as u32);
                }
                w.u8(modes);
                w.u8(m.seq);
                COB_RPDO1 + u16::from(m.node.0)
            }
            Self::Feedback(m) => {
                w.i32(m.feedback.encoder_counts);
                w.i16(m.feedback.current_ma);
                w.u8(m.feedback.status.bits());
                w.u8(m.seq_echo);
                COB_TPDO1 + u16::from(m.node.0)
            }
            Self::FeedbackExt(m) => {
                w.u32(m.cycle_echo);
                w.i16(m.drive_temp_decidegc);
                w.u16(m.bus_voltage_mv);
                COB_TPDO2 + u16::from(m.node.0)
            }
            Self::Heartbeat(m) => {
                w.u8(m.state as u8);
                COB_HEARTBEAT + u16::from(m.node.0)
            }
            Self::Emergency(m) => {
                w.u16(m.code.0);
                w.u8(m.error_register.bits());
                w.bytes(&m.manufacturer);
                COB_EMCY + u16::from(m.node.0)
            }
            Self::Nmt(m) => {
                w.u8(m.command as u8);
                w.u8(m.target.map_or(0, NodeId::get));
                COB_NMT
            }
        };
        // Every arm writes at most 8 bytes into the 8-byte buffer.
        let len = w.finish().unwrap_or(0) as u8;
        CanFrame { id, len, data }
    }
}

impl From<CanCommand> for CanMessage {
    fn from(m: CanCommand) -> Self {
        Self::Command(m)
    }
}
impl From<CanFeedback> for CanMessage {
    fn from(m: CanFeedback) -> Self {
        Self::Feedback(m)
    }
}
impl From<CanFeedbackExt> for CanMessage {
    fn from(m: CanFeedbackExt) -> Self {
        Self::FeedbackExt(m)
    }
}
impl From<Heartbeat> for CanMessage {
    fn from(m: Heartbeat) -> Self {
        Self::Heartbeat(m)
    }
}
impl From<Emergency> for CanMessage {
    fn from(m: Emergency) -> Self {
        Self::Emergency(m)
    }
}
impl From<Nmt> for CanMessage {
    fn from(m: Nmt) -> Self {
        Self::Nmt(m)
    }
}

#[derive(Clone, Copy)]
enum Kind {
    Nmt,
    Sync,
    Emcy,
    Tpdo1,
    Rpdo1,
    Tpdo2,
    Heartbeat,
}

impl Kind {
    const fn dlc(self) -> u8 {
        match self {
            Self::Nmt => 2,
            Self::Sync => SYNC_DLC,
            Self::Heartbeat => 1,
            Self::Rpdo1 => RPDO1_DLC,
            Self::Emcy | Self::Tpdo1 | Self::Tpdo2 => 8,
        }
    }
}

/// Decode `frame`, accepting per-node messages only from (or for) `nodes`.
///
/// Checks, in order: 11-bit id, id used by the protocol, node configured,
/// exact DLC, field values. Never panics.
pub fn decode(frame: &CanFrame, nodes: NodeSet) -> Result<CanMessage, CanDecodeError> {
    let id = frame.id;
    if id > CAN_MAX_STANDARD_ID {
        return Err(CanDecodeError::NotStandardId { id });
    }
    let function = id >> 7;
    let node_raw = (id & 0x7F) as u8;
    let kind = match (function, node_raw) {
        (0x0, 0) => Kind::Nmt,
        (0x1, 0) => Kind::Sync,
        (_, 0) => return Err(CanDecodeError::UnknownId { id }),
        (0x1, _) => Kind::Emcy,
        (0x3, _) => Kind::Tpdo1,
        (0x4, _) => Kind::Rpdo1,
        (0x5, _) => Kind::Tpdo2,
        (0xE, _) => Kind::Heartbeat,
        _ => return Err(CanDecodeError::UnknownId { id }),
    };
    let node = match kind {
        Kind::Nmt | Kind::Sync => None,
        _ => match NodeId::new(node_raw) {
            Some(node) if nodes.contains(node) => Some(node),
            _ => {
                return Err(CanDecodeError::NodeNotConfigured { id, node: node_raw });
            }
        },
    };
    if frame.len != kind.dlc() {
        return Err(CanDecodeError::BadDlc {
            id,
            expected: kind.dlc(),
            got: frame.len,
        });
    }
    let bad = |field: CanField, value: u32| CanDecodeError::BadValue { id, field, value };
    let mut r = Reader::new(frame.payload());
    // DLC was checked, so these reads cannot fail; a short read would still
    // be reported rather than panic.
    let short = CanDecodeError::BadDlc {
        id,
        expected: kind.dlc(),
        got: frame.len,
    };
    let message = match (kind, node) {
        (Kind::Nmt, _) => {
            let cs = r.u8().ok_or(short)?;
            let target = r.u8().ok_or(short)?;
            let command = NmtCommand::from_u8(cs).ok_or(bad(CanField::NmtCommand, cs.into()))?;
            let target = match target {
                0 => None,
                t => {
                    let node = NodeId::new(t).ok_or(bad(CanField::NmtNode, t.into()))?;
                    if !nodes.contains(node) {
                        return Err(CanDecodeError::NodeNotConfigured { id, node: t });
                    }
                    Some(node)
                }
            };
            CanMessage::Nmt(Nmt { command, target })
        }
        (Kind::Sync, _) => CanMessage::Sync,
        (_, None) => return Err(CanDecodeError::UnknownId { id }),
        (Kind::Rpdo1, Some(node)) => {
            let mut volts = [0i16; COMMAND_SLOTS];
            for v in &mut volts {
                *v = r.i16().ok_or(short)?;
            }
            let modes = r.u8().ok_or(short)?;
            let seq = r.u8().ok_or(short)?;
            if modes & MODE_RESERVED_MASK != 0 {
                return Err(bad(CanField::Mode, modes.into()));
            }
            let mut motors = [WireCommand::DISABLED; COMMAND_SLOTS];
            for (k, (m, voltage_mv)) in motors.iter_mut().zip(volts).enumerate() {
                let raw = (modes >> (MODE_BITS_PER_SLOT * k as u32)) & 0b11;
                let mode = DriveMode::from_u8(raw).ok_or(bad(CanField::Mode, modes.into()))?;
                *m = WireCommand { voltage_mv, mode };
            }
            CanMessage::Command(CanCommand { node, seq, motors })
        }
        (Kind::Tpdo1, Some(node)) => {
            let encoder_counts = r.i32().ok_or(short)?;
            let current_ma = r.i16().ok_or(short)?;
            let status = r.u8().ok_or(short)?;
            let seq_echo = r.u8().ok_or(short)?;
            let status =
                DriveStatus::from_bits(status).ok_or(bad(CanField::Status, status.into()))?;
            CanMessage::Feedback(CanFeedback {
                node,
                seq_echo,
                feedback: WireFeedback {
                    encoder_counts,
                    current_ma,
                    status,
                },
            })
        }
        (Kind::Tpdo2, Some(node)) => CanMessage::FeedbackExt(CanFeedbackExt {
            node,
            cycle_echo: r.u32().ok_or(short)?,
            drive_temp_decidegc: r.i16().ok_or(short)?,
            bus_voltage_mv: r.u16().ok_or(short)?,
        }),
        (Kind::Heartbeat, Some(node)) => {
            let state = r.u8().ok_or(short)?;
            let state = NmtState::from_u8(state).ok_or(bad(CanField::NmtState, state.into()))?;
            CanMessage::Heartbeat(Heartbeat { node, state })
        }
        (Kind::Emcy, Some(node)) => {
            let code = EmcyCode(r.u16().ok_or(short)?);
            let reg = r.u8().ok_or(short)?;
            let manufacturer = r.array::<5>().ok_or(short)?;
            let error_register =
                ErrorRegister::from_bits(reg).ok_or(bad(CanField::ErrorRegister, reg.into()))?;
            CanMessage::Emergency(Emergency {
                node,
                code,
                error_register,
                manufacturer,
            })
        }
    };
    Ok(message)
}
