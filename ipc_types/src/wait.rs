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
//! a zero-timeout epoll_wait instead (see [`crate::realtime`]). Between the two,
//! `[realtime] spin_window_us` spins only around the expected arrival of one periodic stream
//! ([`Waiter::anticipate`]): the loop sleeps until `window` before it, spins until the message
//! comes or `window` after it, and sleeps again if it did not come. The expected arrival is
//! the last one plus the median of the last three intervals, so a stream that stops or turns
//! irregular costs at most one window per wait, and nothing once it has stopped.
//!
//! With `[ipc] event = "semaphore"` a stream's listener is a semaphore, not a descriptor: the
//! loop then sleeps on the semaphore of its anticipated stream and helper threads watch the
//! rest ([`semaphore`]). Busy polling and spin windows spin on that semaphore the same way.
//!
//! A source stays ready until it is consumed: a listener by
//! [`crate::ipc::Receiver::drain`], a timer by this module (before the callback).
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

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

use crate::ipc::{IpcError, Receiver, STOP_EVENT_ID, WaitSource, monotonic_ns};

mod semaphore;
use semaphore::{Bell, DEADLINE_BIT, FAILED_BIT, SIGNAL_BIT, SemSource, Shared, token_bit};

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

/// Arrival times of the anticipated stream: when its next message is due.
#[derive(Debug, Clone, Copy, Default)]
struct Cadence {
    token: Option<Token>,
    last_ns: u64,
    /// The last three intervals (ns), a ring; `count` of them are filled.
    intervals: [u64; 3],
    count: usize,
    next: usize,
}

impl Cadence {
    fn observe(&mut self, now_ns: u64) {
        if self.last_ns != 0 && now_ns > self.last_ns {
            self.intervals[self.next] = now_ns - self.last_ns;
            self.next = (self.next + 1) % self.intervals.len();
            self.count = (self.count + 1).min(self.intervals.len());
        }
        self.last_ns = now_ns;
    }

    /// The last arrival plus the median interval, once three intervals are known.
    fn expected_ns(&self) -> Option<u64> {
        if self.count < self.intervals.len() {
            return None;
        }
        let [a, b, c] = self.intervals;
        let median = a.max(b).min(a.min(b).max(c));
        Some(self.last_ns.saturating_add(median))
    }
}

/// How the spin windows of [`Waiter::anticipate`] went.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SpinStats {
    /// Windows in which the anticipated message arrived while spinning.
    pub caught: u64,
    /// Windows that ended without it (the loop then slept).
    pub missed: u64,
}

/// One epoll set; see the module docs.
pub struct Waiter {
    epoll: OwnedFd,
    /// Read end of the signal self-pipe (signal-hook writes a byte per SIGINT/SIGTERM).
    signals: UnixStream,
    /// `Some` for timer tokens, indexed by token.
    timers: [Option<Timer>; MAX_SOURCES],
    sources: usize,
    /// One slot per descriptor in the set: the sources, the signal pipe, the deadline timer,
    /// the semaphore streams' eventfd.
    events: [MaybeUninit<epoll::Event>; MAX_SOURCES + 3],
    busy_poll: bool,
    /// The timeouts' clock: a one-shot timerfd in the set, so a timeout or a spin window
    /// opens to the ns (epoll_pwait's own timeout has whole milliseconds; epoll_pwait2 needs
    /// Linux 5.11).
    deadline: OwnedFd,
    /// What `deadline` is armed for (absolute ns), if anything.
    deadline_armed: Option<u64>,
    /// Half width of the spin window around the anticipated arrival (0: off).
    spin_window_ns: u64,
    cadence: Cadence,
    spin_stats: SpinStats,
    /// Semaphore streams added, until the first wait starts their threads.
    sem_sources: Vec<SemSource>,
    /// Descriptor streams added (a loop sleeping on a semaphore cannot watch them).
    fd_streams: usize,
    started: bool,
    sem: Option<SemState>,
}

/// The running semaphore path (see [`semaphore`]).
struct SemState {
    shared: std::sync::Arc<Shared>,
    /// The anticipated stream's listener, which the loop sleeps on, if there is one.
    primary: Option<(
        Token,
        iceoryx2::port::listener::Listener<crate::ipc::SemSvc>,
    )>,
    streams: Vec<semaphore::StreamThread>,
    /// The epoll helper and its stop eventfd (with a primary).
    helper: Option<(std::thread::JoinHandle<()>, OwnedFd)>,
    /// The eventfd the stream threads ring (without a primary; in the epoll set).
    wake_fd: Option<OwnedFd>,
}

