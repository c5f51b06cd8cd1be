//! # hiprehab-motor-io
//!
//! The process between the 1 kHz daemon `hiprehabd` and the motors. It subscribes to
//! [`hiprehab_shm::MotorCommand`] samples, drives the motors through one [`MotorBackend`] and
//! publishes one [`hiprehab_shm::MotorFeedback`] per command, then notifies the feedback event.
//! It is woken by the command event the daemon notifies after each command; it never spins (a
//! spinning `SCHED_FIFO` thread would be throttled by the kernel's RT throttling).
//!
//! ```text
//! hiprehab-motor-io --config config/hiprehab.toml --backend sim [--cpu N] [--priority P]
//!                   [--rt require|degrade] [--command-timeout-ms 20]
//! hiprehab-motor-io --backend serial [--serial-device /dev/ttyUSB0] [--baud 2000000] ...
//! hiprehab-motor-io --backend can [--iface vcan0] ...      # one leg; two legs: motor_io.can_ifaces
//! hiprehab-motor-io --backend can_cia402 [--iface vcan0] [--sdo-timeout-ms 100] ...
//! ```
//!
//! * [`backend`]: the [`MotorBackend`] trait (ros2_control style: `write` the command, `read`
//!   the feedback), implemented by the three backends below.
//! * [`sim`]: the `sim` backend: the core's [`hiprehab_core::plant::MotorPlant`], three per configured
//!   leg, in-process, paced by real time (timing and drive model documented there).
//! * [`serial`]: the `serial` backend: the MCU link of docs/PROTOCOL.md §3 (COBS, CRC-16, one
//!   frame per cycle each way), bounded `ppoll` for the answer, byte budget checked at start.
//! * [`can`]: the `can` backend: SocketCAN, one bus per leg, CANopen-style (§2), NMT start-up,
//!   heartbeat and EMCY supervision, bus-off / error-passive, ENOBUFS; budget checked at start.
//! * [`can_cia402`]: the `can_cia402` backend: CiA 402 servo drives over the same port
//!   (docs/PROTOCOL.md §9.8).
//! * [`eds`]: a drive's EDS/DCF file (CiA 306) and the check, before the first frame, of every
//!   object `can_cia402` writes, reads and maps against it (`motor_io.eds_files`, §9.10).
//! * [`link`]: what the bus backends share: feedback → shm state, status → fault bits, and why
//!   a bus backend gates what is published ([`MotorBackend::publishable`]: only new answers, with
//!   the cycle they answer).
//! * [`units`]: the one place where the bus backends convert counts ↔ rad, mA ↔ A, mV ↔ V.
//! * [`command`]: [`ValidatedCommand`], the only form of a command a backend ever sees.
//! * [`engine`]: [`MotorIo`], the loop logic without I/O: validation, watchdog, feedback.
//! * [`app`]: the process: config, iceoryx2 ports, the event loop, clean shutdown.
//! * [`cli`]: the command line; `--rt require|degrade` takes the core's
//!   [`RtPolicy`](hiprehab_core::config::RtPolicy), as `daemon.rt_policy` and hiprehabd's `--rt` do.
//!
//! The real-time plumbing is the shared `hiprehab-rt` crate: `mlockall`, pinning and
//! `SCHED_FIFO` with messages that name a missing right, `--rt` applied by
//! `hiprehab_rt::apply_realtime`, and the binary's global allocator `hiprehab_rt::RtAllocator`,
//! which serves the loop thread from a static TLSF pool.
//!
//! ## Invariants
//!
//! * **Never moves on stale or invalid commands.** A command is applied only if it passes
//!   [`hiprehab_shm::MotorCommand::validate`] for the configured legs (leg mask, motor count,
//!   enable flag, timestamp, modes, finite voltages) and is younger than the command timeout. An
//!   invalid or stale command is answered with zero output for that cycle, counted, and visible
//!   to the daemon as `bus.rx_errors` of the feedback (the backend's own receive errors plus
//!   motor-io's rejected commands). Protocol-version mismatches cannot connect at all (the
//!   version is part of every message's type name). If no *valid* command arrives for the
//!   command timeout (default 20 ms) the watchdog sets every motor to zero output and reports
//!   [`hiprehab_shm::motor_fault::COMMAND_TIMEOUT`] on every present motor in a feedback
//!   published every 10 ms, until a valid command arrives. The watchdog is armed from start-up,
//!   so a daemon started later still sees the positions. `enable == 0` and
//!   [`hiprehab_shm::MotorMode::Disabled`] are zero output; voltages are clamped to the rated
//!   voltage and reported as `SATURATED`.
//! * **Never blocks on a dead peer.** Every port comes from the shm-types QoS helpers (the same
//!   QoS as every process): the feedback publisher discards instead of waiting, the services
//!   overwrite the oldest sample, there is no history. The only blocking call is the wait on
//!   the command event, bounded by the watchdog's next deadline. Stale resources of crashed
//!   processes are removed at start-up ([`hiprehab_shm::cleanup_dead_nodes`]).
//! * **Never allocates in the loop** (motor-io's own code). [`MotorIo`], [`ValidatedCommand`],
//!   the backends and their errors are plain fixed-size data; feedback is assembled in a
//!   preallocated buffer and copied into the shared-memory sample (proven with a counting
//!   allocator in `tests/no_alloc.rs` and `tests/bus_no_alloc.rs`). Receiving, `ppoll` and the
//!   event drain allocate nothing. iceoryx2 0.10 itself allocates one small bookkeeping object
//!   per *published* sample (the `Arc` of a loaned sample's shared state, in
//!   `Publisher::loan_uninit`); the binary's global allocator, `hiprehab_rt::RtAllocator` (the
//!   daemon's), serves those from a static, pre-faulted TLSF pool while the loop runs (O(1), no
//!   system call), so the loop thread makes **no system allocation** in steady state. The exit
//!   summary reports the loop thread's system allocations (must be 0) and its pool allocations;
//!   the process tests check both.
//! * **Stops cleanly.** On SIGINT/SIGTERM: zero output, a last feedback, then every port and the
//!   node are dropped so no iceoryx2 resources remain.
//!
//! ## Feedback
//!
//! `cycle` echoes the command answered (0 at start-up and before the first command; while the
//! watchdog is active, the last command seen), so the daemon measures the true round trip;
//! `sequence` counts feedback samples from 1; `timestamp_ns` is `CLOCK_MONOTONIC` at publish;
//! `backend_id`, `leg_mask` and `motor_count` come from the backend and the config.

