//! Every channel of a recording opens in Foxglove/Lichtblick: its JSON schema is accepted by a
//! port of their JSON-schema importer (`parseJsonSchema` in `packages/mcap-support`, the code
//! that turns a `jsonschema` channel into plottable fields), the well-known channels carry
//! Foxglove's own schemas byte for byte (vendored from foxglove-sdk), and every message
//! validates against its channel's schema.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::collections::BTreeMap;

use ipc_types::{ControllerStatus, FeatureFrame, Header, PoseCommand, RobotState};
use recorder::wellknown::{self, Overlay};
use recorder::{Entry, Recorded, writer};
use serde_json::{Value, json};

/// A field as the importer defines it: name, type, array, complex (a nested type).
#[derive(Debug, Clone, PartialEq)]
struct Field {
    name: String,
    ty: String,
    is_array: bool,
    is_complex: bool,
}

/// The port of `parseJsonSchema(rootJsonSchema, rootTypeName)`: the datatypes it makes, or
/// the error it throws. Same cases, same order, same refusals: a root or nested schema must be
/// `"type": "object"` with `properties`; a field is `oneOf` of numeric `const`s, or one of
/// `boolean`, `string` (no `contentEncoding` or `base64`), `number`, `integer`, `object`,
/// `array`; array items are `boolean`, `string` (no `contentEncoding`), `number`, `integer` or
/// `object`. Anything else (a list of types, `null`, an array of arrays, no type) throws.
fn import(schema: &Value, type_name: &str) -> Result<BTreeMap<String, Vec<Field>>, String> {
    let mut datatypes = BTreeMap::new();
    add_fields(schema, type_name, &[], &mut datatypes)?;
    Ok(datatypes)
}

fn add_fields(
    schema: &Value,
    type_name: &str,
    key_path: &[String],
    out: &mut BTreeMap<String, Vec<Field>>,
) -> Result<(), String> {
    let f = |name: &str, ty: &str, is_array: bool, is_complex: bool| Field {
        name: name.to_owned(),
        ty: ty.to_owned(),
        is_array,
        is_complex,
    };
    if schema.get("type") != Some(&json!("object")) {
        return Err(format!(
            "Expected \"type\": \"object\" for schema {type_name}, got {:?}",
            schema.get("type")
        ));
    }
    // `Object.entries(schema.properties)` throws on undefined.
    let Some(props) = schema.get("properties").and_then(Value::as_object) else {
        return Err(format!("{type_name}: no properties"));
    };
    let mut fields = Vec::new();
    for (name, field) in props {
        // This field's key path, and the type name of its message if it is one.
        let field_path: Vec<String> = key_path.iter().chain([name]).cloned().collect();
        let path = || field_path.join(".");
        let nested = format!("{type_name}.{name}");
        if let Some(one_of) = field.get("oneOf").and_then(Value::as_array) {
            if one_of
                .iter()
                .all(|a| a.get("const").is_some_and(Value::is_number))
            {
                for a in one_of {
                    let title = a.get("title").and_then(Value::as_str).unwrap_or_default();
                    fields.push(f(title, "uint32", false, false));
                }
                fields.push(f(name, "uint32", false, false));
                continue;
            }
            return Err(format!(
                "Unsupported type for {}: oneOf alternatives must have number values",
                path()
            ));
        }
        match field.get("type").and_then(Value::as_str) {
            Some("boolean") => fields.push(f(name, "bool", false, false)),
            Some("string") => match field.get("contentEncoding").and_then(Value::as_str) {
                None if field.get("contentEncoding").is_none() => {
                    fields.push(f(name, "string", false, false));
                }
                Some("base64") => fields.push(f(name, "uint8", true, false)),
                _ => return Err(format!("Unsupported contentEncoding in {}", path())),
            },
            Some("number" | "integer") => fields.push(f(name, "float64", false, false)),
            Some("object") => {
                add_fields(field, &nested, &field_path, out)?;
                fields.push(f(name, &nested, false, true));
            }
            Some("array") => {
                // `fieldSchema.items.type` throws on undefined items.
                let Some(items) = field.get("items") else {
                    return Err(format!("{}: array without items", path()));
                };
                match items.get("type").and_then(Value::as_str) {
                    Some("boolean") => fields.push(f(name, "bool", true, false)),
                    Some("string") if items.get("contentEncoding").is_none() => {
                        fields.push(f(name, "string", true, false));
                    }
                    Some("number" | "integer") => fields.push(f(name, "float64", true, false)),
                    Some("object") => {
                        add_fields(items, &nested, &field_path, out)?;
                        fields.push(f(name, &nested, true, true));
                    }
                    _ => {
                        return Err(format!(
                            "Unsupported type {:?} for array item {}",
                            items.get("type"),
                            path()
                        ));
                    }
                }
            }
            _ => {
                return Err(format!(
                    "Unsupported type {:?} for {}",
                    field.get("type"),
                    path()
                ));
            }
        }
    }
    out.insert(type_name.to_owned(), fields);
    Ok(())
}

