//! The Monte-Carlo suite: canonical cases × laws × interaction matrices, each over seeded
//! random initial poses that start with every feature in view (rejected and redrawn if not).

use anyhow::Result;
use controller::sim::{self, DepthSource, Outcome, SimConfig, SimRun};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde_json::json;
use servo::convergence::PAPER_THRESHOLD;
use servo::depth::DepthConfig;
use servo::sim::{Scene, offset_pose};
use servo::{InteractionChoice, ServoError};

use super::{GUARDED_VARIANTS, INTERACTIONS, VARIANTS, Variant, percentile};

/// The random cases' target: 0.2 × 0.14 m at 0.6 m fills a third of the image, leaving room
/// to rotate (the paper's Table I pattern fills most of it).
pub fn scene() -> Scene {
    Scene::rectangle(0.2, 0.14, DESIRED_DEPTH)
}
pub const DESIRED_DEPTH: f64 = 0.6;
pub const NOISE_PX: f64 = 0.3;
pub const MAX_STEPS: usize = 300;

#[derive(Debug, Clone, Copy)]
pub enum Sampler {
    /// Rotation of `deg` in `[min, max]` about a uniform random axis through the target centre,
    /// then a translation of uniform length `≤ max_mm` in a uniform random direction.
    Random {
        min_deg: f64,
        max_deg: f64,
        max_mm: f64,
    },
    /// Pure rotation about the optical axis by ±`deg` (random sign).
    RotZ { deg: f64 },
    /// Pure translation along the optical axis, uniform over `[-away, -min] ∪ [min, toward]` m.
    TransZ { away: f64, toward: f64, min: f64 },
}

#[derive(Debug, Clone, Copy)]
pub enum Depth {
    Estimated,
    /// A constant depth of `factor ×` the true desired depth for every point.
    Constant(f64),
    /// No probe: `factor ×` the true desired depth at the start, then eq 4 from every executed
    /// motion (controller.toml `depth = { start_m = … }`).
    Start(f64),
}

#[derive(Debug, Clone)]
pub struct Case {
    pub id: &'static str,
    pub description: String,
    pub sampler: Sampler,
    /// Cases with the same pose seed start from the same poses (a paired comparison).
    pub pose_seed: u64,
    pub depth: Depth,
    /// Hand-eye error (deg, mm) with a random axis and direction per run.
    pub hand_eye: Option<(f64, f64)>,
    /// Convergence threshold (the paper's 0.02 unless stated).
    pub threshold: f64,
}

const MEDIUM: Sampler = Sampler::Random {
    min_deg: 15.0,
    max_deg: 45.0,
    max_mm: 100.0,
};

