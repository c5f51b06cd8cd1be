//! The zero-copy message types. Field tables with offsets: `docs/SHM.md`.

use iceoryx2::prelude::ZeroCopySend;

use crate::codes::{ControlCommand, FaultBits, MotorFaultBits, MotorMode, State};
use crate::{
    active_motor_slots, motor_count_for_mask, DEFAULT_LEG_MASK, MAX_LEGS, MAX_MOTORS,
    PROTOCOL_VERSION,
};

/// Length of [`ControlResponse::message`] in bytes (UTF-8, NUL-padded).
pub const MESSAGE_LEN: usize = 128;

macro_rules! zeroed_ctor {
    ($ty:ty) => {
        impl $ty {
            /// All fields zero (every field is an integer, a float or an array of them, so the
            /// all-zero bit pattern is a valid value).
            pub const fn zeroed() -> Self {
                // SAFETY: the type is `repr(C)` and consists only of integers, floats and
                // arrays/structs of them, for which all-zero bytes are a valid value.
                unsafe { core::mem::zeroed() }
            }
        }
    };
}

// ---------------------------------------------------------------------------------------------
// PoseSetpoint
// ---------------------------------------------------------------------------------------------

/// Pose reference of one leg: the hip orientation `[α, β, γ]` and its rates.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::LegPose")]
pub struct LegPose {
    /// `[α, β, γ]`, rad (indices [`crate::ALPHA`], [`crate::BETA`], [`crate::GAMMA`]).
    pub angle_rad: [f64; 3],
    /// `[α̇, β̇, γ̇]`, rad/s (feed-forward; 0 if unknown).
    pub rate_rad_s: [f64; 3],
}
zeroed_ctor!(LegPose);
assert_no_padding!(LegPose, angle_rad, rate_rad_s);

impl Default for LegPose {
    fn default() -> Self {
        Self::zeroed()
    }
}

/// Pose setpoint, planner/CLI → daemon on [`crate::SERVICE_POSE_SETPOINT`].
///
/// Carries one pose per leg; `leg_mask` says which entries of `legs` are valid (bit `1 << leg`).
/// The daemon ignores the entries of legs whose bit is clear (it keeps their previous
/// reference), so a one-leg planner sets one bit and both legs can be updated atomically in
/// one sample. Range-of-motion limits are the daemon's (configuration), not checked here.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::PoseSetpoint")]
pub struct PoseSetpoint {
    /// Producer's sequence number, +1 per sample (lets the daemon detect gaps and repeats).
    pub sequence: u64,
    /// When the setpoint was produced, `CLOCK_MONOTONIC` ns. Must be non-zero.
    pub timestamp_ns: u64,
    /// Valid legs: [`crate::LEG_MASK_RIGHT`] | [`crate::LEG_MASK_LEFT`].
    pub leg_mask: u8,
    /// Zero.
    pub _reserved0: [u8; 7],
    /// Pose per leg, index [`crate::LEG_RIGHT`] / [`crate::LEG_LEFT`].
    pub legs: [LegPose; MAX_LEGS],
}
zeroed_ctor!(PoseSetpoint);
assert_no_padding!(
    PoseSetpoint,
    sequence,
    timestamp_ns,
    leg_mask,
    _reserved0,
    legs
);

impl Default for PoseSetpoint {
    /// Zero pose for the default (right) leg, no timestamp.
    fn default() -> Self {
        Self {
            leg_mask: DEFAULT_LEG_MASK,
            ..Self::zeroed()
        }
    }
}

impl PoseSetpoint {
    /// An empty setpoint (no leg valid) with the given sequence number and timestamp; add legs
    /// with [`PoseSetpoint::with_leg`] / [`PoseSetpoint::set_leg`].
    pub const fn new(sequence: u64, timestamp_ns: u64) -> Self {
        let mut s = Self::zeroed();
        s.sequence = sequence;
        s.timestamp_ns = timestamp_ns;
        s
    }

    /// Sets the pose of `leg` and marks it valid. Panics if `leg >= MAX_LEGS`.
    pub fn set_leg(&mut self, leg: u8, angle_rad: [f64; 3], rate_rad_s: [f64; 3]) {
        self.legs[leg as usize] = LegPose {
            angle_rad,
            rate_rad_s,
        };
        self.leg_mask |= 1 << leg;
    }

