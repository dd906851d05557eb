//! Synthetic camera images of the rectangle pattern, with known sub-pixel ground truth.
//!
//! Inverse mapping: every pixel (or sub-sample) is undistorted to an ideal normalized ray
//! (inverse of eq 14, then eq 1) and tested against the target. Perspective projection maps
//! the target plane to the ideal normalized image plane by a homography, which sends the planar
//! quadrilateral (all corners in front of the camera) to the convex quadrilateral of its projected
//! corners; so "the ray hits the plane inside the quad" is exactly "the ideal normalized point
//! lies inside the projected quad", which is what is tested.
//!
//! Speed: the undistorted coordinates of the pixel-corner lattice are computed once per
//! [`Renderer`] (they depend only on the camera). A pixel whose four lattice corners agree
//! (and which holds no target vertex) is uniform; only the others, about 1 % of the image,
//! are supersampled (`S × S` samples, bilinear in the lattice, which is affine to ~1e-4 px
//! over one pixel for this lens).

pub mod blur;
pub mod board;

use nalgebra::{Isometry3, Point3, Vector2};
use opencv::boxed_ref::BoxedRef;
use opencv::core::{self, Mat, MatTraitConst, Point, Rect, Scalar};
use opencv::imgproc;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use servo::camera::{Distortion, Intrinsics, project};

pub mod marker;

/// Errors of the renderer.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("target corner {index} is not in front of the camera (z = {z})")]
    BehindCamera { index: usize, z: f64 },
    #[error("invalid render option: {0}")]
    InvalidOption(&'static str),
    #[error("image size {width}x{height} is not supported")]
    BadSize { width: u32, height: u32 },
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
}

/// An 8-bit grayscale image, row-major, no padding.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl GrayImage {
    /// A `width × height` image of one grey `level`.
    pub fn filled(width: u32, height: u32, level: u8) -> Self {
        Self {
            width,
            height,
            data: vec![level; width as usize * height as usize],
        }
    }

    /// A zero-copy `CV_8UC1` view for OpenCV.
    pub fn as_mat(&self) -> Result<BoxedRef<'_, Mat>, opencv::Error> {
        Mat::new_rows_cols_with_data(self.height as i32, self.width as i32, &self.data)
    }

    /// Grey level at (x, y), `None` outside.
    pub fn get(&self, x: u32, y: u32) -> Option<u8> {
        if x < self.width && y < self.height {
            self.data
                .get(y as usize * self.width as usize + x as usize)
                .copied()
        } else {
            None
        }
    }

    /// Writes a PNG (or any format `imwrite` knows from the extension); for debugging.
    pub fn save(&self, path: &str) -> Result<(), opencv::Error> {
        let m = self.as_mat()?;
        opencv::imgcodecs::imwrite(path, &m, &core::Vector::new()).map(|_| ())
    }
}

/// The planar target in the camera frame: the dark quadrilateral and, optionally, the white
/// board around it (outside the board is background). Without a board the white plane fills
/// the whole view.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    /// Pattern corners, in the order the ground truth is reported.
    pub pattern: [Point3<f64>; 4],
    pub board: Option<[Point3<f64>; 4]>,
}

impl Target {
    /// A `width × height` m rectangle centred on the origin of the target frame (plane z = 0),
    /// corners ordered (−x,−y), (+x,−y), (+x,+y), (−x,+y): top-left, then clockwise in the image
    /// for a fronto-parallel target. `board_margin` (m) adds a white board around it.
    /// `camera_from_target` places the target frame in the camera frame.
    pub fn rectangle(
        camera_from_target: &Isometry3<f64>,
        width: f64,
        height: f64,
        board_margin: Option<f64>,
    ) -> Self {
        let quad = |hw: f64, hh: f64| {
            [(-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh)]
                .map(|(x, y)| camera_from_target * Point3::new(x, y, 0.0))
        };
        Self {
            pattern: quad(width / 2.0, height / 2.0),
            board: board_margin.map(|m| quad(width / 2.0 + m, height / 2.0 + m)),
        }
    }
}

/// Multiplicative illumination falling off linearly across the image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Gain at the dark end (the bright end has gain 1).
    pub min_gain: f64,
    /// Direction of increasing brightness, radians from the +u axis.
    pub angle_rad: f64,
}

