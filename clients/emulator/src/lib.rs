//! # hiprehab-emulator
//!
//! A separate process that plays the motor drives on the far side of a bus, so that
//! `hiprehab-motor-io --backend serial|can` runs against something that behaves like the robot:
//!
//! ```text
//! hiprehab-emulator --config config/hiprehab.toml --pty [--pty-link FILE]   # serial, pty pair
//! hiprehab-emulator --serial /dev/ttyUSB1 [--baud 2000000]                  # serial, a port
//! hiprehab-emulator --can vcan0 [--can vcan1]                               # CAN, one bus per leg
//!     [--gravity [--leg-mass-kg 11.3] [--leg-com-m 0.37] [--leg-support 0.9]]
//!     [--drop-rate P] [--corrupt-rate P] [--delay-us N] [--stuck-encoder MOTOR[:AFTER_S]]
//!     [--silent-after S] [--overcurrent-after S] [--end-stop MOTOR:ANGLE_DEG] [--seed N] [--duration-s S]
//!     [--priority P] [--cpu N]
//! ```
//!
//! * [`rig`]: the motors: the core's [`hiprehab_core::plant::MotorPlant`] (3 per configured leg,
//!   gearbox, encoder quantisation), stepped by real time, the drive's output stage and guarding,
//!   the injected motor faults and end stop, and each winding's temperature
//!   (`OVER_TEMPERATURE` above its insulation limit, docs/THERMAL.md).
//! * [`gravity`]: the human leg's weight, mapped through the mechanism Jacobian onto the motors
//!   (`τ_θ = J⁻ᵀ τ_q`, documented there with the anthropometric numbers).
//! * [`serial_mcu`]: the MCU of the serial link (COBS + CRC-16, one command frame, one feedback
//!   frame, docs/PROTOCOL.md §3).
//! * [`can_drives`]: the CANopen drives of one bus (NMT, heartbeat, RPDO1 → TPDO1/TPDO2, EMCY,
//!   guarding, docs/PROTOCOL.md §2).
//! * [`inject`]: link faults (drop, corrupt, delay, silence), [`rng`]: their seeded PRNG.
//! * [`run`]: the process (pty / serial port / CAN sockets, the 1 kHz loop, signals, summary).
//!
//! The emulator answers each command immediately after stepping the plant to the command's
//! arrival (so the answer shows the state the drive sampled when the command arrived), and keeps
//! stepping at ≥ 1 kHz while no commands arrive (0 V once the drive-side command timeout of
//! 5 ms has tripped). It prints a one-line start-up message (with the pty path) and a summary at
//! exit (SIGINT/SIGTERM or `--duration-s`).

#![warn(missing_docs)]

pub mod can_drives;
pub mod cia402;
pub mod cli;
/// The leg's gravity model lives in the core (the daemon's feed-forward uses it too).
pub use hiprehab_core::gravity;
pub mod inject;
pub mod rig;
pub mod rng;
pub mod run;
pub mod serial_mcu;
