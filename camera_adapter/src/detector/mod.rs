//! Corner detectors: the rectangle pattern's four corners ([`Detector`], `kind = "rectangle"`)
//! and fiducial markers' corners ([`aruco::MarkerDetector`], `kind = "aruco"`); both give
//! [`Features`] to the image sources.
//!
//! The rectangle pipeline (see docs/DETECTOR.md):
//! 1. tracking: with the previous corners, refit the four sides directly from edge profiles
//!    around the previous quad (a narrow band, the tightest ROI);
//! 2. else a coarse search in the padded bounding box of the previous corners, else the full
//!    frame: area-downscale, threshold (Otsu or adaptive), `findContours`, `approxPolyDP` to
//!    one convex quadrilateral, `cornerSubPix` at full resolution;
//! 3. sub-pixel refinement: straight-line fits of edge points in the undistorted image,
//!    intersected, then a local check of every corner;
//! 4. ordering, and `undistortPoints` to normalized coordinates.
//!
//! Nothing is guessed: a corner that fails its checks is reported invalid (NaN coordinates).

pub mod aruco;
mod detect_line;
mod refine;

pub use detect_line::{DetectLine, LineStatus};

use nalgebra::Vector2;
use opencv::core::{
    self, CV_8UC1, Mat, MatTraitConst, MatTraitConstManual, Point, Point2f, Rect, Size,
    TermCriteria, ToInputArray, Vec4i, Vector,
};
use opencv::imgproc;
use refine::{EdgeParams, Lens, PassSpec, Scratch, SideFit};
use servo::MAX_POINTS;
use servo::camera::{Distortion, Intrinsics};

type V2 = Vector2<f64>;

/// Errors: bad input or configuration, or an OpenCV failure. A missing pattern is not an
/// error but [`Status::Lost`].
#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    #[error("invalid detector configuration: {0}")]
    InvalidConfig(&'static str),
    #[error("unsupported image: {0}")]
    InvalidImage(String),
    #[error("image is {got_w}x{got_h} but the intrinsics are for {want_w}x{want_h}")]
    SizeMismatch {
        got_w: i32,
        got_h: i32,
        want_w: u32,
        want_h: u32,
    },
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
}

/// Binarisation of the coarse image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ThresholdMode {
    /// Global Otsu threshold (on the searched region only).
    Otsu,
    /// Mean-C adaptive threshold; `block_size` (odd, ≥ 3) in coarse pixels, `c` grey levels.
    Adaptive { block_size: i32, c: f64 },
}

/// Detector settings; [`Default`] suits the paper's camera and a blur σ ≈ 1.5 px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectorConfig {
    pub threshold: ThresholdMode,
    /// Coarse search at 1/2^levels resolution (0..=3).
    pub coarse_levels: u32,
    /// Expected optics blur σ (px): sets the cornerSubPix window and the profile lengths.
    pub blur_sigma_px: f64,
    /// Corners closer than this to the image border are invalid; quads whose contour comes
    /// this close to the searched region's border are rejected.
    pub border_margin_px: f64,
    /// Plausible pattern area, px² and fraction of the image. The default minimum, a
    /// 141 px square, is the 0.3 × 0.2 m pattern at ~4 m; it keeps small dark clutter out.
    pub min_area_px: f64,
    pub max_area_frac: f64,
    /// Tracking ROI: bounding box of the previous corners padded by this many px plus
    /// `roi_pad_frac` of its size.
    pub roi_pad_px: f64,
    pub roi_pad_frac: f64,
    /// Largest per-frame corner motion the edge-band tracker searches for (px).
    pub track_search_px: f64,
    /// The first stage tried when the previous corners are known; the later stages are its
    /// fallbacks (`Track` → `Roi` → `FullFrame`). `Roi` skips the edge band and `FullFrame`
    /// searches every frame from scratch: slower, but nothing depends on the last frame.
    pub first_stage: SearchMode,
    /// Minimum dark/bright contrast of an edge profile (grey levels).
    pub min_contrast: f64,
    /// cornerSubPix half window; `None` derives it from the blur.
    pub subpix_half_window: Option<i32>,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            threshold: ThresholdMode::Otsu,
            coarse_levels: 2,
            blur_sigma_px: 1.5,
            border_margin_px: 5.0,
            min_area_px: 20000.0,
            max_area_frac: 0.95,
            roi_pad_px: 40.0,
            roi_pad_frac: 0.15,
            track_search_px: 12.0,
            first_stage: SearchMode::Track,
            min_contrast: 30.0,
            subpix_half_window: None,
        }
    }
}

