//! The fine phase's feature estimate: the measured features averaged over the frames of the
//! fine phase, each earlier frame carried to the current pose through the robot's executed
//! increment (a Kalman filter whose model is the rigid motion and whose process noise is
//! zero; its gain `1/k` after `k` frames, floored at [`FeatureFilter::min_gain`] so that a
//! model error — a depth estimate a few per cent off — fades instead of accumulating).
//!
//! The law acts on the estimate, so the pose it ends at is the estimate's error: `σ²·p_k`
//! per coordinate, with `σ²` the feature noise, estimated from the innovations (a frame
//! minus its prediction: variance `σ²(1 + p_{k−1})`), and `p_k = (1 − K)² p_{k−1} + K²` the
//! estimate's variance in units of `σ²` (`1/k` for the running mean).
//!
//! Stack only: no heap allocation in an update.

use nalgebra::{Point3, Vector2};

use crate::error::ServoError;
use crate::features::{Depths, Features, MAX_POINTS};
use crate::pose::Increment;

/// The running mean's gain floor: at most the last ~`2/min_gain` frames count.
pub const DEFAULT_MIN_GAIN: f64 = 0.05;
/// Nearest a predicted point may come to the camera plane (m).
const MIN_DEPTH_M: f64 = 1e-3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureFilter {
    estimate: Features,
    /// Frames averaged so far (0: not started).
    frames: u32,
    /// The estimate's variance per coordinate, in units of the feature noise variance.
    p: f64,
    /// Σ ν²/(1 + p_{k−1}) over the innovations ν seen, and their count.
    innovation_sq: f64,
    innovations: u32,
    min_gain: f64,
}

impl Default for FeatureFilter {
    fn default() -> Self {
        Self::new(DEFAULT_MIN_GAIN)
    }
}

impl FeatureFilter {
    pub fn new(min_gain: f64) -> Self {
        Self {
            estimate: Features::default(),
            frames: 0,
            p: 1.0,
            innovation_sq: 0.0,
            innovations: 0,
            min_gain,
        }
    }

    /// Forget every frame (the next [`FeatureFilter::update`] starts again).
    pub fn reset(&mut self) {
        *self = Self::new(self.min_gain);
    }

    /// Frames averaged so far.
    pub fn frames(&self) -> u32 {
        self.frames
    }

    /// The estimate of the current features; `None` before the first frame.
    pub fn estimate(&self) -> Option<&Features> {
        (self.frames > 0).then_some(&self.estimate)
    }

    /// The feature noise variance per coordinate (normalized units²) estimated from the
    /// innovations; `None` before the second frame.
    pub fn noise_variance(&self) -> Option<f64> {
        (self.innovations > 0).then(|| self.innovation_sq / f64::from(self.innovations))
    }

    /// The estimate's variance per coordinate (normalized units²); `None` before the second
    /// frame.
    pub fn variance(&self) -> Option<f64> {
        self.noise_variance().map(|r| r * self.p)
    }

    /// Adds the frame `measured`, taken after the camera moved by `motion` (the increment
    /// executed since the previous frame, and the depths of the points before it). `None`
    /// (the motion is unknown) or a set of a different size starts the average again from
    /// this frame.
    pub fn update(
        &mut self,
        measured: &Features,
        motion: Option<(&Increment, &Depths)>,
    ) -> Result<(), ServoError> {
        let predicted = match motion {
            Some((inc, depths))
                if self.frames > 0
                    && self.estimate.len() == measured.len()
                    && depths.len() == measured.len() =>
            {
                predict(&self.estimate, depths, inc)?
            }
            _ => {
                self.reset();
                self.estimate = *measured;
                self.frames = 1;
                self.p = 1.0;
                return Ok(());
            }
        };
        self.frames += 1;
        let k = (1.0 / f64::from(self.frames)).max(self.min_gain);
        let mut sq = 0.0;
        let blended = predicted
            .points()
            .iter()
            .zip(measured.points())
            .map(|(s, z)| {
                let nu = z - s;
                sq += nu.norm_squared();
                s + k * nu
            });
        let blended: Features = Features::from_iter_checked("filtered features", blended)?;
        let rows = 2 * measured.len();
        self.innovation_sq += sq / (1.0 + self.p);
        self.innovations += rows as u32;
        self.p = (1.0 - k) * (1.0 - k) * self.p + k * k;
        self.estimate = blended;
        Ok(())
    }
}

/// The features `f` (each point at its depth) seen from the camera after the increment `inc`.
pub fn predict(f: &Features, depths: &Depths, inc: &Increment) -> Result<Features, ServoError> {
    let t = inc.exp();
    let mut behind = None;
    let points = f
        .points()
        .iter()
        .zip(depths.as_slice())
        .enumerate()
        .map(|(i, (m, &z))| {
            let q = t.inverse_transform_point(&Point3::new(m.x * z, m.y * z, z));
            if q.z < MIN_DEPTH_M {
                behind.get_or_insert(i);
                return Vector2::zeros();
            }
            Vector2::new(q.x / q.z, q.y / q.z)
        });
    let out = Features::from_iter_checked("predicted features", points)?;
    match behind {
        Some(index) => Err(ServoError::NonFinite {
            what: "predicted features (behind the camera)",
            index,
        }),
        None => Ok(out),
    }
}

const _: () = assert!(MAX_POINTS <= u32::MAX as usize / 2);

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;

    fn square(dx: f64) -> Features {
        Features::from_slice(&[
            [-0.1 + dx, -0.1],
            [0.1 + dx, -0.1],
            [0.1 + dx, 0.1],
            [-0.1 + dx, 0.1],
        ])
        .unwrap()
    }

    #[test]
    fn a_known_motion_is_carried_and_the_noise_averaged() {
        let z = Depths::constant("z", 4, 0.5).unwrap();
        // Moving the camera 5 mm along x moves every point by −0.005/0.5 = −0.01.
        let inc = Increment::new(Vector3::new(0.005, 0.0, 0.0), Vector3::zeros());
        let p = predict(&square(0.0), &z, &inc).unwrap();
        for (a, b) in p.points().iter().zip(square(-0.01).points()) {
            assert!((a - b).norm() < 1e-12);
        }
        // Noise-free frames after known motions: the estimate is the true view, and the
        // estimated noise is zero.
        let mut f = FeatureFilter::default();
        f.update(&square(0.0), None).unwrap();
        f.update(&square(-0.01), Some((&inc, &z))).unwrap();
        f.update(&square(-0.02), Some((&inc, &z))).unwrap();
        for (a, b) in f
            .estimate()
            .unwrap()
            .points()
            .iter()
            .zip(square(-0.02).points())
        {
            assert!((a - b).norm() < 1e-12);
        }
        assert!(f.noise_variance().unwrap() < 1e-24);
        // Alternating ±e at rest: the mean of k frames, variance 1/k of the noise's.
        let mut f = FeatureFilter::default();
        let still = Increment::new(Vector3::zeros(), Vector3::zeros());
        let e = 1e-3;
        for i in 0..10 {
            let s = if i % 2 == 0 { e } else { -e };
            f.update(&square(s), Some((&still, &z))).unwrap();
        }
        assert_eq!(f.frames(), 10);
        assert!(f.estimate().unwrap().max_abs_error(&square(0.0)) < 1e-12);
        let r = f.noise_variance().unwrap();
        assert!(r > 0.0);
        assert!((f.variance().unwrap() / r - 0.1).abs() < 1e-12);
        // An unknown motion starts again.
        f.update(&square(0.0), None).unwrap();
        assert_eq!(f.frames(), 1);
        assert!(f.variance().is_none());
    }
}
