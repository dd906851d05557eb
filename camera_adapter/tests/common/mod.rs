//! What the detector accuracy tests share: the paper's camera and the corner error summary.
#![allow(dead_code, clippy::unwrap_used)]

use std::sync::OnceLock;

use camera_adapter::render::Renderer;
use servo::camera::{Distortion, Intrinsics};

/// The renderer of the paper's camera (eq 13–14), built once.
pub fn renderer() -> &'static Renderer {
    static R: OnceLock<Renderer> = OnceLock::new();
    R.get_or_init(|| Renderer::new(Intrinsics::PAPER, Distortion::PAPER).unwrap())
}

/// Mean and largest of the corner errors (px), printed under `label`.
pub fn mean_max(label: &str, errors: &[f64]) -> (f64, f64) {
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    let max = errors.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "{label}: {} corners, mean {mean:.3} px, max {max:.3} px",
        errors.len()
    );
    (mean, max)
}
