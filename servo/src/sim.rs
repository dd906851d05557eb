//! In-process closed-loop simulation: an ideal pinhole camera (eq 13, 1626 × 1238) looking at
//! target points, moved by each commanded increment (the SE(3) exponential map), with
//! field-of-view and behind-camera checks on every step. Used by tests, the study and the demo.
//!
//! Frames: the world frame is the desired camera frame; `pose` is the current camera frame
//! expressed in it, so the run has converged in pose when `pose` is the identity.

use nalgebra::{Isometry3, Point3, Vector2, Vector3};
use rand::{SeedableRng, rngs::StdRng};
use rand_distr::{Distribution, Normal};

use crate::camera::{Intrinsics, project};
use crate::depth::{DepthConfig, DepthEstimator};
use crate::error::ServoError;
use crate::features::{Depths, Features, MAX_POINTS};
use crate::law::LawInput;
use crate::pose::Increment;
use crate::servo::{Servo, ServoConfig};

/// Where the law's depths come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DepthSource {
    /// The true depths (an oracle).
    True,
    /// Eq 4 after the initial probe motion, then refined on every step.
    Estimated(DepthConfig),
    /// One constant depth for every point.
    Constant(f64),
}

/// A scene: target points in the desired camera frame, seen by a camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub points: Vec<Point3<f64>>,
    pub intrinsics: Intrinsics,
}

impl Scene {
    /// The paper's scene: a rectangle whose desired view is Table I at 0.6 m depth.
    pub fn paper() -> Self {
        const TABLE_I: [[f64; 2]; 4] = [
            [-0.3442, -0.1831],
            [0.3331, -0.1916],
            [0.3359, 0.2154],
            [-0.3356, 0.2335],
        ];
        let z = 0.6;
        Self {
            points: TABLE_I
                .iter()
                .map(|p| Point3::new(p[0] * z, p[1] * z, z))
                .collect(),
            intrinsics: Intrinsics::PAPER,
        }
    }

    /// A `width × height` m rectangle centred on the optical axis at `depth` m.
    pub fn rectangle(width: f64, height: f64, depth: f64) -> Self {
        let (w, h) = (width / 2.0, height / 2.0);
        Self {
            points: vec![
                Point3::new(-w, -h, depth),
                Point3::new(w, -h, depth),
                Point3::new(w, h, depth),
                Point3::new(-w, h, depth),
            ],
            intrinsics: Intrinsics::PAPER,
        }
    }

    /// Features and depths seen from `pose` without noise; `None` if a point is behind the camera.
    pub fn view(&self, pose: &Isometry3<f64>) -> Option<(Features, Depths)> {
        let mut xy = [Vector2::zeros(); MAX_POINTS];
        let mut z = [0.0; MAX_POINTS];
        let n = self.points.len().min(MAX_POINTS);
        for i in 0..n {
            let c = pose.inverse_transform_point(&self.points[i]);
            xy[i] = project(&c)?;
            z[i] = c.z;
        }
        let f = Features::from_iter_checked("features", xy[..n].iter().copied()).ok()?;
        let d = Depths::from_slice("depths", &z[..n]).ok()?;
        Some((f, d))
    }

    /// Whether every feature lies inside the image.
    pub fn in_view(&self, f: &Features) -> bool {
        f.points()
            .iter()
            .all(|p| self.intrinsics.contains(self.intrinsics.to_pixel(*p), 0.0))
    }
}

/// Settings of one simulated run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimConfig {
    pub servo: ServoConfig,
    pub depth: DepthSource,
    /// Gaussian feature noise, in pixels (each coordinate).
    pub noise_px: f64,
    /// Commands sent at most (the probe counts as one).
    pub max_steps: usize,
    pub seed: u64,
    /// A hand-eye calibration error `E = M_cal⁻¹ M_true` (eq 15's calibrated matrix against
    /// the true one). The robot turns a commanded camera increment `T` into a flange motion
    /// with `M_cal` (eq 16), which moves the real camera by `M_true⁻¹ M_cal T M_cal⁻¹ M_true =
    /// E⁻¹ T E`. The controller (depth estimation included) still believes `T` was executed.
    /// `None`: perfect calibration.
    pub execution: Option<Isometry3<f64>>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            servo: ServoConfig::default(),
            depth: DepthSource::Estimated(DepthConfig::default()),
            noise_px: 0.0,
            max_steps: 200,
            seed: 0,
            execution: None,
        }
    }
}

