//! The hand-eye section (robot.toml `[hand_eye]`, camera.toml `[sim_points.hand_eye]`): `M_ex`,
//! the camera frame in the end-effector frame (eq 15), as a row-major rotation block and a
//! translation in mm.
//!
//! ```toml
//! [hand_eye]
//! rotation = [[-0.0230, -0.9722, 0.0132], [0.9963, -0.0016, 0.0311], [-0.0259, -0.0385, 0.9886]]
//! translation_mm = [-17.93, -72.55, -149.64]
//! orthonormal_tolerance = 0.1   # (0, 1]: Frobenius distance to the nearest rotation
//! ```

use serde::Deserialize;
use servo::handeye::{HandEye, HandEyeError};

use super::{Check, ConfigError};

/// Absent keys are the paper's calibration (eq 15).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HandEyeSection {
    /// M_ex's rotation block, row-major (camera frame in the end-effector frame).
    pub rotation: [[f64; 3]; 3],
    pub translation_mm: [f64; 3],
    /// Largest Frobenius distance from the nearest rotation that is accepted.
    pub orthonormal_tolerance: f64,
}

impl Default for HandEyeSection {
    fn default() -> Self {
        Self {
            rotation: HandEye::PAPER_ROTATION,
            translation_mm: HandEye::PAPER_TRANSLATION_M.map(|v| v * 1e3),
            orthonormal_tolerance: 0.1,
        }
    }
}

impl HandEyeSection {
    /// The validated transform (the nearest rotation to the given block); errors name
    /// `section.rotation`, `section.translation_mm` or `section.orthonormal_tolerance`.
    pub fn validate(&self, check: &Check, section: &str) -> Result<HandEye, ConfigError> {
        let key = |k: &str| format!("{section}.{k}");
        let tol = check.range_open_low(
            &key("orthonormal_tolerance"),
            self.orthonormal_tolerance,
            0.0,
            1.0,
        )?;
        check.finite(&key("translation_mm"), &self.translation_mm)?;
        let t_m = self.translation_mm.map(|v| v * 1e-3);
        HandEye::from_matrix(self.rotation, t_m, tol).map_err(|e| match e {
            HandEyeError::NotOrthonormal {
                deviation,
                tolerance,
            } => check.invalid(
                &key("rotation"),
                &format!("(deviation {deviation:.4} from the nearest rotation)"),
                &format!(
                    "a deviation up to {} = {tolerance}",
                    key("orthonormal_tolerance")
                ),
            ),
            other => check.invalid(&key("rotation"), &other, "a proper rotation matrix"),
        })
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    fn parse(text: &str) -> Result<HandEyeSection, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    #[test]
    fn the_default_is_the_paper_calibration() {
        let c = Check::new(Path::new("robot.toml"));
        let he = parse("").unwrap().validate(&c, "hand_eye").unwrap();
        assert!((he.m_ex.translation.vector.x - HandEye::PAPER_TRANSLATION_M[0]).abs() < 1e-15);
        assert!(he.deviation < 0.1);
    }

    #[test]
    fn errors_name_the_file_the_key_and_the_range() {
        let c = Check::new(Path::new("camera.toml"));
        let far = parse("rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.5]]").unwrap();
        let e = far
            .validate(&c, "sim_points.hand_eye")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("camera.toml")
                && e.contains("`sim_points.hand_eye.rotation`")
                && e.contains("sim_points.hand_eye.orthonormal_tolerance = 0.1"),
            "{e}"
        );
        let mirror =
            parse("rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]").unwrap();
        let e = mirror.validate(&c, "hand_eye").unwrap_err().to_string();
        assert!(
            e.contains("`hand_eye.rotation`") && e.contains("reflection"),
            "{e}"
        );
        let tol = parse("orthonormal_tolerance = 0.0").unwrap();
        let e = tol.validate(&c, "hand_eye").unwrap_err().to_string();
        assert!(
            e.contains("`hand_eye.orthonormal_tolerance`") && e.contains("(0, 1]"),
            "{e}"
        );
        let nan = HandEyeSection {
            translation_mm: [0.0, f64::NAN, 0.0],
            ..HandEyeSection::default()
        };
        let e = nan.validate(&c, "hand_eye").unwrap_err().to_string();
        assert!(e.contains("`hand_eye.translation_mm[1]`"), "{e}");
        let e = parse("translation_m = [0.0, 0.0, 0.0]").unwrap_err();
        assert!(e.contains("translation_m"), "{e}");
    }
}
