//! The convergence test: every `|x_i − x_i*|` and `|y_i − y_i*|` below a threshold (the
//! paper's, § IV-B), then optionally a fine phase ([`FinePhase`], [`Tracker`]): the law acts on
//! the motion-compensated average of the frames ([`crate::feature_filter`]) until the pose is
//! known to be within a tolerance.
//!
//! The fine phase's stopping rule: with `ŝ` the averaged features, `σ²` their variance per
//! coordinate and `L` the interaction matrix (eq 5) at `ŝ` and the depths, the remaining
//! correction is `c = L⁺(ŝ − s*)` and its covariance `σ²(LᵀL)⁻¹`; the expected squared
//! pose error is `|c|² + tr Cov`, for the translation and the rotation blocks apart. The
//! phase ends when both are below the tolerances: a pattern that fixes the pose well (large,
//! many points) needs few frames, a small one more.

use nalgebra::{Cholesky, Matrix6, Vector6};

use crate::error::ServoError;
use crate::feature_filter::FeatureFilter;
use crate::features::{Depths, Features};
use crate::interaction::Interaction;
use crate::pose::Increment;

/// The paper's threshold: 0.02 in normalized image coordinates.
pub const PAPER_THRESHOLD: f64 = 0.02;

/// The fine phase's default RMS threshold (px) on the averaged features.
pub const DEFAULT_FINE_THRESHOLD_PX: f64 = 0.5;
/// The fine phase's default gain (on the averaged features).
pub const DEFAULT_FINE_LAMBDA: f64 = 0.6;
/// The fine phase's default minimum length (averaged frames before the rule is looked at).
pub const DEFAULT_FINE_MIN_FRAMES: u32 = 2;
/// The fine phase's default maximum length (averaged frames): it ends there whatever the
/// estimate says (noise too large for the tolerance).
pub const DEFAULT_FINE_MAX_FRAMES: u32 = 40;
/// The default tolerance on the expected final translation error (m).
pub const DEFAULT_FINE_TOLERANCE_M: f64 = 1e-3;
/// The default tolerance on the expected final rotation error (rad): 0.1°.
pub const DEFAULT_FINE_TOLERANCE_RAD: f64 = 0.1 * core::f64::consts::PI / 180.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Convergence {
    /// The coarse phase's (the paper's) threshold on every coordinate (normalized units).
    pub threshold: f64,
    /// After the coarse threshold, go on until this phase ends; `None`: converged at once.
    pub fine: Option<FinePhase>,
}

/// The fine phase. Until the RMS point error is within [`SETTLE_FACTOR`] × `threshold_rms`
/// the coarse gain applies to the frames as measured; from there the frames are averaged
/// ([`FeatureFilter`]), the law acts on the average at the gain `lambda`, and the phase ends
/// (converged) once, after `min_frames` averaged frames, the average's RMS error is below
/// `threshold_rms` and the expected pose error (module doc) below both tolerances — or after
/// `max_frames` frames from there (averaged, or restarted by an unknown motion, e.g. in
/// stream mode, where no frame is known to follow a finished motion).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FinePhase {
    /// Normalized units: the pixel threshold times
    /// [`crate::camera::Intrinsics::pixel_in_normalized`].
    pub threshold_rms: f64,
    /// The set gain λ_pd on the averaged features.
    pub lambda: f64,
    /// Averaged frames before the rule is looked at (at least 2: the noise is estimated from
    /// the second frame on).
    pub min_frames: u32,
    /// Frames after settling after which the phase ends anyway.
    pub max_frames: u32,
    /// Expected final translation error (m) to reach.
    pub tolerance_m: f64,
    /// Expected final rotation error (rad) to reach.
    pub tolerance_rad: f64,
}

/// Within this factor of the fine threshold the averaging and the fine gain apply.
pub const SETTLE_FACTOR: f64 = 3.0;

