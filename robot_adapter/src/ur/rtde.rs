//! The RTDE wire format (Real-Time Data Exchange, TCP port 30004, protocol version 2), pure
//! encode/decode shared by the client and the fake controller.
//!
//! Every message is `u16 size` (big-endian, the whole message including these three header
//! bytes), `u8 type`, payload. All numbers are big-endian. Source: Universal Robots, "Real-Time
//! Data Exchange (RTDE) Guide" (the message table and the data types), checked against the
//! ur_rtde client (`rtde_receive.RTDEReceiveInterface`) in `tests/tests/ur_interop.rs`.

use super::error::RtdeError;

/// The protocol version vservo speaks (v2: recipe ids, output frequency in the setup).
pub const PROTOCOL_VERSION: u16 = 2;
/// Header: size (2) + type (1).
pub const HEADER_LEN: usize = 3;
/// The largest message the 16-bit size field allows.
pub const MAX_MESSAGE_LEN: usize = u16::MAX as usize;

/// Message types (the ASCII letters of the guide).
pub mod kind {
    pub const REQUEST_PROTOCOL_VERSION: u8 = b'V';
    pub const GET_URCONTROL_VERSION: u8 = b'v';
    pub const TEXT_MESSAGE: u8 = b'M';
    pub const DATA_PACKAGE: u8 = b'U';
    pub const CONTROL_PACKAGE_SETUP_OUTPUTS: u8 = b'O';
    pub const CONTROL_PACKAGE_SETUP_INPUTS: u8 = b'I';
    pub const CONTROL_PACKAGE_START: u8 = b'S';
    pub const CONTROL_PACKAGE_PAUSE: u8 = b'P';
}

/// `robot_mode` values (RTDE guide).
pub mod robot_mode {
    pub const NO_CONTROLLER: i32 = -1;
    pub const DISCONNECTED: i32 = 0;
    pub const CONFIRM_SAFETY: i32 = 1;
    pub const BOOTING: i32 = 2;
    pub const POWER_OFF: i32 = 3;
    pub const POWER_ON: i32 = 4;
    pub const IDLE: i32 = 5;
    pub const BACKDRIVE: i32 = 6;
    pub const RUNNING: i32 = 7;
    pub const UPDATING_FIRMWARE: i32 = 8;

    pub fn name(m: i32) -> &'static str {
        match m {
            NO_CONTROLLER => "no controller",
            DISCONNECTED => "disconnected",
            CONFIRM_SAFETY => "confirm safety",
            BOOTING => "booting",
            POWER_OFF => "power off",
            POWER_ON => "power on",
            IDLE => "idle (brakes on)",
            BACKDRIVE => "backdrive",
            RUNNING => "running",
            UPDATING_FIRMWARE => "updating firmware",
            _ => "undocumented robot mode",
        }
    }
}

/// `safety_mode` values (RTDE guide).
pub mod safety_mode {
    pub const NORMAL: i32 = 1;
    pub const REDUCED: i32 = 2;
    pub const PROTECTIVE_STOP: i32 = 3;
    pub const RECOVERY: i32 = 4;
    pub const SAFEGUARD_STOP: i32 = 5;
    pub const SYSTEM_EMERGENCY_STOP: i32 = 6;
    pub const ROBOT_EMERGENCY_STOP: i32 = 7;
    pub const VIOLATION: i32 = 8;
    pub const FAULT: i32 = 9;

    pub fn name(m: i32) -> &'static str {
        match m {
            NORMAL => "normal",
            REDUCED => "reduced",
            PROTECTIVE_STOP => "protective stop",
            RECOVERY => "recovery",
            SAFEGUARD_STOP => "safeguard stop",
            SYSTEM_EMERGENCY_STOP => "system emergency stop",
            ROBOT_EMERGENCY_STOP => "robot emergency stop",
            VIOLATION => "safety violation",
            FAULT => "safety fault",
            _ => "undocumented safety mode",
        }
    }

    /// The robot may move (normal or reduced mode).
    pub fn allows_motion(m: i32) -> bool {
        m == NORMAL || m == REDUCED
    }
}

