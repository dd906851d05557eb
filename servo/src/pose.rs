//! Rigid-motion helpers: the per-step camera increment and its exponential map.

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A per-step camera increment: the law's velocity times the cycle time `T_c`
/// (translation in m, rotation as a rotation vector in rad), in the current camera frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Increment {
    pub translation: Vector3<f64>,
    pub rotation: Vector3<f64>,
}

impl Increment {
    pub const ZERO: Increment = Increment {
        translation: Vector3::new(0.0, 0.0, 0.0),
        rotation: Vector3::new(0.0, 0.0, 0.0),
    };

    pub fn new(translation: Vector3<f64>, rotation: Vector3<f64>) -> Self {
        Self {
            translation,
            rotation,
        }
    }

    /// `self * s`.
    #[inline]
    #[must_use]
    pub fn scaled(&self, s: f64) -> Self {
        Self {
            translation: self.translation * s,
            rotation: self.rotation * s,
        }
    }

    #[inline]
    pub fn is_finite(&self) -> bool {
        self.translation
            .iter()
            .chain(self.rotation.iter())
            .all(|c| c.is_finite())
    }

    /// The rigid motion obtained by applying this twist for unit time: the SE(3) exponential
    /// map. The result is the new camera frame expressed in the old one.
    pub fn exp(&self) -> Isometry3<f64> {
        let w = self.rotation;
        let theta = w.norm();
        let rot = UnitQuaternion::from_scaled_axis(w);
        // V = I + (1 - cos θ)/θ² [w]x + (θ - sin θ)/θ³ [w]x², with series near θ = 0.
        let wx = w.cross_matrix();
        let (a, b) = if theta < 1e-6 {
            (
                0.5 - theta * theta / 24.0,
                1.0 / 6.0 - theta * theta / 120.0,
            )
        } else {
            let t2 = theta * theta;
            (
                (1.0 - theta.cos()) / t2,
                (theta - theta.sin()) / (t2 * theta),
            )
        };
        let v = Matrix3::identity() + wx * a + wx * wx * b;
        Isometry3::from_parts(Translation3::from(v * self.translation), rot)
    }

    /// The inverse of [`Increment::exp`]: the SE(3) logarithm of a rigid motion.
    pub fn log(m: &Isometry3<f64>) -> Self {
        let w = m.rotation.scaled_axis();
        let theta = w.norm();
        let wx = w.cross_matrix();
        // V⁻¹ = I - ½[w]x + (1/θ²)(1 - (θ sin θ)/(2(1 - cos θ)))[w]x²
        let c = if theta < 1e-6 {
            1.0 / 12.0 + theta * theta / 720.0
        } else {
            (1.0 - theta * theta.sin() / (2.0 * (1.0 - theta.cos()))) / (theta * theta)
        };
        let vinv = Matrix3::identity() - wx * 0.5 + wx * wx * c;
        Self {
            translation: vinv * m.translation.vector,
            rotation: w,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_round_trip() {
        let inc = Increment::new(Vector3::new(0.1, -0.05, 0.2), Vector3::new(0.3, -0.2, 0.9));
        let back = Increment::log(&inc.exp());
        assert!((back.translation - inc.translation).norm() < 1e-12);
        assert!((back.rotation - inc.rotation).norm() < 1e-12);
    }

    #[test]
    fn exp_of_pure_translation_is_a_translation() {
        let inc = Increment::new(Vector3::new(0.1, 0.2, 0.3), Vector3::zeros());
        let m = inc.exp();
        assert!((m.translation.vector - inc.translation).norm() < 1e-15);
        assert!(m.rotation.angle() < 1e-15);
    }

    #[test]
    fn small_twist_exp_is_first_order_accurate() {
        let inc = Increment::new(Vector3::new(1e-4, 0.0, 0.0), Vector3::new(0.0, 0.0, 1e-4));
        let m = inc.exp();
        assert!((m.translation.vector - inc.translation).norm() < 1e-8);
    }
}
