//! Detector speed on a 1626 × 1238 rendered frame (blur σ 1.5 px, noise σ 5): full-frame
//! search, tracked detection, the ROI search alone, and OpenCV goodFeaturesToTrack as the
//! naive baseline; the marker detector (`kind = "aruco"`, always full frame) on an AprilTag
//! 36h11 marker (noise σ 2); plus the renderer itself and its optics blur against OpenCV's.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use camera_adapter::detector::aruco::{Dictionary, MarkerConfig, MarkerDetector};
use camera_adapter::detector::{Detector, DetectorConfig, Hints, SearchMode, Status};
use camera_adapter::render::blur::Blur;
use camera_adapter::render::marker::{Marker, MarkerScene};
use camera_adapter::render::{RenderOptions, RenderScratch, Renderer, Target};
use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::core::{Mat, Point2f, Size, Vector, no_array};
use opencv::imgproc;
use servo::camera::{Distortion, Intrinsics};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let renderer = Renderer::new(Intrinsics::PAPER, Distortion::PAPER).unwrap();
    let iso = Isometry3::from_parts(
        Translation3::new(0.01, 0.0, 0.52),
        UnitQuaternion::from_euler_angles(8f64.to_radians(), -6f64.to_radians(), 0.03),
    );
    let target = Target::rectangle(&iso, 0.3, 0.2, Some(0.03));
    let opts = RenderOptions::camera(1.5, 5.0, 1);
    let frame = renderer.render(&target, &opts).unwrap();
    let mat = frame.image.as_mat().unwrap();
    let mut det = Detector::new(
        Intrinsics::PAPER,
        Distortion::PAPER,
        DetectorConfig::default(),
    )
    .unwrap();

    let first = det.detect(&mat).unwrap();
    assert_eq!(first.status, Status::Ok);
    let tracked = Hints {
        previous: Some(first.corners_px),
        order_reference: None,
    };
    assert_eq!(
        det.detect_with(&mat, &tracked).unwrap().mode,
        SearchMode::Track
    );
    // A previous position 40 px off is outside the edge band: the ROI search runs.
    let moved = first
        .corners_px
        .map(|p| p + nalgebra::Vector2::new(40.0, 25.0));
    let roi = Hints {
        previous: Some(moved),
        order_reference: None,
    };
    assert_eq!(det.detect_with(&mat, &roi).unwrap().mode, SearchMode::Roi);

    let mut g = c.benchmark_group("detect_1626x1238");
    g.bench_function("full_frame", |b| {
        b.iter(|| black_box(det.detect(&mat).unwrap()));
    });
    g.bench_function("tracked_edge_band", |b| {
        b.iter(|| black_box(det.detect_with(&mat, &tracked).unwrap()));
    });
    g.bench_function("roi_search", |b| {
        b.iter(|| black_box(det.detect_with(&mat, &roi).unwrap()));
    });
    let mut corners: Vector<Point2f> = Vector::new();
    g.bench_function("good_features_to_track_baseline", |b| {
        b.iter(|| {
            imgproc::good_features_to_track(
                &mat,
                &mut corners,
                4,
                0.01,
                10.0,
                &no_array(),
                3,
                false,
                0.04,
            )
            .unwrap();
            black_box(corners.len())
        });
    });
    g.finish();

    // A 0.15 m marker at 0.6 m, tilted 20° (~480 px across), and the demo's view of the marker
    // stretched over the Table I quadrilateral (~1200 px across).
    let mut m = c.benchmark_group("detect_markers_1626x1238");
    let marker_opts = RenderOptions {
        noise_sigma: 2.0,
        ..opts.clone()
    };
    let tilted = Isometry3::from_parts(
        Translation3::new(0.02, -0.01, 0.6),
        UnitQuaternion::from_euler_angles(20f64.to_radians(), 0.0, 0.0),
    );
    let d = Dictionary::APRILTAG_36H11;
    let small = Marker::square(&tilted, d, 0, 0.15);
    let table_i = Marker {
        corners: [
            [-0.3442, -0.1831],
            [0.3331, -0.1916],
            [0.3359, 0.2154],
            [-0.3356, 0.2335],
        ]
        .map(|[x, y]| nalgebra::Point3::new(0.6 * x, 0.6 * y, 0.6)),
        ..small.clone()
    };
    for (name, marker) in [
        ("apriltag_36h11_480px", small),
        ("apriltag_36h11_table_i", table_i),
    ] {
        let scene = MarkerScene {
            markers: vec![marker],
            board: None,
        };
        let frame = renderer.render_markers(&scene, &marker_opts).unwrap();
        let mat = frame.image.as_mat().unwrap();
        let config = MarkerConfig::new(d, &[0], DetectorConfig::default()).unwrap();
        let mut det = MarkerDetector::new(Intrinsics::PAPER, Distortion::PAPER, config).unwrap();
        assert_eq!(det.detect(&mat).unwrap().status, Status::Ok, "{name}");
        m.bench_function(name, |b| {
            b.iter(|| black_box(det.detect(&mat).unwrap()));
        });
    }
    m.finish();

    let mut r = c.benchmark_group("render_1626x1238");
    r.sample_size(10);
    r.bench_function("blur_noise", |b| {
        b.iter(|| black_box(renderer.render(&target, &opts).unwrap()));
    });
    // What the sim-image camera does per frame: the same render into reused buffers.
    let mut scratch = RenderScratch::default();
    let mut image = vec![0u8; 1626 * 1238];
    r.bench_function("blur_noise_reused_buffers", |b| {
        b.iter(|| {
            let r = renderer.render_into(&target, &opts, &mut scratch, &mut image);
            black_box(r.unwrap())
        });
    });
    // The optics blur alone (σ 1.5 px on the float canvas, buffers reused as in the daemon):
    // the renderer's own, against OpenCV's GaussianBlur into a reused Mat.
    let (w, h) = (1626, 1238);
    let canvas: Vec<f32> = (0..w * h).map(|i| ((i * 7919) % 256) as f32).collect();
    let mut blur = Blur::default();
    let mut out = Vec::new();
    r.bench_function("blur_only", |b| {
        b.iter(|| blur.apply(black_box(&canvas), w, h, 1.5, &mut out));
    });
    let src = Mat::new_rows_cols_with_data(h as i32, w as i32, &canvas).unwrap();
    let mut dst = Mat::default();
    r.bench_function("opencv_gaussian_blur", |b| {
        b.iter(|| {
            let (s, k) = (Size::new(0, 0), opencv::core::BORDER_REPLICATE);
            imgproc::gaussian_blur(black_box(&src), &mut dst, s, 1.5, 1.5, k).unwrap();
        });
    });
    r.finish();
    let _ = Mat::default();
}

criterion_group!(benches, bench);
criterion_main!(benches);
