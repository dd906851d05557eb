//! A robot alarm during the HSES closed loop: vs-fake-hses raises an alarm on the 4th move.
//! vs-robot latches the fault (RobotState `fault_latched`, motion Fault), executes nothing
//! more, and stops its systemd watchdog pings while its driver reports the fault; the
//! controller holds. `vs-robot reset` (the fake's alarm reset succeeds) unlatches it, the
//! pings come back, and the loop servoes again.

mod hses_rig;

use std::os::unix::net::UnixDatagram;
use std::time::{Duration, Instant};

use hses_rig::{hses_rig, vs_robot_reset};
use vservo_tests::{System, distance};

/// The fake watchdog period: pings every 100 ms while healthy.
const WATCHDOG_USEC: u64 = 200_000;

/// WATCHDOG=1 datagrams received during `window`.
fn pings_during(sock: &UnixDatagram, window: Duration) -> usize {
    let mut buf = [0u8; 4096];
    let mut n = 0;
    let t0 = Instant::now();
    while t0.elapsed() < window {
        while let Ok(len) = sock.recv(&mut buf) {
            if String::from_utf8_lossy(&buf[..len])
                .lines()
                .any(|l| l == "WATCHDOG=1")
            {
                n += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    n
}

#[test]
fn a_robot_alarm_latches_stops_the_watchdog_and_only_a_reset_resumes() {
    let mut sys = System::new("hsesfault");
    let rig = hses_rig(&mut sys, &["--alarm-after", "3"]);
    let notify_path = sys.dir.join("robot.notify");
    let notify = UnixDatagram::bind(&notify_path).expect("notify socket");
    notify.set_nonblocking(true).expect("non-blocking");
    let env = [
        ("NOTIFY_SOCKET", notify_path.display().to_string()),
        ("WATCHDOG_USEC", WATCHDOG_USEC.to_string()),
    ];
    let mut obs = sys.observer();
    sys.spawn_env("robot", "vs-robot", &rig.robot, &[], &env);
    sys.spawn("camera", "vs-camera", &rig.camera, &[]);
    sys.spawn("controller", "vs-controller", &rig.controller, &[]);

    assert!(
        obs.wait_for(Duration::from_secs(30), |o| o
            .robot
            .is_some_and(|r| r.fault_latched == 1)),
        "the alarm did not latch\n{}",
        sys.logs()
    );
    let latched = obs.robot.expect("state");
    // Pings already queued before the fault was seen are drained first.
    pings_during(&notify, Duration::from_millis(50));
    let pings = pings_during(&notify, Duration::from_secs(1));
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

    let (code, text) = vs_robot_reset(&rig.robot, "alarm cleared (test)");
    assert_eq!(code, Some(0), "{text}\n{}", sys.logs());
    assert!(
        obs.wait_for(Duration::from_secs(5), |o| o
            .robot
            .is_some_and(|r| r.fault_latched == 0)),
        "still latched after the reset\n{}",
        sys.logs()
    );
    assert!(
        pings_during(&notify, Duration::from_secs(1)) >= 5,
        "no watchdog pings after the reset\n{}",
        sys.logs()
    );
    // The loop servoes again: the robot moves after the reset.
    assert!(
        obs.wait_for(Duration::from_secs(20), |o| o
            .robot
            .is_some_and(|r| distance(r.translation_m, now.translation_m) > 1e-3)),
        "no motion after the reset\n{}",
        sys.logs()
    );
}
