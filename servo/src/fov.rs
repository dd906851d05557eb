//! The predictive field-of-view guard, after the monitor (eq 11–12): the step's predicted
//! features must stay inside the image with a margin, else the step is scaled down — never
//! turned — until they do; a step that cannot be made safe is refused (the controller holds).
//!
//! Prediction: each point `P = z m` (its current depth estimate) seen from the camera after the
//! increment `T = exp(s·u)`: `P' = T⁻¹ P`, projected. A point already inside the margin band
//! (or the law's target is there) may stay where it is or move inward, never further out.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::camera::Intrinsics;
use crate::error::ServoError;
use crate::features::{Depths, Features, MAX_POINTS};
use crate::pose::Increment;

/// Halvings of the step tried before it is refused: down to 2⁻¹⁰ of the monitored step.
pub const MAX_HALVINGS: u32 = 10;
/// Nearest a predicted point may come to the camera plane (m).
const MIN_DEPTH_M: f64 = 1e-3;

/// The image the features must stay in, and the margin (px) from its border.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FovGuard {
    pub intrinsics: Intrinsics,
    pub margin_px: f64,
}

impl FovGuard {
    /// The paper's camera (eq 13) with a 20 px margin.
    pub const PAPER: FovGuard = FovGuard {
        intrinsics: Intrinsics::PAPER,
        margin_px: 20.0,
    };

    pub fn validate(&self) -> Result<(), ServoError> {
        let k = &self.intrinsics;
        for (key, v) in [("intrinsics kx", k.kx), ("intrinsics ky", k.ky)] {
            ServoError::check_positive(key, v)?;
        }
        let half = f64::from(k.width.min(k.height)) / 2.0;
        if !(self.margin_px.is_finite() && self.margin_px >= 0.0 && self.margin_px < half) {
            return Err(ServoError::InvalidParameter {
                key: "fov margin_px",
                value: self.margin_px,
                allowed: "[0, half the smaller image side)",
            });
        }
        Ok(())
    }

    /// How far (px) a normalized point lies outside the safe rectangle; 0 inside.
    fn outside(&self, x: f64, y: f64) -> f64 {
        let k = &self.intrinsics;
        let (u, v) = (k.kx * x + k.u0, k.ky * y + k.v0);
        let m = self.margin_px;
        let (w, h) = (f64::from(k.width) - 1.0 - m, f64::from(k.height) - 1.0 - m);
        (m - u).max(u - w).max(m - v).max(v - h).max(0.0)
    }

    /// Whether the step `cmd` keeps every point in front of the camera and none further
    /// outside the safe rectangle than it is now (`now[i]`, from [`FovGuard::outside`]);
    /// `Err(i)` names the first point that is not.
    fn safe(
        &self,
        features: &Features,
        depths: &Depths,
        now: &[f64; MAX_POINTS],
        cmd: &Increment,
    ) -> Result<(), usize> {
        // P' = T⁻¹ P = Rᵀ (P − t): one rotation matrix for all the points.
        let t = cmd.exp();
        let r_t = t.rotation.to_rotation_matrix().transpose();
        let o = t.translation.vector;
        for (i, (m, &z)) in features.points().iter().zip(depths.as_slice()).enumerate() {
            let q = r_t * (Vector3::new(m.x * z, m.y * z, z) - o);
            if q.z < MIN_DEPTH_M {
                return Err(i);
            }
            if self.outside(q.x / q.z, q.y / q.z) > now[i] + 1e-9 {
                return Err(i);
            }
        }
        Ok(())
    }

    /// How far each current point lies outside the safe rectangle (px; 0 inside).
    fn outside_now(&self, features: &Features) -> [f64; MAX_POINTS] {
        let mut now = [0.0; MAX_POINTS];
        for (o, m) in now.iter_mut().zip(features.points()) {
            *o = self.outside(m.x, m.y);
        }
        now
    }

