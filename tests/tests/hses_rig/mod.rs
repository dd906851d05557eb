//! The HSES closed loop's setup, shared by the tests that run it (`hses.rs`, `hses_fault.rs`,
//! `hses_chaos.rs`): vs-fake-hses at the scenario's start pose, vs-robot with the shipped
//! robot-hses.toml pointed at it, a settled-trigger camera and a step-mode controller.
#![allow(dead_code)] // each test binary uses its part
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::PathBuf;

use vservo_tests::{System, base_config, set};

/// The sim driver's initial pose in the shipped robot.toml: translation (mm), rpy (deg). The
/// fake starts there, so the loop is the same scenario as with the sim driver.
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

/// The configs of one HSES closed loop (written into the system's directory).
pub struct HsesRig {
    pub robot: PathBuf,
    pub camera: PathBuf,
    pub controller: PathBuf,
}

/// Starts vs-fake-hses ("fake", `--start` at [`sim_initial_pose`], plus `fake_args`) and
/// writes the configs: the shipped robot-hses.toml pointed at it with fast moves (500 mm/s,
/// 180°/s, the envelope's speed bound raised to match: vs-robot refuses a driver faster than
/// it), the base camera on the settled trigger, a step-mode controller. Starts no daemon.
pub fn hses_rig(sys: &mut System, fake_args: &[&str]) -> HsesRig {
    let (t_mm, rpy_deg) = sim_initial_pose();
    let start = format!(
        "{},{},{},{},{},{}",
        t_mm[0], t_mm[1], t_mm[2], rpy_deg[0], rpy_deg[1], rpy_deg[2]
    );
    let mut args = vec!["--start", start.as_str()];
    args.extend_from_slice(fake_args);
    let addr = sys.spawn_fake_hses("fake", &args);
    let mut robot = base_config("robot-hses.toml");
    assert_eq!(robot["driver"].as_str(), Some("hses"));
    set(&mut robot, "hses", "address", addr.to_string());
    set(&mut robot, "hses", "translation_speed_mm_s", 500.0);
    set(&mut robot, "hses", "rotation_speed_deg_s", 180.0);
    set(&mut robot, "safety", "max_speed_mm_s", 500.0);
    let robot = sys.config("robot.toml", robot);
    let mut camera = base_config("camera.toml");
    set(&mut camera, "trigger", "mode", "settled");
    let camera = sys.config("camera.toml", camera);
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "step");
    let controller = sys.config("controller.toml", ctl);
    HsesRig {
        robot,
        camera,
        controller,
    }
}
