//! The three daemons closing the loop over iceoryx2 (and over Unix domain sockets, the
//! comparison transport), spawned as real processes. Every test runs its own isolated system
//! (unique iceoryx2 prefix and root path).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::Duration;

use controller::summary::Summary;
use ipc_types::ipc::{self, EventKind, Receiver, Transport, monotonic_ns};
use ipc_types::latency::{self, LatencyFile};
use ipc_types::{PoseCommand, RobotState, services};
use vservo_tests::{
    ControllerState, MotionState, System, base_config, distance, read, robot_config, set,
};

/// The controller's `--summary`, read with the type that writes it.
fn summary(path: &std::path::Path) -> Summary {
    read(path)
}

fn converges(mode: &str, transport: Transport, event: EventKind) {
    let mut sys = System::new(&format!("conv{mode}"));
    sys.set_transport(transport);
    sys.set_event(event);
    // Step mode with the camera triggered by the robot settling; stream mode at the frame rate.
    sys.start_robot_and_camera(
        robot_config(50.0),
        if mode == "step" { "settled" } else { "rate" },
    );
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", mode);
    if mode == "stream" {
        set(&mut ctl, "timing", "cycle_time_ms", 200.0);
    }
    let ctl = sys.config("controller.toml", ctl);
    let mut obs = sys.observer();
    let summary_path = sys.spawn_controller_with_summary(&ctl);
    sys.wait_exit_ok("controller", Duration::from_secs(20));
    let s = summary(&summary_path);
    assert!(s.converged, "{s:?}");
    assert_eq!(s.mode, mode);
    let rows = &s.rows;
    assert!(
        rows.len() >= 6,
        "the 5° limit must bind for several steps: {}",
        rows.len()
    );
    assert!(rows[0].limited);
    assert!(rows[0].k > 1.0);
    assert!(s.final_error < 0.02);
    assert!(s.messages.features >= rows.len() as u64);
    assert!(s.messages.commands >= rows.len() as u64);
    assert!(s.messages.states > 0);
    for r in rows {
        assert_eq!(r.features_in_view, 4);
        for c in r.rotation_rad {
            assert!(c.abs() <= 5f64.to_radians() * (1.0 + 1e-9));
        }
    }
    // The robot ends near the desired pose and holds.
    let err = obs.held_distance_from_desired(Duration::from_secs(2));
    assert!(
        err.is_some_and(|e| e < 0.03),
        "end effector {err:?} m from the desired position"
    );
    assert_eq!(
        obs.robot.unwrap().rejected_limit + obs.robot.unwrap().rejected_sequence,
        0
    );
}

/// The rows of a `--latency-out` file with `columns` (`ipc_types::latency`), none dropped.
fn latency_rows(path: &std::path::Path, columns: [&'static str; 4]) -> Vec<[u64; 4]> {
    let log = LatencyFile::read(path, columns).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(log.dropped, 0, "{log:?}");
    log.rows
}

/// What `cargo xtask bench` measures from: the controller's log of received frames and the
/// robot's log of received commands pair each command with the frame it answers.
#[test]
fn latency_logs_pair_every_command_with_an_earlier_frame() {
    let mut sys = System::new("latlog");
    let (c_log, r_log) = (
        sys.dir.join("controller-latency.json"),
        sys.dir.join("robot-latency.json"),
    );
    let robot = sys.config("robot.toml", robot_config(50.0));
    sys.spawn(
        "robot",
        "vs-robot",
        &robot,
        &["--latency-out", r_log.to_str().expect("utf-8 path")],
    );
    let camera = sys.config("camera.toml", base_config("camera.toml"));
    sys.spawn("camera", "vs-camera", &camera, &[]);
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "stream");
    set(&mut ctl, "timing", "cycle_time_ms", 200.0);
    let ctl = sys.config("controller.toml", ctl);
    sys.spawn(
        "controller",
        "vs-controller",
        &ctl,
        &["--latency-out", c_log.to_str().expect("utf-8 path")],
    );
    sys.wait_exit_ok("controller", Duration::from_secs(20));
    // The robot writes its log when it stops.
    sys.stop("robot", Duration::from_secs(5));
    let frames = latency_rows(&c_log, latency::CONTROLLER_FRAMES);
    let commands = latency_rows(&r_log, latency::ROBOT_COMMANDS);
    assert!(
        frames.len() >= 6 && commands.len() >= 6,
        "{frames:?} {commands:?}"
    );
    for w in frames.windows(2) {
        assert!(w[0][0] < w[1][0], "frames out of order: {w:?}");
    }
    for f in &frames {
        assert!(
            f[2] > 0 && f[2] <= f[3],
            "frame received before it was published: {f:?}"
        );
    }
    let mut answered = 0;
    for c in commands.iter().filter(|c| c[0] != 0) {
        assert!(c[2] <= c[3], "command received before its stamp: {c:?}");
        let frame = frames.iter().find(|f| f[0] == c[0]);
        let frame = frame.unwrap_or_else(|| panic!("command {c:?} answers no logged frame"));
        assert!(
            frame[2] < c[3],
            "command {c:?} received before frame {frame:?}"
        );
        answered += 1;
    }
    assert!(answered >= 6, "{answered} commands answered a frame");
}

