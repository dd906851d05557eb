//! The closed loop with `driver = "ur"`: vs-robot drives a `vs-fake-ur` process over RTDE and
//! the secondary interface, with vs-camera (sim-points) and vs-controller in step mode, in an
//! isolated system; and a protective stop in the run latches the robot's fault.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

mod ur_rig;

use std::time::Duration;

use controller::summary::Summary;
use nalgebra::{Quaternion, UnitQuaternion};
use ur_rig::{sim_initial_pose, ur_rig};
use vservo_tests::{DESIRED_EE_M, MotionState, System, distance, read};

#[test]
fn ur_closed_loop_converges() {
    let mut sys = System::new("urloop");
    let (t_mm, rpy_deg) = sim_initial_pose();
    let rig = ur_rig(&mut sys, &[]);
    let mut obs = sys.observer();
    sys.spawn("robot", "vs-robot", &rig.robot, &[]);
    sys.wait_until(
        &mut obs,
        Duration::from_secs(10),
        "vs-robot did not come up on the fake",
        |o| o.robot_motion() == Some(MotionState::Settled),
    );
    let first = obs.robot.expect("robot state");
    let want = t_mm.map(|v| v * 1e-3);
    assert!(
        distance(first.translation_m, want) < 1e-9,
        "initial position {:?}, want {want:?}",
        first.translation_m
    );
    let [x, y, z, w] = first.rotation_xyzw;
    let q = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    let [r, p, yaw] = rpy_deg.map(f64::to_radians);
    let angle = q.angle_to(&UnitQuaternion::from_euler_angles(r, p, yaw));
    assert!(angle < 1e-6, "initial orientation {angle} rad off");

    sys.spawn("camera", "vs-camera", &rig.camera, &[]);
    let summary_path = sys.spawn_controller_with_summary(&rig.controller);
    sys.wait_exit_ok("controller", Duration::from_secs(25));
    let s: Summary = read(&summary_path);
    assert!(s.converged, "{s:?}");
    assert!(s.rows.len() >= 6, "{} steps", s.rows.len());
    assert!(s.final_error < 0.02);

    sys.wait_until(&mut obs, Duration::from_secs(3), "robot not holding", |o| {
        o.robot_motion() == Some(MotionState::Holding)
    });
    let end = obs.robot.expect("robot state");
    let err = distance(end.translation_m, DESIRED_EE_M);
    assert!(
        err < 0.03,
        "end effector {err:.4} m from the desired position"
    );
    assert_eq!(
        (
            end.rejected_deadline,
            end.rejected_sequence,
            end.rejected_limit,
            end.rejected_invalid,
            end.rejected_envelope
        ),
        (0, 0, 0, 0, 0),
        "{end:?}\n{}",
        sys.logs()
    );
    assert!(end.executed as usize > s.rows.len(), "{end:?}");

    // It really was the fake: without it, no data packages, and the robot faults.
    sys.kill("fake");
    assert!(
        obs.wait_for(Duration::from_secs(5), |o| o.robot_motion()
            == Some(MotionState::Fault)),
        "robot state without the controller: {:?}\n{}",
        obs.robot_motion(),
        sys.logs()
    );
}

#[test]
fn a_protective_stop_in_the_run_latches_and_no_move_follows() {
    let mut sys = System::new("urpstop");
    let rig = ur_rig(&mut sys, &["--protective-stop-after", "2"]);
    let mut obs = sys.observer();
    sys.spawn("robot", "vs-robot", &rig.robot, &[]);
    sys.wait_until(&mut obs, Duration::from_secs(10), "robot not up", |o| {
        o.robot_motion() == Some(MotionState::Settled)
    });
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
        let rig = ur_rig(&mut sys, fake_args);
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
