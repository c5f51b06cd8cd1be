//! hiprehabd: the 1 kHz real-time control daemon.
//!
//! - [`cycle`]: one control cycle over plain data (read → update → write → post). Pure.
//! - [`setpoint`]: validation and rate/acceleration shaping of external setpoints. Pure.
//! - [`supervisor`]: the Disabled/Enabled/Fault/EStop state machine with latched faults. Pure.
//! - [`rt`]: mlockall, SCHED_FIFO, pinning, the absolute `clock_nanosleep` grid.
//! - [`rt_alloc`]: the O(1) TLSF allocator serving the real-time thread.
//! - [`timing`]: HDR histograms, fed through a wait-free ring.
//! - [`daemon`]: the process: real-time thread, service thread, shutdown.

pub mod cycle;
pub mod daemon;
pub mod rt;
pub mod rt_alloc;
pub mod setpoint;
pub mod supervisor;
pub mod timing;