impl DetectorConfig {
    fn validate(&self) -> Result<(), DetectorError> {
        let finite = [
            self.blur_sigma_px,
            self.border_margin_px,
            self.min_area_px,
            self.max_area_frac,
            self.roi_pad_px,
            self.roi_pad_frac,
            self.track_search_px,
            self.min_contrast,
        ];
        if finite.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(DetectorError::InvalidConfig(
                "numeric settings must be finite and >= 0",
            ));
        }
        if self.coarse_levels > 3 {
            return Err(DetectorError::InvalidConfig("coarse_levels must be 0..=3"));
        }
        if self.blur_sigma_px > 10.0 {
            return Err(DetectorError::InvalidConfig("blur_sigma_px must be <= 10"));
        }
        if self.max_area_frac > 1.0 || self.max_area_frac <= 0.0 {
            return Err(DetectorError::InvalidConfig(
                "max_area_frac must be in (0, 1]",
            ));
        }
        if let ThresholdMode::Adaptive { block_size, c } = self.threshold
            && (block_size < 3 || block_size % 2 == 0 || !c.is_finite())
        {
            return Err(DetectorError::InvalidConfig(
                "adaptive block_size must be odd and >= 3",
            ));
        }
        if let Some(w) = self.subpix_half_window
            && !(2..=30).contains(&w)
        {
            return Err(DetectorError::InvalidConfig(
                "subpix_half_window must be in 2..=30",
            ));
        }
        Ok(())
    }
}

/// Outcome of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// All four corners found and verified.
    Ok,
    /// The quad was found but some corners failed verification (occluded, at the border).
    Partial,
    /// No pattern.
    Lost,
}

/// Which stage produced the result, in the order they are tried (`Ord` follows it). Also
/// `detector.first_stage` in camera.toml: `"track"`, `"roi"`, `"full-frame"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SearchMode {
    /// Edge band around the previous corners.
    Track,
    /// Padded bounding box of the previous corners.
    Roi,
    FullFrame,
}

/// Detected features. Invalid corners hold NaN in both coordinate arrays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub status: Status,
    /// Distorted pixel coordinates, in the chosen order.
    pub corners_px: [V2; 4],
    /// Undistorted normalized coordinates (`cv::undistortPoints`).
    pub normalized: [V2; 4],
    pub valid: [bool; 4],
    pub mode: SearchMode,
}

impl Detection {
    fn lost(mode: SearchMode) -> Self {
        let nan = V2::new(f64::NAN, f64::NAN);
        Self {
            status: Status::Lost,
            corners_px: [nan; 4],
            normalized: [nan; 4],
            valid: [false; 4],
            mode,
        }
    }

    pub fn valid_count(&self) -> usize {
        self.valid.iter().filter(|&&v| v).count()
    }
}

/// Packed grey rows borrowed for one detection: `width × height` bytes, row after row.
#[derive(Debug, Clone, Copy)]
pub struct GrayView<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
}

/// Optional per-frame knowledge.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Hints {
    /// Previous frame's corners (pixels): enables tracking and the ROI search, and orders the
    /// output unless `order_reference` is given.
    pub previous: Option<[V2; 4]>,
    /// Corners (pixels) whose order the output must follow, e.g. the desired features.
    pub order_reference: Option<[V2; 4]>,
}

/// A candidate quad from the coarse search, full-resolution pixels, clockwise.
struct Candidate {
    corners: [V2; 4],
    area: f64,
}

/// OpenCV buffers of the coarse search, reused across frames.
struct CvBuffers {
    small: Mat,
    binary: Mat,
    contours: Vector<Vector<Point>>,
    hierarchy: Vector<Vec4i>,
    approx: Vector<Point>,
    subpix: Vector<Point2f>,
}

/// The detector; holds its OpenCV buffers so steady-state frames reuse them.
pub struct Detector {
    config: DetectorConfig,
    lens: Lens,
    cv: CvBuffers,
    /// Copy of a non-contiguous input.
    contiguous: Mat,
    /// The coarse search's candidates (reused).
    cands: Vec<Candidate>,
    scratch: Scratch,
    last: Option<[V2; 4]>,
    reference: Option<[V2; 4]>,
}