/// Something in front of the target, drawn opaque with grey level `level`.
#[derive(Debug, Clone, PartialEq)]
pub enum Occluder {
    Disc {
        center_px: Vector2<f64>,
        radius_px: f64,
        level: f64,
    },
    Polygon {
        points_px: Vec<Vector2<f64>>,
        level: f64,
    },
}

/// Rendering options. [`Default`] is a clean, sharp, noise-free image.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Samples per pixel side in edge pixels (S × S samples).
    pub supersample: u32,
    pub pattern_level: f64,
    pub board_level: f64,
    pub background_level: f64,
    /// Optics blur, Gaussian σ in pixels (0 = none).
    pub blur_sigma_px: f64,
    /// Sensor noise, Gaussian σ in grey levels (0 = none).
    pub noise_sigma: f64,
    pub lighting: Option<Lighting>,
    /// Number of clutter items (text strings and shapes); placed so they never come within
    /// `clutter_clearance_px` of the pattern.
    pub clutter: usize,
    pub clutter_clearance_px: f64,
    pub occluders: Vec<Occluder>,
    /// Seeds noise and clutter placement.
    pub seed: u64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            supersample: 8,
            pattern_level: 30.0,
            board_level: 215.0,
            background_level: 110.0,
            blur_sigma_px: 0.0,
            noise_sigma: 0.0,
            lighting: None,
            clutter: 0,
            clutter_clearance_px: 40.0,
            occluders: Vec::new(),
            seed: 0,
        }
    }
}

impl RenderOptions {
    /// A camera's image: optics blur (σ in px) and sensor noise (σ in grey levels, drawn from
    /// `seed`), the rest [`Default`].
    ///
    /// ```
    /// use camera_adapter::render::RenderOptions;
    /// let o = RenderOptions::camera(1.5, 2.0, 7);
    /// assert_eq!((o.blur_sigma_px, o.noise_sigma, o.seed), (1.5, 2.0, 7));
    /// assert_eq!(o.supersample, RenderOptions::default().supersample);
    /// ```
    pub fn camera(blur_sigma_px: f64, noise_sigma: f64, seed: u64) -> Self {
        Self {
            blur_sigma_px,
            noise_sigma,
            seed,
            ..Self::default()
        }
    }
}

/// A rendered frame and its ground truth.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub image: GrayImage,
    /// True distorted pixel positions of the pattern corners, in [`Target::pattern`] order.
    pub corners_px: [Vector2<f64>; 4],
    /// True ideal normalized coordinates (eq 1 without distortion) of the corners.
    pub corners_normalized: [Vector2<f64>; 4],
    /// Whether each corner lies inside the image.
    pub in_image: [bool; 4],
    /// Whether each corner is covered (or nearly, within 3σ blur + 2 px) by an occluder.
    pub occluded: [bool; 4],
}

/// What [`Renderer::render_into`] reuses from frame to frame, so a steady render allocates
/// nothing: the lattice's classes, the forced-supersample list, the float canvas (~8 MB for
/// the paper's camera), the blur's kernel and rows, and the blurred canvas.
#[derive(Default)]
pub struct RenderScratch {
    codes: Vec<u8>,
    forced: Vec<(usize, usize)>,
    canvas: Vec<f32>,
    sensor: Sensor,
}

/// The simulated camera's optics and sensor, applied to a shaded float canvas: the blur (its
/// kernel and rows reused, and the blurred canvas), the sensor noise and the rounding to grey
/// levels. Every renderer (targets, markers, calibration boards) exposes through it.
#[derive(Debug, Default)]
pub(crate) struct Sensor {
    blur: blur::Blur,
    blurred: Vec<f32>,
}

