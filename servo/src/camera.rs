//! Camera model: pinhole intrinsics (eq 1, eq 13) and the 4-coefficient Brown lens model (eq 14).
//!
//! Normalized coordinates (`x = X/Z`, `y = Y/Z`) are what the servo laws use; pixels are what a
//! sensor sees. Distortion is applied in normalized coordinates, as in Bouguet's toolbox and
//! OpenCV (`k1, k2, p1, p2`), which is the model the paper's `kc1..kc4` follow.

use nalgebra::{Point3, Vector2};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics (eq 1): `u = kx·x + u0`, `v = ky·y + v0`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub kx: f64,
    pub ky: f64,
    pub u0: f64,
    pub v0: f64,
    /// Image size in pixels (width, height).
    pub width: u32,
    pub height: u32,
}

impl Intrinsics {
    /// The paper's calibrated MER-200-14GX camera (eq 13), 1626 × 1238 pixels.
    pub const PAPER: Intrinsics = Intrinsics {
        kx: 1896.56,
        ky: 1905.84,
        u0: 803.91,
        v0: 610.19,
        width: 1626,
        height: 1238,
    };

    /// Pixel → normalized coordinates (eq 1, right-hand side).
    #[inline]
    pub fn normalize(&self, px: Vector2<f64>) -> Vector2<f64> {
        Vector2::new((px.x - self.u0) / self.kx, (px.y - self.v0) / self.ky)
    }

    /// Normalized → pixel coordinates (eq 1, left-hand side).
    #[inline]
    pub fn to_pixel(&self, xy: Vector2<f64>) -> Vector2<f64> {
        Vector2::new(self.kx * xy.x + self.u0, self.ky * xy.y + self.v0)
    }

    /// Whether a pixel lies inside the image (`margin_px` away from every border).
    #[inline]
    pub fn contains(&self, px: Vector2<f64>, margin_px: f64) -> bool {
        px.x >= margin_px
            && px.y >= margin_px
            && px.x <= f64::from(self.width) - 1.0 - margin_px
            && px.y <= f64::from(self.height) - 1.0 - margin_px
    }

    /// One pixel expressed in normalized units (the mean of `1/kx` and `1/ky`).
    #[inline]
    pub fn pixel_in_normalized(&self) -> f64 {
        0.5 * (1.0 / self.kx + 1.0 / self.ky)
    }
}

/// Brown distortion with two radial and two tangential coefficients (eq 14).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
}

impl Distortion {
    /// The paper's lens (eq 14).
    pub const PAPER: Distortion = Distortion {
        k1: -0.118454,
        k2: 0.249453,
        p1: -0.000444,
        p2: -0.002901,
    };

    /// Ideal → distorted normalized coordinates.
    #[inline]
    pub fn distort(&self, xy: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (xy.x, xy.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Distorted → ideal normalized coordinates by fixed-point iteration, the method OpenCV's
    /// `undistortPoints` uses; converges in a few iterations for this lens inside the image.
    pub fn undistort(&self, xy_d: Vector2<f64>) -> Vector2<f64> {
        let mut xy = xy_d;
        for _ in 0..20 {
            let (x, y) = (xy.x, xy.y);
            let r2 = x * x + y * y;
            let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
            let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            let next = Vector2::new((xy_d.x - dx) / radial, (xy_d.y - dy) / radial);
            if (next - xy).norm() < 1e-14 {
                return next;
            }
            xy = next;
        }
        xy
    }
}

/// Perspective projection of a point in the camera frame to normalized coordinates.
/// Returns `None` for a point on or behind the camera plane.
#[inline]
pub fn project(p: &Point3<f64>) -> Option<Vector2<f64>> {
    if p.z > 1e-9 {
        Some(Vector2::new(p.x / p.z, p.y / p.z))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Table I of the paper: (u, v) pixels and the (x, y) it lists, to 4 decimals.
    const TABLE_I: [([f64; 2], [f64; 2]); 4] = [
        ([151.1, 261.2], [-0.3442, -0.1831]),
        ([1435.7, 245.0], [0.3331, -0.1916]),
        ([1441.0, 1020.7], [0.3359, 0.2154]),
        ([167.4, 1055.2], [-0.3356, 0.2335]),
    ];

    #[test]
    fn pixel_to_normalized_reproduces_table_i() {
        for (uv, xy) in TABLE_I {
            let n = Intrinsics::PAPER.normalize(Vector2::new(uv[0], uv[1]));
            assert!((n.x - xy[0]).abs() < 0.5e-4, "x {} vs {}", n.x, xy[0]);
            assert!((n.y - xy[1]).abs() < 0.5e-4, "y {} vs {}", n.y, xy[1]);
            let back = Intrinsics::PAPER.to_pixel(n);
            assert!((back.x - uv[0]).abs() < 1e-9 && (back.y - uv[1]).abs() < 1e-9);
        }
    }

    #[test]
    fn undistort_inverts_distort_across_the_image() {
        let d = Distortion::PAPER;
        for i in 0..=10 {
            for j in 0..=10 {
                let xy = Vector2::new(-0.42 + 0.084 * f64::from(i), -0.32 + 0.064 * f64::from(j));
                let back = d.undistort(d.distort(xy));
                assert!((back - xy).norm() < 1e-10, "{xy:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn projection_rejects_points_behind_the_camera() {
        assert!(project(&Point3::new(0.1, 0.2, -1.0)).is_none());
        assert!(project(&Point3::new(0.1, 0.2, 0.0)).is_none());
        let p = project(&Point3::new(0.1, 0.2, 2.0)).unwrap();
        assert!((p.x - 0.05).abs() < 1e-15 && (p.y - 0.1).abs() < 1e-15);
    }
}
