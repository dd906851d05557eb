//! 2½-D visual servoing (Malis, Chaumette, Boudet, "2 1/2 D Visual Servoing", IEEE T-RA
//! 15(2), 1999): the rotation from the homography between the desired and the current view,
//! the translation from one image point and the log of its depth ratio.
//!
//! With `R, t` the desired camera frame in the current one, from the homography and the taught
//! plane normal `n*` in closed form ([`homography::decompose_with_normal`]: no eigen-
//! decomposition, no choice among the general decomposition's solutions):
//! - rotation error `θu` of `R` (§ III-A): `ω = λ θu` makes `θu` decay exponentially
//!   (`d(θu)/dt = L_ω ω`, `L_ω θu = θu`), so a rotation of any angle below π, and of exactly π,
//!   is taken along its geodesic — no retreat, no singularity at 180° about the optical axis;
//! - extended image coordinates of a reference point `p_e = (x, y, log Z)` (§ III-B) with
//!   `e_v = p_e − p_e*`, `log Z/Z* = log (H m*)_z` from the homography (no depth estimate):
//!   `ė_v = L_v v + L_vω ω`, `L_v = (1/Z)[−1 0 x; 0 −1 y; 0 0 −1]`,
//!   `L_vω = [xy −(1+x²) y; 1+y² −xy −x; −y x 0]`, so `v = −L_v⁻¹(λ e_v + L_vω ω)` (§ IV), with
//!   `L_v⁻¹ = Z[−1 0 −x; 0 −1 −y; 0 0 −1]` in closed form (never singular for `Z > 0`).
//!
//! The reference point is the desired points' centroid ray `m*` (a point of the plane); its
//! current image and depth ratio come from the homography, which averages every point's
//! noise. `Z* = d*/(n*ᵀ m*)` from the plane taught with the desired view ([`DesiredPlane`]).

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::ServoError;
use crate::features::Features;
use crate::homography;
use crate::law::UnitCommand;
use crate::pose::Increment;

/// The target's plane in the desired camera frame: `n*ᵀ P = d*` (from teaching).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DesiredPlane {
    /// Unit normal, pointing away from the camera (`n*_z > 0` for a plane in front).
    pub normal: Vector3<f64>,
    /// Distance from the desired camera centre to the plane (m).
    pub distance_m: f64,
}

impl Default for DesiredPlane {
    /// A fronto-parallel plane at 0.6 m (the paper's and the study's desired depth).
    fn default() -> Self {
        Self {
            normal: Vector3::z(),
            distance_m: 0.6,
        }
    }
}

impl DesiredPlane {
    pub fn validate(&self) -> Result<(), ServoError> {
        ServoError::check_positive("plane distance_m", self.distance_m)?;
        let n = self.normal.norm();
        if !(n.is_finite() && (n - 1.0).abs() < 1e-6 && self.normal.z > 0.0) {
            return Err(ServoError::InvalidParameter {
                key: "plane normal",
                value: n,
                allowed: "a unit vector with z > 0 (the plane in front of the desired camera)",
            });
        }
        Ok(())
    }
}

/// The 2½-D command for λ = 1. `condition` is the homography's ([`homography::Homography`]).
pub fn unit_command(
    current: &Features,
    desired: &Features,
    plane: &DesiredPlane,
    max_condition: f64,
) -> Result<UnitCommand, ServoError> {
    let h = homography::estimate(desired, current, max_condition)?;
    let (euclidean, motion) = homography::decompose_with_normal(&h, &plane.normal)?;
    // θu of R (the desired frame's orientation in the current one): the rotation to make.
    // Through the quaternion (Shepperd's method): exact at 0 and at π, where acos of the
    // trace is not.
    let theta_u =
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(motion.rotation))
            .scaled_axis();
    let w = theta_u;
    // The reference point: the centroid ray of the desired points.
    let n = desired.len() as f64;
    let c = desired
        .points()
        .iter()
        .fold(nalgebra::Vector2::zeros(), |a, p| a + p)
        / n;
    let m_star = Vector3::new(c.x, c.y, 1.0);
    let z_star = plane.distance_m / plane.normal.dot(&m_star);
    let ratio = euclidean.depth_ratio(&m_star);
    if !(z_star > 0.0 && ratio > 0.0 && z_star.is_finite() && ratio.is_finite()) {
        return Err(ServoError::RankDeficient {
            which: "2.5-D reference point (behind the camera)",
        });
    }
    let m = h.transfer(&m_star);
    let (x, y, z) = (m.x, m.y, ratio * z_star);
    let e_v = Vector3::new(x - m_star.x, y - m_star.y, ratio.ln());
    let l_vw = Matrix3::new(
        x * y,
        -(1.0 + x * x),
        y,
        1.0 + y * y,
        -x * y,
        -x,
        -y,
        x,
        0.0,
    );
    let l_v_inv = Matrix3::new(-1.0, 0.0, -x, 0.0, -1.0, -y, 0.0, 0.0, -1.0) * z;
    let v = -(l_v_inv * (e_v + l_vw * w));
    UnitCommand::checked(Increment::new(v, w), h.condition)
}

