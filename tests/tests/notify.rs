//! systemd notifications: every daemon, run with a fake `NOTIFY_SOCKET` (a Unix datagram socket
//! this test binds) and `WATCHDOG_USEC`, sends READY=1 once its services are open, then repeated
//! WATCHDOG=1 at about half the watchdog period and STATUS= lines with its state, and STOPPING=1
//! after SIGTERM, nothing after it.

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::time::{Duration, Instant};

use vservo_tests::System;

/// The fake watchdog period: pings are expected every 100 ms.
const WATCHDOG_USEC: u64 = 200_000;

struct FakeSystemd {
    sock: UnixDatagram,
    /// (arrival, datagram) in arrival order.
    messages: Vec<(Instant, String)>,
}

impl FakeSystemd {
    fn bind(path: &Path) -> Self {
        let sock = UnixDatagram::bind(path).expect("binding the notify socket");
        sock.set_nonblocking(true).expect("non-blocking socket");
        Self {
            sock,
            messages: Vec::new(),
        }
    }

    fn drain(&mut self) {
        let mut buf = [0u8; 4096];
        while let Ok(n) = self.sock.recv(&mut buf) {
            let text = String::from_utf8_lossy(&buf[..n]).into_owned();
            self.messages.push((Instant::now(), text));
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
            let dt = t0.map_or(0.0, |t0| t.duration_since(t0).as_secs_f64());
            out.push_str(&format!("  {dt:7.3} {m:?}\n"));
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
    // Repeated pings, about every WATCHDOG_USEC / 2, all between READY and STOPPING.
    assert!(pings.len() >= 5, "{name}: too few pings\n{dump}");
    assert!(
        pings.iter().all(|&i| i > ready[0] && i < stopping[0]),
        "{name}: pings outside READY..STOPPING\n{dump}"
    );
    let half = Duration::from_micros(WATCHDOG_USEC / 2);
    for w in pings.windows(2) {
        let gap = n.messages[w[1]].0.duration_since(n.messages[w[0]].0);
        assert!(
            gap + Duration::from_millis(30) >= half && gap < 2 * half,
            "{name}: ping gap {gap:?}, expected about {half:?} (< the watchdog period)\n{dump}"
        );
    }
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
