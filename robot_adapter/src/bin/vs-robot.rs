//! `vs-robot run --config robot.toml`: the robot daemon. Receives PoseCommands, checks them
//! against its own limits, deadline and sequence, converts each camera increment into an
//! end-effector motion with the hand-eye matrix (eq 16), drives the robot, and publishes
//! RobotState at a fixed rate and on every change.
//!
//! Exit codes: 0 on SIGINT/SIGTERM, 1 on a runtime failure, 2 on a bad configuration.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use clap::{Parser, Subcommand};
use controller::handeye::{HandEye, HandEyeError};
use ipc_types::config::{Check, ConfigError, IpcSection, load};
use ipc_types::iceoryx2::prelude::{CallbackProgression, WaitSetAttachmentId};
use ipc_types::iceoryx2::waitset::WaitSetRunResult;
use ipc_types::ipc::{self, IpcSettings, Receiver, Sender, Svc, monotonic_ns};
use ipc_types::{Header, MotionState, PoseCommand, RobotState, services};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use robot_adapter::driver::{Accepted, CommandGate, RobotDriver, StepLimits};
use robot_adapter::sim::{SimConfig, SimDriver};
use serde::Deserialize;
use tracing::{error, info, warn};

#[derive(Parser)]
#[command(name = "vs-robot", version, about = "vservo robot daemon")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the robot daemon.
    Run {
        /// The robot's TOML configuration.
        #[arg(long)]
        config: PathBuf,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotConfig {
    /// `sim` (the HSES driver is wired in by its own work).
    driver: String,
    #[serde(default)]
    ipc: IpcSection,
    #[serde(default)]
    limits: LimitsSection,
    #[serde(default)]
    hand_eye: HandEyeSection,
    #[serde(default)]
    state: StateSection,
    #[serde(default)]
    sim: SimSection,
    /// Settings of the HSES driver, read by that driver (accepted here so a file can carry them).
    #[serde(default)]
    #[allow(dead_code)]
    hses: Option<toml::Table>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct LimitsSection {
    max_translation_step_mm: f64,
    max_rotation_step_deg: f64,
}

impl Default for LimitsSection {
    fn default() -> Self {
        Self {
            max_translation_step_mm: 200.0,
            max_rotation_step_deg: 5.0,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct HandEyeSection {
    /// M_ex's rotation block, row-major (camera frame in the end-effector frame).
    rotation: [[f64; 3]; 3],
    translation_mm: [f64; 3],
    /// Largest Frobenius distance from the nearest rotation that is accepted.
    orthonormal_tolerance: f64,
}

impl Default for HandEyeSection {
    fn default() -> Self {
        let t = HandEye::PAPER_TRANSLATION_M;
        Self {
            rotation: HandEye::PAPER_ROTATION,
            translation_mm: [t[0] * 1e3, t[1] * 1e3, t[2] * 1e3],
            orthonormal_tolerance: 0.1,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct StateSection {
    /// RobotState publication rate (also the motion and watchdog update rate).
    rate_hz: f64,
}

impl Default for StateSection {
    fn default() -> Self {
        Self { rate_hz: 100.0 }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct SimSection {
    motion_time_ms: f64,
    /// Initial end-effector position in the base frame.
    initial_translation_mm: [f64; 3],
    /// Initial end-effector orientation: roll, pitch, yaw about the base x, y, z axes
    /// (R = Rz(yaw)·Ry(pitch)·Rx(roll)).
    initial_rpy_deg: [f64; 3],
    noise_translation_mm: f64,
    noise_rotation_deg: f64,
    seed: u64,
}

impl Default for SimSection {
    fn default() -> Self {
        // The scenario of config/robot.toml: 30° from the desired pose, all points in view.
        Self {
            motion_time_ms: 50.0,
            initial_translation_mm: [725.440, 68.346, 936.153],
            initial_rpy_deg: [-174.0019, 6.4271, 62.0714],
            noise_translation_mm: 0.0,
            noise_rotation_deg: 0.0,
            seed: 1,
        }
    }
}

/// Everything the daemon needs, validated.
struct Settings {
    ipc: IpcSettings,
    limits: StepLimits,
    hand_eye: HandEye,
    state_period: Duration,
    sim: SimConfig,
}

fn validate(path: &Path, c: &RobotConfig) -> Result<Settings, ConfigError> {
    let check = Check::new(path);
    if c.driver != "sim" {
        let allowed = if c.driver == "hses" {
            "\"sim\" (the hses driver is not wired into this build yet)"
        } else {
            "\"sim\""
        };
        return Err(check.invalid("driver", &format!("{:?}", c.driver), allowed));
    }
    let ipc = c.ipc.settings(&check)?;
    let limits = StepLimits {
        max_translation_m: check.range_open_low(
            "limits.max_translation_step_mm",
            c.limits.max_translation_step_mm,
            0.0,
            1000.0,
        )? * 1e-3,
        max_rotation_rad: check
            .range_open_low(
                "limits.max_rotation_step_deg",
                c.limits.max_rotation_step_deg,
                0.0,
                45.0,
            )?
            .to_radians(),
    };
    let he = &c.hand_eye;
    let tol = check.range_open_low(
        "hand_eye.orthonormal_tolerance",
        he.orthonormal_tolerance,
        0.0,
        1.0,
    )?;
    check.finite("hand_eye.translation_mm", &he.translation_mm)?;
    let t_m = he.translation_mm.map(|v| v * 1e-3);
    let hand_eye = HandEye::from_matrix(he.rotation, t_m, tol).map_err(|e| match e {
        HandEyeError::NotOrthonormal {
            deviation,
            tolerance,
        } => check.invalid(
            "hand_eye.rotation",
            &format!("(deviation {deviation:.4} from the nearest rotation)"),
            &format!("a deviation up to hand_eye.orthonormal_tolerance = {tolerance}"),
        ),
        other => check.invalid("hand_eye.rotation", &other, "a proper rotation matrix"),
    })?;
    let rate = check.range("state.rate_hz", c.state.rate_hz, 1.0, 1000.0)?;
    let s = &c.sim;
    let motion_ms = check.range("sim.motion_time_ms", s.motion_time_ms, 1.0, 60_000.0)?;
    check.finite("sim.initial_translation_mm", &s.initial_translation_mm)?;
    check.finite("sim.initial_rpy_deg", &s.initial_rpy_deg)?;
    let nt = check.range(
        "sim.noise_translation_mm",
        s.noise_translation_mm,
        0.0,
        10.0,
    )?;
    let nr = check.range("sim.noise_rotation_deg", s.noise_rotation_deg, 0.0, 5.0)?;
    let [r, p, y] = s.initial_rpy_deg.map(f64::to_radians);
    let initial_pose = Isometry3::from_parts(
        Translation3::from(Vector3::from(s.initial_translation_mm.map(|v| v * 1e-3))),
        UnitQuaternion::from_euler_angles(r, p, y),
    );
    Ok(Settings {
        ipc,
        limits,
        hand_eye,
        state_period: Duration::from_secs_f64(1.0 / rate),
        sim: SimConfig {
            initial_pose,
            motion_time_ns: (motion_ms * 1e6) as u64,
            noise_translation_m: nt * 1e-3,
            noise_rotation_rad: nr.to_radians(),
            seed: s.seed,
        },
    })
}

fn main() -> ExitCode {
    init_logging();
    let Command::Run { config } = Cli::parse().command;
    let settings = match load::<RobotConfig>(&config).and_then(|c| validate(&config, &c)) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("vs-robot: configuration error: {e}");
            return ExitCode::from(2);
        }
    };
    match run(&settings) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            error!("vs-robot: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(std::io::stderr)
        .init();
}

/// Builds and sends RobotState messages.
struct StateOut {
    sender: Sender<RobotState>,
    session_ns: u64,
    seq: u64,
    executed: u32,
    last_motion: Option<MotionState>,
}

impl StateOut {
    fn publish(
        &mut self,
        pose: &Isometry3<f64>,
        motion: MotionState,
        settled_ns: u64,
        gate: &CommandGate,
    ) -> Result<()> {
        self.seq += 1;
        let t = pose.translation.vector;
        let q = pose.rotation.coords; // [x, y, z, w]
        let c = gate.counts;
        let msg = RobotState {
            header: Header {
                seq: self.seq,
                stamp_ns: monotonic_ns(),
            },
            session_ns: self.session_ns,
            translation_m: [t.x, t.y, t.z],
            rotation_xyzw: [q.x, q.y, q.z, q.w],
            last_command_seq: gate.last_seq(),
            command_session_ns: gate.session_ns(),
            settled_ns,
            executed: self.executed,
            rejected_deadline: c.deadline,
            rejected_sequence: c.sequence,
            rejected_limit: c.limit,
            rejected_invalid: c.invalid,
            motion_state: motion.as_u8(),
            _pad: [0; 3],
        };
        self.last_motion = Some(motion);
        self.sender.send(&msg).context("publishing RobotState")
    }
}

fn run(s: &Settings) -> Result<()> {
    info!(
        deviation = s.hand_eye.deviation,
        "hand-eye rotation orthonormalized (Frobenius distance to the given matrix)"
    );
    let node = ipc::open_node("vs-robot", &s.ipc)?;
    let commands = Receiver::<PoseCommand>::open(&node, services::COMMAND)?;
    let sender = Sender::<RobotState>::open(&node, services::ROBOT_STATE)?;
    // The loop only sees the trait: another driver (hses) is one more arm where `driver` is
    // validated.
    let mut driver: Box<dyn RobotDriver> = Box::new(SimDriver::new(s.sim));
    driver.configure().context("configuring the driver")?;
    driver.activate().context("activating the driver")?;
    info!(driver = driver.name(), "robot active");

    let mut gate = CommandGate::new(s.limits);
    let mut out = StateOut {
        sender,
        session_ns: monotonic_ns(),
        seq: 0,
        executed: 0,
        last_motion: None,
    };
    // Deadline of the newest accepted motion: when it passes without a newer command the robot
    // holds (a dead controller must not leave the robot moving).
    let mut watchdog_deadline: Option<u64> = None;

    let ws = ipc::waitset()?;
    let cmd_guard = ws
        .attach_notification(commands.listener())
        .map_err(|e| anyhow!("attaching the command listener: {e:?}"))?;
    let tick_guard = ws
        .attach_interval(s.state_period)
        .map_err(|e| anyhow!("attaching the state interval: {e:?}"))?;

    let st = driver.read_state(monotonic_ns())?;
    let mut last_pose = st.pose;
    out.publish(&st.pose, st.motion, st.settled_ns, &gate)?;

    loop {
        let (mut got_cmd, mut tick) = (false, false);
        let result = ws.wait_and_process_once(|id: WaitSetAttachmentId<Svc>| {
            if id.has_event_from(&cmd_guard) {
                got_cmd = true;
            } else if id.has_event_from(&tick_guard) {
                tick = true;
            }
            CallbackProgression::Continue
        });
        match result {
            Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => break,
            Ok(_) => {}
            Err(e) => return Err(anyhow!("waiting for events: {e:?}")),
        }
        let now = monotonic_ns();
        let mut changed = false;
        // Drained on every wake-up (see vs-camera): the tick bounds the delay if a restarted
        // controller's notifier has not reached this listener yet.
        let _ = got_cmd;
        {
            let mut newest: Option<(Accepted, u64)> = None;
            commands.drain(|c| match gate.check(c, now) {
                Ok(a) => newest = Some((a, c.deadline_ns)),
                Err(r) => {
                    changed = true;
                    warn!(seq = c.header.seq, reason = r.name(), "command rejected");
                }
            })?;
            // Within one wake-up only the newest accepted command is executed.
            if let Some((accepted, deadline_ns)) = newest {
                changed = true;
                out.executed = out.executed.saturating_add(1);
                let r = match accepted {
                    Accepted::Hold => {
                        watchdog_deadline = None;
                        driver.hold(now)
                    }
                    Accepted::Move(inc) => {
                        watchdog_deadline = Some(deadline_ns);
                        driver.command(&s.hand_eye.end_effector_motion(&inc), now)
                    }
                };
                if let Err(e) = r {
                    error!("driver refused a command: {e}");
                    gate.counts.invalid = gate.counts.invalid.saturating_add(1);
                }
            }
        }
        if let Some(d) = watchdog_deadline
            && now > d
        {
            watchdog_deadline = None;
            warn!("no command before the last command's deadline: holding");
            if let Err(e) = driver.hold(now) {
                error!("driver hold failed: {e}");
            }
            changed = true;
        }
        match driver.read_state(now) {
            Ok(st) => {
                last_pose = st.pose;
                if changed || tick || out.last_motion != Some(st.motion) {
                    out.publish(&st.pose, st.motion, st.settled_ns, &gate)?;
                }
            }
            Err(e) => {
                error!("reading the robot state failed: {e}");
                out.publish(&last_pose, MotionState::Fault, 0, &gate)?;
            }
        }
    }
    info!("termination requested: holding and deactivating");
    let now = monotonic_ns();
    driver.hold(now).ok();
    if let Ok(st) = driver.read_state(now) {
        out.publish(&st.pose, MotionState::Holding, st.settled_ns, &gate)
            .ok();
    }
    driver.deactivate().ok();
    Ok(())
}
