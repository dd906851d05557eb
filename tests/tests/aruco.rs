//! Fiducial markers (`[detector] kind = "aruco"`) through the real binaries: `vs-camera detect`
//! with the shipped `config/camera-aruco.toml`, and the loop closed through rendered marker
//! images (`config/camera-sim-aruco.toml`) from a start rolled 180° about the optical axis —
//! the start a rectangle cannot tell from none.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::Duration;

use camera_adapter::detector::aruco::Dictionary;
use camera_adapter::detector::{DetectLine, LineStatus};
use camera_adapter::render::marker::{Marker, MarkerScene};
use camera_adapter::render::{RenderOptions, Renderer, Target};
use controller::summary::Summary;
use ipc_types::ipc::{self, Receiver};
use ipc_types::{FeatureFrame, RobotState, services};
use nalgebra::{Isometry3, Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};
use servo::camera::{Distortion, Intrinsics};
use servo::sim::TABLE_I;
use vservo_tests::{
    DESIRED_EE_M, DESIRED_EE_RPY_DEG, System, base_config, json_lines, read, robot_config,
    run_tool, set,
};

#[test]
fn detect_with_the_shipped_aruco_config_prints_the_corners_in_printed_order_and_the_ids() {
    let sys = System::new("arucodetect");
    let r = Renderer::new(Intrinsics::PAPER, Distortion::PAPER).expect("renderer");
    // Upside down (180° in-plane) and tilted: the printed top-left is at the image's bottom right.
    let pose = Isometry3::from_parts(
        Translation3::new(0.01, 0.02, 0.6),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.4)
            * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
    );
    let opts = RenderOptions {
        blur_sigma_px: 1.5,
        noise_sigma: 2.0,
        seed: 3,
        ..Default::default()
    };
    let scene = MarkerScene {
        markers: vec![Marker::square(&pose, Dictionary::APRILTAG_36H11, 0, 0.15)],
        board: None,
    };
    let marker = r.render_markers(&scene, &opts).expect("render");
    let marker_png = sys.dir.join("marker.png");
    marker
        .image
        .save(marker_png.to_str().unwrap())
        .expect("png");
    let rect = r
        .render(&Target::rectangle(&pose, 0.3, 0.2, Some(0.03)), &opts)
        .expect("render");
    let rect_png = sys.dir.join("rectangle.png");
    rect.image.save(rect_png.to_str().unwrap()).expect("png");

    let config = vservo_tests::workspace_root().join("config/camera-aruco.toml");
    let out = run_tool(
        "vs-camera",
        &[
            "detect",
            "--config",
            config.to_str().unwrap(),
            marker_png.to_str().unwrap(),
            rect_png.to_str().unwrap(),
        ],
    );
    assert!(out.status.success(), "{out:?}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<DetectLine> = json_lines(&stdout);
    assert_eq!(lines.len(), 2, "{stdout}");
    let m = &lines[0];
    assert_eq!(
        (m.status, m.ids.as_deref()),
        (LineStatus::Ok, Some(&[0][..])),
        "{m:?}"
    );
    assert!(
        marker.corners_px[0][0].y > marker.corners_px[0][2].y,
        "upside down"
    );
    for (k, t) in marker.corners_px[0].iter().enumerate() {
        let [u, v] = m.corners_px[k].expect("corner found");
        let err = ((u - t.x).powi(2) + (v - t.y).powi(2)).sqrt();
        assert!(err < 0.2, "corner {k}: ({u}, {v}) vs {t:?}");
    }
    let l = &lines[1];
    assert_eq!(
        (l.status, l.ids.as_deref()),
        (LineStatus::Lost, Some(&[][..])),
        "{l:?}"
    );
    assert_eq!(l.corners_px, [None; 4]);
}

fn rotation_of(t: &toml::Table) -> Matrix3<f64> {
    let rows: Vec<Vec<f64>> = t["rotation"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_float().unwrap())
                .collect()
        })
        .collect();
    Matrix3::from_fn(|i, j| rows[i][j])
}

