//! The typed errors of the servo core. Every one of them means "send no command".

/// Why the servo core refused to produce a command.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServoError {
    #[error("{n} feature points given, at least {min} are needed")]
    TooFewPoints { n: usize, min: usize },
    #[error("{n} feature points given, the capacity is {max}")]
    TooManyPoints { n: usize, max: usize },
    #[error("{what} has {got} entries but the current features have {expected}")]
    SizeMismatch {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("{what}[{index}] is not finite")]
    NonFinite { what: &'static str, index: usize },
    #[error("{what}[{index}] = {value} m is not a positive depth")]
    NonPositiveDepth {
        what: &'static str,
        index: usize,
        value: f64,
    },
    #[error("feature points {i}, {j} and {k} are collinear (sine of their angle {sine:.2e})")]
    Collinear {
        i: usize,
        j: usize,
        k: usize,
        sine: f64,
    },
    #[error("the {which} interaction matrix is rank deficient")]
    RankDeficient { which: &'static str },
    #[error(
        "the {which} interaction matrix is ill-conditioned: condition number {condition:.3e} \
         above the bound {max:.3e}"
    )]
    IllConditioned {
        which: &'static str,
        condition: f64,
        max: f64,
    },
    #[error("the law needs desired depths for the '{interaction}' interaction matrix")]
    MissingDesiredDepths { interaction: &'static str },
    #[error(
        "monitor violation: |{what}| = {value:.6e} exceeds the limit {limit:.6e} after \
         scaling (k = {k})"
    )]
    MonitorViolation {
        what: &'static str,
        value: f64,
        limit: f64,
        k: f64,
    },
    #[error("no scaling of the step keeps feature point {index} inside the image margin: hold")]
    FieldOfView { index: usize },
    #[error("the law produced a non-finite command")]
    NonFiniteCommand,
    #[error("no depth estimate for point {index} yet: the motion gave too little parallax")]
    DepthUnavailable { index: usize },
    #[error("invalid parameter `{key}` = {value}: allowed {allowed}")]
    InvalidParameter {
        key: &'static str,
        value: f64,
        allowed: &'static str,
    },
}

impl ServoError {
    /// `Ok` if parameter `key`'s `value` is positive and finite, else [`Self::InvalidParameter`].
    pub fn check_positive(key: &'static str, value: f64) -> Result<(), Self> {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(Self::InvalidParameter {
                key,
                value,
                allowed: "> 0 and finite",
            })
        }
    }
}
