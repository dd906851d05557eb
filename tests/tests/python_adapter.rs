//! The Python example peer (`examples/python/`, iceoryx2's Python package 0.10) against the
//! real daemons: its ctypes structs have the Rust types' layouts and type names, a Python
//! struct with two fields swapped is refused by the service, and a Python process playing
//! camera and robot closes the loop with vs-controller: it converges, and every command the
//! controller logged in its summary is the one Python decoded, bit for bit; a peer breaking
//! the event rule (no notifications) is counted in the controller's stop line.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::PathBuf;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use controller::summary::Summary;
use ipc_types::ipc::{self, Sender};
use ipc_types::{PoseCommand, services};
use serde::Deserialize;
use vservo_tests::{Daemon, System, base_config, python, read, workspace_root};

fn examples() -> PathBuf {
    workspace_root().join("examples/python")
}

/// Runs `script` with the venv's Python in examples/python.
fn python_script(script: &str, args: &[&str]) -> Output {
    Command::new(python::interpreter())
        .current_dir(examples())
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("running python")
}

#[derive(Debug, Deserialize)]
struct PyLayout {
    type_name: String,
    size: usize,
    align: usize,
    fields: Vec<(String, usize, usize)>,
}

#[test]
fn the_python_structs_have_the_rust_layouts_and_type_names() {
    let out = python_script(
        "import ctypes, json, vservo_msgs as m\n\
         print(json.dumps({c.__name__: dict(type_name=c.type_name(), size=ctypes.sizeof(c),\n\
             align=ctypes.alignment(c), fields=[(n, getattr(c, n).offset, getattr(c, n).size)\n\
             for n, _ in c._fields_]) for c in m.EXPECTED_TYPE_NAMES}))",
        &[],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: std::collections::BTreeMap<String, PyLayout> =
        serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(got.len(), ipc_types::msg::LAYOUTS.len());
    for l in ipc_types::msg::LAYOUTS {
        let name = ipc_types::interface::short_name(l);
        let py = &got[name];
        // The name Python computed from its own fields is the one Rust computed at compile
        // time: the two fingerprint implementations agree.
        assert_eq!(py.type_name, l.type_name(), "{name}");
        assert_eq!((py.size, py.align), (l.size, l.align), "{name}");
        let rust: Vec<(String, usize, usize)> = l
            .fields
            .iter()
            .map(|f| (f.name.to_owned(), f.offset, f.ty.size()))
            .collect();
        assert_eq!(py.fields, rust, "{name}");
    }
}

#[test]
fn a_python_peer_with_two_fields_swapped_is_refused_at_open() {
    let sys = System::new("python_swapped");
    let node = ipc::open_node("vs-test", &sys.ipc()).expect("node");
    let _tx = Sender::<PoseCommand>::open(&node, services::COMMAND).expect("vservo's side");
    let root = sys.root().display().to_string();
    // The generated PoseCommand with `k` and `lambda` declared the other way round.
    let script = r#"
import sys, iceoryx2 as iox2, vservo_msgs as m
fields = list(m.PoseCommand._fields_)
names = [n for n, _ in fields]
i, j = names.index("k"), names.index("lambda")
fields[i], fields[j] = fields[j], fields[i]
Swapped = type("PoseCommand", (m.WireStruct,), dict(
    _vservo_name="vservo::PoseCommand", _vservo_version=1, _fields_=fields))
c = iox2.config.default()
c.global_cfg.prefix = iox2.FileName.new(sys.argv[1])
c.global_cfg.root_path = iox2.Path.new(sys.argv[2] + "/")
node = iox2.NodeBuilder.new().config(c).create(iox2.ServiceType.Ipc)
s = m.SERVICES[m.PoseCommand]

def open_as(t):
    return (node.service_builder(iox2.ServiceName.new(s["name"])).publish_subscribe(t)
            .max_publishers(s["max_publishers"]).max_subscribers(s["max_subscribers"])
            .history_size(s["history_size"])
            .subscriber_max_buffer_size(s["subscriber_max_buffer_size"])
            .enable_safe_overflow(True).open())

open_as(m.PoseCommand)
print("generated struct: opened", flush=True)
try:
    open_as(Swapped)
except Exception as e:
    print("swapped struct refused:", repr(e))
    sys.exit(3)
print("swapped struct opened")
"#;
    let out = python_script(script, &[&sys.prefix, &root]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(3),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("generated struct: opened"), "{stdout}");
    assert!(stdout.contains("IncompatibleTypes"), "{stdout}");
}

/// `examples/python/vs_peer.py` with `roles` (`--camera`, `--robot`, …) in `sys`, with the
/// shipped configs, for at most 300 s.
fn peer(sys: &System, roles: &[&str]) -> Command {
    let mut cmd = Command::new(python::interpreter());
    cmd.current_dir(examples())
        .arg("vs_peer.py")
        .args(roles)
        .args(["--prefix", &sys.prefix])
        .arg("--root")
        .arg(sys.root())
        .arg("--config-dir")
        .arg(workspace_root().join("config"))
        .args(["--max-seconds", "300"]);
    cmd
}

/// One line of the Python peer's `--log`: a command as Python decoded it, floats as bits.
#[derive(Debug, Deserialize)]
struct Decoded {
    seq: u64,
    session_ns: u64,
    hold: u8,
    translation_m: [u64; 3],
    rotation_rad: [u64; 3],
    k: u64,
    lambda: u64,
}

fn read_decoded(path: &std::path::Path) -> Vec<Decoded> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter(|l| l.ends_with('}'))
        .map(|l| serde_json::from_str(l).expect("a decoded command"))
        .collect()
}

