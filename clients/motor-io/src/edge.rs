//! motor-io's own limits at the hardware edge, independent of the daemon (defence in depth,
//! docs/SAFETY.md): whatever a [`ValidatedCommand`] says, a motor is
//!
//! * never driven **outward past its joint range** (`limits.joint_deg`, the range the daemon
//!   checks too): a motor measured beyond an end of the range and commanded further out gets
//!   zero output and [`motor_fault::JOINT_LIMIT`] in its feedback (the daemon latches
//!   `MotorFault`); commanding it back in, braking or zero stay allowed;
//! * never commanded more than **±`plant.rated_voltage_v`** (clamped, `SATURATED` reported);
//! * never **energised faster** than `motor_io.max_voltage_rise_v_per_ms`: the magnitude of its
//!   voltage rises by at most that much per millisecond since the previous command (a gap counts
//!   at most [`MAX_RISE_INTERVAL_NS`]; a sign change rises from zero). Falling toward zero, and
//!   so braking, is never limited.
//!
//! Pure and allocation-free: [`EdgeLimits::apply`] works on plain data and the loop calls it
//! for every command and every sample.

use hiprehab_core::config::Config;
use hiprehab_shm::{active_motor_slots, motor_fault, MotorFaultBits, MotorFeedback, MAX_MOTORS};

use crate::command::{Drive, ValidatedCommand};

/// The longest interval the rise limit credits between two commands, ns: after a pause the
/// first voltage rises as after one missed period, never at once.
pub const MAX_RISE_INTERVAL_NS: u64 = 2_000_000;

/// motor-io's limits, from the shared config (one place: the keys named below).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeLimits {
    /// Lower end of every motor's joint range, rad (`limits.joint_deg[0]`).
    pub joint_min_rad: f64,
    /// Upper end, rad (`limits.joint_deg[1]`).
    pub joint_max_rad: f64,
    /// Largest |voltage|, V (`plant.rated_voltage_v`).
    pub max_voltage_v: f64,
    /// Largest rise of |voltage| per millisecond, V/ms (`motor_io.max_voltage_rise_v_per_ms`).
    pub max_voltage_rise_v_per_ms: f64,
}

/// What [`EdgeLimits::apply`] changed, per slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EdgeOutcome {
    /// Bit `1 << slot`: stopped at its joint range.
    pub joint_stopped: u8,
    /// Bit `1 << slot`: voltage clamped to the limit.
    pub clamped: u8,
    /// Bit `1 << slot`: voltage rise limited.
    pub rise_limited: u8,
}

impl EdgeOutcome {
    /// `true` if nothing was changed.
    pub const fn is_clear(&self) -> bool {
        self.joint_stopped == 0 && self.clamped == 0 && self.rise_limited == 0
    }
}

impl EdgeLimits {
    /// The limits of `config` (`limits.joint_deg`, `plant.rated_voltage_v`,
    /// `motor_io.max_voltage_rise_v_per_ms`).
    pub fn from_config(config: &Config) -> Self {
        Self {
            joint_min_rad: config.limits.joint_deg[0].to_radians(),
            joint_max_rad: config.limits.joint_deg[1].to_radians(),
            max_voltage_v: config.plant.rated_voltage_v,
            max_voltage_rise_v_per_ms: config.motor_io.max_voltage_rise_v_per_ms,
        }
    }

    /// `true` if a motor at `angle_rad` must not get `voltage_v` (past an end of the range and
    /// pushed further out). A non-finite angle is never known to be inside the range: any
    /// voltage is stopped (the daemon's feedback validation faults on it as well).
    pub fn pushes_outward(&self, angle_rad: f64, voltage_v: f64) -> bool {
        if !angle_rad.is_finite() {
            return voltage_v != 0.0;
        }
        (angle_rad > self.joint_max_rad && voltage_v > 0.0)
            || (angle_rad < self.joint_min_rad && voltage_v < 0.0)
    }

    /// Limits `cmd` in place: `measured` is the latest sample of the motors (its present slots'
    /// angles), `prev` the command applied before, `dt_ns` the time since it was applied.
    pub fn apply(
        &self,
        cmd: &mut ValidatedCommand,
        prev: &ValidatedCommand,
        dt_ns: u64,
        measured: &MotorFeedback,
    ) -> EdgeOutcome {
        let mut out = EdgeOutcome::default();
        let dt_ms = dt_ns.min(MAX_RISE_INTERVAL_NS) as f64 * 1e-6;
        for slot in active_motor_slots(cmd.leg_mask()) {
            let Drive::Voltage(mut u) = cmd.drive(slot) else {
                continue;
            };
            let bit = 1u8 << slot;
            if self.pushes_outward(measured.motors[slot].angle_rad, u) {
                out.joint_stopped |= bit;
                cmd.set_drive(slot, Drive::Off);
                continue;
            }
            if u.abs() > self.max_voltage_v {
                u = u.signum() * self.max_voltage_v;
                out.clamped |= bit;
            }
            let p = match prev.drive(slot) {
                Drive::Voltage(p) if p.signum() == u.signum() => p.abs(),
                _ => 0.0,
            };
            let allowed = p + self.max_voltage_rise_v_per_ms * dt_ms;
            if u.abs() > allowed {
                u = u.signum() * allowed;
                out.rise_limited |= bit;
            }
            cmd.set_drive(slot, Drive::Voltage(u));
        }
        out
    }
}

