//! `vs-calibrate` end to end on rendered images written to files: the JSON it prints, the
//! sections `--out` writes (read back by the daemons' own config loaders), and exit code 2 with
//! the file and the problem on bad input.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use calibration::board::{BoardDetector, BoardKind, BoardSpec, Dictionary};
use calibration::collect::{CollectPlan, SimBoardCapture};
use calibration::handeye::{PoseMmDeg, Sample};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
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

fn config(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config")
        .join(name)
}

#[test]
fn intrinsics_prints_the_calibration_writes_camera_toml_and_refuses_too_few() {
    let dir = scratch("intrinsics");
    let r = common::paper_renderer();
    let det = BoardDetector::new(BoardSpec {
        kind: BoardKind::Chessboard,
        cols: 10,
        rows: 7,
        square_m: 0.03,
    })
    .unwrap();
    let poses = common::calibration_views(0.3, 0.21);
    let mut files = Vec::new();
    for (i, (img, _)) in common::render_views(&r, &det, &poses[..8], 3)
        .iter()
        .enumerate()
    {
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
    let board = [
        "--board",
        "chessboard",
        "--cols",
        "10",
        "--rows",
        "7",
        "--square-mm",
        "30",
    ];
    let out = exe()
        .arg("intrinsics")
        .args(board)
        .arg("--out")
        .arg(&camera_toml)
        .args(&files)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in [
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
    ] {
        assert!(j.get(k).is_some(), "missing {k}: {j}");
    }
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
        .args(board)
        .args(&files[..3])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("at least 5"), "{err}");

    let missing = dir.join("nope.png");
    let out = exe()
        .arg("intrinsics")
        .args(board)
        .arg(&missing)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.png"));
}

#[test]
fn hand_eye_reads_samples_prints_every_method_and_writes_robot_toml() {
    let dir = scratch("hand-eye");
    let det = BoardDetector::new(BoardSpec {
        kind: BoardKind::Charuco {
            dictionary: Dictionary::Aruco4x4_50,
            marker_m: 0.022,
        },
        cols: 10,
        rows: 7,
        square_m: 0.03,
    })
    .unwrap();
    let board = det.render_board(0.02).unwrap();
    let m_ex = HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
        .unwrap()
        .m_ex;
    let cam0 = Isometry3::from_parts(
        Translation3::new(0.6, 0.0, 0.75),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    );
    let base_from_board = SimBoardCapture::board_ahead(&board, &cam0, 0.6);
    let plan = CollectPlan {
        poses: 8,
        board_distance_m: 0.6,
        max_tilt_rad: 20f64.to_radians(),
        max_roll_rad: 20f64.to_radians(),
    };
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
    let board_args = [
        "--board",
        "charuco",
        "--cols",
        "10",
        "--rows",
        "7",
        "--square-mm",
        "30",
        "--marker-mm",
        "22",
        "--dictionary",
        "aruco_4x4_50",
    ];
    let out = exe()
        .arg("hand-eye")
        .args(board_args)
        .arg("--intrinsics")
        .arg(config("camera.toml"))
        .arg("--samples")
        .arg(&samples_json)
        .arg("--out")
        .arg(&robot_toml)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in [
        "translation_mm",
        "rotation_vector_deg",
        "methods",
        "residual_mm",
        "residual_deg",
    ] {
        assert!(j.get(k).is_some(), "missing {k}: {j}");
    }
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
    let out = exe()
        .arg("hand-eye")
        .args(board_args)
        .arg("--intrinsics")
        .arg(config("camera.toml"))
        .arg("--samples")
        .arg(&samples_json)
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
    let board_args = [
        "--board",
        "charuco",
        "--cols",
        "10",
        "--rows",
        "7",
        "--square-mm",
        "30",
        "--marker-mm",
        "22",
        "--dictionary",
        "aruco_4x4_50",
    ];
    // The system's own IPC root, where the robot's fault latch lives.
    let root = dir.join("ipc");
    std::fs::create_dir_all(&root).unwrap();
    let collect = || {
        exe()
            .env("VSERVO_IPC_ROOT", &root)
            .env_remove("STATE_DIRECTORY")
            .args(["hand-eye", "--collect", "--poses", "12"])
            .args(board_args)
            .arg("--robot")
            .arg(config("robot.toml"))
            .arg("--camera")
            .arg(config("camera-sim-image.toml"))
            .arg("--samples")
            .arg(&samples)
            .output()
            .unwrap()
    };
    // A latched robot fault refuses the collection.
    let latch = root.join("vservo_robot-fault.json");
    std::fs::write(&latch, "{\"cause\": \"test\"}").unwrap();
    let out = collect();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("latched"));
    assert!(!samples.exists());
    std::fs::remove_file(&latch).unwrap();
    let out = collect();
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
    let out = exe()
        .arg("hand-eye")
        .args(board_args)
        .arg("--intrinsics")
        .arg(config("camera-sim-image.toml"))
        .arg("--samples")
        .arg(&samples)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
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
