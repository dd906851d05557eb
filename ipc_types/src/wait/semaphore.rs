//! The Waiter's semaphore path (`[ipc] event = "semaphore"`): a semaphore listener has no file
//! descriptor, so it cannot join the epoll set. The loop sleeps directly on the semaphore of
//! its anticipated stream (the frames at the controller, the commands at the robot): one futex
//! wake on the hot path. Everything else is watched by helper threads that post a bit into
//! [`Shared::pending`] and then ring the loop: the epoll thread (timers, deadline, signals)
//! and one thread per other semaphore stream, each blocked on a listener of its own. The ring
//! is a notification with [`RING_EVENT_ID`] to the loop's own listener only
//! (`notify_single_listener`), so no other process is woken by it. Without an anticipated
//! semaphore stream (vs-camera, vs-record) the loop stays in epoll and the stream threads ring
//! an eventfd in the set instead.
//!
//! Lost wake-ups cannot happen: a helper sets its bit before it rings, and the loop takes the
//! bits after it consumed the ring, so a bit set after the take comes with a ring still
//! pending on the semaphore (or the eventfd).

use std::os::fd::OwnedFd;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::{ListenerKey, Notifier};
use iceoryx2::prelude::{CallbackProgression, EventId};
use iceoryx2::service::port_factory::event;

use crate::ipc::{IpcError, RING_EVENT_ID, STOP_EVENT_ID, SemSvc};

/// `pending` bits beyond the tokens.
pub(super) const SIGNAL_BIT: u64 = 1 << 62;
pub(super) const DEADLINE_BIT: u64 = 1 << 61;
pub(super) const FAILED_BIT: u64 = 1 << 60;

pub(super) fn token_bit(token: usize) -> u64 {
    1 << token
}

/// What the helper threads and the loop share.
pub(super) struct Shared {
    /// Sources found ready by a helper and not yet taken by the loop.
    pub pending: AtomicU64,
    /// Timer expirations read by the epoll helper, per token, not yet taken.
    pub expirations: [AtomicU64; super::MAX_SOURCES],
    pub stop: AtomicBool,
}

impl Shared {
    pub fn new() -> Self {
        Self {
            pending: AtomicU64::new(0),
            expirations: [const { AtomicU64::new(0) }; super::MAX_SOURCES],
            stop: AtomicBool::new(false),
        }
    }
}

/// How a helper wakes the loop. One per Waiter, behind an Arc: its size does not matter.
#[allow(clippy::large_enum_variant)]
pub(super) enum Bell {
    /// A notification to the loop's own listener of its anticipated stream.
    Ring {
        notifier: Notifier<SemSvc>,
        key: ListenerKey,
    },
    /// An eventfd in the loop's epoll set.
    EventFd(OwnedFd),
}

impl Bell {
    pub fn ring(&self) {
        match self {
            Bell::Ring { notifier, key } => {
                if let Err(e) = notifier
                    .notify_single_listener_with_custom_event_id(key, EventId::new(RING_EVENT_ID))
                {
                    tracing::error!("waking the event loop failed: {e:?}");
                }
            }
            Bell::EventFd(fd) => {
                // A full counter (never, at 2^64 - 1) still leaves the fd readable.
                let _ = rustix::io::write(fd, &1u64.to_ne_bytes());
            }
        }
    }
}

/// A semaphore stream added to a Waiter: a listener of the Waiter's own on its event service,
/// and a notifier there to reach that listener alone (to ring it, or to stop its thread).
pub(super) struct SemSource {
    pub token: usize,
    pub name: &'static str,
    pub listener: Listener<SemSvc>,
    pub notifier: Notifier<SemSvc>,
    pub key: ListenerKey,
}

fn sem_error(what: &str, name: &str, e: impl std::fmt::Debug) -> IpcError {
    IpcError::Wait {
        reason: format!("{what} `{name}`: {e:?}"),
    }
}

