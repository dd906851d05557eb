//! Pure encode/decode of HSES datagrams and the payloads vservo uses. No I/O.
//!
//! Layout sources (byte offsets, field order, codes):
//! - Yaskawa "FS100 Options Instructions for High-Speed Ethernet Server Function" (160766-1CD);
//!   the same protocol is documented for DX200 and YRC1000.
//! - hsinkoyu/fs100 `fs100.py` (MIT; header/sub-header packing, 0x72/0x75/0x83/0x8A payloads).
//! - masayuki-kono/moto-hses `docs/specs/hses-protocol.md` and `moto-hses-proto` (Rust).
//! - HighSpeedDX200 `RequestPackageHandler.cs` (C#; 0x8A instance 2/3 payload of 26 words).
//! - 0x70 alarm data read and 0x82 alarm reset / error cancel: `fs100.py` `get_last_alarm()`
//!   (0x70, instance 1, attribute 0, service 0x01; 60-byte reply: code, data, type, 16-byte time,
//!   32-byte name) and `reset_alarm()` (0x82, instance 1 reset / 2 cancel, attribute 1, service
//!   0x10, u32 1); moto-hses `commands/alarm.rs` (the same fields).
//!
//! All multi-byte fields are little-endian. A datagram is a 32-byte header followed by at most
//! 479 payload bytes:
//!
//! ```text
//!  0..4   "YERC"              4..6  header size 0x0020     6..8  payload size
//!  8      reserved, always 3  9     division (1 robot, 2 file)
//! 10      ACK (0 request, 1 reply)                        11    request id
//! 12..16  block number (0 in requests, 0x8000_0000 in a single/last reply)
//! 16..24  reserved "99999999"
//! 24..32  request:  command u16, instance u16, attribute u8, service u8, padding u16
//!         reply:    service u8 (request service + 0x80), status u8, added status size u8,
//!                   padding u8, added status u16, padding u16
//! ```
//!
//! A reply does not repeat the request's command, instance or attribute: what ties it to its
//! request is the request id, the division and the service (+ 0x80), and, for a normal reply
//! to a read, the payload size that command returns. [`Reply::answers`] checks all of these.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::error::{CodecError, HsesError};

pub const IDENTIFIER: [u8; 4] = *b"YERC";
pub const HEADER_SIZE: u16 = 0x20;
pub const HEADER_LEN: usize = 32;
pub const RESERVED_MAGIC: u8 = 3;
pub const RESERVED: [u8; 8] = *b"99999999";
pub const MAX_PAYLOAD: usize = 479;
/// UDP port of the robot-control division (file control uses 10041).
pub const ROBOT_CONTROL_PORT: u16 = 10040;
pub const DIVISION_ROBOT: u8 = 1;
pub const DIVISION_FILE: u8 = 2;
pub const ACK_REQUEST: u8 = 0;
pub const ACK_REPLY: u8 = 1;
/// Block number of a single (= last) reply block.
pub const BLOCK_LAST: u32 = 0x8000_0000;
/// Reply service = request service + this.
pub const REPLY_SERVICE_FLAG: u8 = 0x80;

/// Command numbers (request sub-header bytes 24..26).
pub mod command {
    pub const READ_ALARM: u16 = 0x70;
    pub const READ_STATUS: u16 = 0x72;
    pub const READ_POSITION: u16 = 0x75;
    pub const HOLD_SERVO: u16 = 0x83;
    pub const ALARM_RESET: u16 = 0x82;
    pub const MOVE_CARTESIAN: u16 = 0x8A;
}

/// Service codes (request sub-header byte 29).
pub mod service {
    pub const GET_ALL: u8 = 0x01;
    pub const SET_ALL: u8 = 0x02;
    pub const GET_SINGLE: u8 = 0x0E;
    pub const SET_SINGLE: u8 = 0x10;
}

/// Reply status codes (reply sub-header byte 25).
pub mod status {
    pub const OK: u8 = 0x00;
    pub const UNDEFINED_COMMAND: u8 = 0x08;
    pub const INVALID_ELEMENT: u8 = 0x09;
    /// Abnormal reply whose reason is in the added status.
    pub const ADDED_STATUS: u8 = 0x1F;
    pub const NO_SUCH_INSTANCE: u8 = 0x28;
}

