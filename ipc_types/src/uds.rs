//! The Unix-domain-socket transport (`[ipc] transport = "uds"`): the same streams as the
//! iceoryx2 transport, between the same daemons, over `SOCK_DGRAM` sockets, so the two can be
//! compared like for like (`cargo xtask bench --uds`). It is what a user would write without
//! shared memory: one datagram (a copy of the message) per receiver per send.
//!
//! Layout: `<root>/<prefix>uds/<service>/` holds one bound socket per receiver
//! (`<pid>-<n>.sock`) and, for a single-publisher stream, the `publisher.lock` a sender holds
//! (flock), so a second controller fails to start as with iceoryx2. A sender finds its
//! receivers by listing the directory, at most every [`RESCAN_NS`] (that listing allocates: this
//! transport is for comparison, the allocation-free path is iceoryx2's); a new receiver gets
//! the last message if the stream has history. A receiver whose socket refuses (gone) is
//! dropped and its file removed. Sends never block: a full receive queue drops the message
//! (counted, [`UdsSender::dropped`]) where iceoryx2 would drop the oldest. A datagram of the
//! wrong size is discarded and counted ([`UdsReceiver::malformed`]). Both counts are logged as
//! warnings when the stream closes.

use std::cell::{Cell, RefCell};
use std::collections::HashSet;
use std::fmt::Debug;
use std::io::ErrorKind;
use std::marker::PhantomData;
use std::os::fd::{AsFd, BorrowedFd};
use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};

use bytemuck::Pod;

use crate::ipc::{IpcError, IpcSettings, monotonic_ns};
use crate::services::StreamSpec;

/// Receive buffer: messages must be smaller.
const MAX_DATAGRAM: usize = 4096;

/// How often a sender looks for new receivers.
pub const RESCAN_NS: u64 = 200_000_000;

/// The directory of one system's sockets.
#[derive(Debug, Clone)]
pub struct UdsBus {
    dir: PathBuf,
}

fn io_error(op: &'static str, service: &'static str, e: impl std::fmt::Display) -> IpcError {
    IpcError::Service {
        op,
        service,
        reason: e.to_string(),
    }
}

impl UdsBus {
    /// `<root>/<prefix>uds` ([`IpcSettings::root`], checked private by
    /// [`crate::ipc::prepare_root`]), created owner-only (0700).
    pub fn open(settings: &IpcSettings) -> Result<Self, IpcError> {
        let dir = settings.root().join(format!("{}uds", settings.prefix));
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(&dir)
            .map_err(|e| io_error("creating the socket directory for", "(all)", e))?;
        Ok(Self { dir })
    }

    fn service_dir(&self, spec: &StreamSpec) -> Result<PathBuf, IpcError> {
        let dir = self.dir.join(spec.name.replace('/', "_"));
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(&dir)
            .map_err(|e| io_error("creating the socket directory of", spec.name, e))?;
        Ok(dir)
    }
}

/// One receiver a sender delivers to.
struct Peer {
    path: PathBuf,
    socket: UnixDatagram,
}

struct SenderState<T> {
    peers: Vec<Peer>,
    last: Option<T>,
    next_scan_ns: u64,
    dropped: u64,
}

/// The sending end of a stream.
pub struct UdsSender<T: Pod> {
    spec: StreamSpec,
    dir: PathBuf,
    // Interior mutability: a sender is used through `&self`, as iceoryx2's publisher is.
    state: RefCell<SenderState<T>>,
    _lock: Option<std::fs::File>,
}

