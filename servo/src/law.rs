//! The control laws: traditional IBVS (eq 6) and rotational compensation (eq 6, 7, 9).
//!
//! Every law is linear in the gain λ, so a law computes its command for λ = 1 (a
//! [`UnitCommand`]) and the monitor scales it: "recomputing with λ = λ_pd/k" (eq 12) is then
//! exact and cannot change the command's direction.

use nalgebra::{Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::ServoError;
use crate::features::{Depths, Features};
use crate::interaction::{ErrorVector, Interaction};

use crate::pose::Increment;
use crate::two_half_d::DesiredPlane;

/// Which control law. The default is the traditional law: with the paper's monitor it matched
/// or beat the paper's proposed law in every measured case but one (docs/STUDY.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LawKind {
    /// Eq 6: `[v; ω] = −λ L⁺ e`.
    #[default]
    Traditional,
    /// The paper's law: ω from eq 6, `v = v_cap + v_caw` with `v_caw = −L_vn⁺ L_wn ω` (eq 9).
    RotationalCompensation,
    /// 2½-D visual servoing (Malis, Chaumette, Boudet 1999): ω from the homography's rotation,
    /// v from one point and its log depth ratio ([`crate::two_half_d`]). Needs a planar
    /// target and its plane ([`Law::plane`]); ignores `interaction` and the depths.
    TwoHalfD,
    /// Partitioned IBVS (Corke & Hutchinson 2001): ω_z from the pattern's angle, v_z from its
    /// area, the other four from eq 6 with the current matrix ([`crate::partitioned`]).
    Partitioned,
}

impl LawKind {
    /// Every law, by its configuration name.
    pub const ALL: [LawKind; 4] = [
        Self::Traditional,
        Self::RotationalCompensation,
        Self::TwoHalfD,
        Self::Partitioned,
    ];

    /// The law `controller.toml` and scenario files select when they name none: chosen from
    /// the study's measurements (docs/STUDY.md, "Which law to use").
    pub const SHIPPED: LawKind = LawKind::TwoHalfD;

    pub fn name(self) -> &'static str {
        match self {
            Self::Traditional => "traditional",
            Self::RotationalCompensation => "rotational-compensation",
            Self::TwoHalfD => "two-half-d",
            Self::Partitioned => "partitioned",
        }
    }
}

/// What `v_cap` is in the rotational-compensation law.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TranslationTerm {
    /// The translational part of the full 6-DOF solution of eq 6 (the paper read literally).
    #[default]
    Full,
    /// `v_cap = −λ L_vn⁺ e`, the first term of the derivation after eq 10.
    ///
    /// With the same interaction matrix for both terms this equals the traditional law exactly:
    /// the least-squares optimum of eq 6 already satisfies `v = −L_vn⁺(λe + L_wn ω)`. It is kept
    /// so that the equivalence can be checked and measured, not as a different behaviour.
    TranslationOnly,
}

/// Which interaction matrix a law uses (as ViSP's vpServo offers).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InteractionChoice {
    /// `L(s, z)` at the current features and depths (the paper's).
    #[default]
    Current,
    /// `L(s*, z*)` at the desired features and depths.
    Desired,
    /// `(L(s, z) + L(s*, z*)) / 2`.
    Mean,
}

impl InteractionChoice {
    pub fn name(self) -> &'static str {
        match self {
            Self::Current => "current",
            Self::Desired => "desired",
            Self::Mean => "mean",
        }
    }
}

/// A law with its parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Law {
    pub kind: LawKind,
    pub translation_term: TranslationTerm,
    pub interaction: InteractionChoice,
    /// Condition-number bound above which the interaction matrix (or, for 2½-D, the
    /// homography's DLT) is refused.
    pub max_condition: f64,
    /// The target's plane in the desired camera frame (2½-D only).
    pub plane: DesiredPlane,
}

/// Default bound on the interaction matrix's condition number. A well-spread 4-point pattern
/// sits near 10–100; 1e4 refuses near-degenerate geometry long before the numbers fail.
pub const DEFAULT_MAX_CONDITION: f64 = 1e4;

impl Default for Law {
    fn default() -> Self {
        Self {
            kind: LawKind::default(),
            translation_term: TranslationTerm::default(),
            interaction: InteractionChoice::default(),
            max_condition: DEFAULT_MAX_CONDITION,
            plane: DesiredPlane::default(),
        }
    }
}

/// The law's command for λ = 1: the per-step camera increment is `λ · per_unit_gain`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnitCommand {
    pub per_unit_gain: Increment,
    /// Condition number of the interaction matrix used.
    pub condition: f64,
}

