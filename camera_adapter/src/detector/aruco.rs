//! Fiducial-marker detector (`[detector] kind = "aruco"`): ArUco / AprilTag markers from
//! OpenCV's predefined dictionaries, found and decoded by OpenCV's aruco module (4.6, the
//! `detectMarkers` API), each configured marker giving its four corners in the marker's own
//! order (top-left, top-right, bottom-right, bottom-left as printed) — so, unlike the
//! rectangle, a marker tells a 180° rotation from none.
//!
//! Pipeline (docs/DETECTOR.md "Fiducial markers"):
//! 1. `detectMarkers` on the image area-downscaled by `2^coarse_levels` (the search and the
//!    decoding; `CORNER_REFINE_SUBPIX` at that scale);
//! 2. each configured id found exactly once: `cornerSubPix` at full resolution (window inside
//!    the marker's black border cell), then the rectangle detector's edge refinement of the
//!    marker's outer square (straight-line fits in the undistorted image, intersected, every
//!    corner checked); a corner that fails the check is invalid;
//! 3. `undistortPoints` to normalized coordinates.
//!
//! An id seen twice in one image is ambiguous and reported as not found, never guessed.

use nalgebra::Vector2;
use opencv::aruco;
use opencv::core::{
    self, Mat, MatTraitConst, MatTraitConstManual, Point2f, Ptr, Rect, Size, ToInputArray, Vector,
};
use opencv::imgproc;
use opencv::prelude::{DetectorParametersTrait, DictionaryTraitConst};
use servo::MAX_POINTS;
use servo::camera::{Distortion, Intrinsics};

use super::GrayView;
use super::refine::{EdgeParams, Lens, Scratch};
use super::{DetectorConfig, DetectorError, Features, MarkerIds, SearchMode, Status};

type V2 = Vector2<f64>;

/// Markers per target: four corners each fill the frame's [`MAX_POINTS`].
pub const MAX_MARKERS: usize = MAX_POINTS / 4;

/// One of OpenCV's predefined dictionaries, by the name camera.toml uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dictionary {
    name: &'static str,
    code: i32,
    len: u32,
}

/// `dictionary = ...` names, OpenCV's `DICT_*` and the number of markers in each.
const DICTIONARIES: [(&str, i32, u32); 21] = [
    ("aruco_4x4_50", aruco::DICT_4X4_50, 50),
    ("aruco_4x4_100", aruco::DICT_4X4_100, 100),
    ("aruco_4x4_250", aruco::DICT_4X4_250, 250),
    ("aruco_4x4_1000", aruco::DICT_4X4_1000, 1000),
    ("aruco_5x5_50", aruco::DICT_5X5_50, 50),
    ("aruco_5x5_100", aruco::DICT_5X5_100, 100),
    ("aruco_5x5_250", aruco::DICT_5X5_250, 250),
    ("aruco_5x5_1000", aruco::DICT_5X5_1000, 1000),
    ("aruco_6x6_50", aruco::DICT_6X6_50, 50),
    ("aruco_6x6_100", aruco::DICT_6X6_100, 100),
    ("aruco_6x6_250", aruco::DICT_6X6_250, 250),
    ("aruco_6x6_1000", aruco::DICT_6X6_1000, 1000),
    ("aruco_7x7_50", aruco::DICT_7X7_50, 50),
    ("aruco_7x7_100", aruco::DICT_7X7_100, 100),
    ("aruco_7x7_250", aruco::DICT_7X7_250, 250),
    ("aruco_7x7_1000", aruco::DICT_7X7_1000, 1000),
    ("aruco_original", aruco::DICT_ARUCO_ORIGINAL, 1024),
    ("apriltag_16h5", aruco::DICT_APRILTAG_16h5, 30),
    ("apriltag_25h9", aruco::DICT_APRILTAG_25h9, 35),
    ("apriltag_36h10", aruco::DICT_APRILTAG_36h10, 2320),
    ("apriltag_36h11", aruco::DICT_APRILTAG_36h11, 587),
];

impl Dictionary {
    pub const APRILTAG_36H11: Self = Self {
        name: "apriltag_36h11",
        code: aruco::DICT_APRILTAG_36h11,
        len: 587,
    };

    /// The dictionary called `name` (`"apriltag_36h11"`, `"aruco_4x4_50"`, …).
    pub fn from_name(name: &str) -> Option<Self> {
        DICTIONARIES
            .iter()
            .find(|d| d.0 == name)
            .map(|&(name, code, len)| Self { name, code, len })
    }

    /// Every accepted name.
    pub fn names() -> impl Iterator<Item = &'static str> {
        DICTIONARIES.iter().map(|d| d.0)
    }

    pub fn name(&self) -> &'static str {
        self.name
    }

    /// Markers in the dictionary: valid ids are `0..len`.
    pub fn len(&self) -> u32 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// OpenCV's dictionary object.
    pub fn opencv(&self) -> Result<Ptr<aruco::Dictionary>, opencv::Error> {
        aruco::get_predefined_dictionary_i32(self.code)
    }

    /// Cells per marker side, the one-cell black border included.
    pub fn cells(&self) -> Result<u32, opencv::Error> {
        Ok(u32::try_from(self.opencv()?.marker_size()).unwrap_or(0) + 2)
    }
}

