//! Foxglove well-known messages derived from the vservo streams, so the Image and 3D panels
//! show something: the corners as `foxglove.ImageAnnotations`, the flange and camera poses as
//! `foxglove.PoseInFrame` and `foxglove.FrameTransform`. They are for viewing only (replay
//! reads the vservo channels). The schemas are Foxglove's own JSON schemas, vendored in
//! `recorder/schemas/foxglove/` (foxglove-sdk, MIT).
//!
//! Frames: `base` (the robot base), `flange` (RobotState's end-effector pose in `base`),
//! `camera` (the hand-eye transform `M_ex` in `flange`, when given).

use std::path::Path;

use ipc_types::config::desired::desired_features;
use ipc_types::config::hand_eye::HandEyeSection;
use ipc_types::config::{Check, ConfigError, load};
use ipc_types::{CameraImage, FeatureFrame, MAX_POINTS, RobotState};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector2};
use serde_json::{Value, json};
use servo::camera::{Distortion, Intrinsics};

pub const IMAGE_ANNOTATIONS: &str = "foxglove.ImageAnnotations";
pub const POSE_IN_FRAME: &str = "foxglove.PoseInFrame";
pub const FRAME_TRANSFORM: &str = "foxglove.FrameTransform";
pub const RAW_IMAGE: &str = "foxglove.RawImage";

/// The vendored schema of a well-known type.
pub fn schema(name: &str) -> Option<&'static [u8]> {
    match name {
        IMAGE_ANNOTATIONS => Some(include_bytes!("../schemas/foxglove/ImageAnnotations.json")),
        POSE_IN_FRAME => Some(include_bytes!("../schemas/foxglove/PoseInFrame.json")),
        FRAME_TRANSFORM => Some(include_bytes!("../schemas/foxglove/FrameTransform.json")),
        RAW_IMAGE => Some(include_bytes!("../schemas/foxglove/RawImage.json")),
        _ => None,
    }
}

pub const FRAME_BASE: &str = "base";
pub const FRAME_FLANGE: &str = "flange";
pub const FRAME_CAMERA: &str = "camera";

/// A Foxglove `time` from wall-clock ns.
pub fn time(wall_ns: u64) -> Value {
    json!({ "sec": wall_ns / 1_000_000_000, "nsec": wall_ns % 1_000_000_000 })
}

/// What a viewer needs beyond the streams: where the desired corners are in the image, and
/// where the camera sits on the flange.
#[derive(Debug, Clone, Default)]
pub struct Overlay {
    /// The desired corners in (distorted) pixels.
    pub desired_px: Vec<[f64; 2]>,
    /// `M_ex`: the camera frame in the flange frame.
    pub camera_in_flange: Option<Isometry3<f64>>,
}

/// Desired features (normalized, ideal) as pixels of the camera: distorted (eq 14), then
/// through the intrinsics (eq 13), where the detector would find them.
pub fn desired_pixels(
    normalized: &[[f64; 2]],
    intrinsics: &Intrinsics,
    distortion: &Distortion,
) -> Vec<[f64; 2]> {
    normalized
        .iter()
        .map(|p| {
            let px = intrinsics.to_pixel(distortion.distort(Vector2::new(p[0], p[1])));
            [px.x, px.y]
        })
        .collect()
}

fn color(r: f64, g: f64, b: f64) -> Value {
    json!({ "r": r, "g": g, "b": b, "a": 1.0 })
}

fn points_annotation(wall_ns: u64, kind: u8, points: &[[f64; 2]], c: &Value) -> Value {
    let pts: Vec<Value> = points
        .iter()
        .map(|p| json!({ "x": p[0], "y": p[1] }))
        .collect();
    json!({
        "timestamp": time(wall_ns),
        "type": kind,
        "points": pts,
        "outline_color": c,
        "outline_colors": [],
        "fill_color": c,
        "thickness": 3.0,
    })
}

/// POINTS and LINE_LOOP in foxglove.PointsAnnotationType.
const POINTS: u8 = 1;
const LINE_LOOP: u8 = 2;

/// The frame's valid detected corners (green points, a closed outline when all are valid)
/// and the desired ones (magenta outline). `wall_ns`: the frame's capture time, as its image's
/// (the Image panel pairs them by it).
pub fn image_annotations(frame: &FeatureFrame, wall_ns: u64, overlay: &Overlay) -> Value {
    let n = usize::from(frame.point_count).min(MAX_POINTS);
    let detected: Vec<[f64; 2]> = (0..n)
        .filter(|&i| frame.valid[i] != 0 && frame.pixels[i].iter().all(|v| v.is_finite()))
        .map(|i| frame.pixels[i])
        .collect();
    let green = color(0.1, 0.9, 0.2);
    let magenta = color(0.9, 0.1, 0.9);
    let mut points = vec![points_annotation(wall_ns, POINTS, &detected, &green)];
    if n > 2 && detected.len() == n {
        points.push(points_annotation(wall_ns, LINE_LOOP, &detected, &green));
    }
    if !overlay.desired_px.is_empty() {
        points.push(points_annotation(
            wall_ns,
            LINE_LOOP,
            &overlay.desired_px,
            &magenta,
        ));
    }
    json!({ "circles": [], "points": points, "texts": [] })
}

