//! The binary interface rendered from the types themselves: the generated parts of
//! docs/INTERFACE.md (byte-offset tables, service settings), the C header
//! `ipc_types/include/vservo.h`, and the Python ctypes structs `examples/python/vservo_msgs.py`.
//! `ipc_types/tests/interface.rs` fails when a checked-in file differs from what is rendered
//! here (`VSERVO_BLESS=1` rewrites them).

use std::fmt::Write as _;

use crate::ipc::{IpcError, IpcSettings, Message};
use crate::layout::{Base, Layout, Ty, WireRecord};
use crate::msg::{
    CameraImage, ControllerState, ControllerStatus, FeatureFrame, FrameStatus, ImageEncoding,
    LAYOUTS, MAX_POINTS, MotionState, PoseCommand, ResetRequest, RobotState, ServoMode,
};
use crate::services::{self, StreamSpec};

/// Lists every stream once, with its payload type: [`STREAMS`] and the read-back of
/// [`read_service_settings`] come from this one list.
macro_rules! streams {
    ($($spec:path => $ty:ty),+ $(,)?) => {
        /// Every stream and the layout of its payload.
        pub const STREAMS: &[(StreamSpec, &Layout)] = &[$(($spec, &<$ty as WireRecord>::LAYOUT)),+];

        fn read_all(
            node: &iceoryx2::node::Node<crate::ipc::Svc>,
        ) -> Result<Vec<ServiceSettings>, IpcError> {
            Ok(vec![$(read_one::<$ty>(node, $spec)?),+])
        }
    };
}

streams!(
    services::FEATURES => FeatureFrame,
    services::COMMAND => PoseCommand,
    services::ROBOT_STATE => RobotState,
    services::CONTROLLER_STATUS => ControllerStatus,
    services::ROBOT_RESET => ResetRequest,
    services::CAMERA_IMAGE => CameraImage,
);

/// Every wire enumeration: its name and its variants' names and bytes.
pub const ENUMS: [(&str, &[(&str, u8)]); 5] = [
    ("FrameStatus", FrameStatus::VARIANTS),
    ("MotionState", MotionState::VARIANTS),
    ("ControllerState", ControllerState::VARIANTS),
    ("ServoMode", ServoMode::VARIANTS),
    ("ImageEncoding", ImageEncoding::VARIANTS),
];

/// The struct's short name (`PoseCommand` of `vservo::PoseCommand`).
pub fn short_name(l: &Layout) -> &'static str {
    l.name.rsplit("::").next().unwrap_or(l.name)
}

/// A field type in Rust spelling: `u64`, `Header`, `[[f64; 2]; 16]`.
pub fn rust_type(ty: &Ty) -> String {
    let mut s = match ty.base {
        Base::Prim(p) => p.name().to_owned(),
        Base::Record(l) => short_name(l).to_owned(),
    };
    for d in ty.dims().iter().rev() {
        s = format!("[{s}; {d}]");
    }
    s
}

/// The byte-offset table of one message, with the meaning of each field from `meaning`
/// (keyed by field name; a missing one is left empty).
pub fn markdown_table(l: &Layout, meaning: &dyn Fn(&str) -> Option<String>) -> String {
    let mut s = format!(
        "{} bytes, alignment {}, type name `{}`\n\n\
         | offset | bytes | field | type | meaning |\n| ---: | ---: | --- | --- | --- |\n",
        l.size,
        l.align,
        l.type_name()
    );
    for f in l.fields {
        let _ = writeln!(
            s,
            "| {} | {} | `{}` | `{}` | {} |",
            f.offset,
            f.ty.size(),
            f.name,
            rust_type(&f.ty),
            meaning(f.name).unwrap_or_default()
        );
    }
    s
}

/// The marker lines around a generated block of docs/INTERFACE.md.
pub fn markers(block: &str) -> (String, String) {
    (
        format!("<!-- generated: {block} -->"),
        format!("<!-- end generated: {block} -->"),
    )
}

