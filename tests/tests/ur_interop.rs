//! vs-fake-ur against a real RTDE client: ur_rtde's `rtde_receive.RTDEReceiveInterface`
//! (Python, the ur-rtde wheel of tools/python/requirements.txt) connects to the fake on
//! 127.0.0.1:30004 (the port ur_rtde always uses), negotiates, sets up its own recipe of ~60
//! variables at 500 Hz (e-Series) and reads the TCP pose; `vs-robot jog --driver ur` moves the
//! arm meanwhile, and the pose ur_rtde reads afterwards is the start pose times eq 16's flange
//! motion. So the fake speaks RTDE as a controller does, and the driver tested against it is
//! tested against the protocol.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use robot_adapter::config::load_jog;
use robot_adapter::jog::parse_camera_increment_mm_deg;
use vservo_tests::rig::{free_port, start_arg};
use vservo_tests::{System, base_config, bin_dir, ensure_built, python, set};

/// Reads the pose, prints it, waits for a line on stdin, reads it again, prints it: one
/// connection across the jog (the driver is a second client meanwhile).
const READER: &str = r#"
import json, sys, time
import rtde_receive
r = rtde_receive.RTDEReceiveInterface("127.0.0.1")
def state():
    t0 = time.time()
    ts = r.getTimestamp()
    while r.getTimestamp() == ts and time.time() - t0 < 5:
        time.sleep(0.005)
    return {"connected": r.isConnected(), "timestamp": r.getTimestamp(),
            "pose": list(r.getActualTCPPose()), "q": list(r.getActualQ()),
            "robot_mode": r.getRobotMode(), "safety_mode": r.getSafetyMode(),
            "runtime_state": r.getRuntimeState()}
print(json.dumps(state()), flush=True)
sys.stdin.readline()
print(json.dumps(state()), flush=True)
r.disconnect()
"#;

fn pose(v: &serde_json::Value) -> Isometry3<f64> {
    let p: Vec<f64> = v["pose"]
        .as_array()
        .expect("pose")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect();
    assert_eq!(p.len(), 6, "{v}");
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_scaled_axis(Vector3::new(p[3], p[4], p[5])),
    )
}

#[test]
fn ur_rtde_reads_the_pose_eq_16_gives_after_a_jog() {
    ensure_built();
    let py = python::interpreter();
    let mut sys = System::new("urinterop");
    let script_port = free_port();
    sys.spawn_fake_ur("fake", 30004, script_port, &["--start", &start_arg()]);

    let mut reader = Command::new(&py)
        .args(["-c", READER])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python");
    let mut lines = BufReader::new(reader.stdout.take().expect("stdout")).lines();
    let mut next = |what: &str| -> serde_json::Value {
        match lines.next() {
            Some(Ok(l)) => serde_json::from_str(&l).unwrap_or_else(|e| panic!("{what}: {e}: {l}")),
            other => panic!("{what}: ur_rtde printed {other:?}\n{}", sys.logs()),
        }
    };
    let before = next("before the jog");
    assert_eq!(before["connected"], true, "{before}");
    assert_eq!(before["robot_mode"], 7, "running: {before}");
    assert_eq!(before["safety_mode"], 1, "normal: {before}");
    assert!(before["timestamp"].as_f64().unwrap() > 0.0, "{before}");
    let start = pose(&before);

    let mut robot = base_config("robot-ur.toml");
    set(&mut robot, "ur", "script_port", i64::from(script_port));
    let config = sys.config("robot-ur.toml", robot);
    let increment = ["12", "-6", "9", "1.5", "-2", "2.5"];
    let out = Command::new(bin_dir().join("vs-robot"))
        .args(["jog", "--config"])
        .arg(&config)
        .args([
            "--driver",
            "ur",
            "--address",
            "127.0.0.1",
            "--camera-increment",
        ])
        .args(increment)
        .env("RUST_LOG", "warn")
        .output()
        .expect("vs-robot jog");
    assert!(
        out.status.success(),
        "jog: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        sys.logs()
    );

    writeln!(reader.stdin.as_mut().expect("stdin")).expect("to python");
    let after = next("after the jog");
    assert_eq!(after["connected"], true, "{after}");
    assert!(
        after["timestamp"].as_f64().unwrap() > before["timestamp"].as_f64().unwrap(),
        "{after}"
    );
    let status = reader.wait().expect("python exit");
    assert!(status.success(), "ur_rtde reader: {status}");

    let s = load_jog(&config, None, None).unwrap();
    let values: Vec<f64> = increment.iter().map(|v| v.parse().unwrap()).collect();
    let inc = parse_camera_increment_mm_deg(<[f64; 6]>::try_from(values).unwrap());
    let want = start * s.hand_eye.end_effector_motion(&inc);
    let got = pose(&after);
    let dt = (got.translation.vector - want.translation.vector).norm();
    let dr = got.rotation.angle_to(&want.rotation);
    assert!(
        dt < 1e-9 && dr < 1e-9,
        "ur_rtde's pose {dt} m, {dr} rad from eq 16: {after}"
    );
    let moved = (got.translation.vector - start.translation.vector).norm();
    assert!(moved > 0.005, "moved {moved} m");
}
