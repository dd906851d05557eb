//! The hand-eye matrix M_ex (eq 15, the camera frame in the end-effector frame) from samples of
//! (flange pose in the base frame, image of a board): the board's pose in each image by
//! OpenCV's `solvePnP`, then OpenCV's `calibrateHandEye` with each of its five methods (Tsai,
//! Park, Horaud, Andreff, Daniilidis).
//!
//! Each method's M_ex is judged by how still it makes the board: with the right M_ex the board
//! pose in the base frame, `base_from_flange_i · M_ex · camera_from_board_i`, is the same for
//! every sample. `residual_mm`/`residual_deg` are the RMS scatter of those poses about their
//! mean. **Rule**: the method with the smallest `residual_mm` is reported (a rotation error
//! of M_ex moves the board by its lever arm, so this residual sees both parts); the spread is
//! the largest distance of any method's M_ex from the chosen one.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use opencv::calib3d;
use opencv::core::{Mat, Vector};
use servo::camera::{Distortion, Intrinsics};

use crate::board::Found;
use crate::intrinsics::{camera_matrices, vec3};
use crate::{CalibError, Rejected};

/// Fewest usable samples (`calibrateHandEye` needs 3; the residual needs a few more).
pub const MIN_SAMPLES: usize = 4;
/// Least angle between the rotation axes of two flange motions.
pub const MIN_AXIS_SPREAD_DEG: f64 = 10.0;
/// Smallest flange rotation between two samples whose axis counts.
pub const MIN_MOTION_DEG: f64 = 2.0;

/// A pose as samples.json gives it: translation (mm) and rotation vector (axis · angle, deg).
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct PoseMmDeg {
    pub translation_mm: [f64; 3],
    pub rotation_vector_deg: [f64; 3],
}

impl PoseMmDeg {
    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::new(
            Vector3::from(self.translation_mm) * 1e-3,
            Vector3::from(self.rotation_vector_deg).map(f64::to_radians),
        )
    }

    pub fn from_isometry(p: &Isometry3<f64>) -> Self {
        let t = p.translation.vector * 1e3;
        let r = p.rotation.scaled_axis().map(f64::to_degrees);
        Self {
            translation_mm: [t.x, t.y, t.z],
            rotation_vector_deg: [r.x, r.y, r.z],
        }
    }
}

/// One entry of samples.json: the flange pose in the robot base frame and the image taken there
/// (a path relative to samples.json's directory, or absolute).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Sample {
    pub flange_pose: PoseMmDeg,
    pub image: String,
}

/// Parses samples.json; errors name the file.
pub fn parse_samples(file: &str, text: &str) -> Result<Vec<Sample>, CalibError> {
    let samples: Vec<Sample> = serde_json::from_str(text).map_err(|e| CalibError::File {
        file: file.to_owned(),
        reason: format!(
            "not a samples list ([{{\"flange_pose\": {{\"translation_mm\": [x, y, z], \
             \"rotation_vector_deg\": [rx, ry, rz]}}, \"image\": \"path\"}}, ...]): {e}"
        ),
    })?;
    for (i, s) in samples.iter().enumerate() {
        let p = &s.flange_pose;
        if p.translation_mm
            .iter()
            .chain(&p.rotation_vector_deg)
            .any(|v| !v.is_finite())
        {
            return Err(CalibError::File {
                file: file.to_owned(),
                reason: format!("sample {i}: flange_pose has a non-finite value"),
            });
        }
    }
    Ok(samples)
}

