//! The HSES client against the in-process fake controller (127.0.0.1, ephemeral ports).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::net::UdpSocket;
use std::time::Duration;

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use robot_adapter::hses::codec::{
    self, Reply, Request, RobotStatus, command, isometry_from_units, units_from_isometry,
};
use robot_adapter::hses::{
    ClientConfig, FakeConfig, FakeServer, HsesClient, HsesError, MotionEvidence, MoveOutcome,
    MoveSpeed, ReplyFault, ResetKind, tool_increment_from_isometry,
};

const SETTLE: Duration = Duration::from_secs(3);

fn setup(config: FakeConfig, client: ClientConfig) -> (FakeServer, HsesClient) {
    let fake = FakeServer::spawn_local(config).unwrap();
    let client = HsesClient::connect(fake.local_addr(), client).unwrap();
    (fake, client)
}

fn servo_on() -> FakeConfig {
    FakeConfig {
        servo_on: true,
        ..FakeConfig::default()
    }
}

/// The default client with a reply timeout of `ms`.
fn timeout_ms(ms: u64) -> ClientConfig {
    ClientConfig {
        timeout: Duration::from_millis(ms),
        ..ClientConfig::default()
    }
}

/// The fake answers its next move request `by` late.
fn delay_move_reply(fake: &FakeServer, by: Duration) {
    fake.with_controller(|c| c.inject_reply_fault(command::MOVE_CARTESIAN, ReplyFault::Delay(by)));
}

/// Requests for `command` the fake received.
fn logged(fake: &FakeServer, command: u16) -> usize {
    fake.with_controller(|c| c.log().iter().filter(|r| r.command == command).count())
}

fn speed(mm_s: f64) -> MoveSpeed {
    MoveSpeed::translation_mm_per_s(mm_s).unwrap()
}

/// Per-axis difference in wire units, angles modulo 360°.
fn max_unit_error(a: &[i32; 6], b: &[i32; 6]) -> i64 {
    a.iter()
        .zip(b)
        .enumerate()
        .map(|(i, (x, y))| {
            let d = (i64::from(*x) - i64::from(*y)).abs();
            if i >= 3 { d.min(3_600_000 - d) } else { d }
        })
        .max()
        .unwrap()
}

#[test]
fn reads_status_and_position_and_switches_servo() {
    let (fake, mut client) = setup(FakeConfig::default(), ClientConfig::default());
    let st = client.read_status().unwrap();
    assert!(st.remote && st.play && !st.teach);
    assert!(!st.servo_on && !st.running && !st.alarm);

    let p = client.read_cartesian_position().unwrap();
    assert_eq!(p.data_type, codec::coordinate::BASE);
    let start = units_from_isometry(&FakeConfig::default().start_pose).unwrap();
    assert_eq!(max_unit_error(&p.units, &start), 0);
    assert_eq!(p.units[..3], [500_000, 0, 400_000]);

    client.set_servo(true).unwrap();
    assert!(client.read_status().unwrap().servo_on);
    client.set_hold(true).unwrap();
    assert!(client.read_status().unwrap().hold_command);
    client.set_hold(false).unwrap();
    client.set_servo(false).unwrap();
    assert!(!client.read_status().unwrap().servo_on);

    // Ids increment per new request.
    let ids: Vec<u8> = fake.with_controller(|c| c.log().iter().map(|r| r.request_id).collect());
    assert_eq!(ids, (0..ids.len() as u8).collect::<Vec<_>>());
    assert_eq!(client.stats().retries, 0);
}

