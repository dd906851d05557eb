//! The calibration target: a chessboard or a ChArUco board, its geometry, and finding it in an
//! image (OpenCV's `findChessboardCornersSB` + `cornerSubPix`, or the aruco module's marker
//! detection + `interpolateCornersCharuco`).
//!
//! Both boards are described by the squares printed (`cols × rows`, what one counts on the
//! print), so a chessboard of 10 × 7 squares has OpenCV's pattern size of 9 × 6 inner corners.
//! Board frame: x along the columns, y down the rows, z into the board, origin at the top-left
//! corner of the square grid (metres); an inner corner's object point is
//! `((x + 1)·s, (y + 1)·s, 0)` and its id `y·(cols − 1) + x`, as OpenCV's ChArUco board.

use camera_adapter::detector::aruco::Dictionary;
use camera_adapter::render::board::{Board, BoardMarker};
use nalgebra::Vector2;
use opencv::core::{self, Mat, MatTraitConst, Point2f, Point3f, Ptr, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{aruco, calib3d, imgproc};

use crate::CalibError;

/// Which board, with its sizes (SI).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BoardKind {
    Chessboard,
    Charuco {
        dictionary: Dictionary,
        marker_m: f64,
    },
}

/// A board as printed: `cols × rows` squares of side `square_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardSpec {
    pub kind: BoardKind,
    pub cols: usize,
    pub rows: usize,
    pub square_m: f64,
}

/// The board found in one image: image points (pixels, distorted) and their object points.
#[derive(Debug, Clone, PartialEq)]
pub struct Found {
    /// Inner-corner ids (`y·(cols − 1) + x`), in the order of the points.
    pub ids: Vec<i32>,
    pub image_px: Vec<Vector2<f64>>,
    pub object_m: Vec<[f64; 3]>,
}

impl Found {
    pub(crate) fn cv_points(&self) -> (Vector<Point3f>, Vector<Point2f>) {
        let obj = self
            .object_m
            .iter()
            .map(|p| Point3f::new(p[0] as f32, p[1] as f32, p[2] as f32))
            .collect();
        let img = self
            .image_px
            .iter()
            .map(|p| Point2f::new(p.x as f32, p.y as f32))
            .collect();
        (obj, img)
    }
}

/// A board ready to be found in images.
pub struct BoardDetector {
    spec: BoardSpec,
    charuco: Option<(Ptr<aruco::Dictionary>, Ptr<aruco::CharucoBoard>)>,
}

ipc_types::debug_fields!(BoardDetector { spec });

/// Longest image side the chessboard search runs at (larger images are scaled down for it).
pub const SEARCH_SIDE_PX: i32 = 1024;

/// Fewest ChArUco corners a view must show to be used (a homography needs 4; a few more keep
/// one marker's worth of corners from deciding a view).
pub const MIN_CHARUCO_CORNERS: usize = 8;

/// `cornerSubPix` at full resolution in a `2·half + 1` window (it must not reach the next
/// corner).
fn refine_corners(gray: &Mat, corners: &mut Vector<Point2f>, half: i32) -> Result<(), CalibError> {
    imgproc::corner_sub_pix(
        gray,
        corners,
        Size::new(half, half),
        Size::new(-1, -1),
        TermCriteria::new(
            core::TermCriteria_Type::COUNT as i32 | core::TermCriteria_Type::EPS as i32,
            50,
            1e-3,
        )?,
    )?;
    Ok(())
}