/// `runtime_state` values (RTDE guide): the state of the program running on the controller.
pub mod runtime_state {
    pub const STOPPING: u32 = 0;
    pub const STOPPED: u32 = 1;
    pub const PLAYING: u32 = 2;
    pub const PAUSING: u32 = 3;
    pub const PAUSED: u32 = 4;
    pub const RESUMING: u32 = 5;

    pub fn name(s: u32) -> &'static str {
        match s {
            STOPPING => "stopping",
            STOPPED => "stopped",
            PLAYING => "playing",
            PAUSING => "pausing",
            PAUSED => "paused",
            RESUMING => "resuming",
            _ => "undocumented runtime state",
        }
    }
}

/// An RTDE data type, as named in a recipe setup reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VarType {
    Bool,
    Uint8,
    Uint32,
    Uint64,
    Int32,
    Double,
    Vector3d,
    Vector6d,
    Vector6Int32,
    Vector6Uint32,
}

impl VarType {
    /// The name in a setup reply.
    pub fn name(self) -> &'static str {
        match self {
            Self::Bool => "BOOL",
            Self::Uint8 => "UINT8",
            Self::Uint32 => "UINT32",
            Self::Uint64 => "UINT64",
            Self::Int32 => "INT32",
            Self::Double => "DOUBLE",
            Self::Vector3d => "VECTOR3D",
            Self::Vector6d => "VECTOR6D",
            Self::Vector6Int32 => "VECTOR6INT32",
            Self::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Some(match s {
            "BOOL" => Self::Bool,
            "UINT8" => Self::Uint8,
            "UINT32" => Self::Uint32,
            "UINT64" => Self::Uint64,
            "INT32" => Self::Int32,
            "DOUBLE" => Self::Double,
            "VECTOR3D" => Self::Vector3d,
            "VECTOR6D" => Self::Vector6d,
            "VECTOR6INT32" => Self::Vector6Int32,
            "VECTOR6UINT32" => Self::Vector6Uint32,
            _ => return None,
        })
    }

    /// Bytes on the wire.
    pub fn size(self) -> usize {
        match self {
            Self::Bool | Self::Uint8 => 1,
            Self::Uint32 | Self::Int32 => 4,
            Self::Uint64 | Self::Double => 8,
            Self::Vector3d | Self::Vector6Int32 | Self::Vector6Uint32 => 24,
            Self::Vector6d => 48,
        }
    }
}

