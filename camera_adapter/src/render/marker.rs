//! Fiducial markers (ArUco / AprilTag, OpenCV's predefined dictionaries) rendered with exact
//! ground truth: the marker's cells as OpenCV draws them (`drawMarker`, one-cell black border),
//! mapped onto a planar quadrilateral in the camera frame by the homography that sends the
//! marker's corners (top-left, top-right, bottom-right, bottom-left as printed) to the
//! quadrilateral's. The true corners are the projections of the quadrilateral's vertices.
//!
//! The classification per sample point is exact in ideal normalized coordinates, like the
//! rectangle's ([`Renderer::render`]): perspective maps the marker plane to the ideal image
//! plane by a homography, so a sample's cell is found by one 3 × 3 product.

use nalgebra::{Isometry3, Matrix3, Point3, SMatrix, SVector, Vector2, Vector3};
use opencv::core::{Mat, MatTraitConst, MatTraitConstManual};

use super::{
    BACKGROUND, BOARD, ConvexQuad, GrayImage, PATTERN, RenderError, RenderOptions, RenderScratch,
    Renderer, ideal, validate,
};
use crate::detector::aruco::Dictionary;

type V2 = Vector2<f64>;

/// One marker on the target plane.
#[derive(Debug, Clone, PartialEq)]
pub struct Marker {
    pub dictionary: Dictionary,
    pub id: u32,
    /// Outer corners of the black border in the camera frame: top-left, top-right,
    /// bottom-right, bottom-left as printed (coplanar).
    pub corners: [Point3<f64>; 4],
}

impl Marker {
    /// A square marker of side `side_m` centred on the origin of the marker frame (plane
    /// z = 0, x to the printed right, y down the printed page), placed by `camera_from_marker`.
    pub fn square(
        camera_from_marker: &Isometry3<f64>,
        dictionary: Dictionary,
        id: u32,
        side_m: f64,
    ) -> Self {
        let h = side_m / 2.0;
        Self {
            dictionary,
            id,
            corners: [(-h, -h), (h, -h), (h, h), (-h, h)]
                .map(|(x, y)| camera_from_marker * Point3::new(x, y, 0.0)),
        }
    }
}

/// Markers on a white plane; `board` (camera frame) limits the white to a quadrilateral,
/// outside it is background.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerScene {
    pub markers: Vec<Marker>,
    pub board: Option<[Point3<f64>; 4]>,
}

/// A rendered frame and its ground truth, per marker in [`MarkerScene::markers`] order.
#[derive(Debug, Clone)]
pub struct RenderedMarkers {
    pub image: GrayImage,
    /// True distorted pixel positions of each marker's corners (TL, TR, BR, BL).
    pub corners_px: Vec<[V2; 4]>,
    /// True ideal normalized coordinates of the same corners.
    pub corners_normalized: Vec<[V2; 4]>,
    /// Whether each corner lies inside the image.
    pub in_image: Vec<[bool; 4]>,
}

/// The cells of marker `id` (row-major, `cells × cells`, true = black), as OpenCV prints it.
pub fn marker_cells(dictionary: Dictionary, id: u32) -> Result<(usize, Vec<bool>), RenderError> {
    if id >= dictionary.len() {
        return Err(RenderError::InvalidOption(
            "marker id beyond the dictionary",
        ));
    }
    let cells = dictionary.cells()?;
    let mut img = Mat::default();
    opencv::aruco::draw_marker(&dictionary.opencv()?, id as i32, cells as i32, &mut img, 1)?;
    let n = cells as usize;
    if img.rows() as usize != n || img.cols() as usize != n || !img.is_continuous() {
        return Err(RenderError::InvalidOption(
            "unexpected marker image from OpenCV",
        ));
    }
    Ok((n, img.data_bytes()?.iter().map(|&v| v < 128).collect()))
}

/// The homography sending `from[i]` to `to[i]` (four points, no three collinear).
fn homography(from: &[V2; 4], to: &[V2; 4]) -> Option<Matrix3<f64>> {
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for i in 0..4 {
        let (x, y, u, v) = (from[i].x, from[i].y, to[i].x, to[i].y);
        let r = 2 * i;
        a.row_mut(r)
            .copy_from_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y]);
        a.row_mut(r + 1)
            .copy_from_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y]);
        b[r] = u;
        b[r + 1] = v;
    }
    let h = a.lu().solve(&b)?;
    Some(Matrix3::new(
        h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0,
    ))
}

fn apply(h: &Matrix3<f64>, p: V2) -> V2 {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    V2::new(q.x / q.z, q.y / q.z)
}

/// A marker ready to classify sample points.
struct Placed {
    quad: ConvexQuad,
    /// Ideal normalized → marker unit square ([0, 1]², x right, y down as printed).
    to_marker: Matrix3<f64>,
    cells: usize,
    black: Vec<bool>,
}

impl Placed {
    /// `Some(dark)` inside the marker.
    #[inline]
    fn sample(&self, x: f64, y: f64) -> Option<bool> {
        if !self.quad.contains(x, y) {
            return None;
        }
        let m = apply(&self.to_marker, V2::new(x, y));
        let n = self.cells;
        let cell = |t: f64| ((t * n as f64).floor().max(0.0) as usize).min(n - 1);
        Some(self.black[cell(m.y) * n + cell(m.x)])
    }
}

const UNIT: [V2; 4] = [
    V2::new(0.0, 0.0),
    V2::new(1.0, 0.0),
    V2::new(1.0, 1.0),
    V2::new(0.0, 1.0),
];

