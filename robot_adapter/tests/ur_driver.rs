//! The UR driver against the in-process fake controller (`robot_adapter::ur::fake`): the
//! lifecycle, motion, hold, and every hostile input at the driver's door — each must leave the
//! simulated arm where it was and, once active, latch a fault until a deliberate reset.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

mod support;

use std::io::{Read, Write};
use std::net::TcpListener;
use std::time::{Duration, Instant};

use ipc_types::MotionState;
use ipc_types::ipc::monotonic_ns;
use nalgebra::{Isometry3, Vector3};
use robot_adapter::driver::{DriverError, DriverState, Lifecycle, RobotDriver};
use robot_adapter::section::DriverSection;
use robot_adapter::ur::rtde::robot_mode;
use robot_adapter::ur::{FakeEvent, FakeUr, FakeUrConfig, UrDriver, UrDriverConfig, WireFault};

fn driver_config(fake: &FakeUr) -> UrDriverConfig {
    UrDriverConfig {
        frequency_hz: 125.0,
        connect_timeout_ms: 2000,
        // Generous against a loaded machine: the late stretch injected below is 1.5 s.
        stale_timeout_ms: 400,
        translation_speed_mm_s: 200.0,
        rotation_speed_deg_s: 90.0,
        settle_timeout_ms: 2000,
        ..fake.driver_config()
    }
}

fn fake(config: FakeUrConfig) -> FakeUr {
    FakeUr::spawn_local(config).expect("fake UR")
}

fn driver(fake: &FakeUr) -> UrDriver {
    UrDriver::new(driver_config(fake)).expect("valid config")
}

fn up(fake: &FakeUr) -> UrDriver {
    up_with(driver_config(fake))
}

/// A driver with `config`, configured and active.
fn up_with(config: UrDriverConfig) -> UrDriver {
    let mut d = UrDriver::new(config).expect("valid config");
    d.configure().expect("configure");
    d.activate().expect("activate");
    d
}

fn read(d: &mut UrDriver) -> DriverState {
    d.read_state(monotonic_ns()).expect("read_state")
}