#[test]
fn incremental_tool_move_lands_on_start_composed_with_increment() {
    let start = Isometry3::from_parts(
        Translation3::new(0.45, -0.1, 0.35),
        UnitQuaternion::from_euler_angles(3.0, 0.2, -1.0),
    );
    let cfg = FakeConfig {
        start_pose: start,
        ..servo_on()
    };
    let (_fake, mut client) = setup(cfg, ClientConfig::default());
    let before = client.wait_settled(SETTLE).unwrap();

    let inc = Isometry3::from_parts(
        Translation3::new(0.01, -0.005, 0.02),
        UnitQuaternion::from_euler_angles(0.01, -0.02, 0.03),
    );
    let outcome = client
        .move_straight_incremental_tool(&inc, speed(250.0))
        .unwrap();
    assert_eq!(outcome, MoveOutcome::Accepted);
    assert!(client.read_status().unwrap().running, "moves take time");
    let after = client.wait_settled(SETTLE).unwrap();

    // Expected: start ∘ increment (as sent, i.e. quantized), within 1 µm / 0.0001°.
    let sent = isometry_from_units(&tool_increment_from_isometry(&inc).unwrap());
    let expected = units_from_isometry(&(before.to_isometry() * sent)).unwrap();
    assert!(
        max_unit_error(&after.units, &expected) <= 1,
        "{after:?} vs {expected:?}"
    );
    // Also against the unquantized composition: the tool frame, not the base frame, was used.
    let ideal = units_from_isometry(&(start * inc)).unwrap();
    assert!(
        max_unit_error(&after.units, &ideal) <= 2,
        "{:?} vs {ideal:?}",
        after.units
    );
    let base_frame = units_from_isometry(&(inc * start)).unwrap();
    assert!(max_unit_error(&after.units, &base_frame) > 1000);
}

#[test]
fn a_dropped_read_reply_is_retried_with_the_same_request_id() {
    let (fake, mut client) = setup(FakeConfig::default(), timeout_ms(100));
    client.read_status().unwrap();
    fake.with_controller(|c| c.drop_next_reply_to(command::READ_POSITION));
    let p = client.read_cartesian_position().unwrap();
    assert_eq!(p.units[0], 500_000);
    assert_eq!(client.stats().retries, 1);
    assert_eq!(client.stats().timeouts, 1);
    let log = fake.with_controller(|c| c.log().to_vec());
    let pos: Vec<_> = log
        .iter()
        .filter(|r| r.command == command::READ_POSITION)
        .collect();
    assert_eq!(pos.len(), 2);
    assert_eq!(pos[0].request_id, pos[1].request_id, "retry reuses the id");
    assert!(pos[0].dropped && !pos[1].dropped);
    assert_ne!(
        log[0].request_id, pos[0].request_id,
        "a new request takes a new id"
    );
}

#[test]
fn every_reply_dropped_means_a_timeout_after_bounded_attempts() {
    let (fake, mut client) = setup(
        FakeConfig {
            drop_every: 1,
            ..FakeConfig::default()
        },
        ClientConfig {
            timeout: Duration::from_millis(50),
            read_retries: 2,
            ..Default::default()
        },
    );
    let err = client.read_status().unwrap_err();
    assert!(
        matches!(err, HsesError::Timeout { attempts: 3, .. }),
        "{err:?}"
    );
    assert_eq!(fake.with_controller(|c| c.log().len()), 3);
}

#[test]
fn a_dropped_move_reply_is_not_resent_and_the_motion_is_reported() {
    let (fake, mut client) = setup(servo_on(), timeout_ms(100));
    fake.with_controller(|c| c.drop_next_reply_to(command::MOVE_CARTESIAN));
    // 40 mm at 20 mm/s = 2 s: still running when the client reads back after its 100 ms
    // timeout, with close to 2 s to spare for a loaded machine.
    let units = [40_000, 0, 0, 0, 0, 0];
    let outcome = client
        .move_straight_incremental_tool_units(units, speed(20.0))
        .unwrap();
    let MoveOutcome::StartedReplyLost(report) = outcome else {
        panic!("expected StartedReplyLost, got {outcome:?}");
    };
    assert_eq!(report.evidence, MotionEvidence::Running);
    assert_eq!(report.units, units);
    assert!(report.status.unwrap().running);
    assert!(report.position.is_some());
    let moves = logged(&fake, command::MOVE_CARTESIAN);
    assert_eq!(moves, 1, "a move must never be resent");
    // And the robot ends where one (not two) increments take it.
    let end = client.wait_settled(SETTLE).unwrap();
    let expected =
        units_from_isometry(&(FakeConfig::default().start_pose * isometry_from_units(&units)))
            .unwrap();
    assert!(max_unit_error(&end.units, &expected) <= 1);
}

