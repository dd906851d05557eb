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
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use std::collections::BTreeMap;
use std::path::Path;

use ipc_types::{ControllerStatus, FeatureFrame, Header, MAX_POINTS, PoseCommand, RobotState};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::{Value, json};

pub mod form;
pub mod replay;
pub mod wellknown;
pub mod writer;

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

/// One of the four messages, and its JSON form (one serde type per message, below).
pub trait Recordable: Sized + Copy + Default {
    const TOPIC: &'static str;
    const SCHEMA_NAME: &'static str;
    fn header(&self) -> Header;
    fn serialize_json<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error>;
    fn deserialize_json<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error>;
    /// The serde value of the default message, made once: the template of [`form`].
    fn template() -> &'static Value;

    /// The channel's JSON schema (Foxglove shows the fields with it): [`form::schema_of`].
    fn schema() -> Vec<u8> {
        let mut s = form::schema_of(Self::template());
        s["$schema"] = json!("https://json-schema.org/draft/2020-12/schema");
        s["title"] = json!(Self::SCHEMA_NAME);
        s.to_string().into_bytes()
    }

    /// The message as its serde type writes it (float arrays, non-finite floats as strings).
    #[allow(
        clippy::expect_used,
        reason = "serializing numbers into a Value cannot fail"
    )]
    fn serde_value(&self) -> Value {
        serde_json::to_value(AsJson(self)).expect("a message's fields are all numbers")
    }

    /// The message as recorded: the Foxglove form ([`form`]).
    fn to_json(&self) -> Value {
        form::to_form(self.serde_value(), Self::template())
    }

    /// A recorded message (the Foxglove form, or the older one).
    fn from_json(v: &Value) -> Result<Self, String> {
        let v = form::from_form(v, Self::template())?;
        Self::deserialize_json(&v).map_err(|e| e.to_string())
    }

    /// A recorded message's bytes.
    fn decode(bytes: &[u8]) -> Result<Self, String> {
        let v: Value = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
        Self::from_json(&v)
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

    #[allow(
        clippy::trivially_copy_pass_by_ref,
        reason = "serde's `with` passes a reference"
    )]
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

    type Points<T> = [[T; 2]; MAX_POINTS];

    pub fn serialize<S: Serializer>(p: &Points<f64>, s: S) -> Result<S::Ok, S::Error> {
        p.map(|q| q.map(Num)).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Points<f64>, D::Error> {
        Points::<Num>::deserialize(d).map(|p| p.map(|q| q.map(|x| x.0)))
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
    // Absent in recordings made before ControllerStatus.v3.
    #[serde(default)]
    robot_state_age_holds: u32,
    state: u8,
    mode: u8,
    limit_bound: u8,
    features_in_view: u8,
    #[serde(skip)]
    _pad: [u8; 4],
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
            fn template() -> &'static Value {
                static T: std::sync::OnceLock<Value> = std::sync::OnceLock::new();
                T.get_or_init(|| Self::default().serde_value())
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

/// A message with its times.
#[derive(Debug, Clone, Copy)]
pub struct Entry {
    /// When it was published: the publisher's `header.stamp_ns` (CLOCK_MONOTONIC; MCAP
    /// `publish_time`). Replay paces and moves stamps by it.
    pub log_time: u64,
    pub msg: Recorded,
}

/// A recording as read: its messages, and why reading stopped early if it did.
#[derive(Debug, Clone)]
pub struct Recording {
    pub entries: Vec<Entry>,
    /// The file ends before its end (a recorder killed, a disk full, a copy cut short): the
    /// messages up to its last complete chunk were read. The reason, as the reader gave it.
    pub truncated: Option<String>,
}

/// The error of an I/O failure on `path`.
fn io_error(path: &Path) -> impl Fn(std::io::Error) -> RecordingError + Copy + '_ {
    move |e| RecordingError::Io {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// The error of an MCAP failure on `path`.
fn mcap_error(path: &Path) -> impl Fn(mcap::McapError) -> RecordingError + Copy + '_ {
    move |e| RecordingError::Mcap {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// The reader of every recording: in file order, chunk CRCs checked before a chunk's messages
/// are taken (so a torn chunk yields nothing), and no summary needed (it is not read).
fn reader(
    path: &Path,
) -> Result<mcap::io::MessageReader<std::io::BufReader<std::fs::File>>, RecordingError> {
    let file = std::fs::File::open(path).map_err(io_error(path))?;
    Ok(mcap::io::MessageReader::new_with_options(
        std::io::BufReader::new(file),
        mcap::sans_io::LinearReaderOptions::default().with_prevalidate_chunk_crcs(true),
    ))
}

/// Reading `path` stopped at `e`: a file that starts as MCAP and is cut short (ends mid-record,
/// or without its footer) is a truncation; anything else (a bad CRC, a malformed record, not
/// MCAP at all) an error.
fn truncation(path: &Path, e: mcap::McapError) -> Result<String, String> {
    let starts_as_mcap = || {
        let mut magic = [0u8; 8];
        std::fs::File::open(path)
            .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic))
            .is_ok_and(|()| magic[..] == *mcap::MAGIC)
    };
    match e {
        mcap::McapError::UnexpectedEof if starts_as_mcap() => Ok(e.to_string()),
        other => Err(other.to_string()),
    }
}

/// Reads every vservo message of a recording, in file order (the well-known and unknown
/// topics are skipped). A truncated file is read up to its last complete chunk
/// ([`Recording::truncated`] says so); a file that is not a readable MCAP file, or is damaged
/// other than by truncation, is an error.
pub fn read_recording(path: &Path) -> Result<Recording, RecordingError> {
    let p = path.display().to_string();
    let mut entries = Vec::new();
    let mut truncated = None;
    for m in reader(path)? {
        let m = match m {
            Ok(m) => m,
            Err(e) => match truncation(path, e) {
                Ok(reason) => {
                    truncated = Some(reason);
                    break;
                }
                Err(reason) => return Err(RecordingError::Mcap { path: p, reason }),
            },
        };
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
        entries.push(Entry {
            log_time: m.publish_time,
            msg,
        });
    }
    Ok(Recording { entries, truncated })
}

/// [`read_recording`]'s messages (a truncation is logged as a warning).
pub fn read(path: &Path) -> Result<Vec<Entry>, RecordingError> {
    let r = read_recording(path)?;
    if let Some(reason) = &r.truncated {
        tracing::warn!(
            path = %path.display(),
            messages = r.entries.len(),
            "truncated recording, read up to its last complete chunk: {reason}"
        );
    }
    Ok(r.entries)
}

/// Messages per topic, every topic (a truncated file up to its last complete chunk).
pub fn topic_counts(path: &Path) -> Result<BTreeMap<String, u64>, RecordingError> {
    let mut out = BTreeMap::new();
    for m in reader(path)? {
        match m {
            Ok(m) => *out.entry(m.channel.topic.clone()).or_insert(0) += 1,
            Err(e) => match truncation(path, e) {
                Ok(_) => break,
                Err(reason) => {
                    return Err(RecordingError::Mcap {
                        path: path.display().to_string(),
                        reason,
                    });
                }
            },
        }
    }
    Ok(out)
}

/// What [`recover`] salvaged.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recovered {
    /// Messages copied (every topic).
    pub messages: u64,
    /// Why the input ended early (`None`: it was complete).
    pub truncated: Option<String>,
}

/// Rewrites the recording `input` (possibly truncated, without summary or footer) into a
/// complete MCAP file `out`: every message up to the input's last complete chunk, on every
/// topic, with its schema and channel, then a summary and footer. Damage other than a
/// truncation is an error, as for [`read_recording`].
pub fn recover(input: &Path, out: &Path) -> Result<Recovered, RecordingError> {
    let out_err = mcap_error(out);
    let file = std::fs::File::create(out).map_err(io_error(out))?;
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .profile("")
        .create(std::io::BufWriter::new(file))
        .map_err(out_err)?;
    let mut messages = 0;
    let mut truncated = None;
    for m in reader(input)? {
        match m {
            Ok(m) => {
                w.write(&m).map_err(out_err)?;
                messages += 1;
            }
            Err(e) => match truncation(input, e) {
                Ok(reason) => {
                    truncated = Some(reason);
                    break;
                }
                Err(reason) => {
                    return Err(RecordingError::Mcap {
                        path: input.display().to_string(),
                        reason,
                    });
                }
            },
        }
    }
    w.finish().map_err(out_err)?;
    Ok(Recovered {
        messages,
        truncated,
    })
}

/// Channel metadata: the iceoryx2 service and type a channel was recorded from.
pub fn channel_metadata(service: &str, type_name: &str) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("iceoryx2_service".to_owned(), service.to_owned()),
        ("type".to_owned(), type_name.to_owned()),
    ])
}