/// A JSON-schema validator for the keywords these schemas use (an unknown keyword fails the
/// test rather than being skipped).
fn validate(v: &Value, s: &Value, path: &str) -> Result<(), String> {
    let Some(s) = s.as_object() else {
        return Err(format!("{path}: schema is not an object"));
    };
    for k in s.keys() {
        let known = [
            "$schema",
            "$comment",
            "title",
            "description",
            "type",
            "properties",
            "required",
            "items",
            "minItems",
            "maxItems",
            "minimum",
            "maximum",
            "enum",
            "oneOf",
            "const",
            "contentEncoding",
        ];
        if !known.contains(&k.as_str()) {
            return Err(format!(
                "{path}: keyword {k} not supported by this validator"
            ));
        }
    }
    let bad = |what: &str| Err(format!("{path}: {what} (value {v})"));
    if let Some(t) = s.get("type") {
        let ok = match t.as_str() {
            Some("object") => v.is_object(),
            Some("array") => v.is_array(),
            Some("string") => v.is_string(),
            Some("number") => v.is_number(),
            Some("integer") => v.is_u64() || v.is_i64(),
            Some("boolean") => v.is_boolean(),
            _ => return bad(&format!("type {t} not supported")),
        };
        if !ok {
            return bad(&format!("not of type {t}"));
        }
    }
    if let Some(c) = s.get("const")
        && v != c
    {
        return bad(&format!("not the constant {c}"));
    }
    if let Some(e) = s.get("enum").and_then(Value::as_array)
        && !e.contains(v)
    {
        return bad("not in the enum");
    }
    if let Some(alts) = s.get("oneOf").and_then(Value::as_array) {
        let n = alts.iter().filter(|a| validate(v, a, path).is_ok()).count();
        if n != 1 {
            return bad(&format!("matches {n} oneOf alternatives"));
        }
    }
    if let Some(k) = v
        .as_f64()
        .and_then(|x| broken_bound(s, x, "minimum", "maximum"))
    {
        return bad(&format!("outside its {k}"));
    }
    if s.get("contentEncoding") == Some(&json!("base64")) {
        use base64::Engine;
        let text = v.as_str().unwrap_or_default();
        if base64::engine::general_purpose::STANDARD
            .decode(text)
            .is_err()
        {
            return bad("not base64");
        }
    }
    if let Some(o) = v.as_object() {
        if let Some(req) = s.get("required").and_then(Value::as_array) {
            for r in req {
                if !o.contains_key(r.as_str().unwrap_or_default()) {
                    return bad(&format!("missing required {r}"));
                }
            }
        }
        if let Some(props) = s.get("properties").and_then(Value::as_object) {
            for (k, x) in o {
                match props.get(k) {
                    Some(ps) => validate(x, ps, &format!("{path}/{k}"))?,
                    None => return bad(&format!("field {k} not in the schema")),
                }
            }
        }
    }
    if let Some(a) = v.as_array() {
        if let Some(k) = broken_bound(s, a.len() as f64, "minItems", "maxItems") {
            return bad(&format!("item count outside its {k}"));
        }
        if let Some(items) = s.get("items") {
            for (i, x) in a.iter().enumerate() {
                validate(x, items, &format!("{path}/{i}"))?;
            }
        }
    }
    Ok(())
}

