//! A drift-free periodic loop clock: `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` to
//! absolute deadlines `start + k · period`, so sleep overshoot never accumulates. A deadline
//! already past when [`LoopClock::wait`] is called is not slept for; if whole periods were
//! missed the clock skips them (counted in [`LoopClock::missed`]) instead of bursting.
//! No allocation; EINTR resumes the same absolute sleep.

use crate::ipc::monotonic_ns;

pub struct LoopClock {
    period_ns: u64,
    next_ns: u64,
    missed: u64,
}

/// What one [`LoopClock::wait`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// The deadline this tick was for (CLOCK_MONOTONIC ns).
    pub deadline_ns: u64,
    /// Woken this long after the deadline (0 if it was already past by less than a period).
    pub lateness_ns: u64,
    /// Periods skipped before this tick.
    pub skipped: u64,
}

impl LoopClock {
    /// The first deadline is one period from now; `period_ns` is at least 1.
    pub fn new(period_ns: u64) -> Self {
        let period_ns = period_ns.max(1);
        Self {
            period_ns,
            next_ns: monotonic_ns().saturating_add(period_ns),
            missed: 0,
        }
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Periods skipped so far because the loop was too late for them.
    pub fn missed(&self) -> u64 {
        self.missed
    }

    /// Sleeps until the next deadline and advances it by one period.
    pub fn wait(&mut self) -> Tick {
        let now = monotonic_ns();
        let mut skipped = 0;
        if now >= self.next_ns.saturating_add(self.period_ns) {
            // Whole periods missed: resume on the grid, no burst of catch-up ticks.
            skipped = (now - self.next_ns) / self.period_ns;
            self.next_ns = self
                .next_ns
                .saturating_add(skipped.saturating_mul(self.period_ns));
            self.missed = self.missed.saturating_add(skipped);
        }
        let deadline = self.next_ns;
        if now < deadline {
            sleep_until(deadline);
        }
        self.next_ns = deadline.saturating_add(self.period_ns);
        Tick {
            deadline_ns: deadline,
            lateness_ns: monotonic_ns().saturating_sub(deadline),
            skipped,
        }
    }
}

/// Sleeps until `deadline_ns` on CLOCK_MONOTONIC (absolute), resuming after EINTR.
pub fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; with TIMER_ABSTIME the remainder pointer is unused.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_stay_on_the_absolute_grid() {
        let mut c = LoopClock::new(2_000_000);
        let first = c.wait();
        let mut skipped = 0;
        for k in 1..20u64 {
            let t = c.wait();
            // A loaded machine may make a tick miss whole periods: they are skipped, on the grid.
            skipped += t.skipped;
            assert_eq!(t.deadline_ns, first.deadline_ns + (k + skipped) * 2_000_000);
            assert!(monotonic_ns() >= t.deadline_ns);
        }
        assert_eq!(c.missed(), skipped);
    }

    #[test]
    fn a_late_loop_skips_missed_periods_instead_of_bursting() {
        let mut c = LoopClock::new(1_000_000);
        let first = c.wait();
        std::thread::sleep(std::time::Duration::from_millis(10));
        let t = c.wait();
        assert!(t.skipped >= 5, "{t:?}");
        assert_eq!(c.missed(), t.skipped);
        assert_eq!((t.deadline_ns - first.deadline_ns) % 1_000_000, 0);
        // Back on schedule: the next tick is one period later.
        let n = c.wait();
        assert_eq!(n.deadline_ns, t.deadline_ns + 1_000_000);
    }
}
