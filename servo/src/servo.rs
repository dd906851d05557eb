//! One control step: law, then monitor, then the field-of-view guard, with every check the
//! issue of a command needs.

use crate::convergence::Convergence;
use crate::error::ServoError;
use crate::fov::FovGuard;
use crate::law::{Law, LawInput};
use crate::monitor::{self, Monitor};
use crate::pose::Increment;

/// The paper's per-step gain `λ_p · T_c`.
pub const PAPER_LAMBDA: f64 = 0.6;

/// Everything a control step needs to know.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoConfig {
    pub law: Law,
    /// The set gain λ_pd, per step (the paper's λ_p · T_c).
    pub lambda: f64,
    /// Per-step limits; `None` runs the law unmonitored.
    pub monitor: Option<Monitor>,
    /// The predictive field-of-view guard after the monitor; `None`: none.
    pub fov: Option<FovGuard>,
    pub convergence: Convergence,
}

impl Default for ServoConfig {
    fn default() -> Self {
        Self {
            law: Law::default(),
            lambda: PAPER_LAMBDA,
            monitor: Some(Monitor::PAPER),
            fov: None,
            convergence: Convergence::default(),
        }
    }
}

impl ServoConfig {
    pub fn validate(&self) -> Result<(), ServoError> {
        // Per step, e shrinks by (1 − λ): beyond 1 it overshoots, at 2 it no longer converges.
        if !(self.lambda.is_finite() && self.lambda > 0.0 && self.lambda <= 1.0) {
            return Err(ServoError::InvalidParameter {
                key: "lambda",
                value: self.lambda,
                allowed: "(0, 1]",
            });
        }
        if !(self.law.max_condition.is_finite() && self.law.max_condition > 1.0) {
            return Err(ServoError::InvalidParameter {
                key: "max_condition",
                value: self.law.max_condition,
                allowed: "> 1 and finite",
            });
        }
        if let Some(m) = &self.monitor {
            m.validate()?;
        }
        if let Some(g) = &self.fov {
            g.validate()?;
        }
        if self.law.kind == crate::law::LawKind::TwoHalfD {
            self.law.plane.validate()?;
        }
        self.convergence.validate()
    }
}

/// The result of one control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// The per-step camera increment to send (m, rad, current camera frame).
    pub increment: Increment,
    /// Eq 11's `k` at the set gain (0 without a monitor).
    pub k: f64,
    /// The gain used (eq 12).
    pub lambda: f64,
    /// Whether a monitor limit bound.
    pub limited: bool,
    /// Condition number of the interaction matrix (2½-D: of the homography's DLT).
    pub condition: f64,
    /// The field-of-view guard's scale of the monitored step (1: not bound, or no guard).
    pub fov_scale: f64,
}

/// A validated control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Servo {
    config: ServoConfig,
}

impl Servo {
    pub fn new(config: ServoConfig) -> Result<Self, ServoError> {
        config.validate()?;
        Ok(Self { config })
    }

    pub fn config(&self) -> &ServoConfig {
        &self.config
    }

    /// Law and monitor for one step. Any bad input or violated limit is an error: no command.
    pub fn step(&self, input: &LawInput<'_>) -> Result<Step, ServoError> {
        self.step_with_gain(input, self.config.lambda)
    }

    /// [`Servo::step`] with the set gain `lambda` instead of the configured one (the fine
    /// phase's, [`crate::convergence::FinePhase::lambda`]).
    pub fn step_with_gain(&self, input: &LawInput<'_>, lambda: f64) -> Result<Step, ServoError> {
        let unit = self.config.law.unit_command(input)?;
        let m = monitor::apply(self.config.monitor.as_ref(), lambda, &unit.per_unit_gain)?;
        // The guard only shortens the monitored step, so the monitor's limits still hold.
        let fov_scale = match &self.config.fov {
            Some(g) => g.scale(input.features, input.depths, &m.command)?,
            None => 1.0,
        };
        Ok(Step {
            increment: m.command.scaled(fov_scale),
            k: m.k,
            lambda: m.lambda * fov_scale,
            limited: m.limited || fov_scale < 1.0,
            condition: unit.condition,
            fov_scale,
        })
    }

    /// The convergence test of this configuration.
    pub fn is_converged(&self, input: &LawInput<'_>) -> bool {
        self.config
            .convergence
            .is_converged(input.features, input.desired)
    }
}
