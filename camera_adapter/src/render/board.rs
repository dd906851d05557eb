//! Calibration boards (chessboard, ChArUco) rendered with exact ground truth.
//!
//! A [`Board`] is a planar print in its own frame: x along the columns, y along the rows (down
//! the print), z into the board, origin at the top-left corner of the square grid, metres. It
//! is a grid of `cols × rows` squares, some black, optionally with markers (a bit matrix
//! mapped onto a quadrilateral, ChArUco's ArUco markers in the white squares), inside a white
//! margin. The caller supplies the markers' geometry and bits (the calibration crate takes
//! them from OpenCV's own board definition, so detector and ground truth agree by construction).
//!
//! The image is rendered as in the rectangle renderer ([`super`]): the undistorted lattice of
//! pixel corners is intersected with the board plane (a homography from the ideal normalized
//! plane); a pixel whose four lattice corners fall in the same uniform region is uniform, the
//! others are supersampled (`S × S`, bilinear in the lattice). Then blur and sensor noise.

use nalgebra::{Isometry3, Matrix3, Point3, Vector2, Vector3};
use rand::SeedableRng;
use rand::rngs::StdRng;

use super::{GrayImage, RenderError, RenderOptions, Renderer, Sensor};

/// A marker printed on a board: its corners in the board plane (m) in the printed order
/// top-left, top-right, bottom-right, bottom-left, and its `cells × cells` bit matrix
/// (row-major from the top-left as printed, `true` = black; the black border included).
#[derive(Debug, Clone, PartialEq)]
pub struct BoardMarker {
    pub id: i32,
    pub corners_m: [Vector2<f64>; 4],
    pub cells: usize,
    pub black: Vec<bool>,
}

/// A planar calibration board (see the module docs for its frame).
#[derive(Debug, Clone, PartialEq)]
pub struct Board {
    /// Squares along x and y.
    pub cols: usize,
    pub rows: usize,
    pub square_m: f64,
    /// White border around the square grid (m).
    pub margin_m: f64,
    /// Whether square (x, y) is black, row-major (`y * cols + x`).
    pub black_squares: Vec<bool>,
    /// Markers, each inside one square (ChArUco); empty for a chessboard.
    pub markers: Vec<BoardMarker>,
}

impl Board {
    /// A chessboard of `cols × rows` squares of side `square_m`, the top-left square black.
    pub fn chessboard(cols: usize, rows: usize, square_m: f64, margin_m: f64) -> Self {
        let black_squares = (0..rows * cols)
            .map(|i| (i % cols + i / cols).is_multiple_of(2))
            .collect();
        Self {
            black_squares,
            ..Self::with_markers(cols, rows, square_m, margin_m, Vec::new())
        }
    }

    /// A ChArUco-style board: the squares holding a marker are white, the others black.
    pub fn with_markers(
        cols: usize,
        rows: usize,
        square_m: f64,
        margin_m: f64,
        markers: Vec<BoardMarker>,
    ) -> Self {
        let mut black_squares = vec![true; rows * cols];
        for m in &markers {
            let c = m.corners_m.iter().sum::<Vector2<f64>>() / 4.0;
            let (x, y) = ((c.x / square_m).floor(), (c.y / square_m).floor());
            if x >= 0.0 && y >= 0.0 && (x as usize) < cols && (y as usize) < rows {
                black_squares[y as usize * cols + x as usize] = false;
            }
        }
        Self {
            cols,
            rows,
            square_m,
            margin_m,
            black_squares,
            markers,
        }
    }

    /// The inner corners (where four squares meet) in the board frame, row-major:
    /// `((x + 1)·s, (y + 1)·s, 0)` for `y < rows − 1`, `x < cols − 1`. This is the order of
    /// OpenCV's chessboard pattern of `(cols − 1) × (rows − 1)` inner corners and of
    /// ChArUco's corner ids.
    pub fn inner_corners_m(&self) -> Vec<Point3<f64>> {
        let s = self.square_m;
        (0..self.rows.saturating_sub(1))
            .flat_map(|y| {
                (0..self.cols.saturating_sub(1))
                    .map(move |x| Point3::new((x + 1) as f64 * s, (y + 1) as f64 * s, 0.0))
            })
            .collect()
    }