/// The controller's variables and their types (RTDE guide, PolyScope 5): outputs (controller →
/// client) and inputs (client → controller). The fake answers setups from these tables.
pub fn output_type(name: &str) -> Option<VarType> {
    use VarType::{Bool, Double, Int32, Uint8, Uint32, Uint64, Vector3d, Vector6Int32, Vector6d};
    if let Some(n) = register_index(name, "output_int_register_") {
        return (n < 48).then_some(Int32);
    }
    if let Some(n) = register_index(name, "output_double_register_") {
        return (n < 48).then_some(Double);
    }
    if let Some(n) = register_index(name, "output_bit_register_") {
        return (64..128).contains(&n).then_some(Bool);
    }
    if let Some(n) = register_index(name, "input_int_register_") {
        return (n < 48).then_some(Int32);
    }
    if let Some(n) = register_index(name, "input_double_register_") {
        return (n < 48).then_some(Double);
    }
    Some(match name {
        "timestamp"
        | "actual_execution_time"
        | "speed_scaling"
        | "target_speed_fraction"
        | "actual_momentum"
        | "actual_main_voltage"
        | "actual_robot_voltage"
        | "actual_robot_current"
        | "standard_analog_input0"
        | "standard_analog_input1"
        | "standard_analog_output0"
        | "standard_analog_output1"
        | "io_current"
        | "tool_analog_input0"
        | "tool_analog_input1"
        | "tool_output_current"
        | "tool_temperature"
        | "tcp_force_scalar"
        | "payload" => Double,
        "target_q"
        | "target_qd"
        | "target_qdd"
        | "target_current"
        | "target_moment"
        | "actual_q"
        | "actual_qd"
        | "actual_current"
        | "joint_control_output"
        | "actual_TCP_pose"
        | "actual_TCP_speed"
        | "actual_TCP_force"
        | "target_TCP_pose"
        | "target_TCP_speed"
        | "joint_temperatures"
        | "actual_joint_voltage"
        | "ft_raw_wrench"
        | "payload_inertia"
        | "actual_current_as_torque" => Vector6d,
        "actual_tool_accelerometer" | "elbow_position" | "elbow_velocity" | "payload_cog" => {
            Vector3d
        }
        "actual_digital_input_bits" | "actual_digital_output_bits" => Uint64,
        "robot_mode" | "safety_mode" | "safety_status" | "tool_output_voltage" => Int32,
        "joint_mode" => Vector6Int32,
        "runtime_state"
        | "robot_status_bits"
        | "safety_status_bits"
        | "analog_io_types"
        | "tool_mode"
        | "tool_analog_input_types"
        | "output_bit_registers0_to_31"
        | "output_bit_registers32_to_63"
        | "input_bit_registers0_to_31"
        | "input_bit_registers32_to_63"
        | "script_control_line" => Uint32,
        "tool_output_mode" | "tool_digital_output0_mode" | "tool_digital_output1_mode" => Uint8,
        _ => return None,
    })
}

/// The input (client → controller) variables and their types.
pub fn input_type(name: &str) -> Option<VarType> {
    use VarType::{Bool, Double, Int32, Uint8, Uint32};
    if let Some(n) = register_index(name, "input_int_register_") {
        return (n < 48).then_some(Int32);
    }
    if let Some(n) = register_index(name, "input_double_register_") {
        return (n < 48).then_some(Double);
    }
    if let Some(n) = register_index(name, "input_bit_register_") {
        return (64..128).contains(&n).then_some(Bool);
    }
    Some(match name {
        "speed_slider_mask"
        | "input_bit_registers0_to_31"
        | "input_bit_registers32_to_63"
        | "standard_analog_output_mask" => Uint32,
        "speed_slider_fraction" | "standard_analog_output_0" | "standard_analog_output_1" => Double,
        "standard_digital_output_mask"
        | "standard_digital_output"
        | "configurable_digital_output_mask"
        | "configurable_digital_output"
        | "tool_digital_output_mask"
        | "tool_digital_output"
        | "standard_analog_output_type" => Uint8,
        _ => return None,
    })
}

/// `prefixN` → N.
fn register_index(name: &str, prefix: &str) -> Option<u32> {
    let digits = name.strip_prefix(prefix)?;
    if digits.is_empty() || digits.len() > 3 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// One value of a data package.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Bool(bool),
    Uint8(u8),
    Uint32(u32),
    Uint64(u64),
    Int32(i32),
    Double(f64),
    Vector3d([f64; 3]),
    Vector6d([f64; 6]),
    Vector6Int32([i32; 6]),
    Vector6Uint32([u32; 6]),
}

impl Value {
    pub fn var_type(&self) -> VarType {
        match self {
            Self::Bool(_) => VarType::Bool,
            Self::Uint8(_) => VarType::Uint8,
            Self::Uint32(_) => VarType::Uint32,
            Self::Uint64(_) => VarType::Uint64,
            Self::Int32(_) => VarType::Int32,
            Self::Double(_) => VarType::Double,
            Self::Vector3d(_) => VarType::Vector3d,
            Self::Vector6d(_) => VarType::Vector6d,
            Self::Vector6Int32(_) => VarType::Vector6Int32,
            Self::Vector6Uint32(_) => VarType::Vector6Uint32,
        }
    }

