//! `source = "sim-image"`: the loop closed through rendered images and the real corner
//! detector; `vs-camera detect` on rendered PNGs; `vs-camera teach` writing a desired file
//! that the controller and the camera use.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use camera_adapter::detector::{DetectLine, LineStatus};
use camera_adapter::render::{RenderOptions, Renderer, Target};
use controller::summary::Summary;
use ipc_types::ipc::{self, Receiver};
use ipc_types::latency::{self, LatencyFile};
use ipc_types::{FeatureFrame, services};
use nalgebra::{Isometry3, Vector2, Vector3};
use servo::camera::{Distortion, Intrinsics};
use vservo_tests::scene::{DESIRED_EE_RPY_DEG, TABLE_I};
use vservo_tests::{System, base_config, json_lines, read, robot_config, run_tool, set};

fn sim_image_camera(trigger: &str) -> toml::Table {
    let mut camera = base_config("camera-sim-image.toml");
    assert_eq!(camera["source"].as_str(), Some("sim-image"));
    set(&mut camera, "trigger", "mode", trigger);
    camera
}

/// Runs robot + sim-image camera + controller in step mode until the controller exits;
/// checks convergence, the end pose and the per-frame timing stamps. Returns the summary.
fn run_loop(sys: &mut System, camera: toml::Table, controller: toml::Table) -> Summary {
    let robot = sys.config("robot.toml", robot_config(50.0));
    let camera = sys.config("camera.toml", camera);
    let ctl = sys.config("controller.toml", controller);
    let node = ipc::open_node("vs-test-frames", &sys.ipc()).expect("node");
    let frames = Receiver::<FeatureFrame>::open(&node, services::FEATURES).expect("features");
    sys.spawn("robot", "vs-robot", &robot, &[]);
    let detect_log = sys.dir.join("camera-latency.json");
    sys.spawn(
        "camera",
        "vs-camera",
        &camera,
        &["--latency-out", detect_log.to_str().expect("utf-8 path")],
    );
    let mut obs = sys.observer();
    let summary_path = sys.spawn_controller_with_summary(&ctl);
    let t0 = Instant::now();
    let (got, status) = sys.drain_until_exit(&frames, "controller", Duration::from_secs(90));
    let elapsed = t0.elapsed();
    assert!(
        status.is_some_and(|s| s.success()),
        "controller: {status:?} after {elapsed:?}\n{}",
        sys.logs()
    );
    for f in &got {
        assert!(
            f.capture_ns > 0 && f.capture_ns <= f.detect_ns && f.detect_ns <= f.publish_ns,
            "stamps out of order: {f:?}"
        );
        assert!(f.publish_ns <= f.header.stamp_ns);
    }
    let seen = got.len();
    let min_render_ns = got
        .iter()
        .map(|f| f.detect_ns - f.capture_ns)
        .min()
        .unwrap_or(u64::MAX);
    eprintln!("sim-image loop: {elapsed:?}, {seen} frames seen");
    assert!(seen >= 6, "{seen} frames");
    // Capture → detection covers rendering a 1626 × 1238 frame: a sim-points frame takes µs.
    assert!(
        min_render_ns > 2_000_000,
        "capture→detect only {min_render_ns} ns: not rendered?"
    );
    let s: Summary = read(&summary_path);
    assert!(s.converged, "{s:?}");
    let rows = &s.rows;
    assert!(rows.len() >= 6, "{} steps", rows.len());
    assert!(rows[0].limited);
    for r in rows {
        assert_eq!(r.features_in_view, 4, "{r:?}");
    }
    assert!(s.final_error < 0.02);
    // The robot ends near the desired pose and holds.
    let err = obs.held_distance_from_desired(Duration::from_secs(2));
    assert!(
        err.is_some_and(|e| e < 0.03),
        "end effector {err:?} m from the desired position"
    );
    let log = std::fs::read_to_string(sys.dir.join("camera.log")).unwrap_or_default();
    assert!(log.contains("sim-image"), "camera log:\n{log}");
    // The detector timing log (`--latency-out`), written when the camera stops.
    sys.stop("camera", Duration::from_secs(5));
    check_detection_log(&detect_log);
    s
}

