//! The convergence test: every `|x_i − x_i*|` and `|y_i − y_i*|` below a threshold.

use crate::error::ServoError;
use crate::features::Features;

/// The paper's threshold: 0.02 in normalized image coordinates.
pub const PAPER_THRESHOLD: f64 = 0.02;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Convergence {
    pub threshold: f64,
}

impl Default for Convergence {
    fn default() -> Self {
        Self {
            threshold: PAPER_THRESHOLD,
        }
    }
}

impl Convergence {
    pub fn validate(&self) -> Result<(), ServoError> {
        ServoError::check_positive("threshold", self.threshold)
    }

    /// Whether the sets are the same size and every coordinate error is below the threshold.
    pub fn is_converged(&self, current: &Features, desired: &Features) -> bool {
        current.len() == desired.len()
            && !current.is_empty()
            && current.max_abs_error(desired) < self.threshold
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_coordinate_must_be_within_the_threshold() {
        let d = Features::from_slice(&[[0.0, 0.0], [0.1, 0.0], [0.1, 0.1], [0.0, 0.1]]).unwrap();
        let c = Convergence::default();
        let near = Features::from_slice(&[[0.019, 0.0], [0.1, 0.019], [0.1, 0.1], [0.0, 0.1]]);
        assert!(c.is_converged(&near.unwrap(), &d));
        let one_off = Features::from_slice(&[[0.0, 0.0], [0.1, 0.0], [0.1, 0.121], [0.0, 0.1]]);
        assert!(!c.is_converged(&one_off.unwrap(), &d));
        let fewer = Features::from_slice(&[[0.0, 0.0], [0.1, 0.0], [0.1, 0.1]]).unwrap();
        assert!(!c.is_converged(&fewer, &d));
    }
}