impl BoardDetector {
    /// Validates the sizes (errors name the option) and builds the OpenCV board.
    pub fn new(spec: BoardSpec) -> Result<Self, CalibError> {
        let bad = |option: &'static str, value: String, allowed: &'static str| {
            Err(CalibError::BadOption {
                option,
                value,
                allowed,
            })
        };
        if !(3..=100).contains(&spec.cols) {
            return bad("--cols", spec.cols.to_string(), "3..=100 squares");
        }
        if !(3..=100).contains(&spec.rows) {
            return bad("--rows", spec.rows.to_string(), "3..=100 squares");
        }
        if !(spec.square_m.is_finite() && spec.square_m > 1e-4 && spec.square_m < 1.0) {
            return bad(
                "--square-mm",
                format!("{}", spec.square_m * 1e3),
                "(0.1, 1000) mm",
            );
        }
        let charuco = match spec.kind {
            BoardKind::Chessboard => None,
            BoardKind::Charuco {
                dictionary,
                marker_m,
            } => {
                if !(marker_m.is_finite() && marker_m > 0.0 && marker_m < spec.square_m) {
                    return bad(
                        "--marker-mm",
                        format!("{}", marker_m * 1e3),
                        "(0, --square-mm) mm",
                    );
                }
                let dict = dictionary.opencv()?;
                let needed = (spec.cols * spec.rows).div_ceil(2);
                let available = dictionary.len() as usize;
                if needed > available {
                    return Err(CalibError::BadOption {
                        option: "--dictionary",
                        value: format!("{} ({available} markers)", dictionary.name()),
                        allowed: "a dictionary with at least one marker per white square",
                    });
                }
                let board = aruco::CharucoBoard::create(
                    spec.cols as i32,
                    spec.rows as i32,
                    spec.square_m as f32,
                    marker_m as f32,
                    &dict,
                )?;
                Some((dict, board))
            }
        };
        Ok(Self { spec, charuco })
    }

    pub fn spec(&self) -> &BoardSpec {
        &self.spec
    }

    /// Inner corners of the pattern (`(cols − 1)·(rows − 1)`).
    pub fn corner_count(&self) -> usize {
        (self.spec.cols - 1) * (self.spec.rows - 1)
    }

    fn object_point(&self, id: usize) -> [f64; 3] {
        let n = self.spec.cols - 1;
        let s = self.spec.square_m;
        [((id % n) + 1) as f64 * s, ((id / n) + 1) as f64 * s, 0.0]
    }

    /// The board as the renderer draws it (ChArUco: OpenCV's own marker layout and bits), with
    /// a white margin of `margin_m`; for tests and the simulated `--collect`.
    pub fn render_board(&self, margin_m: f64) -> Result<Board, CalibError> {
        let s = &self.spec;
        let Some((dict, board)) = &self.charuco else {
            return Ok(Board::chessboard(s.cols, s.rows, s.square_m, margin_m));
        };
        let ids = board.ids();
        let obj = board.obj_points();
        let cells = dict.marker_size() as usize + 2;
        let mut markers = Vec::with_capacity(ids.len());
        for (i, id) in ids.iter().enumerate() {
            let quad = obj.get(i)?;
            if quad.len() != 4 {
                return Err(CalibError::OpenCvLayout(
                    "a ChArUco marker without 4 corners",
                ));
            }
            let mut corners_m = [Vector2::zeros(); 4];
            for (k, c) in corners_m.iter_mut().enumerate() {
                let p = quad.get(k)?;
                *c = Vector2::new(f64::from(p.x), f64::from(p.y));
            }
            let mut img = Mat::default();
            aruco::draw_marker(dict, id, cells as i32, &mut img, 1)?;
            let mut black = Vec::with_capacity(cells * cells);
            for r in 0..cells {
                for c in 0..cells {
                    black.push(*img.at_2d::<u8>(r as i32, c as i32)? < 128);
                }
            }
            markers.push(BoardMarker {
                id,
                corners_m,
                cells,
                black,
            });
        }
        Ok(Board::with_markers(
            s.cols, s.rows, s.square_m, margin_m, markers,
        ))
    }

    /// Finds the board in a grey `CV_8UC1` image; `None` if it is not there (or, for
    /// ChArUco, fewer than [`MIN_CHARUCO_CORNERS`] corners are).
    pub fn find(&self, gray: &Mat) -> Result<Option<Found>, CalibError> {
        match &self.charuco {
            None => self.find_chessboard(gray),
            Some((dict, board)) => Self::find_charuco(self, gray, dict, board),
        }
    }