/// Which of schema `s`'s bounds `lo` and `hi` (either may be absent) `x` is outside of.
fn broken_bound<'k>(
    s: &serde_json::Map<String, Value>,
    x: f64,
    lo: &'k str,
    hi: &'k str,
) -> Option<&'k str> {
    let bound = |k: &str| s.get(k).and_then(Value::as_f64);
    if bound(lo).is_some_and(|m| x < m) {
        Some(lo)
    } else if bound(hi).is_some_and(|m| x > m) {
        Some(hi)
    } else {
        None
    }
}

/// A run in miniature: frames (one with a NaN, one lost), commands (one with an infinite k),
/// robot states (one with a NaN pose) and statuses.
fn entries() -> Vec<Entry> {
    let mut out = Vec::new();
    for i in 1..=5u64 {
        let t = 1_000_000_000 + i * 20_000_000;
        // Step i's frame, command, state and status, 1 ms apart, each logged at its stamp.
        let stamp = |k: u64| t + k * 1_000_000;
        let header = |k: u64| Header {
            seq: i,
            stamp_ns: stamp(k),
        };
        let mut f = FeatureFrame {
            header: header(0),
            frame_seq: i,
            capture_ns: t - 3_000_000,
            ..Default::default()
        };
        f.set_valid_points((0..4).map(|k| {
            let x = f64::from(k) * 0.1;
            ([x, -x], [800.0 + 100.0 * x, 600.0 - 50.0 * x])
        }));
        if i == 2 {
            f.normalized[1][0] = f64::NAN;
        }
        if i == 3 {
            f.valid = [0; ipc_types::MAX_POINTS];
            f.status = ipc_types::FrameStatus::Lost.as_u8();
        }
        let c = PoseCommand {
            header: header(1),
            frame_seq: i,
            translation_m: [0.01, -0.002, 0.03],
            k: if i == 4 { f64::INFINITY } else { 1.5 },
            lambda: 0.2,
            ..Default::default()
        };
        let s = RobotState {
            header: header(2),
            translation_m: [0.5, 0.0, 0.7],
            rotation_xyzw: if i == 5 {
                [f64::NAN, 0.0, 0.0, 1.0]
            } else {
                [1.0, 0.0, 0.0, 0.0]
            },
            motion_state: 2,
            ..Default::default()
        };
        let st = ControllerStatus {
            header: header(3),
            step: i,
            feature_error: 0.1 / i as f64,
            state: 3,
            ..Default::default()
        };
        let msgs = [
            Recorded::Frame(f),
            Recorded::Command(c),
            Recorded::State(s),
            Recorded::Status(st),
        ];
        out.extend((0..).zip(msgs).map(|(k, msg)| Entry {
            log_time: stamp(k),
            msg,
        }));
    }
    out
}

fn overlay() -> Overlay {
    let m_ex = servo::handeye::HandEye::from_matrix(
        servo::handeye::HandEye::PAPER_ROTATION,
        servo::handeye::HandEye::PAPER_TRANSLATION_M,
        0.1,
    )
    .unwrap()
    .m_ex;
    Overlay {
        desired_px: wellknown::desired_pixels(
            &[[-0.34, -0.18], [0.33, -0.19], [0.33, 0.21], [-0.33, 0.23]],
            &servo::camera::Intrinsics::PAPER,
            &servo::camera::Distortion::PAPER,
        ),
        camera_in_flange: Some(m_ex),
    }
}