    /// Builder form of [`PoseSetpoint::set_leg`].
    pub fn with_leg(mut self, leg: u8, angle_rad: [f64; 3], rate_rad_s: [f64; 3]) -> Self {
        self.set_leg(leg, angle_rad, rate_rad_s);
        self
    }

    /// The pose of `leg` if its bit is set in `leg_mask`.
    pub fn leg(&self, leg: u8) -> Option<&LegPose> {
        if (leg as usize) < MAX_LEGS && self.leg_mask & (1 << leg) != 0 {
            Some(&self.legs[leg as usize])
        } else {
            None
        }
    }
}

// ---------------------------------------------------------------------------------------------
// MotorCommand
// ---------------------------------------------------------------------------------------------

/// Drive command of one motor slot.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::MotorDrive")]
pub struct MotorDrive {
    /// Armature voltage to apply in [`MotorMode::Voltage`], V (signed; motor-io clamps to its
    /// own limit and reports [`crate::motor_status::SATURATED`]).
    pub voltage_v: f64,
    /// [`MotorMode`] as `u8`: 0 disabled/zero, 1 voltage, 2 brake.
    pub mode: u8,
    /// Zero.
    pub _reserved0: [u8; 7],
}
zeroed_ctor!(MotorDrive);
assert_no_padding!(MotorDrive, voltage_v, mode, _reserved0);

impl Default for MotorDrive {
    fn default() -> Self {
        Self::zeroed()
    }
}

impl MotorDrive {
    /// A voltage command.
    pub const fn voltage(voltage_v: f64) -> Self {
        Self {
            voltage_v,
            mode: MotorMode::Voltage as u8,
            _reserved0: [0; 7],
        }
    }

    /// Brake.
    pub const fn brake() -> Self {
        Self {
            voltage_v: 0.0,
            mode: MotorMode::Brake as u8,
            _reserved0: [0; 7],
        }
    }

    /// Decoded mode, `None` for an undefined code.
    pub const fn mode(&self) -> Option<MotorMode> {
        MotorMode::from_u8(self.mode)
    }
}

/// Motor command, daemon → motor-io on [`crate::SERVICE_MOTOR_COMMAND`], one per control cycle.
///
/// motor-io applies it only if `enable == 1`; with `enable == 0` every motor is disabled
/// (zero output) whatever its `mode`. Slots of legs not in `leg_mask` are ignored.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::MotorCommand")]
pub struct MotorCommand {
    /// Control cycle number of the daemon (starts at 1, +1 per executed cycle; a period skipped
    /// after a late wake-up gets no number and is counted in `Counters::deadline_misses`).
    /// Echoed in [`MotorFeedback::cycle`].
    pub cycle: u64,
    /// When the command was published, `CLOCK_MONOTONIC` ns.
    pub timestamp_ns: u64,
    /// Legs present ([`crate::LEG_MASK_RIGHT`] | [`crate::LEG_MASK_LEFT`]).
    pub leg_mask: u8,
    /// Motors present, `3 × legs` ([`crate::motor_count_for_mask`]).
    pub motor_count: u8,
    /// Master enable: 1 apply `motors`, 0 all outputs off.
    pub enable: u8,
    /// Zero.
    pub _reserved0: [u8; 5],
    /// Per motor slot (`leg * 3 + joint`).
    pub motors: [MotorDrive; MAX_MOTORS],
}
zeroed_ctor!(MotorCommand);
assert_no_padding!(
    MotorCommand,
    cycle,
    timestamp_ns,
    leg_mask,
    motor_count,
    enable,
    _reserved0,
    motors
);

impl Default for MotorCommand {
    /// Disabled command for the default (right) leg.
    fn default() -> Self {
        Self::disabled(0, 0, DEFAULT_LEG_MASK)
    }
}

impl MotorCommand {
    /// Everything off (`enable = 0`, every motor [`MotorMode::Disabled`], 0 V) for `leg_mask`.
    pub const fn disabled(cycle: u64, timestamp_ns: u64, leg_mask: u8) -> Self {
        let mut c = Self::zeroed();
        c.cycle = cycle;
        c.timestamp_ns = timestamp_ns;
        c.leg_mask = leg_mask;
        c.motor_count = motor_count_for_mask(leg_mask);
        c
    }