#[test]
fn a_lost_reply_of_a_short_move_is_judged_against_the_settled_reference() {
    let (fake, mut client) = setup(servo_on(), timeout_ms(150));
    let reference = client.wait_settled(SETTLE).unwrap();
    fake.with_controller(|c| c.drop_next_reply_to(command::MOVE_CARTESIAN));
    // 1 mm at 100 mm/s = 10 ms: finished before the client reads back.
    let outcome = client.move_straight_incremental_tool_units([0, 0, 1000, 0, 0, 0], speed(100.0));
    let MoveOutcome::StartedReplyLost(report) = outcome.unwrap() else {
        panic!("expected StartedReplyLost");
    };
    assert_eq!(report.evidence, MotionEvidence::MovedFromReference);
    assert_eq!(report.reference, Some(reference));
    assert!(
        client.settled_reference().is_none(),
        "a move invalidates the reference"
    );
}

#[test]
fn a_lost_reply_with_no_motion_is_an_unknown_outcome() {
    // Servo off: the fake refuses the move, and that refusal is lost.
    let (fake, mut client) = setup(FakeConfig::default(), timeout_ms(100));
    client.wait_settled(SETTLE).unwrap();
    fake.with_controller(|c| c.drop_next_reply_to(command::MOVE_CARTESIAN));
    let err = client.move_straight_incremental_tool_units([1000, 0, 0, 0, 0, 0], speed(50.0));
    let Err(HsesError::MoveOutcomeUnknown(report)) = err else {
        panic!("expected MoveOutcomeUnknown, got {err:?}");
    };
    assert_eq!(report.evidence, MotionEvidence::NoneSeen);
    assert!(report.reference.is_some() && report.position == report.reference);
    assert!(!report.status.unwrap().servo_on);
}

#[test]
fn controller_refusals_are_typed() {
    let (fake, mut client) = setup(FakeConfig::default(), ClientConfig::default());
    let mv = |c: &mut HsesClient| {
        c.move_straight_incremental_tool_units([1000, 0, 0, 0, 0, 0], speed(50.0))
    };
    assert!(matches!(
        mv(&mut client),
        Err(HsesError::ServoOff {
            added_status: 0x2070
        })
    ));
    client.set_servo(true).unwrap();
    client.set_hold(true).unwrap();
    assert!(matches!(
        mv(&mut client),
        Err(HsesError::Hold {
            added_status: 0x2050
        })
    ));
    client.set_hold(false).unwrap();
    assert_eq!(mv(&mut client).unwrap(), MoveOutcome::Accepted);
    // A second move while the first one runs.
    assert!(matches!(mv(&mut client), Err(HsesError::RobotOperating)));
    fake.with_controller(|c| c.set_remote(false));
    assert!(matches!(
        client.set_servo(false),
        Err(HsesError::NotRemote {
            added_status: 0x2100
        })
    ));
}

#[test]
fn an_alarm_after_n_moves_is_a_typed_alarm_error() {
    let (_fake, mut client) = setup(
        FakeConfig {
            alarm_after_moves: Some(1),
            ..servo_on()
        },
        ClientConfig::default(),
    );
    let units = [0, 2000, 0, 0, 0, 0];
    assert_eq!(
        client
            .move_straight_incremental_tool_units(units, speed(200.0))
            .unwrap(),
        MoveOutcome::Accepted
    );
    client.wait_settled(SETTLE).unwrap();
    let err = client
        .move_straight_incremental_tool_units(units, speed(200.0))
        .unwrap_err();
    assert!(matches!(err, HsesError::Alarm), "{err:?}");
    let st = client.read_status().unwrap();
    assert!(st.alarm && !st.servo_on);
    assert!(matches!(client.wait_settled(SETTLE), Err(HsesError::Alarm)));
    assert!(matches!(
        client.set_servo(true),
        Err(HsesError::ServoPowerUnavailable)
    ));
}

