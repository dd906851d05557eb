//! Image sources: every one of them produces a grey image and hands it to the same
//! [`Detector`] ([`ImagePipeline`]), so a simulated image and a real camera's frame are
//! treated alike: tracking between frames (`Detector::track`, full-frame fallback), per-corner
//! validity and the `Ok` / `Partial` / `Lost` status come from the detector alone.
//!
//! * [`sim_image::SimImage`] (`source = "sim-image"`): renders the pattern at the camera pose
//!   of the latest RobotState.
//! * [`files::Files`] (`"files"`): a directory or glob of images, replayed.
//! * [`video::Video`] (`"video"`, `"v4l2"`): OpenCV videoio, a video file or a V4L2 device.
//! * `genicam::GenICam` (`"genicam"`, cargo feature `genicam`): GigE Vision / USB3 Vision
//!   through Aravis.

pub mod files;
#[cfg(feature = "genicam")]
pub mod genicam;
pub mod sim_image;
pub mod video;

use ipc_types::{FeatureFrame, FrameStatus, RobotState};
use nalgebra::Vector2;
use opencv::core::{CV_8UC1, CV_8UC3, CV_8UC4, Mat, MatTraitConst, ToInputArray};
use opencv::imgproc;
use servo::camera::{Distortion, Intrinsics};
use tracing::debug_span;

use crate::detector::aruco::{MarkerConfig, MarkerDetector};
use crate::detector::{Detector, DetectorConfig, Features, Status};
use crate::source::{DetectionTiming, ImageSink, SourceError};
use ipc_types::ipc::monotonic_ns;

/// Which detector an image source runs (`[detector] kind`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DetectorKind {
    /// The dark rectangle's four corners.
    Rectangle(DetectorConfig),
    /// Fiducial markers, four corners each.
    Aruco(MarkerConfig),
}

enum AnyDetector {
    Rectangle(Detector),
    Markers(MarkerDetector),
}

impl std::fmt::Debug for AnyDetector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Rectangle(d) => d.fmt(f),
            Self::Markers(d) => d.fmt(f),
        }
    }
}

/// The corner detector with its order reference and a grey-conversion buffer.
pub struct ImagePipeline {
    detector: AnyDetector,
    intrinsics: Intrinsics,
    gray: Mat,
    last: Option<DetectionTiming>,
    /// Gets every image [`ImagePipeline::frame`] detects in (`[image_stream]`).
    sink: Option<Box<dyn ImageSink>>,
}

impl std::fmt::Debug for ImagePipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ImagePipeline")
            .field("detector", &self.detector)
            .finish_non_exhaustive()
    }
}

/// The distorted pixel positions of normalized (undistorted) features: the detector's order
/// reference for a desired-features set (eq 14, then eq 1).
pub fn features_to_pixels(
    intrinsics: &Intrinsics,
    distortion: &Distortion,
    features: &[[f64; 2]; 4],
) -> [Vector2<f64>; 4] {
    features.map(|f| intrinsics.to_pixel(distortion.distort(Vector2::new(f[0], f[1]))))
}

