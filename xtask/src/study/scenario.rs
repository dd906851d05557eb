//! Scenario files: `cargo xtask study --scenarios FILE.json --out DIR` runs each scenario in
//! the in-process simulation (paper camera, eq 13, no distortion) and writes DIR/results.json.

use std::path::Path;

use anyhow::{Context, Result, bail};
use controller::config::MonitorSpec;
use controller::sim::{self, DepthSource, SimConfig, SimRun};
use ipc_types::config::Check;
use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Deserializer, Serialize};
use servo::camera::Intrinsics;
use servo::convergence::{Convergence, FinePhase};
use servo::depth::DepthConfig;
use servo::features::{MAX_POINTS, MIN_POINTS};
use servo::fov::FovGuard;
use servo::sim::Scene;
use servo::two_half_d::DesiredPlane;
use servo::{InteractionChoice, Law, LawKind, ServoConfig, TranslationTerm};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub translation_m: [f64; 3],
    pub rotation_vector_rad: [f64; 3],
}

/// `fov_guard`: `{"margin_px": m}` (the paper camera's image).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FovSpec {
    pub margin_px: f64,
}

/// `"true"`, `"estimated"`, `{"constant_m": z}` or `{"start_m": z}`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DepthSpec {
    True,
    Estimated,
    Constant(f64),
    /// No probe: `z` at the start, then eq 4 from every executed motion.
    Start(f64),
}

impl<'de> Deserialize<'de> for DepthSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Constant {
            constant_m: Option<f64>,
            start_m: Option<f64>,
        }
        // An untagged enum would only say "did not match any variant": parse by hand.
        let v = serde_json::Value::deserialize(d)?;
        match &v {
            serde_json::Value::String(s) if s == "true" => Ok(Self::True),
            serde_json::Value::String(s) if s == "estimated" => Ok(Self::Estimated),
            serde_json::Value::Object(_) => {
                match serde_json::from_value::<Constant>(v)
                    .map_err(|e| D::Error::custom(format!("depth: {e}")))?
                {
                    Constant {
                        constant_m: Some(z),
                        start_m: None,
                    } => Ok(Self::Constant(z)),
                    Constant {
                        constant_m: None,
                        start_m: Some(z),
                    } => Ok(Self::Start(z)),
                    _ => Err(D::Error::custom(
                        "depth: exactly one of constant_m and start_m",
                    )),
                }
            }
            other => Err(D::Error::custom(format!(
                "depth must be \"true\", \"estimated\", {{\"constant_m\": z}} or {{\"start_m\": z}}, got {other}"
            ))),
        }
    }
}

/// `null` is allowed but the key is required (no silent default for the monitor).
fn nullable<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    Option::deserialize(d)
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    /// Target points in the desired camera frame (m).
    pub target_points_m: Vec<[f64; 3]>,
    /// The initial camera frame expressed in the desired camera frame.
    pub initial_pose: Pose,
    /// Absent: the shipped loop (the shipped law, the field-of-view guard and the fine phase,
    /// unless `fov_guard` / `fine_threshold_px` say otherwise).
    #[serde(default)]
    pub law: Option<LawKind>,
    #[serde(default)]
    pub translation_term: TranslationTerm,
    #[serde(default)]
    pub interaction: InteractionChoice,
    #[serde(default = "default_lambda")]
    pub lambda: f64,
    #[serde(deserialize_with = "nullable")]
    pub monitor: Option<MonitorSpec>,
    pub depth: DepthSpec,
    #[serde(default)]
    pub noise_px: f64,
    #[serde(default = "default_threshold")]
    pub threshold: f64,
    #[serde(default = "default_max_steps")]
    pub max_steps: usize,
    /// Noise seed.
    #[serde(default)]
    pub seed: u64,
    /// `null`: no guard. Absent: the shipped 20 px guard if `law` is absent, else none.
    #[serde(default)]
    pub fov_guard: FovChoice,
    /// The fine phase's RMS threshold (px); 0: none. Absent: 0.5 if `law` is absent, else 0.
    #[serde(default)]
    pub fine_threshold_px: Option<f64>,
}

