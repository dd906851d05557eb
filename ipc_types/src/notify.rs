//! systemd service notifications (`sd_notify(3)`), shared by the three daemons.
//!
//! Units are `Type=notify`: a daemon sends `READY=1` once its services are open, `STATUS=…`
//! with what it is doing, `WATCHDOG=1` only while its loop is healthy, and `STOPPING=1` when it
//! shuts down. Without `NOTIFY_SOCKET` in the environment (not started by systemd) every call is
//! a no-op that costs a branch. `WATCHDOG_USEC` (set by systemd from `WatchdogSec=`) picks the
//! ping interval: half the watchdog period, as `sd_watchdog_enabled(3)` recommends.
//!
//! A notification never blocks and never allocates once running: the daemon keeps one
//! non-blocking socket connected to `NOTIFY_SOCKET` and formats into a reused buffer. A
//! notification the service manager has no room for (its queue is full: it is not reading) is
//! dropped and counted ([`SdNotify::dropped`]), as is one that fails to send: a daemon must not
//! stall its control loop, mid-move, because the service manager's socket is unreachable or
//! full (a blocking send did exactly that); systemd itself notices the missing pings.
//! (`sd_notify::notify` opens a socket and allocates on every call, and blocks when the queue
//! is full: only its `NotifyState` formatting and `watchdog_enabled` are used here.)

use core::fmt::Write as _;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::time::Duration;

use sd_notify::NotifyState;

/// Status lines are sent at most this often when there is no watchdog (ns).
const STATUS_PERIOD_NO_WATCHDOG_NS: u64 = 1_000_000_000;

/// A daemon's connection to the service manager.
#[derive(Debug)]
pub struct SdNotify {
    enabled: bool,
    /// Connected, non-blocking; `None` if `NOTIFY_SOCKET` could not be connected.
    socket: Option<UnixDatagram>,
    /// Notifications not delivered (queue full or send error).
    dropped: u64,
    /// Reused buffer for the datagram.
    msg: String,
    /// Ping interval (ns): half of `WATCHDOG_USEC`; `None` without a watchdog.
    ping_ns: Option<u64>,
    last_ping_ns: u64,
    last_status_ns: u64,
    /// Reused buffer for status lines, and the last line sent.
    buf: String,
    sent: String,
}

impl SdNotify {
    /// Reads `NOTIFY_SOCKET`, `WATCHDOG_USEC` and `WATCHDOG_PID` from the environment.
    pub fn from_env() -> Self {
        let Some(path) = std::env::var_os("NOTIFY_SOCKET").filter(|s| !s.is_empty()) else {
            return Self::disabled();
        };
        let watchdog = sd_notify::watchdog_enabled().filter(|d| !d.is_zero());
        Self::to_socket(Path::new(&path), watchdog)
    }

    /// No service manager: every call is a no-op.
    pub fn disabled() -> Self {
        Self {
            enabled: false,
            socket: None,
            dropped: 0,
            msg: String::new(),
            ping_ns: None,
            last_ping_ns: 0,
            last_status_ns: 0,
            buf: String::new(),
            sent: String::new(),
        }
    }

    /// Notifications to the datagram socket at `path` (`@name`: the abstract namespace, as
    /// systemd may pass it), pinging every half `watchdog`. A socket that cannot be connected
    /// is logged; the daemon runs on and every notification counts as dropped.
    pub fn to_socket(path: &Path, watchdog: Option<Duration>) -> Self {
        let socket = connect(path)
            .inspect_err(|e| {
                tracing::warn!(socket = %path.display(), "cannot connect to NOTIFY_SOCKET: {e}");
            })
            .ok();
        Self {
            enabled: true,
            socket,
            dropped: 0,
            msg: String::with_capacity(512),
            ping_ns: watchdog.map(|d| u64::try_from((d / 2).as_nanos()).unwrap_or(u64::MAX).max(1)),
            last_ping_ns: 0,
            last_status_ns: 0,
            buf: String::with_capacity(128),
            sent: String::with_capacity(128),
        }
    }

    /// Notifications not delivered since start: the service manager's queue was full, or the
    /// socket failed.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Whether a service manager is listening.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// The watchdog ping interval, if systemd asked for a watchdog.
    pub fn ping_interval(&self) -> Option<Duration> {
        self.ping_ns.map(Duration::from_nanos)
    }

    fn send(&mut self, state: &[NotifyState]) {
        if !self.enabled {
            return;
        }
        self.msg.clear();
        for st in state {
            let _ = writeln!(self.msg, "{st}");
        }
        let sent = self.socket.as_ref().map(|s| s.send(self.msg.as_bytes()));
        match sent {
            Some(Ok(n)) if n == self.msg.len() => {}
            // Full queue (WouldBlock), a vanished or truncated socket: see the module docs.
            Some(Ok(_) | Err(_)) | None => self.dropped = self.dropped.saturating_add(1),
        }
    }

    /// `READY=1` with a first status line. Call once the daemon's services are open.
    pub fn ready(&mut self, status: &str, now_ns: u64) {
        if !self.enabled {
            return;
        }
        self.send(&[NotifyState::Ready, NotifyState::Status(status)]);
        self.sent.clear();
        self.sent.push_str(status);
        self.last_status_ns = now_ns;
        self.last_ping_ns = now_ns;
    }

