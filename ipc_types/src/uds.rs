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
//!
//! Who sent a datagram is checked on every datagram, from the kernel's credentials
//! (`SO_PASSCRED`, `SCM_CREDENTIALS`: they cannot be forged by the sender): another user's
//! datagram is discarded, and on a single-publisher stream so is one from any process but the
//! one that holds `publisher.lock` (its pid as the kernel lists the flock in `/proc/locks`,
//! looked up again only when a datagram comes from a pid other than the known holder's). Both
//! are counted ([`UdsReceiver::foreign`]) and logged when the stream closes.
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use std::cell::{Cell, RefCell};
use std::collections::HashSet;
use std::fmt::Debug;
use std::io::ErrorKind;
use std::marker::PhantomData;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd};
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
    /// Datagrams from another user, or from a process not holding the publisher lock.
    foreign: Cell<u64>,
    /// The publisher lock of a single-publisher stream.
    lock_path: Option<PathBuf>,
    /// The pid the kernel last listed as the lock's holder.
    holder: Cell<Option<i32>>,
    /// This process's effective uid.
    me: u32,
    _t: PhantomData<T>,
}

/// Data the kernel attaches to a datagram as a `SOL_SOCKET` control message once the socket
/// option `OPTION` is on ([`enable`]).
///
/// # Safety
/// `TYPE` must be a `SOL_SOCKET` control message whose data is one `Self`, and every bit
/// pattern must be a valid `Self` (plain C structs of integers).
#[allow(
    unsafe_code,
    reason = "the contract recv_with's read of kernel data relies on"
)]
pub unsafe trait ControlData: Copy {
    const OPTION: libc::c_int;
    const TYPE: libc::c_int;
}

// SAFETY: SCM_CREDENTIALS carries one `struct ucred` (three integers).
#[allow(unsafe_code, reason = "a C struct of integers")]
unsafe impl ControlData for libc::ucred {
    const OPTION: libc::c_int = libc::SO_PASSCRED;
    const TYPE: libc::c_int = libc::SCM_CREDENTIALS;
}

// SAFETY: SCM_TIMESTAMPNS carries one `struct timespec` (two integers).
#[allow(unsafe_code, reason = "a C struct of integers")]
unsafe impl ControlData for libc::timespec {
    const OPTION: libc::c_int = libc::SO_TIMESTAMPNS;
    const TYPE: libc::c_int = libc::SCM_TIMESTAMPNS;
}

