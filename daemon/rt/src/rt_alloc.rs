//! An O(1) allocator for the real-time thread.
//!
//! iceoryx2's `loan_uninit` (and a few other port operations) allocate a small bookkeeping object
//! per sample. On the real-time thread those allocations are served from a TLSF pool (the `rlsf`
//! crate: O(1) allocate and free, no system call, no page fault: the pool is static, and
//! `mlockall` plus pre-faulting keeps it resident). Every other thread uses the system allocator.
//!
//! Install it as the global allocator in the binary (`#[global_allocator] static A: RtAllocator`),
//! call [`RtAllocator::init`] at start-up (after `mlockall`) and [`RtAllocator::enter_rt`] on the
//! real-time thread before its loop. The counters prove the invariant "no system allocation on
//! the real-time thread in steady state": [`RtAllocator::thread_system_allocs`] counts the calling
//! thread's system-allocator allocations (the same per-thread counter as
//! [`crate::alloc_count`]), [`RtAllocator::serves_this_thread`] checks that the pool really serves
//! the thread (so a count of 0 is not the count of an allocator that is not installed).
//!
//! Exclusive access to the pool: only the real-time thread allocates from it; a free of pool
//! memory from another thread is possible in principle (a sample dropped elsewhere) and is
//! serialised by an uncontended atomic guard (a try-lock that, in the expected single-thread
//! case, never waits). Contention is counted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, UnsafeCell};
use std::mem::MaybeUninit;
use std::ptr::NonNull;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

type Pool = rlsf::Tlsf<'static, u32, u32, 24, 8>;

/// Pool size: far above the real-time thread's steady-state working set (a few KiB).
pub const POOL_BYTES: usize = 4 << 20;

#[repr(align(64))]
struct Arena(UnsafeCell<[MaybeUninit<u8>; POOL_BYTES]>);
unsafe impl Sync for Arena {}
static ARENA: Arena = Arena(UnsafeCell::new([MaybeUninit::uninit(); POOL_BYTES]));

struct PoolCell(UnsafeCell<Pool>);
unsafe impl Sync for PoolCell {}
static POOL: PoolCell = PoolCell(UnsafeCell::new(Pool::new()));
static POOL_READY: AtomicBool = AtomicBool::new(false);
static GUARD: AtomicBool = AtomicBool::new(false);

thread_local! {
    static IN_RT: Cell<bool> = const { Cell::new(false) };
}

/// Allocation statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RtAllocStats {
    /// Allocations served from the pool.
    pub pool_allocs: u64,
    /// Frees returned to the pool.
    pub pool_frees: u64,
    /// Pool exhausted: served by the system allocator instead (must stay 0).
    pub pool_fallbacks: u64,
    /// Guard contention events (must stay 0).
    pub contention: u64,
}

static POOL_ALLOCS: AtomicU64 = AtomicU64::new(0);
static POOL_FREES: AtomicU64 = AtomicU64::new(0);
static POOL_FALLBACKS: AtomicU64 = AtomicU64::new(0);
static CONTENTION: AtomicU64 = AtomicU64::new(0);

/// The global allocator: TLSF on the real-time thread, the system allocator elsewhere.
pub struct RtAllocator;

impl RtAllocator {
    /// Make the pool usable (call once at start-up, before [`RtAllocator::enter_rt`]).
    pub fn init() {
        if POOL_READY.swap(true, Ordering::SeqCst) {
            return;
        }
        lock();
        // SAFETY: the arena is static, handed to the pool exactly once (guarded by POOL_READY).
        unsafe {
            let block: &'static mut [MaybeUninit<u8>; POOL_BYTES] = &mut *ARENA.0.get();
            // Pre-fault every page so the first real-time allocations never page-fault.
            for i in (0..POOL_BYTES).step_by(4096) {
                block[i] = MaybeUninit::new(0);
            }
            (*POOL.0.get()).insert_free_block(&mut block[..]);
        }
        unlock();
    }

    /// Mark the current thread as the real-time thread: its allocations come from the pool.
    pub fn enter_rt() {
        Self::init();
        IN_RT.with(|c| c.set(true));
    }

    /// Leave real-time mode on this thread.
    pub fn leave_rt() {
        IN_RT.with(|c| c.set(false));
    }

    /// System-allocator allocations made by the calling thread so far (pool fallbacks included).
    pub fn thread_system_allocs() -> u64 {
        crate::alloc_count::thread_allocs()
    }

    /// `true` when an allocation made now on the calling thread comes from the pool: this is the
    /// global allocator, the pool is initialised and the thread is in real-time mode. Costs one
    /// small pool allocation.
    pub fn serves_this_thread() -> bool {
        let probe = std::hint::black_box(Box::new(0u8));
        in_pool(&*probe as *const u8 as *mut u8)
    }

    /// Pool statistics.
    pub fn stats() -> RtAllocStats {
        RtAllocStats {
            pool_allocs: POOL_ALLOCS.load(Ordering::Relaxed),
            pool_frees: POOL_FREES.load(Ordering::Relaxed),
            pool_fallbacks: POOL_FALLBACKS.load(Ordering::Relaxed),
            contention: CONTENTION.load(Ordering::Relaxed),
        }
    }
}

fn lock() {
    while GUARD
        .compare_exchange_weak(false, true, Ordering::Acquire, Ordering::Relaxed)
        .is_err()
    {
        CONTENTION.fetch_add(1, Ordering::Relaxed);
        std::hint::spin_loop();
    }
}

fn unlock() {
    GUARD.store(false, Ordering::Release);
}

fn in_pool(ptr: *mut u8) -> bool {
    let start = ARENA.0.get() as usize;
    let p = ptr as usize;
    p >= start && p < start + POOL_BYTES
}

unsafe impl GlobalAlloc for RtAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let rt = IN_RT.try_with(|c| c.get()).unwrap_or(false);
        if rt && POOL_READY.load(Ordering::Acquire) {
            lock();
            // SAFETY: exclusive access under the guard.
            let p = unsafe { (*POOL.0.get()).allocate(layout) };
            unlock();
            if let Some(p) = p {
                POOL_ALLOCS.fetch_add(1, Ordering::Relaxed);
                return p.as_ptr();
            }
            POOL_FALLBACKS.fetch_add(1, Ordering::Relaxed);
        }
        crate::alloc_count::record();
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if in_pool(ptr) {
            lock();
            // SAFETY: ptr came from this pool with this alignment; exclusive under the guard.
            unsafe { (*POOL.0.get()).deallocate(NonNull::new_unchecked(ptr), layout.align()) };
            unlock();
            POOL_FREES.fetch_add(1, Ordering::Relaxed);
        } else {
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // Allocate-copy-free keeps the pool/system split exact.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        let new = unsafe { self.alloc(new_layout) };
        if !new.is_null() {
            unsafe {
                std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
        }
        new
    }
}
