//! The homography between the desired and the current view of a planar target, and its
//! decomposition into the camera's rotation and scaled translation.
//!
//! For points on a plane `n*ᵀ P* = d*` (desired camera frame) seen at `m* = P*/Z*` and, after
//! the rigid motion `P = R P* + t` (current camera frame, `R, t` the desired frame expressed in
//! the current one), at `m = P/Z`: `Z m = Z* H m*` with the Euclidean homography
//! `H = R + t n*ᵀ / d*` (Malis, Chaumette, Boudet, IEEE T-RA 15(2) 1999, eq 9–10; Ma, Soatto,
//! Košecká, Sastry, *An Invitation to 3-D Vision* 2004, § 5.3).
//!
//! - [`estimate`]: `H` up to a positive scale from 4+ point pairs by the normalized DLT
//!   (Hartley & Zisserman, *Multiple View Geometry* 2nd ed., alg. 4.2; § 4.1.2 for `h₃₃ = 1`),
//!   solved in least squares by nalgebra's Cholesky (checked against nalgebra's SVD of the full
//!   DLT in the tests), signed so that every `Z/Z* > 0`.
//! - [`decompose_with_normal`] (the control path): with the desired plane's normal `n*` known
//!   from teaching, `R`, `t/d*` and the Euclidean scale in closed form — no eigen- or singular
//!   value decomposition (see its documentation).
//! - [`Homography::euclidean`], [`solutions`], [`decompose`] (the general decomposition, for
//!   an unknown normal; tests and checks): the four solutions `(R, t/d*, n)` of Ma et al.
//!   § 5.3.3 (Faugeras & Lustman 1988) from nalgebra's symmetric eigen-decomposition of `HᵀH`;
//!   the one with every desired point in front of the plane and the normal nearest `n*` is
//!   chosen.
//!
//! Everything is on the stack: no heap allocation (servo/tests/no_alloc.rs).

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::error::ServoError;
use crate::features::Features;

/// An estimated homography `H ∝ R + t n*ᵀ/d*` (up to a positive scale), with how well the
/// points fixed it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Homography {
    /// Signed so that `(H m*)_z > 0` for every desired point `m*`; scale arbitrary (> 0).
    pub h: Matrix3<f64>,
    /// The condition number (bound) of the DLT's normal equations' matrix `A`: large when the
    /// points leave the homography nearly free in some direction (near-degenerate geometry).
    pub condition: f64,
}

impl Homography {
    /// The current image `m = H m* / (H m*)_z` of the point seen at `m*` in the desired view
    /// (free of `H`'s scale).
    #[inline]
    pub fn transfer(&self, m_star: &Vector3<f64>) -> Vector3<f64> {
        let p = self.h * m_star;
        p / p.z
    }

    /// The Euclidean homography without knowing the plane: `H` scaled so that its middle
    /// singular value is 1 (`σ₂(R + t nᵀ/d) = 1`, Ma et al. lemma 5.18), from nalgebra's
    /// eigenvalues of `HᵀH`. The control path uses [`decompose_with_normal`]'s scale instead.
    pub fn euclidean(&self) -> Result<Euclidean, ServoError> {
        let mut e = (self.h.transpose() * self.h).symmetric_eigenvalues();
        e.as_mut_slice().sort_unstable_by(|a, b| b.total_cmp(a));
        if !(e[1] > 0.0 && e[1].is_finite()) {
            return Err(ServoError::RankDeficient {
                which: "homography (scale)",
            });
        }
        Ok(Euclidean {
            h: self.h / e[1].sqrt(),
        })
    }
}

/// The Euclidean homography `H = R + t n*ᵀ/d*` (the estimate at its metric scale).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Euclidean {
    pub h: Matrix3<f64>,
}

impl Euclidean {
    /// `Z/Z*` of the point seen at `m*` in the desired view: `(H m*)_z` (Malis et al. eq 11).
    #[inline]
    pub fn depth_ratio(&self, m_star: &Vector3<f64>) -> f64 {
        (self.h * m_star).z
    }
}