#[test]
fn late_replies_with_old_ids_are_discarded_and_counted() {
    let (fake, mut client) = setup(
        FakeConfig {
            reply_delay: Duration::from_millis(400),
            ..FakeConfig::default()
        },
        ClientConfig {
            timeout: Duration::from_millis(100),
            read_retries: 4,
            ..Default::default()
        },
    );
    // The first attempt's reply arrives after the retry went out (400 ms delay, 100 ms
    // timeout: 300 ms to spare for a late client thread): same id, accepted.
    client.read_status().unwrap();
    fake.with_controller(|c| c.set_reply_delay(Duration::ZERO));
    // The reply to the retry arrives during the next request and must be discarded.
    let p = client.read_cartesian_position().unwrap();
    assert_eq!(p.units[0], 500_000);
    assert!(
        client.stats().mismatched_replies >= 1,
        "{:?}",
        client.stats()
    );
}

fn raw_exchange(fake: &FakeServer, datagram: &[u8]) -> Reply {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    sock.send_to(datagram, fake.local_addr()).unwrap();
    raw_recv(&sock)
}

#[test]
fn malformed_packets_get_protocol_error_replies() {
    let fake = FakeServer::spawn_local(FakeConfig::default()).unwrap();
    let good = Request {
        request_id: 0x33,
        ..codec::read_status_request(codec::StatusPart::All)
    }
    .encode()
    .unwrap();

    let mut bad_magic = good.clone();
    bad_magic[..4].copy_from_slice(b"YERK");
    let r = raw_exchange(&fake, &bad_magic);
    assert_eq!(
        (r.request_id, r.status, r.added_status),
        (0x33, 0x1F, 0xE4A6)
    );
    assert_eq!(r.added_status_size, 1);

    let mut bad_size = good.clone();
    bad_size[6] = 4; // claims a 4-byte payload that is not there
    let r = raw_exchange(&fake, &bad_size);
    assert_eq!((r.status, r.added_status), (0x1F, 0xE4A7));

    let mut bad_header = good.clone();
    bad_header[4] = 0x18;
    assert_eq!(raw_exchange(&fake, &bad_header).added_status, 0xE4A5);

    let unknown = Request::robot(0x99, 1, 0, 1, Vec::new()).encode().unwrap();
    let r = raw_exchange(&fake, &unknown);
    assert_eq!((r.status, r.service), (0x08, 0x81));
    assert!(matches!(r.check(), Err(HsesError::UndefinedCommand)));

    let pulse = codec::read_position_request(1).encode().unwrap();
    assert!(matches!(
        raw_exchange(&fake, &pulse).check(),
        Err(HsesError::NoSuchInstance)
    ));

    // A move whose payload is one word short.
    let mut mv = codec::CartesianMove::tool_increment([0; 6], speed(10.0))
        .request(codec::MoveKind::StraightIncremental);
    mv.payload.truncate(100);
    let r = raw_exchange(&fake, &mv.encode().unwrap());
    assert_eq!((r.status, r.added_status), (0x1F, 0xB003));

    // The fake keeps serving normal requests afterwards.
    assert_eq!(raw_exchange(&fake, &good).status, 0);
}

#[test]
fn the_fake_stops_on_request_and_the_client_then_times_out() {
    let (mut fake, mut client) = setup(
        FakeConfig::default(),
        ClientConfig {
            timeout: Duration::from_millis(30),
            read_retries: 1,
            ..Default::default()
        },
    );
    client.read_status().unwrap();
    fake.stop().unwrap();
    let err = client.read_status().unwrap_err();
    // Port closed: either no reply at all or an ICMP "port unreachable".
    assert!(
        matches!(err, HsesError::Timeout { .. } | HsesError::Io(_)),
        "{err:?}"
    );
}