pub fn cases() -> Vec<Case> {
    let mut v = vec![
        Case {
            id: "small",
            description: "0-15 deg about a random axis, <= 50 mm".into(),
            sampler: Sampler::Random {
                min_deg: 0.0,
                max_deg: 15.0,
                max_mm: 50.0,
            },
            pose_seed: 1,
            depth: Depth::Estimated,
            hand_eye: None,
            threshold: PAPER_THRESHOLD,
        },
        Case {
            id: "medium",
            description: "15-45 deg about a random axis, <= 100 mm".into(),
            sampler: MEDIUM,
            pose_seed: 2,
            depth: Depth::Estimated,
            hand_eye: None,
            threshold: PAPER_THRESHOLD,
        },
        Case {
            id: "large",
            description: "45-90 deg about a random axis, <= 200 mm".into(),
            sampler: Sampler::Random {
                min_deg: 45.0,
                max_deg: 90.0,
                max_mm: 200.0,
            },
            pose_seed: 3,
            depth: Depth::Estimated,
            hand_eye: None,
            threshold: PAPER_THRESHOLD,
        },
    ];
    v.push(Case {
        id: "general-90-150",
        description: "90-150 deg about a random axis, <= 100 mm".into(),
        sampler: Sampler::Random {
            min_deg: 90.0,
            max_deg: 150.0,
            max_mm: 100.0,
        },
        pose_seed: 4,
        depth: Depth::Estimated,
        hand_eye: None,
        threshold: PAPER_THRESHOLD,
    });
    for (i, (id, deg)) in [
        ("rotz-90", 90.0),
        ("rotz-135", 135.0),
        ("rotz-160", 160.0),
        ("rotz-170", 170.0),
        ("rotz-175", 175.0),
        ("rotz-178", 178.0),
        ("rotz-180", 180.0),
    ]
    .into_iter()
    .enumerate()
    {
        v.push(Case {
            id,
            description: format!("pure rotation of {deg} deg about the optical axis"),
            sampler: Sampler::RotZ { deg },
            // The seeds the suite had before 175° and 178° were added (180° kept 14).
            pose_seed: [10, 11, 12, 13, 15, 16, 14][i],
            depth: Depth::Estimated,
            hand_eye: None,
            threshold: PAPER_THRESHOLD,
        });
    }
    v.push(Case {
        id: "transz",
        description: "pure translation along the optical axis, 50-600 mm away or 50-300 mm toward"
            .into(),
        sampler: Sampler::TransZ {
            away: 0.6,
            toward: 0.3,
            min: 0.05,
        },
        pose_seed: 20,
        depth: Depth::Estimated,
        hand_eye: None,
        threshold: PAPER_THRESHOLD,
    });
    for (id, f) in [
        ("medium-depth-x0.3", 0.3),
        ("medium-depth-x1", 1.0),
        ("medium-depth-x3", 3.0),
    ] {
        v.push(Case {
            id,
            description: format!(
                "medium poses, constant depth {f} x the true desired depth ({:.2} m) instead of eq 4",
                f * DESIRED_DEPTH
            ),
            sampler: MEDIUM,
            pose_seed: 2,
            depth: Depth::Constant(f),
            hand_eye: None,
            threshold: PAPER_THRESHOLD,
        });
    }
    for (id, f) in [
        ("medium-start-depth-x0.3", 0.3),
        ("medium-start-depth-x3", 3.0),
    ] {
        v.push(Case {
            id,
            description: format!(
                "medium poses, start depth {f} x the true desired depth ({:.2} m), no probe, \
                 then eq 4 from every executed motion",
                f * DESIRED_DEPTH
            ),
            sampler: MEDIUM,
            pose_seed: 2,
            depth: Depth::Start(f),
            hand_eye: None,
            threshold: PAPER_THRESHOLD,
        });
    }
    for (id, deg, mm) in [
        ("medium-handeye-1deg-5mm", 1.0, 5.0),
        ("medium-handeye-3deg-15mm", 3.0, 15.0),
    ] {
        v.push(Case {
            id,
            description: format!(
                "medium poses, hand-eye error {deg} deg / {mm} mm (random axis and direction)"
            ),
            sampler: MEDIUM,
            pose_seed: 2,
            depth: Depth::Estimated,
            hand_eye: Some((deg, mm)),
            threshold: PAPER_THRESHOLD,
        });
    }
    // 0.02 is ~38 px: on this small pattern it stops with degrees of pose error left. A tight
    // threshold shows what each law reaches, and at what cost in steps.
    v.push(Case {
        id: "medium-threshold-0.001",
        description: "medium poses, threshold 0.001 (~2 px) instead of 0.02".into(),
        sampler: MEDIUM,
        pose_seed: 2,
        depth: Depth::Estimated,
        hand_eye: None,
        threshold: 0.001,
    });
    v
}

fn unit_vector(rng: &mut StdRng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let n = v.norm();
        if n > 1e-3 && n <= 1.0 {
            return v / n;
        }
    }
}

fn draw(sampler: Sampler, rng: &mut StdRng) -> Isometry3<f64> {
    match sampler {
        Sampler::Random {
            min_deg,
            max_deg,
            max_mm,
        } => {
            let deg = rng.random_range(min_deg..=max_deg);
            let axis = unit_vector(rng);
            let t = unit_vector(rng) * rng.random_range(0.0..=max_mm) * 1e-3;
            offset_pose(axis * deg.to_radians(), t, DESIRED_DEPTH)
        }
        Sampler::RotZ { deg } => {
            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let r = UnitQuaternion::from_scaled_axis(Vector3::z() * sign * deg.to_radians());
            Isometry3::from_parts(nalgebra::Translation3::identity(), r)
        }
        Sampler::TransZ { away, toward, min } => {
            let u = rng.random_range(0.0..(away - min) + (toward - min));
            // Negative z is away from the target (it sits at +0.6 m).
            let z = if u < away - min {
                -(min + u)
            } else {
                min + (u - (away - min))
            };
            Isometry3::translation(0.0, 0.0, z)
        }
    }
}

