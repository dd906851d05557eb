//! `vs-fake-ur` and `vs-robot jog --driver ur` as processes: the jog moves the fake's TCP by
//! eq 16's flange motion, read back by a second RTDE client; each bad input at start is a clear
//! error with the documented exit code, and the arm stays where it was.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

mod support;

use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::Duration;

use nalgebra::Isometry3;
use robot_adapter::config::load_jog;
use robot_adapter::jog::parse_camera_increment_mm_deg;
use robot_adapter::ur::RtdeClient;
use robot_adapter::ur::driver::isometry_from_pose_vector;
use robot_adapter::ur::rtde::Value;
use support::spawn_listening;

const VS_ROBOT: &str = env!("CARGO_BIN_EXE_vs-robot");
const VS_FAKE_UR: &str = env!("CARGO_BIN_EXE_vs-fake-ur");

fn shipped(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config")
        .join(name)
}

/// A `vs-fake-ur` process on free ports; killed on drop.
struct FakeUr {
    child: Child,
    rtde: SocketAddr,
    script: SocketAddr,
}

impl FakeUr {
    fn spawn(extra: &[&str]) -> FakeUr {
        let (child, line) = spawn_listening(
            Command::new(VS_FAKE_UR)
                .args(["--rtde-port", "0", "--script-port", "0"])
                .args(extra),
            "vs-fake-ur",
        );
        // "listening on rtde ADDR script ADDR"
        let words: Vec<&str> = line.split_whitespace().collect();
        let (rtde, script) = match words.as_slice() {
            ["listening", "on", "rtde", r, "script", s] => (r.parse().unwrap(), s.parse().unwrap()),
            _ => panic!("unexpected first line {line:?}"),
        };
        FakeUr {
            child,
            rtde,
            script,
        }
    }

    /// The TCP pose, read by a client of its own (as any RTDE client would).
    fn pose(&self) -> Isometry3<f64> {
        let mut c = RtdeClient::connect(self.rtde, Duration::from_secs(2)).unwrap();
        // Refused by `--refuse-protocol`; the fake serves the v2 setup anyway.
        c.negotiate_protocol_version().ok();
        c.setup_outputs(&["actual_TCP_pose"], 125.0).unwrap();
        c.start().unwrap();
        let mut v = Vec::new();
        c.wait_package(&mut v, Duration::from_secs(2)).unwrap();
        match v.as_slice() {
            [Value::Vector6d(p)] => isometry_from_pose_vector(p),
            other => panic!("{other:?}"),
        }
    }

    /// config/robot-ur.toml with this fake's ports.
    fn config(&self, dir: &Path) -> PathBuf {
        let text = std::fs::read_to_string(shipped("robot-ur.toml")).unwrap();
        let text = text
            .replace(
                "rtde_port = 30004",
                &format!("rtde_port = {}", self.rtde.port()),
            )
            .replace(
                "script_port = 30002",
                &format!("script_port = {}", self.script.port()),
            );
        std::fs::create_dir_all(dir).unwrap();
        let p = dir.join("robot-ur.toml");
        std::fs::write(&p, text).unwrap();
        p
    }
}

impl Drop for FakeUr {
    fn drop(&mut self) {
        self.child.kill().ok();
        self.child.wait().ok();
    }
}

fn tmp(test: &str) -> PathBuf {
    std::env::temp_dir().join(format!("vservo-ur-bin-{}-{test}", std::process::id()))
}

fn jog(config: &Path, extra: &[&str], increment: &[&str]) -> Output {
    Command::new(VS_ROBOT)
        .args(["jog", "--config"])
        .arg(config)
        .args(extra)
        .arg("--camera-increment")
        .args(increment)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn jog_moves_the_fakes_tcp_by_eq_16() {
    let fake = FakeUr::spawn(&["--start", "725.440,68.346,936.153,-174.0019,6.4271,62.0714"]);
    let dir = tmp("eq16");
    let config = fake.config(&dir);
    let before = fake.pose();
    let inc = ["10", "-5", "8", "1.5", "-1", "2"];
    let out = jog(&config, &["--driver", "ur", "--address", "127.0.0.1"], &inc);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let report = text(&out.stdout);
    assert!(report.contains("driver: ur"), "{report}");
    let after = fake.pose();
    let s = load_jog(&config, None, None).unwrap();
    let values: Vec<f64> = inc.iter().map(|v| v.parse().unwrap()).collect();
    let increment = parse_camera_increment_mm_deg(<[f64; 6]>::try_from(values).unwrap());
    let want = before * s.hand_eye.end_effector_motion(&increment);
    let dt = (after.translation.vector - want.translation.vector).norm();
    let dr = after.rotation.angle_to(&want.rotation);
    assert!(
        dt < 1e-9 && dr < 1e-9,
        "{dt} m, {dr} rad from eq 16\n{report}"
    );
    let moved = (after.translation.vector - before.translation.vector).norm();
    assert!(moved > 0.005, "moved {moved} m");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_input_at_start_is_a_clear_error_and_nothing_moves() {
    let cases: [(&[&str], i32, &str); 4] = [
        (
            &["--refuse-protocol"],
            2,
            "the controller refused RTDE protocol version 2",
        ),
        (
            &["--missing-variable", "output_int_register_0"],
            2,
            "output_int_register_0: NOT_FOUND",
        ),
        (&["--robot-mode", "5"], 2, "idle"),
        (
            &["--program-does-not-start"],
            1,
            "the control program did not start",
        ),
    ];
    for (extra, code, want) in cases {
        let fake = FakeUr::spawn(extra);
        let dir = tmp("bad");
        let config = fake.config(&dir);
        let before = fake.pose();
        let out = jog(&config, &[], &["10", "0", "0", "0", "0", "0"]);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{extra:?}: {err}");
        assert!(err.contains(want), "{extra:?}: {err}");
        let after = fake.pose();
        assert!(
            (after.translation.vector - before.translation.vector).norm() < 1e-12,
            "{extra:?}: moved"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
    // Nothing listening: a runtime failure naming the address.
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let dir = tmp("refused");
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("robot-ur.toml");
    let t = std::fs::read_to_string(shipped("robot-ur.toml")).unwrap();
    std::fs::write(
        &config,
        t.replace("rtde_port = 30004", &format!("rtde_port = {port}")),
    )
    .unwrap();
    let out = jog(&config, &[], &["1", "0", "0", "0", "0", "0"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("connecting to RTDE") && err.contains(&format!("127.0.0.1:{port}")),
        "{err}"
    );
    // A bad [ur] key: exit 2 naming it, before anything is contacted.
    std::fs::write(
        &config,
        t.replace("frequency_hz = 125.0", "frequency_hz = 900.0"),
    )
    .unwrap();
    let out = jog(&config, &[], &["1", "0", "0", "0", "0", "0"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("ur.frequency_hz") && err.contains("[1, 500]"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
