//! Interaction matrices of point features: one point (eq 3), n points (eq 5), and its
//! translational (eq 10) and rotational (eq 8) parts, plus the least-squares solves
//! (`L⁺ e`) the laws need.
//!
//! Matrices are stored at capacity ([`MAX_ROWS`] rows, on the stack); rows past `2n` stay zero,
//! which leaves `LᵀL`, `Lᵀe` and so the pseudo-inverse solution unchanged.

use nalgebra::{
    Cholesky, Const, Matrix2x6, Matrix3, Matrix4, Matrix6, SMatrix, SVector, Vector2, Vector3,
    Vector4, Vector6,
};

use crate::error::ServoError;
use crate::features::{Depths, Features, MAX_ROWS};

pub type Stacked = SMatrix<f64, MAX_ROWS, 6>;
pub type ErrorVector = SVector<f64, MAX_ROWS>;

/// Interaction matrix of one point (eq 3): `[ẋ, ẏ]ᵀ = L_p1 [v; ω]`.
///
/// ```
/// // A point on the optical axis, 0.5 m ahead: moving the camera along x moves the point the
/// // other way at 1/z, and turning about y moves it by -(1 + x²) = -1.
/// let l = servo::interaction::point(0.0, 0.0, 0.5);
/// assert_eq!(l[(0, 0)], -2.0);
/// assert_eq!(l[(0, 4)], -1.0);
/// assert_eq!(l[(1, 5)], 0.0); // no rotation about z seen at the centre
/// ```
#[inline]
pub fn point(x: f64, y: f64, z: f64) -> Matrix2x6<f64> {
    let iz = 1.0 / z;
    Matrix2x6::new(
        -iz,
        0.0,
        x * iz,
        x * y,
        -(1.0 + x * x),
        y,
        0.0,
        -iz,
        y * iz,
        1.0 + y * y,
        -x * y,
        -x,
    )
}

/// The stacked interaction matrix of `n` points (eq 5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interaction {
    l: Stacked,
    n: usize,
}

impl Interaction {
    /// Stacks eq 3 for every point. The sizes must already agree (checked by the law).
    pub fn new(features: &Features, depths: &Depths) -> Self {
        let mut l = Stacked::zeros();
        for (i, (p, &z)) in features.points().iter().zip(depths.as_slice()).enumerate() {
            l.fixed_view_mut::<2, 6>(2 * i, 0)
                .copy_from(&point(p.x, p.y, z));
        }
        Self {
            l,
            n: features.len(),
        }
    }

    /// `(a + b) / 2`, the "mean" interaction matrix of ViSP's vpServo.
    pub fn mean(a: &Self, b: &Self) -> Self {
        Self {
            l: (a.l + b.l) * 0.5,
            n: a.n,
        }
    }

    #[inline]
    pub fn points(&self) -> usize {
        self.n
    }

    /// The full `MAX_ROWS × 6` matrix (rows past `2n` are zero).
    #[inline]
    pub fn matrix(&self) -> &Stacked {
        &self.l
    }

    /// `L_vn`, the translational columns (eq 10).
    #[inline]
    pub fn translational(&self) -> SMatrix<f64, MAX_ROWS, 3> {
        self.l.fixed_columns::<3>(0).into_owned()
    }

    /// `L_wn`, the rotational columns (eq 8).
    #[inline]
    pub fn rotational(&self) -> SMatrix<f64, MAX_ROWS, 3> {
        self.l.fixed_columns::<3>(3).into_owned()
    }

    /// The normal equations `LᵀL`, `Lᵀe` of this matrix and an error vector, accumulated row
    /// by row over the first `2n` rows only.
    pub fn normal(&self, e: &ErrorVector) -> Normal {
        let mut g = Matrix6::zeros();
        let mut h = Vector6::zeros();
        for r in 0..2 * self.n {
            let row = self.l.fixed_view::<1, 6>(r, 0).transpose();
            g.ger(1.0, &row, &row, 1.0);
            h.axpy(e[r], &row, 1.0);
        }
        Normal { g, h }
    }

    /// Least-squares solution `L⁺ e` (L has full column rank) and the condition number of `L`.
    pub fn solve(&self, e: &ErrorVector, max_condition: f64) -> Result<Solved<6>, ServoError> {
        self.normal(e).solve(max_condition)
    }