/// One test per row: name, mode, transport, event kind.
macro_rules! converges_tests {
    ($($name:ident: $mode:literal, $transport:ident, $event:ident;)*) => {$(
        #[test]
        fn $name() {
            converges($mode, Transport::$transport, EventKind::$event);
        }
    )*};
}

converges_tests! {
    step_mode_converges: "step", Iceoryx2, Socket;
    stream_mode_converges: "stream", Iceoryx2, Socket;
    step_mode_converges_over_unix_domain_sockets: "step", Uds, Socket;
    stream_mode_converges_over_unix_domain_sockets: "stream", Uds, Socket;
    step_mode_converges_with_the_semaphore_event: "step", Iceoryx2, Semaphore;
    stream_mode_converges_with_the_semaphore_event: "stream", Iceoryx2, Semaphore;
}

#[test]
fn camera_killed_holds_then_restart_resumes_and_converges() {
    let mut sys = System::new("camkill");
    // Slow motions so the run lasts long enough to kill the camera mid-way.
    let (_, camera_cfg) = sys.start_robot_and_camera(robot_config(300.0), "rate");
    let ctl = sys.config("controller.toml", base_config("controller.toml"));
    let mut obs = sys.observer();
    let summary_path = sys.spawn_controller_with_summary(&ctl);
    sys.wait_until(&mut obs, Duration::from_secs(10), "no servoing", |o| {
        o.controller.is_some_and(|c| c.step >= 2)
    });
    let killed_ns = monotonic_ns();
    sys.kill("camera");
    sys.wait_until(
        &mut obs,
        Duration::from_secs(3),
        "controller did not hold",
        |o| o.controller_state() == Some(ControllerState::Holding),
    );
    // By the controller's stamp of its first Holding status. The feature deadline (500 ms)
    // runs from the last valid frame, which is before the kill; the controller checks it on
    // its 100 ms status tick; a step already computed may still be executing (300 ms motion).
    let held_after =
        Duration::from_nanos(obs.controller_state_since_ns().saturating_sub(killed_ns));
    assert!(
        held_after < Duration::from_millis(500 + 100 + 300),
        "hold after {held_after:?}"
    );
    assert!(obs.wait_for(Duration::from_secs(2), |o| o.robot_motion()
        == Some(MotionState::Holding)));
    let p0 = obs.robot_position().unwrap();
    std::thread::sleep(Duration::from_millis(400));
    obs.poll();
    assert!(
        distance(p0, obs.robot_position().unwrap()) < 1e-9,
        "the robot kept moving"
    );
    assert_eq!(obs.controller_state(), Some(ControllerState::Holding));

    sys.spawn("camera2", "vs-camera", &camera_cfg, &[]);
    sys.wait_exit_ok("controller", Duration::from_secs(20));
    let s = summary(&summary_path);
    assert!(s.converged, "{s:?}");
    assert!(s.violations.holds >= 1);
}