/// Added status codes (reply bytes 28..30) used by vservo and the fake controller.
pub mod added {
    pub const MANIPULATOR_OPERATING: u16 = 0x2010;
    pub const HOLD_PENDANT: u16 = 0x2020;
    pub const HOLD_PLAYBACK_PANEL: u16 = 0x2030;
    pub const HOLD_EXTERNAL: u16 = 0x2040;
    pub const HOLD_COMMAND: u16 = 0x2050;
    pub const ALARM_OR_ERROR: u16 = 0x2060;
    pub const SERVO_OFF: u16 = 0x2070;
    pub const INCORRECT_MODE: u16 = 0x2080;
    pub const COMMAND_REMOTE_NOT_SET: u16 = 0x2100;
    pub const TURN_ON_SERVO_POWER: u16 = 0x3010;
    pub const PERFORM_HOME_POSITIONING: u16 = 0x3040;
    pub const SERVO_POWER_CANNOT_BE_ON: u16 = 0x3450;
    pub const UNDEFINED_COMMAND: u16 = 0xA000;
    pub const INSTANCE_ERROR: u16 = 0xA001;
    pub const ATTRIBUTE_ERROR: u16 = 0xA002;
    pub const DATA_SIZE_ERROR: u16 = 0xB003;
    pub const DATA_OUT_OF_RANGE: u16 = 0xB004;
    pub const CONTROL_GROUP_ERROR: u16 = 0xB008;
    pub const SPEED_SETTING_ERROR: u16 = 0xB009;
    pub const COORDINATE_SETTING_ERROR: u16 = 0xB00B;
    pub const FORMAT_BLOCK_NUMBER: u16 = 0xE4A1;
    pub const FORMAT_ACK: u16 = 0xE4A2;
    pub const FORMAT_DIVISION: u16 = 0xE4A3;
    pub const FORMAT_HEADER_SIZE: u16 = 0xE4A5;
    pub const FORMAT_IDENTIFIER: u16 = 0xE4A6;
    pub const FORMAT_SIZE_MISMATCH: u16 = 0xE4A7;

