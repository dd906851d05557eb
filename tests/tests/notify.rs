//! systemd notifications: every daemon, run with a fake `NOTIFY_SOCKET` (a Unix datagram socket
//! this test binds) and `WATCHDOG_USEC`, sends READY=1 once its services are open, then repeated
//! WATCHDOG=1 at about half the watchdog period and STATUS= lines with its state, and STOPPING=1
//! after SIGTERM, nothing after it.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::fmt::Write as _;
use std::os::fd::AsFd;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::time::{Duration, Instant};

use ipc_types::uds::{enable, recv_with};
use vservo_tests::System;

/// The fake watchdog period: pings are expected every 100 ms.
const WATCHDOG_USEC: u64 = 200_000;

struct FakeSystemd {
    sock: UnixDatagram,
    /// (kernel receive time, datagram) in arrival order. The kernel stamps each datagram as it
    /// is queued (SO_TIMESTAMPNS), which is when systemd would see it: the gaps are the
    /// daemon's, whatever delays this test's own polling thread on a loaded machine.
    messages: Vec<(Duration, String)>,
}

impl FakeSystemd {
    fn bind(path: &Path) -> Self {
        let sock = UnixDatagram::bind(path).expect("binding the notify socket");
        sock.set_nonblocking(true).expect("non-blocking socket");
        enable::<libc::timespec>(sock.as_fd()).expect("SO_TIMESTAMPNS");
        Self {
            sock,
            messages: Vec::new(),
        }
    }

    /// One datagram and its kernel receive stamp, or `None` when none is queued.
    fn recv_stamped(&self) -> Option<(Duration, String)> {
        let mut buf = [0u8; 4096];
        let (n, ts) = recv_with::<libc::timespec>(self.sock.as_fd(), &mut buf).ok()?;
        let stamp = ts.map(|ts| {
            Duration::new(
                u64::try_from(ts.tv_sec).unwrap_or(0),
                u32::try_from(ts.tv_nsec).unwrap_or(0),
            )
        });
        let stamp = stamp.expect("the kernel stamps every datagram (SO_TIMESTAMPNS)");
        Some((stamp, String::from_utf8_lossy(&buf[..n]).into_owned()))
    }

    fn drain(&mut self) {
        while let Some(m) = self.recv_stamped() {
            self.messages.push(m);
        }
    }

    /// Indices of the datagrams with a line `line` (exact) or starting with `line` if it ends
    /// with `=`.
    fn find(&self, line: &str) -> Vec<usize> {
        self.messages
            .iter()
            .enumerate()
            .filter(|(_, (_, m))| {
                m.lines().any(|l| {
                    if line.ends_with('=') {
                        l.starts_with(line)
                    } else {
                        l == line
                    }
                })
            })
            .map(|(i, _)| i)
            .collect()
    }

    fn dump(&self) -> String {
        let t0 = self.messages.first().map(|m| m.0);
        let mut out = String::new();
        for (t, m) in &self.messages {
            let dt = t0.map_or(0.0, |t0| t.saturating_sub(t0).as_secs_f64());
            let _ = writeln!(out, "  {dt:7.3} {m:?}");
        }
        out
    }
}

