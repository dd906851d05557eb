//! Renders what the paper's camera (1626 × 1238, its lens distortion) sees of one marker 0.6 m
//! away, tilted 20°, with optics blur σ 1.5 px and sensor noise, and prints its true corners
//! (TL, TR, BR, BL as printed, distorted pixels).
//!
//! `cargo run -p camera_adapter --example render_marker -- OUT.png [DICTIONARY] [ID] [SIDE_M]
//! [NOISE_GREY]` (defaults `apriltag_36h11 0 0.15 2`). `config/images/apriltag_36h11-0.png`,
//! the image `config/camera-aruco.toml` replays, was made with the defaults but noise 0 (a
//! small file).

use anyhow::{Context, Result, bail};
use camera_adapter::detector::aruco::Dictionary;
use camera_adapter::render::marker::{Marker, MarkerScene};
use camera_adapter::render::{RenderOptions, Renderer};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use servo::camera::{Distortion, Intrinsics};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(out) = args.first() else {
        bail!("usage: render_marker OUT.png [DICTIONARY] [ID] [SIDE_M] [NOISE_GREY]");
    };
    let name = args.get(1).map_or("apriltag_36h11", String::as_str);
    let dictionary = Dictionary::from_name(name).with_context(|| {
        format!(
            "unknown dictionary {name:?} (one of {})",
            Dictionary::names().collect::<Vec<_>>().join(", ")
        )
    })?;
    let id: u32 = args.get(2).map_or(Ok(0), |s| s.parse()).context("ID")?;
    let side: f64 = args
        .get(3)
        .map_or(Ok(0.15), |s| s.parse())
        .context("SIDE_M")?;
    let noise: f64 = args
        .get(4)
        .map_or(Ok(2.0), |s| s.parse())
        .context("NOISE_GREY")?;
    let pose = Isometry3::from_parts(
        Translation3::new(0.02, -0.01, 0.6),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 20f64.to_radians()),
    );
    let renderer = Renderer::new(Intrinsics::PAPER, Distortion::PAPER)?;
    let img = renderer.render_markers(
        &MarkerScene {
            markers: vec![Marker::square(&pose, dictionary, id, side)],
            board: None,
        },
        &RenderOptions::camera(1.5, noise, 1),
    )?;
    img.image.save(out)?;
    let c = img.corners_px[0].map(|p| [p.x, p.y]);
    println!("{out}: {name} id {id}, true corners (px) {c:?}");
    Ok(())
}
