//! `calibration::intrinsics` on rendered boards with the paper's camera (eq 13–14): the targets
//! (fx, fy within 0.5 %, cx, cy within 2 px, rms < 0.3 px) and the refusals.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use calibration::CalibError;
use calibration::board::{BoardDetector, BoardKind, BoardSpec};
use calibration::intrinsics::{IntrinsicsResult, calibrate};
use nalgebra::Vector2;
use servo::camera::{Distortion, Intrinsics};

fn check_targets(label: &str, r: &IntrinsicsResult) {
    let p = Intrinsics::PAPER;
    let d = Distortion::PAPER;
    let (efx, efy) = ((r.fx / p.kx - 1.0) * 100.0, (r.fy / p.ky - 1.0) * 100.0);
    let (ecx, ecy) = (r.cx - p.u0, r.cy - p.v0);
    eprintln!(
        "{label}: fx {:.2} ({efx:+.3} %), fy {:.2} ({efy:+.3} %), cx {:.2} ({ecx:+.2} px), \
         cy {:.2} ({ecy:+.2} px), k1 {:.4} (true {}), k2 {:.4} ({}), p1 {:.5} ({}), p2 {:.5} ({}), \
         rms {:.3} px, {} images",
        r.fx,
        r.fy,
        r.cx,
        r.cy,
        r.k1,
        d.k1,
        r.k2,
        d.k2,
        r.p1,
        d.p1,
        r.p2,
        d.p2,
        r.rms_px,
        r.images_used
    );
    assert!(efx.abs() < 0.5 && efy.abs() < 0.5, "{label}: focal error");
    assert!(
        ecx.abs() < 2.0 && ecy.abs() < 2.0,
        "{label}: principal point error"
    );
    assert!(r.rms_px < 0.3, "{label}: rms {}", r.rms_px);
    assert_eq!((r.width, r.height), (p.width, p.height));
    // The lens model is recovered too: the distortion at the image corner within 1 px.
    let corner = p.normalize(Vector2::new(0.0, 0.0));
    let true_px = p.to_pixel(d.distort(corner));
    let got_px = r.intrinsics().to_pixel(r.distortion().distort(corner));
    assert!(
        (true_px - got_px).norm() < 1.0,
        "{label}: corner {true_px} vs {got_px}"
    );
}

#[test]
fn chessboard_views_give_the_paper_camera_within_the_targets() {
    let det = common::chessboard();
    let views = common::paper_views(&det, 15, 1);
    // Every corner the detector reports is where the renderer put it.
    let (_, worst, _) = common::corner_errors(&det, &views);
    eprintln!(
        "chessboard: worst corner error {worst:.3} px over {} views",
        views.len()
    );
    assert!(worst < 0.5, "worst corner error {worst}");
    let images: Vec<_> = views.into_iter().map(|(i, _)| i).collect();
    let result = calibrate(&det, &images).unwrap();
    assert!(result.images_rejected.is_empty());
    check_targets("chessboard", &result);
}

#[test]
fn charuco_views_give_the_paper_camera_within_the_targets() {
    let det = common::charuco();
    let views = common::paper_views(&det, 15, 100);
    let (mean, worst, n) = common::corner_errors(&det, &views);
    eprintln!("charuco: corner error mean {mean:.3} px, worst {worst:.3} px over {n} corners");
    // A wrong id would be a square (≥ 40 px) off.
    assert!(
        mean < 0.1 && worst < 0.5,
        "corner error mean {mean}, worst {worst}"
    );
    let images: Vec<_> = views.into_iter().map(|(i, _)| i).collect();
    let result = calibrate(&det, &images).unwrap();
    check_targets("charuco", &result);
}

#[test]
fn bad_sets_are_refused_with_the_reason() {
    let det = common::chessboard();
    let views = common::paper_views(&det, 6, 7);
    let mut images: Vec<_> = views.into_iter().map(|(i, _)| i).collect();

    let t0 = std::time::Instant::now();
    // Fewer than 5 usable: 4 boards and two blank images.
    let mut few: Vec<_> = images.drain(..4).collect();
    few.push(common::blank("blank1.png", 1626, 1238));
    few.push(common::blank("blank2.png", 1626, 1238));
    let e = calibrate(&det, &few).unwrap_err();
    assert!(
        matches!(
            &e,
            CalibError::TooFewImages {
                used: 4,
                needed: 5,
                ..
            }
        ),
        "{e}"
    );
    let msg = e.to_string();
    assert!(msg.contains("blank1.png: board not found"), "{msg}");

    eprintln!("few: {:?}", t0.elapsed());
    // Mixed sizes name the odd file.
    few.push(common::blank("small.png", 640, 480));
    let e = calibrate(&det, &few).unwrap_err();
    assert!(matches!(&e, CalibError::MixedSizes { .. }), "{e}");
    assert!(e.to_string().contains("small.png"), "{e}");

    eprintln!("mixed: {:?}", t0.elapsed());
    // The board in none: a board of another size is not this one.
    let other = BoardDetector::new(BoardSpec {
        kind: BoardKind::Chessboard,
        cols: 8,
        rows: 6,
        square_m: 0.03,
    })
    .unwrap();
    let e = calibrate(&other, &images).unwrap_err();
    assert!(
        matches!(e, CalibError::BoardNeverFound { images: 2 }),
        "{e}"
    );

    eprintln!("none: {:?}", t0.elapsed());
    // All views parallel: fronto-parallel boards at different places and distances.
    let parallel: Vec<_> = [
        [0.0, 0.0, 0.6],
        [-0.1, -0.08, 0.7],
        [0.1, -0.08, 0.8],
        [-0.1, 0.08, 0.9],
        [0.1, 0.08, 0.65],
        [0.0, 0.05, 0.75],
    ]
    .iter()
    .map(|&c| common::view(0.3, 0.21, c, 0.0, 0.0, 0.0))
    .collect();
    let views = common::render_views(&common::paper_renderer(), &det, &parallel, 20);
    let images: Vec<_> = views.into_iter().map(|(i, _)| i).collect();
    let e = calibrate(&det, &images).unwrap_err();
    assert!(matches!(&e, CalibError::Degenerate(_)), "{e}");
    assert!(e.to_string().contains("tilt the board"), "{e}");
}

#[test]
fn a_chessboard_turned_by_180_degrees_keeps_its_corner_order() {
    // cols + rows odd: the turned board is told apart by its black top-left square, so the
    // board pose (hand-eye) never flips.
    let r = common::paper_renderer();
    let det = common::chessboard();
    let poses = [
        common::view(0.3, 0.21, [0.0, 0.0, 0.7], 15.0, -10.0, 180.0),
        common::view(0.3, 0.21, [0.02, 0.01, 0.7], -20.0, 5.0, 170.0),
        common::view(0.3, 0.21, [0.0, 0.0, 0.7], 10.0, 20.0, -160.0),
    ];
    // A reversed order would put corners a board's width off.
    let (_, worst, n) = common::corner_errors(&det, &common::render_views(&r, &det, &poses, 50));
    assert!(
        worst < 0.5 && n == 3 * 54,
        "worst corner error {worst} px of {n}"
    );
}
