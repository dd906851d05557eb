//! The event rule made visible: a publisher that publishes without notifying (a peer breaking
//! docs/INTERFACE.md's rule) is counted by the receiver's `unnotified`, one per sample; vservo's
//! own Sender, which notifies after every sample, leaves it at 0.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use ipc_types::iceoryx2::prelude::*;
use ipc_types::ipc::{self, Receiver, Sender};
use ipc_types::{FeatureFrame, services};

mod support;

use support::frame;

#[test]
fn samples_published_without_a_notification_are_counted() {
    let (s, _root) = support::fresh("evsilent");
    let node = ipc::open_node("vs-test", &s).expect("node");
    let rx = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("receiver");
    // A peer that publishes with the right settings but never notifies.
    let peer = NodeBuilder::new()
        .config(&s.to_config().expect("config"))
        .create::<ipc::Svc>()
        .expect("peer node");
    let spec = services::FEATURES;
    let service = peer
        .service_builder(&ServiceName::new(spec.name).expect("name"))
        .publish_subscribe::<FeatureFrame>()
        .max_publishers(spec.max_publishers)
        .max_subscribers(spec.max_subscribers)
        .history_size(spec.history)
        .subscriber_max_buffer_size(spec.buffer)
        .enable_safe_overflow(true)
        .open()
        .expect("the peer opens vservo's service");
    let publisher = service.publisher_builder().create().expect("publisher");
    for seq in 1..=3 {
        publisher.send_copy(frame(seq)).expect("send");
    }
    assert_eq!(rx.drain(|_| {}).expect("drain"), 3);
    assert_eq!(rx.unnotified(), 3);
    drop((publisher, service, peer));

    // vservo's Sender notifies once per sample: nothing is counted.
    let tx = Sender::<FeatureFrame>::open(&node, services::FEATURES).expect("sender");
    for seq in 4..=6 {
        tx.send(&frame(seq)).expect("send");
        assert_eq!(rx.drain(|_| {}).expect("drain"), 1);
    }
    tx.send(&frame(7)).expect("send");
    tx.send(&frame(8)).expect("send");
    assert_eq!(rx.drain(|_| {}).expect("drain"), 2);
    assert_eq!(rx.unnotified(), 3, "a notifying sender added to the count");
}
