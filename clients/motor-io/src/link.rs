//! What the serial and CAN backends share: the per-motor state built from feedback frames and the
//! mapping of drive status bits to the shm status/fault bits, and why a bus backend gates what
//! the loop publishes ([`crate::MotorBackend::answered_cycle`], [`crate::MotorBackend::publishable`]: which
//! daemon cycle the motor data answers and whether a read produced anything new).
//!
//! # Why a gate
//!
//! A bus drive answers each command with a frame sampled when the command arrived. When the
//! answer does not come within `[motor_io] feedback_timeout_s` (dropped, corrupted, late) there
//! is nothing new to tell the daemon: motor-io then publishes *nothing* for that command (the
//! miss is counted in `bus.dropped_frames`), and the daemon's own staleness check
//! (`daemon.feedback_timeout_cycles`, counted in its executed cycles) decides when that becomes a
//! fault. Publishing the old sample again would reset that check and record a bogus round trip.
//! A late answer that arrives during the next command's read is published with the cycle it
//! answers ([`crate::MotorBackend::answered_cycle`]), so the daemon measures the true round trip. When
//! a drive has left `daemon.feedback_timeout_cycles` commands in a row unanswered and has not
//! answered for that many periods (both: a stalled daemon that sent nothing does not count), the
//! backend's `read` fails with [`crate::BackendError::Timeout`] and motor-io publishes every
//! cycle, with `COMM_TIMEOUT` on the silent motors.

use hiprehab_bus::units::CountUnwrap;
use hiprehab_bus::DriveStatus;
use hiprehab_shm::{motor_fault, motor_status, MotorFaultBits, MotorState};

use crate::command::Drive;
use crate::units::DriveUnits;

/// The shm fault bits a drive's status reports.
///
/// | drive status | `motor_fault` |
/// |--------------|---------------|
/// | `OVER_CURRENT` | `OVERCURRENT` |
/// | `ENCODER_ERROR` | `ENCODER` |
/// | `OVER_VOLTAGE` | `OVERVOLTAGE` |
/// | `OVER_TEMPERATURE` | `OVERTEMPERATURE` |
/// | `COMMAND_TIMEOUT` | `COMMAND_TIMEOUT` (the drive stopped itself for lack of commands: like motor-io's own watchdog, not a motor fault for the daemon) |
/// | `FAULT` with no cause bit above | `DRIVER` |
pub fn status_faults(status: DriveStatus) -> MotorFaultBits {
    let mut f = MotorFaultBits::empty();
    for (bit, fault) in [
        (DriveStatus::OVER_CURRENT, motor_fault::OVERCURRENT),
        (DriveStatus::ENCODER_ERROR, motor_fault::ENCODER),
        (DriveStatus::OVER_VOLTAGE, motor_fault::OVERVOLTAGE),
        (DriveStatus::OVER_TEMPERATURE, motor_fault::OVERTEMPERATURE),
        (DriveStatus::COMMAND_TIMEOUT, motor_fault::COMMAND_TIMEOUT),
    ] {
        if status.contains(bit) {
            f |= fault;
        }
    }
    if status.contains(DriveStatus::FAULT) && f.is_empty() {
        f |= motor_fault::DRIVER;
    }
    f
}

/// One motor as seen through its feedback frames.
#[derive(Debug, Clone, Copy)]
pub struct MotorLink {
    unwrap: CountUnwrap,
    /// Multi-turn count of the last answer.
    pub counts: i64,
    /// Joint angle of the last answer, rad.
    pub angle_rad: f64,
    /// Joint velocity: the angle difference of two consecutive answers over their cycle
    /// difference × period, rad/s (0 until two answers).
    pub velocity_rad_s: f64,
    /// Current of the last answer, A.
    pub current_a: f64,
    /// Drive status of the last answer.
    pub status: DriveStatus,
    /// Cycle the last answer answers (None: no answer yet).
    pub answered_cycle: Option<u64>,
    /// Sample number of the last answer (the cycle for drives that answer commands), the time
    /// base of the velocity.
    pub sample: Option<u64>,
    /// When the last answer arrived, ns.
    pub last_answer_ns: Option<u64>,
    /// A new answer since the last publish.
    pub fresh: bool,
    /// Commands in a row this drive did not answer within the feedback timeout.
    pub misses: u32,
    /// What motor-io commanded last, and whether it was clamped.
    pub commanded: Drive,
    /// The rated clamp cut the last command.
    pub saturated: bool,
    /// Extra fault bits (EMCY, bus state, heartbeat), ORed into [`MotorLink::state`].
    pub extra_faults: MotorFaultBits,
}