    /// Manual text for the codes above (for error messages and logs).
    pub fn describe(code: u16) -> Option<&'static str> {
        Some(match code {
            MANIPULATOR_OPERATING => "manipulator operating",
            HOLD_PENDANT => "hold by programming pendant",
            HOLD_PLAYBACK_PANEL => "hold by playback panel",
            HOLD_EXTERNAL => "external hold",
            HOLD_COMMAND => "command hold",
            ALARM_OR_ERROR => "error/alarm occurring",
            SERVO_OFF => "servo off",
            INCORRECT_MODE => "incorrect mode",
            COMMAND_REMOTE_NOT_SET => "command remote not set",
            TURN_ON_SERVO_POWER => "turn on the servo power",
            PERFORM_HOME_POSITIONING => "perform home positioning",
            SERVO_POWER_CANNOT_BE_ON => "servo power cannot be turned on",
            UNDEFINED_COMMAND => "undefined command",
            INSTANCE_ERROR => "instance error",
            ATTRIBUTE_ERROR => "attribute error",
            DATA_SIZE_ERROR => "requiring data size error",
            DATA_OUT_OF_RANGE => "data out of range",
            CONTROL_GROUP_ERROR => "control group setting error",
            SPEED_SETTING_ERROR => "speed setting error",
            COORDINATE_SETTING_ERROR => "operation coordinate system setting error",
            FORMAT_BLOCK_NUMBER => "format error (block number)",
            FORMAT_ACK => "format error (ACK)",
            FORMAT_DIVISION => "format error (processing category)",
            FORMAT_HEADER_SIZE => "format error (header size)",
            FORMAT_IDENTIFIER => "format error (identifier)",
            FORMAT_SIZE_MISMATCH => "format error (command size differs from frame size)",
            _ => return None,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Little-endian helpers that never panic: out-of-range reads yield `None`.

fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    let s = b.get(at..at.checked_add(2)?)?;
    Some(u16::from_le_bytes([s[0], s[1]]))
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    let s = b.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

fn i32_at(b: &[u8], at: usize) -> Option<i32> {
    u32_at(b, at).map(|v| v as i32)
}

/// Fixed part of the 32-byte header shared by requests and replies (bytes 0..24).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct CommonHeader {
    reserved_magic: u8,
    division: u8,
    ack: u8,
    request_id: u8,
    block_number: u32,
    reserved_ok: bool,
}

impl CommonHeader {
    /// The ACK byte is `ack` (request or reply) and the division is robot or file control.
    fn check_ack_and_division(&self, ack: u8) -> Result<(), CodecError> {
        if self.ack != ack {
            return Err(CodecError::BadAck {
                found: self.ack,
                expected: ack,
            });
        }
        if self.division != DIVISION_ROBOT && self.division != DIVISION_FILE {
            return Err(CodecError::BadDivision(self.division));
        }
        Ok(())
    }
}

/// A fixed-size payload (`what`) is exactly `expected` bytes long.
fn check_payload_len(
    payload: &[u8],
    what: &'static str,
    expected: usize,
) -> Result<(), CodecError> {
    if payload.len() == expected {
        Ok(())
    } else {
        Err(CodecError::PayloadLength {
            what,
            len: payload.len(),
            expected,
        })
    }
}

/// `N` words as `B = 4·N` little-endian bytes (the layout of every fixed HSES payload).
fn le_words<const N: usize, const B: usize>(words: [u32; N]) -> [u8; B] {
    const { assert!(B == 4 * N) };
    let mut out = [0u8; B];
    for (chunk, w) in out.chunks_exact_mut(4).zip(words) {
        chunk.copy_from_slice(&w.to_le_bytes());
    }
    out
}

fn push_common(out: &mut Vec<u8>, payload_len: u16, division: u8, ack: u8, id: u8, block: u32) {
    out.extend_from_slice(&IDENTIFIER);
    out.extend_from_slice(&HEADER_SIZE.to_le_bytes());
    out.extend_from_slice(&payload_len.to_le_bytes());
    out.push(RESERVED_MAGIC);
    out.push(division);
    out.push(ack);
    out.push(id);
    out.extend_from_slice(&block.to_le_bytes());
    out.extend_from_slice(&RESERVED);
}

/// A whole datagram: the common header from `(division, ack, request id, block number)`, the
/// 8-byte sub-header `sub` (bytes 24..32, request and reply lay it out differently), `payload`.
fn encode_datagram(
    (division, ack, id, block): (u8, u8, u8, u32),
    sub: [u8; 8],
    payload: &[u8],
) -> Result<Vec<u8>, CodecError> {
    let len = payload_len_u16(payload.len())?;
    let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
    push_common(&mut out, len, division, ack, id, block);
    out.extend_from_slice(&sub);
    out.extend_from_slice(payload);
    Ok(out)
}

/// Checks identifier, header size and payload size (the fields needed to frame a datagram).
fn parse_common(b: &[u8]) -> Result<CommonHeader, CodecError> {
    if b.len() < HEADER_LEN {
        return Err(CodecError::TooShort { len: b.len() });
    }
    let found = [b[0], b[1], b[2], b[3]];
    if found != IDENTIFIER {
        return Err(CodecError::BadIdentifier { found });
    }
    let header_size = u16_at(b, 4).ok_or(CodecError::TooShort { len: b.len() })?;
    if header_size != HEADER_SIZE {
        return Err(CodecError::BadHeaderSize(header_size));
    }
    let payload_size = u16_at(b, 6).ok_or(CodecError::TooShort { len: b.len() })?;
    let actual = b.len() - HEADER_LEN;
    if usize::from(payload_size) != actual {
        return Err(CodecError::PayloadSizeMismatch {
            declared: payload_size,
            actual,
        });
    }
    if actual > MAX_PAYLOAD {
        return Err(CodecError::PayloadTooLarge(actual));
    }
    Ok(CommonHeader {
        reserved_magic: b[8],
        division: b[9],
        ack: b[10],
        request_id: b[11],
        block_number: u32_at(b, 12).ok_or(CodecError::TooShort { len: b.len() })?,
        reserved_ok: b[16..24] == RESERVED,
    })
}

fn payload_len_u16(len: usize) -> Result<u16, CodecError> {
    if len > MAX_PAYLOAD {
        return Err(CodecError::PayloadTooLarge(len));
    }
    u16::try_from(len).map_err(|_| CodecError::PayloadTooLarge(len))
}

/// A client → controller datagram.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    pub division: u8,
    pub request_id: u8,
    pub command: u16,
    pub instance: u16,
    pub attribute: u8,
    pub service: u8,
    pub payload: Vec<u8>,
}

impl Request {
    /// A robot-control request with request id 0 (the client stamps the id when sending).
    pub fn robot(
        command: u16,
        instance: u16,
        attribute: u8,
        service: u8,
        payload: Vec<u8>,
    ) -> Self {
        Self {
            division: DIVISION_ROBOT,
            request_id: 0,
            command,
            instance,
            attribute,
            service,
            payload,
        }
    }

    /// A get-all (service 0x01) read of attribute 0 of `instance`, no payload.
    pub fn get_all(command: u16, instance: u16) -> Self {
        Self::robot(command, instance, 0, service::GET_ALL, Vec::new())
    }

    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let [c0, c1] = self.command.to_le_bytes();
        let [i0, i1] = self.instance.to_le_bytes();
        let sub = [c0, c1, i0, i1, self.attribute, self.service, 0, 0];
        let head = (self.division, ACK_REQUEST, self.request_id, 0);
        encode_datagram(head, sub, &self.payload)
    }

    /// The payload size of a normal (status 0) reply to this request, where the command
    /// defines one: 0x72 (8 bytes for "get all", 4 for one word), 0x75 (52), 0x70 (60 for
    /// "get all"). `None`: not checked (0x83, 0x82 and 0x8A replies carry no data, but a
    /// firmware that added some would still be understood).
    pub fn expected_reply_len(&self) -> Option<usize> {
        match (self.command, self.service) {
            (command::READ_STATUS, service::GET_ALL) => Some(8),
            (command::READ_STATUS, service::GET_SINGLE) => Some(4),
            (command::READ_POSITION, service::GET_ALL) => Some(CartesianPosition::LEN),
            (command::READ_ALARM, service::GET_ALL) => Some(AlarmData::LEN),
            _ => None,
        }
    }