/// Marker-detector settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerConfig {
    pub dictionary: Dictionary,
    ids: [u32; MAX_MARKERS],
    count: usize,
    /// The search runs at 1/2^coarse_levels resolution (0..=2); corners are refined at full
    /// resolution.
    pub coarse_levels: u32,
    /// The refinement's settings (blur, edge contrast, border margin), as for the rectangle.
    pub refine: DetectorConfig,
}

impl MarkerConfig {
    /// `ids`: one to [`MAX_MARKERS`] distinct ids of `dictionary`.
    pub fn new(
        dictionary: Dictionary,
        ids: &[u32],
        refine: DetectorConfig,
    ) -> Result<Self, DetectorError> {
        if ids.is_empty() || ids.len() > MAX_MARKERS {
            return Err(DetectorError::InvalidConfig("1 to 4 marker ids"));
        }
        if ids.iter().any(|&i| i >= dictionary.len()) {
            return Err(DetectorError::InvalidConfig(
                "marker id beyond the dictionary",
            ));
        }
        if ids.iter().enumerate().any(|(k, i)| ids[..k].contains(i)) {
            return Err(DetectorError::InvalidConfig("marker ids must be distinct"));
        }
        let mut out = [0; MAX_MARKERS];
        out[..ids.len()].copy_from_slice(ids);
        Ok(Self {
            dictionary,
            ids: out,
            count: ids.len(),
            coarse_levels: 2,
            refine,
        })
    }

    /// The configured ids, in feature order.
    pub fn ids(&self) -> &[u32] {
        &self.ids[..self.count]
    }

    pub fn point_count(&self) -> usize {
        4 * self.count
    }
}

/// The marker detector; holds OpenCV's dictionary, parameters and buffers.
pub struct MarkerDetector {
    config: MarkerConfig,
    lens: Lens,
    dictionary: Ptr<aruco::Dictionary>,
    params: Ptr<aruco::DetectorParameters>,
    small: Mat,
    corners: Vector<Vector<Point2f>>,
    ids: Vector<i32>,
    subpix: Vector<Point2f>,
    contiguous: Mat,
    scratch: Scratch,
}

ipc_types::debug_fields!(MarkerDetector { config, lens });

impl MarkerDetector {
    pub fn new(
        intrinsics: Intrinsics,
        distortion: Distortion,
        config: MarkerConfig,
    ) -> Result<Self, DetectorError> {
        config.refine.validate()?;
        if config.coarse_levels > 2 {
            return Err(DetectorError::InvalidConfig("coarse_levels must be 0..=2"));
        }
        let mut params = aruco::DetectorParameters::create()?;
        // The coarse corners only seed the full-resolution refinement.
        params.set_corner_refinement_method(aruco::CORNER_REFINE_SUBPIX);
        params.set_corner_refinement_win_size(3);
        // Two adaptive-threshold windows (7 and 17 coarse px, OpenCV's default is 3, 13, 23):
        // at quarter resolution a cell is >= 4 px, and the 3 px window mostly finds noise.
        params.set_adaptive_thresh_win_size_min(7);
        params.set_adaptive_thresh_win_size_max(17);
        params.set_adaptive_thresh_win_size_step(10);
        Ok(Self {
            config,
            lens: Lens::new(intrinsics, distortion)?,
            dictionary: config.dictionary.opencv()?,
            params,
            small: Mat::default(),
            corners: Vector::new(),
            ids: Vector::new(),
            subpix: Vector::new(),
            contiguous: Mat::default(),
            scratch: Scratch::default(),
        })
    }

    pub fn config(&self) -> &MarkerConfig {
        &self.config
    }

