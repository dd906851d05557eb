//! The image-source interface of the camera daemon.
//!
//! A source turns "now, and the robot's latest state" into one detected frame. Simulated
//! sources render from the robot pose; a real camera ignores the pose but records which robot
//! state it captured after (`robot_state_seq`), which is what step mode relies on.

use std::time::Duration;

use ipc_types::{FeatureFrame, RobotState};

use crate::detector::SearchMode;
use crate::sources::ImagePipeline;

/// How the corner detector of the last frame ran (image sources; `vs-camera run
/// --latency-out`, read by `cargo xtask bench`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DetectionTiming {
    /// The stage whose result was taken.
    pub mode: SearchMode,
    /// Detection start and end (CLOCK_MONOTONIC, ns), grey conversion included.
    pub start_ns: u64,
    pub end_ns: u64,
}

/// Why a source produced no frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SourceError {
    /// The source needs the robot pose and no RobotState has arrived yet.
    #[error("no RobotState received yet")]
    NoRobotState,
    /// The robot pose in the latest RobotState is unusable.
    #[error("invalid robot pose in RobotState {seq}: {reason}")]
    InvalidPose { seq: u64, reason: &'static str },
    /// The capture device failed.
    #[error("capture failed: {0}")]
    Device(String),
    /// A frame arrived but could not be decoded or has the wrong format or size.
    #[error("bad frame: {0}")]
    Decode(String),
    /// The detector failed on a well-formed image (an OpenCV error, not a missing pattern).
    #[error("detection failed: {0}")]
    Detector(String),
    /// A replayed source (files, video without looping) has no more frames.
    #[error("end of stream")]
    EndOfStream,
}

/// Where an image source puts every captured grey image (`[image_stream]` of vs-camera:
/// [`crate::image_out::ImageOut`], a loaned shared-memory sample; any in-memory consumer,
/// e.g. a `Vec<u8>`).
///
/// Per frame: the source asks for [`ImageSink::buffer`] before capturing, writes the grey
/// image into it (sim-image renders into it; the other sources decode or receive into a
/// buffer of their own and copy or convert into it once), runs the detector on it in place,
/// then calls [`ImageSink::filled`]. The daemon calls [`ImageSink::frame_published`] once the
/// FeatureFrame detected in it is out (the image stream sends the sample then).
pub trait ImageSink {
    /// Memory for the next image: `width × height` bytes, rows packed (no padding). It may
    /// hold an earlier image; the source overwrites all of it. `None`: no memory now (the
    /// source captures into its own buffer and this image is not handed on).
    fn buffer(&mut self, width: u32, height: u32) -> Option<&mut [u8]>;

    /// The last [`ImageSink::buffer`] now holds the whole image, exposed at `capture_ns`
    /// (the frame's `capture_ns`), and the detector has run on it.
    fn filled(&mut self, capture_ns: u64);

    /// The frame of the filled image has been published: pass the image on. Default: nothing
    /// (a consumer that keeps the image in [`ImageSink::filled`]).
    fn frame_published(&mut self) {}
}

/// A producer of feature frames.
pub trait FrameSource {
    /// A short name for logs (`sim-points`, `sim-image`, …).
    fn name(&self) -> &'static str;

    /// The pace of a replayed source (`files.rate_hz`, `video.rate_hz`): in `trigger.mode =
    /// "rate"` the daemon asks for frames at this period instead of `trigger.frame_rate_hz`.
    /// `None` (live and simulated sources) keeps the trigger's rate.
    fn frame_period(&self) -> Option<Duration> {
        None
    }

    /// Captures and detects one frame at `now_ns` (CLOCK_MONOTONIC).
    ///
    /// The source fills the points (`normalized`, `pixels`, `valid`, `point_count`), `status`,
    /// `robot_state_seq`, `capture_ns` and `detect_ns`. The daemon fills `header`,
    /// `session_ns`, `frame_seq` and `publish_ns`. Points outside the image must be marked
    /// invalid, never clamped or kept.
    fn next_frame(
        &mut self,
        latest: Option<&RobotState>,
        now_ns: u64,
    ) -> Result<FeatureFrame, SourceError>;

    /// The image pipeline (detector, image sink) of an image source; `None` for sources
    /// without images (`sim-points`). The methods below act on it.
    fn pipeline(&self) -> Option<&ImagePipeline> {
        None
    }

    /// [`FrameSource::pipeline`], mutably.
    fn pipeline_mut(&mut self) -> Option<&mut ImagePipeline> {
        None
    }

    /// The detector timing of the last frame `next_frame` returned; `None` for sources
    /// without a detector (`sim-points`) or before the first detection.
    fn last_detection(&self) -> Option<DetectionTiming> {
        self.pipeline().and_then(ImagePipeline::last_detection)
    }

    /// Captures every image into `sink` from now on. False for a source without images
    /// (`sim-points`).
    fn set_image_sink(&mut self, sink: Box<dyn ImageSink>) -> bool {
        match self.pipeline_mut() {
            Some(p) => {
                p.set_sink(sink);
                true
            }
            None => false,
        }
    }

    /// The sink [`FrameSource::set_image_sink`] gave, if any (the daemon tells it when a
    /// frame is published).
    fn image_sink(&mut self) -> Option<&mut dyn ImageSink> {
        self.pipeline_mut().and_then(ImagePipeline::sink)
    }
}
