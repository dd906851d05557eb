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
use iceoryx2::sample_mut_uninit::SampleMutUninit;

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

/// Sample addresses whose pixel memory [`ImageSender`] has initialised (see
/// [`ImageSender::loan`]); more than the pool holds (publisher loan + subscribers' buffers).
const KNOWN_SAMPLES: usize = 64;

/// The publishing end of the image stream.
pub struct ImageSender {
    seq: core::cell::Cell<u64>,
    ports: IoxSender<Svc, CameraImage>,
    /// Samples whose pixels were zeroed once: a later loan of one finds its bytes initialised
    /// (by that zeroing or the images written since), so they can be lent as `&mut [u8]`.
    known: core::cell::RefCell<([usize; KNOWN_SAMPLES], usize)>,
}

/// A loaned image sample: the camera writes the image into [`ImageLoan::pixels_mut`] (the
/// shared memory subscribers will read), then [`ImageSender::send`]s it.
pub struct ImageLoan {
    sample: SampleMutUninit<Svc, MaybeUninit<CameraImage>, ()>,
}

impl ImageLoan {
    /// The sample's pixel memory, [`IMAGE_MAX_BYTES`] bytes; an image of `meta` takes its
    /// first `meta.bytes()`. It holds whatever an earlier image left there.
    pub fn pixels_mut(&mut self) -> &mut [u8] {
        let p: *mut CameraImage = self.sample.payload_mut().as_mut_ptr();
        // SAFETY: the payload is ours until sent; its pixel bytes are initialised (zeroed by
        // `ImageSender::loan` the first time this sample was lent, written only with bytes
        // since), and the slice borrows `self` mutably, so nothing else touches them.
        unsafe {
            core::slice::from_raw_parts_mut(
                core::ptr::addr_of_mut!((*p).pixels).cast::<u8>(),
                IMAGE_MAX_BYTES,
            )
        }
    }
}

impl ImageSender {
    pub fn open(node: &Node) -> Result<Self, IpcError> {
        let node = node.iceoryx2().ok_or_else(|| no_iceoryx2(&CAMERA_IMAGE))?;
        Ok(Self {
            seq: core::cell::Cell::new(0),
            // One image is written at a time.
            ports: IoxSender::open(node, &CAMERA_IMAGE, Some(1))?,
            known: core::cell::RefCell::new(([0; KNOWN_SAMPLES], 0)),
        })
    }

    fn send_err(reason: String) -> IpcError {
        IpcError::Send {
            service: CAMERA_IMAGE.name,
            reason,
        }
    }

    /// Loans a sample for the next image (one at a time: drop or send the last one first).
    /// The first loan of each pool sample zeroes its pixels (2 MB, once per sample: at
    /// start-up), so that every loan lends initialised bytes without writing them.
    ///
    /// Allocation-free apart from iceoryx2's one small block per loan (attributed to the
    /// publish, see [`crate::alloc`]).
    pub fn loan(&self) -> Result<ImageLoan, IpcError> {
        let mut sample = crate::alloc::attribute_publish(|| self.ports.publisher.loan_uninit())
            .map_err(|e| Self::send_err(format!("{e:?}")))?;
        let p: *mut CameraImage = sample.payload_mut().as_mut_ptr();
        let addr = p as usize;
        let mut known = self.known.borrow_mut();
        let (list, n) = &mut *known;
        if !list[..*n].contains(&addr) {
            // SAFETY: `p` points to the loaned payload, ours for writes until sent; the
            // pixels are written as bytes through a raw pointer (no reference to uninitialised
            // memory is made).
            unsafe { core::ptr::addr_of_mut!((*p).pixels).write_bytes(0, 1) };
            if *n < KNOWN_SAMPLES {
                list[*n] = addr;
                *n += 1;
            }
        }
        Ok(ImageLoan { sample })
    }

    /// Publishes a loaned sample whose first `meta.bytes()` pixel bytes hold the image (the
    /// rest of the pixels are zeroed) and notifies. Returns the image's `header.seq`.
    pub fn send(&self, mut loan: ImageLoan, meta: &ImageMeta) -> Result<u64, IpcError> {
        let Some(n) = meta.bytes() else {
            return Err(Self::send_err(format!(
                "{}×{} (stride {}) does not fit the image stream's {IMAGE_MAX_BYTES} bytes",
                meta.width, meta.height, meta.stride
            )));
        };
        loan.pixels_mut()[n..].fill(0);
        let seq = self.seq.get() + 1;
        let header = Header {
            seq,
            stamp_ns: crate::ipc::monotonic_ns(),
        };
        let mut sample = loan.sample;
        let p: *mut CameraImage = sample.payload_mut().as_mut_ptr();
        // SAFETY: `p` points to the loaned payload, ours until sent; fields are written through
        // raw pointers (no reference to uninitialised memory). After these writes every field
        // is initialised, and so is every pixel byte (see `ImageLoan::pixels_mut`), which is
        // what `assume_init` requires.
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
        sample
            .send()
            .map_err(|e| Self::send_err(format!("{e:?}")))?;
        self.seq.set(seq);
        self.ports
            .notifier
            .notify()
            .map_err(|e| Self::send_err(format!("{e:?}")))?;
        Ok(seq)
    }

    /// [`ImageSender::loan`], `fill` writes the image's `meta.bytes()` bytes in place (and
    /// returns how many it wrote: all of them, or the image is refused), then
    /// [`ImageSender::send`].
    pub fn publish(
        &self,
        meta: &ImageMeta,
        fill: impl FnOnce(&mut [u8]) -> usize,
    ) -> Result<u64, IpcError> {
        let Some(n) = meta.bytes() else {
            return Err(Self::send_err(format!(
                "{}×{} (stride {}) does not fit the image stream's {IMAGE_MAX_BYTES} bytes",
                meta.width, meta.height, meta.stride
            )));
        };
        let mut loan = self.loan()?;
        let written = fill(&mut loan.pixels_mut()[..n]);
        if written != n {
            return Err(Self::send_err(format!(
                "the image filled {written} of {n} bytes"
            )));
        }
        self.send(loan, meta)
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
