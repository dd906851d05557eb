//! The paper's experiment (§ IV) in simulation: one approach per law from the same start,
//! with per-step CSVs, figures like Fig 3–6 / 8–11, and `summary.json`.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use controller::sim::{self, DepthSource, Outcome, SimConfig, SimRun};
use nalgebra::{Isometry3, Vector3};
use rayon::prelude::*;
use serde_json::json;
use servo::InteractionChoice;
use servo::depth::DepthConfig;
use servo::sim::Scene;

use super::{Variant, all_variants, end_effector_error, mm_deg, percentile, plot};

/// Sensor noise of the paper run (pixels, each coordinate).
pub const NOISE_PX: f64 = 0.3;
/// The stated hand-eye error: `M_true = M_cal · δ`, δ = 1° about (1, −1, 1) and 5 mm along
/// (1, 1, 1) in the end-effector frame.
pub const HAND_EYE_ERROR_DEG: f64 = 1.0;
pub const HAND_EYE_ERROR_MM: f64 = 5.0;
/// The noise seed of the reported single run.
pub const SEED: u64 = 1;
/// Noise seeds for the spread of the single run.
pub const SEEDS: u64 = 100;
const MAX_STEPS: usize = 200;

/// The paper's reported results: (steps, end-effector error x, y, z mm, rx, ry, rz deg).
pub const PAPER_PROPOSED: (usize, [f64; 6]) = (15, [4.11, -3.64, 2.73, -0.99, -0.14, -0.72]);
pub const PAPER_TRADITIONAL: (usize, [f64; 6]) = (19, [3.73, 7.02, -14.11, -1.38, 0.55, -0.84]);

/// One observation of a run: the pose it was taken at and what followed.
#[derive(Debug, Clone)]
pub struct Obs {
    pub pose: Isometry3<f64>,
    /// Noisy features (normalized).
    pub features: Vec<[f64; 2]>,
    pub pixels: Vec<[f64; 2]>,
    pub true_depths: Vec<f64>,
    /// `s − s*` per point.
    pub feature_error: Vec<[f64; 2]>,
    /// The largest `|s − s*|` coordinate (the convergence measure).
    pub max_error: f64,
    /// The command sent after this observation (None at the end).
    pub command: Option<sim::StepRecord>,
    /// End-effector pose error (mm, deg) at this observation.
    pub ee_error: [f64; 6],
}

#[derive(Debug, Clone)]
pub struct LawRun {
    pub variant: Variant,
    pub run: SimRun,
    pub obs: Vec<Obs>,
    pub ee_final: [f64; 6],
    pub cam_final: [f64; 6],
    /// Over `SEEDS` noise seeds from the same start.
    pub spread: Spread,
}

#[derive(Debug, Clone, Default)]
pub struct Spread {
    pub runs: usize,
    pub successes: usize,
    /// Failures by outcome (Debug name of `sim::Outcome`, refusal details dropped).
    pub failures: std::collections::BTreeMap<String, usize>,
    pub steps_median: Option<f64>,
    pub steps_p90: Option<f64>,
    pub ee_translation_mm_median: Option<f64>,
    pub ee_rotation_deg_median: Option<f64>,
}

#[derive(Debug, Clone)]
pub struct PaperStudy {
    pub initial_pose: Isometry3<f64>,
    pub desired_pixels: Vec<[f64; 2]>,
    pub runs: Vec<LawRun>,
}

pub fn scene() -> Scene {
    Scene::paper()
}

pub fn config(v: &Variant, seed: u64, execution: Isometry3<f64>) -> SimConfig {
    SimConfig {
        servo: v.servo(InteractionChoice::Current),
        depth: DepthSource::Estimated(DepthConfig::default()),
        noise_px: NOISE_PX,
        max_steps: MAX_STEPS,
        seed,
        execution: Some(execution),
    }
}

fn observations(
    scene: &Scene,
    desired: &[[f64; 2]],
    run: &SimRun,
    start: &Isometry3<f64>,
    m: &Isometry3<f64>,
) -> Vec<Obs> {
    let k = &scene.intrinsics;
    let make = |pose: Isometry3<f64>, features: &[[f64; 2]], command| {
        let true_depths = scene
            .view(&pose)
            .map(|(_, d)| d.as_slice().to_vec())
            .unwrap_or_default();
        let pixels = features
            .iter()
            .map(|p| {
                let px = k.to_pixel(nalgebra::Vector2::new(p[0], p[1]));
                [px.x, px.y]
            })
            .collect();
        let feature_error: Vec<[f64; 2]> = features
            .iter()
            .zip(desired)
            .map(|(s, d)| [s[0] - d[0], s[1] - d[1]])
            .collect();
        let max_error = feature_error
            .iter()
            .map(|e| e[0].abs().max(e[1].abs()))
            .fold(0.0, f64::max);
        Obs {
            pose,
            feature_error,
            max_error,
            features: features.to_vec(),
            pixels,
            true_depths,
            command,
            ee_error: mm_deg(&end_effector_error(&pose, m)),
        }
    };
    let mut out = Vec::with_capacity(run.records.len() + 1);
    let mut pose = *start;
    for r in &run.records {
        out.push(make(pose, &r.features, Some(r.clone())));
        pose = r.pose_after;
    }
    // The last observation is in no record when the run stopped on it (converged or out of
    // steps); after leaving the image there is no last observation.
    let stopped_on_view = matches!(run.outcome, Outcome::Converged | Outcome::StepLimit);
    if !run.final_features.is_empty() && stopped_on_view {
        out.push(make(run.final_pose, &run.final_features, None));
    }
    out
}

