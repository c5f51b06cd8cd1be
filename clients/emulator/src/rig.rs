//! The drive side of every motor: the core's [`MotorPlant`] (3 per configured leg, gearbox and
//! encoder quantisation included), the drive's output stage and guarding, the leg's gravity load
//! and the injected motor faults. Shared by the serial MCU and the CAN drives.
//!
//! # Timing
//!
//! [`Rig::step_to`] advances every plant by the real elapsed time since the last step, with the
//! voltage latched by the previous command (what the output stage applied during that interval)
//! and the gravity load at the pose where the interval starts. A drive answering a command first
//! steps to the command's arrival, samples (encoder, current, status: the feedback it answers
//! with), then latches the new command ([`Rig::apply`]). Between commands the process keeps
//! stepping at ≥ 1 kHz. A step longer than [`MAX_STEP_NS`] (the emulator descheduled) is clamped
//! and counted.
//!
//! Guarding is judged by [`Rig::guard`], which the process calls at its tick *after* draining
//! the link: commands that the master sent in time but this process read late (it was
//! descheduled, e.g. under TCG) are not a master silence. Only a link that stayed empty is.
//!
//! # Drive model
//!
//! * Voltage mode: the voltage clamped to ±`plant.rated_voltage_v`, then the plant's current
//!   limit. Brake and disabled: 0 V at the terminals (the core's [`hiprehab_core::drive`], as
//!   motor-io's sim backend).
//! * Guarding: a motor that received no command for [`COMMAND_TIMEOUT_MS`] (armed by its first
//!   command) turns its output off and reports `COMMAND_TIMEOUT`. With
//!   [`Guarding::Latched`] (CAN) it also latches `FAULT` until [`Rig::reset`] (NMT reset node);
//!   with [`Guarding::UntilNextCommand`] (serial MCU) the next valid command clears it.
//! * Injected over-current ([`MotorFaults::overcurrent`]): `FAULT | OVER_CURRENT` latched on
//!   the chosen motor, output off.
//! * Injected stuck encoder ([`MotorFaults::stuck_encoder`]): that motor's count freezes (the
//!   drive does not notice: only the daemon's tracking check can).
//! * End stop ([`MotorFaults::end_stop`]): a stiff spring ([`END_STOP_STIFFNESS_NM_PER_RAD`])
//!   that keeps one joint from passing an angle in the positive direction (a mechanical stop, or
//!   a patient's contracture): a motor driven against it draws a sustained current.
//!
//! # Winding temperature
//!
//! Each motor has a first-order thermal network, winding → ambient:
//! `C_th·dT/dt = I²·R − (T − T_amb)/R_th`, with `R = plant.resistance_ohm` and the time constant
//! `τ = R_th·C_th = thermal.winding_time_constant_s` (the same motor property the daemon's
//! estimator uses). `R_th` follows from the rated-current assumption: the rated current
//! continuously gives the rated rise, `R_th = RATED_RISE_K/(I_r²·R)` (5.53 K/W for Table 3's
//! 2.3 A and 3.42 Ω), so `C_th = τ/R_th` (5.4 J/K at τ = 30 s). Integrated exactly per step
//! with the mean of I² at the step's ends. Above [`INSULATION_LIMIT_C`] the drive reports
//! `OVER_TEMPERATURE` (CAN: EMCY 0x4210), latched with `FAULT`, output off; a reset clears it
//! only once the winding is back below the limit. The daemon's I²t trip (at the rated rise,
//! [`WINDING_RATED_C`]) must act first: the exit summary gives each motor's hottest winding.

use hiprehab_bus::can::{EmcyCode, COMMAND_TIMEOUT_MS};
use hiprehab_bus::units::{amps_to_ma, counts_to_wire, mv_to_volts};
use hiprehab_bus::{DriveMode, DriveStatus, WireCommand, WireFeedback};
use hiprehab_core::config::Config;
use hiprehab_core::drive::{self, Output, StepClock};
use hiprehab_core::kinematics::{FkMethod, Leg, Mechanism};
use hiprehab_core::plant::{MotorPlant, PlantConfig, PlantConfigError};

