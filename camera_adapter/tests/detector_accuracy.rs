//! Accuracy and robustness of the detector on rendered images with known ground truth.
//! Run with `--nocapture` to see the measured numbers (they are quoted in docs/DETECTOR.md).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

mod common;

use camera_adapter::detector::{
    Detection, Detector, DetectorConfig, Hints, SearchMode, Status, ThresholdMode,
};
use camera_adapter::render::{Lighting, Occluder, RenderOptions, Rendered, Target};
use common::renderer;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2};
use opencv::core::{CV_8UC1, CV_8UC3, Mat, Scalar};
use proptest::prelude::*;
use servo::camera::{Distortion, Intrinsics};

fn detector() -> Detector {
    Detector::new(
        Intrinsics::PAPER,
        Distortion::PAPER,
        DetectorConfig::default(),
    )
    .unwrap()
}

/// Target frame in the camera frame: translation (m), then roll/pitch/yaw (deg).
fn pose(t: [f64; 3], rpy_deg: [f64; 3]) -> Isometry3<f64> {
    let [r, p, y] = rpy_deg.map(f64::to_radians);
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_euler_angles(r, p, y),
    )
}

/// The paper-like 0.3 × 0.2 m pattern on a board with a 3 cm white margin.
fn target(iso: &Isometry3<f64>) -> Target {
    Target::rectangle(iso, 0.3, 0.2, Some(0.03))
}

/// Realistic poses: 0.5–0.7 m, tilted up to 12°, a little in-plane rotation; the first is
/// close to the paper's Table I view (the pattern fills most of the image).
fn poses() -> Vec<Isometry3<f64>> {
    vec![
        pose([0.0, 0.01, 0.5], [0.0, 0.0, 0.0]),
        pose([0.01, 0.0, 0.52], [8.0, -6.0, 2.0]),
        pose([-0.02, 0.015, 0.55], [-10.0, 5.0, -4.0]),
        pose([0.03, -0.02, 0.6], [5.0, 12.0, 6.0]),
        pose([-0.03, 0.02, 0.7], [-6.0, -9.0, -7.0]),
        pose([0.0, 0.0, 0.65], [12.0, 3.0, 10.0]),
    ]
}

fn noisy(seed: u64) -> RenderOptions {
    RenderOptions::camera(1.5, 5.0, seed)
}

fn detect(d: &mut Detector, img: &Rendered) -> Detection {
    d.detect(&img.image.as_mat().unwrap()).unwrap()
}

/// Per-corner pixel errors, detected order against the truth's order.
fn errors(det: &Detection, truth: &Rendered) -> [f64; 4] {
    std::array::from_fn(|i| (det.corners_px[i] - truth.corners_px[i]).norm())
}

/// Runs `opts(seed)` over all poses and asserts each is Ok and the corner error's mean and
/// max (px) are within the limits.
fn assert_accuracy(
    label: &str,
    config: DetectorConfig,
    opts: impl Fn(u64) -> RenderOptions,
    mean_limit_px: f64,
    max_limit_px: f64,
) {
    let mut d = Detector::new(Intrinsics::PAPER, Distortion::PAPER, config).unwrap();
    let mut all = Vec::new();
    for (k, iso) in poses().iter().enumerate() {
        let img = renderer()
            .render(&target(iso), &opts(100 + k as u64))
            .unwrap();
        let det = detect(&mut d, &img);
        assert_eq!(
            det.status,
            Status::Ok,
            "{label}: pose {k} not found: {det:?}"
        );
        let e = errors(&det, &img);
        eprintln!("{label}: pose {k}: errors px {e:.3?}");
        all.extend(e);
    }
    let (mean, max) = common::mean_max(label, &all);
    assert!(mean <= mean_limit_px, "{label}: mean {mean}");
    assert!(max <= max_limit_px, "{label}: max {max}");
}

/// [`noisy`] under a lighting gradient, with clutter.
fn lit(min_gain: f64, angle_rad: f64, clutter: usize) -> impl Fn(u64) -> RenderOptions {
    move |seed| RenderOptions {
        lighting: Some(Lighting {
            min_gain,
            angle_rad,
        }),
        clutter,
        ..noisy(seed)
    }
}

