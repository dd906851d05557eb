//! The image sources behind `FrameSource`, built from camera.toml text exactly as vs-camera
//! builds them: `files` (directory and glob, bad files reported, end of stream, looping),
//! `video` (an MJPG AVI written with OpenCV's VideoWriter), `v4l2` (a missing device is an
//! open error), and the configuration errors.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::{Path, PathBuf};
use std::time::Duration;

use camera_adapter::config::{load_settings, open_source};
use camera_adapter::render::{RenderOptions, Renderer, Target};
use camera_adapter::source::{FrameSource, SourceError};
use ipc_types::{FeatureFrame, FrameStatus};
use nalgebra::{Isometry3, Vector2, Vector3};
use opencv::core::{Mat, Size};
use opencv::prelude::{VideoWriterTrait, VideoWriterTraitConst};
use opencv::videoio::VideoWriter;
use servo::camera::{Distortion, Intrinsics};

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vservo-src-{}-{name}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// Renders the 0.3 × 0.2 m pattern 0.6 m away, shifted by `dx` m; returns the image and the
/// true corners (top-left first, clockwise: the detector's default order for these poses).
fn render(dx: f64) -> (camera_adapter::render::GrayImage, [Vector2<f64>; 4]) {
    let r = Renderer::new(Intrinsics::PAPER, Distortion::PAPER).expect("renderer");
    let pose = Isometry3::new(Vector3::new(dx, 0.0, 0.6), Vector3::z() * 0.05);
    let opts = RenderOptions::camera(1.5, 2.0, 3);
    let out = r
        .render(&Target::rectangle(&pose, 0.3, 0.2, Some(0.03)), &opts)
        .expect("render");
    (out.image, out.corners_px)
}

fn write_config(dir: &Path, body: &str) -> PathBuf {
    let p = dir.join("camera.toml");
    std::fs::write(&p, body).expect("config");
    p
}

/// Writes `body` as the config in `dir` and opens its source.
fn open(dir: &Path, body: &str) -> Box<dyn FrameSource> {
    let s = load_settings(&write_config(dir, body)).expect("valid config");
    open_source(&s, None).expect("source opens")
}

fn assert_corners(f: &FeatureFrame, truth: &[Vector2<f64>; 4], tol_px: f64) {
    assert_eq!(f.status(), Some(FrameStatus::Ok), "{f:?}");
    assert_eq!(f.point_count, 4);
    for (k, t) in truth.iter().enumerate() {
        let p = f.pixels[k];
        let err = ((p[0] - t.x).powi(2) + (p[1] - t.y).powi(2)).sqrt();
        assert!(err < tol_px, "corner {k}: {p:?} vs {t:?} ({err:.3} px)");
    }
    assert!(f.capture_ns <= f.detect_ns);
}

