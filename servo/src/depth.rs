//! Depth estimation from known motion (eq 4).
//!
//! After the camera moved by a known increment, each point's displacement on the image gives
//! its depth. Two estimators:
//! - [`DepthMethod::PaperAverage`]: eq 4 as printed, with increments in place of velocities
//!   (the x-row and y-row estimates averaged; a row with too little parallax is dropped).
//! - [`DepthMethod::LeastSquares`] (default): `1/z` from both rows at once, using the exact
//!   rigid motion instead of its first-order expansion. For a point `P₀ = z₀ m₀` seen at
//!   `m₁ = (x₁, y₁, 1)` after the motion `(R, t)`, with `q = Rᵀ m₀` and `c = Rᵀ t`:
//!   `(c_x − x₁ c_z)/z₀ = q_x − x₁ q_z` and the same for y. For small motions this is eq 4;
//!   for the probe's centimetres it stays exact, where eq 4's linearisation is off by
//!   the ratio of the motion to the depth.
//!
//! A conditioning guard requires the translation-induced image motion (the parallax) to be
//! large enough against feature noise; a point that fails it keeps its previous estimate,
//! carried through the known motion.

use nalgebra::{Isometry3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::ServoError;
use crate::features::{Depths, Features, MAX_POINTS};
use crate::pose::Increment;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthMethod {
    /// Eq 4: the average of the x-row and y-row estimates.
    PaperAverage,
    /// `1/z` from both rows at once, exact for finite motions.
    #[default]
    LeastSquares,
}

/// Estimator settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthConfig {
    pub method: DepthMethod,
    /// Smallest translation-induced image motion (normalized units) accepted for an estimate;
    /// set it to several times the feature noise (e.g. 10 × 0.3 px / f).
    pub min_parallax: f64,
    /// The initial probe motion that gives the first estimate (camera frame, m and rad).
    pub probe: Increment,
}

impl Default for DepthConfig {
    fn default() -> Self {
        Self {
            method: DepthMethod::LeastSquares,
            // 10 px at the paper's focal length (~1900 px).
            min_parallax: 10.0 / 1900.0,
            // 20 mm sideways: tens of pixels of parallax at the paper's ~0.6 m depth.
            probe: Increment::new(Vector3::new(0.014, 0.014, 0.0), Vector3::zeros()),
        }
    }
}

impl DepthConfig {
    pub fn validate(&self) -> Result<(), ServoError> {
        ServoError::check_positive("min_parallax", self.min_parallax)?;
        if !self.probe.is_finite() || self.probe.translation.norm() == 0.0 {
            return Err(ServoError::InvalidParameter {
                key: "probe translation",
                value: self.probe.translation.norm(),
                allowed: "a finite, non-zero translation (depth needs parallax)",
            });
        }
        Ok(())
    }
}

/// One point's estimate from one motion, as depth in the frame *after* the motion.
fn estimate_point(
    method: DepthMethod,
    min_parallax: f64,
    m: &Isometry3<f64>,
    inc: &Increment,
    before: (f64, f64),
    after: (f64, f64),
) -> Option<f64> {
    let (x0, y0) = before;
    let (x1, y1) = after;
    let m0 = Vector3::new(x0, y0, 1.0);
    let rt = m.rotation.inverse();
    let q = rt * m0;
    let c = rt * m.translation.vector;
    let z0 = match method {
        DepthMethod::LeastSquares => {
            let (ax, ay) = (c.x - x1 * c.z, c.y - y1 * c.z);
            let (bx, by) = (q.x - x1 * q.z, q.y - y1 * q.z);
            let aa = ax * ax + ay * ay;
            let inv_z = (ax * bx + ay * by) / aa;
            // Image motion the translation caused, in normalized units.
            let parallax = aa.sqrt() * inv_z.abs() / q.z.abs().max(1e-12);
            if !(inv_z.is_finite() && inv_z > 0.0 && parallax >= min_parallax) {
                return None;
            }
            1.0 / inv_z
        }
        DepthMethod::PaperAverage => {
            let (t, w) = (inc.translation, inc.rotation);
            let (dx, dy) = (x1 - x0, y1 - y0);
            // Eq 4's denominators: the displacement minus the rotation's share.
            let den_x = dx - x0 * y0 * w.x + (1.0 + x0 * x0) * w.y - y0 * w.z;
            let den_y = dy - (1.0 + y0 * y0) * w.x + x0 * y0 * w.y + x0 * w.z;
            let rows = [(x0 * t.z - t.x, den_x), (y0 * t.z - t.y, den_y)];
            let (mut sum, mut count) = (0.0, 0u32);
            for (num, den) in rows {
                let z = num / den;
                if den.abs() >= min_parallax && z.is_finite() && z > 0.0 {
                    sum += z;
                    count += 1;
                }
            }
            if count == 0 {
                return None;
            }
            sum / f64::from(count)
        }
    };
    let z1 = z0 * q.z - c.z;
    (z1.is_finite() && z1 > 0.0).then_some(z1)
}

