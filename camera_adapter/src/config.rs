//! `camera.toml`: parsed with `deny_unknown_fields`, units in the key names, validated into
//! [`Settings`] with errors naming the file, the key and the allowed range (the daemon exits
//! with code 2 on any of them). [`open_source`] builds the configured [`FrameSource`].
//!
//! The source is chosen by `source = "sim-points" | "sim-image" | "files" | "video" | "v4l2" |
//! "genicam"`; every image source feeds the `[detector]`. The detector's output order follows
//! the desired features (`detector.desired_features`, or the `desired_features` of the file
//! `detector.desired_file`, e.g. written by `vs-camera teach`), so point i pairs with the
//! controller's desired point i; without them it is the detector's default order.

use std::path::Path;
use std::time::Duration;

use ipc_types::MAX_POINTS;
use ipc_types::config::desired::relative_to;
use ipc_types::config::{Check, ConfigError, HandEyeSection, IpcSection, desired_features, load};
use ipc_types::daemon::DaemonConfig;
use ipc_types::ipc::IpcSettings;
use ipc_types::realtime::RealtimeSection;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector2, Vector3};
use serde::Deserialize;
use servo::camera::{Distortion, Intrinsics};

use crate::detector::aruco::{Dictionary, MAX_MARKERS, MarkerConfig};
use crate::detector::{DetectorConfig, SearchMode, ThresholdMode};
use crate::sim_points::{SimPoints, SimPointsConfig};
use crate::source::{FrameSource, SourceError};
use crate::sources::files::{Files, FilesConfig, list_images};
use crate::sources::sim_image::{SimImage, SimImageConfig};
use crate::sources::video::{Device, Video, VideoConfig};
use crate::sources::{DetectorKind, ImagePipeline, features_to_pixels};

/// `source = ...`: where the frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SourceKind {
    /// The simulated scene's points projected (no image, no detector).
    SimPoints,
    /// The simulated scene rendered and detected.
    SimImage,
    /// Image files (`[files]`).
    Files,
    /// A video file (`[video]`).
    Video,
    /// A V4L2 device (`[v4l2]`).
    V4l2,
    /// A GigE Vision / USB3 Vision camera through Aravis (`[genicam]`).
    Genicam,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub source: SourceKind,
    #[serde(default)]
    pub ipc: IpcSection,
    #[serde(default)]
    pub trigger: TriggerSection,
    #[serde(default = "paper_intrinsics")]
    pub intrinsics: Intrinsics,
    #[serde(default = "paper_distortion")]
    pub distortion: Distortion,
    #[serde(default)]
    pub sim_points: SimPointsSection,
    #[serde(default)]
    pub sim_image: SimImageSection,
    #[serde(default)]
    pub detector: DetectorSection,
    pub files: Option<FilesSection>,
    pub video: Option<VideoSection>,
    pub v4l2: Option<V4l2Section>,
    pub genicam: Option<GenicamSection>,
    #[serde(default)]
    pub teach: TeachSection,
    #[serde(default)]
    pub image_stream: ImageStreamSection,
    /// SCHED_FIFO, mlockall, CPU affinity (`ipc_types::realtime`), applied at start.
    #[serde(default)]
    pub realtime: RealtimeSection,
}

impl DaemonConfig for CameraConfig {
    type Settings = Settings;

    fn realtime(&self) -> &RealtimeSection {
        &self.realtime
    }

    fn validate(&self, path: &Path) -> Result<Settings, ConfigError> {
        validate(path, self)
    }
}

fn paper_intrinsics() -> Intrinsics {
    Intrinsics::PAPER
}