impl Default for MotorLink {
    fn default() -> Self {
        Self {
            unwrap: CountUnwrap::new(),
            counts: 0,
            angle_rad: 0.0,
            velocity_rad_s: 0.0,
            current_a: 0.0,
            status: DriveStatus::EMPTY,
            answered_cycle: None,
            sample: None,
            last_answer_ns: None,
            fresh: false,
            misses: 0,
            commanded: Drive::Off,
            saturated: false,
            extra_faults: MotorFaultBits::empty(),
        }
    }
}

impl MotorLink {
    /// Take one answer to a command (`fb`, answering `cycle`, arrived at `now_ns`): a sample per
    /// command, [`MotorLink::on_sample`] with the cycle as the sample number.
    pub fn on_feedback(
        &mut self,
        units: &DriveUnits,
        fb: &hiprehab_bus::WireFeedback,
        cycle: u64,
        now_ns: u64,
        period_s: f64,
    ) -> bool {
        self.on_sample(units, fb, cycle, cycle, now_ns, period_s)
    }

    /// Take one sample (`fb`, sample number `sample` — one per period —, the drive having
    /// applied the command of `cycle`, arrived at `now_ns`). The velocity is the angle difference
    /// over the sample-number difference × period. A sample older than the last one taken
    /// (reordered) is ignored; returns whether it was taken.
    pub fn on_sample(
        &mut self,
        units: &DriveUnits,
        fb: &hiprehab_bus::WireFeedback,
        sample: u64,
        cycle: u64,
        now_ns: u64,
        period_s: f64,
    ) -> bool {
        if self.sample.is_some_and(|s| sample < s) {
            return false;
        }
        let counts = self.unwrap.unwrap(fb.encoder_counts);
        let angle = units.joint_rad(counts);
        if let Some(prev) = self.sample {
            let dc = sample.saturating_sub(prev);
            if dc > 0 {
                self.velocity_rad_s = (angle - self.angle_rad) / (dc as f64 * period_s);
            }
        }
        self.counts = counts;
        self.angle_rad = angle;
        self.current_a = units.current_a(fb.current_ma);
        self.status = fb.status;
        self.answered_cycle = Some(cycle);
        self.sample = Some(sample);
        self.last_answer_ns = Some(now_ns);
        self.fresh = true;
        self.misses = 0;
        true
    }

    /// `true` when the drive has not answered for longer than `timeout_ns` at `now_ns` (or
    /// never, `since_ns` being when motor-io started asking) *and* left at least `min_misses`
    /// commands in a row unanswered: a daemon that stalled (no commands, so no answers) does not
    /// make a drive look lost.
    pub fn is_lost(&self, now_ns: u64, since_ns: u64, timeout_ns: u64, min_misses: u32) -> bool {
        self.misses >= min_misses
            && now_ns.saturating_sub(self.last_answer_ns.unwrap_or(since_ns)) > timeout_ns
    }

