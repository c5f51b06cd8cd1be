//! The TLSF allocator: the real-time thread allocates from the pool (no system allocation),
//! every other thread and every other time from the system allocator (counted); pool memory may
//! be freed anywhere.

use hiprehab_rt::{alloc_count, RtAllocator};

#[global_allocator]
static GLOBAL: RtAllocator = RtAllocator;

#[test]
fn the_real_time_thread_is_served_by_the_pool() {
    RtAllocator::init();
    // Outside real-time mode: the system allocator, counted.
    assert!(alloc_count::is_active());
    assert!(!RtAllocator::serves_this_thread());

    let rt = std::thread::spawn(|| {
        RtAllocator::enter_rt();
        assert!(RtAllocator::serves_this_thread());
        let before = (RtAllocator::thread_system_allocs(), RtAllocator::stats());
        let mut kept = Vec::new();
        for k in 0..1000usize {
            let mut v: Vec<usize> = Vec::with_capacity(1);
            v.extend(0..(k % 17)); // grows: realloc from the pool
            let b = std::hint::black_box(Box::new([k; 8]));
            if k % 100 == 0 {
                kept.push(b);
            }
        }
        let after = (RtAllocator::thread_system_allocs(), RtAllocator::stats());
        RtAllocator::leave_rt();
        assert!(!RtAllocator::serves_this_thread());
        (
            after.0 - before.0,
            after.1.pool_allocs - before.1.pool_allocs,
            after.1.pool_fallbacks,
            kept,
        )
    });
    let (system, pool, fallbacks, kept) = rt.join().unwrap();
    assert_eq!(system, 0, "system allocations on the real-time thread");
    assert!(pool >= 2000, "{pool} pool allocations");
    assert_eq!(fallbacks, 0);
    // Pool memory freed by another thread goes back to the pool.
    let frees = RtAllocator::stats().pool_frees;
    assert_eq!(
        kept.iter().map(|b| b[0]).sum::<usize>(),
        (0..10).map(|i| i * 100).sum()
    );
    drop(kept);
    assert!(
        RtAllocator::stats().pool_frees >= frees + 11,
        "{:?}",
        RtAllocator::stats()
    );
    assert_eq!(RtAllocator::stats().contention, 0);
}