#[test]
fn controller_killed_robot_holds_after_the_controller_timeout() {
    let mut sys = System::new("ctlkill");
    // Moves outlast the kill-to-hold bound, so only the robot's controller watch can stop one.
    let mut robot = robot_config(2000.0);
    set(&mut robot, "safety", "controller_timeout_ms", 400.0);
    sys.start_robot_and_camera(robot, "rate");
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "stream");
    set(&mut ctl, "law", "lambda", 0.05); // slow, so the robot is still servoing when killed
    set(&mut ctl, "timing", "cycle_time_ms", 200.0);
    // Far beyond the bound below: the command deadline is not what stops the robot.
    set(&mut ctl, "timing", "command_deadline_ms", 5000.0);
    let ctl = sys.config("controller.toml", ctl);
    let mut obs = sys.observer();
    sys.spawn("controller", "vs-controller", &ctl, &[]);
    sys.wait_until(&mut obs, Duration::from_secs(10), "no servoing", |o| {
        o.controller.is_some_and(|c| c.step >= 3)
    });
    // A second controller cannot take the command stream (max_publishers = 1).
    sys.spawn("controller2", "vs-controller", &ctl, &[]);
    let second = sys.wait_exit("controller2", Duration::from_secs(5));
    assert!(
        second.is_some_and(|s| s.code() == Some(1)),
        "second controller: {second:?}"
    );

    let killed_ns = monotonic_ns();
    sys.kill("controller");
    sys.wait_until(
        &mut obs,
        Duration::from_secs(3),
        "robot did not hold",
        |o| o.robot_motion() == Some(MotionState::Holding),
    );
    // By the robot's stamp of its first Holding state: the controller timeout (400 ms) runs
    // from the controller's last status or command, which came before the kill, and the watch
    // checks it on every 10 ms state tick; the remaining 290 ms are the robot daemon's own
    // scheduling allowance.
    let after = Duration::from_nanos(obs.robot_state_since_ns().saturating_sub(killed_ns));
    assert!(
        after < Duration::from_millis(700),
        "robot held after {after:?} (controller timeout 400 ms)"
    );
    let log = std::fs::read_to_string(sys.dir.join("robot.log")).unwrap_or_default();
    assert!(
        log.contains("the controller fell silent during a move: holding"),
        "robot log:\n{log}"
    );
    let p0 = obs.robot_position().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    obs.poll();
    assert!(
        distance(p0, obs.robot_position().unwrap()) < 1e-9,
        "the robot kept moving"
    );

    // A new controller can take over the command stream the dead one held (iceoryx2 cleans
    // up the dead node), and the robot accepts its new session's commands.
    let old_session = obs.controller.unwrap().session_ns;
    sys.spawn("controller3", "vs-controller", &ctl, &[]);
    sys.wait_until(
        &mut obs,
        Duration::from_secs(10),
        "a restarted controller did not take over",
        |o| {
            o.controller
                .is_some_and(|c| c.session_ns != old_session && c.step >= 1)
                && o.robot.is_some_and(|r| r.command_session_ns != old_session)
        },
    );
}

#[test]
fn a_move_longer_than_the_command_deadline_completes_while_the_controller_lives() {
    let mut sys = System::new("slowmove");
    // Every RobotState, in order (the observer keeps only the newest, and in step mode the
    // Settled state between two moves lasts only a few ms).
    let node = ipc::open_node("vs-test-states", &sys.ipc()).expect("node");
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE).expect("states");
    // Every move takes 900 ms; a command only has to start within 300 ms.
    sys.start_robot_and_camera(robot_config(900.0), "settled");
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "step");
    set(&mut ctl, "timing", "command_deadline_ms", 300.0);
    let ctl = sys.config("controller.toml", ctl);
    sys.spawn("controller", "vs-controller", &ctl, &[]);
    let seen = sys.drain_until_exit_ok(&states, "controller", Duration::from_mins(1));
    // Every move seen from its first Moving state to the state that ended it (consecutive
    // sequence numbers, so nothing in between was missed) ended Settled after the full 900 ms.
    let moving = |st: &RobotState| st.motion_state() == Some(MotionState::Moving);
    let mut moves = 0;
    // The first Moving state of the move in progress, if its start was seen.
    let mut started: Option<&RobotState> = None;
    for pair in seen.windows(2) {
        let (prev, cur) = (&pair[0], &pair[1]);
        if cur.header.seq != prev.header.seq + 1 {
            started = None; // a gap: this move cannot be judged
        } else if !moving(prev) && moving(cur) {
            started = Some(cur);
        } else if moving(prev)
            && !moving(cur)
            && let Some(first) = started.take()
        {
            let took_ms = (cur.header.stamp_ns - first.header.stamp_ns) as f64 * 1e-6;
            assert_eq!(
                cur.motion_state(),
                Some(MotionState::Settled),
                "move {moves} ended after {took_ms:.0} ms\n{}",
                sys.logs()
            );
            // A cut-off at the command deadline would end near 300 ms.
            assert!(took_ms >= 850.0, "move {moves} took {took_ms:.0} ms");
            moves += 1;
        }
    }
    // The probe and at least a few servo steps were seen whole.
    assert!(moves >= 4, "{moves} whole moves in {} states", seen.len());
    let log = std::fs::read_to_string(sys.dir.join("robot.log")).unwrap_or_default();
    assert!(!log.contains("during a move: holding"), "robot log:\n{log}");
    assert!(!log.contains("past its deadline"), "robot log:\n{log}");
}

#[test]
fn sigterm_sends_a_hold_and_exits_zero() {
    let mut sys = System::new("sigterm");
    sys.start_robot_and_camera(robot_config(60.0), "rate");
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "stream");
    set(&mut ctl, "law", "lambda", 0.05);
    set(&mut ctl, "timing", "cycle_time_ms", 200.0);
    set(&mut ctl, "timing", "command_deadline_ms", 5000.0); // the watchdog must not be what stops it
    let ctl = sys.config("controller.toml", ctl);
    let mut obs = sys.observer();
    let summary_path = sys.spawn_controller_with_summary(&ctl);
    assert!(obs.wait_for(Duration::from_secs(10), |o| {
        o.controller.is_some_and(|c| c.step >= 2)
    }));
    sys.stop("controller", Duration::from_secs(3));
    sys.wait_until(
        &mut obs,
        Duration::from_secs(1),
        "no hold after SIGTERM",
        |o| o.robot_motion() == Some(MotionState::Holding),
    );
    let s = summary(&summary_path);
    assert!(!s.converged);
    assert!(s.steps >= 2);
}

