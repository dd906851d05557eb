//! The HSES driver and the jog function against the in-process fake controller (127.0.0.1,
//! ephemeral ports, short timeouts).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

mod support;

use std::time::{Duration, Instant};

use ipc_types::MotionState;
use ipc_types::ipc::monotonic_ns;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use robot_adapter::driver::{DriverError, DriverState, Lifecycle, RobotDriver, StepLimits};
use robot_adapter::hses::codec::command;
use robot_adapter::hses::{FakeConfig, FakeServer, HsesDriver, HsesDriverConfig, MoveFate};
use robot_adapter::jog::{
    Axis, JogError, JogOptions, jog, jog_with, parse_camera_increment_mm_deg,
};
use robot_adapter::section::{DriverSection, SectionError};
use servo::Increment;
use servo::handeye::HandEye;

const WAIT: Duration = Duration::from_secs(10);

fn start_pose() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.45, -0.1, 0.35),
        UnitQuaternion::from_euler_angles(3.0, 0.2, -1.0),
    )
}

fn fake(mut config: FakeConfig) -> FakeServer {
    config.start_pose = start_pose();
    FakeServer::spawn_local(config).unwrap()
}

/// The driver for tests whose replies arrive: the reply timeout is a deadline generous enough for
/// a loaded machine (the fake answers in microseconds when it runs). Tests that drop or delay a
/// reply on purpose set their own short timeout.
fn driver_config(fake: &FakeServer) -> HsesDriverConfig {
    HsesDriverConfig {
        timeout_ms: 1000,
        read_retries: 1,
        translation_speed_mm_s: 500.0,
        rotation_speed_deg_s: 180.0,
        settle_timeout_ms: 500,
        poll_interval_ms: 2,
        ..HsesDriverConfig::with_address(fake.local_addr().to_string())
    }
}

fn active(fake: &FakeServer) -> HsesDriver {
    active_with(driver_config(fake))
}

/// A driver configured and activated (servo on) with `config`.
fn active_with(config: HsesDriverConfig) -> HsesDriver {
    let mut d = HsesDriver::new(config).unwrap();
    d.configure().unwrap();
    d.activate().unwrap();
    d
}

/// An active driver that has just sent a 50 mm move at 50 mm/s: 1 s in motion.
fn driver_in_a_long_move(fake: &FakeServer) -> HsesDriver {
    let mut d = active_with(HsesDriverConfig {
        translation_speed_mm_s: 50.0,
        ..driver_config(fake)
    });
    d.command(&motion([50.0, 0.0, 0.0], [0.0; 3]), monotonic_ns())
        .unwrap();
    d
}

/// An active driver for replies lost on purpose: a 50 ms timeout, moving at
/// `translation_speed_mm_s`.
fn lost_reply_driver(fake: &FakeServer, translation_speed_mm_s: f64) -> HsesDriver {
    active_with(HsesDriverConfig {
        translation_speed_mm_s,
        timeout_ms: 50,
        ..driver_config(fake)
    })
}

/// A `lost_reply_driver` moving at `translation_speed_mm_s` that has sent
/// `inc` and lost its reply (the fake dropped it): a communication error saying each of `wants`.
fn command_losing_its_reply(
    fake: &FakeServer,
    translation_speed_mm_s: f64,
    inc: &Isometry3<f64>,
    wants: &[&str],
) -> HsesDriver {
    let mut d = lost_reply_driver(fake, translation_speed_mm_s);
    fake.with_controller(|c| c.drop_next_reply_to(command::MOVE_CARTESIAN));
    assert_error_says(&d.command(inc, monotonic_ns()), "communication", wants);
    d
}

/// An active driver that has read the alarm the fake raised: in Fault.
fn faulted_by_an_alarm(fake: &FakeServer) -> HsesDriver {
    let mut d = active(fake);
    fake.with_controller(|c| c.raise_alarm(Instant::now()));
    assert_eq!(motion_now(&mut d), MotionState::Fault);
    d
}

/// The motion state the driver reads now.
fn motion_now(d: &mut HsesDriver) -> MotionState {
    d.read_state(monotonic_ns()).unwrap().motion
}

/// A small valid move (1 mm along tool x), for tests that only care whether it is sent.
fn nudge() -> Isometry3<f64> {
    motion([1.0, 0.0, 0.0], [0.0; 3])
}

/// The driver refused the command as a fault.
#[track_caller]
fn assert_fault(r: &Result<(), DriverError>) {
    assert!(matches!(r, Err(DriverError::Fault(_))), "{r:?}");
}

/// The command failed as the error `kind` names ("communication" or "fault"), with a message
/// that says each of `wants`.
#[track_caller]
fn assert_error_says(r: &Result<(), DriverError>, kind: &str, wants: &[&str]) {
    let ((Err(DriverError::Communication(msg)), "communication")
    | (Err(DriverError::Fault(msg)), "fault")) = (r, kind)
    else {
        panic!("expected a {kind} error, got {r:?}");
    };
    for want in wants {
        assert!(msg.contains(want), "{msg}");
    }
}

fn accepted_moves(fake: &FakeServer) -> u32 {
    fake.with_controller(|c| c.accepted_moves())
}

/// Requests for `command` the fake logged after its first `skip` log entries.
fn requests_after(fake: &FakeServer, skip: usize, command: u16) -> usize {
    fake.with_controller(|c| {
        c.log()
            .iter()
            .skip(skip)
            .filter(|r| r.command == command)
            .count()
    })
}

/// 0x8A datagrams the fake received (accepted or not).
fn move_requests(fake: &FakeServer) -> usize {
    requests_after(fake, 0, command::MOVE_CARTESIAN)
}

fn fake_pose(fake: &FakeServer) -> Isometry3<f64> {
    fake.with_controller(|c| c.pose(Instant::now()))
}