ipc_types::debug_fields!(Detector { config, lens, last });

/// The best result so far: corners (clockwise, distorted px), validity, stage.
type Found = ([V2; 4], [bool; 4], SearchMode);

fn count(v: [bool; 4]) -> usize {
    v.iter().filter(|&&x| x).count()
}

/// Keeps the result with most valid corners; true once all four are.
fn keep(best: &mut Option<Found>, found: Found) -> bool {
    let n = count(found.1);
    if best.as_ref().is_none_or(|b| count(b.1) < n) {
        *best = Some(found);
    }
    n == 4
}

impl Detector {
    pub fn new(
        intrinsics: Intrinsics,
        distortion: Distortion,
        config: DetectorConfig,
    ) -> Result<Self, DetectorError> {
        config.validate()?;
        Ok(Self {
            config,
            lens: Lens::new(intrinsics, distortion)?,
            cv: CvBuffers {
                small: Mat::default(),
                binary: Mat::default(),
                contours: Vector::new(),
                hierarchy: Vector::new(),
                approx: Vector::new(),
                subpix: Vector::new(),
            },
            contiguous: Mat::default(),
            cands: Vec::new(),
            scratch: Scratch::default(),
            last: None,
            reference: None,
        })
    }

    pub fn config(&self) -> &DetectorConfig {
        &self.config
    }

    /// Sets (or clears) the order reference [`Detector::track`] uses, e.g. the desired
    /// features in pixels. Without it, `track` orders by the previous frame.
    pub fn set_order_reference(&mut self, reference: Option<[V2; 4]>) {
        self.reference = reference;
    }

    /// Forgets the tracked corners.
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// The corners `track` will start from.
    pub fn tracked(&self) -> Option<[V2; 4]> {
        self.last
    }

    /// Full-frame detection with the default order (no tracking state used or changed).
    pub fn detect(
        &mut self,
        image: &(impl MatTraitConst + ToInputArray),
    ) -> Result<Detection, DetectorError> {
        self.detect_with(image, &Hints::default())
    }

    /// Closed-loop use: tracks from the last `Ok` frame and keeps the order stable.
    pub fn track(
        &mut self,
        image: &(impl MatTraitConst + ToInputArray),
    ) -> Result<Detection, DetectorError> {
        let det = self.detect_with(image, &self.tracking_hints())?;
        Ok(self.remember(det))
    }

    /// What tracking starts from: the last `Ok` corners, ordered like the reference.
    fn tracking_hints(&self) -> Hints {
        Hints {
            previous: self.last,
            order_reference: self.reference.or(self.last),
        }
    }

    /// Keeps an `Ok` detection's corners for the next tracked frame.
    fn remember(&mut self, det: Detection) -> Detection {
        if det.status == Status::Ok {
            self.last = Some(det.corners_px);
        }
        det
    }

    /// Detection with explicit hints.
    pub fn detect_with(
        &mut self,
        image: &(impl MatTraitConst + ToInputArray),
        hints: &Hints,
    ) -> Result<Detection, DetectorError> {
        check_image(image, &self.lens.intrinsics)?;
        let (w, h) = (image.cols() as usize, image.rows() as usize);
        let view = |data| GrayView {
            data,
            width: w,
            height: h,
        };
        if image.is_continuous() {
            return self.detect_in(view(image.data_bytes()?), Some(image), hints);
        }
        // A non-contiguous Mat (a ROI view) is copied once into the reused buffer.
        let mut contiguous = std::mem::take(&mut self.contiguous);
        image.copy_to(&mut contiguous)?;
        let det = match contiguous.data_bytes() {
            Ok(data) => self.detect_in(view(data), Some(&contiguous), hints),
            Err(e) => Err(e.into()),
        };
        self.contiguous = contiguous;
        det
    }

    /// [`Detector::track`] on packed grey rows (`width × height` bytes of the intrinsics'
    /// size), e.g. a loaned sample. A frame the edge-band tracking answers makes no OpenCV
    /// call and no allocation; only a coarse search wraps the bytes in a `Mat`.
    pub fn track_view(&mut self, view: GrayView<'_>) -> Result<Detection, DetectorError> {
        check_view(&view, &self.lens.intrinsics)?;
        let det = self.detect_in(view, None::<&Mat>, &self.tracking_hints())?;
        Ok(self.remember(det))
    }

