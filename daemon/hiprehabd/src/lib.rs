//! hiprehabd: the 1 kHz real-time control daemon.
//!
//! - [`cycle`]: one control cycle over plain data (read → update → write → post). Pure.
//! - [`setpoint`]: validation and rate/acceleration shaping of external setpoints. Pure.
//! - [`supervisor`]: the Disabled/Enabled/Fault/EStop state machine with latched faults. Pure.
//! - [`timing`]: HDR histograms, fed through a wait-free ring.
//! - [`daemon`]: the process: real-time thread, service thread, shutdown.
//!
//! The real-time plumbing (mlockall, SCHED_FIFO, pinning, the absolute `clock_nanosleep` grid,
//! the TLSF allocator serving the real-time thread) is the shared `hiprehab-rt` crate.

pub mod cycle;
pub mod daemon;
pub mod setpoint;
pub mod supervisor;
pub mod timing;