/// The `fov_guard` key: absent, `null` or a guard.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub enum FovChoice {
    /// Absent: the shipped loop's guard if `law` is absent, else none.
    #[default]
    Default,
    Off,
    On(FovSpec),
}

impl<'de> Deserialize<'de> for FovChoice {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Ok(Option::<FovSpec>::deserialize(d)?.map_or(Self::Off, Self::On))
    }
}

/// The plane through the target points (desired camera frame): what teaching gives the
/// 2½-D law. Refused unless the points are coplanar to 0.1 mm.
fn plane_of(points: &[[f64; 3]]) -> Result<DesiredPlane> {
    let n = points.len() as f64;
    let c = points
        .iter()
        .fold(Vector3::zeros(), |a, p| a + Vector3::from(*p))
        / n;
    let m = nalgebra::DMatrix::from_fn(points.len(), 3, |r, k| points[r][k] - c[k]);
    let svd = m.svd(false, true);
    let v_t = svd.v_t.context("plane fit")?;
    let k = svd.singular_values.imin();
    let mut normal = Vector3::new(v_t[(k, 0)], v_t[(k, 1)], v_t[(k, 2)]);
    if normal.z < 0.0 {
        normal = -normal;
    }
    let off = points
        .iter()
        .map(|p| (Vector3::from(*p) - c).dot(&normal).abs())
        .fold(0.0, f64::max);
    if off > 1e-4 {
        bail!(
            "law two-half-d needs coplanar target_points_m (a point is {off:.2e} m off their plane)"
        );
    }
    Ok(DesiredPlane {
        normal,
        distance_m: normal.dot(&c),
    })
}

fn default_lambda() -> f64 {
    servo::servo::PAPER_LAMBDA
}
fn default_threshold() -> f64 {
    servo::convergence::PAPER_THRESHOLD
}
fn default_max_steps() -> usize {
    200
}

const MAX_STEPS_CAP: usize = 100_000;

fn finite(what: &str, v: &[f64]) -> Result<()> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        bail!("{what} must be finite numbers, got {v:?}")
    }
}