#![warn(missing_docs)]

pub mod app;
pub mod backend;
pub mod can;
pub mod can_cia402;
pub mod cli;
pub mod command;
pub mod edge;
pub mod eds;
pub mod engine;
pub mod estop_input;
pub mod link;
pub mod serial;
pub mod sim;
pub mod source;
pub mod units;

pub use backend::{BackendError, MotorBackend};
pub use can::CanBackend;
pub use can_cia402::Cia402Backend;
pub use command::{CommandError, Drive, ValidatedCommand};
pub use edge::EdgeLimits;
pub use engine::{
    EngineConfig, MotorIo, Stats, DEFAULT_COMMAND_TIMEOUT_NS, DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS,
};
pub use serial::SerialBackend;
pub use sim::SimBackend;

use hiprehab_shm::{LEG_LEFT, LEG_MASK_LEFT, LEG_MASK_RIGHT};

/// `"right"`, `"left"` or `"right+left"`.
pub fn legs_text(leg_mask: u8) -> &'static str {
    match leg_mask {
        LEG_MASK_RIGHT => "right",
        LEG_MASK_LEFT => "left",
        m if m == LEG_MASK_RIGHT | LEG_MASK_LEFT => "right+left",
        _ => "none",
    }
}

// `LEG_LEFT` is the slot base of the left leg (slots 3..6); keep the mapping in one place.
const _: () = assert!(hiprehab_shm::motor_slot(LEG_LEFT, 0) == 3);
