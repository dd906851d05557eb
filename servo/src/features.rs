//! Fixed-capacity point-feature sets in normalized image coordinates, and their depths.

use nalgebra::Vector2;

use crate::error::ServoError;

/// Largest number of points a feature set holds (the stack capacity of every matrix). The one
/// definition: `ipc_types::MAX_POINTS`, the capacity of a `FeatureFrame`, re-exports it.
pub const MAX_POINTS: usize = 16;
/// Rows of a stacked interaction matrix at capacity.
pub const MAX_ROWS: usize = 2 * MAX_POINTS;
/// Fewest points the laws accept: four coplanar points, no three collinear (paper § III-D).
pub const MIN_POINTS: usize = 4;
/// Below this sine of the angle between two sides, three points count as collinear.
pub const COLLINEAR_SINE: f64 = 1e-3;

/// Up to [`MAX_POINTS`] values, one per feature point, on the stack: [`Features`] and
/// [`Depths`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerPoint<T> {
    len: usize,
    items: [T; MAX_POINTS],
}

/// Up to [`MAX_POINTS`] points `(x, y)` in normalized image coordinates (eq 1), on the stack.
pub type Features = PerPoint<Vector2<f64>>;

/// One depth per feature point (m, in the camera frame), on the stack.
pub type Depths = PerPoint<f64>;

impl<T: Copy + Default> Default for PerPoint<T> {
    /// The empty set.
    fn default() -> Self {
        Self {
            len: 0,
            items: [T::default(); MAX_POINTS],
        }
    }
}

impl<T: Copy> PerPoint<T> {
    /// Collects `values` after `check(index, value)`; refuses more than the capacity (naming
    /// how many there were).
    fn collect(
        fill: T,
        values: impl IntoIterator<Item = T>,
        check: impl Fn(usize, &T) -> Result<(), ServoError>,
    ) -> Result<Self, ServoError> {
        let mut out = Self {
            len: 0,
            items: [fill; MAX_POINTS],
        };
        let mut values = values.into_iter();
        for (i, v) in values.by_ref().enumerate() {
            if i >= MAX_POINTS {
                return Err(ServoError::TooManyPoints {
                    n: i + 1 + values.count(),
                    max: MAX_POINTS,
                });
            }
            check(i, &v)?;
            out.items[i] = v;
            out.len = i + 1;
        }
        Ok(out)
    }

    #[inline]
    pub fn len(&self) -> usize {
        self.len
    }

    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    #[inline]
    pub fn as_slice(&self) -> &[T] {
        &self.items[..self.len]
    }
}

impl Features {
    /// Builds a set from `[x, y]` pairs; refuses more than the capacity and non-finite values.
    pub fn from_slice(points: &[[f64; 2]]) -> Result<Self, ServoError> {
        Self::from_iter_checked("features", points.iter().map(|p| Vector2::new(p[0], p[1])))
    }

    /// Builds a set from points; `what` names the set in errors.
    pub fn from_iter_checked(
        what: &'static str,
        points: impl IntoIterator<Item = Vector2<f64>>,
    ) -> Result<Self, ServoError> {
        Self::collect(Vector2::zeros(), points, |index, p| {
            if p.x.is_finite() && p.y.is_finite() {
                Ok(())
            } else {
                Err(ServoError::NonFinite { what, index })
            }
        })
    }

    /// The points (the same as [`PerPoint::as_slice`]).
    #[inline]
    pub fn points(&self) -> &[Vector2<f64>] {
        self.as_slice()
    }

    /// Checks what the laws need of a set: enough points and, for four, no three collinear
    /// (with more points the interaction matrix's conditioning is the test).
    pub fn check_geometry(&self) -> Result<(), ServoError> {
        if self.len < MIN_POINTS {
            return Err(ServoError::TooFewPoints {
                n: self.len,
                min: MIN_POINTS,
            });
        }
        if self.len == 4 {
            const TRIPLES: [[usize; 3]; 4] = [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]];
            for [i, j, k] in TRIPLES {
                let sine = triangle_sine(self.items[i], self.items[j], self.items[k]);
                if sine < COLLINEAR_SINE {
                    return Err(ServoError::Collinear { i, j, k, sine });
                }
            }
        }
        Ok(())
    }

    /// The largest `|x_i − x_i*|` or `|y_i − y_i*|` (the paper's convergence measure).
    pub fn max_abs_error(&self, desired: &Features) -> f64 {
        self.points()
            .iter()
            .zip(desired.points())
            .map(|(s, d)| (s.x - d.x).abs().max((s.y - d.y).abs()))
            .fold(0.0, f64::max)
    }
}

/// The smallest sine of the triangle's angles, scale-free: 0 for collinear points.
fn triangle_sine(a: Vector2<f64>, b: Vector2<f64>, c: Vector2<f64>) -> f64 {
    let (ab, ac, bc) = (b - a, c - a, c - b);
    let cross2 = (ab.x * ac.y - ab.y * ac.x).abs();
    let longest = ab
        .norm_squared()
        .max(ac.norm_squared())
        .max(bc.norm_squared());
    if longest == 0.0 {
        0.0
    } else {
        cross2 / longest
    }
}

impl Depths {
    /// Builds depths; refuses more than the capacity, non-finite and non-positive values.
    pub fn from_slice(what: &'static str, z: &[f64]) -> Result<Self, ServoError> {
        Self::collect(0.0, z.iter().copied(), |index, &value| {
            if !value.is_finite() {
                Err(ServoError::NonFinite { what, index })
            } else if value <= 0.0 {
                Err(ServoError::NonPositiveDepth { what, index, value })
            } else {
                Ok(())
            }
        })
    }

    /// The same depth for `n` points.
    pub fn constant(what: &'static str, n: usize, z: f64) -> Result<Self, ServoError> {
        let buf = [z; MAX_POINTS];
        Self::from_slice(
            what,
            buf.get(..n)
                .ok_or(ServoError::TooManyPoints { n, max: MAX_POINTS })?,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capacity_and_finiteness_are_enforced() {
        let many = [[0.0, 0.0]; MAX_POINTS + 1];
        assert!(matches!(
            Features::from_slice(&many),
            Err(ServoError::TooManyPoints { .. })
        ));
        assert!(matches!(
            Features::from_slice(&[[0.0, f64::NAN]]),
            Err(ServoError::NonFinite { index: 0, .. })
        ));
        assert!(matches!(
            Depths::from_slice("depths", &[1.0, 0.0]),
            Err(ServoError::NonPositiveDepth { index: 1, .. })
        ));
        assert!(matches!(
            Depths::from_slice("depths", &[f64::INFINITY]),
            Err(ServoError::NonFinite { .. })
        ));
    }

    #[test]
    fn collinear_triples_are_refused() {
        let f = Features::from_slice(&[[0.0, 0.0], [0.1, 0.1], [0.2, 0.2], [0.0, 0.3]]).unwrap();
        assert!(matches!(
            f.check_geometry(),
            Err(ServoError::Collinear {
                i: 0,
                j: 1,
                k: 2,
                ..
            })
        ));
        let ok = Features::from_slice(&[[-0.3, -0.2], [0.3, -0.2], [0.3, 0.2], [-0.3, 0.2]]);
        assert!(ok.unwrap().check_geometry().is_ok());
        let three = Features::from_slice(&[[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]]).unwrap();
        assert!(matches!(
            three.check_geometry(),
            Err(ServoError::TooFewPoints { n: 3, .. })
        ));
    }
}
