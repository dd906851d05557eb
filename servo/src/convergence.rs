//! The convergence test: every `|x_i − x_i*|` and `|y_i − y_i*|` below a threshold (the
//! paper's, § IV-B), then optionally a fine phase ([`FinePhase`], [`Tracker`]): the loop goes
//! on until the RMS image error is below a pixel threshold or stops improving.

use crate::error::ServoError;
use crate::features::Features;

/// The paper's threshold: 0.02 in normalized image coordinates.
pub const PAPER_THRESHOLD: f64 = 0.02;

/// The fine phase's default RMS threshold (px).
pub const DEFAULT_FINE_THRESHOLD_PX: f64 = 0.5;
/// The fine phase's default gain.
pub const DEFAULT_FINE_LAMBDA: f64 = 0.2;
/// The fine phase's default minimum length (steps).
pub const DEFAULT_FINE_MIN_STEPS: u32 = 0;
/// Steps without a new best RMS error after which the fine phase ends anyway.
pub const DEFAULT_FINE_PATIENCE: u32 = 3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Convergence {
    /// The coarse phase's (the paper's) threshold on every coordinate (normalized units).
    pub threshold: f64,
    /// After the coarse threshold, go on until this phase ends; `None`: converged at once.
    pub fine: Option<FinePhase>,
}

/// The fine phase: converged once the RMS point error is below `threshold_rms` (normalized
/// units: the pixel threshold times [`crate::camera::Intrinsics::pixel_in_normalized`]), or
/// after `patience` steps without a new best (noise floor reached).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FinePhase {
    pub threshold_rms: f64,
    pub patience: u32,
    /// The set gain λ_pd in the fine phase once the RMS error is within [`SETTLE_FACTOR`] ×
    /// `threshold_rms` (before that, the coarse gain): below the coarse one, the steps average
    /// the feature noise instead of following it (a first-order loop of gain λ keeps
    /// `λ/(2 − λ)` of the measurement's variance).
    pub lambda: f64,
    /// Fine steps taken before the thresholds are looked at: one noisy frame below the
    /// threshold is no proof (the fine gain needs about `1/λ` steps to average the noise).
    pub min_steps: u32,
}

/// Within this factor of the fine threshold the fine phase's gain applies.
pub const SETTLE_FACTOR: f64 = 3.0;

impl FinePhase {
    /// `threshold_px` for a camera with `pixel_in_normalized` normalized units per pixel.
    pub fn from_px(threshold_px: f64, pixel_in_normalized: f64) -> Self {
        Self {
            threshold_rms: threshold_px * pixel_in_normalized,
            patience: DEFAULT_FINE_PATIENCE,
            lambda: DEFAULT_FINE_LAMBDA,
            min_steps: DEFAULT_FINE_MIN_STEPS,
        }
    }
}

impl Default for Convergence {
    fn default() -> Self {
        Self {
            threshold: PAPER_THRESHOLD,
            fine: None,
        }
    }
}

impl Convergence {
    pub fn validate(&self) -> Result<(), ServoError> {
        ServoError::check_positive("threshold", self.threshold)?;
        if let Some(f) = &self.fine {
            ServoError::check_positive("fine threshold", f.threshold_rms)?;
            if !(f.lambda.is_finite() && f.lambda > 0.0 && f.lambda <= 1.0) {
                return Err(ServoError::InvalidParameter {
                    key: "fine lambda",
                    value: f.lambda,
                    allowed: "(0, 1]",
                });
            }
            if f.patience == 0 {
                return Err(ServoError::InvalidParameter {
                    key: "fine patience",
                    value: 0.0,
                    allowed: ">= 1",
                });
            }
        }
        Ok(())
    }

    /// Whether the sets are the same size and every coordinate error is below the threshold.
    pub fn is_converged(&self, current: &Features, desired: &Features) -> bool {
        current.len() == desired.len()
            && !current.is_empty()
            && current.max_abs_error(desired) < self.threshold
    }
}

/// `√(mean_i |s_i − s_i*|²)`: the RMS point error (normalized units).
pub fn rms_error(current: &Features, desired: &Features) -> f64 {
    let n = current.len().max(1) as f64;
    let sq: f64 = current
        .points()
        .iter()
        .zip(desired.points())
        .map(|(s, d)| (s - d).norm_squared())
        .sum();
    (sq / n).sqrt()
}