/// The meanings in an existing table (`| offset | bytes | `field` | type | meaning |` rows).
pub fn parse_meanings(table: &str) -> Vec<(String, String)> {
    table
        .lines()
        .filter_map(|line| {
            let cells: Vec<&str> = line.trim().trim_matches('|').split(" | ").collect();
            let field = cells.get(2)?.trim().strip_prefix('`')?.strip_suffix('`')?;
            let meaning = cells.get(4..)?.join(" | ");
            Some((field.to_owned(), meaning.trim().to_owned()))
        })
        .collect()
}

/// `doc` with every generated block re-rendered: layout tables (meanings kept from the
/// current text), the service settings table `services` and the enumerations.
pub fn render_doc(doc: &str, services_table: &str) -> String {
    let mut out = doc.to_owned();
    for l in LAYOUTS {
        let name = short_name(l);
        replace_block(&mut out, &format!("layout {name}"), |old| {
            let meanings = parse_meanings(old);
            let lookup = |f: &str| {
                meanings
                    .iter()
                    .find(|(k, _)| k == f)
                    .map(|(_, v)| v.clone())
                    .filter(|v| !v.is_empty())
            };
            markdown_table(l, &lookup)
        });
    }
    replace_block(&mut out, "services", |_| services_table.to_owned());
    replace_block(&mut out, "enums", |_| enums_table());
    out
}

fn replace_block(doc: &mut String, block: &str, render: impl FnOnce(&str) -> String) {
    let (begin, end) = markers(block);
    let (Some(b), Some(e)) = (doc.find(&begin), doc.find(&end)) else {
        return;
    };
    let start = b + begin.len() + 1;
    if e < start {
        return;
    }
    let new = render(&doc[start..e]);
    doc.replace_range(start..e, &new);
}

fn enums_table() -> String {
    let mut s = String::from("| enumeration | byte values |\n| --- | --- |\n");
    for (name, vars) in ENUMS {
        let vals: Vec<String> = vars.iter().map(|(v, b)| format!("{b} `{v}`")).collect();
        let _ = writeln!(
            s,
            "| `{name}` | {} (0 and any other byte: invalid) |",
            vals.join(", ")
        );
    }
    s
}

/// One stream's iceoryx2 settings, as read back from services created by [`crate::ipc`].
#[derive(Debug, Clone)]
pub struct ServiceSettings {
    pub spec: StreamSpec,
    pub payload: String,
    pub payload_size: usize,
    pub payload_align: usize,
    pub user_header: String,
    pub user_header_size: usize,
    pub user_header_align: usize,
    pub max_nodes: usize,
    pub max_borrowed: usize,
    pub safe_overflow: bool,
    pub event_max_notifiers: usize,
    pub event_max_listeners: usize,
    pub event_max_nodes: usize,
    pub event_id_max_value: usize,
    pub event_deadline: Option<std::time::Duration>,
    pub notifier_events: [Option<usize>; 3],
}

/// Creates every stream in the system `settings` (use a private, empty one) exactly as the
/// daemons do and reads back what iceoryx2 stored: the settings a peer's services must have.
pub fn read_service_settings(settings: &IpcSettings) -> Result<Vec<ServiceSettings>, IpcError> {
    let node = crate::ipc::raw_node("vs-interface", settings)?;
    read_all(&node)
}

fn read_one<T: Message>(
    node: &iceoryx2::node::Node<crate::ipc::Svc>,
    spec: StreamSpec,
) -> Result<ServiceSettings, IpcError> {
    use iceoryx2::service::port_factory::PortFactory as _;
    let (ps, ev) = crate::ipc::open_pair::<T, _>(node, &spec)?;
    let c = ps.static_config();
    let t = c.message_type_details();
    let e = ev.static_config();
    Ok(ServiceSettings {
        spec,
        payload: t.payload.type_name().to_string(),
        payload_size: t.payload.size(),
        payload_align: t.payload.alignment(),
        user_header: t.user_header.type_name().to_string(),
        user_header_size: t.user_header.size(),
        user_header_align: t.user_header.alignment(),
        max_nodes: c.max_nodes(),
        max_borrowed: c.subscriber_max_borrowed_samples(),
        safe_overflow: c.has_safe_overflow(),
        event_max_notifiers: e.max_notifiers(),
        event_max_listeners: e.max_listeners(),
        event_max_nodes: e.max_nodes(),
        event_id_max_value: e.event_id_max_value(),
        event_deadline: e.deadline(),
        notifier_events: [
            e.notifier_created_event().map(|i| i.as_value()),
            e.notifier_dropped_event().map(|i| i.as_value()),
            e.notifier_dead_event().map(|i| i.as_value()),
        ],
    })
}

