//! `controller::sim`: the daemon's state machine against the simulated plant, on a virtual
//! clock. Each test checks a path of the wiring: the paper's start, a hand-eye error reaching
//! the plant, the oracle and estimated depths reaching the law, and the machine's `max_steps`
//! fault and a law that refuses every frame ending the run with the matching outcome.

use controller::sim::{self, DepthSource, Outcome, SimConfig};
use nalgebra::{Isometry3, Vector3};
use servo::depth::DepthConfig;
use servo::handeye::HandEye;
use servo::sim::{Scene, executed, offset_pose};
use servo::{Features, ServoError};

/// The demo's and the study's paper start: 27.9° and 266 mm from the desired pose.
fn paper_start() -> Isometry3<f64> {
    let rot = Vector3::new(6.0f64, -8.0, 26.0).map(f64::to_radians);
    offset_pose(rot, Vector3::new(0.03, -0.02, -0.25), 0.6)
}

/// A 0.2 m × 0.14 m rectangle at 0.6 m in the desired view.
fn rectangle() -> Scene {
    Scene::rectangle(0.2, 0.14, 0.6)
}

/// A start rotated by `rot` (rotation vector, rad) and moved by `t` (m) from the desired pose,
/// about the target 0.6 m away ([`offset_pose`]).
fn start_at(rot: [f64; 3], t: [f64; 3]) -> Isometry3<f64> {
    offset_pose(Vector3::from(rot), Vector3::from(t), 0.6)
}

fn desired(scene: &Scene) -> Features {
    scene
        .view(&Isometry3::identity())
        .map_or_else(|| panic!("desired view"), |v| v.0)
}

#[test]
fn the_paper_start_converges_through_the_probe_and_the_monitor() {
    let scene = Scene::paper();
    let cfg = SimConfig {
        noise_px: 0.3,
        seed: 1,
        ..SimConfig::default()
    };
    let r = sim::run(&scene, paper_start(), &cfg);
    assert_eq!(r.outcome, Outcome::Converged);
    assert!(r.features_in_view_every_step);
    // One probe first (eq 4 needs it), then servo steps numbered by the machine.
    assert!(r.records[0].probe && r.records[0].step == 0);
    assert_eq!(r.records[0].increment, DepthConfig::default().probe);
    for (i, rec) in r.records.iter().enumerate().skip(1) {
        assert!(!rec.probe);
        assert_eq!(rec.step, i);
        assert_eq!(rec.depths.len(), 4);
    }
    assert_eq!(r.commands, r.records.len());
    // The summary rows are the machine's, one per servo step, as the daemon writes them.
    assert_eq!(r.rows.len(), r.records.len() - 1);
    for (row, rec) in r.rows.iter().zip(&r.records[1..]) {
        assert_eq!(row.step as usize, rec.step);
        assert_eq!(row.error, rec.error);
        assert_eq!(row.k, rec.k);
        assert_eq!(
            row.translation_m,
            <[f64; 3]>::from(rec.increment.translation)
        );
    }
    // 28° in 5° steps: the monitor bound at the start.
    assert!(r.records[1].limited && r.records[1].k > 1.0);
    // The machine stopped on a view below the threshold, with the hold that goes with it.
    let last = Features::from_slice(&r.final_features).unwrap_or_else(|e| panic!("{e}"));
    assert!(last.max_abs_error(&desired(&scene)) < 0.02);
    assert_eq!(r.holds, 1);
    // The virtual clock makes it reproducible.
    assert_eq!(r, sim::run(&scene, paper_start(), &cfg));
}

