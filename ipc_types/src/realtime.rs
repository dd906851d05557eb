//! The `[realtime]` section every daemon's config shares, and applying it at start.
//!
//! ```toml
//! [realtime]
//! sched_fifo_priority = 0   # 0 = off (SCHED_OTHER), 1..99: SCHED_FIFO at this priority
//! mlockall = false          # lock current and future memory (no page faults in the loop)
//! cpu_affinity = []         # CPU cores the process may run on; empty = all
//! busy_poll = false         # spin on the event set instead of sleeping in epoll_wait
//! spin_window_us = 0        # spin only ± this long around the main input's expected arrival
//! ```
//!
//! `busy_poll` trades a whole core for the wake-up latency (the scheduler no longer has to wake
//! the loop). Use it with SCHED_OTHER, or on a core of its own: a SCHED_FIFO spinner starves
//! every other task on its core and is itself stopped by the kernel's RT throttling (50 ms of
//! every second by default), which shows as 30-40 ms latency spikes (docs/BENCHMARKS.md).
//!
//! `spin_window_us` spins only around the expected arrival of the daemon's main periodic input
//! (the controller's frames, the robot's commands; [`crate::wait::Waiter::anticipate`]) and
//! sleeps otherwise: at 100 Hz a 100 µs window costs at most 2 % of a core. It is exclusive
//! with `busy_poll` (which spins all the time). With `[ipc] event = "semaphore"` both spin on
//! the main stream's semaphore (`sem_trywait`, no system call) instead of a zero-timeout
//! `epoll_wait`.
//!
//! Each knob is applied independently; one refused for lack of privilege (CAP_SYS_NICE /
//! RLIMIT_RTPRIO, CAP_IPC_LOCK / RLIMIT_MEMLOCK) or an unavailable core logs a warning and the
//! daemon goes on without it (never a crash). Invalid values are configuration errors (exit 2).
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use serde::Deserialize;

use crate::config::{Check, ConfigError};

/// Highest SCHED_FIFO priority on Linux.
pub const MAX_FIFO_PRIORITY: u8 = 99;
/// Largest core index accepted in `cpu_affinity` (the size of a `cpu_set_t`).
pub const MAX_CPU: usize = 1023;
/// Largest `spin_window_us`.
pub const MAX_SPIN_WINDOW_US: u32 = 100_000;

#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeSection {
    pub sched_fifo_priority: u8,
    pub mlockall: bool,
    pub cpu_affinity: Vec<usize>,
    pub busy_poll: bool,
    pub spin_window_us: u32,
}

static BUSY_POLL: AtomicBool = AtomicBool::new(false);
static SPIN_WINDOW_NS: AtomicU64 = AtomicU64::new(0);

/// Whether [`apply`] asked this process's [`crate::wait::Waiter`]s to busy-poll.
pub fn busy_poll() -> bool {
    BUSY_POLL.load(Ordering::Relaxed)
}

/// The spin window [`apply`] set for this process's [`crate::wait::Waiter`]s (ns, 0: off).
pub fn spin_window_ns() -> u64 {
    SPIN_WINDOW_NS.load(Ordering::Relaxed)
}

/// What [`apply`] achieved, one entry per requested knob.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Applied {
    pub sched_fifo: Option<Result<u8, String>>,
    pub mlockall: Option<Result<(), String>>,
    pub cpu_affinity: Option<Result<(), String>>,
}

impl Applied {
    /// True if every requested knob took effect.
    pub fn all_ok(&self) -> bool {
        self.sched_fifo.as_ref().is_none_or(Result::is_ok)
            && self.mlockall.as_ref().is_none_or(Result::is_ok)
            && self.cpu_affinity.as_ref().is_none_or(Result::is_ok)
    }
}