    /// Strict decode, as a controller would: every fixed header field is checked.
    pub fn decode(b: &[u8]) -> Result<Self, CodecError> {
        let h = parse_common(b)?;
        if h.reserved_magic != RESERVED_MAGIC {
            return Err(CodecError::BadReservedMagic(h.reserved_magic));
        }
        if !h.reserved_ok {
            return Err(CodecError::BadReserved);
        }
        h.check_ack_and_division(ACK_REQUEST)?;
        if h.block_number != 0 {
            return Err(CodecError::BadBlockNumber(h.block_number));
        }
        let too_short = CodecError::TooShort { len: b.len() };
        Ok(Self {
            division: h.division,
            request_id: h.request_id,
            command: u16_at(b, 24).ok_or(too_short.clone())?,
            instance: u16_at(b, 26).ok_or(too_short)?,
            attribute: b[28],
            service: b[29],
            payload: b[HEADER_LEN..].to_vec(),
        })
    }
}

/// A controller → client datagram.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    pub division: u8,
    pub request_id: u8,
    pub block_number: u32,
    /// Request service + 0x80.
    pub service: u8,
    pub status: u8,
    /// Size of the added status in 16-bit words (0, 1 or 2).
    pub added_status_size: u8,
    pub added_status: u16,
    pub payload: Vec<u8>,
}

impl Reply {
    /// A normal single-block reply to `req`.
    pub fn ok(req: &Request, payload: Vec<u8>) -> Self {
        Self {
            division: req.division,
            request_id: req.request_id,
            block_number: BLOCK_LAST,
            service: req.service.wrapping_add(REPLY_SERVICE_FLAG),
            status: status::OK,
            added_status_size: 0,
            added_status: 0,
            payload,
        }
    }

    /// An abnormal reply: `status` 0x1F carries a one-word added status; other statuses none.
    pub fn error(division: u8, request_id: u8, service: u8, status: u8, added_status: u16) -> Self {
        let with_added = status == self::status::ADDED_STATUS;
        Self {
            division,
            request_id,
            block_number: BLOCK_LAST,
            service: service.wrapping_add(REPLY_SERVICE_FLAG),
            status,
            added_status_size: u8::from(with_added),
            added_status: if with_added { added_status } else { 0 },
            payload: Vec::new(),
        }
    }

    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let [a0, a1] = self.added_status.to_le_bytes();
        let sub = [
            self.service,
            self.status,
            self.added_status_size,
            0,
            a0,
            a1,
            0,
            0,
        ];
        let head = (self.division, ACK_REPLY, self.request_id, self.block_number);
        encode_datagram(head, sub, &self.payload)
    }

    /// Decodes a reply. Framing fields (identifier, header size, payload size, ACK, division)
    /// are checked; the reserved bytes are not, to stay tolerant of firmware variants.
    pub fn decode(b: &[u8]) -> Result<Self, CodecError> {
        let h = parse_common(b)?;
        h.check_ack_and_division(ACK_REPLY)?;
        Ok(Self {
            division: h.division,
            request_id: h.request_id,
            block_number: h.block_number,
            service: b[24],
            status: b[25],
            added_status_size: b[26],
            added_status: u16_at(b, 28).ok_or(CodecError::TooShort { len: b.len() })?,
            payload: b[HEADER_LEN..].to_vec(),
        })
    }

    /// Whether this reply answers `req`: the same request id and division, the service
    /// `req.service + 0x80`, and (status 0 only) the payload size `req`'s command returns
    /// ([`Request::expected_reply_len`]). The header carries nothing else of the request (no
    /// command, instance or attribute), so a reply to another request with the same id and
    /// service (e.g. a late 0x72 reply after the 8-bit id wrapped) cannot be told apart here;
    /// the client never reuses the id of a request whose reply is still out
    /// ([`super::client`]). An error reply (status ≠ 0) carries no payload and matches on id,
    /// division and service alone.
    pub fn answers(&self, req: &Request) -> bool {
        self.request_id == req.request_id
            && self.division == req.division
            && self.service == req.service.wrapping_add(REPLY_SERVICE_FLAG)
            && (self.status != status::OK
                || req
                    .expected_reply_len()
                    .is_none_or(|n| n == self.payload.len()))
    }

    /// `Ok(())` for status 0, else the typed controller error.
    pub fn check(&self) -> Result<(), HsesError> {
        if self.status == status::OK {
            Ok(())
        } else {
            Err(HsesError::from_status(self.status, self.added_status))
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 0x72 read status

/// Which part of the status 0x72 reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatusPart {
    /// Attribute 0, service 0x01: Data 1 and Data 2 (8 bytes).
    All,
    /// Attribute 1, service 0x0E: Data 1 only (4 bytes).
    Data1,
    /// Attribute 2, service 0x0E: Data 2 only (4 bytes).
    Data2,
}

pub fn read_status_request(part: StatusPart) -> Request {
    let (attribute, svc) = match part {
        StatusPart::All => (0, service::GET_ALL),
        StatusPart::Data1 => (1, service::GET_SINGLE),
        StatusPart::Data2 => (2, service::GET_SINGLE),
    };
    Request::robot(command::READ_STATUS, 1, attribute, svc, Vec::new())
}

/// The decoded status bit fields of command 0x72 (manual "Status Information Reading Command").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RobotStatus {
    // Data 1
    pub step: bool,
    pub one_cycle: bool,
    pub continuous: bool,
    pub running: bool,
    /// "Safety speed operation" (speed-limited).
    pub speed_limited: bool,
    pub teach: bool,
    pub play: bool,
    pub remote: bool,
    // Data 2
    pub hold_pendant: bool,
    pub hold_external: bool,
    pub hold_command: bool,
    pub alarm: bool,
    pub error: bool,
    pub servo_on: bool,
}