    /// `L_vn⁺ b` and the condition number of `L_vn`.
    pub fn solve_translational(
        &self,
        b: &ErrorVector,
        max_condition: f64,
    ) -> Result<Solved<3>, ServoError> {
        let normal = self.normal(b);
        let f = normal.translational(max_condition)?;
        Ok(Solved {
            x: f.solve(&normal.h_translational()),
            condition: f.condition,
        })
    }

    /// The exact condition number of the stacked matrix (an eigen-decomposition: not for the
    /// control step, which bounds it cheaply).
    pub fn condition(&self) -> Option<f64> {
        let rows = self.l.rows(0, 2 * self.n);
        let g: SMatrix<f64, 6, 6> = rows.tr_mul(&rows);
        condition_of_gram6(&g)
    }

    /// `L_wn ω` (eq 7): the feature motion a rotation alone causes.
    #[inline]
    pub fn rotational_motion(&self, w: &Vector3<f64>) -> ErrorVector {
        self.l.fixed_columns::<3>(3) * w
    }

    /// `L [v; ω]` (eq 5).
    #[inline]
    pub fn feature_motion(&self, twist: &Vector6<f64>) -> ErrorVector {
        self.l * twist
    }
}

/// A least-squares solution with the condition number of the matrix it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solved<const C: usize> {
    pub x: SVector<f64, C>,
    pub condition: f64,
}

/// The normal equations `G = LᵀL`, `h = Lᵀe` of a stacked system. The translational blocks
/// are sub-blocks: `L_vnᵀL_vn = G[0..3, 0..3]`, `L_vnᵀL_wn = G[0..3, 3..6]`, `L_vnᵀe = h[0..3]`,
/// so eq 9 needs no second pass over the rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normal {
    g: Matrix6<f64>,
    h: Vector6<f64>,
}

impl Normal {
    /// `L⁺ e` from `G x = h`.
    pub fn solve(&self, max_condition: f64) -> Result<Solved<6>, ServoError> {
        let f = factor6(&self.g, max_condition, "full (eq 5)")?;
        finite(f.chol.solve(&self.h), "full (eq 5)").map(|x| Solved {
            x,
            condition: f.condition,
        })
    }

    /// The factorised `L_vnᵀ L_vn` (eq 10), after the same conditioning check.
    pub fn translational(&self, max_condition: f64) -> Result<Factor<3>, ServoError> {
        let g: Matrix3<f64> = self.g.fixed_view::<3, 3>(0, 0).into_owned();
        factor3(&g, max_condition, "translational (eq 10)")
    }

    /// `L_vnᵀ e`.
    pub fn h_translational(&self) -> Vector3<f64> {
        self.h.fixed_rows::<3>(0).into_owned()
    }

    /// Partitioned IBVS (Corke & Hutchinson 2001, eq 12): with `u_z = (v_z, ω_z)` chosen apart,
    /// the least-squares `x = L_xy⁺ (e + L_z u_z)` over the other columns `(v_x, v_y, ω_x, ω_y)`;
    /// the command is `−x` (for λ = 1). `G_xy = L_xyᵀL_xy` and `L_xyᵀ L_z` are sub-blocks of `G`.
    pub fn solve_xy(
        &self,
        u_z: &Vector2<f64>,
        max_condition: f64,
    ) -> Result<Solved<4>, ServoError> {
        const XY: [usize; 4] = [0, 1, 3, 4];
        const Z: [usize; 2] = [2, 5];
        let g = Matrix4::from_fn(|r, c| self.g[(XY[r], XY[c])]);
        let b = Vector4::from_fn(|r, _| {
            self.h[XY[r]] + self.g[(XY[r], Z[0])] * u_z.x + self.g[(XY[r], Z[1])] * u_z.y
        });
        let f = factor4(&g, max_condition, "partitioned x-y (Corke & Hutchinson)")?;
        finite(f.chol.solve(&b), "partitioned x-y (Corke & Hutchinson)").map(|x| Solved {
            x,
            condition: f.condition,
        })
    }

    /// `L_vnᵀ L_wn ω`: the right-hand side of eq 9.
    pub fn rotation_coupling(&self, w: &Vector3<f64>) -> Vector3<f64> {
        self.g.fixed_view::<3, 3>(0, 3) * w
    }
}

/// A Cholesky factor of a Gram matrix with the condition number of the matrix it came from.
#[derive(Debug, Clone, Copy)]
pub struct Factor<const C: usize> {
    chol: Cholesky<f64, Const<C>>,
    pub condition: f64,
}

