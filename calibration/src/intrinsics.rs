//! Camera intrinsics (eq 13) and lens distortion (eq 14) from views of a board: the board is
//! found in each image ([`crate::board`]) and OpenCV's `calibrateCamera` fits the pinhole and
//! the 4-coefficient Brown model (k1, k2, p1, p2; k3 held at 0, as the paper's model).
//!
//! Refused (bad input, [`CalibError`]): images of different sizes, a board found in none of
//! them, fewer than [`MIN_IMAGES`] usable views, and a degenerate set: every view's board
//! plane within [`MIN_VIEW_SPREAD_DEG`] of every other's (parallel views cannot separate the
//! focal length from the distance).

use nalgebra::{Matrix3, Vector3};
use opencv::calib3d;
use opencv::core::{self, Mat, MatTraitConst, Point2f, Point3f, Size, TermCriteria, Vector};
use servo::camera::{Distortion, Intrinsics};

use crate::board::BoardDetector;
use crate::{CalibError, NamedImage, Rejected, rejected_summary};

/// Fewest usable views for a calibration.
pub const MIN_IMAGES: usize = 5;
/// Least angle between the board planes of the two most different views.
pub const MIN_VIEW_SPREAD_DEG: f64 = 5.0;

/// The calibration, as `vs-calibrate intrinsics` prints it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct IntrinsicsResult {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    /// RMS reprojection error over every used corner (pixels).
    pub rms_px: f64,
    pub width: u32,
    pub height: u32,
    pub images_used: usize,
    pub images_rejected: Vec<Rejected>,
}

impl IntrinsicsResult {
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            kx: self.fx,
            ky: self.fy,
            u0: self.cx,
            v0: self.cy,
            width: self.width,
            height: self.height,
        }
    }

    pub fn distortion(&self) -> Distortion {
        Distortion {
            k1: self.k1,
            k2: self.k2,
            p1: self.p1,
            p2: self.p2,
        }
    }
}

/// OpenCV's camera matrix and 4-coefficient distortion vector for `intrinsics`/`distortion`.
pub fn camera_matrices(
    intrinsics: &Intrinsics,
    distortion: &Distortion,
) -> Result<(Mat, Mat), CalibError> {
    let k = Mat::from_slice_2d(&[
        [intrinsics.kx, 0.0, intrinsics.u0],
        [0.0, intrinsics.ky, intrinsics.v0],
        [0.0, 0.0, 1.0],
    ])?;
    let d = Mat::from_slice(&[distortion.k1, distortion.k2, distortion.p1, distortion.p2])?
        .try_clone()?;
    Ok((k, d))
}

