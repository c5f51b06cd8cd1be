//! Counting system allocations per thread: the proof behind "never allocates in the cycle".
//!
//! [`CountingAllocator`] is the system allocator counting every allocation (`alloc`,
//! `alloc_zeroed`, `realloc`; not `dealloc`) of the calling thread. Counting is per thread, so
//! the test harness's own threads, allocating concurrently, are never counted. A test installs it
//! and compares [`thread_allocs`] before and after the code under test:
//!
//! ```no_run
//! use hiprehab_rt::alloc_count::{self, CountingAllocator};
//!
//! #[global_allocator]
//! static GLOBAL: CountingAllocator = CountingAllocator;
//!
//! assert!(alloc_count::is_active(), "the counting allocator must be the global allocator");
//! let before = alloc_count::thread_allocs();
//! // … the cycle under test …
//! assert_eq!(alloc_count::thread_allocs() - before, 0);
//! ```
//!
//! Code that should not be counted (a test double standing in for hardware, say) runs between
//! `let was = set_thread_counting(false)` and `set_thread_counting(was)`.
//!
//! [`crate::RtAllocator`] counts its system allocations with the same counter, so
//! [`thread_allocs`] is also the real-time thread's system-allocation count in a binary.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static COUNTING: Cell<bool> = const { Cell::new(true) };
}

/// Count one system allocation of the calling thread (unless counting is paused on it).
#[inline]
pub(crate) fn record() {
    // `try_with`: thread-locals may be gone during thread teardown.
    if COUNTING.try_with(Cell::get).unwrap_or(false) {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
    }
}

/// System allocations counted on the calling thread so far.
pub fn thread_allocs() -> u64 {
    ALLOCS.with(Cell::get)
}

/// Pause (`false`) or resume (`true`) counting on the calling thread; returns the previous
/// setting. Counting is on by default.
pub fn set_thread_counting(on: bool) -> bool {
    COUNTING.with(|c| c.replace(on))
}

/// `true` when an allocation on the calling thread is counted now: a counting allocator
/// ([`CountingAllocator`] or [`crate::RtAllocator`] outside real-time mode) is the global
/// allocator and counting is not paused. The self-check of every allocation test: without it, a
/// test whose allocator is not installed would pass with 0. Costs one allocation.
pub fn is_active() -> bool {
    let before = thread_allocs();
    drop(std::hint::black_box(Box::new(0u64)));
    thread_allocs() > before
}

/// The system allocator, counting the calling thread's allocations ([`thread_allocs`]).
#[derive(Debug, Default, Clone, Copy)]
pub struct CountingAllocator;

// SAFETY: forwards every call unchanged to `System`; the counter has no effect on memory.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        record();
        // SAFETY: same contract as ours.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        record();
        // SAFETY: same contract as ours.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as ours.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        record();
        // SAFETY: same contract as ours.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