impl Factor<3> {
    /// `G⁻¹ b`.
    pub fn solve(&self, b: &Vector3<f64>) -> Vector3<f64> {
        self.chol.solve(b)
    }
}

fn finite<const C: usize>(
    x: SVector<f64, C>,
    which: &'static str,
) -> Result<SVector<f64, C>, ServoError> {
    if x.iter().all(|v| v.is_finite()) {
        Ok(x)
    } else {
        Err(ServoError::RankDeficient { which })
    }
}

/// Factorises a Gram matrix `G = AᵀA` after checking the condition number of `A`.
///
/// The exact `κ(A) = √(λmax/λmin)` needs an eigen-decomposition, which costs more than the rest
/// of the step. The cheap bound `κ_F = √(‖G‖_F · tr(G⁻¹))`, with `tr(G⁻¹) = ‖L⁻¹‖_F²` from the
/// Cholesky factor, satisfies `κ(A) ≤ κ_F ≤ (C√C)^½ κ(A)`, so it is used when it is below the
/// limit; only when it is not is the exact value computed and compared: the accept/refuse
/// decision is exact. The limit also keeps the squared conditioning of the normal equations far
/// from double precision's limit (1e4 → 1e8).
macro_rules! factor {
    ($name:ident, $c:literal, $cond:ident) => {
        fn $name(
            g: &SMatrix<f64, $c, $c>,
            max_condition: f64,
            which: &'static str,
        ) -> Result<Factor<$c>, ServoError> {
            if !g.iter().all(|v| v.is_finite()) {
                return Err(ServoError::RankDeficient { which });
            }
            let chol = g.cholesky().ok_or(ServoError::RankDeficient { which })?;
            let linv = chol
                .l_dirty()
                .lower_triangle()
                .solve_lower_triangular(&SMatrix::<f64, $c, $c>::identity())
                .ok_or(ServoError::RankDeficient { which })?;
            let bound = (g.norm() * linv.norm_squared()).sqrt();
            let condition = if bound.is_finite() && bound <= max_condition {
                bound
            } else {
                let exact = $cond(g).ok_or(ServoError::RankDeficient { which })?;
                if exact > max_condition {
                    return Err(ServoError::IllConditioned {
                        which,
                        condition: exact,
                        max: max_condition,
                    });
                }
                exact
            };
            Ok(Factor { chol, condition })
        }
    };
}
factor!(factor6, 6, condition_of_gram6);
factor!(factor3, 3, condition_of_gram3);
factor!(factor4, 4, condition_of_gram4);
factor!(factor8, 8, condition_of_gram8);

/// `G⁻¹ b` for the 8 × 8 Gram matrix of the homography's DLT, and its condition bound
/// (the same conditioning check as the interaction matrices').
pub(crate) fn solve_gram8(
    g: &SMatrix<f64, 8, 8>,
    b: &SVector<f64, 8>,
    max_condition: f64,
    which: &'static str,
) -> Result<Solved<8>, ServoError> {
    let f = factor8(g, max_condition, which)?;
    finite(f.chol.solve(b), which).map(|x| Solved {
        x,
        condition: f.condition,
    })
}