    /// The factor in `(0, 1]` the step `cmd` must be scaled by to be safe (1: as it is), by
    /// halving; [`ServoError::FieldOfView`] if [`MAX_HALVINGS`] halvings do not make it safe.
    pub fn scale(
        &self,
        features: &Features,
        depths: &Depths,
        cmd: &Increment,
    ) -> Result<f64, ServoError> {
        if depths.len() != features.len() {
            return Err(ServoError::SizeMismatch {
                what: "depths",
                got: depths.len(),
                expected: features.len(),
            });
        }
        let now = self.outside_now(features);
        let mut s = 1.0;
        let mut first = 0;
        for i in 0..=MAX_HALVINGS {
            match self.safe(features, depths, &now, &cmd.scaled(s)) {
                Ok(()) => return Ok(s),
                Err(p) if i == 0 => first = p,
                Err(_) => {}
            }
            s *= 0.5;
        }
        Err(ServoError::FieldOfView { index: first })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> (Features, Depths) {
        let f =
            Features::from_slice(&[[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]]).unwrap();
        (f, Depths::constant("z", 4, 0.6).unwrap())
    }

    #[test]
    fn a_step_that_stays_inside_is_not_scaled() {
        let (f, z) = square();
        let g = FovGuard::PAPER;
        let cmd = Increment::new(Vector3::new(0.01, 0.0, 0.02), Vector3::new(0.0, 0.0, 0.1));
        assert_eq!(g.scale(&f, &z, &cmd), Ok(1.0));
    }

    #[test]
    fn a_step_that_would_leave_the_image_is_scaled_to_stay_inside() {
        let (f, z) = square();
        let g = FovGuard::PAPER;
        // 0.3 m sideways at 0.6 m: the points would move ~950 px; the image is 1626 wide.
        let cmd = Increment::new(Vector3::new(0.3, 0.0, 0.0), Vector3::zeros());
        let s = g.scale(&f, &z, &cmd).unwrap();
        assert!(s < 1.0 && s > 0.0, "{s}");
        // The scaled step is safe and twice it is not: the largest power of two.
        let now = g.outside_now(&f);
        assert!(g.safe(&f, &z, &now, &cmd.scaled(s)).is_ok());
        assert!(g.safe(&f, &z, &now, &cmd.scaled(2.0 * s)).is_err());
        // Direction unchanged: the result is a multiple of the command by construction.
    }

    #[test]
    fn a_step_into_the_margin_from_its_edge_or_behind_the_camera_is_refused() {
        let g = FovGuard::PAPER;
        // A point exactly on the margin's edge (u = 20 px) moving outward: no scale helps.
        let x = (20.0 - g.intrinsics.u0) / g.intrinsics.kx;
        let f = Features::from_slice(&[[x, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]]).unwrap();
        let z = Depths::constant("z", 4, 0.6).unwrap();
        let out = Increment::new(Vector3::new(0.05, 0.0, 0.0), Vector3::zeros());
        assert_eq!(
            g.scale(&f, &z, &out),
            Err(ServoError::FieldOfView { index: 0 })
        );
        // The same point moving inward is fine.
        assert_eq!(g.scale(&f, &z, &out.scaled(-1.0)), Ok(1.0));
        // Driving 1 m forward through a target 0.6 m ahead: scaled until it stays in front.
        let (f, z) = square();
        let through = Increment::new(Vector3::new(0.0, 0.0, 1.0), Vector3::zeros());
        let s = g.scale(&f, &z, &through).unwrap();
        assert!(s <= 0.5, "{s}");
    }

    #[test]
    fn a_bad_margin_is_refused() {
        let mut g = FovGuard::PAPER;
        g.margin_px = -1.0;
        assert!(g.validate().is_err());
        g.margin_px = 700.0;
        assert!(g.validate().is_err());
        assert!(FovGuard::PAPER.validate().is_ok());
    }
}