impl Sensor {
    /// `out` (`w × h` grey bytes) from `canvas`: blurred with σ `opts.blur_sigma_px`, plus
    /// Gaussian noise of σ `opts.noise_sigma` grey levels drawn from `rng`, rounded and clamped.
    pub(crate) fn expose(
        &mut self,
        canvas: &[f32],
        (w, h): (usize, usize),
        opts: &RenderOptions,
        rng: &mut StdRng,
        out: &mut [u8],
    ) -> Result<(), RenderError> {
        let shaded: &[f32] = if opts.blur_sigma_px > 0.0 {
            self.blur
                .apply(canvas, w, h, opts.blur_sigma_px, &mut self.blurred);
            &self.blurred
        } else {
            canvas
        };
        let noise = if opts.noise_sigma > 0.0 {
            Some(Normal::new(0.0, opts.noise_sigma as f32).map_err(|_| {
                RenderError::InvalidOption("noise_sigma must be finite and non-negative")
            })?)
        } else {
            None
        };
        for (px, &g) in out.iter_mut().zip(shaded) {
            let g = g + noise.map_or(0.0, |n| n.sample(rng));
            *px = g.round().clamp(0.0, 255.0) as u8;
        }
        Ok(())
    }
}

impl std::fmt::Debug for RenderScratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RenderScratch")
            .field("canvas_px", &self.canvas.len())
            .finish_non_exhaustive()
    }
}

/// Renders images for one camera; holds the precomputed undistortion lattice (~16 MB).
pub struct Renderer {
    intrinsics: Intrinsics,
    distortion: Distortion,
    /// Ideal normalized (x, y) at pixel corner (i − ½, j − ½), i ∈ 0..=W, j ∈ 0..=H.
    lattice: Vec<[f32; 2]>,
}

ipc_types::debug_fields!(Renderer {
    intrinsics,
    distortion
});

/// Ideal → distorted normalized point and the 2×2 Jacobian (row-major) of eq 14.
#[inline]
fn distort_with_jacobian(d: &Distortion, x: f64, y: f64) -> ([f64; 2], [f64; 4]) {
    let r2 = x * x + y * y;
    let radial = 1.0 + d.k1 * r2 + d.k2 * r2 * r2;
    let drad = 2.0 * (d.k1 + 2.0 * d.k2 * r2); // ∂radial/∂x = drad·x
    let xd = x * radial + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
    let j00 = radial + x * drad * x + 2.0 * d.p1 * y + 6.0 * d.p2 * x;
    let j01 = x * drad * y + 2.0 * d.p1 * x + 2.0 * d.p2 * y;
    let j10 = y * drad * x + 2.0 * d.p1 * x + 2.0 * d.p2 * y;
    let j11 = radial + y * drad * y + 6.0 * d.p1 * y + 2.0 * d.p2 * x;
    ([xd, yd], [j00, j01, j10, j11])
}

/// Newton solve of `distort(x) = xd` from `guess`; a warm start one pixel away converges to
/// ~1e-12 in two steps.
#[inline]
fn undistort_newton(d: &Distortion, xd: [f64; 2], guess: [f64; 2], iters: usize) -> [f64; 2] {
    let [mut x, mut y] = guess;
    for _ in 0..iters {
        let (f, j) = distort_with_jacobian(d, x, y);
        let (rx, ry) = (xd[0] - f[0], xd[1] - f[1]);
        let det = j[0] * j[3] - j[1] * j[2];
        if det.abs() < 1e-12 {
            break;
        }
        x += (j[3] * rx - j[1] * ry) / det;
        y += (-j[2] * rx + j[0] * ry) / det;
    }
    [x, y]
}

/// A convex polygon as half-planes `a·x + b·y + c ≥ 0` (inside) in ideal normalized space.
#[derive(Clone, Copy)]
struct ConvexQuad {
    lines: [[f64; 3]; 4],
}

impl ConvexQuad {
    fn new(p: &[Vector2<f64>; 4]) -> Self {
        // Orientation-independent: flip all lines if the polygon is wound the other way.
        let area2: f64 = (0..4)
            .map(|i| {
                let (a, b) = (p[i], p[(i + 1) % 4]);
                a.x * b.y - b.x * a.y
            })
            .sum();
        let s = if area2 >= 0.0 { 1.0 } else { -1.0 };
        let lines = std::array::from_fn(|i| {
            let (a, b) = (p[i], p[(i + 1) % 4]);
            // Left normal of a→b, positive inside for counter-clockwise (area2 > 0) winding.
            let (na, nb) = (-(b.y - a.y) * s, (b.x - a.x) * s);
            [na, nb, -(na * a.x + nb * a.y)]
        });
        Self { lines }
    }

    #[inline]
    fn contains(&self, x: f64, y: f64) -> bool {
        self.lines.iter().all(|l| l[0] * x + l[1] * y + l[2] >= 0.0)
    }
}

