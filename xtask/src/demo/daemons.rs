//! The demo over the real daemons: vs-robot, vs-camera and vs-controller as separate processes
//! in their own iceoryx2 system, once per law.

use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use controller::config::{ControllerConfig, validate};
use controller::summary::Summary;
use ipc_types::ipc::{self, IpcSettings, Receiver};
use ipc_types::{RobotState, services};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;

use super::{DemoArgs, DemoRun, DemoSummary, Pids, PoseError, print_table, write_summary};
use crate::procs::{Daemon, build, load_config, read_json, section};

/// The laws the demo compares: (kind, translation_term) as in controller.toml; the shipped
/// default first.
const LAWS: [(&str, &str); 3] = [
    ("two-half-d", "full"),
    ("traditional", "full"),
    ("rotational-compensation", "full"),
];

#[derive(Deserialize)]
struct Scenario {
    desired_end_effector: PoseMmDeg,
}

#[derive(Deserialize)]
struct PoseMmDeg {
    translation_mm: [f64; 3],
    rpy_deg: [f64; 3],
}

impl PoseMmDeg {
    fn isometry(&self) -> Isometry3<f64> {
        let [r, p, y] = self.rpy_deg.map(f64::to_radians);
        let t = Vector3::from(self.translation_mm) * 1e-3;
        Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_euler_angles(r, p, y),
        )
    }
}

fn write_config(dir: &Path, name: &str, t: toml::Table, ipc: &IpcSettings) -> Result<PathBuf> {
    Ok(crate::procs::write_config(&dir.join(name), t, ipc)?)
}

