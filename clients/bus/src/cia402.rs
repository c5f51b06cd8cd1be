//! The CiA 402 device profile for drives, as the `can_cia402` backend and the emulator's
//! `--profile cia402` use it: statusword decode with the standard masks, controlword commands,
//! the power state machine (device side [`PowerState::next`], master side
//! [`controlword_toward`]), the cyclic PDO layouts of one leg, and the one conversion of the
//! daemon's output voltage into a target torque ([`TorqueScale`]).
//!
//! docs/PROTOCOL.md §9 specifies the profile on the bus; this module and that section agree, and
//! the tests (`clients/bus/tests/cia402.rs`) pin the numbers given there.
//!
//! # Cyclic PDOs of one leg (1 kHz, synchronous)
//!
//! | PDO | COB-ID | DLC | content | transmission |
//! |-----|--------|-----|---------|--------------|
//! | [`LegRpdo`] | `0x200 +` the leg's first node | 8 | controlword `0x6040` (the leg's), target torque `0x6071` of slots 0, 1, 2 | every cycle; each drive maps its own slot and two 16-bit dummies (applied at the next SYNC) |
//! | [`DriveTpdo1`] | `0x180 + node` | 8 | statusword `0x6041`, position actual `0x6064`, current actual `0x6078` | type 1: every SYNC |
//! | [`DriveTpdo2`] | `0x280 + node` | 6 | velocity actual `0x606C`, torque actual `0x6077` | type [`TPDO2_EVERY_N_SYNCS`]: every 10th SYNC |
//!
//! One command frame for the leg (a shared controlword: the leg is enabled, stopped and reset as
//! one) is what fits the 70 % budget at 1 kHz: three per-drive RPDOs of controlword + torque
//! (3 × 95 bits) would put the leg at 78.2 % (see [`crate::budget::check_cia402_budget`]).

use core::fmt;

use crate::can::{CanFrame, NodeId};
use crate::canopen::{PdoMapping, DUMMY_16};
use crate::wire::{Reader, Writer};

/// Controlword, `0x6040`, u16.
pub const OBJ_CONTROLWORD: u16 = 0x6040;
/// Statusword, `0x6041`, u16.
pub const OBJ_STATUSWORD: u16 = 0x6041;
/// Abort connection option code, `0x6007`, i16 (what the drive does when it loses its master).
pub const OBJ_ABORT_CONNECTION: u16 = 0x6007;
/// Error code, `0x603F`, u16 (the last EMCY's code).
pub const OBJ_ERROR_CODE: u16 = 0x603F;
/// Quick stop option code, `0x605A`, i16.
pub const OBJ_QUICK_STOP_OPTION: u16 = 0x605A;
/// Modes of operation, `0x6060`, i8.
pub const OBJ_MODES_OF_OPERATION: u16 = 0x6060;
/// Modes of operation display, `0x6061`, i8.
pub const OBJ_MODES_DISPLAY: u16 = 0x6061;
/// Position actual value, `0x6064`, i32 (increments).
pub const OBJ_POSITION_ACTUAL: u16 = 0x6064;
/// Velocity actual value, `0x606C`, i32 (velocity units).
pub const OBJ_VELOCITY_ACTUAL: u16 = 0x606C;
/// Target torque, `0x6071`, i16 (‰ of rated torque).
pub const OBJ_TARGET_TORQUE: u16 = 0x6071;
/// Max torque, `0x6072`, u16 (‰ of rated torque).
pub const OBJ_MAX_TORQUE: u16 = 0x6072;
/// Motor rated current, `0x6075`, u32 (mA).
pub const OBJ_RATED_CURRENT: u16 = 0x6075;
/// Motor rated torque, `0x6076`, u32 (mN·m).
pub const OBJ_RATED_TORQUE: u16 = 0x6076;
/// Torque actual value, `0x6077`, i16 (‰ of rated torque).
pub const OBJ_TORQUE_ACTUAL: u16 = 0x6077;
/// Current actual value, `0x6078`, i16 (‰ of rated current).
pub const OBJ_CURRENT_ACTUAL: u16 = 0x6078;
/// Interpolation time period, `0x60C2`: sub 1 value u8, sub 2 index i8 (period = value · 10^index s).
pub const OBJ_INTERPOLATION_PERIOD: u16 = 0x60C2;
/// Target velocity, `0x60FF`, i32 (velocity units).
pub const OBJ_TARGET_VELOCITY: u16 = 0x60FF;
/// Supported drive modes, `0x6502`, u32.
pub const OBJ_SUPPORTED_MODES: u16 = 0x6502;

/// TPDO2 (velocity, torque actual) is sent every this many SYNCs (transmission type 10).
pub const TPDO2_EVERY_N_SYNCS: u8 = 10;
/// DLC of [`LegRpdo`].
pub const LEG_RPDO_DLC: u8 = 8;
/// DLC of [`DriveTpdo1`].
pub const TPDO1_DLC: u8 = 8;
/// DLC of [`DriveTpdo2`].
pub const TPDO2_DLC: u8 = 6;
/// Drives of one leg, one slot each in [`LegRpdo`].
pub const LEG_SLOTS: usize = 3;
/// Abort connection option code 1: the drive signals a fault (Fault reaction → Fault, latched
/// until a fault reset), what the backend configures: a silent master stops the drive.
pub const ABORT_CONNECTION_FAULT: i16 = 1;

/// Modes of operation (`0x6060`) the backend supports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum OperationMode {
    /// Cyclic synchronous velocity (9).
    CyclicSyncVelocity = 9,
    /// Cyclic synchronous torque (10), the default.
    CyclicSyncTorque = 10,
}

impl OperationMode {
    /// The `0x6060` value.
    pub const fn code(self) -> i8 {
        self as i8
    }
    /// The mode of a `0x6060` / `0x6061` value, `None` for modes not supported here.
    pub const fn from_code(code: i8) -> Option<Self> {
        match code {
            9 => Some(Self::CyclicSyncVelocity),
            10 => Some(Self::CyclicSyncTorque),
            _ => None,
        }
    }
    /// Bit of the mode in `0x6502` (supported drive modes): CSV bit 8, CST bit 9.
    pub const fn supported_bit(self) -> u32 {
        match self {
            Self::CyclicSyncVelocity => 1 << 8,
            Self::CyclicSyncTorque => 1 << 9,
        }
    }
}

/// The statusword `0x6041`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Statusword(pub u16);

impl Statusword {
    /// Bit 0: ready to switch on.
    pub const READY_TO_SWITCH_ON: u16 = 1 << 0;
    /// Bit 1: switched on.
    pub const SWITCHED_ON: u16 = 1 << 1;
    /// Bit 2: operation enabled.
    pub const OPERATION_ENABLED: u16 = 1 << 2;
    /// Bit 3: fault.
    pub const FAULT: u16 = 1 << 3;
    /// Bit 4: voltage enabled.
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    /// Bit 5: quick stop (active low: 0 = a quick stop is active).
    pub const QUICK_STOP: u16 = 1 << 5;
    /// Bit 6: switch on disabled.
    pub const SWITCH_ON_DISABLED: u16 = 1 << 6;
    /// Bit 7: warning.
    pub const WARNING: u16 = 1 << 7;
    /// Bit 9: remote (the drive follows the controlword of the bus).
    pub const REMOTE: u16 = 1 << 9;
    /// Bit 10: target reached.
    pub const TARGET_REACHED: u16 = 1 << 10;
    /// Bit 11: internal limit active (e.g. torque limited to `0x6072`).
    pub const INTERNAL_LIMIT: u16 = 1 << 11;
    /// Bit 12 in the cyclic synchronous modes: the drive follows the target value.
    pub const FOLLOWS_TARGET: u16 = 1 << 12;