/// Rows `[frame_seq, stage, start_ns, end_ns]`: increasing frames, stages 1 track / 2 roi /
/// 3 full-frame, the first (no previous corners) a full-frame search, tracking used later.
fn check_detection_log(path: &Path) {
    let log = LatencyFile::read(path, latency::CAMERA_DETECTIONS).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(log.dropped, 0, "{log:?}");
    let rows = log.rows;
    assert!(rows.len() >= 6, "{} detections", rows.len());
    assert_eq!(rows[0][1], 3, "first detection: {:?}", rows[0]);
    assert!(rows.iter().any(|r| r[1] == 1), "never tracked: {rows:?}");
    for w in rows.windows(2) {
        assert!(w[0][0] < w[1][0], "frames out of order: {w:?}");
    }
    for r in &rows {
        assert!((1..=3).contains(&r[1]), "{r:?}");
        // A real detection takes time, and far less than a second.
        assert!(
            r[2] > 0 && r[2] < r[3] && r[3] - r[2] < 1_000_000_000,
            "{r:?}"
        );
    }
}

#[test]
fn sim_image_loop_converges() {
    let mut sys = System::new("simimage");
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "step");
    let s = run_loop(&mut sys, sim_image_camera("settled"), ctl);
    assert_eq!(s.mode, "step");
}

/// A camera pose 0.6 m in front of a 0.3 × 0.2 m pattern (with a white board), rotated
/// in-plane by `roll` so the default order must be worked out, not assumed.
fn rendered(dir: &Path, name: &str, roll: f64, dx: f64) -> (PathBuf, [Vector2<f64>; 4]) {
    let r = Renderer::new(Intrinsics::PAPER, Distortion::PAPER).expect("renderer");
    let pose = Isometry3::new(Vector3::new(dx, 0.01, 0.6), Vector3::z() * roll);
    let target = Target::rectangle(&pose, 0.3, 0.2, Some(0.03));
    let opts = RenderOptions::camera(1.5, 3.0, 4);
    let out = r.render(&target, &opts).expect("render");
    let path = dir.join(name);
    out.image
        .save(path.to_str().expect("utf-8 path"))
        .expect("writing the PNG");
    (path, out.corners_px)
}

/// `truth` (clockwise) rotated so the first corner is the one nearest the image's top-left.
fn default_order(truth: &[Vector2<f64>; 4]) -> [Vector2<f64>; 4] {
    let first = (0..4)
        .min_by(|&a, &b| truth[a].norm().total_cmp(&truth[b].norm()))
        .unwrap_or(0);
    std::array::from_fn(|k| truth[(first + k) % 4])
}

/// `vs-camera teach --config <config> --out <out>`.
fn vs_camera_teach(config: &Path, out: &Path) -> std::process::Output {
    run_tool(
        "vs-camera",
        &[
            "teach",
            "--config",
            config.to_str().expect("utf-8"),
            "--out",
            out.to_str().expect("utf-8"),
        ],
    )
}

/// `vs-camera detect --config <config> <images…>`.
fn vs_camera_detect(config: &str, images: &[&Path]) -> std::process::Output {
    let mut args = vec!["detect", "--config", config];
    args.extend(images.iter().map(|p| p.to_str().expect("utf-8")));
    run_tool("vs-camera", &args)
}

#[test]
fn detect_prints_one_json_line_per_image_and_exits_2_on_an_unreadable_one() {
    let sys = System::new("detect");
    let config = sys.config("camera.toml", base_config("camera-sim-image.toml"));
    let (tilted, truth) = rendered(&sys.dir, "tilted.png", 0.5, 0.0);
    let (away, _) = rendered(&sys.dir, "away.png", 0.0, 5.0);
    let broken = sys.dir.join("broken.png");
    std::fs::write(&broken, b"not a PNG").expect("writing");
    let cfg = config.to_str().expect("utf-8");
    let out = vs_camera_detect(cfg, &[&tilted, &away]);
    assert!(out.status.success(), "{out:?}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<DetectLine> = json_lines(&stdout);
    assert_eq!(lines.len(), 2, "{stdout}");
    let ok = &lines[0];
    assert_eq!(ok.status, LineStatus::Ok, "{ok:?}");
    assert!(ok.file.ends_with("tilted.png"), "{ok:?}");
    let expect = default_order(&truth);
    for (k, e) in expect.iter().enumerate() {
        let [u, v] = ok.corners_px[k].expect("every corner found");
        let err = ((u - e.x).powi(2) + (v - e.y).powi(2)).sqrt();
        assert!(err < 0.2, "corner {k}: ({u}, {v}) vs {e:?}");
        assert!(ok.normalized[k].expect("normalized")[0].abs() < 1.0);
    }
    assert_eq!(lines[1].status, LineStatus::Lost, "{:?}", lines[1]);
    assert_eq!(lines[1].corners_px, [None; 4]);

    let out = vs_camera_detect(cfg, &[&broken, &tilted]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("broken.png"), "{stderr}");
    // The readable image is still reported.
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), 1);
    let out = vs_camera_detect("/nonexistent/camera.toml", &[&config]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
}

