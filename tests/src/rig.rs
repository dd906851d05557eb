//! The closed loop on a fake robot controller (`vs-fake-hses`, `vs-fake-ur`), shared by the
//! tests that run it: the fake at the scenario's start pose, vs-robot with the shipped
//! robot-hses.toml / robot-ur.toml pointed at it, a settled-trigger camera and a step-mode
//! controller; and the checks those runs share.

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::PathBuf;
use std::time::Duration;

use ipc_types::RobotState;
use nalgebra::{Quaternion, UnitQuaternion};

use crate::{DESIRED_EE_M, MotionState, Observer, System, base_config, distance, set};

/// The sim driver's initial pose in the shipped robot.toml: translation (mm), rpy (deg). A
/// fake starts there, so its loop is the same scenario as with the sim driver.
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

/// A fake's `--start` at [`sim_initial_pose`] (mm and degrees, R = Rz·Ry·Rx, as
/// `sim.initial_rpy_deg`).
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

/// How far `state`'s pose is from `(translation_mm, rpy_deg)` (as [`sim_initial_pose`]): the
/// distance (m) and the rotation angle (rad).
pub fn pose_error(state: &RobotState, (t_mm, rpy_deg): ([f64; 3], [f64; 3])) -> (f64, f64) {
    let [x, y, z, w] = state.rotation_xyzw;
    let q = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    let [r, p, yaw] = rpy_deg.map(f64::to_radians);
    let angle = q.angle_to(&UnitQuaternion::from_euler_angles(r, p, yaw));
    (distance(state.translation_m, t_mm.map(|v| v * 1e-3)), angle)
}

/// The configs of one closed loop on a fake (written into the system's directory).
pub struct Rig {
    pub robot: PathBuf,
    pub camera: PathBuf,
    pub controller: PathBuf,
}

impl System {
    /// Starts vs-fake-hses ("fake", `--start` at [`sim_initial_pose`], plus `fake_args`) and
    /// writes the loop's configs with the shipped robot-hses.toml pointed at it (see
    /// [`System::fake_rig`]). Starts no daemon.
    pub fn hses_rig(&mut self, fake_args: &[&str]) -> Rig {
        let start = start_arg();
        let mut args = vec!["--start", start.as_str()];
        args.extend_from_slice(fake_args);
        let addr = self.spawn_fake_hses("fake", &args);
        let mut robot = base_config("robot-hses.toml");
        assert_eq!(robot["driver"].as_str(), Some("hses"));
        set(&mut robot, "hses", "address", addr.to_string());
        self.fake_rig(robot, "hses")
    }

    /// Starts vs-fake-ur ("fake", at [`sim_initial_pose`], free ports, plus `fake_args`) and
    /// writes the loop's configs with the shipped robot-ur.toml pointed at it (see
    /// [`System::fake_rig`]). Starts no daemon.
    pub fn ur_rig(&mut self, fake_args: &[&str]) -> Rig {
        let (rtde_port, script_port) = (free_port(), free_port());
        let start = start_arg();
        let mut args = vec!["--start", start.as_str()];
        args.extend_from_slice(fake_args);
        self.spawn_fake_ur("fake", rtde_port, script_port, &args);
        let mut robot = base_config("robot-ur.toml");
        assert_eq!(robot["driver"].as_str(), Some("ur"));
        set(&mut robot, "ur", "rtde_port", i64::from(rtde_port));
        set(&mut robot, "ur", "script_port", i64::from(script_port));
        self.fake_rig(robot, "ur")
    }

    /// Writes the configs of a loop on a fake: `robot` (pointed at the fake) with fast moves in
    /// its `[driver]` section (500 mm/s, 180°/s, the envelope's speed bound raised to match:
    /// vs-robot refuses a driver faster than it), the base camera on the settled trigger, a
    /// step-mode controller.
    fn fake_rig(&self, mut robot: toml::Table, driver: &str) -> Rig {
        set(&mut robot, driver, "translation_speed_mm_s", 500.0);
        set(&mut robot, driver, "rotation_speed_deg_s", 180.0);
        set(&mut robot, "safety", "max_speed_mm_s", 500.0);
        let robot = self.config("robot.toml", robot);
        let mut camera = base_config("camera.toml");
        set(&mut camera, "trigger", "mode", "settled");
        let camera = self.config("camera.toml", camera);
        let mut ctl = base_config("controller.toml");
        set(&mut ctl, "", "mode", "step");
        let controller = self.config("controller.toml", ctl);
        Rig {
            robot,
            camera,
            controller,
        }
    }