    /// The stages on checked pixels; `image`: the same pixels as a `Mat` if the caller has
    /// one, else a header over `view` is made when a coarse search needs OpenCV.
    fn detect_in(
        &mut self,
        view: GrayView<'_>,
        image: Option<&(impl MatTraitConst + ToInputArray)>,
        hints: &Hints,
    ) -> Result<Detection, DetectorError> {
        let (w, h) = (view.width as i32, view.height as i32);
        let finite4 = |c: &[V2; 4]| c.iter().all(|p| p.x.is_finite() && p.y.is_finite());
        let previous = hints.previous.filter(finite4);
        let order_ref = hints.order_reference.filter(finite4).or(previous);

        let Self {
            config,
            lens,
            cv,
            scratch,
            cands,
            ..
        } = self;
        let search = Search {
            view,
            lens,
            config,
            params: EdgeParams {
                sigma: config.blur_sigma_px,
                min_contrast: config.min_contrast as f32,
            },
        };
        let mut best: Option<Found> = None;
        let mut done = false;
        // The tracking stages need the previous corners and may be configured away.
        let first_stage = config.first_stage;
        let previous_for = |stage: SearchMode| previous.filter(|_| first_stage <= stage);
        if let Some(prev) = previous_for(SearchMode::Track) {
            let seeds = order_cw(prev);
            if let Some((c, v)) = search.refine_quad(seeds, config.track_search_px, scratch) {
                done = keep(&mut best, (c, v, SearchMode::Track));
            }
        }
        if !done {
            let roi_prev = previous_for(SearchMode::Roi);
            if let Some(image) = image {
                search.coarse(cv, image, roi_prev, cands, scratch, &mut best)?;
            } else {
                let header = Mat::new_rows_cols_with_data(h, w, view.data)?;
                search.coarse(cv, &header, roi_prev, cands, scratch, &mut best)?;
            }
        }
        let Some((corners, valid, mode)) = best else {
            let mode = if previous_for(SearchMode::Roi).is_some() {
                SearchMode::Roi
            } else {
                SearchMode::FullFrame
            };
            return Ok(Detection::lost(mode));
        };
        Ok(self.finish(corners, valid, mode, order_ref))
    }

    /// Orders, undistorts, and blanks invalid corners.
    fn finish(
        &self,
        corners: [V2; 4],
        valid: [bool; 4],
        mode: SearchMode,
        order_ref: Option<[V2; 4]>,
    ) -> Detection {
        let r = match order_ref {
            Some(reference) => best_rotation(&corners, &reference),
            None => top_left_index(&corners),
        };
        let corners: [V2; 4] = std::array::from_fn(|i| corners[(i + r) % 4]);
        let mut valid: [bool; 4] = std::array::from_fn(|i| valid[(i + r) % 4]);
        let nan = V2::new(f64::NAN, f64::NAN);
        let mut normalized = [nan; 4];
        let mut px = [nan; 4];
        for i in 0..4 {
            let n = self.lens.normalized(corners[i]);
            // A corner the lens model gives no finite point for is not reported.
            valid[i] &= n.x.is_finite() && n.y.is_finite();
            if valid[i] {
                normalized[i] = n;
                px[i] = corners[i];
            }
        }
        let status = match count(valid) {
            4 => Status::Ok,
            0 => Status::Lost,
            _ => Status::Partial,
        };
        Detection {
            status,
            corners_px: px,
            normalized,
            valid,
            mode,
        }
    }
}

/// A view of the intrinsics' size whose bytes are all there.
fn check_view(view: &GrayView<'_>, intr: &Intrinsics) -> Result<(), DetectorError> {
    let (w, h) = (view.width, view.height);
    if w as u64 != u64::from(intr.width) || h as u64 != u64::from(intr.height) {
        return Err(DetectorError::SizeMismatch {
            got_w: i32::try_from(w).unwrap_or(i32::MAX),
            got_h: i32::try_from(h).unwrap_or(i32::MAX),
            want_w: intr.width,
            want_h: intr.height,
        });
    }
    if view.data.len() != w * h {
        return Err(DetectorError::InvalidImage(format!(
            "{} bytes for a {w}x{h} image",
            view.data.len()
        )));
    }
    if w < 64 || h < 64 {
        return Err(DetectorError::InvalidImage(format!(
            "image {w}x{h} is too small"
        )));
    }
    Ok(())
}

