//! Per-motor command and feedback values shared by the CAN and serial codecs: [`WireCommand`]
//! and [`WireFeedback`], distinct from the shared-memory messages of all motors
//! (`hiprehab_shm::MotorCommand`/`MotorFeedback`).

use core::fmt;
use core::ops::BitOr;

/// What the drive does with a command.
///
/// Wire value: one byte. Any other value is rejected by the decoders.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum DriveMode {
    /// Output stage disabled, zero voltage (wire value 0). The safe state.
    Disabled = 0,
    /// Apply `voltage_mv` to the motor (wire value 1).
    Voltage = 1,
    /// Short the motor phases (dynamic brake); `voltage_mv` is ignored
    /// (wire value 2).
    Brake = 2,
}

impl DriveMode {
    /// Mode for a wire value, `None` for values that are not defined.
    pub const fn from_u8(value: u8) -> Option<Self> {
        match value {
            0 => Some(Self::Disabled),
            1 => Some(Self::Voltage),
            2 => Some(Self::Brake),
            _ => None,
        }
    }

    /// Wire value.
    pub const fn as_u8(self) -> u8 {
        self as u8
    }
}

/// Drive status bits reported with every feedback sample.
///
/// | bit | meaning |
/// |-----|---------|
/// | 0 | output stage enabled |
/// | 1 | fault latched (drive disabled itself; see EMCY for the cause) |
/// | 2 | over-current |
/// | 3 | encoder error |
/// | 4 | over-voltage (DC link) |
/// | 5 | over-temperature |
/// | 6 | command timeout: no valid command within the guarding time |
/// | 7 | reserved, must be 0 (decoders reject it) |
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct DriveStatus(u8);

impl DriveStatus {
    /// No bit set.
    pub const EMPTY: Self = Self(0);
    /// Output stage enabled.
    pub const ENABLED: Self = Self(1 << 0);
    /// A fault is latched; the drive has disabled its output stage.
    pub const FAULT: Self = Self(1 << 1);
    /// Over-current detected.
    pub const OVER_CURRENT: Self = Self(1 << 2);
    /// Encoder signal error.
    pub const ENCODER_ERROR: Self = Self(1 << 3);
    /// DC-link over-voltage.
    pub const OVER_VOLTAGE: Self = Self(1 << 4);
    /// Drive over-temperature.
    pub const OVER_TEMPERATURE: Self = Self(1 << 5);
    /// No valid command received within the guarding time.
    pub const COMMAND_TIMEOUT: Self = Self(1 << 6);
    /// Bits that must be zero on the wire.
    pub const RESERVED_MASK: u8 = 1 << 7;

    /// Status from wire bits, `None` if a reserved bit is set.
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

    /// True if every bit of `other` is set in `self`.
    pub const fn contains(self, other: Self) -> bool {
        self.0 & other.0 == other.0
    }

    /// Bitwise union.
    pub const fn union(self, other: Self) -> Self {
        Self(self.0 | other.0)
    }
}

impl BitOr for DriveStatus {
    type Output = Self;
    fn bitor(self, rhs: Self) -> Self {
        self.union(rhs)
    }
}

impl fmt::Debug for DriveStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        const NAMES: [&str; 7] = [
            "ENABLED",
            "FAULT",
            "OVER_CURRENT",
            "ENCODER_ERROR",
            "OVER_VOLTAGE",
            "OVER_TEMPERATURE",
            "COMMAND_TIMEOUT",
        ];
        write!(f, "DriveStatus(")?;
        let mut first = true;
        for (bit, name) in NAMES.iter().enumerate() {
            if self.0 & (1 << bit) != 0 {
                if !first {
                    write!(f, " | ")?;
                }
                write!(f, "{name}")?;
                first = false;
            }
        }
        write!(f, ")")
    }
}

/// One motor's command for one control cycle, as the buses carry it (the shared-memory message
/// of all motors is `hiprehab_shm::MotorCommand`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct WireCommand {
    /// Terminal voltage to apply, millivolts (±32.767 V). Only acted on in
    /// [`DriveMode::Voltage`]; senders put 0 in the other modes.
    pub voltage_mv: i16,
    /// What the drive does.
    pub mode: DriveMode,
}

impl WireCommand {
    /// Output stage off, zero voltage.
    pub const DISABLED: Self = Self {
        voltage_mv: 0,
        mode: DriveMode::Disabled,
    };
    /// Dynamic brake.
    pub const BRAKE: Self = Self {
        voltage_mv: 0,
        mode: DriveMode::Brake,
    };

    /// Apply `voltage_mv`.
    pub const fn voltage(voltage_mv: i16) -> Self {
        Self {
            voltage_mv,
            mode: DriveMode::Voltage,
        }
    }
}

/// One motor's measured state, sampled when the drive received the command
/// it answers, as the buses carry it (the shared-memory message of all motors is
/// `hiprehab_shm::MotorFeedback`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct WireFeedback {
    /// Multi-turn encoder position, counts (wraps as i32).
    pub encoder_counts: i32,
    /// Motor current, milliamps (±32.767 A).
    pub current_ma: i16,
    /// Drive status bits.
    pub status: DriveStatus,
}
