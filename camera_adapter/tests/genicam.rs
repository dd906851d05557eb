//! `source = "genicam"` against Aravis's built-in fake camera (the "Fake" interface, camera
//! id `Fake_1`, a 2048 × 2048 sensor streaming a synthetic Mono8 gradient). The gradient holds
//! no rectangle pattern, so the detector must report `Lost`; the test checks the acquisition
//! path (region, pixel format, buffers, timing) and that a size mismatch is a counted decode
//! error, not a silent drop.
#![cfg(feature = "genicam")]
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use camera_adapter::config::{load_settings, open_source};
use camera_adapter::source::SourceError;
use ipc_types::FrameStatus;

fn config(name: &str, body: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("vservo-genicam-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let p = dir.join(name);
    std::fs::write(&p, body).expect("config");
    p
}

const INTRINSICS_640: &str =
    "[intrinsics]\nkx = 800.0\nky = 800.0\nu0 = 320.0\nv0 = 240.0\nwidth = 640\nheight = 480\n";

#[test]
fn fake_genicam_camera_streams_frames_through_the_detector() {
    // One test function: the fake interface and Aravis's device list are process-global.
    let cfg = config(
        "ok.toml",
        &format!(
            "source = \"genicam\"\n{INTRINSICS_640}[genicam]\ncamera = \"Fake_1\"\nfake_interface = true\nwidth_px = 640\nheight_px = 480\nexposure_us = 2000.0\ntimeout_ms = 3000.0\n"
        ),
    );
    let s = load_settings(&cfg).expect("valid config");
    {
        let mut src = open_source(&s, None).expect("the fake camera opens");
        assert_eq!(src.name(), "genicam");
        let mut last = 0;
        for _ in 0..3 {
            let t0 = ipc_types::ipc::monotonic_ns();
            let f = src.next_frame(None, t0).expect("a frame");
            assert_eq!(f.point_count, 4);
            // A gradient, no pattern.
            assert_eq!(f.status(), Some(FrameStatus::Lost), "{f:?}");
            assert_eq!(f.valid_count(), 0);
            assert!(f.capture_ns >= t0 && f.capture_ns <= f.detect_ns && f.capture_ns > last);
            last = f.capture_ns;
        }
    }
    // The camera's 640 × 480 region against 1626 × 1238 intrinsics: every frame refused.
    let cfg = config(
        "mismatch.toml",
        "source = \"genicam\"\n[genicam]\ncamera = \"Fake_1\"\nfake_interface = true\nwidth_px = 640\nheight_px = 480\n",
    );
    let s = load_settings(&cfg).expect("valid config");
    let mut src = open_source(&s, None).expect("opens");
    match src.next_frame(None, 0) {
        Err(SourceError::Decode(m)) => assert!(m.contains("640x480"), "{m}"),
        other => panic!("a size mismatch must be a decode error: {other:?}"),
    }
    drop(src);
    let cfg = config(
        "missing.toml",
        "source = \"genicam\"\n[genicam]\ncamera = \"No-Such-Camera\"\nfake_interface = true\n",
    );
    let s = load_settings(&cfg).expect("valid config");
    assert!(matches!(open_source(&s, None), Err(SourceError::Device(_))));
    let cfg = config(
        "bad.toml",
        "source = \"genicam\"\n[genicam]\ngain_db = 99.0\n",
    );
    let e = load_settings(&cfg)
        .map(|_| ())
        .expect_err("gain out of range");
    assert!(e.to_string().contains("genicam.gain_db"), "{e}");
}