/// A non-empty 2-D `CV_8UC1` image of the intrinsics' size.
fn check_image(image: &impl MatTraitConst, intr: &Intrinsics) -> Result<(), DetectorError> {
    if image.empty() || image.typ() != CV_8UC1 || image.dims() != 2 {
        return Err(DetectorError::InvalidImage(format!(
            "need a non-empty 2-D CV_8UC1 image, got type {} dims {}",
            image.typ(),
            image.dims()
        )));
    }
    let (w, h) = (image.cols(), image.rows());
    if i64::from(w) != i64::from(intr.width) || i64::from(h) != i64::from(intr.height) {
        return Err(DetectorError::SizeMismatch {
            got_w: w,
            got_h: h,
            want_w: intr.width,
            want_h: intr.height,
        });
    }
    if w < 64 || h < 64 {
        return Err(DetectorError::InvalidImage(format!(
            "image {w}x{h} is too small"
        )));
    }
    Ok(())
}

/// Which configured markers a [`Features`] found (`kind = "aruco"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MarkerIds {
    /// The configured ids (`marker_ids`), first `count` entries.
    pub ids: [u32; aruco::MAX_MARKERS],
    pub found: [bool; aruco::MAX_MARKERS],
    pub count: usize,
}

impl MarkerIds {
    /// The ids found, in `marker_ids` order.
    pub fn found_ids(&self) -> impl Iterator<Item = u32> + '_ {
        (0..self.count.min(aruco::MAX_MARKERS))
            .filter(|&k| self.found[k])
            .map(|k| self.ids[k])
    }
}

/// Any detector's output: `point_count` points in feature order (the rectangle: its four
/// corners; markers: four per configured marker, in `marker_ids` order). Invalid points hold
/// NaN in both coordinate arrays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Features {
    pub status: Status,
    pub point_count: usize,
    /// Distorted pixel coordinates.
    pub corners_px: [V2; MAX_POINTS],
    /// Undistorted normalized coordinates (`cv::undistortPoints`).
    pub normalized: [V2; MAX_POINTS],
    pub valid: [bool; MAX_POINTS],
    pub mode: SearchMode,
    /// Markers only: which configured markers were found.
    pub markers: Option<MarkerIds>,
}

impl Features {
    fn lost(point_count: usize, mode: SearchMode) -> Self {
        let nan = V2::new(f64::NAN, f64::NAN);
        Self {
            status: Status::Lost,
            point_count,
            corners_px: [nan; MAX_POINTS],
            normalized: [nan; MAX_POINTS],
            valid: [false; MAX_POINTS],
            mode,
            markers: None,
        }
    }

    pub fn valid_count(&self) -> usize {
        self.valid[..self.point_count]
            .iter()
            .filter(|&&v| v)
            .count()
    }
}

impl From<&Detection> for Features {
    fn from(d: &Detection) -> Self {
        let mut f = Self::lost(4, d.mode);
        f.status = d.status;
        f.corners_px[..4].copy_from_slice(&d.corners_px);
        f.normalized[..4].copy_from_slice(&d.normalized);
        f.valid[..4].copy_from_slice(&d.valid);
        f
    }
}

/// Shoelace sum; positive for clockwise order in y-down image coordinates.
/// `cornerSubPix` of four coarse corners in a `2·half_win + 1` window (`buf`: its reused
/// point buffer). A corner it moved off the window or to a non-finite place (it can wander
/// off a blunt or occluded corner) keeps its coarse position.
fn subpix_seeds(
    image: &(impl MatTraitConst + ToInputArray),
    buf: &mut Vector<Point2f>,
    coarse: [V2; 4],
    half_win: i32,
) -> Result<[V2; 4], DetectorError> {
    buf.clear();
    for c in &coarse {
        buf.push(Point2f::new(c.x as f32, c.y as f32));
    }
    imgproc::corner_sub_pix(
        image,
        buf,
        Size::new(half_win, half_win),
        Size::new(-1, -1),
        TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 30, 0.01)?,
    )?;
    let mut seeds = coarse;
    for (s, p) in seeds.iter_mut().zip(buf.iter()) {
        let q = V2::new(f64::from(p.x), f64::from(p.y));
        if q.x.is_finite() && q.y.is_finite() && (q - *s).norm() <= f64::from(half_win) {
            *s = q;
        }
    }
    Ok(seeds)
}

