//! The drive model around the [`MotorPlant`]: what a drive's output stage applies to the
//! winding and how real time advances the plant. One model for motor-io's in-process `sim`
//! backend and the emulator's serial and CAN drives, so both emulate the same hardware.
//!
//! * [`Output::Voltage`]: the voltage clamped to ±`plant.rated_voltage_v`, then the plant's own
//!   drive current limit ([`MotorPlant::step`]); [`Output::Brake`] (the winding shorted) and
//!   [`Output::Off`] (disabled): 0 V at the terminals — back-EMF braking through the winding
//!   resistance, current-limited. A real disabled stage free-wheels (open winding); 0 V is the
//!   conservative model (it brakes).
//! * [`StepClock`]: each step covers the real elapsed time since the previous one, never going
//!   back in time; a gap longer than its maximum ([`MAX_STEP_NS`] by default: the process was
//!   descheduled, a stalled peer) is not integrated in one go, the excess is dropped and counted.

use crate::plant::MotorPlant;

/// Default largest plant step, ns (10 ms): bounds the work of one step to 1000 of the plant's
/// sub-steps per motor.
pub const MAX_STEP_NS: u64 = 10_000_000;

/// Tolerance below which the plant's applied voltage counts as the terminal voltage, V.
const SATURATION_EPS_V: f64 = 1e-9;

/// What the output stage applies to one motor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Output {
    /// Apply this terminal voltage, V (clamped to the rated voltage).
    Voltage(f64),
    /// Winding shorted: 0 V.
    Brake,
    /// Output stage disabled: 0 V.
    Off,
}

impl Output {
    /// The terminal voltage for a stage rated `rated_voltage_v`, V, and whether the rated clamp
    /// cut it.
    pub fn terminal_voltage_v(self, rated_voltage_v: f64) -> (f64, bool) {
        match self {
            Output::Voltage(v) => (
                v.clamp(-rated_voltage_v, rated_voltage_v),
                v.abs() > rated_voltage_v,
            ),
            Output::Brake | Output::Off => (0.0, false),
        }
    }
}

/// Steps `plant` by `dt_s` with `output` (rated voltage from the plant's config) against the
/// joint load `load_nm` (N·m, positive opposes positive rotation); nothing for `dt_s ≤ 0`.
/// Returns `true` when the command was cut: the rated clamp, or (after a step) the plant's
/// current limit.
pub fn step(plant: &mut MotorPlant, output: Output, dt_s: f64, load_nm: f64) -> bool {
    let (voltage_v, clamped) = output.terminal_voltage_v(plant.config().rated_voltage_v);
    if dt_s > 0.0 {
        plant.step(voltage_v, dt_s, load_nm);
        clamped || (plant.applied_voltage_v() - voltage_v).abs() > SATURATION_EPS_V
    } else {
        clamped
    }
}

/// The real-time step of a plant (module documentation): elapsed time since the last step,
/// clamped to a maximum, with the clamped steps and the dropped time counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepClock {
    last_ns: Option<u64>,
    max_step_ns: u64,
    clamped_steps: u64,
    lost_time_ns: u64,
}

impl StepClock {
    /// A clock whose first step starts at `start_ns` (`None`: at the first [`StepClock::advance`],
    /// which is then a step of 0), with steps of at most `max_step_ns` (≥ 1 ns).
    pub fn new(start_ns: Option<u64>, max_step_ns: u64) -> Self {
        Self {
            last_ns: start_ns,
            max_step_ns: max_step_ns.max(1),
            clamped_steps: 0,
            lost_time_ns: 0,
        }
    }

    /// The same clock with steps of at most `max_step_ns` (≥ 1 ns).
    pub fn with_max_step_ns(self, max_step_ns: u64) -> Self {
        Self {
            max_step_ns: max_step_ns.max(1),
            ..self
        }
    }

    /// The step to `now_ns`, ns: the time since the last step (0 for an older `now_ns`: never
    /// back in time), at most the maximum step.
    pub fn advance(&mut self, now_ns: u64) -> u64 {
        let elapsed_ns = self.last_ns.map_or(0, |t| now_ns.saturating_sub(t));
        self.last_ns = Some(self.last_ns.map_or(now_ns, |t| t.max(now_ns)));
        if elapsed_ns > self.max_step_ns {
            self.clamped_steps += 1;
            self.lost_time_ns += elapsed_ns - self.max_step_ns;
            self.max_step_ns
        } else {
            elapsed_ns
        }
    }

    /// Steps cut to the maximum.
    pub fn clamped_steps(&self) -> u64 {
        self.clamped_steps
    }

    /// Real time not integrated because of the maximum, ns.
    pub fn lost_time_ns(&self) -> u64 {
        self.lost_time_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::PlantConfig;

    #[test]
    fn the_stage_clamps_to_the_rating_and_brakes_at_zero_volts() {
        assert_eq!(Output::Voltage(30.0).terminal_voltage_v(24.0), (24.0, true));
        assert_eq!(
            Output::Voltage(-30.0).terminal_voltage_v(24.0),
            (-24.0, true)
        );
        assert_eq!(Output::Voltage(5.0).terminal_voltage_v(24.0), (5.0, false));
        assert_eq!(Output::Brake.terminal_voltage_v(24.0), (0.0, false));
        assert_eq!(Output::Off.terminal_voltage_v(24.0), (0.0, false));
        let mut p = MotorPlant::new(PlantConfig::default());
        assert!(!step(&mut p, Output::Voltage(1.0), 1e-3, 0.0));
        assert!(p.joint_velocity_rad_s() > 0.0);
        assert!(step(&mut p, Output::Voltage(1e3), 0.0, 0.0), "clamped");
        assert_eq!(p.applied_voltage_v(), 1.0, "no step without time");
    }

    #[test]
    fn the_clock_clamps_long_gaps_and_never_goes_back() {
        let mut c = StepClock::new(None, 10);
        assert_eq!(c.advance(100), 0, "the first step of an unstarted clock");
        assert_eq!(c.advance(105), 5);
        assert_eq!(c.advance(50), 0, "never back in time");
        assert_eq!(c.advance(130), 10);
        assert_eq!((c.clamped_steps(), c.lost_time_ns()), (1, 15));
        let mut s = StepClock::new(Some(1000), MAX_STEP_NS);
        assert_eq!(s.advance(3000), 2000);
    }
}
