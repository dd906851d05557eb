//! Sub-pixel refinement: edge profiles across each side, straight-line fits in the undistorted
//! ("ideal pixel") image, intersections, and a local check of every corner.
//!
//! Lines are fitted after undistortion because the pattern's sides are straight only there; in
//! the raw image this lens bends a 1300 px side by ~5 px. Each profile is measured in the raw
//! image (where the pixels are) and its edge point moved to ideal pixels with the local
//! Jacobian of the lens, which needs no iterative undistortion per point.

use super::{DetectorError, GrayView};
use nalgebra::{Matrix2, Vector2};
use servo::camera::{Distortion, Intrinsics};

type V2 = Vector2<f64>;

/// The camera as maps between distorted pixels and ideal pixels (`K · undistort(K⁻¹ p)`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Lens {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
}

impl Lens {
    /// Checks that the intrinsics and distortion are finite (`kx`, `ky` > 0).
    pub fn new(intrinsics: Intrinsics, distortion: Distortion) -> Result<Self, DetectorError> {
        let i = &intrinsics;
        let vals = [i.kx, i.ky, i.u0, i.v0];
        if vals.iter().any(|v| !v.is_finite()) || i.kx <= 0.0 || i.ky <= 0.0 {
            return Err(DetectorError::InvalidConfig(
                "intrinsics must be finite, kx, ky > 0",
            ));
        }
        let d = [distortion.k1, distortion.k2, distortion.p1, distortion.p2];
        if d.iter().any(|v| !v.is_finite()) {
            return Err(DetectorError::InvalidConfig("distortion must be finite"));
        }
        Ok(Self {
            intrinsics,
            distortion,
        })
    }

    /// Distorted pixel → ideal normalized coordinates: the features the detector reports. The
    /// same lens model as the refinement's line fits (servo::camera), so a corner and the
    /// edges it was fitted from are undistorted alike; no OpenCV call, so nothing allocates.
    #[inline]
    pub fn normalized(&self, p: V2) -> V2 {
        self.distortion.undistort(self.intrinsics.normalize(p))
    }

    /// Ideal pixel → distorted pixel.
    #[inline]
    pub fn distort_px(&self, q: V2) -> V2 {
        let i = &self.intrinsics;
        i.to_pixel(self.distortion.distort(i.normalize(q)))
    }

    /// Distorted pixel → ideal pixel.
    pub fn undistort_px(&self, p: V2) -> V2 {
        let i = &self.intrinsics;
        i.to_pixel(self.distortion.undistort(i.normalize(p)))
    }

    /// Jacobian of [`Lens::distort_px`] at `q` (central differences; the map is smooth).
    pub fn jacobian(&self, q: V2) -> Matrix2<f64> {
        let e = 0.5;
        let dx = (self.distort_px(q + V2::new(e, 0.0)) - self.distort_px(q - V2::new(e, 0.0)))
            / (2.0 * e);
        let dy = (self.distort_px(q + V2::new(0.0, e)) - self.distort_px(q - V2::new(0.0, e)))
            / (2.0 * e);
        Matrix2::from_columns(&[dx, dy])
    }
}