    /// The power state the state bits show (CiA 402 Table 30), `None` for a pattern it does not
    /// define.
    pub const fn state(self) -> Option<PowerState> {
        let w = self.0;
        // xxxx xxxx x0xx 0000 etc.: mask 0x4F for the states without the quick-stop bit, 0x6F
        // for those with it.
        match (w & 0x4F, w & 0x6F) {
            (0x00, _) => Some(PowerState::NotReadyToSwitchOn),
            (0x40, _) => Some(PowerState::SwitchOnDisabled),
            (0x0F, _) => Some(PowerState::FaultReactionActive),
            (0x08, _) => Some(PowerState::Fault),
            (_, 0x21) => Some(PowerState::ReadyToSwitchOn),
            (_, 0x23) => Some(PowerState::SwitchedOn),
            (_, 0x27) => Some(PowerState::OperationEnabled),
            (_, 0x07) => Some(PowerState::QuickStopActive),
            _ => None,
        }
    }

    /// True when `bit` is set.
    pub const fn has(self, bit: u16) -> bool {
        self.0 & bit != 0
    }
}

/// The power states of a CiA 402 drive (its finite state automaton).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PowerState {
    /// Initialising; no power.
    NotReadyToSwitchOn,
    /// Initialised, high voltage may be applied; output off.
    SwitchOnDisabled,
    /// Output off, ready to switch on.
    ReadyToSwitchOn,
    /// Power stage on, no torque.
    SwitchedOn,
    /// Torque follows the target: the only state in which the motor is driven.
    OperationEnabled,
    /// Decelerating as the quick stop option code says, then Switch on disabled.
    QuickStopActive,
    /// A fault is being handled (decelerating / disabling).
    FaultReactionActive,
    /// A fault is latched; output off until a fault reset.
    Fault,
}

impl PowerState {
    /// The state bits of the statusword (bits 0–3, 5, 6) in this state, with voltage enabled
    /// (bit 4) from `voltage`.
    pub const fn statusword_bits(self, voltage: bool) -> u16 {
        let v = if voltage {
            Statusword::VOLTAGE_ENABLED
        } else {
            0
        };
        match self {
            Self::NotReadyToSwitchOn => 0x00,
            Self::SwitchOnDisabled => 0x40,
            Self::ReadyToSwitchOn => 0x21 | v,
            Self::SwitchedOn => 0x23 | v,
            Self::OperationEnabled => 0x27 | v,
            Self::QuickStopActive => 0x07 | v,
            Self::FaultReactionActive => 0x0F | v,
            Self::Fault => 0x08,
        }
    }

    /// The device's transition on controlword `cw` (the previous one `prev`, for the fault
    /// reset's rising edge of bit 7), CiA 402 §6.3 transitions 2–12, 15, 16 (from Quick stop
    /// active only by disable voltage or the end of the stop, [`PowerState::stopped`]). Transitions 0, 1 (power-up), 13, 14 (faults) are the device's own
    /// ([`PowerState::on_fault`]).
    pub const fn next(self, cw: Controlword, prev: Controlword) -> Self {
        let reset_edge = cw.has(Controlword::FAULT_RESET) && !prev.has(Controlword::FAULT_RESET);
        let command = cw.command();
        match self {
            Self::NotReadyToSwitchOn | Self::FaultReactionActive => self,
            Self::Fault => {
                if reset_edge {
                    Self::SwitchOnDisabled
                } else {
                    self
                }
            }
            Self::SwitchOnDisabled => match command {
                Some(DeviceCommand::Shutdown) => Self::ReadyToSwitchOn,
                _ => self,
            },
            Self::ReadyToSwitchOn => match command {
                Some(DeviceCommand::SwitchOn) => Self::SwitchedOn,
                // 3 + 4 in one step, as most drives do.
                Some(DeviceCommand::EnableOperation) => Self::OperationEnabled,
                Some(DeviceCommand::DisableVoltage) | Some(DeviceCommand::QuickStop) => {
                    Self::SwitchOnDisabled
                }
                _ => self,
            },
            Self::SwitchedOn => match command {
                Some(DeviceCommand::EnableOperation) => Self::OperationEnabled,
                Some(DeviceCommand::Shutdown) => Self::ReadyToSwitchOn,
                Some(DeviceCommand::DisableVoltage) | Some(DeviceCommand::QuickStop) => {
                    Self::SwitchOnDisabled
                }
                _ => self,
            },
            Self::OperationEnabled => match command {
                Some(DeviceCommand::SwitchOn) => Self::SwitchedOn,
                Some(DeviceCommand::Shutdown) => Self::ReadyToSwitchOn,
                Some(DeviceCommand::DisableVoltage) => Self::SwitchOnDisabled,
                Some(DeviceCommand::QuickStop) => Self::QuickStopActive,
                _ => self,
            },
            Self::QuickStopActive => match command {
                Some(DeviceCommand::DisableVoltage) => Self::SwitchOnDisabled,
                _ => self,
            },
        }
    }

    /// Transition 13: a fault in any state but Fault → Fault reaction active.
    pub const fn on_fault(self) -> Self {
        match self {
            Self::Fault | Self::FaultReactionActive => self,
            _ => Self::FaultReactionActive,
        }
    }

    /// Transitions 12 (the quick stop ended) and 14 (the fault reaction ended): the motor has
    /// stopped.
    pub const fn stopped(self) -> Self {
        match self {
            Self::QuickStopActive => Self::SwitchOnDisabled,
            Self::FaultReactionActive => Self::Fault,
            _ => self,
        }
    }

    /// True in the one state that drives the motor.
    pub const fn drives(self) -> bool {
        matches!(self, Self::OperationEnabled)
    }

    /// Short name, as CiA 402 writes it.
    pub const fn name(self) -> &'static str {
        match self {
            Self::NotReadyToSwitchOn => "Not ready to switch on",
            Self::SwitchOnDisabled => "Switch on disabled",
            Self::ReadyToSwitchOn => "Ready to switch on",
            Self::SwitchedOn => "Switched on",
            Self::OperationEnabled => "Operation enabled",
            Self::QuickStopActive => "Quick stop active",
            Self::FaultReactionActive => "Fault reaction active",
            Self::Fault => "Fault",
        }
    }
}

impl fmt::Display for PowerState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The controlword `0x6040`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Controlword(pub u16);

/// The device control commands of the controlword's bits 0–3 and 7 (CiA 402 Table 28).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DeviceCommand {
    /// `0xxx x110`: transitions 2, 6, 8.
    Shutdown,
    /// `0xxx 0111`: transition 3 (and 5, disable operation).
    SwitchOn,
    /// `0xxx 1111`: transitions 4, 16 (and 3 + 4).
    EnableOperation,
    /// `0xxx xx0x`: transitions 7, 9, 10, 12.
    DisableVoltage,
    /// `0xxx x01x`: transitions 7, 10, 11.
    QuickStop,
}

