//! The marker detector (`kind = "aruco"`) on rendered images with known answers: the paper's
//! camera (1626 × 1238, its lens distortion), optics blur σ 1.5 px, sensor noise σ 2 grey
//! levels, the marker tilted 5–60°. Run with `--nocapture` to see the measured numbers (they
//! are quoted in docs/DETECTOR.md).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

mod common;

use camera_adapter::detector::aruco::{Dictionary, MarkerConfig, MarkerDetector};
use camera_adapter::detector::{DetectorConfig, Features, Status};
use camera_adapter::render::RenderOptions;
use camera_adapter::render::marker::{Marker, MarkerScene, RenderedMarkers};
use common::renderer;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use servo::camera::{Distortion, Intrinsics};

fn dict(name: &str) -> Dictionary {
    Dictionary::from_name(name).unwrap()
}

fn detector(d: Dictionary, ids: &[u32]) -> MarkerDetector {
    let c = MarkerConfig::new(d, ids, DetectorConfig::default()).unwrap();
    MarkerDetector::new(Intrinsics::PAPER, Distortion::PAPER, c).unwrap()
}

fn opts(seed: u64) -> RenderOptions {
    RenderOptions::camera(1.5, 2.0, seed)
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
        let (mean, _) = common::mean_max(name, &errs);
        all.extend(errs);
        assert!(mean <= 0.2, "{name}: mean {mean}");
    }
    common::mean_max("all", &all);
}

/// The per-corner errors of configured marker `k` against rendered marker `m`.
/// A square marker of `side` m centred at `xy` (m) on `plane`.
fn on_plane(plane: &Isometry3<f64>, xy: [f64; 2], d: Dictionary, id: u32, side: f64) -> Marker {
    Marker::square(
        &(plane * Isometry3::translation(xy[0], xy[1], 0.0)),
        d,
        id,
        side,
    )
}

/// 0.1 m markers `(x, id)` along `plane`'s x axis, rendered.
fn render_row(
    plane: &Isometry3<f64>,
    d: Dictionary,
    row: &[(f64, u32)],
    seed: u64,
) -> RenderedMarkers {
    let markers = row
        .iter()
        .map(|&(x, id)| on_plane(plane, [x, 0.0], d, id, 0.1));
    render(markers.collect(), seed)
}

fn marker_errors(f: &Features, k: usize, img: &RenderedMarkers, m: usize) -> [f64; 4] {
    std::array::from_fn(|i| (f.corners_px[4 * k + i] - img.corners_px[m][i]).norm())
}

#[test]
fn several_markers_give_their_corners_in_the_order_of_marker_ids() {
    let d = dict("apriltag_36h11");
    // Four 0.08 m markers in a 2 × 2 grid on one tilted plane, spun by 180°.
    let plane = pose([0.01, -0.01, 0.6], 30.0, 20.0, 180.0);
    let at = |x, y, id| on_plane(&plane, [x, y], d, id, 0.08);
    let scene = vec![
        at(-0.06, -0.06, 10),
        at(0.06, -0.06, 11),
        at(0.06, 0.06, 12),
        at(-0.06, 0.06, 13),
    ];
    let img = render(scene, 5);
    // Configured order: 12, 10, 13, 11 (rendered indices 2, 0, 3, 1).
    let mut det = detector(d, &[12, 10, 13, 11]);
    let f = detect(&mut det, &img);
    assert_eq!(
        (f.status, f.point_count, f.valid_count()),
        (Status::Ok, 16, 16)
    );
    assert_eq!(
        f.markers.unwrap().found_ids().collect::<Vec<_>>(),
        [12, 10, 13, 11]
    );
    for (k, m) in [2, 0, 3, 1].into_iter().enumerate() {
        let e = marker_errors(&f, k, &img, m);
        eprintln!("marker {k} (rendered {m}): errors px {e:.3?}");
        assert!(e.iter().all(|&e| e < 0.2), "marker {k}: {e:?}");
    }
}

#[test]
fn a_marker_out_of_view_is_partial_and_none_in_view_is_lost() {
    let d = dict("aruco_4x4_50");
    let plane = pose([0.0, 0.0, 0.6], 10.0, 0.0, 0.0);
    // Marker 2 at x = +0.4 m is beyond the image's right edge (half-width ~0.26 m at 0.6 m).
    let img = render_row(&plane, d, &[(-0.1, 1), (0.4, 2)], 6);
    assert!(img.in_image[0].iter().all(|&v| v) && img.in_image[1].iter().all(|&v| !v));
    let mut det = detector(d, &[1, 2]);
    let f = detect(&mut det, &img);
    assert_eq!((f.status, f.valid_count()), (Status::Partial, 4));
    assert_eq!(f.markers.unwrap().found_ids().collect::<Vec<_>>(), [1]);
    assert!(marker_errors(&f, 0, &img, 0).iter().all(|&e| e < 0.2));
    assert!(
        (4..8).all(|i| !f.valid[i] && f.corners_px[i].x.is_nan() && f.normalized[i].x.is_nan())
    );
    // Only marker 2 configured: nothing.
    let mut only2 = detector(d, &[2]);
    let f = detect(&mut only2, &img);
    assert_eq!((f.status, f.valid_count()), (Status::Lost, 0));
    // The plain rectangle is no marker.
    let rect = camera_adapter::render::Target::rectangle(&plane, 0.3, 0.2, Some(0.03));
    let r = renderer().render(&rect, &opts(7)).unwrap();
    let f = det.detect(&r.image.as_mat().unwrap()).unwrap();
    assert_eq!(f.status, Status::Lost);
}