/// The views of `samples` (image files relative to `base`, each of the camera's size in
/// `camera_file`): the board's pose in each image with its flange pose; an image without the
/// board is rejected, one of another size is an error.
pub fn views_from_files(
    detector: &crate::board::BoardDetector,
    samples: &[Sample],
    base: &std::path::Path,
    camera_file: &std::path::Path,
    intrinsics: &Intrinsics,
    distortion: &Distortion,
) -> Result<(Vec<View>, Vec<Rejected>), CalibError> {
    use opencv::prelude::MatTraitConst;
    let mut views = Vec::new();
    let mut rejected = Vec::new();
    for s in samples {
        let img = crate::NamedImage::read_gray(&base.join(&s.image))?;
        let size = img.image.size()?;
        if (size.width as u32, size.height as u32) != (intrinsics.width, intrinsics.height) {
            return Err(CalibError::File {
                file: img.name,
                reason: format!(
                    "image is {}x{}, {} says the camera is {}x{}",
                    size.width,
                    size.height,
                    camera_file.display(),
                    intrinsics.width,
                    intrinsics.height
                ),
            });
        }
        match detector.find(&img.image)? {
            None => rejected.push(Rejected {
                file: img.name,
                reason: "board not found".to_owned(),
            }),
            Some(found) => {
                let (pose, rms) = board_pose(&found, intrinsics, distortion)?;
                views.push(View {
                    base_from_flange: s.flange_pose.isometry(),
                    camera_from_board: pose,
                    reprojection_rms_px: rms,
                });
            }
        }
    }
    Ok((views, rejected))
}

/// Refuses a board whose pose can flip between images: a chessboard with `cols + rows` even
/// looks the same turned by 180°, so its corner order (and the pose) is ambiguous.
pub fn check_board(spec: &crate::board::BoardSpec) -> Result<(), CalibError> {
    if spec.kind == crate::board::BoardKind::Chessboard && (spec.cols + spec.rows).is_multiple_of(2)
    {
        return Err(CalibError::BadOption {
            option: "--cols/--rows",
            value: format!("{} × {} squares", spec.cols, spec.rows),
            allowed: "for hand-eye, a chessboard with cols + rows odd (e.g. 10 × 7; its 180° \
                      turn is then told apart), or a ChArUco board",
        });
    }
    Ok(())
}

/// One usable sample: the flange in the base frame and the board in the camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub base_from_flange: Isometry3<f64>,
    pub camera_from_board: Isometry3<f64>,
    /// RMS reprojection error of the board pose (pixels).
    pub reprojection_rms_px: f64,
}

/// The board's pose in the camera frame from its corners (`solvePnP`, iterative), and the
/// RMS reprojection error.
pub fn board_pose(
    found: &Found,
    intrinsics: &Intrinsics,
    distortion: &Distortion,
) -> Result<(Isometry3<f64>, f64), CalibError> {
    let (k, d) = camera_matrices(intrinsics, distortion)?;
    let (obj, img) = found.cv_points();
    let mut rvec = Mat::default();
    let mut tvec = Mat::default();
    calib3d::solve_pnp(
        &obj,
        &img,
        &k,
        &d,
        &mut rvec,
        &mut tvec,
        false,
        calib3d::SOLVEPNP_ITERATIVE,
    )?;
    let pose = Isometry3::new(vec3(&tvec)?, vec3(&rvec)?);
    let mut sum = 0.0;
    for (o, p) in found.object_m.iter().zip(&found.image_px) {
        let c = pose * nalgebra::Point3::new(o[0], o[1], o[2]);
        let proj = servo::camera::project(&c)
            .map(|xy| intrinsics.to_pixel(distortion.distort(xy)))
            .ok_or(CalibError::Degenerate(
                "solvePnP put the board behind the camera".to_owned(),
            ))?;
        sum += (proj - p).norm_squared();
    }
    let rms = (sum / found.image_px.len().max(1) as f64).sqrt();
    Ok((pose, rms))
}

/// The five methods of OpenCV's `calibrateHandEye`.
pub const METHODS: [(&str, calib3d::HandEyeCalibrationMethod); 5] = [
    (
        "tsai",
        calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_TSAI,
    ),
    (
        "park",
        calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_PARK,
    ),
    (
        "horaud",
        calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_HORAUD,
    ),
    (
        "andreff",
        calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_ANDREFF,
    ),
    (
        "daniilidis",
        calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_DANIILIDIS,
    ),
];

/// One method's M_ex and its residual.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MethodResult {
    pub translation_mm: [f64; 3],
    pub rotation_vector_deg: [f64; 3],
    pub residual_mm: f64,
    pub residual_deg: f64,
    #[serde(skip)]
    pub m_ex: Isometry3<f64>,
}