impl RobotStatus {
    pub fn from_words(data1: u32, data2: u32) -> Self {
        let b1 = |bit: u32| data1 & (1 << bit) != 0;
        let b2 = |bit: u32| data2 & (1 << bit) != 0;
        Self {
            step: b1(0),
            one_cycle: b1(1),
            continuous: b1(2),
            running: b1(3),
            speed_limited: b1(4),
            teach: b1(5),
            play: b1(6),
            remote: b1(7),
            hold_pendant: b2(1),
            hold_external: b2(2),
            hold_command: b2(3),
            alarm: b2(4),
            error: b2(5),
            servo_on: b2(6),
        }
    }

    pub fn to_words(&self) -> (u32, u32) {
        let d1 = [
            self.step,
            self.one_cycle,
            self.continuous,
            self.running,
            self.speed_limited,
            self.teach,
            self.play,
            self.remote,
        ];
        let d2 = [
            false,
            self.hold_pendant,
            self.hold_external,
            self.hold_command,
            self.alarm,
            self.error,
            self.servo_on,
        ];
        let pack = |bits: &[bool]| {
            bits.iter()
                .enumerate()
                .fold(0u32, |acc, (i, &b)| acc | (u32::from(b) << i))
        };
        (pack(&d1), pack(&d2))
    }

    /// Any of the three hold sources.
    pub fn held(&self) -> bool {
        self.hold_pendant || self.hold_external || self.hold_command
    }

    /// Decodes the 8-byte "get all" payload (Data 1 then Data 2, each a 32-bit word).
    pub fn decode(payload: &[u8]) -> Result<Self, CodecError> {
        match (payload.len(), u32_at(payload, 0), u32_at(payload, 4)) {
            (8, Some(d1), Some(d2)) => Ok(Self::from_words(d1, d2)),
            (len, _, _) => Err(CodecError::PayloadLength {
                what: "status",
                len,
                expected: 8,
            }),
        }
    }

    pub fn encode(&self) -> [u8; 8] {
        let (d1, d2) = self.to_words();
        let mut out = [0u8; 8];
        out[..4].copy_from_slice(&d1.to_le_bytes());
        out[4..].copy_from_slice(&d2.to_le_bytes());
        out
    }
}

// ---------------------------------------------------------------------------------------------
// 0x75 read position

/// Instance of 0x75 for robot 1 in Cartesian coordinates (robot pulse would be 1).
pub const POSITION_INSTANCE_R1_CARTESIAN: u16 = 101;

pub fn read_position_request(instance: u16) -> Request {
    Request::get_all(command::READ_POSITION, instance)
}

/// Coordinate numbers shared by the 0x75 "data type" and the 0x8A "operation coordinate".
pub mod coordinate {
    pub const PULSE: u32 = 0;
    pub const BASE: u32 = 16;
    pub const ROBOT: u32 = 17;
    pub const USER: u32 = 18;
    pub const TOOL: u32 = 19;
}

/// A Cartesian position as 0x75 returns it: 13 × i32 (52 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct CartesianPosition {
    /// Data 1: 0 pulse, 16 base, 17 robot, 18 user, 19 tool.
    pub data_type: u32,
    /// Data 2: form (figure) bits.
    pub form: u32,
    pub tool_number: u32,
    pub user_coordinate: u32,
    pub extended_form: u32,
    /// Data 6..11: X, Y, Z in µm, Rx, Ry, Rz in 0.0001°.
    pub units: [i32; 6],
    /// Data 12, 13 (7th axis / reserved).
    pub extra: [i32; 2],
}

