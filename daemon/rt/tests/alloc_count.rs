//! The counting allocator counts the calling thread's allocations only, and can be paused.

use hiprehab_rt::alloc_count::{self, CountingAllocator};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn counts_this_threads_allocations_only() {
    assert!(alloc_count::is_active());
    let before = alloc_count::thread_allocs();
    let mut v: Vec<u64> = Vec::with_capacity(1);
    v.extend(std::hint::black_box([1, 2, 3, 4, 5, 6, 7, 8, 9])); // alloc + realloc
    let z = std::hint::black_box(vec![0u8; 4096]); // alloc_zeroed
    let counted = alloc_count::thread_allocs() - before;
    assert!(counted >= 3, "{counted}");
    drop((v, z)); // frees are not counted
    assert_eq!(alloc_count::thread_allocs() - before, counted);

    // Another thread's allocations are its own.
    let other = std::thread::spawn(|| {
        let b = alloc_count::thread_allocs();
        let v = std::hint::black_box(vec![1u8; 100]);
        drop(v);
        alloc_count::thread_allocs() - b
    });
    assert_eq!(other.join().unwrap(), 1);
}

#[test]
fn paused_counting_counts_nothing() {
    let was = alloc_count::set_thread_counting(false);
    assert!(was, "counting is on by default");
    let before = alloc_count::thread_allocs();
    drop(std::hint::black_box(vec![1u8; 100]));
    assert_eq!(alloc_count::thread_allocs(), before);
    assert!(!alloc_count::is_active());
    assert!(!alloc_count::set_thread_counting(was));
    assert!(alloc_count::is_active());
}
