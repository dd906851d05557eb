//! What the ipc_types integration tests share: a fresh private iceoryx2 system per test, and
//! a feature frame to send.
#![allow(dead_code)] // each test binary uses its part
#![allow(clippy::expect_used)] // a panic is a test's failure report

use std::path::PathBuf;

use ipc_types::FeatureFrame;
use ipc_types::ipc::{EventKind, IpcSettings};
use ipc_types::msg::Header;

/// The settings of test `name`'s own system ([`IpcSettings::scratch`]) with its root emptied
/// and created, and the guard that removes the root when the test ends (bind it first, so
/// that it drops after the nodes).
pub fn fresh(name: &str) -> (IpcSettings, Root) {
    fresh_with(name, EventKind::Socket)
}

/// [`fresh`] with the event kind `event`.
pub fn fresh_with(name: &str, event: EventKind) -> (IpcSettings, Root) {
    let s = IpcSettings {
        event,
        ..IpcSettings::scratch(name)
    };
    let dir = s.root();
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("root dir");
    (s, Root(dir))
}

/// A test system's root directory, removed on drop.
pub struct Root(PathBuf);

impl Drop for Root {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// An empty frame with sequence number and stamp `seq`.
pub fn frame(seq: u64) -> FeatureFrame {
    FeatureFrame {
        header: Header { seq, stamp_ns: seq },
        ..FeatureFrame::default()
    }
}
