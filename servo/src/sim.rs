//! The simulated plant, pure math: an ideal pinhole camera (eq 13, 1626 × 1238) looking at
//! target points ([`Scene`]), its feature noise, and the robot that moves it by each commanded
//! increment (the SE(3) exponential map, through a hand-eye error: [`Plant::execute`]), with
//! field-of-view and behind-camera checks on every view. The closed loop around it is
//! `controller::sim`, which drives the controller's state machine (the daemon's logic) against
//! this plant: one orchestrator, in one place.
//!
//! Frames: the world frame is the desired camera frame; `pose` is the current camera frame
//! expressed in it, so the run has converged in pose when `pose` is the identity.

use nalgebra::{Isometry3, Point3, Vector2, Vector3};
use rand::{SeedableRng, rngs::StdRng};
use rand_distr::{Distribution, Normal};

use crate::camera::{Intrinsics, project};
use crate::error::ServoError;
use crate::features::{Depths, Features, MAX_POINTS};
use crate::pose::Increment;

/// Table I of the paper: the desired features (normalized coordinates, eq 1).
pub const TABLE_I: [[f64; 2]; 4] = [
    [-0.3442, -0.1831],
    [0.3331, -0.1916],
    [0.3359, 0.2154],
    [-0.3356, 0.2335],
];

/// A scene: target points in the desired camera frame, seen by a camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub points: Vec<Point3<f64>>,
    pub intrinsics: Intrinsics,
}

impl Scene {
    /// The paper's scene: a rectangle whose desired view is Table I at 0.6 m depth.
    pub fn paper() -> Self {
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

/// Why the plant has no view to give.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ViewLost {
    #[error("a feature left the image")]
    LeftImage,
    #[error("a point went behind the camera")]
    BehindCamera,
    #[error("the noisy features are not a feature set: {0}")]
    Invalid(ServoError),
}

/// What the camera sees from the current pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// The features with the camera's noise (normalized coordinates).
    pub features: Features,
    /// The true depths of the points (an oracle's knowledge; the controller estimates them).
    pub depths: Depths,
}

/// The camera motion the robot really executes for a commanded increment `inc`.
///
/// `error` is a hand-eye calibration error `E = M_cal⁻¹ M_true` (eq 15's calibrated matrix
/// against the true one). The robot turns a commanded camera increment `T` into a flange
/// motion with `M_cal` (eq 16), which moves the real camera by
/// `M_true⁻¹ M_cal T M_cal⁻¹ M_true = E⁻¹ T E`. `None`: perfect calibration, `T` itself.
pub fn executed(inc: &Increment, error: Option<&Isometry3<f64>>) -> Isometry3<f64> {
    let t = inc.exp();
    match error {
        Some(e) => e.inverse() * t * e,
        None => t,
    }
}

/// The camera on the robot in front of a scene: where it is, what it sees (with seeded
/// Gaussian pixel noise) and how a commanded increment moves it ([`executed`]).
#[derive(Debug, Clone)]
pub struct Plant<'a> {
    scene: &'a Scene,
    pose: Isometry3<f64>,
    execution: Option<Isometry3<f64>>,
    rng: StdRng,
    noise: Option<Normal<f64>>,
}

impl<'a> Plant<'a> {
    /// The camera at `pose` (in the desired frame); `noise_px` is the standard deviation of
    /// each pixel coordinate (0: none), drawn from a generator seeded with `seed`;
    /// `execution` is the hand-eye error of [`executed`].
    pub fn new(
        scene: &'a Scene,
        pose: Isometry3<f64>,
        noise_px: f64,
        seed: u64,
        execution: Option<Isometry3<f64>>,
    ) -> Self {
        let noise = (noise_px > 0.0)
            .then(|| Normal::new(0.0, noise_px).ok())
            .flatten();
        Self {
            scene,
            pose,
            execution,
            rng: StdRng::seed_from_u64(seed),
            noise,
        }
    }

