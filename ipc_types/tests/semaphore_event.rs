//! `[ipc] event = "semaphore"`: the event kind is recorded by each event service and a process
//! of the other kind is refused at open; a Waiter sleeps on its anticipated semaphore stream
//! and is woken by it, by its other streams (helper threads) and by its timers, or times out.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::Duration;

use ipc_types::ipc::{self, EventKind, IpcSettings, Receiver, Sender, monotonic_ns};
use ipc_types::wait::{Token, Waiter, Wake};
use ipc_types::{FeatureFrame, RobotState, services};

mod support;

use support::frame;

#[test]
fn a_process_of_the_other_event_kind_is_refused_at_open() {
    for (first, second) in [
        (EventKind::Socket, EventKind::Semaphore),
        (EventKind::Semaphore, EventKind::Socket),
    ] {
        let (s, _root) = support::fresh_with(&format!("semmix{}", first.name()), first);
        let a = ipc::open_node("vs-a", &s).expect("node");
        let _rx = Receiver::<FeatureFrame>::open(&a, services::FEATURES).expect("receiver");
        let other = IpcSettings {
            event: second,
            ..s.clone()
        };
        let b = ipc::open_node("vs-b", &other).expect("node");
        let e = Sender::<FeatureFrame>::open(&b, services::FEATURES)
            .err()
            .expect("a sender of the other event kind is refused");
        let text = e.to_string();
        assert!(
            text.contains("event") && text.contains(first.name()) && text.contains(second.name()),
            "{text}"
        );
        // The same kind opens.
        let c = ipc::open_node("vs-c", &s).expect("node");
        Sender::<FeatureFrame>::open(&c, services::FEATURES).expect("same kind");
    }
}

/// Sends one frame on `s`'s feature stream after `delay`, from a thread with its own node.
fn send_frame_after(s: &IpcSettings, delay: Duration, seq: u64) -> std::thread::JoinHandle<()> {
    let s = s.clone();
    std::thread::spawn(move || {
        let node = ipc::open_node("vs-peer", &s).expect("node");
        let tx = Sender::<FeatureFrame>::open(&node, services::FEATURES).expect("sender");
        std::thread::sleep(delay);
        tx.send(&frame(seq)).expect("send");
        // Kept until the receiver has had it (the sample lives in the sender's segment).
        std::thread::sleep(Duration::from_millis(200));
    })
}

/// Waits (up to 5 s each) until `token` was reported ready.
fn wait_for(w: &mut Waiter, token: Token) {
    let t0 = monotonic_ns();
    loop {
        let mut seen = false;
        assert_eq!(
            w.wait(Some(5_000_000_000), |t| seen |= t == token)
                .expect("wait"),
            Wake::Continue
        );
        if seen {
            return;
        }
        assert!(
            monotonic_ns() - t0 < 5_000_000_000,
            "never woken by {token:?}"
        );
    }
}

fn semaphore_loop(anticipate_frames: bool) {
    let name = if anticipate_frames {
        "primary"
    } else {
        "epoll"
    };
    let (s, _root) = support::fresh_with(&format!("sem{name}"), EventKind::Semaphore);
    let node = ipc::open_node("vs-loop", &s).expect("node");
    let frames = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("receiver");
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE).expect("receiver");
    assert!(
        frames.fd().is_none(),
        "a semaphore stream has no descriptor"
    );
    let state_tx = Sender::<RobotState>::open(&node, services::ROBOT_STATE).expect("sender");
    let mut w = Waiter::new().expect("waiter");
    let f = w.add_receiver(&frames).expect("add");
    let st = w.add_receiver(&states).expect("add");
    if anticipate_frames {
        w.anticipate(f);
    }
    let clock = w.add_timer(20_000_000).expect("timer");

    // The main stream, from another process-like peer, while the loop sleeps.
    let peer = send_frame_after(&s, Duration::from_millis(30), 7);
    wait_for(&mut w, f);
    let mut got = Vec::new();
    frames.drain(|m| got.push(m.header.seq)).expect("drain");
    assert_eq!(got, [7]);
    assert_eq!(frames.unnotified(), 0);
    peer.join().expect("peer");

    // Another stream (its helper thread rings the loop).
    state_tx.send(&RobotState::default()).expect("send");
    wait_for(&mut w, st);
    assert_eq!(states.drain(|_| {}).expect("drain"), 1);

    // The clock: ticks on its period, reported by wait_ticked.
    let t0 = monotonic_ns();
    let mut ticks = 0;
    while ticks < 3 {
        if w.wait_ticked(clock).expect("wait") == Some(true) {
            ticks += 1;
        }
    }
    assert!(monotonic_ns() - t0 >= 35_000_000, "three 20 ms ticks");

    // A timeout shorter than the clock: Continue after at least the timeout, no source.
    let mut w2 = Waiter::new().expect("waiter");
    let f2 = w2.add_receiver(&frames).expect("add");
    if anticipate_frames {
        w2.anticipate(f2);
    }
    let t0 = monotonic_ns();
    let r = w2.wait(Some(15_000_000), |t| panic!("no source: {t:?}"));
    assert_eq!(r.expect("wait"), Wake::Continue);
    assert!(monotonic_ns() - t0 >= 15_000_000);
}

#[test]
fn a_loop_sleeping_on_its_main_semaphore_stream_sees_every_source() {
    semaphore_loop(true);
}

#[test]
fn a_loop_without_a_main_semaphore_stream_sees_every_source() {
    semaphore_loop(false);
}

#[test]
fn spinning_on_the_semaphore_sees_the_stream_and_times_out() {
    let (s, _root) = support::fresh_with("semspin", EventKind::Semaphore);
    let node = ipc::open_node("vs-spin", &s).expect("node");
    let frames = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("receiver");
    let mut w = Waiter::new().expect("waiter");
    w.set_busy_poll(true);
    let f = w.add_receiver(&frames).expect("add");
    w.anticipate(f);
    let peer = send_frame_after(&s, Duration::from_millis(20), 3);
    wait_for(&mut w, f);
    assert_eq!(frames.drain(|_| {}).expect("drain"), 1);
    peer.join().expect("peer");
    let t0 = monotonic_ns();
    let r = w.wait(Some(5_000_000), |t| panic!("no source: {t:?}"));
    assert_eq!(r.expect("wait"), Wake::Continue);
    assert!(monotonic_ns() - t0 >= 5_000_000);
}
