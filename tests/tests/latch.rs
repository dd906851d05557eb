//! A latched fault: a vs-robot that finds its latch file (left by a faulted predecessor) starts
//! with no servo power, refuses every move and reports Fault; a kill -9 and a restart leave it
//! latched; only `vs-robot reset` (a person's act, through the running daemon) clears it, after
//! which moves execute again. With no daemon running, `vs-robot reset` removes the file.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::PathBuf;
use std::time::Duration;

use ipc_types::ipc::{self, Sender, monotonic_ns};
use ipc_types::{Header, PoseCommand, services};
use vservo_tests::{MotionState, Observer, System, base_config, distance, vs_robot_reset};

fn latch_file(sys: &System) -> PathBuf {
    sys.root().join(format!("{}robot-fault.json", sys.prefix))
}

/// A 5 mm camera move, stamped now, from a controller session that started just before.
fn small_move(seq: u64, session: u64) -> PoseCommand {
    let now = monotonic_ns();
    PoseCommand {
        header: Header { seq, stamp_ns: now },
        session_ns: session,
        deadline_ns: now + 500_000_000,
        translation_m: [0.005, 0.0, 0.0],
        ..Default::default()
    }
}

fn latched_state(obs: &mut Observer, session_other_than: u64) -> bool {
    obs.wait_for(Duration::from_secs(10), |o| {
        o.robot.is_some_and(|r| {
            r.session_ns != session_other_than
                && r.fault_latched == 1
                && r.motion_state() == Some(MotionState::Fault)
        })
    })
}

#[test]
fn a_latched_fault_survives_a_restart_and_only_a_reset_clears_it() {
    let mut sys = System::new("latch");
    let robot = sys.config("robot.toml", base_config("robot.toml"));
    std::fs::write(latch_file(&sys), "{\"cause\": \"test\"}\n").expect("latch file");
    let mut obs = sys.observer();
    sys.spawn("robot", "vs-robot", &robot, &[]);
    assert!(latched_state(&mut obs, 0), "not latched\n{}", sys.logs());
    let first = obs.robot.expect("state");
    let start = first.translation_m;

    let node = ipc::open_node("vs-test-commander", &sys.ipc()).expect("node");
    let commands = Sender::<PoseCommand>::open(&node, services::COMMAND).expect("commands");
    let session = monotonic_ns();
    commands.send(&small_move(1, session)).expect("send");
    sys.wait_until(
        &mut obs,
        Duration::from_secs(5),
        "the move was not refused as faulted",
        |o| o.robot.is_some_and(|r| r.rejected_faulted >= 1),
    );
    let s = obs.robot.expect("state");
    assert_eq!((s.executed, s.fault_latched), (0, 1), "{s:?}");
    assert!(
        distance(s.translation_m, start) < 1e-12,
        "the latched robot moved"
    );

    // kill -9 and a restart: the new process is latched too.
    sys.kill("robot");
    sys.spawn("robot2", "vs-robot", &robot, &[]);
    assert!(
        latched_state(&mut obs, first.session_ns),
        "the restarted robot is not latched\n{}",
        sys.logs()
    );
    let log = std::fs::read_to_string(sys.dir.join("robot2.log")).unwrap_or_default();
    assert!(
        log.contains("configured but not activated"),
        "the restarted robot powered its driver: {log}"
    );

    // The reset, through the running daemon.
    sys.reset_robot(&mut obs, &robot, "latch test", &["--timeout-s", "10"]);
    assert!(!latch_file(&sys).exists(), "the latch file is still there");
    let log = std::fs::read_to_string(sys.dir.join("robot2.log")).unwrap_or_default();
    assert!(log.contains("reset requested"), "{log}");
    // Moves execute again.
    commands.send(&small_move(2, session)).expect("send");
    sys.wait_until(
        &mut obs,
        Duration::from_secs(5),
        "no move after the reset",
        |o| {
            o.robot
                .is_some_and(|r| r.executed >= 1 && distance(r.translation_m, start) > 1e-3)
        },
    );
    drop(commands);
    sys.stop("robot2", Duration::from_secs(5));

    // No daemon: the reset removes the file itself.
    std::fs::write(latch_file(&sys), "{\"cause\": \"test\"}\n").expect("latch file");
    let (code, text) = vs_robot_reset(&robot, "latch test", &["--timeout-s", "1"]);
    assert_eq!(code, Some(0), "{text}");
    assert!(text.contains("removed the latch file"), "{text}");
    assert!(!latch_file(&sys).exists());
}

#[test]
fn a_hostile_reset_request_moves_nothing_and_the_robot_runs_on() {
    use ipc_types::ResetRequest;
    let mut sys = System::new("badreset");
    let robot = sys.config("robot.toml", base_config("robot.toml"));
    let mut obs = sys.observer();
    sys.spawn("robot", "vs-robot", &robot, &[]);
    sys.wait_until(
        &mut obs,
        Duration::from_secs(10),
        "the robot did not come up",
        |o| {
            o.robot
                .is_some_and(|r| r.motion_state() == Some(MotionState::Settled))
        },
    );
    let before = obs.robot.expect("state");
    let node = ipc::open_node("vs-test-resetter", &sys.ipc()).expect("node");
    let resets = Sender::<ResetRequest>::open(&node, services::ROBOT_RESET).expect("resets");
    // Not UTF-8, numbered and stamped at the ends of the range, a forged uid.
    let mut bad = ResetRequest {
        header: Header {
            seq: u64::MAX,
            stamp_ns: u64::MAX,
        },
        uid: u32::MAX,
        pid: 0,
        ..ResetRequest::default()
    };
    bad.reason = [0xFF; 64];
    for _ in 0..3 {
        resets.send(&bad).expect("send");
    }
    // The robot answers on its state clock, unlatched and unmoved, and still runs.
    let t = monotonic_ns();
    sys.wait_until(
        &mut obs,
        Duration::from_secs(5),
        "the robot stopped publishing",
        |o| o.robot.is_some_and(|r| r.header.stamp_ns > t),
    );
    let after = obs.robot.expect("state");
    assert_eq!(after.fault_latched, 0);
    assert_eq!(after.executed, before.executed);
    assert!(distance(after.translation_m, before.translation_m) < 1e-12);
    assert_eq!(after.session_ns, before.session_ns, "the robot restarted");
    let log = std::fs::read_to_string(sys.dir.join("robot.log")).unwrap_or_default();
    assert!(log.contains("no fault is latched"), "{log}");
    drop((resets, node));
    sys.stop("robot", Duration::from_secs(5));
}