fn paper_distortion() -> Distortion {
    Distortion::PAPER
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TriggerMode {
    /// A frame every `1 / frame_rate_hz` (or the replay rate of `files` / `video`).
    Rate,
    /// A frame as soon as the robot is at rest after a new command, plus one every
    /// `keepalive_ms` so the controller can tell a live camera from a dead one.
    Settled,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TriggerSection {
    pub mode: TriggerMode,
    pub frame_rate_hz: f64,
    pub keepalive_ms: f64,
}

impl Default for TriggerSection {
    fn default() -> Self {
        // The paper's camera: MER-200-14GX, 14 fps.
        Self {
            mode: TriggerMode::Rate,
            frame_rate_hz: 14.0,
            keepalive_ms: 250.0,
        }
    }
}

/// The simulated scene, shared by `sim-points` and `sim-image`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimPointsSection {
    /// Target points in the robot base frame (m), at most 16 (`sim-image`: exactly the 4
    /// pattern corners).
    pub target_points_m: Vec<[f64; 3]>,
    /// `[sim_points.hand_eye]`: the TRUE hand-eye transform (camera frame in the end-effector
    /// frame), the one the simulated camera is mounted with.
    pub hand_eye: HandEyeSection,
    pub pixel_noise_px: f64,
    pub margin_px: f64,
    pub seed: u64,
}

/// The scenario target: the four corners at 0.6 m along the Table I rays of a camera at
/// (0.5, 0, 0.7) m looking straight down (Rx(180°)), i.e. on the plane z = 0.1 m.
pub const SCENARIO_TARGETS: [[f64; 3]; 4] = [
    [0.29348, 0.10986, 0.1],
    [0.69986, 0.11496, 0.1],
    [0.70154, -0.12924, 0.1],
    [0.29864, -0.14010, 0.1],
];

impl Default for SimPointsSection {
    fn default() -> Self {
        Self {
            target_points_m: SCENARIO_TARGETS.to_vec(),
            hand_eye: HandEyeSection::default(),
            pixel_noise_px: 0.1,
            margin_px: 2.0,
            seed: 7,
        }
    }
}

/// `sim-image` rendering (the scene is `[sim_points]`).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimImageSection {
    pub blur_sigma_px: f64,
    pub noise_sigma_grey: f64,
    pub supersample: u32,
    /// `[sim_image.marker]`: render this marker on the four target points (its TL, TR, BR,
    /// BL as printed) instead of the dark rectangle.
    pub marker: Option<SimMarkerSection>,
}

impl Default for SimImageSection {
    fn default() -> Self {
        Self {
            blur_sigma_px: 1.5,
            noise_sigma_grey: 2.0,
            supersample: 8,
            marker: None,
        }
    }
}

/// The marker `sim-image` renders.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimMarkerSection {
    pub dictionary: String,
    pub id: u32,
}

/// `[detector] kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DetectorKindKey {
    Rectangle,
    Aruco,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ThresholdKey {
    Otsu,
    Adaptive,
}

/// The corner detector of every image source.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorSection {
    /// `"rectangle"` (the dark rectangle's four corners) or `"aruco"` (fiducial markers).
    pub kind: DetectorKindKey,
    /// `kind = "aruco"`: OpenCV's predefined dictionary, e.g. `"apriltag_36h11"`.
    pub dictionary: Option<String>,
    /// `kind = "aruco"`: 1 to 4 marker ids; the features are their corners in this order.
    pub marker_ids: Option<Vec<u32>>,
    /// Expected optics blur σ (px); should roughly match the lens (or `sim_image.blur_sigma_px`).
    pub blur_sigma_px: f64,
    /// Rectangle only (as `adaptive_*`, `min_area_px`, `first_stage`); absent = the default.
    pub threshold: Option<ThresholdKey>,
    pub adaptive_block_px: Option<i32>,
    pub adaptive_c_grey: Option<f64>,
    pub border_margin_px: f64,
    pub min_area_px: Option<f64>,
    pub min_contrast_grey: f64,
    /// Where the search starts once the previous corners are known: `"track"` (edge band,
    /// then ROI, then full frame), `"roi"` or `"full-frame"`.
    pub first_stage: Option<SearchMode>,
    /// Desired features (normalized, undistorted), the order reference.
    pub desired_features: Option<Vec<[f64; 2]>>,
    /// A TOML file with `desired_features` (as `vs-camera teach` writes); relative to this file.
    pub desired_file: Option<String>,
}

