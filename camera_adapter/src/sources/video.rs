//! `video` and `v4l2`: OpenCV videoio captures. `video` replays a file (any container and
//! codec the installed OpenCV reads; AVI/MJPG always works through OpenCV's built-in MJPEG
//! backend) at its `rate_hz`; `v4l2` opens a Video4Linux2 device through the `CAP_V4L2`
//! backend and sets the resolution, pixel format and exposure when the configuration gives
//! them. A failed read is `SourceError::Device` (live) or the end of the stream (file).

use std::time::Duration;

use ipc_types::{FeatureFrame, RobotState};
use opencv::core::Mat;
use opencv::prelude::{VideoCaptureTrait, VideoCaptureTraitConst};
use opencv::videoio::{self, VideoCapture};
use tracing::{debug_span, info, warn};

use super::ImagePipeline;
use crate::source::{FrameSource, SourceError};

/// A V4L2 device: an index (`/dev/video<index>`) or a device path.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Device {
    Index(i32),
    Path(String),
}

/// What to open.
#[derive(Debug, Clone, PartialEq)]
pub enum VideoConfig {
    File {
        path: String,
        /// Replay rate; `None` = the file's own frame rate (or the trigger rate if unknown).
        rate_hz: Option<f64>,
        looping: bool,
    },
    V4l2 {
        device: Device,
        width_px: Option<u32>,
        height_px: Option<u32>,
        /// Four-character pixel format, e.g. `"MJPG"`, `"YUYV"`, `"GREY"`.
        fourcc: Option<String>,
        /// Manual exposure (µs); `None` leaves the device's setting (usually auto).
        exposure_us: Option<f64>,
    },
}

/// The videoio source.
pub struct Video {
    capture: VideoCapture,
    pipeline: ImagePipeline,
    frame: Mat,
    live: bool,
    looping: bool,
    period: Option<Duration>,
    name: &'static str,
}

ipc_types::debug_fields!(Video { name, period });

fn cv(what: &str) -> impl FnOnce(opencv::Error) -> SourceError + '_ {
    move |e| SourceError::Device(format!("{what}: {e}"))
}

/// Sets a capture property, warning when the backend refuses it (the value is then logged as
/// read back, so the operator sees what the device actually does).
fn set_prop(cap: &mut VideoCapture, name: &str, prop: i32, value: f64) -> Result<(), SourceError> {
    let ok = cap.set(prop, value).map_err(cv(name))?;
    let now = cap.get(prop).map_err(cv(name))?;
    if ok {
        info!(
            property = name,
            requested = value,
            actual = now,
            "v4l2 property set"
        );
    } else {
        warn!(
            property = name,
            requested = value,
            actual = now,
            "v4l2 device refused the property"
        );
    }
    Ok(())
}