    /// Enabled command braking every present motor (fault/e-stop reaction).
    pub fn braking(cycle: u64, timestamp_ns: u64, leg_mask: u8) -> Self {
        let mut c = Self::disabled(cycle, timestamp_ns, leg_mask);
        c.enable = 1;
        for slot in active_motor_slots(leg_mask) {
            c.motors[slot] = MotorDrive::brake();
        }
        c
    }

    /// `true` when `enable == 1`.
    pub const fn is_enabled(&self) -> bool {
        self.enable == 1
    }
}

// ---------------------------------------------------------------------------------------------
// MotorFeedback
// ---------------------------------------------------------------------------------------------

/// Bus health counters of motor-io's backend, cumulative since motor-io started (wrapping).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::BusCounters")]
pub struct BusCounters {
    /// Receive errors (CAN: RX error frames / controller RX errors; serial: framing errors).
    pub rx_errors: u32,
    /// Transmit errors (failed or aborted sends).
    pub tx_errors: u32,
    /// Frames with a bad checksum/CRC.
    pub crc_errors: u32,
    /// Frames lost (RX queue overflow, timeouts without answer).
    pub dropped_frames: u32,
    /// Times the bus went bus-off (CAN; cumulative, never decreases). Serial: 0 (hang-ups and
    /// reopens are in motor-io's summary; the motors report `CommTimeout` meanwhile). The
    /// daemon latches `BusFault` when it changes.
    pub bus_off_count: u32,
    /// Zero.
    pub _reserved0: u32,
}
assert_no_padding!(
    BusCounters,
    rx_errors,
    tx_errors,
    crc_errors,
    dropped_frames,
    bus_off_count,
    _reserved0
);

impl BusCounters {
    /// All counters zero.
    pub const fn zeroed() -> Self {
        Self {
            rx_errors: 0,
            tx_errors: 0,
            crc_errors: 0,
            dropped_frames: 0,
            bus_off_count: 0,
            _reserved0: 0,
        }
    }

    /// Sum of all error counters.
    pub const fn total(&self) -> u64 {
        self.rx_errors as u64
            + self.tx_errors as u64
            + self.crc_errors as u64
            + self.dropped_frames as u64
            + self.bus_off_count as u64
    }
}

/// Measured state of one motor slot (joint side, after the gearbox).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::MotorState")]
pub struct MotorState {
    /// Joint angle, rad (joint side, zero at the calibrated home).
    pub angle_rad: f64,
    /// Joint velocity, rad/s.
    pub velocity_rad_s: f64,
    /// Armature current, A (signed).
    pub current_a: f64,
    /// [`crate::motor_status`] bits.
    pub status: u32,
    /// [`crate::motor_fault`] bits (empty = healthy).
    pub fault: MotorFaultBits,
}
zeroed_ctor!(MotorState);
assert_no_padding!(
    MotorState,
    angle_rad,
    velocity_rad_s,
    current_a,
    status,
    fault
);

impl Default for MotorState {
    fn default() -> Self {
        Self::zeroed()
    }
}

/// Motor feedback, motor-io → daemon on [`crate::SERVICE_MOTOR_FEEDBACK`], one per command
/// (and periodically while no command arrives).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::MotorFeedback")]
pub struct MotorFeedback {
    /// [`MotorCommand::cycle`] of the latest command applied before sampling (0 = none yet).
    /// The daemon measures round trip and staleness with it.
    pub cycle: u64,
    /// motor-io's own sequence number, +1 per feedback sample, starting at 1.
    pub sequence: u64,
    /// When the motor values were sampled, `CLOCK_MONOTONIC` ns. Must be non-zero.
    pub timestamp_ns: u64,
    /// [`crate::backend`] id of the producing backend.
    pub backend_id: u32,
    /// Legs present ([`crate::LEG_MASK_RIGHT`] | [`crate::LEG_MASK_LEFT`]).
    pub leg_mask: u8,
    /// Motors present, `3 × legs`.
    pub motor_count: u8,
    /// Zero.
    pub _reserved0: [u8; 2],
    /// Supply (bus) voltage, V (0 if the backend cannot measure it).
    pub supply_voltage_v: f64,
    /// Bus health counters.
    pub bus: BusCounters,
    /// Per motor slot (`leg * 3 + joint`).
    pub motors: [MotorState; MAX_MOTORS],
}
zeroed_ctor!(MotorFeedback);
assert_no_padding!(
    MotorFeedback,
    cycle,
    sequence,
    timestamp_ns,
    backend_id,
    leg_mask,
    motor_count,
    _reserved0,
    supply_voltage_v,
    bus,
    motors
);