impl Default for DetectorSection {
    fn default() -> Self {
        let d = DetectorConfig::default();
        Self {
            kind: DetectorKindKey::Rectangle,
            dictionary: None,
            marker_ids: None,
            blur_sigma_px: d.blur_sigma_px,
            threshold: None,
            adaptive_block_px: None,
            adaptive_c_grey: None,
            border_margin_px: d.border_margin_px,
            min_area_px: None,
            min_contrast_grey: d.min_contrast,
            first_stage: None,
            desired_features: None,
            desired_file: None,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilesSection {
    /// A directory (every image file in it, by name) or a glob pattern; relative to this file.
    pub path: String,
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    #[serde(default, rename = "loop")]
    pub looping: bool,
}

fn default_rate() -> f64 {
    14.0
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoSection {
    /// A video file; relative to this file.
    pub path: String,
    /// Replay rate; absent = the file's own frame rate.
    pub rate_hz: Option<f64>,
    #[serde(default, rename = "loop")]
    pub looping: bool,
}

/// `device = 0` or `device = "/dev/video0"`.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum DeviceKey {
    Index(i64),
    Path(String),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct V4l2Section {
    pub device: DeviceKey,
    pub width_px: Option<u32>,
    pub height_px: Option<u32>,
    pub fourcc: Option<String>,
    pub exposure_us: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenicamSection {
    /// Camera id as Aravis lists it (`arv-tool-0.8`, e.g. `"Basler-21234567"`); absent = the
    /// first camera found.
    pub camera: Option<String>,
    pub exposure_us: Option<f64>,
    pub gain_db: Option<f64>,
    /// Region of interest (offset 0, 0); absent = the camera's current one.
    pub width_px: Option<u32>,
    pub height_px: Option<u32>,
    #[serde(default = "default_timeout")]
    pub timeout_ms: f64,
    /// Enable Aravis's simulated camera `Aravis-Fake-GV01` (commissioning without hardware).
    #[serde(default)]
    pub fake_interface: bool,
}

fn default_timeout() -> f64 {
    1000.0
}

/// `vs-camera teach`: where a simulated source is when the desired image is taken.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TeachSection {
    /// End-effector pose for sim sources (base frame); absent = the robot's current pose
    /// (RobotState).
    pub ee_translation_mm: Option<[f64; 3]>,
    /// R = Rz(yaw)·Ry(pitch)·Rx(roll), `[roll, pitch, yaw]`.
    pub ee_rpy_deg: Option<[f64; 3]>,
    /// How long to wait for a RobotState (ms), default 5000.
    pub robot_state_timeout_ms: Option<f64>,
    /// Frames to try until one is `Ok`, default 10.
    pub attempts: Option<u32>,
}

/// `[image_stream]`: publish every captured grey image on `vservo/camera_image`
/// (`camera_adapter::image_out`), for viewers and vs-record. Image sources only, iceoryx2 only.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageStreamSection {
    pub enabled: bool,
}

/// A validated source.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSettings {
    SimPoints(Box<SimPointsConfig>),
    SimImage(Box<SimImageConfig>),
    Files(FilesConfig),
    Video(VideoConfig),
    /// Only in builds with the `genicam` feature; otherwise `source = "genicam"` is refused
    /// at start.
    #[cfg(feature = "genicam")]
    Genicam(crate::sources::genicam::GenicamConfig),
}

/// The validated configuration.
#[derive(Debug, Clone)]
pub struct Settings {
    pub ipc: IpcSettings,
    pub mode: TriggerMode,
    pub frame_period: Duration,
    pub keepalive_ns: u64,
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    /// The rectangle detector's settings (with `kind = "aruco"`: the refinement's).
    pub detector: DetectorConfig,
    /// `kind = "aruco"`: the marker detector.
    pub markers: Option<MarkerConfig>,
    /// Desired features (normalized), when configured (the rectangle's order reference).
    pub desired: Option<[[f64; 2]; 4]>,
    pub source: SourceSettings,
    /// `[teach]`: a fixed end-effector pose for sim sources.
    pub teach_pose: Option<Isometry3<f64>>,
    pub teach_timeout: Duration,
    pub teach_attempts: u32,
    /// `[image_stream] enabled`.
    pub image_stream: bool,
}

impl Settings {
    /// The configured detector.
    pub fn detector_kind(&self) -> DetectorKind {
        self.markers
            .map_or(DetectorKind::Rectangle(self.detector), DetectorKind::Aruco)
    }

    /// The order reference (pixels) of the desired features.
    pub fn order_reference(&self) -> Option<[Vector2<f64>; 4]> {
        self.desired
            .map(|d| features_to_pixels(&self.intrinsics, &self.distortion, &d))
    }

    pub fn is_sim(&self) -> bool {
        matches!(
            self.source,
            SourceSettings::SimPoints(_) | SourceSettings::SimImage(_)
        )
    }
}

/// Loads and validates a camera configuration file.
pub fn load_settings(path: &Path) -> Result<Settings, ConfigError> {
    load::<CameraConfig>(path).and_then(|c| validate(path, &c))
}

pub fn validate(path: &Path, c: &CameraConfig) -> Result<Settings, ConfigError> {
    let check = Check::new(path);
    let ipc = c.ipc.settings(&check)?;
    let rate = check.range(
        "trigger.frame_rate_hz",
        c.trigger.frame_rate_hz,
        0.5,
        1000.0,
    )?;
    let keepalive = check.range(
        "trigger.keepalive_ms",
        c.trigger.keepalive_ms,
        10.0,
        10_000.0,
    )?;
    let i = &c.intrinsics;
    check.range_open_low("intrinsics.kx", i.kx, 0.0, 1e6)?;
    check.range_open_low("intrinsics.ky", i.ky, 0.0, 1e6)?;
    check.range("intrinsics.u0", i.u0, 0.0, f64::from(i.width))?;
    check.range("intrinsics.v0", i.v0, 0.0, f64::from(i.height))?;
    if !(64..=16384).contains(&i.width) {
        return Err(check.invalid("intrinsics.width", &i.width, "[64, 16384]"));
    }
    if !(64..=16384).contains(&i.height) {
        return Err(check.invalid("intrinsics.height", &i.height, "[64, 16384]"));
    }
    let d = &c.distortion;
    check.finite("distortion", &[d.k1, d.k2, d.p1, d.p2])?;

    let detector = detector_config(&check, &c.detector)?;
    let markers = marker_config(&check, &c.detector, detector)?;
    // The rectangle orders exactly four corners by the desired features; markers fix their
    // own order, and a desired-features set is only checked to have their point count.
    let points = markers.map_or(4, |m| m.point_count());
    let desired = desired_features(
        &check,
        path,
        "detector.",
        c.detector.desired_features.as_deref(),
        c.detector.desired_file.as_deref(),
        points..=points,
    )?
    .filter(|_| markers.is_none())
    .map(|d| std::array::from_fn(|i| d.points[i]));

    let source = match c.source {
        SourceKind::SimPoints => SourceSettings::SimPoints(Box::new(sim_points(&check, c)?)),
        SourceKind::SimImage => {
            SourceSettings::SimImage(Box::new(sim_image(&check, c, detector, markers)?))
        }
        SourceKind::Files => {
            let f = required_section(&check, "files", c.files.as_ref())?;
            let spec = relative_to(path, &f.path);
            let paths = list_images(&spec.to_string_lossy())
                .map_err(|e| check.invalid("files.path", &e, "a directory or glob with images"))?;
            SourceSettings::Files(FilesConfig {
                paths,
                rate_hz: check.range("files.rate_hz", f.rate_hz, 0.1, 1000.0)?,
                looping: f.looping,
            })
        }
        SourceKind::Video => {
            let v = required_section(&check, "video", c.video.as_ref())?;
            let p = relative_to(path, &v.path);
            if !p.is_file() {
                return Err(check.invalid("video.path", &p.display(), "an existing video file"));
            }
            let rate_hz = v
                .rate_hz
                .map(|r| check.range("video.rate_hz", r, 0.1, 1000.0))
                .transpose()?;
            SourceSettings::Video(VideoConfig::File {
                path: p.to_string_lossy().into_owned(),
                rate_hz,
                looping: v.looping,
            })
        }
        SourceKind::V4l2 => {
            let v = required_section(&check, "v4l2", c.v4l2.as_ref())?;
            let device = match &v.device {
                DeviceKey::Index(n) => Device::Index(
                    i32::try_from(*n)
                        .ok()
                        .filter(|n| (0..=255).contains(n))
                        .ok_or_else(|| check.invalid("v4l2.device", n, "an index in [0, 255]"))?,
                ),
                DeviceKey::Path(p) if p.starts_with("/dev/") => Device::Path(p.clone()),
                DeviceKey::Path(p) => {
                    return Err(check.invalid("v4l2.device", p, "an index or a /dev/videoN path"));
                }
            };
            for (key, v) in [
                ("v4l2.width_px", v.width_px),
                ("v4l2.height_px", v.height_px),
            ] {
                if let Some(v) = v
                    && !(16..=16384).contains(&v)
                {
                    return Err(check.invalid(key, &v, "[16, 16384]"));
                }
            }
            if let Some(f) = &v.fourcc
                && (f.chars().count() != 4 || !f.is_ascii())
            {
                return Err(check.invalid(
                    "v4l2.fourcc",
                    f,
                    "four ASCII characters, e.g. \"MJPG\"",
                ));
            }
            let exposure_us = v
                .exposure_us
                .map(|e| check.range("v4l2.exposure_us", e, 1.0, 10_000_000.0))
                .transpose()?;
            SourceSettings::Video(VideoConfig::V4l2 {
                device,
                width_px: v.width_px,
                height_px: v.height_px,
                fourcc: v.fourcc.clone(),
                exposure_us,
            })
        }
        SourceKind::Genicam => genicam(&check, c)?,
    };

    let t = &c.teach;
    let teach_pose = match (t.ee_translation_mm, t.ee_rpy_deg) {
        (None, None) => None,
        (Some(tr), Some(rpy)) => {
            check.finite("teach.ee_translation_mm", &tr)?;
            check.finite("teach.ee_rpy_deg", &rpy)?;
            let r = rpy.map(f64::to_radians);
            Some(Isometry3::from_parts(
                Translation3::from(Vector3::from(tr.map(|v| v * 1e-3))),
                UnitQuaternion::from_euler_angles(r[0], r[1], r[2]),
            ))
        }
        _ => {
            return Err(check.invalid(
                "teach.ee_translation_mm / teach.ee_rpy_deg",
                &"only one given",
                "both or neither",
            ));
        }
    };
    let teach_timeout = check.range(
        "teach.robot_state_timeout_ms",
        t.robot_state_timeout_ms.unwrap_or(5000.0),
        10.0,
        600_000.0,
    )?;
    let attempts = t.attempts.unwrap_or(10);
    if !(1..=1000).contains(&attempts) {
        return Err(check.invalid("teach.attempts", &attempts, "[1, 1000]"));
    }
    let image_stream = c.image_stream.enabled;
    if image_stream && matches!(c.source, SourceKind::SimPoints) {
        return Err(check.invalid(
            "image_stream.enabled",
            &true,
            "false with source = \"sim-points\" (it has no images)",
        ));
    }
    if image_stream && ipc.transport != ipc_types::ipc::Transport::Iceoryx2 {
        return Err(check.invalid(
            "image_stream.enabled",
            &true,
            "false with [ipc] transport = \"uds\" (the image stream is iceoryx2 only)",
        ));
    }
    Ok(Settings {
        ipc,
        mode: c.trigger.mode,
        frame_period: Duration::from_secs_f64(1.0 / rate),
        keepalive_ns: (keepalive * 1e6) as u64,
        intrinsics: *i,
        distortion: *d,
        detector,
        markers,
        desired,
        source,
        teach_pose,
        teach_timeout: Duration::from_secs_f64(teach_timeout * 1e-3),
        teach_attempts: attempts,
        image_stream,
    })
}

/// The `[name]` section the configured source reads.
fn required_section<'a, T>(
    check: &Check,
    name: &str,
    section: Option<&'a T>,
) -> Result<&'a T, ConfigError> {
    section.ok_or_else(|| check.invalid(name, &"missing", &format!("a [{name}] section")))
}

