//! `[image_stream]`: vs-camera publishes every captured grey image on the image stream
//! (`ipc_types::image`, service `vservo/camera_image`) for viewers and vs-record.
//!
//! Per frame the source asks [`ImageOut`] for memory before capturing: a loaned shared-memory
//! sample. It captures the image into it and the detector runs on it there; once the
//! FeatureFrame is published, the daemon has the sample sent (IPC copies nothing; the
//! subscribers read it in place). Copies left: sim-image renders straight into the sample
//! (none); `files` and `video` decode into OpenCV's buffer, then copy (or convert to grey)
//! once into the sample (the decoder's, not IPC's); `genicam` copies once from the Aravis
//! buffer (Aravis fills its own buffers asynchronously, not loaned ones).
//!
//! Steady state allocation-free: the loan comes from the shared-memory pool, a failure is
//! counted (and logged the first time and with the camera's counters, never per frame).

use ipc_types::image::{ImageLoan, ImageMeta, ImageSender};
use ipc_types::msg::IMAGE_MAX_BYTES;
use tracing::warn;

use crate::source::ImageSink;

/// The camera's publisher of the image stream.
pub struct ImageOut {
    sender: ImageSender,
    session_ns: u64,
    /// The sample lent to the source, its image size, and its capture stamp once filled.
    loan: Option<ImageLoan>,
    size: (u32, u32),
    filled: Option<u64>,
    /// Images published, and not published (too large, a full pool, a failed send).
    pub published: std::rc::Rc<core::cell::Cell<u64>>,
    pub failed: std::rc::Rc<core::cell::Cell<u64>>,
}

impl ImageOut {
    pub fn new(sender: ImageSender, session_ns: u64) -> Self {
        Self {
            sender,
            session_ns,
            loan: None,
            size: (0, 0),
            filled: None,
            published: std::rc::Rc::default(),
            failed: std::rc::Rc::default(),
        }
    }

    fn fail(&self, e: &dyn std::fmt::Display) {
        let n = self.failed.get() + 1;
        self.failed.set(n);
        if n == 1 {
            warn!("image stream: an image was not published: {e}");
        }
    }

    /// Sends the filled sample.
    fn send(&mut self) -> Result<(), String> {
        let (Some(loan), Some(capture_ns)) = (self.loan.take(), self.filled.take()) else {
            return Err("no filled image to send".into());
        };
        let (width, height) = self.size;
        let meta = ImageMeta {
            session_ns: self.session_ns,
            capture_ns,
            width,
            height,
            stride: width,
        };
        self.sender
            .send(loan, &meta)
            .map(|_| ())
            .map_err(|e| e.to_string())
    }
}

impl ImageSink for ImageOut {
    fn buffer(&mut self, width: u32, height: u32) -> Option<&mut [u8]> {
        let n = (width as usize).checked_mul(height as usize)?;
        if n == 0 || n > IMAGE_MAX_BYTES {
            self.fail(&format_args!(
                "{width}×{height} does not fit the image stream's {IMAGE_MAX_BYTES} bytes"
            ));
            return None;
        }
        // A sample filled but never sent (its frame was not published) is dropped: the image
        // stream carries only images whose frame went out. One not filled (the capture
        // failed) is lent again.
        if self.filled.take().is_some() {
            self.loan = None;
        }
        if self.loan.is_none() {
            match self.sender.loan() {
                Ok(loan) => self.loan = Some(loan),
                Err(e) => {
                    self.fail(&e);
                    return None;
                }
            }
        }
        self.size = (width, height);
        self.loan.as_mut().map(|l| &mut l.pixels_mut()[..n])
    }

    fn filled(&mut self, capture_ns: u64) {
        if self.loan.is_some() {
            self.filled = Some(capture_ns);
        }
    }

    fn frame_published(&mut self) {
        if self.filled.is_none() {
            // This frame's image was not captured into a sample (no loan): counted then.
            return;
        }
        match self.send() {
            Ok(()) => self.published.set(self.published.get() + 1),
            Err(e) => self.fail(&e),
        }
    }
}
