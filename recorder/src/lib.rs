//! vservo recordings: the four streams (FeatureFrame, PoseCommand, RobotState,
//! ControllerStatus) as MCAP channels with JSON messages and a JSON schema per channel, which
//! Foxglove opens. Every field of every message is kept, so a recording can be played back
//! into the services exactly (`vs-replay`). The message types are `ipc_types`'s; this crate
//! maps them to and from JSON with one serde type each (`*Def`, serde's remote derive), which
//! both writes and reads, and makes each channel's schema.
//!
//! Floats are JSON numbers (shortest round-trip form; parsed back bit-identically), except
//! non-finite values, which JSON cannot represent: `"NaN"`, `"inf"`, `"-inf"` (a hostile
//! frame is recorded as it was received).

use std::collections::BTreeMap;
use std::path::Path;

use ipc_types::{ControllerStatus, FeatureFrame, Header, MAX_POINTS, PoseCommand, RobotState};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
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

/// The JSON schema of a message, made from its serialized default value, so it names exactly
/// the fields the message's serde type writes: unsigned integers, numbers (a string carries
/// NaN / inf / -inf), fixed-length arrays of them, and the header object.
fn schema_of(v: &Value) -> Value {
    match v {
        Value::Number(n) if n.is_f64() => json!({ "type": ["number", "string"] }),
        Value::Number(_) => json!({ "type": "integer", "minimum": 0 }),
        Value::Array(a) => {
            let items = a.first().map_or_else(|| json!({}), schema_of);
            json!({ "type": "array", "items": items, "minItems": a.len(), "maxItems": a.len() })
        }
        Value::Object(m) => {
            let props: Map<String, Value> =
                m.iter().map(|(k, v)| (k.clone(), schema_of(v))).collect();
            json!({ "type": "object", "properties": props })
        }
        _ => json!({}),
    }
}

/// One of the four messages, and its JSON form (one serde type per message, below).
pub trait Recordable: Sized + Copy + Default {
    const TOPIC: &'static str;
    const SCHEMA_NAME: &'static str;
    fn header(&self) -> Header;
    fn serialize_json<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error>;
    fn deserialize_json<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error>;

    /// The channel's JSON schema (Foxglove shows the fields with it).
    fn schema() -> Vec<u8> {
        let mut s = schema_of(&Self::default().to_json());
        s["$schema"] = json!("https://json-schema.org/draft/2020-12/schema");
        s["title"] = json!(Self::SCHEMA_NAME);
        s.to_string().into_bytes()
    }

    fn to_json(&self) -> Value {
        serde_json::to_value(AsJson(self)).expect("a message's fields are all numbers")
    }

    fn from_json(v: &Value) -> Result<Self, String> {
        Self::deserialize_json(v).map_err(|e| e.to_string())
    }

    /// A recorded message's bytes.
    fn decode(bytes: &[u8]) -> Result<Self, String> {
        let mut de = serde_json::Deserializer::from_slice(bytes);
        let m = Self::deserialize_json(&mut de).map_err(|e| e.to_string())?;
        de.end().map_err(|e| e.to_string())?;
        Ok(m)
    }
}

/// A message as its serde type sees it.
struct AsJson<'a, T>(&'a T);

impl<T: Recordable> Serialize for AsJson<'_, T> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.0.serialize_json(s)
    }
}