    /// Called on every loop iteration. Pings the watchdog when due and `healthy` (a stuck or
    /// faulted loop stops pinging, and systemd restarts the unit), and sends the status line
    /// `status` writes when it changed, at most once per ping interval (or per second). The line
    /// is only formatted when it may be sent.
    pub fn tick(&mut self, now_ns: u64, healthy: bool, status: impl FnOnce(&mut String)) {
        if !self.enabled {
            return;
        }
        let period = self.ping_ns.unwrap_or(STATUS_PERIOD_NO_WATCHDOG_NS);
        if now_ns.saturating_sub(self.last_status_ns) >= period {
            self.last_status_ns = now_ns;
            self.buf.clear();
            status(&mut self.buf);
            if self.buf != self.sent {
                // Taken out for the send (no allocation: an empty String is free).
                let line = core::mem::take(&mut self.buf);
                self.send(&[NotifyState::Status(&line)]);
                self.buf = core::mem::replace(&mut self.sent, line);
            }
        }
        if let Some(ping) = self.ping_ns
            && healthy
            && now_ns.saturating_sub(self.last_ping_ns) >= ping
        {
            self.last_ping_ns = now_ns;
            self.send(&[NotifyState::Watchdog]);
        }
    }

    /// `STOPPING=1` with a last status line. Call when shutdown begins.
    pub fn stopping(&mut self, status: &str) {
        self.send(&[NotifyState::Stopping, NotifyState::Status(status)]);
    }
}

fn connect(path: &Path) -> std::io::Result<UnixDatagram> {
    let sock = UnixDatagram::unbound()?;
    match path.to_str().and_then(|p| p.strip_prefix('@')) {
        Some(name) => {
            use std::os::linux::net::SocketAddrExt as _;
            let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())?;
            sock.connect_addr(&addr)?;
        }
        None => sock.connect(path)?,
    }
    sock.set_nonblocking(true)?;
    Ok(sock)
}

/// `write!` into a status buffer, ignoring the (impossible) formatting error of a `String`.
pub fn write_status(buf: &mut String, args: core::fmt::Arguments<'_>) {
    let _ = buf.write_fmt(args);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A service manager that stops reading: its queue fills (10 datagrams by default), and
    /// the daemon's loop must go on. The pings run on a thread so a blocking send shows as a
    /// failure after 30 s rather than a hung test; nothing here depends on timing otherwise.
    #[test]
    fn a_full_notify_queue_drops_and_counts_instead_of_blocking() {
        let dir = std::env::temp_dir().join(format!("vservo-notify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("notify");
        let _ = std::fs::remove_file(&path);
        let manager = UnixDatagram::bind(&path).expect("bind");
        let mut n = SdNotify::to_socket(&path, Some(Duration::from_millis(200)));
        assert!(n.enabled());
        let (tx, rx) = std::sync::mpsc::channel();
        let pinger = std::thread::spawn(move || {
            n.ready("up", 0);
            // One ping per 100 ms of (given) time: 200 pings, far more than the queue holds.
            for i in 1..=200u64 {
                n.tick(i * 100_000_000, true, |b| b.push_str("running"));
            }
            let _ = tx.send(n.dropped());
        });
        let dropped = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("the notifier blocked on a full queue");
        pinger.join().expect("pinger");
        manager.set_nonblocking(true).expect("non-blocking");
        let mut buf = [0u8; 512];
        let mut delivered = 0u64;
        while manager.recv(&mut buf).is_ok() {
            delivered += 1;
        }
        // READY, one status line (it never changes), 200 pings.
        assert_eq!(
            delivered + dropped,
            202,
            "delivered {delivered}, dropped {dropped}"
        );
        assert!(
            dropped > 0 && delivered > 0,
            "delivered {delivered}, dropped {dropped}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_abstract_socket_name_is_connected() {
        use std::os::linux::net::SocketAddrExt as _;
        let name = format!("vservo-notify-test-{}", std::process::id());
        let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())
            .expect("abstract name");
        let manager = UnixDatagram::bind_addr(&addr).expect("bind");
        let mut n = SdNotify::to_socket(Path::new(&format!("@{name}")), None);
        n.ready("up", 0);
        let mut buf = [0u8; 512];
        let len = manager.recv(&mut buf).expect("READY received");
        assert_eq!(&buf[..len], b"READY=1\nSTATUS=up\n");
        assert_eq!(n.dropped(), 0);
    }

    #[test]
    fn without_a_socket_everything_is_a_no_op() {
        // The test runner is not started by systemd (and if it were, this only reads the env).
        if std::env::var_os("NOTIFY_SOCKET").is_some() {
            return;
        }
        let mut n = SdNotify::from_env();
        assert!(!n.enabled());
        assert_eq!(n.ping_interval(), None);
        let mut formatted = false;
        n.ready("x", 1);
        n.tick(10_000_000_000, true, |_| formatted = true);
        n.stopping("bye");
        assert!(
            !formatted,
            "no status is formatted without a service manager"
        );
    }
}