/// With `driver = "ur"`: vs-fake-ur on the configuration's ports at the sim driver's initial
/// pose (the same scenario), once its RTDE port accepts connections.
fn start_fake_ur(bins: &Path, dir: &Path, robot: &toml::Table) -> Result<Option<Daemon>> {
    if robot.get("driver").and_then(|v| v.as_str()) != Some("ur") {
        return Ok(None);
    }
    let ur = robot.get("ur").and_then(|v| v.as_table());
    let port = |key: &str, default: i64| {
        ur.and_then(|t| t.get(key))
            .and_then(toml::Value::as_integer)
            .unwrap_or(default)
    };
    let (rtde, script) = (port("rtde_port", 30004), port("script_port", 30002));
    let sim = load_config("robot.toml")?;
    let three = |key: &str| -> Vec<String> {
        sim.get("sim")
            .and_then(|t| t.get(key))
            .and_then(|v| v.as_array())
            .map(|a| a.iter().map(ToString::to_string).collect())
            .unwrap_or_default()
    };
    let mut start = three("initial_translation_mm");
    start.extend(three("initial_rpy_deg"));
    let mut cmd = Command::new(bins.join("vs-fake-ur"));
    cmd.args([
        "--rtde-port",
        &rtde.to_string(),
        "--script-port",
        &script.to_string(),
    ])
    .args(["--start", &start.join(",")]);
    let fake = Daemon::spawn("vs-fake-ur", cmd, &dir.join("fake-ur.log"))?;
    let addr = SocketAddr::from(([127, 0, 0, 1], u16::try_from(rtde).unwrap_or(30004)));
    let t0 = Instant::now();
    while TcpStream::connect_timeout(&addr, Duration::from_millis(100)).is_err() {
        if t0.elapsed() > Duration::from_secs(10) {
            bail!(
                "vs-fake-ur does not listen on {addr} (log in {})",
                dir.display()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(Some(fake))
}

pub fn run(args: &DemoArgs) -> Result<()> {
    let bins = build(false)?;
    let robot_config = load_config(&args.robot)?;
    let driver = robot_config
        .get("driver")
        .and_then(|v| v.as_str())
        .unwrap_or("?")
        .to_owned();
    if driver == "ur" {
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        crate::run_step(
            "building vs-fake-ur",
            vservo_tests::procs::build_command(cargo, &["vs-fake-ur"], false),
        )?;
    }
    let scenario: Scenario = {
        let path = crate::root().join("config/scenario.toml");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
    };
    let desired = scenario.desired_end_effector.isometry();
    let source = load_config(&args.camera)?
        .get("source")
        .and_then(|v| v.as_str())
        .unwrap_or("?")
        .to_owned();
    println!(
        "\nvservo demo: vs-robot ({driver} driver, config/{}), vs-camera ({source}, config/{}) and\n\
         vs-controller (step mode) as three processes over iceoryx2, with the configs in config/\n\
         (paper camera, Table I target, 5° / 200 mm per step, lambda 0.6, depths from eq 4 after\n\
         a probe motion).{}\n",
        args.robot,
        args.camera,
        if driver == "ur" {
            " vs-robot drives a vs-fake-ur over RTDE."
        } else {
            ""
        }
    );
    // A turned start: the shipped law only (the others' behaviour there is the study's,
    // docs/STUDY.md "rotz 180°").
    let laws = if args.start_rotz_deg.is_some() {
        &LAWS[..1]
    } else {
        &LAWS[..]
    };
    if let Some(deg) = args.start_rotz_deg {
        if driver != "sim" {
            bail!(
                "--start-rotz-deg sets the sim driver's start: use a robot.toml with driver = \"sim\""
            );
        }
        println!(
            "start: the desired camera turned {deg}° about its optical axis, on a 0.2 x 0.14 m \
             target 0.6 m in front of it (controller.toml's desired features replaced by its view)\n"
        );
    }
    let mut runs = Vec::new();
    for &(kind, term) in laws {
        let dir = crate::target_dir().join("demo").join(kind);
        std::fs::create_dir_all(&dir)?;
        let ipc = IpcSettings {
            prefix: format!("vsdemo{}_{}_", std::process::id(), runs.len()),
            root_path: Some(format!("{}/", dir.join("ipc").display())),
            ..IpcSettings::default()
        };
        let mut controller = load_config("controller.toml")?;
        let mut camera_config = load_config(&args.camera)?;
        let mut robot_config = robot_config.clone();
        if let Some(deg) = args.start_rotz_deg {
            vservo_tests::scene::turned_start(
                &mut camera_config,
                &mut controller,
                &mut robot_config,
                &desired,
                deg.to_radians(),
            )
            .with_context(|| format!("config/{}", args.camera))?;
        }
        let law = section(&mut controller, "law");
        law.insert("kind".into(), kind.into());
        law.insert("translation_term".into(), term.into());
        let c_cfg = write_config(&dir, "controller.toml", controller, &ipc)?;
        // The pattern's points, as the controller reads them: every step must see them all.
        let points = ipc_types::config::load::<ControllerConfig>(&c_cfg)
            .and_then(|c| validate(&c_cfg, &c))
            .with_context(|| format!("{kind}: the controller's configuration"))?
            .desired
            .len();
        write_config(&dir, "robot.toml", robot_config.clone(), &ipc)?;
        write_config(&dir, "camera.toml", camera_config, &ipc)?;
        let summary_path = dir.join("summary.json");
        let _ = std::fs::remove_file(&summary_path);

        let node = ipc::open_node("vs-demo", &ipc).context("opening the demo's node")?;
        let no_args: &[&str] = &[];
        let mut fake = start_fake_ur(&bins, &dir, &robot_config)?;
        let mut robot = Daemon::start_in(&bins, &dir, "robot", no_args)?;
        let mut camera = Daemon::start_in(&bins, &dir, "camera", no_args)?;
        let states = {
            let start = Instant::now();
            loop {
                match Receiver::<RobotState>::open(&node, services::ROBOT_STATE) {
                    Ok(r) => break r,
                    Err(e) if start.elapsed() > Duration::from_secs(10) => {
                        bail!("robot state stream did not appear: {e}")
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(50)),
                }
            }
        };
        let mut controller = Daemon::start_in(
            &bins,
            &dir,
            "controller",
            &[std::ffi::OsStr::new("--summary"), summary_path.as_os_str()],
        )?;
        let pids = Pids {
            camera: camera.id(),
            controller: controller.id(),
            robot: robot.id(),
        };
        let start = Instant::now();
        let code = loop {
            if let Some(s) = controller.try_wait() {
                break s.code();
            }
            if start.elapsed() > Duration::from_secs(args.timeout_s) {
                let _ = controller.terminate(Duration::from_secs(5));
                bail!(
                    "{kind}: no convergence within {} s (logs in {})",
                    args.timeout_s,
                    dir.display()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        // The robot's final pose, once it has settled after the last command.
        std::thread::sleep(Duration::from_millis(300));
        let last = states.latest().ok().flatten();
        let camera_code = camera.terminate(Duration::from_secs(5))?.code();
        let robot_code = robot.terminate(Duration::from_secs(5))?.code();
        if let Some(f) = fake.as_mut() {
            f.terminate(Duration::from_secs(5))?;
        }
        drop(states);
        drop(node);

        // Read with the type vs-controller writes it with (controller::summary).
        let summary: Summary = read_json(&summary_path)
            .with_context(|| format!("{kind}: controller exited {code:?} without a summary"))?;

        // `features_in_view` is a count of valid points, not a flag.
        let in_view = summary
            .rows
            .iter()
            .all(|r| usize::from(r.features_in_view) == points);
        let (t_mm, r_deg) = match &last {
            Some(s) => {
                let e = desired.inverse() * vservo_tests::scene::state_pose(s);
                let t = e.translation.vector * 1e3;
                let r = e.rotation.scaled_axis().map(f64::to_degrees);
                ([t.x, t.y, t.z], [r.x, r.y, r.z])
            }
            None => ([f64::NAN; 3], [f64::NAN; 3]),
        };
        println!("== {kind} (translation term: {term}) ==");
        print_table(&summary.rows);
        let converged = summary.converged;
        println!(
            "  {} after {} steps (controller exit {code:?}, camera {camera_code:?}, robot \
             {robot_code:?}); final end-effector pose error ({:.2} mm, {:.2} mm, {:.2} mm, \
             {:.2}°, {:.2}°, {:.2}°)\n",
            if converged {
                "converged"
            } else {
                "NOT converged"
            },
            summary.steps,
            t_mm[0],
            t_mm[1],
            t_mm[2],
            r_deg[0],
            r_deg[1],
            r_deg[2]
        );
        runs.push(DemoRun {
            law: kind.into(),
            translation_term: term.into(),
            converged,
            steps: summary.steps,
            final_pose_error: PoseError {
                translation_mm: t_mm,
                rotation_deg: r_deg,
            },
            features_in_view_every_step: in_view,
            mode: None,
            pids: Some(pids),
            messages: Some(summary.messages),
        });
        let _ = std::fs::remove_dir_all(dir.join("ipc"));
    }
    let all_converged = runs.iter().all(|r| r.converged);
    write_summary(&DemoSummary { runs })?;
    if !all_converged {
        bail!("a run did not converge");
    }
    Ok(())
}