#[test]
fn accuracy_blur_1_5_noise_5() {
    assert_accuracy(
        "blur1.5+noise5",
        DetectorConfig::default(),
        noisy,
        0.25,
        0.5,
    );
}

#[test]
fn accuracy_with_lighting_gradient_and_clutter() {
    let opts = lit(0.55, 0.6, 30);
    assert_accuracy(
        "lighting+clutter",
        DetectorConfig::default(),
        opts,
        0.3,
        0.6,
    );
}

#[test]
fn accuracy_adaptive_threshold_under_strong_gradient() {
    let opts = lit(0.35, 2.0, 20);
    let config = DetectorConfig {
        threshold: ThresholdMode::Adaptive {
            block_size: 51,
            c: 10.0,
        },
        ..DetectorConfig::default()
    };
    assert_accuracy("adaptive+gradient0.35", config, opts, 0.3, 0.6);
}

#[test]
fn normalized_output_matches_true_undistorted_corners() {
    let mut d = detector();
    let mut worst: f64 = 0.0;
    for (k, iso) in poses().iter().enumerate().take(3) {
        let img = renderer()
            .render(&target(iso), &noisy(200 + k as u64))
            .unwrap();
        let det = detect(&mut d, &img);
        assert_eq!(det.status, Status::Ok);
        for i in 0..4 {
            let e = (det.normalized[i] - img.corners_normalized[i]).norm();
            worst = worst.max(e);
            assert!(e <= 1e-3, "pose {k} corner {i}: {e}");
        }
    }
    eprintln!(
        "normalized: max error {worst:.2e} (≈ {:.3} px)",
        worst * 1900.0
    );
}

#[test]
fn lost_when_pattern_out_of_view() {
    let mut d = detector();
    // Pattern entirely to the right of the image; the board edge is partly visible.
    let img = renderer()
        .render(&target(&pose([0.55, 0.0, 0.5], [0.0; 3])), &noisy(1))
        .unwrap();
    assert!(img.in_image.iter().all(|&v| !v));
    let det = detect(&mut d, &img);
    assert_eq!(det.status, Status::Lost, "{det:?}");
    assert!(det.corners_px.iter().all(|c| c.x.is_nan()));
    // Blank and noise-only frames.
    let white = Mat::new_rows_cols_with_default(1238, 1626, CV_8UC1, Scalar::all(200.0)).unwrap();
    assert_eq!(d.detect(&white).unwrap().status, Status::Lost);
    let blank = renderer()
        .render(
            &Target {
                pattern: target(&pose([3.0, 0.0, 0.5], [0.0; 3])).pattern,
                board: None,
            },
            &noisy(2),
        )
        .unwrap();
    assert_eq!(detect(&mut d, &blank).status, Status::Lost);
}

/// A corner is never reported valid unless it is where the truth says.
fn assert_no_guess(det: &Detection, img: &Rendered, label: &str) {
    for i in 0..4 {
        if det.valid[i] {
            let e = (0..4)
                .map(|j| (det.corners_px[i] - img.corners_px[j]).norm())
                .fold(f64::MAX, f64::min);
            assert!(
                e < 0.5,
                "{label}: valid corner {i} is {e} px from any true corner"
            );
        } else {
            assert!(det.corners_px[i].x.is_nan() && det.normalized[i].x.is_nan());
        }
    }
}

#[test]
fn partial_or_lost_when_a_corner_is_occluded() {
    let mut d = detector();
    let iso = poses()[1];
    let clean = renderer().render(&target(&iso), &noisy(3)).unwrap();
    for (which, level, radius) in [
        (2usize, 215.0, 30.0),
        (0, 120.0, 25.0),
        (3, 30.0, 20.0),
        (1, 215.0, 12.0),
    ] {
        let c = clean.corners_px[which];
        let opts = RenderOptions {
            occluders: vec![Occluder::Disc {
                center_px: c + Vector2::new(4.0, -3.0),
                radius_px: radius,
                level,
            }],
            ..noisy(3)
        };
        let img = renderer().render(&target(&iso), &opts).unwrap();
        assert!(img.occluded[which]);
        let det = detect(&mut d, &img);
        eprintln!(
            "occluded corner {which} (level {level}, r {radius}): {:?} valid {:?}",
            det.status, det.valid
        );
        assert_ne!(
            det.status,
            Status::Ok,
            "corner {which} occluded but reported Ok"
        );
        assert_no_guess(&det, &img, "occlusion");
        // The default order is the truth's order for this pose.
        assert!(!det.valid[which], "occluded corner {which} reported valid");
    }
}

