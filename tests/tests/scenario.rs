//! The shipped scenario (config/*.toml) is consistent and feasible: the desired camera pose
//! sees Table I at 0.6 m, the start is ≥ 25° away with every point in view, and the
//! in-process loop (`controller::sim`, the daemon's state machine) converges from it with the
//! paper's settings.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use controller::sim::{self, DepthSource, SimConfig};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use servo::ServoConfig;
use servo::camera::{Distortion, Intrinsics, project};
use servo::depth::DepthConfig;
use servo::handeye::HandEye;
use servo::sim::Scene;
use vservo_tests::base_config;

fn f64s(v: &toml::Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("array"))
        .iter()
        .map(|x| {
            x.as_float()
                .or_else(|| x.as_integer().map(|i| i as f64))
                .unwrap_or_else(|| panic!("number"))
        })
        .collect()
}

fn matrix(v: &toml::Value) -> [[f64; 3]; 3] {
    let rows: Vec<Vec<f64>> = v
        .as_array()
        .unwrap_or_else(|| panic!("rows"))
        .iter()
        .map(f64s)
        .collect();
    [0, 1, 2].map(|r| [rows[r][0], rows[r][1], rows[r][2]])
}

/// The desired camera pose of the scenario: at (0.5, 0, 0.7) m, looking straight down.
fn desired_camera() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.5, 0.0, 0.7),
        UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
    )
}

#[test]
fn scenario_is_consistent_and_converges_in_process() {
    let robot = base_config("robot.toml");
    let camera = base_config("camera.toml");
    let controller = base_config("controller.toml");
    let sim_t = &robot["sim"];
    let t = f64s(&sim_t["initial_translation_mm"]);
    let rpy: Vec<f64> = f64s(&sim_t["initial_rpy_deg"])
        .iter()
        .map(|d| d.to_radians())
        .collect();
    let f0 = Isometry3::from_parts(
        Translation3::new(t[0] * 1e-3, t[1] * 1e-3, t[2] * 1e-3),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    );
    let sp = &camera["sim_points"];
    let ht = f64s(&sp["hand_eye"]["translation_mm"]);
    let he = HandEye::from_matrix(
        matrix(&sp["hand_eye"]["rotation"]),
        [ht[0] * 1e-3, ht[1] * 1e-3, ht[2] * 1e-3],
        0.1,
    )
    .expect("true hand-eye");
    let targets: Vec<Point3<f64>> = sp["target_points_m"]
        .as_array()
        .expect("targets")
        .iter()
        .map(|p| {
            let v = f64s(p);
            Point3::new(v[0], v[1], v[2])
        })
        .collect();
    let desired: Vec<Vec<f64>> = controller["desired_features"]
        .as_array()
        .expect("desired")
        .iter()
        .map(f64s)
        .collect();

    // The desired view is Table I, every point at 0.6 m.
    let cstar = desired_camera();
    for (p, d) in targets.iter().zip(&desired) {
        let c = cstar.inverse_transform_point(p);
        let xy = project(&c).expect("in front");
        assert!(
            (xy.x - d[0]).abs() < 1e-4 && (xy.y - d[1]).abs() < 1e-4,
            "{xy:?} vs {d:?}"
        );
        assert!((c.z - 0.6).abs() < 1e-9);
    }

    // The start: ≥ 25° from the desired pose, every point inside the (distorted) image.
    let c0 = f0 * he.m_ex;
    let delta = cstar.inverse() * c0;
    let angle = delta.rotation.angle().to_degrees();
    assert!(
        angle >= 25.0,
        "start only {angle:.1}° from the desired pose"
    );
    let axis = delta.rotation.axis().expect("rotated").into_inner();
    assert!(
        axis.iter().filter(|a| a.abs() > 0.1).count() >= 2,
        "a mix of axes: {axis:?}"
    );
    for p in &targets {
        let xy = project(&c0.inverse_transform_point(p)).expect("in front");
        let px = Intrinsics::PAPER.to_pixel(Distortion::PAPER.distort(xy));
        assert!(
            Intrinsics::PAPER.contains(px, 2.0),
            "{p:?} out of view at start: {px:?}"
        );
    }

    // The paper's settings converge from there, with the 5° limit binding.
    let cfg = SimConfig {
        servo: ServoConfig::default(),
        depth: DepthSource::Estimated(DepthConfig::default()),
        noise_px: 0.1,
        max_steps: 300,
        seed: 1,
        execution: None,
    };
    let run = sim::run(&Scene::paper(), delta, &cfg);
    assert!(run.converged(), "{:?}", run.outcome);
    assert!(run.features_in_view_every_step);
    assert!(
        run.records.iter().any(|r| r.limited),
        "the monitor never bound"
    );
}
