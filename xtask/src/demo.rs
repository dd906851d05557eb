//! `cargo xtask demo`: the paper-like approach, run per law, with a per-step table.

use std::fmt::Write as _;

use anyhow::{Context, Result, bail};
use controller::depth::DepthConfig;
use controller::sim::{self, DepthSource, Scene, SimConfig, SimRun};
use controller::{Law, LawKind, ServoConfig, TranslationTerm};
use nalgebra::{Isometry3, Vector3};
use serde_json::json;

#[derive(clap::Args)]
pub struct DemoArgs {
    /// Run the servo loop in-process (no daemons).
    #[arg(long)]
    pub in_process: bool,
}

/// The demo's starting pose: the camera backed off 0.25 m and turned 28° (mostly about the
/// optical axis, some tilt) from the desired pose, every corner in view.
pub fn initial_pose() -> Isometry3<f64> {
    let rot = Vector3::new(6.0f64, -8.0, 26.0).map(f64::to_radians);
    sim::offset_pose(rot, Vector3::new(0.03, -0.02, -0.25), 0.6)
}

pub fn laws() -> [(&'static str, &'static str, Law); 3] {
    let base = Law::default();
    [
        (
            "traditional",
            "-",
            Law {
                kind: LawKind::Traditional,
                ..base
            },
        ),
        (
            "rotational-compensation",
            "full",
            Law {
                kind: LawKind::RotationalCompensation,
                translation_term: TranslationTerm::Full,
                ..base
            },
        ),
        (
            "rotational-compensation",
            "translation-only",
            Law {
                kind: LawKind::RotationalCompensation,
                translation_term: TranslationTerm::TranslationOnly,
                ..base
            },
        ),
    ]
}

pub fn run(_args: &DemoArgs) -> Result<()> {
    in_process()
}

fn pose_error(p: &Isometry3<f64>) -> ([f64; 3], [f64; 3]) {
    let t = p.translation.vector * 1e3;
    let r = p.rotation.scaled_axis().map(f64::to_degrees);
    ([t.x, t.y, t.z], [r.x, r.y, r.z])
}

fn table(run: &SimRun) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "  {:>4} {:>9}  {:>27}  {:>24}  {:>6} {:>6}",
        "step", "error", "translation (mm)", "rotation (deg)", "k", "lambda"
    );
    for r in &run.records {
        let t = r.increment.translation * 1e3;
        let w = r.increment.rotation.map(f64::to_degrees);
        let label = if r.probe {
            "probe".to_string()
        } else {
            r.step.to_string()
        };
        let _ = writeln!(
            s,
            "  {label:>4} {:>9.5}  {:>8.2} {:>8.2} {:>8.2}  {:>7.3} {:>7.3} {:>7.3}  {:>6.3} {:>6.3}",
            r.error, t.x, t.y, t.z, w.x, w.y, w.z, r.k, r.lambda
        );
    }
    s
}

fn in_process() -> Result<()> {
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
        print!("{}", table(&run));
        println!(
            "  outcome {:?} after {} commands; final camera pose error ({:.2} mm, {:.2} mm, {:.2} mm, {:.2}°, {:.2}°, {:.2}°)\n",
            run.outcome, run.commands, t[0], t[1], t[2], r[0], r[1], r[2]
        );
        runs.push(json!({
            "law": law_name,
            "translation_term": term,
            "converged": run.converged(),
            "steps": run.commands,
            "final_pose_error": {"translation_mm": t, "rotation_deg": r},
            "features_in_view_every_step": run.features_in_view_every_step,
            "mode": "in-process",
        }));
    }
    write_summary(&json!({ "runs": runs }))
}

pub fn write_summary(v: &serde_json::Value) -> Result<()> {
    let dir = crate::root().join("target/demo");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(v)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    println!("summary written to {}", path.display());
    Ok(())
}
