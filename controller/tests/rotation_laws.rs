//! The laws that take rotations about the optical axis up to 180° (issue 15), in the
//! in-process closed loop (the daemon's state machine against the simulated plant).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use controller::sim::{self, DepthSource, Outcome, SimConfig, SimRun};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use servo::convergence::{Convergence, FinePhase};
use servo::depth::DepthConfig;
use servo::fov::FovGuard;
use servo::sim::{Scene, offset_pose};
use servo::{Law, LawKind, ServoConfig};

fn scene() -> Scene {
    Scene::rectangle(0.2, 0.14, 0.6)
}

fn config(kind: LawKind, depth: DepthSource, seed: u64) -> SimConfig {
    let px = servo::camera::Intrinsics::PAPER.pixel_in_normalized();
    SimConfig {
        servo: ServoConfig {
            law: Law {
                kind,
                ..Law::default()
            },
            fov: Some(FovGuard::PAPER),
            convergence: Convergence {
                fine: Some(FinePhase::from_px(0.5, px)),
                ..Convergence::default()
            },
            ..ServoConfig::default()
        },
        depth,
        noise_px: 0.3,
        max_steps: 300,
        seed,
        execution: None,
    }
}

fn rotz(deg: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_scaled_axis(Vector3::z() * deg.to_radians()),
    )
}

fn rotation_deg(r: &SimRun) -> f64 {
    r.final_pose.rotation.angle().to_degrees()
}

fn translation_mm(r: &SimRun) -> f64 {
    r.final_pose.translation.vector.norm() * 1e3
}

/// The classical laws' failure (docs/STUDY.md): 180° about the optical axis. The 2½-D law takes
/// it along the geodesic: 36 steps of the monitor's 5°, no retreat, then the fine phase.
#[test]
fn two_half_d_takes_half_a_turn_about_the_optical_axis() {
    let scene = scene();
    let est = DepthSource::Estimated(DepthConfig::default());
    for (seed, deg) in [(1, 180.0), (2, -180.0), (3, 178.0), (4, -175.0)] {
        let r = sim::run(&scene, rotz(deg), &config(LawKind::TwoHalfD, est, seed));
        assert_eq!(r.outcome, Outcome::Converged, "{deg}°");
        assert!(r.features_in_view_every_step, "{deg}°");
        // 180° in steps of at most 5° (the monitor): at least 36 steps, and not many more.
        assert!(
            (36..=60).contains(&r.commands),
            "{deg}°: {} commands",
            r.commands
        );
        assert!(r.fine_steps > 0 && r.coarse_steps > 30, "{deg}°: {r:?}");
        for rec in &r.records {
            assert!(rec.increment.rotation.amax() <= 5f64.to_radians() * (1.0 + 1e-9));
        }
        // No retreat: the mean depth never exceeds the start's by more than 2 %.
        assert!(
            r.max_mean_depth < 0.6 * 1.02,
            "{deg}°: {}",
            r.max_mean_depth
        );
        assert!(
            translation_mm(&r) < 5.0 && rotation_deg(&r) < 0.5,
            "{deg}°: {r:?}"
        );
        // 0.5 px RMS, or ended on no improvement at the noise floor (0.3 px per coordinate).
        assert!(r.final_image_error_px < 1.0, "{}", r.final_image_error_px);
    }
}

/// A start depth wrong by ×0.3 or ×3 and no probe: the depths re-estimated from every executed
/// motion (eq 4, least squares) catch up within a few steps, for the laws that use them.
#[test]
fn depths_wrong_by_a_factor_of_three_catch_up_from_the_executed_motion() {
    let scene = scene();
    let pose = offset_pose(
        Vector3::new(0.3, 0.4, 1.0).normalize() * 30f64.to_radians(),
        Vector3::new(0.05, -0.03, -0.05),
        0.6,
    );
    for f in [0.3, 3.0] {
        let d = DepthSource::Tracked {
            start_m: 0.6 * f,
            config: DepthConfig::default(),
        };
        let r = sim::run(&scene, pose, &config(LawKind::Traditional, d, 3));
        assert_eq!(r.outcome, Outcome::Converged, "x{f}");
        // No probe: the first command is a servo step.
        assert!(!r.records[0].probe);
        // The first step used the guess; by the fourth the estimate is within 5 % of the truth.
        let first = r.records[0].depths[0];
        assert!((first - 0.6 * f).abs() < 1e-12, "{first}");
        let rec = &r.records[3];
        let before = r.records[2].pose_after;
        let truth = scene.view(&before).unwrap().1;
        for (z, t) in rec.depths.iter().zip(truth.as_slice()) {
            assert!((z - t).abs() / t < 0.05, "x{f}: {z} vs {t}");
        }
    }
}

/// The field-of-view guard: a law whose step would take the pattern out of the image is
/// scaled, then held, but never loses the view. Partitioned IBVS at 180° about the optical
/// axis drives the pattern toward the border (its x-y part fights the rotation).
#[test]
fn the_fov_guard_holds_instead_of_losing_the_view() {
    let scene = scene();
    let est = DepthSource::Estimated(DepthConfig::default());
    let r = sim::run(&scene, rotz(180.0), &config(LawKind::Partitioned, est, 1));
    assert!(
        matches!(
            r.outcome,
            Outcome::Refused(servo::ServoError::FieldOfView { .. }) | Outcome::Converged
        ),
        "{:?}",
        r.outcome
    );
    assert!(r.features_in_view_every_step);
    // Without the guard the same run loses the pattern.
    let mut cfg = config(LawKind::Partitioned, est, 1);
    cfg.servo.fov = None;
    let r = sim::run(&scene, rotz(180.0), &cfg);
    assert_eq!(r.outcome, Outcome::LeftImage);
}

/// Two phases: the paper's threshold ends the coarse phase, the fine one goes on to the
/// pixel threshold; without a fine phase the run stops at the paper's threshold, further away.
#[test]
fn the_fine_phase_goes_on_from_the_papers_threshold() {
    let scene = scene();
    let est = DepthSource::Estimated(DepthConfig::default());
    let pose = offset_pose(
        Vector3::new(-0.5, 0.2, 0.8).normalize() * 30f64.to_radians(),
        Vector3::new(-0.03, -0.03, -0.09),
        0.6,
    );
    let two = sim::run(&scene, pose, &config(LawKind::TwoHalfD, est, 5));
    let mut cfg = config(LawKind::TwoHalfD, est, 5);
    cfg.servo.convergence.fine = None;
    let one = sim::run(&scene, pose, &cfg);
    assert!(two.converged() && one.converged());
    assert_eq!(one.fine_steps, 0);
    assert!(two.fine_steps > 0);
    // The coarse phase is the same run up to the threshold.
    assert_eq!(two.coarse_steps, one.coarse_steps);
    assert!(two.final_image_error_px < one.final_image_error_px);
    assert!(
        translation_mm(&two) < translation_mm(&one),
        "{two:?} {one:?}"
    );
    // It ends on the averaged frames: the last frame as measured is at the noise (0.42 px RMS
    // for 0.3 px per coordinate).
    assert!(
        two.final_image_error_px < 1.0,
        "{}",
        two.final_image_error_px
    );
}