impl FinePhase {
    /// `threshold_px` for a camera with `pixel_in_normalized` normalized units per pixel; the
    /// other settings at their defaults.
    pub fn from_px(threshold_px: f64, pixel_in_normalized: f64) -> Self {
        Self {
            threshold_rms: threshold_px * pixel_in_normalized,
            lambda: DEFAULT_FINE_LAMBDA,
            min_frames: DEFAULT_FINE_MIN_FRAMES,
            max_frames: DEFAULT_FINE_MAX_FRAMES,
            tolerance_m: DEFAULT_FINE_TOLERANCE_M,
            tolerance_rad: DEFAULT_FINE_TOLERANCE_RAD,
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
            ServoError::check_positive("fine tolerance (m)", f.tolerance_m)?;
            ServoError::check_positive("fine tolerance (rad)", f.tolerance_rad)?;
            if !(f.lambda.is_finite() && f.lambda > 0.0 && f.lambda <= 1.0) {
                return Err(ServoError::InvalidParameter {
                    key: "fine lambda",
                    value: f.lambda,
                    allowed: "(0, 1]",
                });
            }
            if f.min_frames < 2 || f.max_frames < f.min_frames {
                return Err(ServoError::InvalidParameter {
                    key: "fine min_frames, max_frames",
                    value: f64::from(f.min_frames),
                    allowed: "2 <= min_frames <= max_frames",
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

/// The expected final pose error of stopping on the averaged features `estimate`: the root of
/// `|c|² + tr Cov` for the translation (m) and the rotation (rad) (module doc), with
/// `variance` the estimate's per coordinate. `None` if `L` is rank-deficient there.
pub fn expected_pose_error(
    estimate: &Features,
    desired: &Features,
    depths: &Depths,
    variance: f64,
) -> Option<(f64, f64)> {
    if estimate.len() != desired.len() || depths.len() != estimate.len() {
        return None;
    }
    let l = Interaction::new(estimate, depths);
    let mut g = Matrix6::zeros();
    let mut h = Vector6::zeros();
    for (i, (s, d)) in estimate.points().iter().zip(desired.points()).enumerate() {
        let e = s - d;
        for r in 0..2 {
            let row = l.matrix().fixed_view::<1, 6>(2 * i + r, 0).transpose();
            g.ger(1.0, &row, &row, 1.0);
            h.axpy(e[r], &row, 1.0);
        }
    }
    let chol = Cholesky::new(g)?;
    let c = chol.solve(&h);
    let cov = chol.inverse() * variance;
    let t = c.fixed_rows::<3>(0).norm_squared() + cov[(0, 0)] + cov[(1, 1)] + cov[(2, 2)];
    let r = c.fixed_rows::<3>(3).norm_squared() + cov[(3, 3)] + cov[(4, 4)] + cov[(5, 5)];
    (t.is_finite() && r.is_finite()).then(|| (t.max(0.0).sqrt(), r.max(0.0).sqrt()))
}

/// The gain for a step: the fine phase's once its frames are averaged, else `coarse`.
pub fn gain(tracker: &Tracker, c: &Convergence, coarse: f64) -> f64 {
    match (&c.fine, tracker.estimate()) {
        (Some(f), Some(_)) => f.lambda,
        _ => coarse,
    }
}

/// Which phase a run is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Phase {
    /// Before the paper's threshold.
    #[default]
    Coarse,
    /// Past it, before the fine phase's rule ends it.
    Fine,
    /// Converged.
    Done,
}

/// One frame as the tracker sees it.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    pub current: &'a Features,
    pub desired: &'a Features,
    /// The depths of `current`'s points (the law's).
    pub depths: &'a Depths,
    /// The increment executed since the previous frame the tracker saw, and the depths of the
    /// points before it; `None` if unknown (the average then starts again).
    pub motion: Option<(&'a Increment, &'a Depths)>,
}

/// The two-phase convergence state of one run (the controller keeps one; no heap).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Tracker {
    phase: Phase,
    filter: FeatureFilter,
    /// Frames seen since the fine phase settled (the average restarts on an unknown motion;
    /// this count does not).
    settled_frames: u32,
    /// The expected pose error (m, rad) at the last averaged frame.
    expected: Option<(f64, f64)>,
}

impl Tracker {
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Back to the coarse phase (the view drifted away after convergence).
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// The averaged features the law acts on in the fine phase; `None` before (the frame as
    /// measured is used).
    pub fn estimate(&self) -> Option<&Features> {
        match self.phase {
            Phase::Fine => self.filter.estimate(),
            _ => None,
        }
    }

    /// Forget the fine phase's average (it starts again from the next frame).
    pub fn restart_average(&mut self) {
        self.filter.reset();
        self.expected = None;
    }

    /// Frames averaged in the fine phase so far.
    pub fn averaged_frames(&self) -> u32 {
        self.filter.frames()
    }

    /// The expected final pose error (m, rad) of the last averaged frame, once known.
    pub fn expected_error(&self) -> Option<(f64, f64)> {
        self.expected
    }

    /// The phase after seeing `frame`: called once per frame a step would be computed on.
    pub fn update(&mut self, c: &Convergence, frame: &Frame<'_>) -> Result<Phase, ServoError> {
        if self.phase == Phase::Coarse && c.is_converged(frame.current, frame.desired) {
            self.phase = if c.fine.is_some() {
                Phase::Fine
            } else {
                Phase::Done
            };
        }
        let Some(f) = &c.fine else {
            return Ok(self.phase);
        };
        if self.phase != Phase::Fine {
            return Ok(self.phase);
        }
        let averaging = self.filter.frames() > 0;
        if self.settled_frames == 0
            && rms_error(frame.current, frame.desired) >= SETTLE_FACTOR * f.threshold_rms
        {
            return Ok(self.phase);
        }
        self.settled_frames += 1;
        self.filter
            .update(frame.current, frame.motion.filter(|_| averaging))?;
        let n = self.filter.frames();
        self.expected = None;
        if let (Some(est), Some(var)) = (self.filter.estimate(), self.filter.variance()) {
            self.expected = expected_pose_error(est, frame.desired, frame.depths, var);
            let known = self
                .expected
                .is_some_and(|(t, r)| t <= f.tolerance_m && r <= f.tolerance_rad);
            if n >= f.min_frames && known && rms_error(est, frame.desired) < f.threshold_rms {
                self.phase = Phase::Done;
            }
        }
        if self.settled_frames >= f.max_frames {
            self.phase = Phase::Done;
        }
        Ok(self.phase)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(dx: f64, dy: f64) -> Features {
        Features::from_slice(&[
            [-0.1 + dx, -0.1 + dy],
            [0.1 + dx, -0.1 - dy],
            [0.1 + dx, 0.1 + dy],
            [-0.1 + dx, 0.1 - dy],
        ])
        .unwrap()
    }

    fn fine(tolerance_m: f64) -> Convergence {
        Convergence {
            threshold: 0.02,
            fine: Some(FinePhase {
                tolerance_m,
                tolerance_rad: 1.0,
                ..FinePhase::from_px(0.5, 1e-3)
            }),
        }
    }

    /// Frames at rest whose points jitter by ±`e` (a noise of standard deviation `e`).
    fn run(c: &Convergence, e: f64, frames: usize) -> Vec<Phase> {
        run_with(c, e, frames, true)
    }

    /// [`run`], the motion between the frames known or not.
    fn run_with(c: &Convergence, e: f64, frames: usize, known: bool) -> Vec<Phase> {
        let d = square(0.0, 0.0);
        let z = Depths::constant("z", 4, 0.5).unwrap();
        let still = Increment::default();
        let mut t = Tracker::default();
        (0..frames)
            .map(|i| {
                let s = if i % 2 == 0 { e } else { -e };
                let cur = square(s, s);
                let frame = Frame {
                    current: &cur,
                    desired: &d,
                    depths: &z,
                    motion: known.then_some((&still, &z)),
                };
                t.update(c, &frame).unwrap()
            })
            .collect()
    }

    #[test]
    fn the_fine_phase_stops_once_the_pose_is_known_within_the_tolerance() {
        // A jitter of 1e-5 (normalized; 0.02 px of a 1900 px focal length) at 0.5 m on a 0.2
        // square fixes a frame's pose to 0.4 mm: the phase ends at its minimum length.
        let p = run(&fine(1e-3), 1e-5, 10);
        assert_eq!(p[0], Phase::Fine, "one frame is no estimate of its noise");
        assert_eq!(p[1], Phase::Done);
        // The same jitter and a 1 µm tolerance: never known well enough; the phase goes on
        // to its maximum length.
        let p = run(&fine(1e-6), 1e-5, 60);
        let end = p.iter().position(|&p| p == Phase::Done).unwrap();
        assert_eq!(end + 1, DEFAULT_FINE_MAX_FRAMES as usize);
        // A jitter of 1e-4 (0.19 px, below the 0.5 px RMS threshold) fixes a frame's pose only
        // to 3.6 mm: averaging goes on until the expected error is below 1 mm, ≈ 13 frames.
        let p = run(&fine(1e-3), 1e-4, 60);
        let end = p.iter().position(|&p| p == Phase::Done).unwrap();
        assert!((9..=16).contains(&end), "{end}");
        assert!(p[..end].iter().all(|&p| p == Phase::Fine));
        // Motions not known: nothing is averaged, the pose never known; the phase still ends.
        let p = run_with(&fine(1e-3), 1e-5, 60, false);
        let end = p.iter().position(|&p| p == Phase::Done).unwrap();
        assert_eq!(end + 1, DEFAULT_FINE_MAX_FRAMES as usize);
    }

    #[test]
    fn the_expected_pose_error_is_the_correction_and_its_spread() {
        let d = square(0.0, 0.0);
        let z = Depths::constant("z", 4, 0.5).unwrap();
        // The view 5 mm to the side: a correction of 5 mm (first order), no rotation.
        let inc = Increment::new(
            nalgebra::Vector3::new(0.005, 0.0, 0.0),
            nalgebra::Vector3::zeros(),
        );
        let seen = crate::feature_filter::predict(&d, &z, &inc).unwrap();
        let (t, r) = expected_pose_error(&seen, &d, &z, 0.0).unwrap();
        assert!((t - 0.005).abs() < 2e-4 && r < 1e-3, "{t} {r}");
        // At the goal, only the spread: it grows as the square root of the variance.
        let (t1, _) = expected_pose_error(&d, &d, &z, 1e-8).unwrap();
        let (t4, _) = expected_pose_error(&d, &d, &z, 4e-8).unwrap();
        assert!(t1 > 0.0 && (t4 / t1 - 2.0).abs() < 1e-9);
    }

    #[test]
    fn the_coarse_threshold_starts_the_fine_phase_or_ends_the_run() {
        let d = square(0.0, 0.0);
        let z = Depths::constant("z", 4, 0.5).unwrap();
        let frame = |cur: &Features| {
            let cur = *cur;
            move |t: &mut Tracker, c: &Convergence| {
                t.update(
                    c,
                    &Frame {
                        current: &cur,
                        desired: &d,
                        depths: &z,
                        motion: None,
                    },
                )
                .unwrap()
            }
        };
        let c = fine(1e-3);
        let mut t = Tracker::default();
        assert_eq!(frame(&square(0.05, 0.0))(&mut t, &c), Phase::Coarse);
        // Past the paper's threshold but far from the fine one: fine phase, coarse gain, the
        // frame as measured.
        assert_eq!(frame(&square(0.01, 0.0))(&mut t, &c), Phase::Fine);
        assert!(t.estimate().is_none());
        assert_eq!(gain(&t, &c, 0.6), 0.6);
        // Within 3 × 0.5 px RMS: averaged, at the fine gain.
        assert_eq!(frame(&square(1e-3, 0.0))(&mut t, &c), Phase::Fine);
        assert!(t.estimate().is_some());
        assert_eq!(gain(&t, &c, 0.6), DEFAULT_FINE_LAMBDA);
        // Without a fine phase, the coarse threshold is convergence.
        let mut t = Tracker::default();
        let coarse = Convergence::default();
        assert_eq!(frame(&square(0.01, 0.0))(&mut t, &coarse), Phase::Done);
        let bad = |f: FinePhase| Convergence {
            fine: Some(f),
            ..coarse
        };
        let ok = FinePhase::from_px(0.5, 1e-3);
        assert!(bad(ok).validate().is_ok());
        for f in [
            FinePhase {
                threshold_rms: 0.0,
                ..ok
            },
            FinePhase { lambda: 0.0, ..ok },
            FinePhase {
                min_frames: 1,
                ..ok
            },
            FinePhase {
                max_frames: 1,
                ..ok
            },
            FinePhase {
                tolerance_m: 0.0,
                ..ok
            },
        ] {
            assert!(bad(f).validate().is_err(), "{f:?}");
        }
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