impl CartesianPosition {
    pub const LEN: usize = 52;

    pub fn decode(payload: &[u8]) -> Result<Self, CodecError> {
        check_payload_len(payload, "cartesian position", Self::LEN)?;
        let w = |i: usize| i32_at(payload, 4 * i).unwrap_or(0);
        Ok(Self {
            data_type: w(0) as u32,
            form: w(1) as u32,
            tool_number: w(2) as u32,
            user_coordinate: w(3) as u32,
            extended_form: w(4) as u32,
            units: [w(5), w(6), w(7), w(8), w(9), w(10)],
            extra: [w(11), w(12)],
        })
    }

    pub fn encode(&self) -> [u8; 52] {
        let words: [u32; 13] = [
            self.data_type,
            self.form,
            self.tool_number,
            self.user_coordinate,
            self.extended_form,
            self.units[0] as u32,
            self.units[1] as u32,
            self.units[2] as u32,
            self.units[3] as u32,
            self.units[4] as u32,
            self.units[5] as u32,
            self.extra[0] as u32,
            self.extra[1] as u32,
        ];
        le_words(words)
    }

    /// The pose as a rigid transform (m, rad), rotation R = Rz·Ry·Rx.
    pub fn to_isometry(&self) -> Isometry3<f64> {
        isometry_from_units(&self.units)
    }
}

// ---------------------------------------------------------------------------------------------
// 0x83 hold / servo on-off

/// Instance of 0x83.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PowerSwitch {
    Hold = 1,
    Servo = 2,
    HLock = 3,
}

/// 0x83, attribute 1, service 0x10 (set single), payload one i32: 1 = on, 2 = off.
pub fn hold_servo_request(which: PowerSwitch, on: bool) -> Request {
    let value: u32 = if on { 1 } else { 2 };
    Request::robot(
        command::HOLD_SERVO,
        which as u16,
        1,
        service::SET_SINGLE,
        value.to_le_bytes().to_vec(),
    )
}

// ---------------------------------------------------------------------------------------------
// 0x70 alarm data read, 0x82 alarm reset / error cancel

/// Instance of 0x70 for the most recent of the (up to four) current alarms.
pub const ALARM_INSTANCE_LATEST: u16 = 1;

/// 0x70, attribute 0, service 0x01 (get all): the alarm in slot `instance` (1 = the latest of
/// the current alarms, up to 4).
pub fn read_alarm_request(instance: u16) -> Request {
    Request::get_all(command::READ_ALARM, instance)
}

/// One alarm as 0x70 returns it (60 bytes): code, data, type (u32 each), the time it occurred
/// (16 bytes, "YYYY/MM/DD HH:MM") and its name (32 bytes). Code 0: no alarm in that slot.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct AlarmData {
    pub code: u32,
    /// The alarm's sub-code data.
    pub data: u32,
    /// The alarm type (sub-code kind; 0 = none).
    pub kind: u32,
    pub time: String,
    /// The alarm's text as the pendant shows it (ASCII here; a Japanese-language controller
    /// sends Shift-JIS, which is shown with replacement characters).
    pub name: String,
}

impl AlarmData {
    pub const LEN: usize = 60;

    pub fn decode(payload: &[u8]) -> Result<Self, CodecError> {
        check_payload_len(payload, "alarm data", Self::LEN)?;
        let w = |i: usize| u32_at(payload, 4 * i).unwrap_or(0);
        let text = |r: std::ops::Range<usize>| {
            let b = payload.get(r).unwrap_or(&[]);
            let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
            String::from_utf8_lossy(b.get(..end).unwrap_or(&[]))
                .trim_end()
                .to_owned()
        };
        Ok(Self {
            code: w(0),
            data: w(1),
            kind: w(2),
            time: text(12..28),
            name: text(28..60),
        })
    }

    /// The 60-byte payload (texts cut to 16 / 32 bytes, NUL-padded).
    pub fn encode(&self) -> [u8; 60] {
        let mut out = [0u8; 60];
        out[0..4].copy_from_slice(&self.code.to_le_bytes());
        out[4..8].copy_from_slice(&self.data.to_le_bytes());
        out[8..12].copy_from_slice(&self.kind.to_le_bytes());
        for (range, text) in [(12..28, &self.time), (28..60, &self.name)] {
            let dst = &mut out[range];
            let n = text.len().min(dst.len());
            dst[..n].copy_from_slice(&text.as_bytes()[..n]);
        }
        out
    }
}

impl std::fmt::Display for AlarmData {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "alarm {}", self.code)?;
        if self.data != 0 || self.kind != 0 {
            write!(f, " (data {}, type {})", self.data, self.kind)?;
        }
        if !self.name.is_empty() {
            write!(f, " \"{}\"", self.name)?;
        }
        if !self.time.is_empty() {
            write!(f, " at {}", self.time)?;
        }
        Ok(())
    }
}

