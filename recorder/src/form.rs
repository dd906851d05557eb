//! The JSON form of a message in a recording, shaped for the Foxglove/Lichtblick JSON-schema
//! importer (`parseJsonSchema` in their `mcap-support`), which accepts one JSON type per field
//! and arrays of numbers or of objects only:
//!
//! - a float vector (`[f64; 2..=4]`) is an object `{x, y}`, `{x, y, z}` or `{x, y, z, w}`
//!   (pixels: `x` = u, `y` = v), and an array of them an array of such objects;
//! - every float is a JSON number; a non-finite one (NaN, ±inf, which JSON cannot carry) is left
//!   out of its object (a plot shows a gap) and listed in the message's `non_finite` array as
//!   `{"pointer": "/normalized/3/y", "value": "NaN" | "inf" | "-inf"}` (an RFC 6901 pointer),
//!   so it reads back exactly.
//!
//! The conversion runs on the serde value of a message (`Num` writes non-finite floats as those
//! strings) against a template, the serialized default message, which tells floats from
//! integers. Recordings in the older form (float arrays, non-finite strings in place) read too.

use std::fmt::Write as _;

use serde_json::{Map, Value, json};

/// The key of the list of non-finite floats.
pub const NON_FINITE: &str = "non_finite";

const AXES: [&str; 4] = ["x", "y", "z", "w"];

fn is_float(t: &Value) -> bool {
    matches!(t, Value::Number(n) if n.is_f64())
}

/// A float vector in the template: an array of 2 to 4 floats.
fn is_vector(t: &Value) -> bool {
    matches!(t, Value::Array(a) if (2..=4).contains(&a.len()) && a.iter().all(is_float))
}

/// `v` (the serde value) in the Foxglove form; non-finite floats go to `non_finite`.
pub fn to_form(v: Value, template: &Value) -> Value {
    let mut non_finite = Vec::new();
    let mut out =
        convert(v, template, &mut String::new(), &mut non_finite).unwrap_or_else(|| json!({}));
    if let Value::Object(m) = &mut out {
        m.insert(NON_FINITE.to_owned(), Value::Array(non_finite));
    }
    out
}

/// `None`: a non-finite float, recorded in `non_finite` and left out.
fn convert(v: Value, t: &Value, path: &mut String, non_finite: &mut Vec<Value>) -> Option<Value> {
    match (v, t) {
        (Value::String(s), t) if is_float(t) => {
            non_finite.push(json!({ "pointer": path.clone(), "value": s }));
            None
        }
        (Value::Array(a), t) if is_vector(t) => {
            let mut m = Map::new();
            for (x, axis) in a.into_iter().zip(AXES) {
                let len = path.len();
                path.push('/');
                path.push_str(axis);
                if let Some(x) = convert(x, &t[0], path, non_finite) {
                    m.insert(axis.to_owned(), x);
                }
                path.truncate(len);
            }
            Some(Value::Object(m))
        }
        (Value::Array(a), Value::Array(ta)) if !ta.is_empty() => Some(Value::Array(
            a.into_iter()
                .enumerate()
                .filter_map(|(i, x)| {
                    let len = path.len();
                    let _ = write!(path, "/{i}");
                    let x = convert(x, &ta[0], path, non_finite);
                    path.truncate(len);
                    x
                })
                .collect(),
        )),
        (Value::Object(m), Value::Object(tm)) => Some(Value::Object(
            m.into_iter()
                .filter_map(|(k, x)| {
                    let len = path.len();
                    path.push('/');
                    path.push_str(&k);
                    let x = match tm.get(&k) {
                        Some(tk) => convert(x, tk, path, non_finite),
                        None => Some(x),
                    };
                    path.truncate(len);
                    x.map(|x| (k, x))
                })
                .collect(),
        )),
        (v, _) => Some(v),
    }
}

