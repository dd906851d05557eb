//! In-process closed loop (`controller::sim`: the daemon's state machine against the simulated
//! plant): every law converges from a 30° / 100 mm offset with every feature inside the image
//! at every step.

use controller::sim::{self, DepthSource, Outcome, SimConfig};
use nalgebra::Vector3;
use servo::depth::DepthConfig;
use servo::sim::{Scene, offset_pose};
use servo::{InteractionChoice, Law, LawKind, ServoConfig, TranslationTerm};

/// A 0.2 × 0.14 m pattern at 0.6 m: it fills a third of the image, leaving room to rotate.
fn scene() -> Scene {
    Scene::rectangle(0.2, 0.14, 0.6)
}

fn laws() -> [(&'static str, Law); 3] {
    let base = Law::default();
    [
        (
            "traditional",
            Law {
                kind: LawKind::Traditional,
                ..base
            },
        ),
        (
            "rotational-compensation/full",
            Law {
                kind: LawKind::RotationalCompensation,
                translation_term: TranslationTerm::Full,
                ..base
            },
        ),
        (
            "rotational-compensation/translation-only",
            Law {
                kind: LawKind::RotationalCompensation,
                translation_term: TranslationTerm::TranslationOnly,
                ..base
            },
        ),
    ]
}

/// 30° about tilted axes and 100 mm of translation, pivoting about the pattern; each starts
/// with every corner inside the image.
fn offsets() -> Vec<nalgebra::Isometry3<f64>> {
    let a = 30f64.to_radians();
    let cases = [
        (
            Vector3::new(0.3, 0.4, 1.0),
            Vector3::new(-0.07, 0.04, -0.06),
        ),
        (
            Vector3::new(-0.5, 0.2, 0.8),
            Vector3::new(-0.03, -0.03, -0.09),
        ),
        (Vector3::new(0.2, -0.6, 0.7), Vector3::new(0.03, 0.03, 0.09)),
        (
            Vector3::new(0.3, 0.4, 1.0),
            Vector3::new(0.07, -0.04, -0.06),
        ),
    ];
    cases
        .iter()
        .map(|(ax, t)| offset_pose(ax.normalize() * a, t.normalize() * 0.1, 0.6))
        .collect()
}

fn check(depth: DepthSource, noise_px: f64) {
    let scene = scene();
    for (name, law) in laws() {
        for (i, pose) in offsets().into_iter().enumerate() {
            let start = scene.view(&pose).unwrap_or_else(|| panic!("in front"));
            assert!(scene.in_view(&start.0), "offset {i} must start in view");
            let cfg = SimConfig {
                servo: ServoConfig {
                    law,
                    ..ServoConfig::default()
                },
                depth,
                noise_px,
                max_steps: 150,
                seed: i as u64,
                execution: None,
            };
            let run = sim::run(&scene, pose, &cfg);
            assert_eq!(
                run.outcome,
                Outcome::Converged,
                "{name}, offset {i}: {:?}",
                run.outcome
            );
            assert!(run.features_in_view_every_step, "{name}, offset {i}");
            // The monitor bound at the start: 30° cannot be done in 5° steps.
            assert!(run.records.iter().any(|r| r.limited), "{name}, offset {i}");
            for r in &run.records {
                let lim = 5f64.to_radians() * (1.0 + 1e-9);
                assert!(r.increment.rotation.amax() <= lim, "{name} step {}", r.step);
                assert!(r.increment.translation.amax() <= 0.2 * (1.0 + 1e-9));
            }
            let t = run.final_pose.translation.vector.norm();
            let ang = run.final_pose.rotation.angle().to_degrees();
            // The paper's threshold (0.02 ≈ 38 px) leaves centimetres and degrees of pose error.
            assert!(t < 0.08 && ang < 8.0, "{name}, offset {i}: {t} m, {ang}°");
        }
    }
}

#[test]
fn every_law_converges_with_true_depths() {
    check(DepthSource::True, 0.0);
}

#[test]
fn a_tight_threshold_reaches_the_desired_pose() {
    let scene = scene();
    for (name, law) in laws() {
        let mut servo = ServoConfig {
            law,
            ..ServoConfig::default()
        };
        servo.convergence.threshold = 1e-4;
        let cfg = SimConfig {
            servo,
            depth: DepthSource::True,
            ..SimConfig::default()
        };
        let run = sim::run(&scene, offsets()[0], &cfg);
        assert!(run.converged(), "{name}: {:?}", run.outcome);
        let t = run.final_pose.translation.vector.norm();
        let ang = run.final_pose.rotation.angle().to_degrees();
        assert!(t < 5e-4 && ang < 0.05, "{name}: {t} m, {ang}°");
    }
}

#[test]
fn every_law_converges_with_estimated_depths_and_noise() {
    check(DepthSource::Estimated(DepthConfig::default()), 0.3);
}

#[test]
fn every_interaction_choice_converges() {
    let scene = scene();
    for interaction in [
        InteractionChoice::Current,
        InteractionChoice::Desired,
        InteractionChoice::Mean,
    ] {
        for (name, law) in laws() {
            let law = Law { interaction, ..law };
            let cfg = SimConfig {
                servo: ServoConfig {
                    law,
                    ..ServoConfig::default()
                },
                depth: DepthSource::True,
                ..SimConfig::default()
            };
            let run = sim::run(&scene, offsets()[0], &cfg);
            assert!(
                run.converged(),
                "{name} / {interaction:?}: {:?}",
                run.outcome
            );
        }
    }
}

#[test]
fn leaving_the_image_is_detected() {
    // Unmonitored traditional law with a wrong (tiny) constant depth overshoots wildly.
    let scene = scene();
    let law = Law {
        kind: LawKind::Traditional,
        ..Law::default()
    };
    let cfg = SimConfig {
        servo: ServoConfig {
            law,
            lambda: 1.0,
            monitor: None,
            ..ServoConfig::default()
        },
        depth: DepthSource::Constant(0.05),
        ..SimConfig::default()
    };
    let run = sim::run(&scene, offsets()[0], &cfg);
    assert!(
        matches!(run.outcome, Outcome::LeftImage | Outcome::BehindCamera),
        "{:?}",
        run.outcome
    );
    assert!(!run.features_in_view_every_step);
}
