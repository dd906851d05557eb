//! The HSES closed loop through a lossy link: vs-fake-hses drops, delays, duplicates and
//! reorders replies and holds requests back (`--chaos-percent`), while vs-camera (sim-points),
//! vs-controller (step mode) and vs-robot (`driver = "hses"`) servo. Whenever vs-robot latches a
//! fault (a move whose outcome it cannot know, a late reply) the test resets it, as an operator
//! would, and the loop goes on, until the controller converges or a bounded number of moves or
//! resets.
//!
//! What is asserted comes from observations independent of vs-robot's gate and counters:
//! - the fake's own log of the moves it executed (`--move-log`: each accepted move's increment,
//!   each move cut short and how far it got);
//! - the commands as the controller sent them, read by the test's own subscriber;
//! - the fake's final pose, read by the test's own HSES client after the daemons are gone.
//!
//! Every move the fake executed is eq 16 of one command the controller sent, each command at
//! most once and in the order sent (no move executed twice, none out of order, none
//! uncommanded), and each was admitted by vs-robot (its seq in a RobotState); the fake's total
//! displacement is the composition of those moves (cut ones by the fraction executed).
//!
//! No bound here depends on the machine's speed: every wait is for a condition, with a
//! deadline that only catches a hang.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::Path;
use std::time::{Duration, Instant};

use ipc_types::ipc::{self, Receiver};
use ipc_types::{PoseCommand, RobotState, services};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use robot_adapter::hses::codec::tool_increment_from_isometry;
use robot_adapter::hses::{ClientConfig, HsesClient, MotionEvent};
use servo::Increment;
use servo::handeye::HandEye;
use vservo_tests::rig::sim_initial_pose;
use vservo_tests::{System, vs_robot_reset};

/// Per reply: 3 % dropped, 3 % delayed, 3 % duplicated, 3 % reordered; 1.5 % of requests held
/// back. A delay (400 ms) is longer than vs-robot's reply timeout (robot-hses.toml: 200 ms), so
/// a delayed move reply is a late one.
const CHAOS_PERCENT: &str = "3";
const CHAOS_DELAY_MS: &str = "400";
/// The run ends after this many executed moves, or this many resets, if the controller has
/// not converged by then.
const MAX_MOVES: usize = 25;
const MAX_RESETS: usize = 8;
/// Only catches a hang: a run takes about 10 s.
const HANG: Duration = Duration::from_mins(2);

fn events(path: &Path) -> Vec<MotionEvent> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        // A line being written is incomplete until its newline: only whole lines count.
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn moves_in(ev: &[MotionEvent]) -> usize {
    ev.iter()
        .filter(|e| matches!(e, MotionEvent::Move { .. }))
        .count()
}

/// Every request the fake held back has been processed (it may move the robot until then).
fn nothing_held(ev: &[MotionEvent]) -> bool {
    let held = ev
        .iter()
        .filter(|e| matches!(e, MotionEvent::Held { .. }))
        .count();
    let released = ev
        .iter()
        .filter(|e| matches!(e, MotionEvent::Released { .. }))
        .count();
    held == released
}

fn wait_until(what: &str, sys: &System, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < HANG, "{what}: hang\n{}", sys.logs());
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The fake's pose, by the test's own client (retried: the chaos applies to it too).
fn fake_pose(client: &mut HsesClient, sys: &System) -> Isometry3<f64> {
    let t0 = Instant::now();
    loop {
        match client.read_cartesian_position() {
            Ok(p) => return p.to_isometry(),
            Err(e) => assert!(t0.elapsed() < HANG, "reading the fake: {e}\n{}", sys.logs()),
        }
    }
}

/// The fake's motion is linear in time: a move cut at `fraction` executed that fraction of its
/// translation and of its rotation vector.
fn part(m: &Isometry3<f64>, fraction: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(m.translation.vector * fraction),
        UnitQuaternion::from_scaled_axis(m.rotation.scaled_axis() * fraction),
    )
}