    /// The zero of `t`.
    pub fn zero(t: VarType) -> Self {
        match t {
            VarType::Bool => Self::Bool(false),
            VarType::Uint8 => Self::Uint8(0),
            VarType::Uint32 => Self::Uint32(0),
            VarType::Uint64 => Self::Uint64(0),
            VarType::Int32 => Self::Int32(0),
            VarType::Double => Self::Double(0.0),
            VarType::Vector3d => Self::Vector3d([0.0; 3]),
            VarType::Vector6d => Self::Vector6d([0.0; 6]),
            VarType::Vector6Int32 => Self::Vector6Int32([0; 6]),
            VarType::Vector6Uint32 => Self::Vector6Uint32([0; 6]),
        }
    }

    pub fn encode(&self, out: &mut Vec<u8>) {
        match *self {
            Self::Bool(b) => out.push(u8::from(b)),
            Self::Uint8(v) => out.push(v),
            Self::Uint32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Uint64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Int32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Double(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Vector3d(v) => {
                for x in v {
                    out.extend_from_slice(&x.to_be_bytes());
                }
            }
            Self::Vector6d(v) => {
                for x in v {
                    out.extend_from_slice(&x.to_be_bytes());
                }
            }
            Self::Vector6Int32(v) => {
                for x in v {
                    out.extend_from_slice(&x.to_be_bytes());
                }
            }
            Self::Vector6Uint32(v) => {
                for x in v {
                    out.extend_from_slice(&x.to_be_bytes());
                }
            }
        }
    }

    /// Decodes one value of type `t` from the front of `b` (which holds at least `t.size()`).
    fn decode(t: VarType, b: &[u8]) -> Self {
        let u32_at = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        let u64_at = |i: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[i..i + 8]);
            u64::from_be_bytes(a)
        };
        let f64_at = |i: usize| f64::from_bits(u64_at(i));
        match t {
            VarType::Bool => Self::Bool(b[0] != 0),
            VarType::Uint8 => Self::Uint8(b[0]),
            VarType::Uint32 => Self::Uint32(u32_at(0)),
            VarType::Uint64 => Self::Uint64(u64_at(0)),
            VarType::Int32 => Self::Int32(u32_at(0) as i32),
            VarType::Double => Self::Double(f64_at(0)),
            VarType::Vector3d => Self::Vector3d(std::array::from_fn(|i| f64_at(8 * i))),
            VarType::Vector6d => Self::Vector6d(std::array::from_fn(|i| f64_at(8 * i))),
            VarType::Vector6Int32 => {
                Self::Vector6Int32(std::array::from_fn(|i| u32_at(4 * i) as i32))
            }
            VarType::Vector6Uint32 => Self::Vector6Uint32(std::array::from_fn(|i| u32_at(4 * i))),
        }
    }
}

/// One RTDE message: its type and payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    pub kind: u8,
    pub payload: Vec<u8>,
}

impl Message {
    pub fn new(kind: u8, payload: Vec<u8>) -> Self {
        Self { kind, payload }
    }

    /// The bytes on the wire.
    pub fn encode(&self) -> Result<Vec<u8>, RtdeError> {
        let len = HEADER_LEN + self.payload.len();
        let size = u16::try_from(len).map_err(|_| RtdeError::TooLong(len))?;
        let mut out = Vec::with_capacity(len);
        out.extend_from_slice(&size.to_be_bytes());
        out.push(self.kind);
        out.extend_from_slice(&self.payload);
        Ok(out)
    }
}

/// Splits a byte stream into messages: feed it what the socket gave, take whole messages out.
/// [`Deframer::next_frame`] borrows a message in place (no allocation once the buffer has
/// grown to the stream's burst size); [`Deframer::next_message`] copies it out.
#[derive(Debug, Default)]
pub struct Deframer {
    buf: Vec<u8>,
    /// Bytes before this are consumed.
    start: usize,
}