    fn validate(&self) -> Result<(), RenderError> {
        if self.cols < 2 || self.rows < 2 || self.cols > 1000 || self.rows > 1000 {
            return Err(RenderError::InvalidOption(
                "board needs 2..=1000 squares per side",
            ));
        }
        if self.black_squares.len() != self.cols * self.rows {
            return Err(RenderError::InvalidOption(
                "board black_squares must have cols × rows entries",
            ));
        }
        let sizes_ok = self.square_m.is_finite()
            && self.square_m > 0.0
            && self.margin_m.is_finite()
            && self.margin_m >= 0.0;
        if !sizes_ok {
            return Err(RenderError::InvalidOption(
                "board square_m must be > 0 and margin_m >= 0",
            ));
        }
        if self
            .markers
            .iter()
            .any(|m| m.cells == 0 || m.black.len() != m.cells * m.cells)
        {
            return Err(RenderError::InvalidOption(
                "a marker's bit matrix must have cells × cells entries",
            ));
        }
        Ok(())
    }
}

/// A rendered board and its ground truth.
#[derive(Debug, Clone)]
pub struct RenderedBoard {
    pub image: GrayImage,
    /// True distorted pixel positions of [`Board::inner_corners_m`], `None` behind the camera.
    pub corners_px: Vec<Option<Vector2<f64>>>,
    /// Whether each inner corner lies inside the image (2 px margin).
    pub in_image: Vec<bool>,
    /// True distorted pixel positions of each marker's corners, in [`Board::markers`] order.
    pub marker_corners_px: Vec<[Option<Vector2<f64>>; 4]>,
}

/// Per-marker lookup: the square it sits in and the affine map board → marker cells.
struct MarkerLut {
    origin: Vector2<f64>,
    /// Rows: the marker's x and y cell axes as dual vectors (board m → [0, 1]).
    du: Vector2<f64>,
    dv: Vector2<f64>,
    cells: usize,
    black: Vec<bool>,
}

/// Region id and grey level of one board-plane point.
struct Scene<'a> {
    board: &'a Board,
    /// Board index of the marker in each square, if any.
    square_marker: Vec<Option<usize>>,
    luts: Vec<MarkerLut>,
    /// Ideal normalized (x, y, 1) → board (X, Y, 1)·w.
    plane_from_ray: Matrix3<f64>,
    levels: [f32; 3],
}

const BACKGROUND: u64 = 0;
const MARGIN: u64 = 1;

impl Scene<'_> {
    /// (region, level): points in one region have one level, and regions are at least a cell
    /// wide, so four lattice corners in one region make a uniform pixel.
    #[inline]
    fn classify(&self, x: f64, y: f64) -> (u64, f32) {
        let [bg, white, black] = self.levels;
        let p = self.plane_from_ray * Vector3::new(x, y, 1.0);
        if p.z <= 0.0 {
            return (BACKGROUND, bg);
        }
        let (bx, by) = (p.x / p.z, p.y / p.z);
        let b = self.board;
        let (w, h) = (b.cols as f64 * b.square_m, b.rows as f64 * b.square_m);
        if bx < -b.margin_m || by < -b.margin_m || bx > w + b.margin_m || by > h + b.margin_m {
            return (BACKGROUND, bg);
        }
        if bx < 0.0 || by < 0.0 || bx >= w || by >= h {
            return (MARGIN, white);
        }
        let (sx, sy) = (
            ((bx / b.square_m) as usize).min(b.cols - 1),
            ((by / b.square_m) as usize).min(b.rows - 1),
        );
        let sq = sy * b.cols + sx;
        let base = 2 + sq as u64 * 2;
        if b.black_squares[sq] {
            return (base, black);
        }
        if let Some(mi) = self.square_marker[sq] {
            let l = &self.luts[mi];
            let d = Vector2::new(bx, by) - l.origin;
            let (u, v) = (l.du.dot(&d), l.dv.dot(&d));
            if (0.0..1.0).contains(&u) && (0.0..1.0).contains(&v) {
                let n = l.cells;
                let (cu, cv) = ((u * n as f64) as usize, (v * n as f64) as usize);
                let cell = cv.min(n - 1) * n + cu.min(n - 1);
                // Marker cells get ids above every square's.
                let region = 2 + (b.cols * b.rows) as u64 * 2 + (mi * n * n + cell) as u64;
                return (region, if l.black[cell] { black } else { white });
            }
        }
        (base + 1, white)
    }
}