impl Controlword {
    /// Bit 0: switch on.
    pub const SWITCH_ON: u16 = 1 << 0;
    /// Bit 1: enable voltage.
    pub const ENABLE_VOLTAGE: u16 = 1 << 1;
    /// Bit 2: quick stop (active low).
    pub const QUICK_STOP: u16 = 1 << 2;
    /// Bit 3: enable operation.
    pub const ENABLE_OPERATION: u16 = 1 << 3;
    /// Bit 7: fault reset (its rising edge).
    pub const FAULT_RESET: u16 = 1 << 7;
    /// Bit 8: halt.
    pub const HALT: u16 = 1 << 8;

    /// Shutdown `0x0006`.
    pub const CMD_SHUTDOWN: Self = Self(0x0006);
    /// Switch on `0x0007` (also disable operation).
    pub const CMD_SWITCH_ON: Self = Self(0x0007);
    /// Enable operation `0x000F`.
    pub const CMD_ENABLE_OPERATION: Self = Self(0x000F);
    /// Disable voltage `0x0000`.
    pub const CMD_DISABLE_VOLTAGE: Self = Self(0x0000);
    /// Quick stop `0x0002`.
    pub const CMD_QUICK_STOP: Self = Self(0x0002);
    /// Fault reset `0x0080` (acts on its rising edge; the other bits are disable voltage).
    pub const CMD_FAULT_RESET: Self = Self(0x0080);

    /// True when `bit` is set.
    pub const fn has(self, bit: u16) -> bool {
        self.0 & bit != 0
    }

    /// The device command of bits 0–3 (bit 7, fault reset, acts by its rising edge in Fault
    /// only, [`PowerState::next`]; in the other states `0x0080` is disable voltage).
    pub const fn command(self) -> Option<DeviceCommand> {
        let b = self.0 & 0x0F;
        if b & Self::ENABLE_VOLTAGE == 0 {
            Some(DeviceCommand::DisableVoltage)
        } else if b & Self::QUICK_STOP == 0 {
            Some(DeviceCommand::QuickStop)
        } else if b & Self::SWITCH_ON == 0 {
            Some(DeviceCommand::Shutdown)
        } else if b & Self::ENABLE_OPERATION == 0 {
            Some(DeviceCommand::SwitchOn)
        } else {
            Some(DeviceCommand::EnableOperation)
        }
    }
}

/// What the master wants of a drive's power state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PowerGoal {
    /// Operation enabled (the operator enabled; the path 2 → 3 → 4 from Switch on disabled).
    Enabled,
    /// Output off, the motor coasting: disable voltage (daemon Disabled/Fault: 0 V).
    Disabled,
    /// Quick stop (E-stop: decelerate, then off).
    QuickStop,
    /// Fault reset: bit 7 set (its rising edge resets a Fault), only on the operator's reset.
    FaultReset,
}

/// The controlword the master sends toward `goal` from the drive's reported `state` (`None`:
/// unknown, e.g. before its first TPDO). Never enables from Fault (only [`PowerGoal::FaultReset`]
/// clears it, and a reset never enables by itself), and leaves Quick stop active only by disable
/// voltage.
pub const fn controlword_toward(state: Option<PowerState>, goal: PowerGoal) -> Controlword {
    match goal {
        PowerGoal::Disabled => Controlword::CMD_DISABLE_VOLTAGE,
        PowerGoal::QuickStop => match state {
            Some(PowerState::OperationEnabled) | Some(PowerState::QuickStopActive) => {
                Controlword::CMD_QUICK_STOP
            }
            _ => Controlword::CMD_DISABLE_VOLTAGE,
        },
        PowerGoal::FaultReset => Controlword::CMD_FAULT_RESET,
        PowerGoal::Enabled => match state {
            Some(PowerState::SwitchOnDisabled) => Controlword::CMD_SHUTDOWN,
            Some(PowerState::ReadyToSwitchOn) => Controlword::CMD_SWITCH_ON,
            Some(PowerState::SwitchedOn) | Some(PowerState::OperationEnabled) => {
                Controlword::CMD_ENABLE_OPERATION
            }
            _ => Controlword::CMD_DISABLE_VOLTAGE,
        },
    }
}

/// The leg's command: one controlword for the leg and the target torque of each slot.
///
/// | byte | field |
/// |------|-------|
/// | 0–1 | controlword `0x6040` u16 LE |
/// | 2–3 | slot 0 target torque `0x6071` i16 LE (‰ of rated torque) |
/// | 4–5 | slot 1 target torque |
/// | 6–7 | slot 2 target torque |
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct LegRpdo {
    /// The leg's controlword.
    pub controlword: Controlword,
    /// Target torque of slots 0, 1, 2, ‰ of each drive's rated torque.
    pub torque_permille: [i16; LEG_SLOTS],
}

impl LegRpdo {
    /// The frame at `0x200 + first` (the leg's first node).
    pub fn encode(&self, first: NodeId) -> CanFrame {
        let mut data = [0u8; 8];
        let mut w = Writer::new(&mut data);
        w.u16(self.controlword.0);
        for t in self.torque_permille {
            w.i16(t);
        }
        let _ = w.finish();
        CanFrame {
            id: crate::can::COB_RPDO1 + u16::from(first.get()),
            len: LEG_RPDO_DLC,
            data,
        }
    }

    /// The command of a frame's payload, `None` if the DLC is not 8.
    pub fn decode(frame: &CanFrame) -> Option<Self> {
        if frame.len != LEG_RPDO_DLC {
            return None;
        }
        let mut r = Reader::new(frame.payload());
        let controlword = Controlword(r.u16()?);
        let mut torque_permille = [0i16; LEG_SLOTS];
        for t in &mut torque_permille {
            *t = r.i16()?;
        }
        Some(Self {
            controlword,
            torque_permille,
        })
    }

    /// The RPDO mapping of the drive in `slot` (0..3): controlword, then its own target torque
    /// at its slot and 16-bit dummies at the others'. `None` for a slot ≥ 3.
    pub fn mapping(slot: usize) -> Option<[PdoMapping; 1 + LEG_SLOTS]> {
        if slot >= LEG_SLOTS {
            return None;
        }
        let mut m = [DUMMY_16; 1 + LEG_SLOTS];
        m[0] = PdoMapping::new(OBJ_CONTROLWORD, 0, 16);
        if let Some(e) = m.get_mut(1 + slot) {
            *e = PdoMapping::new(OBJ_TARGET_TORQUE, 0, 16);
        }
        Some(m)
    }
}

/// TPDO1 of a drive: statusword, position actual (increments), current actual (‰ of rated
/// current). `0x180 + node`, DLC 8, every SYNC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct DriveTpdo1 {
    /// `0x6041`.
    pub statusword: Statusword,
    /// `0x6064`, increments.
    pub position_counts: i32,
    /// `0x6078`, ‰ of `0x6075`.
    pub current_permille: i16,
}