impl Scenario {
    /// The scene and the simulation settings, after every check a file can fail.
    pub fn build(&self) -> Result<(Scene, Isometry3<f64>, SimConfig)> {
        if self.name.trim().is_empty() {
            bail!("name must not be empty");
        }
        let n = self.target_points_m.len();
        if !(MIN_POINTS..=MAX_POINTS).contains(&n) {
            bail!("target_points_m has {n} points: between {MIN_POINTS} and {MAX_POINTS} needed");
        }
        for (i, p) in self.target_points_m.iter().enumerate() {
            finite(&format!("target_points_m[{i}]"), p)?;
        }
        finite(
            "initial_pose.translation_m",
            &self.initial_pose.translation_m,
        )?;
        finite(
            "initial_pose.rotation_vector_rad",
            &self.initial_pose.rotation_vector_rad,
        )?;
        let scene = Scene {
            points: self
                .target_points_m
                .iter()
                .map(|p| Point3::new(p[0], p[1], p[2]))
                .collect(),
            intrinsics: Intrinsics::PAPER,
        };
        let Some((desired, _)) = scene.view(&Isometry3::identity()) else {
            bail!("a target point is not in front of the desired camera (z must be > 0)");
        };
        if !scene.in_view(&desired) {
            bail!("a target point projects outside the 1626 x 1238 image at the desired pose");
        }
        desired
            .check_geometry()
            .map_err(|e| anyhow::anyhow!("desired features: {e}"))?;
        let pose = Isometry3::new(
            Vector3::from(self.initial_pose.translation_m),
            Vector3::from(self.initial_pose.rotation_vector_rad),
        );
        if !(self.noise_px.is_finite() && self.noise_px >= 0.0) {
            bail!("noise_px must be >= 0 and finite, got {}", self.noise_px);
        }
        if !(1..=MAX_STEPS_CAP).contains(&self.max_steps) {
            bail!(
                "max_steps must be in 1..={MAX_STEPS_CAP}, got {}",
                self.max_steps
            );
        }
        let check = Check::new(Path::new("scenario"));
        let monitor = self
            .monitor
            .map(|m| m.monitor(&check, "monitor"))
            .transpose()?;
        let shipped = self.law.is_none();
        let kind = self.law.unwrap_or(LawKind::SHIPPED);
        let fov = match self.fov_guard {
            FovChoice::Off => None,
            FovChoice::On(f) => Some(FovGuard {
                margin_px: f.margin_px,
                ..FovGuard::PAPER
            }),
            FovChoice::Default => shipped.then_some(FovGuard::PAPER),
        };
        let default_fine = if shipped {
            servo::convergence::DEFAULT_FINE_THRESHOLD_PX
        } else {
            0.0
        };
        let fine_px = self.fine_threshold_px.unwrap_or(default_fine);
        if !(fine_px.is_finite() && fine_px >= 0.0) {
            bail!("fine_threshold_px must be >= 0 and finite, got {fine_px}");
        }
        let fine = (fine_px > 0.0).then(|| FinePhase {
            lambda: super::fine_phase().lambda,
            ..FinePhase::from_px(fine_px, Intrinsics::PAPER.pixel_in_normalized())
        });
        let plane = if kind == LawKind::TwoHalfD {
            plane_of(&self.target_points_m)?
        } else {
            DesiredPlane::default()
        };
        let depth = match self.depth {
            DepthSpec::True => DepthSource::True,
            DepthSpec::Estimated => DepthSource::Estimated(DepthConfig::default()),
            DepthSpec::Constant(z) => {
                if !(z.is_finite() && z > 0.0) {
                    bail!("depth.constant_m must be > 0 and finite, got {z}");
                }
                DepthSource::Constant(z)
            }
            DepthSpec::Start(z) => {
                if !(z.is_finite() && z > 0.0) {
                    bail!("depth.start_m must be > 0 and finite, got {z}");
                }
                DepthSource::Tracked {
                    start_m: z,
                    config: DepthConfig::default(),
                }
            }
        };
        let servo = ServoConfig {
            law: Law {
                kind,
                translation_term: self.translation_term,
                interaction: self.interaction,
                plane,
                ..Law::default()
            },
            lambda: self.lambda,
            monitor,
            fov,
            convergence: Convergence {
                threshold: self.threshold,
                fine,
            },
        };
        servo.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
        let cfg = SimConfig {
            servo,
            depth,
            noise_px: self.noise_px,
            max_steps: self.max_steps,
            seed: self.seed,
            execution: None,
        };
        Ok((scene, pose, cfg))
    }
}

/// Parses a scenario file's text; errors name the scenario.
pub fn parse(text: &str) -> Result<Vec<Scenario>> {
    let list: Vec<Scenario> = serde_json::from_str(text)?;
    if list.is_empty() {
        bail!("the file holds no scenario");
    }
    for (i, s) in list.iter().enumerate() {
        s.build()
            .with_context(|| format!("scenario {i} ({:?})", s.name))?;
    }
    Ok(list)
}

/// One scenario's result: an entry of DIR/results.json (docs/STUDY.md "Scenario files"),
/// written and read through this type.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioResult {
    pub name: String,
    pub converged: bool,
    /// Motions commanded, the probe included, holds not.
    pub steps: usize,
    pub features_in_view_every_step: bool,
    /// The camera in the desired camera frame at the end.
    pub final_pose: Pose,
    /// How the run ended ([`sim::Outcome`] as `{:?}` prints it).
    pub outcome: String,
    /// The largest mean point depth over the run over the start's; `None` (null) if the start
    /// sees no point.
    pub max_depth_ratio: Option<f64>,
    /// RMS point error of the last frame (px); `None` (null) if no frame was seen.
    pub final_image_error_px: Option<f64>,
    /// `coarse_commands + fine_commands = steps`; the fine ones after the paper's threshold.
    pub coarse_commands: usize,
    pub fine_commands: usize,
}