/// Bilinear sampling of the detector's borrowed grey image.
impl GrayView<'_> {
    #[inline]
    fn at(&self, x: usize, y: usize) -> f32 {
        f32::from(self.data[y * self.width + x])
    }

    /// The whole pixel (x, y) truncates to, when `x, y >= min` and its right and lower
    /// neighbours are inside the image.
    #[inline]
    fn cell(&self, x: f64, y: f64, min: f64) -> Option<(usize, usize)> {
        if !(x >= min && y >= min) {
            return None;
        }
        let (x0, y0) = (x as usize, y as usize);
        (x0 + 1 < self.width && y0 + 1 < self.height).then_some((x0, y0))
    }

    /// Bilinear intensity at (x, y) (pixel centres at integers); `None` off the image.
    #[inline]
    pub fn bilinear(&self, x: f64, y: f64) -> Option<f32> {
        let (x0, y0) = self.cell(x, y, 0.0)?;
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let top = self.at(x0, y0) * (1.0 - fx) + self.at(x0 + 1, y0) * fx;
        let bot = self.at(x0, y0 + 1) * (1.0 - fx) + self.at(x0 + 1, y0 + 1) * fx;
        Some(top * (1.0 - fy) + bot * fy)
    }

    /// Mean of the 3 × 3 pixels centred on whole pixel (x, y); `None` near or off the border.
    pub fn mean3_px(&self, x: f64, y: f64) -> Option<f32> {
        let (x, y) = self.cell(x, y, 1.0)?;
        let mut acc = 0u32;
        for row in self
            .data
            .get((y - 1) * self.width..(y + 2) * self.width)?
            .chunks_exact(self.width)
        {
            acc += row[x - 1..=x + 1]
                .iter()
                .map(|&v| u32::from(v))
                .sum::<u32>();
        }
        Some(acc as f32 / 9.0)
    }
}

/// Tuning shared by all sides.
#[derive(Debug, Clone, Copy)]
pub(crate) struct EdgeParams {
    pub sigma: f64,
    pub min_contrast: f32,
}

/// Most profiles a side is measured with (a pass's `max_profiles` is capped at it): they live
/// in the [`SideFit`], not on the heap.
pub(crate) const MAX_PROFILES: usize = 48;

/// One profile across a side.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Profile {
    /// Distance along the side from its start corner (ideal px).
    pub t: f64,
    /// The edge point in ideal pixels, if an edge was found.
    pub edge: Option<V2>,
    pub dark: f32,
    pub bright: f32,
    pub inlier: bool,
}

/// A fitted side: a point and unit direction in ideal pixels.
#[derive(Debug, Clone)]
pub(crate) struct SideFit {
    pub point: V2,
    pub dir: V2,
    pub length: f64,
    pub end_skip: f64,
    profiles: [Profile; MAX_PROFILES],
    profile_count: usize,
}

impl SideFit {
    /// The side's profiles, from its start corner on.
    pub fn profiles(&self) -> &[Profile] {
        &self.profiles[..self.profile_count]
    }
}

/// Reusable scratch space (a steady detection allocates nothing).
#[derive(Debug, Default)]
pub(crate) struct Scratch {
    samples: Vec<f32>,
    pts: Vec<V2>,
    resid: Vec<f64>,
    sorted: Vec<f64>,
    /// Per edge point: its profile's index, and whether it is an inlier of the line.
    idx: Vec<usize>,
    inl: Vec<bool>,
}

