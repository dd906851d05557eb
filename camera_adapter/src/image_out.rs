//! `[image_stream]`: vs-camera publishes every captured grey image on the image stream
//! (`ipc_types::image`, service `vservo/camera_image`) for viewers and vs-record. The image the
//! detector ran on is written once, row by row, straight into a loaned shared-memory sample
//! (no intermediate buffer; IPC copies nothing after that); the subscribers read it in place.
//! That write is the one copy left after capture: the sources capture into buffers of their
//! own (the renderer's, OpenCV's, Aravis's).
//!
//! Steady state allocation-free: the loan comes from the shared-memory pool, the image is
//! borrowed from the source, a failure is counted (and logged the first time and with the
//! camera's counters, never per frame).

use core::mem::MaybeUninit;

use ipc_types::image::{ImageMeta, ImageSender};
use opencv::core::{CV_8UC1, Mat, MatTraitConst};
use opencv::prelude::MatTraitConstManual;
use tracing::warn;

use crate::source::ImageSink;

/// The camera's publisher of the image stream.
pub struct ImageOut {
    sender: ImageSender,
    session_ns: u64,
    /// Images published, and not published (a wrong type or size, a full pool).
    pub published: std::rc::Rc<core::cell::Cell<u64>>,
    pub failed: std::rc::Rc<core::cell::Cell<u64>>,
}

impl ImageOut {
    pub fn new(sender: ImageSender, session_ns: u64) -> Self {
        Self {
            sender,
            session_ns,
            published: std::rc::Rc::default(),
            failed: std::rc::Rc::default(),
        }
    }

    fn publish(&self, grey: &Mat, capture_ns: u64) -> Result<(), String> {
        if grey.typ() != CV_8UC1 {
            return Err(format!("pixel type {} is not 8-bit grey", grey.typ()));
        }
        let (rows, cols) = (grey.rows(), grey.cols());
        let (Ok(height), Ok(width)) = (u32::try_from(rows), u32::try_from(cols)) else {
            return Err("an empty image".into());
        };
        let meta = ImageMeta {
            session_ns: self.session_ns,
            capture_ns,
            width,
            height,
            stride: width,
        };
        let w = width as usize;
        let mut row_err = None;
        self.sender
            .publish(&meta, |dst: &mut [MaybeUninit<u8>]| {
                // Row by row: a Mat's rows may be padded; the stream's are packed.
                for (r, out) in dst.chunks_exact_mut(w).enumerate() {
                    let row = i32::try_from(r)
                        .ok()
                        .and_then(|r| grey.at_row::<u8>(r).ok());
                    let Some(src) = row.filter(|s| s.len() == w) else {
                        row_err = Some(r);
                        return 0;
                    };
                    out.write_copy_of_slice(src);
                }
                dst.len()
            })
            .map_err(|e| match row_err {
                Some(r) => format!("row {r} of the image is unreadable"),
                None => e.to_string(),
            })?;
        Ok(())
    }
}

impl ImageSink for ImageOut {
    fn image(&mut self, grey: &Mat, capture_ns: u64) {
        match self.publish(grey, capture_ns) {
            Ok(()) => self.published.set(self.published.get() + 1),
            Err(e) => {
                let n = self.failed.get() + 1;
                self.failed.set(n);
                if n == 1 {
                    warn!("image stream: an image was not published: {e}");
                }
            }
        }
    }
}