#[test]
fn a_python_camera_and_robot_converge_with_vs_controller_and_decode_its_commands_bit_identically() {
    let mut sys = System::new("python_loop");
    let ctl = sys.config("controller.toml", base_config("controller.toml"));
    let log = sys.dir.join("python-commands.jsonl");
    let mut cmd = peer(&sys, &["--camera", "--robot"]);
    cmd.arg("--log").arg(&log);
    let peer_log = sys.dir.join("python-peer.log");
    let mut peer = Daemon::spawn("python-peer", cmd, &peer_log).expect("python peer");
    let summary_path = sys.spawn_controller_with_summary(&ctl);
    let status = sys.wait_exit("controller", Duration::from_mins(3));
    let peer_text = || std::fs::read_to_string(&peer_log).unwrap_or_default();
    assert!(
        status.is_some_and(|s| s.success()),
        "controller: {status:?}\n{}\npython peer:\n{}",
        sys.logs(),
        peer_text()
    );
    let summary: Summary = read(&summary_path);
    assert!(summary.converged, "{summary:?}");
    assert!(!summary.rows.is_empty());
    assert_eq!(summary.final_state, "Converged");
    // Python kept every timing and validity rule: no frame was rejected.
    let r = summary.rejected_frames;
    assert_eq!(
        (
            r.non_finite,
            r.too_few_points,
            r.sequence,
            r.stamp,
            r.malformed
        ),
        (0, 0, 0, 0, 0),
        "{r:?}"
    );
    assert_eq!((r.duplicate, r.out_of_range), (0, 0), "{r:?}");

    // Every command the controller sent reaches Python before it is stopped (the last one,
    // the hold on convergence, was published before the controller exited).
    let t0 = Instant::now();
    while (read_decoded(&log).len() as u64) < summary.messages.commands
        && t0.elapsed() < Duration::from_secs(20)
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    peer.signal(libc::SIGTERM);
    let peer_status = peer.wait_exit(Duration::from_secs(20));
    assert!(
        peer_status.is_some_and(|s| s.success()),
        "python peer: {peer_status:?}\n{}",
        peer_text()
    );
    let decoded = read_decoded(&log);
    assert_eq!(
        decoded.len() as u64,
        summary.messages.commands,
        "{decoded:?}"
    );
    let session = decoded[0].session_ns;
    for (i, d) in decoded.iter().enumerate() {
        assert_eq!(d.seq, i as u64 + 1, "commands in order, none lost");
        assert_eq!(d.session_ns, session);
    }
    assert_eq!(
        decoded.last().map(|d| d.hold),
        Some(1),
        "a hold on convergence"
    );
    for row in &summary.rows {
        let d = decoded
            .iter()
            .find(|d| d.seq == row.command_seq)
            .unwrap_or_else(|| panic!("command {} not decoded by Python", row.command_seq));
        assert_eq!(d.hold, 0);
        assert_eq!(
            d.translation_m,
            row.translation_m.map(f64::to_bits),
            "step {}",
            row.step
        );
        assert_eq!(
            d.rotation_rad,
            row.rotation_rad.map(f64::to_bits),
            "step {}",
            row.step
        );
        assert_eq!(d.k, row.k.to_bits(), "step {}", row.step);
        assert_eq!(d.lambda, row.lambda.to_bits(), "step {}", row.step);
    }
}

/// `key=<integer>` in the controller's log ("controller done" line).
fn logged_count(log: &str, key: &str) -> u64 {
    let line = log
        .lines()
        .rfind(|l| l.contains("controller done"))
        .unwrap_or_else(|| panic!("no stop line in\n{log}"));
    let value = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix(&format!("{key}=")))
        .unwrap_or_else(|| panic!("no {key} in {line}"));
    value
        .parse()
        .unwrap_or_else(|e| panic!("{key}={value}: {e}"))
}

#[test]
fn a_python_peer_that_does_not_notify_still_converges_and_every_sample_is_counted() {
    let mut sys = System::new("python_silent");
    let ctl = sys.config("controller.toml", base_config("controller.toml"));
    let cmd = peer(&sys, &["--camera", "--robot", "--no-notify"]);
    let peer_log = sys.dir.join("python-peer.log");
    let _peer = Daemon::spawn("python-peer", cmd, &peer_log).expect("python peer");
    let summary_path = sys.spawn_controller_with_summary(&ctl);
    // Woken by its tick only, the controller is slower, but gets there.
    let status = sys.wait_exit("controller", Duration::from_mins(3));
    let logs = sys.logs();
    assert!(
        status.is_some_and(|s| s.success()),
        "controller: {status:?}\n{logs}"
    );
    let summary: Summary = read(&summary_path);
    assert!(summary.converged, "{summary:?}");
    // No notification ever came on these streams: every sample the controller read is counted.
    let log = std::fs::read_to_string(sys.dir.join("controller.log")).expect("controller log");
    assert_eq!(
        logged_count(&log, "unnotified_features"),
        summary.messages.features
    );
    assert_eq!(
        logged_count(&log, "unnotified_states"),
        summary.messages.states
    );
    assert!(summary.messages.features > 0 && summary.messages.states > 0);
    assert!(
        log.contains("samples keep arriving without a notification"),
        "the warning\n{log}"
    );
}