/// `√(λmax/λmin)` of a Gram matrix `AᵀA`: the exact 2-norm condition number of `A`.
/// `None` when `A` is rank deficient to working precision.
macro_rules! condition_of_gram {
    ($name:ident, $c:literal) => {
        fn $name(g: &SMatrix<f64, $c, $c>) -> Option<f64> {
            let ev = g.symmetric_eigenvalues();
            let (lo, hi) = ev.iter().fold((f64::INFINITY, 0.0_f64), |(lo, hi), &e| {
                (lo.min(e), hi.max(e))
            });
            (hi > 0.0 && lo > hi * 1e3 * f64::EPSILON).then(|| (hi / lo).sqrt())
        }
    };
}
condition_of_gram!(condition_of_gram6, 6);
condition_of_gram!(condition_of_gram3, 3);
condition_of_gram!(condition_of_gram4, 4);
condition_of_gram!(condition_of_gram8, 8);

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, DVector, Point3};

    use super::*;
    use crate::pose::Increment;

    fn rectangle() -> (Features, Depths) {
        let f = Features::from_slice(&[[-0.34, -0.18], [0.33, -0.19], [0.34, 0.22], [-0.34, 0.23]])
            .unwrap();
        let z = Depths::from_slice("depths", &[0.61, 0.58, 0.63, 0.66]).unwrap();
        (f, z)
    }

    /// Eq 3 against finite differences of the pinhole projection under a small camera twist.
    #[test]
    fn eq3_matches_finite_differences() {
        let p = Point3::new(0.12, -0.07, 0.8);
        let (x, y) = (p.x / p.z, p.y / p.z);
        let l = point(x, y, p.z);
        let h = 1e-6;
        for axis in 0..6 {
            let mut twist = [0.0; 6];
            twist[axis] = h;
            let inc = Increment::new(
                Vector3::new(twist[0], twist[1], twist[2]),
                Vector3::new(twist[3], twist[4], twist[5]),
            );
            let fwd = inc.exp().inverse_transform_point(&p);
            let bwd = inc.scaled(-1.0).exp().inverse_transform_point(&p);
            let dx = (fwd.x / fwd.z - bwd.x / bwd.z) / (2.0 * h);
            let dy = (fwd.y / fwd.z - bwd.y / bwd.z) / (2.0 * h);
            assert!(
                (dx - l[(0, axis)]).abs() < 1e-7,
                "axis {axis}: {dx} vs {}",
                l[(0, axis)]
            );
            assert!(
                (dy - l[(1, axis)]).abs() < 1e-7,
                "axis {axis}: {dy} vs {}",
                l[(1, axis)]
            );
        }
    }

    #[test]
    fn stacked_parts_are_eq8_and_eq10() {
        let (f, z) = rectangle();
        let l = Interaction::new(&f, &z);
        for (i, (p, &zi)) in f.points().iter().zip(z.as_slice()).enumerate() {
            let lv = l.translational();
            let lw = l.rotational();
            assert_eq!(lv[(2 * i, 0)], -1.0 / zi);
            assert_eq!(lv[(2 * i + 1, 2)], p.y / zi);
            assert_eq!(lw[(2 * i, 1)], -(1.0 + p.x * p.x));
            assert_eq!(lw[(2 * i + 1, 2)], -p.x);
        }
        assert!(l.matrix().rows(8, MAX_ROWS - 8).iter().all(|&v| v == 0.0));
    }

    #[test]
    fn solve_matches_svd_pseudo_inverse() {
        let (f, z) = rectangle();
        let l = Interaction::new(&f, &z);
        let mut e = ErrorVector::zeros();
        for (i, v) in [0.01, -0.02, 0.03, 0.015, -0.01, 0.02, 0.005, -0.03]
            .iter()
            .enumerate()
        {
            e[i] = *v;
        }
        let got = l.solve(&e, 1e6).unwrap();
        let dl = DMatrix::from_fn(8, 6, |r, c| l.matrix()[(r, c)]);
        let de = DVector::from_fn(8, |r, _| e[r]);
        let want = dl.clone().pseudo_inverse(1e-12).unwrap() * de;
        for k in 0..6 {
            assert!(
                (got.x[k] - want[k]).abs() < 1e-12,
                "{k}: {} vs {}",
                got.x[k],
                want[k]
            );
        }
        let sv = dl.singular_values();
        let cond = sv.max() / sv.min();
        assert!((l.condition().unwrap() - cond).abs() / cond < 1e-8);
        // The step's cheap bound brackets the exact value.
        assert!(got.condition >= cond * (1.0 - 1e-12));
        assert!(got.condition <= cond * (6.0 * 6f64.sqrt()).sqrt());
    }

    #[test]
    fn degenerate_matrices_are_refused() {
        // All four points identical: rank 2.
        let f = Features::from_slice(&[[0.1, 0.1]; 4]).unwrap();
        let z = Depths::constant("depths", 4, 1.0).unwrap();
        let l = Interaction::new(&f, &z);
        let err = l.solve(&ErrorVector::zeros(), 1e6).unwrap_err();
        assert!(matches!(
            err,
            ServoError::RankDeficient { .. } | ServoError::IllConditioned { .. }
        ));
        let (f, z) = rectangle();
        let err = Interaction::new(&f, &z)
            .solve(&ErrorVector::zeros(), 1.5)
            .unwrap_err();
        assert!(matches!(err, ServoError::IllConditioned { .. }));
    }
}
