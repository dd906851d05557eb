//! A stream whose service was created first, by someone else, with settings other than vservo's
//! (more publisher slots, history) is refused at open: a pre-created `vservo/command` with two
//! publisher slots would let two controllers command one robot.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use ipc_types::iceoryx2::prelude::*;
use ipc_types::ipc::{self, IpcError, Receiver, Sender};
use ipc_types::{PoseCommand, services};

mod support;

#[test]
fn a_command_service_pre_created_with_two_publisher_slots_is_refused() {
    let (s, _root) = support::fresh("svctwo");
    let config = s.to_config().expect("config");
    let squatter = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Svc>()
        .expect("squatter node");
    let name = ServiceName::new(services::COMMAND.name).expect("name");
    let _service = squatter
        .service_builder(&name)
        .publish_subscribe::<PoseCommand>()
        .max_publishers(2)
        .max_subscribers(services::COMMAND.max_subscribers)
        .history_size(services::COMMAND.history)
        .subscriber_max_buffer_size(services::COMMAND.buffer)
        .enable_safe_overflow(true)
        .create()
        .expect("pre-created service");
    let node = ipc::open_node("vs-test", &s).expect("node");
    for r in [
        Sender::<PoseCommand>::open(&node, services::COMMAND).err(),
        Receiver::<PoseCommand>::open(&node, services::COMMAND).err(),
    ] {
        match r {
            Some(IpcError::Service { op, reason, .. }) => {
                assert!(op.contains("refusing"), "{op}");
                assert!(reason.contains("max_publishers = 2"), "{reason}");
            }
            other => panic!("expected a refusal, got {other:?}"),
        }
    }
}

#[test]
fn a_service_created_by_vservo_itself_opens_again() {
    let (s, _root) = support::fresh("svcsame");
    let node = ipc::open_node("vs-test", &s).expect("node");
    let _rx = Receiver::<PoseCommand>::open(&node, services::COMMAND).expect("first open");
    let _tx = Sender::<PoseCommand>::open(&node, services::COMMAND).expect("second open");
}