impl ScenarioResult {
    pub fn new(s: &Scenario, scene: &Scene, start: &Isometry3<f64>, r: &SimRun) -> Self {
        let t = r.final_pose.translation.vector;
        let w = r.final_pose.rotation.scaled_axis();
        let z0 = scene
            .view(start)
            .map(|(_, d)| d.as_slice().iter().sum::<f64>() / d.len() as f64);
        Self {
            name: s.name.clone(),
            converged: r.converged(),
            steps: r.commands,
            features_in_view_every_step: r.features_in_view_every_step,
            final_pose: Pose {
                translation_m: t.into(),
                rotation_vector_rad: w.into(),
            },
            outcome: format!("{:?}", r.outcome),
            max_depth_ratio: z0.map(|z0| r.max_mean_depth / z0),
            final_image_error_px: Some(r.final_image_error_px).filter(|e| e.is_finite()),
            coarse_commands: r.commands - r.fine_steps,
            fine_commands: r.fine_steps,
        }
    }
}

/// Runs every scenario; the list of results in file order.
pub fn run_all(list: &[Scenario]) -> Result<Vec<ScenarioResult>> {
    use rayon::prelude::*;
    list.par_iter()
        .enumerate()
        .map(|(i, s)| {
            let (scene, pose, cfg) = s
                .build()
                .with_context(|| format!("scenario {i} ({:?})", s.name))?;
            Ok(ScenarioResult::new(
                s,
                &scene,
                &pose,
                &sim::run(&scene, pose, &cfg),
            ))
        })
        .collect()
}

