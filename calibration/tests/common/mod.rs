//! Rendered board views with exact ground truth, for the calibration tests.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use calibration::NamedImage;
use calibration::board::{BoardDetector, BoardKind, BoardSpec};
use calibration::collect::CollectPlan;
use camera_adapter::detector::aruco::Dictionary;
use camera_adapter::render::board::RenderedBoard;
use camera_adapter::render::{RenderOptions, Renderer};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, MatTraitConst};
use servo::camera::{Distortion, Intrinsics};
use servo::handeye::HandEye;

/// 10 × 7 squares of 30 mm (9 × 6 inner corners).
pub fn chessboard() -> BoardDetector {
    BoardDetector::new(BoardSpec {
        kind: BoardKind::Chessboard,
        cols: 10,
        rows: 7,
        square_m: 0.03,
    })
    .unwrap()
}

/// 10 × 7 squares of 30 mm with 22 mm markers of `aruco_4x4_50`: [`charuco_args`].
pub fn charuco() -> BoardDetector {
    BoardDetector::new(BoardSpec {
        kind: BoardKind::Charuco {
            dictionary: Dictionary::from_name("aruco_4x4_50").unwrap(),
            marker_m: 0.022,
        },
        cols: 10,
        rows: 7,
        square_m: 0.03,
    })
    .unwrap()
}

/// The squares of [`chessboard`] and [`charuco`] (10 × 7 of 30 mm) as vs-calibrate's options.
const SQUARES_ARGS: [&str; 6] = ["--cols", "10", "--rows", "7", "--square-mm", "30"];

/// [`chessboard`] as vs-calibrate's options.
pub fn chessboard_args() -> Vec<&'static str> {
    [&["--board", "chessboard"][..], &SQUARES_ARGS].concat()
}

/// [`charuco`] as vs-calibrate's options.
pub fn charuco_args() -> Vec<&'static str> {
    let markers = ["--marker-mm", "22", "--dictionary", "aruco_4x4_50"];
    [&["--board", "charuco"][..], &SQUARES_ARGS, &markers].concat()
}

/// The paper's M_ex (eq 15), made a rotation.
pub fn true_m_ex() -> Isometry3<f64> {
    HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
        .unwrap()
        .m_ex
}

/// `poses` poses tilting and rolling up to 20° about a board 0.6 m ahead (the tests' plan).
pub fn plan(poses: usize) -> CollectPlan {
    CollectPlan {
        poses,
        board_distance_m: 0.6,
        max_tilt_rad: 20f64.to_radians(),
        max_roll_rad: 20f64.to_radians(),
    }
}

/// A start camera 0.6 m above the board, looking straight down.
pub fn start_camera() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.6, 0.0, 0.75),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    )
}

/// Corner errors (px) of `detector` against the renderer's truth over `views`: (mean, worst,
/// corners compared).
pub fn corner_errors(
    detector: &BoardDetector,
    views: &[(NamedImage, RenderedBoard)],
) -> (f64, f64, usize) {
    let (mut worst, mut sum, mut n): (f64, f64, usize) = (0.0, 0.0, 0);
    for (img, truth) in views {
        let found = detector.find(&img.image).unwrap().expect("board found");
        for (id, px) in found.ids.iter().zip(&found.image_px) {
            let t = truth.corners_px[*id as usize].unwrap();
            worst = worst.max((t - px).norm());
            sum += (t - px).norm();
            n += 1;
        }
    }
    (sum / n as f64, worst, n)
}

pub fn paper_renderer() -> Renderer {
    Renderer::new(Intrinsics::PAPER, Distortion::PAPER).unwrap()
}

/// Blur 1.0 px, noise 2 grey levels: a sharp but real-looking image.
pub fn options(seed: u64) -> RenderOptions {
    RenderOptions {
        supersample: 6,
        ..RenderOptions::camera(1.0, 2.0, seed)
    }
}

/// The board (`w × h` m) centred at `centre` (camera frame) turned by `tilt_x`, `tilt_y`
/// (deg, about the camera's x and y axes) and `roll` (deg, about its normal).
pub fn view(
    w: f64,
    h: f64,
    centre: [f64; 3],
    tilt_x: f64,
    tilt_y: f64,
    roll: f64,
) -> Isometry3<f64> {
    let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt_x.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), tilt_y.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll.to_radians());
    let c = Vector3::from(centre) - r * Vector3::new(w / 2.0, h / 2.0, 0.0);
    Isometry3::from_parts(Translation3::from(c), r)
}

/// Fifteen views: tilts up to 40° about varied axes, the board in different parts of the image.
pub fn calibration_views(w: f64, h: f64) -> Vec<Isometry3<f64>> {
    let spec: [([f64; 3], f64, f64, f64); 15] = [
        ([0.0, 0.0, 0.62], 0.0, 0.0, 0.0),
        ([0.0, 0.0, 0.70], 35.0, 0.0, 5.0),
        ([0.0, 0.0, 0.70], -35.0, 0.0, -5.0),
        ([0.0, 0.0, 0.70], 0.0, 35.0, 3.0),
        ([0.0, 0.0, 0.70], 0.0, -35.0, -3.0),
        ([-0.08, -0.06, 0.75], 25.0, 25.0, 10.0),
        ([0.08, -0.06, 0.75], 25.0, -25.0, -10.0),
        ([-0.08, 0.06, 0.75], -25.0, 25.0, 15.0),
        ([0.08, 0.06, 0.75], -25.0, -25.0, -15.0),
        ([-0.12, -0.09, 0.9], 15.0, 10.0, 30.0),
        ([0.12, -0.09, 0.9], -10.0, 15.0, -30.0),
        ([-0.12, 0.09, 0.9], 10.0, -15.0, 20.0),
        ([0.12, 0.09, 0.9], -15.0, -10.0, -20.0),
        ([0.0, 0.0, 0.8], 40.0, 10.0, 90.0),
        ([0.0, 0.0, 0.8], -10.0, 40.0, 45.0),
    ];
    spec.iter()
        .map(|&(c, tx, ty, r)| view(w, h, c, tx, ty, r))
        .collect()
}

pub fn named(name: &str, img: &camera_adapter::render::GrayImage) -> NamedImage {
    let m = img.as_mat().unwrap().try_clone().unwrap();
    assert_eq!(m.typ(), opencv::core::CV_8UC1);
    NamedImage {
        name: name.to_owned(),
        image: m,
    }
}

/// Renders `detector`'s board at every pose.
pub fn render_views(
    r: &Renderer,
    detector: &BoardDetector,
    poses: &[Isometry3<f64>],
    seed: u64,
) -> Vec<(NamedImage, RenderedBoard)> {
    let board = detector.render_board(0.02).unwrap();
    poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let out = r
                .render_board(&board, p, &options(seed + i as u64))
                .unwrap();
            (named(&format!("view{i:02}.png"), &out.image), out)
        })
        .collect()
}

/// The first `count` of the fifteen [`calibration_views`] of `detector`'s 0.3 × 0.21 m board,
/// rendered by the paper camera (seeds from `seed`).
pub fn paper_views(
    detector: &BoardDetector,
    count: usize,
    seed: u64,
) -> Vec<(NamedImage, RenderedBoard)> {
    let poses = calibration_views(0.3, 0.21);
    render_views(&paper_renderer(), detector, &poses[..count], seed)
}

pub fn blank(name: &str, w: i32, h: i32) -> NamedImage {
    NamedImage {
        name: name.to_owned(),
        image: Mat::new_rows_cols_with_default(h, w, opencv::core::CV_8UC1, 180.into()).unwrap(),
    }
}