/// What one semaphore-path wait collected.
#[derive(Default)]
struct Got {
    primary: bool,
    bits: u64,
}

impl Got {
    fn any(&self) -> bool {
        self.primary || self.bits & !DEADLINE_BIT != 0
    }
}

/// Why an internal wait step ended without a ready count.
enum Stop {
    /// A signal interrupted it (EINTR): [`Wake::Continue`].
    Interrupted,
    Failed(IpcError),
}

impl From<IpcError> for Stop {
    fn from(e: IpcError) -> Self {
        Stop::Failed(e)
    }
}

/// epoll user data of the signal pipe and the deadline timer (sources use 0..MAX_SOURCES).
const SIGNAL_DATA: u64 = u64::MAX;
const DEADLINE_DATA: u64 = u64::MAX - 1;
/// epoll user data of the semaphore streams' eventfd (without a primary).
const WAKE_DATA: u64 = u64::MAX - 3;

fn new_eventfd(what: &str) -> Result<OwnedFd, IpcError> {
    rustix::event::eventfd(
        0,
        rustix::event::EventfdFlags::CLOEXEC | rustix::event::EventfdFlags::NONBLOCK,
    )
    .map_err(|e| wait_error(what, e))
}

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

fn new_timerfd(what: &str) -> Result<OwnedFd, IpcError> {
    timerfd_create(
        TimerfdClockId::Monotonic,
        TimerfdFlags::NONBLOCK | TimerfdFlags::CLOEXEC,
    )
    .map_err(|e| wait_error(what, e))
}