pub fn run(out: &Path, figures: bool) -> Result<PaperStudy> {
    let scene = scene();
    let start = crate::demo::initial_pose();
    let cal = super::hand_eye_cal()?;
    let (execution, truth) = super::hand_eye_error(
        &cal,
        Vector3::new(1.0, -1.0, 1.0),
        HAND_EYE_ERROR_DEG,
        Vector3::new(1.0, 1.0, 1.0),
        HAND_EYE_ERROR_MM,
    );
    let (desired, _) = scene
        .view(&Isometry3::identity())
        .context("paper scene is behind the camera")?;
    let desired_pixels: Vec<[f64; 2]> = desired
        .points()
        .iter()
        .map(|p| {
            let px = scene.intrinsics.to_pixel(*p);
            [px.x, px.y]
        })
        .collect();
    let desired_xy: Vec<[f64; 2]> = desired.points().iter().map(|p| [p.x, p.y]).collect();
    let mut runs = Vec::new();
    for v in all_variants() {
        let r = sim::run(&scene, start, &config(&v, SEED, execution));
        let obs = observations(&scene, &desired_xy, &r, &start, &truth);
        let ee_final = mm_deg(&end_effector_error(&r.final_pose, &truth));
        let cam_final = mm_deg(&r.final_pose);
        let spread = spread(&scene, &start, &v, execution, &truth);
        runs.push(LawRun {
            variant: v,
            run: r,
            obs,
            ee_final,
            cam_final,
            spread,
        });
    }
    let study = PaperStudy {
        initial_pose: start,
        desired_pixels,
        runs,
    };
    for lr in &study.runs {
        let path = out.join(format!("paper_{}.csv", lr.variant.id));
        std::fs::write(&path, csv(lr)).with_context(|| format!("writing {}", path.display()))?;
        if figures {
            plot::paper_figures(out, lr, &study.desired_pixels, &scene)?;
        }
    }
    super::write_json(&out.join("summary.json"), &summary(&study))?;
    Ok(study)
}

fn spread(
    scene: &Scene,
    start: &Isometry3<f64>,
    v: &Variant,
    execution: Isometry3<f64>,
    truth: &Isometry3<f64>,
) -> Spread {
    let runs: Vec<SimRun> = (0..SEEDS)
        .into_par_iter()
        .map(|seed| sim::run(scene, *start, &config(v, 1000 + seed, execution)))
        .collect();
    let ok: Vec<&SimRun> = runs
        .iter()
        .filter(|r| r.converged() && r.features_in_view_every_step)
        .collect();
    let mut steps: Vec<f64> = ok.iter().map(|r| r.commands as f64).collect();
    let mut t: Vec<f64> = ok
        .iter()
        .map(|r| {
            end_effector_error(&r.final_pose, truth)
                .translation
                .vector
                .norm()
                * 1e3
        })
        .collect();
    let mut a: Vec<f64> = ok
        .iter()
        .map(|r| {
            end_effector_error(&r.final_pose, truth)
                .rotation
                .angle()
                .to_degrees()
        })
        .collect();
    for x in [&mut steps, &mut t, &mut a] {
        x.sort_by(f64::total_cmp);
    }
    let mut failures = std::collections::BTreeMap::new();
    for r in runs
        .iter()
        .filter(|r| !(r.converged() && r.features_in_view_every_step))
    {
        let name = format!("{:?}", r.outcome);
        let name = name.split('(').next().unwrap_or("?").to_string();
        *failures.entry(name).or_insert(0) += 1;
    }
    Spread {
        runs: runs.len(),
        successes: ok.len(),
        failures,
        steps_median: percentile(&steps, 50.0),
        steps_p90: percentile(&steps, 90.0),
        ee_translation_mm_median: percentile(&t, 50.0),
        ee_rotation_deg_median: percentile(&a, 50.0),
    }
}

