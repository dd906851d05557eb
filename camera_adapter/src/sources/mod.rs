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
use opencv::prelude::MatTraitConstManual;
use servo::camera::{Distortion, Intrinsics};
use tracing::debug_span;

use crate::detector::aruco::{MarkerConfig, MarkerDetector};
use crate::detector::{Detector, DetectorConfig, DetectorError, Features, GrayView, Status};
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

/// The corner detector with its order reference, a grey-conversion buffer and where the
/// captured images go.
pub struct ImagePipeline {
    detector: AnyDetector,
    intrinsics: Intrinsics,
    gray: Mat,
    last: Option<DetectionTiming>,
    /// Where every image [`ImagePipeline::capture_frame`] detects in is captured
    /// (`[image_stream]`).
    sink: Option<Box<dyn ImageSink>>,
    /// The image memory when no sink lends any (reused: allocated once).
    own: Vec<u8>,
}

ipc_types::debug_fields!(ImagePipeline { detector });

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
            own: Vec::new(),
        })
    }

    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }

    /// Captures every image [`ImagePipeline::capture_frame`] and [`ImagePipeline::frame`]
    /// detect in into `sink`.
    pub fn set_sink(&mut self, sink: Box<dyn ImageSink>) {
        self.sink = Some(sink);
    }

    /// The sink [`ImagePipeline::set_sink`] gave.
    pub fn sink(&mut self) -> Option<&mut dyn ImageSink> {
        self.sink.as_deref_mut().map(|s| s as &mut dyn ImageSink)
    }

    /// The timing of the last successful detection.
    pub fn last_detection(&self) -> Option<DetectionTiming> {
        self.last
    }

    /// `image` as grey, converted into the reused buffer if needed.
    fn detect_on(&mut self, image: &Mat, tracked: bool) -> Result<Features, SourceError> {
        let start_ns = monotonic_ns();
        let det = self.detect_grey(image, tracked);
        self.last = timing(&det, start_ns);
        det
    }

    fn detect_grey(&mut self, image: &Mat, tracked: bool) -> Result<Features, SourceError> {
        let gray = match gray_code(&self.intrinsics, image)? {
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

    /// The frame of one image captured at `capture_ns` after the robot state `latest`
    /// (`robot_state_seq` 0 before the first), tracked from the previous frame. Captures the
    /// grey image into the memory the sink lends (`capture` writes all `width × height`
    /// bytes of the intrinsics' size, rows packed, and returns the capture stamp), or
    /// without a sink into the pipeline's own reused buffer; detects in it there; then
    /// [`ImageSink::filled`].
    pub fn capture_frame(
        &mut self,
        latest: Option<&RobotState>,
        capture: impl FnOnce(&mut [u8]) -> Result<u64, SourceError>,
    ) -> Result<FeatureFrame, SourceError> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let n = w as usize * h as usize;
        let Self {
            detector,
            sink,
            own,
            last,
            ..
        } = self;
        let lent = sink.as_mut().and_then(|s| s.buffer(w, h));
        let (buf, lent) = match lent {
            Some(b) if b.len() == n => (b, true),
            _ => {
                if own.len() != n {
                    own.resize(n, 0);
                }
                (own.as_mut_slice(), false)
            }
        };
        let capture_ns = capture(buf)?;
        let view = GrayView {
            data: buf,
            width: w as usize,
            height: h as usize,
        };
        let frame = tracked_frame(detector, last, view, capture_ns, latest)?;
        if lent && let Some(s) = sink.as_mut() {
            s.filled(capture_ns);
        }
        Ok(frame)
    }

    /// The frame of one image a source captured into memory of its own (a decoded file,
    /// a video frame), at `capture_ns`. A packed grey image without a sink is detected where
    /// it is ([`ImagePipeline::frame_gray`]); otherwise it is copied (converted to grey if it is
    /// colour) once into the sink's memory, or the pipeline's own buffer, and detected there
    /// ([`ImagePipeline::capture_frame`]).
    pub fn frame(
        &mut self,
        image: &(impl MatTraitConst + ToInputArray),
        capture_ns: u64,
        latest: Option<&RobotState>,
    ) -> Result<FeatureFrame, SourceError> {
        let intrinsics = self.intrinsics;
        let code = gray_code(&intrinsics, image)?;
        if self.sink.is_none() && code.is_none() && image.is_continuous() {
            let data = image
                .data_bytes()
                .map_err(|e| SourceError::Decode(format!("image data: {e}")))?;
            // gray_code checked the size against the intrinsics.
            let size = (image.cols() as usize, image.rows() as usize);
            return self.frame_gray(size, data, capture_ns, latest);
        }
        self.capture_frame(latest, |buf| {
            write_grey(&intrinsics, image, buf)?;
            Ok(capture_ns)
        })
    }

    /// [`ImagePipeline::frame`] of packed grey rows (`width × height` bytes, the intrinsics'
    /// size) in a source's own memory, e.g. an Aravis buffer: detected there, or copied once
    /// into the sink's memory and detected in it. No `Mat` is made for a tracked frame.
    pub fn frame_gray(
        &mut self,
        (width, height): (usize, usize),
        data: &[u8],
        capture_ns: u64,
        latest: Option<&RobotState>,
    ) -> Result<FeatureFrame, SourceError> {
        let (w, h) = (
            self.intrinsics.width as usize,
            self.intrinsics.height as usize,
        );
        if (width, height) != (w, h) {
            return Err(SourceError::Decode(format!(
                "image is {width}x{height} but the intrinsics are for {w}x{h}"
            )));
        }
        if data.len() != w * h {
            return Err(SourceError::Decode(format!(
                "{} bytes for a {w}x{h} image",
                data.len()
            )));
        }
        if self.sink.is_some() {
            return self.capture_frame(latest, |buf| {
                buf.copy_from_slice(data);
                Ok(capture_ns)
            });
        }
        let view = GrayView {
            data,
            width: w,
            height: h,
        };
        tracked_frame(&mut self.detector, &mut self.last, view, capture_ns, latest)
    }

    /// Detection of a grey `CV_8UC1` image without any conversion (the renderer's output).
    pub fn track_gray(
        &mut self,
        gray: &(impl MatTraitConst + ToInputArray),
    ) -> Result<Features, SourceError> {
        let _span = debug_span!("detect").entered();
        timed(&mut self.last, || run(&mut self.detector, gray, true))
    }

    /// A single full-frame detection in the detector's default order (no tracking state).
    pub fn detect_once(&mut self, image: &Mat) -> Result<Features, SourceError> {
        self.detect_on(image, false)
    }
}