impl<T: Pod + Debug> UdsSender<T> {
    pub fn open(bus: &UdsBus, spec: StreamSpec) -> Result<Self, IpcError> {
        let dir = bus.service_dir(&spec)?;
        let lock = if spec.max_publishers == 1 {
            let path = dir.join("publisher.lock");
            let file = std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&path)
                .map_err(|e| io_error("opening the publisher lock of", spec.name, e))?;
            rustix::fs::flock(&file, rustix::fs::FlockOperation::NonBlockingLockExclusive)
                .map_err(|e| IpcError::Service {
                    op: "creating a publisher on",
                    service: spec.name,
                    reason: format!("another process publishes on this stream ({e})"),
                })?;
            Some(file)
        } else {
            None
        };
        let s = Self {
            spec,
            dir,
            state: RefCell::new(SenderState {
                peers: Vec::with_capacity(spec.max_subscribers),
                last: None,
                next_scan_ns: 0,
                dropped: 0,
            }),
            _lock: lock,
        };
        s.rescan(&mut s.state.borrow_mut());
        Ok(s)
    }

    /// Messages not delivered because a receiver's queue was full.
    pub fn dropped(&self) -> u64 {
        self.state.borrow().dropped
    }

    /// Receivers currently known.
    pub fn receivers(&self) -> usize {
        self.state.borrow().peers.len()
    }

    /// Connects to receivers that appeared since the last scan (history to each new one).
    fn rescan(&self, st: &mut SenderState<T>) {
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return;
        };
        let known: HashSet<PathBuf> = st.peers.iter().map(|p| p.path.clone()).collect();
        for entry in entries.flatten() {
            let path = entry.path();
            if path.extension().is_none_or(|e| e != "sock") || known.contains(&path) {
                continue;
            }
            if st.peers.len() >= self.spec.max_subscribers {
                break;
            }
            let Ok(socket) = UnixDatagram::unbound() else {
                continue;
            };
            match socket.connect(&path) {
                Ok(()) => {}
                // Nobody bound to it any more: a receiver that died without cleaning up.
                Err(e) if e.kind() == ErrorKind::ConnectionRefused => {
                    std::fs::remove_file(&path).ok();
                    continue;
                }
                Err(_) => continue,
            }
            if socket.set_nonblocking(true).is_err() {
                continue;
            }
            if self.spec.history > 0
                && let Some(last) = st.last
            {
                let _ = socket.send(bytemuck::bytes_of(&last));
            }
            st.peers.push(Peer { path, socket });
        }
    }

    /// Sends a copy of `msg` to every receiver.
    pub fn send(&self, msg: &T) -> Result<(), IpcError> {
        let mut st = self.state.borrow_mut();
        let now = monotonic_ns();
        if now >= st.next_scan_ns {
            st.next_scan_ns = now.saturating_add(RESCAN_NS);
            self.rescan(&mut st);
        }
        st.last = Some(*msg);
        let bytes = bytemuck::bytes_of(msg);
        let mut i = 0;
        while i < st.peers.len() {
            match st.peers[i].socket.send(bytes) {
                Ok(_) => i += 1,
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    st.dropped += 1;
                    i += 1;
                }
                // The receiver is gone: forget it (a restarted one is found by the next scan).
                Err(_) => {
                    st.peers.swap_remove(i);
                }
            }
        }
        Ok(())
    }
}

/// The receiving end of a stream: a bound, non-blocking datagram socket.
pub struct UdsReceiver<T: Pod> {
    spec: StreamSpec,
    path: PathBuf,
    socket: UnixDatagram,
    malformed: Cell<u64>,
    _t: PhantomData<T>,
}

impl<T: Pod + Debug> UdsReceiver<T> {
    pub fn open(bus: &UdsBus, spec: StreamSpec) -> Result<Self, IpcError> {
        static N: AtomicU32 = AtomicU32::new(0);
        if std::mem::size_of::<T>() >= MAX_DATAGRAM {
            return Err(io_error(
                "opening a receiver on",
                spec.name,
                format!("a message of {} bytes", std::mem::size_of::<T>()),
            ));
        }
        let dir = bus.service_dir(&spec)?;
        let n = N.fetch_add(1, Ordering::Relaxed);
        let path = dir.join(format!("{}-{n}.sock", std::process::id()));
        // A leftover of a dead process with the same pid.
        std::fs::remove_file(&path).ok();
        let socket = UnixDatagram::bind(&path)
            .map_err(|e| io_error("binding the receiver socket of", spec.name, e))?;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))
            .map_err(|e| io_error("restricting the receiver socket of", spec.name, e))?;
        socket
            .set_nonblocking(true)
            .map_err(|e| io_error("configuring the receiver socket of", spec.name, e))?;
        Ok(Self {
            spec,
            path,
            socket,
            malformed: Cell::new(0),
            _t: PhantomData,
        })
    }

    /// What the event loop waits on.
    pub fn fd(&self) -> BorrowedFd<'_> {
        self.socket.as_fd()
    }

    /// Datagrams discarded for not being exactly one message.
    pub fn malformed(&self) -> u64 {
        self.malformed.get()
    }

    /// Hands every queued message, oldest first, to `f`; returns how many there were.
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<usize, IpcError> {
        // One byte more than a message, so a longer datagram shows as too long.
        let mut buf = [0u8; MAX_DATAGRAM];
        let size = std::mem::size_of::<T>();
        let cap = (size + 1).min(buf.len());
        let mut n = 0;
        loop {
            match self.socket.recv(&mut buf[..cap]) {
                Ok(len) if len == size => {
                    n += 1;
                    f(&bytemuck::pod_read_unaligned::<T>(&buf[..size]));
                }
                Ok(_) => self.malformed.set(self.malformed.get() + 1),
                Err(e) if e.kind() == ErrorKind::WouldBlock => return Ok(n),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(IpcError::Receive {
                        service: self.spec.name,
                        reason: e.to_string(),
                    });
                }
            }
        }
    }
}

