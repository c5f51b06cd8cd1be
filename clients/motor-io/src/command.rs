//! Incoming [`MotorCommand`]s turned into [`ValidatedCommand`]s, the only form a backend ever
//! sees.
//!
//! A `ValidatedCommand` can only be built by [`ValidatedCommand::from_command`] (every check
//! passed) or [`ValidatedCommand::zero`] (everything off), so a backend can never be handed a
//! NaN voltage, an undefined mode, another robot's leg mask or a stale command.

use hiprehab_shm::{
    active_motor_slots, motor_count_for_mask, MotorCommand, MotorMode, ValidationError, MAX_MOTORS,
};

/// What one motor slot is told to do. Voltages are finite but *not* clamped: each backend
/// clamps to its own limit and reports [`hiprehab_shm::motor_status::SATURATED`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Drive {
    /// Power stage off, zero output ([`MotorMode::Disabled`], `enable == 0`, absent slots, the
    /// watchdog and invalid commands).
    #[default]
    Off,
    /// Apply this terminal voltage, V (finite, signed; positive drives θ positive).
    Voltage(f64),
    /// Brake (short the winding / engage the brake).
    Brake,
}

impl Drive {
    /// `true` for [`Drive::Off`].
    pub const fn is_off(&self) -> bool {
        matches!(self, Drive::Off)
    }
}

/// Why an incoming command was rejected (the command is then replaced by
/// [`ValidatedCommand::zero`] for that cycle and counted).
///
/// A protocol-version mismatch cannot reach this point: the type name of every message carries
/// [`hiprehab_shm::PROTOCOL_VERSION`], so a daemon of another version cannot even connect
/// (`IncompatibleTypes` when the service is opened).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// Structural check of shm-types failed (leg mask, motor count, enable flag, timestamp
    /// missing, undefined mode, non-finite voltage).
    #[error("{0}")]
    Invalid(#[from] ValidationError),
    /// Stamped later than now: both ends use the same `CLOCK_MONOTONIC`, so this is a bug or
    /// garbage.
    #[error("timestamp {timestamp_ns} ns is in the future (now {now_ns} ns)")]
    FutureTimestamp {
        /// The command's timestamp.
        timestamp_ns: u64,
        /// Our clock when it was checked.
        now_ns: u64,
    },
    /// Not published by the daemon: the sample's publisher is not the one motor-io's source
    /// check authorised (the single `motor_command` publisher of a live process running the
    /// daemon executable, [`crate::source`]). Never applied, whatever it says.
    #[error("command not from the daemon (publisher not authorised)")]
    NotFromDaemon,
    /// Older than the command timeout when it was read: it describes a situation that is gone
    /// (motor-io or the system stalled), so it is not applied.
    #[error("stale command: {age_ns} ns old (limit {max_age_ns} ns)")]
    Stale {
        /// Age when read.
        age_ns: u64,
        /// The limit (the command timeout).
        max_age_ns: u64,
    },
}

/// A command every check has passed, with the drive of every slot decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidatedCommand {
    cycle: u64,
    timestamp_ns: u64,
    leg_mask: u8,
    drives: [Drive; MAX_MOTORS],
}

impl ValidatedCommand {
    /// Everything off for `leg_mask`, answering `cycle` (the watchdog's and an invalid
    /// command's output).
    pub const fn zero(cycle: u64, leg_mask: u8) -> Self {
        Self {
            cycle,
            timestamp_ns: 0,
            leg_mask,
            drives: [Drive::Off; MAX_MOTORS],
        }
    }

    /// Every present slot braked (motor-io's latched E-stop), answering `cycle`.
    pub fn braked(cycle: u64, leg_mask: u8) -> Self {
        let mut c = Self::zero(cycle, leg_mask);
        for slot in active_motor_slots(leg_mask) {
            c.drives[slot] = Drive::Brake;
        }
        c
    }

    /// Replaces the drive of `slot` (motor-io's edge limits, [`crate::edge`]); absent slots and
    /// out-of-range indices are left off.
    pub(crate) fn set_drive(&mut self, slot: usize, drive: Drive) {
        if slot < MAX_MOTORS && self.leg_mask & (1 << (slot / hiprehab_shm::MOTORS_PER_LEG)) != 0 {
            self.drives[slot] = drive;
        }
    }

    /// Checks `cmd` for a motor-io configured with `expected_leg_mask`, at `now_ns`
    /// (`CLOCK_MONOTONIC`), rejecting commands older than `max_age_ns`:
    /// [`MotorCommand::validate`] (legs, motor count, enable 0/1, timestamp set, modes defined,
    /// voltages finite; no voltage limit: the backend clamps), then the age.
    ///
    /// `enable == 0` turns every slot [`Drive::Off`]; slots of absent legs are always `Off`.
    pub fn from_command(
        cmd: &MotorCommand,
        expected_leg_mask: u8,
        now_ns: u64,
        max_age_ns: u64,
    ) -> Result<Self, CommandError> {
        // No voltage limit here: out-of-range voltages are clamped by the backend and reported
        // as SATURATED (f64::MAX only lets every finite value through).
        cmd.validate(expected_leg_mask, f64::MAX)?;
        if cmd.timestamp_ns > now_ns {
            return Err(CommandError::FutureTimestamp {
                timestamp_ns: cmd.timestamp_ns,
                now_ns,
            });
        }
        let age_ns = now_ns - cmd.timestamp_ns;
        if age_ns > max_age_ns {
            return Err(CommandError::Stale { age_ns, max_age_ns });
        }
        let mut drives = [Drive::Off; MAX_MOTORS];
        if cmd.is_enabled() {
            for slot in active_motor_slots(cmd.leg_mask) {
                let m = &cmd.motors[slot];
                drives[slot] = match MotorMode::from_u8(m.mode) {
                    Some(MotorMode::Voltage) => Drive::Voltage(m.voltage_v),
                    Some(MotorMode::Brake) => Drive::Brake,
                    // `validate` rejected undefined modes; `None` is unreachable but stays off.
                    Some(MotorMode::Disabled) | None => Drive::Off,
                };
            }
        }
        Ok(Self {
            cycle: cmd.cycle,
            timestamp_ns: cmd.timestamp_ns,
            leg_mask: cmd.leg_mask,
            drives,
        })
    }