/// A start is valid when every feature is in view, the four points are a usable geometry,
/// and the depth probe keeps every feature in view (so no law is charged for the probe).
fn valid(scene: &Scene, pose: &Isometry3<f64>) -> bool {
    let ok = |p: &Isometry3<f64>| {
        scene
            .view(p)
            .is_some_and(|(f, _)| scene.in_view(&f) && f.check_geometry().is_ok())
    };
    ok(pose) && ok(&(pose * DepthConfig::default().probe.exp()))
}

/// The `i`-th start of a pose seed: redraws until valid.
pub fn start(scene: &Scene, sampler: Sampler, pose_seed: u64, i: usize) -> Isometry3<f64> {
    let mut rng = StdRng::seed_from_u64(pose_seed.wrapping_mul(1_000_003) ^ i as u64);
    loop {
        let p = draw(sampler, &mut rng);
        if valid(scene, &p) {
            return p;
        }
    }
}

fn hand_eye(case: &Case, i: usize) -> Result<Option<Isometry3<f64>>> {
    let Some((deg, mm)) = case.hand_eye else {
        return Ok(None);
    };
    let mut rng = StdRng::seed_from_u64(0xC0FFEE ^ i as u64);
    let cal = super::hand_eye_cal()?;
    let (axis, dir) = (unit_vector(&mut rng), unit_vector(&mut rng));
    Ok(Some(super::hand_eye_error(&cal, axis, deg, dir, mm).0))
}

/// How one run ended, reduced for statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunResult {
    pub outcome: Kind,
    /// Refused for an ill-conditioned matrix (the condition guard, `law.max_condition`).
    pub condition_refusal: bool,
    /// Refused (held) by the field-of-view guard.
    pub fov_refusal: bool,
    pub success: bool,
    pub commands: usize,
    /// Servo steps in the fine phase (0 without one); coarse commands = commands − this.
    pub fine_steps: usize,
    /// RMS point error of the last frame, px.
    pub final_image_error_px: f64,
    pub t_err_mm: f64,
    pub r_err_deg: f64,
    /// Largest mean point depth over the run / initial mean depth.
    pub depth_ratio: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Converged,
    LeftImage,
    BehindCamera,
    StepLimit,
    Refused,
    /// The controller faulted on a check or stopped commanding with no refusal to name.
    Stalled,
}

impl Kind {
    pub const ALL: [Kind; 6] = [
        Kind::Converged,
        Kind::LeftImage,
        Kind::BehindCamera,
        Kind::StepLimit,
        Kind::Refused,
        Kind::Stalled,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Kind::Converged => "converged",
            Kind::LeftImage => "left_image",
            Kind::BehindCamera => "behind_camera",
            Kind::StepLimit => "step_limit",
            Kind::Refused => "refused",
            Kind::Stalled => "stalled",
        }
    }
}

fn reduce(r: &SimRun, initial_mean_depth: f64) -> RunResult {
    let outcome = match r.outcome {
        Outcome::Converged => Kind::Converged,
        Outcome::LeftImage => Kind::LeftImage,
        Outcome::BehindCamera => Kind::BehindCamera,
        Outcome::StepLimit => Kind::StepLimit,
        Outcome::Refused(_) => Kind::Refused,
        Outcome::Fault(_) | Outcome::Stalled(_) => Kind::Stalled,
    };
    RunResult {
        outcome,
        condition_refusal: matches!(
            r.outcome,
            Outcome::Refused(ServoError::IllConditioned { .. })
        ),
        fov_refusal: matches!(r.outcome, Outcome::Refused(ServoError::FieldOfView { .. })),
        success: r.converged() && r.features_in_view_every_step,
        commands: r.commands,
        fine_steps: r.fine_steps,
        final_image_error_px: r.final_image_error_px,
        t_err_mm: r.final_pose.translation.vector.norm() * 1e3,
        r_err_deg: r.final_pose.rotation.angle().to_degrees(),
        depth_ratio: r.max_mean_depth / initial_mean_depth,
    }
}