/// Asks the kernel to attach a `C` to every datagram `fd` receives.
#[allow(unsafe_code, reason = "FFI: setsockopt(2)")]
pub fn enable<C: ControlData>(fd: BorrowedFd<'_>) -> std::io::Result<()> {
    let on: libc::c_int = 1;
    // SAFETY: a valid socket and a c_int option of the size passed.
    let rc = unsafe {
        libc::setsockopt(
            fd.as_raw_fd(),
            libc::SOL_SOCKET,
            C::OPTION,
            (&raw const on).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        )
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// One datagram from `fd` into `buf` (its length) and the `C` the kernel attached to it, if
/// any: the sender's credentials ([`libc::ucred`], with `SO_PASSCRED`) or the receive stamp
/// ([`libc::timespec`], with `SO_TIMESTAMPNS`). Errors are `recvmsg`'s (`WouldBlock` on an
/// empty non-blocking socket).
#[allow(unsafe_code, reason = "FFI: recvmsg(2) and the cmsg macros")]
pub fn recv_with<C: ControlData>(
    fd: BorrowedFd<'_>,
    buf: &mut [u8],
) -> std::io::Result<(usize, Option<C>)> {
    // Room for one small control message, aligned for cmsghdr.
    let mut control = [0u64; 8];
    let mut iov = libc::iovec {
        iov_base: buf.as_mut_ptr().cast(),
        iov_len: buf.len(),
    };
    // SAFETY: a zeroed msghdr is "no name, no control"; the fields are set below.
    let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
    msg.msg_iov = &raw mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = control.as_mut_ptr().cast();
    msg.msg_controllen = std::mem::size_of_val(&control);
    // SAFETY: msg points at live buffers of the lengths it states.
    let n = unsafe { libc::recvmsg(fd.as_raw_fd(), &raw mut msg, 0) };
    let n = usize::try_from(n).map_err(|_| std::io::Error::last_os_error())?;
    let mut data = None;
    // The length a control message holding one `C` has.
    // SAFETY: CMSG_LEN is arithmetic on its argument.
    let len = unsafe { libc::CMSG_LEN(std::mem::size_of::<C>() as u32) } as usize;
    // SAFETY: walking the control buffer the kernel filled, with the libc cmsg helpers; a
    // message is read as `C` only if it is of C's type and long enough (ControlData's contract).
    unsafe {
        let mut c = libc::CMSG_FIRSTHDR(&raw const msg);
        while !c.is_null() {
            if (*c).cmsg_level == libc::SOL_SOCKET
                && (*c).cmsg_type == C::TYPE
                && (*c).cmsg_len >= len
            {
                data = Some(std::ptr::read_unaligned(libc::CMSG_DATA(c).cast::<C>()));
            }
            c = libc::CMSG_NXTHDR(&raw const msg, c);
        }
    }
    Ok((n, data))
}

/// The pid holding the flock on `path`, from `/proc/locks` (the kernel's own record; a file's
/// content could be written by anyone who may write it). Allocates: called only when a
/// datagram comes from a pid other than the known holder's.
fn flock_holder(path: &std::path::Path) -> Option<i32> {
    use std::os::unix::fs::MetadataExt;
    let meta = std::fs::metadata(path).ok()?;
    let dev = meta.dev();
    // /proc/locks writes the device as major:minor in hex and the inode in decimal.
    let key = format!(
        "{:02x}:{:02x}:{}",
        libc::major(dev),
        libc::minor(dev),
        meta.ino()
    );
    let locks = std::fs::read_to_string("/proc/locks").ok()?;
    locks.lines().find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        // "1: FLOCK  ADVISORY  WRITE 1234 fd:00:56789 0 EOF"
        (f.len() >= 6 && f[1] == "FLOCK" && f[5] == key).then(|| f[4].parse().ok())?
    })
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
        enable::<libc::ucred>(socket.as_fd())
            .map_err(|e| io_error("asking for sender credentials on", spec.name, e))?;
        Ok(Self {
            spec,
            path,
            socket,
            malformed: Cell::new(0),
            foreign: Cell::new(0),
            lock_path: (spec.max_publishers == 1).then(|| dir.join("publisher.lock")),
            holder: Cell::new(None),
            // SAFETY: geteuid(2) cannot fail.
            me: unsafe { libc::geteuid() },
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

    /// Datagrams discarded for their sender: another user, or (single-publisher streams) a
    /// process that does not hold the publisher lock.
    pub fn foreign(&self) -> u64 {
        self.foreign.get()
    }

    /// Whether a datagram with these kernel credentials may be taken.
    fn sender_allowed(&self, cred: Option<libc::ucred>) -> bool {
        let Some(c) = cred else { return false };
        if c.uid != self.me {
            return false;
        }
        let Some(lock) = &self.lock_path else {
            return true;
        };
        if self.holder.get() == Some(c.pid) {
            return true;
        }
        self.holder.set(flock_holder(lock));
        self.holder.get() == Some(c.pid)
    }

    /// Hands every queued message, oldest first, to `f`; returns how many there were.
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<usize, IpcError> {
        // One byte more than a message, so a longer datagram shows as too long.
        let mut buf = [0u8; MAX_DATAGRAM];
        let size = std::mem::size_of::<T>();
        let cap = (size + 1).min(buf.len());
        let mut n = 0;
        loop {
            match recv_with::<libc::ucred>(self.socket.as_fd(), &mut buf[..cap]) {
                Ok((_, cred)) if !self.sender_allowed(cred) => {
                    self.foreign.set(self.foreign.get() + 1);
                }
                Ok((len, _)) if len == size => {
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
        if self.foreign.get() > 0 {
            tracing::warn!(
                service = self.spec.name,
                discarded = self.foreign.get(),
                "datagrams from a sender that may not publish discarded"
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
        // This process holds the stream's publisher lock, so its raw datagrams pass the
        // credential check and reach the size check.
        let _tx = UdsSender::<RobotState>::open(&bus, services::ROBOT_STATE).expect("tx");
        let s = UnixDatagram::unbound().expect("socket");
        s.send_to(&[1, 2, 3], &rx.path).expect("send");
        s.send_to(&vec![0u8; std::mem::size_of::<RobotState>() + 8], &rx.path)
            .expect("send");
        let n = rx.drain(|_| panic!("not a message")).expect("drain");
        assert_eq!((n, rx.malformed()), (0, 2));
        std::fs::remove_dir_all(root).ok();
    }

    #[test]
    fn a_command_from_a_process_without_the_publisher_lock_is_discarded_and_counted() {
        let (bus, root) = bus("foreign");
        let rx = UdsReceiver::<PoseCommand>::open(&bus, services::COMMAND).expect("rx");
        // Another process of the same user, holding no lock, writes a well-formed command
        // straight into the robot's socket.
        let size = std::mem::size_of::<PoseCommand>();
        let script = format!(
            "import socket; s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM); \
             s.sendto(bytes({size}), {:?})",
            rx.path.display().to_string()
        );
        let status = std::process::Command::new("python3")
            .args(["-c", &script])
            .status()
            .expect("running python3");
        assert!(status.success());
        let n = rx
            .drain(|_| panic!("a foreign command was taken"))
            .expect("drain");
        assert_eq!((n, rx.foreign(), rx.malformed()), (0, 1, 0));
        // The lock holder's command is taken.
        let tx = UdsSender::<PoseCommand>::open(&bus, services::COMMAND).expect("tx");
        tx.send(&PoseCommand::default()).expect("send");
        let n = rx.drain(|_| {}).expect("drain");
        assert_eq!((n, rx.foreign()), (1, 1));
        drop((tx, rx));
        std::fs::remove_dir_all(root).ok();
    }
}