impl DriveTpdo1 {
    /// Its mapping.
    pub const MAPPING: [PdoMapping; 3] = [
        PdoMapping::new(OBJ_STATUSWORD, 0, 16),
        PdoMapping::new(OBJ_POSITION_ACTUAL, 0, 32),
        PdoMapping::new(OBJ_CURRENT_ACTUAL, 0, 16),
    ];

    /// The frame of `node`.
    pub fn encode(&self, node: NodeId) -> CanFrame {
        let mut data = [0u8; 8];
        let mut w = Writer::new(&mut data);
        w.u16(self.statusword.0);
        w.i32(self.position_counts);
        w.i16(self.current_permille);
        let _ = w.finish();
        CanFrame {
            id: crate::can::COB_TPDO1 + u16::from(node.get()),
            len: TPDO1_DLC,
            data,
        }
    }

    /// The PDO of a frame's payload, `None` if the DLC is not 8.
    pub fn decode(frame: &CanFrame) -> Option<Self> {
        if frame.len != TPDO1_DLC {
            return None;
        }
        let mut r = Reader::new(frame.payload());
        Some(Self {
            statusword: Statusword(r.u16()?),
            position_counts: r.i32()?,
            current_permille: r.i16()?,
        })
    }
}

/// TPDO2 of a drive: velocity actual, torque actual. `0x280 + node`, DLC 6, every
/// [`TPDO2_EVERY_N_SYNCS`]th SYNC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct DriveTpdo2 {
    /// `0x606C`, velocity units (increments per second as configured here).
    pub velocity: i32,
    /// `0x6077`, ‰ of `0x6076`.
    pub torque_permille: i16,
}

impl DriveTpdo2 {
    /// Its mapping.
    pub const MAPPING: [PdoMapping; 2] = [
        PdoMapping::new(OBJ_VELOCITY_ACTUAL, 0, 32),
        PdoMapping::new(OBJ_TORQUE_ACTUAL, 0, 16),
    ];

    /// The frame of `node`.
    pub fn encode(&self, node: NodeId) -> CanFrame {
        let mut data = [0u8; 8];
        let mut w = Writer::new(&mut data);
        w.i32(self.velocity);
        w.i16(self.torque_permille);
        let _ = w.finish();
        CanFrame {
            id: crate::can::COB_TPDO2 + u16::from(node.get()),
            len: TPDO2_DLC,
            data,
        }
    }

    /// The PDO of a frame's payload, `None` if the DLC is not 6.
    pub fn decode(frame: &CanFrame) -> Option<Self> {
        if frame.len != TPDO2_DLC {
            return None;
        }
        let mut r = Reader::new(frame.payload());
        Some(Self {
            velocity: r.i32()?,
            torque_permille: r.i16()?,
        })
    }
}

/// The one conversion between the daemon's output voltage and a CiA 402 drive's torque values.
///
/// The daemon computes the terminal voltage `u` of a DC motor (its plant model, `hiprehab_core::plant`).
/// A drive in cyclic synchronous torque mode regulates the motor current instead, so the master
/// commands the current that voltage would drive at the present speed, as torque:
///
/// ```text
/// ω_m = gear · ω_joint                         motor speed, rad/s
/// i   = (u − k_e · ω_m) / R                    the current u drives (inductance neglected: τ_e ≪ 1 ms)
/// τ_m = k_t · i                                motor torque, N·m
/// target torque 0x6071 = 1000 · τ_m / (0x6076 / 1000)    ‰ of the rated torque (0x6076 in mN·m)
/// ```
///
/// rounded to nearest, clamped to ±`max_torque_permille` (`0x6072`). Back: current actual
/// `0x6078` (‰ of the rated current `0x6075`, mA) → A = ‰ · 0x6075 / 10⁶; torque actual `0x6077`
/// (‰ of `0x6076`) → joint torque = ‰ · 0x6076 / 10⁶ · gear (gear efficiency not included).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueScale {
    /// Motor rated torque `0x6076`, mN·m.
    pub rated_torque_mnm: u32,
    /// Motor rated current `0x6075`, mA.
    pub rated_current_ma: u32,
    /// Max torque `0x6072`, ‰ of the rated torque.
    pub max_torque_permille: u16,
    /// Motor torque constant k_t, N·m/A.
    pub torque_constant_nm_per_a: f64,
    /// Motor back-EMF constant k_e, V·s/rad (motor side).
    pub back_emf_v_s_per_rad: f64,
    /// Winding resistance R, Ω.
    pub resistance_ohm: f64,
    /// Motor turns per joint turn.
    pub gear_ratio: f64,
}

/// Why a [`TorqueScale`] cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TorqueScaleError {
    /// A field is zero, negative or not finite.
    #[error("torque scale: {0} must be positive and finite")]
    NotPositive(&'static str),
}

/// Round half away from zero and saturate to `i16`; NaN → 0 (`no_std`: no `f64::round`).
fn round_i16(x: f64) -> i16 {
    if x.is_nan() {
        return 0;
    }
    (if x >= 0.0 { x + 0.5 } else { x - 0.5 }) as i16
}