impl<T: Pod> Drop for UdsReceiver<T> {
    fn drop(&mut self) {
        // Nothing is lost silently: the count goes to the daemon's log when the stream closes.
        if self.malformed.get() > 0 {
            tracing::warn!(
                service = self.spec.name,
                discarded = self.malformed.get(),
                "datagrams of the wrong size discarded"
            );
        }
        std::fs::remove_file(&self.path).ok();
    }
}

impl<T: Pod> Drop for UdsSender<T> {
    fn drop(&mut self) {
        let dropped = self.state.borrow().dropped;
        if dropped > 0 {
            tracing::warn!(
                service = self.spec.name,
                dropped,
                "messages not delivered: a receiver's queue was full"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{PoseCommand, RobotState, services};

    fn bus(name: &str) -> (UdsBus, PathBuf) {
        let root = std::env::temp_dir().join(format!("vservo-uds-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&root).expect("root");
        let settings = IpcSettings {
            prefix: "t_".into(),
            root_path: Some(root.display().to_string()),
            ..IpcSettings::default()
        };
        (UdsBus::open(&settings).expect("bus"), root)
    }

    #[test]
    fn messages_reach_every_receiver_in_order_and_history_reaches_a_late_one() {
        let (bus, root) = bus("order");
        let a = UdsReceiver::<RobotState>::open(&bus, services::ROBOT_STATE).expect("rx");
        let tx = UdsSender::<RobotState>::open(&bus, services::ROBOT_STATE).expect("tx");
        let mut m = RobotState::default();
        for seq in 1..=3 {
            m.header.seq = seq;
            tx.send(&m).expect("send");
        }
        let mut got = Vec::new();
        a.drain(|s| got.push(s.header.seq)).expect("drain");
        assert_eq!(got, [1, 2, 3]);
        // A receiver that comes later gets the last message (history 1) at the next scan.
        let b = UdsReceiver::<RobotState>::open(&bus, services::ROBOT_STATE).expect("rx");
        tx.state.borrow_mut().next_scan_ns = 0;
        m.header.seq = 4;
        tx.send(&m).expect("send");
        let mut late = Vec::new();
        b.drain(|s| late.push(s.header.seq)).expect("drain");
        assert_eq!(late, [3, 4]);
        assert_eq!(tx.receivers(), 2);
        drop(b);
        m.header.seq = 5;
        tx.send(&m).expect("send");
        assert_eq!(tx.receivers(), 1, "a receiver that left is dropped");
        std::fs::remove_dir_all(root).ok();
    }

    #[test]
    fn a_second_publisher_on_a_single_publisher_stream_is_refused() {
        let (bus, root) = bus("single");
        let _first = UdsSender::<PoseCommand>::open(&bus, services::COMMAND).expect("first");
        assert!(UdsSender::<PoseCommand>::open(&bus, services::COMMAND).is_err());
        std::fs::remove_dir_all(root).ok();
    }

    #[test]
    fn a_datagram_of_the_wrong_size_is_discarded_and_counted() {
        let (bus, root) = bus("size");
        let rx = UdsReceiver::<RobotState>::open(&bus, services::ROBOT_STATE).expect("rx");
        let s = UnixDatagram::unbound().expect("socket");
        s.send_to(&[1, 2, 3], &rx.path).expect("send");
        s.send_to(&vec![0u8; std::mem::size_of::<RobotState>() + 8], &rx.path)
            .expect("send");
        let n = rx.drain(|_| panic!("not a message")).expect("drain");
        assert_eq!((n, rx.malformed()), (0, 2));
        std::fs::remove_dir_all(root).ok();
    }
}