fn wait_for(d: &mut HsesDriver, want: MotionState) -> DriverState {
    let deadline = Instant::now() + WAIT;
    loop {
        let st = d.read_state(monotonic_ns()).unwrap();
        if st.motion == want {
            return st;
        }
        assert!(Instant::now() < deadline, "never {want:?}, last {st:?}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Translation error (m) and rotation error (deg) between two poses.
fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        a.rotation.angle_to(&b.rotation).to_degrees(),
    )
}

fn motion(t_mm: [f64; 3], r_deg: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(Vector3::from(t_mm) * 1e-3),
        UnitQuaternion::from_euler_angles(
            r_deg[0].to_radians(),
            r_deg[1].to_radians(),
            r_deg[2].to_radians(),
        ),
    )
}

#[test]
fn lifecycle_order_is_enforced() {
    let fake = fake(FakeConfig::default());
    let mut d = HsesDriver::new(driver_config(&fake)).unwrap();
    assert_eq!(d.name(), "hses");
    let unconfigured = |call| DriverError::WrongState {
        call,
        state: Lifecycle::Unconfigured,
    };
    assert_eq!(
        d.command(&Isometry3::identity(), 0),
        Err(unconfigured("command"))
    );
    assert_eq!(d.hold(0), Err(unconfigured("hold")));
    assert_eq!(d.activate(), Err(unconfigured("activate")));
    assert_eq!(d.deactivate(), Err(unconfigured("deactivate")));
    assert_eq!(d.read_state(0), Err(unconfigured("read_state")));
    d.configure().unwrap();
    assert_eq!(d.lifecycle(), Lifecycle::Inactive);
    assert!(matches!(
        d.command(&Isometry3::identity(), 0),
        Err(DriverError::WrongState {
            call: "command",
            state: Lifecycle::Inactive
        })
    ));
    assert!(matches!(d.configure(), Err(DriverError::WrongState { .. })));
    // Reading is allowed while inactive.
    assert_eq!(motion_now(&mut d), MotionState::Settled);
    d.activate().unwrap();
    assert_eq!(d.lifecycle(), Lifecycle::Active);
    assert!(matches!(d.activate(), Err(DriverError::WrongState { .. })));
    d.deactivate().unwrap();
    assert!(matches!(
        d.hold(0),
        Err(DriverError::WrongState {
            call: "hold",
            state: Lifecycle::Inactive
        })
    ));
    assert_eq!(accepted_moves(&fake), 0);
    assert_eq!(move_requests(&fake), 0);
}

#[test]
fn configure_and_activate_turn_the_servo_on_and_deactivate_turns_it_off() {
    let fake = fake(FakeConfig::default());
    assert!(!fake.with_controller(|c| c.status(Instant::now()).servo_on));
    let mut d = HsesDriver::new(driver_config(&fake)).unwrap();
    d.configure().unwrap();
    let st = d.read_state(monotonic_ns()).unwrap();
    let (dt, dr) = pose_error(&st.pose, &start_pose());
    assert!(dt < 1e-6 && dr < 1e-4, "{dt} m {dr} deg");
    d.activate().unwrap();
    assert!(fake.with_controller(|c| c.status(Instant::now()).servo_on));
    d.deactivate().unwrap();
    let st = fake.with_controller(|c| c.status(Instant::now()));
    assert!(!st.servo_on && !st.hold_command, "{st:?}");
}

#[test]
fn configure_refuses_not_remote_and_alarm() {
    let fake_local = fake(FakeConfig {
        remote: false,
        ..FakeConfig::default()
    });
    let mut d = HsesDriver::new(driver_config(&fake_local)).unwrap();
    assert!(matches!(d.configure(), Err(DriverError::Refused(_))));
    assert_eq!(d.lifecycle(), Lifecycle::Unconfigured);

    let fake_alarm = fake(FakeConfig::default());
    fake_alarm.with_controller(|c| c.raise_alarm(Instant::now()));
    let mut d = HsesDriver::new(driver_config(&fake_alarm)).unwrap();
    assert!(matches!(d.configure(), Err(DriverError::Fault(_))));
    assert_eq!(d.lifecycle(), Lifecycle::Unconfigured);
}

#[test]
fn no_reply_is_a_timeout() {
    // The reply comes 1 s late: far after the 20 ms timeout, however late this thread runs.
    let fake = fake(FakeConfig {
        reply_delay: Duration::from_secs(1),
        ..FakeConfig::default()
    });
    let mut d = HsesDriver::new(HsesDriverConfig {
        timeout_ms: 20,
        read_retries: 0,
        ..driver_config(&fake)
    })
    .unwrap();
    assert_eq!(d.configure(), Err(DriverError::Timeout(20)));
}

#[test]
fn a_command_moves_the_fake_by_exactly_the_tool_frame_increment() {
    let fake = fake(FakeConfig::default());
    let mut d = active(&fake);
    let inc = motion([12.0, -7.0, 5.0], [2.0, -1.5, 3.0]);
    d.command(&inc, monotonic_ns()).unwrap();
    let st = wait_for(&mut d, MotionState::Settled);
    let expected = start_pose() * inc;
    let (dt, dr) = pose_error(&fake_pose(&fake), &expected);
    assert!(dt < 1e-6, "translation error {dt} m");
    assert!(dr < 1e-4, "rotation error {dr} deg");
    // The driver's reading (rounded to µm / 0.0001° once more) agrees too.
    let (dt, dr) = pose_error(&st.pose, &expected);
    assert!(dt < 2e-6 && dr < 2e-4, "{dt} m {dr} deg");
    assert_eq!(accepted_moves(&fake), 1);
    assert_eq!(move_requests(&fake), 1);
    assert_eq!(d.moves_sent(), 1);
}

