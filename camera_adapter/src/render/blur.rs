//! Separable Gaussian blur of a float image with replicated borders, into reused buffers: the
//! optics blur of the simulated camera. OpenCV's `GaussianBlur` allocates its kernel and its
//! filter's row buffers on every call (about half of a rendered frame's C-heap allocations);
//! this one allocates only when the image size or σ changes, so a steady render allocates
//! nothing. Same kernel as OpenCV's for a float image: `cvRound(8σ + 1) | 1` taps of
//! `exp(−x² / 2σ²)`, normalised.

/// The reused kernel and intermediate rows.
#[derive(Debug, Default)]
pub struct Blur {
    sigma: f64,
    kernel: Vec<f32>,
    rows: Vec<f32>,
}

impl Blur {
    /// `dst` = `src` (`w × h`, row-major) blurred with σ = `sigma` px (> 0) in x and y.
    pub fn apply(&mut self, src: &[f32], w: usize, h: usize, sigma: f64, dst: &mut Vec<f32>) {
        debug_assert!(sigma > 0.0 && src.len() == w * h);
        if self.sigma != sigma || self.kernel.is_empty() {
            self.sigma = sigma;
            gaussian_kernel(sigma, &mut self.kernel);
        }
        let k = &self.kernel;
        let r = k.len() / 2;
        self.rows.resize(w * h, 0.0);
        dst.resize(w * h, 0.0);
        // Horizontal: every row into `rows`.
        for (s, o) in src.chunks_exact(w).zip(self.rows.chunks_exact_mut(w)) {
            horizontal(s, k, r, o);
        }
        // Vertical: each output row a weighted sum of whole rows (vectorises across x).
        for (y, o) in dst.chunks_exact_mut(w).enumerate() {
            o.fill(0.0);
            for (j, &kj) in k.iter().enumerate() {
                let sy = (y + j).saturating_sub(r).min(h - 1);
                let s = &self.rows[sy * w..(sy + 1) * w];
                for (o, &v) in o.iter_mut().zip(s) {
                    *o += kj * v;
                }
            }
        }
    }
}

/// One row: `out[x] = Σ_j k[j] · row[clamp(x + j − r)]`.
fn horizontal(row: &[f32], k: &[f32], r: usize, out: &mut [f32]) {
    let w = row.len();
    let at = |x: usize, j: usize| row[(x + j).saturating_sub(r).min(w - 1)];
    let (lo, hi) = (r.min(w), w.saturating_sub(r).max(r.min(w)));
    for x in (0..lo).chain(hi..w) {
        out[x] = k.iter().enumerate().map(|(j, &kj)| kj * at(x, j)).sum();
    }
    if lo == hi {
        return;
    }
    // Interior: no clamping, so the inner loop is a plain multiply-add over slices.
    let interior = &mut out[lo..hi];
    interior.fill(0.0);
    for (j, &kj) in k.iter().enumerate() {
        let s = &row[lo + j - r..hi + j - r];
        for (o, &v) in interior.iter_mut().zip(s) {
            *o += kj * v;
        }
    }
}

/// OpenCV's `getGaussianKernel(cvRound(8σ + 1) | 1, σ, CV_32F)`.
fn gaussian_kernel(sigma: f64, out: &mut Vec<f32>) {
    let n = ((sigma * 8.0 + 1.0).round() as usize) | 1;
    let c = (n / 2) as f64;
    out.clear();
    out.extend((0..n).map(|i| {
        let x = i as f64 - c;
        (-(x * x) / (2.0 * sigma * sigma)).exp() as f32
    }));
    let sum: f32 = out.iter().sum();
    for v in out.iter_mut() {
        *v /= sum;
    }
}

#[cfg(test)]
mod tests {
    use opencv::core::{self, Mat, MatTraitConstManual, Size};
    use opencv::imgproc;

    use super::*;

    /// The same image through OpenCV's GaussianBlur (BORDER_REPLICATE).
    fn opencv_blur(src: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
        let m = Mat::new_rows_cols_with_data(h as i32, w as i32, src).unwrap();
        let mut out = Mat::default();
        imgproc::gaussian_blur(
            &m,
            &mut out,
            Size::new(0, 0),
            sigma,
            sigma,
            core::BORDER_REPLICATE,
        )
        .unwrap();
        out.data_typed::<f32>().unwrap().to_vec()
    }

    #[test]
    fn matches_opencv_within_float_rounding() {
        let (w, h) = (97, 64);
        // A step edge, a bright dot and a ramp: borders, corners and the interior.
        let src: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let edge = if x > 40 { 200.0 } else { 30.0 };
                let dot = if (x, y) == (3, 2) { 255.0 } else { 0.0 };
                edge + dot + y as f32
            })
            .collect();
        let mut blur = Blur::default();
        let mut dst = Vec::new();
        for sigma in [0.7, 1.5, 3.0] {
            blur.apply(&src, w, h, sigma, &mut dst);
            let want = opencv_blur(&src, w, h, sigma);
            let worst = dst
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-3, "σ {sigma}: worst difference {worst}");
        }
    }

    #[test]
    fn a_kernel_wider_than_the_image_replicates_the_border() {
        let src = vec![5.0f32; 8 * 8];
        let mut dst = Vec::new();
        Blur::default().apply(&src, 8, 8, 4.0, &mut dst);
        assert!(dst.iter().all(|v| (v - 5.0).abs() < 1e-4), "{dst:?}");
    }
}
