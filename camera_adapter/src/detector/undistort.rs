//! Pixel → normalized image coordinates through OpenCV's iterative undistortion, shared by the
//! rectangle and the marker detector. The buffers are reserved once for up to `MAX_POINTS`
//! points, so a frame allocates nothing of its own.

use opencv::calib3d;
use opencv::core::{
    self, CV_64F, CV_64FC2, Mat, MatTraitConst, MatTraitConstManual, MatTraitManual, TermCriteria,
    Vec2d,
};
use servo::MAX_POINTS;
use servo::camera::{Distortion, Intrinsics};

use super::{DetectorError, V2};

/// The camera matrix, the 4 distortion coefficients and the point buffers as OpenCV wants them.
pub(super) struct Undistorter {
    camera_matrix: Mat,
    dist_coeffs: Mat,
    src: Mat,
    dst: Mat,
}

impl Undistorter {
    /// Checks that the intrinsics and distortion are finite (`kx`, `ky` > 0).
    pub(super) fn new(
        intrinsics: &Intrinsics,
        distortion: &Distortion,
    ) -> Result<Self, DetectorError> {
        let vals = [intrinsics.kx, intrinsics.ky, intrinsics.u0, intrinsics.v0];
        if vals.iter().any(|v| !v.is_finite()) || intrinsics.kx <= 0.0 || intrinsics.ky <= 0.0 {
            return Err(DetectorError::InvalidConfig(
                "intrinsics must be finite, kx, ky > 0",
            ));
        }
        let d = [distortion.k1, distortion.k2, distortion.p1, distortion.p2];
        if d.iter().any(|v| !v.is_finite()) {
            return Err(DetectorError::InvalidConfig("distortion must be finite"));
        }
        let mut camera_matrix = Mat::new_rows_cols_with_default(3, 3, CV_64F, 0.0.into())?;
        {
            let k = camera_matrix.data_typed_mut::<f64>()?;
            k[0] = intrinsics.kx;
            k[2] = intrinsics.u0;
            k[4] = intrinsics.ky;
            k[5] = intrinsics.v0;
            k[8] = 1.0;
        }
        let mut dist_coeffs = Mat::new_rows_cols_with_default(1, 4, CV_64F, 0.0.into())?;
        dist_coeffs.data_typed_mut::<f64>()?.copy_from_slice(&d);
        Ok(Self {
            camera_matrix,
            dist_coeffs,
            src: Mat::new_rows_cols_with_default(1, MAX_POINTS as i32, CV_64FC2, 0.0.into())?,
            dst: Mat::default(),
        })
    }

    /// `normalized[i]` = the undistorted normalized coordinates of `px[i]`, for the first
    /// `px.len()` (≤ `MAX_POINTS`) points. A non-finite point is given to OpenCV as (0, 0); its
    /// result means nothing and the caller blanks it.
    pub(super) fn undistort(
        &mut self,
        px: &[V2],
        normalized: &mut [V2],
    ) -> Result<(), DetectorError> {
        let n = px.len().min(normalized.len()).min(MAX_POINTS);
        {
            let src = self.src.data_typed_mut::<Vec2d>()?;
            for (s, c) in src.iter_mut().zip(&px[..n]) {
                let finite = c.x.is_finite() && c.y.is_finite();
                *s = if finite {
                    Vec2d::from([c.x, c.y])
                } else {
                    Vec2d::default()
                };
            }
        }
        let src = self.src.col_range(&core::Range::new(0, n as i32)?)?;
        // Iterate to convergence rather than OpenCV's default 5 fixed-point steps.
        calib3d::undistort_points_iter(
            &src,
            &mut self.dst,
            &self.camera_matrix,
            &self.dist_coeffs,
            &core::no_array(),
            &core::no_array(),
            TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 50, 1e-12)?,
        )?;
        let dst = self.dst.data_typed::<Vec2d>()?;
        for (o, d) in normalized[..n].iter_mut().zip(dst) {
            *o = V2::new(d[0], d[1]);
        }
        Ok(())
    }
}