/// Instance of 0x82.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetKind {
    /// Alarm reset (the pendant's RESET).
    AlarmReset = 1,
    /// Error cancel (clears an operation error, status Data 2 bit 5).
    ErrorCancel = 2,
}

/// 0x82, attribute 1, service 0x10 (set single), payload one u32 = 1.
pub fn alarm_reset_request(kind: ResetKind) -> Request {
    Request::robot(
        command::ALARM_RESET,
        kind as u16,
        1,
        service::SET_SINGLE,
        1u32.to_le_bytes().to_vec(),
    )
}

// ---------------------------------------------------------------------------------------------
// 0x8A Cartesian move

/// Instance of 0x8A (operation type).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MoveKind {
    LinkAbsolute = 1,
    StraightAbsolute = 2,
    StraightIncremental = 3,
}

impl MoveKind {
    pub fn from_instance(instance: u16) -> Option<Self> {
        match instance {
            1 => Some(Self::LinkAbsolute),
            2 => Some(Self::StraightAbsolute),
            3 => Some(Self::StraightIncremental),
            _ => None,
        }
    }
}

/// Speed classification of 0x8A (Data 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SpeedClass {
    /// Link speed, value in 0.01 %.
    Link = 0,
    /// Translation speed V, value in 0.1 mm/s.
    Translation = 1,
    /// Rotation speed VR, value in 0.1 °/s.
    Rotation = 2,
}

/// A commanded speed, already in wire units.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct MoveSpeed {
    pub class: SpeedClass,
    pub value: u32,
}

impl MoveSpeed {
    /// Translation speed V (mm/s → 0.1 mm/s, rounded). Must be > 0 after rounding.
    pub fn translation_mm_per_s(v: f64) -> Result<Self, HsesError> {
        Ok(Self {
            class: SpeedClass::Translation,
            value: speed_units(v, "translation speed")?,
        })
    }

    /// Rotation speed VR (°/s → 0.1 °/s, rounded). Must be > 0 after rounding.
    pub fn rotation_deg_per_s(v: f64) -> Result<Self, HsesError> {
        Ok(Self {
            class: SpeedClass::Rotation,
            value: speed_units(v, "rotation speed")?,
        })
    }
}

fn speed_units(v: f64, what: &'static str) -> Result<u32, HsesError> {
    if !v.is_finite() {
        return Err(HsesError::NonFinite { what });
    }
    let u = (v * 10.0).round();
    if u < 1.0 || u > f64::from(i32::MAX) {
        return Err(HsesError::OutOfRange { what, value: v });
    }
    Ok(u as u32)
}

/// The 26-word (104-byte) payload of 0x8A, in manual order:
/// robot no., station no., speed class, speed, coordinate, X, Y, Z, Rx, Ry, Rz, reserved ×2,
/// type (form), expanded type, tool no., user coordinate no., base axis 1..3, station axis 1..6.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CartesianMove {
    pub robot: u32,
    pub station: u32,
    pub speed: MoveSpeed,
    pub coordinate: u32,
    /// X, Y, Z in µm, Rx, Ry, Rz in 0.0001°.
    pub units: [i32; 6],
    pub form: u32,
    pub extended_form: u32,
    pub tool_number: u32,
    pub user_coordinate: u32,
    pub base_axes: [i32; 3],
    pub station_axes: [i32; 6],
}

impl CartesianMove {
    pub const LEN: usize = 104;

    /// A straight incremental move of robot 1 in the tool frame (tool 0, no external axes).
    pub fn tool_increment(units: [i32; 6], speed: MoveSpeed) -> Self {
        Self {
            robot: 1,
            station: 0,
            speed,
            coordinate: coordinate::TOOL,
            units,
            form: 0,
            extended_form: 0,
            tool_number: 0,
            user_coordinate: 0,
            base_axes: [0; 3],
            station_axes: [0; 6],
        }
    }

    pub fn encode(&self) -> [u8; 104] {
        let mut words = [0u32; 26];
        words[0] = self.robot;
        words[1] = self.station;
        words[2] = self.speed.class as u32;
        words[3] = self.speed.value;
        words[4] = self.coordinate;
        for (w, u) in words[5..11].iter_mut().zip(self.units) {
            *w = u as u32;
        }
        // words[11], words[12]: reserved, zero
        words[13] = self.form;
        words[14] = self.extended_form;
        words[15] = self.tool_number;
        words[16] = self.user_coordinate;
        for (w, u) in words[17..20].iter_mut().zip(self.base_axes) {
            *w = u as u32;
        }
        for (w, u) in words[20..26].iter_mut().zip(self.station_axes) {
            *w = u as u32;
        }
        le_words(words)
    }