/// The calibration, as `vs-calibrate hand-eye` prints it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HandEyeResult {
    /// The chosen method's M_ex.
    pub translation_mm: [f64; 3],
    pub rotation_vector_deg: [f64; 3],
    pub methods: BTreeMap<&'static str, MethodResult>,
    /// Methods that gave no result, and OpenCV's reason.
    pub methods_failed: BTreeMap<&'static str, String>,
    pub chosen: &'static str,
    pub rule: &'static str,
    /// Largest distance of any method's M_ex from the chosen one.
    pub spread_mm: f64,
    pub spread_deg: f64,
    pub residual_mm: f64,
    pub residual_deg: f64,
    pub samples_used: usize,
    pub samples_rejected: Vec<Rejected>,
    /// Largest solvePnP reprojection RMS of a used sample (pixels).
    pub max_reprojection_rms_px: f64,
    #[serde(skip)]
    pub m_ex: Isometry3<f64>,
}

pub const RULE: &str = "smallest residual_mm (scatter of the board pose in the base frame)";

fn to_mat3(m: &Matrix3<f64>) -> Result<Mat, CalibError> {
    let rows: [[f64; 3]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]));
    Ok(Mat::from_slice_2d(&rows)?)
}

fn to_mat_vec(v: &Vector3<f64>) -> Result<Mat, CalibError> {
    Ok(Mat::from_slice_2d(&[[v.x], [v.y], [v.z]])?)
}

fn from_mat3(m: &Mat) -> Result<Matrix3<f64>, CalibError> {
    use opencv::core::MatTraitConst;
    if m.rows() != 3 || m.cols() != 3 {
        return Err(CalibError::OpenCvLayout("a rotation that is not 3×3"));
    }
    let mut out = Matrix3::zeros();
    for r in 0..3 {
        for c in 0..3 {
            out[(r, c)] = *m.at_2d::<f64>(r as i32, c as i32)?;
        }
    }
    Ok(out)
}

/// Scatter of the board pose in the base frame for `m_ex`: RMS distance (mm) and angle (deg)
/// from the mean pose.
pub fn residual(views: &[View], m_ex: &Isometry3<f64>) -> (f64, f64) {
    let poses: Vec<Isometry3<f64>> = views
        .iter()
        .map(|v| v.base_from_flange * m_ex * v.camera_from_board)
        .collect();
    let n = poses.len().max(1) as f64;
    let mean_t = poses
        .iter()
        .map(|p| p.translation.vector)
        .sum::<Vector3<f64>>()
        / n;
    // Chordal mean of the rotations: the sign-aligned quaternion sum, normalised.
    let q0 = poses[0].rotation;
    let sum = poses.iter().fold(nalgebra::Vector4::zeros(), |acc, p| {
        let q = p.rotation.coords;
        if q.dot(&q0.coords) < 0.0 {
            acc - q
        } else {
            acc + q
        }
    });
    let mean_r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(sum));
    let t2 = poses
        .iter()
        .map(|p| (p.translation.vector - mean_t).norm_squared())
        .sum::<f64>()
        / n;
    let r2 = poses
        .iter()
        .map(|p| p.rotation.angle_to(&mean_r).powi(2))
        .sum::<f64>()
        / n;
    (t2.sqrt() * 1e3, r2.sqrt().to_degrees())
}

/// Refuses flange motions that cannot determine M_ex: all rotations about one axis (or
/// none), which leaves the translation along that axis free.
fn check_motions(views: &[View]) -> Result<(), CalibError> {
    let first = views[0].base_from_flange.rotation;
    let mut axes: Vec<Vector3<f64>> = Vec::new();
    for pair in views.windows(2) {
        for (a, b) in [
            (first, pair[1].base_from_flange.rotation),
            (
                pair[0].base_from_flange.rotation,
                pair[1].base_from_flange.rotation,
            ),
        ] {
            let rel = a.inverse() * b;
            if rel.angle() > MIN_MOTION_DEG.to_radians()
                && let Some(axis) = rel.axis()
            {
                axes.push(axis.into_inner());
            }
        }
    }
    let mut max: f64 = 0.0;
    for (i, a) in axes.iter().enumerate() {
        for b in &axes[i + 1..] {
            let ang = a.angle(b);
            max = max.max(ang.min(std::f64::consts::PI - ang));
        }
    }
    if max.to_degrees() < MIN_AXIS_SPREAD_DEG {
        return Err(CalibError::Degenerate(format!(
            "the flange rotations between samples are all about one axis (within {:.1}°; at \
             least {MIN_AXIS_SPREAD_DEG}° needed) or smaller than {MIN_MOTION_DEG}°: tilt the \
             camera about different axes between samples",
            max.to_degrees()
        )));
    }
    Ok(())
}

