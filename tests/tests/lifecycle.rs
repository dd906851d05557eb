//! Graceful stop and crash recovery: after SIGTERM every daemon exits 0, the robot's last state
//! is Holding and no iceoryx2 file of the system is left; a robot killed with SIGKILL mid-run
//! and restarted cleans up its dead node, rejoins without restarting the others, and the loop
//! converges.

use std::time::Duration;

use vservo_tests::{ControllerState, MotionState, System, base_config, robot_config, set};

#[test]
fn sigterm_stops_everything_holding_and_leaves_no_ipc_files() {
    let mut sys = System::new("cleanstop");
    let (robot, camera, mut ctl) = sys.stream_rig(0.05, 200.0);
    set(&mut ctl, "timing", "command_deadline_ms", 5000.0);
    let ctl = sys.config("controller.toml", ctl);
    sys.spawn("robot", "vs-robot", &robot, &[]);
    sys.spawn("camera", "vs-camera", &camera, &[]);
    sys.spawn("controller", "vs-controller", &ctl, &[]);
    let mut obs = sys.observer();
    sys.wait_until(&mut obs, Duration::from_secs(15), "no servoing", |o| {
        o.controller.is_some_and(|c| c.step >= 3)
    });
    // The robot first, while it is moving: it must stop and hold by itself.
    sys.stop("robot", Duration::from_secs(5));
    obs.poll();
    assert_eq!(
        obs.robot_motion(),
        Some(MotionState::Holding),
        "the robot's last state is not Holding\n{}",
        sys.logs()
    );
    for name in ["controller", "camera"] {
        sys.stop(name, Duration::from_secs(5));
    }
    drop(obs);
    sys.assert_no_ipc_leftovers();
}

#[test]
fn robot_killed_and_restarted_rejoins_and_the_loop_converges() {
    let mut sys = System::new("robotkill");
    let (robot, _) = sys.start_robot_and_camera(robot_config(200.0), "settled");
    let ctl = sys.config("controller.toml", base_config("controller.toml"));
    sys.spawn_controller_with_summary(&ctl);
    let mut obs = sys.observer();
    sys.wait_until(&mut obs, Duration::from_secs(15), "no servoing", |o| {
        o.controller.is_some_and(|c| c.step >= 2)
    });
    let old_session = obs.robot.map_or(0, |r| r.session_ns);
    sys.kill("robot");
    sys.spawn("robot2", "vs-robot", &robot, &[]);
    // The new robot publishes (its single-publisher RobotState slot was freed by the dead-node
    // clean-up) and executes the controller's commands.
    sys.wait_until(
        &mut obs,
        Duration::from_secs(10),
        "the restarted robot did not rejoin",
        |o| {
            o.robot
                .is_some_and(|r| r.session_ns != old_session && r.executed >= 1)
        },
    );
    sys.wait_exit_ok("controller", Duration::from_secs(40));
    obs.poll();
    assert_eq!(obs.controller_state(), Some(ControllerState::Converged));
    let r = obs.robot.unwrap_or_default();
    assert_eq!((r.executed_late, r.executed_over_limit), (0, 0));
    let log = std::fs::read_to_string(sys.dir.join("robot2.log")).unwrap_or_default();
    assert!(
        log.contains("removed the resources of dead iceoryx2 nodes"),
        "the restarted robot did not clean up its dead node:\n{log}"
    );
}