impl Default for MotorFeedback {
    /// Empty feedback for the default (right) leg.
    fn default() -> Self {
        Self::for_legs(DEFAULT_LEG_MASK)
    }
}

impl MotorFeedback {
    /// Zeroed feedback with `leg_mask` and the matching `motor_count`.
    pub const fn for_legs(leg_mask: u8) -> Self {
        let mut f = Self::zeroed();
        f.leg_mask = leg_mask;
        f.motor_count = motor_count_for_mask(leg_mask);
        f
    }

    /// OR of the fault bits of the present motors.
    pub fn any_motor_fault(&self) -> MotorFaultBits {
        active_motor_slots(self.leg_mask)
            .fold(MotorFaultBits::empty(), |acc, s| acc | self.motors[s].fault)
    }
}

// ---------------------------------------------------------------------------------------------
// Telemetry
// ---------------------------------------------------------------------------------------------

/// Monotonic event counters of the daemon since start (or the last `ResetStats`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::Counters")]
pub struct Counters {
    /// Control cycles run.
    pub cycles: u64,
    /// Periods skipped because the wake-up came one period or more late (never caught up).
    pub deadline_misses: u64,
    /// Cycles whose work ran past the next period's scheduled wake-up.
    pub overruns: u64,
    /// Setpoints rejected by validation (NaN/inf, leg mask, range of motion, stale).
    pub rejected_setpoints: u64,
    /// Feedback samples rejected: failing validation (legs, non-finite values) or not newer than
    /// the last accepted one (a repeat or a replay; a restarted motor-io starts a new sequence).
    pub stale_feedback: u64,
    /// Setpoints accepted.
    pub accepted_setpoints: u64,
    /// Feedback samples accepted: valid and newer than the last accepted one (received = this +
    /// `stale_feedback`).
    pub feedback_received: u64,
    /// Transitions into `Fault` or `EStop`.
    pub fault_events: u64,
}
assert_no_padding!(
    Counters,
    cycles,
    deadline_misses,
    overruns,
    rejected_setpoints,
    stale_feedback,
    accepted_setpoints,
    feedback_received,
    fault_events
);

impl Counters {
    /// All counters zero.
    pub const fn zeroed() -> Self {
        Self {
            cycles: 0,
            deadline_misses: 0,
            overruns: 0,
            rejected_setpoints: 0,
            stale_feedback: 0,
            accepted_setpoints: 0,
            feedback_received: 0,
            fault_events: 0,
        }
    }
}

/// Per-leg kinematics of one cycle.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::LegTelemetry")]
pub struct LegTelemetry {
    /// Pose reference in use `[α, β, γ]`, rad.
    pub pose_ref_rad: [f64; 3],
    /// Pose reference rate `[α̇, β̇, γ̇]`, rad/s.
    pub pose_ref_rate_rad_s: [f64; 3],
    /// Pose from the forward kinematics of the measured motor angles `[α, β, γ]`, rad.
    pub pose_fk_rad: [f64; 3],
    /// Condition number of the Jacobian at the FK pose (1 = isotropic, large = near singular).
    pub jacobian_condition: f64,
    /// Iterations the FK solver needed this cycle.
    pub fk_iterations: u32,
    /// Zero.
    pub _reserved0: u32,
}
zeroed_ctor!(LegTelemetry);
assert_no_padding!(
    LegTelemetry,
    pose_ref_rad,
    pose_ref_rate_rad_s,
    pose_fk_rad,
    jacobian_condition,
    fk_iterations,
    _reserved0
);

impl Default for LegTelemetry {
    fn default() -> Self {
        Self::zeroed()
    }
}

