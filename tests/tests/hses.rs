//! The closed loop with `driver = "hses"`: vs-robot drives a `vs-fake-hses` process over UDP
//! (HSES), with vs-camera (sim-points) and vs-controller in step mode, in an isolated system.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::{Duration, Instant};

use controller::summary::Summary;
use vservo_tests::{System, read};

#[test]
fn hses_closed_loop_converges() {
    let mut sys = System::new("hsesloop");
    // After the harness's build step: the run itself must stay short.
    let t0 = Instant::now();
    // The fake starts where the sim driver would: the same scenario, read back to within
    // HSES's units (µm, 0.0001°).
    let rig = sys.hses_rig(&[]);
    let mut obs = sys.start_robot_on_fake(&rig, (2e-6, 1e-5));
    let s: Summary = read(&sys.servo_on_fake(&rig));
    assert!(s.converged, "{s:?}");
    assert_eq!(s.mode, "step");
    let rows = &s.rows;
    assert!(rows.len() >= 6, "{} steps", rows.len());
    assert!(rows[0].limited);
    assert!(s.final_error < 0.02);

    // The robot holds near the desired pose; every command went through, none was late.
    let end = sys.robot_held_at_desired(&mut obs);
    assert!(end.executed as usize > rows.len(), "{end:?}");
    let took = t0.elapsed();
    assert!(took < Duration::from_secs(30), "took {took:?}");

    // It really was the fake that moved: without it the robot's state reads fail (Fault).
    sys.kill_fake_and_see_the_fault(&mut obs);
}