impl TorqueScale {
    /// `Ok` when every field is positive and finite.
    pub fn validate(&self) -> Result<(), TorqueScaleError> {
        let checks: [(&'static str, f64); 7] = [
            (
                "rated_torque_mnm (0x6076)",
                f64::from(self.rated_torque_mnm),
            ),
            (
                "rated_current_ma (0x6075)",
                f64::from(self.rated_current_ma),
            ),
            (
                "max_torque_permille (0x6072)",
                f64::from(self.max_torque_permille),
            ),
            ("torque_constant_nm_per_a", self.torque_constant_nm_per_a),
            ("back_emf_v_s_per_rad", self.back_emf_v_s_per_rad),
            ("resistance_ohm", self.resistance_ohm),
            ("gear_ratio", self.gear_ratio),
        ];
        for (name, v) in checks {
            if !(v.is_finite() && v > 0.0) {
                return Err(TorqueScaleError::NotPositive(name));
            }
        }
        Ok(())
    }

    /// The motor torque `volts` drives at joint speed `joint_velocity_rad_s`, N·m.
    pub fn motor_torque_nm(&self, volts: f64, joint_velocity_rad_s: f64) -> f64 {
        let omega_m = self.gear_ratio * joint_velocity_rad_s;
        let current_a = (volts - self.back_emf_v_s_per_rad * omega_m) / self.resistance_ohm;
        self.torque_constant_nm_per_a * current_a
    }

    /// Target torque `0x6071` for `volts` at `joint_velocity_rad_s`, and whether it was clamped
    /// to `0x6072`. NaN → 0.
    pub fn volts_to_target_torque(&self, volts: f64, joint_velocity_rad_s: f64) -> (i16, bool) {
        let tau_mnm = self.motor_torque_nm(volts, joint_velocity_rad_s) * 1000.0;
        let permille = tau_mnm * 1000.0 / f64::from(self.rated_torque_mnm);
        let max = f64::from(self.max_torque_permille.min(i16::MAX as u16));
        if permille.is_nan() {
            return (0, false);
        }
        if permille > max {
            return (round_i16(max), true);
        }
        if permille < -max {
            return (round_i16(-max), true);
        }
        (round_i16(permille), false)
    }

    /// Current actual `0x6078` (‰ of `0x6075`) → motor current, A.
    pub fn current_actual_a(&self, permille: i16) -> f64 {
        f64::from(permille) * f64::from(self.rated_current_ma) / 1e6
    }

    /// Motor current, A → `0x6078` (‰ of `0x6075`), rounded, saturated (the drive side).
    pub fn amps_to_current_permille(&self, amps: f64) -> i16 {
        round_i16(amps * 1e6 / f64::from(self.rated_current_ma))
    }

    /// Target or actual torque (‰ of `0x6076`) → motor torque, N·m.
    pub fn torque_nm(&self, permille: i16) -> f64 {
        f64::from(permille) * f64::from(self.rated_torque_mnm) / 1e6
    }

    /// Torque (‰ of `0x6076`) → the motor current the drive regulates, A (`τ / k_t`).
    pub fn torque_to_current_a(&self, permille: i16) -> f64 {
        self.torque_nm(permille) / self.torque_constant_nm_per_a
    }
}

/// The motor speed the back-EMF term of [`TorqueScale::volts_to_target_torque`] is evaluated at
/// (docs/PROTOCOL.md §9.5): the speed when the torque about to be sent starts to act, at the next
/// SYNC, predicted from the last measured speed and the torques the drive held since, with the
/// no-load model `J_m · dω_m/dt = τ_m`.
///
/// A drive in cyclic synchronous torque regulates its current, so the back-EMF that damps a
/// voltage-driven motor exists only as the master's term `k_e · ω_m`. Evaluated at a stale speed it
/// stops damping: over a gap of answers the master would hold the torque of the last measured
/// speed while the motor accelerates, and a drive that emulates the voltage motor (our emulator)
/// adds `k_e · (ω_now − ω_stale)` of positive feedback. Evaluated at the measured speed (the mean
/// over the last answer interval, 1.5 periods old when the torque acts), the sampled term is a
/// loop of its own with the delay; with `a = T/τ_mech` (`τ_mech = J_m·R/(k_t·k_e)`) it is
/// unstable from `a ≈ 1`: 20 Hz here (T = 50 ms, τ_mech = 34 ms). The prediction removes that
/// delay for the model: the sampled loop's pole is `1 − a`, stable up to `T < 2·τ_mech`, and a
/// gap of answers decays the torque as the voltage motor's current would.
///
/// The torques are keyed by SYNC, not by command: a drive takes the target last received before a
/// SYNC for the period after it ([`Self::on_sync`]), so a command that comes late (none before a
/// SYNC, two in one period) is counted in the periods the drive held it. The load (gravity, the
/// person, friction) is not in the model: the prediction's error is `n·T·τ_load/J_m` after `n`
/// periods without an answer and ends at the next one. At 1 kHz with fresh answers the
/// correction is `1.5 · T/τ_mech ≈ 4 %` of the back-EMF term.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedPredictor {
    /// `T / J_m`, s/(kg·m²): the motor speed gained per N·m held for one period.
    period_over_inertia: f64,
    /// Motor turns per joint turn.
    gear_ratio: f64,
    /// The motor torque of the last command, N·m (the drive takes it at the next SYNC).
    sent_nm: f64,
    /// The torque the drive held after each of the last SYNCs, by SYNC number mod the length.
    held_nm: [f64; SpeedPredictor::HISTORY],
    /// The last SYNC recorded.
    last_sync: Option<u64>,
}

impl SpeedPredictor {
    /// Measured speed is the mean over the last answer interval: its age, in periods, when the
    /// command computed on it starts to act (half an interval + the period to the next SYNC).
    pub const MEASUREMENT_LAG_PERIODS: f64 = 1.5;
    /// SYNCs of torque history: an answer older than that is advanced over this many periods
    /// only. It covers the longest feedback gap any configuration allows before the daemon
    /// faults (`daemon.feedback_timeout_cycles` ≤ 125 · 1 ms … 63 · 8 ms, 20 in production).
    pub const HISTORY: usize = 128;

    /// A predictor for a motor of motor-side inertia `motor_inertia_kg_m2` at control period
    /// `period_s` (both positive and finite; [`Self::is_valid`]).
    pub const fn new(period_s: f64, motor_inertia_kg_m2: f64, gear_ratio: f64) -> Self {
        Self {
            period_over_inertia: period_s / motor_inertia_kg_m2,
            gear_ratio,
            sent_nm: 0.0,
            held_nm: [0.0; Self::HISTORY],
            last_sync: None,
        }
    }

    /// Whether the parameters were positive and finite.
    pub fn is_valid(&self) -> bool {
        self.period_over_inertia.is_finite()
            && self.period_over_inertia > 0.0
            && self.gear_ratio.is_finite()
            && self.gear_ratio > 0.0
    }

    fn held(&self, sync: u64) -> f64 {
        match self.last_sync {
            Some(last) if sync <= last && last - sync < Self::HISTORY as u64 => {
                self.held_nm.get(Self::slot(sync)).copied().unwrap_or(0.0)
            }
            _ => 0.0,
        }
    }

    /// The joint speed (rad/s) at which the next command's torque starts to act (at the SYNC
    /// after the last one recorded). `sample` is the SYNC number the last answer answered (its
    /// speed the mean over the interval ending there), `measured_joint_rad_s` that speed.
    pub fn joint_velocity_rad_s(&self, sample: Option<u64>, measured_joint_rad_s: f64) -> f64 {
        let (Some(m), Some(now)) = (sample, self.last_sync) else {
            return measured_joint_rad_s;
        };
        // Half of the interval the measurement is the mean of, then every period from its SYNC
        // to the next one.
        let first = m.max(now.saturating_sub(Self::HISTORY as u64 - 2));
        let mut torque_periods =
            (Self::MEASUREMENT_LAG_PERIODS - 1.0) * self.held(m.wrapping_sub(1));
        for s in first..=now {
            torque_periods += self.held(s);
        }
        let w = measured_joint_rad_s + self.period_over_inertia * torque_periods / self.gear_ratio;
        if w.is_finite() {
            w
        } else {
            measured_joint_rad_s
        }
    }

    /// Records the motor torque of the command that went out (0 when the drive gets none).
    pub fn commanded(&mut self, motor_torque_nm: f64) {
        self.sent_nm = if motor_torque_nm.is_finite() {
            motor_torque_nm
        } else {
            0.0
        };
    }

    /// SYNC number `sync` went out: the drive holds the last command's torque until the next.
    pub fn on_sync(&mut self, sync: u64) {
        if let Some(last) = self.last_sync {
            // SYNCs not recorded in between held the same torque.
            for s in last.saturating_add(1)..sync.min(last.saturating_add(Self::HISTORY as u64)) {
                self.hold(s);
            }
        }
        self.hold(sync);
        self.last_sync = Some(sync);
    }

    /// The history slot of SYNC `sync`.
    const fn slot(sync: u64) -> usize {
        (sync % Self::HISTORY as u64) as usize
    }

    /// SYNC `sync` holds the last command's torque.
    fn hold(&mut self, sync: u64) {
        if let Some(h) = self.held_nm.get_mut(Self::slot(sync)) {
            *h = self.sent_nm;
        }
    }

    /// Forget the history (drive re-enabled, rebooted, re-referenced).
    pub fn reset(&mut self) {
        *self = Self::new_like(self);
    }