fn signed_area2(c: &[V2; 4]) -> f64 {
    (0..4)
        .map(|i| c[i].x * c[(i + 1) % 4].y - c[(i + 1) % 4].x * c[i].y)
        .sum()
}

/// The same cycle, made clockwise as seen in the image.
fn order_cw(c: [V2; 4]) -> [V2; 4] {
    if signed_area2(&c) < 0.0 {
        [c[0], c[3], c[2], c[1]]
    } else {
        c
    }
}

/// Rotation `r` (output i = input (i + r) % 4) minimizing the total distance to `reference`.
/// Only cyclic rotations: the orientation (clockwise) is kept.
fn best_rotation(c: &[V2; 4], reference: &[V2; 4]) -> usize {
    (0..4)
        .map(|r| {
            (
                r,
                (0..4)
                    .map(|i| (c[(i + r) % 4] - reference[i]).norm())
                    .sum::<f64>(),
            )
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(0, |(r, _)| r)
}

/// Index of the corner nearest the image origin (top-left).
fn top_left_index(c: &[V2; 4]) -> usize {
    (0..4)
        .min_by(|&a, &b| c[a].norm_squared().total_cmp(&c[b].norm_squared()))
        .unwrap_or(0)
}

/// The bounding box of `points` (its smallest and largest corner); `None` for no point.
pub(crate) fn bounds(points: &[V2]) -> Option<(V2, V2)> {
    let (first, rest) = points.split_first()?;
    Some(
        rest.iter()
            .fold((*first, *first), |(lo, hi), p| (lo.inf(p), hi.sup(p))),
    )
}

/// Padded bounding box of `prev`, clamped to the image; `None` if it leaves nothing.
fn roi_rect(config: &DetectorConfig, prev: &[V2; 4], w: i32, h: i32) -> Option<Rect> {
    let (lo, hi) = bounds(prev)?;
    let ([x0, y0], [x1, y1]) = (lo.into(), hi.into());
    let pad_x = config.roi_pad_px + config.roi_pad_frac * (x1 - x0);
    let pad_y = config.roi_pad_px + config.roi_pad_frac * (y1 - y0);
    let l = (x0 - pad_x).floor().clamp(0.0, f64::from(w)) as i32;
    let t = (y0 - pad_y).floor().clamp(0.0, f64::from(h)) as i32;
    let r = (x1 + pad_x).ceil().clamp(0.0, f64::from(w)) as i32;
    let b = (y1 + pad_y).ceil().clamp(0.0, f64::from(h)) as i32;
    (r - l >= 32 && b - t >= 32).then(|| Rect::new(l, t, r - l, b - t))
}

/// Coarse search in `roi`: candidates sorted best first, into `out` (reused).
fn search_coarse(
    config: &DetectorConfig,
    cv: &mut CvBuffers,
    image: &(impl MatTraitConst + ToInputArray),
    roi: Rect,
    previous: Option<&[V2; 4]>,
    out: &mut Vec<Candidate>,
) -> Result<(), DetectorError> {
    out.clear();
    let f = 1i32 << config.coarse_levels;
    // A multiple of the factor keeps INTER_AREA on its fast integer path.
    let (cw, ch) = (roi.width / f, roi.height / f);
    if cw < 16 || ch < 16 {
        return Ok(());
    }
    let sub = Mat::roi(image, Rect::new(roi.x, roi.y, cw * f, ch * f))?;
    if f > 1 {
        imgproc::resize(
            &sub,
            &mut cv.small,
            Size::new(cw, ch),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )?;
    } else {
        sub.copy_to(&mut cv.small)?;
    }
    match config.threshold {
        ThresholdMode::Otsu => {
            imgproc::threshold(
                &cv.small,
                &mut cv.binary,
                0.0,
                255.0,
                imgproc::THRESH_BINARY_INV | imgproc::THRESH_OTSU,
            )?;
        }
        ThresholdMode::Adaptive { block_size, c } => {
            let bs = block_size.min((cw.min(ch) - 1) | 1).max(3);
            imgproc::adaptive_threshold(
                &cv.small,
                &mut cv.binary,
                255.0,
                imgproc::ADAPTIVE_THRESH_MEAN_C,
                imgproc::THRESH_BINARY_INV,
                bs,
                c,
            )?;
        }
    }
    imgproc::find_contours_with_hierarchy(
        &cv.binary,
        &mut cv.contours,
        &mut cv.hierarchy,
        imgproc::RETR_CCOMP,
        imgproc::CHAIN_APPROX_SIMPLE,
        Point::default(),
    )?;
    let fs = f64::from(f);
    let margin = ((config.border_margin_px / fs).ceil() as i32).max(1);
    let total_area = f64::from(image.cols()) * f64::from(image.rows());
    for (i, contour) in cv.contours.iter().enumerate() {
        // Outer boundaries of dark blobs only (holes have a parent in RETR_CCOMP).
        let Ok(hier) = cv.hierarchy.get(i) else {
            continue;
        };
        if hier[3] >= 0 || contour.len() < 4 {
            continue;
        }
        let br = imgproc::bounding_rect(&contour)?;
        if br.x < margin
            || br.y < margin
            || br.x + br.width > cw - margin
            || br.y + br.height > ch - margin
        {
            continue;
        }
        let area = imgproc::contour_area(&contour, false)? * fs * fs;
        if area < config.min_area_px || area > config.max_area_frac * total_area {
            continue;
        }
        let perim = imgproc::arc_length(&contour, true)?;
        let mut quad = None;
        for eps in [0.02, 0.035, 0.05] {
            imgproc::approx_poly_dp(&contour, &mut cv.approx, eps * perim, true)?;
            if cv.approx.len() == 4 && imgproc::is_contour_convex(&cv.approx)? {
                quad = Some(cv.approx.clone());
                break;
            }
        }
        let Some(quad) = quad else { continue };
        let qarea = imgproc::contour_area(&quad, false)? * fs * fs;
        // Solid: the blob is its quadrilateral, not a blob with a quad-ish hull.
        if qarea <= 0.0 || !(0.85..=1.15).contains(&(area / qarea)) {
            continue;
        }
        let mut corners = [V2::zeros(); 4];
        for (k, p) in quad.iter().enumerate().take(4) {
            // Centre of coarse pixel k covers full pixels f·k .. f·k + f − 1.
            corners[k] = V2::new(
                f64::from(roi.x) + (f64::from(p.x) + 0.5) * fs - 0.5,
                f64::from(roi.y) + (f64::from(p.y) + 0.5) * fs - 0.5,
            );
        }
        out.push(Candidate {
            corners: order_cw(corners),
            area: qarea,
        });
    }
    match previous {
        Some(prev) => {
            let d = |c: &Candidate| {
                let r = best_rotation(&c.corners, prev);
                (0..4)
                    .map(|i| (c.corners[(i + r) % 4] - prev[i]).norm())
                    .sum::<f64>()
            };
            // Unstable sorts: the stable one takes a heap buffer for more than 20.
            out.sort_unstable_by(|a, b| d(a).total_cmp(&d(b)));
        }
        None => out.sort_unstable_by(|a, b| b.area.total_cmp(&a.area)),
    }
    Ok(())
}

/// What the refinement stages of one `detect` call share: the image, the lens and the
/// settings.
struct Search<'a> {
    view: GrayView<'a>,
    lens: &'a Lens,
    config: &'a DetectorConfig,
    params: EdgeParams,
}

impl Search<'_> {
    /// The coarse stages on the whole `image`: the padded box around `prev` (the previous
    /// corners, if the ROI stage is configured), then the full frame if that found nothing.
    fn coarse(
        &self,
        cv: &mut CvBuffers,
        image: &(impl MatTraitConst + ToInputArray),
        prev: Option<[V2; 4]>,
        cands: &mut Vec<Candidate>,
        scratch: &mut Scratch,
        best: &mut Option<Found>,
    ) -> Result<(), DetectorError> {
        let config = self.config;
        let (w, h) = (image.cols(), image.rows());
        if let Some(prev) = prev
            && let Some(roi) = roi_rect(config, &prev, w, h)
        {
            search_coarse(config, cv, image, roi, Some(&prev), cands)?;
            if self.try_candidates(cv, image, cands, SearchMode::Roi, scratch, best)? {
                return Ok(());
            }
        }
        search_coarse(config, cv, image, Rect::new(0, 0, w, h), None, cands)?;
        self.try_candidates(cv, image, cands, SearchMode::FullFrame, scratch, best)?;
        Ok(())
    }

    /// cornerSubPix then edge refinement of the first few candidates.
    fn try_candidates(
        &self,
        cv: &mut CvBuffers,
        image: &(impl MatTraitConst + ToInputArray),
        cands: &[Candidate],
        mode: SearchMode,
        scratch: &mut Scratch,
        best: &mut Option<Found>,
    ) -> Result<bool, DetectorError> {
        let config = self.config;
        let half_win = config
            .subpix_half_window
            .unwrap_or_else(|| ((3.0 * config.blur_sigma_px + 2.0).ceil() as i32).clamp(3, 12));
        for cand in cands.iter().take(3) {
            let seeds = subpix_seeds(image, &mut cv.subpix, cand.corners, half_win)?;
            // cornerSubPix seeds are within a pixel or so, but a coarse seed it rejected can be
            // off by a couple of coarse pixels at a blurred corner.
            let search = f64::from(1u32 << config.coarse_levels) + 2.0;
            // The highest-ranked candidate that refines at all is the answer, even if only
            // Partial: falling through to a smaller quad that happens to verify fully would swap
            // a partly occluded pattern for a decoy.
            if let Some((c, v)) = self.refine_quad(seeds, search, scratch) {
                return Ok(keep(best, (c, v, mode)));
            }
        }
        Ok(false)
    }

    /// Two-pass side fitting from clockwise seeds (distorted px) searched ±`search` px, then
    /// corner verification. Returns clockwise corners (distorted px) and their validity.
    fn refine_quad(
        &self,
        seeds: [V2; 4],
        search: f64,
        scratch: &mut Scratch,
    ) -> Option<([V2; 4], [bool; 4])> {
        let Self {
            view,
            lens,
            config,
            params,
        } = self;
        let blur_reach = 3.0 * params.sigma + 3.0;
        let mut ideal = seeds.map(|p| lens.undistort_px(p));
        let mut sides: [Option<SideFit>; 4] = [None, None, None, None];
        // Pass 1 only has to find each line near the seeds (sparse, single-tap, long profiles);
        // pass 2 measures it (dense, three taps, short profiles centred on pass 1's line).
        let passes = [
            PassSpec {
                half: search + blur_reach,
                fine_half: search + blur_reach,
                step: 1.0,
                max_profiles: 24,
                three_taps: false,
            },
            PassSpec {
                half: blur_reach.max(5.0),
                fine_half: params.sigma + 2.0,
                step: 0.5,
                max_profiles: 48,
                three_taps: true,
            },
        ];
        for (pass, spec) in passes.iter().enumerate() {
            for (s, side) in sides.iter_mut().enumerate() {
                *side = refine::fit_side(
                    view,
                    lens,
                    ideal[s],
                    ideal[(s + 1) % 4],
                    spec,
                    params,
                    scratch,
                );
            }
            let mut next = ideal;
            for (c, n) in next.iter_mut().enumerate() {
                let (Some(a), Some(b)) = (&sides[(c + 3) % 4], &sides[c]) else {
                    // Without both sides this corner cannot be located; first pass gives up.
                    if pass == 0 {
                        return None;
                    }
                    continue;
                };
                if let Some(p) = refine::intersect(a.point, a.dir, b.point, b.dir) {
                    *n = p;
                }
            }
            ideal = next;
        }
        let corners = ideal.map(|q| lens.distort_px(q));
        if signed_area2(&corners) <= 0.0 {
            return None;
        }
        let intr = &lens.intrinsics;
        let mut valid = [false; 4];
        for c in 0..4 {
            let (Some(a), Some(b)) = (&sides[(c + 3) % 4], &sides[c]) else {
                continue;
            };
            let p = corners[c];
            valid[c] = p.x.is_finite()
                && p.y.is_finite()
                && intr.contains(p, config.border_margin_px)
                && (p - seeds[c]).norm() <= 2.0 * search + 4.0
                && refine::verify_corner(
                    view,
                    p,
                    corners[(c + 3) % 4],
                    corners[(c + 1) % 4],
                    a,
                    b,
                    params,
                );
        }
        if count(valid) == 0 {
            return None;
        }
        Some((corners, valid))
    }
}