    /// The shm motor state: angle, velocity, current of the last answer; status `ONLINE` (when
    /// `online`), `CALIBRATED` (the drives reference their encoder to joint angle 0 at
    /// power-up, as after homing), `ENABLED` from the drive, `VOLTAGE_MODE` / `BRAKE` from the
    /// command while enabled, `SATURATED` when motor-io clamped the command; faults from
    /// [`status_faults`] plus [`MotorLink::extra_faults`].
    pub fn state(&self, online: bool) -> MotorState {
        let mut status = motor_status::CALIBRATED;
        if online {
            status |= motor_status::ONLINE;
        }
        if self.status.contains(DriveStatus::ENABLED) {
            status |= motor_status::ENABLED;
            match self.commanded {
                Drive::Voltage(_) => status |= motor_status::VOLTAGE_MODE,
                Drive::Brake => status |= motor_status::BRAKE,
                Drive::Off => {}
            }
        }
        if self.saturated {
            status |= motor_status::SATURATED;
        }
        MotorState {
            angle_rad: self.angle_rad,
            velocity_rad_s: self.velocity_rad_s,
            current_a: self.current_a,
            status,
            fault: status_faults(self.status) | self.extra_faults,
        }
    }
}

/// Cumulative wrapping `u32` counter helpers for [`hiprehab_shm::BusCounters`].
pub fn add_wrapping(counter: &mut u32, n: u64) {
    *counter = counter.wrapping_add(n as u32);
}

#[cfg(test)]
mod tests {
    use super::*;
    use hiprehab_core::plant::PlantConfig;

    #[test]
    fn status_mapping() {
        assert!(status_faults(DriveStatus::ENABLED).is_empty());
        assert_eq!(status_faults(DriveStatus::FAULT), motor_fault::DRIVER);
        assert_eq!(
            status_faults(DriveStatus::FAULT | DriveStatus::OVER_CURRENT),
            motor_fault::OVERCURRENT
        );
        assert_eq!(
            status_faults(DriveStatus::FAULT | DriveStatus::COMMAND_TIMEOUT),
            motor_fault::COMMAND_TIMEOUT
        );
        assert_eq!(
            status_faults(
                DriveStatus::ENCODER_ERROR
                    | DriveStatus::OVER_VOLTAGE
                    | DriveStatus::OVER_TEMPERATURE
            ),
            motor_fault::ENCODER | motor_fault::OVERVOLTAGE | motor_fault::OVERTEMPERATURE
        );
    }

    #[test]
    fn feedback_to_state() {
        let u = DriveUnits::new(PlantConfig::default());
        let mut m = MotorLink::default();
        let fb = |c: i32, ma: i16| hiprehab_bus::WireFeedback {
            encoder_counts: c,
            current_ma: ma,
            status: DriveStatus::ENABLED,
        };
        assert!(m.on_feedback(&u, &fb(1000, 200), 10, 5, 1e-3));
        assert_eq!(m.velocity_rad_s, 0.0);
        assert!(m.on_feedback(&u, &fb(1800, -300), 12, 7, 1e-3));
        // 800 counts over 2 cycles of 1 ms.
        assert!((m.velocity_rad_s - u.joint_rad(800) / 2e-3).abs() < 1e-12);
        assert!((m.angle_rad - u.joint_rad(1800)).abs() < 1e-15);
        assert_eq!(m.current_a, -0.3);
        assert!(
            !m.on_feedback(&u, &fb(0, 0), 11, 8, 1e-3),
            "reordered answers are ignored"
        );
        m.commanded = Drive::Voltage(3.0);
        let s = m.state(true);
        assert_eq!(
            s.status,
            motor_status::ONLINE
                | motor_status::CALIBRATED
                | motor_status::ENABLED
                | motor_status::VOLTAGE_MODE
        );
        assert_eq!(s.fault, MotorFaultBits::empty());
        m.extra_faults = motor_fault::COMM_TIMEOUT;
        assert_eq!(m.state(false).fault, motor_fault::COMM_TIMEOUT);
        assert!(
            !m.is_lost(7 + 51, 0, 50, 3),
            "answered: not lost whatever the time"
        );
        m.misses = 3;
        assert!(m.is_lost(7 + 51, 0, 50, 3));
        assert!(!m.is_lost(7 + 50, 0, 50, 3));
        m.misses = 2;
        assert!(
            !m.is_lost(7 + 51, 0, 50, 3),
            "a stalled daemon sent only 2 commands"
        );
        let never = MotorLink {
            misses: 3,
            ..MotorLink::default()
        };
        assert!(never.is_lost(100, 0, 50, 3));
    }
}