/// Per-motor controller state of one cycle.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::MotorTelemetry")]
pub struct MotorTelemetry {
    /// Reference motor angle θ_ref (from IK), rad.
    pub ref_rad: f64,
    /// Reference motor velocity, rad/s.
    pub ref_vel_rad_s: f64,
    /// Measured motor angle θ_meas, rad.
    pub meas_rad: f64,
    /// Measured motor velocity, rad/s.
    pub meas_vel_rad_s: f64,
    /// Tracking error e = θ_ref − θ_meas, rad.
    pub e_rad: f64,
    /// Filtered error derivative ė, rad/s.
    pub edot_rad_s: f64,
    /// Effective proportional gain Kp, V/rad.
    pub kp_v_per_rad: f64,
    /// Effective derivative gain Kd, V/(rad/s).
    pub kd_v_per_rad_s: f64,
    /// Commanded voltage u after saturation, V.
    pub u_v: f64,
    /// Controller output before saturation, V.
    pub u_unsat_v: f64,
    /// Model feed-forward part of `u_unsat_v` (back-EMF, inertia, friction, gravity from the
    /// shaped reference), V; 0 when the feed-forward is off.
    pub u_ff_v: f64,
    /// Thermal (I²t) load of the motor winding: the daemon's I²t state over its trip level
    /// (0 = cold, 1 = trip). See docs/THERMAL.md.
    pub i2t_frac: f64,
    /// Current the daemon allows this motor now, A: the drive's peak limit while cool, derated
    /// towards the rated current as the I²t load rises.
    pub current_limit_a: f64,
    /// Measured current, A.
    pub current_a: f64,
    /// [`crate::motor_status`] bits from the feedback.
    pub status: u32,
    /// [`crate::motor_fault`] bits from the feedback.
    pub fault: MotorFaultBits,
}
zeroed_ctor!(MotorTelemetry);
assert_no_padding!(
    MotorTelemetry,
    ref_rad,
    ref_vel_rad_s,
    meas_rad,
    meas_vel_rad_s,
    e_rad,
    edot_rad_s,
    kp_v_per_rad,
    kd_v_per_rad_s,
    u_v,
    u_unsat_v,
    u_ff_v,
    i2t_frac,
    current_limit_a,
    current_a,
    status,
    fault
);

impl Default for MotorTelemetry {
    fn default() -> Self {
        Self::zeroed()
    }
}

/// Telemetry, daemon → logger/CLI on [`crate::SERVICE_TELEMETRY`], one sample per control
/// cycle: everything needed to replay and plot a run.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::Telemetry")]
pub struct Telemetry {
    /// Control cycle number (as in [`MotorCommand::cycle`]).
    pub cycle: u64,
    /// Actual wake-up time of the cycle, `CLOCK_MONOTONIC` ns.
    pub timestamp_ns: u64,
    /// [`PoseSetpoint::sequence`] of the setpoint in use (0 = none yet).
    pub setpoint_sequence: u64,
    /// [`PoseSetpoint::timestamp_ns`] of the setpoint in use (setpoint age =
    /// `timestamp_ns − setpoint_timestamp_ns`).
    pub setpoint_timestamp_ns: u64,
    /// [`MotorFeedback::cycle`] of the feedback used this cycle.
    pub feedback_cycle: u64,
    /// [`MotorFeedback::timestamp_ns`] of the feedback used this cycle.
    pub feedback_timestamp_ns: u64,
    /// Wake-up latency: actual minus scheduled wake-up time, ns.
    pub wake_latency_ns: u64,
    /// Compute time: wake-up to command published, ns.
    pub compute_ns: u64,
    /// Round trip: the cycle's command published → the first feedback showing it applied (its
    /// `cycle`) received, ns (0 if that feedback has not arrived yet in this cycle). With the
    /// drives sampled on motor-io's grid this includes the wait for the next sample slot.
    pub round_trip_ns: u64,
    /// Feedback age: this cycle's wake-up minus the time the drives sampled the feedback used
    /// ([`MotorFeedback::timestamp_ns`]), ns (0 before the first feedback).
    pub feedback_age_ns: u64,
    /// Supply voltage from the feedback, V.
    pub supply_voltage_v: f64,
    /// Latched system [`crate::fault`] bits.
    pub fault_bits: FaultBits,
    /// [`State`] as `u8`.
    pub state: u8,
    /// Legs present.
    pub leg_mask: u8,
    /// Motors present, `3 × legs`.
    pub motor_count: u8,
    /// Zero.
    pub _reserved0: u8,
    /// Active (not latched) [`crate::warning`] bits of this cycle.
    pub warning_bits: u32,
    /// Zero.
    pub _reserved1: u32,
    /// Event counters.
    pub counters: Counters,
    /// Bus counters from the latest feedback.
    pub bus: BusCounters,
    /// Per leg, index [`crate::LEG_RIGHT`] / [`crate::LEG_LEFT`].
    pub legs: [LegTelemetry; MAX_LEGS],
    /// Per motor slot (`leg * 3 + joint`).
    pub motors: [MotorTelemetry; MAX_MOTORS],
}
zeroed_ctor!(Telemetry);
assert_no_padding!(
    Telemetry,
    cycle,
    timestamp_ns,
    setpoint_sequence,
    setpoint_timestamp_ns,
    feedback_cycle,
    feedback_timestamp_ns,
    wake_latency_ns,
    compute_ns,
    round_trip_ns,
    feedback_age_ns,
    supply_voltage_v,
    fault_bits,
    state,
    leg_mask,
    motor_count,
    _reserved0,
    warning_bits,
    _reserved1,
    counters,
    bus,
    legs,
    motors
);

