//! The closed loop with `driver = "hses"`: vs-robot drives a `vs-fake-hses` process over UDP
//! (HSES), with vs-camera (sim-points) and vs-controller in step mode, in an isolated system.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::{Duration, Instant};

use controller::summary::Summary;
use vservo_tests::rig::{pose_error, sim_initial_pose};
use vservo_tests::{System, read};

#[test]
fn hses_closed_loop_converges() {
    let mut sys = System::new("hsesloop");
    // After the harness's build step: the run itself must stay short.
    let t0 = Instant::now();
    // The fake starts where the sim driver would: the same scenario.
    let rig = sys.hses_rig(&[]);
    let mut obs = sys.observer();
    sys.spawn("robot", "vs-robot", &rig.robot, &[]);

    // The pose read back from the fake is the scenario's initial pose.
    let first = sys.robot_up_on_fake(&mut obs);
    let (dt, dr) = pose_error(&first, sim_initial_pose());
    assert!(
        dt < 2e-6 && dr < 1e-5,
        "initial pose {dt} m, {dr} rad off: {first:?}"
    );

    sys.spawn("camera", "vs-camera", &rig.camera, &[]);
    let summary_path = sys.spawn_controller_with_summary(&rig.controller);
    sys.wait_exit_ok("controller", Duration::from_secs(25));
    let s: Summary = read(&summary_path);
    assert!(s.converged, "{s:?}");
    assert_eq!(s.mode, "step");
    let rows = &s.rows;
    assert!(rows.len() >= 6, "{} steps", rows.len());
    assert!(rows[0].limited);
    assert!(s.final_error < 0.02);

    // The robot holds near the desired pose; every command went through, none was late.
    let end = sys.robot_held_at_desired(&mut obs);
    assert_eq!(
        (
            end.rejected_deadline,
            end.rejected_sequence,
            end.rejected_limit,
            end.rejected_invalid
        ),
        (0, 0, 0, 0),
        "{end:?}\n{}",
        sys.logs()
    );
    assert!(end.executed as usize > rows.len(), "{end:?}");
    let took = t0.elapsed();
    assert!(took < Duration::from_secs(30), "took {took:?}");

    // It really was the fake that moved: without it the robot's state reads fail (Fault).
    sys.kill_fake_and_see_the_fault(&mut obs);
}