#[test]
fn partial_or_lost_when_a_corner_is_at_or_past_the_border() {
    let mut d = detector();
    let at = |dx: f64| pose([dx, 0.0, 0.5], [0.0, 0.0, 1.0]);
    // Slide the pattern left until its top-left corner is at the wanted column.
    let dx_for = |u: f64| {
        let mut dx = 0.0;
        while renderer()
            .project_px(&Target::rectangle(&at(dx), 0.3, 0.2, None).pattern[0])
            .unwrap()
            .x
            > u
        {
            dx -= 0.0002;
        }
        dx
    };
    for (u, label) in [
        (3.0, "3 px from the border"),
        (0.0, "on the border"),
        (-30.0, "past the border"),
    ] {
        let img = renderer()
            .render(
                &Target::rectangle(&at(dx_for(u)), 0.3, 0.2, None),
                &noisy(4),
            )
            .unwrap();
        let det = detect(&mut d, &img);
        eprintln!(
            "{label}: true corner 0 {:.1?} -> {:?} valid {:?}",
            img.corners_px[0], det.status, det.valid
        );
        assert_ne!(det.status, Status::Ok, "{label}");
        assert!(!det.valid[0], "{label}");
        assert_no_guess(&det, &img, label);
    }
}

#[test]
fn order_stable_over_45_degree_in_plane_rotation() {
    let mut d = detector();
    let mut first = None;
    let mut modes = Vec::new();
    for step in 0..=15u32 {
        let yaw = 3.0 * f64::from(step);
        let img = renderer()
            .render(
                &target(&pose([0.0, 0.01, 0.6], [0.0, 0.0, yaw])),
                &noisy(step.into()),
            )
            .unwrap();
        let m = img.image.as_mat().unwrap();
        let det = d.track(&m).unwrap();
        assert_eq!(det.status, Status::Ok, "yaw {yaw}");
        let e = errors(&det, &img);
        assert!(
            e.iter().all(|&x| x < 0.5),
            "yaw {yaw}: order flipped or inaccurate: {e:.2?}"
        );
        modes.push(det.mode);
        first.get_or_insert(det);
    }
    // 3° moves the corners ~30 px, beyond the edge band: most frames use the ROI search.
    eprintln!("45° rotation modes: {modes:?}");
    // Without a reference: top-left first, then clockwise in the image.
    let f = first.unwrap();
    let c = f.corners_px;
    assert!(
        c[0].x < c[1].x && c[1].y < c[2].y && c[2].x > c[3].x && c[3].y > c[0].y,
        "{c:?}"
    );
}

#[test]
fn order_follows_a_reference_by_cyclic_rotation() {
    let mut d = detector();
    let img = renderer().render(&target(&poses()[2]), &noisy(5)).unwrap();
    let t = img.corners_px;
    // Desired features listed starting from the true bottom-right corner.
    let reference = [t[2], t[3], t[0], t[1]].map(|p| p + Vector2::new(30.0, -20.0));
    let hints = Hints {
        previous: None,
        order_reference: Some(reference),
    };
    let det = d.detect_with(&img.image.as_mat().unwrap(), &hints).unwrap();
    assert_eq!(det.status, Status::Ok);
    for (got, want) in det.corners_px.iter().zip(&reference) {
        assert!((got - want + Vector2::new(30.0, -20.0)).norm() < 0.5);
    }
}

/// Tracks the pattern moving along x through `xs` (m, 0.6 m away, slightly tilted): every
/// frame must be `Ok` within 0.5 px; returns the stage of each frame.
fn track_modes(d: &mut Detector, xs: &[f64]) -> Vec<SearchMode> {
    let mut modes = Vec::new();
    for (k, x) in xs.iter().enumerate() {
        let img = renderer()
            .render(
                &target(&pose([*x, 0.0, 0.6], [3.0, -2.0, 1.0])),
                &noisy(k as u64),
            )
            .unwrap();
        let det = d.track(&img.image.as_mat().unwrap()).unwrap();
        assert_eq!(det.status, Status::Ok, "frame {k}");
        assert!(errors(&det, &img).iter().all(|&e| e < 0.5), "frame {k}");
        modes.push(det.mode);
    }
    modes
}

