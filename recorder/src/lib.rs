//! vservo recordings: the four streams (FeatureFrame, PoseCommand, RobotState,
//! ControllerStatus) as MCAP channels with JSON messages and a JSON schema per channel, which
//! Foxglove opens. Every field of every message is kept, so a recording can be played back
//! into the services exactly (`vs-replay`). The message types are `ipc_types`'s; this crate
//! only maps them to and from JSON.
//!
//! Floats are JSON numbers (shortest round-trip form; parsed back bit-identically), except
//! non-finite values, which JSON cannot represent: `"NaN"`, `"inf"`, `"-inf"` (a hostile
//! frame is recorded as it was received).

use std::collections::BTreeMap;
use std::path::Path;

use ipc_types::{ControllerStatus, FeatureFrame, Header, MAX_POINTS, PoseCommand, RobotState};
use serde_json::{Map, Value, json};

/// Why reading or decoding a recording failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{path}: {reason}")]
    Io { path: String, reason: String },
    #[error("{path}: not a readable MCAP file: {reason}")]
    Mcap { path: String, reason: String },
    #[error("topic {topic}, message {sequence}: {reason}")]
    Decode {
        topic: String,
        sequence: u32,
        reason: String,
    },
}

/// The channels of a recording: topic and schema name.
pub const TOPIC_FEATURES: &str = "/vservo/features";
pub const TOPIC_COMMAND: &str = "/vservo/command";
pub const TOPIC_ROBOT_STATE: &str = "/vservo/robot_state";
pub const TOPIC_CONTROLLER_STATUS: &str = "/vservo/controller_status";

/// The MCAP schema encoding and message encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";
pub const MESSAGE_ENCODING: &str = "json";

/// A field's JSON shape, for the schema.
#[derive(Clone, Copy)]
enum Kind {
    U64,
    F64,
    F64s(usize),
    Points,
    Bytes(usize),
}

fn number_schema() -> Value {
    // A string carries NaN / inf / -inf.
    json!({ "type": ["number", "string"] })
}

fn field_schema(k: Kind) -> Value {
    match k {
        Kind::U64 => json!({ "type": "integer", "minimum": 0 }),
        Kind::F64 => number_schema(),
        Kind::F64s(n) => json!({ "type": "array", "items": number_schema(),
                                  "minItems": n, "maxItems": n }),
        Kind::Points => json!({ "type": "array", "items": {
            "type": "array", "items": number_schema(), "minItems": 2, "maxItems": 2 },
            "minItems": MAX_POINTS, "maxItems": MAX_POINTS }),
        Kind::Bytes(n) => json!({ "type": "array", "items": { "type": "integer",
            "minimum": 0, "maximum": 255 }, "minItems": n, "maxItems": n }),
    }
}

fn schema(title: &str, fields: &[(&str, Kind)]) -> Vec<u8> {
    let mut props = Map::new();
    props.insert(
        "header".into(),
        json!({ "type": "object", "properties": {
            "seq": field_schema(Kind::U64), "stamp_ns": field_schema(Kind::U64) } }),
    );
    for (name, k) in fields {
        props.insert((*name).into(), field_schema(*k));
    }
    let s = json!({ "$schema": "https://json-schema.org/draft/2020-12/schema",
                    "title": title, "type": "object", "properties": props });
    s.to_string().into_bytes()
}

/// One of the four messages, and how it maps to JSON.
pub trait Recordable: Sized + Copy {
    const TOPIC: &'static str;
    const SCHEMA_NAME: &'static str;
    fn schema() -> Vec<u8>;
    fn header(&self) -> Header;
    fn to_json(&self) -> Value;
    fn from_json(v: &Value) -> Result<Self, String>;
}

fn num(x: f64) -> Value {
    if x.is_finite() {
        json!(x)
    } else if x.is_nan() {
        json!("NaN")
    } else if x > 0.0 {
        json!("inf")
    } else {
        json!("-inf")
    }
}

fn nums(xs: &[f64]) -> Value {
    Value::Array(xs.iter().map(|&x| num(x)).collect())
}

fn get<'a>(v: &'a Value, key: &str) -> Result<&'a Value, String> {
    v.get(key).ok_or_else(|| format!("missing `{key}`"))
}

