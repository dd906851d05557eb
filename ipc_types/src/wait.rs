//! The daemons' event loop wait: one epoll set over the streams' iceoryx2 listeners, periodic
//! timerfds and a SIGINT/SIGTERM self-pipe.
//!
//! Why not the iceoryx2 WaitSet: its `wait_and_process_once` collects the ready file
//! descriptors into a fresh `Vec` on every wake-up (a heap allocation per control cycle), and
//! its intervals round to whole milliseconds. Here the timers are `timerfd`s armed on absolute
//! CLOCK_MONOTONIC deadlines `start + k · period` (drift-free, ns resolution, missed periods
//! counted instead of replayed), and nothing allocates after construction.
//!
//! Waiting is event-driven (epoll) by default; `[realtime] busy_poll = true` makes it spin on
//! a zero-timeout epoll_wait instead (see [`crate::realtime`]). A source stays ready until it
//! is consumed: a listener by
//! [`crate::ipc::Receiver::drain`], a timer by this module (before the callback).

use std::io::Read;
use std::mem::MaybeUninit;
use std::os::fd::{AsFd, BorrowedFd, OwnedFd};
use std::os::unix::net::UnixStream;

use rustix::event::epoll;
use rustix::io::Errno;
use rustix::time::{
    Itimerspec, TimerfdClockId, TimerfdFlags, TimerfdTimerFlags, Timespec, timerfd_create,
    timerfd_settime,
};

use crate::ipc::{IpcError, Receiver, monotonic_ns};

/// Sources one [`Waiter`] can hold (listeners and timers together).
pub const MAX_SOURCES: usize = 8;

/// Identifies a source added to a [`Waiter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Token(u8);

/// Whether a daemon's loop goes on after one wait.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// Sources were ready, the timeout passed, or another signal interrupted the wait: go on.
    Continue,
    /// SIGINT/SIGTERM: stop the loop.
    Terminate,
}

struct Timer {
    fd: OwnedFd,
    period_ns: u64,
    /// Periods that expired without a wait seeing them (a late loop), summed.
    missed: u64,
}

/// One epoll set; see the module docs.
pub struct Waiter {
    epoll: OwnedFd,
    /// Read end of the signal self-pipe (signal-hook writes a byte per SIGINT/SIGTERM).
    signals: UnixStream,
    /// `Some` for timer tokens, indexed by token.
    timers: [Option<Timer>; MAX_SOURCES],
    sources: usize,
    events: [MaybeUninit<epoll::Event>; MAX_SOURCES + 1],
    busy_poll: bool,
}

/// epoll user data of the signal pipe (sources use 0..MAX_SOURCES).
const SIGNAL_DATA: u64 = u64::MAX;

fn wait_error(what: &str, e: impl std::fmt::Display) -> IpcError {
    IpcError::Wait {
        reason: format!("{what}: {e}"),
    }
}

fn timespec(ns: u64) -> Timespec {
    Timespec {
        tv_sec: i64::try_from(ns / 1_000_000_000).unwrap_or(i64::MAX),
        tv_nsec: i64::try_from(ns % 1_000_000_000).unwrap_or(0),
    }
}

impl Waiter {
    /// An empty set that reports SIGINT/SIGTERM as [`Wake::Terminate`]; it busy-polls if the
    /// process's `[realtime]` section said so (see [`Waiter::set_busy_poll`]). The signal handlers
    /// (signal-hook's, async-signal-safe: they only write to the pipe) stay installed for the
    /// life of the process, so a second Waiter adds a second pipe.
    pub fn new() -> Result<Self, IpcError> {
        let epoll = epoll::create(epoll::CreateFlags::CLOEXEC)
            .map_err(|e| wait_error("creating the epoll set", e))?;
        let (rx, tx) = UnixStream::pair().map_err(|e| wait_error("creating the signal pipe", e))?;
        rx.set_nonblocking(true)
            .map_err(|e| wait_error("creating the signal pipe", e))?;
        tx.set_nonblocking(true)
            .map_err(|e| wait_error("creating the signal pipe", e))?;
        let tx2 = tx
            .try_clone()
            .map_err(|e| wait_error("creating the signal pipe", e))?;
        for (sig, end) in [
            (signal_hook::consts::SIGINT, tx),
            (signal_hook::consts::SIGTERM, tx2),
        ] {
            signal_hook::low_level::pipe::register(sig, end)
                .map_err(|e| wait_error("registering the SIGINT/SIGTERM handler", e))?;
        }
        epoll::add(
            &epoll,
            &rx,
            epoll::EventData::new_u64(SIGNAL_DATA),
            epoll::EventFlags::IN,
        )
        .map_err(|e| wait_error("adding the signal pipe", e))?;
        Ok(Self {
            epoll,
            signals: rx,
            timers: Default::default(),
            sources: 0,
            events: [const { MaybeUninit::uninit() }; MAX_SOURCES + 1],
            busy_poll: crate::realtime::busy_poll(),
        })
    }