#[test]
fn read_state_reports_moving_then_settled() {
    let fake = fake(FakeConfig::default());
    let mut d = active_with(HsesDriverConfig {
        translation_speed_mm_s: 100.0,
        ..driver_config(&fake)
    });
    let before = d.read_state(monotonic_ns()).unwrap();
    assert_eq!(before.motion, MotionState::Settled);
    assert_ne!(before.settled_ns, 0);
    // 30 mm at 100 mm/s: 300 ms.
    let t_cmd = monotonic_ns();
    d.command(&motion([30.0, 0.0, 0.0], [0.0; 3]), t_cmd)
        .unwrap();
    let moving = d.read_state(monotonic_ns()).unwrap();
    assert_eq!(moving.motion, MotionState::Moving);
    assert_eq!(moving.settled_ns, 0);
    let settled = wait_for(&mut d, MotionState::Settled);
    assert!(settled.settled_ns > t_cmd);
    let moved = before.pose.inverse() * settled.pose;
    assert!((moved.translation.vector.x - 0.03).abs() < 2e-6, "{moved}");
}

#[test]
fn read_state_polls_at_most_once_per_poll_interval() {
    let fake = fake(FakeConfig::default());
    let mut d = HsesDriver::new(HsesDriverConfig {
        poll_interval_ms: 1000,
        ..driver_config(&fake)
    })
    .unwrap();
    d.configure().unwrap();
    let requests = || fake.with_controller(|c| c.log().len());
    let t = monotonic_ns();
    let first = d.read_state(t).unwrap();
    let n = requests();
    let again = d.read_state(t + 999_000_000).unwrap();
    assert_eq!(requests(), n, "a read within the interval must not poll");
    assert_eq!(again, first);
    d.read_state(t + 1_000_000_000).unwrap();
    assert_eq!(
        requests(),
        n + 2,
        "status and position once the interval has passed"
    );
}

#[test]
fn a_command_replaces_a_motion_in_progress() {
    let fake = fake(FakeConfig::default());
    let mut d = driver_in_a_long_move(&fake);
    std::thread::sleep(Duration::from_millis(50));
    d.command(&motion([0.0, 2.0, 0.0], [0.0; 3]), monotonic_ns())
        .unwrap();
    wait_for(&mut d, MotionState::Settled);
    assert_eq!(accepted_moves(&fake), 2);
    // No move was refused as "operating": the first was stopped before the second was sent.
    assert_eq!(move_requests(&fake), 2);
    let moved = (start_pose().inverse() * fake_pose(&fake))
        .translation
        .vector;
    assert!(moved.x > 0.0 && moved.x < 0.03, "{moved}");
    assert!((moved.y - 0.002).abs() < 2e-6, "{moved}");
}

#[test]
fn an_alarm_is_a_fault() {
    let fake = fake(FakeConfig::default());
    let mut d = faulted_by_an_alarm(&fake);
    assert_fault(&d.command(&nudge(), monotonic_ns()));
    assert_eq!(move_requests(&fake), 0);

    // An alarm raised by the move request itself.
    let fake = fake_with_alarm_on_first_move();
    let mut d = active(&fake);
    assert_fault(&d.command(&nudge(), monotonic_ns()));
    assert_eq!(accepted_moves(&fake), 0);
}

fn fake_with_alarm_on_first_move() -> FakeServer {
    fake(FakeConfig {
        alarm_after_moves: Some(0),
        ..FakeConfig::default()
    })
}

#[test]
fn not_remote_is_refused() {
    let fake = fake(FakeConfig::default());
    let mut d = active(&fake);
    fake.with_controller(|c| c.set_remote(false));
    assert!(matches!(
        d.command(&nudge(), monotonic_ns()),
        Err(DriverError::Refused(_))
    ));
    assert_eq!(accepted_moves(&fake), 0);
    assert_eq!(motion_now(&mut d), MotionState::Fault);
}

#[test]
fn a_lost_move_reply_is_a_communication_error_and_the_move_is_not_resent() {
    let fake = fake(FakeConfig::default());
    // 40 mm at 20 mm/s = 2 s: still running when the client reads back after its 50 ms
    // timeout, with close to 2 s to spare for a loaded machine.
    let inc = motion([40.0, 0.0, 0.0], [0.0; 3]);
    let mut d = command_losing_its_reply(
        &fake,
        20.0,
        &inc,
        &["reply lost", "seen running", "NOT resent"],
    );
    // The robot executes it; the driver reports Moving, then Settled, and never resends.
    assert_eq!(motion_now(&mut d), MotionState::Moving);
    wait_for(&mut d, MotionState::Settled);
    assert_eq!(accepted_moves(&fake), 1);
    assert_eq!(move_requests(&fake), 1);
    let (dt, _) = pose_error(&fake_pose(&fake), &(start_pose() * inc));
    assert!(dt < 1e-6, "{dt} m");
}

#[test]
fn a_lost_reply_of_a_move_done_before_the_read_back_is_judged_against_the_rest_position() {
    let fake = fake(FakeConfig::default());
    // 5 µm at 500 mm/s ends long before the client reads back: no running bit, but the
    // position moved away from where the driver saw the robot at rest: it executed.
    let inc = motion([0.005, 0.0, 0.0], [0.0; 3]);
    let mut d = command_losing_its_reply(&fake, 500.0, &inc, &["moved away", "NOT resent"]);
    let st = wait_for(&mut d, MotionState::Settled);
    let (dt, _) = pose_error(&st.pose, &(start_pose() * inc));
    assert!(dt < 1.5e-6, "{dt} m");
    assert_eq!(move_requests(&fake), 1);
    assert_eq!(d.moves_sent(), 1);
    assert_eq!(d.last_move().unwrap().fate, MoveFate::StartedReplyLost);
    assert_eq!(d.fault(), None);
}

