//! Byte-exact codec tests for the HSES datagrams vservo uses.
//!
//! Where the vectors come from:
//! - Header / request sub-header layout and constants ("YERC", 0x0020, reserved 3, division 1,
//!   ACK 0, block 0, "99999999", command/instance/attribute/service/padding): Yaskawa
//!   "FS100 Options Instructions for High-Speed Ethernet Server Function" (160766-1CD), as
//!   implemented byte by byte in hsinkoyu/fs100 `fs100.py` (`FS100PacketHeader.to_bytes`,
//!   `FS100ReqPacket.to_bytes`) and masayuki-kono/moto-hses `moto-hses-proto/src/message.rs`.
//! - 0x72 read status: `fs100.py` `get_status()` sends (0x72, instance 1, attribute 0,
//!   service 0x01, no data); Data 1 / Data 2 bit meanings from `get_status()` and moto-hses
//!   `payload/status.rs`; the reply payload `01 00 00 00 40 00 00 00` (step + servo on) is the
//!   vector of moto-hses `test_status_from_bytes`.
//! - 0x75 read position: `fs100.py` `read_position(robot_no=101)` sends (0x75, 101, 0, 0x01);
//!   the 13-word reply layout is `read_position()`'s unpacking.
//! - 0x83 hold/servo: `fs100.py` `switch_power()` sends (0x83, type, 0x01, 0x10, <u32 switch>),
//!   type 1 = HOLD, 2 = SERVO, switch 1 = ON, 2 = OFF; moto-hses `commands/servo.rs` test gives
//!   the payloads `[1,0,0,0]` / `[2,0,0,0]`.
//! - 0x8A move: `fs100.py` `mov()` packs robot no., station no., speed class, speed,
//!   coordinate, 7 position words, reserved, form, extended form, tool no., user coord. no.,
//!   then 36 zero bytes (26 words, 104 bytes), sent as (0x8A, move_type, 0x01, 0x02) with
//!   MOVE_TYPE_LINEAR_INCREMENTAL_POS = 3 and MOVE_COORDINATE_SYSTEM_TOOL = 19. A public C#
//!   DX200 client (`HighSpeedDX200.RequestPackageHandler.CreateMoveDistancePackage`) uses the
//!   same 26-word layout with instance 3.
//! - Reply sub-header (service + 0x80, status, added status size, padding, added status u16,
//!   padding) and block number 0x8000_0000: `fs100.py` `FS100AnsPacket`, moto-hses
//!   `HsesResponseSubHeader` / `HsesCommonHeader::new`.
//! - Status 0x08 / 0x09 / 0x1F / 0x28 and added status 0x2060, 0x2070, 0x2100, ...: manual,
//!   transcribed in moto-hses `docs/specs/hses-protocol.md`.
//! - 0x70 alarm data read: `fs100.py` `get_last_alarm()` sends (0x70, instance 1, attribute 0,
//!   service 0x01, no data) and unpacks code, data, type (u32 each), time (bytes 12..28) and
//!   name (bytes 28..60) of the 60-byte reply; moto-hses `commands/alarm.rs` agrees.
//! - 0x82 alarm reset / error cancel: `fs100.py` `reset_alarm(alarm_type)` sends (0x82, type,
//!   0x01, 0x10, struct.pack('<I', 1)), type 1 = RESET (alarm), 2 = CANCEL (error); moto-hses
//!   `AlarmReset::serialize` gives the payload `[1, 0, 0, 0]`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use proptest::prelude::*;
use robot_adapter::hses::codec::{
    self, AlarmData, CartesianMove, CartesianPosition, MoveKind, MoveSpeed, PowerSwitch, Reply,
    Request, ResetKind, RobotStatus, StatusPart, alarm_reset_request, hold_servo_request,
    isometry_from_units, read_alarm_request, read_position_request, read_status_request,
    tool_increment_from_isometry,
};
use robot_adapter::hses::{CodecError, FakeConfig, FakeController, HsesError};

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).unwrap())
        .collect()
}