/// The depth of a point of known depth `z0` after the camera moved by `m`.
fn propagate(m: &Isometry3<f64>, before: (f64, f64), z0: f64) -> f64 {
    let p0 = Vector3::new(before.0 * z0, before.1 * z0, z0);
    (m.rotation.inverse() * (p0 - m.translation.vector)).z
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DepthUpdate {
    /// Points whose depth was estimated afresh from this motion.
    pub estimated: usize,
    /// Points that failed the guard and kept their previous estimate, carried through the motion.
    pub propagated: usize,
}

/// Keeps per-point depth estimates across steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthEstimator {
    config: DepthConfig,
    depths: Option<Depths>,
}

impl DepthEstimator {
    pub fn new(config: DepthConfig) -> Result<Self, ServoError> {
        config.validate()?;
        Ok(Self {
            config,
            depths: None,
        })
    }

    pub fn config(&self) -> &DepthConfig {
        &self.config
    }

    /// The current estimates (depths in the latest camera frame), once there are any.
    pub fn depths(&self) -> Option<&Depths> {
        self.depths.as_ref()
    }

    /// Starts from a guess instead of a probe: every later [`DepthEstimator::update`] refines
    /// it (a point without parallax keeps the guess, carried through the motion).
    pub fn seed(&mut self, depths: Depths) -> Result<(), ServoError> {
        if let Some(i) = depths
            .as_slice()
            .iter()
            .position(|z| !(z.is_finite() && *z > 0.0))
        {
            return Err(ServoError::NonPositiveDepth {
                what: "start depths",
                index: i,
                value: depths.as_slice()[i],
            });
        }
        self.depths = Some(depths);
        Ok(())
    }

    /// Forgets all estimates (a new probe is needed).
    pub fn reset(&mut self) {
        self.depths = None;
    }