/// Each channel of the file: topic → (schema name, schema, messages).
fn channels(bytes: &[u8]) -> BTreeMap<String, (String, Value, Vec<Value>)> {
    let mut out = BTreeMap::new();
    // The strict reader: a complete file, end magic and all.
    for m in mcap::MessageStream::new(bytes).unwrap() {
        let m = m.unwrap();
        let schema = m
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        assert_eq!(schema.encoding, "jsonschema");
        assert_eq!(m.channel.message_encoding, "json");
        let entry = out.entry(m.channel.topic.clone()).or_insert_with(|| {
            (
                schema.name.clone(),
                serde_json::from_slice::<Value>(&schema.data).unwrap(),
                Vec::new(),
            )
        });
        entry.2.push(serde_json::from_slice(&m.data).unwrap());
    }
    out
}

#[test]
fn every_channel_is_accepted_by_the_foxglove_importer_and_every_message_validates() {
    let dir = std::env::temp_dir().join(format!("vservo-foxglove-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("run.mcap");
    let opts = writer::Options {
        overlay: overlay(),
        ..writer::Options::default()
    };
    let wall_offset = opts.wall_offset_ns;
    recorder::write_with(&path, &entries(), opts).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let chans = channels(&bytes);
    let topics: Vec<&str> = chans.keys().map(String::as_str).collect();
    assert_eq!(
        topics,
        [
            "/tf",
            "/vservo/camera_pose",
            "/vservo/command",
            "/vservo/controller_status",
            "/vservo/corners",
            "/vservo/features",
            "/vservo/flange_pose",
            "/vservo/robot_state",
        ]
    );
    for (topic, (name, schema, messages)) in &chans {
        let types = import(schema, name).unwrap_or_else(|e| panic!("{topic}: {e}"));
        assert!(types.contains_key(name.as_str()), "{topic}");
        if let Some(vendored) = wellknown::schema(name) {
            let vendored: Value = serde_json::from_slice(vendored).unwrap();
            assert_eq!(schema, &vendored, "{topic}: Foxglove's own schema");
        } else {
            assert!(name.starts_with("vservo."), "{topic}: {name}");
        }
        assert!(!messages.is_empty(), "{topic}");
        for (i, m) in messages.iter().enumerate() {
            validate(m, schema, "").unwrap_or_else(|e| panic!("{topic} message {i}: {e}"));
        }
    }
    // The validator is not a rubber stamp: the older form (float arrays, "inf" in place) fails.
    let (_, schema, _) = &chans["/vservo/command"];
    let old = recorder::Recordable::serde_value(&PoseCommand {
        k: f64::INFINITY,
        ..Default::default()
    });
    assert!(validate(&old, schema, "").is_err());
    // The plottable fields the importer makes: a point's coordinates, a vector's axes.
    let (name, schema, _) = &chans["/vservo/features"];
    let types = import(schema, name).unwrap();
    let points = &types["vservo.FeatureFrame.normalized"];
    let names: Vec<&str> = points.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["x", "y"]);
    assert!(points.iter().all(|f| f.ty == "float64" && !f.is_array));
    let frame = &types["vservo.FeatureFrame"];
    let normalized = frame.iter().find(|f| f.name == "normalized").unwrap();
    assert!(normalized.is_array && normalized.is_complex);
    // A pose with a NaN makes no well-known message: 5 states, 4 poses; 2 transforms each.
    assert_eq!(chans["/vservo/robot_state"].2.len(), 5);
    assert_eq!(chans["/vservo/flange_pose"].2.len(), 4);
    assert_eq!(chans["/tf"].2.len(), 8);
    // The lost frame's annotation has no detected point, but the desired outline.
    let lost = &chans["/vservo/corners"].2[2];
    assert_eq!(lost["points"][0]["points"], json!([]));
    assert_eq!(lost["points"].as_array().unwrap().len(), 2);
    // Log times are wall-clock; the monotonic stamp is kept as publish_time and in the header.
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert_eq!(
            i128::from(m.log_time),
            i128::from(m.publish_time) + wall_offset,
            "{}",
            m.channel.topic
        );
    }
    let first = mcap::MessageStream::new(&bytes)
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    assert!(first.log_time > 1_600_000_000 * 1_000_000_000, "after 2020");
    let back = recorder::read(&path).unwrap();
    assert_eq!(back.len(), 20);
    assert_eq!(back[0].log_time, 1_020_000_000, "the monotonic stamp");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_recorded_camera_image_is_a_foxglove_raw_image() {
    // A CameraImage is 2 MB: on the heap, 8-byte aligned.
    let mut buf = vec![0u64; size_of::<ipc_types::CameraImage>() / 8];
    let img: &mut ipc_types::CameraImage =
        bytemuck::from_bytes_mut(bytemuck::cast_slice_mut(&mut buf));
    img.header = Header {
        seq: 1,
        stamp_ns: 2_000_000_000,
    };
    img.capture_ns = 1_990_000_000;
    (img.width, img.height, img.stride) = (10, 3, 12);
    for (i, p) in img.pixels[..36].iter_mut().enumerate() {
        *p = i as u8 * 7;
    }
    let opts = writer::Options {
        images: true,
        ..writer::Options::default()
    };
    let offset = opts.wall_offset_ns;
    let mut w = writer::RecordingWriter::new(std::io::Cursor::new(Vec::new()), opts).unwrap();
    w.write_image(img, 0).unwrap();
    let bytes = w.finish_into().unwrap().into_inner();
    let chans = channels(&bytes);
    let (name, schema, messages) = &chans["/vservo/image"];
    assert_eq!(name, wellknown::RAW_IMAGE);
    import(schema, name).unwrap();
    let vendored: Value = serde_json::from_slice(wellknown::schema(name).unwrap()).unwrap();
    assert_eq!(schema, &vendored);
    let m = &messages[0];
    validate(m, schema, "").unwrap();
    assert_eq!(
        (&m["encoding"], &m["width"], &m["step"]),
        (&json!("mono8"), &json!(10), &json!(12))
    );
    use base64::Engine;
    let data = base64::engine::general_purpose::STANDARD
        .decode(m["data"].as_str().unwrap())
        .unwrap();
    assert_eq!(data, &img.pixels[..36]);
    let wall = i128::from(img.capture_ns) + offset;
    let t = &m["timestamp"];
    assert_eq!(
        i128::from(t["sec"].as_u64().unwrap()) * 1_000_000_000
            + i128::from(t["nsec"].as_u64().unwrap()),
        wall,
        "the capture time, wall-clock"
    );
}

#[test]
fn the_importer_port_refuses_what_foxglove_refuses_and_takes_foxgloves_own_schemas() {
    let obj = |props: Value| json!({ "type": "object", "properties": props });
    let refused = [
        // The schemas vservo wrote before: a union for floats that may be NaN, and points
        // as arrays of arrays.
        obj(json!({ "k": { "type": ["number", "string"] } })),
        obj(
            json!({ "p": { "type": "array", "items": { "type": "array", "items": { "type": "number" } } } }),
        ),
        obj(json!({ "n": { "type": "null" } })),
        obj(json!({ "n": {} })),
        obj(json!({ "e": { "oneOf": [{ "const": "a" }] } })),
        obj(json!({ "s": { "type": "string", "contentEncoding": "base32" } })),
        json!({ "type": "array", "items": { "type": "number" } }),
    ];
    for s in &refused {
        assert!(import(s, "t").is_err(), "accepted {s}");
    }
    for name in [
        wellknown::RAW_IMAGE,
        wellknown::IMAGE_ANNOTATIONS,
        wellknown::POSE_IN_FRAME,
        wellknown::FRAME_TRANSFORM,
    ] {
        let s: Value = serde_json::from_slice(wellknown::schema(name).unwrap()).unwrap();
        assert_eq!(s["title"], name);
        import(&s, name).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}