/// "YERC", header size 0x20, <payload size>, 3, division 1, ACK 0, <id>, block 0, "99999999".
fn request_header(payload_len: u16, id: u8) -> Vec<u8> {
    let mut v = hex("59 45 52 43 20 00");
    v.extend_from_slice(&payload_len.to_le_bytes());
    v.extend_from_slice(&[0x03, 0x01, 0x00, id, 0x00, 0x00, 0x00, 0x00]);
    v.extend_from_slice(b"99999999");
    v
}

fn encode_with_id(mut r: Request, id: u8) -> Vec<u8> {
    r.request_id = id;
    r.encode().unwrap()
}

#[test]
fn read_status_request_is_byte_exact() {
    // fs100.py get_status(): FS100ReqPacket(1, 0, 0x72, 1, 0, 0x01, b'', 0)
    let expected = hex("59 45 52 43 20 00 00 00 03 01 00 00 00 00 00 00 \
         39 39 39 39 39 39 39 39 72 00 01 00 00 01 00 00");
    assert_eq!(
        encode_with_id(read_status_request(StatusPart::All), 0),
        expected
    );
    // Request id lands in byte 11.
    let with_id = encode_with_id(read_status_request(StatusPart::All), 0x2A);
    assert_eq!(with_id[11], 0x2A);
    assert_eq!(with_id.len(), 32);
    // Single-attribute reads: attribute 1/2, service 0x0E.
    assert_eq!(
        &encode_with_id(read_status_request(StatusPart::Data1), 0)[24..],
        hex("72 00 01 00 01 0e 00 00")
    );
    assert_eq!(
        &encode_with_id(read_status_request(StatusPart::Data2), 0)[24..],
        hex("72 00 01 00 02 0e 00 00")
    );
}

#[test]
fn read_position_request_is_byte_exact() {
    // fs100.py read_position(robot_no=101): FS100ReqPacket(1, 0, 0x75, 101, 0, 0x01, b'', 0)
    let mut expected = request_header(0, 7);
    expected.extend(hex("75 00 65 00 00 01 00 00"));
    assert_eq!(encode_with_id(read_position_request(101), 7), expected);
}

#[test]
fn hold_and_servo_requests_are_byte_exact() {
    // fs100.py switch_power(type, switch): (0x83, type, 0x01, 0x10, struct.pack('<I', switch))
    let cases = [
        (
            PowerSwitch::Servo,
            true,
            "83 00 02 00 01 10 00 00 01 00 00 00",
        ),
        (
            PowerSwitch::Servo,
            false,
            "83 00 02 00 01 10 00 00 02 00 00 00",
        ),
        (
            PowerSwitch::Hold,
            true,
            "83 00 01 00 01 10 00 00 01 00 00 00",
        ),
        (
            PowerSwitch::Hold,
            false,
            "83 00 01 00 01 10 00 00 02 00 00 00",
        ),
        (
            PowerSwitch::HLock,
            true,
            "83 00 03 00 01 10 00 00 01 00 00 00",
        ),
    ];
    for (which, on, tail) in cases {
        let mut expected = request_header(4, 3);
        expected.extend(hex(tail));
        assert_eq!(
            encode_with_id(hold_servo_request(which, on), 3),
            expected,
            "{which:?} {on}"
        );
    }
}