impl Default for Telemetry {
    /// Zeroed telemetry for the default (right) leg, state `Disabled`.
    fn default() -> Self {
        let mut t = Self::zeroed();
        t.leg_mask = DEFAULT_LEG_MASK;
        t.motor_count = motor_count_for_mask(DEFAULT_LEG_MASK);
        t
    }
}

impl Telemetry {
    /// Decoded state, `None` for an undefined code.
    pub const fn state(&self) -> Option<State> {
        State::from_u8(self.state)
    }

    /// Names of the set fault bits.
    pub fn fault_names(&self) -> impl Iterator<Item = &'static str> + Clone {
        crate::fault_names(self.fault_bits)
    }
}

// ---------------------------------------------------------------------------------------------
// Control request / response
// ---------------------------------------------------------------------------------------------

/// Operator request, CLI → daemon on [`crate::SERVICE_CONTROL`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::ControlRequest")]
pub struct ControlRequest {
    /// Chosen by the client, echoed in [`ControlResponse::request_id`].
    pub request_id: u64,
    /// The client's [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// [`ControlCommand`] as `u8`.
    pub command: u8,
    /// Zero.
    pub _reserved0: [u8; 3],
}
zeroed_ctor!(ControlRequest);
assert_no_padding!(
    ControlRequest,
    request_id,
    protocol_version,
    command,
    _reserved0
);

impl Default for ControlRequest {
    /// A `Status` request with id 0 and this crate's protocol version.
    fn default() -> Self {
        Self::new(0, ControlCommand::Status)
    }
}

impl ControlRequest {
    /// A request for `command` with this crate's [`PROTOCOL_VERSION`].
    pub const fn new(request_id: u64, command: ControlCommand) -> Self {
        Self {
            request_id,
            protocol_version: PROTOCOL_VERSION,
            command: command as u8,
            _reserved0: [0; 3],
        }
    }

    /// Decoded command, `None` for an undefined code.
    pub const fn command(&self) -> Option<ControlCommand> {
        ControlCommand::from_u8(self.command)
    }
}

/// Timing distribution of one measured quantity, ns (nearest-rank percentiles over the
/// samples since start or the last `ResetStats`; all zero when `count == 0`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::LatencyStats")]
pub struct LatencyStats {
    /// Number of samples.
    pub count: u64,
    /// Median, ns.
    pub p50_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// 99.99th percentile, ns.
    pub p9999_ns: u64,
    /// Maximum, ns.
    pub max_ns: u64,
}
assert_no_padding!(
    LatencyStats,
    count,
    p50_ns,
    p99_ns,
    p999_ns,
    p9999_ns,
    max_ns
);

impl LatencyStats {
    /// All zero.
    pub const fn zeroed() -> Self {
        Self {
            count: 0,
            p50_ns: 0,
            p99_ns: 0,
            p999_ns: 0,
            p9999_ns: 0,
            max_ns: 0,
        }
    }
}