/// Hartley's normalization of a point set: centroid to the origin, mean distance √2.
/// Returns `(scale, cx, cy)`: `p' = scale · (p − c)`.
fn normalization(f: &Features) -> (f64, f64, f64) {
    let n = f.len() as f64;
    let (sx, sy) = f
        .points()
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p.x, b + p.y));
    let (cx, cy) = (sx / n, sy / n);
    let mean = f
        .points()
        .iter()
        .map(|p| ((p.x - cx).powi(2) + (p.y - cy).powi(2)).sqrt())
        .sum::<f64>()
        / n;
    (std::f64::consts::SQRT_2 / mean, cx, cy)
}

fn denormalizer(s: f64, cx: f64, cy: f64) -> Matrix3<f64> {
    // T = [s 0 −s cx; 0 s −s cy; 0 0 1]
    Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0)
}

/// `H` with `m ∝ H m*` from `desired` (`m*`) and `current` (`m`) point pairs, normalized
/// coordinates, paired by index. Refuses fewer than 4 pairs, different sizes, and a geometry
/// whose DLT is conditioned worse than `max_condition`.
///
/// The DLT's two rows per pair (Hartley & Zisserman eq 4.3) with `h₃₃ = 1` in Hartley's
/// normalized coordinates (where `h₃₃` is the image of the desired centroid's ray: never 0
/// for a plane in front of both cameras) are solved in least squares by nalgebra's Cholesky
/// on the normal equations, with the interaction matrices' exact accept/refuse conditioning
/// test. (An SVD of the 2n × 9 system gives the same `H` for 4 points and nearly the same for
/// more; nalgebra's costs 10× the whole control step.)
pub fn estimate(
    desired: &Features,
    current: &Features,
    max_condition: f64,
) -> Result<Homography, ServoError> {
    const WHICH: &str = "homography (DLT)";
    if current.len() != desired.len() {
        return Err(ServoError::SizeMismatch {
            what: "current",
            got: current.len(),
            expected: desired.len(),
        });
    }
    desired.check_geometry()?;
    current.check_geometry()?;
    let (sd, dx, dy) = normalization(desired);
    let (sc, cx, cy) = normalization(current);
    let mut g = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for (d, c) in desired.points().iter().zip(current.points()) {
        let (px, py) = (sd * (d.x - dx), sd * (d.y - dy));
        let (qx, qy) = (sc * (c.x - cx), sc * (c.y - cy));
        // m × (H m*) = 0, h row-major with h₃₃ = 1 moved to the right-hand side.
        let r1 = SVector::<f64, 8>::from_column_slice(&[
            0.0,
            0.0,
            0.0,
            -px,
            -py,
            -1.0,
            qy * px,
            qy * py,
        ]);
        let r2 =
            SVector::<f64, 8>::from_column_slice(&[px, py, 1.0, 0.0, 0.0, 0.0, -qx * px, -qx * py]);
        g.ger(1.0, &r1, &r1, 1.0);
        g.ger(1.0, &r2, &r2, 1.0);
        b.axpy(-qy, &r1, 1.0);
        b.axpy(qx, &r2, 1.0);
    }
    let sol = crate::interaction::solve_gram8(&g, &b, max_condition, WHICH)?;
    let x = sol.x;
    let hn = Matrix3::new(x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], 1.0);
    // Undo the normalization: H = T_c⁻¹ Hn T_d.
    let t_c_inv = Matrix3::new(1.0 / sc, 0.0, cx, 0.0, 1.0 / sc, cy, 0.0, 0.0, 1.0);
    let mut h = t_c_inv * hn * denormalizer(sd, dx, dy);
    // Sign: every point in front of both cameras, Z/Z* ∝ (H m*)_z > 0.
    let positive = desired
        .points()
        .iter()
        .filter(|d| (h * Vector3::new(d.x, d.y, 1.0)).z > 0.0)
        .count();
    if 2 * positive < desired.len() {
        h = -h;
    }
    if desired
        .points()
        .iter()
        .any(|d| (h * Vector3::new(d.x, d.y, 1.0)).z <= 0.0)
    {
        return Err(ServoError::RankDeficient { which: WHICH });
    }
    Ok(Homography {
        h,
        condition: sol.condition,
    })
}

