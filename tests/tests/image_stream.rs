//! `[image_stream]`: vs-camera on rendered images publishes every captured grey image on
//! `vservo/camera_image`, whole (1626 × 1238), with the capture stamp of the FeatureFrame
//! detected in it, and none fails; `vs-record --image-every 2` records every second one.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::collections::HashSet;
use std::time::{Duration, Instant};

use ipc_types::image::ImageReceiver;
use ipc_types::ipc::{self, Receiver};
use ipc_types::msg::{IMAGE_MAX_HEIGHT, IMAGE_MAX_WIDTH, ImageEncoding};
use ipc_types::{FeatureFrame, services};
use vservo_tests::record::start_recorder;
use vservo_tests::{System, base_config, robot_config, set};

#[test]
fn the_camera_publishes_every_rendered_image_whole_with_its_frames_capture_stamp() {
    let mut sys = System::new("imagestream");
    let robot = sys.config("robot.toml", robot_config(50.0));
    let mut camera = base_config("camera-sim-image.toml");
    set(&mut camera, "trigger", "mode", "rate");
    set(&mut camera, "trigger", "frame_rate_hz", 10.0);
    set(&mut camera, "image_stream", "enabled", true);
    let camera = sys.config("camera.toml", camera);
    let node = ipc::open_node("vs-test-images", &sys.ipc()).expect("node");
    let frames = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("features");
    let images = ImageReceiver::open(&node).expect("image stream");
    // vs-record takes every second image.
    let recording = sys.dir.join("images.mcap");
    start_recorder(&mut sys, "recorder", &recording, &["--image-every", "2"]);
    sys.spawn("robot", "vs-robot", &robot, &[]);
    sys.spawn("camera", "vs-camera", &camera, &[]);

    let mut captures = HashSet::new();
    let mut image_captures = Vec::new();
    let t0 = Instant::now();
    while image_captures.len() < 5 {
        assert!(
            t0.elapsed() < Duration::from_mins(1),
            "{} images after 60 s\n{}",
            image_captures.len(),
            sys.logs()
        );
        frames
            .drain(|f| {
                captures.insert(f.capture_ns);
            })
            .unwrap();
        images
            .drain(|img| {
                assert_eq!(
                    (img.width as usize, img.height as usize, img.stride as usize),
                    (IMAGE_MAX_WIDTH, IMAGE_MAX_HEIGHT, IMAGE_MAX_WIDTH)
                );
                assert_eq!(img.encoding, ImageEncoding::Mono8.as_u8());
                // The rendered pattern: a dark quadrilateral on a white plane.
                let data = img.data();
                let dark = data.iter().step_by(101).filter(|&&p| p < 60).count();
                let bright = data.iter().step_by(101).filter(|&&p| p > 180).count();
                assert!(dark > 100 && bright > 100, "dark {dark}, bright {bright}");
                image_captures.push(img.capture_ns);
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    // Each image's frame follows it (detected in it, then published).
    let t1 = Instant::now();
    while !image_captures.iter().all(|c| captures.contains(c)) {
        assert!(
            t1.elapsed() < Duration::from_secs(10),
            "no frame for an image"
        );
        frames
            .drain(|f| {
                captures.insert(f.capture_ns);
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    sys.stop("camera", Duration::from_secs(10));
    sys.stop("robot", Duration::from_secs(10));
    sys.stop("recorder", Duration::from_secs(10));
    let topics = recorder::topic_counts(&recording).unwrap();
    let recorded = topics.get("/vservo/image").copied().unwrap_or(0);
    let frames = topics.get("/vservo/features").copied().unwrap_or(0);
    // Every second image, of as many images as frames (give or take the ends).
    assert!(
        recorded >= 2 && recorded * 2 <= frames + 2,
        "{recorded} images, {frames} frames: {topics:?}"
    );
    let logs = sys.logs();
    let line = logs
        .lines()
        .find(|l| l.contains("image stream") && l.contains("published="))
        .unwrap_or_else(|| panic!("no image stream summary\n{logs}"));
    assert!(line.contains("failed=0"), "{line}");
}
