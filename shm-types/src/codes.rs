//! Codes carried inside the messages: states, commands, modes and bit sets.
//!
//! Messages store these as plain integers (`u8`/`u32`), never as Rust enums, because a byte
//! written by another process is not guaranteed to be a valid discriminant. Decode with
//! `from_u8`/`TryFrom<u8>`, print bit sets with [`fault_names`], [`motor_status::names`], …
//!
//! The two safety bit sets are distinct types, so one cannot be used for the other:
//! [`FaultBits`] (the daemon's latched faults, [`fault`]) and [`MotorFaultBits`] (a drive's
//! reported faults, [`motor_fault`]), both `#[repr(transparent)]` over `u32` (the layout of every
//! message is unchanged). They keep every bit, defined or not ([`FaultBits::unknown`] says which
//! are not), so a value read from another process is never silently truncated.
//!
//! ```compile_fail
//! use hiprehab_shm::{fault, FaultBits, MotorFaultBits};
//! // A drive's bit where a daemon fault is expected does not compile:
//! let latched: FaultBits = MotorFaultBits::OVERCURRENT;
//! ```
//!
//! ```compile_fail
//! use hiprehab_shm::{motor_fault, FaultBits, MotorFaultBits};
//! // …nor a daemon fault bit in a drive's bits, nor mixing them:
//! let mut drive = MotorFaultBits::empty();
//! drive |= FaultBits::OVERCURRENT;
//! ```
//!
//! ```compile_fail
//! use hiprehab_shm::{fault, motor_fault};
//! let _ = fault::OVERCURRENT.contains(motor_fault::OVERCURRENT);
//! ```
//!
//! ```compile_fail
//! // The message fields are typed too: a drive's bit in the daemon's telemetry…
//! let mut t = hiprehab_shm::Telemetry::default();
//! t.fault_bits |= hiprehab_shm::motor_fault::OVERCURRENT;
//! ```
//!
//! ```compile_fail
//! // …or a daemon fault in a drive's feedback.
//! let mut m = hiprehab_shm::MotorState::default();
//! m.fault = hiprehab_shm::fault::OVERCURRENT;
//! ```
//!
//! ```
//! use hiprehab_shm::{fault, motor_fault, FaultBits, MotorFaultBits};
//! let latched: FaultBits = fault::OVERCURRENT | FaultBits::MOTOR_FAULT;
//! let drive: MotorFaultBits = motor_fault::OVERCURRENT;
//! assert!(latched.contains(fault::OVERCURRENT) && drive.contains(MotorFaultBits::OVERCURRENT));
//! assert_eq!((latched.bits(), drive.bits()), (1 << 7 | 1 << 15, 1));
//! ```

use core::fmt;

/// One documented bit of a bit set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BitInfo {
    /// The bit value (a single set bit).
    pub bit: u32,
    /// Short CamelCase name, used in logs and by the CLI.
    pub name: &'static str,
    /// One-line meaning.
    pub description: &'static str,
}

/// Name yielded for set bits that no table entry describes.
pub const UNKNOWN_BIT_NAME: &str = "Unknown";

/// Names of the bits of `bits` described in `table`, in table order, then
/// [`UNKNOWN_BIT_NAME`] once if any other bit is set.
pub fn bit_names(
    bits: u32,
    table: &'static [BitInfo],
) -> impl Iterator<Item = &'static str> + Clone {
    let known = table.iter().fold(0u32, |acc, b| acc | b.bit);
    let unknown = bits & !known != 0;
    table
        .iter()
        .filter(move |b| bits & b.bit != 0)
        .map(|b| b.name)
        .chain(unknown.then_some(UNKNOWN_BIT_NAME))
}

/// Union of every bit described in `table`.
pub const fn known_bits(table: &[BitInfo]) -> u32 {
    let mut acc = 0;
    let mut i = 0;
    while i < table.len() {
        acc |= table[i].bit;
        i += 1;
    }
    acc
}

