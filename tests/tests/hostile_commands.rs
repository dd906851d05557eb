//! Hostile PoseCommands sent straight to a running vs-robot (sim driver), over both transports:
//! NaN, a camera step within `[limits]` whose flange motion breaks the envelope, a move leaving
//! the workspace box, a replayed sequence number, a far deadline on an old stamp, a stamp from
//! before the robot session, a session from the future. Each is refused by its reason (its
//! RobotState counter goes up by one) and the robot's pose does not change.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::Duration;

use ipc_types::ipc::{self, Sender, Transport, monotonic_ns};
use ipc_types::{Header, PoseCommand, services};
use vservo_tests::{MotionState, Observer, System, base_config, distance, set};

fn command(seq: u64, session: u64, t: [f64; 3], r_deg: [f64; 3]) -> PoseCommand {
    let now = monotonic_ns();
    PoseCommand {
        header: Header { seq, stamp_ns: now },
        session_ns: session,
        deadline_ns: now + 500_000_000,
        translation_m: t,
        rotation_rad: r_deg.map(f64::to_radians),
        ..Default::default()
    }
}

/// The robot's counter for each reason.
fn counter(s: &ipc_types::RobotState, reason: &str) -> u32 {
    match reason {
        "invalid" => s.rejected_invalid,
        "envelope" => s.rejected_envelope,
        "sequence" => s.rejected_sequence,
        "stale" => s.rejected_stale,
        other => panic!("no counter {other}"),
    }
}

fn settled(obs: &mut Observer) -> ipc_types::RobotState {
    assert!(
        obs.wait_for(Duration::from_secs(10), |o| o.robot.is_some_and(
            |r| matches!(
                r.motion_state(),
                Some(MotionState::Settled | MotionState::Holding)
            )
        )),
        "the robot never came to rest"
    );
    obs.robot.expect("state")
}

fn hostile_commands_leave_the_pose_unchanged(transport: Transport) {
    let mut sys = System::new(&format!("hostcmd{transport:?}"));
    sys.set_transport(transport);
    let mut robot = base_config("robot.toml");
    // A box 50 mm around the sim's start pose (725.44, 68.346, 936.153 mm): any 100 mm move
    // leaves it on some axis.
    let start_mm = [725.44, 68.346, 936.153];
    set(
        &mut robot,
        "safety",
        "workspace_min_mm",
        toml::Value::try_from(start_mm.map(|v| v - 50.0)).expect("vector"),
    );
    set(
        &mut robot,
        "safety",
        "workspace_max_mm",
        toml::Value::try_from(start_mm.map(|v| v + 50.0)).expect("vector"),
    );
    let robot = sys.config("robot.toml", robot);
    let mut obs = sys.observer();
    sys.spawn("robot", "vs-robot", &robot, &[]);
    let node = ipc::open_node("vs-test-commander", &sys.ipc()).expect("node");
    let commands = Sender::<PoseCommand>::open(&node, services::COMMAND).expect("commands");
    let session = monotonic_ns();

    // One valid move first (the numbering then has a last seq to replay).
    let before = settled(&mut obs);
    commands
        .send(&command(1, session, [0.005, 0.0, 0.0], [0.0; 3]))
        .expect("send");
    sys.wait_until(
        &mut obs,
        Duration::from_secs(5),
        "the valid move was not executed",
        |o| o.robot.is_some_and(|r| r.executed > before.executed),
    );
    let mut seq = 1;
    let mut next = || {
        seq += 1;
        seq
    };
    let nan = command(next(), session, [f64::NAN, 0.0, 0.0], [0.0; 3]);
    // Within [limits] per camera axis, about 350 mm of flange motion.
    let big = command(next(), session, [0.2, 0.2, 0.2], [5.0, 5.0, 5.0]);
    let out_of_box = command(next(), session, [0.1, 0.0, 0.0], [0.0; 3]);
    let replayed = command(1, session, [0.005, 0.0, 0.0], [0.0; 3]);
    let mut old = command(next(), session, [0.005, 0.0, 0.0], [0.0; 3]);
    old.header.stamp_ns -= 2_000_000_000; // older than max_command_age_ms = 1000
    old.deadline_ns = u64::MAX;
    let mut ancient = command(next(), session, [0.005, 0.0, 0.0], [0.0; 3]);
    ancient.header.stamp_ns = 1; // before the robot session
    ancient.deadline_ns = u64::MAX;
    let jump = command(next(), u64::MAX - 1, [0.005, 0.0, 0.0], [0.0; 3]);
    let cases = [
        ("NaN", nan, "invalid"),
        ("flange step", big, "envelope"),
        ("workspace", out_of_box, "envelope"),
        ("replayed seq", replayed, "sequence"),
        ("old stamp, far deadline", old, "stale"),
        ("before the robot session", ancient, "stale"),
        ("session jump", jump, "invalid"),
    ];
    for (what, cmd, reason) in cases {
        let rest = settled(&mut obs);
        commands.send(&cmd).expect("send");
        assert!(
            obs.wait_for(Duration::from_secs(5), |o| o
                .robot
                .is_some_and(|r| counter(&r, reason) == counter(&rest, reason) + 1)),
            "{what}: not counted as {reason}\n{}",
            sys.logs()
        );
        // Give a wrongly admitted move time to show (sim motions take 50 ms).
        std::thread::sleep(Duration::from_millis(150));
        obs.poll();
        let now = obs.robot.expect("state");
        assert!(
            distance(now.translation_m, rest.translation_m) < 1e-12
                && now.rotation_xyzw == rest.rotation_xyzw,
            "{what}: the robot moved\n{}",
            sys.logs()
        );
        assert_eq!(now.executed, rest.executed, "{what}: executed");
        assert_eq!(now.executed_over_limit, 0, "{what}");
    }
    drop(commands);
    drop(node);
    sys.stop("robot", Duration::from_secs(5));
}

#[test]
fn hostile_commands_over_iceoryx2_leave_the_pose_unchanged() {
    hostile_commands_leave_the_pose_unchanged(Transport::Iceoryx2);
}

#[test]
fn hostile_commands_over_uds_leave_the_pose_unchanged() {
    hostile_commands_leave_the_pose_unchanged(Transport::Uds);
}
