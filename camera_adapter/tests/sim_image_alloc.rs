//! sim-image in the steady state: rendering into the image sink's memory (the loaned sample in
//! vs-camera; here a reused `Vec`), detecting there and handing the image on allocates nothing
//! on Rust's heap once warm (`config/camera-sim-image.toml`, the pattern tracked frame to frame).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::Path;

use camera_adapter::config::{load_settings, open_source};
use camera_adapter::source::ImageSink;
use ipc_types::alloc::{AllocWindow, CountingAlloc};
use ipc_types::{FrameStatus, RobotState};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

/// A `Vec`-backed consumer: one image buffer, reused; counts what it received.
struct Kept {
    buf: Vec<u8>,
    filled: std::rc::Rc<core::cell::Cell<u64>>,
}

impl ImageSink for Kept {
    fn buffer(&mut self, width: u32, height: u32) -> Option<&mut [u8]> {
        self.buf.resize(width as usize * height as usize, 0);
        Some(&mut self.buf)
    }
    fn filled(&mut self, _capture_ns: u64) {
        self.filled.set(self.filled.get() + 1);
    }
}

#[test]
fn a_rendered_frame_captured_into_the_sink_allocates_nothing_once_warm() {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/camera-sim-image.toml");
    let s = load_settings(&config).unwrap();
    let mut source = open_source(&s, s.order_reference()).unwrap();
    let filled = std::rc::Rc::default();
    let kept = Kept {
        buf: Vec::new(),
        filled: std::rc::Rc::clone(&filled),
    };
    assert!(source.set_image_sink(Box::new(kept)));
    // The robot at its start pose in config/robot.toml (`initial_*`): the pattern in view.
    let d = f64::to_radians;
    let q = nalgebra::UnitQuaternion::from_euler_angles(d(-174.0019), d(6.4271), d(62.0714));
    let mut state = RobotState {
        translation_m: [0.725_440, 0.068_346, 0.936_153],
        rotation_xyzw: [q.i, q.j, q.k, q.w],
        ..Default::default()
    };
    let mut window = AllocWindow::new(3, Some(6));
    for k in 1..=9u64 {
        state.header.seq = k;
        let f = source.next_frame(Some(&state), k).unwrap();
        assert_eq!(f.status(), Some(FrameStatus::Ok), "frame {k}");
        source.image_sink().expect("the sink").frame_published();
        window.cycle();
    }
    let r = window.report();
    assert!(r.counting);
    assert_eq!(filled.get(), 9);
    assert_eq!(
        (r.allocations, r.first_alloc_cycle),
        (0, None),
        "sim-image allocated in the steady state: {r:?}"
    );
}