/// One commanded step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// 0 for the probe, then 1, 2, … for servo steps.
    pub step: usize,
    pub probe: bool,
    /// The (noisy) features the command was computed from.
    pub features: Vec<[f64; 2]>,
    /// Max coordinate error of those features.
    pub error: f64,
    pub increment: Increment,
    pub k: f64,
    pub lambda: f64,
    pub limited: bool,
    /// The depths the law used.
    pub depths: Vec<f64>,
    /// Camera pose in the desired frame after the step.
    pub pose_after: Isometry3<f64>,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Converged,
    /// `max_steps` commands were sent without converging.
    StepLimit,
    /// A feature left the image.
    LeftImage,
    /// A point went behind the camera.
    BehindCamera,
    /// The servo core refused to command.
    Refused(ServoError),
}

/// The trace of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct SimRun {
    pub outcome: Outcome,
    pub records: Vec<StepRecord>,
    /// Commands sent (including the probe).
    pub commands: usize,
    pub features_in_view_every_step: bool,
    /// Final camera pose in the desired camera frame.
    pub final_pose: Isometry3<f64>,
    /// Final (noisy) features.
    pub final_features: Vec<[f64; 2]>,
    /// Largest mean depth of the points over the run (camera retreat).
    pub max_mean_depth: f64,
}

impl SimRun {
    pub fn converged(&self) -> bool {
        self.outcome == Outcome::Converged
    }
}

struct Camera<'a> {
    scene: &'a Scene,
    rng: StdRng,
    noise: Option<Normal<f64>>,
}

impl Camera<'_> {
    fn observe(&mut self, pose: &Isometry3<f64>) -> Result<(Features, Depths), Outcome> {
        let (f, d) = self.scene.view(pose).ok_or(Outcome::BehindCamera)?;
        if !self.scene.in_view(&f) {
            return Err(Outcome::LeftImage);
        }
        let Some(noise) = self.noise else {
            return Ok((f, d));
        };
        let k = &self.scene.intrinsics;
        let rng = &mut self.rng;
        let noisy = f.points().iter().map(|p| {
            Vector2::new(
                p.x + noise.sample(rng) / k.kx,
                p.y + noise.sample(rng) / k.ky,
            )
        });
        let f = Features::from_iter_checked("features", noisy).map_err(Outcome::Refused)?;
        Ok((f, d))
    }
}

/// The camera motion the robot really executes for a commanded increment.
fn executed(inc: &Increment, error: Option<&Isometry3<f64>>) -> Isometry3<f64> {
    let t = inc.exp();
    match error {
        Some(e) => e.inverse() * t * e,
        None => t,
    }
}

fn to_vec(f: &Features) -> Vec<[f64; 2]> {
    f.points().iter().map(|p| [p.x, p.y]).collect()
}

