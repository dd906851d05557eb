//! systemd service notifications (`sd_notify(3)`), shared by the three daemons.
//!
//! Units are `Type=notify`: a daemon sends `READY=1` once its services are open, `STATUS=…`
//! with what it is doing, `WATCHDOG=1` only while its loop is healthy, and `STOPPING=1` when it
//! shuts down. Without `NOTIFY_SOCKET` in the environment (not started by systemd) every call is
//! a no-op that costs a branch. `WATCHDOG_USEC` (set by systemd from `WatchdogSec=`) picks the
//! ping interval: half the watchdog period, as `sd_watchdog_enabled(3)` recommends.
//!
//! Sending errors are ignored on purpose: a daemon must not stop servoing because the service
//! manager's socket is unreachable; systemd itself notices the missing pings.

use core::fmt::Write as _;
use std::time::Duration;

use sd_notify::NotifyState;

/// Status lines are sent at most this often when there is no watchdog (ns).
const STATUS_PERIOD_NO_WATCHDOG_NS: u64 = 1_000_000_000;

/// A daemon's connection to the service manager.
#[derive(Debug)]
pub struct SdNotify {
    enabled: bool,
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
        let enabled = std::env::var_os("NOTIFY_SOCKET").is_some_and(|s| !s.is_empty());
        let ping_ns = if enabled {
            sd_notify::watchdog_enabled()
                .filter(|d| !d.is_zero())
                .map(|d| u64::try_from((d / 2).as_nanos()).unwrap_or(u64::MAX).max(1))
        } else {
            None
        };
        Self {
            enabled,
            ping_ns,
            last_ping_ns: 0,
            last_status_ns: 0,
            buf: String::with_capacity(128),
            sent: String::with_capacity(128),
        }
    }

    /// Whether a service manager is listening.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// The watchdog ping interval, if systemd asked for a watchdog.
    pub fn ping_interval(&self) -> Option<Duration> {
        self.ping_ns.map(Duration::from_nanos)
    }

    fn send(&self, state: &[NotifyState]) {
        if self.enabled {
            // See the module documentation: errors are deliberately ignored.
            let _ = sd_notify::notify(state);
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
                self.send(&[NotifyState::Status(&self.buf)]);
                core::mem::swap(&mut self.buf, &mut self.sent);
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

/// `write!` into a status buffer, ignoring the (impossible) formatting error of a `String`.
pub fn write_status(buf: &mut String, args: core::fmt::Arguments<'_>) {
    let _ = buf.write_fmt(args);
}

#[cfg(test)]
mod tests {
    use super::*;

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