/// An f64 as a JSON number, or `"NaN"`, `"inf"`, `"-inf"`.
#[derive(Clone, Copy, Serialize, Deserialize)]
#[serde(transparent)]
struct Num(#[serde(with = "num")] f64);

mod num {
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub fn serialize<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
        match *x {
            x if x.is_finite() => s.serialize_f64(x),
            x if x.is_nan() => s.serialize_str("NaN"),
            x if x > 0.0 => s.serialize_str("inf"),
            _ => s.serialize_str("-inf"),
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Repr<'a> {
        Number(f64),
        Text(&'a str),
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        match Repr::deserialize(d)? {
            Repr::Number(x) => Ok(x),
            Repr::Text("NaN") => Ok(f64::NAN),
            Repr::Text("inf") => Ok(f64::INFINITY),
            Repr::Text("-inf") => Ok(f64::NEG_INFINITY),
            Repr::Text(t) => Err(D::Error::custom(format!("not a number: {t:?}"))),
        }
    }
}

/// `[f64; N]` of [`Num`]s.
mod nums {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    use super::Num;

    pub fn serialize<S: Serializer, const N: usize>(x: &[f64; N], s: S) -> Result<S::Ok, S::Error> {
        x.map(Num).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        d: D,
    ) -> Result<[f64; N], D::Error> {
        let v = Vec::<Num>::deserialize(d)?;
        let n = v.len();
        let a: [Num; N] = v.try_into().map_err(|_| {
            serde::de::Error::invalid_length(n, &format!("an array of {N}").as_str())
        })?;
        Ok(a.map(|x| x.0))
    }
}

/// `[[f64; 2]; MAX_POINTS]` of [`Num`]s.
mod points {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    use super::{MAX_POINTS, Num};

    pub fn serialize<S: Serializer>(p: &[[f64; 2]; MAX_POINTS], s: S) -> Result<S::Ok, S::Error> {
        p.map(|q| q.map(Num)).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> Result<[[f64; 2]; MAX_POINTS], D::Error> {
        let v = Vec::<[Num; 2]>::deserialize(d)?;
        let n = v.len();
        let a: [[Num; 2]; MAX_POINTS] = v.try_into().map_err(|_| {
            serde::de::Error::invalid_length(n, &format!("{MAX_POINTS} points").as_str())
        })?;
        Ok(a.map(|q| q.map(|x| x.0)))
    }
}

#[derive(Serialize, Deserialize)]
#[serde(remote = "Header")]
struct HeaderDef {
    seq: u64,
    stamp_ns: u64,
}

#[derive(Serialize, Deserialize)]
#[serde(remote = "FeatureFrame")]
struct FeatureFrameDef {
    #[serde(with = "HeaderDef")]
    header: Header,
    session_ns: u64,
    frame_seq: u64,
    robot_state_seq: u64,
    capture_ns: u64,
    detect_ns: u64,
    publish_ns: u64,
    #[serde(with = "points")]
    normalized: [[f64; 2]; MAX_POINTS],
    #[serde(with = "points")]
    pixels: [[f64; 2]; MAX_POINTS],
    valid: [u8; MAX_POINTS],
    point_count: u8,
    status: u8,
    #[serde(skip)]
    _pad: [u8; 6],
}

#[derive(Serialize, Deserialize)]
#[serde(remote = "PoseCommand")]
struct PoseCommandDef {
    #[serde(with = "HeaderDef")]
    header: Header,
    session_ns: u64,
    frame_seq: u64,
    deadline_ns: u64,
    #[serde(with = "nums")]
    translation_m: [f64; 3],
    #[serde(with = "nums")]
    rotation_rad: [f64; 3],
    #[serde(with = "num")]
    k: f64,
    #[serde(with = "num")]
    lambda: f64,
    hold: u8,
    #[serde(skip)]
    _pad: [u8; 7],
}

#[derive(Serialize, Deserialize)]
#[serde(remote = "RobotState")]
struct RobotStateDef {
    #[serde(with = "HeaderDef")]
    header: Header,
    session_ns: u64,
    #[serde(with = "nums")]
    translation_m: [f64; 3],
    #[serde(with = "nums")]
    rotation_xyzw: [f64; 4],
    last_command_seq: u64,
    command_session_ns: u64,
    settled_ns: u64,
    executed: u32,
    rejected_deadline: u32,
    rejected_sequence: u32,
    rejected_limit: u32,
    rejected_invalid: u32,
    // Absent in recordings made before these counters existed.
    #[serde(default)]
    rejected_stale: u32,
    #[serde(default)]
    rejected_envelope: u32,
    #[serde(default)]
    rejected_faulted: u32,
    executed_late: u32,
    executed_over_limit: u32,
    motion_state: u8,
    #[serde(default)]
    fault_latched: u8,
    #[serde(skip)]
    _pad: [u8; 6],
}

#[derive(Serialize, Deserialize)]
#[serde(remote = "ControllerStatus")]
struct ControllerStatusDef {
    #[serde(with = "HeaderDef")]
    header: Header,
    session_ns: u64,
    step: u64,
    frame_seq: u64,
    command_seq: u64,
    #[serde(with = "num")]
    feature_error: f64,
    #[serde(with = "num")]
    lambda: f64,
    #[serde(with = "num")]
    k: f64,
    #[serde(with = "nums")]
    translation_m: [f64; 3],
    #[serde(with = "nums")]
    rotation_rad: [f64; 3],
    #[serde(with = "num")]
    mean_depth_m: f64,
    compute_ns: u64,
    period_ns: u64,
    deadline_misses: u32,
    period_misses: u32,
    monitor_violations: u32,
    frame_age_violations: u32,
    law_errors: u32,
    holds: u32,
    rejected_non_finite: u32,
    rejected_too_few_points: u32,
    rejected_sequence: u32,
    rejected_stamp: u32,
    rejected_malformed: u32,
    rejected_duplicate: u32,
    rejected_out_of_range: u32,
    state: u8,
    mode: u8,
    limit_bound: u8,
    features_in_view: u8,
}

macro_rules! recordable {
    ($t:ty, $def:ident, $topic:expr, $name:literal) => {
        impl Recordable for $t {
            const TOPIC: &'static str = $topic;
            const SCHEMA_NAME: &'static str = $name;
            fn header(&self) -> Header {
                self.header
            }
            fn serialize_json<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                $def::serialize(self, s)
            }
            fn deserialize_json<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                $def::deserialize(d)
            }
        }
    };
}

recordable!(
    FeatureFrame,
    FeatureFrameDef,
    TOPIC_FEATURES,
    "vservo.FeatureFrame"
);
recordable!(
    PoseCommand,
    PoseCommandDef,
    TOPIC_COMMAND,
    "vservo.PoseCommand"
);
recordable!(
    RobotState,
    RobotStateDef,
    TOPIC_ROBOT_STATE,
    "vservo.RobotState"
);
recordable!(
    ControllerStatus,
    ControllerStatusDef,
    TOPIC_CONTROLLER_STATUS,
    "vservo.ControllerStatus"
);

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
        let data = &m.data;
        let msg = match topic {
            TOPIC_FEATURES => Recorded::Frame(FeatureFrame::decode(data).map_err(decode_err)?),
            TOPIC_COMMAND => Recorded::Command(PoseCommand::decode(data).map_err(decode_err)?),
            TOPIC_ROBOT_STATE => Recorded::State(RobotState::decode(data).map_err(decode_err)?),
            TOPIC_CONTROLLER_STATUS => {
                Recorded::Status(ControllerStatus::decode(data).map_err(decode_err)?)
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
        assert_eq!(T::decode(text.as_bytes()).unwrap(), x);
        // The schema names every field the message writes, and only those.
        let schema: Value = serde_json::from_slice(&T::schema()).unwrap();
        assert_eq!(schema["title"], T::SCHEMA_NAME);
        let keys = |m: &Value| -> Vec<String> {
            m.as_object().unwrap().keys().cloned().collect::<Vec<_>>()
        };
        assert_eq!(keys(&schema["properties"]), keys(&x.to_json()));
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
        let back = FeatureFrame::decode(text.as_bytes()).unwrap();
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
            rejected_envelope: 2,
            fault_latched: 1,
            motion_state: 2,
            ..Default::default()
        });
        roundtrip(ControllerStatus {
            session_ns: 11,
            step: 4,
            feature_error: f64::NEG_INFINITY,
            translation_m: [0.01, -0.02, 0.03],
            rejected_out_of_range: 5,
            features_in_view: 4,
            state: 3,
            ..Default::default()
        });
    }

    #[test]
    fn the_documented_json_form_and_a_wrong_field_is_an_error() {
        let c = PoseCommand {
            k: f64::INFINITY,
            hold: 1,
            ..Default::default()
        };
        let v = c.to_json();
        assert_eq!(v["k"], "inf");
        assert_eq!(v["hold"], 1);
        assert_eq!(v["header"]["stamp_ns"], 0);
        assert!(v.get("_pad").is_none());
        let schema: Value = serde_json::from_slice(&PoseCommand::schema()).unwrap();
        assert_eq!(
            schema["properties"]["k"]["type"],
            json!(["number", "string"])
        );
        assert_eq!(schema["properties"]["translation_m"]["maxItems"], 3);
        assert_eq!(schema["properties"]["hold"]["type"], "integer");
        let frame: Value = serde_json::from_slice(&FeatureFrame::schema()).unwrap();
        assert_eq!(frame["properties"]["normalized"]["minItems"], MAX_POINTS);
        assert_eq!(frame["properties"]["normalized"]["items"]["maxItems"], 2);

        let renamed = v.to_string().replace("\"lambda\"", "\"gain\"");
        let e = PoseCommand::decode(renamed.as_bytes()).unwrap_err();
        assert!(e.contains("lambda"), "{e}");
        let mut bad = v.clone();
        bad["hold"] = json!(256);
        assert!(PoseCommand::from_json(&bad).is_err(), "a u8 out of range");
        bad["hold"] = json!("x");
        assert!(PoseCommand::from_json(&bad).is_err());
        // A RobotState recorded before the later counters existed still reads.
        let mut old = RobotState::default().to_json();
        for k in [
            "rejected_stale",
            "rejected_envelope",
            "rejected_faulted",
            "fault_latched",
        ] {
            old.as_object_mut().unwrap().remove(k);
        }
        assert_eq!(RobotState::from_json(&old).unwrap(), RobotState::default());
    }
}