#[test]
fn straight_incremental_tool_move_is_byte_exact() {
    // fs100.py mov(MOVE_TYPE_LINEAR_INCREMENTAL_POS=3, MOVE_COORDINATE_SYSTEM_TOOL=19,
    // MOVE_SPEED_CLASS_MILLIMETER=1, speed=100 (10.0 mm/s), pos=(1000, -2000, 500, 100, 0, -50, 0))
    let units = [1000, -2000, 500, 100, 0, -50];
    let speed = MoveSpeed::translation_mm_per_s(10.0).unwrap();
    let req = CartesianMove::tool_increment(units, speed).request(MoveKind::StraightIncremental);
    let mut expected = request_header(104, 5);
    expected.extend(hex("8a 00 03 00 01 02 00 00"));
    expected.extend(hex(
        "01 00 00 00  00 00 00 00  01 00 00 00  64 00 00 00  13 00 00 00 \
         e8 03 00 00  30 f8 ff ff  f4 01 00 00  64 00 00 00  00 00 00 00  ce ff ff ff \
         00 00 00 00  00 00 00 00 \
         00 00 00 00  00 00 00 00  00 00 00 00  00 00 00 00",
    ));
    expected.extend([0u8; 36]); // base axes 1..3, station axes 1..6
    let bytes = encode_with_id(req, 5);
    assert_eq!(bytes.len(), 32 + 104);
    assert_eq!(bytes, expected);

    // The fake decodes what the client encodes.
    let back = Request::decode(&bytes).unwrap();
    let mv = CartesianMove::decode(&back.payload).unwrap();
    assert_eq!(mv, CartesianMove::tool_increment(units, speed));
    assert_eq!(back.instance, 3);
}

#[test]
fn requests_round_trip_through_the_strict_decoder() {
    for r in [
        read_status_request(StatusPart::All),
        read_position_request(101),
        hold_servo_request(PowerSwitch::Servo, true),
    ] {
        let bytes = encode_with_id(r.clone(), 9);
        let back = Request::decode(&bytes).unwrap();
        assert_eq!(back, Request { request_id: 9, ..r });
    }
}

fn reply_bytes(id: u8, sub: &str, payload: &[u8]) -> Vec<u8> {
    // Reply header: ACK 1, block number 0x8000_0000 (moto-hses HsesCommonHeader::new).
    let mut v = hex("59 45 52 43 20 00");
    v.extend_from_slice(&(payload.len() as u16).to_le_bytes());
    v.extend_from_slice(&[0x03, 0x01, 0x01, id, 0x00, 0x00, 0x00, 0x80]);
    v.extend_from_slice(b"99999999");
    v.extend(hex(sub));
    v.extend_from_slice(payload);
    v
}

#[test]
fn status_reply_decodes() {
    // moto-hses test_status_from_bytes payload: step (Data 1 bit 0), servo on (Data 2 bit 6).
    let payload = hex("01 00 00 00 40 00 00 00");
    let bytes = reply_bytes(4, "81 00 00 00 00 00 00 00", &payload);
    let reply = Reply::decode(&bytes).unwrap();
    assert_eq!(reply.request_id, 4);
    assert_eq!(reply.service, 0x81);
    assert_eq!(reply.block_number, 0x8000_0000);
    reply.check().unwrap();
    let st = RobotStatus::decode(&reply.payload).unwrap();
    assert!(st.step && st.servo_on);
    assert!(!st.running && !st.alarm && !st.remote);
    // Our own encoding of a reply matches the hand-built bytes.
    let req = Request {
        request_id: 4,
        ..read_status_request(StatusPart::All)
    };
    assert_eq!(Reply::ok(&req, payload).encode().unwrap(), bytes);
}

#[test]
fn every_status_bit_maps_to_its_field() {
    // Bit positions from fs100.py get_status() / moto-hses payload/status.rs.
    let d1 = |bit: u32| RobotStatus::from_words(1 << bit, 0);
    let d2 = |bit: u32| RobotStatus::from_words(0, 1 << bit);
    assert!(d1(0).step);
    assert!(d1(1).one_cycle);
    assert!(d1(2).continuous);
    assert!(d1(3).running);
    assert!(d1(4).speed_limited);
    assert!(d1(5).teach);
    assert!(d1(6).play);
    assert!(d1(7).remote);
    assert!(d2(1).hold_pendant);
    assert!(d2(2).hold_external);
    assert!(d2(3).hold_command);
    assert!(d2(4).alarm);
    assert!(d2(5).error);
    assert!(d2(6).servo_on);
    assert_eq!(d2(0), RobotStatus::default(), "Data 2 bit 0 is unused");
    assert_eq!(RobotStatus::from_words(0xFF, 0x7E).to_words(), (0xFF, 0x7E));
}

