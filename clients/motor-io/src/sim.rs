//! The `sim` backend: the core's [`MotorPlant`] (3 per configured leg) in-process, paced by
//! real time.
//!
//! # Timing
//!
//! [`MotorBackend::write`] latches the drive of every motor. [`MotorBackend::read`] advances
//! every plant by the real elapsed `CLOCK_MONOTONIC` time since the previous read (the plant
//! sub-steps it itself, 10 µs by default), with the latched terminal voltage, then samples it.
//! The loop reads on the same sample grid as for a bus (`motor_io.sample_lead_us` before each
//! daemon wake-up, docs/PROTOCOL.md §7; [`MotorBackend::request_sample`] has nothing to do and
//! the sample time is the read's), so the daemon computes on feedback of the same age as over a
//! bus. Each sample steps the plants over the interval since the previous one *with the latest
//! command's voltage*, i.e. from the previous sample on rather than from the command's arrival
//! `lead + compute` later: the discrete timing of [`hiprehab_core::sim`] (measure → control → plant
//! over one period → measure), so the daemon in the loop with this backend sees the same plant
//! as the offline simulation; a bus adds the command's transport delay on top.
//!
//! The step is clamped to [`DEFAULT_MAX_STEP_NS`] (10 ms, configurable): a longer gap (motor-io
//! descheduled, a stalled daemon) is not integrated in one go, the excess is dropped and counted
//! ([`SimBackend::clamped_steps`], [`SimBackend::lost_time_ns`]). 10 ms equals the slow feedback
//! period of the watchdog ([`crate::DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS`]), so the plant keeps real
//! time while the watchdog holds it at 0 V, and it bounds the work of one read to
//! 1000 sub-steps per motor.
//!
//! # Drive model
//!
//! The core's [`hiprehab_core::drive`], as the emulator's drives:
//!
//! * [`Drive::Voltage`]: the voltage clamped to ±`plant.rated_voltage_v` (then the plant's own
//!   drive current limit); status `ENABLED | VOLTAGE_MODE`, plus `SATURATED` when the rated clamp
//!   or the current limit cut the command.
//! * [`Drive::Brake`]: the winding shorted, 0 V at the terminals; status `ENABLED | BRAKE`.
//! * [`Drive::Off`] (disabled, watchdog, invalid command): also 0 V at the terminals.
//!
//! # Feedback
//!
//! * `angle_rad`: the quantised encoder joint angle ([`MotorPlant::encoder_joint_angle_rad`]),
//!   like hardware (2000 CPR quadrature × 100:1 by default: 7.85 µrad per count).
//! * `velocity_rad_s`: the difference of two consecutive encoder angles over the simulated
//!   interval, like a drive that differentiates its encoder (quantisation noise of one count per
//!   interval included: 7.85e-3 rad/s at 1 kHz); held when no time passed; 0 at start.
//! * `current_a`: the plant's winding current.
//! * status: `ONLINE | SIMULATED | CALIBRATED` always (the simulated encoder is referenced to
//!   joint angle 0, as after homing) plus the drive bits above; fault bits none.
//! * `supply_voltage_v` = the rated voltage; bus counters zero.

use hiprehab_core::config::Config;
use hiprehab_core::drive::{self, Output, StepClock};
use hiprehab_core::plant::{MotorPlant, PlantConfig, PlantConfigError};
use hiprehab_shm::{
    active_motor_slots, backend, motor_status, BusCounters, MotorFaultBits, MotorFeedback,
    MotorState, MAX_MOTORS,
};

use crate::backend::{BackendError, MotorBackend};
use crate::command::{Drive, ValidatedCommand};

/// Default largest plant step per read, ns (10 ms; see the module documentation).
pub const DEFAULT_MAX_STEP_NS: u64 = drive::MAX_STEP_NS;

/// Status bits the simulated drives always report.
pub const SIM_BASE_STATUS: u32 =
    motor_status::ONLINE | motor_status::SIMULATED | motor_status::CALIBRATED;

/// The simulated motors of every configured leg.
#[derive(Debug, Clone)]
pub struct SimBackend {
    leg_mask: u8,
    rated_voltage_v: f64,
    plants: [Option<MotorPlant>; MAX_MOTORS],
    drives: [Drive; MAX_MOTORS],
    clock: StepClock,
    prev_angle_rad: [f64; MAX_MOTORS],
    velocity_rad_s: [f64; MAX_MOTORS],
}

impl SimBackend {
    /// Plants for the legs of `config.robot.legs` with `config.plant`.
    pub fn from_config(config: &Config) -> Result<Self, PlantConfigError> {
        Self::new(config.robot.leg_mask(), config.plant)
    }

