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
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use servo::camera::{Distortion, Intrinsics};
use vservo_tests::{System, base_config, json_lines, read, robot_config, run_tool, scene, set};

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
    let opts = RenderOptions::camera(1.5, 2.0, 3);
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

/// vs-robot and vs-camera in `sys` with these configs; the feature frames (from before the
/// camera starts) and the node they are read through.
fn start_robot_and_camera(
    sys: &mut System,
    robot: toml::Table,
    camera: toml::Table,
) -> (ipc::Node, Receiver<FeatureFrame>) {
    let robot = sys.config("robot.toml", robot);
    let camera = sys.config("camera.toml", camera);
    let node = ipc::open_node("vs-test-aruco", &sys.ipc()).expect("node");
    let frames = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("features");
    sys.spawn("robot", "vs-robot", &robot, &[]);
    sys.spawn("camera", "vs-camera", &camera, &[]);
    (node, frames)
}

/// A closed loop's outcome; the receivers go before the node they were opened through.
struct Run {
    summary: Summary,
    frames: Vec<FeatureFrame>,
    states: Receiver<RobotState>,
    observer: vservo_tests::Observer,
    _node: ipc::Node,
}

/// Robot, camera and controller in `sys` with these configs, the controller writing its
/// summary, until the controller exits (within `timeout`).
fn run_loop(
    sys: &mut System,
    robot: toml::Table,
    camera: toml::Table,
    ctl: toml::Table,
    timeout: Duration,
) -> Run {
    let ctl = sys.config("controller.toml", ctl);
    let (node, frames) = start_robot_and_camera(sys, robot, camera);
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE).expect("states");
    let observer = sys.observer();
    let summary_path = sys.spawn_controller_with_summary(&ctl);
    let frames = sys.drain_until_exit_ok(&frames, "controller", timeout);
    Run {
        summary: read(&summary_path),
        frames,
        states,
        observer,
        _node: node,
    }
}

/// The marker camera and the controller in step mode: a frame after each settled move.
fn step_mode() -> (toml::Table, toml::Table) {
    let mut camera = base_config("camera-sim-aruco.toml");
    set(&mut camera, "trigger", "mode", "settled");
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "step");
    (camera, ctl)
}

/// The run converged with all four marker corners in view at every step.
fn assert_converged_in_view(what: &str, s: &Summary, frames: usize) {
    eprintln!(
        "{what}: converged {} after {} steps, {frames} frames, final error {}",
        s.converged, s.steps, s.final_error
    );
    assert!(s.converged, "{s:?}");
    assert!(
        s.rows.iter().all(|r| r.features_in_view == 4),
        "{:?}",
        s.rows
    );
}

#[test]
fn the_marker_loop_converges_through_the_real_detector_to_the_desired_pose() {
    let mut sys = System::new("arucoloop");
    let (camera, ctl) = step_mode();
    // The node first: bound first, dropped last.
    let Run {
        _node: _kept,
        summary: s,
        frames: got,
        states,
        observer: mut obs,
    } = run_loop(
        &mut sys,
        robot_config(50.0),
        camera,
        ctl,
        Duration::from_mins(2),
    );
    assert_converged_in_view("marker loop", &s, got.len());
    assert!(s.final_error < 0.02, "{s:?}");
    // Rendered and detected, not projected: capture → detection covers a 1626 × 1238 render.
    assert!(got.iter().all(|f| f.detect_ns - f.capture_ns > 2_000_000));
    let err = obs.held_distance_from_desired(Duration::from_secs(2));
    assert!(
        err.is_some_and(|e| e < 0.03),
        "end effector {err:?} m from the desired position"
    );
    let last = states.latest().expect("reading").expect("a robot state");
    let angle = (scene::desired_ee().inverse() * scene::state_pose(&last))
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
    scene::set_start(&mut robot, start);
    let (_node, frames) = start_robot_and_camera(&mut sys, robot, camera);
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
    let m_ex = scene::true_hand_eye(&marker_camera).expect("the true hand-eye");
    let roll = Isometry3::new(
        Vector3::new(0.0, 0.0, -0.1),
        Vector3::z() * std::f64::consts::PI,
    );
    let start = scene::desired_ee() * m_ex * roll * m_ex.inverse();
    let marker = first_frame("aruco180m", marker_camera, &start);
    let rectangle = first_frame("aruco180r", base_config("camera-sim-image.toml"), &start);
    assert_eq!((marker.point_count, rectangle.point_count), (4, 4));
    for (k, d) in scene::TABLE_I.iter().enumerate() {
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
    let (mut camera, mut ctl) = step_mode();
    let mut robot = robot_config(50.0);
    scene::turned_start(
        &mut camera,
        &mut ctl,
        &mut robot,
        &scene::desired_ee(),
        std::f64::consts::PI,
    )
    .expect("the turned start");
    let Run {
        _node: _kept,
        summary: s,
        frames: got,
        states,
        ..
    } = run_loop(&mut sys, robot, camera, ctl, Duration::from_mins(4));
    assert_converged_in_view("180° start", &s, got.len());
    std::thread::sleep(Duration::from_millis(300));
    let last = states.latest().expect("reading").expect("a robot state");
    let end = scene::desired_ee().inverse() * scene::state_pose(&last);
    let angle = end.rotation.angle().to_degrees();
    let dist = end.translation.vector.norm();
    eprintln!("end pose {angle:.2}° and {dist:.4} m from the desired pose");
    assert!(
        angle < 3.0 && dist < 0.03,
        "end pose {angle}°, {dist} m from the desired"
    );
}
