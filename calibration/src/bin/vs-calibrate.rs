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
use calibration::board::{BoardDetector, BoardKind, BoardSpec};
use calibration::collect::{self, CollectPlan};
use calibration::handeye::{self, View};
use calibration::{CalibError, NamedImage, Rejected, intrinsics, toml_out};
use camera_adapter::detector::aruco::Dictionary;
use clap::{Args, Parser, Subcommand, ValueEnum};
use opencv::core::Mat;
use opencv::imgcodecs;
use opencv::prelude::*;

#[derive(Parser)]
#[command(
    name = "vs-calibrate",
    about = "Camera intrinsics and hand-eye calibration (OpenCV)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Intrinsics and distortion (eq 13–14) from images of a board.
    Intrinsics {
        #[command(flatten)]
        board: BoardArgs,
        /// Write [intrinsics] and [distortion] into this camera.toml (other content is kept).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The images (PNG, JPEG, …), all from one camera at one resolution.
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// The hand-eye matrix M_ex (eq 15) from flange poses and images of a board.
    HandEye {
        #[command(flatten)]
        board: BoardArgs,
        /// samples.json: read it (calibrate), or with --collect write it.
        #[arg(long)]
        samples: PathBuf,
        /// camera.toml with the calibrated [intrinsics] and [distortion].
        #[arg(long)]
        intrinsics: Option<PathBuf>,
        /// Write [hand_eye] into this robot.toml (other content is kept).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Drive the robot through generated poses, capture images, write --samples.
        #[arg(long)]
        collect: bool,
        #[command(flatten)]
        collect_args: CollectArgs,
    },
    /// A printable image of the board (PNG), as the detector expects it.
    PrintBoard {
        #[command(flatten)]
        board: BoardArgs,
        /// White margin around the squares (mm).
        #[arg(long, default_value_t = 15.0)]
        margin_mm: f64,
        /// Image pixels per millimetre on paper (11.811 = 300 dpi).
        #[arg(long, default_value_t = 11.811)]
        px_per_mm: f64,
        #[arg(long)]
        out: PathBuf,
    },
    /// A printable image of one fiducial marker (PNG) with a white quiet zone.
    PrintMarker {
        /// OpenCV's predefined dictionary (apriltag_36h11, aruco_4x4_50, aruco_6x6_250, …).
        #[arg(long, value_parser = dictionary, default_value = "apriltag_36h11")]
        dictionary: Dictionary,
        #[arg(long, default_value_t = 0)]
        id: i32,
        /// Side of the marker's black square (mm).
        #[arg(long, default_value_t = 150.0)]
        side_mm: f64,
        /// Image pixels per millimetre on paper (11.811 = 300 dpi).
        #[arg(long, default_value_t = 11.811)]
        px_per_mm: f64,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum BoardArg {
    Chessboard,
    Charuco,
}

#[derive(Args)]
struct BoardArgs {
    #[arg(long, value_enum)]
    board: BoardArg,
    /// Squares along the board's width, as printed (a chessboard of 10 × 7 squares has
    /// 9 × 6 inner corners).
    #[arg(long)]
    cols: usize,
    /// Squares along the board's height, as printed.
    #[arg(long)]
    rows: usize,
    /// Side of one square (mm), as measured on the print.
    #[arg(long)]
    square_mm: f64,
    /// ChArUco: the markers' dictionary (OpenCV's predefined: aruco_4x4_50, aruco_6x6_250,
    /// apriltag_36h11, …).
    #[arg(long, value_parser = dictionary, default_value = "aruco_4x4_50")]
    dictionary: Dictionary,
    /// ChArUco: side of one marker (mm), as measured on the print.
    #[arg(long)]
    marker_mm: Option<f64>,
}

#[derive(Args)]
struct CollectArgs {
    /// --collect: robot.toml (its driver and [safety] envelope).
    #[arg(long)]
    robot: Option<PathBuf>,
    /// --collect: camera.toml (its image source; `sim-image` renders the board).
    #[arg(long)]
    camera: Option<PathBuf>,
    /// --collect: number of poses.
    #[arg(long, default_value_t = 15)]
    poses: usize,
    /// --collect: distance from the camera to the board (mm), the pivot of the tilts.
    #[arg(long, default_value_t = 600.0)]
    board_distance_mm: f64,
    /// --collect: largest tilt of the camera about the board point (deg).
    #[arg(long, default_value_t = 20.0)]
    max_tilt_deg: f64,
    /// --collect: largest turn about the optical axis (deg).
    #[arg(long, default_value_t = 20.0)]
    max_roll_deg: f64,
    /// --collect: where the images go (default: next to --samples).
    #[arg(long)]
    image_dir: Option<PathBuf>,
}

/// `--dictionary NAME`: the names camera.toml's `[detector] dictionary` takes.
fn dictionary(name: &str) -> Result<Dictionary, String> {
    Dictionary::from_name(name).ok_or_else(|| {
        format!(
            "unknown dictionary {name:?}; one of: {}",
            Dictionary::names().collect::<Vec<_>>().join(", ")
        )
    })
}

impl BoardArgs {
    fn detector(&self) -> Result<BoardDetector, CalibError> {
        let kind = match self.board {
            BoardArg::Chessboard => BoardKind::Chessboard,
            BoardArg::Charuco => BoardKind::Charuco {
                dictionary: self.dictionary,
                marker_m: self.marker_mm.ok_or(CalibError::BadOption {
                    option: "--marker-mm",
                    value: "(missing)".to_owned(),
                    allowed: "the marker side in mm, required with --board charuco",
                })? * 1e-3,
            },
        };
        BoardDetector::new(BoardSpec {
            kind,
            cols: self.cols,
            rows: self.rows,
            square_m: self.square_mm * 1e-3,
        })
    }
}

fn read_gray(path: &Path) -> Result<NamedImage, CalibError> {
    let name = path.display().to_string();
    let image = imgcodecs::imread(&name, imgcodecs::IMREAD_GRAYSCALE)?;
    if image.empty() {
        return Err(CalibError::File {
            file: name,
            reason: "cannot read it as an image (missing, unreadable or not an image format)"
                .to_owned(),
        });
    }
    Ok(NamedImage { name, image })
}

fn run_intrinsics(board: &BoardArgs, out: Option<&Path>, images: &[PathBuf]) -> anyhow::Result<()> {
    let detector = board.detector()?;
    let images = images
        .iter()
        .map(|p| read_gray(p))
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
    let mut views = Vec::new();
    let mut rejected = Vec::new();
    for s in &samples {
        let path = base.join(&s.image);
        let img = read_gray(&path)?;
        let size = img.image.size()?;
        if (size.width as u32, size.height as u32)
            != (settings.intrinsics.width, settings.intrinsics.height)
        {
            return Err(CalibError::File {
                file: img.name,
                reason: format!(
                    "image is {}x{}, {} says the camera is {}x{}",
                    size.width,
                    size.height,
                    camera.display(),
                    settings.intrinsics.width,
                    settings.intrinsics.height
                ),
            }
            .into());
        }
        match detector.find(&img.image)? {
            None => rejected.push(Rejected {
                file: img.name,
                reason: "board not found".to_owned(),
            }),
            Some(found) => {
                let (pose, rms) =
                    handeye::board_pose(&found, &settings.intrinsics, &settings.distortion)?;
                views.push(View {
                    base_from_flange: s.flange_pose.isometry(),
                    camera_from_board: pose,
                    reprojection_rms_px: rms,
                });
            }
        }
    }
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