impl SemSource {
    pub fn new(
        token: usize,
        name: &'static str,
        ev: &event::PortFactory<SemSvc>,
    ) -> Result<Self, IpcError> {
        let listener = ev
            .listener_builder()
            .create()
            .map_err(|e| sem_error("creating a wait listener on", name, e))?;
        // Created after the listener, so it is connected to it.
        let notifier = ev
            .notifier_builder()
            .create()
            .map_err(|e| sem_error("creating a wake notifier on", name, e))?;
        let id = listener.id();
        let mut key = None;
        notifier.for_each_listener(|m, details| {
            if details.listener_id == id {
                key = Some(m.listener_key());
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        });
        let key = key.ok_or_else(|| sem_error("finding the wait listener of", name, "absent"))?;
        Ok(Self {
            token,
            name,
            listener,
            notifier,
            key,
        })
    }
}

/// A running stream thread: what stops it.
pub(super) struct StreamThread {
    pub notifier: Notifier<SemSvc>,
    pub key: ListenerKey,
    pub handle: JoinHandle<()>,
}

/// Starts the thread of a semaphore stream the loop does not sleep on.
pub(super) fn spawn_stream(
    src: SemSource,
    shared: Arc<Shared>,
    bell: Arc<Bell>,
) -> Result<StreamThread, IpcError> {
    let SemSource {
        token,
        name,
        listener,
        notifier,
        key,
    } = src;
    let handle = std::thread::Builder::new()
        .name("vs-wait-stream".into())
        .spawn(move || {
            loop {
                let mut woke = false;
                match listener.blocking_wait(|a| woke |= a.id.as_value() != STOP_EVENT_ID) {
                    Ok(_) => {}
                    Err(ListenerWaitError::InterruptSignal) => continue,
                    Err(e) => {
                        tracing::error!(stream = name, "waiting on the stream failed: {e:?}");
                        shared.pending.fetch_or(FAILED_BIT, Ordering::SeqCst);
                        bell.ring();
                        return;
                    }
                }
                if shared.stop.load(Ordering::SeqCst) {
                    return;
                }
                if woke {
                    shared.pending.fetch_or(token_bit(token), Ordering::SeqCst);
                    bell.ring();
                }
            }
        })
        .map_err(|e| sem_error("starting the wait thread of", name, e))?;
    Ok(StreamThread {
        notifier,
        key,
        handle,
    })
}

impl StreamThread {
    pub fn stop(self) {
        let woken = self
            .notifier
            .notify_single_listener_with_custom_event_id(&self.key, EventId::new(STOP_EVENT_ID));
        // Without the wake-up the thread would never return: leave it to the process's exit.
        match woken {
            Ok(()) => {
                let _ = self.handle.join();
            }
            Err(e) => tracing::warn!("cannot stop a stream's wait thread: {e:?}"),
        }
    }
}

/// The descriptors the epoll helper serves (duplicates of the Waiter's).
pub(super) struct EpollHelper {
    pub epoll: OwnedFd,
    pub timers: [Option<OwnedFd>; super::MAX_SOURCES],
    pub signals: std::os::unix::net::UnixStream,
    pub deadline: OwnedFd,
    pub stop: OwnedFd,
}

/// epoll user data of the helper's stop eventfd.
pub(super) const STOP_DATA: u64 = u64::MAX - 2;

/// Starts the epoll helper of a Waiter whose loop sleeps on a semaphore.
pub(super) fn spawn_epoll(
    h: EpollHelper,
    shared: Arc<Shared>,
    bell: Arc<Bell>,
) -> Result<JoinHandle<()>, IpcError> {
    use rustix::event::epoll;
    use std::io::Read;
    use std::mem::MaybeUninit;
    std::thread::Builder::new()
        .name("vs-wait-epoll".into())
        .spawn(move || {
            let EpollHelper {
                epoll: set,
                timers,
                mut signals,
                deadline,
                stop: _stop,
            } = h;
            let mut events =
                [const { MaybeUninit::<epoll::Event>::uninit() }; super::MAX_SOURCES + 3];
            loop {
                let ready = match epoll::wait(&set, &mut events, None) {
                    Ok((ready, _)) => ready.len(),
                    Err(rustix::io::Errno::INTR) => continue,
                    Err(e) => {
                        tracing::error!("the wait helper's epoll_wait failed: {e}");
                        shared.pending.fetch_or(FAILED_BIT, Ordering::SeqCst);
                        bell.ring();
                        return;
                    }
                };
                let mut bits = 0;
                for ev in &events[..ready] {
                    // SAFETY: epoll_wait initialized the first `ready` entries.
                    let data = unsafe { ev.assume_init_ref() }.data.u64();
                    let mut buf = [0u8; 16];
                    match data {
                        STOP_DATA => return,
                        super::SIGNAL_DATA => {
                            while matches!(signals.read(&mut buf), Ok(n) if n > 0) {}
                            bits |= SIGNAL_BIT;
                        }
                        super::DEADLINE_DATA => {
                            let _ = rustix::io::read(&deadline, &mut buf[..8]);
                            bits |= DEADLINE_BIT;
                        }
                        i => {
                            let Some(Some(fd)) =
                                usize::try_from(i).ok().and_then(|i| timers.get(i))
                            else {
                                continue;
                            };
                            if let Ok(8) = rustix::io::read(fd, &mut buf[..8]) {
                                let mut n = [0u8; 8];
                                n.copy_from_slice(&buf[..8]);
                                let n = u64::from_ne_bytes(n);
                                shared.expirations[i as usize].fetch_add(n, Ordering::SeqCst);
                                bits |= token_bit(i as usize);
                            }
                        }
                    }
                }
                if bits != 0 {
                    shared.pending.fetch_or(bits, Ordering::SeqCst);
                    bell.ring();
                }
            }
        })
        .map_err(|e| IpcError::Wait {
            reason: format!("starting the wait helper thread: {e}"),
        })
}