/// A Markdown table: `columns` as (title, right-aligned), then one line per row of cells.
fn md_table(s: &mut String, columns: &[(&str, bool)], rows: impl IntoIterator<Item = Vec<String>>) {
    let mut line = |cells: Vec<String>| {
        let _ = writeln!(s, "| {} |", cells.join(" | "));
    };
    line(columns.iter().map(|(t, _)| (*t).to_owned()).collect());
    line(
        columns
            .iter()
            .map(|(_, right)| if *right { "---:" } else { "---" }.to_owned())
            .collect(),
    );
    rows.into_iter().for_each(line);
}

/// The publish-subscribe columns of [`services_table`]: (title, right-aligned).
const PUBSUB_COLUMNS: [(&str, bool); 9] = [
    ("service", false),
    ("payload (size, alignment)", false),
    ("max publishers", true),
    ("max subscribers", true),
    ("history", true),
    ("subscriber max buffer", true),
    ("safe overflow", false),
    ("max borrowed", true),
    ("max nodes", true),
];

/// The event columns of [`services_table`].
const EVENT_COLUMNS: [(&str, bool); 7] = [
    ("event service (same name)", false),
    ("max notifiers", true),
    ("max listeners", true),
    ("max nodes", true),
    ("event id max value", true),
    ("deadline", false),
    ("notifier created / dropped / dead event", false),
];

fn pubsub_row(x: &ServiceSettings) -> Vec<String> {
    let spec = &x.spec;
    vec![
        format!("`{}`", spec.name),
        format!("`{}` ({}, {})", x.payload, x.payload_size, x.payload_align),
        spec.max_publishers.to_string(),
        spec.max_subscribers.to_string(),
        spec.history.to_string(),
        spec.buffer.to_string(),
        x.safe_overflow.to_string(),
        x.max_borrowed.to_string(),
        x.max_nodes.to_string(),
    ]
}

fn event_row(x: &ServiceSettings) -> Vec<String> {
    let id = |v: Option<usize>| v.map_or_else(|| "none".to_owned(), |v| v.to_string());
    let [created, dropped, dead] = x.notifier_events.map(id);
    let deadline = x.event_deadline.map(|d| format!("{d:?}"));
    vec![
        format!("`{}`", x.spec.name),
        x.event_max_notifiers.to_string(),
        x.event_max_listeners.to_string(),
        x.event_max_nodes.to_string(),
        x.event_id_max_value.to_string(),
        deadline.unwrap_or_else(|| "none".to_owned()),
        format!("{created} / {dropped} / {dead}"),
    ]
}

/// The settings table of docs/INTERFACE.md.
pub fn services_table(all: &[ServiceSettings]) -> String {
    let mut s = String::new();
    md_table(&mut s, &PUBSUB_COLUMNS, all.iter().map(pubsub_row));
    s.push_str("\nUser header of every publish-subscribe service: ");
    if let Some(x) = all.first() {
        let _ = write!(
            s,
            "`{}` (size {}, alignment {}), iceoryx2's default.\n\n",
            x.user_header, x.user_header_size, x.user_header_align
        );
    }
    md_table(&mut s, &EVENT_COLUMNS, all.iter().map(event_row));
    s
}

const GENERATED: &str = "Generated from ipc_types' layout data by `cargo test -p ipc_types \
                         --test interface` (VSERVO_BLESS=1 rewrites it): do not edit.";

fn c_struct_name(l: &Layout) -> String {
    format!("vservo_{}", short_name(l))
}