    fn find_chessboard(&self, gray: &Mat) -> Result<Option<Found>, CalibError> {
        let (nx, ny) = (self.spec.cols - 1, self.spec.rows - 1);
        // The search runs on a copy of at most SEARCH_SIDE_PX (on a full 2 MP frame a failed
        // search takes tens of seconds); cornerSubPix then refines at full resolution.
        let longest = gray.cols().max(gray.rows());
        let scale = if longest > SEARCH_SIDE_PX {
            f64::from(SEARCH_SIDE_PX) / f64::from(longest)
        } else {
            1.0
        };
        let small = if scale < 1.0 {
            let mut m = Mat::default();
            imgproc::resize(
                gray,
                &mut m,
                Size::new(0, 0),
                scale,
                scale,
                imgproc::INTER_AREA,
            )?;
            m
        } else {
            gray.clone()
        };
        let mut corners = Vector::<Point2f>::new();
        // The sector-based search: the classic findChessboardCorners takes minutes to give up
        // on a board of another size in view (its quad grouping is combinatorial).
        let found = calib3d::find_chessboard_corners_sb(
            &small,
            Size::new(nx as i32, ny as i32),
            &mut corners,
            calib3d::CALIB_CB_NORMALIZE_IMAGE,
        )?;
        if !found || corners.len() != nx * ny {
            return Ok(None);
        }
        if scale < 1.0 {
            // Pixel centres at integers in both images.
            let inv = (1.0 / scale) as f32;
            corners = corners
                .iter()
                .map(|p| Point2f::new((p.x + 0.5) * inv - 0.5, (p.y + 0.5) * inv - 0.5))
                .collect();
        }
        // The refinement window: a third of the smallest corner spacing (it must not reach the
        // next corner), 2..=11 px half-width.
        let pts: Vec<Vector2<f64>> = corners
            .iter()
            .map(|p| Vector2::new(f64::from(p.x), f64::from(p.y)))
            .collect();
        let mut spacing = f64::INFINITY;
        for y in 0..ny {
            for x in 0..nx {
                let p = pts[y * nx + x];
                if x + 1 < nx {
                    spacing = spacing.min((pts[y * nx + x + 1] - p).norm());
                }
                if y + 1 < ny {
                    spacing = spacing.min((pts[(y + 1) * nx + x] - p).norm());
                }
            }
        }
        let half = (spacing / 3.0).floor().clamp(2.0, 11.0) as i32;
        refine_corners(gray, &mut corners, half)?;
        let mut pts: Vec<Vector2<f64>> = corners
            .iter()
            .map(|p| Vector2::new(f64::from(p.x), f64::from(p.y)))
            .collect();
        // OpenCV's order is unique up to a 180° turn of the pattern. The print's top-left
        // square is black: look at the square diagonally outside corner 0 and reverse if it is
        // the white one. (Decisive when cols + rows is odd: then the opposite corner square is
        // white; otherwise both orders are the same board and either is right.)
        if let Some(outside) = Self::outer_square_level(gray, &pts, 0, nx + 1)?
            && let Some(opposite) =
                Self::outer_square_level(gray, &pts, nx * ny - 1, nx * ny - 2 - nx)?
            && outside > opposite
        {
            pts.reverse();
        }
        let ids: Vec<i32> = (0..(nx * ny) as i32).collect();
        let object_m = (0..nx * ny).map(|i| self.object_point(i)).collect();
        Ok(Some(Found {
            ids,
            image_px: pts,
            object_m,
        }))
    }

