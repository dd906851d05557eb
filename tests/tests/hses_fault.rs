//! A robot alarm during the HSES closed loop: vs-fake-hses raises an alarm on the 4th move.
//! vs-robot latches the fault (RobotState `fault_latched`, motion Fault), executes nothing
//! more, and stops its systemd watchdog pings while its driver reports the fault; the
//! controller holds. `vs-robot reset` (the fake's alarm reset succeeds) unlatches it, the
//! pings come back, and the loop servoes again.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use vservo_tests::{System, distance};

/// The fake watchdog period: pings every 100 ms while healthy.
const WATCHDOG_USEC: u64 = 200_000;

/// The fake service manager: reads vs-robot's `NOTIFY_SOCKET` datagrams as they come, on its
/// own thread, and keeps every line with the time it was read.
///
/// Read continuously, not only while counting: a Unix datagram socket queues at most
/// `net.unix.max_dgram_qlen` (10) datagrams, and the daemon's notify send blocks once that
/// queue is full, stopping its whole loop (moves, state reads, RobotStates). A test that read
/// the socket only after the latch froze the robot whenever the alarm took longer than ten
/// pings (~1 s) to come, i.e. under load.
struct Notifications {
    lines: Arc<Mutex<Vec<(Instant, String)>>>,
    stop: Arc<AtomicBool>,
    reader: Option<JoinHandle<()>>,
}

impl Notifications {
    fn bind(path: &Path) -> Self {
        let sock =
            UnixDatagram::bind(path).unwrap_or_else(|e| panic!("binding {}: {e}", path.display()));
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap_or_else(|e| panic!("notify socket read timeout: {e}"));
        let lines = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (l, st) = (Arc::clone(&lines), Arc::clone(&stop));
        let reader = std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while !st.load(Ordering::Relaxed) {
                if let Ok(len) = sock.recv(&mut buf) {
                    let at = Instant::now();
                    let text = String::from_utf8_lossy(&buf[..len]).into_owned();
                    let mut l = l.lock().unwrap_or_else(PoisonError::into_inner);
                    l.extend(text.lines().map(|line| (at, line.to_owned())));
                }
            }
        });
        Self {
            lines,
            stop,
            reader: Some(reader),
        }
    }

    fn lines(&self) -> Vec<(Instant, String)> {
        self.lines
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// `WATCHDOG=1` pings read in `[from, to)`.
    fn pings_between(&self, from: Instant, to: Instant) -> usize {
        self.lines()
            .iter()
            .filter(|(at, l)| l == "WATCHDOG=1" && *at >= from && *at < to)
            .count()
    }
}

impl Drop for Notifications {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(r) = self.reader.take() {
            r.join().ok();
        }
    }
}

#[test]
fn a_robot_alarm_latches_stops_the_watchdog_and_only_a_reset_resumes() {
    let mut sys = System::new("hsesfault");
    let rig = sys.hses_rig(&["--alarm-after", "3"]);
    let notify_path = sys.dir.join("robot.notify");
    let notify = Notifications::bind(&notify_path);
    let env = [
        ("NOTIFY_SOCKET", notify_path.display().to_string()),
        ("WATCHDOG_USEC", WATCHDOG_USEC.to_string()),
    ];
    let mut obs = sys.observer();
    sys.spawn_env("robot", "vs-robot", &rig.robot, &[], &env);
    sys.spawn("camera", "vs-camera", &rig.camera, &[]);
    sys.spawn("controller", "vs-controller", &rig.controller, &[]);

    sys.wait_until(
        &mut obs,
        Duration::from_secs(30),
        "the alarm did not latch",
        |o| o.robot.is_some_and(|r| r.fault_latched == 1),
    );
    let latched = obs.robot.expect("state");
    // The driver faults for at least 1 s after the status line that reports the latch: no ping
    // after that line (the daemon sends its status before its ping in each cycle, on the same
    // socket, so the order of the lines is exact whatever the scheduling).
    let latched_line = |lines: &[(Instant, String)]| {
        lines
            .iter()
            .position(|(_, l)| l.starts_with("STATUS=FAULT LATCHED"))
    };
    let first = sys.poll_until(
        Duration::from_secs(5),
        Duration::from_millis(5),
        || format!("no FAULT LATCHED status line: {:?}", notify.lines()),
        || latched_line(&notify.lines()),
    );
    let seen_at = notify.lines()[first].0;
    std::thread::sleep(
        (seen_at + Duration::from_secs(1)).saturating_duration_since(Instant::now()),
    );
    let pings = notify.lines()[first..]
        .iter()
        .filter(|(_, l)| l == "WATCHDOG=1")
        .count();
    assert_eq!(
        pings,
        0,
        "watchdog pings while the driver faults\n{}",
        sys.logs()
    );
    obs.poll();
    let now = obs.robot.expect("state");
    // (Not `executed`: it counts holds too, and the controller's hold after the fault is one.)
    assert_eq!(
        now.translation_m, latched.translation_m,
        "moved after the fault"
    );

    sys.reset_robot(&mut obs, &rig.robot, "alarm cleared (test)", &[]);
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs(1));
    let pings = notify.pings_between(t0, t0 + Duration::from_secs(1));
    assert!(
        pings >= 5,
        "{pings} watchdog pings in the 1 s after the reset\n{}",
        sys.logs()
    );
    // The loop servoes again: the robot moves after the reset.
    sys.wait_until(
        &mut obs,
        Duration::from_secs(20),
        "no motion after the reset",
        |o| {
            o.robot
                .is_some_and(|r| distance(r.translation_m, now.translation_m) > 1e-3)
        },
    );
}