/// One solution of the decomposition: `H = R + t nᵀ` with `t` scaled by `1/d*`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    /// The desired camera frame's orientation in the current one (`P = R P* + t`).
    pub rotation: Matrix3<f64>,
    /// `t / d*`.
    pub translation_over_d: Vector3<f64>,
    /// The plane's normal in the desired frame.
    pub normal: Vector3<f64>,
}

/// The decomposition for a target of known plane normal `n*` (desired frame, unit), in closed
/// form: the control path's.
///
/// For any `a ⊥ n*`, `H a = s (R + t n*ᵀ/d*) a = s R a`: the translation term vanishes on the
/// plane's directions (Malis, Chaumette, Boudet 1999, eq 10 with `n*` from teaching; Faugeras &
/// Lustman 1988, eq 2). With `(a, b)` an orthonormal basis of that plane and `a × b = n*`:
/// - the scale `s = ‖H [a b]‖_F / √2` (`|Ha| = |Hb| = s`; the estimate's sign makes `s > 0` the
///   one with positive depths), free of the basis chosen;
/// - `R a`, `R b` from `H a`, `H b` made orthonormal by the polar factor of `[Ha/|Ha|, Hb/|Hb|]`
///   (the bisector construction; exact for a Euclidean `H`, the nearest orthonormal pair for a
///   measured one), `R n* = R a × R b`, so `R = [Ra Rb Rn*] [a b n*]ᵀ`, a rotation by
///   construction;
/// - `t/d* = (H/s − R) n*`, and `H/s` the Euclidean homography (for `Z/Z*`).
///
/// No eigen- or singular value decomposition, and no special case: exact at a pure rotation
/// (`t = 0`, where the general decomposition's normal is unobservable) and at any angle,
/// 180° included. It equals the general [`decompose`] when `n*` is the target's normal (the
/// tests); a taught normal off the true one biases `R` by `(t/d*)(n − n*)ᵀ`, which vanishes
/// with `t` at the goal.
pub fn decompose_with_normal(
    h: &Homography,
    n_star: &Vector3<f64>,
) -> Result<(Euclidean, Motion), ServoError> {
    const WHICH: &str = "homography decomposition (known normal)";
    let n = n_star
        .try_normalize(1e-12)
        .ok_or(ServoError::RankDeficient { which: WHICH })?;
    // Any unit a ⊥ n (from the axis least aligned with n), then b = n × a: a × b = n.
    let axis = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let a = axis.cross(&n).normalize();
    let b = n.cross(&a);
    let (ha, hb) = (h.h * a, h.h * b);
    let s = (0.5 * (ha.norm_squared() + hb.norm_squared())).sqrt();
    // Below these norms H is singular on the plane's directions (no homography of a plane).
    let (Some(u), Some(w)) = (ha.try_normalize(1e-12 * s), hb.try_normalize(1e-12 * s)) else {
        return Err(ServoError::RankDeficient { which: WHICH });
    };
    // The polar factor of [u w]: the orthonormal pair symmetric about their bisector.
    let (Some(sum), Some(diff)) = ((u + w).try_normalize(1e-12), (u - w).try_normalize(1e-12))
    else {
        return Err(ServoError::RankDeficient { which: WHICH });
    };
    let (ra, rb) = (
        (sum + diff) * std::f64::consts::FRAC_1_SQRT_2,
        (sum - diff) * std::f64::consts::FRAC_1_SQRT_2,
    );
    let rn = ra.cross(&rb);
    let rotation =
        Matrix3::from_columns(&[ra, rb, rn]) * Matrix3::from_columns(&[a, b, n]).transpose();
    let euclidean = Euclidean { h: h.h / s };
    let motion = Motion {
        rotation,
        translation_over_d: euclidean.h * n - rn,
        normal: n,
    };
    if !(s.is_finite() && motion.rotation.iter().all(|v| v.is_finite())) {
        return Err(ServoError::RankDeficient { which: WHICH });
    }
    Ok((euclidean, motion))
}