impl RealtimeSection {
    /// Range checks; errors name the file, `realtime.<key>` and what is allowed.
    pub fn validate(&self, check: &Check) -> Result<(), ConfigError> {
        let bad = |key: &str, value: String, allowed: &str| {
            check.invalid(&format!("realtime.{key}"), &value, allowed)
        };
        if self.sched_fifo_priority > MAX_FIFO_PRIORITY {
            return Err(bad(
                "sched_fifo_priority",
                self.sched_fifo_priority.to_string(),
                "0 (off) or 1 ..= 99",
            ));
        }
        if self.spin_window_us > MAX_SPIN_WINDOW_US {
            return Err(bad(
                "spin_window_us",
                self.spin_window_us.to_string(),
                "0 (off) ..= 100000",
            ));
        }
        if self.spin_window_us > 0 && self.busy_poll {
            return Err(bad(
                "spin_window_us",
                self.spin_window_us.to_string(),
                "0 with busy_poll = true (busy polling already spins all the time)",
            ));
        }
        let mut seen = [false; MAX_CPU + 1];
        for &c in &self.cpu_affinity {
            match seen.get_mut(c) {
                None => return Err(bad("cpu_affinity", c.to_string(), "cores 0 ..= 1023")),
                Some(s) if *s => {
                    return Err(bad(
                        "cpu_affinity",
                        c.to_string(),
                        "every core at most once",
                    ));
                }
                Some(s) => *s = true,
            }
        }
        Ok(())
    }

    pub fn is_off(&self) -> bool {
        self.sched_fifo_priority == 0
            && !self.mlockall
            && self.cpu_affinity.is_empty()
            && !self.busy_poll
            && self.spin_window_us == 0
    }
}

fn errno_text() -> String {
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(libc::EPERM) => format!("{e} (needs CAP_SYS_NICE / RLIMIT_RTPRIO or root)"),
        Some(libc::ENOMEM | libc::EAGAIN) => {
            format!("{e} (needs CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK)")
        }
        _ => e.to_string(),
    }
}

