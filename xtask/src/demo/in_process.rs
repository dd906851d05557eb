//! The demo's in-process variant: the controller's state machine (the daemon's logic) against
//! the simulated plant, in this process (`controller::sim`), no daemons.

use anyhow::{Context, Result, bail};
use controller::sim::{self, DepthSource, SimConfig};
use nalgebra::{Isometry3, Vector3};
use servo::depth::DepthConfig;
use servo::sim::{Scene, offset_pose};
use servo::{Law, LawKind, ServoConfig, TranslationTerm};

use super::{DemoRun, DemoSummary, PoseError, Row, print_table, write_summary};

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
    for (law_name, term, law) in laws() {
        let cfg = SimConfig {
            servo: ServoConfig {
                law,
                ..ServoConfig::default()
            },
            depth: DepthSource::Estimated(DepthConfig::default()),
            noise_px: 0.3,
            max_steps: 200,
            seed: 1,
            execution: None,
        };
        let run = sim::run(&scene, start, &cfg);
        let (t, r) = pose_error(&run.final_pose);
        println!("== {law_name} (translation term: {term}) ==");
        let rows: Vec<Row> = run
            .records
            .iter()
            .map(|r| Row {
                label: if r.probe {
                    "probe".into()
                } else {
                    r.step.to_string()
                },
                error: r.error,
                translation_m: r.increment.translation.into(),
                rotation_rad: r.increment.rotation.into(),
                k: r.k,
                lambda: r.lambda,
            })
            .collect();
        print_table(&rows);
        println!(
            "  outcome {:?} after {} commands; final camera pose error \
             ({:.2} mm, {:.2} mm, {:.2} mm, {:.2}°, {:.2}°, {:.2}°)\n",
            run.outcome, run.commands, t[0], t[1], t[2], r[0], r[1], r[2]
        );
        runs.push(DemoRun {
            law: law_name.into(),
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