/// Below this gap between the largest and smallest singular value of `H` the motion is a pure
/// rotation to working precision: `H = R`, `t = 0`, and the normal is unobservable.
const PURE_ROTATION_GAP: f64 = 1e-9;

/// The closest rotation to `m` (polar factor `U Vᵀ` of its SVD, det +1).
fn nearest_rotation(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut r = u * v_t;
    if r.determinant() < 0.0 {
        let mut u = u;
        // Flip the column of the smallest singular value.
        let k = svd.singular_values.imin();
        u.column_mut(k).neg_mut();
        r = u * v_t;
    }
    Some(r)
}

/// The four solutions `(R, t/d*, n)` of `H = R + (t/d*) nᵀ` (Ma et al. 2004, § 5.3.3, after
/// Faugeras & Lustman 1988), from the SVD `HᵀH = V Σ² Vᵀ`; `None` for a pure rotation (`H`'s
/// singular values equal: `t = 0`, the normal unobservable).
pub fn solutions(h: &Euclidean) -> Result<Option<[Motion; 4]>, ServoError> {
    let hm = h.h;
    let eig = (hm.transpose() * hm).symmetric_eigen();
    let (e, vectors) = (eig.eigenvalues, eig.eigenvectors);
    let mut idx = [0usize, 1, 2];
    idx.sort_unstable_by(|&a, &b| e[b].total_cmp(&e[a]));
    let (s1, s3) = (e[idx[0]].max(0.0).sqrt(), e[idx[2]].max(0.0).sqrt());
    if s1 - s3 < PURE_ROTATION_GAP {
        return Ok(None);
    }
    let v1: Vector3<f64> = vectors.column(idx[0]).into_owned();
    let v2: Vector3<f64> = vectors.column(idx[1]).into_owned();
    let mut v3: Vector3<f64> = vectors.column(idx[2]).into_owned();
    if v1.cross(&v2).dot(&v3) < 0.0 {
        v3 = -v3;
    }
    // σ₂ = 1 after estimate()'s scaling; clamp the rounding.
    let a = (1.0 - s3 * s3).max(0.0).sqrt();
    let b = (s1 * s1 - 1.0).max(0.0).sqrt();
    let c = (s1 * s1 - s3 * s3).sqrt();
    let one = |sign: f64| -> Result<Motion, ServoError> {
        const WHICH: &str = "homography decomposition";
        // u = (√(1−σ₃²) v₁ ± √(σ₁²−1) v₃)/√(σ₁²−σ₃²); U = [v₂, u, v₂×u], W = [Hv₂, Hu, Hv₂×Hu].
        let u = (v1 * a + v3 * (sign * b)) / c;
        let (hv2, hu) = (hm * v2, hm * u);
        let big_u = Matrix3::from_columns(&[v2, u, v2.cross(&u)]);
        // |Hv₂| = |Hu| = 1 and Hv₂ ⊥ Hu for a Euclidean H; a measured one is so up to its
        // noise: Gram–Schmidt makes W, and R = W Uᵀ, exactly orthonormal.
        let w1 = hv2
            .try_normalize(1e-12)
            .ok_or(ServoError::RankDeficient { which: WHICH })?;
        let w2 = (hu - w1 * w1.dot(&hu))
            .try_normalize(1e-12)
            .ok_or(ServoError::RankDeficient { which: WHICH })?;
        let big_w = Matrix3::from_columns(&[w1, w2, w1.cross(&w2)]);
        let rotation = big_w * big_u.transpose();
        let normal = v2.cross(&u);
        Ok(Motion {
            rotation,
            translation_over_d: (hm - rotation) * normal,
            normal,
        })
    };
    let (m1, m2) = (one(1.0)?, one(-1.0)?);
    let neg = |m: Motion| Motion {
        translation_over_d: -m.translation_over_d,
        normal: -m.normal,
        ..m
    };
    Ok(Some([m1, neg(m1), m2, neg(m2)]))
}