use crate::gravity::{LegGravity, LegLoad};

/// Most motors of a rig (two legs).
pub const MAX_MOTORS: usize = 6;
/// Largest single plant step, ns; a longer gap is clamped and counted.
pub const MAX_STEP_NS: u64 = drive::MAX_STEP_NS;
/// Guarding time, ns.
pub const COMMAND_TIMEOUT_NS: u64 = COMMAND_TIMEOUT_MS as u64 * 1_000_000;
/// Ambient (and start) temperature of the windings, °C.
pub const AMBIENT_C: f64 = 25.0;
/// Steady winding rise at the rated current, K (assumption: the datasheet convention, the rated
/// continuous current heats the winding to its permitted temperature [`WINDING_RATED_C`] at
/// 25 °C ambient).
pub const RATED_RISE_K: f64 = 100.0;
/// The winding temperature of the rated continuous current, °C (125 °C, the permitted winding
/// temperature of typical small brushed motors).
pub const WINDING_RATED_C: f64 = AMBIENT_C + RATED_RISE_K;
/// Insulation limit of the winding, °C (thermal class F: 155 °C). Above it the drive reports
/// `OVER_TEMPERATURE`.
pub const INSULATION_LIMIT_C: f64 = 155.0;
/// Stiffness of an end stop ([`MotorFaults::end_stop`]), N·m/rad at the joint: the motor's peak
/// torque (4.6 A · Ct · N = 11.4 N·m) deflects it by 0.65°.
pub const END_STOP_STIFFNESS_NM_PER_RAD: f64 = 1000.0;

/// How a drive's command timeout ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Guarding {
    /// `FAULT | COMMAND_TIMEOUT` latched until [`Rig::reset`] (CANopen drives).
    Latched,
    /// `COMMAND_TIMEOUT` until the next valid command (the serial MCU).
    UntilNextCommand,
}

/// Injected motor faults (the link faults are the links' business).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotorFaults {
    /// Freeze the encoder of this motor (0-based rig index) this many seconds after start.
    pub stuck_encoder: Option<(usize, f64)>,
    /// Latch an over-current fault on this motor (0-based rig index) this many seconds after
    /// start.
    pub overcurrent: Option<(usize, f64)>,
    /// An end stop on this motor (0-based rig index) at this joint angle (rad): the joint cannot
    /// pass it in the positive direction (a spring of [`END_STOP_STIFFNESS_NM_PER_RAD`]).
    pub end_stop: Option<(usize, f64)>,
}

/// A fault event the drive reports (CAN: as EMCY).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriveEvent {
    /// Rig motor index.
    pub motor: usize,
    /// What happened.
    pub code: EmcyCode,
}

#[derive(Debug, Clone)]
struct Motor {
    plant: MotorPlant,
    /// Latched command (mode and voltage), applied since the last command.
    cmd: WireCommand,
    /// Guarding armed (a command was received since start / reset) and the last one's time.
    last_cmd_ns: Option<u64>,
    timed_out: bool,
    /// Latched fault bits (FAULT and its causes).
    latched: DriveStatus,
    stuck_at: Option<i64>,
    /// Winding temperature, °C.
    winding_c: f64,
    /// Its largest value so far, °C.
    winding_max_c: f64,
}

impl Motor {
    fn output_enabled(&self) -> bool {
        !self.timed_out
            && !self.latched.contains(DriveStatus::FAULT)
            && self.cmd.mode != DriveMode::Disabled
    }
}

