//! The monitor (eq 11, 12): scales the gain so each step stays inside the translation and
//! rotation limits, without changing the command's direction.

use serde::{Deserialize, Serialize};

use crate::error::ServoError;
use crate::pose::Increment;
use nalgebra::Vector3;

/// How the size of a step is measured against its limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Norm {
    /// The largest absolute component: the paper's experiments limit "each direction".
    #[default]
    PerAxis,
    /// The Euclidean norm, eq 11 as printed.
    Euclidean,
}

impl Norm {
    #[inline]
    pub fn of(self, v: &Vector3<f64>) -> f64 {
        match self {
            Norm::PerAxis => v.amax(),
            Norm::Euclidean => v.norm(),
        }
    }
}

/// Per-step limits (SI: m and rad per step).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Monitor {
    pub max_translation_m: f64,
    pub max_rotation_rad: f64,
    pub norm: Norm,
}

impl Monitor {
    /// The paper's limits: 200 mm and 5° per step in each direction.
    pub const PAPER: Monitor = Monitor {
        max_translation_m: 0.2,
        max_rotation_rad: 5.0 * std::f64::consts::PI / 180.0,
        norm: Norm::PerAxis,
    };

    /// Checks the limits are positive and finite.
    pub fn validate(&self) -> Result<(), ServoError> {
        ServoError::check_positive("max_translation_step", self.max_translation_m)?;
        ServoError::check_positive("max_rotation_step", self.max_rotation_rad)
    }

    /// `k` of eq 11 for a command.
    ///
    /// ```
    /// use nalgebra::Vector3;
    /// use servo::{Increment, Monitor};
    /// // 400 mm along x with the paper's 200 mm limit: k = 2, so eq 12 halves the gain.
    /// let cmd = Increment::new(Vector3::new(0.4, 0.0, 0.0), Vector3::zeros());
    /// assert!((Monitor::PAPER.k(&cmd) - 2.0).abs() < 1e-12);
    /// ```
    #[inline]
    pub fn k(&self, cmd: &Increment) -> f64 {
        (self.norm.of(&cmd.translation) / self.max_translation_m)
            .max(self.norm.of(&cmd.rotation) / self.max_rotation_rad)
    }

    /// Whether `cmd` is inside the limits. A relative slack of 1e-12 absorbs the rounding of
    /// the division in eq 12; anything more is a violation.
    pub fn check(&self, cmd: &Increment, k: f64) -> Result<(), ServoError> {
        const SLACK: f64 = 1.0 + 1e-12;
        if !cmd.is_finite() {
            return Err(ServoError::NonFiniteCommand);
        }
        let within = |what, value: f64, limit: f64| {
            if value > limit * SLACK {
                Err(ServoError::MonitorViolation {
                    what,
                    value,
                    limit,
                    k,
                })
            } else {
                Ok(())
            }
        };
        within(
            "translation",
            self.norm.of(&cmd.translation),
            self.max_translation_m,
        )?;
        within(
            "rotation",
            self.norm.of(&cmd.rotation),
            self.max_rotation_rad,
        )
    }
}

/// A command after the monitor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Monitored {
    pub command: Increment,
    /// `k` of eq 11 at the set gain λ_pd.
    pub k: f64,
    /// The gain used: λ_pd, or λ_pd / k when k > 1 (eq 12).
    pub lambda: f64,
    /// Whether a limit bound (k > 1).
    pub limited: bool,
}

/// Applies eq 11–12 to a law's unit-gain command. Without a monitor the command is
/// `λ_pd · unit`. With one, the result is checked against the limits: a violation is an error.
pub fn apply(
    monitor: Option<&Monitor>,
    lambda_pd: f64,
    unit: &Increment,
) -> Result<Monitored, ServoError> {
    // NaN slips through max/amax comparisons: refuse it before measuring anything.
    if !(unit.is_finite() && lambda_pd.is_finite() && lambda_pd > 0.0) {
        return Err(ServoError::NonFiniteCommand);
    }
    let at_pd = unit.scaled(lambda_pd);
    let Some(m) = monitor else {
        return Ok(Monitored {
            command: at_pd,
            k: 0.0,
            lambda: lambda_pd,
            limited: false,
        });
    };
    let k = m.k(&at_pd);
    if !k.is_finite() {
        return Err(ServoError::NonFiniteCommand);
    }
    let (lambda, limited) = if k > 1.0 {
        (lambda_pd / k, true)
    } else {
        (lambda_pd, false)
    };
    let command = unit.scaled(lambda);
    m.check(&command, k)?;
    Ok(Monitored {
        command,
        k,
        lambda,
        limited,
    })
}
