//! Pure sanity checks of incoming samples: structure, finiteness, codes. Physical limits
//! (range of motion, voltage, current) belong to the daemon/motor-io configuration, except
//! where a limit is passed in explicitly.

use crate::codes::{ControlCommand, MotorMode};
use crate::{
    active_legs, active_motor_slots, is_valid_leg_mask, motor_count_for_mask, ControlRequest,
    MotorCommand, MotorFeedback, PoseSetpoint, PROTOCOL_VERSION,
};

/// Why an incoming sample was rejected.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ValidationError {
    /// `leg_mask` is zero or has bits other than right/left.
    #[error("invalid leg mask {leg_mask:#04x}")]
    InvalidLegMask {
        /// The mask received.
        leg_mask: u8,
    },
    /// A setpoint names a leg the daemon is not configured for.
    #[error("leg mask {leg_mask:#04x} names a leg not configured ({configured:#04x})")]
    LegNotConfigured {
        /// The mask received.
        leg_mask: u8,
        /// The configured legs.
        configured: u8,
    },
    /// Feedback/command for other legs than configured.
    #[error("leg mask {leg_mask:#04x} differs from the configured {expected:#04x}")]
    LegMaskMismatch {
        /// The mask received.
        leg_mask: u8,
        /// The configured legs.
        expected: u8,
    },
    /// `motor_count` is not `3 × legs in leg_mask`.
    #[error("motor count {motor_count} does not match the leg mask (expected {expected})")]
    MotorCountMismatch {
        /// The count received.
        motor_count: u8,
        /// `3 × legs`.
        expected: u8,
    },
    /// A NaN or infinite value.
    #[error("{field}[{index}] is not finite")]
    NonFinite {
        /// Field path, e.g. `legs.angle_rad`.
        field: &'static str,
        /// Leg index, motor slot or array index.
        index: usize,
    },
    /// `timestamp_ns == 0`.
    #[error("timestamp not set")]
    MissingTimestamp,
    /// A mode byte that is not a [`MotorMode`].
    #[error("motor slot {slot}: invalid mode {mode}")]
    InvalidMotorMode {
        /// Motor slot.
        slot: usize,
        /// The byte received.
        mode: u8,
    },
    /// `|voltage_v|` above the limit passed to the check.
    #[error("motor slot {slot}: |{voltage_v} V| exceeds {limit_v} V")]
    VoltageOutOfRange {
        /// Motor slot.
        slot: usize,
        /// The voltage received.
        voltage_v: f64,
        /// The limit.
        limit_v: f64,
    },
    /// A flag byte that is neither 0 nor 1.
    #[error("{field} must be 0 or 1, got {value}")]
    InvalidFlag {
        /// Field name.
        field: &'static str,
        /// The byte received.
        value: u8,
    },
    /// A command byte that is not a [`ControlCommand`].
    #[error("unknown control command {command}")]
    UnknownCommand {
        /// The byte received.
        command: u8,
    },
    /// The peer speaks another protocol version.
    #[error("protocol version {got}, expected {expected}")]
    ProtocolMismatch {
        /// The version received.
        got: u32,
        /// [`PROTOCOL_VERSION`].
        expected: u32,
    },
}

fn finite(field: &'static str, index: usize, values: &[f64]) -> Result<(), ValidationError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(ValidationError::NonFinite { field, index })
    }
}

fn legs_and_count(leg_mask: u8, motor_count: u8, expected: u8) -> Result<(), ValidationError> {
    if !is_valid_leg_mask(leg_mask) {
        return Err(ValidationError::InvalidLegMask { leg_mask });
    }
    if leg_mask != expected {
        return Err(ValidationError::LegMaskMismatch { leg_mask, expected });
    }
    let want = motor_count_for_mask(leg_mask);
    if motor_count != want {
        return Err(ValidationError::MotorCountMismatch {
            motor_count,
            expected: want,
        });
    }
    Ok(())
}