#[test]
fn files_source_replays_in_name_order_reports_bad_files_and_ends() {
    let dir = temp_dir("files");
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).expect("dir");
    let shifts = [-0.02, 0.0, 0.02];
    let mut truth = Vec::new();
    for (i, dx) in shifts.iter().enumerate() {
        let (img, t) = render(*dx);
        // Names sort as 000, 001, 003: the broken one sits between.
        let n = if i == 2 { 3 } else { i };
        img.save(frames.join(format!("{n:03}.png")).to_str().expect("utf-8"))
            .expect("png");
        truth.push(t);
    }
    std::fs::write(frames.join("002.png"), b"this is not a PNG").expect("write");
    std::fs::write(frames.join("notes.txt"), b"ignored: not an image").expect("write");

    let mut src = open(
        &dir,
        "source = \"files\"\n[detector]\nblur_sigma_px = 1.5\n[files]\npath = \"frames\"\nrate_hz = 50.0\n",
    );
    assert_eq!(src.name(), "files");
    assert_eq!(src.frame_period(), Some(Duration::from_millis(20)));
    assert_corners(&src.next_frame(None, 1).expect("frame 0"), &truth[0], 0.2);
    assert_corners(&src.next_frame(None, 2).expect("frame 1"), &truth[1], 0.2);
    match src.next_frame(None, 3) {
        Err(SourceError::Decode(m)) => assert!(m.contains("002.png"), "{m}"),
        other => panic!("the broken file must be a decode error: {other:?}"),
    }
    assert_corners(&src.next_frame(None, 4).expect("frame 3"), &truth[2], 0.2);
    assert_eq!(
        src.next_frame(None, 5).map(|_| ()),
        Err(SourceError::EndOfStream)
    );

    // A glob, looping: after the last image the first comes again.
    let mut src = open(
        &dir,
        "source = \"files\"\n[files]\npath = \"frames/00[013].png\"\nloop = true\n",
    );
    for k in 0..3 {
        src.next_frame(None, k).expect("frame");
    }
    assert_corners(&src.next_frame(None, 9).expect("looped"), &truth[0], 0.2);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn video_source_reads_an_mjpg_avi_at_its_frame_rate_and_loops() {
    let dir = temp_dir("video");
    let path = dir.join("clip.avi");
    let i = Intrinsics::PAPER;
    let fourcc = VideoWriter::fourcc('M', 'J', 'P', 'G').expect("fourcc");
    let mut w = VideoWriter::new(
        path.to_str().expect("utf-8"),
        fourcc,
        10.0,
        Size::new(i.width as i32, i.height as i32),
        true,
    )
    .expect("writer");
    assert!(w.is_opened().expect("is_opened"), "no MJPG AVI writer");
    let mut truth = Vec::new();
    for dx in [-0.01, 0.0, 0.01] {
        let (img, t) = render(dx);
        let gray = img.as_mat().expect("mat");
        let mut bgr = Mat::default();
        opencv::imgproc::cvt_color_def(&gray, &mut bgr, opencv::imgproc::COLOR_GRAY2BGR)
            .expect("bgr");
        w.write(&bgr).expect("write frame");
        truth.push(t);
    }
    w.release().expect("close");
    drop(w);

    let mut src = open(
        &dir,
        "source = \"video\"\n[video]\npath = \"clip.avi\"\nloop = true\n",
    );
    assert_eq!(src.name(), "video");
    assert_eq!(src.frame_period(), Some(Duration::from_millis(100)));
    // JPEG compression costs some accuracy.
    for t in &truth {
        assert_corners(&src.next_frame(None, 1).expect("frame"), t, 0.5);
    }
    assert_corners(&src.next_frame(None, 2).expect("rewound"), &truth[0], 0.5);

    let mut src = open(
        &dir,
        "source = \"video\"\n[video]\npath = \"clip.avi\"\nrate_hz = 5.0\n",
    );
    assert_eq!(src.frame_period(), Some(Duration::from_millis(200)));
    for _ in 0..3 {
        src.next_frame(None, 1).expect("frame");
    }
    assert_eq!(
        src.next_frame(None, 2).map(|_| ()),
        Err(SourceError::EndOfStream)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_missing_v4l2_device_is_an_open_error() {
    let dir = temp_dir("v4l2");
    let cfg = write_config(
        &dir,
        "source = \"v4l2\"\n[v4l2]\ndevice = \"/dev/video-vservo-missing\"\nwidth_px = 1626\nheight_px = 1238\nexposure_us = 5000.0\n",
    );
    let s = load_settings(&cfg).expect("valid config");
    match open_source(&s, None) {
        Err(SourceError::Device(m)) => assert!(m.contains("V4L2"), "{m}"),
        Err(e) => panic!("wrong error {e}"),
        Ok(_) => panic!("a missing device must not open"),
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn detector_first_stage_is_read_from_the_config() {
    use camera_adapter::detector::SearchMode;
    let dir = temp_dir("stage");
    for (value, want) in [
        (None, SearchMode::Track),
        (Some("track"), SearchMode::Track),
        (Some("roi"), SearchMode::Roi),
        (Some("full-frame"), SearchMode::FullFrame),
    ] {
        let line = value.map_or(String::new(), |v| format!("first_stage = \"{v}\"\n"));
        let cfg = write_config(&dir, &format!("source = \"sim-image\"\n[detector]\n{line}"));
        let s = load_settings(&cfg).expect("valid config");
        assert_eq!(s.detector.first_stage, want, "{value:?}");
        match &s.source {
            camera_adapter::config::SourceSettings::SimImage(c) => {
                assert_eq!(c.detector.first_stage, want, "{value:?}");
            }
            other => panic!("{other:?}"),
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_source_configs_name_the_key() {
    let dir = temp_dir("bad");
    std::fs::write(dir.join("clip.avi"), b"x").expect("write");
    let cases = [
        ("source = \"webcam\"\n", "source"),
        ("source = \"files\"\n", "files"),
        (
            "source = \"files\"\n[files]\npath = \"nothing-here/*.png\"\n",
            "files.path",
        ),
        (
            "source = \"video\"\n[video]\npath = \"missing.avi\"\n",
            "video.path",
        ),
        (
            "source = \"video\"\n[video]\npath = \"clip.avi\"\nrate_hz = 5000.0\n",
            "video.rate_hz",
        ),
        (
            "source = \"v4l2\"\n[v4l2]\ndevice = \"video0\"\n",
            "v4l2.device",
        ),
        ("source = \"v4l2\"\n[v4l2]\ndevice = 999\n", "v4l2.device"),
        (
            "source = \"v4l2\"\n[v4l2]\ndevice = 0\nfourcc = \"MJPEG\"\n",
            "v4l2.fourcc",
        ),
        (
            "source = \"sim-image\"\n[sim_image]\nnoise_sigma_grey = -1.0\n",
            "sim_image.noise_sigma_grey",
        ),
        (
            "source = \"sim-image\"\n[sim_points]\ntarget_points_m = [[0,0,0],[1,0,0],[1,1,0],[0,1,0],[0.5,0.5,0]]\n",
            "sim_points.target_points_m",
        ),
        (
            "source = \"sim-image\"\n[detector]\ndesired_features = [[0.0, 0.0]]\n",
            "detector.desired_features",
        ),
        (
            "source = \"sim-image\"\n[detector]\ndesired_file = \"nope.toml\"\n",
            "detector.desired_file",
        ),
        (
            "source = \"sim-image\"\n[detector]\nthreshold = \"adaptive\"\nadaptive_block_px = 4\n",
            "detector.adaptive_block_px",
        ),
        (
            "source = \"sim-image\"\n[detector]\nfirst_stage = \"edge\"\n",
            "first_stage",
        ),
        (
            "source = \"sim-image\"\n[teach]\nee_rpy_deg = [0.0, 0.0, 0.0]\n",
            "teach.ee_translation_mm",
        ),
        (
            "source = \"sim-image\"\n[sim_image]\nblur_px = 1.0\n",
            "blur_px",
        ),
    ];
    for (body, key) in cases {
        let cfg = write_config(&dir, body);
        let e = match load_settings(&cfg) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("accepted: {body}"),
        };
        assert!(e.contains(key) && e.contains("camera.toml"), "{body}: {e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