/// The gain for a step on `current`: the fine phase's once it is settling, else `coarse`.
pub fn gain(
    phase: Phase,
    c: &Convergence,
    coarse: f64,
    current: &Features,
    desired: &Features,
) -> f64 {
    match (phase, &c.fine) {
        (Phase::Fine, Some(f)) if rms_error(current, desired) < SETTLE_FACTOR * f.threshold_rms => {
            f.lambda
        }
        _ => coarse,
    }
}

/// Which phase a run is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Before the paper's threshold.
    Coarse,
    /// Past it, before the fine threshold (or the end of improvement).
    Fine,
    /// Converged.
    Done,
}

/// The two-phase convergence state of one run (the controller keeps one; no heap).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tracker {
    phase: Phase,
    best_rms: f64,
    stale: u32,
    /// Frames seen in the fine phase.
    fine_frames: u32,
}

impl Default for Tracker {
    fn default() -> Self {
        Self {
            phase: Phase::Coarse,
            best_rms: f64::INFINITY,
            stale: 0,
            fine_frames: 0,
        }
    }
}

impl Tracker {
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Back to the coarse phase (the view drifted away after convergence).
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// The phase after seeing `current`: called once per frame a step would be computed on.
    pub fn update(&mut self, c: &Convergence, current: &Features, desired: &Features) -> Phase {
        if self.phase == Phase::Coarse && c.is_converged(current, desired) {
            self.phase = if c.fine.is_some() {
                Phase::Fine
            } else {
                Phase::Done
            };
        }
        if self.phase == Phase::Fine
            && let Some(f) = &c.fine
        {
            let rms = rms_error(current, desired);
            self.fine_frames += 1;
            // The first fine frame is the one the coarse phase ended on: no fine step yet.
            if self.fine_frames <= f.min_steps {
                self.best_rms = self.best_rms.min(rms);
            } else if rms < f.threshold_rms {
                self.phase = Phase::Done;
            } else if rms < self.best_rms {
                self.best_rms = rms;
                self.stale = 0;
            } else {
                self.stale += 1;
                if self.stale >= f.patience {
                    self.phase = Phase::Done;
                }
            }
        }
        self.phase
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fine_phase_ends_below_its_threshold_or_when_it_stops_improving() {
        let d = Features::from_slice(&[[0.0, 0.0], [0.1, 0.0], [0.1, 0.1], [0.0, 0.1]]).unwrap();
        let off =
            |e: f64| Features::from_slice(&[[e, 0.0], [0.1, e], [0.1, 0.1], [0.0, 0.1]]).unwrap();
        let c = Convergence {
            threshold: 0.02,
            fine: Some(FinePhase {
                threshold_rms: 1e-4,
                patience: 2,
                lambda: 0.3,
                min_steps: 0,
            }),
        };
        let mut t = Tracker::default();
        assert_eq!(t.update(&c, &off(0.05), &d), Phase::Coarse);
        assert_eq!(t.update(&c, &off(0.01), &d), Phase::Fine);
        assert_eq!(t.update(&c, &off(0.001), &d), Phase::Fine);
        // rms of off(1e-4) is 1e-4·√2/2 < 1e-4: done.
        assert_eq!(t.update(&c, &off(1e-4), &d), Phase::Done);
        // Stuck at a noise floor: done after `patience` steps without a new best.
        let mut t = Tracker::default();
        assert_eq!(t.update(&c, &off(0.01), &d), Phase::Fine);
        assert_eq!(t.update(&c, &off(0.002), &d), Phase::Fine);
        assert_eq!(t.update(&c, &off(0.003), &d), Phase::Fine);
        assert_eq!(t.update(&c, &off(0.0025), &d), Phase::Done);
        // Without a fine phase, the coarse threshold is convergence.
        let mut t = Tracker::default();
        let coarse = Convergence::default();
        assert_eq!(t.update(&coarse, &off(0.01), &d), Phase::Done);
        assert!(
            Convergence {
                fine: Some(FinePhase {
                    threshold_rms: 0.0,
                    patience: 1,
                    lambda: 0.3,
                    min_steps: 0,
                }),
                ..coarse
            }
            .validate()
            .is_err()
        );
    }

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
