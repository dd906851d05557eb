//! The demo's in-process variant: the controller's state machine (the daemon's logic) against
//! the simulated plant, in this process (`controller::sim`), no daemons.

use anyhow::{Context, Result, bail};
use controller::sim::{self, DepthSource, SimConfig};
use nalgebra::{Isometry3, Vector3};
use servo::depth::DepthConfig;
use servo::sim::{Scene, offset_pose};
use servo::{Law, LawKind, ServoConfig, TranslationTerm};

use super::{DemoRun, DemoSummary, PoseError, print_table, write_summary};

/// The in-process starting pose: the camera backed off 0.25 m and turned 28° (mostly about the
/// optical axis, some tilt) from the desired pose, every corner in view.
pub fn initial_pose() -> Isometry3<f64> {
    let rot = Vector3::new(6.0f64, -8.0, 26.0).map(f64::to_radians);
    offset_pose(rot, Vector3::new(0.03, -0.02, -0.25), 0.6)
}

pub fn laws() -> [(&'static str, &'static str, Law); 3] {
    let base = Law::default();
    let law = |kind, translation_term| Law {
        kind,
        translation_term,
        ..base
    };
    [
        (
            "traditional",
            "-",
            law(LawKind::Traditional, TranslationTerm::Full),
        ),
        (
            "rotational-compensation",
            "full",
            law(LawKind::RotationalCompensation, TranslationTerm::Full),
        ),
        (
            "rotational-compensation",
            "translation-only",
            law(
                LawKind::RotationalCompensation,
                TranslationTerm::TranslationOnly,
            ),
        ),
    ]
}

/// The loop `vs-controller` ships: the default law, the monitor, the field-of-view guard and
/// the fine phase (controller.toml's defaults).
fn shipped_servo() -> ServoConfig {
    ServoConfig {
        law: Law {
            kind: LawKind::SHIPPED,
            ..Law::default()
        },
        fov: Some(servo::fov::FovGuard::PAPER),
        convergence: servo::convergence::Convergence {
            fine: Some(servo::convergence::FinePhase::from_px(
                servo::convergence::DEFAULT_FINE_THRESHOLD_PX,
                servo::camera::Intrinsics::PAPER.pixel_in_normalized(),
            )),
            ..servo::convergence::Convergence::default()
        },
        ..ServoConfig::default()
    }
}

fn pose_error(p: &Isometry3<f64>) -> ([f64; 3], [f64; 3]) {
    let t = p.translation.vector * 1e3;
    let r = p.rotation.scaled_axis().map(f64::to_degrees);
    ([t.x, t.y, t.z], [r.x, r.y, r.z])
}

pub fn run() -> Result<()> {
    let scene = Scene::paper();
    let start = initial_pose();
    let (f0, _) = scene
        .view(&start)
        .context("initial pose puts the pattern behind the camera")?;
    if !scene.in_view(&f0) {
        bail!("the demo's initial pose must have every feature in view");
    }
    println!(
        "vservo demo (in-process simulation): paper camera (eq 13), Table I target at 0.6 m,\n\
         start {:.1}° and {:.0} mm from the desired pose, 5° / 200 mm per step, lambda 0.6,\n\
         depths from eq 4 after a probe motion, 0.3 px feature noise.\n",
        start.rotation.angle().to_degrees(),
        start.translation.vector.norm() * 1e3
    );
    let mut runs = Vec::new();
    // The shipped loop (controller.toml's defaults), then the classical and the paper's laws
    // from the same start; then all from 180° about the optical axis.
    let shipped = ("two-half-d (shipped)", "-", shipped_servo());
    let classical = laws().map(|(name, term, law)| {
        let servo = ServoConfig {
            law,
            ..ServoConfig::default()
        };
        (name, term, servo)
    });
    let half_turn = Isometry3::from_parts(
        nalgebra::Translation3::identity(),
        nalgebra::UnitQuaternion::from_scaled_axis(Vector3::z() * std::f64::consts::PI),
    );
    // Table I fills the image: its corners cannot turn 180° in place without leaving it (the
    // guard holds). The study's third-of-the-image pattern can.
    let small = Scene::rectangle(0.2, 0.14, 0.6);
    let what = ", 180° about the optical axis, 0.2 x 0.14 m pattern";
    let starts = std::iter::once(shipped)
        .chain(classical)
        .map(|l| (l, &scene, start, ""))
        .chain([
            (shipped, &small, half_turn, what),
            (classical[0], &small, half_turn, what),
        ]);
    for ((law_name, term, servo), scene, start, what) in starts {
        let cfg = SimConfig {
            servo,
            depth: DepthSource::Estimated(DepthConfig::default()),
            noise_px: 0.3,
            max_steps: 200,
            seed: 1,
            execution: None,
        };
        let run = sim::run(scene, start, &cfg);
        let (t, r) = pose_error(&run.final_pose);
        println!("== {law_name} (translation term: {term}){what} ==");
        print_table(&run.rows);
        println!(
            "  outcome {:?} after {} commands; final camera pose error \
             ({:.2} mm, {:.2} mm, {:.2} mm, {:.2}°, {:.2}°, {:.2}°)\n",
            run.outcome, run.commands, t[0], t[1], t[2], r[0], r[1], r[2]
        );
        runs.push(DemoRun {
            law: format!("{law_name}{what}"),
            translation_term: term.into(),
            converged: run.converged(),
            steps: run.commands as u64,
            final_pose_error: PoseError {
                translation_mm: t,
                rotation_deg: r,
            },
            features_in_view_every_step: run.features_in_view_every_step,
            mode: Some("in-process".into()),
            pids: None,
            messages: None,
        });
    }
    write_summary(&DemoSummary { runs })
}