/// The decomposition's solution for a target of known plane normal `n_star` (desired frame):
/// of the four [`solutions`], the physically possible ones have every desired point `m*` in
/// front of the plane (`nᵀ m* > 0`); of those, the one whose normal is nearest `n_star` (if
/// none is, the nearest of all). A pure rotation gives `H`'s nearest rotation, no translation
/// and `n_star`.
pub fn decompose(
    h: &Euclidean,
    desired: &Features,
    n_star: &Vector3<f64>,
) -> Result<Motion, ServoError> {
    const WHICH: &str = "homography decomposition";
    let Some(all) = solutions(h)? else {
        let rotation = nearest_rotation(&h.h).ok_or(ServoError::RankDeficient { which: WHICH })?;
        return Ok(Motion {
            rotation,
            translation_over_d: Vector3::zeros(),
            normal: *n_star,
        });
    };
    // Ranked by (in front of every desired point, nearest normal). Near the goal the
    // translation is noise and so is the normal, which may then lie across the rays; the
    // nearest normal still picks a rotation close to H's, and the in-front test is only a
    // preference.
    let mut best: Option<((bool, f64), Motion)> = None;
    for m in all {
        let in_front = desired
            .points()
            .iter()
            .all(|d| m.normal.dot(&Vector3::new(d.x, d.y, 1.0)) > 0.0);
        let key = (in_front, m.normal.dot(n_star));
        let better = best.is_none_or(|(k, _)| (key.0 && !k.0) || (key.0 == k.0 && key.1 > k.1));
        if better && m.rotation.iter().all(|v| v.is_finite()) {
            best = Some((key, m));
        }
    }
    best.map(|(_, m)| m)
        .ok_or(ServoError::RankDeficient { which: WHICH })
}

#[cfg(test)]
mod tests {
    use nalgebra::{Isometry3, Point3, Rotation3, UnitQuaternion};

    use super::*;