/// Times a detection and keeps its timing for [`ImagePipeline::last_detection`].
fn timed(
    last: &mut Option<DetectionTiming>,
    detect: impl FnOnce() -> Result<Features, SourceError>,
) -> Result<Features, SourceError> {
    let start_ns = monotonic_ns();
    let det = detect();
    *last = timing(&det, start_ns);
    det
}

fn timing(det: &Result<Features, SourceError>, start_ns: u64) -> Option<DetectionTiming> {
    det.as_ref().ok().map(|d| DetectionTiming {
        mode: d.mode,
        start_ns,
        end_ns: monotonic_ns(),
    })
}

/// Checks a captured 8-bit image (grey, BGR or BGRA) of the intrinsics' size and returns the
/// colour conversion it needs (`None`: already grey).
fn gray_code(
    intrinsics: &Intrinsics,
    image: &impl MatTraitConst,
) -> Result<Option<i32>, SourceError> {
    let (w, h) = (image.cols(), image.rows());
    if image.empty() {
        return Err(SourceError::Decode("empty image".into()));
    }
    let (iw, ih) = (intrinsics.width, intrinsics.height);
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

/// Writes a captured image (grey, BGR or BGRA, of the intrinsics' size) as packed grey rows
/// into `dst`: the one copy (or the colour conversion) between a source's own buffer and the
/// image sink's memory.
fn write_grey(
    intrinsics: &Intrinsics,
    image: &(impl MatTraitConst + ToInputArray),
    dst: &mut [u8],
) -> Result<(), SourceError> {
    let bad = |e: opencv::Error| SourceError::Decode(format!("image copy: {e}"));
    let code = gray_code(intrinsics, image)?;
    let (rows, cols) = (image.rows(), image.cols());
    let w = usize::try_from(cols).unwrap_or(0);
    if dst.len() != w * usize::try_from(rows).unwrap_or(0) {
        return Err(SourceError::Decode("image memory of the wrong size".into()));
    }
    match code {
        None => {
            // Row by row: a Mat's rows may be padded (a region of a larger buffer).
            for (r, out) in (0..rows).zip(dst.chunks_exact_mut(w)) {
                out.copy_from_slice(image.at_row::<u8>(r).map_err(bad)?);
            }
        }
        Some(code) => {
            let start = dst.as_ptr();
            let mut out = Mat::new_rows_cols_with_data_mut(rows, cols, dst).map_err(bad)?;
            imgproc::cvt_color_def(image, &mut out, code).map_err(bad)?;
            // Converted into `dst`, not into memory OpenCV reallocated.
            if out.data() != start {
                return Err(SourceError::Decode(
                    "grey conversion left the image memory".into(),
                ));
            }
        }
    }
    Ok(())
}

/// The frame of the tracked detection in `view`, captured at `capture_ns` after the robot
/// state `latest` (`robot_state_seq` 0 before the first); its timing kept in `last`.
fn tracked_frame(
    detector: &mut AnyDetector,
    last: &mut Option<DetectionTiming>,
    view: GrayView<'_>,
    capture_ns: u64,
    latest: Option<&RobotState>,
) -> Result<FeatureFrame, SourceError> {
    let det = {
        let _span = debug_span!("detect").entered();
        timed(last, || run_view(detector, view))?
    };
    let robot_state_seq = latest.map_or(0, |s| s.header.seq);
    Ok(frame_from_detection(&det, capture_ns, robot_state_seq))
}

/// One tracked detection in packed grey rows: the rectangle's edge-band tracking reads them
/// directly; the markers (found in the full frame every time) get a `Mat` header over them.
fn run_view(detector: &mut AnyDetector, view: GrayView<'_>) -> Result<Features, SourceError> {
    let err = |e: DetectorError| SourceError::Detector(e.to_string());
    match detector {
        AnyDetector::Rectangle(d) => d.track_view(view).map(|d| Features::from(&d)).map_err(err),
        AnyDetector::Markers(d) => {
            let (rows, cols) = (view.height as i32, view.width as i32);
            let header = Mat::new_rows_cols_with_data(rows, cols, view.data)
                .map_err(|e| SourceError::Detector(format!("image header: {e}")))?;
            d.detect(&header).map_err(err)
        }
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