/// Largest distance of a corner from the plane of the other three, relative to the size.
fn non_planarity(c: &[Point3<f64>; 4]) -> f64 {
    let n = (c[1] - c[0]).cross(&(c[3] - c[0]));
    let size = (c[2] - c[0]).norm().max(1e-12);
    match n.try_normalize(1e-18) {
        Some(n) => (c[2] - c[0]).dot(&n).abs() / size,
        None => f64::INFINITY,
    }
}

impl Renderer {
    /// Renders markers on a white plane (blur, noise, clutter, occluders, lighting as
    /// [`RenderOptions`] says; `pattern_level` is the markers' black, `board_level` their
    /// white).
    pub fn render_markers(
        &self,
        scene: &MarkerScene,
        opts: &RenderOptions,
    ) -> Result<RenderedMarkers, RenderError> {
        validate(opts)?;
        let mut placed = Vec::with_capacity(scene.markers.len());
        let mut normalized = Vec::with_capacity(scene.markers.len());
        let mut vertices = Vec::new();
        for m in &scene.markers {
            if non_planarity(&m.corners) > 1e-6 {
                return Err(RenderError::InvalidOption(
                    "marker corners must be coplanar",
                ));
            }
            let n = ideal(&m.corners)?;
            let (cells, black) = marker_cells(m.dictionary, m.id)?;
            let from_marker = homography(&UNIT, &n).ok_or(RenderError::InvalidOption(
                "degenerate marker quadrilateral",
            ))?;
            let to_marker = from_marker.try_inverse().ok_or(RenderError::InvalidOption(
                "degenerate marker quadrilateral",
            ))?;
            // Every cell corner is a vertex of the picture: supersample around it.
            for j in 0..=cells {
                for i in 0..=cells {
                    let g = V2::new(i as f64 / cells as f64, j as f64 / cells as f64);
                    vertices.push(self.ideal_to_px(apply(&from_marker, g)));
                }
            }
            placed.push(Placed {
                quad: ConvexQuad::new(&n),
                to_marker,
                cells,
                black,
            });
            normalized.push(n);
        }
        let board_n = scene.board.as_ref().map(ideal).transpose()?;
        if let Some(b) = &board_n {
            vertices.extend(b.iter().map(|&n| self.ideal_to_px(n)));
        }
        let board_q = board_n.as_ref().map(ConvexQuad::new);
        let classify = |x: f64, y: f64| -> u8 {
            for p in &placed {
                if let Some(dark) = p.sample(x, y) {
                    return if dark { PATTERN } else { BOARD };
                }
            }
            if board_q.is_none_or(|b| b.contains(x, y)) {
                BOARD
            } else {
                BACKGROUND
            }
        };
        let corners_px: Vec<[V2; 4]> = normalized
            .iter()
            .map(|n| n.map(|q| self.ideal_to_px(q)))
            .collect();
        let keep_out: Vec<V2> = corners_px.iter().flatten().copied().collect();
        let mut image = self.blank();
        let scratch = &mut RenderScratch::default();
        self.rasterize_into(
            classify,
            &vertices,
            &keep_out,
            opts,
            scratch,
            &mut image.data,
        )?;
        let in_image = corners_px
            .iter()
            .map(|c| c.map(|p| self.intrinsics.contains(p, 0.0)))
            .collect();
        Ok(RenderedMarkers {
            image,
            corners_px,
            corners_normalized: normalized,
            in_image,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use servo::camera::{Distortion, Intrinsics};

    #[test]
    fn the_homography_maps_the_four_points() {
        let to = [
            V2::new(0.1, -0.2),
            V2::new(0.5, -0.15),
            V2::new(0.45, 0.3),
            V2::new(0.05, 0.2),
        ];
        let h = homography(&UNIT, &to).unwrap();
        for i in 0..4 {
            assert!((apply(&h, UNIT[i]) - to[i]).norm() < 1e-12);
        }
    }

    #[test]
    fn a_fronto_parallel_marker_shows_opencvs_cells_where_they_belong() {
        // No distortion, 1 px per mm at 1 m: a 0.16 m marker is 160 px, 20 px per cell
        // (apriltag_36h11: 8 cells).
        let intr = Intrinsics {
            kx: 1000.0,
            ky: 1000.0,
            u0: 200.0,
            v0: 150.0,
            width: 400,
            height: 300,
        };
        let r = Renderer::new(intr, Distortion::default()).unwrap();
        let d = Dictionary::APRILTAG_36H11;
        let m = Marker::square(&Isometry3::translation(0.0, 0.0, 1.0), d, 3, 0.16);
        let out = r
            .render_markers(
                &MarkerScene {
                    markers: vec![m],
                    board: None,
                },
                &RenderOptions::default(),
            )
            .unwrap();
        assert!((out.corners_px[0][0] - V2::new(120.0, 70.0)).norm() < 1e-9);
        assert!((out.corners_px[0][2] - V2::new(280.0, 230.0)).norm() < 1e-9);
        let (n, black) = marker_cells(d, 3).unwrap();
        assert_eq!(n, 8);
        let o = RenderOptions::default();
        for row in 0..n {
            for col in 0..n {
                // Cell centre: pixel 120 + 20·col + 10 (pixel centres at integers).
                let (u, v) = (120 + 20 * col as u32 + 10, 70 + 20 * row as u32 + 10);
                let want = if black[row * n + col] {
                    o.pattern_level
                } else {
                    o.board_level
                };
                assert_eq!(
                    f64::from(out.image.get(u, v).unwrap()),
                    want,
                    "cell {row},{col}"
                );
            }
        }
        // The border is black all round, the plane outside white.
        assert!((0..n).all(|k| black[k] && black[k * n] && black[(n - 1) * n + k]));
        assert_eq!(f64::from(out.image.get(100, 60).unwrap()), o.board_level);
    }
}