fn detector_config(check: &Check, d: &DetectorSection) -> Result<DetectorConfig, ConfigError> {
    let defaults = DetectorConfig::default();
    let threshold = match d.threshold.unwrap_or(ThresholdKey::Otsu) {
        ThresholdKey::Otsu => ThresholdMode::Otsu,
        ThresholdKey::Adaptive => {
            let b = d.adaptive_block_px.unwrap_or(31);
            if !(3..=255).contains(&b) || b % 2 == 0 {
                return Err(check.invalid("detector.adaptive_block_px", &b, "odd, [3, 255]"));
            }
            ThresholdMode::Adaptive {
                block_size: b,
                c: check.range(
                    "detector.adaptive_c_grey",
                    d.adaptive_c_grey.unwrap_or(10.0),
                    -255.0,
                    255.0,
                )?,
            }
        }
    };
    Ok(DetectorConfig {
        threshold,
        blur_sigma_px: check.range("detector.blur_sigma_px", d.blur_sigma_px, 0.0, 10.0)?,
        border_margin_px: check.range(
            "detector.border_margin_px",
            d.border_margin_px,
            0.0,
            200.0,
        )?,
        min_area_px: check.range(
            "detector.min_area_px",
            d.min_area_px.unwrap_or(defaults.min_area_px),
            16.0,
            1e9,
        )?,
        min_contrast: check.range(
            "detector.min_contrast_grey",
            d.min_contrast_grey,
            1.0,
            255.0,
        )?,
        first_stage: d.first_stage.unwrap_or(defaults.first_stage),
        ..defaults
    })
}

