//! `genicam`: GigE Vision / USB3 Vision cameras through Aravis (cargo feature `genicam`,
//! Debian `libaravis-dev` 0.8). The camera runs in continuous acquisition with a small pool
//! of buffers; each `next_frame` takes the newest completed buffer (older ones are returned
//! to the pool, so a frame is never older than the call) and runs the detector on it in
//! place (with `[image_stream]`: on its one copy in the loaned sample). Only `Mono8` is accepted (`PixelFormat` is set to it at start).
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use std::time::Duration;

use aravis::prelude::*;
use aravis::{Buffer, BufferStatus, Camera, PixelFormat, Stream};
use ipc_types::{FeatureFrame, RobotState};
use tracing::{debug_span, info, warn};

use super::ImagePipeline;
use crate::source::{FrameSource, SourceError};

/// Buffers in the acquisition pool.
const BUFFERS: usize = 4;

#[derive(Debug, Clone, PartialEq)]
pub struct GenicamConfig {
    /// Aravis camera id (`arv-tool-0.8` lists them); `None` = the first camera found.
    pub camera: Option<String>,
    pub exposure_us: Option<f64>,
    pub gain_db: Option<f64>,
    /// Region of interest size (offset 0, 0); `None` keeps the camera's.
    pub width_px: Option<u32>,
    pub height_px: Option<u32>,
    /// Longest wait for a frame.
    pub timeout: Duration,
    /// Enable Aravis's "Fake" interface (its simulated camera, id `Fake_1`), for commissioning
    /// and tests without hardware.
    pub fake_interface: bool,
}

/// Makes Aravis's "Fake" interface (its simulated camera, id `Fake_1`) visible.
pub fn enable_fake_interface() {
    // SAFETY: a static NUL-terminated string; arv_enable_interface only reads it.
    unsafe { aravis_sys::arv_enable_interface(c"Fake".as_ptr()) }
}

/// The Aravis source.
pub struct GenICam {
    camera: Camera,
    stream: Stream,
    pipeline: ImagePipeline,
    timeout_us: u64,
}

ipc_types::debug_fields!(GenICam { timeout_us });

fn dev(what: &str) -> impl FnOnce(aravis::glib::Error) -> SourceError + '_ {
    move |e| SourceError::Device(format!("{what}: {e}"))
}

impl GenICam {
    pub fn open(config: &GenicamConfig, pipeline: ImagePipeline) -> Result<Self, SourceError> {
        if config.fake_interface {
            enable_fake_interface();
        }
        let camera = Camera::new(config.camera.as_deref()).map_err(dev("opening the camera"))?;
        let model = camera
            .model_name()
            .map(|s| s.to_string())
            .unwrap_or_default();
        camera
            .set_pixel_format(PixelFormat::MONO_8)
            .map_err(dev("setting PixelFormat Mono8"))?;
        if let Some(us) = config.exposure_us {
            camera
                .set_exposure_time(us)
                .map_err(dev("setting the exposure"))?;
        }
        if let Some(db) = config.gain_db {
            camera.set_gain(db).map_err(dev("setting the gain"))?;
        }
        if config.width_px.is_some() || config.height_px.is_some() {
            let (_, _, w0, h0) = camera.region().map_err(dev("reading the region"))?;
            let w = config.width_px.map_or(w0, |w| w as i32);
            let h = config.height_px.map_or(h0, |h| h as i32);
            camera
                .set_region(0, 0, w, h)
                .map_err(dev("setting the region"))?;
        }
        let (_, _, w, h) = camera.region().map_err(dev("reading the region"))?;
        let payload = camera.payload().map_err(dev("reading the payload size"))?;
        let stream = camera.create_stream().map_err(dev("creating the stream"))?;
        for _ in 0..BUFFERS {
            stream.push_buffer(Buffer::new_allocate(payload as usize));
        }
        camera
            .start_acquisition()
            .map_err(dev("starting the acquisition"))?;
        let i = pipeline.intrinsics();
        if i64::from(w) != i64::from(i.width) || i64::from(h) != i64::from(i.height) {
            warn!(
                width = w,
                height = h,
                intrinsics_width = i.width,
                intrinsics_height = i.height,
                "camera region differs from the intrinsics: every frame will be refused"
            );
        }
        info!(camera = ?config.camera, model, width = w, height = h, payload, "GenICam camera acquiring");
        Ok(Self {
            camera,
            stream,
            pipeline,
            timeout_us: config.timeout.as_micros().min(u128::from(u64::MAX)) as u64,
        })
    }

    /// The newest completed buffer, waiting up to the timeout for one.
    fn newest(&mut self) -> Result<Buffer, SourceError> {
        let mut newest = self
            .stream
            .timeout_pop_buffer(self.timeout_us)
            .ok_or_else(|| SourceError::Device("no frame within the timeout".into()))?;
        while let Some(b) = self.stream.try_pop_buffer() {
            self.stream.push_buffer(std::mem::replace(&mut newest, b));
        }
        Ok(newest)
    }

    /// The Mono8 image of a completed buffer: its width, height and bytes (Aravis's memory,
    /// valid until the buffer is pushed back).
    fn mono8(b: &Buffer) -> Result<(i32, i32, &[u8]), SourceError> {
        if b.status() != BufferStatus::Success {
            return Err(SourceError::Decode(format!(
                "buffer status {:?}",
                b.status()
            )));
        }
        if b.image_pixel_format() != PixelFormat::MONO_8 {
            return Err(SourceError::Decode(format!(
                "pixel format {:#x}, need Mono8",
                b.image_pixel_format().raw()
            )));
        }
        let (w, h) = (b.image_width(), b.image_height());
        let (ptr, len) = b.data();
        let need = (w.max(0) as usize) * (h.max(0) as usize);
        if ptr.is_null() || w <= 0 || h <= 0 || len < need {
            return Err(SourceError::Decode(format!(
                "buffer of {len} bytes for a {w}x{h} image"
            )));
        }
        // SAFETY: Aravis owns `len` readable bytes at `ptr` while the buffer is popped; the
        // slice borrows `b`, which is pushed back only after its last use.
        let data = unsafe { std::slice::from_raw_parts(ptr.cast_const(), need) };
        Ok((w, h, data))
    }
}

impl Drop for GenICam {
    fn drop(&mut self) {
        if let Err(e) = self.camera.stop_acquisition() {
            warn!("stopping the acquisition: {e}");
        }
    }
}

impl FrameSource for GenICam {
    fn name(&self) -> &'static str {
        "genicam"
    }

    fn next_frame(
        &mut self,
        latest: Option<&RobotState>,
        _now_ns: u64,
    ) -> Result<FeatureFrame, SourceError> {
        let (buffer, capture_ns) = {
            let _span = debug_span!("capture", source = "genicam").entered();
            let b = self.newest()?;
            (b, ipc_types::ipc::monotonic_ns())
        };
        // Detected in Aravis's buffer; with an image sink, copied once into its memory first
        // (Aravis fills its own buffers, asynchronously: see docs/INTERFACE.md).
        let frame = Self::mono8(&buffer).and_then(|(w, h, data)| {
            let size = (w as usize, h as usize);
            self.pipeline.frame_gray(size, data, capture_ns, latest)
        });
        self.stream.push_buffer(buffer);
        frame
    }

    fn pipeline(&self) -> Option<&ImagePipeline> {
        Some(&self.pipeline)
    }

    fn pipeline_mut(&mut self) -> Option<&mut ImagePipeline> {
        Some(&mut self.pipeline)
    }
}
