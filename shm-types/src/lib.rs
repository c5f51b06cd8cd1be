//! # hiprehab shared-memory protocol
//!
//! The one crate every hiprehab process links: the daemon `hiprehabd`, `motor-io`, the
//! planner, the logger, the operator CLI and the emulator. It holds
//!
//! * the zero-copy message types ([`PoseSetpoint`], [`MotorCommand`], [`MotorFeedback`],
//!   [`Telemetry`], [`ControlRequest`], [`ControlResponse`]),
//! * the codes inside them ([`State`], [`ControlCommand`], [`MotorMode`], the bit sets
//!   [`fault`], [`motor_status`], [`motor_fault`], [`backend`], [`error_code`]),
//! * the service names ([`SERVICE_POSE_SETPOINT`], …) and [`PROTOCOL_VERSION`],
//! * the complete quality of service of every service in one place, [`qos`], with helpers that
//!   open each service and create each port with exactly the same settings from every process,
//! * the iceoryx2 runtime helpers [`iceoryx2_config`], [`config_from_env`], [`create_node`],
//!   [`cleanup_dead_nodes`] and the common clock [`now_ns`],
//! * pure validation of incoming data ([`PoseSetpoint::validate`], [`MotorFeedback::validate`], …).
//!
//! The wire format is documented field by field in `docs/SHM.md`.
//!
//! ## Rules every message type follows
//!
//! * `#[repr(C)]`, `Copy`, fixed size, no pointers, no references, no `bool`, no Rust enums
//!   (a byte from another process that is not a valid enum discriminant would be undefined
//!   behaviour; codes are plain integers, decode them with e.g. [`State::from_u8`]).
//! * No implicit padding: every gap is an explicit `_reserved*` field that senders set to zero
//!   and receivers ignore. Checked at compile time (see `assert_no_padding!` in `layout.rs`)
//!   and by the layout tests, so a change that would break another process's binary layout
//!   fails to build.
//! * `zeroed()` is a `const` all-zero value; `Default` is the one-leg (right leg) configuration.
//! * An explicit iceoryx2 type name `hiprehab::v<PROTOCOL_VERSION>::<Type>` so that processes of
//!   different protocol versions refuse to connect (`IncompatibleTypes`) instead of
//!   misinterpreting each other's bytes.
//! * All `*_ns` timestamps are `CLOCK_MONOTONIC` nanoseconds of this host
//!   ([`now_ns`]); `0` means "not set".
//! * Units live in field names: `_rad`, `_rad_s`, `_v`, `_a`, `_ns`.
//!
//! ## Motor slots
//!
//! Every per-motor array has [`MAX_MOTORS`] = 6 slots with a fixed mapping
//! `slot = leg * 3 + joint` ([`motor_slot`]): slots 0..3 are the right leg, 3..6 the left leg,
//! `joint` is the index of θ in the kinematics (motor 1..3 of the mechanism). A message's
//! `leg_mask` ([`LEG_MASK_RIGHT`], [`LEG_MASK_LEFT`]) says which legs are present; only the
//! slots of present legs carry data ([`active_motor_slots`]), and `motor_count` must equal
//! `3 × legs present` ([`motor_count_for_mask`]). The default configuration is one (right) leg.

#![forbid(unsafe_op_in_unsafe_fn)]
#![warn(missing_docs)]

#[macro_use]
mod layout;

pub mod codes;
pub mod domain;
mod error;
pub mod estop;
mod messages;
pub mod peer;
pub mod qos;
mod runtime;
pub mod testing;
mod validate;

pub use codes::{
    backend, error_code, fault, fault_names, motor_fault, motor_status, warning, ControlCommand,
    FaultBits, MotorFaultBits, MotorMode, State,
};
pub use domain::{Domain, DomainError};
pub use error::ShmError;
pub use messages::*;
pub use runtime::{
    age_ns, cleanup_dead_nodes, config_from_env, create_node, iceoryx2_config, now_ns,
    CleanupReport, DEFAULT_PREFIX, ENV_PREFIX, ENV_ROOT, MAX_ROOT_AND_PREFIX_LEN,
};
pub use validate::ValidationError;

/// Re-export of the iceoryx2 crate this protocol is built on, so every process uses the same
/// version (`hiprehab_shm::iceoryx2::prelude::*`).
pub use iceoryx2;

/// Version of this shared-memory protocol. Bump it on every change of a message layout, a
/// code's meaning or a QoS value; it is part of every type name (`hiprehab::v1::…`), sent in
/// [`ControlRequest::protocol_version`] and answered in [`ControlResponse::protocol_version`].
pub const PROTOCOL_VERSION: u32 = 1;