    /// Plants with `plant` for the legs of `leg_mask` (slots `leg * 3 + joint`), all at joint
    /// angle 0, at rest, off.
    pub fn new(leg_mask: u8, plant: PlantConfig) -> Result<Self, PlantConfigError> {
        let proto = MotorPlant::try_new(plant)?;
        let plants = core::array::from_fn(|slot| {
            active_motor_slots(leg_mask)
                .any(|s| s == slot)
                .then(|| proto.clone())
        });
        Ok(Self {
            leg_mask,
            rated_voltage_v: plant.rated_voltage_v,
            plants,
            drives: [Drive::Off; MAX_MOTORS],
            clock: StepClock::new(None, DEFAULT_MAX_STEP_NS),
            prev_angle_rad: [0.0; MAX_MOTORS],
            velocity_rad_s: [0.0; MAX_MOTORS],
        })
    }

    /// Sets the largest plant step per read (≥ 1 ns).
    pub fn with_max_step_ns(mut self, max_step_ns: u64) -> Self {
        self.clock = self.clock.with_max_step_ns(max_step_ns);
        self
    }

    /// Puts motor `slot` at joint angle `rad`, at rest (initial condition; call before the
    /// first read). Ignored for absent slots.
    pub fn set_joint_angle_rad(&mut self, slot: usize, rad: f64) {
        if let Some(Some(p)) = self.plants.get_mut(slot) {
            p.set_joint_angle_rad(rad);
            self.prev_angle_rad[slot] = p.encoder_joint_angle_rad();
            self.velocity_rad_s[slot] = 0.0;
        }
    }

    /// Legs simulated.
    pub fn leg_mask(&self) -> u8 {
        self.leg_mask
    }

    /// The plant of `slot`, `None` for an absent leg.
    pub fn plant(&self, slot: usize) -> Option<&MotorPlant> {
        self.plants.get(slot).and_then(Option::as_ref)
    }

    /// The drive latched for `slot` by the last write.
    pub fn drive(&self, slot: usize) -> Drive {
        self.drives.get(slot).copied().unwrap_or(Drive::Off)
    }

    /// Reads whose elapsed time exceeded the maximum step.
    pub fn clamped_steps(&self) -> u64 {
        self.clock.clamped_steps()
    }

    /// Real time not integrated because of the step clamp, ns.
    pub fn lost_time_ns(&self) -> u64 {
        self.clock.lost_time_ns()
    }
}

impl MotorBackend for SimBackend {
    fn name(&self) -> &'static str {
        "sim"
    }

    fn backend_id(&self) -> u32 {
        backend::EMULATOR
    }

    fn write(&mut self, cmd: &ValidatedCommand, _now_ns: u64) -> Result<(), BackendError> {
        for slot in 0..MAX_MOTORS {
            self.drives[slot] = if self.plants[slot].is_some() {
                cmd.drive(slot)
            } else {
                Drive::Off
            };
        }
        Ok(())
    }

    /// Nothing to ask: the plant is sampled in `read`.
    fn request_sample(&mut self, _now_ns: u64) -> Result<(), BackendError> {
        Ok(())
    }

    /// Sampled at the `read` itself.
    fn sample_time_ns(&self) -> Option<u64> {
        None
    }

    fn read(&mut self, now_ns: u64, out: &mut MotorFeedback) -> Result<(), BackendError> {
        let dt_s = self.clock.advance(now_ns) as f64 * 1e-9;
        for slot in 0..MAX_MOTORS {
            let drive = self.drives[slot];
            let Some(plant) = self.plants[slot].as_mut() else {
                out.motors[slot] = MotorState::zeroed();
                continue;
            };
            let output = match drive {
                Drive::Voltage(v) => Output::Voltage(v),
                Drive::Brake => Output::Brake,
                Drive::Off => Output::Off,
            };
            let saturated = drive::step(plant, output, dt_s, 0.0);
            let angle_rad = plant.encoder_joint_angle_rad();
            if dt_s > 0.0 {
                self.velocity_rad_s[slot] = (angle_rad - self.prev_angle_rad[slot]) / dt_s;
            }
            self.prev_angle_rad[slot] = angle_rad;
            let mut status = SIM_BASE_STATUS;
            match drive {
                Drive::Voltage(_) => {
                    status |= motor_status::ENABLED | motor_status::VOLTAGE_MODE;
                    if saturated {
                        status |= motor_status::SATURATED;
                    }
                }
                Drive::Brake => status |= motor_status::ENABLED | motor_status::BRAKE,
                Drive::Off => {}
            }
            out.motors[slot] = MotorState {
                angle_rad,
                velocity_rad_s: self.velocity_rad_s[slot],
                current_a: plant.current_a(),
                status,
                fault: MotorFaultBits::empty(),
            };
        }
        out.supply_voltage_v = self.rated_voltage_v;
        out.bus = BusCounters::zeroed();
        Ok(())
    }
}