/// The serde value of a message in the Foxglove form (or the older form): non-finite floats
/// put back where their pointers say, vectors back into arrays.
pub fn from_form(v: &Value, template: &Value) -> Result<Value, String> {
    let mut v = v.clone();
    if let Value::Object(m) = &mut v
        && let Some(list) = m.remove(NON_FINITE)
    {
        let Value::Array(list) = list else {
            return Err(format!("`{NON_FINITE}` is not an array"));
        };
        for item in list {
            let (Some(pointer), Some(value)) = (
                item.get("pointer").and_then(Value::as_str),
                item.get("value").and_then(Value::as_str),
            ) else {
                return Err(format!("a `{NON_FINITE}` entry without pointer and value"));
            };
            insert(&mut v, pointer, Value::String(value.to_owned()))?;
        }
    }
    Ok(back(v, template))
}

/// Inserts `x` at `pointer` into an object (the vector objects and the message itself).
fn insert(v: &mut Value, pointer: &str, x: Value) -> Result<(), String> {
    let Some((parent, key)) = pointer.rsplit_once('/') else {
        return Err(format!("bad pointer {pointer:?}"));
    };
    match v.pointer_mut(parent) {
        Some(Value::Object(m)) => {
            m.insert(key.to_owned(), x);
            Ok(())
        }
        _ => Err(format!("pointer {pointer:?} names no object field")),
    }
}

fn back(v: Value, t: &Value) -> Value {
    match (v, t) {
        (Value::Object(mut m), t) if is_vector(t) => {
            let n = t.as_array().map_or(0, Vec::len);
            // A missing axis stays missing: the serde type then names it in its error.
            Value::Array(AXES[..n].iter().filter_map(|a| m.remove(*a)).collect())
        }
        (Value::Array(a), Value::Array(ta)) if !ta.is_empty() => {
            Value::Array(a.into_iter().map(|x| back(x, &ta[0])).collect())
        }
        (Value::Object(m), Value::Object(tm)) => Value::Object(
            m.into_iter()
                .map(|(k, x)| {
                    let x = match tm.get(&k) {
                        Some(tk) => back(x, tk),
                        None => x,
                    };
                    (k, x)
                })
                .collect(),
        ),
        (v, _) => v,
    }
}

/// The JSON schema of the Foxglove form of a message whose serde value is `template`: integers
/// (`minimum` 0), numbers, float vectors as objects, fixed-length arrays, nested objects, and
/// the `non_finite` list. One type per field: the importer takes no unions.
pub fn schema_of(template: &Value) -> Value {
    let mut s = schema_rec(template);
    s["properties"][NON_FINITE] = json!({
        "type": "array",
        "description": "Non-finite floats, left out of the message: where (RFC 6901 pointer) and what",
        "items": {
            "type": "object",
            "properties": {
                "pointer": { "type": "string" },
                "value": { "type": "string", "enum": ["NaN", "inf", "-inf"] }
            },
            "required": ["pointer", "value"]
        }
    });
    s
}

fn schema_rec(t: &Value) -> Value {
    match t {
        t if is_float(t) => json!({ "type": "number" }),
        Value::Number(_) => json!({ "type": "integer", "minimum": 0 }),
        t if is_vector(t) => {
            let n = t.as_array().map_or(0, Vec::len);
            let props: Map<String, Value> = AXES[..n]
                .iter()
                .map(|a| ((*a).to_owned(), json!({ "type": "number" })))
                .collect();
            json!({ "type": "object", "properties": props })
        }
        Value::Array(a) => {
            let items = a.first().map_or_else(|| json!({}), schema_rec);
            json!({ "type": "array", "items": items, "minItems": a.len(), "maxItems": a.len() })
        }
        Value::Object(m) => {
            let props: Map<String, Value> =
                m.iter().map(|(k, v)| (k.clone(), schema_rec(v))).collect();
            json!({ "type": "object", "properties": props })
        }
        _ => json!({}),
    }
}