fn as_f64(v: &Value, key: &str) -> Result<f64, String> {
    match v {
        Value::Number(n) => n.as_f64().ok_or_else(|| format!("`{key}`: not a number")),
        Value::String(s) if s == "NaN" => Ok(f64::NAN),
        Value::String(s) if s == "inf" => Ok(f64::INFINITY),
        Value::String(s) if s == "-inf" => Ok(f64::NEG_INFINITY),
        _ => Err(format!("`{key}`: not a number")),
    }
}

fn f(v: &Value, key: &str) -> Result<f64, String> {
    as_f64(get(v, key)?, key)
}

fn u(v: &Value, key: &str) -> Result<u64, String> {
    get(v, key)?
        .as_u64()
        .ok_or_else(|| format!("`{key}`: not an unsigned integer"))
}

fn small<T: TryFrom<u64>>(v: &Value, key: &str) -> Result<T, String> {
    T::try_from(u(v, key)?).map_err(|_| format!("`{key}`: out of range"))
}

fn fa<const N: usize>(v: &Value, key: &str) -> Result<[f64; N], String> {
    let a = get(v, key)?
        .as_array()
        .filter(|a| a.len() == N)
        .ok_or_else(|| format!("`{key}`: not an array of {N}"))?;
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(a) {
        *o = as_f64(x, key)?;
    }
    Ok(out)
}

fn points(v: &Value, key: &str) -> Result<[[f64; 2]; MAX_POINTS], String> {
    let a = get(v, key)?
        .as_array()
        .filter(|a| a.len() == MAX_POINTS)
        .ok_or_else(|| format!("`{key}`: not an array of {MAX_POINTS}"))?;
    let mut out = [[0.0; 2]; MAX_POINTS];
    for (o, p) in out.iter_mut().zip(a) {
        let p = p
            .as_array()
            .filter(|p| p.len() == 2)
            .ok_or_else(|| format!("`{key}`: a point is not [x, y]"))?;
        *o = [as_f64(&p[0], key)?, as_f64(&p[1], key)?];
    }
    Ok(out)
}

fn bytes<const N: usize>(v: &Value, key: &str) -> Result<[u8; N], String> {
    let a = get(v, key)?
        .as_array()
        .filter(|a| a.len() == N)
        .ok_or_else(|| format!("`{key}`: not an array of {N}"))?;
    let mut out = [0u8; N];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x
            .as_u64()
            .and_then(|b| u8::try_from(b).ok())
            .ok_or_else(|| format!("`{key}`: not a byte"))?;
    }
    Ok(out)
}

fn header_json(h: &Header) -> Value {
    json!({ "seq": h.seq, "stamp_ns": h.stamp_ns })
}

fn header_of(v: &Value) -> Result<Header, String> {
    let h = get(v, "header")?;
    Ok(Header {
        seq: u(h, "seq")?,
        stamp_ns: u(h, "stamp_ns")?,
    })
}

impl Recordable for FeatureFrame {
    const TOPIC: &'static str = TOPIC_FEATURES;
    const SCHEMA_NAME: &'static str = "vservo.FeatureFrame";
    fn schema() -> Vec<u8> {
        use Kind::*;
        schema(
            Self::SCHEMA_NAME,
            &[
                ("session_ns", U64),
                ("frame_seq", U64),
                ("robot_state_seq", U64),
                ("capture_ns", U64),
                ("detect_ns", U64),
                ("publish_ns", U64),
                ("normalized", Points),
                ("pixels", Points),
                ("valid", Bytes(MAX_POINTS)),
                ("point_count", U64),
                ("status", U64),
            ],
        )
    }
    fn header(&self) -> Header {
        self.header
    }
    fn to_json(&self) -> Value {
        let pts = |p: &[[f64; 2]; MAX_POINTS]| Value::Array(p.iter().map(|q| nums(q)).collect());
        json!({
            "header": header_json(&self.header), "session_ns": self.session_ns,
            "frame_seq": self.frame_seq, "robot_state_seq": self.robot_state_seq,
            "capture_ns": self.capture_ns, "detect_ns": self.detect_ns,
            "publish_ns": self.publish_ns, "normalized": pts(&self.normalized),
            "pixels": pts(&self.pixels), "valid": self.valid.to_vec(),
            "point_count": self.point_count, "status": self.status,
        })
    }
    fn from_json(v: &Value) -> Result<Self, String> {
        Ok(Self {
            header: header_of(v)?,
            session_ns: u(v, "session_ns")?,
            frame_seq: u(v, "frame_seq")?,
            robot_state_seq: u(v, "robot_state_seq")?,
            capture_ns: u(v, "capture_ns")?,
            detect_ns: u(v, "detect_ns")?,
            publish_ns: u(v, "publish_ns")?,
            normalized: points(v, "normalized")?,
            pixels: points(v, "pixels")?,
            valid: bytes(v, "valid")?,
            point_count: small(v, "point_count")?,
            status: small(v, "status")?,
            _pad: [0; 6],
        })
    }
}