impl ImagePipeline {
    /// `order_reference` (pixels, the rectangle only): the output order follows it (the
    /// desired features, so point i pairs with desired point i); `None` keeps the detector's
    /// default order (first corner nearest the image's top-left, then clockwise) and then the
    /// previous frame's. Markers fix their own order (`marker_ids`, each TL, TR, BR, BL).
    pub fn new(
        intrinsics: Intrinsics,
        distortion: Distortion,
        kind: DetectorKind,
        order_reference: Option<[Vector2<f64>; 4]>,
    ) -> Result<Self, SourceError> {
        let err = |e: crate::detector::DetectorError| SourceError::Detector(e.to_string());
        let detector = match kind {
            DetectorKind::Rectangle(config) => {
                let mut d = Detector::new(intrinsics, distortion, config).map_err(err)?;
                d.set_order_reference(order_reference);
                AnyDetector::Rectangle(d)
            }
            DetectorKind::Aruco(config) => AnyDetector::Markers(
                MarkerDetector::new(intrinsics, distortion, config).map_err(err)?,
            ),
        };
        Ok(Self {
            detector,
            intrinsics,
            gray: Mat::default(),
            last: None,
            sink: None,
        })
    }

    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }

    /// Checks a captured 8-bit image (grey, BGR or BGRA) and returns the colour conversion
    /// it needs (`None`: already grey).
    fn gray_code(&self, image: &Mat) -> Result<Option<i32>, SourceError> {
        let (w, h) = (image.cols(), image.rows());
        if image.empty() {
            return Err(SourceError::Decode("empty image".into()));
        }
        let (iw, ih) = (self.intrinsics.width, self.intrinsics.height);
        if i64::from(w) != i64::from(iw) || i64::from(h) != i64::from(ih) {
            return Err(SourceError::Decode(format!(
                "image is {w}x{h} but the intrinsics are for {iw}x{ih}"
            )));
        }
        match image.typ() {
            CV_8UC1 => Ok(None),
            CV_8UC3 => Ok(Some(imgproc::COLOR_BGR2GRAY)),
            CV_8UC4 => Ok(Some(imgproc::COLOR_BGRA2GRAY)),
            t => Err(SourceError::Decode(format!(
                "unsupported pixel type {t} (need 8-bit grey, BGR or BGRA)"
            ))),
        }
    }

    /// Hands every image [`ImagePipeline::frame`] detects in to `sink`.
    pub fn set_sink(&mut self, sink: Box<dyn ImageSink>) {
        self.sink = Some(sink);
    }

    /// The timing of the last successful detection.
    pub fn last_detection(&self) -> Option<DetectionTiming> {
        self.last
    }

    /// Times a detection and keeps its timing for [`ImagePipeline::last_detection`].
    fn timed(
        &mut self,
        detect: impl FnOnce(&mut Self) -> Result<Features, SourceError>,
    ) -> Result<Features, SourceError> {
        let start_ns = monotonic_ns();
        let det = detect(self);
        self.last = det.as_ref().ok().map(|d| DetectionTiming {
            mode: d.mode,
            start_ns,
            end_ns: monotonic_ns(),
        });
        det
    }

    /// `image` as grey, converted into the reused buffer if needed.
    fn detect_on(&mut self, image: &Mat, tracked: bool) -> Result<Features, SourceError> {
        self.timed(|p| p.detect_grey(image, tracked))
    }

    fn detect_grey(&mut self, image: &Mat, tracked: bool) -> Result<Features, SourceError> {
        let gray = match self.gray_code(image)? {
            None => image,
            Some(code) => {
                imgproc::cvt_color_def(image, &mut self.gray, code)
                    .map_err(|e| SourceError::Decode(format!("grey conversion: {e}")))?;
                &self.gray
            }
        };
        run(&mut self.detector, gray, tracked)
    }

    /// Closed-loop detection (tracking from the previous `Ok` frame) of one captured image.
    pub fn track(&mut self, image: &Mat) -> Result<Features, SourceError> {
        let _span = debug_span!("detect").entered();
        self.detect_on(image, true)
    }

    /// The frame of one captured image ([`ImagePipeline::track`]), captured at `capture_ns`
    /// after the robot state `latest` (`robot_state_seq` 0 before the first).
    pub fn frame(
        &mut self,
        image: &Mat,
        capture_ns: u64,
        latest: Option<&RobotState>,
    ) -> Result<FeatureFrame, SourceError> {
        let det = self.track(image)?;
        if self.sink.is_some() {
            // The image the detector ran on: the converted one, or the capture if grey.
            let converted = self.gray_code(image)?.is_some();
            let grey = if converted { &self.gray } else { image };
            if let Some(sink) = self.sink.as_mut() {
                sink.image(grey, capture_ns);
            }
        }
        let robot_state_seq = latest.map_or(0, |s| s.header.seq);
        Ok(frame_from_detection(&det, capture_ns, robot_state_seq))
    }

    /// Detection of a grey `CV_8UC1` image without any conversion (the renderer's output).
    pub fn track_gray(
        &mut self,
        gray: &(impl MatTraitConst + ToInputArray),
    ) -> Result<Features, SourceError> {
        let _span = debug_span!("detect").entered();
        self.timed(|p| run(&mut p.detector, gray, true))
    }

    /// A single full-frame detection in the detector's default order (no tracking state).
    pub fn detect_once(&mut self, image: &Mat) -> Result<Features, SourceError> {
        self.detect_on(image, false)
    }
}

/// One detection; `tracked`: the rectangle tracks from its previous frame (markers are found
/// in the full frame every time).
fn run(
    detector: &mut AnyDetector,
    gray: &(impl MatTraitConst + ToInputArray),
    tracked: bool,
) -> Result<Features, SourceError> {
    let det = match detector {
        AnyDetector::Rectangle(d) if tracked => d.track(gray).map(|d| Features::from(&d)),
        AnyDetector::Rectangle(d) => d.detect(gray).map(|d| Features::from(&d)),
        AnyDetector::Markers(d) => d.detect(gray),
    };
    det.map_err(|e| SourceError::Detector(e.to_string()))
}

/// Fills a FeatureFrame's points and status from a detection; `detect_ns` is now. Invalid
/// corners carry zeros (never NaN: the controller rejects non-finite frames) and `valid = 0`.
pub fn frame_from_detection(det: &Features, capture_ns: u64, robot_state_seq: u64) -> FeatureFrame {
    let n = det.point_count.min(ipc_types::MAX_POINTS);
    let mut f = FeatureFrame {
        capture_ns,
        robot_state_seq,
        // At most MAX_POINTS (16).
        point_count: n as u8,
        ..Default::default()
    };
    for i in 0..n {
        let (px, n) = (det.corners_px[i], det.normalized[i]);
        let finite = [px.x, px.y, n.x, n.y].iter().all(|v| v.is_finite());
        if det.valid[i] && finite {
            f.pixels[i] = [px.x, px.y];
            f.normalized[i] = [n.x, n.y];
            f.valid[i] = 1;
        }
    }
    let valid = f.valid_count();
    f.status = match det.status {
        Status::Ok if valid == n => FrameStatus::Ok,
        Status::Lost => FrameStatus::Lost,
        _ if valid == 0 => FrameStatus::Lost,
        _ => FrameStatus::Partial,
    }
    .as_u8();
    f.detect_ns = monotonic_ns();
    f
}