#[test]
fn position_reply_decodes() {
    // 13 words as unpacked by fs100.py read_position(): type 16 (base), form 0b101, tool 2,
    // user 0, ext form 0, X 500 mm, Y -12.345 mm, Z 400 mm, Rx 180°, Ry -0.5°, Rz 90°, 0, 0.
    let words: [i32; 13] = [
        16, 5, 2, 0, 0, 500_000, -12_345, 400_000, 1_800_000, -5_000, 900_000, 0, 0,
    ];
    let payload: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
    let bytes = reply_bytes(0, "81 00 00 00 00 00 00 00", &payload);
    let p = CartesianPosition::decode(&Reply::decode(&bytes).unwrap().payload).unwrap();
    assert_eq!(p.data_type, codec::coordinate::BASE);
    assert_eq!((p.form, p.tool_number), (5, 2));
    assert_eq!(
        p.units,
        [500_000, -12_345, 400_000, 1_800_000, -5_000, 900_000]
    );
    assert_eq!(p.encode().to_vec(), payload);
    let iso = p.to_isometry();
    assert!((iso.translation.vector.x - 0.5).abs() < 1e-12);
    let (rx, ry, rz) = iso.rotation.euler_angles();
    assert!((rx.abs() - std::f64::consts::PI).abs() < 1e-9);
    assert!((ry + 0.5f64.to_radians()).abs() < 1e-9);
    assert!((rz - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
}

#[test]
fn error_replies_map_to_typed_errors() {
    // Reply sub-header: service, status, added size, pad, added status LE, pad.
    type Check = fn(&HsesError) -> bool;
    let cases: [(&str, Check); 9] = [
        ("82 1f 01 00 60 20 00 00", |e| matches!(e, HsesError::Alarm)),
        ("82 1f 01 00 70 20 00 00", |e| {
            matches!(
                e,
                HsesError::ServoOff {
                    added_status: 0x2070
                }
            )
        }),
        ("90 1f 01 00 10 30 00 00", |e| {
            matches!(
                e,
                HsesError::ServoOff {
                    added_status: 0x3010
                }
            )
        }),
        ("82 1f 01 00 00 21 00 00", |e| {
            matches!(
                e,
                HsesError::NotRemote {
                    added_status: 0x2100
                }
            )
        }),
        ("82 1f 01 00 50 20 00 00", |e| {
            matches!(
                e,
                HsesError::Hold {
                    added_status: 0x2050
                }
            )
        }),
        ("82 1f 01 00 10 20 00 00", |e| {
            matches!(e, HsesError::RobotOperating)
        }),
        ("81 08 00 00 00 00 00 00", |e| {
            matches!(e, HsesError::UndefinedCommand)
        }),
        ("81 28 00 00 00 00 00 00", |e| {
            matches!(e, HsesError::NoSuchInstance)
        }),
        ("82 1f 01 00 09 b0 00 00", |e| {
            matches!(
                e,
                HsesError::Controller {
                    status: 0x1F,
                    added_status: 0xB009
                }
            )
        }),
    ];
    for (sub, is_expected) in cases {
        let reply = Reply::decode(&reply_bytes(1, sub, &[])).unwrap();
        let err = reply.check().unwrap_err();
        assert!(is_expected(&err), "{sub}: got {err:?}");
        assert!(!err.to_string().is_empty());
    }
    let e = HsesError::from_status(0x1F, 0xB009);
    assert!(e.to_string().contains("speed setting error"), "{e}");
}

#[test]
fn malformed_replies_are_refused_not_panicked_on() {
    let good = reply_bytes(1, "81 00 00 00 00 00 00 00", &[0; 8]);
    assert!(Reply::decode(&good).is_ok());
    assert_eq!(
        Reply::decode(&good[..31]),
        Err(CodecError::TooShort { len: 31 })
    );
    let mut bad = good.clone();
    bad[0] = b'X';
    assert!(matches!(
        Reply::decode(&bad),
        Err(CodecError::BadIdentifier { .. })
    ));
    let mut bad = good.clone();
    bad[4] = 0x10;
    assert_eq!(Reply::decode(&bad), Err(CodecError::BadHeaderSize(0x10)));
    let mut bad = good.clone();
    bad[6] = 9;
    assert_eq!(
        Reply::decode(&bad),
        Err(CodecError::PayloadSizeMismatch {
            declared: 9,
            actual: 8
        })
    );
    let mut bad = good.clone();
    bad[10] = 0; // a request, not a reply
    assert_eq!(
        Reply::decode(&bad),
        Err(CodecError::BadAck {
            found: 0,
            expected: 1
        })
    );
    assert!(RobotStatus::decode(&[0; 7]).is_err());
    assert!(CartesianPosition::decode(&[0; 51]).is_err());
    assert!(CartesianMove::decode(&[0; 103]).is_err());
    // The strict request decoder also checks the reserved fields.
    let mut req = encode_with_id(read_status_request(StatusPart::All), 0);
    req[20] = b'8';
    assert_eq!(Request::decode(&req), Err(CodecError::BadReserved));
    // Oversize payloads are refused on encode.
    let big = Request::robot(0x72, 1, 0, 1, vec![0; 480]);
    assert_eq!(big.encode(), Err(CodecError::PayloadTooLarge(480)));
}

#[test]
fn increment_conversion_units_and_convention() {
    // 1 mm along X, 90° about Z: X = 1000 µm, Rz = 900000 (0.0001°).
    let m = Isometry3::from_parts(
        Translation3::new(0.001, 0.0, 0.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
    );
    assert_eq!(
        tool_increment_from_isometry(&m).unwrap(),
        [1000, 0, 0, 0, 0, 900_000]
    );
    // R = Rz·Ry·Rx: the three angles come back separately.
    let (rx, ry, rz) = (0.1f64, -0.2f64, 0.3f64);
    let m = Isometry3::from_parts(
        Translation3::new(-0.0123456, 0.0000004, 0.0000006),
        UnitQuaternion::from_euler_angles(rx, ry, rz),
    );
    let u = tool_increment_from_isometry(&m).unwrap();
    assert_eq!(u[..3], [-12346, 0, 1]); // rounded to the nearest µm
    let deg = |r: f64| (r.to_degrees() * 1e4).round() as i32;
    assert_eq!(u[3..], [deg(rx), deg(ry), deg(rz)]);
    let explicit = UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), rz)
        * UnitQuaternion::from_axis_angle(&nalgebra::Vector3::y_axis(), ry)
        * UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), rx);
    assert!(isometry_from_units(&u).rotation.angle_to(&explicit) < 1e-6);
}