/// Finds the dark→bright edge along `p + s·n`: plateaus at `s ≈ ±half`, the crossing searched
/// in `[−fine_half, fine_half]`. Returns (s, dark, bright).
#[allow(clippy::too_many_arguments)]
fn measure_profile(
    view: &GrayView<'_>,
    p: V2,
    n: V2,
    tangent: V2,
    half: f64,
    fine_half: f64,
    step: f64,
    three_taps: bool,
    params: &EdgeParams,
    buf: &mut Vec<f32>,
) -> Option<(f64, f32, f32)> {
    let at = |s: f64, taps: bool| -> Option<f32> {
        let c = p + n * s;
        // Three taps along the edge average the noise without blurring across it.
        if taps {
            Some(
                (view.bilinear(c.x - tangent.x, c.y - tangent.y)?
                    + view.bilinear(c.x, c.y)?
                    + view.bilinear(c.x + tangent.x, c.y + tangent.y)?)
                    / 3.0,
            )
        } else {
            view.bilinear(c.x, c.y)
        }
    };
    // Plateaus: single taps over the outer 1.5 px of each end.
    let plateau = ((1.5 / step).round() as usize).max(1) + 1;
    let (mut dark, mut bright) = (0.0, 0.0);
    for k in 0..plateau {
        let s = half - k as f64 * step;
        dark += at(-s, false)?;
        bright += at(s, false)?;
    }
    dark /= plateau as f32;
    bright /= plateau as f32;
    if bright - dark < params.min_contrast {
        return None;
    }
    let fine_half = fine_half.min(half);
    let count = (2.0 * fine_half / step).round() as usize + 1;
    buf.clear();
    for k in 0..count {
        buf.push(at(-fine_half + k as f64 * step, three_taps)?);
    }
    let half = fine_half;
    let mid = 0.5 * (dark + bright);
    // Up-crossing of the mid level closest to the predicted edge (s = 0).
    let mut best: Option<f64> = None;
    for k in 0..count - 1 {
        let (a, b) = (buf[k], buf[k + 1]);
        if a < mid && b >= mid {
            let s = -half + (k as f64 + f64::from((mid - a) / (b - a))) * step;
            if best.is_none_or(|o| s.abs() < o.abs()) {
                best = Some(s);
            }
        }
    }
    let s0 = best?;
    // Least-squares line through the near-linear part of the blurred step, for a crossing that
    // averages several samples' noise instead of two.
    let w = params.sigma.max(1.0);
    let (mut n_, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (k, &v) in buf.iter().enumerate() {
        let s = -half + k as f64 * step;
        if (s - s0).abs() <= w {
            let v = f64::from(v);
            n_ += 1.0;
            sx += s;
            sy += v;
            sxx += s * s;
            sxy += s * v;
        }
    }
    let den = n_ * sxx - sx * sx;
    if n_ < 3.0 || den.abs() < 1e-12 {
        return Some((s0, dark, bright));
    }
    let slope = (n_ * sxy - sx * sy) / den;
    let icpt = (sy - slope * sx) / n_;
    if slope <= 0.0 {
        return None;
    }
    let s = (f64::from(mid) - icpt) / slope;
    Some((if (s - s0).abs() < 1.0 { s } else { s0 }, dark, bright))
}

/// Total-least-squares line through `pts` (indices `idx`): (centroid, unit direction).
fn tls_line(pts: &[V2], idx: impl Iterator<Item = usize> + Clone) -> Option<(V2, V2)> {
    let mut n = 0.0;
    let mut c = V2::zeros();
    for i in idx.clone() {
        c += pts[i];
        n += 1.0;
    }
    if n < 2.0 {
        return None;
    }
    c /= n;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for i in idx {
        let d = pts[i] - c;
        sxx += d.x * d.x;
        sxy += d.x * d.y;
        syy += d.y * d.y;
    }
    // Principal axis of the 2×2 scatter matrix.
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    Some((c, V2::new(theta.cos(), theta.sin())))
}

#[inline]
fn line_distance(point: V2, dir: V2, q: V2) -> f64 {
    let d = q - point;
    d.x * dir.y - d.y * dir.x
}

/// How densely a pass samples a side.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PassSpec {
    /// Profile half length (px) and sample step along it.
    pub half: f64,
    /// Half width of the finely sampled window around the predicted edge.
    pub fine_half: f64,
    pub step: f64,
    /// At most this many profiles per side.
    pub max_profiles: usize,
    pub three_taps: bool,
}

