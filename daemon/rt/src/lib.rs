//! # hiprehab-rt: real-time process plumbing
//!
//! The one implementation of what every hiprehab process with a periodic or real-time loop
//! needs from the operating system (hiprehabd, hiprehab-motor-io, hiprehab-planner,
//! hiprehab-emulator):
//!
//! * [`clock`]: [`now_ns`] (`CLOCK_MONOTONIC`), [`sleep_until_ns`] (`clock_nanosleep` with
//!   `TIMER_ABSTIME`) and the absolute period [`Grid`]: no drift, no spinning, a late wake-up
//!   skips the missed slots (counted in [`Wake::missed`]) instead of running them in a burst;
//!   [`Grid::aligned`] puts the slots on a phase of the clock itself, so processes share it.
//! * [`poll`]: [`ppoll_ns`], the bounded wait on descriptors of every loop that waits for input
//!   with a deadline, and [`failed_without_input`] (a descriptor that would make it spin).
//! * [`kernel`]: [`kernel::probe_can_raw`], whether this kernel can open a raw CAN socket.
//! * [`setup`]: [`lock_memory`] (`mlockall`), [`pin_to_cpu`], [`set_fifo`] (`SCHED_FIFO`),
//!   [`prefault_stack`], each failing with an [`RtProblem`] that names the missing right, and
//!   [`setup_realtime`], all of them in order with the failures collected ([`RtSetup`]), and
//!   [`apply_realtime`], which adds the policy: a failure refuses or degrades with one warning.
//! * [`rt_alloc`]: [`RtAllocator`], the global allocator that serves a real-time thread from a
//!   static, pre-faulted TLSF pool (O(1), no system call) and every other thread from the system
//!   allocator, counting the system allocations of each thread.
//! * [`alloc_count`]: [`CountingAllocator`](alloc_count::CountingAllocator), the system
//!   allocator counting per thread, for the "never allocates in the cycle" tests.
//!
//! It depends on no other hiprehab crate (only `libc`, `thread-priority`, `core_affinity`,
//! `rlsf`), so the pure crates can use it in their tests without a dependency cycle. Linux only.

pub mod alloc_count;
pub mod clock;
pub mod kernel;
pub mod poll;
pub mod rt_alloc;
pub mod setup;

pub use clock::{next_aligned_ns, now_ns, sleep_until_ns, Grid, Wake};
pub use poll::{failed_without_input, poll_in, ppoll_ns};
pub use rt_alloc::{RtAllocStats, RtAllocator};
pub use setup::{
    apply_realtime, lock_memory, pin_to_cpu, prefault_stack, set_fifo, setup_realtime, RtProblem,
    RtSetup,
};