/// A camera image as `foxglove.RawImage` (`mono8`), in frame `camera`, at its capture time.
pub fn raw_image(img: &CameraImage, capture_wall_ns: u64) -> Value {
    use base64::Engine;
    json!({
        "timestamp": time(capture_wall_ns),
        "frame_id": FRAME_CAMERA,
        "width": img.width,
        "height": img.height,
        "encoding": "mono8",
        "step": img.stride,
        "data": base64::engine::general_purpose::STANDARD.encode(img.data()),
    })
}

/// The flange pose in the base frame, `None` if it is not finite or not a rotation.
pub fn flange_in_base(state: &RobotState) -> Option<Isometry3<f64>> {
    let [x, y, z] = state.translation_m;
    let [qx, qy, qz, qw] = state.rotation_xyzw;
    let all = [x, y, z, qx, qy, qz, qw];
    let norm = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
    if !all.iter().all(|v| v.is_finite()) || norm < 1e-9 {
        return None;
    }
    let q = UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz));
    Some(Isometry3::from_parts(Translation3::new(x, y, z), q))
}

fn vector3(t: &Translation3<f64>) -> Value {
    json!({ "x": t.x, "y": t.y, "z": t.z })
}

fn quaternion(q: &UnitQuaternion<f64>) -> Value {
    json!({ "x": q.i, "y": q.j, "z": q.k, "w": q.w })
}

pub fn pose_in_frame(pose: &Isometry3<f64>, frame_id: &str, wall_ns: u64) -> Value {
    json!({
        "timestamp": time(wall_ns),
        "frame_id": frame_id,
        "pose": {
            "position": vector3(&pose.translation),
            "orientation": quaternion(&pose.rotation),
        },
    })
}

/// `child` in `parent`.
pub fn frame_transform(
    child_in_parent: &Isometry3<f64>,
    parent: &str,
    child: &str,
    wall_ns: u64,
) -> Value {
    json!({
        "timestamp": time(wall_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": vector3(&child_in_parent.translation),
        "rotation": quaternion(&child_in_parent.rotation),
    })
}

/// A section of a daemon's TOML configuration, as its own type (the rest of the file is that
/// daemon's business). `None` if the section is absent.
fn section<T: serde::de::DeserializeOwned>(
    path: &Path,
    table: &toml::Table,
    key: &str,
) -> Result<Option<T>, ConfigError> {
    table
        .get(key)
        .map(|v| {
            v.clone()
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    file: path.display().to_string(),
                    reason: format!("[{key}]: {e}"),
                })
        })
        .transpose()
}

/// The overlay from the daemons' own configuration files: the desired corners from the
/// controller's `desired_features` / `desired_file`, drawn with the camera's `[intrinsics]`
/// and `[distortion]` (both files needed), and `M_ex` from the robot's `[hand_eye]`.
pub fn overlay_from(
    camera: Option<&Path>,
    controller: Option<&Path>,
    robot: Option<&Path>,
) -> Result<Overlay, ConfigError> {
    let mut overlay = Overlay::default();
    if let Some(robot) = robot {
        let t: toml::Table = load(robot)?;
        let section: HandEyeSection = section(robot, &t, "hand_eye")?.unwrap_or_default();
        overlay.camera_in_flange = Some(section.validate(&Check::new(robot), "hand_eye")?.m_ex);
    }
    match (camera, controller) {
        (Some(camera), Some(controller)) => {
            let cam: toml::Table = load(camera)?;
            let intrinsics: Intrinsics = section(camera, &cam, "intrinsics")?.ok_or_else(|| {
                Check::new(camera).invalid("intrinsics", &"absent", "an [intrinsics] section")
            })?;
            let distortion: Distortion = section(camera, &cam, "distortion")?.unwrap_or_default();
            let ctl: toml::Table = load(controller)?;
            let inline: Option<Vec<[f64; 2]>> = section(controller, &ctl, "desired_features")?;
            let file: Option<String> = section(controller, &ctl, "desired_file")?;
            let check = Check::new(controller);
            if let Some(d) = desired_features(
                &check,
                controller,
                "",
                inline.as_deref(),
                file.as_deref(),
                1..=MAX_POINTS,
            )? {
                overlay.desired_px = desired_pixels(&d.points, &intrinsics, &distortion);
            }
        }
        (None, None) => {}
        (Some(p), None) | (None, Some(p)) => {
            return Err(Check::new(p).invalid(
                "(file)",
                &"given alone",
                "--camera-config and --controller-config together (intrinsics and desired features)",
            ));
        }
    }
    Ok(overlay)
}