    /// The daemon's cycle number this command answers.
    pub const fn cycle(&self) -> u64 {
        self.cycle
    }

    /// The command's timestamp (`0` for [`ValidatedCommand::zero`]).
    pub const fn timestamp_ns(&self) -> u64 {
        self.timestamp_ns
    }

    /// Legs present.
    pub const fn leg_mask(&self) -> u8 {
        self.leg_mask
    }

    /// Motors present (`3 × legs`).
    pub const fn motor_count(&self) -> u8 {
        motor_count_for_mask(self.leg_mask)
    }

    /// Drive of `slot` (`Off` for absent slots and out-of-range indices).
    pub fn drive(&self, slot: usize) -> Drive {
        self.drives.get(slot).copied().unwrap_or(Drive::Off)
    }

    /// Every slot's drive.
    pub const fn drives(&self) -> &[Drive; MAX_MOTORS] {
        &self.drives
    }

    /// `true` when every slot is off.
    pub fn is_all_off(&self) -> bool {
        self.drives.iter().all(Drive::is_off)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hiprehab_shm::{MotorDrive, LEG_MASK_BOTH, LEG_MASK_RIGHT};

    const NOW: u64 = 10_000_000_000;
    const AGE: u64 = 20_000_000;

    fn enabled(leg_mask: u8, drive: MotorDrive) -> MotorCommand {
        let mut c = MotorCommand::disabled(7, NOW - 1_000, leg_mask);
        c.enable = 1;
        for s in active_motor_slots(leg_mask) {
            c.motors[s] = drive;
        }
        c
    }

    #[test]
    fn decodes_modes_and_ignores_absent_slots() {
        let mut c = enabled(LEG_MASK_RIGHT, MotorDrive::voltage(3.0));
        c.motors[1] = MotorDrive::brake();
        c.motors[2] = MotorDrive::zeroed();
        c.motors[4] = MotorDrive::voltage(f64::NAN); // absent slot: not looked at
        let v = ValidatedCommand::from_command(&c, LEG_MASK_RIGHT, NOW, AGE).unwrap();
        assert_eq!(v.cycle(), 7);
        assert_eq!(v.drive(0), Drive::Voltage(3.0));
        assert_eq!(v.drive(1), Drive::Brake);
        assert_eq!(v.drive(2), Drive::Off);
        assert_eq!(v.drive(4), Drive::Off);
        assert_eq!(v.drive(99), Drive::Off);
    }

    #[test]
    fn enable_zero_turns_everything_off() {
        let mut c = enabled(LEG_MASK_BOTH, MotorDrive::voltage(5.0));
        c.enable = 0;
        let v = ValidatedCommand::from_command(&c, LEG_MASK_BOTH, NOW, AGE).unwrap();
        assert!(v.is_all_off());
    }

    #[test]
    fn rejects_what_must_not_move_a_motor() {
        let good = enabled(LEG_MASK_RIGHT, MotorDrive::voltage(1.0));
        let mut cases: Vec<(&str, MotorCommand, u8)> = Vec::new();
        let mut c = good;
        c.motors[0].voltage_v = f64::INFINITY;
        cases.push(("inf voltage", c, LEG_MASK_RIGHT));
        let mut c = good;
        c.motors[2].voltage_v = f64::NAN;
        cases.push(("nan voltage", c, LEG_MASK_RIGHT));
        let mut c = good;
        c.motors[1].mode = 9;
        cases.push(("bad mode", c, LEG_MASK_RIGHT));
        let mut c = good;
        c.motor_count = 6;
        cases.push(("motor count", c, LEG_MASK_RIGHT));
        cases.push(("leg mask", good, LEG_MASK_BOTH));
        let mut c = good;
        c.enable = 2;
        cases.push(("enable flag", c, LEG_MASK_RIGHT));
        let mut c = good;
        c.timestamp_ns = 0;
        cases.push(("no timestamp", c, LEG_MASK_RIGHT));
        let mut c = good;
        c.timestamp_ns = NOW + 1;
        cases.push(("future", c, LEG_MASK_RIGHT));
        let mut c = good;
        c.timestamp_ns = NOW - AGE - 1;
        cases.push(("stale", c, LEG_MASK_RIGHT));
        for (what, c, mask) in cases {
            assert!(
                ValidatedCommand::from_command(&c, mask, NOW, AGE).is_err(),
                "{what}"
            );
        }
        // a large but finite voltage is accepted (the backend clamps it)
        let c = enabled(LEG_MASK_RIGHT, MotorDrive::voltage(1e6));
        assert!(ValidatedCommand::from_command(&c, LEG_MASK_RIGHT, NOW, AGE).is_ok());
    }
}