    pub fn scene(&self) -> &'a Scene {
        self.scene
    }

    /// The camera pose in the desired frame.
    pub fn pose(&self) -> Isometry3<f64> {
        self.pose
    }

    /// One camera image: every point in front of the camera and inside the image, or why not.
    pub fn observe(&mut self) -> Result<Observation, ViewLost> {
        let (f, depths) = self.scene.view(&self.pose).ok_or(ViewLost::BehindCamera)?;
        if !self.scene.in_view(&f) {
            return Err(ViewLost::LeftImage);
        }
        let Some(noise) = self.noise else {
            return Ok(Observation {
                features: f,
                depths,
            });
        };
        let k = &self.scene.intrinsics;
        let rng = &mut self.rng;
        let noisy = f.points().iter().map(|p| {
            Vector2::new(
                p.x + noise.sample(rng) / k.kx,
                p.y + noise.sample(rng) / k.ky,
            )
        });
        let features = Features::from_iter_checked("features", noisy).map_err(ViewLost::Invalid)?;
        Ok(Observation { features, depths })
    }

    /// The robot executes the commanded camera increment `inc` (through the hand-eye error).
    pub fn execute(&mut self, inc: &Increment) {
        self.pose *= executed(inc, self.execution.as_ref());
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

    fn start() -> Isometry3<f64> {
        offset_pose(
            Vector3::new(0.05, -0.1, 0.3),
            Vector3::new(0.02, -0.01, -0.1),
            0.6,
        )
    }

    fn probe() -> Increment {
        crate::depth::DepthConfig::default().probe
    }

    #[test]
    fn an_exact_execution_transform_changes_nothing() {
        let scene = Scene::rectangle(0.2, 0.14, 0.6);
        let mut a = Plant::new(&scene, start(), 0.0, 0, None);
        let mut b = Plant::new(&scene, start(), 0.0, 0, Some(Isometry3::identity()));
        let inc = Increment::new(
            Vector3::new(0.01, -0.02, 0.03),
            Vector3::new(0.05, 0.0, -0.1),
        );
        a.execute(&inc);
        b.execute(&inc);
        let want = start() * inc.exp();
        assert!((a.pose().translation.vector - want.translation.vector).norm() < 1e-15);
        assert!((a.pose().translation.vector - b.pose().translation.vector).norm() < 1e-12);
        assert!(a.pose().rotation.angle_to(&b.pose().rotation) < 1e-12);
    }

    #[test]
    fn a_wrong_hand_eye_moves_the_camera_as_the_flange_dictates() {
        let cal = HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
            .map_or_else(|e| panic!("paper hand-eye: {e}"), |h| h.m_ex);
        let perturb = Increment::new(
            Vector3::new(0.005, 0.0, 0.0),
            Vector3::new(0.0, 1f64.to_radians(), 0.0),
        )
        .exp();
        let truth = cal * perturb;
        let err = cal.inverse() * truth;
        let scene = Scene::rectangle(0.2, 0.14, 0.6);
        let mut plant = Plant::new(&scene, start(), 0.0, 0, Some(err));
        plant.execute(&probe());
        // Replay the probe through the robot: flange F, true camera F·M_true, flange motion from
        // the calibrated matrix (eq 16).
        let flange =
            Increment::new(Vector3::new(0.4, 0.1, 0.6), Vector3::new(0.2, -1.0, 0.3)).exp();
        let t_e = cal * probe().exp() * cal.inverse();
        let c0 = flange * truth;
        let c1 = flange * t_e * truth;
        let want = start() * (c0.inverse() * c1);
        let got = plant.pose();
        assert!((got.translation.vector - want.translation.vector).norm() < 1e-12);
        assert!(got.rotation.angle_to(&want.rotation) < 1e-12);
        // The error is real: the executed probe differs from the commanded one by millimetres.
        let nominal = start() * probe().exp();
        assert!((got.translation.vector - nominal.translation.vector).norm() > 1e-4);
    }

    #[test]
    fn the_noise_is_seeded_and_of_the_stated_size() {
        let scene = Scene::rectangle(0.2, 0.14, 0.6);
        let exact = scene.view(&start()).map(|v| v.0);
        let exact = exact.unwrap_or_else(|| panic!("in front"));
        let draws = |seed| {
            let mut p = Plant::new(&scene, start(), 0.5, seed, None);
            (0..500)
                .map(|_| p.observe().unwrap_or_else(|e| panic!("{e}")).features)
                .collect::<Vec<_>>()
        };
        let (a, b, c) = (draws(7), draws(7), draws(8));
        assert_eq!(a, b);
        assert_ne!(a, c);
        // The pixel residuals' standard deviation is the configured 0.5 px.
        let k = scene.intrinsics;
        let mut sq = 0.0;
        let mut n = 0.0;
        for f in &a {
            for (p, q) in f.points().iter().zip(exact.points()) {
                sq += ((p.x - q.x) * k.kx).powi(2) + ((p.y - q.y) * k.ky).powi(2);
                n += 2.0;
            }
        }
        let sd = (sq / n).sqrt();
        assert!((sd - 0.5).abs() < 0.03, "{sd}");
        // And none without noise.
        let mut quiet = Plant::new(&scene, start(), 0.0, 7, None);
        assert_eq!(quiet.observe().map(|o| o.features), Ok(exact));
    }

    #[test]
    fn a_view_out_of_the_image_or_behind_the_camera_is_lost() {
        let scene = Scene::rectangle(0.2, 0.14, 0.6);
        let aside = Isometry3::translation(0.6, 0.0, 0.0);
        let mut p = Plant::new(&scene, aside, 0.0, 0, None);
        assert_eq!(p.observe(), Err(ViewLost::LeftImage));
        let turned = offset_pose(
            Vector3::new(0.0, std::f64::consts::PI, 0.0),
            Vector3::zeros(),
            0.0,
        );
        let mut p = Plant::new(&scene, turned, 0.0, 0, None);
        assert_eq!(p.observe(), Err(ViewLost::BehindCamera));
    }
}