impl Recordable for PoseCommand {
    const TOPIC: &'static str = TOPIC_COMMAND;
    const SCHEMA_NAME: &'static str = "vservo.PoseCommand";
    fn schema() -> Vec<u8> {
        use Kind::*;
        schema(
            Self::SCHEMA_NAME,
            &[
                ("session_ns", U64),
                ("frame_seq", U64),
                ("deadline_ns", U64),
                ("translation_m", F64s(3)),
                ("rotation_rad", F64s(3)),
                ("k", F64),
                ("lambda", F64),
                ("hold", U64),
            ],
        )
    }
    fn header(&self) -> Header {
        self.header
    }
    fn to_json(&self) -> Value {
        json!({
            "header": header_json(&self.header), "session_ns": self.session_ns,
            "frame_seq": self.frame_seq, "deadline_ns": self.deadline_ns,
            "translation_m": nums(&self.translation_m), "rotation_rad": nums(&self.rotation_rad),
            "k": num(self.k), "lambda": num(self.lambda), "hold": self.hold,
        })
    }
    fn from_json(v: &Value) -> Result<Self, String> {
        Ok(Self {
            header: header_of(v)?,
            session_ns: u(v, "session_ns")?,
            frame_seq: u(v, "frame_seq")?,
            deadline_ns: u(v, "deadline_ns")?,
            translation_m: fa(v, "translation_m")?,
            rotation_rad: fa(v, "rotation_rad")?,
            k: f(v, "k")?,
            lambda: f(v, "lambda")?,
            hold: small(v, "hold")?,
            _pad: [0; 7],
        })
    }
}

impl Recordable for RobotState {
    const TOPIC: &'static str = TOPIC_ROBOT_STATE;
    const SCHEMA_NAME: &'static str = "vservo.RobotState";
    fn schema() -> Vec<u8> {
        use Kind::*;
        schema(
            Self::SCHEMA_NAME,
            &[
                ("session_ns", U64),
                ("translation_m", F64s(3)),
                ("rotation_xyzw", F64s(4)),
                ("last_command_seq", U64),
                ("command_session_ns", U64),
                ("settled_ns", U64),
                ("executed", U64),
                ("rejected_deadline", U64),
                ("rejected_sequence", U64),
                ("rejected_limit", U64),
                ("rejected_invalid", U64),
                ("rejected_stale", U64),
                ("rejected_envelope", U64),
                ("rejected_faulted", U64),
                ("fault_latched", U64),
                ("executed_late", U64),
                ("executed_over_limit", U64),
                ("motion_state", U64),
            ],
        )
    }
    fn header(&self) -> Header {
        self.header
    }
    fn to_json(&self) -> Value {
        json!({
            "header": header_json(&self.header), "session_ns": self.session_ns,
            "translation_m": nums(&self.translation_m),
            "rotation_xyzw": nums(&self.rotation_xyzw),
            "last_command_seq": self.last_command_seq,
            "command_session_ns": self.command_session_ns, "settled_ns": self.settled_ns,
            "executed": self.executed, "rejected_deadline": self.rejected_deadline,
            "rejected_sequence": self.rejected_sequence, "rejected_limit": self.rejected_limit,
            "rejected_invalid": self.rejected_invalid, "rejected_stale": self.rejected_stale,
            "rejected_envelope": self.rejected_envelope,
            "rejected_faulted": self.rejected_faulted, "fault_latched": self.fault_latched,
            "executed_late": self.executed_late,
            "executed_over_limit": self.executed_over_limit, "motion_state": self.motion_state,
        })
    }
    fn from_json(v: &Value) -> Result<Self, String> {
        Ok(Self {
            header: header_of(v)?,
            session_ns: u(v, "session_ns")?,
            translation_m: fa(v, "translation_m")?,
            rotation_xyzw: fa(v, "rotation_xyzw")?,
            last_command_seq: u(v, "last_command_seq")?,
            command_session_ns: u(v, "command_session_ns")?,
            settled_ns: u(v, "settled_ns")?,
            executed: small(v, "executed")?,
            rejected_deadline: small(v, "rejected_deadline")?,
            rejected_sequence: small(v, "rejected_sequence")?,
            rejected_limit: small(v, "rejected_limit")?,
            rejected_invalid: small(v, "rejected_invalid")?,
            // Absent in recordings made before these counters existed.
            rejected_stale: small(v, "rejected_stale").unwrap_or(0),
            rejected_envelope: small(v, "rejected_envelope").unwrap_or(0),
            rejected_faulted: small(v, "rejected_faulted").unwrap_or(0),
            fault_latched: small(v, "fault_latched").unwrap_or(0),
            executed_late: small(v, "executed_late")?,
            executed_over_limit: small(v, "executed_over_limit")?,
            motion_state: small(v, "motion_state")?,
            ..Default::default()
        })
    }
}