fn features_of(path: &Path) -> Vec<[f64; 2]> {
    let text = std::fs::read_to_string(path).expect("desired file written");
    let t: toml::Table = toml::from_str(&text).expect("desired file is TOML");
    assert_eq!(t.len(), 1, "only desired_features as data: {text}");
    t["desired_features"]
        .as_array()
        .expect("desired_features")
        .iter()
        .map(|p| {
            let a = p.as_array().expect("point");
            [a[0].as_float().expect("x"), a[1].as_float().expect("y")]
        })
        .collect()
}

/// Teach at the scenario's desired pose (configured) gives Table I; teach at the robot's
/// current pose (RobotState) gives the start view; a controller and a camera using the taught
/// file converge.
#[test]
fn teach_writes_the_desired_file_and_the_loop_converges_on_it() {
    let mut sys = System::new("teach");
    let mut camera = sim_image_camera("settled");
    set(
        &mut camera,
        "teach",
        "ee_translation_mm",
        toml::Value::try_from(vservo_tests::DESIRED_EE_M.map(|v| v * 1e3)).expect("value"),
    );
    set(
        &mut camera,
        "teach",
        "ee_rpy_deg",
        toml::Value::try_from(DESIRED_EE_RPY_DEG).expect("value"),
    );
    let cfg = sys.config("camera-teach.toml", camera);
    let desired = sys.dir.join("desired.toml");
    let out = vs_camera_teach(&cfg, &desired);
    assert!(out.status.success(), "{out:?}");
    let taught = features_of(&desired);
    assert_eq!(taught.len(), 4);
    for (t, e) in taught.iter().zip(TABLE_I) {
        let err = (t[0] - e[0]).abs().max((t[1] - e[1]).abs());
        assert!(err < 5e-4, "taught {t:?} vs Table I {e:?}");
    }

    // At the robot's current pose: needs a RobotState.
    let robot = sys.config("robot-teach.toml", robot_config(50.0));
    let plain = sys.config("camera-plain.toml", sim_image_camera("settled"));
    sys.spawn("robot-teach", "vs-robot", &robot, &[]);
    let start = sys.dir.join("start.toml");
    let out = vs_camera_teach(&plain, &start);
    assert!(out.status.success(), "{out:?}\n{}", sys.logs());
    let at_start = features_of(&start);
    let moved = at_start
        .iter()
        .zip(TABLE_I)
        .map(|(t, e)| (t[0] - e[0]).abs().max((t[1] - e[1]).abs()))
        .fold(0.0, f64::max);
    assert!(
        moved > 0.05,
        "the start view should differ from Table I: {at_start:?}"
    );
    sys.terminate("robot-teach");
    assert!(
        sys.wait_exit("robot-teach", Duration::from_secs(5))
            .is_some()
    );

    // The taught file drives both the controller and the camera's corner order.
    let mut camera = sim_image_camera("settled");
    let det = camera
        .get_mut("detector")
        .and_then(|d| d.as_table_mut())
        .expect("[detector]");
    det.remove("desired_features");
    det.insert("desired_file".into(), "desired.toml".into());
    let mut ctl = base_config("controller.toml");
    ctl.remove("desired_features");
    set(&mut ctl, "", "desired_file", "desired.toml");
    set(&mut ctl, "", "mode", "step");
    run_loop(&mut sys, camera, ctl);
}

#[test]
fn teach_without_a_robot_or_with_a_bad_config_fails() {
    let sys = System::new("teachfail");
    let mut camera = sim_image_camera("settled");
    set(&mut camera, "teach", "robot_state_timeout_ms", 200.0);
    let cfg = sys.config("camera.toml", camera);
    let out_file = sys.dir.join("desired.toml");
    let out = vs_camera_teach(&cfg, &out_file);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("RobotState"));
    assert!(!out_file.exists());
    let mut bad = sim_image_camera("settled");
    set(&mut bad, "sim_image", "blur_sigma_px", 99.0);
    let bad = sys.config("bad.toml", bad);
    let out = vs_camera_teach(&bad, &out_file);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("sim_image.blur_sigma_px") && stderr.contains("[0, 10]"),
        "{stderr}"
    );
}