#[test]
fn a_lost_reply_with_no_motion_seen_latches_fault_and_is_not_resent() {
    let fake = fake(FakeConfig::default());
    let mut d = lost_reply_driver(&fake, 500.0);
    assert_eq!(motion_now(&mut d), MotionState::Settled);
    // The controller refuses the move (teach mode) and that refusal is lost: nothing moves,
    // and nothing tells the driver whether the move will still execute.
    fake.with_controller(|c| {
        c.set_remote(false);
        c.drop_next_reply_to(command::MOVE_CARTESIAN);
    });
    assert_error_says(
        &d.command(&nudge(), monotonic_ns()),
        "fault",
        &["outcome unknown", "NOT resent"],
    );
    assert_eq!(d.last_move().unwrap().fate, MoveFate::Unknown);
    fake.with_controller(|c| c.set_remote(true));
    let t = monotonic_ns();
    assert_eq!(d.read_state(t).unwrap().motion, MotionState::Fault);
    assert_fault(&d.command(&nudge(), t));
    assert_eq!(move_requests(&fake), 1);
    // The operator's reset lets moves through again.
    d.reset(monotonic_ns()).unwrap();
    assert_eq!(
        d.read_state(monotonic_ns() + 1_000_000_000).unwrap().motion,
        MotionState::Settled
    );
    d.command(&nudge(), monotonic_ns()).unwrap();
    wait_for(&mut d, MotionState::Settled);
    assert_eq!((move_requests(&fake), accepted_moves(&fake)), (2, 1));
}

#[test]
fn a_non_finite_motion_is_refused_before_sending() {
    let fake = fake(FakeConfig::default());
    let mut d = active(&fake);
    let bad = Isometry3::from_parts(
        Translation3::new(f64::NAN, 0.0, 0.0),
        UnitQuaternion::identity(),
    );
    assert!(matches!(
        d.command(&bad, monotonic_ns()),
        Err(DriverError::Refused(_))
    ));
    assert_eq!(move_requests(&fake), 0);
}

#[test]
fn config_validation_errors_name_the_key_and_range() {
    let base = HsesDriverConfig::with_address("192.168.255.1:10040");
    assert_eq!(base.validate(), Ok(()));
    let cases: Vec<(HsesDriverConfig, &str)> = vec![
        (HsesDriverConfig::with_address("192.168.255.1"), "address"),
        (HsesDriverConfig::with_address("robot:0"), "address"),
        (
            HsesDriverConfig {
                timeout_ms: 0,
                ..base.clone()
            },
            "timeout_ms",
        ),
        (
            HsesDriverConfig {
                read_retries: 11,
                ..base.clone()
            },
            "read_retries",
        ),
        (
            HsesDriverConfig {
                translation_speed_mm_s: f64::NAN,
                ..base.clone()
            },
            "translation_speed_mm_s",
        ),
        (
            HsesDriverConfig {
                rotation_speed_deg_s: 181.0,
                ..base.clone()
            },
            "rotation_speed_deg_s",
        ),
        (
            HsesDriverConfig {
                settle_timeout_ms: 1,
                ..base.clone()
            },
            "settle_timeout_ms",
        ),
        (
            HsesDriverConfig {
                poll_interval_ms: 0,
                ..base.clone()
            },
            "poll_interval_ms",
        ),
    ];
    for (config, want) in cases {
        support::assert_refused_key(&config.validate().unwrap_err(), "hses", want);
        assert!(HsesDriver::new(config).is_err());
    }
    let e = HsesDriverConfig {
        rotation_speed_deg_s: 181.0,
        ..base.clone()
    }
    .validate()
    .unwrap_err();
    assert!(e.to_string().contains("[0.1, 180]"), "{e}");
}

#[test]
fn config_tables_are_parsed_with_defaults_and_unknown_keys_refused() {
    let t: toml::Table = toml::from_str(
        "address = \"10.0.0.2:10040\"\ntimeout_ms = 100\ntranslation_speed_mm_s = 20.0\n",
    )
    .unwrap();
    let c = HsesDriverConfig::from_table(&t).unwrap();
    assert_eq!(c.timeout_ms, 100);
    assert_eq!(c.read_retries, 2);
    assert_eq!(c.poll_interval_ms, 10);

    let t: toml::Table = toml::from_str("address = \"10.0.0.2:10040\"\ntimeout = 100\n").unwrap();
    let e = HsesDriverConfig::from_table(&t).unwrap_err();
    assert!(matches!(e, SectionError::Parse { .. }));
    assert!(e.to_string().contains("timeout"), "{e}");

    let t: toml::Table = toml::from_str("timeout_ms = 100\n").unwrap();
    let e = HsesDriverConfig::from_table(&t).unwrap_err();
    assert!(e.to_string().contains("address"), "{e}");

    let t: toml::Table = toml::from_str("address = \"10.0.0.2:10040\"\ntimeout_ms = 0\n").unwrap();
    assert!(matches!(
        HsesDriverConfig::from_table(&t),
        Err(SectionError::Invalid {
            key: "timeout_ms",
            ..
        })
    ));
}

// ---------------------------------------------------------------------------------------------
// jog

fn paper_hand_eye() -> HandEye {
    HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1).unwrap()
}

fn limits() -> StepLimits {
    StepLimits {
        max_translation_m: 0.2,
        max_rotation_rad: 5f64.to_radians(),
    }
}

fn fast_jog() -> JogOptions {
    JogOptions {
        settle_timeout: WAIT,
        poll_interval: Duration::from_millis(2),
    }
}

#[test]
fn parse_camera_increment_converts_mm_and_degrees() {
    let inc = parse_camera_increment_mm_deg([10.0, -20.0, 30.0, 1.0, -2.0, 90.0]);
    assert!((inc.translation - Vector3::new(0.01, -0.02, 0.03)).norm() < 1e-15);
    let want = Vector3::new(1f64, -2.0, 90.0).map(f64::to_radians);
    assert!((inc.rotation - want).norm() < 1e-15);
}