impl Renderer {
    /// Renders `board` placed by `camera_from_board` (the board frame in the camera frame).
    /// Levels: `opts.pattern_level` black, `opts.board_level` white, `opts.background_level`
    /// off the board; blur, noise, supersampling and seed as for [`Renderer::render`]
    /// (clutter, occluders and lighting are not drawn on boards).
    pub fn render_board(
        &self,
        board: &Board,
        camera_from_board: &Isometry3<f64>,
        opts: &RenderOptions,
    ) -> Result<RenderedBoard, RenderError> {
        super::validate(opts)?;
        board.validate()?;
        let (w, h) = (
            self.intrinsics.width as usize,
            self.intrinsics.height as usize,
        );
        // Ray (x, y, 1)·λ = R·(X, Y, 0) + t  ⇔  (x, y, 1)·λ = [r1 r2 t]·(X, Y, 1).
        let r = camera_from_board.rotation.to_rotation_matrix();
        let t = camera_from_board.translation.vector;
        let h_ray_from_plane = Matrix3::from_columns(&[
            r.matrix().column(0).into_owned(),
            r.matrix().column(1).into_owned(),
            t,
        ]);
        let plane_from_ray = h_ray_from_plane
            .try_inverse()
            .ok_or(RenderError::InvalidOption(
                "the board plane passes through the camera centre",
            ))?;
        // H⁻¹·(x, y, 1) = (X, Y, 1)/λ with λ the depth: w > 0 exactly in front of the camera.
        let mut square_marker = vec![None; board.cols * board.rows];
        let mut luts = Vec::with_capacity(board.markers.len());
        for (i, m) in board.markers.iter().enumerate() {
            let c = m.corners_m.iter().sum::<Vector2<f64>>() / 4.0;
            let (sx, sy) = (
                (c.x / board.square_m).floor(),
                (c.y / board.square_m).floor(),
            );
            if sx >= 0.0 && sy >= 0.0 && (sx as usize) < board.cols && (sy as usize) < board.rows {
                square_marker[sy as usize * board.cols + sx as usize] = Some(i);
            }
            let (a, b) = (
                m.corners_m[1] - m.corners_m[0],
                m.corners_m[3] - m.corners_m[0],
            );
            let inv = nalgebra::Matrix2::from_columns(&[a, b])
                .try_inverse()
                .ok_or(RenderError::InvalidOption("a marker has collinear corners"))?;
            luts.push(MarkerLut {
                origin: m.corners_m[0],
                du: inv.row(0).transpose(),
                dv: inv.row(1).transpose(),
                cells: m.cells,
                black: m.black.clone(),
            });
        }
        let scene = Scene {
            board,
            square_marker,
            luts,
            plane_from_ray,
            levels: [
                opts.background_level as f32,
                opts.board_level as f32,
                opts.pattern_level as f32,
            ],
        };

        let lw = w + 1;
        let codes: Vec<(u64, f32)> = self
            .lattice
            .iter()
            .map(|n| scene.classify(f64::from(n[0]), f64::from(n[1])))
            .collect();
        let s = opts.supersample as usize;
        let shade_mixed = |u: usize, v: usize| -> f32 {
            self.supersampled(u, v, s, |x, y| f64::from(scene.classify(x, y).1))
        };
        let mut canvas = vec![0f32; w * h];
        for v in 0..h {
            let top = &codes[v * lw..(v + 1) * lw];
            let bottom = &codes[(v + 1) * lw..(v + 2) * lw];
            let row = &mut canvas[v * w..(v + 1) * w];
            for (u, px) in row.iter_mut().enumerate() {
                let c = top[u].0;
                *px = if c == top[u + 1].0 && c == bottom[u].0 && c == bottom[u + 1].0 {
                    top[u].1
                } else {
                    shade_mixed(u, v)
                };
            }
        }
        let mut data = vec![0; w * h];
        let mut rng = StdRng::seed_from_u64(opts.seed);
        Sensor::default().expose(&canvas, (w, h), opts, &mut rng, &mut data)?;

        let project = |p: &Point3<f64>| self.project_px(&(camera_from_board * p));
        let corners_px: Vec<Option<Vector2<f64>>> =
            board.inner_corners_m().iter().map(project).collect();
        let in_image = corners_px
            .iter()
            .map(|c| c.is_some_and(|c| self.intrinsics.contains(c, 2.0)))
            .collect();
        let marker_corners_px = board
            .markers
            .iter()
            .map(|m| m.corners_m.map(|c| project(&Point3::new(c.x, c.y, 0.0))))
            .collect();
        Ok(RenderedBoard {
            image: GrayImage {
                width: w as u32,
                height: h as u32,
                data,
            },
            corners_px,
            in_image,
            marker_corners_px,
        })
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion};
    use servo::camera::{Distortion, Intrinsics};