/// What the rig counted.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RigStats {
    /// Steps clamped to [`MAX_STEP_NS`].
    pub clamped_steps: u64,
    /// Guarding trips.
    pub command_timeouts: u64,
    /// Injected faults that fired (stuck encoder, over-current).
    pub faults_injected: u64,
    /// FK / Jacobian failures of the gravity model.
    pub gravity_failures: u64,
    /// Windings that passed [`INSULATION_LIMIT_C`] (over-temperature trips).
    pub overtemperature_trips: u64,
}

/// Every motor of the configured legs, in shm slot order (`leg · 3 + joint`), compacted: rig
/// index `i` is the `i`-th motor of the configured legs in config order.
#[derive(Debug, Clone)]
pub struct Rig {
    plant_cfg: PlantConfig,
    motors: Vec<Motor>,
    legs: Vec<(Leg, Option<LegLoad>)>,
    guarding: Guarding,
    faults: MotorFaults,
    start_ns: u64,
    clock: StepClock,
    events: Vec<DriveEvent>,
    stats: RigStats,
    /// A drive without a command for this long stops and faults (`motor_io.drive_command_timeout_ms`).
    command_timeout_ns: u64,
    /// Winding thermal time constant, s (`thermal.winding_time_constant_s`).
    winding_time_constant_s: f64,
}

impl Rig {
    /// The motors of `legs` (3 each) with `plant`, at joint angle 0, at rest, off, starting at
    /// `now_ns`. `gravity`: the leg load model (None = only the plant's constant load).
    pub fn new(
        plant: PlantConfig,
        legs: &[(Leg, Mechanism)],
        gravity: Option<LegGravity>,
        fk_method: FkMethod,
        guarding: Guarding,
        faults: MotorFaults,
        now_ns: u64,
    ) -> Result<Self, PlantConfigError> {
        let proto = MotorPlant::try_new(plant)?;
        let motors = (0..legs.len() * 3)
            .map(|_| Motor {
                plant: proto.clone(),
                cmd: WireCommand::DISABLED,
                last_cmd_ns: None,
                timed_out: false,
                latched: DriveStatus::EMPTY,
                stuck_at: None,
                winding_c: AMBIENT_C,
                winding_max_c: AMBIENT_C,
            })
            .collect();
        let legs = legs
            .iter()
            .map(|&(leg, mech)| (leg, gravity.map(|g| LegLoad::new(mech, g, fk_method))))
            .collect();
        Ok(Self {
            plant_cfg: plant,
            motors,
            legs,
            guarding,
            faults,
            start_ns: now_ns,
            clock: StepClock::new(Some(now_ns), MAX_STEP_NS),
            events: Vec::with_capacity(8),
            stats: RigStats::default(),
            command_timeout_ns: COMMAND_TIMEOUT_NS,
            winding_time_constant_s: hiprehab_core::thermal::ThermalConfig::default()
                .winding_time_constant_s,
        })
    }

    /// The rig of `config`'s legs and plant.
    pub fn from_config(
        config: &Config,
        gravity: Option<LegGravity>,
        guarding: Guarding,
        faults: MotorFaults,
        now_ns: u64,
    ) -> Result<Self, PlantConfigError> {
        let legs: Vec<(Leg, Mechanism)> = config
            .robot
            .legs
            .iter()
            .map(|&l| (l, Mechanism::new(&config.geometry, l)))
            .collect();
        let mut rig = Self::new(
            config.plant,
            &legs,
            gravity,
            config.robot.fk_method,
            guarding,
            faults,
            now_ns,
        )?;
        rig.command_timeout_ns = u64::from(config.motor_io.drive_command_timeout_ms) * 1_000_000;
        rig.winding_time_constant_s = config.thermal.winding_time_constant_s;
        Ok(rig)
    }

    /// Number of motors.
    pub fn len(&self) -> usize {
        self.motors.len()
    }

    /// `true` without motors.
    pub fn is_empty(&self) -> bool {
        self.motors.is_empty()
    }