fn upper_snake(name: &str) -> String {
    let mut s = String::new();
    for (i, c) in name.chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            s.push('_');
        }
        s.push(c.to_ascii_uppercase());
    }
    s
}

/// The C header for C and C++ peers: the structs, their type names and sizes, the service
/// names and settings, the enumerations, and static assertions of every offset and size.
pub fn c_header() -> String {
    let mut s = format!(
        "/* vservo wire messages for C and C++ peers (docs/INTERFACE.md).\n * {GENERATED}\n */\n\
         #ifndef VSERVO_H\n#define VSERVO_H\n\n#include <stddef.h>\n#include <stdint.h>\n\n\
         #ifdef __cplusplus\n#define VSERVO_STATIC_ASSERT(c, m) static_assert(c, m)\n\
         #define VSERVO_ALIGNOF(t) alignof(t)\nextern \"C\" {{\n#else\n\
         #define VSERVO_STATIC_ASSERT(c, m) _Static_assert(c, m)\n\
         #define VSERVO_ALIGNOF(t) _Alignof(t)\n#endif\n\n\
         /* The layout checks below: a struct's size and alignment, a field's offset. */\n\
         #define VSERVO_ASSERT_LAYOUT(t, size, align) \\\n    \
         VSERVO_STATIC_ASSERT(sizeof(t) == (size), #t \" size\"); \\\n    \
         VSERVO_STATIC_ASSERT(VSERVO_ALIGNOF(t) == (align), #t \" alignment\")\n\
         #define VSERVO_ASSERT_OFFSET(t, f, offset) \\\n    \
         VSERVO_STATIC_ASSERT(offsetof(t, f) == (offset), #t \".\" #f \" offset\")\n\n\
         #define VSERVO_MAX_POINTS {MAX_POINTS}\n\n"
    );
    for (name, vars) in ENUMS {
        let _ = writeln!(
            s,
            "/* {name}: a uint8_t field; any other byte is invalid. */"
        );
        for (v, b) in vars {
            let _ = writeln!(
                s,
                "#define VSERVO_{}_{} {b}",
                upper_snake(name),
                upper_snake(v)
            );
        }
        s.push('\n');
    }
    for l in LAYOUTS {
        let c = c_struct_name(l);
        let up = upper_snake(short_name(l));
        let _ = writeln!(
            s,
            "/* {}: {} bytes, alignment {}. */\n#define VSERVO_{up}_TYPE_NAME \"{}\"\n\
             #define VSERVO_{up}_SIZE {}\ntypedef struct {c} {{",
            short_name(l),
            l.size,
            l.align,
            l.type_name(),
            l.size
        );
        for f in l.fields {
            let base = match f.ty.base {
                Base::Prim(p) => p.c_name().to_owned(),
                Base::Record(r) => c_struct_name(r),
            };
            let mut dims = String::new();
            for d in f.ty.dims() {
                let _ = write!(dims, "[{d}]");
            }
            let _ = writeln!(s, "    {base} {}{dims};", f.name);
        }
        let _ = writeln!(s, "}} {c};");
        let _ = writeln!(s, "VSERVO_ASSERT_LAYOUT({c}, {}, {});", l.size, l.align);
        for f in l.fields {
            let _ = writeln!(s, "VSERVO_ASSERT_OFFSET({c}, {}, {});", f.name, f.offset);
        }
        s.push('\n');
    }
    s.push_str("/* Services: name, then the publish-subscribe settings a peer must use. */\n");
    for &(spec, l) in STREAMS {
        let up = upper_snake(short_name(l));
        let _ = writeln!(
            s,
            "#define VSERVO_SERVICE_{up} \"{}\"\n\
             #define VSERVO_SERVICE_{up}_MAX_PUBLISHERS {}\n\
             #define VSERVO_SERVICE_{up}_MAX_SUBSCRIBERS {}\n\
             #define VSERVO_SERVICE_{up}_HISTORY_SIZE {}\n\
             #define VSERVO_SERVICE_{up}_SUBSCRIBER_MAX_BUFFER_SIZE {}\n\
             #define VSERVO_SERVICE_{up}_SAFE_OVERFLOW 1",
            spec.name, spec.max_publishers, spec.max_subscribers, spec.history, spec.buffer
        );
    }
    s.push_str("\n#ifdef __cplusplus\n}\n#endif\n\n#endif /* VSERVO_H */\n");
    s
}