/// Checks READY → repeated WATCHDOG → STATUS → STOPPING for one daemon's datagrams.
fn check_sequence(name: &str, n: &FakeSystemd, status_must_contain: &str) {
    let dump = n.dump();
    let ready = n.find("READY=1");
    let pings = n.find("WATCHDOG=1");
    let statuses = n.find("STATUS=");
    let stopping = n.find("STOPPING=1");
    assert_eq!(
        ready,
        vec![0],
        "{name}: READY=1 must come first, once\n{dump}"
    );
    assert_eq!(stopping.len(), 1, "{name}: one STOPPING=1\n{dump}");
    assert_eq!(
        stopping[0],
        n.messages.len() - 1,
        "{name}: nothing after STOPPING=1\n{dump}"
    );
    // Repeated pings, all between READY and STOPPING.
    assert!(pings.len() >= 5, "{name}: too few pings\n{dump}");
    assert!(
        pings.iter().all(|&i| i > ready[0] && i < stopping[0]),
        "{name}: pings outside READY..STOPPING\n{dump}"
    );
    // systemd's contract: it kills a unit whose pings are WATCHDOG_USEC apart, so every gap
    // (from READY on, which starts the watchdog clock) must be shorter. The daemon aims at
    // half of it, so this fails only when a ping is a whole half period late.
    let period = Duration::from_micros(WATCHDOG_USEC);
    let at = |i: usize| n.messages[i].0;
    let mut marks = vec![at(ready[0])];
    marks.extend(pings.iter().map(|&i| at(i)));
    for w in marks.windows(2) {
        let gap = w[1].saturating_sub(w[0]);
        assert!(
            gap < period,
            "{name}: watchdog gap {gap:?}, systemd needs < {period:?}\n{dump}"
        );
    }
    // Not more often than every half period (the daemon's own clock spaces them; +2 allows
    // for the first and last ping's send delay): pinging on every loop cycle would fail.
    let half = period / 2;
    let span = at(*pings.last().expect("pings")).saturating_sub(at(ready[0]));
    let most = (span.as_nanos() / half.as_nanos()) as usize + 2;
    assert!(
        pings.len() <= most,
        "{name}: {} pings in {span:?}, at most {most} at one per {half:?}\n{dump}",
        pings.len()
    );
    // A status line after the first ping (the state is reported while running).
    let first_ping = pings[0];
    let later: Vec<&str> = statuses
        .iter()
        .filter(|&&i| i > first_ping && i < stopping[0])
        .flat_map(|&i| n.messages[i].1.lines())
        .filter_map(|l| l.strip_prefix("STATUS="))
        .collect();
    assert!(
        later.iter().any(|s| s.contains(status_must_contain)),
        "{name}: no STATUS= with {status_must_contain:?} while running\n{dump}"
    );
}

#[test]
fn daemons_notify_ready_watchdog_status_stopping() {
    let mut sys = System::new("notify");
    let (robot, camera, ctl) = sys.stream_rig(0.05, 200.0);
    let ctl = sys.config("controller.toml", ctl);

    let daemons = [
        ("robot", "vs-robot", robot, "executed"),
        ("camera", "vs-camera", camera, "Publishing, frame"),
        ("controller", "vs-controller", ctl, "Servoing step"),
    ];
    let mut sockets = Vec::new();
    for (name, bin, cfg, _) in &daemons {
        let path = sys.dir.join(format!("{name}.notify"));
        sockets.push(FakeSystemd::bind(&path));
        let env = [
            ("NOTIFY_SOCKET", path.display().to_string()),
            ("WATCHDOG_USEC", WATCHDOG_USEC.to_string()),
        ];
        sys.spawn_env(name, bin, cfg, &[], &env);
    }
    // Run until every daemon is ready and the controller servoes, then ~1 s more.
    let t0 = Instant::now();
    let mut servoing_since = None;
    while t0.elapsed() < Duration::from_secs(15) {
        for s in &mut sockets {
            s.drain();
        }
        if servoing_since.is_none()
            && sockets[2]
                .messages
                .iter()
                .any(|(_, m)| m.contains("Servoing step"))
        {
            servoing_since = Some(Instant::now());
        }
        if servoing_since.is_some_and(|t| t.elapsed() > Duration::from_secs(1)) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(
        servoing_since.is_some(),
        "the controller never reported servoing\n{}\n{}",
        sockets[2].dump(),
        sys.logs()
    );
    for (name, ..) in daemons.iter().rev() {
        sys.stop(name, Duration::from_secs(5));
    }
    for s in &mut sockets {
        s.drain();
    }
    for ((name, _, _, status), n) in daemons.iter().zip(&sockets) {
        check_sequence(name, n, status);
    }
}
