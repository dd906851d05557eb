//! The closed loop with `driver = "hses"`: vs-robot drives a `vs-fake-hses` process over UDP
//! (HSES), with vs-camera (sim-points) and vs-controller in step mode, in an isolated system.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

mod hses_rig;

use std::time::{Duration, Instant};

use controller::summary::Summary;
use hses_rig::{hses_rig, sim_initial_pose};
use nalgebra::{Quaternion, UnitQuaternion};
use vservo_tests::{DESIRED_EE_M, MotionState, System, distance, read};

#[test]
fn hses_closed_loop_converges() {
    let mut sys = System::new("hsesloop");
    // After the harness's build step: the run itself must stay short.
    let t0 = Instant::now();
    // The fake starts where the sim driver would: the same scenario (same --start convention:
    // mm and degrees, R = Rz·Ry·Rx, as sim.initial_rpy_deg).
    let (t_mm, rpy_deg) = sim_initial_pose();
    let rig = hses_rig(&mut sys, &[]);
    let mut obs = sys.observer();
    sys.spawn("robot", "vs-robot", &rig.robot, &[]);

    // The pose read back from the fake is the scenario's initial pose.
    sys.wait_until(
        &mut obs,
        Duration::from_secs(10),
        "vs-robot did not come up on the fake",
        |o| o.robot_motion() == Some(MotionState::Settled),
    );
    let first = obs.robot.expect("robot state");
    let p0 = first.translation_m;
    let want = t_mm.map(|v| v * 1e-3);
    assert!(
        distance(p0, want) < 2e-6,
        "initial position {p0:?}, want {want:?}"
    );
    let [x, y, z, w] = first.rotation_xyzw;
    let q = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    let [r, p, yaw] = rpy_deg.map(f64::to_radians);
    let angle = q.angle_to(&UnitQuaternion::from_euler_angles(r, p, yaw));
    assert!(angle < 1e-5, "initial orientation {angle} rad off");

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
    sys.kill("fake");
    assert!(
        obs.wait_for(Duration::from_secs(5), |o| o.robot_motion()
            == Some(MotionState::Fault)),
        "robot state without the controller: {:?}\n{}",
        obs.robot_motion(),
        sys.logs()
    );
}