/// Reads until `want` (5 s at most).
fn wait_motion(d: &mut UrDriver, want: MotionState) -> DriverState {
    let t0 = Instant::now();
    loop {
        let st = d.read_state(monotonic_ns());
        if let Ok(s) = st
            && s.motion == want
        {
            return s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "no {want:?} within 5 s: {st:?}, fault {:?}",
            d.fault()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn pose_of(fake: &FakeUr) -> Isometry3<f64> {
    fake.with_robot(robot_adapter::ur::Robot::pose)
}

fn distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        a.rotation.angle_to(&b.rotation),
    )
}

fn step(t: [f64; 3], r: [f64; 3]) -> Isometry3<f64> {
    Isometry3::new(Vector3::from(t), Vector3::from(r))
}

#[test]
fn a_move_is_pose_times_increment_in_the_tool_frame_and_settles() {
    let f = fake(FakeUrConfig::default());
    let start = pose_of(&f);
    let mut d = up(&f);
    assert_eq!(d.lifecycle(), Lifecycle::Active);
    assert_eq!(d.controller_version(), Some([5, 12, 0, 0]));
    let s0 = read(&mut d);
    assert_eq!(s0.motion, MotionState::Settled);
    assert!(distance(&s0.pose, &start).0 < 1e-12);
    let motion = step([0.01, -0.005, 0.02], [0.0, 0.02, 0.05]);
    d.command(&motion, monotonic_ns()).unwrap();
    assert_eq!(read(&mut d).motion, MotionState::Moving);
    let end = wait_motion(&mut d, MotionState::Settled);
    let want = start * motion;
    let (dt, dr) = distance(&end.pose, &want);
    assert!(
        dt < 1e-9 && dr < 1e-9,
        "{dt} m, {dr} rad from start · motion"
    );
    let (dt, dr) = distance(&pose_of(&f), &want);
    assert!(dt < 1e-9 && dr < 1e-9, "the fake's pose: {dt} m, {dr} rad");
    assert!(end.settled_ns > 0);
    d.deactivate().unwrap();
    assert_eq!(d.lifecycle(), Lifecycle::Inactive);
    // The stop program replaced the control program.
    let events = f.with_robot(|r, _| r.events().to_vec());
    assert!(
        matches!(
            events.as_slice(),
            [
                FakeEvent::Program {
                    control: true,
                    started: true
                },
                FakeEvent::Move { id: 1, .. },
                FakeEvent::Program {
                    control: false,
                    started: false
                },
            ]
        ),
        "{events:?}"
    );
}

#[test]
fn a_hold_stops_the_motion_part_way_and_a_newer_command_replaces_a_running_one() {
    let f = fake(FakeUrConfig::default());
    // 100 mm at 50 mm/s: two seconds, far longer than the waits below even on a loaded machine.
    let mut d = up_with(UrDriverConfig {
        translation_speed_mm_s: 50.0,
        ..driver_config(&f)
    });
    let start = read(&mut d).pose;
    d.command(&step([0.1, 0.0, 0.0], [0.0; 3]), monotonic_ns())
        .unwrap();
    std::thread::sleep(Duration::from_millis(150));
    d.hold(monotonic_ns()).unwrap();
    let a = wait_motion(&mut d, MotionState::Holding).pose;
    std::thread::sleep(Duration::from_millis(200));
    let b = read(&mut d);
    assert_eq!(b.motion, MotionState::Holding);
    assert!(distance(&a, &b.pose).0 < 1e-12, "moved after the hold");
    let moved = distance(&start, &a).0;
    assert!(moved > 0.001 && moved < 0.099, "moved {moved} m of 0.1 m");

    // A move replaced part-way: the second (10 mm down) starts from where the first was
    // stopped, so the end is short of the first's 100 mm.
    d.command(&step([0.0, 0.1, 0.0], [0.0; 3]), monotonic_ns())
        .unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let second = step([0.0, 0.0, -0.01], [0.0; 3]);
    d.command(&second, monotonic_ns()).unwrap();
    let end = wait_motion(&mut d, MotionState::Settled).pose;
    let from_hold = distance(&b.pose, &end).0;
    assert!(
        from_hold > 0.0099 && from_hold < 0.099,
        "{from_hold} m from the held pose"
    );
    assert_eq!(f.with_robot(|r, _| r.moves()), 3);
    assert_eq!(d.commands_sent(), 4);
}

#[test]
fn a_protective_stop_latches_until_it_is_unlocked_and_reset() {
    let f = fake(FakeUrConfig::default());
    let mut d = up(&f);
    d.command(&step([0.1, 0.0, 0.0], [0.0; 3]), monotonic_ns())
        .unwrap();
    std::thread::sleep(Duration::from_millis(100));
    f.with_robot(robot_adapter::ur::Robot::protective_stop);
    let st = wait_motion(&mut d, MotionState::Fault);
    assert!(
        d.fault().unwrap().contains("protective stop"),
        "{:?}",
        d.fault()
    );
    let here = pose_of(&f);
    assert!(distance(&st.pose, &here).0 < 0.01);
    let moves = f.with_robot(|r, _| r.moves());
    let e = d
        .command(&step([0.01, 0.0, 0.0], [0.0; 3]), monotonic_ns())
        .unwrap_err();
    assert!(
        matches!(&e, DriverError::Fault(m) if m.contains("until reset")),
        "{e}"
    );
    // Still latched while the stop persists, and a reset cannot clear it.
    let e = d.reset(monotonic_ns()).unwrap_err();
    assert!(e.to_string().contains("protective stop"), "{e}");
    assert_eq!(read(&mut d).motion, MotionState::Fault);
    // Unlocked on the pendant: the fault stays latched until the reset.
    f.with_robot(|r, _| r.unlock_protective_stop());
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(read(&mut d).motion, MotionState::Fault);
    assert!(d.command(&step([0.01, 0.0, 0.0], [0.0; 3]), 1).is_err());
    assert_eq!(f.with_robot(|r, _| r.moves()), moves, "nothing was sent");
    assert!(distance(&pose_of(&f), &here).0 < 1e-12, "nothing moved");
    // The reset restarts the paused program; the next move goes.
    d.reset(monotonic_ns()).unwrap();
    assert_eq!(d.fault(), None);
    let from = read(&mut d).pose;
    let motion = step([0.0, 0.0, 0.01], [0.0; 3]);
    d.command(&motion, monotonic_ns()).unwrap();
    let end = wait_motion(&mut d, MotionState::Settled).pose;
    assert!(distance(&end, &(from * motion)).0 < 1e-9);
}

#[test]
fn a_protective_stop_on_the_move_request_moves_nothing() {
    let f = fake(FakeUrConfig {
        protective_stop_after_moves: Some(0),
        ..FakeUrConfig::default()
    });
    let start = pose_of(&f);
    let mut d = up(&f);
    d.command(&step([0.05, 0.0, 0.0], [0.0; 3]), monotonic_ns())
        .unwrap();
    wait_motion(&mut d, MotionState::Fault);
    assert!(distance(&pose_of(&f), &start).0 < 1e-12);
    assert_eq!(f.with_robot(|r, _| r.moves()), 0);
}

/// The driver never gets up; the fake's arm is untouched.
fn assert_configure_fails(f: &FakeUr, want: &str) -> DriverError {
    let start = pose_of(f);
    let mut d = driver(f);
    let e = d.configure().unwrap_err();
    assert!(e.to_string().contains(want), "{e}");
    assert_eq!(d.lifecycle(), Lifecycle::Unconfigured);
    assert!(distance(&pose_of(f), &start).0 < 1e-12);
    assert_eq!(f.with_robot(|r, _| r.moves()), 0);
    e
}

#[test]
fn a_refused_connection_is_a_communication_error_naming_the_address() {
    let port = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let mut d = UrDriver::new(UrDriverConfig {
        rtde_port: port,
        ..UrDriverConfig::with_address("127.0.0.1")
    })
    .unwrap();
    let e = d.configure().unwrap_err();
    assert!(
        matches!(&e, DriverError::Communication(m)
            if m.contains(&format!("127.0.0.1:{port}")) && m.contains("connecting to RTDE")),
        "{e}"
    );
}

#[test]
fn a_refused_protocol_version_is_refused_naming_it() {
    let f = fake(FakeUrConfig {
        accept_protocol: false,
        ..FakeUrConfig::default()
    });
    let e = assert_configure_fails(&f, "refused RTDE protocol version 2");
    assert!(matches!(e, DriverError::Refused(_)), "{e:?}");
}

#[test]
fn a_recipe_with_not_found_or_in_use_variables_is_refused_naming_them() {
    let f = fake(FakeUrConfig {
        missing_variables: vec!["output_int_register_1".into()],
        ..FakeUrConfig::default()
    });
    let e = assert_configure_fails(&f, "output recipe: output_int_register_1: NOT_FOUND");
    assert!(matches!(e, DriverError::Refused(_)), "{e:?}");
    let f = fake(FakeUrConfig {
        missing_variables: vec!["input_double_register_6".into()],
        ..FakeUrConfig::default()
    });
    assert_configure_fails(&f, "input recipe: input_double_register_6: NOT_FOUND");
    // Another client writes the input registers: refused, and it keeps them.
    let f = fake(FakeUrConfig::default());
    let mut first = up(&f);
    let e = assert_configure_fails(&f, "IN_USE");
    assert!(matches!(e, DriverError::Refused(_)), "{e:?}");
    assert_eq!(read(&mut first).motion, MotionState::Settled);
}

#[test]
fn a_robot_that_is_not_running_is_refused_at_configure() {
    let f = fake(FakeUrConfig {
        robot_mode: robot_mode::POWER_OFF,
        ..FakeUrConfig::default()
    });
    assert_configure_fails(&f, "power off");
}

/// A fake that puts input writes into its registers `delay` late, its start pose, and a driver
/// configured on it.
fn configured_with_input_delay(delay: Duration) -> (FakeUr, Isometry3<f64>, UrDriver) {
    let f = fake(FakeUrConfig {
        input_delay: delay,
        ..FakeUrConfig::default()
    });
    let start = pose_of(&f);
    let mut d = driver(&f);
    d.configure().expect("configure");
    (f, start, d)
}

/// The control program reads the command id and the session token once, when it starts. A
/// controller that puts an RTDE input write into its registers late (here 300 ms after it
/// arrived; the program upload travels on another connection) must still start the program
/// with this session's token: the driver sends it only once the registers hold them.
#[test]
fn the_program_is_sent_only_once_the_controller_holds_the_sessions_registers() {
    let (f, start, mut d) = configured_with_input_delay(Duration::from_millis(300));
    d.activate().expect("activate with late registers");
    let motion = step([0.01, 0.0, 0.005], [0.0, 0.0, 0.02]);
    d.command(&motion, monotonic_ns()).expect("command");
    let end = wait_motion(&mut d, MotionState::Settled);
    let (dt, dr) = distance(&end.pose, &(start * motion));
    assert!(
        dt < 1e-9 && dr < 1e-9,
        "{dt} m, {dr} rad from start · motion"
    );
    assert_eq!(f.with_robot(|r, _| r.moves()), 1);
}

/// A controller whose registers never take this session's id and token (its input writes
/// lost): activation is a latched fault before any program is sent, and nothing moves.
#[test]
fn registers_that_never_hold_the_session_fault_the_activation_and_nothing_moves() {
    let (f, start, mut d) = configured_with_input_delay(Duration::from_mins(10));
    let e = d
        .activate()
        .expect_err("registers that never hold the session");
    assert!(
        matches!(&e, DriverError::Fault(m) if m.contains("did not take this session's command registers")),
        "{e}"
    );
    assert_eq!(d.lifecycle(), Lifecycle::Inactive);
    assert!(
        d.command(&step([0.01, 0.0, 0.0], [0.0; 3]), monotonic_ns())
            .is_err()
    );
    let events = f.with_robot(|r, _| r.events().to_vec());
    assert!(events.is_empty(), "no program, no move: {events:?}");
    let (dt, dr) = distance(&pose_of(&f), &start);
    assert!(dt < 1e-12 && dr < 1e-12, "moved {dt} m, {dr} rad");
    assert_eq!(f.with_robot(|r, _| r.moves()), 0);
}

#[test]
fn a_program_that_does_not_start_is_a_latched_fault_and_nothing_moves() {
    let f = fake(FakeUrConfig {
        program_starts: false,
        ..FakeUrConfig::default()
    });
    let start = pose_of(&f);
    let mut d = driver(&f);
    d.configure().unwrap();
    let e = d.activate().unwrap_err();
    assert!(
        matches!(&e, DriverError::Fault(m) if m.contains("the control program did not start")),
        "{e}"
    );
    assert_eq!(d.lifecycle(), Lifecycle::Inactive);
    assert_eq!(read(&mut d).motion, MotionState::Fault);
    let e = d.activate().unwrap_err();
    assert!(e.to_string().contains("until reset"), "{e}");
    assert!(d.command(&step([0.01, 0.0, 0.0], [0.0; 3]), 1).is_err());
    assert!(distance(&pose_of(&f), &start).0 < 1e-12);
    assert_eq!(f.with_robot(|r, _| r.moves()), 0);
}

/// A wire fault after some packages: once active, the driver latches it; nothing moves and no
/// command is written. Returns the driver (latched).
fn assert_wire_fault_latches(fault: WireFault, want: &str) -> (FakeUr, UrDriver) {
    assert_wire_fault_after(50, fault, want)
}

fn assert_wire_fault_after(packages: u32, fault: WireFault, want: &str) -> (FakeUr, UrDriver) {
    let f = fake(FakeUrConfig {
        // 0.4 s at 125 Hz for 50: after the activation.
        wire_fault: Some((packages, fault)),
        ..FakeUrConfig::default()
    });
    let start = pose_of(&f);
    let mut d = driver(&f);
    d.configure().unwrap();
    // On a loaded machine the fault may come during the activation already.
    if let Err(e) = d.activate() {
        assert!(matches!(e, DriverError::Fault(_)), "{e:?}");
    } else {
        wait_motion(&mut d, MotionState::Fault);
    }
    let cause = d.fault().expect("latched").to_owned();
    assert!(cause.contains(want), "{cause}");
    let e = d.command(&step([0.01, 0.0, 0.0], [0.0; 3]), monotonic_ns());
    assert!(e.is_err(), "{e:?}");
    assert!(distance(&pose_of(&f), &start).0 < 1e-12, "nothing moved");
    assert_eq!(f.with_robot(|r, _| r.moves()), 0);
    (f, d)
}

#[test]
fn a_dropped_connection_latches_a_fault_and_the_reset_reconnects() {
    // 100 packages: 0.8 s of each connection.
    let (f, mut d) = assert_wire_fault_after(100, WireFault::Drop, "closed the RTDE connection");
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(read(&mut d).motion, MotionState::Fault, "still latched");
    // The reset opens a new RTDE session; the program kept running, so it is not restarted.
    d.reset(monotonic_ns()).unwrap();
    let st = read(&mut d);
    assert_eq!(st.motion, MotionState::Holding, "{st:?}");
    let programs = f.with_robot(|r, _| {
        r.events()
            .iter()
            .filter(|e| matches!(e, FakeEvent::Program { .. }))
            .count()
    });
    assert_eq!(programs, 1);
    // The new connection drops as well: latched again.
    wait_motion(&mut d, MotionState::Fault);
}

#[test]
fn late_packages_latch_a_fault_that_stays_after_they_come_again() {
    let (_f, mut d) = assert_wire_fault_latches(
        WireFault::Late(Duration::from_millis(1500)),
        "no RTDE data package for",
    );
    // The packages come again; the fault stays until the reset.
    std::thread::sleep(Duration::from_millis(1600));
    for _ in 0..10 {
        assert_eq!(read(&mut d).motion, MotionState::Fault);
        std::thread::sleep(Duration::from_millis(10));
    }
    d.reset(monotonic_ns()).unwrap();
    let st = read(&mut d);
    assert!(
        matches!(st.motion, MotionState::Holding | MotionState::Settled),
        "{st:?}"
    );
}

#[test]
fn garbage_on_the_stream_latches_a_fault() {
    assert_wire_fault_latches(WireFault::Garbage, "below the 3-byte header");
}

#[test]
fn a_controller_clock_that_stops_latches_a_fault() {
    assert_wire_fault_latches(WireFault::FrozenTimestamp, "timestamp did not advance");
}

#[test]
fn a_truncated_package_latches_a_fault() {
    assert_wire_fault_latches(WireFault::Truncated, "data package");
}

/// A server that accepts and answers the protocol version request with `reply` (raw bytes),
/// then stays silent.
fn hostile_server(reply: &'static [u8]) -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = l.local_addr().unwrap().port();
    std::thread::spawn(move || {
        if let Ok((mut s, _)) = l.accept() {
            let mut b = [0u8; 64];
            let _ = s.read(&mut b);
            let _ = s.write_all(reply);
            std::thread::sleep(Duration::from_secs(3));
        }
    });
    port
}

#[test]
fn a_server_that_answers_garbage_or_nothing_fails_the_handshake_in_time() {
    for (reply, want) in [
        (&b"\x00\x01V"[..], "below the 3-byte header"),
        (&b"\x00\x05V\x01"[..], "no protocol version reply"),
        (&b""[..], "no protocol version reply"),
        (&b"\x00\x04X\x01"[..], "unexpected message type 'X'"),
        (&b"\x00\x05V\x01\x01"[..], "protocol version reply: 2 bytes"),
    ] {
        let port = hostile_server(reply);
        let mut d = UrDriver::new(UrDriverConfig {
            rtde_port: port,
            connect_timeout_ms: 300,
            ..UrDriverConfig::with_address("127.0.0.1")
        })
        .unwrap();
        let t0 = Instant::now();
        let e = d.configure().unwrap_err();
        assert!(e.to_string().contains(want), "{reply:?}: {e}");
        assert!(t0.elapsed() < Duration::from_secs(2), "{reply:?}");
        assert_eq!(d.lifecycle(), Lifecycle::Unconfigured);
    }
}

/// Each range-checked key of `[ur]`, just outside its range, is refused by its own name.
#[test]
fn every_key_outside_its_range_is_refused_by_its_name() {
    let ok = UrDriverConfig::with_address("127.0.0.1");
    assert_eq!(ok.validate(), Ok(()));
    let cases: [(&str, UrDriverConfig); 10] = [
        (
            "rtde_port",
            UrDriverConfig {
                rtde_port: 0,
                ..ok.clone()
            },
        ),
        (
            "script_port",
            UrDriverConfig {
                script_port: 0,
                ..ok.clone()
            },
        ),
        (
            "frequency_hz",
            UrDriverConfig {
                frequency_hz: 600.0,
                ..ok.clone()
            },
        ),
        (
            "connect_timeout_ms",
            UrDriverConfig {
                connect_timeout_ms: 5,
                ..ok.clone()
            },
        ),
        (
            "stale_timeout_ms",
            UrDriverConfig {
                stale_timeout_ms: 6_000,
                ..ok.clone()
            },
        ),
        (
            "translation_speed_mm_s",
            UrDriverConfig {
                translation_speed_mm_s: f64::NAN,
                ..ok.clone()
            },
        ),
        (
            "rotation_speed_deg_s",
            UrDriverConfig {
                rotation_speed_deg_s: 181.0,
                ..ok.clone()
            },
        ),
        (
            "acceleration_mm_s2",
            UrDriverConfig {
                acceleration_mm_s2: 5.0,
                ..ok.clone()
            },
        ),
        (
            "stop_deceleration_mm_s2",
            UrDriverConfig {
                stop_deceleration_mm_s2: 6_000.0,
                ..ok.clone()
            },
        ),
        (
            "settle_timeout_ms",
            UrDriverConfig {
                settle_timeout_ms: 1,
                ..ok.clone()
            },
        ),
    ];
    for (want, bad) in cases {
        support::assert_refused_key(&bad.validate().unwrap_err(), "ur", want);
    }
}