/// The [`motor_fault`] bits of `slot` for an outcome (JointLimit while it stopped the motor).
pub const fn fault_bits(outcome: &EdgeOutcome, slot: usize) -> MotorFaultBits {
    if slot < MAX_MOTORS && outcome.joint_stopped & (1 << slot) != 0 {
        motor_fault::JOINT_LIMIT
    } else {
        MotorFaultBits::empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hiprehab_shm::{MotorCommand, MotorDrive, LEG_MASK_RIGHT};

    const NOW: u64 = 10_000_000_000;

    fn limits() -> EdgeLimits {
        EdgeLimits::from_config(&Config::default())
    }

    fn volts(u: [f64; 3]) -> ValidatedCommand {
        let mut c = MotorCommand::disabled(1, NOW, LEG_MASK_RIGHT);
        c.enable = 1;
        for (s, v) in u.iter().enumerate() {
            c.motors[s] = MotorDrive::voltage(*v);
        }
        ValidatedCommand::from_command(&c, LEG_MASK_RIGHT, NOW, 1).unwrap()
    }

    fn at(angles_deg: [f64; 3]) -> MotorFeedback {
        let mut f = MotorFeedback::for_legs(LEG_MASK_RIGHT);
        for (s, a) in angles_deg.iter().enumerate() {
            f.motors[s].angle_rad = a.to_radians();
        }
        f
    }

    #[test]
    fn the_limits_come_from_the_shared_config() {
        let c = Config::default();
        let l = limits();
        assert_eq!(l.joint_max_rad, c.limits.joint_deg[1].to_radians());
        assert_eq!(l.joint_min_rad, c.limits.joint_deg[0].to_radians());
        assert_eq!(l.max_voltage_v, c.plant.rated_voltage_v);
        assert_eq!(
            l.max_voltage_rise_v_per_ms,
            c.motor_io.max_voltage_rise_v_per_ms
        );
    }

    #[test]
    fn past_the_range_only_inward_motion_is_allowed() {
        let l = limits();
        let prev = volts([5.0, -5.0, 5.0]);
        // motor 0 past +60° pushed out, motor 1 past −60° pushed out, motor 2 past +60° pulled in
        let mut cmd = volts([5.0, -5.0, -5.0]);
        let out = l.apply(&mut cmd, &prev, 1_000_000, &at([61.0, -61.0, 61.0]));
        assert_eq!(out.joint_stopped, 0b011);
        assert_eq!(cmd.drive(0), Drive::Off);
        assert_eq!(cmd.drive(1), Drive::Off);
        assert_eq!(cmd.drive(2), Drive::Voltage(-5.0));
        assert_eq!(fault_bits(&out, 0), motor_fault::JOINT_LIMIT);
        assert_eq!(fault_bits(&out, 2), MotorFaultBits::empty());
        // inside the range nothing is stopped
        let mut cmd = volts([5.0, -5.0, 5.0]);
        assert_eq!(
            l.apply(&mut cmd, &prev, 1_000_000, &at([59.9, -59.9, 0.0]))
                .joint_stopped,
            0
        );
    }

    #[test]
    fn voltage_is_clamped_and_its_rise_limited_but_never_its_fall() {
        let l = limits();
        let off = ValidatedCommand::zero(0, LEG_MASK_RIGHT);
        // from zero: 1 ms credits 6 V
        let mut cmd = volts([1e6, -24.0, 3.0]);
        let out = l.apply(&mut cmd, &off, 1_000_000, &at([0.0; 3]));
        assert_eq!(out.clamped, 0b001);
        assert_eq!(out.rise_limited, 0b011);
        assert_eq!(cmd.drive(0), Drive::Voltage(6.0));
        assert_eq!(cmd.drive(1), Drive::Voltage(-6.0));
        assert_eq!(cmd.drive(2), Drive::Voltage(3.0));
        // a long pause credits no more than MAX_RISE_INTERVAL_NS
        let mut cmd = volts([24.0, 24.0, 24.0]);
        l.apply(&mut cmd, &off, 60_000_000_000, &at([0.0; 3]));
        assert_eq!(cmd.drive(0), Drive::Voltage(12.0));
        // falling toward zero at once; a reversal rises from zero
        let prev = volts([24.0, 24.0, 24.0]);
        let mut cmd = volts([0.5, -24.0, 23.0]);
        let out = l.apply(&mut cmd, &prev, 1_000_000, &at([0.0; 3]));
        assert_eq!(cmd.drive(0), Drive::Voltage(0.5));
        assert_eq!(cmd.drive(1), Drive::Voltage(-6.0));
        assert_eq!(cmd.drive(2), Drive::Voltage(23.0));
        assert_eq!(out.rise_limited, 0b010);
    }
}