/// Scene classes of a sample point.
const BACKGROUND: u8 = 0;
const BOARD: u8 = 1;
const PATTERN: u8 = 2;

impl Renderer {
    /// Precomputes the undistortion lattice (tens of ms in release).
    pub fn new(intrinsics: Intrinsics, distortion: Distortion) -> Result<Self, RenderError> {
        let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
        if w == 0 || h == 0 || w > 16384 || h > 16384 {
            return Err(RenderError::BadSize {
                width: intrinsics.width,
                height: intrinsics.height,
            });
        }
        let mut lattice = Vec::with_capacity((w + 1) * (h + 1));
        let mut row_start = [0.0, 0.0];
        for j in 0..=h {
            let yd = (j as f64 - 0.5 - intrinsics.v0) / intrinsics.ky;
            let mut prev = row_start;
            for i in 0..=w {
                let xd = (i as f64 - 0.5 - intrinsics.u0) / intrinsics.kx;
                let iters = if i == 0 { 8 } else { 3 };
                let guess = if i == 0 && j == 0 { [xd, yd] } else { prev };
                let xy = undistort_newton(&distortion, [xd, yd], guess, iters);
                if i == 0 {
                    row_start = xy;
                }
                prev = xy;
                lattice.push([xy[0] as f32, xy[1] as f32]);
            }
        }
        Ok(Self {
            intrinsics,
            distortion,
            lattice,
        })
    }

    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }

    pub fn distortion(&self) -> &Distortion {
        &self.distortion
    }

    /// Distorted pixel position of a camera-frame point (eq 14 then eq 1).
    pub fn project_px(&self, p: &Point3<f64>) -> Option<Vector2<f64>> {
        project(p).map(|xy| self.intrinsics.to_pixel(self.distortion.distort(xy)))
    }

    /// Renders one frame.
    pub fn render(&self, target: &Target, opts: &RenderOptions) -> Result<Rendered, RenderError> {
        let mut image = self.blank();
        let pattern_n =
            self.render_into(target, opts, &mut RenderScratch::default(), &mut image.data)?;
        let corners_px = pattern_n.map(|n| self.ideal_to_px(n));
        let in_image = corners_px.map(|c| self.intrinsics.contains(c, 0.0));
        let reach = 3.0 * opts.blur_sigma_px + 2.0;
        let occluded =
            corners_px.map(|c| opts.occluders.iter().any(|o| occluder_near(o, c, reach)));
        Ok(Rendered {
            image,
            corners_px,
            corners_normalized: pattern_n,
            in_image,
            occluded,
        })
    }

    /// Renders one frame into `out` (`width × height` grey bytes of the intrinsics, rows
    /// packed: the camera's image memory, e.g. a loaned shared-memory sample) with the
    /// buffers of `scratch`; returns the pattern corners' ideal normalized coordinates.
    /// Allocation-free once `scratch` has rendered a frame of this size, unless `opts` asks
    /// for clutter or occluders.
    pub fn render_into(
        &self,
        target: &Target,
        opts: &RenderOptions,
        scratch: &mut RenderScratch,
        out: &mut [u8],
    ) -> Result<[Vector2<f64>; 4], RenderError> {
        validate(opts)?;
        let pattern_n = ideal(&target.pattern)?;
        let board_n = target.board.as_ref().map(ideal).transpose()?;
        let pattern_q = ConvexQuad::new(&pattern_n);
        let board_q = board_n.as_ref().map(ConvexQuad::new);
        let classify = |x: f64, y: f64| -> u8 {
            if pattern_q.contains(x, y) {
                PATTERN
            } else if board_q.is_none_or(|b| b.contains(x, y)) {
                BOARD
            } else {
                BACKGROUND
            }
        };
        let corners_px = pattern_n.map(|n| self.ideal_to_px(n));
        // Pixels holding a target vertex must be supersampled even if their corners agree.
        let mut vertices = [Vector2::zeros(); 8];
        let mut nv = 0;
        for v in corners_px
            .iter()
            .copied()
            .chain(board_n.iter().flatten().map(|&n| self.ideal_to_px(n)))
        {
            vertices[nv] = v;
            nv += 1;
        }
        self.rasterize_into(classify, &vertices[..nv], &corners_px, opts, scratch, out)?;
        Ok(pattern_n)
    }

    /// Distorted pixel position of an ideal normalized point (eq 14 then eq 1).
    fn ideal_to_px(&self, n: Vector2<f64>) -> Vector2<f64> {
        self.intrinsics.to_pixel(self.distortion.distort(n))
    }

    /// The mean of `level` over `s × s` samples inside pixel (u, v), each sample's ideal
    /// normalized coordinates bilinear in the lattice around the pixel.
    pub(crate) fn supersampled(
        &self,
        u: usize,
        v: usize,
        s: usize,
        level: impl Fn(f64, f64) -> f64,
    ) -> f32 {
        let lw = self.intrinsics.width as usize + 1;
        let l = |i: usize, j: usize| {
            let n = self.lattice[j * lw + i];
            (f64::from(n[0]), f64::from(n[1]))
        };
        let (n00, n10, n01, n11) = (l(u, v), l(u + 1, v), l(u, v + 1), l(u + 1, v + 1));
        let inv_s = 1.0 / s as f64;
        let mut acc = 0.0;
        for sj in 0..s {
            let b = (sj as f64 + 0.5) * inv_s;
            // Bilinear in the lattice: left and right edges at this sub-row.
            let lx = n00.0 + (n01.0 - n00.0) * b;
            let ly = n00.1 + (n01.1 - n00.1) * b;
            let rx = n10.0 + (n11.0 - n10.0) * b;
            let ry = n10.1 + (n11.1 - n10.1) * b;
            for si in 0..s {
                let a = (si as f64 + 0.5) * inv_s;
                acc += level(lx + (rx - lx) * a, ly + (ry - ly) * a);
            }
        }
        (acc * (1.0 / (s * s) as f64)) as f32
    }

    /// A black image of the camera's size, to render into.
    fn blank(&self) -> GrayImage {
        GrayImage::filled(self.intrinsics.width, self.intrinsics.height, 0)
    }

    /// Rasterizes a planar scene: `classify` maps an ideal normalized point to its class
    /// (`BACKGROUND`, `BOARD`, `PATTERN`); pixels whose lattice corners disagree, and those
    /// around `vertices_px`, are supersampled. Then clutter (kept clear of `keep_out_px`'s
    /// bounding box), occluders, lighting, blur and noise, as `opts` says, into `out` (the
    /// image's packed grey bytes) with the buffers of `scratch`.
    fn rasterize_into(
        &self,
        classify: impl Fn(f64, f64) -> u8,
        vertices_px: &[Vector2<f64>],
        keep_out_px: &[Vector2<f64>],
        opts: &RenderOptions,
        scratch: &mut RenderScratch,
        out: &mut [u8],
    ) -> Result<(), RenderError> {
        let (w, h) = (
            self.intrinsics.width as usize,
            self.intrinsics.height as usize,
        );
        if out.len() != w * h {
            return Err(RenderError::BadSize {
                width: self.intrinsics.width,
                height: self.intrinsics.height,
            });
        }
        let levels = [opts.background_level, opts.board_level, opts.pattern_level];
        let RenderScratch {
            codes,
            forced,
            canvas,
            sensor,
        } = scratch;

        // Class of every lattice point.
        let lw = w + 1;
        codes.clear();
        codes.extend(
            self.lattice
                .iter()
                .map(|n| classify(f64::from(n[0]), f64::from(n[1]))),
        );

        forced.clear();
        for c in vertices_px {
            let (cu, cv) = (c.x.round() as i64, c.y.round() as i64);
            for dv in -1..=1 {
                for du in -1..=1 {
                    let (u, v) = (cu + du, cv + dv);
                    if u >= 0 && v >= 0 && (u as usize) < w && (v as usize) < h {
                        forced.push((u as usize, v as usize));
                    }
                }
            }
        }

        let s = opts.supersample as usize;
        // Every pixel is written below.
        canvas.resize(w * h, 0.0);
        let shade_mixed = |u: usize, v: usize| -> f32 {
            self.supersampled(u, v, s, |x, y| levels[classify(x, y) as usize])
        };
        for v in 0..h {
            let top = &codes[v * lw..(v + 1) * lw];
            let bottom = &codes[(v + 1) * lw..(v + 2) * lw];
            let row = &mut canvas[v * w..(v + 1) * w];
            for (u, px) in row.iter_mut().enumerate() {
                let c = top[u];
                *px = if c == top[u + 1] && c == bottom[u] && c == bottom[u + 1] {
                    levels[c as usize] as f32
                } else {
                    shade_mixed(u, v)
                };
            }
        }
        for &(u, v) in forced.iter() {
            canvas[v * w + u] = shade_mixed(u, v);
        }

        let mut rng = StdRng::seed_from_u64(opts.seed);
        // Clutter and occluders are drawn by OpenCV (tests and studies; the daemon's scene has
        // neither), so only they need a Mat header over the canvas.
        if opts.clutter > 0 || !opts.occluders.is_empty() {
            let mut mat = Mat::new_rows_cols_with_data_mut(h as i32, w as i32, &mut canvas[..])?;
            if opts.clutter > 0 {
                draw_clutter(&mut mat, keep_out_px, opts, &mut rng)?;
            }
            for occ in &opts.occluders {
                draw_occluder(&mut mat, occ)?;
            }
        }
        if let Some(l) = opts.lighting {
            let (dx, dy) = (l.angle_rad.cos(), l.angle_rad.sin());
            // Project the image corners on the direction to map it onto [min_gain, 1].
            let ext = [
                (0.0, 0.0),
                (w as f64, 0.0),
                (0.0, h as f64),
                (w as f64, h as f64),
            ]
            .map(|(x, y)| x * dx + y * dy);
            let lo = ext.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = ext.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let span = (hi - lo).max(1.0);
            for v in 0..h {
                for u in 0..w {
                    let t = ((u as f64 * dx + v as f64 * dy) - lo) / span;
                    canvas[v * w + u] *= (l.min_gain + (1.0 - l.min_gain) * t) as f32;
                }
            }
        }
        sensor.expose(canvas, (w, h), opts, &mut rng, out)
    }
}