impl UnitCommand {
    /// A law's result, refused if any component is not finite (a degenerate solve).
    pub fn checked(per_unit_gain: Increment, condition: f64) -> Result<Self, ServoError> {
        if !per_unit_gain.is_finite() {
            return Err(ServoError::NonFiniteCommand);
        }
        Ok(Self {
            per_unit_gain,
            condition,
        })
    }
}

/// What a law needs for one step. `desired_depths` is needed by the `desired` and `mean`
/// interaction matrices only.
#[derive(Debug, Clone, Copy)]
pub struct LawInput<'a> {
    pub features: &'a Features,
    pub desired: &'a Features,
    pub depths: &'a Depths,
    pub desired_depths: Option<&'a Depths>,
}

impl LawInput<'_> {
    /// Checks sizes and geometry: bad input gives an error, never a command.
    pub fn validate(&self, interaction: InteractionChoice) -> Result<(), ServoError> {
        let n = self.features.len();
        self.features.check_geometry()?;
        if self.desired.len() != n {
            return Err(ServoError::SizeMismatch {
                what: "desired",
                got: self.desired.len(),
                expected: n,
            });
        }
        if self.depths.len() != n {
            return Err(ServoError::SizeMismatch {
                what: "depths",
                got: self.depths.len(),
                expected: n,
            });
        }
        if interaction != InteractionChoice::Current {
            let Some(dz) = self.desired_depths else {
                return Err(ServoError::MissingDesiredDepths {
                    interaction: interaction.name(),
                });
            };
            if dz.len() != n {
                return Err(ServoError::SizeMismatch {
                    what: "desired_depths",
                    got: dz.len(),
                    expected: n,
                });
            }
            self.desired.check_geometry()?;
        }
        Ok(())
    }

    /// `e = s − s*`, stacked `[x1, y1, …, xn, yn]`.
    pub fn error(&self) -> ErrorVector {
        let mut e = ErrorVector::zeros();
        for (i, (s, d)) in self
            .features
            .points()
            .iter()
            .zip(self.desired.points())
            .enumerate()
        {
            e[2 * i] = s.x - d.x;
            e[2 * i + 1] = s.y - d.y;
        }
        e
    }
}

impl Law {
    /// The interaction matrix this law uses for `input` (sizes already validated).
    fn interaction(&self, input: &LawInput<'_>) -> Result<Interaction, ServoError> {
        let desired = || {
            input
                .desired_depths
                .map(|dz| Interaction::new(input.desired, dz))
                .ok_or(ServoError::MissingDesiredDepths {
                    interaction: self.interaction.name(),
                })
        };
        Ok(match self.interaction {
            InteractionChoice::Current => Interaction::new(input.features, input.depths),
            InteractionChoice::Desired => desired()?,
            InteractionChoice::Mean => {
                Interaction::mean(&Interaction::new(input.features, input.depths), &desired()?)
            }
        })
    }

    /// The command for λ = 1.
    pub fn unit_command(&self, input: &LawInput<'_>) -> Result<UnitCommand, ServoError> {
        match self.kind {
            LawKind::TwoHalfD => {
                input.validate(InteractionChoice::Current)?;
                crate::two_half_d::unit_command(
                    input.features,
                    input.desired,
                    &self.plane,
                    self.max_condition,
                )
            }
            LawKind::Partitioned => {
                input.validate(InteractionChoice::Current)?;
                crate::partitioned::unit_command(input, self.max_condition)
            }
            LawKind::Traditional | LawKind::RotationalCompensation => self.eq6(input),
        }
    }

    /// The traditional (eq 6) and rotational-compensation (eq 6, 7, 9) laws.
    fn eq6(&self, input: &LawInput<'_>) -> Result<UnitCommand, ServoError> {
        input.validate(self.interaction)?;
        let l = self.interaction(input)?;
        let e = input.error();
        let normal = l.normal(&e);
        let full = normal.solve(self.max_condition)?;
        // Eq 6 with λ = 1.
        let u: Vector6<f64> = -full.x;
        let w = Vector3::new(u[3], u[4], u[5]);
        let (v, condition) = if self.kind == LawKind::RotationalCompensation {
            // Eq 7 and 9: v_caw = −L_vn⁺ (L_wn ω) = −(L_vnᵀL_vn)⁻¹ L_vnᵀL_wn ω.
            let t = normal.translational(self.max_condition)?;
            let v_caw = -t.solve(&normal.rotation_coupling(&w));
            let v_cap = match self.translation_term {
                TranslationTerm::Full => Vector3::new(u[0], u[1], u[2]),
                TranslationTerm::TranslationOnly => -t.solve(&normal.h_translational()),
            };
            (v_cap + v_caw, full.condition.max(t.condition))
        } else {
            (Vector3::new(u[0], u[1], u[2]), full.condition)
        };
        UnitCommand::checked(Increment::new(v, w), condition)
    }
}
