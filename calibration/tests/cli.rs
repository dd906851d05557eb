//! `vs-calibrate` end to end on rendered images written to files: the JSON it prints, the
//! sections `--out` writes (read back by the daemons' own config loaders), and exit code 2 with
//! the file and the problem on bad input.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use calibration::collect::{CollectPlan, SimBoardCapture};
use calibration::handeye::{PoseMmDeg, Sample};
use nalgebra::{Isometry3, Vector3};
use servo::handeye::HandEye;

fn exe() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vs-calibrate"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vs-calibrate-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `vs-calibrate hand-eye --collect` of `poses` poses with [`common::charuco_args()`]; `root`:
/// the system's IPC root (where the robot's fault latch lives).
fn collect(
    root: &Path,
    robot: &Path,
    camera: &Path,
    samples: &Path,
    poses: usize,
) -> std::process::Output {
    std::fs::create_dir_all(root).unwrap();
    exe()
        .env("VSERVO_IPC_ROOT", root)
        .env_remove("STATE_DIRECTORY")
        .args(["hand-eye", "--collect", "--poses", &poses.to_string()])
        .args(common::charuco_args())
        .arg("--robot")
        .arg(robot)
        .arg("--camera")
        .arg(camera)
        .arg("--samples")
        .arg(samples)
        .output()
        .unwrap()
}

/// `vs-calibrate hand-eye` with [`common::charuco_args()`] on `intrinsics` and `samples`.
fn hand_eye(intrinsics: &Path, samples: &Path) -> Command {
    let mut c = exe();
    c.arg("hand-eye")
        .args(common::charuco_args())
        .arg("--intrinsics")
        .arg(intrinsics)
        .arg("--samples")
        .arg(samples);
    c
}

/// The JSON object a successful run printed.
fn json_ok(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Every key of `keys` is in the printed object `j`.
fn assert_keys(j: &serde_json::Value, keys: &[&str]) {
    for k in keys {
        assert!(j.get(k).is_some(), "missing {k}: {j}");
    }
}

fn config(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config")
        .join(name)
}

#[test]
fn intrinsics_prints_the_calibration_writes_camera_toml_and_refuses_too_few() {
    let dir = scratch("intrinsics");
    let det = common::chessboard();
    let mut files = Vec::new();
    for (i, (img, _)) in common::paper_views(&det, 8, 3).iter().enumerate() {
        let p = dir.join(format!("board{i}.png"));
        opencv::imgcodecs::imwrite(
            p.to_str().unwrap(),
            &img.image,
            &opencv::core::Vector::new(),
        )
        .unwrap();
        files.push(p);
    }
    let camera_toml = dir.join("camera.toml");
    std::fs::copy(config("camera.toml"), &camera_toml).unwrap();
    let out = exe()
        .arg("intrinsics")
        .args(common::chessboard_args())
        .arg("--out")
        .arg(&camera_toml)
        .args(&files)
        .output()
        .unwrap();
    let j = json_ok(&out);
    assert_keys(
        &j,
        &[
            "fx",
            "fy",
            "cx",
            "cy",
            "k1",
            "k2",
            "p1",
            "p2",
            "rms_px",
            "width",
            "height",
            "images_used",
            "images_rejected",
        ],
    );
    assert_eq!(j["images_used"], 8);
    let s = camera_adapter::config::load_settings(&camera_toml).unwrap();
    assert!(
        (s.intrinsics.kx / 1896.56 - 1.0).abs() < 0.005,
        "{:?}",
        s.intrinsics
    );
    assert!((s.intrinsics.u0 - 803.91).abs() < 2.0);
    assert_eq!(s.intrinsics.width, 1626);

    let out = exe()
        .arg("intrinsics")
        .args(common::chessboard_args())
        .args(&files[..3])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("at least 5"), "{err}");

    let missing = dir.join("nope.png");
    let out = exe()
        .arg("intrinsics")
        .args(common::chessboard_args())
        .arg(&missing)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.png"));
}