impl Deframer {
    /// A deframer that does not grow while whole messages are taken out between pushes of at
    /// most `capacity` minus one message.
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            buf: Vec::with_capacity(capacity),
            start: 0,
        }
    }

    pub fn push(&mut self, bytes: &[u8]) {
        if self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        } else if self.start > 0 && self.buf.len() + bytes.len() > self.buf.capacity() {
            // Compact rather than grow: the consumed front is reused.
            self.buf.copy_within(self.start.., 0);
            self.buf.truncate(self.buf.len() - self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes held that are not yet a whole message.
    pub fn pending(&self) -> usize {
        self.buf.len() - self.start
    }

    /// The next whole message in place: its type and payload. A size field below the header's
    /// 3 bytes is an error (the stream cannot be resynchronised after it).
    pub fn next_frame(&mut self) -> Result<Option<(u8, &[u8])>, RtdeError> {
        let b = &self.buf[self.start..];
        if b.len() < HEADER_LEN {
            return Ok(None);
        }
        let size = usize::from(u16::from_be_bytes([b[0], b[1]]));
        if size < HEADER_LEN {
            return Err(RtdeError::BadSize(size));
        }
        if b.len() < size {
            return Ok(None);
        }
        let at = self.start;
        self.start += size;
        Ok(Some((
            self.buf[at + 2],
            &self.buf[at + HEADER_LEN..at + size],
        )))
    }

    /// [`Deframer::next_frame`], copied into a [`Message`].
    pub fn next_message(&mut self) -> Result<Option<Message>, RtdeError> {
        Ok(self
            .next_frame()?
            .map(|(kind, p)| Message::new(kind, p.to_vec())))
    }
}

/// The types of a recipe the controller accepted, and its id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recipe {
    pub id: u8,
    pub names: Vec<String>,
    pub types: Vec<VarType>,
}

impl Recipe {
    /// Bytes of one data package's values (without the recipe id).
    pub fn data_len(&self) -> usize {
        self.types.iter().map(|t| t.size()).sum()
    }

    /// Decodes a DATA_PACKAGE payload (recipe id, then the values) into `out` (cleared first).
    pub fn decode_into(&self, payload: &[u8], out: &mut Vec<Value>) -> Result<(), RtdeError> {
        let Some((&id, mut rest)) = payload.split_first() else {
            return Err(RtdeError::Truncated {
                what: "data package",
                len: 0,
                expected: 1 + self.data_len(),
            });
        };
        if id != self.id {
            return Err(RtdeError::UnknownRecipe(id));
        }
        if rest.len() != self.data_len() {
            return Err(RtdeError::Truncated {
                what: "data package",
                len: payload.len(),
                expected: 1 + self.data_len(),
            });
        }
        out.clear();
        for &t in &self.types {
            out.push(Value::decode(t, rest));
            rest = &rest[t.size()..];
        }
        Ok(())
    }

    /// A DATA_PACKAGE message with `values` (which must match the recipe's types).
    pub fn encode(&self, values: &[Value]) -> Result<Message, RtdeError> {
        let mut bytes = Vec::with_capacity(HEADER_LEN + 1 + self.data_len());
        self.encode_message_into(values, &mut bytes)?;
        Ok(Message::new(
            kind::DATA_PACKAGE,
            bytes.split_off(HEADER_LEN),
        ))
    }