/// Declares `T`'s schema and channel in `w`, recorded from the iceoryx2 service `service`;
/// returns the channel id.
#[allow(unsafe_code, reason = "iceoryx2's type_name is an unsafe trait method")]
pub fn add_channel<T, W>(w: &mut mcap::Writer<W>, service: &str) -> mcap::McapResult<u16>
where
    T: Recordable + ipc_types::ipc::Message,
    W: std::io::Write + std::io::Seek,
{
    let schema = w.add_schema(T::SCHEMA_NAME, SCHEMA_ENCODING, &T::schema())?;
    // SAFETY: type_name only returns the pinned type name string.
    let type_name = unsafe { <T as ipc_types::iceoryx2::prelude::ZeroCopySend>::type_name() };
    w.add_channel(
        schema,
        T::TOPIC,
        MESSAGE_ENCODING,
        &channel_metadata(service, type_name),
    )
}

/// Writes `entries` as a recording, as vs-record does (the vservo channels and the well-known
/// ones derived from them, [`writer::RecordingWriter`]): for recordings made by a program
/// rather than from a running system.
pub fn write(path: &Path, entries: &[Entry]) -> Result<(), RecordingError> {
    write_with(path, entries, writer::Options::default())
}

/// [`write`] with writer options (overlay, chunk interval, clock offset).
pub fn write_with(
    path: &Path,
    entries: &[Entry],
    opts: writer::Options,
) -> Result<(), RecordingError> {
    let mcap_err = mcap_error(path);
    let file = std::fs::File::create(path).map_err(io_error(path))?;
    let mut w =
        writer::RecordingWriter::new(std::io::BufWriter::new(file), opts).map_err(mcap_err)?;
    for e in entries {
        // Chunks by size only: a program's recording has no recorder clock.
        w.write(&e.msg, e.log_time, 0).map_err(mcap_err)?;
    }
    w.finish().map_err(mcap_err)?;
    Ok(())
}