/// Daemon answer, daemon → CLI on [`crate::SERVICE_CONTROL`], exactly one per request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("hiprehab::v1::ControlResponse")]
pub struct ControlResponse {
    /// [`ControlRequest::request_id`] of the request answered.
    pub request_id: u64,
    /// Time since the daemon started, ns.
    pub uptime_ns: u64,
    /// Current control cycle number.
    pub cycle: u64,
    /// The daemon's [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// [`crate::error_code`] (0 = none).
    pub error_code: u32,
    /// Latched system [`crate::fault`] bits (after the command was handled).
    pub fault_bits: FaultBits,
    /// 1 if the command was executed, 0 if refused (see `error_code` and `message`).
    pub accepted: u8,
    /// [`State`] as `u8`, after the command was handled.
    pub state: u8,
    /// [`ControlRequest::command`] echoed.
    pub command: u8,
    /// Legs configured in the daemon.
    pub leg_mask: u8,
    /// Event counters.
    pub counters: Counters,
    /// Wake-up latency distribution (only filled for `Stats`, else zero).
    pub wake_latency: LatencyStats,
    /// Compute time distribution (only filled for `Stats`, else zero).
    pub compute: LatencyStats,
    /// Round trip distribution (only filled for `Stats`, else zero).
    pub round_trip: LatencyStats,
    /// Human-readable text, UTF-8, NUL-padded (see [`ControlResponse::message`]).
    pub message: [u8; MESSAGE_LEN],
}
zeroed_ctor!(ControlResponse);
assert_no_padding!(
    ControlResponse,
    request_id,
    uptime_ns,
    cycle,
    protocol_version,
    error_code,
    fault_bits,
    accepted,
    state,
    command,
    leg_mask,
    counters,
    wake_latency,
    compute,
    round_trip,
    message
);

impl Default for ControlResponse {
    /// Zeroed response with this crate's protocol version.
    fn default() -> Self {
        let mut r = Self::zeroed();
        r.protocol_version = PROTOCOL_VERSION;
        r
    }
}

impl ControlResponse {
    /// A response to `request` (id and command echoed, this crate's protocol version, not yet
    /// accepted, empty message).
    pub fn answering(request: &ControlRequest) -> Self {
        Self {
            request_id: request.request_id,
            command: request.command,
            ..Self::default()
        }
    }

    /// `true` when `accepted == 1`.
    pub const fn is_accepted(&self) -> bool {
        self.accepted == 1
    }

    /// Decoded state, `None` for an undefined code.
    pub const fn state(&self) -> Option<State> {
        State::from_u8(self.state)
    }

    /// Decoded echoed command, `None` for an undefined code.
    pub const fn command(&self) -> Option<ControlCommand> {
        ControlCommand::from_u8(self.command)
    }

    /// Names of the set fault bits.
    pub fn fault_names(&self) -> impl Iterator<Item = &'static str> + Clone {
        crate::fault_names(self.fault_bits)
    }

    /// Sets `message` to `text`, truncated at a UTF-8 character boundary to at most
    /// `MESSAGE_LEN - 1` bytes so it always stays NUL-terminated; the rest is zeroed.
    /// Returns `true` if `text` fit whole.
    pub fn set_message(&mut self, text: &str) -> bool {
        self.message = [0; MESSAGE_LEN];
        let mut len = text.len().min(MESSAGE_LEN - 1);
        while !text.is_char_boundary(len) {
            len -= 1;
        }
        self.message[..len].copy_from_slice(&text.as_bytes()[..len]);
        len == text.len()
    }

    /// Builder form of [`ControlResponse::set_message`].
    pub fn with_message(mut self, text: &str) -> Self {
        self.set_message(text);
        self
    }

    /// The text up to the first NUL; if the bytes are not valid UTF-8 (a misbehaving peer),
    /// the longest valid prefix.
    pub fn message(&self) -> &str {
        let end = self
            .message
            .iter()
            .position(|b| *b == 0)
            .unwrap_or(MESSAGE_LEN);
        let bytes = &self.message[..end];
        match core::str::from_utf8(bytes) {
            Ok(s) => s,
            Err(e) => core::str::from_utf8(&bytes[..e.valid_up_to()]).unwrap_or(""),
        }
    }
}