    /// The whole DATA_PACKAGE message (header included) with `values` into `out` (cleared
    /// first; no allocation once `out` has the capacity).
    pub fn encode_message_into(
        &self,
        values: &[Value],
        out: &mut Vec<u8>,
    ) -> Result<(), RtdeError> {
        if values.len() != self.types.len()
            || values
                .iter()
                .zip(&self.types)
                .any(|(v, t)| v.var_type() != *t)
        {
            return Err(RtdeError::RecipeMismatch);
        }
        let len = HEADER_LEN + 1 + self.data_len();
        let size = u16::try_from(len).map_err(|_| RtdeError::TooLong(len))?;
        out.clear();
        out.extend_from_slice(&size.to_be_bytes());
        out.push(kind::DATA_PACKAGE);
        out.push(self.id);
        for v in values {
            v.encode(out);
        }
        Ok(())
    }
}

/// Splits a recipe's comma-separated variable names; empty names (a trailing comma, as ur_rtde
/// sends) are skipped, as the controller does.
pub fn split_names(s: &str) -> Vec<&str> {
    s.split(',')
        .map(str::trim)
        .filter(|n| !n.is_empty())
        .collect()
}

/// The payload of CONTROL_PACKAGE_SETUP_OUTPUTS (v2): frequency, names.
pub fn setup_outputs_payload(frequency_hz: f64, names: &[&str]) -> Vec<u8> {
    let mut p = frequency_hz.to_be_bytes().to_vec();
    p.extend_from_slice(names.join(",").as_bytes());
    p
}

/// A setup reply: recipe id, then the types (or `NOT_FOUND` / `IN_USE` per variable).
/// `names` are the variables asked for, to name the refused ones.
pub fn parse_setup_reply(
    payload: &[u8],
    names: &[&str],
    what: &'static str,
) -> Result<Recipe, RtdeError> {
    let Some((&id, rest)) = payload.split_first() else {
        return Err(RtdeError::Truncated {
            what,
            len: 0,
            expected: 2,
        });
    };
    let text = std::str::from_utf8(rest).map_err(|_| RtdeError::NotText(what))?;
    let types: Vec<&str> = text.split(',').collect();
    let refused: Vec<String> = names
        .iter()
        .zip(types.iter().chain(std::iter::repeat(&"")))
        .filter(|(_, t)| VarType::from_name(t).is_none())
        .map(|(n, t)| format!("{n}: {}", if t.is_empty() { "missing" } else { t }))
        .collect();
    if !refused.is_empty() || id == 0 {
        return Err(RtdeError::RecipeRefused {
            what,
            variables: if refused.is_empty() {
                "recipe id 0".to_owned()
            } else {
                refused.join(", ")
            },
        });
    }
    if types.len() != names.len() {
        return Err(RtdeError::RecipeRefused {
            what,
            variables: format!("{} types for {} variables", types.len(), names.len()),
        });
    }
    Ok(Recipe {
        id,
        names: names.iter().map(|s| (*s).to_owned()).collect(),
        types: types.iter().filter_map(|t| VarType::from_name(t)).collect(),
    })
}

/// A TEXT_MESSAGE payload (v2: message, source, warning level), for logs.
pub fn parse_text_message(payload: &[u8]) -> String {
    let take = |b: &[u8]| -> Option<(String, usize)> {
        let (&n, rest) = b.split_first()?;
        let n = usize::from(n);
        let s = rest.get(..n)?;
        Some((String::from_utf8_lossy(s).into_owned(), n + 1))
    };
    match take(payload) {
        Some((msg, used)) => {
            let source = take(&payload[used..]).map(|(s, _)| s).unwrap_or_default();
            format!("{source}: {msg}")
        }
        None => String::from_utf8_lossy(payload).into_owned(),
    }
}