#[test]
fn hand_eye_reads_samples_prints_every_method_and_writes_robot_toml() {
    let dir = scratch("hand-eye");
    let det = common::charuco();
    let board = det.render_board(0.02).unwrap();
    let m_ex = common::true_m_ex();
    let cam0 = common::start_camera();
    let base_from_board = SimBoardCapture::board_ahead(&board, &cam0, 0.6);
    let plan = common::plan(8);
    let r = common::paper_renderer();
    let mut samples = Vec::new();
    for (i, m) in plan.camera_moves().iter().enumerate() {
        let camera = cam0 * m;
        let out = r
            .render_board(
                &board,
                &(camera.inverse() * base_from_board),
                &common::options(i as u64),
            )
            .unwrap();
        let name = format!("s{i}.png");
        out.image.save(dir.join(&name).to_str().unwrap()).unwrap();
        samples.push(Sample {
            flange_pose: PoseMmDeg::from_isometry(&(camera * m_ex.inverse())),
            image: name,
        });
    }
    let samples_json = dir.join("samples.json");
    std::fs::write(&samples_json, serde_json::to_string(&samples).unwrap()).unwrap();
    let robot_toml = dir.join("robot.toml");
    std::fs::copy(config("robot.toml"), &robot_toml).unwrap();
    let out = hand_eye(&config("camera.toml"), &samples_json)
        .arg("--out")
        .arg(&robot_toml)
        .output()
        .unwrap();
    let j = json_ok(&out);
    assert_keys(
        &j,
        &[
            "translation_mm",
            "rotation_vector_deg",
            "methods",
            "residual_mm",
            "residual_deg",
        ],
    );
    assert!(j["methods"].get("tsai").is_some() && j["methods"].get("park").is_some());
    let s = robot_adapter::config::load_jog(&robot_toml, None, None).unwrap();
    let (et, er) = (
        (s.hand_eye.m_ex.translation.vector - m_ex.translation.vector).norm() * 1e3,
        s.hand_eye
            .m_ex
            .rotation
            .angle_to(&m_ex.rotation)
            .to_degrees(),
    );
    assert!(et < 2.0 && er < 0.3, "{et} mm {er}°");

    std::fs::write(
        &samples_json,
        "[{\"flange_pose\": {}, \"image\": \"s0.png\"}]",
    )
    .unwrap();
    let out = hand_eye(&config("camera.toml"), &samples_json)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("samples.json") && err.contains("translation_mm"),
        "{err}"
    );
}

#[test]
fn collect_in_simulation_writes_samples_that_calibrate_to_the_true_m_ex() {
    let dir = scratch("collect");
    let samples = dir.join("samples.json");
    let root = dir.join("ipc");
    let collect_sim = || {
        collect(
            &root,
            &config("robot.toml"),
            &config("camera-sim-image.toml"),
            &samples,
            12,
        )
    };
    // A latched robot fault refuses the collection.
    std::fs::create_dir_all(&root).unwrap();
    let latch = root.join("vservo_robot-fault.json");
    std::fs::write(&latch, "{\"cause\": \"test\"}").unwrap();
    let out = collect_sim();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("latched"));
    assert!(!samples.exists());
    std::fs::remove_file(&latch).unwrap();
    let out = collect_sim();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["samples"].as_array().unwrap().len(), 12, "{report}");
    let list: Vec<Sample> =
        serde_json::from_str(&std::fs::read_to_string(&samples).unwrap()).unwrap();
    assert_eq!(list.len(), 12);
    assert!(dir.join(&list[0].image).exists());
    let out = hand_eye(&config("camera-sim-image.toml"), &samples)
        .output()
        .unwrap();
    let j = json_ok(&out);
    // camera-sim-image.toml's true M_ex: the paper's (eq 15) translation.
    let t: Vec<f64> = j["translation_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let truth = HandEye::PAPER_TRANSLATION_M.map(|v| v * 1e3);
    let err =
        ((t[0] - truth[0]).powi(2) + (t[1] - truth[1]).powi(2) + (t[2] - truth[2]).powi(2)).sqrt();
    assert!(err < 2.0, "{err} mm: {j}");

    // A chessboard that looks the same turned by 180° is refused for hand-eye.
    let out = exe()
        .args([
            "hand-eye",
            "--board",
            "chessboard",
            "--cols",
            "9",
            "--rows",
            "7",
        ])
        .args(["--square-mm", "30", "--intrinsics"])
        .arg(config("camera.toml"))
        .arg("--samples")
        .arg(&samples)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cols + rows odd"));
}

/// The flange poses `--collect` visits with `robot.toml`'s sim driver, in order (the plan's
/// camera moves through robot.toml's calibrated `[hand_eye]`, about the start camera).
fn planned_flange_poses(
    robot: &robot_adapter::config::Settings,
    plan: &CollectPlan,
) -> Vec<Isometry3<f64>> {
    let robot_adapter::config::DriverSettings::Sim(sim) = &robot.driver else {
        panic!("robot.toml's driver is not sim");
    };
    let he = robot.hand_eye.m_ex;
    plan.camera_moves()
        .iter()
        .map(|m| sim.initial_pose * he * m * he.inverse())
        .collect()
}