    use super::*;

    fn small() -> Renderer {
        Renderer::new(
            Intrinsics {
                kx: 400.0,
                ky: 400.0,
                u0: 160.0,
                v0: 120.0,
                width: 320,
                height: 240,
            },
            Distortion::default(),
        )
        .unwrap()
    }

    fn facing(board: &Board, z: f64) -> Isometry3<f64> {
        // Board centre on the optical axis, fronto-parallel.
        let (cx, cy) = (
            board.cols as f64 * board.square_m / 2.0,
            board.rows as f64 * board.square_m / 2.0,
        );
        Isometry3::from_parts(Translation3::new(-cx, -cy, z), UnitQuaternion::identity())
    }

    #[test]
    fn fronto_parallel_chessboard_has_its_squares_where_projection_puts_them() {
        let r = small();
        let board = Board::chessboard(6, 4, 0.02, 0.01);
        let out = r
            .render_board(&board, &facing(&board, 0.5), &RenderOptions::default())
            .unwrap();
        // 0.02 m at 0.5 m and 400 px: 16 px squares; the grid spans u 112..208, v 88..152.
        let at = |u, v| out.image.get(u, v).unwrap();
        assert_eq!(at(116, 92), 30, "top-left square is black");
        assert_eq!(at(132, 92), 215, "its right neighbour is white");
        assert_eq!(at(132, 108), 30);
        assert_eq!(at(105, 92), 215, "the margin is white");
        assert_eq!(at(20, 20), 110, "off the board is background");
        assert_eq!(out.corners_px.len(), 5 * 3);
        let c0 = out.corners_px[0].unwrap();
        assert!((c0 - Vector2::new(128.0, 104.0)).norm() < 1e-9, "{c0}");
        assert!(out.in_image.iter().all(|&v| v));
        // A pixel straddling a square edge gets the exact area mix: the edge at u = 128
        // is the boundary between pixels 127 and 128 (pixel centres at integers), so pixel
        // 128 is half and half.
        let mixed = f64::from(at(128, 92));
        assert!((mixed - 122.5).abs() <= 1.0, "{mixed}");
    }

    #[test]
    fn markers_are_drawn_in_their_squares_in_printed_orientation() {
        let r = small();
        // One 4×4-cell marker in square (1, 0): only its top-left cell black.
        let s = 0.02;
        let m = BoardMarker {
            id: 3,
            corners_m: [
                Vector2::new(s + 0.002, 0.002),
                Vector2::new(2.0 * s - 0.002, 0.002),
                Vector2::new(2.0 * s - 0.002, s - 0.002),
                Vector2::new(s + 0.002, s - 0.002),
            ],
            cells: 4,
            black: (0..16).map(|i| i == 0).collect(),
        };
        let board = Board::with_markers(2, 2, s, 0.0, vec![m]);
        // Squares without a marker are black.
        assert_eq!(board.black_squares, vec![true, false, true, true]);
        let out = r
            .render_board(&board, &facing(&board, 0.5), &RenderOptions::default())
            .unwrap();
        // The grid spans u 144..176, v 104..136; square (1, 0) u 160..176, v 104..120; the
        // marker u 161.6..174.4, v 105.6..118.4, cells of 3.2 px.
        let at = |u, v| out.image.get(u, v).unwrap();
        assert_eq!(at(163, 107), 30, "the marker's top-left cell");
        assert_eq!(at(170, 107), 215);
        assert_eq!(at(163, 116), 215);
        assert_eq!(at(150, 110), 30, "square (0, 0) is black");
        let mc = out.marker_corners_px[0][0].unwrap();
        assert!(
            (mc - Vector2::new(160.0 + 1.6, 104.0 + 1.6)).norm() < 1e-9,
            "{mc}"
        );
    }

    #[test]
    fn a_board_behind_the_camera_is_background_and_bad_boards_are_errors() {
        let r = small();
        let board = Board::chessboard(3, 3, 0.02, 0.0);
        let out = r
            .render_board(&board, &facing(&board, -0.5), &RenderOptions::default())
            .unwrap();
        assert!(out.image.data.iter().all(|&g| g == 110));
        assert!(out.corners_px.iter().all(Option::is_none));
        let bad = Board {
            black_squares: vec![true],
            ..board
        };
        assert!(matches!(
            r.render_board(&bad, &facing(&bad, 0.5), &RenderOptions::default()),
            Err(RenderError::InvalidOption(_))
        ));
    }
}