impl Recordable for ControllerStatus {
    const TOPIC: &'static str = TOPIC_CONTROLLER_STATUS;
    const SCHEMA_NAME: &'static str = "vservo.ControllerStatus";
    fn schema() -> Vec<u8> {
        use Kind::*;
        let mut fields = vec![
            ("session_ns", U64),
            ("step", U64),
            ("frame_seq", U64),
            ("command_seq", U64),
            ("feature_error", F64),
            ("lambda", F64),
            ("k", F64),
            ("translation_m", F64s(3)),
            ("rotation_rad", F64s(3)),
            ("mean_depth_m", F64),
        ];
        fields.extend(STATUS_U64.iter().map(|n| (*n, U64)));
        schema(Self::SCHEMA_NAME, &fields)
    }
    fn header(&self) -> Header {
        self.header
    }
    fn to_json(&self) -> Value {
        let s = self;
        let ints: [u64; 22] = [
            s.compute_ns,
            s.period_ns,
            s.deadline_misses.into(),
            s.period_misses.into(),
            s.monitor_violations.into(),
            s.frame_age_violations.into(),
            s.law_errors.into(),
            s.holds.into(),
            s.rejected_non_finite.into(),
            s.rejected_too_few_points.into(),
            s.rejected_sequence.into(),
            s.rejected_stamp.into(),
            s.rejected_malformed.into(),
            s.rejected_duplicate.into(),
            s.rejected_out_of_range.into(),
            s.robot_state_age_holds.into(),
            s.state.into(),
            s.mode.into(),
            s.limit_bound.into(),
            s.features_in_view.into(),
            s.step,
            s.command_seq,
        ];
        let mut m = Map::new();
        m.insert("header".into(), header_json(&s.header));
        m.insert("session_ns".into(), json!(s.session_ns));
        m.insert("frame_seq".into(), json!(s.frame_seq));
        m.insert("feature_error".into(), num(s.feature_error));
        m.insert("lambda".into(), num(s.lambda));
        m.insert("k".into(), num(s.k));
        m.insert("translation_m".into(), nums(&s.translation_m));
        m.insert("rotation_rad".into(), nums(&s.rotation_rad));
        m.insert("mean_depth_m".into(), num(s.mean_depth_m));
        for (name, v) in STATUS_U64
            .iter()
            .chain(["step", "command_seq"].iter())
            .zip(ints)
        {
            m.insert((*name).into(), json!(v));
        }
        Value::Object(m)
    }
    /// Only what replay needs: the header and the controller's session.
    fn from_json(v: &Value) -> Result<Self, String> {
        Ok(Self {
            header: header_of(v)?,
            session_ns: u(v, "session_ns")?,
            ..Default::default()
        })
    }
}

/// ControllerStatus's integer fields after `mean_depth_m`, in wire order.
const STATUS_U64: [&str; 20] = [
    "compute_ns",
    "period_ns",
    "deadline_misses",
    "period_misses",
    "monitor_violations",
    "frame_age_violations",
    "law_errors",
    "holds",
    "rejected_non_finite",
    "rejected_too_few_points",
    "rejected_sequence",
    "rejected_stamp",
    "rejected_malformed",
    "rejected_duplicate",
    "rejected_out_of_range",
    "robot_state_age_holds",
    "state",
    "mode",
    "limit_bound",
    "features_in_view",
];