    fn angle(r: &Matrix3<f64>) -> f64 {
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r)).angle()
    }

    /// A tilted planar target (not fronto-parallel, so the decomposition is not symmetric).
    fn target() -> [Point3<f64>; 5] {
        [
            Point3::new(-0.1, -0.07, 0.58),
            Point3::new(0.1, -0.07, 0.60),
            Point3::new(0.1, 0.07, 0.62),
            Point3::new(-0.1, 0.07, 0.60),
            Point3::new(0.03, 0.01, 0.603),
        ]
    }

    fn plane() -> (Vector3<f64>, f64) {
        // Through the first three points.
        let p = target();
        let n = (p[1] - p[0]).cross(&(p[2] - p[0])).normalize();
        let n = if n.z < 0.0 { -n } else { n };
        (n, n.dot(&p[0].coords))
    }

    fn view(pose: &Isometry3<f64>, k: usize) -> Features {
        let pts = target();
        Features::from_iter_checked(
            "view",
            pts[..k].iter().map(|p| {
                let c = pose.inverse_transform_point(p);
                nalgebra::Vector2::new(c.x / c.z, c.y / c.z)
            }),
        )
        .unwrap()
    }

    /// The fourth and fifth points lie on the plane of the first three only approximately:
    /// project them onto it.
    fn on_plane(pose: &Isometry3<f64>) -> Features {
        let (n, d) = plane();
        let pts = target().map(|p| {
            let off = n.dot(&p.coords) - d;
            Point3::from(p.coords - n * off)
        });
        Features::from_iter_checked(
            "view",
            pts.iter().map(|p| {
                let c = pose.inverse_transform_point(p);
                nalgebra::Vector2::new(c.x / c.z, c.y / c.z)
            }),
        )
        .unwrap()
    }

    fn check(pose: Isometry3<f64>) {
        let desired = on_plane(&Isometry3::identity());
        let current = on_plane(&pose);
        let h = estimate(&desired, &current, 1e8).unwrap();
        let (n, d) = plane();
        let general = h.euclidean().unwrap();
        let m = decompose(&general, &desired, &n).unwrap();
        let (fast, mf) = decompose_with_normal(&h, &n).unwrap();
        // (R, t) of P = R P* + t is the inverse of the camera pose.
        let inv = pose.inverse();
        let r_true = inv.rotation.to_rotation_matrix();
        let t_true = inv.translation.vector / d;
        for (which, m) in [("general", m), ("known normal", mf)] {
            let err = angle(&(m.rotation.transpose() * r_true.matrix()));
            assert!(err < 1e-8, "{which}: rotation error {err} rad");
            assert!(
                (m.translation_over_d - t_true).norm() < 1e-8,
                "{which}: {:?} vs {t_true:?}",
                m.translation_over_d
            );
            if t_true.norm() > 1e-6 {
                assert!(
                    (m.normal - n).norm() < 1e-7,
                    "{which}: {:?} vs {n:?}",
                    m.normal
                );
            }
        }
        // Z/Z* and the transfer of a desired point.
        let p0 = target()[0];
        let c0 = pose.inverse_transform_point(&p0);
        let ms = Vector3::new(p0.x / p0.z, p0.y / p0.z, 1.0);
        let (nn, dd) = plane();
        let off = nn.dot(&p0.coords) - dd;
        assert!(off.abs() < 1e-12);
        for e in [general, fast] {
            assert!((e.depth_ratio(&ms) - c0.z / p0.z).abs() < 1e-9);
        }
        let m0 = h.transfer(&ms);
        assert!((m0.x - c0.x / c0.z).abs() < 1e-9 && (m0.y - c0.y / c0.z).abs() < 1e-9);
    }

    #[test]
    fn a_general_motion_is_recovered_exactly() {
        check(Isometry3::new(
            Vector3::new(0.05, -0.03, -0.12),
            Vector3::new(0.2, -0.3, 0.5),
        ));
        check(Isometry3::new(
            Vector3::new(-0.08, 0.02, 0.1),
            Vector3::new(-0.4, 0.1, -1.2),
        ));
    }

    #[test]
    fn half_a_turn_about_the_optical_axis_is_recovered() {
        for angle in [std::f64::consts::PI, 178f64.to_radians()] {
            let r = UnitQuaternion::from_scaled_axis(Vector3::z() * angle);
            check(Isometry3::from_parts(nalgebra::Translation3::identity(), r));
            check(Isometry3::from_parts(
                nalgebra::Translation3::new(0.01, -0.02, 0.03),
                r,
            ));
        }
    }

    #[test]
    fn no_motion_and_pure_rotation_need_no_normal() {
        check(Isometry3::identity());
        let desired = on_plane(&Isometry3::identity());
        let h = estimate(&desired, &desired, 1e8).unwrap();
        assert!((h.euclidean().unwrap().h - Matrix3::identity()).norm() < 1e-9);
    }

    #[test]
    fn the_known_normal_chooses_between_the_two_physical_solutions() {
        let pose = Isometry3::new(Vector3::new(0.1, 0.0, -0.05), Vector3::new(0.0, 0.4, 0.0));
        let desired = on_plane(&Isometry3::identity());
        let h = estimate(&desired, &on_plane(&pose), 1e8)
            .unwrap()
            .euclidean()
            .unwrap();
        let all = solutions(&h).unwrap().unwrap();
        let physical: Vec<Motion> = all
            .into_iter()
            .filter(|m| {
                desired
                    .points()
                    .iter()
                    .all(|d| m.normal.dot(&Vector3::new(d.x, d.y, 1.0)) > 0.0)
            })
            .collect();
        assert_eq!(physical.len(), 2);
        // Each physical solution is chosen by its own normal, and they differ in rotation: the
        // choice is the normal's, not chance's.
        for m in &physical {
            assert_eq!(decompose(&h, &desired, &m.normal).unwrap(), *m);
        }
        let diff = angle(&(physical[0].rotation.transpose() * physical[1].rotation));
        assert!(diff > 0.05, "{diff}");
    }

    /// A random plane (normal within ~50° of the optical axis, 0.3–1.2 m away) and a random
    /// rigid motion `(R, t)` of the camera that keeps 5 of its points in front of both views:
    /// `(desired, current, n*, d*, R, t)`.
    fn random_scene(
        rng: &mut rand::rngs::StdRng,
        max_angle: f64,
        max_t: f64,
    ) -> (
        Features,
        Features,
        Vector3<f64>,
        f64,
        Matrix3<f64>,
        Vector3<f64>,
    ) {
        use rand::Rng;
        loop {
            let n = Vector3::new(
                rng.random_range(-0.8..0.8),
                rng.random_range(-0.8..0.8),
                1.0,
            )
            .normalize();
            let d = rng.random_range(0.3..1.2);
            let axis = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let Some(axis) = axis.try_normalize(0.1) else {
                continue;
            };
            let r = *Rotation3::from_scaled_axis(axis * rng.random_range(0.0..max_angle)).matrix();
            // max_t may be 0 (a pure rotation).
            let t = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ) * max_t;
            // Rays of the desired view onto the plane: P* = m* d / (nᵀ m*).
            let rays: Vec<Vector3<f64>> = (0..5)
                .map(|_| {
                    Vector3::new(
                        rng.random_range(-0.3..0.3),
                        rng.random_range(-0.3..0.3),
                        1.0,
                    )
                })
                .collect();
            let pts: Vec<Vector3<f64>> = rays.iter().map(|m| m * (d / n.dot(m))).collect();
            let now: Vec<Vector3<f64>> = pts.iter().map(|p| r * p + t).collect();
            if now.iter().any(|p| p.z < 0.1) {
                continue;
            }
            let proj = |v: &[Vector3<f64>]| {
                Features::from_iter_checked("v", v.iter().map(|p| p.xy() / p.z))
            };
            let (Ok(desired), Ok(current)) = (proj(&pts), proj(&now)) else {
                continue;
            };
            return (desired, current, n, d, r, t);
        }
    }

    /// The closed form with the known normal equals the general (Faugeras–Lustman)
    /// decomposition, and the truth, on random noise-free scenes.
    #[test]
    fn the_known_normal_closed_form_equals_the_general_decomposition() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(15);
        let mut compared = 0;
        while compared < 500 {
            let (desired, current, n, d, r, t) = random_scene(&mut rng, 3.0, 0.3);
            // The general one needs a translation to observe the normal by.
            if t.norm() < 0.05 {
                continue;
            }
            let Ok(h) = estimate(&desired, &current, 1e8) else {
                continue;
            };
            let general = h.euclidean().unwrap();
            let g = decompose(&general, &desired, &n).unwrap();
            let (fast, f) = decompose_with_normal(&h, &n).unwrap();
            let tol = 1e-9;
            assert!(
                (fast.h - general.h).norm() < tol,
                "{:?} vs {:?}",
                fast.h,
                general.h
            );
            assert!((f.rotation - g.rotation).norm() < tol, "{f:?} vs {g:?}");
            assert!(
                (f.translation_over_d - g.translation_over_d).norm() < tol,
                "{f:?} vs {g:?}"
            );
            assert!((f.rotation - r).norm() < tol && (f.translation_over_d - t / d).norm() < tol);
            compared += 1;
        }
    }

    /// The closed form has no special case: a pure rotation, one with a translation of 1e-7
    /// d*, and half a turn about the optical axis (exactly and nearly) are recovered exactly.
    #[test]
    fn the_closed_form_is_exact_near_pure_rotation_and_at_half_a_turn() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(180);
        for max_t in [0.0, 1e-7, 1e-4] {
            for _ in 0..200 {
                let (desired, current, n, d, r, t) = random_scene(&mut rng, 3.1, max_t);
                let (_, f) =
                    decompose_with_normal(&estimate(&desired, &current, 1e8).unwrap(), &n).unwrap();
                assert!((f.rotation - r).norm() < 1e-9, "{max_t}: {f:?} vs {r:?}");
                assert!(
                    (f.translation_over_d - t / d).norm() < 1e-9,
                    "{max_t}: {f:?}"
                );
            }
        }
        let (n, d) = plane();
        let desired = on_plane(&Isometry3::identity());
        for deg in [180.0, -180.0, 179.999, 179.0] {
            for t in [Vector3::zeros(), Vector3::new(0.02, -0.01, 0.05)] {
                let pose = Isometry3::new(t, Vector3::z() * f64::to_radians(deg));
                let h = estimate(&desired, &on_plane(&pose), 1e8).unwrap();
                let (_, f) = decompose_with_normal(&h, &n).unwrap();
                let inv = pose.inverse();
                let err =
                    angle(&(f.rotation.transpose() * inv.rotation.to_rotation_matrix().matrix()));
                assert!(err < 1e-9, "{deg}°: {err}");
                assert!((f.translation_over_d - inv.translation.vector / d).norm() < 1e-9);
                assert!((f.rotation.determinant() - 1.0).abs() < 1e-12);
            }
        }
    }

    /// The Cholesky DLT against nalgebra's SVD of the homogeneous 2n × 9 system (the textbook
    /// solver), with noise, for 4 and 8 points: the same homography.
    #[test]
    fn the_dlt_matches_the_svd_solution() {
        use nalgebra::DMatrix;
        let pose = Isometry3::new(
            Vector3::new(0.04, -0.02, -0.08),
            Vector3::new(0.1, -0.2, 2.0),
        );
        for n in [4usize, 8] {
            let pts: Vec<[f64; 2]> = (0..n)
                .map(|i| {
                    let a = i as f64 / n as f64 * std::f64::consts::TAU + 0.3;
                    [0.2 * a.cos(), 0.13 * a.sin()]
                })
                .collect();
            let d = Features::from_slice(&pts).unwrap();
            let c = Features::from_iter_checked(
                "c",
                d.points().iter().enumerate().map(|(i, p)| {
                    let w = pose.inverse_transform_point(&Point3::new(p.x * 0.6, p.y * 0.6, 0.6));
                    let noise = 1e-4 * ((i * 7 % 5) as f64 - 2.0);
                    nalgebra::Vector2::new(w.x / w.z + noise, w.y / w.z - noise)
                }),
            )
            .unwrap();
            let got = estimate(&d, &c, 1e8).unwrap().h;
            let mut a = DMatrix::zeros(2 * n, 9);
            for (i, (p, q)) in d.points().iter().zip(c.points()).enumerate() {
                let r1 = [0.0, 0.0, 0.0, -p.x, -p.y, -1.0, q.y * p.x, q.y * p.y, q.y];
                let r2 = [p.x, p.y, 1.0, 0.0, 0.0, 0.0, -q.x * p.x, -q.x * p.y, -q.x];
                for k in 0..9 {
                    a[(2 * i, k)] = r1[k];
                    a[(2 * i + 1, k)] = r2[k];
                }
            }
            // Square it up for the SVD to return all 9 right singular vectors.
            let ata = a.transpose() * &a;
            let svd = ata.svd(false, true);
            let k = svd.singular_values.imin();
            let v = svd.v_t.unwrap().row(k).transpose();
            let want = Matrix3::from_row_slice(v.as_slice());
            // Compare up to scale and sign.
            let want = want / want.norm() * got.norm();
            let diff = (got - want).norm().min((got + want).norm());
            // 4 points: exact fit, the same H; 8 noisy points: different objectives, close H.
            let tol = if n == 4 { 1e-9 } else { 1e-3 };
            assert!(diff < tol, "{n} points: {diff}");
        }
    }

    #[test]
    fn bad_sets_are_refused() {
        let d = view(&Isometry3::identity(), 4);
        let three = Features::from_slice(&[[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]]).unwrap();
        assert!(estimate(&d, &three, 1e8).is_err());
        let collinear =
            Features::from_slice(&[[0.0, 0.0], [0.1, 0.1], [0.2, 0.2], [0.0, 0.3]]).unwrap();
        assert!(estimate(&d, &collinear, 1e8).is_err());
    }
}