fn csv(lr: &LawRun) -> String {
    let n = lr.obs.first().map_or(0, |o| o.features.len());
    let mut s = String::from("obs,command,probe,max_error");
    for i in 1..=n {
        let _ = write!(s, ",x{i},y{i}");
    }
    for i in 1..=n {
        let _ = write!(s, ",u{i}_px,v{i}_px");
    }
    for i in 1..=n {
        let _ = write!(s, ",z{i}_true_m");
    }
    for i in 1..=n {
        let _ = write!(s, ",z{i}_used_m");
    }
    s.push_str(
        ",cmd_tx_mm,cmd_ty_mm,cmd_tz_mm,cmd_rx_deg,cmd_ry_deg,cmd_rz_deg,k,lambda,limited,\
         cam_x_mm,cam_y_mm,cam_z_mm,cam_rx_deg,cam_ry_deg,cam_rz_deg,\
         ee_x_mm,ee_y_mm,ee_z_mm,ee_rx_deg,ee_ry_deg,ee_rz_deg\n",
    );
    for (k, o) in lr.obs.iter().enumerate() {
        let err = o.max_error;
        let (cmd, probe) = match &o.command {
            Some(c) => (c.step.to_string(), c.probe.to_string()),
            None => (String::new(), String::new()),
        };
        let _ = write!(s, "{k},{cmd},{probe},{err:.6}");
        for p in &o.features {
            let _ = write!(s, ",{:.6},{:.6}", p[0], p[1]);
        }
        for p in &o.pixels {
            let _ = write!(s, ",{:.2},{:.2}", p[0], p[1]);
        }
        for z in &o.true_depths {
            let _ = write!(s, ",{z:.5}");
        }
        match &o.command {
            Some(c) if !c.depths.is_empty() => {
                for z in &c.depths {
                    let _ = write!(s, ",{z:.5}");
                }
            }
            _ => s.push_str(&",".repeat(n)),
        }
        match &o.command {
            Some(c) => {
                let t = c.increment.translation * 1e3;
                let r = c.increment.rotation.map(f64::to_degrees);
                let _ = write!(
                    s,
                    ",{:.3},{:.3},{:.3},{:.4},{:.4},{:.4},{:.4},{:.4},{}",
                    t.x, t.y, t.z, r.x, r.y, r.z, c.k, c.lambda, c.limited
                );
            }
            None => s.push_str(",,,,,,,,,"),
        }
        for v in mm_deg(&o.pose).iter().chain(o.ee_error.iter()) {
            let _ = write!(s, ",{v:.4}");
        }
        s.push('\n');
    }
    s
}

fn six(v: &[f64; 6]) -> serde_json::Value {
    json!({"x_mm": v[0], "y_mm": v[1], "z_mm": v[2], "rx_deg": v[3], "ry_deg": v[4], "rz_deg": v[5]})
}

fn summary(s: &PaperStudy) -> serde_json::Value {
    let runs: Vec<_> = s
        .runs
        .iter()
        .map(|lr| {
            let servo_steps = lr.run.records.iter().filter(|r| !r.probe).count();
            json!({
                "law": lr.variant.id,
                "outcome": format!("{:?}", lr.run.outcome),
                "converged": lr.run.converged(),
                "commands": lr.run.commands,
                "servo_steps": servo_steps,
                "features_in_view_every_step": lr.run.features_in_view_every_step,
                "end_effector_error": six(&lr.ee_final),
                "camera_error": six(&lr.cam_final),
                "max_mean_depth_m": lr.run.max_mean_depth,
                "noise_seeds": {
                    "runs": lr.spread.runs,
                    "successes": lr.spread.successes,
                    "failures": lr.spread.failures,
                    "commands_median": lr.spread.steps_median,
                    "commands_p90": lr.spread.steps_p90,
                    "ee_translation_error_mm_median": lr.spread.ee_translation_mm_median,
                    "ee_rotation_error_deg_median": lr.spread.ee_rotation_deg_median,
                },
            })
        })
        .collect();
    json!({
        "experiment": "paper section IV in simulation",
        "settings": {
            "camera": "eq 13, 1626 x 1238, no distortion",
            "target": "Scene::paper() (Table I at 0.6 m)",
            "threshold": servo::convergence::PAPER_THRESHOLD,
            "lambda": servo::servo::PAPER_LAMBDA,
            "monitor": "5 deg and 200 mm per step, per axis",
            "depth": "eq 4 (least squares) after a 14/14/0 mm probe, refined every step",
            "noise_px": NOISE_PX,
            "noise_seed": SEED,
            "hand_eye_error": format!(
                "M_true = M_cal * delta, delta = {HAND_EYE_ERROR_DEG} deg about (1,-1,1) and \
                 {HAND_EYE_ERROR_MM} mm along (1,1,1), end-effector frame"
            ),
            "initial_camera_pose": six(&mm_deg(&s.initial_pose)),
            "end_effector_error_frame": "desired end-effector frame, true hand-eye; rotation vector",
        },
        "paper": {
            "proposed": {"steps": PAPER_PROPOSED.0, "end_effector_error": six(&PAPER_PROPOSED.1)},
            "traditional": {"steps": PAPER_TRADITIONAL.0, "end_effector_error": six(&PAPER_TRADITIONAL.1)},
        },
        "runs": runs,
    })
}