/// Sends `req` with `id` from `sock` to the fake.
fn raw_send(sock: &UdpSocket, fake: &FakeServer, mut req: Request, id: u8) {
    req.request_id = id;
    sock.send_to(&req.encode().unwrap(), fake.local_addr())
        .unwrap();
}

fn raw_recv(sock: &UdpSocket) -> Reply {
    let mut buf = [0u8; 600];
    let n = sock.recv(&mut buf).unwrap();
    Reply::decode(&buf[..n]).unwrap()
}

#[test]
fn the_fakes_wire_faults_do_what_they_say() {
    let fake = FakeServer::spawn_local(FakeConfig::default()).unwrap();
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
    let status = || codec::read_status_request(codec::StatusPart::All);
    let position = || codec::read_position_request(101);

    // A delayed reply does not hold up the next request's.
    fake.with_controller(|c| {
        c.inject_reply_fault(
            command::READ_STATUS,
            ReplyFault::Delay(Duration::from_millis(300)),
        );
    });
    let t0 = std::time::Instant::now();
    raw_send(&sock, &fake, status(), 1);
    raw_send(&sock, &fake, position(), 2);
    assert_eq!(raw_recv(&sock).request_id, 2);
    assert_eq!(raw_recv(&sock).request_id, 1);
    assert!(t0.elapsed() >= Duration::from_millis(300));

    // Duplicated: two copies.
    fake.with_controller(|c| c.inject_reply_fault(command::READ_STATUS, ReplyFault::Duplicate));
    raw_send(&sock, &fake, status(), 3);
    assert_eq!(raw_recv(&sock).request_id, 3);
    assert_eq!(raw_recv(&sock).request_id, 3);

    // Reordered: held back until after the next reply.
    fake.with_controller(|c| c.inject_reply_fault(command::READ_STATUS, ReplyFault::Reorder));
    raw_send(&sock, &fake, status(), 4);
    raw_send(&sock, &fake, position(), 5);
    assert_eq!(raw_recv(&sock).request_id, 5);
    assert_eq!(raw_recv(&sock).request_id, 4);

    // A request processed late: the next one is answered first.
    fake.with_controller(|c| {
        c.delay_next_request(command::READ_STATUS, Duration::from_millis(300));
    });
    raw_send(&sock, &fake, status(), 6);
    raw_send(&sock, &fake, position(), 7);
    assert_eq!(raw_recv(&sock).request_id, 7);
    assert_eq!(raw_recv(&sock).request_id, 6);

    let log = fake.with_controller(|c| c.log().to_vec());
    let faults: Vec<_> = log.iter().filter_map(|r| r.fault).collect();
    assert_eq!(
        faults,
        [
            ReplyFault::Delay(Duration::from_millis(300)),
            ReplyFault::Duplicate,
            ReplyFault::Reorder
        ]
    );
    // The late-processed request is logged when it was processed, after the one behind it.
    let ids: Vec<u8> = log.iter().map(|r| r.request_id).collect();
    assert_eq!(ids, [1, 2, 3, 4, 5, 7, 6]);
}

/// A scripted controller: answers each request it receives with `script(request)` (in order),
/// from its own thread, for as long as the test runs.
fn scripted(
    script: impl Fn(&Request) -> Vec<Reply> + Send + 'static,
) -> (std::net::SocketAddr, std::thread::JoinHandle<()>) {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = sock.local_addr().unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let t = std::thread::spawn(move || {
        let mut buf = [0u8; 600];
        while let Ok((n, from)) = sock.recv_from(&mut buf) {
            let Ok(req) = Request::decode(&buf[..n]) else {
                continue;
            };
            for r in script(&req) {
                sock.send_to(&r.encode().unwrap(), from).unwrap();
            }
        }
    });
    (addr, t)
}