/// Ideal normalized projections of four camera-frame points.
fn ideal(pts: &[Point3<f64>; 4]) -> Result<[Vector2<f64>; 4], RenderError> {
    let mut out = [Vector2::zeros(); 4];
    for (i, p) in pts.iter().enumerate() {
        out[i] = project(p).ok_or(RenderError::BehindCamera { index: i, z: p.z })?;
    }
    Ok(out)
}

fn validate(opts: &RenderOptions) -> Result<(), RenderError> {
    let finite = [
        opts.pattern_level,
        opts.board_level,
        opts.background_level,
        opts.blur_sigma_px,
        opts.noise_sigma,
        opts.clutter_clearance_px,
    ];
    if finite.iter().any(|v| !v.is_finite()) {
        return Err(RenderError::InvalidOption(
            "levels, blur and noise must be finite",
        ));
    }
    if !(1..=32).contains(&opts.supersample) {
        return Err(RenderError::InvalidOption("supersample must be in 1..=32"));
    }
    if opts.blur_sigma_px < 0.0 || opts.blur_sigma_px > 50.0 {
        return Err(RenderError::InvalidOption(
            "blur_sigma_px must be in [0, 50]",
        ));
    }
    if opts.noise_sigma < 0.0 {
        return Err(RenderError::InvalidOption(
            "noise_sigma must be non-negative",
        ));
    }
    if let Some(l) = opts.lighting
        && (!(0.0..=1.0).contains(&l.min_gain) || !l.angle_rad.is_finite())
    {
        return Err(RenderError::InvalidOption(
            "lighting min_gain must be in [0, 1]",
        ));
    }
    Ok(())
}