#[test]
fn a_hand_eye_error_moves_the_plant_as_the_robot_would_and_ibvs_still_converges() {
    let cal = HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
        .map_or_else(|e| panic!("paper hand-eye: {e}"), |h| h.m_ex);
    let delta = Isometry3::new(
        Vector3::new(1.0, 1.0, 1.0).normalize() * 5e-3,
        Vector3::new(1.0, -1.0, 1.0).normalize() * 1f64.to_radians(),
    );
    let err = cal.inverse() * (cal * delta);
    let scene = rectangle();
    let start = start_at([0.05, -0.1, 0.3], [0.02, -0.01, -0.1]);
    let cfg = SimConfig {
        execution: Some(err),
        ..SimConfig::default()
    };
    let r = sim::run(&scene, start, &cfg);
    assert_eq!(r.outcome, Outcome::Converged);
    // Every recorded motion went through the execution model.
    let mut pose = start;
    for rec in &r.records {
        pose *= executed(&rec.increment, Some(&err));
        let d = (rec.pose_after.translation.vector - pose.translation.vector).norm();
        assert!(d < 1e-12 && rec.pose_after.rotation.angle_to(&pose.rotation) < 1e-12);
    }
    // And it mattered: the probe did not land where it was commanded.
    let nominal = start * r.records[0].increment.exp();
    let off = (r.records[0].pose_after.translation.vector - nominal.translation.vector).norm();
    assert!(off > 1e-4, "{off}");
    let exact = sim::run(&scene, start, &SimConfig::default());
    assert_ne!(exact.final_pose, r.final_pose);
}

#[test]
fn the_oracle_gives_the_law_the_true_depths_and_needs_no_probe() {
    let scene = rectangle();
    let start = start_at([0.0, 0.2, 0.3], [0.0, 0.0, -0.15]);
    let cfg = SimConfig {
        depth: DepthSource::True,
        ..SimConfig::default()
    };
    let r = sim::run(&scene, start, &cfg);
    assert_eq!(r.outcome, Outcome::Converged);
    assert!(r.records.iter().all(|rec| !rec.probe));
    let mut before = start;
    for rec in &r.records {
        let truth = scene.view(&before).map_or_else(|| panic!("view"), |v| v.1);
        assert_eq!(rec.depths, truth.as_slice(), "step {}", rec.step);
        before = rec.pose_after;
    }
    // Retreating 0.15 m: the true depths the law saw changed from step to step.
    assert!(r.records.len() >= 2 && r.records[0].depths != r.records[1].depths);
}

#[test]
fn estimated_depths_come_from_the_probe() {
    let scene = rectangle();
    let start = start_at([0.0, 0.1, 0.0], [0.0, 0.0, -0.2]);
    let r = sim::run(&scene, start, &SimConfig::default());
    assert_eq!(r.outcome, Outcome::Converged);
    // Without noise, eq 4 after the probe gives the true depths at the first step's pose.
    let step1 = &r.records[1];
    let truth = scene
        .view(&r.records[0].pose_after)
        .map_or_else(|| panic!("view"), |v| v.1);
    for (z, t) in step1.depths.iter().zip(truth.as_slice()) {
        assert!((z - t).abs() < 1e-3 * t, "{z} vs {t}");
    }
    // A constant source is what the law gets instead.
    let cfg = SimConfig {
        depth: DepthSource::Constant(0.5),
        ..SimConfig::default()
    };
    let c = sim::run(&scene, start, &cfg);
    assert!(c.records.iter().all(|rec| rec.depths == [0.5; 4]));
}

#[test]
fn the_machines_max_steps_fault_is_a_step_limit() {
    let scene = rectangle();
    let cfg = SimConfig {
        max_steps: 2,
        ..SimConfig::default()
    };
    let r = sim::run(&scene, paper_start(), &cfg);
    assert_eq!(r.outcome, Outcome::StepLimit);
    // The probe and two steps, then the fault's hold.
    assert_eq!(r.commands, 3);
    assert_eq!(r.records.iter().filter(|rec| !rec.probe).count(), 2);
    assert_eq!(r.holds, 1);
    assert!(r.features_in_view_every_step);
}

#[test]
fn a_law_that_refuses_every_frame_ends_as_refused_with_its_reason() {
    let scene = rectangle();
    let mut cfg = SimConfig {
        depth: DepthSource::True,
        ..SimConfig::default()
    };
    // No interaction matrix is this well conditioned.
    cfg.servo.law.max_condition = 1.0 + 1e-6;
    let r = sim::run(&scene, paper_start(), &cfg);
    assert!(
        matches!(
            r.outcome,
            Outcome::Refused(ServoError::IllConditioned { .. })
        ),
        "{:?}",
        r.outcome
    );
    // The machine waited for a better frame, as the daemon does, for STALL_CYCLES frames:
    // nothing moved, nothing was held.
    assert_eq!((r.commands, r.holds), (0, 0));
    assert_eq!(r.final_pose, paper_start());
}