fn marker_config(
    check: &Check,
    d: &DetectorSection,
    refine: DetectorConfig,
) -> Result<Option<MarkerConfig>, ConfigError> {
    let names = || Dictionary::names().collect::<Vec<_>>().join(", ");
    match d.kind {
        DetectorKindKey::Rectangle => {
            for (key, set) in [
                ("detector.dictionary", d.dictionary.is_some()),
                ("detector.marker_ids", d.marker_ids.is_some()),
            ] {
                if set {
                    return Err(check.invalid(key, &"set", "only with kind = \"aruco\""));
                }
            }
            Ok(None)
        }
        DetectorKindKey::Aruco => {
            for (key, set) in [
                ("detector.threshold", d.threshold.is_some()),
                ("detector.adaptive_block_px", d.adaptive_block_px.is_some()),
                ("detector.adaptive_c_grey", d.adaptive_c_grey.is_some()),
                ("detector.min_area_px", d.min_area_px.is_some()),
                ("detector.first_stage", d.first_stage.is_some()),
            ] {
                if set {
                    return Err(check.invalid(key, &"set", "only with kind = \"rectangle\""));
                }
            }
            let name = d.dictionary.as_deref().ok_or_else(|| {
                check.invalid(
                    "detector.dictionary",
                    &"missing",
                    &format!("one of {}", names()),
                )
            })?;
            let dict = Dictionary::from_name(name).ok_or_else(|| {
                check.invalid("detector.dictionary", &name, &format!("one of {}", names()))
            })?;
            let ids = d.marker_ids.as_deref().unwrap_or(&[]);
            let range = format!(
                "1 to {MAX_MARKERS} distinct ids in [0, {}] ({name})",
                dict.len() - 1
            );
            MarkerConfig::new(dict, ids, refine)
                .map(Some)
                .map_err(|_| check.invalid("detector.marker_ids", &format!("{ids:?}"), &range))
        }
    }
}