#[test]
fn jog_beyond_the_limits_sends_nothing() {
    let fake = fake(FakeConfig::default());
    let mut d = HsesDriver::new(driver_config(&fake)).unwrap();
    let he = paper_hand_eye();
    let inc = parse_camera_increment_mm_deg([10.0, 0.0, 0.0, 0.0, -6.0, 0.0]);
    let e = jog(&mut d, &he, &inc, &limits()).unwrap_err();
    let JogError::BeyondLimits { axis, value, limit } = e else {
        panic!("{e:?}");
    };
    assert_eq!(axis, Axis::Ry);
    assert!((value - (-6f64).to_radians()).abs() < 1e-12);
    assert!((limit - 5f64.to_radians()).abs() < 1e-12);
    assert!(e.is_input_error());
    let text = e.to_string();
    assert!(
        text.contains("RY") && text.contains("-6.0000 deg"),
        "{text}"
    );
    assert!(text.contains("±5.0000 deg"), "{text}");

    let inc = parse_camera_increment_mm_deg([0.0, 0.0, 250.0, 0.0, 0.0, 0.0]);
    assert!(matches!(
        jog(&mut d, &he, &inc, &limits()),
        Err(JogError::BeyondLimits { axis: Axis::Tz, .. })
    ));
    let inc = parse_camera_increment_mm_deg([0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0]);
    assert!(matches!(
        jog(&mut d, &he, &inc, &limits()),
        Err(JogError::NonFinite { axis: Axis::Ty, .. })
    ));
    // Nothing at all reached the controller, and the driver was not even configured.
    assert_eq!(accepted_moves(&fake), 0);
    assert_eq!(fake.with_controller(|c| c.log().len()), 0);
    assert_eq!(d.lifecycle(), Lifecycle::Unconfigured);
}

#[test]
fn jog_within_the_limits_sends_one_move_and_the_pose_changes_as_eq16_predicts() {
    let fake = fake(FakeConfig::default());
    let mut d = HsesDriver::new(driver_config(&fake)).unwrap();
    let he = paper_hand_eye();
    let inc = parse_camera_increment_mm_deg([8.0, -5.0, 12.0, 1.0, -2.0, 1.5]);
    let report = jog_with(&mut d, &he, &inc, &limits(), &fast_jog()).unwrap();
    assert_eq!(report.driver, "hses");
    assert_eq!(accepted_moves(&fake), 1);
    assert_eq!(move_requests(&fake), 1);
    // Start as the fake started; end as eq 16 predicts.
    let (dt, dr) = pose_error(&report.start_pose, &start_pose());
    assert!(dt < 1e-6 && dr < 1e-4, "{dt} m {dr} deg");
    let expected = start_pose() * he.end_effector_motion(&inc);
    let (dt, dr) = pose_error(&fake_pose(&fake), &expected);
    assert!(dt < 2e-6 && dr < 2e-4, "{dt} m {dr} deg");
    assert!(report.translation_error_m < 3e-6, "{report:?}");
    assert!(report.rotation_error_rad.to_degrees() < 3e-4, "{report:?}");
    // The camera itself moved by the commanded increment in its own frame.
    let cam0 = report.start_pose * he.m_ex;
    let cam1 = report.end_pose * he.m_ex;
    let (dt, dr) = pose_error(&(cam0.inverse() * cam1), &inc.exp());
    assert!(dt < 5e-6 && dr < 5e-4, "{dt} m {dr} deg");
    assert_ne!(report.settled_ns, 0);
    // The jog brought the driver down again: servo off.
    assert_eq!(d.lifecycle(), Lifecycle::Inactive);
    assert!(!fake.with_controller(|c| c.status(Instant::now()).servo_on));
}

#[test]
fn jog_reports_a_fault_and_still_deactivates() {
    let fake = fake_with_alarm_on_first_move();
    let mut d = HsesDriver::new(driver_config(&fake)).unwrap();
    let inc = Increment::new(Vector3::new(0.001, 0.0, 0.0), Vector3::zeros());
    let e = jog_with(&mut d, &paper_hand_eye(), &inc, &limits(), &fast_jog()).unwrap_err();
    assert!(
        matches!(
            e,
            JogError::Driver {
                source: DriverError::Fault(_),
                ..
            }
        ),
        "{e:?}"
    );
    assert!(!e.is_input_error());
    assert_eq!(d.lifecycle(), Lifecycle::Inactive);
    assert_eq!(accepted_moves(&fake), 0);
}

// ---------------------------------------------------------------------------------------------
// Safety (issue 14): hold, latched faults, reply matching, alarms

/// 0x8A requests the fake logged after the first `skip` log entries.
fn moves_after(fake: &FakeServer, skip: usize) -> usize {
    requests_after(fake, skip, command::MOVE_CARTESIAN)
}

fn log_len(fake: &FakeServer) -> usize {
    fake.with_controller(|c| c.log().len())
}

fn hold_command_on(fake: &FakeServer) -> bool {
    fake.with_controller(|c| c.status(Instant::now()).hold_command)
}

/// A driver whose timeouts are meant to expire: 100 ms per attempt against replies delayed by
/// 1 s or more (≥ 900 ms to spare), two retries for reads.
fn short_timeout_driver(fake: &FakeServer, translation_speed_mm_s: f64) -> HsesDriver {
    active_with(HsesDriverConfig {
        timeout_ms: 100,
        read_retries: 2,
        translation_speed_mm_s,
        settle_timeout_ms: 5000,
        ..driver_config(fake)
    })
}

fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + WAIT;
    while !f() {
        assert!(Instant::now() < deadline, "never {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_hold_keeps_the_hses_hold_on_until_the_next_command_releases_it() {
    let fake = fake(FakeConfig::default());
    // Held after ~100 ms of the 1 s move.
    let mut d = driver_in_a_long_move(&fake);
    std::thread::sleep(Duration::from_millis(100));
    d.hold(monotonic_ns()).unwrap();
    // The controller is left held (0x83 hold on), servo on, not moving, mid-way.
    let st = fake.with_controller(|c| c.status(Instant::now()));
    assert!(st.hold_command && st.servo_on && !st.running, "{st:?}");
    let held = fake_pose(&fake);
    let travelled = (start_pose().inverse() * held).translation.vector.x;
    assert!(
        travelled > 0.001 && travelled < 0.04,
        "travelled {travelled} m"
    );
    std::thread::sleep(Duration::from_millis(200));
    assert!(hold_command_on(&fake), "the hold was released by itself");
    let st = d.read_state(monotonic_ns()).unwrap();
    assert_eq!(st.motion, MotionState::Holding);
    assert_ne!(st.settled_ns, 0);
    let (dt, _) = pose_error(&fake_pose(&fake), &held);
    assert!(dt < 1e-9, "moved {dt} m while held");
    // The next command switches the hold off, then moves.
    let before = log_len(&fake);
    d.command(&nudge(), monotonic_ns()).unwrap();
    let log = fake.with_controller(|c| c.log()[before..].to_vec());
    let release = log
        .iter()
        .position(|r| {
            r.command == command::HOLD_SERVO && r.instance == 1 && r.switch == Some(false)
        })
        .expect("hold off sent");
    let mv = log
        .iter()
        .position(|r| r.command == command::MOVE_CARTESIAN)
        .expect("move sent");
    assert!(release < mv, "{log:?}");
    assert_eq!(log[mv].reply_status, Some(0), "{log:?}");
    assert!(!hold_command_on(&fake));
    wait_for(&mut d, MotionState::Settled);
    let (dt, _) = pose_error(
        &fake_pose(&fake),
        &(held * motion([1.0, 0.0, 0.0], [0.0; 3])),
    );
    assert!(dt < 2e-6, "{dt} m");
    assert_eq!((accepted_moves(&fake), move_requests(&fake)), (2, 2));
    // Held while at rest (the controller watch, a hold command): the same.
    d.hold(monotonic_ns()).unwrap();
    assert!(hold_command_on(&fake));
    d.command(&motion([0.0, 1.0, 0.0], [0.0; 3]), monotonic_ns())
        .unwrap();
    assert!(!hold_command_on(&fake));
    assert_eq!((accepted_moves(&fake), move_requests(&fake)), (3, 3));
}

#[test]
fn an_alarm_latches_fault_even_after_the_pendant_clears_it() {
    let fake = fake(FakeConfig::default());
    let mut d = faulted_by_an_alarm(&fake);
    // The operator clears the alarm at the pendant: the robot controller would accept moves
    // again (servo on), but the driver stays in Fault until an explicit reset.
    fake.with_controller(robot_adapter::hses::FakeController::clear_alarm);
    let mut client_side = robot_adapter::hses::HsesClient::connect(
        fake.local_addr(),
        robot_adapter::hses::ClientConfig::default(),
    )
    .unwrap();
    client_side.set_servo(true).unwrap();
    let t = monotonic_ns() + 1_000_000_000;
    assert_eq!(d.read_state(t).unwrap().motion, MotionState::Fault);
    let before = log_len(&fake);
    for k in 0..3 {
        assert_fault(&d.command(&nudge(), t + k));
    }
    assert_eq!(
        moves_after(&fake, before),
        0,
        "a move was sent while in Fault"
    );
    assert_eq!(accepted_moves(&fake), 0);
    assert_eq!(resets_sent(&fake), 0, "only reset() sends 0x82");
    // The operator's reset: nothing left to reset on the controller, the latch is cleared.
    d.reset(monotonic_ns()).unwrap();
    assert_eq!(resets_sent(&fake), 0, "no alarm left: no 0x82");
    assert_eq!(d.fault(), None);
    let t = monotonic_ns() + 2_000_000_000;
    assert_eq!(d.read_state(t).unwrap().motion, MotionState::Settled);
    d.command(&nudge(), monotonic_ns()).unwrap();
    wait_for(&mut d, MotionState::Settled);
    assert_eq!(accepted_moves(&fake), 1);
}

/// 0x82 requests the fake received.
fn resets_sent(fake: &FakeServer) -> usize {
    requests_after(fake, 0, command::ALARM_RESET)
}

#[test]
fn reset_fails_while_the_alarm_persists_and_servo_comes_back_only_through_activate() {
    let fake = fake(FakeConfig::default());
    let mut d = active(&fake);
    fake.with_controller(|c| {
        c.raise_alarm_with(Instant::now(), 4107, "OUT OF RANGE (ABSO DATA)");
        c.set_alarm_persistent(true);
    });
    assert_eq!(motion_now(&mut d), MotionState::Fault);
    let latched = d.fault().expect("latched").to_owned();
    assert!(
        latched.contains("4107") && latched.contains("OUT OF RANGE"),
        "{latched}"
    );
    // The cause is still there: the reset is sent, the alarm stays, the fault stays latched.
    let e = d.reset(monotonic_ns()).unwrap_err();
    let DriverError::Fault(msg) = &e else {
        panic!("{e:?}");
    };
    assert!(msg.contains("persists") && msg.contains("4107"), "{msg}");
    assert_eq!(resets_sent(&fake), 1);
    assert!(d.fault().is_some());
    let before = log_len(&fake);
    assert_fault(&d.command(&nudge(), monotonic_ns()));
    assert_eq!(moves_after(&fake, before), 0);
    // Cause removed: the reset clears the alarm and the latch. The alarm turned the servo off;
    // reset does not turn it on (read_state: Fault, servo off while active), activate does.
    fake.with_controller(|c| c.set_alarm_persistent(false));
    d.reset(monotonic_ns()).unwrap();
    assert_eq!(resets_sent(&fake), 2);
    assert_eq!(d.fault(), None);
    let st = fake.with_controller(|c| c.status(Instant::now()));
    assert!(!st.alarm && !st.servo_on, "{st:?}");
    assert_eq!(
        d.read_state(monotonic_ns() + 1_000_000_000).unwrap().motion,
        MotionState::Fault
    );
    d.deactivate().unwrap();
    d.activate().unwrap();
    d.command(&nudge(), monotonic_ns()).unwrap();
    wait_for(&mut d, MotionState::Settled);
    assert_eq!(accepted_moves(&fake), 1);
    // An operation error (status bit "error") is cancelled with 0x82 instance 2.
    fake.with_controller(|c| c.raise_error(Instant::now()));
    assert_fault(&d.command(&nudge(), monotonic_ns()));
    d.reset(monotonic_ns()).unwrap();
    let instances: Vec<u16> = fake.with_controller(|c| {
        c.log()
            .iter()
            .filter(|r| r.command == command::ALARM_RESET)
            .map(|r| r.instance)
            .collect()
    });
    assert_eq!(instances, [1, 1, 2]);
    d.command(&nudge(), monotonic_ns()).unwrap();
}

#[test]
fn activate_and_reset_follow_the_lifecycle_and_the_latch() {
    let fake = fake(FakeConfig::default());
    let mut d = HsesDriver::new(driver_config(&fake)).unwrap();
    assert_eq!(
        d.reset(0),
        Err(DriverError::WrongState {
            call: "reset",
            state: Lifecycle::Unconfigured
        })
    );
    d.configure().unwrap();
    d.activate().unwrap();
    fake.with_controller(|c| c.raise_alarm(Instant::now()));
    assert_eq!(motion_now(&mut d), MotionState::Fault);
    d.deactivate().unwrap();
    fake.with_controller(robot_adapter::hses::FakeController::clear_alarm);
    // Deactivating does not clear the latch, and activation is refused while it is latched.
    assert!(matches!(d.activate(), Err(DriverError::Fault(_))));
    assert_eq!(d.lifecycle(), Lifecycle::Inactive);
    assert!(!fake.with_controller(|c| c.status(Instant::now()).servo_on));
    d.reset(monotonic_ns()).unwrap();
    d.activate().unwrap();
    d.command(&nudge(), monotonic_ns()).unwrap();
    wait_for(&mut d, MotionState::Settled);
}

#[test]
fn a_move_refused_for_an_alarm_reports_the_alarm_code_and_text() {
    let fake = fake_with_alarm_on_first_move();
    let mut d = active(&fake);
    let e = d.command(&nudge(), monotonic_ns()).unwrap_err();
    let DriverError::Fault(msg) = &e else {
        panic!("{e:?}");
    };
    assert!(
        msg.contains(&robot_adapter::hses::fake::FAKE_ALARM_CODE.to_string()),
        "{msg}"
    );
    assert!(
        msg.contains(robot_adapter::hses::fake::FAKE_ALARM_TEXT),
        "{msg}"
    );
}

#[test]
fn a_move_reply_after_its_timeout_latches_fault() {
    let fake = fake(FakeConfig::default());
    // 40 mm at 20 mm/s = 2 s: still running when the client reads back after its 100 ms
    // timeout; the reply itself comes 1 s late.
    let mut d = short_timeout_driver(&fake, 20.0);
    fake.with_controller(|c| {
        c.inject_reply_fault(
            command::MOVE_CARTESIAN,
            robot_adapter::hses::ReplyFault::Delay(Duration::from_secs(1)),
        );
    });
    let inc = motion([40.0, 0.0, 0.0], [0.0; 3]);
    let r = d.command(&inc, monotonic_ns());
    assert!(r.is_err(), "{r:?}");
    // Once the late reply is in, the driver is in Fault, and stays there.
    wait_until("Fault after the late reply", || {
        motion_now(&mut d) == MotionState::Fault
    });
    let before = log_len(&fake);
    assert_fault(&d.command(&nudge(), monotonic_ns()));
    assert_eq!(moves_after(&fake, before), 0);
    // The one move executed once.
    wait_until("the fake at rest", || {
        !fake.with_controller(|c| c.status(Instant::now()).running)
    });
    let (dt, _) = pose_error(&fake_pose(&fake), &(start_pose() * inc));
    assert!(dt < 1e-6, "{dt} m");
    assert_eq!(accepted_moves(&fake), 1);
}

#[test]
fn a_move_that_executes_after_its_timeout_latches_fault_and_nothing_more_is_sent() {
    let fake = fake(FakeConfig::default());
    let mut d = short_timeout_driver(&fake, 100.0);
    // The controller processes the move 1 s after it arrived: the client's read-back (after
    // its 100 ms timeout) sees no motion, and the robot moves long after.
    fake.with_controller(|c| {
        c.delay_next_request(command::MOVE_CARTESIAN, Duration::from_secs(1));
    });
    let inc = motion([10.0, 0.0, 0.0], [0.0; 3]);
    let r = d.command(&inc, monotonic_ns());
    assert!(matches!(r, Err(DriverError::Fault(_))), "{r:?}");
    assert_eq!(motion_now(&mut d), MotionState::Fault);
    // The move executes late; the driver stays in Fault and sends nothing more.
    wait_until("the late move executed", || accepted_moves(&fake) == 1);
    let before = log_len(&fake);
    for _ in 0..20 {
        let st = d.read_state(monotonic_ns()).unwrap();
        assert_eq!(st.motion, MotionState::Fault);
        assert_fault(&d.command(&nudge(), monotonic_ns()));
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(moves_after(&fake, before), 0);
    wait_until("the fake at rest", || {
        !fake.with_controller(|c| c.status(Instant::now()).running)
    });
    let (dt, _) = pose_error(&fake_pose(&fake), &(start_pose() * inc));
    assert!(dt < 1e-6, "{dt} m");
}

/// Polls until the robot is at rest (`Settled`) or the driver is in `Fault`; read errors (replies
/// lost to fault injection) are retried.
fn settle_or_fault(d: &mut HsesDriver) -> MotionState {
    let deadline = Instant::now() + WAIT;
    loop {
        if let Ok(st) = d.read_state(monotonic_ns())
            && matches!(st.motion, MotionState::Settled | MotionState::Fault)
        {
            return st.motion;
        }
        assert!(Instant::now() < deadline, "never settled");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The fake's displacement from the start, in the start tool frame (m).
fn displacement(fake: &FakeServer) -> Vector3<f64> {
    (start_pose().inverse() * fake_pose(fake))
        .translation
        .vector
}

#[test]
fn many_small_moves_through_a_lossy_link_execute_exactly_as_reported() {
    use robot_adapter::hses::{Chaos, ReplyFault};
    const MOVES: usize = 60;
    // Every injected delay is 300 ms beyond the 100 ms timeout.
    const LATE: Duration = Duration::from_millis(400);
    let fake = fake(FakeConfig::default());
    let mut d = short_timeout_driver(&fake, 500.0);
    fake.with_controller(|c| {
        c.set_chaos(Some(Chaos {
            seed: 14,
            drop: 0.03,
            delay: 0.03,
            delay_by: LATE,
            duplicate: 0.03,
            reorder: 0.03,
            delay_request: 0.02,
        }));
    });
    // Pure translations (tool frame, constant orientation): executed moves add up in any order.
    let increment = |i: usize| {
        let mut t = [0.0; 3];
        t[i % 3] = if i.is_multiple_of(2) { 1.0 } else { -0.6 } * (1.0 + 0.1 * (i % 7) as f64);
        Vector3::from(t) * 1e-3
    };
    let mut executed = Vector3::zeros();
    let mut executed_count = 0u32;
    let mut unknown: Vec<Vector3<f64>> = Vec::new();
    let mut episodes = 0;
    for i in 0..MOVES {
        // Besides the random faults, each kind once on a move for certain.
        fake.with_controller(|c| match i {
            10 => c.delay_next_request(command::MOVE_CARTESIAN, LATE),
            20 => c.inject_reply_fault(command::MOVE_CARTESIAN, ReplyFault::Delay(LATE)),
            30 => c.inject_reply_fault(command::MOVE_CARTESIAN, ReplyFault::Reorder),
            40 => c.inject_reply_fault(command::MOVE_CARTESIAN, ReplyFault::Duplicate),
            50 => c.inject_reply_fault(command::MOVE_CARTESIAN, ReplyFault::Drop),
            _ => {}
        });
        let inc = increment(i);
        let sent = d.moves_sent();
        let r = d.command(
            &Isometry3::from_parts(Translation3::from(inc), UnitQuaternion::identity()),
            monotonic_ns(),
        );
        if d.moves_sent() > sent {
            let m = d.last_move().unwrap();
            assert_eq!(m.seq, d.moves_sent());
            match m.fate {
                MoveFate::Accepted | MoveFate::StartedReplyLost => {
                    executed += inc;
                    executed_count += 1;
                }
                MoveFate::Unknown => {
                    // The outcome-unknown case: Fault, latched, at once.
                    assert!(matches!(r, Err(DriverError::Fault(_))), "{r:?}");
                    assert!(d.fault().is_some());
                    unknown.push(inc);
                }
                MoveFate::Refused => {}
            }
        } else {
            // Not sent (a read before it timed out): nothing to account for.
            assert!(r.is_err(), "{r:?}");
        }
        if settle_or_fault(&mut d) != MotionState::Fault && d.fault().is_none() {
            continue;
        }
        // A fault: nothing more is sent, whatever is asked.
        episodes += 1;
        let sent = d.moves_sent();
        for _ in 0..3 {
            assert_fault(&d.command(&nudge(), monotonic_ns()));
        }
        assert_eq!(d.moves_sent(), sent);
        // A move the fake held back executes now, late: wait until every move sent has
        // reached it (and none more) and it is at rest.
        wait_until("every move sent processed, the fake at rest", || {
            move_requests(&fake) as u64 == sent
                && !fake.with_controller(|c| c.status(Instant::now()).running)
        });
        // An unknown move executed either once or not at all; everything else as reported.
        assert!(unknown.len() <= 1, "{unknown:?}");
        let residual = displacement(&fake) - executed;
        if let Some(u) = unknown.pop() {
            if (residual - u).norm() < 3e-6 {
                executed += u;
                executed_count += 1;
            } else {
                assert!(
                    residual.norm() < 3e-6,
                    "residual {residual:?}, unknown {u:?}"
                );
            }
        } else {
            assert!(residual.norm() < 3e-6, "residual {residual:?} (move {i})");
        }
        // The operator's reset (its own requests may be lost too: retried).
        let deadline = Instant::now() + WAIT;
        while let Err(e) = d.reset(monotonic_ns()) {
            assert!(
                matches!(e, DriverError::Timeout(_) | DriverError::Communication(_)),
                "{e:?}"
            );
            assert!(Instant::now() < deadline, "reset never succeeded: {e:?}");
        }
    }
    fake.with_controller(|c| c.set_chaos(None));
    let sent = d.moves_sent();
    wait_until("every move sent processed, the fake at rest", || {
        move_requests(&fake) as u64 == sent
            && !fake.with_controller(|c| c.status(Instant::now()).running)
    });
    // Nothing executed twice, nothing lost silently, nothing resent.
    let residual = displacement(&fake) - executed;
    assert!(residual.norm() < 3e-6, "residual {residual:?}");
    assert_eq!(accepted_moves(&fake), executed_count);
    assert_eq!(move_requests(&fake) as u64, d.moves_sent());
    // The faults did happen.
    let log = fake.with_controller(|c| c.log().to_vec());
    for kind in [
        ReplyFault::Drop,
        ReplyFault::Delay(LATE),
        ReplyFault::Duplicate,
        ReplyFault::Reorder,
    ] {
        assert!(log.iter().any(|r| r.fault == Some(kind)), "no {kind:?}");
    }
    let stats = d.client_stats().unwrap();
    assert!(stats.late_move_replies >= 2, "{stats:?}");
    assert!(episodes >= 3, "{episodes} fault episodes");
    assert!(
        executed_count as usize > MOVES / 2,
        "{executed_count} executed"
    );
}