/// M_ex from the usable views, every method, and the chosen one by [`RULE`].
pub fn calibrate(views: &[View], rejected: Vec<Rejected>) -> Result<HandEyeResult, CalibError> {
    if views.len() < MIN_SAMPLES {
        return Err(CalibError::TooFewImages {
            used: views.len(),
            needed: MIN_SAMPLES,
            rejected: crate::rejected_summary(&rejected),
        });
    }
    check_motions(views)?;
    let mut r_g2b = Vector::<Mat>::new();
    let mut t_g2b = Vector::<Mat>::new();
    let mut r_t2c = Vector::<Mat>::new();
    let mut t_t2c = Vector::<Mat>::new();
    for v in views {
        r_g2b.push(to_mat3(
            v.base_from_flange.rotation.to_rotation_matrix().matrix(),
        )?);
        t_g2b.push(to_mat_vec(&v.base_from_flange.translation.vector)?);
        r_t2c.push(to_mat3(
            v.camera_from_board.rotation.to_rotation_matrix().matrix(),
        )?);
        t_t2c.push(to_mat_vec(&v.camera_from_board.translation.vector)?);
    }
    let mut methods = BTreeMap::new();
    let mut failed = BTreeMap::new();
    for (name, method) in METHODS {
        let mut r = Mat::default();
        let mut t = Mat::default();
        // One method failing (OpenCV 4.6 throws from some on some sets) leaves the others.
        if let Err(e) =
            calib3d::calibrate_hand_eye(&r_g2b, &t_g2b, &r_t2c, &t_t2c, &mut r, &mut t, method)
        {
            tracing::warn!(method = name, "calibrateHandEye failed: {e}");
            failed.insert(name, e.message);
            continue;
        }
        let rot = Rotation3::from_matrix(&from_mat3(&r)?);
        let tr = vec3(&t)?;
        if !(tr.iter().all(|v| v.is_finite()) && rot.matrix().iter().all(|v| v.is_finite())) {
            failed.insert(name, "a non-finite result".to_owned());
            continue;
        }
        let m_ex = Isometry3::from_parts(
            Translation3::from(tr),
            UnitQuaternion::from_rotation_matrix(&rot),
        );
        let (residual_mm, residual_deg) = residual(views, &m_ex);
        let p = crate::handeye::PoseMmDeg::from_isometry(&m_ex);
        methods.insert(
            name,
            MethodResult {
                translation_mm: p.translation_mm,
                rotation_vector_deg: p.rotation_vector_deg,
                residual_mm,
                residual_deg,
                m_ex,
            },
        );
    }
    let (chosen, best) = methods
        .iter()
        .min_by(|a, b| a.1.residual_mm.total_cmp(&b.1.residual_mm))
        .map(|(n, m)| (*n, m.clone()))
        .ok_or(CalibError::Degenerate(
            "no calibrateHandEye method gave a finite M_ex".to_owned(),
        ))?;
    let (mut spread_mm, mut spread_deg) = (0.0f64, 0.0f64);
    for m in methods.values() {
        spread_mm =
            spread_mm.max((m.m_ex.translation.vector - best.m_ex.translation.vector).norm() * 1e3);
        spread_deg = spread_deg.max(m.m_ex.rotation.angle_to(&best.m_ex.rotation).to_degrees());
    }
    let max_rms = views
        .iter()
        .map(|v| v.reprojection_rms_px)
        .fold(0.0, f64::max);
    Ok(HandEyeResult {
        translation_mm: best.translation_mm,
        rotation_vector_deg: best.rotation_vector_deg,
        chosen,
        rule: RULE,
        spread_mm,
        spread_deg,
        residual_mm: best.residual_mm,
        residual_deg: best.residual_deg,
        samples_used: views.len(),
        samples_rejected: rejected,
        max_reprojection_rms_px: max_rms,
        m_ex: best.m_ex,
        methods,
        methods_failed: failed,
    })
}