impl PoseSetpoint {
    /// Structural check: a valid non-empty `leg_mask`, a timestamp, and finite angles and
    /// rates for every leg in the mask (entries of other legs are not looked at).
    pub fn validate(&self) -> Result<(), ValidationError> {
        if !is_valid_leg_mask(self.leg_mask) {
            return Err(ValidationError::InvalidLegMask {
                leg_mask: self.leg_mask,
            });
        }
        if self.timestamp_ns == 0 {
            return Err(ValidationError::MissingTimestamp);
        }
        for leg in active_legs(self.leg_mask) {
            let pose = &self.legs[leg as usize];
            finite("legs.angle_rad", leg as usize, &pose.angle_rad)?;
            finite("legs.rate_rad_s", leg as usize, &pose.rate_rad_s)?;
        }
        Ok(())
    }

    /// [`PoseSetpoint::validate`] plus: every leg in `leg_mask` is in `configured_leg_mask`.
    pub fn validate_for(&self, configured_leg_mask: u8) -> Result<(), ValidationError> {
        self.validate()?;
        if self.leg_mask & !configured_leg_mask != 0 {
            return Err(ValidationError::LegNotConfigured {
                leg_mask: self.leg_mask,
                configured: configured_leg_mask,
            });
        }
        Ok(())
    }
}

impl MotorFeedback {
    /// Check of feedback received by the daemon configured for `expected_leg_mask`:
    /// same legs, `motor_count == 3 × legs`, a timestamp, finite supply voltage and finite
    /// angle/velocity/current for every present slot.
    pub fn validate(&self, expected_leg_mask: u8) -> Result<(), ValidationError> {
        legs_and_count(self.leg_mask, self.motor_count, expected_leg_mask)?;
        if self.timestamp_ns == 0 {
            return Err(ValidationError::MissingTimestamp);
        }
        finite("supply_voltage_v", 0, &[self.supply_voltage_v])?;
        for slot in active_motor_slots(self.leg_mask) {
            let m = &self.motors[slot];
            finite("motors.angle_rad", slot, &[m.angle_rad])?;
            finite("motors.velocity_rad_s", slot, &[m.velocity_rad_s])?;
            finite("motors.current_a", slot, &[m.current_a])?;
        }
        Ok(())
    }
}

impl MotorCommand {
    /// Check of a command received by motor-io configured for `expected_leg_mask`: same legs,
    /// matching `motor_count`, `enable` 0/1, a timestamp, and for every present slot a valid
    /// mode and a finite voltage with `|voltage_v| <= max_abs_voltage_v`.
    pub fn validate(
        &self,
        expected_leg_mask: u8,
        max_abs_voltage_v: f64,
    ) -> Result<(), ValidationError> {
        legs_and_count(self.leg_mask, self.motor_count, expected_leg_mask)?;
        if self.enable > 1 {
            return Err(ValidationError::InvalidFlag {
                field: "enable",
                value: self.enable,
            });
        }
        if self.timestamp_ns == 0 {
            return Err(ValidationError::MissingTimestamp);
        }
        for slot in active_motor_slots(self.leg_mask) {
            let d = &self.motors[slot];
            if MotorMode::from_u8(d.mode).is_none() {
                return Err(ValidationError::InvalidMotorMode { slot, mode: d.mode });
            }
            finite("motors.voltage_v", slot, &[d.voltage_v])?;
            // `is_le` of `partial_cmp` is false for a NaN limit too.
            if !d
                .voltage_v
                .abs()
                .partial_cmp(&max_abs_voltage_v)
                .is_some_and(|o| o.is_le())
            {
                return Err(ValidationError::VoltageOutOfRange {
                    slot,
                    voltage_v: d.voltage_v,
                    limit_v: max_abs_voltage_v,
                });
            }
        }
        Ok(())
    }
}

impl ControlRequest {
    /// Decodes the command after checking the protocol version.
    pub fn validate(&self) -> Result<ControlCommand, ValidationError> {
        if self.protocol_version != PROTOCOL_VERSION {
            return Err(ValidationError::ProtocolMismatch {
                got: self.protocol_version,
                expected: PROTOCOL_VERSION,
            });
        }
        ControlCommand::from_u8(self.command).ok_or(ValidationError::UnknownCommand {
            command: self.command,
        })
    }
}