    const fn new_like(p: &Self) -> Self {
        Self {
            period_over_inertia: p.period_over_inertia,
            gear_ratio: p.gear_ratio,
            sent_nm: 0.0,
            held_nm: [0.0; Self::HISTORY],
            last_sync: None,
        }
    }
}

/// One SDO write of a drive's boot configuration: `len` (1, 2 or 4) little-endian bytes of
/// `value` into `address`; `verify`: the value it must read back (the last write of that
/// object in the sequence).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConfigWrite {
    /// The object.
    pub address: crate::canopen::ObjectAddress,
    /// The value (its low `len` bytes are written).
    pub value: u32,
    /// Bytes, 1, 2 or 4.
    pub len: u8,
    /// Read back after the sequence and compared.
    pub verify: bool,
}

/// The interpolation time period `0x60C2` (CiA 402): `value · 10^index` s. In the cyclic
/// synchronous modes it is the SYNC period, the interval over which the drive applies (and, in
/// many drives, interpolates or monitors) each target: the control period of the stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InterpolationPeriod {
    /// `0x60C2:01`, 1..=255.
    pub value: u8,
    /// `0x60C2:02`, the power of ten, −6..=0 (µs to s).
    pub index: i8,
}

impl InterpolationPeriod {
    /// The exact encoding of `period_ns`, the coarsest index first (1 ms → 1 · 10⁻³,
    /// 4 ms → 4 · 10⁻³, 50 ms → 5 · 10⁻²); `None` when no value 1..=255 at an index −6..=0 holds
    /// it exactly (not a whole number of µs, or above 255 s).
    pub fn from_ns(period_ns: u64) -> Option<Self> {
        (-6i8..=0).rev().find_map(|index| {
            let unit_ns = 10u64.pow((index + 9) as u32);
            let value = period_ns / unit_ns;
            (period_ns.is_multiple_of(unit_ns) && (1..=255).contains(&value)).then_some(Self {
                value: value as u8,
                index,
            })
        })
    }

    /// The period it encodes, ns.
    pub fn ns(self) -> u64 {
        u64::from(self.value) * 10u64.pow((i32::from(self.index) + 9) as u32)
    }
}

/// What a drive is configured with at boot (docs/PROTOCOL.md §9.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BootConfig {
    /// The interpolation period `0x60C2`: the control (SYNC) period.
    pub interpolation: InterpolationPeriod,
    /// The drive's node.
    pub node: NodeId,
    /// Its slot in the leg's RPDO (0..3: the joint index).
    pub slot: usize,
    /// The leg's first node (the RPDO's COB-ID is `0x200 +` it).
    pub leg_first_node: NodeId,
    /// The master's node id (its heartbeat is consumed by the drive).
    pub master_node: NodeId,
    /// RPDO deadline monitoring `0x1400:05`, ms: the drive's own command watchdog.
    pub command_timeout_ms: u16,
    /// Heartbeat producer `0x1017`, ms.
    pub heartbeat_ms: u16,
    /// Heartbeat consumer time of the master's heartbeat `0x1016:01`, ms.
    pub heartbeat_consumer_ms: u16,
}

/// Writes of [`boot_writes`].
pub const BOOT_WRITES: usize = 31;

/// The SDO writes of a drive's boot configuration, in order: cyclic synchronous torque, the
/// interpolation period (the control period), abort connection = fault, RPDO1 (the leg's frame, its slot; type 255,
/// deadline monitoring), TPDO1 (type 1), TPDO2 (type [`TPDO2_EVERY_N_SYNCS`]), heartbeat
/// producer and consumer. Each PDO is made invalid, its mapping cleared, written and counted,
/// then made valid again, as CiA 301 requires. `None` for a slot ≥ 3.
pub fn boot_writes(c: &BootConfig) -> Option<[ConfigWrite; BOOT_WRITES]> {
    use crate::canopen::ObjectAddress as A;
    const INVALID: u32 = 0x8000_0000;
    let w = |index: u16, sub: u8, value: u32, len: u8| ConfigWrite {
        address: A::new(index, sub),
        value,
        len,
        verify: true,
    };
    let clear = |index: u16, sub: u8, value: u32, len: u8| ConfigWrite {
        verify: false,
        ..w(index, sub, value, len)
    };
    let rpdo_id = u32::from(crate::can::COB_RPDO1) + u32::from(c.leg_first_node.get());
    let tpdo1_id = u32::from(crate::can::COB_TPDO1) + u32::from(c.node.get());
    let tpdo2_id = u32::from(crate::can::COB_TPDO2) + u32::from(c.node.get());
    let rmap = LegRpdo::mapping(c.slot)?;
    let t1 = DriveTpdo1::MAPPING;
    let t2 = DriveTpdo2::MAPPING;
    Some([
        w(
            OBJ_MODES_OF_OPERATION,
            0,
            OperationMode::CyclicSyncTorque.code() as u8 as u32,
            1,
        ),
        w(
            OBJ_INTERPOLATION_PERIOD,
            1,
            u32::from(c.interpolation.value),
            1,
        ),
        w(
            OBJ_INTERPOLATION_PERIOD,
            2,
            c.interpolation.index as u8 as u32,
            1,
        ),
        w(
            OBJ_ABORT_CONNECTION,
            0,
            ABORT_CONNECTION_FAULT as u16 as u32,
            2,
        ),
        clear(0x1400, 1, INVALID | rpdo_id, 4),
        clear(0x1600, 0, 0, 1),
        w(0x1600, 1, rmap[0].raw(), 4),
        w(0x1600, 2, rmap[1].raw(), 4),
        w(0x1600, 3, rmap[2].raw(), 4),
        w(0x1600, 4, rmap[3].raw(), 4),
        w(0x1600, 0, 4, 1),
        w(0x1400, 2, 255, 1),
        w(0x1400, 5, u32::from(c.command_timeout_ms), 2),
        w(0x1400, 1, rpdo_id, 4),
        clear(0x1800, 1, INVALID | tpdo1_id, 4),
        clear(0x1A00, 0, 0, 1),
        w(0x1A00, 1, t1[0].raw(), 4),
        w(0x1A00, 2, t1[1].raw(), 4),
        w(0x1A00, 3, t1[2].raw(), 4),
        w(0x1A00, 0, 3, 1),
        w(0x1800, 2, 1, 1),
        w(0x1800, 1, tpdo1_id, 4),
        clear(0x1801, 1, INVALID | tpdo2_id, 4),
        clear(0x1A01, 0, 0, 1),
        w(0x1A01, 1, t2[0].raw(), 4),
        w(0x1A01, 2, t2[1].raw(), 4),
        w(0x1A01, 0, 2, 1),
        w(0x1801, 2, u32::from(TPDO2_EVERY_N_SYNCS), 1),
        w(0x1801, 1, tpdo2_id, 4),
        w(0x1017, 0, u32::from(c.heartbeat_ms), 2),
        w(
            0x1016,
            1,
            u32::from(c.master_node.get()) << 16 | u32::from(c.heartbeat_consumer_ms),
            4,
        ),
    ])
}

/// What the daemon's command asks of a leg's drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LegRequest {
    /// Output off (daemon Disabled or Fault, or motor-io's watchdog): disable voltage.
    Off,
    /// Torque (daemon Enabled, the operator enabled): toward Operation enabled.
    Enable,
    /// Brake (E-stop): quick stop.
    QuickStop,
}