fn sim_points(check: &Check, c: &CameraConfig) -> Result<SimPointsConfig, ConfigError> {
    let s = &c.sim_points;
    let n = s.target_points_m.len();
    if !(4..=MAX_POINTS).contains(&n) {
        return Err(check.invalid(
            "sim_points.target_points_m",
            &format!("{n} points"),
            &format!("4 to {MAX_POINTS} points"),
        ));
    }
    let mut targets = [Point3::origin(); MAX_POINTS];
    for (k, p) in s.target_points_m.iter().enumerate() {
        check.finite(&format!("sim_points.target_points_m[{k}]"), p)?;
        targets[k] = Point3::new(p[0], p[1], p[2]);
    }
    let he = s.hand_eye.validate(check, "sim_points.hand_eye")?;
    let noise = check.range("sim_points.pixel_noise_px", s.pixel_noise_px, 0.0, 20.0)?;
    let margin = check.range("sim_points.margin_px", s.margin_px, 0.0, 200.0)?;
    Ok(SimPointsConfig {
        intrinsics: c.intrinsics,
        distortion: c.distortion,
        hand_eye: he.m_ex,
        targets,
        point_count: n,
        pixel_noise_px: noise,
        margin_px: margin,
        seed: s.seed,
    })
}

fn sim_image(
    check: &Check,
    c: &CameraConfig,
    detector: DetectorConfig,
    markers: Option<MarkerConfig>,
) -> Result<SimImageConfig, ConfigError> {
    let scene = sim_points(check, c)?;
    if scene.point_count != 4 {
        return Err(check.invalid(
            "sim_points.target_points_m",
            &format!("{} points", scene.point_count),
            "exactly the 4 pattern (or marker) corners for source = \"sim-image\"",
        ));
    }
    let s = &c.sim_image;
    let marker = match &s.marker {
        None => None,
        Some(m) => {
            let names = || Dictionary::names().collect::<Vec<_>>().join(", ");
            let dict = Dictionary::from_name(&m.dictionary).ok_or_else(|| {
                check.invalid(
                    "sim_image.marker.dictionary",
                    &m.dictionary,
                    &format!("one of {}", names()),
                )
            })?;
            if m.id >= dict.len() {
                return Err(check.invalid(
                    "sim_image.marker.id",
                    &m.id,
                    &format!("[0, {}] ({})", dict.len() - 1, dict.name()),
                ));
            }
            Some((dict, m.id))
        }
    };
    if !(1..=16).contains(&s.supersample) {
        return Err(check.invalid("sim_image.supersample", &s.supersample, "[1, 16]"));
    }
    Ok(SimImageConfig {
        intrinsics: c.intrinsics,
        distortion: c.distortion,
        hand_eye: scene.hand_eye,
        targets: [
            scene.targets[0],
            scene.targets[1],
            scene.targets[2],
            scene.targets[3],
        ],
        blur_sigma_px: check.range("sim_image.blur_sigma_px", s.blur_sigma_px, 0.0, 10.0)?,
        noise_sigma_grey: check.range(
            "sim_image.noise_sigma_grey",
            s.noise_sigma_grey,
            0.0,
            50.0,
        )?,
        supersample: s.supersample,
        seed: scene.seed,
        detector,
        markers,
        marker,
        // Filled by `open_source` from the settings' desired features.
        order_reference: None,
    })
}