/// The Python ctypes structs (`examples/python/vservo_msgs.py`): each class computes its own
/// type name from its `_fields_` (`vservo_layout.WireStruct`), and `EXPECTED_TYPE_NAMES` holds
/// what the Rust types compute, so a mismatch of the two implementations is caught.
pub fn python_module() -> String {
    let mut s = format!(
        "\"\"\"vservo wire messages as ctypes structs (docs/INTERFACE.md).\n\n{GENERATED}\n\"\"\"\n\n\
         import ctypes\n\nfrom vservo_layout import WireStruct\n\nMAX_POINTS = {MAX_POINTS}\n\n"
    );
    for (name, vars) in ENUMS {
        let _ = writeln!(
            s,
            "\nclass {name}:\n    \"\"\"Wire bytes of `{name}`.\"\"\"\n"
        );
        for (v, b) in vars {
            let _ = writeln!(s, "    {} = {b}", upper_snake(v));
        }
        s.push('\n');
    }
    for l in LAYOUTS {
        let _ = writeln!(
            s,
            "\nclass {}(WireStruct):\n    \"\"\"{} bytes.\"\"\"\n\n    _vservo_name = \"{}\"\n    \
             _vservo_version = {}\n    _fields_ = [",
            short_name(l),
            l.size,
            l.name,
            l.version
        );
        for f in l.fields {
            let mut t = match f.ty.base {
                Base::Prim(p) => p.ctypes_name().to_owned(),
                Base::Record(r) => short_name(r).to_owned(),
            };
            for d in f.ty.dims().iter().rev() {
                t = format!("({t} * {d})");
            }
            let _ = writeln!(s, "        (\"{}\", {t}),", f.name);
        }
        s.push_str("    ]\n\n");
    }
    s.push_str("\n# What the Rust types compute (ipc_types::layout): each class's type_name() must match.\n");
    s.push_str("EXPECTED_TYPE_NAMES = {\n");
    for l in LAYOUTS {
        let _ = writeln!(s, "    {}: \"{}\",", short_name(l), l.type_name());
    }
    s.push_str(
        "}\n\n# Service name and publish-subscribe settings of each payload type.\nSERVICES = {\n",
    );
    for &(spec, l) in STREAMS {
        let _ = writeln!(
            s,
            "    {}: dict(name=\"{}\", max_publishers={}, max_subscribers={}, history_size={}, \
             subscriber_max_buffer_size={}),",
            short_name(l),
            spec.name,
            spec.max_publishers,
            spec.max_subscribers,
            spec.history,
            spec.buffer
        );
    }
    s.push_str("}\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rust_types_are_spelled_as_declared() {
        let f = FeatureFrame::LAYOUT;
        let ty = |n: &str| {
            f.fields
                .iter()
                .find(|x| x.name == n)
                .map(|x| rust_type(&x.ty))
        };
        assert_eq!(ty("header").as_deref(), Some("Header"));
        assert_eq!(ty("normalized"), Some(format!("[[f64; 2]; {MAX_POINTS}]")));
        assert_eq!(ty("status").as_deref(), Some("u8"));
    }

    #[test]
    fn meanings_survive_a_re_render() {
        let l = PoseCommand::LAYOUT;
        let table = markdown_table(&l, &|f| (f == "k").then(|| "eq 11 | with a bar".to_owned()));
        let m = parse_meanings(&table);
        assert_eq!(m.len(), l.fields.len());
        assert!(m.contains(&("k".to_owned(), "eq 11 | with a bar".to_owned())));
    }

    #[test]
    fn upper_snake_case() {
        assert_eq!(upper_snake("FeatureFrame"), "FEATURE_FRAME");
        assert_eq!(upper_snake("DepthProbe"), "DEPTH_PROBE");
    }
}