/// The master's power state machine of one leg's drives (one controlword for the leg,
/// [`LegRpdo`]): the controlword of each cycle from the leg's request and the drives' reported
/// statuswords, and the drives that left Operation enabled by themselves (latched until an
/// operator reset).
///
/// * [`LegRequest::Enable`]: the drives of the leg advance together from their least advanced
///   state (Switch on disabled → Ready to switch on → Switched on → Operation enabled), so a
///   shared controlword converges; a drive in Fault, Fault reaction, Quick stop active or Not
///   ready (or one not heard from) holds the leg at disable voltage — the leg never enables
///   around a faulted drive.
/// * [`LegRequest::Off`] → disable voltage; [`LegRequest::QuickStop`] → quick stop.
/// * [`LegPower::request_reset`] (the operator's reset, never while enabled): one controlword
///   with bit 7 set after one without it — the rising edge that resets a Fault — then disable
///   voltage again; the latched "left Operation enabled" bits are cleared. A reset never enables.
/// * A drive that reported Operation enabled and then anything else while the master still sent
///   enable operation is latched in [`LegPower::left_enabled`] (the others of its leg, then
///   commanded to disable voltage, are not).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LegPower {
    states: [Option<PowerState>; LEG_SLOTS],
    was_enabled: [bool; LEG_SLOTS],
    left_enabled: u8,
    request: Option<LegRequest>,
    reset: ResetPhase,
    prev: Controlword,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
enum ResetPhase {
    #[default]
    None,
    Pending,
}

/// A statusword whose state bits CiA 402 does not define.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("statusword {0:#06x}: undefined state bits")]
pub struct UndefinedStatusword(pub u16);

impl LegPower {
    /// No drive heard from, nothing requested.
    pub const fn new() -> Self {
        Self {
            states: [None; LEG_SLOTS],
            was_enabled: [false; LEG_SLOTS],
            left_enabled: 0,
            request: None,
            reset: ResetPhase::None,
            prev: Controlword(0),
        }
    }

    /// The statusword of the drive in `slot` (its TPDO1).
    pub fn on_status(&mut self, slot: usize, sw: Statusword) -> Result<(), UndefinedStatusword> {
        let state = sw.state().ok_or(UndefinedStatusword(sw.0));
        let Some(s) = self.states.get_mut(slot) else {
            return Ok(());
        };
        let new = state.ok();
        let was = self.was_enabled.get(slot).copied().unwrap_or(false);
        // It answers the last controlword sent: left by itself only if that still said enable.
        let holding = self.request == Some(LegRequest::Enable)
            && self.prev == Controlword::CMD_ENABLE_OPERATION;
        if was && holding && new != Some(PowerState::OperationEnabled) {
            self.left_enabled |= 1 << slot;
        }
        *s = new;
        if let Some(w) = self.was_enabled.get_mut(slot) {
            *w = new == Some(PowerState::OperationEnabled) && holding;
        }
        state.map(|_| ())
    }

    /// The drive in `slot` is not heard from (lost, rebooted): its state is unknown.
    pub fn forget(&mut self, slot: usize) {
        if let Some(s) = self.states.get_mut(slot) {
            *s = None;
        }
    }

    /// The operator's reset: the next controlword (while not [`LegRequest::Enable`]) carries the
    /// rising edge of bit 7.
    pub fn request_reset(&mut self) {
        self.reset = ResetPhase::Pending;
    }

    /// Slots (bit `1 << slot`) whose drive left Operation enabled while the leg was enabled,
    /// latched until [`LegPower::request_reset`] is sent.
    pub const fn left_enabled(&self) -> u8 {
        self.left_enabled
    }

    /// The last reported state of `slot`.
    pub fn state(&self, slot: usize) -> Option<PowerState> {
        self.states.get(slot).copied().flatten()
    }

    /// True when every drive of the leg reports Operation enabled.
    pub fn all_enabled(&self) -> bool {
        self.states
            .iter()
            .all(|s| *s == Some(PowerState::OperationEnabled))
    }

    /// The controlword of this cycle for `request`.
    pub fn controlword(&mut self, request: LegRequest) -> Controlword {
        if request != LegRequest::Enable {
            // Not enabled: nothing is "left by itself" from here on.
            self.was_enabled = [false; LEG_SLOTS];
        }
        self.request = Some(request);
        let cw = match request {
            LegRequest::Off | LegRequest::QuickStop if self.reset == ResetPhase::Pending => {
                if self.prev.has(Controlword::FAULT_RESET) {
                    // Bit 7 already high: low first, so that the next one is an edge.
                    Controlword::CMD_DISABLE_VOLTAGE
                } else {
                    self.reset = ResetPhase::None;
                    self.left_enabled = 0;
                    Controlword::CMD_FAULT_RESET
                }
            }
            LegRequest::Off => Controlword::CMD_DISABLE_VOLTAGE,
            LegRequest::QuickStop => {
                let any_enabled = self.states.iter().any(|s| {
                    matches!(
                        s,
                        Some(PowerState::OperationEnabled) | Some(PowerState::QuickStopActive)
                    )
                });
                if any_enabled {
                    Controlword::CMD_QUICK_STOP
                } else {
                    Controlword::CMD_DISABLE_VOLTAGE
                }
            }
            LegRequest::Enable => {
                let rank = |s: Option<PowerState>| match s {
                    Some(PowerState::SwitchOnDisabled) => Some(0),
                    Some(PowerState::ReadyToSwitchOn) => Some(1),
                    Some(PowerState::SwitchedOn) => Some(2),
                    Some(PowerState::OperationEnabled) => Some(3),
                    _ => None,
                };
                let mut least = Some(3);
                for &s in &self.states {
                    least = match (least, rank(s)) {
                        (Some(a), Some(b)) => Some(if b < a { b } else { a }),
                        _ => None,
                    };
                }
                let state = match least {
                    Some(0) => Some(PowerState::SwitchOnDisabled),
                    Some(1) => Some(PowerState::ReadyToSwitchOn),
                    Some(2) => Some(PowerState::SwitchedOn),
                    Some(_) => Some(PowerState::OperationEnabled),
                    None => None,
                };
                controlword_toward(state, PowerGoal::Enabled)
            }
        };
        self.prev = cw;
        cw
    }
}

/// Why a drive's boot failed; the `Display` names the node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BootError {
    /// No boot-up message after NMT reset node within the boot time-out.
    #[error("node {node}: no boot-up message within {waited_ms} ms of NMT reset node (is the drive powered, on this bus, at this node id and bit rate?)")]
    NoBootUp {
        /// The node.
        node: NodeId,
        /// The boot time-out, ms.
        waited_ms: u64,
    },
    /// A configuration write or read-back failed.
    #[error("{0}")]
    Sdo(crate::canopen::SdoError),
    /// A value read back differs from the value written.
    #[error("node {node}: {address} reads back {read:#x} after writing {wrote:#x}")]
    ReadBack {
        /// The node.
        node: NodeId,
        /// The object.
        address: crate::canopen::ObjectAddress,
        /// Written.
        wrote: u32,
        /// Read.
        read: u32,
    },
}