pub fn run_file(file: &Path, out: &Path) -> Result<()> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let list = parse(&text).with_context(|| format!("in {}", file.display()))?;
    let results = run_all(&list)?;
    let path = out.join("results.json");
    super::write_json(&path, &results)?;
    for r in &results {
        eprintln!("{}: {} after {} commands", r.name, r.outcome, r.steps);
    }
    eprintln!("{} scenarios written to {}", results.len(), path.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> String {
        let path = crate::root().join("scenarios/example.json");
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }

    #[test]
    fn the_example_file_runs_and_its_easy_case_converges() {
        let list = parse(&example()).unwrap_or_else(|e| panic!("{e:#}"));
        let results = run_all(&list).unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!(results.len(), list.len());
        let easy = results
            .iter()
            .find(|r| r.name == "easy-true-depth")
            .unwrap_or_else(|| panic!("no easy-true-depth scenario"));
        assert!(
            easy.converged && easy.features_in_view_every_step,
            "{easy:?}"
        );
        assert!((2..50).contains(&easy.steps), "steps {}", easy.steps);
        let t = Vector3::from(easy.final_pose.translation_m);
        assert!(t.norm() < 0.05, "{t:?}");
        // The file `--scenarios` writes reads back through the same type (the run is
        // deterministic: the same results).
        let dir = std::env::temp_dir().join(format!("vs-scenarios-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        let file = crate::root().join("scenarios/example.json");
        run_file(&file, &dir).unwrap_or_else(|e| panic!("{e:#}"));
        let text =
            std::fs::read_to_string(dir.join("results.json")).unwrap_or_else(|e| panic!("{e}"));
        let back: Vec<ScenarioResult> =
            serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back, results);
        std::fs::remove_dir_all(&dir).ok();
        // Deterministic with true depths and no noise.
        let again = run_all(&list).unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!(results, again);
    }

    /// `law` absent: the shipped loop, which takes the classical laws' 180° failure; the
    /// results carry the issue-15 fields.
    #[test]
    fn the_shipped_default_takes_half_a_turn_and_reports_the_new_fields() {
        let list = parse(&example()).unwrap_or_else(|e| panic!("{e:#}"));
        let results = run_all(&list).unwrap_or_else(|e| panic!("{e:#}"));
        for name in [
            "rotz-180-shipped-default",
            "tilted-plane-two-half-d-start-depth-x3",
        ] {
            let r = results
                .iter()
                .find(|r| r.name == name)
                .unwrap_or_else(|| panic!("no {name}"));
            assert!(r.converged && r.features_in_view_every_step, "{r:?}");
            let ratio = r.max_depth_ratio.unwrap_or(f64::NAN);
            assert!((0.9..1.1).contains(&ratio), "{r:?}");
            assert!(r.final_image_error_px.is_some_and(|e| e < 1.0), "{r:?}");
            assert!(r.fine_commands > 0, "{r:?}");
            assert_eq!(r.coarse_commands + r.fine_commands, r.steps, "{r:?}");
        }
        let easy = results.iter().find(|r| r.name == "easy-traditional");
        // A named law keeps the single phase: no fine commands.
        assert_eq!(easy.map(|r| r.fine_commands), Some(0));
    }

    #[test]
    fn the_classic_180_degree_case_is_reported_not_converged_for_the_traditional_law() {
        let list = parse(&example()).unwrap_or_else(|e| panic!("{e:#}"));
        let results = run_all(&list).unwrap_or_else(|e| panic!("{e:#}"));
        let r = results
            .iter()
            .find(|r| r.name == "rotz-180-traditional-unmonitored")
            .unwrap_or_else(|| panic!("no rotz-180 scenario"));
        assert!(!r.converged, "{r:?}");
    }

    fn one(extra: &str) -> String {
        format!(
            r#"[{{"name": "x", "target_points_m": [[-0.1,-0.07,0.6],[0.1,-0.07,0.6],[0.1,0.07,0.6],[-0.1,0.07,0.6]],
                "initial_pose": {{"translation_m": [0,0,-0.1], "rotation_vector_rad": [0,0,0.2]}},
                "law": "traditional", "monitor": null, "depth": "true"{extra}}}]"#
        )
    }

    #[test]
    fn defaults_and_the_minimal_form_parse() {
        let list = parse(&one("")).unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!(list[0].law, Some(LawKind::Traditional));
        assert_eq!(list[0].lambda, 0.6);
        assert_eq!(list[0].threshold, 0.02);
        assert_eq!(list[0].depth, DepthSpec::True);
        let c = parse(&one(r#", "depth": {"constant_m": 0.5}"#));
        // The key is given twice: serde refuses duplicates.
        assert!(c.is_err());
    }

    #[test]
    fn bad_files_give_clear_errors() {
        let cases = [
            (one(r#", "lambda_typo": 1"#), "unknown field `lambda_typo`"),
            (one(r#", "lambda": 3"#), "lambda"),
            (one(r#", "noise_px": -1"#), "noise_px"),
            (one(r#", "max_steps": 0"#), "max_steps"),
            (one(r#", "interaction": "avg""#), "unknown variant `avg`"),
            (
                one("").replace(r#""depth": "true""#, r#""depth": "oracle""#),
                "depth must be",
            ),
            (
                one("").replace(r#""depth": "true""#, r#""depth": {"constant_m": -1}"#),
                "constant_m",
            ),
            (
                one("").replace(r#", "monitor": null"#, ""),
                "missing field `monitor`",
            ),
            (
                one("").replace("[-0.1,0.07,0.6]", "[-0.1,0.07,-0.6]"),
                "in front",
            ),
            (one("").replace(",[-0.1,0.07,0.6]", ""), "3 points"),
            ("[]".to_string(), "no scenario"),
            ("[{".to_string(), "EOF"),
            ("{}".to_string(), "expected a sequence"),
        ];
        for (text, want) in cases {
            let e = match parse(&text) {
                Ok(_) => panic!("accepted: {text}"),
                Err(e) => format!("{e:#}"),
            };
            assert!(e.contains(want), "{want:?} not in {e:?}");
        }
        let named = parse(&one(r#", "noise_px": -1"#))
            .err()
            .map(|e| format!("{e:#}"));
        assert!(named.is_some_and(|e| e.contains("scenario 0 (\"x\")")));
    }
}
