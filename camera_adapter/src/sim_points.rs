//! `sim-points`: a simulated camera that projects known target points.
//!
//! The camera pose is the robot's end-effector pose composed with this source's own, *true*
//! hand-eye transform (which may differ from the calibrated one the robot uses, as a real
//! calibration does). Each target point is projected (eq 1), distorted (eq 14), converted to
//! pixels with the intrinsics (eq 13), perturbed by pixel noise, checked against the image
//! bounds, and then undistorted and normalized again, as a detector's output would be.

use ipc_types::{FeatureFrame, FrameStatus, MAX_POINTS, RobotState};
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use servo::camera::{self, Distortion, Intrinsics};

use crate::source::{FrameSource, SourceError};

/// Settings of the simulated camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimPointsConfig {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    /// The true `M_ex`: camera frame in the end-effector frame.
    pub hand_eye: Isometry3<f64>,
    /// Target points in the robot base frame (the first `point_count` are used).
    pub targets: [Point3<f64>; MAX_POINTS],
    pub point_count: usize,
    /// Standard deviation of the pixel noise per coordinate (px); 0 disables it.
    pub pixel_noise_px: f64,
    /// A point closer than this to the image border counts as outside (px).
    pub margin_px: f64,
    pub seed: u64,
}

/// The simulated camera.
#[derive(Debug)]
pub struct SimPoints {
    config: SimPointsConfig,
    rng: StdRng,
    noise: Option<Normal<f64>>,
}

impl SimPoints {
    pub fn new(config: SimPointsConfig) -> Self {
        let noise = if config.pixel_noise_px > 0.0 {
            Normal::new(0.0, config.pixel_noise_px).ok()
        } else {
            None
        };
        Self {
            rng: StdRng::seed_from_u64(config.seed),
            noise,
            config,
        }
    }

    /// The end-effector pose a RobotState carries.
    pub fn pose_of(state: &RobotState) -> Result<Isometry3<f64>, SourceError> {
        let t = state.translation_m;
        let q = state.rotation_xyzw;
        if !t.iter().chain(q.iter()).all(|v| v.is_finite()) {
            return Err(SourceError::InvalidPose {
                seq: state.header.seq,
                reason: "non-finite",
            });
        }
        let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
        let norm = quat.norm();
        // A unit quaternion within rounding; anything else is a corrupt message.
        if (norm - 1.0).abs() > 1e-6 {
            return Err(SourceError::InvalidPose {
                seq: state.header.seq,
                reason: "quaternion is not unit",
            });
        }
        Ok(Isometry3::from_parts(
            Translation3::from(Vector3::from(t)),
            UnitQuaternion::from_quaternion(quat),
        ))
    }

    /// The latest RobotState and its end-effector pose: what a simulated camera renders from.
    pub fn latest_pose(
        latest: Option<&RobotState>,
    ) -> Result<(&RobotState, Isometry3<f64>), SourceError> {
        let state = latest.ok_or(SourceError::NoRobotState)?;
        Ok((state, Self::pose_of(state)?))
    }

    /// Renders the frame a camera at `camera_pose` (in the base frame) sees.
    pub fn render(&mut self, camera_pose: &Isometry3<f64>, out: &mut FeatureFrame) {
        let c = &self.config;
        let n = c.point_count.min(MAX_POINTS);
        let mut valid = 0;
        for i in 0..n {
            out.valid[i] = 0;
            out.normalized[i] = [0.0; 2];
            out.pixels[i] = [0.0; 2];
            let p = camera_pose.inverse_transform_point(&c.targets[i]);
            let Some(xy) = camera::project(&p) else {
                continue;
            };
            let mut px = c.intrinsics.to_pixel(c.distortion.distort(xy));
            if let Some(noise) = self.noise {
                px += Vector2::new(noise.sample(&mut self.rng), noise.sample(&mut self.rng));
            }
            let inside =
                px.x.is_finite() && px.y.is_finite() && c.intrinsics.contains(px, c.margin_px);
            if !inside {
                continue;
            }
            let xy_u = c.distortion.undistort(c.intrinsics.normalize(px));
            out.normalized[i] = [xy_u.x, xy_u.y];
            out.pixels[i] = [px.x, px.y];
            out.valid[i] = 1;
            valid += 1;
        }
        // Bounded by MAX_POINTS = 16.
        out.point_count = n as u8;
        out.status = if valid == n && n > 0 {
            FrameStatus::Ok
        } else if valid == 0 {
            FrameStatus::Lost
        } else {
            FrameStatus::Partial
        }
        .as_u8();
    }
}

impl FrameSource for SimPoints {
    fn name(&self) -> &'static str {
        "sim-points"
    }

    fn next_frame(
        &mut self,
        latest: Option<&RobotState>,
        now_ns: u64,
    ) -> Result<FeatureFrame, SourceError> {
        let (state, ee) = Self::latest_pose(latest)?;
        let camera_pose = ee * self.config.hand_eye;
        let mut frame = FeatureFrame {
            capture_ns: now_ns,
            robot_state_seq: state.header.seq,
            ..Default::default()
        };
        self.render(&camera_pose, &mut frame);
        frame.detect_ns = ipc_types::ipc::monotonic_ns();
        Ok(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(noise: f64) -> SimPointsConfig {
        let mut targets = [Point3::origin(); MAX_POINTS];
        targets[0] = Point3::new(-0.1, -0.1, 0.6);
        targets[1] = Point3::new(0.1, -0.1, 0.6);
        targets[2] = Point3::new(0.1, 0.1, 0.6);
        targets[3] = Point3::new(5.0, 0.0, 0.6); // far outside the image
        SimPointsConfig {
            intrinsics: Intrinsics::PAPER,
            distortion: Distortion::PAPER,
            hand_eye: Isometry3::identity(),
            targets,
            point_count: 4,
            pixel_noise_px: noise,
            margin_px: 0.0,
            seed: 3,
        }
    }

    #[test]
    fn points_outside_the_image_are_invalid_and_inside_ones_round_trip() {
        let mut s = SimPoints::new(config(0.0));
        let mut f = FeatureFrame::default();
        s.render(&Isometry3::identity(), &mut f);
        assert_eq!(f.status(), Some(FrameStatus::Partial));
        assert_eq!(&f.valid[..4], &[1, 1, 1, 0]);
        assert_eq!(f.normalized[3], [0.0, 0.0]);
        let x = f.normalized[0];
        assert!(
            (x[0] + 0.1 / 0.6).abs() < 1e-9 && (x[1] + 0.1 / 0.6).abs() < 1e-9,
            "{x:?}"
        );
    }

    #[test]
    fn noise_stays_near_a_pixel() {
        let mut s = SimPoints::new(config(0.5));
        let mut f = FeatureFrame::default();
        s.render(&Isometry3::identity(), &mut f);
        let err = (f.normalized[2][0] - 0.1 / 0.6).abs();
        assert!(err < 5.0 / 1896.0, "{err}");
    }

    #[test]
    fn a_corrupt_pose_is_refused() {
        let st = RobotState {
            rotation_xyzw: [0.0, 0.0, 0.0, 2.0],
            ..Default::default()
        };
        assert!(SimPoints::pose_of(&st).is_err());
        let st = RobotState {
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        assert!(SimPoints::pose_of(&st).is_ok());
        let mut s = SimPoints::new(config(0.0));
        assert_eq!(s.next_frame(None, 0), Err(SourceError::NoRobotState));
    }
}