/// What the master does after a [`DriveBoot`] step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BootStep {
    /// Nothing to send; wait.
    Wait,
    /// Send this frame.
    Send(CanFrame),
    /// Configured and verified: the drive may be started (NMT start).
    Done,
    /// Failed: the start is refused with `error`; send `abort` when there is one (the master's
    /// SDO abort after a time-out or a protocol error).
    Failed {
        /// Why.
        error: BootError,
        /// The master's abort frame.
        abort: Option<CanFrame>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BootPhase {
    Reset,
    WaitBootUp { since_ns: u64 },
    Write { k: usize, since_ns: u64 },
    Verify { k: usize, since_ns: u64 },
    Done,
    Failed,
}

/// The boot of one drive, pure: NMT reset node, the boot-up message within `boot_timeout_ns`,
/// every [`boot_writes`] write through an [`SdoClient`](crate::canopen::SdoClient) (each answer
/// within `sdo_timeout_ns`, else the client's abort and [`SdoError::Timeout`](crate::canopen::SdoError)),
/// then every verified value read back and compared. The caller feeds it the bus's frames
/// ([`DriveBoot::on_frame`]) and the time ([`DriveBoot::poll`]), sends what it returns, and sends
/// NMT start once every drive of the bus is [`BootStep::Done`].
#[derive(Debug, Clone)]
pub struct DriveBoot {
    node: NodeId,
    writes: [ConfigWrite; BOOT_WRITES],
    client: crate::canopen::SdoClient,
    phase: BootPhase,
    boot_timeout_ns: u64,
    sdo_timeout_ns: u64,
}

impl DriveBoot {
    /// The boot of `cfg.node`; `None` for an invalid slot.
    pub fn new(cfg: &BootConfig, boot_timeout_ns: u64, sdo_timeout_ns: u64) -> Option<Self> {
        Some(Self {
            node: cfg.node,
            writes: boot_writes(cfg)?,
            client: crate::canopen::SdoClient::new(cfg.node),
            phase: BootPhase::Reset,
            boot_timeout_ns,
            sdo_timeout_ns,
        })
    }

    /// The node.
    pub const fn node(&self) -> NodeId {
        self.node
    }

    /// True once configured and verified.
    pub fn done(&self) -> bool {
        self.phase == BootPhase::Done
    }

    fn fail(&mut self, error: BootError, abort: Option<CanFrame>) -> BootStep {
        self.phase = BootPhase::Failed;
        BootStep::Failed { error, abort }
    }

    fn write(&mut self, k: usize, now_ns: u64) -> BootStep {
        let Some(w) = self.writes.get(k).copied() else {
            return self.verify(0, now_ns);
        };
        let bytes = w.value.to_le_bytes();
        let data = bytes.get(..usize::from(w.len)).unwrap_or(&[]);
        match self.client.download(w.address, data) {
            Ok(f) => {
                self.phase = BootPhase::Write {
                    k,
                    since_ns: now_ns,
                };
                BootStep::Send(f)
            }
            Err(e) => self.fail(BootError::Sdo(e), None),
        }
    }

    fn verify(&mut self, from: usize, now_ns: u64) -> BootStep {
        let Some(k) = (from..BOOT_WRITES).find(|&k| self.writes.get(k).is_some_and(|w| w.verify))
        else {
            self.phase = BootPhase::Done;
            return BootStep::Done;
        };
        let Some(w) = self.writes.get(k).copied() else {
            return BootStep::Done;
        };
        match self.client.upload(w.address) {
            Ok(f) => {
                self.phase = BootPhase::Verify {
                    k,
                    since_ns: now_ns,
                };
                BootStep::Send(f)
            }
            Err(e) => self.fail(BootError::Sdo(e), None),
        }
    }

    /// Time passes: sends the NMT reset node first, reports time-outs.
    pub fn poll(&mut self, now_ns: u64) -> BootStep {
        match self.phase {
            BootPhase::Reset => {
                self.phase = BootPhase::WaitBootUp { since_ns: now_ns };
                BootStep::Send(
                    crate::can::CanMessage::from(crate::can::Nmt {
                        command: crate::can::NmtCommand::ResetNode,
                        target: Some(self.node),
                    })
                    .encode(),
                )
            }
            BootPhase::WaitBootUp { since_ns }
                if now_ns.saturating_sub(since_ns) > self.boot_timeout_ns =>
            {
                let node = self.node;
                let waited_ms = self.boot_timeout_ns / 1_000_000;
                self.fail(BootError::NoBootUp { node, waited_ms }, None)
            }
            BootPhase::Write { since_ns, .. } | BootPhase::Verify { since_ns, .. }
                if now_ns.saturating_sub(since_ns) > self.sdo_timeout_ns =>
            {
                match self.client.timeout() {
                    Some((e, abort)) => self.fail(BootError::Sdo(e), Some(abort)),
                    None => BootStep::Wait,
                }
            }
            _ => BootStep::Wait,
        }
    }

    /// A frame of the bus: this node's boot-up message and SDO responses advance the boot.
    pub fn on_frame(&mut self, frame: &CanFrame, now_ns: u64) -> BootStep {
        use crate::canopen::SdoStep;
        match self.phase {
            BootPhase::WaitBootUp { .. } => {
                let boot_up = frame.id == crate::can::COB_HEARTBEAT + u16::from(self.node.get())
                    && frame.len == 1
                    && frame.data[0] == 0;
                if boot_up {
                    self.write(0, now_ns)
                } else {
                    BootStep::Wait
                }
            }
            BootPhase::Write { k, .. } => match self.client.on_frame(frame) {
                SdoStep::Ignored => BootStep::Wait,
                SdoStep::Send(f) => {
                    self.phase = BootPhase::Write {
                        k,
                        since_ns: now_ns,
                    };
                    BootStep::Send(f)
                }
                SdoStep::Done => self.write(k + 1, now_ns),
                SdoStep::Failed { error, abort } => self.fail(BootError::Sdo(error), abort),
            },
            BootPhase::Verify { k, .. } => match self.client.on_frame(frame) {
                SdoStep::Ignored => BootStep::Wait,
                SdoStep::Send(f) => {
                    self.phase = BootPhase::Verify {
                        k,
                        since_ns: now_ns,
                    };
                    BootStep::Send(f)
                }
                SdoStep::Done => {
                    let Some(w) = self.writes.get(k).copied() else {
                        return BootStep::Wait;
                    };
                    let read = crate::canopen::le_u32(self.client.data());
                    let wrote = w.value
                        & if w.len >= 4 {
                            u32::MAX
                        } else {
                            (1u32 << (8 * u32::from(w.len))) - 1
                        };
                    if read != Some(wrote) || self.client.data().len() != usize::from(w.len) {
                        let node = self.node;
                        return self.fail(
                            BootError::ReadBack {
                                node,
                                address: w.address,
                                wrote,
                                read: read.unwrap_or(0),
                            },
                            None,
                        );
                    }
                    self.verify(k + 1, now_ns)
                }
                SdoStep::Failed { error, abort } => self.fail(BootError::Sdo(error), abort),
            },
            BootPhase::Reset | BootPhase::Done | BootPhase::Failed => BootStep::Wait,
        }
    }
}