/// Issue 14: a faulted controller never exited (only convergence ended its loop), so neither
/// systemd's Restart=on-failure nor an operator saw the fault. `max_steps = 1` from the far
/// start faults deterministically on the first frame after step 1.
#[test]
fn a_faulted_controller_holds_the_robot_and_exits_1() {
    let mut sys = System::new("fault1");
    sys.start_robot_and_camera(robot_config(50.0), "settled");
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "step");
    set(&mut ctl, "", "max_steps", 1);
    let ctl = sys.config("controller.toml", ctl);
    let summary_path = sys.dir.join("summary.json");
    // Every command the controller sends, and its systemd notifications.
    let node = ipc::open_node("vs-test-cmdtap", &sys.ipc()).expect("tap node");
    let cmd_rx = Receiver::<PoseCommand>::open(&node, services::COMMAND).expect("command tap");
    let notify_path = sys.dir.join("controller.notify");
    let notify = std::os::unix::net::UnixDatagram::bind(&notify_path).expect("notify socket");
    notify.set_nonblocking(true).expect("non-blocking");
    let mut obs = sys.observer();
    sys.spawn_env(
        "controller",
        "vs-controller",
        &ctl,
        &["--summary", summary_path.to_str().unwrap()],
        &[("NOTIFY_SOCKET", notify_path.display().to_string())],
    );
    let (commands, status) = sys.drain_until_exit(&cmd_rx, "controller", Duration::from_secs(20));
    assert_eq!(
        status.and_then(|s| s.code()),
        Some(1),
        "controller: {status:?}\n{}",
        sys.logs()
    );
    // Its normal teardown: the summary and STOPPING=1, the last notification.
    let s = summary(&summary_path);
    assert_eq!(s.final_state, "Fault", "{s:?}");
    assert_eq!((s.converged, s.steps), (false, 1));
    let mut notes = Vec::new();
    let mut buf = [0u8; 4096];
    while let Ok(n) = notify.recv(&mut buf) {
        notes.push(String::from_utf8_lossy(&buf[..n]).into_owned());
    }
    assert!(
        notes
            .last()
            .is_some_and(|m| m.lines().any(|l| l == "STOPPING=1")),
        "{notes:?}"
    );
    // The probe, step 1, then the hold; nothing after the hold.
    let last = *commands.last().expect("commands");
    assert!(
        last.is_hold(),
        "the last command is not a hold: {commands:?}"
    );
    assert!(commands.len() >= 3, "{commands:?}");
    // The robot executed that hold last: it is the last command it accepted, and it holds.
    assert!(
        obs.wait_for(Duration::from_secs(2), |o| o.robot.is_some_and(|r| {
            r.last_command_seq == last.header.seq
                && r.command_session_ns == last.session_ns
                && r.motion_state() == Some(MotionState::Holding)
        })),
        "the robot did not execute the hold last: {:?}\n{}",
        obs.robot,
        sys.logs()
    );
    let log = std::fs::read_to_string(sys.dir.join("controller.log")).unwrap_or_default();
    assert!(log.contains("no convergence within max_steps"), "{log}");
}

#[test]
fn bad_configs_exit_with_code_2() {
    let sys = System::new("badcfg");
    let mut robot = base_config("robot.toml");
    set(&mut robot, "hand_eye", "orthonormal_tolerance", 0.001);
    let mut robot_watch = base_config("robot.toml");
    set(&mut robot_watch, "safety", "controller_timeout_ms", 5.0);
    let mut camera = base_config("camera.toml");
    set(&mut camera, "trigger", "frame_rate_hz", -1.0);
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "law", "lambda", 3.0);
    let cases = [
        ("vs-robot", sys.config("r.toml", robot), "hand_eye.rotation"),
        (
            "vs-robot",
            sys.config("r2.toml", robot_watch),
            "safety.controller_timeout_ms",
        ),
        (
            "vs-camera",
            sys.config("c.toml", camera),
            "trigger.frame_rate_hz",
        ),
        ("vs-controller", sys.config("k.toml", ctl), "law.lambda"),
    ];
    for (bin, path, key) in cases {
        let out = std::process::Command::new(vservo_tests::bin_dir().join(bin))
            .args(["run", "--config"])
            .arg(&path)
            .output()
            .expect("running daemon");
        assert_eq!(out.status.code(), Some(2), "{bin}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(key) && err.contains(path.to_str().unwrap()),
            "{bin}: {err}"
        );
    }
}