#[test]
fn increment_conversion_refuses_bad_values() {
    let nan = Isometry3::translation(f64::NAN, 0.0, 0.0);
    assert!(matches!(
        tool_increment_from_isometry(&nan),
        Err(HsesError::NonFinite { .. })
    ));
    let inf = Isometry3::translation(0.0, f64::INFINITY, 0.0);
    assert!(matches!(
        tool_increment_from_isometry(&inf),
        Err(HsesError::NonFinite { .. })
    ));
    let far = Isometry3::translation(0.0, 0.0, 3000.0); // 3e9 µm > i32::MAX
    assert!(matches!(
        tool_increment_from_isometry(&far),
        Err(HsesError::OutOfRange { .. })
    ));
    assert!(MoveSpeed::translation_mm_per_s(0.0).is_err());
    assert!(MoveSpeed::translation_mm_per_s(f64::NAN).is_err());
    assert!(MoveSpeed::rotation_deg_per_s(-1.0).is_err());
    assert_eq!(MoveSpeed::rotation_deg_per_s(12.34).unwrap().value, 123);
}

#[test]
fn alarm_read_and_reset_requests_are_byte_exact() {
    // fs100.py get_last_alarm(): FS100ReqPacket(1, 0, 0x70, 1, 0, 0x01, bytearray(0), 0)
    let mut expected = request_header(0, 9);
    expected.extend(hex("70 00 01 00 00 01 00 00"));
    assert_eq!(encode_with_id(read_alarm_request(1), 9), expected);
    // fs100.py reset_alarm(t): FS100ReqPacket(1, 0, 0x82, t, 1, 0x10, struct.pack('<I', 1), 4)
    for (kind, sub) in [
        (ResetKind::AlarmReset, "82 00 01 00 01 10 00 00 01 00 00 00"),
        (
            ResetKind::ErrorCancel,
            "82 00 02 00 01 10 00 00 01 00 00 00",
        ),
    ] {
        let mut expected = request_header(4, 3);
        expected.extend(hex(sub));
        assert_eq!(
            encode_with_id(alarm_reset_request(kind), 3),
            expected,
            "{kind:?}"
        );
    }
}