#[test]
fn chaos_on_the_hses_link_moves_the_robot_by_exactly_the_moves_admitted() {
    let mut sys = System::new("hseschaos");
    let move_log = sys.dir.join("fake-moves.jsonl");
    let log_arg = move_log.display().to_string();
    let rig = sys.hses_rig(&[
        "--chaos-percent",
        CHAOS_PERCENT,
        "--chaos-delay-ms",
        CHAOS_DELAY_MS,
        "--chaos-seed",
        "14",
        "--move-log",
        &log_arg,
    ]);
    // The robot's calibrated hand-eye matrix (eq 16), from the robot's own config.
    let robot_settings = robot_adapter::config::load_run(&rig.robot)
        .expect("robot config")
        .0;
    let hand_eye: HandEye = robot_settings.hand_eye;
    let fake_addr: std::net::SocketAddr = robot_settings_address(&rig.robot);

    let node = ipc::open_node("vs-test-chaos", &sys.ipc()).expect("test node");
    // Opened before the controller starts: the command service keeps no history.
    let cmd_rx = Receiver::<PoseCommand>::open(&node, services::COMMAND).expect("command tap");
    let state_rx = Receiver::<RobotState>::open(&node, services::ROBOT_STATE).expect("states");
    let mut commands: Vec<PoseCommand> = Vec::new();
    let mut states: Vec<RobotState> = Vec::new();
    let drain = |commands: &mut Vec<PoseCommand>, states: &mut Vec<RobotState>| {
        cmd_rx.drain(|c| commands.push(*c)).expect("commands");
        state_rx.drain(|s| states.push(*s)).expect("states");
    };

    sys.spawn("robot", "vs-robot", &rig.robot, &[]);
    sys.spawn("camera", "vs-camera", &rig.camera, &[]);
    sys.spawn("controller", "vs-controller", &rig.controller, &[]);

    let t0 = Instant::now();
    let mut resets = 0;
    let mut converged = false;
    loop {
        drain(&mut commands, &mut states);
        if let Some(st) = sys.wait_exit("controller", Duration::from_millis(5)) {
            assert!(st.success(), "controller: {st:?}\n{}", sys.logs());
            converged = true;
            break;
        }
        if moves_in(&events(&move_log)) >= MAX_MOVES || resets >= MAX_RESETS {
            break;
        }
        assert!(t0.elapsed() < HANG, "the run hangs\n{}", sys.logs());
        if states.last().is_some_and(|s| s.fault_latched == 1) {
            // A held-back move may still execute; a reset before the fake's log shows it
            // processed could let it run after a newer move (docs/SAFETY.md, "Not enforced").
            wait_until("held requests", &sys, || nothing_held(&events(&move_log)));
            let (code, text) = vs_robot_reset(&rig.robot, "chaos test", &[]);
            resets += 1;
            // A reset the chaos made fail leaves the robot latched: the next round tries again.
            eprintln!("reset {resets}: exit {code:?}: {}", text.trim());
            // States published before the reset was handled may still be queued: wait for
            // the unlatched one (exit 0), or for fresh ones (a refused reset).
            let from = states.len();
            wait_until("a RobotState after the reset", &sys, || {
                drain(&mut commands, &mut states);
                match code {
                    Some(0) => states[from..].iter().any(|s| s.fault_latched == 0),
                    _ => states.len() > from + 2,
                }
            });
        }
    }
    // No more commands, then no more HSES requests: the controller first, then vs-robot (its
    // SIGTERM hold may cut a move short: the fake logs that).
    sys.kill("controller");
    sys.terminate("robot");
    if sys.wait_exit("robot", Duration::from_secs(20)).is_none() {
        sys.kill("robot");
    }
    drain(&mut commands, &mut states);

    // The test's own client. Its reply comes after every datagram vs-robot sent (one socket,
    // processed in order), then every held-back one must be processed, then the robot must be
    // still: only then is the pose final.
    let mut client = HsesClient::connect(
        fake_addr,
        ClientConfig {
            timeout: Duration::from_secs(1),
            read_retries: 5,
            ..ClientConfig::default()
        },
    )
    .expect("client");
    fake_pose(&mut client, &sys);
    wait_until("held requests at the end", &sys, || {
        nothing_held(&events(&move_log))
    });
    wait_until("the fake at rest", &sys, || {
        client.read_status().is_ok_and(|s| !s.running)
    });
    let end = fake_pose(&mut client, &sys);
    let ev = events(&move_log);

    // Every executed move is eq 16 of one command sent, in order, each at most once.
    let sent: Vec<&PoseCommand> = commands.iter().filter(|c| !c.is_hold()).collect();
    let units_of = |c: &PoseCommand| {
        let inc = Increment::new(c.translation_m.into(), c.rotation_rad.into());
        tool_increment_from_isometry(&hand_eye.end_effector_motion(&inc)).expect("units")
    };
    let mut next = 0;
    let mut executed: Vec<(u32, &PoseCommand)> = Vec::new();
    for e in &ev {
        let MotionEvent::Move { n, units } = *e else {
            continue;
        };
        // Rounding to µm and 0.0001° may differ by one unit between two computations.
        let found = sent[next..].iter().position(|c| {
            units_of(c)
                .iter()
                .zip(units)
                .all(|(a, b)| (i64::from(*a) - i64::from(b)).abs() <= 1)
        });
        let Some(i) = found else {
            panic!(
                "move {n} {units:?} is no command sent after the last one matched (seq {}): \
                 executed twice, out of order or never commanded\n{}",
                executed.last().map_or(0, |(_, c)| c.header.seq),
                sys.logs()
            );
        };
        executed.push((n, sent[next + i]));
        next += i + 1;
    }
    // vs-robot admitted each of them (its own report, checked against the fake's record).
    for (n, c) in &executed {
        assert!(
            states
                .iter()
                .any(|s| s.command_session_ns == c.session_ns
                    && s.last_command_seq == c.header.seq),
            "move {n} (command {}) executed, but no RobotState shows it admitted",
            c.header.seq
        );
    }

    // The fake's displacement is the composition of the executed moves.
    let (t_mm, rpy_deg) = sim_initial_pose();
    let [r, p, y] = rpy_deg.map(f64::to_radians);
    let start = Isometry3::from_parts(
        Translation3::from(nalgebra::Vector3::from(t_mm) * 1e-3),
        UnitQuaternion::from_euler_angles(r, p, y),
    );
    let mut want = start;
    for (n, c) in &executed {
        let inc = Increment::new(c.translation_m.into(), c.rotation_rad.into());
        let m = hand_eye.end_effector_motion(&inc);
        let cut = ev.iter().find_map(|e| match *e {
            MotionEvent::Cut { n: k, fraction } if k == *n => Some(fraction),
            _ => None,
        });
        want *= cut.map_or(m, |f| part(&m, f));
    }
    // Rounding: 1 µm and 0.0001° per axis per move (the sent units, the fake's read-back).
    let k = executed.len() as f64 + 2.0;
    let dt = (end.translation.vector - want.translation.vector).norm();
    let dr = end.rotation.angle_to(&want.rotation).to_degrees();
    let moved = (end.translation.vector - start.translation.vector).norm();
    eprintln!(
        "chaos: {} moves executed ({} cut short) of {} commanded, {resets} resets, converged \
         {converged}; moved {:.1} mm; composition off by {:.4} mm, {:.5}°; {} requests held \
         back, {} replies faulted",
        executed.len(),
        ev.iter()
            .filter(|e| matches!(e, MotionEvent::Cut { .. }))
            .count(),
        sent.len(),
        moved * 1e3,
        dt * 1e3,
        dr,
        ev.iter()
            .filter(|e| matches!(e, MotionEvent::Held { .. }))
            .count(),
        ev.iter()
            .filter(|e| matches!(e, MotionEvent::ReplyFault { .. }))
            .count(),
    );
    assert!(
        dt <= k * 2e-6 && dr <= k * 2e-4,
        "the fake moved {dt} m / {dr}° away from the composition of its {} moves\n{}",
        executed.len(),
        sys.logs()
    );
    // The run was one: the robot moved, through the chaos. Wire faults: 12 % of the replies
    // (3 % each of four kinds) of well over 100 requests (three moves, and vs-robot polls
    // two requests at 100 Hz throughout): none at all has a probability below 1e-6.
    assert!(executed.len() >= 3, "only {} moves", executed.len());
    assert!(moved > 0.01, "moved only {moved} m");
    assert!(
        ev.iter()
            .any(|e| matches!(e, MotionEvent::ReplyFault { .. })),
        "no reply fault: was the chaos on?"
    );
}

/// `hses.address` of a robot config.
fn robot_settings_address(path: &Path) -> std::net::SocketAddr {
    let text = std::fs::read_to_string(path).expect("robot config");
    let t: toml::Table = toml::from_str(&text).expect("toml");
    t["hses"]["address"]
        .as_str()
        .and_then(|a| a.parse().ok())
        .expect("hses.address")
}