    /// The legs, in config order.
    pub fn legs(&self) -> impl Iterator<Item = Leg> + '_ {
        self.legs.iter().map(|(l, _)| *l)
    }

    /// The plant configuration.
    pub fn plant_config(&self) -> &PlantConfig {
        &self.plant_cfg
    }

    /// The plant of motor `i`.
    pub fn plant(&self, i: usize) -> Option<&MotorPlant> {
        self.motors.get(i).map(|m| &m.plant)
    }

    /// Initial condition: motor `i` at joint angle `rad`, at rest.
    pub fn set_joint_angle_rad(&mut self, i: usize, rad: f64) {
        if let Some(m) = self.motors.get_mut(i) {
            m.plant.set_joint_angle_rad(rad);
        }
    }

    /// The counters.
    pub fn stats(&self) -> RigStats {
        let mut s = self.stats;
        s.clamped_steps = self.clock.clamped_steps();
        s.gravity_failures = self
            .legs
            .iter()
            .filter_map(|(_, l)| l.as_ref())
            .map(|l| l.failures)
            .sum();
        s
    }

    /// Fault events since the last call (CAN drives turn them into EMCY).
    pub fn take_events(&mut self) -> impl Iterator<Item = DriveEvent> + '_ {
        self.events.drain(..)
    }

    /// Advance every plant to `now_ns` (see the module documentation), then fire the injected
    /// faults that are due. Guarding is [`Rig::guard`]'s job.
    pub fn step_to(&mut self, now_ns: u64) {
        let step_ns = self.clock.advance(now_ns);
        if step_ns > 0 {
            let dt_s = step_ns as f64 * 1e-9;
            for (leg_i, (_, load)) in self.legs.iter_mut().enumerate() {
                let base = leg_i * 3;
                let loads = match load {
                    Some(l) => {
                        let theta = [
                            self.motors[base].plant.joint_angle_rad(),
                            self.motors[base + 1].plant.joint_angle_rad(),
                            self.motors[base + 2].plant.joint_angle_rad(),
                        ];
                        l.update(&theta)
                    }
                    None => [0.0; 3],
                };
                for (j, m) in self.motors[base..base + 3].iter_mut().enumerate() {
                    let output = if !m.output_enabled() {
                        Output::Off
                    } else if m.cmd.mode == DriveMode::Voltage {
                        Output::Voltage(mv_to_volts(m.cmd.voltage_mv))
                    } else {
                        Output::Brake
                    };
                    let mut load = loads[j];
                    if let Some((i, stop_rad)) = self.faults.end_stop {
                        if i == base + j {
                            load += end_stop_torque_nm(m.plant.joint_angle_rad(), stop_rad);
                        }
                    }
                    let i0 = m.plant.current_a();
                    drive::step(&mut m.plant, output, dt_s, load);
                    let i1 = m.plant.current_a();
                    m.winding_c = winding_step_c(
                        &self.plant_cfg,
                        self.winding_time_constant_s,
                        m.winding_c,
                        0.5 * (i0 * i0 + i1 * i1),
                        dt_s,
                    );
                    m.winding_max_c = m.winding_max_c.max(m.winding_c);
                }
            }
        }
        self.inject(now_ns);
        self.check_temperature();
    }

    /// Latches `OVER_TEMPERATURE` on every winding above the insulation limit.
    fn check_temperature(&mut self) {
        for (i, m) in self.motors.iter_mut().enumerate() {
            if m.winding_c > INSULATION_LIMIT_C
                && !m.latched.contains(DriveStatus::OVER_TEMPERATURE)
            {
                m.latched = m.latched | DriveStatus::FAULT | DriveStatus::OVER_TEMPERATURE;
                self.stats.overtemperature_trips += 1;
                self.events.push(DriveEvent {
                    motor: i,
                    code: EmcyCode::OVER_TEMPERATURE,
                });
            }
        }
    }

    /// Winding temperature of motor `i`, °C.
    pub fn winding_c(&self, i: usize) -> Option<f64> {
        self.motors.get(i).map(|m| m.winding_c)
    }

    /// The hottest winding temperature of each motor so far, °C (rig order).
    pub fn winding_max_c(&self) -> Vec<f64> {
        self.motors.iter().map(|m| m.winding_max_c).collect()
    }

    fn inject(&mut self, now_ns: u64) {
        let t_s = now_ns.saturating_sub(self.start_ns) as f64 * 1e-9;
        if let Some((i, after_s)) = self.faults.stuck_encoder {
            if t_s >= after_s {
                if let Some(m) = self.motors.get_mut(i) {
                    if m.stuck_at.is_none() {
                        m.stuck_at = Some(m.plant.encoder_count());
                        self.stats.faults_injected += 1;
                    }
                }
            }
        }
        if let Some((i, after_s)) = self.faults.overcurrent {
            if t_s >= after_s {
                if let Some(m) = self.motors.get_mut(i) {
                    if !m.latched.contains(DriveStatus::OVER_CURRENT) {
                        m.latched = m.latched | DriveStatus::FAULT | DriveStatus::OVER_CURRENT;
                        self.stats.faults_injected += 1;
                        self.events.push(DriveEvent {
                            motor: i,
                            code: EmcyCode::OVER_CURRENT,
                        });
                    }
                }
            }
        }
    }

    /// The drives' guarding at `now_ns`: a motor whose last command arrived more than the
    /// command timeout ago turns its output off and reports `COMMAND_TIMEOUT` (see the module
    /// documentation). Call it after the link is drained, so every command that has arrived by
    /// `now_ns` has been [`Rig::apply`]'d.
    pub fn guard(&mut self, now_ns: u64) {
        for (i, m) in self.motors.iter_mut().enumerate() {
            let Some(last) = m.last_cmd_ns else { continue };
            if !m.timed_out && now_ns.saturating_sub(last) > self.command_timeout_ns {
                m.timed_out = true;
                self.stats.command_timeouts += 1;
                if self.guarding == Guarding::Latched {
                    m.latched = m.latched | DriveStatus::FAULT | DriveStatus::COMMAND_TIMEOUT;
                }
                self.events.push(DriveEvent {
                    motor: i,
                    code: EmcyCode::GUARDING,
                });
            }
        }
    }

    /// The feedback of motor `i` now: encoder count (frozen if stuck), current, status.
    pub fn sample(&self, i: usize) -> WireFeedback {
        let Some(m) = self.motors.get(i) else {
            return WireFeedback {
                encoder_counts: 0,
                current_ma: 0,
                status: DriveStatus::FAULT,
            };
        };
        let counts = m.stuck_at.unwrap_or_else(|| m.plant.encoder_count());
        let mut status = m.latched;
        if m.timed_out {
            status = status | DriveStatus::COMMAND_TIMEOUT;
        }
        if m.output_enabled() {
            status = status | DriveStatus::ENABLED;
        }
        WireFeedback {
            encoder_counts: counts_to_wire(counts),
            current_ma: amps_to_ma(m.plant.current_a()),
            status,
        }
    }

    /// Latch `cmd` for motor `i`, received at `now_ns` (arms / feeds the guarding).
    pub fn apply(&mut self, i: usize, cmd: WireCommand, now_ns: u64) {
        if let Some(m) = self.motors.get_mut(i) {
            m.cmd = cmd;
            m.last_cmd_ns = Some(now_ns);
            // A latched guarding fault stays until the reset.
            if self.guarding == Guarding::UntilNextCommand
                || !m.latched.contains(DriveStatus::COMMAND_TIMEOUT)
            {
                m.timed_out = false;
            }
        }
    }

    /// Drive reset of motor `i` (NMT reset node): output off, guarding disarmed, latched faults
    /// cleared; the injected over-current fires again only if still due and not yet reported.
    /// Returns `true` if no fault remains.
    pub fn reset(&mut self, i: usize) -> bool {
        if let Some(m) = self.motors.get_mut(i) {
            m.cmd = WireCommand::DISABLED;
            m.last_cmd_ns = None;
            m.timed_out = false;
            // An injected over-current is permanent (a broken power stage): it stays. An
            // over-temperature stays while the winding is above the limit.
            let mut keep = if m.latched.contains(DriveStatus::OVER_CURRENT) {
                DriveStatus::FAULT | DriveStatus::OVER_CURRENT
            } else {
                DriveStatus::EMPTY
            };
            if m.winding_c > INSULATION_LIMIT_C {
                keep = keep | DriveStatus::FAULT | DriveStatus::OVER_TEMPERATURE;
            }
            m.latched = keep;
            return keep == DriveStatus::EMPTY;
        }
        false
    }

    /// Current of motor `i`, A (EMCY manufacturer bytes).
    pub fn current_a(&self, i: usize) -> f64 {
        self.motors.get(i).map_or(0.0, |m| m.plant.current_a())
    }
}

