//! The closed loop with `driver = "ur"`: vs-robot drives a `vs-fake-ur` process over RTDE and
//! the secondary interface, with vs-camera (sim-points) and vs-controller in step mode, in an
//! isolated system; and a protective stop in the run latches the robot's fault.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::Duration;

use controller::summary::Summary;
use vservo_tests::{MotionState, System, distance, read};

/// The pose read back from the fake (RTDE doubles): (m, rad).
const UR_POSE_TOLERANCE: (f64, f64) = (1e-9, 1e-6);

#[test]
fn ur_closed_loop_converges() {
    let mut sys = System::new("urloop");
    let rig = sys.ur_rig(&[]);
    let mut obs = sys.start_robot_on_fake(&rig, UR_POSE_TOLERANCE);
    let s: Summary = read(&sys.servo_on_fake(&rig));
    assert!(s.converged, "{s:?}");
    assert!(s.rows.len() >= 6, "{} steps", s.rows.len());
    assert!(s.final_error < 0.02);

    let end = sys.robot_held_at_desired(&mut obs);
    assert!(end.executed as usize > s.rows.len(), "{end:?}");

    // It really was the fake: without it, no data packages, and the robot faults.
    sys.kill_fake_and_see_the_fault(&mut obs);
}

#[test]
fn a_protective_stop_in_the_run_latches_and_no_move_follows() {
    let mut sys = System::new("urpstop");
    let rig = sys.ur_rig(&["--protective-stop-after", "2"]);
    let mut obs = sys.start_robot_on_fake(&rig, UR_POSE_TOLERANCE);
    sys.spawn("camera", "vs-camera", &rig.camera, &[]);
    sys.spawn_controller_with_summary(&rig.controller);
    sys.wait_until(&mut obs, Duration::from_secs(20), "no latched fault", |o| {
        o.robot.is_some_and(|r| r.fault_latched == 1)
    });
    let at = obs.robot.expect("state");
    assert_eq!(at.motion_state, MotionState::Fault as u8, "{at:?}");
    // Moves keep being refused while latched; the pose stays where the stop left it.
    std::thread::sleep(Duration::from_millis(800));
    obs.poll();
    let later = obs.robot.expect("state");
    assert_eq!(later.fault_latched, 1);
    assert!(
        distance(later.translation_m, at.translation_m) < 1e-9,
        "moved while latched: {at:?} then {later:?}"
    );
    // The arm's own account: the fake made exactly the 2 moves before its stop, none after
    // (`executed` would not tell: it counts holds too, which a latched robot still carries out).
    let fake_log = std::fs::read_to_string(sys.dir.join("fake.log")).expect("fake log");
    let moves = fake_log
        .lines()
        .filter(|l| l.contains("fake UR: move"))
        .count();
    assert_eq!(moves, 2, "moves made by the arm\n{}", sys.logs());
}

#[test]
fn a_setup_the_controller_refuses_ends_vs_robot_run_with_exit_2() {
    for (fake_args, want) in [
        (
            &["--refuse-protocol"][..],
            "refused RTDE protocol version 2",
        ),
        (
            &["--missing-variable", "runtime_state"][..],
            "runtime_state: NOT_FOUND",
        ),
    ] {
        let mut sys = System::new("urrefused");
        let rig = sys.ur_rig(fake_args);
        sys.spawn("robot", "vs-robot", &rig.robot, &[]);
        let status = sys.wait_exit("robot", Duration::from_secs(10));
        assert_eq!(
            status.and_then(|s| s.code()),
            Some(2),
            "{fake_args:?}\n{}",
            sys.logs()
        );
        assert!(sys.logs().contains(want), "{fake_args:?}\n{}", sys.logs());
    }
}