    /// Starts vs-fake-ur as daemon `name` on `rtde_port` and `script_port` (plus `extra`), and
    /// waits until its RTDE port accepts connections.
    pub fn spawn_fake_ur(&mut self, name: &str, rtde_port: u16, script_port: u16, extra: &[&str]) {
        let (r, s) = (rtde_port.to_string(), script_port.to_string());
        let mut args = vec!["--rtde-port", r.as_str(), "--script-port", s.as_str()];
        args.extend_from_slice(extra);
        self.spawn_args(name, "vs-fake-ur", &args);
        let addr = SocketAddr::from(([127, 0, 0, 1], rtde_port));
        self.poll_until(
            Duration::from_secs(10),
            Duration::from_millis(20),
            || format!("vs-fake-ur does not listen on {addr}"),
            || TcpStream::connect_timeout(&addr, Duration::from_millis(100)).ok(),
        );
    }

    /// Starts vs-robot ("robot") on `rig`, waits until it reports `Settled` and checks that
    /// the pose it read from the fake is [`sim_initial_pose`] within `(m, rad)`; an observer
    /// of the system.
    pub fn start_robot_on_fake(&mut self, rig: &Rig, (tol_m, tol_rad): (f64, f64)) -> Observer {
        let mut obs = self.observer();
        self.spawn("robot", "vs-robot", &rig.robot, &[]);
        self.wait_until(
            &mut obs,
            Duration::from_secs(10),
            "vs-robot did not come up on the fake",
            |o| o.robot_motion() == Some(MotionState::Settled),
        );
        let first = obs.robot.expect("robot state");
        let (dt, dr) = pose_error(&first, sim_initial_pose());
        assert!(
            dt < tol_m && dr < tol_rad,
            "initial pose {dt} m, {dr} rad off: {first:?}"
        );
        obs
    }

    /// Starts the camera and the controller of `rig` (vs-robot is up) and waits until the
    /// controller has exited 0 (25 s at most); the path of its summary.
    pub fn servo_on_fake(&mut self, rig: &Rig) -> PathBuf {
        self.spawn("camera", "vs-camera", &rig.camera, &[]);
        let summary = self.spawn_controller_with_summary(&rig.controller);
        self.wait_exit_ok("controller", Duration::from_secs(25));
        summary
    }

    /// After a converged run: waits until the robot holds, checks that it holds within 3 cm of
    /// [`DESIRED_EE_M`] and that it rejected no command (deadline, sequence, limit, invalid,
    /// envelope); its state.
    pub fn robot_held_at_desired(&self, obs: &mut Observer) -> RobotState {
        self.wait_until(obs, Duration::from_secs(3), "robot not holding", |o| {
            o.robot_motion() == Some(MotionState::Holding)
        });
        let end = obs.robot.expect("robot state");
        let err = distance(end.translation_m, DESIRED_EE_M);
        assert!(
            err < 0.03,
            "end effector {err:.4} m from the desired position"
        );
        assert_eq!(
            (
                end.rejected_deadline,
                end.rejected_sequence,
                end.rejected_limit,
                end.rejected_invalid,
                end.rejected_envelope
            ),
            (0, 0, 0, 0, 0),
            "{end:?}\n{}",
            self.logs()
        );
        end
    }

    /// Kills the fake ("fake") and checks that the robot's state turns to `Fault` within 5 s:
    /// it really was the fake that moved.
    pub fn kill_fake_and_see_the_fault(&mut self, obs: &mut Observer) {
        self.kill("fake");
        assert!(
            obs.wait_for(Duration::from_secs(5), |o| o.robot_motion()
                == Some(MotionState::Fault)),
            "robot state without the controller: {:?}\n{}",
            obs.robot_motion(),
            self.logs()
        );
    }
}