/// The TRUE hand-eye transform of a sim camera config (`[sim_points.hand_eye]`).
fn true_hand_eye(camera: &toml::Table) -> Isometry3<f64> {
    let he = camera["sim_points"]["hand_eye"].as_table().unwrap();
    let t: Vec<f64> = he["translation_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_float().unwrap() * 1e-3)
        .collect();
    let r = Rotation3::from_matrix(&rotation_of(he));
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

fn desired_ee() -> Isometry3<f64> {
    let [r, p, y] = DESIRED_EE_RPY_DEG.map(f64::to_radians);
    Isometry3::from_parts(
        Translation3::from(Vector3::from(DESIRED_EE_M)),
        UnitQuaternion::from_euler_angles(r, p, y),
    )
}

fn state_pose(s: &RobotState) -> Isometry3<f64> {
    let [x, y, z, w] = s.rotation_xyzw;
    Isometry3::from_parts(
        Translation3::from(Vector3::from(s.translation_m)),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

/// The robot.toml `[sim]` start keys for an end-effector pose.
fn set_start(robot: &mut toml::Table, start: &Isometry3<f64>) {
    let (r, p, y) = start.rotation.euler_angles();
    let t = start.translation.vector * 1e3;
    let array = |v: [f64; 3]| toml::Value::Array(v.iter().map(|&x| x.into()).collect());
    set(
        robot,
        "sim",
        "initial_translation_mm",
        array([t.x, t.y, t.z]),
    );
    set(
        robot,
        "sim",
        "initial_rpy_deg",
        array([r, p, y].map(f64::to_degrees)),
    );
}

#[test]
fn the_marker_loop_converges_through_the_real_detector_to_the_desired_pose() {
    let mut sys = System::new("arucoloop");
    let mut camera = base_config("camera-sim-aruco.toml");
    set(&mut camera, "trigger", "mode", "settled");
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "step");
    let robot = sys.config("robot.toml", robot_config(50.0));
    let camera = sys.config("camera.toml", camera);
    let ctl = sys.config("controller.toml", ctl);
    let node = ipc::open_node("vs-test-aruco", &sys.ipc()).expect("node");
    let frames = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("features");
    sys.spawn("robot", "vs-robot", &robot, &[]);
    sys.spawn("camera", "vs-camera", &camera, &[]);
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE).expect("states");
    let mut obs = sys.observer();
    let summary_path = sys.spawn_controller_with_summary(&ctl);
    let got = sys.drain_until_exit_ok(&frames, "controller", Duration::from_mins(2));
    let s: Summary = read(&summary_path);
    eprintln!(
        "marker loop: converged {} after {} steps, {} frames, final error {}",
        s.converged,
        s.steps,
        got.len(),
        s.final_error
    );
    assert!(s.converged && s.final_error < 0.02, "{s:?}");
    assert!(
        s.rows.iter().all(|r| r.features_in_view == 4),
        "{:?}",
        s.rows
    );
    // Rendered and detected, not projected: capture → detection covers a 1626 × 1238 render.
    assert!(got.iter().all(|f| f.detect_ns - f.capture_ns > 2_000_000));
    let err = obs.held_distance_from_desired(Duration::from_secs(2));
    assert!(
        err.is_some_and(|e| e < 0.03),
        "end effector {err:?} m from the desired position"
    );
    let last = states.latest().expect("reading").expect("a robot state");
    let angle = (desired_ee().inverse() * state_pose(&last))
        .rotation
        .angle()
        .to_degrees();
    eprintln!("end pose {angle:.2}° from the desired orientation, {err:?} m from its position");
    assert!(
        angle < 3.0,
        "end pose {angle}° from the desired orientation"
    );
}

/// The first `Ok` frame the camera publishes with the robot held at `start`.
fn first_frame(name: &str, camera: toml::Table, start: &Isometry3<f64>) -> FeatureFrame {
    let mut sys = System::new(name);
    let mut robot = robot_config(50.0);
    set_start(&mut robot, start);
    let robot = sys.config("robot.toml", robot);
    let camera = sys.config("camera.toml", camera);
    let node = ipc::open_node("vs-test-aruco", &sys.ipc()).expect("node");
    let frames = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("features");
    sys.spawn("robot", "vs-robot", &robot, &[]);
    sys.spawn("camera", "vs-camera", &camera, &[]);
    let t0 = std::time::Instant::now();
    while t0.elapsed() < Duration::from_secs(30) {
        if let Some(f) = frames.latest().expect("reading")
            && f.status() == Some(ipc_types::FrameStatus::Ok)
        {
            return f;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    panic!("{name}: no Ok frame in 30 s\n{}", sys.logs());
}

/// A start rolled 180° about the optical axis (and 0.1 m back) from the desired pose: the
/// rectangle's corners, ordered by the desired features, look as if nothing were rotated; the
/// marker's corners are the physical ones, each diagonally across from its desired position.
/// (Converging from there is the control law's problem: docs/STUDY.md "rotz 180°".)
#[test]
fn at_a_start_rolled_180_degrees_the_marker_gives_the_true_corners_the_rectangle_cannot() {
    let marker_camera = base_config("camera-sim-aruco.toml");
    let m_ex = true_hand_eye(&marker_camera);
    let roll = Isometry3::from_parts(
        Translation3::new(0.0, 0.0, -0.1),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
    );
    let start = desired_ee() * m_ex * roll * m_ex.inverse();
    let marker = first_frame("aruco180m", marker_camera, &start);
    let rectangle = first_frame("aruco180r", base_config("camera-sim-image.toml"), &start);
    assert_eq!((marker.point_count, rectangle.point_count), (4, 4));
    for (k, d) in TABLE_I.iter().enumerate() {
        let (m, r) = (marker.normalized[k], rectangle.normalized[k]);
        eprintln!("point {k}: desired {d:?}, marker {m:.4?}, rectangle {r:.4?}");
        // 0.1 m further away: the view shrinks by ~0.6 / 0.7 about the centre.
        for axis in 0..2 {
            assert!(
                (m[axis] + 0.857 * d[axis]).abs() < 0.05,
                "marker point {k}: {m:?} vs {d:?}"
            );
            assert!(
                (r[axis] - 0.857 * d[axis]).abs() < 0.05,
                "rectangle point {k}: {r:?}"
            );
        }
    }
}

/// The shipped law (controller.toml's `two-half-d`) from a start rolled 180° about the optical
/// axis, closed through rendered marker images: a 0.2 × 0.14 m marker quadrilateral 0.6 m in
/// front of the desired camera (Table I fills the image and cannot turn in place), so the
/// features must travel half a turn — the marker keeps every corner's identity all the way.
#[test]
fn the_marker_loop_converges_from_a_start_rolled_180_degrees_about_the_optical_axis() {
    let mut sys = System::new("aruco180");
    let mut camera = base_config("camera-sim-aruco.toml");
    let m_ex = true_hand_eye(&camera);
    let desired_camera = desired_ee() * m_ex;
    let corners = [(-0.1, -0.07), (0.1, -0.07), (0.1, 0.07), (-0.1, 0.07)];
    let targets: Vec<toml::Value> = corners
        .iter()
        .map(|&(x, y)| {
            let p = desired_camera * nalgebra::Point3::new(x, y, 0.6);
            toml::Value::Array(vec![p.x.into(), p.y.into(), p.z.into()])
        })
        .collect();
    set(
        &mut camera,
        "sim_points",
        "target_points_m",
        toml::Value::Array(targets),
    );
    set(&mut camera, "trigger", "mode", "settled");
    let desired: Vec<toml::Value> = corners
        .iter()
        .map(|&(x, y)| toml::Value::Array(vec![(x / 0.6).into(), (y / 0.6).into()]))
        .collect();
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "step");
    set(
        &mut ctl,
        "",
        "desired_features",
        toml::Value::Array(desired),
    );
    let half_turn = Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
    );
    let start = desired_camera * half_turn * m_ex.inverse();
    let mut robot = robot_config(50.0);
    set_start(&mut robot, &start);

    let robot = sys.config("robot.toml", robot);
    let camera = sys.config("camera.toml", camera);
    let ctl = sys.config("controller.toml", ctl);
    let node = ipc::open_node("vs-test-aruco", &sys.ipc()).expect("node");
    let frames = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("features");
    sys.spawn("robot", "vs-robot", &robot, &[]);
    sys.spawn("camera", "vs-camera", &camera, &[]);
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE).expect("states");
    let summary_path = sys.spawn_controller_with_summary(&ctl);
    let got = sys.drain_until_exit_ok(&frames, "controller", Duration::from_mins(4));
    let s: Summary = read(&summary_path);
    eprintln!(
        "180° start: converged {} after {} steps, {} frames, final error {}",
        s.converged,
        s.steps,
        got.len(),
        s.final_error
    );
    assert!(s.converged, "{s:?}");
    assert!(
        s.rows.iter().all(|r| r.features_in_view == 4),
        "{:?}",
        s.rows
    );
    std::thread::sleep(Duration::from_millis(300));
    let last = states.latest().expect("reading").expect("a robot state");
    let end = desired_ee().inverse() * state_pose(&last);
    let angle = end.rotation.angle().to_degrees();
    let dist = end.translation.vector.norm();
    eprintln!("end pose {angle:.2}° and {dist:.4} m from the desired pose");
    assert!(
        angle < 3.0 && dist < 0.03,
        "end pose {angle}°, {dist} m from the desired"
    );
}