/// A TEXT_MESSAGE payload (v2).
pub fn text_message_payload(message: &str, source: &str, level: u8) -> Vec<u8> {
    let clip = |s: &str| -> Vec<u8> { s.as_bytes().iter().copied().take(255).collect() };
    let (m, s) = (clip(message), clip(source));
    let mut p = vec![m.len() as u8];
    p.extend_from_slice(&m);
    p.push(s.len() as u8);
    p.extend_from_slice(&s);
    p.push(level);
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_is_size_type_payload_big_endian() {
        let m = Message::new(kind::REQUEST_PROTOCOL_VERSION, vec![0, 2]);
        assert_eq!(m.encode().unwrap(), [0, 5, b'V', 0, 2]);
        let mut d = Deframer::default();
        d.push(&[0, 5, b'V', 0]);
        assert_eq!(d.next_message().unwrap(), None);
        d.push(&[2, 0, 3]);
        assert_eq!(d.next_message().unwrap(), Some(m));
        assert_eq!(d.pending(), 2);
        d.push(b"S");
        assert_eq!(
            d.next_message().unwrap(),
            Some(Message::new(kind::CONTROL_PACKAGE_START, vec![]))
        );
        d.push(&[0, 4, b'M', 7, 0, 2, b'S']);
        assert_eq!(d.next_frame().unwrap(), Some((b'M', &[7u8][..])));
        assert_eq!(d.next_message(), Err(RtdeError::BadSize(2)));
    }

    #[test]
    fn a_recipe_round_trips_its_values_and_refuses_a_wrong_length() {
        let r = Recipe {
            id: 3,
            names: vec!["a".into(), "b".into(), "c".into()],
            types: vec![VarType::Double, VarType::Vector6d, VarType::Int32],
        };
        let values = [
            Value::Double(1.5),
            Value::Vector6d([1.0, -2.0, 3.0, 0.1, 0.2, -0.3]),
            Value::Int32(-7),
        ];
        let m = r.encode(&values).unwrap();
        assert_eq!(m.payload.len(), 1 + 8 + 48 + 4);
        assert_eq!(&m.payload[..9], &[3, 0x3f, 0xf8, 0, 0, 0, 0, 0, 0]);
        let mut out = Vec::new();
        r.decode_into(&m.payload, &mut out).unwrap();
        assert_eq!(out, values);
        assert!(matches!(
            r.decode_into(&m.payload[..20], &mut out),
            Err(RtdeError::Truncated { .. })
        ));
        let mut other = m.payload.clone();
        other[0] = 4;
        assert_eq!(
            r.decode_into(&other, &mut out),
            Err(RtdeError::UnknownRecipe(4))
        );
        assert_eq!(r.encode(&values[..2]), Err(RtdeError::RecipeMismatch));
    }

    #[test]
    fn a_setup_reply_with_not_found_names_the_variable() {
        let names = ["timestamp", "actual_TCP_pos"];
        let e = parse_setup_reply(b"\x01DOUBLE,NOT_FOUND", &names, "output recipe").unwrap_err();
        assert_eq!(
            e.to_string(),
            "the controller refused the output recipe: actual_TCP_pos: NOT_FOUND"
        );
        let r = parse_setup_reply(b"\x02DOUBLE,VECTOR6D", &["a", "b"], "output recipe").unwrap();
        assert_eq!((r.id, r.types.len()), (2, 2));
        assert!(parse_setup_reply(b"\x01INT32,IN_USE", &["a", "b"], "input recipe").is_err());
        assert!(parse_setup_reply(b"", &["a"], "input recipe").is_err());
    }

    #[test]
    fn the_variable_tables_know_the_registers_and_the_recipe_of_the_driver() {
        assert_eq!(output_type("output_int_register_0"), Some(VarType::Int32));
        assert_eq!(output_type("output_int_register_48"), None);
        assert_eq!(output_type("output_int_register_x"), None);
        assert_eq!(output_type("actual_TCP_pose"), Some(VarType::Vector6d));
        assert_eq!(output_type("runtime_state"), Some(VarType::Uint32));
        assert_eq!(input_type("input_double_register_7"), Some(VarType::Double));
        assert_eq!(input_type("actual_q"), None);
        assert_eq!(split_names("a,b,"), ["a", "b"]);
        let t = text_message_payload("hello", "fake", 1);
        assert_eq!(parse_text_message(&t), "fake: hello");
    }
}