#[test]
fn a_reply_with_the_right_id_that_does_not_answer_the_request_is_discarded() {
    // Before each true reply, the controller sends two impostors with the request's id: a move's
    // reply (service 0x82) and a reply of the other read (the size of the other payload).
    let (addr, _t) = scripted(|req| {
        let st = RobotStatus {
            servo_on: true,
            ..RobotStatus::default()
        };
        let status = st.encode().to_vec();
        let position = codec::CartesianPosition {
            data_type: 16,
            units: [1, 2, 3, 4, 5, 6],
            ..Default::default()
        }
        .encode()
        .to_vec();
        let mut as_move = Reply::ok(req, Vec::new());
        as_move.service = 0x82;
        let (wrong, right) = if req.command == command::READ_STATUS {
            (position, status)
        } else {
            (status, position)
        };
        vec![as_move, Reply::ok(req, wrong), Reply::ok(req, right)]
    });
    let mut client = HsesClient::connect(
        addr,
        ClientConfig {
            read_retries: 0,
            ..timeout_ms(1000)
        },
    )
    .unwrap();
    assert!(client.read_status().unwrap().servo_on);
    assert_eq!(
        client.read_cartesian_position().unwrap().units,
        [1, 2, 3, 4, 5, 6]
    );
    assert_eq!(client.stats().mismatched_replies, 4, "{:?}", client.stats());
    assert_eq!(client.stats().malformed_replies, 0);
}

#[test]
fn the_id_of_a_move_whose_reply_is_still_out_is_not_reused_and_its_late_reply_is_recognised() {
    let (fake, mut client) = setup(servo_on(), timeout_ms(100));
    // The move's reply comes 3 s late (2.9 s after the client's timeout); the move takes 2 s,
    // so the read-back right after the timeout sees it running.
    delay_move_reply(&fake, Duration::from_secs(3));
    let t_move = std::time::Instant::now();
    let outcome = client
        .move_straight_incremental_tool_units([40_000, 0, 0, 0, 0, 0], speed(20.0))
        .unwrap();
    let MoveOutcome::StartedReplyLost(report) = outcome else {
        panic!("{outcome:?}");
    };
    let move_id = report.request_id;
    // More than a full turn of the 8-bit id before the late reply arrives.
    for _ in 0..260 {
        client.read_status().unwrap();
    }
    assert!(
        t_move.elapsed() < Duration::from_millis(2900),
        "the reads took {:?}: the test needs them done before the late reply",
        t_move.elapsed()
    );
    assert_eq!(client.stats().late_move_replies, 0);
    let log = fake.with_controller(|c| c.log().to_vec());
    let at = log
        .iter()
        .position(|r| r.command == command::MOVE_CARTESIAN)
        .unwrap();
    let reused: Vec<_> = log[at + 1..]
        .iter()
        .filter(|r| r.request_id == move_id)
        .collect();
    assert!(reused.is_empty(), "id {move_id} reused: {reused:?}");
    // The late reply, read during a later exchange, is recognised as the move's, not taken for
    // that exchange's reply.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while client.stats().late_move_replies == 0 {
        assert!(std::time::Instant::now() < deadline, "{:?}", client.stats());
        client.read_status().unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    let late = client.take_late_move_reply().expect("late move reply kept");
    assert_eq!(
        (late.request_id, late.command, late.status),
        (move_id, 0x8A, 0)
    );
    assert!(late.after_giving_up >= Duration::from_secs(2), "{late:?}");
    assert_eq!(client.take_late_move_reply(), None, "taken once");
    assert_eq!(client.stats().late_replies, 1);
}

#[test]
fn a_late_move_reply_waiting_in_the_socket_is_found_by_drain() {
    let (fake, mut client) = setup(servo_on(), timeout_ms(100));
    // Refused (not remote) and its reply 1 s late: nothing moves, the read-back sees nothing.
    delay_move_reply(&fake, Duration::from_secs(1));
    client.wait_settled(SETTLE).unwrap();
    fake.with_controller(|c| c.set_remote(false));
    let err = client.move_straight_incremental_tool_units([1000, 0, 0, 0, 0, 0], speed(50.0));
    assert!(
        matches!(err, Err(HsesError::MoveOutcomeUnknown(_))),
        "{err:?}"
    );
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        client.drain().unwrap();
        if let Some(late) = client.take_late_move_reply() {
            // The late reply says what became of it: refused, command remote not set.
            assert_eq!((late.status, late.added_status), (0x1F, 0x2100));
            break;
        }
        assert!(std::time::Instant::now() < deadline);
        std::thread::sleep(Duration::from_millis(20));
    }
    // Nothing else was sent to find it.
    let sent = client.stats().sent;
    client.drain().unwrap();
    assert_eq!(client.stats().sent, sent);
}