#[test]
fn tracking_uses_the_edge_band_and_falls_back_on_a_jump() {
    let modes = track_modes(&mut detector(), &[0.0, 0.002, 0.004, 0.006, 0.06, 0.062]);
    eprintln!("tracking modes: {modes:?}");
    assert_eq!(modes[0], SearchMode::FullFrame);
    assert!(modes[1..4].iter().all(|&m| m == SearchMode::Track));
    // A 0.054 m jump (~170 px) is beyond the edge band: the ROI search takes over.
    assert_ne!(modes[4], SearchMode::Track);
    assert_eq!(modes[5], SearchMode::Track);
}

#[test]
fn first_stage_skips_the_earlier_tracking_stages() {
    // The same small motion every stage could track; the configured first stage decides.
    for first in [SearchMode::Track, SearchMode::Roi, SearchMode::FullFrame] {
        let mut d = Detector::new(
            Intrinsics::PAPER,
            Distortion::PAPER,
            DetectorConfig {
                first_stage: first,
                ..DetectorConfig::default()
            },
        )
        .unwrap();
        let modes = track_modes(&mut d, &[0.0, 0.002, 0.004]);
        assert_eq!(modes, [SearchMode::FullFrame, first, first], "{first:?}");
    }
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let mut d = detector();
    assert!(d.detect(&Mat::default()).is_err());
    let color = Mat::new_rows_cols_with_default(1238, 1626, CV_8UC3, Scalar::all(0.0)).unwrap();
    assert!(d.detect(&color).is_err());
    let small = Mat::new_rows_cols_with_default(100, 100, CV_8UC1, Scalar::all(0.0)).unwrap();
    assert!(d.detect(&small).is_err());
    assert!(
        Detector::new(
            Intrinsics::PAPER,
            Distortion::PAPER,
            DetectorConfig {
                coarse_levels: 9,
                ..DetectorConfig::default()
            }
        )
        .is_err()
    );
    let img = renderer().render(&target(&poses()[0]), &noisy(6)).unwrap();
    let m = img.image.as_mat().unwrap();
    let nan = Vector2::new(f64::NAN, 0.0);
    let far = Vector2::new(1e12, -1e12);
    for prev in [[nan; 4], [far; 4], [Vector2::zeros(); 4]] {
        let det = d
            .detect_with(
                &m,
                &Hints {
                    previous: Some(prev),
                    order_reference: Some(prev),
                },
            )
            .unwrap();
        assert_eq!(det.status, Status::Ok);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]
    /// Arbitrary rectangles, levels and hints: any outcome but a panic, and nothing invalid
    /// reported as valid.
    #[test]
    fn arbitrary_scenes_never_panic(
        x in -0.3f64..0.3, y in -0.25f64..0.25, z in 0.25f64..2.0,
        roll in -60.0f64..60.0, yaw in -180.0f64..180.0,
        dark in 0.0f64..255.0, bright in 0.0f64..255.0,
        hx in -500.0f64..2000.0, hy in -500.0f64..1500.0,
    ) {
        let iso = pose([x, y, z], [roll, 0.0, yaw]);
        let tgt = Target::rectangle(&iso, 0.3, 0.2, Some(0.02));
        let opts = RenderOptions { pattern_level: dark, board_level: bright, supersample: 2, ..noisy(7) };
        if let Ok(img) = renderer().render(&tgt, &opts) {
            let mut d = detector();
            let hint = Vector2::new(hx, hy);
            let prev = [hint, hint + Vector2::new(300.0, 0.0), hint + Vector2::new(300.0, 200.0), hint + Vector2::new(0.0, 200.0)];
            let m = img.image.as_mat().unwrap();
            let det = d.detect_with(&m, &Hints { previous: Some(prev), order_reference: None }).unwrap();
            if bright - dark > 60.0 {
                // Only a clear image may be judged against the truth.
                for i in 0..4 {
                    if det.valid[i] {
                        let e = (0..4).map(|j| (det.corners_px[i] - img.corners_px[j]).norm()).fold(f64::MAX, f64::min);
                        prop_assert!(e < 1.0, "valid corner {} is {} px off", i, e);
                    }
                }
            }
        }
    }
}
