//! Per-step limits in mm and degrees: robot.toml `[limits]`, and the same two keys in
//! controller.toml `[monitor]` (the paper's 200 mm and 5° by default, eq 11–12).

use serde::Deserialize;

use super::{Check, ConfigError};

/// Largest translation (mm) and rotation (deg) of one step.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StepLimitsSection {
    pub max_translation_step_mm: f64,
    pub max_rotation_step_deg: f64,
}

/// Upper bounds of the two keys.
pub const MAX_TRANSLATION_STEP_MM: f64 = 1000.0;
pub const MAX_ROTATION_STEP_DEG: f64 = 45.0;

impl Default for StepLimitsSection {
    fn default() -> Self {
        // The paper's limits (section IV).
        Self {
            max_translation_step_mm: 200.0,
            max_rotation_step_deg: 5.0,
        }
    }
}

/// Validated step limits in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaxStep {
    pub translation_m: f64,
    pub rotation_rad: f64,
}

impl StepLimitsSection {
    /// Both in (0, max]; errors name `section.max_translation_step_mm` and
    /// `section.max_rotation_step_deg`.
    pub fn validate(&self, check: &Check, section: &str) -> Result<MaxStep, ConfigError> {
        let t = check.range_open_low(
            &format!("{section}.max_translation_step_mm"),
            self.max_translation_step_mm,
            0.0,
            MAX_TRANSLATION_STEP_MM,
        )?;
        let r = check.range_open_low(
            &format!("{section}.max_rotation_step_deg"),
            self.max_rotation_step_deg,
            0.0,
            MAX_ROTATION_STEP_DEG,
        )?;
        Ok(MaxStep {
            translation_m: t * 1e-3,
            rotation_rad: r.to_radians(),
        })
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    #[test]
    fn defaults_are_the_papers_and_errors_name_key_and_range() {
        let c = Check::new(Path::new("controller.toml"));
        let s: StepLimitsSection = toml::from_str("").unwrap();
        let m = s.validate(&c, "monitor").unwrap();
        assert!((m.translation_m - 0.2).abs() < 1e-15);
        assert!((m.rotation_rad - 5f64.to_radians()).abs() < 1e-15);
        let wide: StepLimitsSection = toml::from_str("max_rotation_step_deg = 50.0").unwrap();
        let e = wide.validate(&c, "limits").unwrap_err().to_string();
        assert!(
            e.contains("controller.toml")
                && e.contains("`limits.max_rotation_step_deg`")
                && e.contains("(0, 45]"),
            "{e}"
        );
        let zero: StepLimitsSection = toml::from_str("max_translation_step_mm = 0.0").unwrap();
        let e = zero.validate(&c, "monitor").unwrap_err().to_string();
        assert!(
            e.contains("`monitor.max_translation_step_mm`") && e.contains("(0, 1000]"),
            "{e}"
        );
        let e = toml::from_str::<StepLimitsSection>("max_rotation_deg = 5.0").unwrap_err();
        assert!(e.to_string().contains("max_rotation_deg"), "{e}");
    }
}
