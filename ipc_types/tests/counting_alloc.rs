//! The counting allocator, installed as this test binary's allocator (as in every daemon).

use ipc_types::alloc::{AllocWindow, CountingAlloc, allocations, counting};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

#[test]
fn the_steady_window_counts_an_allocation_and_reports_zero_for_a_loop_without_one() {
    assert!(counting());
    let before = allocations();
    let v = std::hint::black_box(vec![1u8; 64]);
    assert!(allocations() > before);
    drop(v);

    let mut w = AllocWindow::new(2, None);
    let mut keep = Vec::new();
    for i in 0..10 {
        if i == 6 {
            keep.push(std::hint::black_box(Box::new(i)));
        }
        w.cycle();
    }
    let r = w.report();
    assert!(r.counting);
    assert_eq!(r.steady_cycles, 8);
    // Other test threads may allocate too; at least this one is seen, in cycle 7 - 2 = 5.
    assert!(r.allocations >= 1 && r.bytes >= 4, "{r:?}");
    assert!(r.first_alloc_cycle.is_some_and(|c| c <= 5), "{r:?}");

    // One test in this binary, so no other test thread allocates meanwhile.
    let mut w = AllocWindow::new(10, None);
    let mut x = 0u64;
    for i in 0..10_000u64 {
        x = std::hint::black_box(x.wrapping_add(i));
        w.cycle();
    }
    let r = w.report();
    assert_eq!((r.allocations, r.first_alloc_cycle), (0, None), "{r:?}");
    assert_eq!(r.steady_cycles, 9_990);
}