/// `t` moved by `offset` ns (0 stays 0: "never"), at least 1.
fn shift(t: u64, offset: i128) -> u64 {
    if t == 0 {
        return 0;
    }
    u64::try_from((i128::from(t) + offset).max(1)).unwrap_or(u64::MAX)
}

/// Moves recorded messages onto this boot's CLOCK_MONOTONIC for replay. A recording may come
/// from a machine up for longer than this one (stamps and sessions later than now, which a
/// controller refuses as lies) or shorter.
///
/// - Stamps (`header.stamp_ns`, capture, detect, publish, settled) move by `now − log_time`
///   of their message, so ages and spacing hold as recorded.
/// - Sessions (`session_ns`, `command_session_ns`) move by one offset for the whole replay, so
///   a daemon's session stays one session and a later session stays later; it puts the newest
///   session (or the first message, if later) at the replay's start, so no session is ever
///   in the future of a message that carries it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Retime {
    session_offset: i128,
}

impl Retime {
    /// For playing `play`, in order, from `now_ns` on.
    pub fn new(play: &[Entry], now_ns: u64) -> Self {
        let first = play.first().map_or(0, |e| e.log_time);
        let newest = play
            .iter()
            .map(|e| match e.msg {
                Recorded::Frame(f) => f.session_ns,
                Recorded::State(s) => s.session_ns.max(s.command_session_ns),
                Recorded::Command(c) => c.session_ns,
                Recorded::Status(s) => s.session_ns,
            })
            .max()
            .unwrap_or(0);
        Self {
            session_offset: i128::from(now_ns) - i128::from(first.max(newest)),
        }
    }