/// Statistics of one (case, law, interaction) cell.
#[derive(Debug, Clone)]
pub struct Cell {
    pub variant: &'static str,
    pub interaction: InteractionChoice,
    pub runs: Vec<RunResult>,
}

impl Cell {
    pub fn n(&self) -> usize {
        self.runs.len()
    }
    pub fn successes(&self) -> usize {
        self.runs.iter().filter(|r| r.success).count()
    }
    pub fn success_rate(&self) -> f64 {
        self.successes() as f64 / self.n().max(1) as f64
    }
    pub fn count(&self, k: Kind) -> usize {
        self.runs.iter().filter(|r| r.outcome == k).count()
    }
    fn sorted(&self, f: impl Fn(&RunResult) -> f64, only_success: bool) -> Vec<f64> {
        let mut v: Vec<f64> = self
            .runs
            .iter()
            .filter(|r| r.success || !only_success)
            .map(f)
            .filter(|x| x.is_finite())
            .collect();
        v.sort_by(f64::total_cmp);
        v
    }
    /// Median and p90 commands of the successful runs.
    pub fn steps(&self) -> (Option<f64>, Option<f64>) {
        let v = self.sorted(|r| r.commands as f64, true);
        (percentile(&v, 50.0), percentile(&v, 90.0))
    }
    /// Median final camera translation (mm) and rotation (deg) error of the successful runs.
    pub fn final_error(&self) -> (Option<f64>, Option<f64>) {
        let t = self.sorted(|r| r.t_err_mm, true);
        let a = self.sorted(|r| r.r_err_deg, true);
        (percentile(&t, 50.0), percentile(&a, 50.0))
    }
    /// Median coarse (probe included) and fine commands of the successful runs.
    pub fn phase_commands(&self) -> (Option<f64>, Option<f64>) {
        let c = self.sorted(|r| (r.commands - r.fine_steps) as f64, true);
        let f = self.sorted(|r| r.fine_steps as f64, true);
        (percentile(&c, 50.0), percentile(&f, 50.0))
    }
    /// Median final RMS image error (px) of the successful runs.
    pub fn final_image_error(&self) -> Option<f64> {
        percentile(&self.sorted(|r| r.final_image_error_px, true), 50.0)
    }
    pub fn condition_refusals(&self) -> usize {
        self.runs.iter().filter(|r| r.condition_refusal).count()
    }
    pub fn fov_refusals(&self) -> usize {
        self.runs.iter().filter(|r| r.fov_refusal).count()
    }
    /// Median and largest depth excursion over all runs.
    pub fn depth_ratio(&self) -> (Option<f64>, Option<f64>) {
        let v = self.sorted(|r| r.depth_ratio, false);
        (percentile(&v, 50.0), v.last().copied())
    }
}

#[derive(Debug, Clone)]
pub struct CaseResult {
    pub case: Case,
    pub cells: Vec<Cell>,
    /// Per interaction: runs where traditional+monitor and rc-translation-only ended alike
    /// (outcome and command count), out of all, and the largest final-pose difference (m).
    pub identity: Vec<(InteractionChoice, usize, usize, f64)>,
}

#[derive(Debug, Clone)]
pub struct MonteCarlo {
    pub runs_per_case: usize,
    pub cases: Vec<CaseResult>,
    pub seconds: f64,
}

/// The (law, matrix) cells of every case: each classical variant with the three matrices
/// (variant-major), then each guarded variant with the current matrix.
pub fn cells() -> Vec<(Variant, InteractionChoice)> {
    VARIANTS
        .iter()
        .flat_map(|&v| INTERACTIONS.iter().map(move |&i| (v, i)))
        .chain(
            GUARDED_VARIANTS
                .iter()
                .map(|&v| (v, InteractionChoice::Current)),
        )
        .collect()
}