fn occluder_near(o: &Occluder, c: Vector2<f64>, reach: f64) -> bool {
    match o {
        Occluder::Disc {
            center_px,
            radius_px,
            ..
        } => (c - center_px).norm() <= radius_px + reach,
        Occluder::Polygon { points_px, .. } => {
            if points_px.len() < 3 {
                return false;
            }
            let contour: core::Vector<core::Point2f> = points_px
                .iter()
                .map(|p| core::Point2f::new(p.x as f32, p.y as f32))
                .collect();
            imgproc::point_polygon_test(&contour, core::Point2f::new(c.x as f32, c.y as f32), true)
                .is_ok_and(|d| d >= -reach)
        }
    }
}

fn draw_occluder(mat: &mut impl core::ToInputOutputArray, o: &Occluder) -> Result<(), RenderError> {
    // Sub-pixel (shift = 4) anti-aliased drawing; occluders are not measurement targets.
    const SHIFT: i32 = 4;
    let fix = |v: f64| (v * f64::from(1 << SHIFT)).round() as i32;
    match o {
        Occluder::Disc {
            center_px,
            radius_px,
            level,
        } => {
            imgproc::circle(
                mat,
                Point::new(fix(center_px.x), fix(center_px.y)),
                fix(*radius_px),
                Scalar::all(*level),
                -1,
                imgproc::LINE_AA,
                SHIFT,
            )?;
        }
        Occluder::Polygon { points_px, level } => {
            let pts: core::Vector<Point> = points_px
                .iter()
                .map(|p| Point::new(fix(p.x), fix(p.y)))
                .collect();
            let polys: core::Vector<core::Vector<Point>> = std::iter::once(pts).collect();
            imgproc::fill_poly(
                mat,
                &polys,
                Scalar::all(*level),
                imgproc::LINE_AA,
                SHIFT,
                Point::default(),
            )?;
        }
    }
    Ok(())
}