    /// Updates every point's depth from the features seen before and after the camera moved by
    /// `motion`. A point without parallax keeps its previous estimate moved through `motion`;
    /// without a previous estimate that is an error and nothing changes.
    pub fn update(
        &mut self,
        before: &Features,
        after: &Features,
        motion: &Increment,
    ) -> Result<DepthUpdate, ServoError> {
        let n = before.len();
        if after.len() != n {
            return Err(ServoError::SizeMismatch {
                what: "after",
                got: after.len(),
                expected: n,
            });
        }
        if let Some(prev) = &self.depths
            && prev.len() != n
        {
            return Err(ServoError::SizeMismatch {
                what: "depths",
                got: prev.len(),
                expected: n,
            });
        }
        if !motion.is_finite() {
            return Err(ServoError::NonFiniteCommand);
        }
        let m = motion.exp();
        let mut z = [0.0; MAX_POINTS];
        let mut out = DepthUpdate::default();
        for (i, (pb, pa)) in before.points().iter().zip(after.points()).enumerate() {
            let b = (pb.x, pb.y);
            let a = (pa.x, pa.y);
            if let Some(zi) = estimate_point(
                self.config.method,
                self.config.min_parallax,
                &m,
                motion,
                b,
                a,
            ) {
                z[i] = zi;
                out.estimated += 1;
            } else {
                let prev = self.depths.as_ref().map(|d| d.as_slice()[i]);
                let zi = prev.map(|z0| propagate(&m, b, z0));
                match zi {
                    Some(zi) if zi.is_finite() && zi > 0.0 => {
                        z[i] = zi;
                        out.propagated += 1;
                    }
                    _ => return Err(ServoError::DepthUnavailable { index: i }),
                }
            }
        }
        self.depths = Some(Depths::from_slice("estimated depths", &z[..n])?);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Point3;
    use rand::{Rng, SeedableRng, rngs::StdRng};
    use rand_distr::{Distribution, Normal};

    use super::*;

    fn points() -> [Point3<f64>; 4] {
        [
            Point3::new(-0.2, -0.11, 0.6),
            Point3::new(0.2, -0.115, 0.58),
            Point3::new(0.2, 0.13, 0.62),
            Point3::new(-0.2, 0.14, 0.65),
        ]
    }

    fn observe(pose: &Isometry3<f64>, noise: f64, rng: &mut StdRng) -> (Features, [f64; 4]) {
        let normal = Normal::new(0.0, noise.max(1e-300)).unwrap();
        let mut xy = [[0.0; 2]; 4];
        let mut z = [0.0; 4];
        for (i, p) in points().iter().enumerate() {
            let c = pose.inverse_transform_point(p);
            let mut n = || if noise > 0.0 { normal.sample(rng) } else { 0.0 };
            xy[i] = [c.x / c.z + n(), c.y / c.z + n()];
            z[i] = c.z;
        }
        (Features::from_slice(&xy).unwrap(), z)
    }

    fn run(method: DepthMethod, motion: Increment, noise: f64, seed: u64) -> f64 {
        let mut rng = StdRng::seed_from_u64(seed);
        let start = Increment::new(
            Vector3::new(0.03, -0.02, -0.05),
            Vector3::new(0.1, -0.05, 0.2),
        )
        .exp();
        let (before, _) = observe(&start, noise, &mut rng);
        let after_pose = start * motion.exp();
        let (after, truth) = observe(&after_pose, noise, &mut rng);
        // Exact data needs only a token guard; noisy data keeps the default.
        let min_parallax = if noise > 0.0 {
            DepthConfig::default().min_parallax
        } else {
            1e-4
        };
        let cfg = DepthConfig {
            method,
            min_parallax,
            ..DepthConfig::default()
        };
        let mut est = DepthEstimator::new(cfg).unwrap();
        est.update(&before, &after, &motion).unwrap();
        let got = est.depths().unwrap();
        got.as_slice()
            .iter()
            .zip(truth)
            .map(|(g, t)| ((g - t) / t).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn least_squares_recovers_depth_from_the_probe_exactly() {
        let probe = DepthConfig::default().probe;
        assert!(run(DepthMethod::LeastSquares, probe, 0.0, 1) < 1e-9);
        // A probe with rotation and depth motion too.
        let mixed = Increment::new(
            Vector3::new(0.02, -0.01, 0.03),
            Vector3::new(0.03, -0.05, 0.08),
        );
        assert!(run(DepthMethod::LeastSquares, mixed, 0.0, 1) < 1e-9);
    }

    #[test]
    fn paper_average_is_within_one_percent_for_small_steps_with_exact_data() {
        // Eq 4 is first order: its error grows with motion/depth, about 1 % at 5 mm here.
        let small = Increment::new(
            Vector3::new(0.003, 0.003, 0.0),
            Vector3::new(0.0, 0.0, 0.002),
        );
        let err = run(DepthMethod::PaperAverage, small, 0.0, 1);
        assert!(err < 0.01, "relative error {err}");
    }

    #[test]
    fn noise_of_a_tenth_pixel_stays_within_five_percent() {
        let sigma = 0.1 / 1900.0;
        let probe = DepthConfig::default().probe;
        for seed in 0..50 {
            let err = run(DepthMethod::LeastSquares, probe, sigma, seed);
            assert!(err < 0.05, "seed {seed}: relative error {err}");
        }
    }

    #[test]
    fn without_parallax_the_previous_estimate_is_propagated() {
        let mut rng = StdRng::seed_from_u64(3);
        let pose0 = Isometry3::identity();
        let probe = DepthConfig::default().probe;
        let (f0, _) = observe(&pose0, 0.0, &mut rng);
        let pose1 = pose0 * probe.exp();
        let (f1, _) = observe(&pose1, 0.0, &mut rng);
        let mut est = DepthEstimator::new(DepthConfig::default()).unwrap();
        est.update(&f0, &f1, &probe).unwrap();
        // A pure rotation gives no parallax: every point must be propagated, and exactly.
        let rot = Increment::new(Vector3::zeros(), Vector3::new(0.02, -0.03, 0.05));
        let pose2 = pose1 * rot.exp();
        let (f2, truth) = observe(&pose2, 0.0, &mut rng);
        let up = est.update(&f1, &f2, &rot).unwrap();
        assert_eq!(
            up,
            DepthUpdate {
                estimated: 0,
                propagated: 4
            }
        );
        for (g, t) in est.depths().unwrap().as_slice().iter().zip(truth) {
            assert!((g - t).abs() < 1e-12, "{g} vs {t}");
        }
    }

    #[test]
    fn no_parallax_and_no_history_is_an_error() {
        let mut rng = StdRng::seed_from_u64(4);
        let (f0, _) = observe(&Isometry3::identity(), 0.0, &mut rng);
        let rot = Increment::new(Vector3::zeros(), Vector3::new(0.0, 0.0, 0.05));
        let (f1, _) = observe(&rot.exp(), 0.0, &mut rng);
        let mut est = DepthEstimator::new(DepthConfig::default()).unwrap();
        assert!(matches!(
            est.update(&f0, &f1, &rot),
            Err(ServoError::DepthUnavailable { .. })
        ));
        assert!(est.depths().is_none());
        let _ = rng.random::<u8>();
    }
}
