//! The stream plumbing in steady state: notifying, waiting and draining make no heap
//! allocation per message; publishing makes exactly iceoryx2 0.10's one per loaned sample
//! (upstream issue #101), all attributed to the publish (the counting allocator is this
//! binary's allocator).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use ipc_types::alloc::{AllocWindow, CountingAlloc, allocations};
use ipc_types::ipc::{self, IpcSettings, Receiver, Sender};
use ipc_types::wait::Waiter;
use ipc_types::{RobotState, services};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

#[test]
fn send_wait_and_drain_do_not_allocate() {
    let settings = IpcSettings::scratch("steadyipc");
    let dir = settings.root();
    let node = ipc::open_node("steady-ipc", &settings).expect("node");
    let tx = Sender::<RobotState>::open(&node, services::ROBOT_STATE).expect("sender");
    let rx = Receiver::<RobotState>::open(&node, services::ROBOT_STATE).expect("receiver");
    let mut waiter = Waiter::new().expect("waiter");
    waiter.add_receiver(&rx).expect("add");
    waiter.add_timer(1_000_000_000).expect("timer");
    let mut msg = RobotState::default();
    let mut got = 0u64;
    let mut step = |i: u64, got: &mut u64| {
        msg.header.seq = i;
        let a0 = allocations();
        tx.send(&msg).expect("send");
        let a1 = allocations();
        waiter.wait(Some(1_000_000_000), |_| {}).expect("wait");
        let a2 = allocations();
        rx.drain(|_| *got += 1).expect("drain");
        let a3 = allocations();
        [a1 - a0, a2 - a1, a3 - a2]
    };
    for i in 1..=100 {
        step(i, &mut got);
    }
    let mut per_part = [0u64; 3];
    let mut window = AllocWindow::new(1, None);
    window.cycle();
    for i in 101..=10_100 {
        let d = step(i, &mut got);
        for (p, x) in per_part.iter_mut().zip(d) {
            *p += x;
        }
        window.cycle();
    }
    assert_eq!(got, 10_100);
    assert_eq!(
        per_part[1..],
        [0, 0],
        "allocations in [wait, drain] over 10,000 messages"
    );
    // iceoryx2 0.10: one per sample, at most. If this fails with 0, upstream fixed it: make
    // the expectation exact zero everywhere (docs/BENCHMARKS.md).
    assert!(
        (1..=10_000).contains(&per_part[0]),
        "allocations in send over 10,000 messages: {}",
        per_part[0]
    );
    let r = window.report();
    assert_eq!(r.steady_cycles, 10_000);
    assert_eq!(r.published, 10_000);
    assert_eq!(r.in_publish, per_part[0]);
    assert_eq!((r.other, r.first_alloc_cycle), (0, None), "{r:?}");
    drop((waiter, rx, tx, node));
    std::fs::remove_dir_all(&dir).ok();
}