/// Runs the closed loop from `initial_pose` (the camera in the desired frame).
pub fn run(scene: &Scene, initial_pose: Isometry3<f64>, cfg: &SimConfig) -> SimRun {
    let mut out = SimRun {
        outcome: Outcome::StepLimit,
        records: Vec::new(),
        commands: 0,
        features_in_view_every_step: true,
        final_pose: initial_pose,
        final_features: Vec::new(),
        max_mean_depth: 0.0,
    };
    let servo = match Servo::new(cfg.servo) {
        Ok(s) => s,
        Err(e) => {
            out.outcome = Outcome::Refused(e);
            return out;
        }
    };
    let noise = (cfg.noise_px > 0.0)
        .then(|| Normal::new(0.0, cfg.noise_px).ok())
        .flatten();
    let mut cam = Camera {
        scene,
        rng: StdRng::seed_from_u64(cfg.seed),
        noise,
    };
    let (desired, desired_depths) = match scene.view(&Isometry3::identity()) {
        Some(v) => v,
        None => {
            out.outcome = Outcome::BehindCamera;
            return out;
        }
    };
    out.outcome = simulate(&servo, &mut cam, &desired, &desired_depths, cfg, &mut out);
    if !matches!(
        out.outcome,
        Outcome::Converged | Outcome::StepLimit | Outcome::Refused(_)
    ) {
        out.features_in_view_every_step = false;
    }
    out
}

fn simulate(
    servo: &Servo,
    cam: &mut Camera<'_>,
    desired: &Features,
    desired_depths: &Depths,
    cfg: &SimConfig,
    out: &mut SimRun,
) -> Outcome {
    let mut pose = out.final_pose;
    let mut estimator = None;
    let mut last: Option<(Features, Increment)> = None;
    let track_depth = |d: &Depths, out: &mut SimRun| {
        let mean = d.as_slice().iter().sum::<f64>() / d.len().max(1) as f64;
        out.max_mean_depth = out.max_mean_depth.max(mean);
    };
    if let DepthSource::Estimated(dc) = cfg.depth {
        match DepthEstimator::new(dc) {
            Ok(e) => estimator = Some(e),
            Err(e) => return Outcome::Refused(e),
        }
        let (f0, d0) = match cam.observe(&pose) {
            Ok(v) => v,
            Err(o) => return o,
        };
        track_depth(&d0, out);
        pose *= executed(&dc.probe, cfg.execution.as_ref());
        out.commands += 1;
        out.records.push(StepRecord {
            step: 0,
            probe: true,
            error: f0.max_abs_error(desired),
            features: to_vec(&f0),
            increment: dc.probe,
            k: 0.0,
            lambda: 0.0,
            limited: false,
            depths: Vec::new(),
            pose_after: pose,
        });
        out.final_pose = pose;
        last = Some((f0, dc.probe));
    }
    loop {
        let (f, true_depths) = match cam.observe(&pose) {
            Ok(v) => v,
            Err(o) => return o,
        };
        track_depth(&true_depths, out);
        out.final_features = to_vec(&f);
        if let (Some(est), Some((before, inc))) = (estimator.as_mut(), last.as_ref())
            && let Err(e) = est.update(before, &f, inc)
        {
            return Outcome::Refused(e);
        }
        let input_depths = match cfg.depth {
            DepthSource::True => true_depths,
            DepthSource::Estimated(_) => match estimator.as_ref().and_then(|e| e.depths()) {
                Some(d) => *d,
                None => return Outcome::Refused(ServoError::DepthUnavailable { index: 0 }),
            },
            DepthSource::Constant(z) => match Depths::constant("depths", f.len(), z) {
                Ok(d) => d,
                Err(e) => return Outcome::Refused(e),
            },
        };
        let dz = match cfg.depth {
            DepthSource::Constant(z) => match Depths::constant("desired_depths", f.len(), z) {
                Ok(d) => d,
                Err(e) => return Outcome::Refused(e),
            },
            _ => *desired_depths,
        };
        let input = LawInput {
            features: &f,
            desired,
            depths: &input_depths,
            desired_depths: Some(&dz),
        };
        if servo.is_converged(&input) {
            return Outcome::Converged;
        }
        if out.commands >= cfg.max_steps {
            return Outcome::StepLimit;
        }
        let step = match servo.step(&input) {
            Ok(s) => s,
            Err(e) => return Outcome::Refused(e),
        };
        pose *= executed(&step.increment, cfg.execution.as_ref());
        out.commands += 1;
        out.records.push(StepRecord {
            step: out.records.iter().filter(|r| !r.probe).count() + 1,
            probe: false,
            features: to_vec(&f),
            error: f.max_abs_error(desired),
            increment: step.increment,
            k: step.k,
            lambda: step.lambda,
            limited: step.limited,
            depths: input_depths.as_slice().to_vec(),
            pose_after: pose,
        });
        out.final_pose = pose;
        last = Some((f, step.increment));
    }
}

