//! The layout fingerprint in every type name: a peer whose struct has vservo's name, size and
//! alignment but two fields swapped is refused when it opens the service (either side first),
//! where a guard on name, size and alignment alone would let it misread every sample; a peer
//! with the same layout under another Rust name opens and reads the same bits.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use bytemuck::{Pod, Zeroable};
use ipc_types::ipc::{self, IpcError, Receiver, Sender};
use ipc_types::layout::WireRecord;
use ipc_types::msg::Header;
use ipc_types::{PoseCommand, services};

mod support;

/// `PoseCommand` restated field for field, as a peer would, with `k` and `lambda` declared in
/// the order given.
macro_rules! peer_pose_command {
    ($name:ident, $first:ident, $second:ident) => {
        #[repr(C)]
        #[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable)]
        struct $name {
            header: Header,
            session_ns: u64,
            frame_seq: u64,
            deadline_ns: u64,
            translation_m: [f64; 3],
            rotation_rad: [f64; 3],
            $first: f64,
            $second: f64,
            hold: u8,
            _pad: [u8; 7],
        }
        ipc_types::wire_layout!($name, "vservo::PoseCommand", 1, {
            header, session_ns, frame_seq, deadline_ns, translation_m, rotation_rad, $first,
            $second, hold, _pad,
        });
    };
}

// `lambda` before `k`: same size, same alignment, same fields, same name and version.
peer_pose_command!(SwappedPoseCommand, lambda, k);
// `PoseCommand`'s own order.
peer_pose_command!(PeerPoseCommand, k, lambda);

fn assert_incompatible<T>(r: Result<T, IpcError>) {
    match r {
        Err(IpcError::Service { reason, .. }) => {
            assert!(reason.contains("IncompatibleTypes"), "{reason}");
        }
        Err(other) => panic!("expected a refusal for an incompatible type, got {other}"),
        Ok(_) => panic!("a peer with another layout opened the service"),
    }
}

#[test]
fn the_swapped_peer_has_the_size_alignment_and_name_stem_a_weaker_guard_would_accept() {
    let real = PoseCommand::LAYOUT;
    let swapped = SwappedPoseCommand::LAYOUT;
    assert_eq!((real.size, real.align), (swapped.size, swapped.align));
    assert_eq!((real.name, real.version), (swapped.name, swapped.version));
    assert_ne!(real.fingerprint(), swapped.fingerprint());
    assert_ne!(real.type_name(), swapped.type_name());
    assert_eq!(real.type_name(), PeerPoseCommand::LAYOUT.type_name());
}

#[test]
fn a_peer_with_two_fields_swapped_is_refused_whoever_opens_first() {
    let (s, _root) = support::fresh("fpswap");
    let node = ipc::open_node("vs-test", &s).expect("node");
    {
        let _tx = Sender::<PoseCommand>::open(&node, services::COMMAND).expect("vservo's side");
        assert_incompatible(Receiver::<SwappedPoseCommand>::open(
            &node,
            services::COMMAND,
        ));
        assert_incompatible(Sender::<SwappedPoseCommand>::open(&node, services::COMMAND));
    }
    // The services are gone with their ports; now the peer comes first.
    {
        let _rx = Receiver::<SwappedPoseCommand>::open(&node, services::COMMAND)
            .expect("the peer creates the service");
        assert_incompatible(Sender::<PoseCommand>::open(&node, services::COMMAND));
        assert_incompatible(Receiver::<PoseCommand>::open(&node, services::COMMAND));
    }
}

#[test]
fn a_peer_with_the_same_layout_opens_and_reads_the_same_bits() {
    let (s, _root) = support::fresh("fpsame");
    let node = ipc::open_node("vs-test", &s).expect("node");
    let tx = Sender::<PoseCommand>::open(&node, services::COMMAND).expect("vservo's side");
    let rx = Receiver::<PeerPoseCommand>::open(&node, services::COMMAND).expect("peer");
    let cmd = PoseCommand {
        header: Header {
            seq: 7,
            stamp_ns: 123,
        },
        k: 1.25,
        lambda: 0.5,
        translation_m: [0.1, -0.2, 0.3],
        ..PoseCommand::default()
    };
    tx.send(&cmd).expect("send");
    let got = rx.latest().expect("receive").expect("a sample");
    assert_eq!(bytemuck::bytes_of(&got), bytemuck::bytes_of(&cmd));
    assert_eq!((got.k, got.lambda), (1.25, 0.5));
}