/// Finds the board in every image and calibrates.
pub fn calibrate(
    detector: &BoardDetector,
    images: &[NamedImage],
) -> Result<IntrinsicsResult, CalibError> {
    let mut size: Option<Size> = None;
    let mut object = Vector::<Vector<Point3f>>::new();
    let mut points = Vector::<Vector<Point2f>>::new();
    let mut rejected = Vec::new();
    for img in images {
        let s = img.image.size()?;
        match size {
            None => size = Some(s),
            Some(first) if first != s => {
                return Err(CalibError::MixedSizes {
                    file: img.name.clone(),
                    width: s.width,
                    height: s.height,
                    expected_width: first.width,
                    expected_height: first.height,
                });
            }
            Some(_) => {}
        }
        match detector.find(&img.image)? {
            Some(found) => {
                let (o, p) = found.cv_points();
                object.push(o);
                points.push(p);
            }
            None => rejected.push(Rejected {
                file: img.name.clone(),
                reason: "board not found".to_owned(),
            }),
        }
    }
    let Some(size) = size else {
        return Err(CalibError::TooFewImages {
            used: 0,
            needed: MIN_IMAGES,
            rejected: "no images given".to_owned(),
        });
    };
    if object.is_empty() {
        return Err(CalibError::BoardNeverFound {
            images: images.len(),
        });
    }
    if object.len() < MIN_IMAGES {
        return Err(CalibError::TooFewImages {
            used: object.len(),
            needed: MIN_IMAGES,
            rejected: rejected_summary(&rejected),
        });
    }
    let mut k = Mat::default();
    let mut d = Mat::default();
    let mut rvecs = Vector::<Mat>::new();
    let mut tvecs = Vector::<Mat>::new();
    let criteria = TermCriteria::new(
        core::TermCriteria_Type::COUNT as i32 | core::TermCriteria_Type::EPS as i32,
        100,
        1e-12,
    )?;
    // k3 fixed at 0: the paper's (and Bouguet's default) 4-coefficient model.
    let rms = calib3d::calibrate_camera(
        &object,
        &points,
        size,
        &mut k,
        &mut d,
        &mut rvecs,
        &mut tvecs,
        calib3d::CALIB_FIX_K3,
        criteria,
    )?;
    let spread = view_spread_deg(&rvecs)?;
    if spread < MIN_VIEW_SPREAD_DEG {
        return Err(CalibError::Degenerate(format!(
            "the board planes of all {} views are within {spread:.2}° of each other (at least \
             {MIN_VIEW_SPREAD_DEG}° needed, 20–40° recommended): tilt the board between views",
            object.len()
        )));
    }
    let at = |m: &Mat, r: i32, c: i32| -> Result<f64, CalibError> { Ok(*m.at_2d::<f64>(r, c)?) };
    let dist = |i: i32| -> Result<f64, CalibError> { Ok(*d.at::<f64>(i)?) };
    let result = IntrinsicsResult {
        fx: at(&k, 0, 0)?,
        fy: at(&k, 1, 1)?,
        cx: at(&k, 0, 2)?,
        cy: at(&k, 1, 2)?,
        k1: dist(0)?,
        k2: dist(1)?,
        p1: dist(2)?,
        p2: dist(3)?,
        rms_px: rms,
        width: size.width as u32,
        height: size.height as u32,
        images_used: object.len(),
        images_rejected: rejected,
    };
    let values = [
        result.fx, result.fy, result.cx, result.cy, result.k1, result.k2, result.p1, result.p2,
    ];
    if values.iter().any(|v| !v.is_finite()) || result.fx <= 0.0 || result.fy <= 0.0 {
        return Err(CalibError::Degenerate(
            "calibrateCamera found no finite camera: the views do not constrain it".to_owned(),
        ));
    }
    Ok(result)
}

/// The largest angle between the board normals of any two views (degrees).
fn view_spread_deg(rvecs: &Vector<Mat>) -> Result<f64, CalibError> {
    let mut normals = Vec::with_capacity(rvecs.len());
    for rv in rvecs {
        let r = rotation_from_rvec(&rv)?;
        normals.push(r * Vector3::z());
    }
    let mut max: f64 = 0.0;
    for (i, a) in normals.iter().enumerate() {
        for b in &normals[i + 1..] {
            max = max.max(a.angle(b));
        }
    }
    Ok(max.to_degrees())
}

/// The rotation matrix of an OpenCV rotation vector (3×1 or 1×3, f64).
pub(crate) fn rotation_from_rvec(rv: &Mat) -> Result<Matrix3<f64>, CalibError> {
    let v = vec3(rv)?;
    Ok(*nalgebra::Rotation3::new(v).matrix())
}

/// The 3 values of a 3×1 or 1×3 f64 Mat.
pub(crate) fn vec3(m: &Mat) -> Result<Vector3<f64>, CalibError> {
    if m.total() != 3 {
        return Err(CalibError::OpenCvLayout("a 3-vector of another size"));
    }
    Ok(Vector3::new(
        *m.at::<f64>(0)?,
        *m.at::<f64>(1)?,
        *m.at::<f64>(2)?,
    ))
}