/// An initial camera pose (in the desired frame) from a rotation vector and a translation,
/// applied about the target's centre so the pattern stays roughly in view: the camera is
/// rotated about the point `pivot_depth` metres ahead on its optical axis, then translated.
pub fn offset_pose(
    rotation: Vector3<f64>,
    translation: Vector3<f64>,
    pivot_depth: f64,
) -> Isometry3<f64> {
    let pivot = Vector3::new(0.0, 0.0, pivot_depth);
    let r = Increment::new(Vector3::zeros(), rotation).exp();
    let about_pivot = Isometry3::translation(pivot.x, pivot.y, pivot.z)
        * r
        * Isometry3::translation(-pivot.x, -pivot.y, -pivot.z);
    Isometry3::translation(translation.x, translation.y, translation.z) * about_pivot
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::handeye::HandEye;
    use crate::law::{Law, LawKind};

    fn cfg(execution: Option<Isometry3<f64>>) -> SimConfig {
        SimConfig {
            servo: ServoConfig {
                law: Law {
                    kind: LawKind::Traditional,
                    ..Law::default()
                },
                ..ServoConfig::default()
            },
            execution,
            ..SimConfig::default()
        }
    }

    fn start() -> Isometry3<f64> {
        offset_pose(
            Vector3::new(0.05, -0.1, 0.3),
            Vector3::new(0.02, -0.01, -0.1),
            0.6,
        )
    }

    #[test]
    fn an_exact_execution_transform_changes_nothing() {
        let scene = Scene::rectangle(0.2, 0.14, 0.6);
        let a = run(&scene, start(), &cfg(None));
        let b = run(&scene, start(), &cfg(Some(Isometry3::identity())));
        assert!(a.converged());
        assert_eq!(a.commands, b.commands);
        assert!((a.final_pose.translation.vector - b.final_pose.translation.vector).norm() < 1e-12);
    }

    #[test]
    fn a_wrong_hand_eye_moves_the_camera_as_the_flange_dictates() {
        let cal = HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
            .map(|h| h.m_ex)
            .unwrap_or_else(|e| panic!("paper hand-eye: {e}"));
        let perturb = Increment::new(
            Vector3::new(0.005, 0.0, 0.0),
            Vector3::new(0.0, 1f64.to_radians(), 0.0),
        )
        .exp();
        let truth = cal * perturb;
        let err = cal.inverse() * truth;
        let scene = Scene::rectangle(0.2, 0.14, 0.6);
        let r = run(&scene, start(), &cfg(Some(err)));
        // Replay the probe through the robot: flange F, true camera F·M_true, flange motion from
        // the calibrated matrix (eq 16).
        let probe = DepthConfig::default().probe;
        let flange =
            Increment::new(Vector3::new(0.4, 0.1, 0.6), Vector3::new(0.2, -1.0, 0.3)).exp();
        let t_e = cal * probe.exp() * cal.inverse();
        let c0 = flange * truth;
        let c1 = flange * t_e * truth;
        let want = start() * (c0.inverse() * c1);
        let got = r.records[0].pose_after;
        assert!((got.translation.vector - want.translation.vector).norm() < 1e-12);
        assert!(got.rotation.angle_to(&want.rotation) < 1e-12);
        // The error is real: the executed probe differs from the commanded one by millimetres.
        let nominal = start() * probe.exp();
        assert!((got.translation.vector - nominal.translation.vector).norm() > 1e-4);
        // IBVS still converges through a 1° / 5 mm hand-eye error.
        assert!(r.converged(), "{:?}", r.outcome);
    }
}