/// Fits one side from ideal-pixel endpoints `a → b` (quad clockwise in the image).
pub(crate) fn fit_side(
    view: &GrayView<'_>,
    lens: &Lens,
    a: V2,
    b: V2,
    pass: &PassSpec,
    params: &EdgeParams,
    scratch: &mut Scratch,
) -> Option<SideFit> {
    let (half, step) = (pass.half, pass.step);
    let length = (b - a).norm();
    let end_skip = half + 3.0 * params.sigma + 3.0;
    if !length.is_finite() || length < 4.0 * end_skip {
        return None;
    }
    let dir = (b - a) / length;
    let usable = length - 2.0 * end_skip;
    let count = ((usable / 5.0).round() as usize)
        .clamp(8, pass.max_profiles.max(8))
        .min(MAX_PROFILES);
    let mut profiles = [Profile::default(); MAX_PROFILES];
    scratch.pts.clear();
    scratch.idx.clear();
    for (k, slot) in profiles.iter_mut().enumerate().take(count) {
        let t = end_skip + usable * (k as f64 + 0.5) / count as f64;
        let q = a + dir * t;
        let p = lens.distort_px(q);
        let j = lens.jacobian(q);
        let tangent = (j * dir).normalize();
        // Outward normal: the quad is clockwise in y-down image coordinates.
        let normal = V2::new(tangent.y, -tangent.x);
        let m = measure_profile(
            view,
            p,
            normal,
            tangent,
            half,
            pass.fine_half,
            step,
            pass.three_taps,
            params,
            &mut scratch.samples,
        );
        let mut prof = Profile {
            t,
            edge: None,
            dark: 0.0,
            bright: 0.0,
            inlier: false,
        };
        if let Some((s, dark, bright)) = m
            && let Some(jinv) = j.try_inverse()
        {
            let e = q + jinv * (normal * s);
            prof.edge = Some(e);
            prof.dark = dark;
            prof.bright = bright;
            scratch.idx.push(k);
            scratch.pts.push(e);
        }
        *slot = prof;
    }
    let pts = &scratch.pts;
    let min_support = (count / 3).max(6);
    if pts.len() < min_support {
        return None;
    }
    // Robust start: the two-point line with most support among a few spread-out pairs, so a
    // stray edge (clutter, occluder) cannot drag the first fit.
    let tol = 1.0;
    let mut best = (0usize, a, dir);
    let m = pts.len();
    for k in 0..m.min(12) {
        let i = k * m / m.min(12) / 2;
        let jdx = i + m / 2;
        if jdx >= m || (pts[jdx] - pts[i]).norm() < 1e-6 {
            continue;
        }
        let d = (pts[jdx] - pts[i]).normalize();
        let support = pts
            .iter()
            .filter(|&&q| line_distance(pts[i], d, q).abs() < tol)
            .count();
        if support > best.0 {
            best = (support, pts[i], d);
        }
    }
    let (_, mut point, mut ldir) = best;
    let inl = &mut scratch.inl;
    inl.clear();
    inl.resize(m, false);
    for _ in 0..4 {
        scratch.resid.clear();
        scratch
            .resid
            .extend(pts.iter().map(|&q| line_distance(point, ldir, q).abs()));
        scratch.sorted.clear();
        scratch.sorted.extend_from_slice(&scratch.resid);
        let mid = scratch.sorted.len() / 2;
        let (_, med, _) = scratch.sorted.select_nth_unstable_by(mid, f64::total_cmp);
        let mad = *med * 1.4826;
        let thr = (3.0 * mad).clamp(0.3, tol);
        for (f, r) in inl.iter_mut().zip(&scratch.resid) {
            *f = *r < thr;
        }
        let (c, d) = tls_line(pts, (0..m).filter(|&i| inl[i]))?;
        point = c;
        // Keep the side's direction sense (a → b).
        ldir = if d.dot(&dir) < 0.0 { -d } else { d };
    }
    let n_in = inl.iter().filter(|&&f| f).count();
    if n_in < min_support {
        return None;
    }
    for (k, &pi) in scratch.idx.iter().enumerate() {
        profiles[pi].inlier = inl[k];
    }
    Some(SideFit {
        point,
        dir: ldir,
        length,
        end_skip,
        profiles,
        profile_count: count,
    })
}

/// Intersection of two lines given as (point, direction).
pub(crate) fn intersect(p1: V2, d1: V2, p2: V2, d2: V2) -> Option<V2> {
    let den = d1.x * d2.y - d1.y * d2.x;
    if den.abs() < 1e-3 {
        return None;
    }
    let w = p2 - p1;
    let t = (w.x * d2.y - w.y * d2.x) / den;
    Some(p1 + d1 * t)
}

