//! `files`: a directory or glob of images replayed as a camera (commissioning, regression runs
//! on recorded frames). Images are read in name order; one that fails to decode is reported
//! (`SourceError::Decode`, counted by the daemon) and skipped on the next call.

use std::path::{Path, PathBuf};
use std::time::Duration;

use ipc_types::{FeatureFrame, RobotState};
use opencv::imgcodecs;
use tracing::debug_span;

use super::ImagePipeline;
use crate::source::{FrameSource, SourceError};

/// File extensions a directory listing picks up (case-insensitive).
pub const IMAGE_EXTENSIONS: [&str; 9] = [
    "png", "jpg", "jpeg", "bmp", "tif", "tiff", "pgm", "ppm", "pnm",
];

/// The images of `spec`: every image file (by extension) in a directory, or the files a glob
/// pattern matches; sorted by path. An empty result is an error (so is a bad pattern).
pub fn list_images(spec: &str) -> Result<Vec<PathBuf>, String> {
    let path = Path::new(spec);
    let mut out: Vec<PathBuf> = if path.is_dir() {
        std::fs::read_dir(path)
            .map_err(|e| format!("cannot list {spec}: {e}"))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_file()
                    && p.extension().and_then(|x| x.to_str()).is_some_and(|x| {
                        IMAGE_EXTENSIONS.contains(&x.to_ascii_lowercase().as_str())
                    })
            })
            .collect()
    } else {
        glob::glob(spec)
            .map_err(|e| format!("bad glob pattern {spec:?}: {e}"))?
            .filter_map(Result::ok)
            .filter(|p| p.is_file())
            .collect()
    };
    out.sort();
    if out.is_empty() {
        return Err(format!("no image files match {spec:?}"));
    }
    Ok(out)
}

/// The replayed image list.
#[derive(Debug, Clone, PartialEq)]
pub struct FilesConfig {
    pub paths: Vec<PathBuf>,
    /// Replay rate (frames per second) in `trigger.mode = "rate"`.
    pub rate_hz: f64,
    /// Start again after the last image; otherwise the source ends (`EndOfStream`).
    pub looping: bool,
}

/// The replaying source.
#[derive(Debug)]
pub struct Files {
    config: FilesConfig,
    pipeline: ImagePipeline,
    next: usize,
}

impl Files {
    pub fn new(config: FilesConfig, pipeline: ImagePipeline) -> Self {
        Self {
            config,
            pipeline,
            next: 0,
        }
    }
}

impl FrameSource for Files {
    fn name(&self) -> &'static str {
        "files"
    }

    fn frame_period(&self) -> Option<Duration> {
        Some(Duration::from_secs_f64(1.0 / self.config.rate_hz))
    }

    fn next_frame(
        &mut self,
        latest: Option<&RobotState>,
        now_ns: u64,
    ) -> Result<FeatureFrame, SourceError> {
        if self.next >= self.config.paths.len() {
            if !self.config.looping || self.config.paths.is_empty() {
                return Err(SourceError::EndOfStream);
            }
            self.next = 0;
        }
        let path = &self.config.paths[self.next];
        self.next += 1;
        let image = {
            let _span = debug_span!("capture", source = "files").entered();
            imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE)
                .map_err(|e| SourceError::Decode(format!("{}: {e}", path.display())))?
        };
        if opencv::core::MatTraitConst::empty(&image) {
            return Err(SourceError::Decode(format!(
                "{}: cannot read or decode the image",
                path.display()
            )));
        }
        self.pipeline
            .frame(&image, now_ns, latest)
            .map_err(|e| match e {
                SourceError::Decode(m) => SourceError::Decode(format!("{}: {m}", path.display())),
                other => other,
            })
    }

    fn pipeline(&self) -> Option<&ImagePipeline> {
        Some(&self.pipeline)
    }

    fn pipeline_mut(&mut self) -> Option<&mut ImagePipeline> {
        Some(&mut self.pipeline)
    }
}