#[test]
fn alarm_data_decodes_the_60_byte_reply() {
    // fs100.py get_last_alarm(): code = data[0:4], data = [4:8], type = [8:12],
    // time = [12:28] (ASCII), name = [28:60], NUL-padded.
    let mut payload = Vec::new();
    payload.extend_from_slice(&4107u32.to_le_bytes());
    payload.extend_from_slice(&3u32.to_le_bytes());
    payload.extend_from_slice(&1u32.to_le_bytes());
    let mut time = b"2024/05/06 07:08".to_vec();
    time.resize(16, 0);
    payload.extend_from_slice(&time);
    let mut name = b"OUT OF RANGE (ABSO DATA)".to_vec();
    name.resize(32, 0);
    payload.extend_from_slice(&name);
    let a = AlarmData::decode(&payload).unwrap();
    assert_eq!(
        a,
        AlarmData {
            code: 4107,
            data: 3,
            kind: 1,
            time: "2024/05/06 07:08".into(),
            name: "OUT OF RANGE (ABSO DATA)".into(),
        }
    );
    assert_eq!(a.encode().to_vec(), payload);
    assert_eq!(
        a.to_string(),
        "alarm 4107 (data 3, type 1) \"OUT OF RANGE (ABSO DATA)\" at 2024/05/06 07:08"
    );
    assert!(matches!(
        AlarmData::decode(&payload[..59]),
        Err(CodecError::PayloadLength { expected: 60, .. })
    ));
    // Not UTF-8 (a Shift-JIS name): decoded lossily, never an error.
    let mut sjis = payload.clone();
    sjis[28] = 0x82;
    sjis[29] = 0xa0;
    assert!(AlarmData::decode(&sjis).unwrap().name.contains('\u{fffd}'));
}

#[test]
fn a_reply_answers_only_the_request_whose_id_division_service_and_size_it_carries() {
    let with_id = |mut r: Request, id: u8| {
        r.request_id = id;
        r
    };
    let status = with_id(read_status_request(StatusPart::All), 5);
    let position = with_id(read_position_request(101), 5);
    let hold = with_id(hold_servo_request(PowerSwitch::Hold, true), 5);
    let mv = with_id(
        CartesianMove::tool_increment(
            [1, 0, 0, 0, 0, 0],
            MoveSpeed::translation_mm_per_s(10.0).unwrap(),
        )
        .request(MoveKind::StraightIncremental),
        5,
    );
    let status_ok = Reply::ok(&status, RobotStatus::default().encode().to_vec());
    let position_ok = Reply::ok(&position, CartesianPosition::default().encode().to_vec());
    let move_ok = Reply::ok(&mv, Vec::new());
    assert!(status_ok.answers(&status));
    assert!(position_ok.answers(&position));
    assert!(move_ok.answers(&mv));
    // Same id, same service 0x81, but the size of the other read's data.
    assert!(!status_ok.answers(&position));
    assert!(!position_ok.answers(&status));
    // Same id, another service: a move's reply (0x82) is never a read's (0x81) or a hold's (0x90).
    assert!(!move_ok.answers(&status) && !move_ok.answers(&hold));
    assert!(!Reply::ok(&hold, Vec::new()).answers(&mv));
    // Another id.
    assert!(!status_ok.answers(&with_id(read_status_request(StatusPart::All), 6)));
    // An error reply has no payload: id, division and service decide.
    let refused = Reply::error(1, 5, mv.service, 0x1F, 0x2010);
    assert!(refused.answers(&mv) && !refused.answers(&status));
    let refused_read = Reply::error(1, 5, status.service, 0x28, 0);
    assert!(refused_read.answers(&status) && refused_read.answers(&position));
    // Another division.
    let mut file = status_ok.clone();
    file.division = codec::DIVISION_FILE;
    assert!(!file.answers(&status));
}