#[cfg(test)]
mod tests {
    use nalgebra::{Isometry3, Point3, Vector2};

    use super::*;

    fn target() -> [Point3<f64>; 4] {
        [
            Point3::new(-0.1, -0.07, 0.6),
            Point3::new(0.1, -0.07, 0.6),
            Point3::new(0.1, 0.07, 0.6),
            Point3::new(-0.1, 0.07, 0.6),
        ]
    }

    fn view(pose: &Isometry3<f64>) -> Features {
        Features::from_iter_checked(
            "view",
            target().iter().map(|p| {
                let c = pose.inverse_transform_point(p);
                Vector2::new(c.x / c.z, c.y / c.z)
            }),
        )
        .unwrap()
    }

    fn command(pose: &Isometry3<f64>) -> Increment {
        let d = view(&Isometry3::identity());
        unit_command(&view(pose), &d, &DesiredPlane::default(), 1e8)
            .unwrap()
            .per_unit_gain
    }

    #[test]
    fn at_the_desired_pose_the_command_is_zero() {
        let c = command(&Isometry3::identity());
        assert!(
            c.translation.norm() < 1e-9 && c.rotation.norm() < 1e-9,
            "{c:?}"
        );
    }

    /// ω = θu exactly: the rotation part of the unit command is the whole rotation to make,
    /// for 180° about the optical axis too (where the classical law's matrix is singular).
    #[test]
    fn the_rotation_is_the_whole_rotation_to_the_desired_frame() {
        for (axis, deg) in [
            (Vector3::z(), 180.0),
            (Vector3::z(), 178.0),
            (Vector3::z(), -175.0),
            (Vector3::new(1.0, -2.0, 0.5).normalize(), 40.0),
        ] {
            let pose = Isometry3::from_parts(
                nalgebra::Translation3::new(0.02, -0.01, -0.05),
                UnitQuaternion::from_scaled_axis(axis * f64::to_radians(deg)),
            );
            let c = command(&pose);
            // The rotation to make is pose⁻¹'s: its angle, about ∓ the axis.
            let want = pose.inverse().rotation;
            let got = UnitQuaternion::from_scaled_axis(c.rotation);
            assert!(got.angle_to(&want) < 1e-8, "{deg}°: {c:?}");
        }
    }

    /// With no rotation left, e_v decays: a translation error is removed along the point's ray
    /// and log depth ratio — and a full unit step from a pure translation lands on the desired
    /// reference point's image and depth to first order.
    #[test]
    fn a_pure_translation_is_corrected_toward_the_desired_pose() {
        for t in [
            Vector3::new(0.0, 0.0, -0.2),
            Vector3::new(0.03, -0.02, 0.0),
            Vector3::new(0.05, 0.04, 0.1),
        ] {
            let pose = Isometry3::translation(t.x, t.y, t.z);
            let c = command(&pose);
            // Along z two singular values of H are equal (the general decomposition's basis
            // is arbitrary there); the closed form with the known normal has no such case.
            assert!(c.rotation.norm() < 1e-9, "{t:?}: {c:?}");
            // Moving toward the desired pose: against the offset (camera frame = desired's).
            assert!(c.translation.dot(&t) < 0.0, "{t:?}: {c:?}");
            // A small step along the command reduces the pose error.
            let after = pose * c.scaled(0.1).exp();
            assert!(after.translation.vector.norm() < t.norm());
        }
        // Along z exactly: v_z = −Z log(Z/Z*) (camera 0.2 m back: Z = 0.8, forward 0.8 ln(4/3)).
        let c = command(&Isometry3::translation(0.0, 0.0, -0.2));
        assert!(
            (c.translation.z - 0.8 * (0.8f64 / 0.6).ln()).abs() < 1e-6,
            "{c:?}"
        );
    }

    #[test]
    fn a_bad_plane_is_refused() {
        let mut p = DesiredPlane::default();
        assert!(p.validate().is_ok());
        p.normal = Vector3::new(0.0, 0.0, -1.0);
        assert!(p.validate().is_err());
        p = DesiredPlane {
            distance_m: 0.0,
            ..DesiredPlane::default()
        };
        assert!(p.validate().is_err());
    }
}