pub fn run(runs_per_case: usize) -> Result<MonteCarlo> {
    let t0 = std::time::Instant::now();
    let scene = scene();
    let cases = cases();
    let laws = cells();
    // Starts and hand-eye errors first, shared by every law (a paired comparison).
    let mut starts = Vec::new();
    for case in &cases {
        let mut per = Vec::with_capacity(runs_per_case);
        for i in 0..runs_per_case {
            per.push((
                start(&scene, case.sampler, case.pose_seed, i),
                hand_eye(case, i)?,
            ));
        }
        starts.push(per);
    }
    let jobs: Vec<(usize, usize, usize)> = (0..cases.len())
        .flat_map(|c| {
            let n = laws.len();
            (0..n).flat_map(move |l| (0..runs_per_case).map(move |i| (c, l, i)))
        })
        .collect();
    let pb = ProgressBar::new(jobs.len() as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "study {bar:40} {pos}/{len} runs, {elapsed} elapsed, eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let results: Vec<(usize, usize, usize, RunResult, Isometry3<f64>)> = jobs
        .par_iter()
        .map(|&(c, l, i)| {
            let (variant, interaction) = laws[l];
            let case = &cases[c];
            let (pose, execution) = starts[c][i];
            let depth = match case.depth {
                Depth::Estimated => DepthSource::Estimated(DepthConfig::default()),
                Depth::Constant(f) => DepthSource::Constant(f * DESIRED_DEPTH),
                Depth::Start(f) => DepthSource::Tracked {
                    start_m: f * DESIRED_DEPTH,
                    config: DepthConfig::default(),
                },
            };
            let mut servo = variant.servo(interaction);
            servo.convergence.threshold = case.threshold;
            let cfg = SimConfig {
                servo,
                depth,
                noise_px: NOISE_PX,
                max_steps: MAX_STEPS,
                seed: i as u64,
                execution,
            };
            let r = sim::run(&scene, pose, &cfg);
            let z0 = scene.view(&pose).map_or(f64::NAN, |(_, d)| {
                d.as_slice().iter().sum::<f64>() / d.len() as f64
            });
            pb.inc(1);
            (c, l, i, reduce(&r, z0), r.final_pose)
        })
        .collect();
    pb.finish_and_clear();
    let mut out = Vec::new();
    for (c, case) in cases.into_iter().enumerate() {
        let mut cells = Vec::new();
        for (l, &(variant, interaction)) in laws.iter().enumerate() {
            let mut runs: Vec<(usize, RunResult)> = results
                .iter()
                .filter(|r| r.0 == c && r.1 == l)
                .map(|r| (r.2, r.3))
                .collect();
            runs.sort_by_key(|r| r.0);
            cells.push(Cell {
                variant: variant.id,
                interaction,
                runs: runs.into_iter().map(|r| r.1).collect(),
            });
        }
        let mut identity = Vec::new();
        for (k, &inter) in INTERACTIONS.iter().enumerate() {
            // The classical cells come first, variant-major (see `cells`).
            let pick = |v: usize| {
                let mut x: Vec<_> = results
                    .iter()
                    .filter(|r| r.0 == c && r.1 == v * INTERACTIONS.len() + k)
                    .map(|r| (r.2, r.3, r.4))
                    .collect();
                x.sort_by_key(|r| r.0);
                x
            };
            let (a, b) = (pick(1), pick(3));
            let same = a
                .iter()
                .zip(&b)
                .filter(|(x, y)| x.1.outcome == y.1.outcome && x.1.commands == y.1.commands)
                .count();
            let diff = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x.2.translation.vector - y.2.translation.vector).norm())
                .fold(0.0, f64::max);
            identity.push((inter, same, a.len(), diff));
        }
        out.push(CaseResult {
            case,
            cells,
            identity,
        });
    }
    Ok(MonteCarlo {
        runs_per_case,
        cases: out,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

pub fn to_json(mc: &MonteCarlo) -> serde_json::Value {
    let cases: Vec<_> = mc
        .cases
        .iter()
        .map(|cr| {
            let cells: Vec<_> = cr
                .cells
                .iter()
                .map(|c| {
                    let (s50, s90) = c.steps();
                    let (t, a) = c.final_error();
                    let (d50, dmax) = c.depth_ratio();
                    let (coarse, fine) = c.phase_commands();
                    let outcomes: serde_json::Map<String, serde_json::Value> = Kind::ALL
                        .iter()
                        .map(|k| (k.name().to_string(), json!(c.count(*k))))
                        .collect();
                    json!({
                        "law": c.variant,
                        "interaction": c.interaction.name(),
                        "runs": c.n(),
                        "successes": c.successes(),
                        "success_rate": c.success_rate(),
                        "outcomes": outcomes,
                        "commands_median": s50,
                        "commands_p90": s90,
                        "final_translation_error_mm_median": t,
                        "final_rotation_error_deg_median": a,
                        "depth_ratio_median": d50,
                        "depth_ratio_max": dmax,
                        "condition_refusals": c.condition_refusals(),
                        "fov_refusals": c.fov_refusals(),
                        "coarse_commands_median": coarse,
                        "fine_commands_median": fine,
                        "final_image_error_px_median": c.final_image_error(),
                    })
                })
                .collect();
            let identity: Vec<_> = cr
                .identity
                .iter()
                .map(|(i, same, n, d)| {
                    json!({"interaction": i.name(), "identical_runs": same, "runs": n,
                           "max_final_translation_difference_m": d})
                })
                .collect();
            json!({
                "case": cr.case.id,
                "description": cr.case.description,
                "threshold": cr.case.threshold,
                "results": cells,
                "traditional_monitor_vs_rc_translation_only": identity,
            })
        })
        .collect();
    json!({
        "settings": {
            "target": "Scene::rectangle(0.2, 0.14, 0.6)",
            "camera": "eq 13, 1626 x 1238, no distortion",
            "threshold": servo::convergence::PAPER_THRESHOLD,
            "lambda": servo::servo::PAPER_LAMBDA,
            "monitor": "5 deg and 200 mm per step, per axis (where on)",
            "noise_px": NOISE_PX,
            "max_servo_steps": MAX_STEPS,
            "runs_per_case": mc.runs_per_case,
            "success": "converged and every feature inside the image at every step and no point behind the camera",
            "commands": "motions commanded, the depth probe included, holds not",
            "final_error": "camera pose in the desired camera frame, successful runs",
            "depth_ratio": "max over the run of mean point depth / initial mean depth, all runs",
            "guarded": "two-half-d, partitioned, traditional+guard: monitor, field-of-view guard (20 px), fine phase to 0.5 px RMS",
            "condition_refusals": "runs refused for an ill-conditioned matrix (law.max_condition)",
            "fov_refusals": "runs held for good by the field-of-view guard",
            "coarse_commands": "commands to the paper's threshold, probe included; fine = the rest",
        },
        "seconds": mc.seconds,
        "cases": cases,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_are_in_view_reproducible_and_within_their_bounds() {
        let scene = scene();
        for case in cases() {
            for i in 0..5 {
                let p = start(&scene, case.sampler, case.pose_seed, i);
                assert!(valid(&scene, &p), "{} {i}", case.id);
                assert_eq!(p, start(&scene, case.sampler, case.pose_seed, i));
                let deg = p.rotation.angle().to_degrees();
                match case.sampler {
                    Sampler::Random {
                        min_deg, max_deg, ..
                    } => assert!(deg >= min_deg - 1e-9 && deg <= max_deg + 1e-9),
                    Sampler::RotZ { deg: want } => {
                        assert!((deg - want).abs() < 1e-9, "{deg}");
                        assert!(p.translation.vector.norm() < 1e-12);
                    }
                    Sampler::TransZ { .. } => assert!(deg < 1e-12),
                }
            }
        }
    }

    #[test]
    fn a_small_suite_runs_and_the_translation_only_law_matches_the_traditional_one() {
        let mc = run(3).unwrap_or_else(|e| panic!("{e}"));
        let small = &mc.cases[0];
        assert_eq!(small.case.id, "small");
        for c in &small.cells {
            assert_eq!(c.n(), 3);
        }
        // Block optimality: with the same matrix, the two laws are the same law.
        for (_, same, n, _) in &small.identity {
            assert_eq!(same, n);
        }
        let j = to_json(&mc);
        assert_eq!(j["cases"].as_array().map(Vec::len), Some(cases().len()));
    }
}