#[test]
fn an_id_seen_twice_is_ambiguous_and_not_reported() {
    let d = dict("apriltag_36h11");
    let plane = pose([0.0, 0.0, 0.6], 15.0, 45.0, 0.0);
    let img = render_row(&plane, d, &[(-0.08, 4), (0.08, 4)], 8);
    let f = detect(&mut detector(d, &[4]), &img);
    assert_eq!(f.status, Status::Lost, "{f:?}");
}

/// Across dictionaries, ids, poses and clutter: a marker is reported only where that marker
/// is, and an id not in the image is never reported.
#[test]
fn no_wrong_marker_id_is_ever_reported() {
    let names = ["apriltag_36h11", "aruco_4x4_50", "aruco_6x6_250"];
    let mut checked = 0;
    for (s, shown_name) in names.iter().enumerate() {
        let shown = dict(shown_name);
        for k in 0..6u32 {
            let i = f64::from(k);
            let plane = pose(
                [0.02 * i.sin(), 0.0, 0.55 + 0.05 * i],
                10.0 * i,
                50.0 * i,
                61.0 * i,
            );
            let ids = [k, (k + 1) % 30, (k + 7) % 30];
            let scene: Vec<Marker> = ids
                .iter()
                .enumerate()
                .map(|(j, &id)| {
                    let x = -0.12 + 0.12 * j as f64;
                    on_plane(&plane, [x, 0.0], shown, id, 0.09)
                })
                .collect();
            let img = renderer()
                .render_markers(
                    &MarkerScene {
                        markers: scene,
                        board: None,
                    },
                    &RenderOptions {
                        clutter: 12,
                        ..opts(100 * s as u64 + u64::from(k))
                    },
                )
                .unwrap();
            for want_name in names {
                let want = dict(want_name);
                // Two ids in the image (if the dictionary is the one shown), two not.
                let configured = [ids[0], ids[2], (k + 3) % 30, (k + 20) % 30];
                let f = detect(&mut detector(want, &configured), &img);
                for (c, &id) in configured.iter().enumerate() {
                    let rendered = ids.iter().position(|&r| r == id).filter(|_| want == shown);
                    let found = f.markers.unwrap().found[c];
                    match rendered {
                        Some(m) => {
                            assert!(
                                found,
                                "{want_name} id {id} in {shown_name} scene {k}: missed"
                            );
                            let e = marker_errors(&f, c, &img, m);
                            assert!(e.iter().all(|&e| e < 0.5), "{want_name} id {id}: {e:?}");
                        }
                        None => assert!(
                            !found,
                            "{want_name} id {id} reported in a {shown_name} scene {k} without it"
                        ),
                    }
                    checked += 1;
                }
            }
        }
    }
    eprintln!("{checked} (scene, configured id) pairs checked");
}

/// The search runs at quarter resolution: a marker ~140 px across (8 cells of ~18 px, 4.4 px
/// at that scale) is still found, and its corners are refined at full resolution.
#[test]
fn a_marker_140_px_across_is_found() {
    let d = dict("apriltag_36h11");
    let mut det = detector(d, &[1]);
    for (k, spin) in [0.0, 90.0, 200.0].into_iter().enumerate() {
        let iso = pose([0.05, 0.03, 0.8], 15.0, 30.0 * k as f64, spin);
        let img = render(vec![Marker::square(&iso, d, 1, 0.06)], 40 + k as u64);
        let side = (img.corners_px[0][1] - img.corners_px[0][0]).norm();
        let f = detect(&mut det, &img);
        let e = marker_errors(&f, 0, &img, 0);
        eprintln!(
            "{side:.0} px marker, spin {spin}°: {:?}, errors px {e:.3?}",
            f.status
        );
        assert_eq!(f.status, Status::Ok, "{side} px");
        assert!(e.iter().all(|&e| e < 0.2), "{e:?}");
    }
}

/// Uneven light (gain 0.4–1 across the image) and clutter: still found, still accurate.
#[test]
fn markers_are_found_under_a_lighting_gradient_with_clutter() {
    let d = dict("aruco_6x6_250");
    let mut det = detector(d, &[5]);
    let mut errs = Vec::new();
    for k in 0..6u64 {
        let iso = cases()[(4 * k as usize) % cases().len()];
        let img = renderer()
            .render_markers(
                &MarkerScene {
                    markers: vec![Marker::square(&iso, d, 5, 0.15)],
                    board: None,
                },
                &RenderOptions {
                    lighting: Some(camera_adapter::render::Lighting {
                        min_gain: 0.4,
                        angle_rad: 0.7 * k as f64,
                    }),
                    clutter: 20,
                    ..opts(300 + k)
                },
            )
            .unwrap();
        let f = detect(&mut det, &img);
        assert_eq!(f.status, Status::Ok, "case {k}: {f:?}");
        errs.extend(marker_errors(&f, 0, &img, 0));
    }
    let (mean, _) = common::mean_max("lighting gradient + clutter", &errs);
    assert!(mean <= 0.2, "{mean}");
}
