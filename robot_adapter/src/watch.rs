//! The robot daemon's controller watch: a moving robot holds when the controller whose command
//! it executes has gone silent (no ControllerStatus and no command from its session for
//! `safety.controller_timeout_ms`), so a dead or frozen controller cannot leave it moving.
//!
//! Why not the command's own deadline: that is when a command must have *started*. A move may
//! take longer than that (a slow HSES move, commissioning speeds), and stopping it mid-way
//! while its controller is alive and waiting for it would only slow the loop down. The
//! controller publishes its status periodically (`timing.status_rate_hz`) whatever it does, so
//! silence means it is gone.

/// See the module docs. Times are CLOCK_MONOTONIC ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ControllerWatch {
    timeout_ns: u64,
    /// The session whose move is watched and when it was last heard from.
    armed: Option<(u64, u64)>,
}

impl ControllerWatch {
    pub fn new(timeout_ns: u64) -> Self {
        Self {
            timeout_ns,
            armed: None,
        }
    }

    /// A move commanded by controller session `session_ns` started at `now_ns`.
    pub fn arm(&mut self, session_ns: u64, now_ns: u64) {
        self.armed = Some((session_ns, now_ns));
    }

    /// The robot holds: nothing left to stop.
    pub fn disarm(&mut self) {
        self.armed = None;
    }

    pub fn is_armed(&self) -> bool {
        self.armed.is_some()
    }

    /// A sign of life (a status or a command) from controller session `session_ns`. Another
    /// session's does not count: a second controller cannot vouch for the first one's move.
    pub fn heard(&mut self, session_ns: u64, now_ns: u64) {
        if let Some((s, last)) = self.armed.as_mut()
            && *s == session_ns
        {
            *last = (*last).max(now_ns);
        }
    }

    /// Once the watched controller has been silent longer than the timeout: how long (ns);
    /// the watch is then disarmed, so it fires once per move.
    pub fn expired(&mut self, now_ns: u64) -> Option<u64> {
        let (_, last) = self.armed?;
        let silent = now_ns.saturating_sub(last);
        if silent > self.timeout_ns {
            self.armed = None;
            Some(silent)
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn fires_once_after_the_watched_session_falls_silent() {
        let mut w = ControllerWatch::new(500 * MS);
        assert_eq!(w.expired(10_000 * MS), None, "unarmed: nothing to stop");
        w.arm(7, 1000 * MS);
        assert!(w.is_armed());
        // Its statuses keep a long move going well past any single command's deadline.
        for t in (1100..=4000).step_by(100) {
            w.heard(7, t * MS);
            assert_eq!(w.expired(t * MS + 50 * MS), None, "at {t} ms");
        }
        assert_eq!(
            w.expired(4500 * MS),
            None,
            "exactly the timeout is not beyond it"
        );
        assert_eq!(w.expired(4501 * MS), Some(501 * MS));
        assert!(!w.is_armed());
        assert_eq!(w.expired(9000 * MS), None, "once per move");
    }

    #[test]
    fn another_session_does_not_vouch_and_a_hold_disarms() {
        let mut w = ControllerWatch::new(100 * MS);
        w.arm(1, 0);
        w.heard(2, 90 * MS);
        assert_eq!(w.expired(150 * MS), Some(150 * MS));
        w.arm(1, 200 * MS);
        // A stale (earlier) stamp never moves the last-heard time back.
        w.heard(1, 250 * MS);
        w.heard(1, 100 * MS);
        assert_eq!(w.expired(340 * MS), None);
        w.disarm();
        assert_eq!(w.expired(10_000 * MS), None);
    }
}
