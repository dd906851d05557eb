//! The counting allocator, installed as this test binary's allocator (as in every daemon).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::sync::atomic::{AtomicBool, Ordering};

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
    let mut keep = Vec::with_capacity(1);
    for i in 0..10 {
        if i == 6 {
            keep.push(std::hint::black_box(Box::new(i)));
        }
        w.cycle();
    }
    let r = w.report();
    assert!(r.counting);
    assert_eq!(r.steady_cycles, 8);
    // Exactly the one Box (an i32), in cycle 7 - 2 = 5: the window sees this thread only.
    assert_eq!((r.allocations, r.bytes, r.other), (1, 4, 1), "{r:?}");
    assert_eq!(r.first_alloc_cycle, Some(5), "{r:?}");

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

#[test]
fn another_threads_allocations_are_not_counted_in_this_threads_window() {
    let (running, stop) = (AtomicBool::new(false), AtomicBool::new(false));
    std::thread::scope(|s| {
        let churn = s.spawn(|| {
            let mut n = 0u64;
            while !stop.load(Ordering::Relaxed) {
                n += std::hint::black_box(vec![0u8; 32]).len() as u64;
                running.store(true, Ordering::Relaxed);
                std::thread::yield_now();
            }
            n
        });
        // The other thread is allocating before the window opens and while it counts.
        while !running.load(Ordering::Relaxed) {
            std::thread::yield_now();
        }
        let mut w = AllocWindow::new(10, None);
        let mut x = 0u64;
        for i in 0..100_000u64 {
            x = std::hint::black_box(x.wrapping_add(i));
            w.cycle();
        }
        stop.store(true, Ordering::Relaxed);
        let churned = churn.join().expect("the churning thread");
        let r = w.report();
        assert!(churned > 0, "the other thread allocated nothing");
        assert_eq!((r.allocations, r.first_alloc_cycle), (0, None), "{r:?}");
    });
}

/// Watchdog pings and status lines under systemd: one socket and reused buffers, so the
/// steady loop's notifications allocate nothing (the sd-notify crate's `notify` allocates a
/// message and a socket per call).
#[test]
fn notifications_to_a_service_manager_allocate_nothing_once_running() {
    use ipc_types::notify::{SdNotify, write_status};
    use std::os::unix::net::UnixDatagram;
    use std::time::Duration;

    let dir = std::env::temp_dir().join(format!("vservo-notify-alloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("notify");
    let _ = std::fs::remove_file(&path);
    let manager = UnixDatagram::bind(&path).expect("bind");
    manager.set_nonblocking(true).expect("non-blocking");
    let mut n = SdNotify::to_socket(&path, Some(Duration::from_millis(200)));
    n.ready("up", 0);
    let mut buf = [0u8; 512];
    let mut received = 0u64;
    let mut w = AllocWindow::new(10, None);
    for i in 1..=1_000u64 {
        // A ping every cycle (100 ms of given time) and a status line that changes.
        n.tick(i * 100_000_000, true, |b| {
            write_status(b, format_args!("step {i}"));
        });
        while manager.recv(&mut buf).is_ok() {
            received += 1;
        }
        w.cycle();
    }
    let r = w.report();
    assert_eq!((r.allocations, r.first_alloc_cycle), (0, None), "{r:?}");
    assert_eq!(n.dropped(), 0);
    // READY, then a status line and a ping on every cycle.
    assert_eq!(received, 1 + 2 * 1_000);
    let _ = std::fs::remove_dir_all(&dir);
}