    /// Full-frame detection of the configured markers.
    pub fn detect(
        &mut self,
        image: &(impl MatTraitConst + ToInputArray),
    ) -> Result<Features, DetectorError> {
        super::check_image(image, &self.lens.intrinsics)?;
        let (w, h) = (image.cols(), image.rows());
        let f = 1i32 << self.config.coarse_levels;
        if f > 1 {
            // A multiple of the factor keeps INTER_AREA on its exact integer path.
            let sub = Mat::roi(image, Rect::new(0, 0, w / f * f, h / f * f))?;
            imgproc::resize(
                &sub,
                &mut self.small,
                Size::new(w / f, h / f),
                0.0,
                0.0,
                imgproc::INTER_AREA,
            )?;
        }
        let searched = if f > 1 {
            self.small.input_array()?
        } else {
            image.input_array()?
        };
        aruco::detect_markers(
            &searched,
            &self.dictionary,
            &mut self.corners,
            &mut self.ids,
            &self.params,
            &mut core::no_array(),
        )?;

        let n = self.config.count;
        let mut out = Features::lost(4 * n, SearchMode::FullFrame);
        let mut markers = MarkerIds {
            ids: self.config.ids,
            found: [false; MAX_MARKERS],
            count: n,
        };
        let data: &[u8] = if image.is_continuous() {
            image.data_bytes()?
        } else {
            image.copy_to(&mut self.contiguous)?;
            self.contiguous.data_bytes()?
        };
        let view = GrayView {
            data,
            width: w as usize,
            height: h as usize,
        };
        let refine = &self.config.refine;
        let search = super::Search {
            view,
            lens: &self.lens,
            config: refine,
            params: EdgeParams {
                sigma: refine.blur_sigma_px,
                min_contrast: refine.min_contrast as f32,
            },
        };
        let fs = f64::from(f);
        let cells = f64::from(self.config.dictionary.cells()?);
        for (k, &want) in self.config.ids().iter().enumerate() {
            let mut hits = self
                .ids
                .iter()
                .enumerate()
                .filter(|&(_, id)| i64::from(id) == i64::from(want));
            let (Some((j, _)), None) = (hits.next(), hits.next()) else {
                // Not seen, or seen twice (ambiguous): not found.
                continue;
            };
            let quad = self.corners.get(j)?;
            if quad.len() != 4 {
                continue;
            }
            let coarse: [V2; 4] = std::array::from_fn(|i| {
                let p = quad.get(i).unwrap_or_default();
                V2::new(
                    (f64::from(p.x) + 0.5) * fs - 0.5,
                    (f64::from(p.y) + 0.5) * fs - 0.5,
                )
            });
            let side = (0..4)
                .map(|i| (coarse[(i + 1) % 4] - coarse[i]).norm())
                .fold(f64::MAX, f64::min);
            let cell = side / cells;
            // cornerSubPix's window must stay inside the black border cell, away from the bits.
            let blur_win = (3.0 * refine.blur_sigma_px + 2.0).ceil();
            let half_win = blur_win.min((0.7 * cell).floor()).max(2.0) as i32;
            let seeds = super::subpix_seeds(image, &mut self.subpix, coarse, half_win)?;
            // The edge refinement's profiles reach 3σ + 3 px plus the search into the marker:
            // they must stay in the black border cell.
            let search_px = 2.0;
            let reach = 3.0 * refine.blur_sigma_px + 3.0 + search_px + 7.0;
            let (corners, valid) = match (cell > reach)
                .then(|| search.refine_quad(seeds, search_px, &mut self.scratch))
                .flatten()
            {
                Some(found) => found,
                // Too small (or too blurred) for the edge fits: the cornerSubPix corners.
                None => (
                    seeds,
                    seeds.map(|p| self.lens.intrinsics.contains(p, refine.border_margin_px)),
                ),
            };
            markers.found[k] = true;
            for i in 0..4 {
                out.corners_px[4 * k + i] = corners[i];
                out.valid[4 * k + i] = valid[i];
            }
        }
        out.markers = Some(markers);
        self.finish(&mut out);
        Ok(out)
    }

    /// Undistorts the valid corners, blanks the others and sets the status.
    fn finish(&self, out: &mut Features) {
        let n = out.point_count;
        let nan = V2::new(f64::NAN, f64::NAN);
        for i in 0..n {
            let p = self.lens.normalized(out.corners_px[i]);
            // A corner the lens model gives no finite point for is not reported.
            out.valid[i] &= p.x.is_finite() && p.y.is_finite();
            if out.valid[i] {
                out.normalized[i] = p;
            } else {
                out.corners_px[i] = nan;
                out.normalized[i] = nan;
            }
        }
        let valid = out.valid[..n].iter().filter(|&&v| v).count();
        out.status = match valid {
            0 => Status::Lost,
            v if v == n => Status::Ok,
            _ => Status::Partial,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_dictionaries_exist_with_their_sizes() {
        for (name, len, cells) in [
            ("apriltag_36h11", 587, 8),
            ("aruco_4x4_50", 50, 6),
            ("aruco_6x6_250", 250, 8),
        ] {
            let d = Dictionary::from_name(name).expect(name);
            assert_eq!((d.name(), d.len()), (name, len));
            assert_eq!(d.cells().unwrap(), cells, "{name}");
        }
        assert_eq!(
            Dictionary::from_name("apriltag_36h11"),
            Some(Dictionary::APRILTAG_36H11)
        );
        assert!(Dictionary::from_name("aruco_4x4").is_none());
    }

    #[test]
    fn marker_ids_are_checked() {
        let d = Dictionary::from_name("aruco_4x4_50").unwrap();
        let r = DetectorConfig::default();
        assert!(MarkerConfig::new(d, &[], r).is_err());
        assert!(MarkerConfig::new(d, &[50], r).is_err());
        assert!(MarkerConfig::new(d, &[3, 3], r).is_err());
        assert!(MarkerConfig::new(d, &[0, 1, 2, 3, 4], r).is_err());
        let c = MarkerConfig::new(d, &[7, 2], r).unwrap();
        assert_eq!((c.ids(), c.point_count()), (&[7, 2][..], 8));
    }
}