/// Legs of one robot (right and left).
pub const MAX_LEGS: usize = 2;
/// Motors of one leg's parallel mechanism.
pub const MOTORS_PER_LEG: usize = 3;
/// Motor slots in every per-motor array (both legs).
pub const MAX_MOTORS: usize = MAX_LEGS * MOTORS_PER_LEG;
/// Leg index of the right leg (slots 0..3).
pub const LEG_RIGHT: u8 = 0;
/// Leg index of the left leg (slots 3..6).
pub const LEG_LEFT: u8 = 1;
/// `leg_mask` bit of the right leg.
pub const LEG_MASK_RIGHT: u8 = 1 << LEG_RIGHT;
/// `leg_mask` bit of the left leg.
pub const LEG_MASK_LEFT: u8 = 1 << LEG_LEFT;
/// `leg_mask` of a two-leg robot.
pub const LEG_MASK_BOTH: u8 = LEG_MASK_RIGHT | LEG_MASK_LEFT;
/// `leg_mask` of the default one-leg configuration.
pub const DEFAULT_LEG_MASK: u8 = LEG_MASK_RIGHT;
/// Index of α (rotation about the first axis, rad) in a pose array `[α, β, γ]`.
pub const ALPHA: usize = 0;
/// Index of β in a pose array `[α, β, γ]`.
pub const BETA: usize = 1;
/// Index of γ in a pose array `[α, β, γ]`.
pub const GAMMA: usize = 2;

/// Publish-subscribe: planner/CLI → daemon, [`PoseSetpoint`]. One publisher only.
pub const SERVICE_POSE_SETPOINT: &str = "hiprehab/pose_setpoint";
/// Publish-subscribe: daemon → motor-io, [`MotorCommand`]. One publisher only.
pub const SERVICE_MOTOR_COMMAND: &str = "hiprehab/motor_command";
/// Publish-subscribe: motor-io → daemon, [`MotorFeedback`]. One publisher only.
pub const SERVICE_MOTOR_FEEDBACK: &str = "hiprehab/motor_feedback";
/// Publish-subscribe: daemon → logger/CLI, [`Telemetry`], one sample per control cycle.
pub const SERVICE_TELEMETRY: &str = "hiprehab/telemetry";
/// Request-response: operator CLI → daemon, [`ControlRequest`] → [`ControlResponse`].
pub const SERVICE_CONTROL: &str = "hiprehab/control";
/// Event: the daemon notifies after publishing a [`MotorCommand`] (wakes motor-io).
pub const EVENT_MOTOR_COMMAND: &str = "hiprehab/motor_command_event";
/// Event: motor-io notifies after publishing a [`MotorFeedback`] (wakes the daemon).
pub const EVENT_MOTOR_FEEDBACK: &str = "hiprehab/motor_feedback_event";
/// Event: the daemon notifies after publishing a [`Telemetry`] (wakes loggers).
pub const EVENT_TELEMETRY: &str = "hiprehab/telemetry_event";

/// Every service name of the protocol, pub/sub and request-response first, then events.
pub const ALL_SERVICES: [&str; 8] = [
    SERVICE_POSE_SETPOINT,
    SERVICE_MOTOR_COMMAND,
    SERVICE_MOTOR_FEEDBACK,
    SERVICE_TELEMETRY,
    SERVICE_CONTROL,
    EVENT_MOTOR_COMMAND,
    EVENT_MOTOR_FEEDBACK,
    EVENT_TELEMETRY,
];

/// Motor slot of `joint` (0..3) of `leg` ([`LEG_RIGHT`] or [`LEG_LEFT`]): `leg * 3 + joint`.
#[inline]
pub const fn motor_slot(leg: u8, joint: usize) -> usize {
    leg as usize * MOTORS_PER_LEG + joint
}

/// `true` when `leg_mask` names at least one leg and no unknown bit.
#[inline]
pub const fn is_valid_leg_mask(leg_mask: u8) -> bool {
    leg_mask != 0 && leg_mask & !LEG_MASK_BOTH == 0
}

/// Number of motors of the legs in `leg_mask` (3 per leg; unknown bits are ignored).
#[inline]
pub const fn motor_count_for_mask(leg_mask: u8) -> u8 {
    (leg_mask & LEG_MASK_BOTH).count_ones() as u8 * MOTORS_PER_LEG as u8
}

/// Leg indices present in `leg_mask`, ascending.
pub fn active_legs(leg_mask: u8) -> impl Iterator<Item = u8> + Clone {
    (0..MAX_LEGS as u8).filter(move |leg| leg_mask & (1 << leg) != 0)
}

/// Motor slots of the legs present in `leg_mask`, ascending.
pub fn active_motor_slots(leg_mask: u8) -> impl Iterator<Item = usize> + Clone {
    (0..MAX_MOTORS).filter(move |slot| leg_mask & (1 << (slot / MOTORS_PER_LEG)) != 0)
}