/// Draws text and shapes at random places whose bounding boxes stay clear of the pattern.
fn draw_clutter(
    mat: &mut (impl MatTraitConst + core::ToInputOutputArray),
    keep_out_px: &[Vector2<f64>],
    opts: &RenderOptions,
    rng: &mut StdRng,
) -> Result<(), RenderError> {
    const WORDS: [&str; 8] = [
        "VSERVO",
        "calib 4.6",
        "MER-200",
        "x=0.334",
        "ROBOT",
        "42",
        "WARNING",
        "kc1 -0.118",
    ];
    let (w, h) = (mat.cols(), mat.rows());
    let clear = opts.clutter_clearance_px;
    // Nothing to keep clear of: every place is free.
    let keep_out = crate::detector::bounds(keep_out_px)
        .map(|(lo, hi)| (lo.add_scalar(-clear), hi.add_scalar(clear)));
    let overlaps = |r: Rect| {
        keep_out.is_some_and(|(lo, hi)| {
            f64::from(r.x) < hi.x
                && f64::from(r.x + r.width) > lo.x
                && f64::from(r.y) < hi.y
                && f64::from(r.y + r.height) > lo.y
        })
    };
    let mut placed = 0;
    for _ in 0..opts.clutter * 50 {
        if placed == opts.clutter {
            break;
        }
        let level = Scalar::all(rng.random_range(10.0..90.0));
        let kind = rng.random_range(0..4u32);
        let (cx, cy) = (rng.random_range(0..w.max(1)), rng.random_range(0..h.max(1)));
        match kind {
            0 => {
                let text = WORDS[rng.random_range(0..WORDS.len())];
                let scale = rng.random_range(0.8..2.2);
                let thick = rng.random_range(1..4);
                let mut base = 0;
                let sz = imgproc::get_text_size(
                    text,
                    imgproc::FONT_HERSHEY_SIMPLEX,
                    scale,
                    thick,
                    &mut base,
                )?;
                let bbox = Rect::new(cx, cy - sz.height, sz.width, sz.height + base + thick);
                if overlaps(bbox) {
                    continue;
                }
                imgproc::put_text(
                    mat,
                    text,
                    Point::new(cx, cy),
                    imgproc::FONT_HERSHEY_SIMPLEX,
                    scale,
                    level,
                    thick,
                    imgproc::LINE_AA,
                    false,
                )?;
            }
            1 => {
                let r = rng.random_range(8..50);
                if overlaps(Rect::new(cx - r, cy - r, 2 * r, 2 * r)) {
                    continue;
                }
                imgproc::circle(mat, Point::new(cx, cy), r, level, -1, imgproc::LINE_AA, 0)?;
            }
            2 => {
                // A small rotated dark quadrilateral: a decoy for the quad search.
                let (a, b) = (rng.random_range(15.0..60.0), rng.random_range(15.0..60.0));
                let th: f64 = rng.random_range(0.0..std::f64::consts::PI);
                let pts: core::Vector<Point> = [(-a, -b), (a, -b), (a, b), (-a, b)]
                    .iter()
                    .map(|&(x, y)| {
                        Point::new(
                            cx + (x * th.cos() - y * th.sin()).round() as i32,
                            cy + (x * th.sin() + y * th.cos()).round() as i32,
                        )
                    })
                    .collect();
                let e = (a.hypot(b)).ceil() as i32;
                if overlaps(Rect::new(cx - e, cy - e, 2 * e, 2 * e)) {
                    continue;
                }
                imgproc::fill_convex_poly(mat, &pts, level, imgproc::LINE_AA, 0)?;
            }
            _ => {
                let (dx, dy) = (rng.random_range(-120..120), rng.random_range(-120..120));
                let r = Rect::new(cx.min(cx + dx), cy.min(cy + dy), dx.abs() + 1, dy.abs() + 1);
                if overlaps(r) {
                    continue;
                }
                let t = rng.random_range(1..5);
                imgproc::line(
                    mat,
                    Point::new(cx, cy),
                    Point::new(cx + dx, cy + dy),
                    level,
                    t,
                    imgproc::LINE_AA,
                    0,
                )?;
            }
        }
        placed += 1;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newton_inverts_distortion() {
        let d = Distortion::PAPER;
        for &(x, y) in &[(0.0, 0.0), (0.4, -0.3), (-0.45, 0.33), (0.1, 0.2)] {
            let (xd, _) = distort_with_jacobian(&d, x, y);
            let back = undistort_newton(&d, xd, xd, 10);
            assert!((back[0] - x).abs() < 1e-12 && (back[1] - y).abs() < 1e-12);
            let c = d.distort(Vector2::new(x, y));
            assert!((c.x - xd[0]).abs() < 1e-15 && (c.y - xd[1]).abs() < 1e-15);
        }
    }

    #[test]
    fn edge_pixels_get_exact_area_coverage() {
        // No distortion, fronto-parallel: the left edge sits at u = 60.25, so pixel 60
        // (covering 59.5..60.5) is 1/4 pattern, 3/4 board.
        let intr = Intrinsics {
            kx: 100.0,
            ky: 100.0,
            u0: 100.0,
            v0: 75.0,
            width: 200,
            height: 150,
        };
        let r = Renderer::new(intr, Distortion::default()).unwrap();
        let p = |x: f64, y: f64| Point3::new(x, y, 1.0);
        let target = Target {
            pattern: [p(-0.3975, -0.2), p(0.3, -0.2), p(0.3, 0.2), p(-0.3975, 0.2)],
            board: None,
        };
        let out = r.render(&target, &RenderOptions::default()).unwrap();
        let at = |u| out.image.get(u, 75).unwrap();
        assert_eq!((at(59), at(60), at(61)), (215, 169, 30)); // 0.25·30 + 0.75·215 = 168.75
        assert!((out.corners_px[0] - Vector2::new(60.25, 55.0)).norm() < 1e-9);
        assert!(out.in_image.iter().all(|&v| v));
    }

    #[test]
    fn behind_camera_is_an_error() {
        let r = Renderer::new(
            Intrinsics {
                width: 64,
                height: 48,
                ..Intrinsics::PAPER
            },
            Distortion::PAPER,
        )
        .unwrap();
        let p = |x: f64, y: f64, z: f64| Point3::new(x, y, z);
        let t = Target {
            pattern: [
                p(0.0, 0.0, 1.0),
                p(0.1, 0.0, 1.0),
                p(0.1, 0.1, -1.0),
                p(0.0, 0.1, 1.0),
            ],
            board: None,
        };
        assert!(matches!(
            r.render(&t, &RenderOptions::default()),
            Err(RenderError::BehindCamera { index: 2, .. })
        ));
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let d = Distortion::PAPER;
        let (x, y, e) = (0.31, -0.22, 1e-7);
        let (f, j) = distort_with_jacobian(&d, x, y);
        let (fx, _) = distort_with_jacobian(&d, x + e, y);
        let (fy, _) = distort_with_jacobian(&d, x, y + e);
        let num = [
            (fx[0] - f[0]) / e,
            (fy[0] - f[0]) / e,
            (fx[1] - f[1]) / e,
            (fy[1] - f[1]) / e,
        ];
        for k in 0..4 {
            assert!((num[k] - j[k]).abs() < 1e-5, "{k}: {} vs {}", num[k], j[k]);
        }
    }
}
