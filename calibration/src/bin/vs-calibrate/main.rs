//! vs-calibrate: camera intrinsics and hand-eye calibration (calibration crate; wiring only).
//!
//! ```text
//! vs-calibrate intrinsics --board chessboard --cols 10 --rows 7 --square-mm 30 [--out camera.toml] IMAGE...
//! vs-calibrate hand-eye --intrinsics camera.toml --board charuco ... --samples samples.json [--out robot.toml]
//! vs-calibrate hand-eye --collect --robot robot.toml --camera camera.toml --board ... --samples samples.json
//! vs-calibrate print-board --board charuco ... --out board.png
//! vs-calibrate print-marker --dictionary apriltag_36h11 --id 0 --side-mm 150 --out marker.png
//! ```
//! Prints one JSON object on stdout. Exit 0 on success, 2 on bad input (a refusal names the
//! file and the problem), 1 on an internal failure.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::Context;
use calibration::collect::{self, CollectPlan};
use calibration::handeye;
use calibration::{CalibError, NamedImage, intrinsics, toml_out};
use clap::Parser;
use opencv::core::Mat;
use opencv::imgcodecs;
use opencv::prelude::*;

mod cli;
use cli::{BoardArgs, Cli, CollectArgs, Command};

fn run_intrinsics(board: &BoardArgs, out: Option<&Path>, images: &[PathBuf]) -> anyhow::Result<()> {
    let detector = board.detector()?;
    let images = images
        .iter()
        .map(|p| NamedImage::read_gray(p))
        .collect::<Result<Vec<_>, _>>()?;
    let result = intrinsics::calibrate(&detector, &images)?;
    if let Some(out) = out {
        toml_out::write_camera(out, &result.intrinsics(), &result.distortion())?;
        tracing::info!(file = %out.display(), "wrote [intrinsics] and [distortion]");
    }
    println!("{}", serde_json::to_string(&result)?);
    Ok(())
}

fn run_hand_eye(
    board: &BoardArgs,
    samples_path: &Path,
    camera: &Path,
    out: Option<&Path>,
) -> anyhow::Result<()> {
    let detector = board.detector()?;
    handeye::check_board(detector.spec())?;
    let settings = camera_adapter::config::load_settings(camera)?;
    let file = samples_path.display().to_string();
    let text = std::fs::read_to_string(samples_path).map_err(|e| CalibError::File {
        file: file.clone(),
        reason: format!("cannot read: {e}"),
    })?;
    let samples = handeye::parse_samples(&file, &text)?;
    let base = samples_path.parent().unwrap_or(Path::new("."));
    let (views, rejected) = handeye::views_from_files(
        &detector,
        &samples,
        base,
        camera,
        &settings.intrinsics,
        &settings.distortion,
    )?;
    let result = handeye::calibrate(&views, rejected)?;
    if let Some(out) = out {
        let t = result.m_ex.translation.vector * 1e3;
        toml_out::write_hand_eye(
            out,
            &result.m_ex.rotation.to_rotation_matrix(),
            [t.x, t.y, t.z],
        )?;
        tracing::info!(file = %out.display(), "wrote [hand_eye]");
    }
    println!("{}", serde_json::to_string(&result)?);
    Ok(())
}

fn run_collect(board: &BoardArgs, samples_path: &Path, args: &CollectArgs) -> anyhow::Result<()> {
    let detector = board.detector()?;
    handeye::check_board(detector.spec())?;
    let robot = args.robot.as_deref().ok_or(CalibError::BadOption {
        option: "--robot",
        value: "(missing)".to_owned(),
        allowed: "robot.toml, required with --collect",
    })?;
    let camera = args.camera.as_deref().ok_or(CalibError::BadOption {
        option: "--camera",
        value: "(missing)".to_owned(),
        allowed: "camera.toml, required with --collect",
    })?;
    let plan = CollectPlan {
        poses: args.poses,
        board_distance_m: args.board_distance_mm * 1e-3,
        max_tilt_rad: args.max_tilt_deg.to_radians(),
        max_roll_rad: args.max_roll_deg.to_radians(),
    };
    plan.validate()?;
    let image_dir = args.image_dir.clone().unwrap_or_else(|| {
        samples_path
            .parent()
            .unwrap_or(Path::new("."))
            .join("images")
    });
    std::fs::create_dir_all(&image_dir)
        .with_context(|| format!("creating {}", image_dir.display()))?;
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook_register(&stop)?;
    let report = collect::run_from_configs(
        robot,
        camera,
        &detector,
        &plan,
        &image_dir,
        samples_path,
        &stop,
    )?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

fn signal_hook_register(stop: &Arc<AtomicBool>) -> anyhow::Result<()> {
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(stop))
            .context("installing a signal handler")?;
    }
    Ok(())
}

fn write_png(out: &Path, image: &Mat) -> anyhow::Result<()> {
    let name = out.display().to_string();
    let ok = imgcodecs::imwrite(&name, image, &opencv::core::Vector::new()).unwrap_or(false);
    if !ok {
        return Err(CalibError::File {
            file: name,
            reason: "cannot write the image (directory missing, or no image extension)".to_owned(),
        }
        .into());
    }
    println!(
        "{}",
        serde_json::json!({"file": name, "width_px": image.cols(), "height_px": image.rows()})
    );
    Ok(())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::PrintBoard {
            board,
            margin_mm,
            px_per_mm,
            out,
        } => board
            .detector()
            .and_then(|d| d.render_board(margin_mm * 1e-3))
            .and_then(|b| calibration::print::board_image(&b, *px_per_mm))
            .map_err(anyhow::Error::from)
            .and_then(|img| write_png(out, &img)),
        Command::PrintMarker {
            dictionary,
            id,
            side_mm,
            px_per_mm,
            out,
        } => calibration::print::marker_image(*dictionary, *id, *side_mm, *px_per_mm)
            .map_err(anyhow::Error::from)
            .and_then(|img| write_png(out, &img)),
        Command::Intrinsics { board, out, images } => run_intrinsics(board, out.as_deref(), images),
        Command::HandEye {
            board,
            samples,
            intrinsics,
            out,
            collect,
            collect_args,
        } => {
            if *collect {
                run_collect(board, samples, collect_args)
            } else {
                match intrinsics {
                    Some(cam) => run_hand_eye(board, samples, cam, out.as_deref()),
                    None => Err(CalibError::BadOption {
                        option: "--intrinsics",
                        value: "(missing)".to_owned(),
                        allowed: "camera.toml with the calibrated intrinsics",
                    }
                    .into()),
                }
            }
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("vs-calibrate: error: {e:#}");
            let input = e
                .downcast_ref::<CalibError>()
                .is_some_and(CalibError::is_input_error)
                || e.downcast_ref::<ipc_types::config::ConfigError>().is_some();
            ExitCode::from(if input { 2 } else { 1 })
        }
    }
}