/// Names of the system fault bits set in `bits` ([`fault`]), then `"Unknown"` once for any
/// undefined bit.
pub fn fault_names(bits: FaultBits) -> impl Iterator<Item = &'static str> + Clone {
    fault::names(bits)
}

/// Joins the names yielded by `names` with `|`, or `"none"` when empty (for logs and the CLI).
pub fn join_names<'a>(names: impl Iterator<Item = &'a str>) -> String {
    let mut out = String::new();
    for n in names {
        if !out.is_empty() {
            out.push('|');
        }
        out.push_str(n);
    }
    if out.is_empty() {
        out.push_str("none");
    }
    out
}

macro_rules! bit_set {
    ($( $(#[$doc:meta])* $konst:ident = $shift:expr, $name:literal, $desc:literal; )+) => {
        $( $(#[$doc])* pub const $konst: u32 = 1 << $shift; )+
        /// Every defined bit, with name and meaning, in bit order.
        pub const ALL: &[super::BitInfo] = &[
            $( super::BitInfo { bit: $konst, name: $name, description: $desc }, )+
        ];
        /// Union of every defined bit.
        pub const KNOWN: u32 = super::known_bits(ALL);
        /// Names of the bits set in `bits`, then `"Unknown"` once for any undefined bit.
        pub fn names(bits: u32) -> impl Iterator<Item = &'static str> + Clone {
            super::bit_names(bits, ALL)
        }
        /// Name of a single bit, `None` if it is not defined.
        pub fn name(bit: u32) -> Option<&'static str> {
            ALL.iter().find(|b| b.bit == bit).map(|b| b.name)
        }
    };
}

/// A bit set of its own type: a `bitflags` type `$ty` (`#[repr(transparent)]` over `u32`), its bits
/// as associated consts and as consts of the module (`fault::OVERCURRENT` is
/// `FaultBits::OVERCURRENT`), the name table `ALL`, `KNOWN`, `names`, `name`.
macro_rules! typed_bit_set {
    ($(#[$tdoc:meta])* $ty:ident; $( $(#[$da:ident $($dt:tt)*])* $konst:ident = $shift:expr, $name:literal, $desc:literal; )+) => {
        bitflags::bitflags! {
            $(#[$tdoc])*
            ///
            /// `#[repr(transparent)]` over `u32`: a message field of this type has the layout of a
            /// `u32`. Every bit is kept, defined or not (`!`, `from_bits_truncate` and
            /// `from_bits` never drop one): [`Self::unknown`] and [`Self::from_known_bits`] say
            /// which bits are not defined.
            #[repr(transparent)]
            #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
            pub struct $ty: u32 {
                $( $(#[$da $($dt)*])* const $konst = 1 << $shift; )+
                // Bits written by another process may be anything: every bit is a flag to
                // `bitflags`, so no operation truncates; `KNOWN` is the set of defined bits.
                const _ = !0;
            }
        }

        // SAFETY: `repr(transparent)` over `u32` (through bitflags' own `repr(transparent)`
        // internal type): plain data, no pointers, every bit pattern valid, so it may be shared
        // between processes like the `u32` it wraps.
        unsafe impl iceoryx2::prelude::ZeroCopySend for $ty {}

        $( $(#[$da $($dt)*])* pub const $konst: $ty = $ty::$konst; )+

        /// Every defined bit, with name and meaning, in bit order.
        pub const ALL: &[super::BitInfo] = &[
            $( super::BitInfo { bit: $ty::$konst.bits(), name: $name, description: $desc }, )+
        ];
        /// Union of every defined bit.
        pub const KNOWN: $ty = $ty::from_bits_retain(super::known_bits(ALL));
        /// Names of the bits set in `bits`, then `"Unknown"` once for any undefined bit.
        pub fn names(bits: $ty) -> impl Iterator<Item = &'static str> + Clone {
            super::bit_names(bits.bits(), ALL)
        }
        /// Name of a single bit, `None` if it is not defined.
        pub fn name(bit: $ty) -> Option<&'static str> {
            ALL.iter().find(|b| b.bit == bit.bits()).map(|b| b.name)
        }

        impl $ty {
            /// Every defined bit (`KNOWN` of the module).
            pub const KNOWN: $ty = KNOWN;

            /// The set bits that no constant defines (empty for a valid value).
            pub const fn unknown(self) -> $ty {
                $ty::from_bits_retain(self.bits() & !KNOWN.bits())
            }

            /// Checked constructor: the bits if every set bit is defined, else the undefined
            /// ones as the error.
            pub const fn from_known_bits(bits: u32) -> Result<$ty, $ty> {
                let unknown = bits & !KNOWN.bits();
                if unknown == 0 {
                    Ok($ty::from_bits_retain(bits))
                } else {
                    Err($ty::from_bits_retain(unknown))
                }
            }

            /// Names of the set bits in table order, then `"Unknown"` once for any undefined bit
            /// (as the module's `names`).
            pub fn names(self) -> impl Iterator<Item = &'static str> + Clone {
                names(self)
            }
        }

    };
}

/// System fault bits ([`FaultBits`]): [`crate::Telemetry::fault_bits`],
/// [`crate::ControlResponse::fault_bits`]. Latched by the daemon until a `Reset` succeeds.
/// Any set bit puts the daemon into [`State::Fault`] (or keeps it in [`State::EStop`]).
pub mod fault {
    typed_bit_set! {
        /// The daemon's latched system fault bits ([`crate::fault`]).
        FaultBits;
        /// No fresh [`crate::MotorFeedback`] (echoing a recent command cycle) within the
        /// configured number of cycles.
        FEEDBACK_STALE = 0, "FeedbackStale", "no fresh motor feedback within the configured number of cycles";
        /// motor-io is gone: no feedback publisher connected, or its node was detected dead.
        MOTOR_IO_DEAD = 1, "MotorIoDead", "motor-io process not connected or detected dead";
        /// A measured or reference motor angle outside the configured joint range.
        JOINT_LIMIT = 2, "JointLimit", "motor angle outside the configured joint range";
        /// The pose reference or the FK pose outside the configured range of motion.
        POSE_LIMIT = 3, "PoseLimit", "pose outside the configured range of motion";
        /// |e| of a motor above `limits.max_tracking_error_deg` while Enabled (latched at once).
        TRACKING_ERROR = 4, "TrackingError", "motor tracking error above the configured limit";
        /// Supply voltage above the configured maximum.
        OVERVOLTAGE = 5, "Overvoltage", "supply voltage above the configured maximum";
        /// Supply voltage below the configured minimum.
        UNDERVOLTAGE = 6, "Undervoltage", "supply voltage below the configured minimum";
        /// A motor current above the configured limit.
        OVERCURRENT = 7, "Overcurrent", "motor current above the configured limit";
        /// A motor velocity or pose rate above the configured limit. Reserved: not raised by this
        /// daemon version (pose rates are shaped, never passed through; see docs/SHM.md).
        VELOCITY_LIMIT = 8, "VelocityLimit", "motor or pose rate above the configured limit";
        /// The forward kinematics did not converge.
        FK_FAILURE = 9, "FkFailure", "forward kinematics did not converge";
        /// The inverse kinematics has no solution for the reference pose.
        IK_FAILURE = 10, "IkFailure", "inverse kinematics has no solution for the reference pose";
        /// The Jacobian condition number is above the configured limit (near a singularity).
        SINGULARITY = 11, "Singularity", "Jacobian condition number above the configured limit";
        /// A setpoint failed validation and the configured policy latches that as a fault.
        /// Reserved: this daemon version rejects and counts (`rejected_setpoints`), never latches.
        SETPOINT_INVALID = 12, "SetpointInvalid", "a setpoint failed validation";
        /// No new setpoint within the configured timeout while enabled. Reserved: this daemon
        /// version holds the last pose, then stops smoothly (docs/SETPOINT_API.md), never latches.
        SETPOINT_STALE = 13, "SetpointStale", "no new setpoint within the configured timeout";
        /// Motor bus error: bus-off, or error counters rising faster than allowed.
        BUS_FAULT = 14, "BusFault", "motor bus error (bus-off or error counters rising)";
        /// A motor reported fault bits ([`crate::motor_fault`]) in its feedback.
        MOTOR_FAULT = 15, "MotorFault", "a motor reported a fault in its feedback";
        /// More than `daemon.max_late_cycles_in_row` control cycles in a row woke late.
        DEADLINE_MISS = 16, "DeadlineMiss", "too many consecutive control-cycle deadline misses";
        /// Feedback disagrees with the daemon configuration (leg mask, motor count, backend).
        CONFIG_MISMATCH = 17, "ConfigMismatch", "feedback disagrees with the configuration (legs, motors, backend)";
        /// Emergency stop requested (operator `EStop` command or hardware input).
        ESTOP = 18, "EStop", "emergency stop requested";
        /// Internal error: a bug or an unexpected middleware failure. Reserved: not raised by this
        /// daemon version (middleware errors are counted in its summary).
        INTERNAL = 19, "Internal", "internal error";
        /// A motor's I²t thermal load reached its trip level (`i2t_frac ≥ 1`, docs/THERMAL.md).
        /// The cause stays active until the load has fallen to `thermal.i2t_reset_frac`, so a
        /// reset is refused while the winding is still hot.
        THERMAL_OVERLOAD = 20, "ThermalOverload", "a motor's I²t thermal load reached its trip level";
    }
}

/// Warning bits (`u32`): [`crate::Telemetry::warning_bits`]. Active while their cause lasts, never
/// latched and never a fault by themselves: they tell the operator that a protection is close to
/// acting (the fault that follows, if any, is a [`fault`] bit).
pub mod warning {
    bit_set! {
        /// A motor's I²t thermal load is at or above the warning level (`thermal.i2t_warn_frac`).
        THERMAL = 0, "Thermal", "a motor's I²t thermal load is above its warning level";
        /// A motor's current limit is derated because of its I²t thermal load (above
        /// `thermal.i2t_derate_frac`).
        THERMAL_DERATE = 1, "ThermalDerate", "a motor's current limit is derated by its I²t thermal load";
    }
}

/// Per-motor status bits (`u32`): [`crate::MotorState::status`],
/// [`crate::MotorTelemetry::status`]. Informational, not faults.
pub mod motor_status {
    bit_set! {
        /// The motor driver answers on the bus.
        ONLINE = 0, "Online", "driver answers on the bus";
        /// The power stage is enabled.
        ENABLED = 1, "Enabled", "power stage enabled";
        /// The commanded voltage is being applied ([`crate::MotorMode::Voltage`]).
        VOLTAGE_MODE = 2, "VoltageMode", "commanded voltage applied";
        /// The motor is braking ([`crate::MotorMode::Brake`]).
        BRAKE = 3, "Brake", "motor braking";
        /// The command was clamped to the voltage limit.
        SATURATED = 4, "Saturated", "command clamped to the voltage limit";
        /// The encoder zero is known (homed/calibrated).
        CALIBRATED = 5, "Calibrated", "encoder zero known";
        /// The values come from an emulator, not hardware.
        SIMULATED = 6, "Simulated", "values come from an emulator";
    }
}

/// Per-motor fault bits ([`MotorFaultBits`]): [`crate::MotorState::fault`],
/// [`crate::MotorTelemetry::fault`]. Any set bit makes the daemon latch [`fault::MOTOR_FAULT`].
pub mod motor_fault {
    typed_bit_set! {
        /// The fault bits one drive reports in its feedback ([`crate::motor_fault`]).
        MotorFaultBits;
        /// The driver reports overcurrent.
        OVERCURRENT = 0, "Overcurrent", "driver reports overcurrent";
        /// The driver or motor is over temperature.
        OVERTEMPERATURE = 1, "Overtemperature", "driver or motor over temperature";
        /// Encoder error or implausible angle jump.
        ENCODER = 2, "Encoder", "encoder error or implausible angle";
        /// The driver did not answer in time.
        COMM_TIMEOUT = 3, "CommTimeout", "driver did not answer in time";
        /// The driver reports undervoltage.
        UNDERVOLTAGE = 4, "Undervoltage", "driver reports undervoltage";
        /// The driver reports overvoltage.
        OVERVOLTAGE = 5, "Overvoltage", "driver reports overvoltage";
        /// Other driver fault.
        DRIVER = 6, "Driver", "other driver fault";
        /// Stall: current without motion.
        STALL = 7, "Stall", "current without motion";
        /// motor-io's watchdog: no fresh command in time, the motor was stopped.
        COMMAND_TIMEOUT = 8, "CommandTimeout", "no fresh command in time, motor stopped by motor-io";
        /// motor-io's own joint range (`limits.joint_deg`): the motor is past it and was commanded
        /// further out, so motor-io stopped it (zero output) whatever the daemon commanded.
        JOINT_LIMIT = 9, "JointLimit", "motor past its joint range and commanded outward, stopped by motor-io";
        /// motor-io's E-stop input tripped (`hiprehab estop`'s signal): every motor braked and
        /// latched until the operator resets (docs/PROTOCOL.md §8).
        ESTOP = 10, "EStop", "motor-io's E-stop input tripped: motors braked until an operator reset";
    }
}

pub use fault::FaultBits;
pub use motor_fault::MotorFaultBits;

/// Backend ids (`u32`) in [`crate::MotorFeedback::backend_id`]: which motor-io backend produced
/// the feedback.
pub mod backend {
    /// Not set.
    pub const UNKNOWN: u32 = 0;
    /// The software emulator (`clients/emulator` or motor-io's simulated backend).
    pub const EMULATOR: u32 = 1;
    /// SocketCAN bus.
    pub const SOCKETCAN: u32 = 2;
    /// Serial line.
    pub const SERIAL: u32 = 3;
    /// Replay of recorded feedback.
    pub const REPLAY: u32 = 4;

    /// Name of a backend id.
    pub fn name(id: u32) -> &'static str {
        match id {
            UNKNOWN => "unknown",
            EMULATOR => "emulator",
            SOCKETCAN => "socketcan",
            SERIAL => "serial",
            REPLAY => "replay",
            _ => "undefined",
        }
    }
}

/// Error codes (`u32`) in [`crate::ControlResponse::error_code`].
pub mod error_code {
    /// Success.
    pub const NONE: u32 = 0;
    /// The `command` byte is not a [`crate::ControlCommand`].
    pub const UNKNOWN_COMMAND: u32 = 1;
    /// The request's `protocol_version` differs from the daemon's.
    pub const PROTOCOL_MISMATCH: u32 = 2;
    /// The command is not allowed in the current state (e.g. `Enable` while in `Fault`).
    pub const INVALID_STATE: u32 = 3;
    /// `Reset` refused: a fault condition is still present.
    pub const FAULT_ACTIVE: u32 = 4;
    /// Not ready: e.g. `Enable` while motor-io is not connected.
    pub const NOT_READY: u32 = 5;
    /// Internal error.
    pub const INTERNAL: u32 = 6;

    /// Name of an error code.
    pub fn name(code: u32) -> &'static str {
        match code {
            NONE => "None",
            UNKNOWN_COMMAND => "UnknownCommand",
            PROTOCOL_MISMATCH => "ProtocolMismatch",
            INVALID_STATE => "InvalidState",
            FAULT_ACTIVE => "FaultActive",
            NOT_READY => "NotReady",
            INTERNAL => "Internal",
            _ => "Undefined",
        }
    }
}

macro_rules! u8_enum {
    ($(#[$doc:meta])* $name:ident { $( $(#[$vdoc:meta])* $variant:ident = $value:literal, $text:literal; )+ }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[repr(u8)]
        pub enum $name {
            $( $(#[$vdoc])* $variant = $value, )+
        }

        impl Default for $name {
            /// The value with code 0.
            fn default() -> Self {
                Self::ALL[0]
            }
        }

        impl $name {
            /// Every value, in code order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            /// Decodes a wire byte; `None` for an undefined code.
            pub const fn from_u8(value: u8) -> Option<Self> {
                match value {
                    $( $value => Some($name::$variant), )+
                    _ => None,
                }
            }

            /// The wire byte.
            pub const fn as_u8(self) -> u8 {
                self as u8
            }

            /// Lower-case name (as printed and parsed by the CLI).
            pub const fn as_str(self) -> &'static str {
                match self {
                    $( $name::$variant => $text, )+
                }
            }
        }

        impl From<$name> for u8 {
            fn from(value: $name) -> u8 {
                value as u8
            }
        }

        impl TryFrom<u8> for $name {
            type Error = u8;
            fn try_from(value: u8) -> Result<Self, u8> {
                Self::from_u8(value).ok_or(value)
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl core::str::FromStr for $name {
            type Err = String;
            /// Parses the name case-insensitively, ignoring `-` and `_` (`estop`, `e-stop`,
            /// `reset_stats`, `ResetStats`).
            fn from_str(s: &str) -> Result<Self, String> {
                let norm: String = s
                    .chars()
                    .filter(|c| *c != '-' && *c != '_')
                    .map(|c| c.to_ascii_lowercase())
                    .collect();
                Self::ALL
                    .iter()
                    .copied()
                    .find(|v| v.as_str().replace('_', "") == norm)
                    .ok_or_else(|| format!("unknown {} {s:?}", stringify!($name)))
            }
        }
    };
}

u8_enum! {
    /// Daemon state (`u8` on the wire: [`crate::Telemetry::state`],
    /// [`crate::ControlResponse::state`]).
    State {
        /// Outputs off (`MotorCommand::enable = 0`), waiting for `Enable`. Initial state.
        Disabled = 0, "disabled";
        /// Closed loop running: setpoints tracked, voltages commanded.
        Enabled = 1, "enabled";
        /// A fault is latched ([`fault`] bits set): outputs off/braking until `Reset` clears
        /// it (→ `Disabled`).
        Fault = 2, "fault";
        /// Emergency stop: motors braked, only `Reset` (→ `Disabled`) leaves it.
        EStop = 3, "estop";
    }
}

u8_enum! {
    /// Operator command (`u8` on the wire: [`crate::ControlRequest::command`]).
    ControlCommand {
        /// Report state, faults and counters; changes nothing.
        Status = 0, "status";
        /// `Disabled` → `Enabled`.
        Enable = 1, "enable";
        /// `Enabled` → `Disabled` (outputs off).
        Disable = 2, "disable";
        /// Any state → `EStop`. Always accepted.
        EStop = 3, "estop";
        /// `Fault`/`EStop` → `Disabled` if no fault condition is present any more.
        Reset = 4, "reset";
        /// Like `Status`, plus the timing percentiles.
        Stats = 5, "stats";
        /// Clears the counters and timing histograms (not the faults).
        ResetStats = 6, "reset_stats";
    }
}

u8_enum! {
    /// Per-motor drive mode (`u8` on the wire: [`crate::MotorDrive::mode`]).
    MotorMode {
        /// Power stage off / zero output (free-wheeling).
        Disabled = 0, "disabled";
        /// Apply `voltage_v`.
        Voltage = 1, "voltage";
        /// Brake (short the windings or engage the brake); `voltage_v` ignored.
        Brake = 2, "brake";
    }
}