    fn add_fd(&mut self, fd: BorrowedFd<'_>, what: &str) -> Result<Token, IpcError> {
        if self.sources >= MAX_SOURCES {
            return Err(wait_error(what, format!("more than {MAX_SOURCES} sources")));
        }
        let token = Token(self.sources as u8);
        epoll::add(
            &self.epoll,
            fd,
            epoll::EventData::new_u64(u64::from(token.0)),
            epoll::EventFlags::IN,
        )
        .map_err(|e| wait_error(what, e))?;
        self.sources += 1;
        Ok(token)
    }

    /// Wakes when `rx` may have a message queued (a notification or a datagram).
    pub fn add_receiver<T: crate::ipc::Message>(
        &mut self,
        rx: &Receiver<T>,
    ) -> Result<Token, IpcError> {
        // epoll keeps its own reference to the open file after this call.
        self.add_fd(rx.fd(), "adding a stream listener")
    }

    /// Wakes every `period_ns` (at least 1 µs) on the absolute grid `now + k · period_ns`.
    pub fn add_timer(&mut self, period_ns: u64) -> Result<Token, IpcError> {
        let period_ns = period_ns.max(1_000);
        let fd = timerfd_create(
            TimerfdClockId::Monotonic,
            TimerfdFlags::NONBLOCK | TimerfdFlags::CLOEXEC,
        )
        .map_err(|e| wait_error("creating a timerfd", e))?;
        let spec = Itimerspec {
            it_interval: timespec(period_ns),
            it_value: timespec(monotonic_ns().saturating_add(period_ns)),
        };
        timerfd_settime(&fd, TimerfdTimerFlags::ABSTIME, &spec)
            .map_err(|e| wait_error("arming a timerfd", e))?;
        let token = self.add_fd(fd.as_fd(), "adding a timer")?;
        self.timers[usize::from(token.0)] = Some(Timer {
            fd,
            period_ns,
            missed: 0,
        });
        Ok(token)
    }

    /// Spin on a zero-timeout epoll_wait instead of sleeping in it.
    pub fn set_busy_poll(&mut self, on: bool) {
        self.busy_poll = on;
    }

    /// The period of timer `t` (0 if `t` is not a timer).
    pub fn period_ns(&self, t: Token) -> u64 {
        self.timers[usize::from(t.0)]
            .as_ref()
            .map_or(0, |t| t.period_ns)
    }

    /// Periods of timer `t` that passed while the loop was busy (each wait reports one tick
    /// however many expired: a late loop resumes on the grid instead of bursting).
    pub fn missed(&self, t: Token) -> u64 {
        self.timers[usize::from(t.0)]
            .as_ref()
            .map_or(0, |t| t.missed)
    }