/// Adds `fd` to `epoll` for reading, tagged with `data`.
fn watch_fd(epoll: &OwnedFd, fd: impl AsFd, data: u64, what: &str) -> Result<(), IpcError> {
    epoll::add(
        epoll,
        fd,
        epoll::EventData::new_u64(data),
        epoll::EventFlags::IN,
    )
    .map_err(|e| wait_error(what, e))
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
        watch_fd(&epoll, &rx, SIGNAL_DATA, "adding the signal pipe")?;
        let deadline = new_timerfd("creating the deadline timerfd")?;
        watch_fd(
            &epoll,
            &deadline,
            DEADLINE_DATA,
            "adding the deadline timerfd",
        )?;
        Ok(Self {
            epoll,
            signals: rx,
            timers: Default::default(),
            sources: 0,
            events: [const { MaybeUninit::uninit() }; MAX_SOURCES + 3],
            busy_poll: crate::realtime::busy_poll(),
            deadline,
            deadline_armed: None,
            spin_window_ns: crate::realtime::spin_window_ns(),
            cadence: Cadence::default(),
            spin_stats: SpinStats::default(),
            sem_sources: Vec::new(),
            fd_streams: 0,
            started: false,
            sem: None,
        })
    }

    fn add_fd(&mut self, fd: BorrowedFd<'_>, what: &str) -> Result<Token, IpcError> {
        if self.sources >= MAX_SOURCES {
            return Err(wait_error(what, format!("more than {MAX_SOURCES} sources")));
        }
        let token = Token(self.sources as u8);
        watch_fd(&self.epoll, fd, u64::from(token.0), what)?;
        self.sources += 1;
        Ok(token)
    }

    /// Wakes when `rx` may have a message queued (a notification or a datagram).
    pub fn add_receiver<T: crate::ipc::Message>(
        &mut self,
        rx: &Receiver<T>,
    ) -> Result<Token, IpcError> {
        match rx.wait_source() {
            WaitSource::Fd(fd) => {
                // epoll keeps its own reference to the open file after this call.
                let token = self.add_fd(fd, "adding a stream listener")?;
                self.fd_streams += 1;
                Ok(token)
            }
            WaitSource::Semaphore(ev) => {
                if self.started {
                    return Err(wait_error(
                        "adding a semaphore stream",
                        "such streams are added before the first wait",
                    ));
                }
                if self.sources >= MAX_SOURCES {
                    return Err(wait_error(
                        "adding a stream",
                        format!("more than {MAX_SOURCES} sources"),
                    ));
                }
                let token = Token(self.sources as u8);
                self.sem_sources
                    .push(SemSource::new(usize::from(token.0), rx.name(), ev)?);
                self.sources += 1;
                Ok(token)
            }
        }
    }

    /// Starts the semaphore path's threads (at the first wait, once the anticipated stream is
    /// known); nothing without semaphore streams.
    fn start(&mut self) -> Result<(), IpcError> {
        use std::sync::Arc;
        self.started = true;
        if self.sem_sources.is_empty() {
            return Ok(());
        }
        let shared = Arc::new(Shared::new());
        let anticipated = self.cadence.token.map(|t| usize::from(t.0));
        let primary = self
            .sem_sources
            .iter()
            .position(|s| Some(s.token) == anticipated);
        let dup = |fd: &OwnedFd| {
            fd.try_clone()
                .map_err(|e| wait_error("duplicating a descriptor", e))
        };
        let mut state = SemState {
            shared: shared.clone(),
            primary: None,
            streams: Vec::new(),
            helper: None,
            wake_fd: None,
        };
        let bell = if let Some(i) = primary {
            if self.fd_streams > 0 {
                return Err(wait_error(
                    "starting the wait",
                    "a loop sleeping on a semaphore stream cannot also watch descriptor streams",
                ));
            }
            let p = self.sem_sources.swap_remove(i);
            let stop = new_eventfd("creating the helper's stop eventfd")?;
            watch_fd(
                &self.epoll,
                &stop,
                semaphore::STOP_DATA,
                "adding the stop eventfd",
            )?;
            let mut timers: [Option<OwnedFd>; MAX_SOURCES] = Default::default();
            for (slot, t) in timers.iter_mut().zip(&self.timers) {
                if let Some(t) = t {
                    *slot = Some(dup(&t.fd)?);
                }
            }
            let helper = semaphore::EpollHelper {
                epoll: dup(&self.epoll)?,
                timers,
                signals: self
                    .signals
                    .try_clone()
                    .map_err(|e| wait_error("duplicating the signal pipe", e))?,
                deadline: dup(&self.deadline)?,
                stop: dup(&stop)?,
            };
            let bell = Arc::new(Bell::Ring {
                notifier: p.notifier,
                key: p.key,
            });
            let handle = semaphore::spawn_epoll(helper, shared.clone(), bell.clone())?;
            state.helper = Some((handle, stop));
            state.primary = Some((Token(p.token as u8), p.listener));
            bell
        } else {
            let fd = new_eventfd("creating the streams' eventfd")?;
            watch_fd(&self.epoll, &fd, WAKE_DATA, "adding the streams' eventfd")?;
            let bell = Arc::new(Bell::EventFd(dup(&fd)?));
            state.wake_fd = Some(fd);
            bell
        };
        // Kept in `self` first: a failure below still stops the threads already started.
        self.sem = Some(state);
        for src in std::mem::take(&mut self.sem_sources) {
            let t = semaphore::spawn_stream(src, shared.clone(), bell.clone())?;
            if let Some(sem) = &mut self.sem {
                sem.streams.push(t);
            }
        }
        Ok(())
    }

    /// Wakes every `period_ns` (at least 1 µs) on the absolute grid `now + k · period_ns`.
    /// Wakes on the image stream's notifications ([`crate::image::ImageReceiver`]).
    pub fn add_image_receiver(
        &mut self,
        rx: &crate::image::ImageReceiver,
    ) -> Result<Token, IpcError> {
        self.add_fd(rx.fd(), "adding the image stream listener")
    }

    pub fn add_timer(&mut self, period_ns: u64) -> Result<Token, IpcError> {
        let period_ns = period_ns.max(1_000);
        let fd = new_timerfd("creating a timerfd")?;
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

    /// Spin `window_ns` before and after the anticipated stream's expected arrival (0: never);
    /// the process's `[realtime] spin_window_us` by default.
    pub fn set_spin_window(&mut self, window_ns: u64) {
        self.spin_window_ns = window_ns;
    }

    /// Learns the cadence of receiver `token` (a periodic stream: the camera's frames at the
    /// controller, the commands at the robot) for the spin window. One stream per Waiter.
    pub fn anticipate(&mut self, token: Token) {
        self.cadence = Cadence {
            token: Some(token),
            ..Cadence::default()
        };
    }

    pub fn spin_stats(&self) -> SpinStats {
        self.spin_stats
    }

    /// Logs the spin windows' outcome (at exit; nothing when the window is off).
    pub fn log_spin_stats(&self, daemon: &str) {
        if self.spin_window_ns > 0 {
            tracing::info!(
                daemon,
                window_us = self.spin_window_ns / 1000,
                caught = self.spin_stats.caught,
                missed = self.spin_stats.missed,
                "spin windows: messages caught while spinning, windows that ended without one"
            );
        }
    }

    /// Arms the deadline timer for `at_ns` (absolute; `None` disarms it).
    fn arm_deadline(&mut self, at_ns: Option<u64>) -> Result<(), IpcError> {
        if at_ns == self.deadline_armed {
            return Ok(());
        }
        let zero = timespec(0);
        let spec = Itimerspec {
            it_interval: zero,
            // it_value 0 disarms; a time already past fires at once.
            it_value: at_ns.map_or(zero, |t| timespec(t.max(1))),
        };
        timerfd_settime(&self.deadline, TimerfdTimerFlags::ABSTIME, &spec)
            .map_err(|e| wait_error("arming the deadline timerfd", e))?;
        self.deadline_armed = at_ns;
        Ok(())
    }

    /// Takes the deadline timer's event out of the first `n` events (consuming its
    /// expiration) and returns how many source events remain.
    fn without_deadline(&mut self, n: usize) -> usize {
        for i in 0..n {
            // SAFETY: epoll_wait initialized the first `n` entries.
            let data = unsafe { self.events[i].assume_init_ref() }.data.u64();
            if data == DEADLINE_DATA {
                let mut buf = [0u8; 8];
                // Non-blocking; EAGAIN if already consumed. Either way it is no source.
                let _ = rustix::io::read(&self.deadline, &mut buf);
                self.deadline_armed = None;
                self.events.swap(i, n - 1);
                return n - 1;
            }
        }
        n
    }

    /// epoll_wait until a source is ready or `until_ns` (absolute; `None`: no deadline);
    /// returns the number of ready sources (0: the deadline passed).
    fn sleep(&mut self, until_ns: Option<u64>) -> Result<usize, Stop> {
        self.arm_deadline(until_ns)?;
        loop {
            let n = self.epoll_wait(None)?;
            let sources = self.without_deadline(n);
            // Only the deadline: done if it was this wait's, else an old one.
            if sources > 0 || until_ns.is_none_or(|u| monotonic_ns() >= u) {
                return Ok(sources);
            }
            self.arm_deadline(until_ns)?;
        }
    }

    /// One epoll_wait into the event buffer; returns the number of events.
    fn epoll_wait(&mut self, timeout: Option<&Timespec>) -> Result<usize, Stop> {
        match epoll::wait(&self.epoll, &mut self.events, timeout) {
            Ok((ready, _)) => Ok(ready.len()),
            Err(Errno::INTR) => Err(Stop::Interrupted),
            Err(e) => Err(Stop::Failed(wait_error("waiting", e))),
        }
    }

    /// Zero-timeout epoll_wait until a source is ready or `until_ns` (`None`: forever).
    fn spin(&mut self, until_ns: Option<u64>) -> Result<usize, Stop> {
        let zero = timespec(0);
        loop {
            let n = self.epoll_wait(Some(&zero))?;
            let sources = self.without_deadline(n);
            if sources > 0 {
                return Ok(sources);
            }
            if until_ns.is_some_and(|e| monotonic_ns() >= e) {
                return Ok(0);
            }
            // A pure spin: sched_yield here gave millisecond tails under CFS
            // (docs/BENCHMARKS.md, "Busy polling").
            std::hint::spin_loop();
        }
    }

    /// Sleeps until the spin window opens, spins through it, sleeps after it; `end_ns` is the
    /// caller's deadline. Returns the ready count and whether it came while spinning.
    fn wait_windowed(
        &mut self,
        now: u64,
        expected: u64,
        end_ns: Option<u64>,
    ) -> Result<(usize, bool), Stop> {
        let (from, until) = (
            expected.saturating_sub(self.spin_window_ns),
            expected.saturating_add(self.spin_window_ns),
        );
        let passed = || end_ns.is_some_and(|e| monotonic_ns() >= e);
        if from > now {
            let n = self.sleep(Some(end_ns.map_or(from, |e| e.min(from))))?;
            if n > 0 || passed() {
                return Ok((n, false));
            }
        }
        let n = self.spin(Some(end_ns.map_or(until, |e| e.min(until))))?;
        if n > 0 || passed() {
            return Ok((n, n > 0));
        }
        self.spin_stats.missed += 1;
        Ok((self.sleep(end_ns)?, false))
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

    /// A daemon loop's wait on its clock `tick` (no timeout): `None` on SIGINT/SIGTERM (stop
    /// the loop), otherwise whether `tick` expired during this wait.
    pub fn wait_ticked(&mut self, tick: Token) -> Result<Option<bool>, IpcError> {
        let mut ticked = false;
        let wake = self.wait(None, |t| ticked |= t == tick)?;
        Ok((wake == Wake::Continue).then_some(ticked))
    }

    /// Waits until a source is ready or `timeout_ns` passed (`None`: no timeout), then calls
    /// `on_ready` once per ready source. EINTR (any signal, SIGCONT after SIGSTOP among them)
    /// is [`Wake::Continue`]; SIGINT/SIGTERM is [`Wake::Terminate`] (also on later calls).
    pub fn wait(
        &mut self,
        timeout_ns: Option<u64>,
        mut on_ready: impl FnMut(Token),
    ) -> Result<Wake, IpcError> {
        if !self.started {
            self.start()?;
        }
        if self.sem.as_ref().is_some_and(|s| s.primary.is_some()) {
            return self.wait_primary(timeout_ns, &mut on_ready);
        }
        let now = monotonic_ns();
        let end_ns = timeout_ns.map(|t| now.saturating_add(t));
        let window = self.spin_window(now);
        let waited = match window {
            _ if self.busy_poll => self.spin(end_ns).map(|n| (n, false)),
            Some(expected) => self.wait_windowed(now, expected, end_ns),
            None => self.sleep(end_ns).map(|n| (n, false)),
        };
        let (ready, spun) = match waited {
            Ok(r) => r,
            Err(Stop::Interrupted) => return Ok(Wake::Continue),
            Err(Stop::Failed(e)) => return Err(e),
        };
        let woke_ns = monotonic_ns();
        // SAFETY: epoll_wait initialized the first `ready` entries.
        let ready = unsafe {
            std::slice::from_raw_parts(self.events.as_ptr().cast::<epoll::Event>(), ready)
        };
        let anticipated = self.cadence.token.map(|t| u64::from(t.0));
        if ready.iter().any(|ev| Some(ev.data.u64()) == anticipated) {
            self.cadence.observe(woke_ns);
            if spun {
                self.spin_stats.caught += 1;
            }
        }
        let mut terminate = false;
        for ev in ready {
            let data = ev.data.u64();
            if data == SIGNAL_DATA {
                terminate = true;
                continue;
            }
            if data == WAKE_DATA {
                let Some(sem) = &self.sem else { continue };
                if let Some(fd) = &sem.wake_fd {
                    let mut buf = [0u8; 8];
                    let _ = rustix::io::read(fd, &mut buf);
                }
                let bits = sem
                    .shared
                    .pending
                    .swap(0, std::sync::atomic::Ordering::SeqCst);
                if bits & FAILED_BIT != 0 {
                    return Err(wait_error("waiting", "a stream's wait thread failed"));
                }
                for i in (0..self.sources).filter(|&i| bits & token_bit(i) != 0) {
                    on_ready(Token(i as u8));
                }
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
                    Ok(_) | Err(Errno::AGAIN | Errno::INTR) => continue,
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

/// The semaphore path with a primary stream (see [`semaphore`]).
impl Waiter {
    /// Takes what is ready without blocking: the primary's notifications and the helpers' bits.
    fn sem_poll(&mut self, got: &mut Got) -> Result<(), Stop> {
        let Some(sem) = &self.sem else {
            return Ok(());
        };
        if let Some((_, listener)) = &sem.primary {
            listener
                .try_wait(|a| got.primary |= a.id.as_value() < STOP_EVENT_ID)
                .map_err(|e| {
                    Stop::Failed(wait_error("polling the main stream", format!("{e:?}")))
                })?;
        }
        got.bits |= sem
            .shared
            .pending
            .swap(0, std::sync::atomic::Ordering::SeqCst);
        if got.bits & DEADLINE_BIT != 0 {
            got.bits &= !DEADLINE_BIT;
            self.deadline_armed = None;
        }
        Ok(())
    }

    /// Blocks on the primary's semaphore (sem_wait) until a notification or a helper's ring.
    fn sem_block(&mut self, got: &mut Got) -> Result<(), Stop> {
        use iceoryx2::port::listener::ListenerWaitError;
        if let Some(sem) = &self.sem
            && let Some((_, listener)) = &sem.primary
        {
            match listener.blocking_wait(|a| got.primary |= a.id.as_value() < STOP_EVENT_ID) {
                Ok(_) => {}
                Err(ListenerWaitError::InterruptSignal) => return Err(Stop::Interrupted),
                Err(e) => {
                    return Err(Stop::Failed(wait_error(
                        "waiting on the main stream",
                        format!("{e:?}"),
                    )));
                }
            }
        }
        self.sem_poll(got)
    }

    /// Sleeps until something is ready or `until_ns` passed.
    fn sem_sleep(&mut self, until_ns: Option<u64>, got: &mut Got) -> Result<(), Stop> {
        loop {
            // The deadline is the helper's timerfd: it rings when the deadline passes.
            self.arm_deadline(until_ns)?;
            self.sem_poll(got)?;
            if !got.any() {
                self.sem_block(got)?;
            }
            if got.any() || until_ns.is_some_and(|u| monotonic_ns() >= u) {
                return Ok(());
            }
        }
    }

    /// Spins on the primary until something is ready or `until_ns` passed; true if ready.
    fn sem_spin(&mut self, until_ns: Option<u64>, got: &mut Got) -> Result<bool, Stop> {
        loop {
            self.sem_poll(got)?;
            if got.any() {
                return Ok(true);
            }
            if until_ns.is_some_and(|e| monotonic_ns() >= e) {
                return Ok(false);
            }
            std::hint::spin_loop();
        }
    }

    /// [`Waiter::wait_windowed`] on the semaphore; true if the primary came while spinning.
    fn sem_windowed(
        &mut self,
        now: u64,
        expected: u64,
        end_ns: Option<u64>,
        got: &mut Got,
    ) -> Result<bool, Stop> {
        let (from, until) = (
            expected.saturating_sub(self.spin_window_ns),
            expected.saturating_add(self.spin_window_ns),
        );
        let passed = || end_ns.is_some_and(|e| monotonic_ns() >= e);
        if from > now {
            self.sem_sleep(Some(end_ns.map_or(from, |e| e.min(from))), got)?;
            if got.any() || passed() {
                return Ok(false);
            }
        }
        if self.sem_spin(Some(end_ns.map_or(until, |e| e.min(until))), got)? || passed() {
            return Ok(got.primary);
        }
        self.spin_stats.missed += 1;
        self.sem_sleep(end_ns, got)?;
        Ok(false)
    }

    /// When the anticipated stream's next sample is expected, if a spin window is configured
    /// and, at `now`, not already past (then the stream is late or has stopped).
    fn spin_window(&self, now: u64) -> Option<u64> {
        (self.spin_window_ns > 0)
            .then(|| self.cadence.expected_ns())
            .flatten()
            .filter(|&e| e.saturating_add(self.spin_window_ns) > now)
    }

    fn wait_primary(
        &mut self,
        timeout_ns: Option<u64>,
        on_ready: &mut impl FnMut(Token),
    ) -> Result<Wake, IpcError> {
        let now = monotonic_ns();
        let end_ns = timeout_ns.map(|t| now.saturating_add(t));
        let window = self.spin_window(now);
        let mut got = Got::default();
        let waited = match window {
            _ if self.busy_poll => self.sem_spin(end_ns, &mut got).map(|_| false),
            Some(expected) => self.sem_windowed(now, expected, end_ns, &mut got),
            None => self.sem_sleep(end_ns, &mut got).map(|()| false),
        };
        // What was taken is delivered even when a signal cut the wait short.
        let spun = match waited {
            Ok(spun) => spun,
            Err(Stop::Interrupted) => false,
            Err(Stop::Failed(e)) => return Err(e),
        };
        if got.bits & FAILED_BIT != 0 {
            return Err(wait_error("waiting", "a wait helper thread failed"));
        }
        let primary = self
            .sem
            .as_ref()
            .and_then(|s| s.primary.as_ref())
            .map(|p| p.0);
        if got.primary
            && let Some(token) = primary
        {
            self.cadence.observe(monotonic_ns());
            if spun {
                self.spin_stats.caught += 1;
            }
            on_ready(token);
        }
        for i in (0..self.sources).filter(|&i| got.bits & token_bit(i) != 0) {
            if let Some(timer) = &mut self.timers[i] {
                let n = self.sem.as_ref().map_or(0, |s| {
                    s.shared.expirations[i].swap(0, std::sync::atomic::Ordering::SeqCst)
                });
                if n == 0 {
                    continue;
                }
                timer.missed = timer.missed.saturating_add(n - 1);
            }
            on_ready(Token(i as u8));
        }
        if got.bits & SIGNAL_BIT != 0 {
            return Ok(Wake::Terminate);
        }
        Ok(Wake::Continue)
    }
}

impl Drop for Waiter {
    fn drop(&mut self) {
        let Some(sem) = self.sem.take() else { return };
        sem.shared
            .stop
            .store(true, std::sync::atomic::Ordering::SeqCst);
        if let Some((handle, stop)) = sem.helper {
            let _ = rustix::io::write(&stop, &1u64.to_ne_bytes());
            let _ = handle.join();
        }
        for t in sem.streams {
            t.stop();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Waits until timer `t`, the only source of `w`, has ticked `n` times.
    fn wait_ticks(w: &mut Waiter, t: Token, n: usize) {
        let mut ticks = 0;
        while ticks < n {
            w.wait(Some(1_000_000_000), |tok| {
                assert_eq!(tok, t);
                ticks += 1;
            })
            .expect("wait");
        }
    }

    /// A wait of `timeout_ns` on `w`, which has no source: [`Wake::Continue`] after at least
    /// `min_ns`.
    fn times_out(w: &mut Waiter, timeout_ns: u64, min_ns: u64) {
        let t0 = monotonic_ns();
        let r = w
            .wait(Some(timeout_ns), |_| panic!("no source"))
            .expect("wait");
        assert_eq!(r, Wake::Continue);
        assert!(monotonic_ns() - t0 >= min_ns);
    }

    #[test]
    fn wait_ticked_says_whether_the_clock_ticked() {
        let mut w = Waiter::new().expect("waiter");
        let t = w.add_timer(1_000_000).expect("timer");
        // A wait without a tick is a signal's EINTR; the timer is the only source.
        (0..100)
            .find(|_| w.wait_ticked(t).expect("wait") == Some(true))
            .expect("a 1 ms clock ticks within 100 waits");
        // Woken by `t`, never by the 1 s clock in two 1 ms waits.
        let slow = w.add_timer(1_000_000_000).expect("timer");
        for _ in 0..2 {
            assert_eq!(w.wait_ticked(slow).expect("wait"), Some(false));
        }
    }

    #[test]
    fn a_timer_ticks_on_its_period_and_counts_missed_periods() {
        let mut w = Waiter::new().expect("waiter");
        let t = w.add_timer(2_000_000).expect("timer");
        assert_eq!(w.period_ns(t), 2_000_000);
        let start = monotonic_ns();
        wait_ticks(&mut w, t, 5);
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
        times_out(&mut Waiter::new().expect("waiter"), 5_000_000, 4_000_000);
    }

    #[test]
    fn busy_polling_sees_the_same_ticks_and_timeouts() {
        let mut w = Waiter::new().expect("waiter");
        w.set_busy_poll(true);
        let t = w.add_timer(1_000_000).expect("timer");
        wait_ticks(&mut w, t, 3);
        let mut w = Waiter::new().expect("waiter");
        w.set_busy_poll(true);
        times_out(&mut w, 2_000_000, 2_000_000);
    }

    #[test]
    fn cadence_expects_the_median_interval_after_three() {
        let mut c = Cadence::default();
        for t in [1_000, 2_000, 3_000] {
            c.observe(t);
            assert_eq!(c.expected_ns(), None, "two intervals are not enough");
        }
        // Intervals 1000, 1000, 5000 (one late message): the median ignores the outlier.
        c.observe(8_000);
        assert_eq!(c.expected_ns(), Some(9_000));
        c.observe(8_000);
        assert_eq!(
            c.expected_ns(),
            Some(9_000),
            "a repeated stamp is no interval"
        );
    }

    /// A socket-pair stream in `w`, anticipated and due at `due_ns` (a learned cadence of 1 s
    /// intervals, set directly so the test does not depend on a thread's timing).
    fn anticipated_stream(w: &mut Waiter, due_ns: u64) -> (UnixStream, UnixStream) {
        let (rx, tx) = UnixStream::pair().expect("pair");
        rx.set_nonblocking(true).expect("nonblocking");
        let token = w.add_fd(rx.as_fd(), "test stream").expect("add");
        w.anticipate(token);
        w.cadence.last_ns = due_ns - 1_000_000_000;
        w.cadence.intervals = [1_000_000_000; 3];
        w.cadence.count = 3;
        (rx, tx)
    }

    /// Writes one byte to `tx` after `delay`, from a thread; returns the writer's end.
    fn write_after(
        mut tx: UnixStream,
        delay: std::time::Duration,
    ) -> std::thread::JoinHandle<UnixStream> {
        use std::io::Write;
        std::thread::spawn(move || {
            std::thread::sleep(delay);
            tx.write_all(&[1]).expect("write");
            // Kept open by the caller: a closed peer would read as ready forever.
            tx
        })
    }

    /// One wait of `w` while `tx` is written to after `delay_ms`: it wakes exactly once.
    fn one_wake_on_write(w: &mut Waiter, tx: UnixStream, delay_ms: u64) -> UnixStream {
        let writer = write_after(tx, std::time::Duration::from_millis(delay_ms));
        let mut woke = 0;
        w.wait(Some(5_000_000_000), |_| woke += 1).expect("wait");
        let tx = writer.join().expect("writer");
        assert_eq!(woke, 1);
        tx
    }

    #[test]
    fn a_message_inside_the_spin_window_is_caught_spinning() {
        let mut w = Waiter::new().expect("waiter");
        // The window (±500 ms around a time 10 ms away) is already open: the wait spins.
        w.set_spin_window(500_000_000);
        let (_rx, tx) = anticipated_stream(&mut w, monotonic_ns() + 10_000_000);
        let _tx = one_wake_on_write(&mut w, tx, 10);
        assert_eq!(
            w.spin_stats(),
            SpinStats {
                caught: 1,
                missed: 0
            }
        );
        // The arrival is learned: the next one is due about 1 s (the median interval) later.
        let next = w.cadence.expected_ns().expect("a cadence");
        assert!(next > monotonic_ns() + 500_000_000, "{next}");
    }

    #[test]
    fn an_early_message_is_taken_while_sleeping_and_a_late_one_after_the_window() {
        let mut w = Waiter::new().expect("waiter");
        w.set_spin_window(20_000_000);
        // Due in 400 ms, window from 380 ms; the message comes at 20 ms, while sleeping.
        let t0 = monotonic_ns();
        let (_rx, tx) = anticipated_stream(&mut w, t0 + 400_000_000);
        let tx = one_wake_on_write(&mut w, tx, 20);
        assert!(
            monotonic_ns() - t0 < 380_000_000,
            "woke in the sleep, not the window"
        );
        assert_eq!(w.spin_stats(), SpinStats::default());

        // No message in the window: it runs out (one miss), then the wait sleeps until its
        // timeout, which is kept to the ns by the deadline timer.
        let mut w = Waiter::new().expect("waiter");
        w.set_spin_window(5_000_000);
        let t0 = monotonic_ns();
        let (_rx2, _tx2) = anticipated_stream(&mut w, t0 + 10_000_000);
        let r = w.wait(Some(60_000_000), |_| panic!("no message"));
        assert_eq!(r.expect("wait"), Wake::Continue);
        assert!(monotonic_ns() - t0 >= 60_000_000);
        assert_eq!(
            w.spin_stats(),
            SpinStats {
                caught: 0,
                missed: 1
            }
        );
        // The stream is now overdue past its window: later waits do not spin at all.
        let r = w.wait(Some(20_000_000), |_| panic!("no message"));
        assert_eq!(r.expect("wait"), Wake::Continue);
        assert_eq!(
            w.spin_stats(),
            SpinStats {
                caught: 0,
                missed: 1
            }
        );
        drop(tx);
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
