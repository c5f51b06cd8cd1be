//! The one place where motor-io's bus backends convert between the wire and SI: counts ↔ joint
//! radians (gear ratio and encoder resolution of `[plant]`, through the plant model's own
//! [`counts_to_joint_rad`] / [`joint_rad_to_counts`]), mA ↔ A and mV ↔ V (through
//! [`hiprehab_bus::units`], shared with the emulator), and a [`Drive`] → wire [`WireCommand`]
//! with the rated-voltage clamp.

use hiprehab_bus::units::{ma_to_amps, mv_to_volts, volts_to_mv};
use hiprehab_bus::WireCommand;
use hiprehab_core::plant::{counts_to_joint_rad, joint_rad_to_counts, PlantConfig};

use crate::command::Drive;

/// Conversions of one motor type (every motor of the robot has the same).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveUnits {
    plant: PlantConfig,
}

impl DriveUnits {
    /// Units of `plant` (gear ratio, encoder lines, rated voltage).
    pub const fn new(plant: PlantConfig) -> Self {
        Self { plant }
    }

    /// Joint angle of a multi-turn encoder count, rad (`count · 2π / (4 · cpr · N)`).
    pub fn joint_rad(&self, counts: i64) -> f64 {
        counts_to_joint_rad(&self.plant, counts)
    }

    /// Encoder count at a joint angle (floor, as a real encoder).
    pub fn counts(&self, joint_rad: f64) -> i64 {
        joint_rad_to_counts(&self.plant, joint_rad)
    }

    /// Joint radians per encoder count.
    pub fn rad_per_count(&self) -> f64 {
        self.joint_rad(1)
    }

    /// Wire current → A.
    pub fn current_a(&self, current_ma: i16) -> f64 {
        ma_to_amps(current_ma)
    }

    /// Wire voltage → V.
    pub fn voltage_v(&self, voltage_mv: i16) -> f64 {
        mv_to_volts(voltage_mv)
    }

    /// The wire command for `drive`: the voltage clamped to ±`plant.rated_voltage_v` and rounded
    /// to mV; `true` when the clamp cut it (reported as `SATURATED`).
    pub fn command(&self, drive: Drive) -> (WireCommand, bool) {
        match drive {
            Drive::Voltage(v) => {
                let r = self.plant.rated_voltage_v;
                let clamped = v.clamp(-r, r);
                let (mv, sat) = volts_to_mv(clamped);
                (WireCommand::voltage(mv), sat || v.abs() > r)
            }
            Drive::Brake => (WireCommand::BRAKE, false),
            Drive::Off => (WireCommand::DISABLED, false),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hiprehab_bus::DriveMode;

    #[test]
    fn counts_and_radians_follow_the_plant() {
        let u = DriveUnits::new(PlantConfig::default());
        // 2000 lines × 4 × 100:1 = 800 000 counts per joint turn.
        assert!((u.joint_rad(800_000) - std::f64::consts::TAU).abs() < 1e-12);
        assert!((u.rad_per_count() - std::f64::consts::TAU / 800_000.0).abs() < 1e-18);
        assert_eq!(u.counts(std::f64::consts::PI), 400_000);
        assert_eq!(u.counts(-1e-9), -1);
        for c in [-1_000_000i64, -1, 0, 1, 12_345, 3_000_000_000] {
            assert_eq!(u.counts(u.joint_rad(c)), c);
        }
        // Another gear: 50:1 halves the counts per joint turn.
        let u50 = DriveUnits::new(PlantConfig {
            gear_ratio: 50.0,
            ..PlantConfig::default()
        });
        assert!((u50.joint_rad(400_000) - std::f64::consts::TAU).abs() < 1e-12);
    }

    #[test]
    fn current_voltage_and_commands() {
        let u = DriveUnits::new(PlantConfig::default());
        assert_eq!(u.current_a(-1500), -1.5);
        assert_eq!(u.voltage_v(24_000), 24.0);
        assert_eq!(
            u.command(Drive::Voltage(1.2345)),
            (WireCommand::voltage(1235), false)
        );
        assert_eq!(
            u.command(Drive::Voltage(-3.0)),
            (WireCommand::voltage(-3000), false)
        );
        assert_eq!(
            u.command(Drive::Voltage(30.0)),
            (WireCommand::voltage(24_000), true)
        );
        assert_eq!(
            u.command(Drive::Voltage(-1e9)),
            (WireCommand::voltage(-24_000), true)
        );
        assert_eq!(u.command(Drive::Brake).0.mode, DriveMode::Brake);
        assert_eq!(u.command(Drive::Off).0, WireCommand::DISABLED);
    }
}