    /// Waits until a source is ready or `timeout_ns` passed (`None`: no timeout), then calls
    /// `on_ready` once per ready source. EINTR (any signal, SIGCONT after SIGSTOP among them)
    /// is [`Wake::Continue`]; SIGINT/SIGTERM is [`Wake::Terminate`] (also on later calls).
    pub fn wait(
        &mut self,
        timeout_ns: Option<u64>,
        mut on_ready: impl FnMut(Token),
    ) -> Result<Wake, IpcError> {
        let ready = if self.busy_poll {
            let zero = Timespec {
                tv_sec: 0,
                tv_nsec: 0,
            };
            let end = timeout_ns.map(|t| monotonic_ns().saturating_add(t));
            loop {
                match epoll::wait(&self.epoll, &mut self.events, Some(&zero)) {
                    Ok((ready, _)) if !ready.is_empty() => break ready.len(),
                    Ok(_) if end.is_some_and(|e| monotonic_ns() >= e) => break 0,
                    // A pure spin: sched_yield here gave millisecond tails under CFS
                    // (docs/BENCHMARKS.md, "Busy polling").
                    Ok(_) => std::hint::spin_loop(),
                    Err(Errno::INTR) => return Ok(Wake::Continue),
                    Err(e) => return Err(wait_error("waiting", e)),
                }
            }
        } else {
            let timeout = timeout_ns.map(timespec);
            match epoll::wait(&self.epoll, &mut self.events, timeout.as_ref()) {
                Ok((ready, _)) => ready.len(),
                Err(Errno::INTR) => return Ok(Wake::Continue),
                Err(e) => return Err(wait_error("waiting", e)),
            }
        };
        // SAFETY: epoll_wait initialized the first `ready` entries.
        let ready = unsafe {
            std::slice::from_raw_parts(self.events.as_ptr().cast::<epoll::Event>(), ready)
        };
        let mut terminate = false;
        for ev in ready.iter() {
            let data = ev.data.u64();
            if data == SIGNAL_DATA {
                terminate = true;
                continue;
            }
            let Ok(i) = usize::try_from(data) else {
                continue;
            };
            if let Some(Some(timer)) = self.timers.get_mut(i) {
                // Consume the expirations: the count since the last read (8 bytes).
                let mut buf = [0u8; 8];
                match rustix::io::read(&timer.fd, &mut buf) {
                    Ok(8) => {
                        let n = u64::from_ne_bytes(buf);
                        timer.missed = timer.missed.saturating_add(n.saturating_sub(1));
                    }
                    // Already consumed or spurious: not a tick.
                    Ok(_) | Err(Errno::AGAIN) | Err(Errno::INTR) => continue,
                    Err(e) => return Err(wait_error("reading a timerfd", e)),
                }
            }
            if i < self.sources {
                on_ready(Token(i as u8));
            }
        }
        if terminate {
            // Leave the pipe drained; the request itself is sticky (the loop stops).
            let mut buf = [0u8; 16];
            while matches!(self.signals.read(&mut buf), Ok(n) if n > 0) {}
            return Ok(Wake::Terminate);
        }
        Ok(Wake::Continue)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_timer_ticks_on_its_period_and_counts_missed_periods() {
        let mut w = Waiter::new().expect("waiter");
        let t = w.add_timer(2_000_000).expect("timer");
        assert_eq!(w.period_ns(t), 2_000_000);
        let start = monotonic_ns();
        let mut ticks = 0;
        while ticks < 5 {
            w.wait(Some(1_000_000_000), |tok| {
                assert_eq!(tok, t);
                ticks += 1;
            })
            .expect("wait");
        }
        let elapsed = monotonic_ns() - start;
        // Five 2 ms periods: at least 10 ms (minus the part of the first period before `start`).
        assert!(elapsed >= 8_000_000, "{elapsed} ns");
        std::thread::sleep(std::time::Duration::from_millis(20));
        let mut woke = 0;
        w.wait(Some(1_000_000_000), |_| woke += 1).expect("wait");
        assert_eq!(woke, 1, "one tick for a late loop, not a burst");
        assert!(w.missed(t) >= 8, "missed {}", w.missed(t));
    }

    #[test]
    fn a_timeout_without_sources_returns_continue() {
        let mut w = Waiter::new().expect("waiter");
        let t0 = monotonic_ns();
        let r = w
            .wait(Some(5_000_000), |_| panic!("no source"))
            .expect("wait");
        assert_eq!(r, Wake::Continue);
        assert!(monotonic_ns() - t0 >= 4_000_000);
    }

    #[test]
    fn busy_polling_sees_the_same_ticks_and_timeouts() {
        let mut w = Waiter::new().expect("waiter");
        w.set_busy_poll(true);
        let t = w.add_timer(1_000_000).expect("timer");
        let mut ticks = 0;
        while ticks < 3 {
            w.wait(Some(1_000_000_000), |tok| {
                assert_eq!(tok, t);
                ticks += 1;
            })
            .expect("wait");
        }
        let mut w = Waiter::new().expect("waiter");
        w.set_busy_poll(true);
        let t0 = monotonic_ns();
        let r = w
            .wait(Some(2_000_000), |_| panic!("no source"))
            .expect("wait");
        assert_eq!(r, Wake::Continue);
        assert!(monotonic_ns() - t0 >= 2_000_000);
    }

    #[test]
    fn too_many_sources_is_an_error() {
        let mut w = Waiter::new().expect("waiter");
        for _ in 0..MAX_SOURCES {
            w.add_timer(1_000_000_000).expect("timer");
        }
        assert!(w.add_timer(1_000_000_000).is_err());
    }
}