/// The load torque of an end stop at `stop_rad` on a joint at `joint_rad`, N·m (a load:
/// positive opposes positive rotation): a spring past the stop, nothing before it.
pub fn end_stop_torque_nm(joint_rad: f64, stop_rad: f64) -> f64 {
    if joint_rad > stop_rad {
        END_STOP_STIFFNESS_NM_PER_RAD * (joint_rad - stop_rad)
    } else {
        0.0
    }
}

/// One exact step of the winding network (module documentation): temperature `t_c` after `dt_s`
/// with the mean squared current `i2_a2`. `R_th = RATED_RISE_K/(I_r²·R)`, so the steady
/// temperature is `T_amb + RATED_RISE_K·I²/I_r²`.
pub fn winding_step_c(plant: &PlantConfig, tau_s: f64, t_c: f64, i2_a2: f64, dt_s: f64) -> f64 {
    let steady_c =
        AMBIENT_C + RATED_RISE_K * i2_a2 / (plant.rated_current_a * plant.rated_current_a);
    steady_c + (t_c - steady_c) * (-dt_s / tau_s).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn rig(guarding: Guarding, faults: MotorFaults) -> Rig {
        Rig::from_config(&Config::default(), None, guarding, faults, 0).unwrap()
    }

    #[test]
    fn voltage_moves_the_motor_and_sampling_sees_it() {
        let mut r = rig(Guarding::UntilNextCommand, MotorFaults::default());
        assert_eq!(r.len(), 3);
        assert_eq!(r.sample(0).status, DriveStatus::EMPTY);
        r.apply(0, WireCommand::voltage(6000), 0);
        for k in 1..=50 {
            r.step_to(k * MS);
            r.apply(0, WireCommand::voltage(6000), k * MS);
        }
        let s = r.sample(0);
        assert!(s.encoder_counts > 100, "{s:?}");
        assert!(s.current_ma > 0);
        assert_eq!(s.status, DriveStatus::ENABLED);
        // The encoder count is the plant's.
        assert_eq!(
            i64::from(s.encoder_counts),
            r.plant(0).unwrap().encoder_count()
        );
        // Motors without a command do not move.
        assert_eq!(r.sample(1).encoder_counts, 0);
    }

    #[test]
    fn guarding_until_next_command_and_latched() {
        let mut r = rig(Guarding::UntilNextCommand, MotorFaults::default());
        r.apply(0, WireCommand::voltage(3000), 0);
        r.step_to(5 * MS);
        r.guard(5 * MS);
        assert!(!r.sample(0).status.contains(DriveStatus::COMMAND_TIMEOUT));
        r.step_to(6 * MS);
        // Stepping alone never trips the guarding: the link may still hold a command.
        assert!(!r.sample(0).status.contains(DriveStatus::COMMAND_TIMEOUT));
        r.guard(6 * MS);
        let s = r.sample(0);
        assert!(
            s.status.contains(DriveStatus::COMMAND_TIMEOUT)
                && !s.status.contains(DriveStatus::ENABLED)
        );
        assert_eq!(
            r.take_events().collect::<Vec<_>>(),
            [DriveEvent {
                motor: 0,
                code: EmcyCode::GUARDING
            }]
        );
        r.apply(0, WireCommand::voltage(3000), 6 * MS);
        assert_eq!(r.sample(0).status, DriveStatus::ENABLED);

        let mut r = rig(Guarding::Latched, MotorFaults::default());
        r.apply(1, WireCommand::voltage(3000), 0);
        r.step_to(10 * MS);
        r.guard(10 * MS);
        r.apply(1, WireCommand::voltage(3000), 10 * MS);
        let s = r.sample(1);
        assert!(s
            .status
            .contains(DriveStatus::FAULT | DriveStatus::COMMAND_TIMEOUT));
        assert!(!s.status.contains(DriveStatus::ENABLED));
        assert!(r.reset(1));
        assert_eq!(r.sample(1).status, DriveStatus::EMPTY);
        assert_eq!(r.stats().command_timeouts, 1);
    }

    #[test]
    fn a_command_read_late_but_sent_in_time_does_not_trip_the_guarding() {
        // Commands every ms; the emulator is descheduled from 2 to 40 ms and then reads the
        // queued commands (arrival times 3..=39 ms) before its tick at 40 ms.
        let mut r = rig(Guarding::Latched, MotorFaults::default());
        for k in 0..=2 {
            r.step_to(k * MS);
            r.apply(0, WireCommand::voltage(1000), k * MS);
        }
        r.guard(2 * MS);
        for k in 3..40 {
            r.step_to(k * MS);
            r.apply(0, WireCommand::voltage(1000), k * MS);
        }
        r.step_to(40 * MS);
        r.guard(40 * MS);
        assert!(!r.sample(0).status.contains(DriveStatus::COMMAND_TIMEOUT));
        assert_eq!(r.take_events().count(), 0);
        assert_eq!(r.stats().command_timeouts, 0);
        // A master that really went silent for longer than the timeout still trips it.
        r.step_to(50 * MS);
        r.guard(50 * MS);
        assert!(r
            .sample(0)
            .status
            .contains(DriveStatus::FAULT | DriveStatus::COMMAND_TIMEOUT));
        assert_eq!(r.stats().command_timeouts, 1);
    }

    #[test]
    fn injected_faults() {
        let faults = MotorFaults {
            stuck_encoder: Some((2, 0.01)),
            overcurrent: Some((2, 0.02)),
            ..Default::default()
        };
        let mut r = rig(Guarding::UntilNextCommand, faults);
        for k in 0..40 {
            for i in 0..3 {
                r.apply(i, WireCommand::voltage(6000), k * MS);
            }
            r.step_to((k + 1) * MS);
        }
        // Motor 3 stuck at 10 ms while motor 2 kept moving.
        assert!(r.sample(1).encoder_counts > r.sample(2).encoder_counts + 100);
        assert!(i64::from(r.sample(2).encoder_counts) < r.plant(2).unwrap().encoder_count());
        // The over-current hit motor 3 only.
        let s = r.sample(2);
        assert!(s
            .status
            .contains(DriveStatus::FAULT | DriveStatus::OVER_CURRENT));
        assert!(!s.status.contains(DriveStatus::ENABLED));
        assert_eq!(r.sample(0).status, DriveStatus::ENABLED);
        assert!(r.take_events().any(|e| e
            == DriveEvent {
                motor: 2,
                code: EmcyCode::OVER_CURRENT
            }));
        assert!(!r.reset(2), "an injected over-current survives a reset");
        assert_eq!(r.stats().faults_injected, 2);
    }

    #[test]
    fn winding_network_reaches_the_rated_rise_at_the_rated_current_with_the_time_constant() {
        let c = PlantConfig::default();
        let tau = 30.0;
        // One time constant at the rated current from ambient: 25 + 100·(1 − e⁻¹) = 88.21 °C.
        let t = winding_step_c(&c, tau, AMBIENT_C, 2.3 * 2.3, tau);
        assert!(
            (t - (25.0 + 100.0 * (1.0 - (-1.0f64).exp()))).abs() < 1e-9,
            "{t}"
        );
        // Steady state: the rated rise at the rated current, 4 × it at the drive's peak.
        assert!(
            (winding_step_c(&c, tau, AMBIENT_C, 2.3 * 2.3, 40.0 * tau) - WINDING_RATED_C).abs()
                < 1e-9
        );
        assert!((winding_step_c(&c, tau, AMBIENT_C, 4.6 * 4.6, 40.0 * tau) - 425.0).abs() < 1e-9);
        // The thermal resistance of the documentation: R_th = 100 K / (2.3² A² · 3.42 Ω).
        let r_th = RATED_RISE_K / (2.3 * 2.3 * 3.42);
        assert!((r_th - 5.527).abs() < 1e-3, "{r_th}");
        // Cooling at 0 A.
        let t = winding_step_c(&c, tau, 125.0, 0.0, tau * 2f64.ln());
        assert!((t - 75.0).abs() < 1e-9, "{t}");
    }

    #[test]
    fn a_motor_blocked_by_an_end_stop_heats_until_over_temperature_and_a_reset_waits_for_it_to_cool(
    ) {
        let mut config = Config::default();
        config.thermal.winding_time_constant_s = 0.2;
        let faults = MotorFaults {
            end_stop: Some((1, 0.01)),
            ..Default::default()
        };
        let mut r = Rig::from_config(&config, None, Guarding::UntilNextCommand, faults, 0).unwrap();
        // 12 V against the stop: the drive's 4.6 A peak, 4 × the rated heat, steady 425 °C.
        let mut k = 0;
        while r.sample(1).status.contains(DriveStatus::ENABLED) || k == 0 {
            r.apply(1, WireCommand::voltage(12_000), k * MS);
            k += 1;
            r.step_to(k * MS);
            assert!(k < 1000, "no over-temperature after 1 s");
        }
        // The joint is held near the stop (12 V stall: 3.5 A·Ct·N = 8.7 N·m → 0.5° past it).
        let th = r.plant(1).unwrap().joint_angle_rad();
        assert!(th > 0.01 && th < 0.01 + 0.02, "{th}");
        // Over the insulation limit, 1.3 × the rated rise above ambient.
        let s = r.sample(1);
        assert!(
            s.status
                .contains(DriveStatus::FAULT | DriveStatus::OVER_TEMPERATURE),
            "{s:?}"
        );
        assert!(r.winding_c(1).unwrap() > INSULATION_LIMIT_C);
        assert_eq!(r.stats().overtemperature_trips, 1);
        assert!(r.take_events().any(|e| e
            == DriveEvent {
                motor: 1,
                code: EmcyCode::OVER_TEMPERATURE
            }));
        // Output off: it cools. A reset while still hot keeps the fault.
        assert!(!r.reset(1));
        for _ in 0..2000 {
            k += 1;
            r.step_to(k * MS);
        }
        assert!(r.winding_c(1).unwrap() < 30.0);
        assert!(r.reset(1));
        assert!(r.winding_max_c()[1] > INSULATION_LIMIT_C && r.winding_max_c()[0] == AMBIENT_C);
        // The other motors are unaffected: no stop, no heat.
        assert_eq!(end_stop_torque_nm(0.0, 0.01), 0.0);
        assert!((end_stop_torque_nm(0.02, 0.01) - 10.0).abs() < 1e-12);
    }
}