impl Video {
    pub fn open(config: &VideoConfig, pipeline: ImagePipeline) -> Result<Self, SourceError> {
        match config {
            VideoConfig::File {
                path,
                rate_hz,
                looping,
            } => {
                let capture = VideoCapture::from_file(path, videoio::CAP_ANY)
                    .map_err(cv("opening the video"))?;
                if !capture.is_opened().map_err(cv("opening the video"))? {
                    return Err(SourceError::Device(format!(
                        "cannot open video file {path:?} (missing, or no OpenCV backend reads it)"
                    )));
                }
                let fps = capture.get(videoio::CAP_PROP_FPS).unwrap_or(0.0);
                let rate =
                    rate_hz.or((fps.is_finite() && fps > 0.0 && fps <= 1000.0).then_some(fps));
                info!(path, file_fps = fps, replay_hz = ?rate, "video file opened");
                Ok(Self {
                    capture,
                    pipeline,
                    frame: Mat::default(),
                    live: false,
                    looping: *looping,
                    period: rate.map(|r| Duration::from_secs_f64(1.0 / r)),
                    name: "video",
                })
            }
            VideoConfig::V4l2 {
                device,
                width_px,
                height_px,
                fourcc,
                exposure_us,
            } => {
                let mut capture = match device {
                    Device::Index(i) => VideoCapture::new(*i, videoio::CAP_V4L2),
                    Device::Path(p) => VideoCapture::from_file(p, videoio::CAP_V4L2),
                }
                .map_err(cv("opening the V4L2 device"))?;
                if !capture.is_opened().map_err(cv("opening the V4L2 device"))? {
                    return Err(SourceError::Device(format!(
                        "cannot open V4L2 device {device:?}"
                    )));
                }
                if let Some(f) = fourcc {
                    let c: Vec<char> = f.chars().collect();
                    if let [a, b, c, d] = c[..] {
                        let code =
                            videoio::VideoWriter::fourcc(a, b, c, d).map_err(cv("fourcc"))?;
                        set_prop(
                            &mut capture,
                            "fourcc",
                            videoio::CAP_PROP_FOURCC,
                            f64::from(code),
                        )?;
                    }
                }
                for (key, prop, value) in [
                    ("width_px", videoio::CAP_PROP_FRAME_WIDTH, width_px),
                    ("height_px", videoio::CAP_PROP_FRAME_HEIGHT, height_px),
                ] {
                    if let Some(v) = value {
                        set_prop(&mut capture, key, prop, f64::from(*v))?;
                    }
                }
                if let Some(us) = exposure_us {
                    // V4L2: auto_exposure 1 = manual; exposure_time_absolute in 100 µs units.
                    set_prop(
                        &mut capture,
                        "auto_exposure",
                        videoio::CAP_PROP_AUTO_EXPOSURE,
                        1.0,
                    )?;
                    set_prop(
                        &mut capture,
                        "exposure_us",
                        videoio::CAP_PROP_EXPOSURE,
                        us / 100.0,
                    )?;
                }
                // The newest frame, not one queued before the robot moved (best effort:
                // not every driver honours it).
                let _ = capture.set(videoio::CAP_PROP_BUFFERSIZE, 1.0);
                info!(?device, "V4L2 device opened");
                Ok(Self {
                    capture,
                    pipeline,
                    frame: Mat::default(),
                    live: true,
                    looping: false,
                    period: None,
                    name: "v4l2",
                })
            }
        }
    }

    fn read(&mut self) -> Result<bool, SourceError> {
        self.capture
            .read(&mut self.frame)
            .map_err(|e| SourceError::Device(format!("read: {e}")))
    }
}

impl FrameSource for Video {
    fn name(&self) -> &'static str {
        self.name
    }

    fn frame_period(&self) -> Option<Duration> {
        self.period
    }

    fn next_frame(
        &mut self,
        latest: Option<&RobotState>,
        now_ns: u64,
    ) -> Result<FeatureFrame, SourceError> {
        let got = {
            let _span = debug_span!("capture", source = self.name).entered();
            let mut got = self.read()?;
            if !got && !self.live && self.looping {
                self.capture
                    .set(videoio::CAP_PROP_POS_FRAMES, 0.0)
                    .map_err(|e| SourceError::Device(format!("rewind: {e}")))?;
                got = self.read()?;
            }
            got
        };
        // A live device stamps the frame when read returns; a file frame when it is replayed.
        let capture_ns = if self.live {
            ipc_types::ipc::monotonic_ns()
        } else {
            now_ns
        };
        if !got {
            return Err(if self.live {
                SourceError::Device("the device returned no frame".into())
            } else {
                SourceError::EndOfStream
            });
        }
        self.pipeline.frame(&self.frame, capture_ns, latest)
    }

    fn pipeline(&self) -> Option<&ImagePipeline> {
        Some(&self.pipeline)
    }

    fn pipeline_mut(&mut self) -> Option<&mut ImagePipeline> {
        Some(&mut self.pipeline)
    }
}
