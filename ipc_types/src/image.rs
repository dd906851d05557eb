//! The camera image stream ([`crate::services::CAMERA_IMAGE`], [`CameraImage`]): a ~2 MB grey
//! image per frame, written by the publisher straight into a loaned iceoryx2 sample and read by
//! subscribers in place, so IPC copies nothing. Only the iceoryx2 transport carries it (a UDS
//! datagram holds 4 kB).
//!
//! Like every stream, a publish-subscribe service plus an event service of the same name: the
//! sender notifies once per published image, a receiver's listener is what a
//! [`crate::wait::Waiter`] waits on.
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use core::mem::MaybeUninit;
use std::os::fd::BorrowedFd;

use iceoryx2::prelude::*;

use crate::ipc::{IoxReceiver, IoxSender, IpcError, Node, Svc};
use crate::msg::{CameraImage, Header, IMAGE_MAX_BYTES, ImageEncoding};
use crate::services::{CAMERA_IMAGE, StreamSpec};

/// What a published image says about itself (the pixels are written in place).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageMeta {
    pub session_ns: u64,
    pub capture_ns: u64,
    pub width: u32,
    pub height: u32,
    pub stride: u32,
}

impl ImageMeta {
    /// Bytes of the image (`stride × height`), if they fit a [`CameraImage`] and a row fits
    /// its stride.
    pub fn bytes(&self) -> Option<usize> {
        let n = (self.stride as usize).checked_mul(self.height as usize)?;
        (n <= IMAGE_MAX_BYTES && self.width <= self.stride && self.width > 0).then_some(n)
    }
}

fn no_iceoryx2(spec: &StreamSpec) -> IpcError {
    IpcError::Service {
        op: "opening",
        service: spec.name,
        reason: "the image stream needs the iceoryx2 transport with [ipc] event = \"socket\""
            .into(),
    }
}

/// The publishing end of the image stream.
pub struct ImageSender {
    seq: core::cell::Cell<u64>,
    ports: IoxSender<Svc, CameraImage>,
}

impl ImageSender {
    pub fn open(node: &Node) -> Result<Self, IpcError> {
        let node = node.iceoryx2().ok_or_else(|| no_iceoryx2(&CAMERA_IMAGE))?;
        Ok(Self {
            seq: core::cell::Cell::new(0),
            // One image is written at a time.
            ports: IoxSender::open(node, &CAMERA_IMAGE, Some(1))?,
        })
    }

    /// Loans a sample, lets `fill` write the image's `meta.bytes()` bytes into it in place
    /// (it must write every one of them and returns how many it wrote; the rest of the sample
    /// is zeroed), then publishes it and notifies. Returns the image's `header.seq`.
    ///
    /// Allocation-free apart from iceoryx2's one small block per loan (the loan is attributed
    /// to the publish, see [`crate::alloc`]).
    pub fn publish(
        &self,
        meta: &ImageMeta,
        fill: impl FnOnce(&mut [MaybeUninit<u8>]) -> usize,
    ) -> Result<u64, IpcError> {
        let name = CAMERA_IMAGE.name;
        let send_err = |e: String| IpcError::Send {
            service: name,
            reason: e,
        };
        let Some(n) = meta.bytes() else {
            return Err(send_err(format!(
                "{}×{} (stride {}) does not fit the image stream's {IMAGE_MAX_BYTES} bytes",
                meta.width, meta.height, meta.stride
            )));
        };
        let mut sample = crate::alloc::attribute_publish(|| self.ports.publisher.loan_uninit())
            .map_err(|e| send_err(format!("{e:?}")))?;
        let p: *mut CameraImage = sample.payload_mut().as_mut_ptr();
        // SAFETY: `p` points to the loaned sample's payload, valid and exclusively ours for
        // writes until it is sent; fields are written through raw pointers (no reference to
        // uninitialised memory), and the pixels as `MaybeUninit<u8>`, which may be uninit.
        let pixels: &mut [MaybeUninit<u8>] = unsafe {
            core::slice::from_raw_parts_mut(
                core::ptr::addr_of_mut!((*p).pixels).cast::<MaybeUninit<u8>>(),
                IMAGE_MAX_BYTES,
            )
        };
        let written = fill(&mut pixels[..n]);
        if written != n {
            return Err(send_err(format!("the image filled {written} of {n} bytes")));
        }
        for b in &mut pixels[n..] {
            b.write(0);
        }
        let seq = self.seq.get() + 1;
        let header = Header {
            seq,
            stamp_ns: crate::ipc::monotonic_ns(),
        };
        // SAFETY: as above; after these writes every field and every byte of the payload is
        // initialised (pixels: `fill` wrote the first `n`, the loop the rest), which is what
        // `assume_init` requires.
        let sample = unsafe {
            core::ptr::addr_of_mut!((*p).header).write(header);
            core::ptr::addr_of_mut!((*p).session_ns).write(meta.session_ns);
            core::ptr::addr_of_mut!((*p).capture_ns).write(meta.capture_ns);
            core::ptr::addr_of_mut!((*p).reserved).write(0);
            core::ptr::addr_of_mut!((*p).width).write(meta.width);
            core::ptr::addr_of_mut!((*p).height).write(meta.height);
            core::ptr::addr_of_mut!((*p).stride).write(meta.stride);
            core::ptr::addr_of_mut!((*p).encoding).write(ImageEncoding::Mono8.as_u8());
            // The wire padding, zeroed like every other byte.
            #[allow(clippy::used_underscore_binding)]
            {
                core::ptr::addr_of_mut!((*p)._pad).write([0; 3]);
                core::ptr::addr_of_mut!((*p)._pad_end).write([0; 4]);
            }
            sample.assume_init()
        };
        sample.send().map_err(|e| send_err(format!("{e:?}")))?;
        self.seq.set(seq);
        self.ports
            .notifier
            .notify()
            .map_err(|e| send_err(format!("{e:?}")))?;
        Ok(seq)
    }
}

/// The receiving end of the image stream.
pub struct ImageReceiver {
    ports: IoxReceiver<Svc, CameraImage>,
}

impl ImageReceiver {
    pub fn open(node: &Node) -> Result<Self, IpcError> {
        let node = node.iceoryx2().ok_or_else(|| no_iceoryx2(&CAMERA_IMAGE))?;
        Ok(Self {
            ports: IoxReceiver::open(node, &CAMERA_IMAGE)?,
        })
    }

    /// What a [`crate::wait::Waiter`] waits on.
    pub fn fd(&self) -> BorrowedFd<'_> {
        // SAFETY: the listener's descriptor stays open while `self` lives, which bounds the
        // returned borrow.
        unsafe { BorrowedFd::borrow_raw(self.ports.listener.file_descriptor().native_handle()) }
    }

    /// Consumes pending notifications and hands every queued image, oldest first and in
    /// place (in shared memory, not copied), to `f`. Returns how many there were.
    pub fn drain(&self, f: impl FnMut(&CameraImage)) -> Result<usize, IpcError> {
        Ok(self.ports.drain(CAMERA_IMAGE.name, f)?.0)
    }

    /// Blocks until a notification arrives or `timeout` passes (for tools and benches; the
    /// daemons wait with a [`crate::wait::Waiter`]).
    pub fn wait(&self, timeout: core::time::Duration) -> Result<(), IpcError> {
        self.ports
            .listener
            .timed_wait(|_| {}, timeout)
            .map(|_| ())
            .map_err(|e| IpcError::Receive {
                service: CAMERA_IMAGE.name,
                reason: format!("{e:?}"),
            })
    }
}