/// Applies the section to the calling process (all its threads created afterwards inherit
/// the policy and the affinity). Never fails: a refused knob is logged as a warning and
/// reported in the result.
pub fn apply(daemon: &str, r: &RealtimeSection) -> Applied {
    let mut out = Applied::default();
    BUSY_POLL.store(r.busy_poll, Ordering::Relaxed);
    SPIN_WINDOW_NS.store(u64::from(r.spin_window_us) * 1000, Ordering::Relaxed);
    if r.spin_window_us > 0 {
        tracing::info!(
            daemon,
            window_us = r.spin_window_us,
            "spinning around the expected arrival of the main input"
        );
    }
    if r.busy_poll {
        tracing::info!(
            daemon,
            "busy-polling: the event loop spins instead of sleeping"
        );
        if r.cpu_affinity.is_empty() {
            tracing::warn!(
                daemon,
                "busy_poll without cpu_affinity: the spinning loop competes with every other \
                 process for all cores"
            );
        }
    }
    if !r.cpu_affinity.is_empty() {
        // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET is given indices below
        // CPU_SETSIZE (validated ≤ MAX_CPU = 1023); sched_setaffinity reads `size` bytes.
        let res = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for &c in &r.cpu_affinity {
                if c <= MAX_CPU {
                    libc::CPU_SET(c, &mut set);
                }
            }
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &raw const set)
                == 0
            {
                Ok(())
            } else {
                Err(errno_text())
            }
        };
        match &res {
            Ok(()) => tracing::info!(daemon, cores = ?r.cpu_affinity, "CPU affinity set"),
            Err(e) => tracing::warn!(
                daemon,
                cores = ?r.cpu_affinity,
                "cpu_affinity not applied: {e}; running on all cores"
            ),
        }
        out.cpu_affinity = Some(res);
    }
    if r.mlockall {
        // SAFETY: plain syscall with flag constants.
        let res = if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
            Ok(())
        } else {
            Err(errno_text())
        };
        match &res {
            Ok(()) => tracing::info!(daemon, "memory locked (mlockall)"),
            Err(e) => tracing::warn!(
                daemon,
                "mlockall not applied: {e}; memory may be paged (page faults in the loop)"
            ),
        }
        out.mlockall = Some(res);
    }
    if r.sched_fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: i32::from(r.sched_fifo_priority.min(MAX_FIFO_PRIORITY)),
        };
        // SAFETY: `param` is a valid sched_param for the duration of the call.
        let res = if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &raw const param) } == 0
        {
            Ok(r.sched_fifo_priority)
        } else {
            Err(errno_text())
        };
        match &res {
            Ok(p) => tracing::info!(daemon, priority = p, "SCHED_FIFO set"),
            Err(e) => tracing::warn!(
                daemon,
                priority = r.sched_fifo_priority,
                "SCHED_FIFO not applied: {e}; running SCHED_OTHER"
            ),
        }
        out.sched_fifo = Some(res);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check() -> Check {
        Check::new(std::path::Path::new("x.toml"))
    }

    fn parse(text: &str) -> Result<RealtimeSection, toml::de::Error> {
        #[derive(Deserialize)]
        struct F {
            #[serde(default)]
            realtime: RealtimeSection,
        }
        toml::from_str::<F>(text).map(|f| f.realtime)
    }

    #[test]
    fn absent_section_is_off() {
        let r = parse("").unwrap();
        assert!(r.is_off());
        assert!(r.validate(&check()).is_ok());
        assert_eq!(apply("test", &r), Applied::default());
    }

    #[test]
    fn parses_every_knob() {
        let r = parse(
            "[realtime]\nsched_fifo_priority = 80\nmlockall = true\ncpu_affinity = [1]\n\
             busy_poll = true\n",
        )
        .unwrap();
        assert!(r.busy_poll);
        let w = parse("[realtime]\nspin_window_us = 150\n").unwrap();
        assert_eq!(w.spin_window_us, 150);
        assert!(!w.is_off());
        assert!(w.validate(&check()).is_ok());
        assert_eq!(r.sched_fifo_priority, 80);
        assert!(r.mlockall);
        assert_eq!(r.cpu_affinity, vec![1]);
        assert!(r.validate(&check()).is_ok());
    }

    #[test]
    fn rejects_bad_values() {
        assert!(
            parse("[realtime]\nsched_fifo = 5\n").is_err(),
            "unknown key"
        );
        assert!(parse("[realtime]\nsched_fifo_priority = -1\n").is_err());
        assert!(parse("[realtime]\ncpu_affinity = [-1]\n").is_err());
        let high = parse("[realtime]\nsched_fifo_priority = 100\n").unwrap();
        let e = high.validate(&check()).unwrap_err().to_string();
        assert!(e.contains("realtime.sched_fifo_priority"), "{e}");
        let far = parse("[realtime]\ncpu_affinity = [4096]\n").unwrap();
        assert!(far.validate(&check()).is_err());
        let twice = parse("[realtime]\ncpu_affinity = [0, 0]\n").unwrap();
        assert!(twice.validate(&check()).is_err());
        let wide = parse("[realtime]\nspin_window_us = 100001\n").unwrap();
        let e = wide.validate(&check()).unwrap_err().to_string();
        assert!(e.contains("realtime.spin_window_us"), "{e}");
        let both = parse("[realtime]\nspin_window_us = 100\nbusy_poll = true\n").unwrap();
        let e = both.validate(&check()).unwrap_err().to_string();
        assert!(e.contains("busy_poll"), "{e}");
    }

    #[test]
    fn applying_never_fails_and_reports_each_knob() {
        // Affinity to core 0 always exists; SCHED_FIFO / mlockall may be refused here
        // (unprivileged): either way apply returns a report instead of failing.
        let r = RealtimeSection {
            sched_fifo_priority: 0,
            mlockall: false,
            cpu_affinity: vec![0],
            busy_poll: false,
            spin_window_us: 0,
        };
        let a = apply("test", &r);
        assert!(a.cpu_affinity.is_some());
        assert!(a.sched_fifo.is_none() && a.mlockall.is_none());
        // Restore: every core again, for the other tests in this process.
        let n = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
        let all = RealtimeSection {
            cpu_affinity: (0..n.min(MAX_CPU + 1)).collect(),
            ..RealtimeSection::default()
        };
        let _ = apply("test", &all);
    }
}
