//! vs-calibrate's command line (clap): the subcommands and their options.

use std::path::PathBuf;

use calibration::CalibError;
use calibration::board::{BoardDetector, BoardKind, BoardSpec};
use camera_adapter::detector::aruco::Dictionary;
use clap::{Args, Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(
    name = "vs-calibrate",
    about = "Camera intrinsics and hand-eye calibration (OpenCV)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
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
pub enum BoardArg {
    Chessboard,
    Charuco,
}

#[derive(Args)]
pub struct BoardArgs {
    #[arg(long, value_enum)]
    pub board: BoardArg,
    /// Squares along the board's width, as printed (a chessboard of 10 × 7 squares has
    /// 9 × 6 inner corners).
    #[arg(long)]
    pub cols: usize,
    /// Squares along the board's height, as printed.
    #[arg(long)]
    pub rows: usize,
    /// Side of one square (mm), as measured on the print.
    #[arg(long)]
    pub square_mm: f64,
    /// ChArUco: the markers' dictionary (OpenCV's predefined: aruco_4x4_50, aruco_6x6_250,
    /// apriltag_36h11, …).
    #[arg(long, value_parser = dictionary, default_value = "aruco_4x4_50")]
    pub dictionary: Dictionary,
    /// ChArUco: side of one marker (mm), as measured on the print.
    #[arg(long)]
    pub marker_mm: Option<f64>,
}

#[derive(Args)]
pub struct CollectArgs {
    /// --collect: robot.toml (its driver and [safety] envelope).
    #[arg(long)]
    pub robot: Option<PathBuf>,
    /// --collect: camera.toml (its image source; `sim-image` renders the board).
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// --collect: number of poses.
    #[arg(long, default_value_t = 15)]
    pub poses: usize,
    /// --collect: distance from the camera to the board (mm), the pivot of the tilts.
    #[arg(long, default_value_t = 600.0)]
    pub board_distance_mm: f64,
    /// --collect: largest tilt of the camera about the board point (deg).
    #[arg(long, default_value_t = 20.0)]
    pub max_tilt_deg: f64,
    /// --collect: largest turn about the optical axis (deg).
    #[arg(long, default_value_t = 20.0)]
    pub max_roll_deg: f64,
    /// --collect: where the images go (default: next to --samples).
    #[arg(long)]
    pub image_dir: Option<PathBuf>,
}

/// `--dictionary NAME`: the names camera.toml's `[detector] dictionary` takes.
pub fn dictionary(name: &str) -> Result<Dictionary, String> {
    Dictionary::from_name(name).ok_or_else(|| {
        format!(
            "unknown dictionary {name:?}; one of: {}",
            Dictionary::names().collect::<Vec<_>>().join(", ")
        )
    })
}

impl BoardArgs {
    pub fn detector(&self) -> Result<BoardDetector, CalibError> {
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
