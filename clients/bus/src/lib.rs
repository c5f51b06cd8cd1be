//! Wire codecs for the hiprehab motor buses.
//!
//! The 1 kHz daemon talks to the motor drives through the `motor-io` process,
//! which owns the actual sockets and serial ports. This crate is the pure part
//! of that link: it turns typed messages into bytes and back, and nothing else.
//!
//! * [`can`]: classic CAN 2.0A frames following CANopen (CiA 301) conventions —
//!   RPDO1 command, TPDO1/TPDO2 feedback, heartbeat, EMCY and NMT.
//! * [`serial`]: the MCU serial link — COBS framed, CRC-16/CCITT-FALSE
//!   protected, one command frame for all motors per cycle and one feedback
//!   frame back, plus a streaming [`serial::SerialDecoder`].
//! * [`canopen`]: the CiA 301 application layer a standard drive needs — COB-ID
//!   classification, SDO client and server (expedited and segmented, abort codes), PDO
//!   mapping entries, EMCY classes.
//! * [`cia402`]: the CiA 402 drive profile — statusword/controlword, the power state
//!   machine, the leg's cyclic PDOs, the volts → target-torque conversion.
//! * [`seq`]: [`seq::SequenceTracker`], which classifies received sequence
//!   numbers (in order, repeated, gap, out of order) on either side of a link.
//! * [`budget`]: bus-load budgets for both links, with errors that say why a
//!   configuration does not fit.
//! * [`crc`]: the CRC-16 used by the serial link.
//! * [`units`]: wire integers (mV, mA, wrapping counts) ↔ SI values.
//!
//! Properties the whole crate keeps:
//!
//! * `no_std` without `alloc`: no I/O and no heap allocation is possible.
//!   Encoders write into caller-provided buffers, decoders use fixed internal
//!   buffers.
//! * No input makes it panic. Decoders reject bad input with typed errors and
//!   count every rejection by kind.
//! * Units are part of field names (`_mv`, `_ma`, `_counts`, `_s`, `_bps`).
//!
//! The byte layouts, timing and worked budget numbers are specified in
//! `docs/PROTOCOL.md` at the root of the repository.
#![cfg_attr(not(test), no_std)]
#![forbid(unsafe_code)]
#![deny(missing_docs)]
#![cfg_attr(
    not(test),
    deny(
        clippy::panic,
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::indexing_slicing
    )
)]

pub mod budget;
pub mod can;
pub mod canopen;
pub mod cia402;
pub mod crc;
mod fmt_util;
mod motor;
pub mod seq;
pub mod serial;
pub mod units;
mod wire;

pub use motor::{DriveMode, DriveStatus, WireCommand, WireFeedback};