#[cfg(feature = "genicam")]
fn genicam(check: &Check, c: &CameraConfig) -> Result<SourceSettings, ConfigError> {
    let g = required_section(check, "genicam", c.genicam.as_ref())?;
    let size = |key: &str, v: Option<u32>| match v {
        Some(v) if !(16..=16384).contains(&v) => Err(check.invalid(key, &v, "[16, 16384]")),
        v => Ok(v),
    };
    Ok(SourceSettings::Genicam(
        crate::sources::genicam::GenicamConfig {
            camera: g.camera.clone(),
            exposure_us: g
                .exposure_us
                .map(|e| check.range("genicam.exposure_us", e, 1.0, 10_000_000.0))
                .transpose()?,
            gain_db: g
                .gain_db
                .map(|e| check.range("genicam.gain_db", e, 0.0, 48.0))
                .transpose()?,
            timeout: Duration::from_secs_f64(
                check.range("genicam.timeout_ms", g.timeout_ms, 1.0, 60_000.0)? * 1e-3,
            ),
            width_px: size("genicam.width_px", g.width_px)?,
            height_px: size("genicam.height_px", g.height_px)?,
            fake_interface: g.fake_interface,
        },
    ))
}

#[cfg(not(feature = "genicam"))]
fn genicam(check: &Check, _c: &CameraConfig) -> Result<SourceSettings, ConfigError> {
    Err(check.invalid(
        "source",
        &"\"genicam\"",
        "a source compiled in (vs-camera was built without the `genicam` cargo feature)",
    ))
}

