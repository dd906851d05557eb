//! vs-camera with a real-image source (`files`): frames are published with the detector's
//! status, an undecodable file is counted and logged (never silently dropped), and a
//! non-looping replay ends with exit 0 and the counters in the last log line.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::Duration;

use camera_adapter::render::{RenderOptions, Renderer, Target};
use ipc_types::ipc::{self, Receiver};
use ipc_types::{FeatureFrame, FrameStatus, services};
use nalgebra::{Isometry3, Vector3};
use servo::camera::{Distortion, Intrinsics};
use vservo_tests::{System, set};

#[test]
fn files_source_publishes_counts_a_bad_file_and_exits_at_the_end() {
    let mut sys = System::new("files");
    let frames_dir = sys.dir.join("frames");
    std::fs::create_dir_all(&frames_dir).expect("dir");
    let r = Renderer::new(Intrinsics::PAPER, Distortion::PAPER).expect("renderer");
    for (i, dx) in [(0, -0.01), (1, 0.0), (3, 0.01)] {
        let pose = Isometry3::new(Vector3::new(dx, 0.0, 0.6), Vector3::z() * 0.1);
        let opts = RenderOptions::camera(1.5, 2.0, 0);
        let img = r
            .render(&Target::rectangle(&pose, 0.3, 0.2, Some(0.03)), &opts)
            .expect("render")
            .image;
        let p = frames_dir.join(format!("{i:03}.png"));
        img.save(p.to_str().expect("utf-8")).expect("png");
    }
    // A blank image: the detector must say lost.
    let blank = camera_adapter::render::GrayImage::filled(1626, 1238, 200);
    blank
        .save(frames_dir.join("004.png").to_str().expect("utf-8"))
        .expect("png");
    std::fs::write(frames_dir.join("002.png"), b"truncated").expect("write");

    let mut cam = toml::Table::new();
    set(&mut cam, "", "source", "files");
    set(&mut cam, "files", "path", "frames");
    set(&mut cam, "files", "rate_hz", 20.0);
    let cfg = sys.config("camera.toml", cam);
    let node = ipc::open_node("vs-test-frames", &sys.ipc()).expect("node");
    let rx = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("features");
    sys.spawn("camera", "vs-camera", &cfg, &[]);
    // Drained while the camera runs: its samples go with it.
    let got = sys.drain_until_exit_ok(&rx, "camera", Duration::from_secs(15));
    let statuses: Vec<_> = got.iter().map(FeatureFrame::status).collect();
    assert_eq!(
        statuses,
        [
            Some(FrameStatus::Ok),
            Some(FrameStatus::Ok),
            Some(FrameStatus::Ok),
            Some(FrameStatus::Lost)
        ],
        "{got:?}"
    );
    for (k, f) in got.iter().enumerate() {
        assert_eq!(f.frame_seq, k as u64 + 1);
        assert!(f.capture_ns <= f.detect_ns && f.detect_ns <= f.publish_ns);
    }
    let log = std::fs::read_to_string(sys.dir.join("camera.log")).expect("log");
    assert!(
        log.contains("no frame") && log.contains("002.png"),
        "the bad file must be logged:\n{log}"
    );
    let last = log
        .lines()
        .rfind(|l| l.contains("camera stopped"))
        .unwrap_or_else(|| panic!("no final counters:\n{log}"));
    assert!(
        last.contains("frames=4") && last.contains("failed=1") && last.contains("lost=1"),
        "{last}"
    );
}