/// Support and levels of the profiles of `side` within the 30 % next to one of its ends.
fn near_end(side: &SideFit, at_start: bool) -> Option<(f32, f32)> {
    let reach = side.end_skip + 0.3 * (side.length - 2.0 * side.end_skip);
    let mut near = 0;
    // The inliers' levels (at most MAX_PROFILES, on the stack).
    let (mut d, mut b) = ([0f32; MAX_PROFILES], [0f32; MAX_PROFILES]);
    let mut n = 0;
    for p in side.profiles().iter().filter(|p| {
        if at_start {
            p.t <= reach
        } else {
            p.t >= side.length - reach
        }
    }) {
        near += 1;
        if p.inlier {
            (d[n], b[n]) = (p.dark, p.bright);
            n += 1;
        }
    }
    // An occluder near the corner removes or displaces these edge points.
    if near == 0 || n < 3 || (n as f64) < 0.7 * f64::from(near) {
        return None;
    }
    let (d, b) = (&mut d[..n], &mut b[..n]);
    // Unstable: the stable sort takes a heap buffer for more than 20 elements.
    d.sort_unstable_by(f32::total_cmp);
    b.sort_unstable_by(f32::total_cmp);
    Some((d[n / 2], b[n / 2]))
}

/// Standard normal CDF (Abramowitz–Stegun 7.1.26, |error| < 1.5e-7).
fn phi(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-z * z).exp();
    if x >= 0.0 {
        0.5 * (1.0 + erf)
    } else {
        0.5 * (1.0 - erf)
    }
}

/// Checks that the image around corner `c` (distorted px) is a clean, blurred corner of the
/// pattern: every probe within `3σ + 7` px must match the model `dark + contrast·(1 −
/// Φ(dₐ/σ)·Φ(d_b/σ))` (dₐ, d_b: signed distances to the two sides) to within 30 % of the
/// contrast. The product form is exact for a right angle and within ~8 % of the contrast at
/// the vertex for 60–120°; an occluder over or touching the corner, even one hiding only
/// the tip inside the blur band, breaks it.
pub(crate) fn verify_corner(
    view: &GrayView<'_>,
    c: V2,
    prev_corner: V2,
    next_corner: V2,
    side_in: &SideFit,
    side_out: &SideFit,
    params: &EdgeParams,
) -> bool {
    let (Some((d1, b1)), Some((d2, b2))) = (near_end(side_in, false), near_end(side_out, true))
    else {
        return false;
    };
    let (dark, bright) = (0.5 * f64::from(d1 + d2), 0.5 * f64::from(b1 + b2));
    let contrast = bright - dark;
    let (ua, ub) = ((prev_corner - c).normalize(), (next_corner - c).normalize());
    let cross = |u: V2, v: V2| u.x * v.y - u.y * v.x;
    let cr = cross(ua, ub);
    // A near-degenerate (flat or needle) corner cannot be checked: invalid.
    if !cr.is_finite() || cr.abs() < 0.2 {
        return false;
    }
    let sa = cr.signum();
    // The probes average 3 × 3 pixels, which widens the blur by a box of variance 2/3.
    let sig = (params.sigma * params.sigma + 2.0 / 3.0).sqrt().max(0.5);
    let tol = 0.3 * contrast;
    let rho = 3.0 * params.sigma + 7.0;
    let n = rho.ceil() as i64;
    // Probes on whole pixels (cheap 3 × 3 means), the model evaluated at their exact offset.
    let (cx, cy) = (c.x.round(), c.y.round());
    let (mut tested, mut bad) = (0u32, 0u32);
    for iy in -n..=n {
        for ix in -n..=n {
            let (px, py) = (cx + ix as f64, cy + iy as f64);
            let off = V2::new(px - c.x, py - c.y);
            if off.norm() > rho {
                continue;
            }
            let (da, db) = (sa * cross(ua, off), -sa * cross(ub, off));
            // Φ saturates beyond 4σ; skip the exp there.
            let cdf = |d: f64| match d / sig {
                z if z > 4.0 => 1.0,
                z if z < -4.0 => 0.0,
                z => phi(z),
            };
            let pred = bright - contrast * cdf(da) * cdf(db);
            tested += 1;
            match view.mean3_px(px, py) {
                Some(v) if (f64::from(v) - pred).abs() <= tol => {}
                _ => bad += 1,
            }
        }
    }
    tested >= 20 && bad <= (tested / 100).max(3)
}
