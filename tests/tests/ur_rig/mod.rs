//! The UR closed loop's setup, shared by the tests that run it (`ur.rs`, `ur_interop.rs`):
//! vs-fake-ur at the scenario's start pose, vs-robot with the shipped robot-ur.toml pointed at
//! it, a settled-trigger camera and a step-mode controller.
#![allow(dead_code)] // each test binary uses its part
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use vservo_tests::{System, base_config, set};

/// The sim driver's initial pose in the shipped robot.toml: translation (mm), rpy (deg).
pub fn sim_initial_pose() -> ([f64; 3], [f64; 3]) {
    let robot = base_config("robot.toml");
    let sim = robot["sim"].as_table().expect("[sim] in robot.toml");
    let three = |key: &str| {
        let a = sim[key].as_array().expect("array");
        let v: Vec<f64> = a.iter().map(|x| x.as_float().expect("number")).collect();
        [v[0], v[1], v[2]]
    };
    (three("initial_translation_mm"), three("initial_rpy_deg"))
}

/// `--start` of the fake at [`sim_initial_pose`].
pub fn start_arg() -> String {
    let (t, r) = sim_initial_pose();
    format!("{},{},{},{},{},{}", t[0], t[1], t[2], r[0], r[1], r[2])
}

/// A port that was free a moment ago.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// Starts vs-fake-ur as daemon `name` on `rtde_port` and `script_port` (plus `extra`), and
/// waits until its RTDE port accepts connections.
pub fn spawn_fake_ur(
    sys: &mut System,
    name: &str,
    rtde_port: u16,
    script_port: u16,
    extra: &[&str],
) {
    let (r, s) = (rtde_port.to_string(), script_port.to_string());
    let mut args = vec!["--rtde-port", r.as_str(), "--script-port", s.as_str()];
    args.extend_from_slice(extra);
    sys.spawn_args(name, "vs-fake-ur", &args);
    let addr = SocketAddr::from(([127, 0, 0, 1], rtde_port));
    let t0 = Instant::now();
    while TcpStream::connect_timeout(&addr, Duration::from_millis(100)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "vs-fake-ur does not listen on {addr}\n{}",
            sys.logs()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The configs of one UR closed loop (written into the system's directory).
pub struct UrRig {
    pub robot: PathBuf,
    pub camera: PathBuf,
    pub controller: PathBuf,
    pub rtde_port: u16,
}

/// Starts vs-fake-ur ("fake", at the scenario's start, free ports, plus `fake_args`) and writes
/// the configs: the shipped robot-ur.toml pointed at it with fast moves (500 mm/s, 180°/s, the
/// envelope's speed bound raised to match), the base camera on the settled trigger, a
/// step-mode controller. Starts no daemon.
pub fn ur_rig(sys: &mut System, fake_args: &[&str]) -> UrRig {
    let (rtde_port, script_port) = (free_port(), free_port());
    let start = start_arg();
    let mut args = vec!["--start", start.as_str()];
    args.extend_from_slice(fake_args);
    spawn_fake_ur(sys, "fake", rtde_port, script_port, &args);
    let mut robot = base_config("robot-ur.toml");
    assert_eq!(robot["driver"].as_str(), Some("ur"));
    set(&mut robot, "ur", "rtde_port", i64::from(rtde_port));
    set(&mut robot, "ur", "script_port", i64::from(script_port));
    set(&mut robot, "ur", "translation_speed_mm_s", 500.0);
    set(&mut robot, "ur", "rotation_speed_deg_s", 180.0);
    set(&mut robot, "safety", "max_speed_mm_s", 500.0);
    let robot = sys.config("robot.toml", robot);
    let mut camera = base_config("camera.toml");
    set(&mut camera, "trigger", "mode", "settled");
    let camera = sys.config("camera.toml", camera);
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "step");
    let controller = sys.config("controller.toml", ctl);
    UrRig {
        robot,
        camera,
        controller,
        rtde_port,
    }
}
