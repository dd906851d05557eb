//! The marker detector (`kind = "aruco"`) on rendered images with known answers: the paper's
//! camera (1626 × 1238, its lens distortion), optics blur σ 1.5 px, sensor noise σ 2 grey
//! levels, the marker tilted 5–60°. Run with `--nocapture` to see the measured numbers (they
//! are quoted in docs/DETECTOR.md).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::sync::OnceLock;

use camera_adapter::detector::aruco::{Dictionary, MarkerConfig, MarkerDetector};
use camera_adapter::detector::{DetectorConfig, Features, Status};
use camera_adapter::render::marker::{Marker, MarkerScene, RenderedMarkers};
use camera_adapter::render::{RenderOptions, Renderer};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use servo::camera::{Distortion, Intrinsics};

fn renderer() -> &'static Renderer {
    static R: OnceLock<Renderer> = OnceLock::new();
    R.get_or_init(|| Renderer::new(Intrinsics::PAPER, Distortion::PAPER).unwrap())
}

fn dict(name: &str) -> Dictionary {
    Dictionary::from_name(name).unwrap()
}

fn detector(d: Dictionary, ids: &[u32]) -> MarkerDetector {
    let c = MarkerConfig::new(d, ids, DetectorConfig::default()).unwrap();
    MarkerDetector::new(Intrinsics::PAPER, Distortion::PAPER, c).unwrap()
}

fn opts(seed: u64) -> RenderOptions {
    RenderOptions {
        blur_sigma_px: 1.5,
        noise_sigma: 2.0,
        seed,
        ..RenderOptions::default()
    }
}

/// The marker frame in the camera frame: centre `t` (m); tilted by `tilt_deg` about an axis
/// in the marker plane at `axis_deg` from its x axis, after an in-plane rotation `spin_deg`.
fn pose(t: [f64; 3], tilt_deg: f64, axis_deg: f64, spin_deg: f64) -> Isometry3<f64> {
    let a = axis_deg.to_radians();
    let axis = nalgebra::Unit::new_normalize(Vector3::new(a.cos(), a.sin(), 0.0));
    let r = UnitQuaternion::from_axis_angle(&axis, tilt_deg.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), spin_deg.to_radians());
    Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), r)
}

fn render(markers: Vec<Marker>, seed: u64) -> RenderedMarkers {
    renderer()
        .render_markers(
            &MarkerScene {
                markers,
                board: None,
            },
            &opts(seed),
        )
        .unwrap()
}

fn detect(d: &mut MarkerDetector, img: &RenderedMarkers) -> Features {
    d.detect(&img.image.as_mat().unwrap()).unwrap()
}

/// Tilts 5–60° about varied axes, spins all round (180° included), 0.45–0.9 m.
fn cases() -> Vec<Isometry3<f64>> {
    let mut v = Vec::new();
    let tilts = [5.0, 15.0, 25.0, 35.0, 45.0, 52.0, 60.0];
    for (k, &tilt) in tilts.iter().enumerate() {
        for j in 0..3 {
            let i = (3 * k + j) as f64;
            let axis = 37.0 * i;
            let spin = [0.0, 90.0, 180.0, 270.0, 33.0, -145.0, 200.0][(k + j) % 7];
            let z = 0.45 + 0.05 * ((k + 2 * j) % 9) as f64;
            let t = [0.04 * (i * 0.7).sin(), 0.03 * (i * 1.3).cos(), z];
            v.push(pose(t, tilt, axis, spin));
        }
    }
    v
}

#[test]
fn corners_are_within_0_2_px_on_average_at_5_to_60_degrees_tilt_in_every_dictionary() {
    let mut all = Vec::new();
    for (name, id, side) in [
        ("apriltag_36h11", 0, 0.15),
        ("aruco_4x4_50", 7, 0.12),
        ("aruco_6x6_250", 123, 0.15),
    ] {
        let d = dict(name);
        let mut det = detector(d, &[id]);
        let mut errs = Vec::new();
        for (k, iso) in cases().iter().enumerate() {
            let img = render(vec![Marker::square(iso, d, id, side)], 1000 + k as u64);
            let f = detect(&mut det, &img);
            assert_eq!(f.status, Status::Ok, "{name} case {k}: {f:?}");
            assert_eq!(f.markers.unwrap().found_ids().collect::<Vec<_>>(), [id]);
            let e: Vec<f64> = (0..4)
                .map(|i| (f.corners_px[i] - img.corners_px[0][i]).norm())
                .collect();
            eprintln!("{name} case {k}: errors px {e:.3?}");
            errs.extend(e);
        }
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        let max = errs.iter().copied().fold(0.0, f64::max);
        eprintln!(
            "{name}: {} corners, mean {mean:.3} px, max {max:.3} px",
            errs.len()
        );
        all.extend(errs);
        assert!(mean <= 0.2, "{name}: mean {mean}");
    }
    let mean = all.iter().sum::<f64>() / all.len() as f64;
    eprintln!("all: {} corners, mean {mean:.3} px", all.len());
}
