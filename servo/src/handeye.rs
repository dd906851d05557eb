//! Hand-eye relation (eq 15) and the camera-to-end-effector motion transform (eq 16).
//!
//! `M_ex` maps camera coordinates into end-effector (flange/tool) coordinates: the camera
//! frame expressed in the end-effector frame. A camera increment `T_ca` (the new camera frame
//! in the old one) becomes the end-effector increment `T_e = M_ex · T_ca · M_ex⁻¹` (eq 16).

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::pose::Increment;

/// Why a hand-eye matrix was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HandEyeError {
    #[error("hand-eye rotation contains a non-finite value")]
    NonFinite,
    #[error(
        "hand-eye rotation deviates {deviation:.4} from the nearest rotation (Frobenius norm), \
         more than the tolerance {tolerance}"
    )]
    NotOrthonormal { deviation: f64, tolerance: f64 },
    #[error("hand-eye rotation is a reflection (determinant {det:.4}), not a rotation")]
    Reflection { det: f64 },
}

/// A validated hand-eye transform and how far the given matrix was from a rotation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandEye {
    /// `M_ex` as a rigid transform (the nearest rotation to the given matrix).
    pub m_ex: Isometry3<f64>,
    /// Frobenius distance between the given rotation block and the rotation used.
    pub deviation: f64,
}

impl HandEye {
    /// Builds `M_ex` from a 3×3 rotation block (row-major) and a translation in metres.
    /// The rotation is replaced by the nearest rotation matrix (polar decomposition via SVD);
    /// a matrix further than `tolerance` (Frobenius norm) from any rotation is refused.
    pub fn from_matrix(
        rotation_rows: [[f64; 3]; 3],
        translation_m: [f64; 3],
        tolerance: f64,
    ) -> Result<Self, HandEyeError> {
        let m = Matrix3::from_fn(|r, c| rotation_rows[r][c]);
        if !m.iter().chain(translation_m.iter()).all(|v| v.is_finite()) {
            return Err(HandEyeError::NonFinite);
        }
        let det = m.determinant();
        if det <= 0.0 {
            return Err(HandEyeError::Reflection { det });
        }
        let svd = m.svd(true, true);
        let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
            return Err(HandEyeError::NonFinite);
        };
        let r = u * v_t;
        let deviation = (m - r).norm();
        if deviation > tolerance {
            return Err(HandEyeError::NotOrthonormal {
                deviation,
                tolerance,
            });
        }
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        let t = Translation3::from(Vector3::from(translation_m));
        Ok(Self {
            m_ex: Isometry3::from_parts(t, rot),
            deviation,
        })
    }

    /// The paper's calibrated hand-eye matrix (eq 15), translation converted from mm to m.
    pub const PAPER_ROTATION: [[f64; 3]; 3] = [
        [-0.0230, -0.9722, 0.0132],
        [0.9963, -0.0016, 0.0311],
        [-0.0259, -0.0385, 0.9886],
    ];
    pub const PAPER_TRANSLATION_M: [f64; 3] = [-0.01793, -0.07255, -0.14964];

    /// Camera increment → end-effector increment (eq 16), both as rigid motions.
    pub fn camera_to_end_effector(&self, t_ca: &Isometry3<f64>) -> Isometry3<f64> {
        self.m_ex * t_ca * self.m_ex.inverse()
    }

    /// Camera increment (twist) → end-effector rigid motion via the exponential map and eq 16.
    ///
    /// ```
    /// use nalgebra::Vector3;
    /// use servo::{Increment, handeye::HandEye};
    /// // The paper's M_ex (eq 15): a pure camera rotation moves the flange too, through the
    /// // 167 mm offset between camera and flange.
    /// let m = HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
    ///     .expect("the paper's matrix is a rotation within the tolerance");
    /// let turn = Increment::new(Vector3::zeros(), Vector3::new(5f64.to_radians(), 0.0, 0.0));
    /// let flange = m.end_effector_motion(&turn);
    /// assert!(flange.translation.vector.norm() > 0.01);
    /// assert!((flange.rotation.angle() - 5f64.to_radians()).abs() < 1e-9);
    /// ```
    pub fn end_effector_motion(&self, camera: &Increment) -> Isometry3<f64> {
        self.camera_to_end_effector(&camera.exp())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_matrix_is_accepted_after_orthonormalization() {
        let he = HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
            .unwrap();
        assert!(
            he.deviation > 0.01 && he.deviation < 0.06,
            "deviation {}",
            he.deviation
        );
        let r = he.m_ex.rotation.to_rotation_matrix().into_inner();
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
    }

    #[test]
    fn tight_tolerance_refuses_the_paper_matrix() {
        let err =
            HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.001);
        assert!(matches!(err, Err(HandEyeError::NotOrthonormal { .. })));
    }

    #[test]
    fn reflection_is_refused() {
        let m = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
        assert!(matches!(
            HandEye::from_matrix(m, [0.0; 3], 0.1),
            Err(HandEyeError::Reflection { .. })
        ));
    }

    #[test]
    fn eq16_moves_the_camera_by_the_commanded_increment() {
        // Flange pose F in base; camera pose C = F · M_ex. After the flange moves by T_e
        // (in its own frame), the camera must have moved by T_ca in its own frame.
        let he = HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
            .unwrap();
        let f = Increment::new(Vector3::new(0.4, 0.1, 0.6), Vector3::new(0.2, -1.0, 0.3)).exp();
        let cam = Increment::new(
            Vector3::new(0.01, -0.02, 0.03),
            Vector3::new(0.05, 0.02, -0.04),
        );
        let t_e = he.end_effector_motion(&cam);
        let c0 = f * he.m_ex;
        let c1 = (f * t_e) * he.m_ex;
        let moved = c0.inverse() * c1;
        let expected = cam.exp();
        assert!((moved.translation.vector - expected.translation.vector).norm() < 1e-12);
        assert!(moved.rotation.angle_to(&expected.rotation) < 1e-12);
    }
}