/// Builds the configured source. `order_reference` (pixels) orders the detector's output
/// (`Settings::order_reference()` for the daemon; `None` for `teach`, which writes the
/// detector's default order).
pub fn open_source(
    s: &Settings,
    order_reference: Option<[Vector2<f64>; 4]>,
) -> Result<Box<dyn FrameSource>, SourceError> {
    let pipeline = || {
        ImagePipeline::new(
            s.intrinsics,
            s.distortion,
            s.detector_kind(),
            order_reference,
        )
    };
    Ok(match &s.source {
        SourceSettings::SimPoints(c) => Box::new(SimPoints::new(**c)),
        SourceSettings::SimImage(c) => {
            let mut c = (**c).clone();
            c.order_reference = order_reference;
            Box::new(SimImage::new(c)?)
        }
        SourceSettings::Files(c) => Box::new(Files::new(c.clone(), pipeline()?)),
        SourceSettings::Video(c) => Box::new(Video::open(c, pipeline()?)?),
        #[cfg(feature = "genicam")]
        SourceSettings::Genicam(c) => {
            Box::new(crate::sources::genicam::GenICam::open(c, pipeline()?)?)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Settings, String> {
        // One file per text: the tests run in parallel.
        let mut h = std::hash::DefaultHasher::new();
        std::hash::Hash::hash(text, &mut h);
        let n = std::hash::Hasher::finish(&h);
        let dir = std::env::temp_dir().join(format!("vs-camera-cfg-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("camera.toml");
        std::fs::write(&path, text).unwrap();
        let r = load_settings(&path).map_err(|e| e.to_string());
        std::fs::remove_dir_all(&dir).ok();
        r
    }

    #[test]
    fn an_unknown_source_is_a_parse_error_naming_the_key_and_the_choices() {
        assert!(parse("source = \"sim-points\"").unwrap().is_sim());
        let e = parse("source = \"webcam\"").unwrap_err();
        assert!(
            e.contains("source = \"webcam\"")
                && [
                    "sim-points",
                    "sim-image",
                    "files",
                    "video",
                    "v4l2",
                    "genicam"
                ]
                .iter()
                .all(|s| e.contains(&format!("`{s}`"))),
            "{e}"
        );
    }

    #[test]
    fn the_true_hand_eye_is_the_shared_section() {
        let bad = "source = \"sim-points\"\n[sim_points.hand_eye]\n\
                   rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0]]\n";
        let e = parse(bad).unwrap_err();
        assert!(e.contains("`sim_points.hand_eye.rotation`"), "{e}");
        // The keys before the shared section are refused by name.
        let old = "source = \"sim-points\"\n[sim_points]\nhand_eye_orthonormal_tolerance = 0.1\n";
        let e = parse(old).unwrap_err();
        assert!(e.contains("hand_eye_orthonormal_tolerance"), "{e}");
    }

    #[test]
    fn aruco_needs_a_known_dictionary_and_ids_in_it_and_refuses_rectangle_keys() {
        let base = "source = \"sim-points\"\n[detector]\n";
        let ok = parse(&format!(
            "{base}kind = \"aruco\"\ndictionary = \"apriltag_36h11\"\nmarker_ids = [0, 586]\n"
        ))
        .unwrap();
        let m = ok.markers.expect("markers");
        assert_eq!(
            (m.dictionary.name(), m.ids()),
            ("apriltag_36h11", &[0, 586][..])
        );
        assert!(matches!(ok.detector_kind(), DetectorKind::Aruco(_)));
        assert!(matches!(
            parse(base).unwrap().detector_kind(),
            DetectorKind::Rectangle(_)
        ));
        for (extra, key, allowed) in [
            (
                "dictionary = \"aruco_4x4\"\nmarker_ids = [0]",
                "detector.dictionary",
                "aruco_6x6_250",
            ),
            ("marker_ids = [0]", "detector.dictionary", "apriltag_36h11"),
            (
                "dictionary = \"aruco_4x4_50\"\nmarker_ids = [50]",
                "detector.marker_ids",
                "[0, 49]",
            ),
            (
                "dictionary = \"aruco_4x4_50\"\nmarker_ids = [1, 1]",
                "detector.marker_ids",
                "distinct",
            ),
            (
                "dictionary = \"aruco_4x4_50\"",
                "detector.marker_ids",
                "1 to 4",
            ),
            (
                "dictionary = \"aruco_4x4_50\"\nmarker_ids = [0, 1, 2, 3, 4]",
                "detector.marker_ids",
                "1 to 4",
            ),
            (
                "dictionary = \"aruco_4x4_50\"\nmarker_ids = [0]\nfirst_stage = \"roi\"",
                "detector.first_stage",
                "rectangle",
            ),
            (
                "dictionary = \"aruco_4x4_50\"\nmarker_ids = [0]\ndesired_features = [[0.0, 0.0]]",
                "detector.desired_features",
                "4",
            ),
        ] {
            let e = parse(&format!("{base}kind = \"aruco\"\n{extra}\n")).unwrap_err();
            assert!(
                e.contains(&format!("`{key}`")) && e.contains(allowed),
                "{extra}: {e}"
            );
        }
        let e = parse(&format!("{base}marker_ids = [0]\n")).unwrap_err();
        assert!(
            e.contains("`detector.marker_ids`") && e.contains("aruco"),
            "{e}"
        );
    }

    #[test]
    fn sim_image_renders_a_marker_of_a_known_dictionary() {
        let base = "source = \"sim-image\"\n[sim_image.marker]\n";
        let s = parse(&format!("{base}dictionary = \"aruco_6x6_250\"\nid = 249\n")).unwrap();
        match s.source {
            SourceSettings::SimImage(c) => {
                assert_eq!(
                    c.marker.map(|(d, id)| (d.name(), id)),
                    Some(("aruco_6x6_250", 249))
                );
            }
            other => panic!("{other:?}"),
        }
        let e = parse(&format!("{base}dictionary = \"aruco_6x6_250\"\nid = 250\n")).unwrap_err();
        assert!(
            e.contains("`sim_image.marker.id`") && e.contains("[0, 249]"),
            "{e}"
        );
        let e = parse(&format!("{base}dictionary = \"qr\"\nid = 0\n")).unwrap_err();
        assert!(e.contains("`sim_image.marker.dictionary`"), "{e}");
    }
}