#[test]
fn alarms_are_read_and_reset() {
    let (fake, mut client) = setup(servo_on(), ClientConfig::default());
    assert_eq!(client.read_alarm(1).unwrap().code, 0, "no alarm");
    fake.with_controller(|c| c.raise_alarm_with(std::time::Instant::now(), 4107, "OUT OF RANGE"));
    let a = client.read_alarm(1).unwrap();
    assert_eq!((a.code, a.name.as_str()), (4107, "OUT OF RANGE"));
    assert_eq!(client.read_alarm(2).unwrap().code, 0, "one alarm only");
    assert!(matches!(
        client.read_alarm(5),
        Err(HsesError::NoSuchInstance)
    ));
    // A persistent cause: the reset is answered, the alarm stays.
    fake.with_controller(|c| c.set_alarm_persistent(true));
    client.reset_alarm(ResetKind::AlarmReset).unwrap();
    assert!(client.read_status().unwrap().alarm);
    fake.with_controller(|c| c.set_alarm_persistent(false));
    client.reset_alarm(ResetKind::AlarmReset).unwrap();
    let st = client.read_status().unwrap();
    assert!(!st.alarm && !st.servo_on, "reset, servo still off: {st:?}");
    // An error is cancelled by 0x82 instance 2, not by an alarm reset.
    fake.with_controller(|c| c.raise_error(std::time::Instant::now()));
    client.reset_alarm(ResetKind::AlarmReset).unwrap();
    assert!(client.read_status().unwrap().error);
    client.reset_alarm(ResetKind::ErrorCancel).unwrap();
    assert!(!client.read_status().unwrap().error);
    let resets: Vec<_> = fake.with_controller(|c| {
        c.log()
            .iter()
            .filter(|r| r.command == 0x82)
            .map(|r| (r.instance, r.reply_status))
            .collect()
    });
    assert_eq!(
        resets,
        [(1, Some(0)), (1, Some(0)), (1, Some(0)), (2, Some(0))]
    );
}

#[test]
fn the_fake_keeps_its_pose_exact_over_many_moves() {
    // Rounding in the quaternions must not accumulate: 300 moves there and back end where they
    // started (the drift used to triple with every move and show after a few dozen).
    let start = Isometry3::from_parts(
        Translation3::new(0.45, -0.1, 0.35),
        UnitQuaternion::from_euler_angles(3.0, 0.2, -1.0),
    );
    let mut fake = codec_fake(start);
    let mut now = std::time::Instant::now();
    for k in 0..300u32 {
        let sign = if k.is_multiple_of(2) { 1 } else { -1 };
        let mut req = codec::CartesianMove::tool_increment(
            [sign * 1000, sign * -700, sign * 300, 0, 0, 0],
            speed(500.0),
        )
        .request(codec::MoveKind::StraightIncremental);
        req.request_id = k as u8;
        let reply = fake.handle(&req.encode().unwrap(), now).unwrap();
        assert_eq!(Reply::decode(&reply).unwrap().status, 0, "move {k}");
        now += Duration::from_secs(1);
    }
    let end = fake.pose(now);
    assert!((end.translation.vector - start.translation.vector).norm() < 1e-9);
    assert!(end.rotation.angle_to(&start.rotation) < 1e-12);
    assert!((end.rotation.norm() - 1.0).abs() < 1e-12);
}

fn codec_fake(start_pose: Isometry3<f64>) -> robot_adapter::hses::FakeController {
    robot_adapter::hses::FakeController::new(FakeConfig {
        start_pose,
        ..servo_on()
    })
}