    /// Mean grey level around the centre of the square diagonally outside corner `corner`
    /// (away from the corner `inner`, its diagonal neighbour inside the pattern).
    fn outer_square_level(
        gray: &Mat,
        pts: &[Vector2<f64>],
        corner: usize,
        inner: usize,
    ) -> Result<Option<f64>, CalibError> {
        let (Some(c), Some(i)) = (pts.get(corner), pts.get(inner)) else {
            return Ok(None);
        };
        let centre = c + (c - i) * 0.5;
        let r = ((c - i).norm() * 0.15).max(1.0);
        let (w, h) = (gray.cols(), gray.rows());
        let (mut sum, mut n) = (0.0, 0u32);
        for dy in [-r, 0.0, r] {
            for dx in [-r, 0.0, r] {
                let (u, v) = (
                    (centre.x + dx).round() as i32,
                    (centre.y + dy).round() as i32,
                );
                if u >= 0 && v >= 0 && u < w && v < h {
                    sum += f64::from(*gray.at_2d::<u8>(v, u)?);
                    n += 1;
                }
            }
        }
        Ok((n > 0).then(|| sum / f64::from(n)))
    }

    fn find_charuco(
        &self,
        gray: &Mat,
        dict: &Ptr<aruco::Dictionary>,
        board: &Ptr<aruco::CharucoBoard>,
    ) -> Result<Option<Found>, CalibError> {
        let mut marker_corners = Vector::<Vector<Point2f>>::new();
        let mut marker_ids = Vector::<i32>::new();
        let mut rejected = Vector::<Vector<Point2f>>::new();
        let mut params = aruco::DetectorParameters::create()?;
        params.set_corner_refinement_method(aruco::CornerRefineMethod::CORNER_REFINE_SUBPIX as i32);
        aruco::detect_markers(
            gray,
            dict,
            &mut marker_corners,
            &mut marker_ids,
            &params,
            &mut rejected,
        )?;
        if marker_ids.is_empty() {
            return Ok(None);
        }
        let mut corners = Vector::<Point2f>::new();
        let mut ids = Vector::<i32>::new();
        aruco::interpolate_corners_charuco(
            &marker_corners,
            &marker_ids,
            gray,
            board,
            &mut corners,
            &mut ids,
            &core::no_array(),
            &core::no_array(),
            2,
        )?;
        if ids.len() < MIN_CHARUCO_CORNERS {
            return Ok(None);
        }
        // OpenCV 4.6's interpolated corners are ~0.7 px off on rendered boards with exact
        // ground truth; refined by cornerSubPix as the chessboard's they are within 0.2 px.
        // The window stays inside the white gap between the corner and the markers around it.
        let mut side_px = 0.0;
        for quad in &marker_corners {
            let p: Vec<Point2f> = quad.iter().collect();
            if p.len() == 4 {
                side_px += (0..4)
                    .map(|k| {
                        let (a, b) = (p[k], p[(k + 1) % 4]);
                        f64::from((a.x - b.x).hypot(a.y - b.y))
                    })
                    .sum::<f64>()
                    / 4.0;
            }
        }
        side_px /= marker_corners.len() as f64;
        let BoardKind::Charuco { marker_m, .. } = self.spec.kind else {
            return Err(CalibError::OpenCvLayout(
                "a ChArUco search without a ChArUco board",
            ));
        };
        let gap_px = side_px / marker_m * (self.spec.square_m - marker_m) / 2.0;
        let half = (gap_px * 0.8).floor().clamp(2.0, 11.0) as i32;
        refine_corners(gray, &mut corners, half)?;
        let max = self.corner_count();
        let mut out = Found {
            ids: Vec::with_capacity(ids.len()),
            image_px: Vec::with_capacity(ids.len()),
            object_m: Vec::with_capacity(ids.len()),
        };
        for (id, p) in ids.iter().zip(corners.iter()) {
            if id < 0 || id as usize >= max {
                continue;
            }
            out.ids.push(id);
            out.image_px
                .push(Vector2::new(f64::from(p.x), f64::from(p.y)));
            out.object_m.push(self.object_point(id as usize));
        }
        Ok(Some(out))
    }
}