/// One recorded message (by value: a recording is read once, and replay copies each message).
#[derive(Debug, Clone, Copy)]
#[allow(clippy::large_enum_variant)]
pub enum Recorded {
    Frame(FeatureFrame),
    Command(PoseCommand),
    State(RobotState),
    Status(ControllerStatus),
}

/// A message with its MCAP log time (the publisher's `header.stamp_ns`).
#[derive(Debug, Clone, Copy)]
pub struct Entry {
    pub log_time: u64,
    pub msg: Recorded,
}

/// Reads every message of a recording, in file order. Unknown topics are skipped.
pub fn read(path: &Path) -> Result<Vec<Entry>, RecordingError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| RecordingError::Io {
        path: p.clone(),
        reason: e.to_string(),
    })?;
    let stream = mcap::MessageStream::new(&bytes).map_err(|e| RecordingError::Mcap {
        path: p.clone(),
        reason: e.to_string(),
    })?;
    let mut out = Vec::new();
    for m in stream {
        let m = m.map_err(|e| RecordingError::Mcap {
            path: p.clone(),
            reason: e.to_string(),
        })?;
        let topic = m.channel.topic.as_str();
        let decode_err = |reason: String| RecordingError::Decode {
            topic: topic.to_owned(),
            sequence: m.sequence,
            reason,
        };
        let v: Value = serde_json::from_slice(&m.data).map_err(|e| decode_err(e.to_string()))?;
        let msg = match topic {
            TOPIC_FEATURES => Recorded::Frame(FeatureFrame::from_json(&v).map_err(decode_err)?),
            TOPIC_COMMAND => Recorded::Command(PoseCommand::from_json(&v).map_err(decode_err)?),
            TOPIC_ROBOT_STATE => Recorded::State(RobotState::from_json(&v).map_err(decode_err)?),
            TOPIC_CONTROLLER_STATUS => {
                Recorded::Status(ControllerStatus::from_json(&v).map_err(decode_err)?)
            }
            _ => continue,
        };
        out.push(Entry {
            log_time: m.log_time,
            msg,
        });
    }
    Ok(out)
}

/// Channel metadata: the iceoryx2 service and type a channel was recorded from.
pub fn channel_metadata(service: &str, type_name: &str) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("iceoryx2_service".to_owned(), service.to_owned()),
        ("type".to_owned(), type_name.to_owned()),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip<T: Recordable + PartialEq + core::fmt::Debug>(x: T) {
        let text = x.to_json().to_string();
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(T::from_json(&v).unwrap(), x);
        let _: Value = serde_json::from_slice(&T::schema()).unwrap();
    }

    #[test]
    fn messages_roundtrip_bit_exactly() {
        let mut f = FeatureFrame {
            header: Header {
                seq: 3,
                stamp_ns: 99,
            },
            point_count: 4,
            status: 1,
            ..Default::default()
        };
        f.normalized[0] = [0.1 + 0.2, -1.0 / 3.0];
        f.pixels[1] = [f64::INFINITY, f64::NEG_INFINITY];
        f.valid[2] = 1;
        let text = f.to_json().to_string();
        let back = FeatureFrame::from_json(&serde_json::from_str(&text).unwrap()).unwrap();
        assert_eq!(back.normalized[0][0].to_bits(), (0.1f64 + 0.2).to_bits());
        assert_eq!(back.pixels[1], [f64::INFINITY, f64::NEG_INFINITY]);
        roundtrip(f);
        let mut nan = f;
        nan.normalized[3][1] = f64::NAN;
        let back = FeatureFrame::from_json(&nan.to_json()).unwrap();
        assert!(back.normalized[3][1].is_nan());
        roundtrip(PoseCommand {
            translation_m: [1e-17, -1.0 / 7.0, 5.0],
            k: 2.516_123_456_789,
            lambda: 0.2384,
            hold: 1,
            ..Default::default()
        });
        roundtrip(RobotState {
            rotation_xyzw: [0.1, 0.2, 0.3, 0.9],
            executed: 7,
            motion_state: 2,
            ..Default::default()
        });
        assert!(ControllerStatus::from_json(&ControllerStatus::default().to_json()).is_ok());
    }
}