proptest! {
    #[test]
    fn random_bytes_never_panic_the_decoders(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        let _ = Reply::decode(&bytes);
        let _ = Request::decode(&bytes);
        let _ = RobotStatus::decode(&bytes);
        let _ = CartesianPosition::decode(&bytes);
        let _ = CartesianMove::decode(&bytes);
        let _ = AlarmData::decode(&bytes);
        let mut fake = FakeController::new(FakeConfig::default());
        let _ = fake.handle(&bytes, std::time::Instant::now());
    }

    #[test]
    fn valid_headers_with_garbage_payloads_never_panic(
        id in any::<u8>(),
        sub in proptest::array::uniform8(any::<u8>()),
        payload in proptest::collection::vec(any::<u8>(), 0..200),
        cmd in prop_oneof![
            Just(0x70u16), Just(0x72), Just(0x75), Just(0x82), Just(0x83), Just(0x8A), any::<u16>()
        ],
        instance in prop_oneof![Just(1u16), Just(2), Just(3), Just(101), any::<u16>()],
    ) {
        let mut reply = reply_bytes(id, "00 00 00 00 00 00 00 00", &payload);
        reply[24..32].copy_from_slice(&sub);
        if let Ok(r) = Reply::decode(&reply) {
            prop_assert_eq!(r.payload.len(), payload.len());
            let _ = r.check();
            let _ = RobotStatus::decode(&r.payload);
            let _ = CartesianPosition::decode(&r.payload);
        }
        // Same garbage as a request to the fake: always answered, with the same id.
        let mut req = request_header(payload.len() as u16, id);
        req.extend_from_slice(&cmd.to_le_bytes());
        req.extend_from_slice(&instance.to_le_bytes());
        req.extend_from_slice(&sub[4..8]);
        req.extend_from_slice(&payload);
        let mut fake = FakeController::new(FakeConfig { servo_on: true, ..FakeConfig::default() });
        let answer = fake.handle(&req, std::time::Instant::now());
        let answer = Reply::decode(&answer.unwrap()).unwrap();
        prop_assert_eq!(answer.request_id, id);
    }

    #[test]
    fn status_words_round_trip(d1 in 0u32..256, d2 in (0u32..64).prop_map(|v| v << 1)) {
        let st = RobotStatus::from_words(d1, d2);
        prop_assert_eq!(st.to_words(), (d1, d2));
        prop_assert_eq!(RobotStatus::decode(&st.encode()).unwrap(), st);
    }

    #[test]
    fn increment_units_round_trip(
        t in proptest::array::uniform3(-2_000_000i32..2_000_000),
        rx in -1_799_999i32..1_800_000,
        ry in -899_999i32..900_000,
        rz in -1_799_999i32..1_800_000,
    ) {
        // Away from the pitch = ±90° singularity the angles are unique.
        prop_assume!(ry.abs() < 890_000);
        let u = [t[0], t[1], t[2], rx, ry, rz];
        let back = tool_increment_from_isometry(&isometry_from_units(&u)).unwrap();
        for (a, b) in u.iter().zip(back.iter()) {
            prop_assert!((a - b).abs() <= 1, "{:?} vs {:?}", u, back);
        }
    }
}