    /// Decodes the payload. An unknown speed class is an error (the fake answers 0xB009).
    pub fn decode(payload: &[u8]) -> Result<Self, CodecError> {
        check_payload_len(payload, "cartesian move", Self::LEN)?;
        let w = |i: usize| i32_at(payload, 4 * i).unwrap_or(0);
        let class = match w(2) {
            0 => SpeedClass::Link,
            1 => SpeedClass::Translation,
            2 => SpeedClass::Rotation,
            other => {
                return Err(CodecError::BadField {
                    what: "speed class",
                    value: i64::from(other),
                });
            }
        };
        Ok(Self {
            robot: w(0) as u32,
            station: w(1) as u32,
            speed: MoveSpeed {
                class,
                value: w(3) as u32,
            },
            coordinate: w(4) as u32,
            units: [w(5), w(6), w(7), w(8), w(9), w(10)],
            form: w(13) as u32,
            extended_form: w(14) as u32,
            tool_number: w(15) as u32,
            user_coordinate: w(16) as u32,
            base_axes: [w(17), w(18), w(19)],
            station_axes: [w(20), w(21), w(22), w(23), w(24), w(25)],
        })
    }

    /// 0x8A request: instance = operation type, attribute 1, service 0x02 (set all).
    pub fn request(&self, kind: MoveKind) -> Request {
        Request::robot(
            command::MOVE_CARTESIAN,
            kind as u16,
            1,
            service::SET_ALL,
            self.encode().to_vec(),
        )
    }
}

// ---------------------------------------------------------------------------------------------
// Units and angle convention.
//
// Yaskawa gives orientation as Rx, Ry, Rz (0.0001°). We read them as fixed-axis X-Y-Z angles,
// i.e. R = Rz(rz)·Ry(ry)·Rx(rx), which is exactly nalgebra's `from_euler_angles(roll, pitch,
// yaw)` / `euler_angles()`. The same convention is used for increments: an increment
// (x, y, z, rx, ry, rz) in the tool frame is the rigid motion `Translation(x, y, z) · R`, so the
// new flange pose is `pose · increment`. (Whether the controller composes a tool-frame
// increment exactly this way must be checked on a real arm; see docs/HSES.md.)

/// µm per m.
pub const UM_PER_M: f64 = 1e6;
/// Wire angle units (0.0001°) per degree.
pub const ANGLE_UNITS_PER_DEG: f64 = 1e4;

fn to_i32_units(v: f64, what: &'static str) -> Result<i32, HsesError> {
    if !v.is_finite() {
        return Err(HsesError::NonFinite { what });
    }
    let r = v.round();
    if r < f64::from(i32::MIN) || r > f64::from(i32::MAX) {
        return Err(HsesError::OutOfRange { what, value: v });
    }
    Ok(r as i32)
}

/// A tool-frame increment as wire units: X, Y, Z in µm and Rx, Ry, Rz in 0.0001°
/// (R = Rz·Ry·Rx), rounded to the nearest unit. Non-finite or overflowing values are refused.
pub fn tool_increment_from_isometry(m: &Isometry3<f64>) -> Result<[i32; 6], HsesError> {
    let t = m.translation.vector;
    let q = m.rotation.into_inner();
    if !t.iter().chain(q.coords.iter()).all(|c| c.is_finite()) {
        return Err(HsesError::NonFinite { what: "increment" });
    }
    let (rx, ry, rz) = m.rotation.euler_angles();
    Ok([
        to_i32_units(t.x * UM_PER_M, "increment X")?,
        to_i32_units(t.y * UM_PER_M, "increment Y")?,
        to_i32_units(t.z * UM_PER_M, "increment Z")?,
        to_i32_units(rx.to_degrees() * ANGLE_UNITS_PER_DEG, "increment Rx")?,
        to_i32_units(ry.to_degrees() * ANGLE_UNITS_PER_DEG, "increment Ry")?,
        to_i32_units(rz.to_degrees() * ANGLE_UNITS_PER_DEG, "increment Rz")?,
    ])
}

/// Inverse of [`tool_increment_from_isometry`] (also used for absolute poses).
pub fn isometry_from_units(u: &[i32; 6]) -> Isometry3<f64> {
    let m = |i: usize| f64::from(u[i]) / UM_PER_M;
    let r = |i: usize| (f64::from(u[i]) / ANGLE_UNITS_PER_DEG).to_radians();
    Isometry3::from_parts(
        Translation3::from(Vector3::new(m(0), m(1), m(2))),
        UnitQuaternion::from_euler_angles(r(3), r(4), r(5)),
    )
}

/// A pose or increment as wire units (same convention as [`tool_increment_from_isometry`]).
pub fn units_from_isometry(m: &Isometry3<f64>) -> Result<[i32; 6], HsesError> {
    tool_increment_from_isometry(m)
}