    /// A recorded session as replayed.
    pub fn session(&self, recorded_ns: u64) -> u64 {
        shift(recorded_ns, self.session_offset)
    }

    /// `e`'s message as sent at `now_ns`. Commands and statuses are not replayed: unchanged.
    pub fn apply(&self, e: &Entry, now_ns: u64) -> Recorded {
        let offset = i128::from(now_ns) - i128::from(e.log_time);
        match e.msg {
            Recorded::Frame(mut f) => {
                f.header.stamp_ns = shift(f.header.stamp_ns, offset);
                f.capture_ns = shift(f.capture_ns, offset);
                f.detect_ns = shift(f.detect_ns, offset);
                f.publish_ns = shift(f.publish_ns, offset);
                f.session_ns = self.session(f.session_ns);
                Recorded::Frame(f)
            }
            Recorded::State(mut s) => {
                s.header.stamp_ns = shift(s.header.stamp_ns, offset);
                s.settled_ns = shift(s.settled_ns, offset);
                s.session_ns = self.session(s.session_ns);
                s.command_session_ns = self.session(s.command_session_ns);
                Recorded::State(s)
            }
            other => other,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip<T: Recordable + PartialEq + core::fmt::Debug>(x: T) {
        let text = x.to_json().to_string();
        assert_eq!(T::decode(text.as_bytes()).unwrap(), x);
        // The schema names every field the message writes (a non-finite float is left out),
        // and only those.
        let schema: Value = serde_json::from_slice(&T::schema()).unwrap();
        assert_eq!(schema["title"], T::SCHEMA_NAME);
        let keys = |m: &Value| -> Vec<String> {
            m.as_object().unwrap().keys().cloned().collect::<Vec<_>>()
        };
        assert_eq!(keys(&schema["properties"]), keys(&T::default().to_json()));
        let written = keys(&x.to_json());
        assert!(
            written
                .iter()
                .all(|k| schema["properties"].get(k).is_some())
        );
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
        // A non-finite float is left out and listed; the rest are plain numbers.
        assert!(v.get("k").is_none(), "{v}");
        assert_eq!(
            v["non_finite"],
            json!([{ "pointer": "/k", "value": "inf" }])
        );
        assert_eq!(v["lambda"], 0.0);
        assert_eq!(v["translation_m"], json!({ "x": 0.0, "y": 0.0, "z": 0.0 }));
        assert_eq!(v["hold"], 1);
        assert_eq!(v["header"]["stamp_ns"], 0);
        assert!(v.get("_pad").is_none());
        let schema: Value = serde_json::from_slice(&PoseCommand::schema()).unwrap();
        assert_eq!(schema["properties"]["k"]["type"], "number");
        assert_eq!(
            schema["properties"]["translation_m"]["properties"]["z"]["type"],
            "number"
        );
        assert_eq!(schema["properties"]["hold"]["type"], "integer");
        let frame: Value = serde_json::from_slice(&FeatureFrame::schema()).unwrap();
        assert_eq!(frame["properties"]["normalized"]["minItems"], MAX_POINTS);
        assert_eq!(
            frame["properties"]["normalized"]["items"]["properties"]["y"]["type"],
            "number"
        );
        // A NaN inside a point: left out of that point, back in place on reading.
        let mut f = FeatureFrame::default();
        f.normalized[3][1] = f64::NAN;
        let fv = f.to_json();
        assert_eq!(fv["normalized"][3], json!({ "x": 0.0 }));
        assert_eq!(fv["non_finite"][0]["pointer"], "/normalized/3/y");
        assert!(FeatureFrame::from_json(&fv).unwrap().normalized[3][1].is_nan());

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

    #[test]
    fn a_message_in_the_older_form_still_reads() {
        // Float arrays and non-finite strings in place, as recordings were written before the
        // Foxglove form.
        let c = PoseCommand {
            translation_m: [0.5, -1.0 / 3.0, 2.0],
            k: f64::INFINITY,
            lambda: 0.25,
            ..Default::default()
        };
        let old = c.serde_value();
        assert_eq!(old["translation_m"], json!([0.5, -1.0 / 3.0, 2.0]));
        assert_eq!(old["k"], "inf");
        let back = PoseCommand::from_json(&old).unwrap();
        assert_eq!(back.translation_m, c.translation_m);
        assert_eq!((back.k, back.lambda), (f64::INFINITY, 0.25));
        let mut f = FeatureFrame::default();
        f.pixels[1] = [12.5, f64::NEG_INFINITY];
        let back = FeatureFrame::from_json(&f.serde_value()).unwrap();
        assert_eq!(back.pixels[1], [12.5, f64::NEG_INFINITY]);
    }

    #[test]
    fn a_recording_from_a_longer_uptime_replays_with_nothing_in_the_future() {
        const DAY: u64 = 86_400_000_000_000;
        const MS: u64 = 1_000_000;
        // Recorded 10 days after that machine's boot; the camera restarted mid-way.
        let t0 = 10 * DAY;
        let (camera1, camera2, robot, controller) =
            (t0 - 60_000 * MS, t0 + 40 * MS, t0 - DAY, t0 - 5_000 * MS);
        let frame = |i: u64, session: u64| {
            let t = t0 + i * 20 * MS;
            Entry {
                log_time: t,
                msg: Recorded::Frame(FeatureFrame {
                    header: Header {
                        seq: i + 1,
                        stamp_ns: t,
                    },
                    session_ns: session,
                    capture_ns: t - 3 * MS,
                    detect_ns: t - MS,
                    publish_ns: t,
                    ..Default::default()
                }),
            }
        };
        let state = |i: u64| {
            let t = t0 + i * 20 * MS + 5 * MS;
            Entry {
                log_time: t,
                msg: Recorded::State(RobotState {
                    header: Header {
                        seq: i + 1,
                        stamp_ns: t,
                    },
                    session_ns: robot,
                    command_session_ns: controller,
                    settled_ns: t - 2 * MS,
                    ..Default::default()
                }),
            }
        };
        let play = vec![
            frame(0, camera1),
            state(0),
            frame(1, camera1),
            state(1),
            frame(2, camera2),
            frame(3, camera2),
        ];
        // This machine has been up for an hour; "fast" replay sends each message 1 ms apart.
        let now0 = 3_600_000 * MS;
        let r = Retime::new(&play, now0);
        let mut last_stamp = 0;
        let mut sessions = std::collections::BTreeMap::new();
        for (i, e) in play.iter().enumerate() {
            let now = now0 + i as u64 * MS;
            match r.apply(e, now) {
                Recorded::Frame(f) => {
                    assert!(
                        f.header.stamp_ns <= now && f.session_ns <= now,
                        "{f:?} at {now}"
                    );
                    assert!(f.capture_ns < f.detect_ns && f.detect_ns < f.publish_ns);
                    assert_eq!(f.publish_ns - f.capture_ns, 3 * MS, "ages as recorded");
                    assert!(f.header.stamp_ns > last_stamp);
                    last_stamp = f.header.stamp_ns;
                    sessions
                        .entry(("camera", f.header.seq > 2))
                        .or_insert(f.session_ns);
                    assert_eq!(
                        sessions[&("camera", f.header.seq > 2)],
                        f.session_ns,
                        "one session stays one"
                    );
                }
                Recorded::State(s) => {
                    assert!(s.header.stamp_ns <= now && s.session_ns <= now);
                    assert_eq!(s.header.stamp_ns - s.settled_ns, 2 * MS);
                    assert_eq!(s.session_ns, r.session(robot));
                    assert_eq!(s.command_session_ns, r.session(controller));
                }
                _ => unreachable!(),
            }
        }
        // The restarted camera's session is still the later one, by as much as recorded.
        assert_eq!(
            sessions[&("camera", true)] - sessions[&("camera", false)],
            camera2 - camera1
        );
        assert!(r.session(controller) < r.session(camera2));
    }
}