#[test]
fn collect_from_a_files_camera_takes_one_image_per_settled_pose_and_calibrates() {
    let dir = scratch("collect-files");
    let robot_toml = config("robot.toml");
    let robot = robot_adapter::config::load_jog(&robot_toml, None, None).unwrap();
    let plan = common::plan(10);
    // A real camera's images: the board rendered at the poses the robot will settle at, seen
    // through the true M_ex (the paper's), in the order the files source replays them.
    let det = common::charuco();
    let board = det.render_board(0.02).unwrap();
    let m_ex = common::true_m_ex();
    let flanges = planned_flange_poses(&robot, &plan);
    let robot_adapter::config::DriverSettings::Sim(sim) = &robot.driver else {
        unreachable!()
    };
    let base_from_board = SimBoardCapture::board_ahead(&board, &(sim.initial_pose * m_ex), 0.6);
    let r = common::paper_renderer();
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    for (i, flange) in flanges.iter().enumerate() {
        let out = r
            .render_board(
                &board,
                &((flange * m_ex).inverse() * base_from_board),
                &common::options(60 + i as u64),
            )
            .unwrap();
        out.image
            .save(frames.join(format!("f{i:02}.png")).to_str().unwrap())
            .unwrap();
    }
    let mut camera: toml::Table =
        toml::from_str(&std::fs::read_to_string(config("camera-aruco.toml")).unwrap()).unwrap();
    camera["files"]["path"] = "frames".into();
    let camera_toml = dir.join("camera.toml");
    std::fs::write(&camera_toml, toml::to_string(&camera).unwrap()).unwrap();

    let samples = dir.join("samples.json");
    let root = dir.join("ipc");
    let report = json_ok(&collect(&root, &robot_toml, &camera_toml, &samples, 10));
    let list: Vec<Sample> =
        serde_json::from_str(&std::fs::read_to_string(&samples).unwrap()).unwrap();
    assert_eq!(list.len(), 10, "{report}");
    for (i, s) in list.iter().enumerate() {
        // Sample i is file i, pixel for pixel, at the pose the robot reported there.
        let read = |p: &Path| {
            opencv::imgcodecs::imread(p.to_str().unwrap(), opencv::imgcodecs::IMREAD_UNCHANGED)
                .unwrap()
        };
        let (got, want) = (
            read(&dir.join(&s.image)),
            read(&frames.join(format!("f{i:02}.png"))),
        );
        let diff = opencv::core::norm2(
            &got,
            &want,
            opencv::core::NORM_INF,
            &opencv::core::no_array(),
        )
        .unwrap();
        assert!(
            diff == 0.0,
            "sample {i}: {} differs from f{i:02}.png",
            s.image
        );
        let d =
            (s.flange_pose.isometry().translation.vector - flanges[i].translation.vector).norm();
        assert!(d < 1e-4, "sample {i}: flange {d} m from the planned pose");
    }
    let j = json_ok(&hand_eye(&camera_toml, &samples).output().unwrap());
    let t: Vec<f64> = j["translation_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() * 1e-3)
        .collect();
    let err = (Vector3::new(t[0], t[1], t[2]) - m_ex.translation.vector).norm() * 1e3;
    eprintln!("files camera: M_ex {err:.3} mm from the truth");
    assert!(err < 2.0, "{err} mm: {j}");

    // Fewer images than poses: the source runs out, the run fails (exit 1) and writes nothing.
    std::fs::remove_file(&samples).unwrap();
    std::fs::remove_file(frames.join("f09.png")).unwrap();
    let out = collect(&root, &robot_toml, &camera_toml, &samples, 10);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("ran out of images"), "{err}");
    assert!(!samples.exists());
}

#[test]
fn collect_refused_at_every_pose_by_the_envelope_exits_2_naming_it_and_writes_nothing() {
    let dir = scratch("collect-refused");
    let mut robot: toml::Table =
        toml::from_str(&std::fs::read_to_string(config("robot.toml")).unwrap()).unwrap();
    // 0.5 mm from the start: every pose's first step is beyond it.
    robot["safety"]["max_distance_from_start_mm"] = 0.5.into();
    let robot_toml = dir.join("robot.toml");
    std::fs::write(&robot_toml, toml::to_string(&robot).unwrap()).unwrap();
    let samples = dir.join("samples.json");
    let out = collect(
        &dir.join("ipc"),
        &robot_toml,
        &config("camera-sim-image.toml"),
        &samples,
        15,
    );
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(robot_toml.to_str().unwrap())
            && err.contains("[safety] envelope refuses the path of every one of the 15")
            && err.contains("max_distance_from_start_mm")
            && err.contains("nothing moved"),
        "{err}"
    );
    assert!(!samples.exists(), "no samples.json written");
    let images = dir.join("images");
    assert!(
        std::fs::read_dir(&images).map_or(true, |mut d| d.next().is_none()),
        "no image written"
    );
}
