//! calibration: what a new cell needs before it can servo, from OpenCV's solvers: the camera
//! intrinsics and lens distortion (eq 13–14) from views of a chessboard or ChArUco board
//! ([`intrinsics`]), and the hand-eye matrix M_ex (eq 15) from flange poses and views of a board
//! ([`handeye`]), with the samples collected by driving the robot through its safety envelope
//! ([`collect`]). [`toml_out`] writes the results in camera.toml's and robot.toml's formats.
//! `vs-calibrate` is the wiring.

pub mod board;
pub mod collect;
pub mod handeye;
pub mod intrinsics;
pub mod print;
pub mod toml_out;

/// Why a calibration was refused or failed. Every variant but [`CalibError::OpenCv`] and
/// [`CalibError::OpenCvLayout`] is bad input (`vs-calibrate` exits 2).
#[derive(Debug, thiserror::Error)]
pub enum CalibError {
    #[error("{option} = {value}: allowed {allowed}")]
    BadOption {
        option: &'static str,
        value: String,
        allowed: &'static str,
    },
    #[error("{file}: {reason}")]
    File { file: String, reason: String },
    #[error(
        "{file}: image is {width}x{height}, the first image is {expected_width}x{expected_height}: \
         all images must come from one camera at one resolution"
    )]
    MixedSizes {
        file: String,
        width: i32,
        height: i32,
        expected_width: i32,
        expected_height: i32,
    },
    #[error(
        "the board was not found in any of the {images} images (check --board, --cols, --rows: squares as printed)"
    )]
    BoardNeverFound { images: usize },
    #[error("only {used} usable images ({rejected}); at least {needed} are needed")]
    TooFewImages {
        used: usize,
        needed: usize,
        rejected: String,
    },
    #[error("degenerate set: {0}")]
    Degenerate(String),
    #[error(transparent)]
    Config(#[from] ipc_types::config::ConfigError),
    #[error("the robot: {0}")]
    Robot(String),
    /// `--collect`: the envelope refused the path of every generated pose; nothing moved.
    #[error(
        "the [safety] envelope refuses the path of every one of the {poses} generated poses \
         (pose 0: {first}); nothing moved: widen the envelope or lower --max-tilt-deg, \
         --max-roll-deg"
    )]
    EnvelopeRefusesAll { poses: usize, first: String },
    #[error("the camera: {0}")]
    Camera(String),
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("unexpected OpenCV data: {0}")]
    OpenCvLayout(&'static str),
}

impl CalibError {
    /// Whether the error is the input's fault (exit 2), not an internal failure (exit 1).
    pub fn is_input_error(&self) -> bool {
        !matches!(
            self,
            Self::OpenCv(_) | Self::OpenCvLayout(_) | Self::Robot(_) | Self::Camera(_)
        )
    }
}

/// An image to calibrate from: its name for messages and the grey `CV_8UC1` pixels.
pub struct NamedImage {
    pub name: String,
    pub image: opencv::core::Mat,
}

impl NamedImage {
    /// The image file at `path`, in grey; an unreadable file is a [`CalibError::File`].
    pub fn read_gray(path: &std::path::Path) -> Result<Self, CalibError> {
        use opencv::prelude::MatTraitConst;
        let name = path.display().to_string();
        let image = opencv::imgcodecs::imread(&name, opencv::imgcodecs::IMREAD_GRAYSCALE)?;
        if image.empty() {
            return Err(CalibError::File {
                file: name,
                reason: "cannot read it as an image (missing, unreadable or not an image format)"
                    .to_owned(),
            });
        }
        Ok(Self { name, image })
    }
}

/// An image left out of a calibration, and why.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Rejected {
    pub file: String,
    pub reason: String,
}

fn rejected_summary(rejected: &[Rejected]) -> String {
    if rejected.is_empty() {
        return "none rejected".to_owned();
    }
    let list: Vec<String> = rejected
        .iter()
        .take(5)
        .map(|r| format!("{}: {}", r.file, r.reason))
        .collect();
    let more = rejected.len().saturating_sub(5);
    if more > 0 {
        format!("rejected: {}; and {more} more", list.join("; "))
    } else {
        format!("rejected: {}", list.join("; "))
    }
}
