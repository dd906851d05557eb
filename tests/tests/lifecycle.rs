//! Graceful stop and crash recovery: after SIGTERM every daemon exits 0, the robot's last state
//! is Holding and no iceoryx2 file of the system is left; a robot killed with SIGKILL mid-run
//! and restarted cleans up its dead node, rejoins without restarting the others, and the loop
//! converges.

use std::time::Duration;

use vservo_tests::{ControllerState, MotionState, System, base_config, set};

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
    assert!(
        obs.wait_for(Duration::from_secs(15), |o| o
            .controller
            .is_some_and(|c| c.step >= 3)),
        "no servoing\n{}",
        sys.logs()
    );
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
    assert_no_ipc_leftovers(&sys);
}

/// After a clean stop nothing of the system is left but iceoryx2's per-domain global management
/// segment (`<prefix>…_node.<version>.global_mgmt`: a node counter that iceoryx2 0.10 keeps
/// persistent by design, removable only when no process of the domain can run).
pub fn assert_no_ipc_leftovers(sys: &System) {
    let left: Vec<String> = sys
        .ipc_leftovers()
        .into_iter()
        .filter(|f| !f.ends_with(".global_mgmt"))
        .collect();
    assert!(
        left.is_empty(),
        "iceoryx2 files left after a clean stop:\n{}",
        left.join("\n")
    );
}

#[test]
fn robot_killed_and_restarted_rejoins_and_the_loop_converges() {
    let mut sys = System::new("robotkill");
    let mut robot = base_config("robot.toml");
    set(&mut robot, "sim", "motion_time_ms", 200.0);
    let robot = sys.config("robot.toml", robot);
    let mut camera = base_config("camera.toml");
    set(&mut camera, "trigger", "mode", "settled");
    let camera = sys.config("camera.toml", camera);
    let ctl = sys.config("controller.toml", base_config("controller.toml"));
    sys.spawn("robot", "vs-robot", &robot, &[]);
    sys.spawn("camera", "vs-camera", &camera, &[]);
    let summary = sys.dir.join("summary.json");
    let summary_arg = summary.display().to_string();
    sys.spawn(
        "controller",
        "vs-controller",
        &ctl,
        &["--summary", &summary_arg],
    );
    let mut obs = sys.observer();
    assert!(
        obs.wait_for(Duration::from_secs(15), |o| o
            .controller
            .is_some_and(|c| c.step >= 2)),
        "no servoing\n{}",
        sys.logs()
    );
    let old_session = obs.robot.map_or(0, |r| r.session_ns);
    sys.kill("robot");
    sys.spawn("robot2", "vs-robot", &robot, &[]);
    // The new robot publishes (its single-publisher RobotState slot was freed by the dead-node
    // clean-up) and executes the controller's commands.
    assert!(
        obs.wait_for(Duration::from_secs(10), |o| o
            .robot
            .is_some_and(|r| r.session_ns != old_session && r.executed >= 1)),
        "the restarted robot did not rejoin\n{}",
        sys.logs()
    );
    let status = sys.wait_exit("controller", Duration::from_secs(40));
    assert!(
        status.is_some_and(|s| s.success()),
        "controller: {status:?}\n{}",
        sys.logs()
    );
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
