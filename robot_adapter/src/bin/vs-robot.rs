//! `vs-robot run --config robot.toml`: the robot daemon. Receives PoseCommands, checks them
//! against its own limits, deadline and sequence, converts each camera increment into an
//! end-effector motion with the hand-eye matrix (eq 16), drives the robot (`driver = "sim"` or
//! `"hses"`), and publishes RobotState at a fixed rate and on every change.
//!
//! `vs-robot jog --config robot.toml [--driver hses|sim] [--address HOST:PORT]
//! --camera-increment TX_MM TY_MM TZ_MM RX_DEG RY_DEG RZ_DEG`: one small camera move for
//! commissioning (`robot_adapter::jog`), checked against `[limits]` before the driver exists.
//!
//! Exit codes: 0 on SIGINT/SIGTERM (jog: moved and settled), 1 on a runtime failure, 2 on a bad
//! configuration (jog: also an increment beyond the limits; nothing was sent).
//!
//! The loop is single-threaded and the driver calls block: with `hses` a `read_state` is two
//! UDP round trips (up to `timeout_ms × (1 + read_retries)` each when replies are lost), a hold
//! waits until the robot has stopped (up to `settle_timeout_ms`). No RobotState is published
//! while a call blocks; commands arriving meanwhile queue (8 deep) and are checked against their
//! deadlines when the call returns. A move that would preempt a running motion stops it first
//! (`hold`) and is then re-checked against its deadline on a fresh clock, so a blocking stop
//! never lets a stale command start.
//!
//! A move runs until it ends, a newer command or a hold replaces it, or its controller falls
//! silent for `safety.controller_timeout_ms` (`robot_adapter::watch`: no ControllerStatus and
//! no command from that session); a command's deadline only bounds when it may start.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use ipc_types::alloc::AllocArgs;
use ipc_types::config::{Check, ConfigError, IpcSection, load};
use ipc_types::ipc::{self, IpcSettings, Receiver, Sender, monotonic_ns};
use ipc_types::latency::{self, LatencyLog};
use ipc_types::notify::{SdNotify, write_status};
use ipc_types::wait::{Waiter, Wake};
use ipc_types::{ControllerStatus, Header, MotionState, PoseCommand, RobotState, services};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use robot_adapter::audit::ExecutionAudit;
use robot_adapter::driver::{Accepted, CommandGate, DriverError, RobotDriver, StepLimits};
use robot_adapter::hses::{HsesConfigError, HsesDriver, HsesDriverConfig};
use robot_adapter::jog::{self, JogReport, check_camera_increment, parse_camera_increment_mm_deg};
use robot_adapter::sim::{SimConfig, SimDriver};
use robot_adapter::watch::ControllerWatch;
use serde::Deserialize;
use servo::handeye::{HandEye, HandEyeError};
use servo::pose::Increment;
use tracing::{error, info, warn};

/// Counts heap allocations, so the steady-state loop can show it makes none (`--alloc-report`).
#[global_allocator]
static ALLOC: ipc_types::alloc::CountingAlloc = ipc_types::alloc::CountingAlloc;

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
        /// Benchmarks: record every received command (frame_seq, header.seq, stamp_ns, receive
        /// time; CLOCK_MONOTONIC ns) into a buffer reserved at start, written to this JSON file
        /// on exit (`ipc_types::latency`, read by `cargo xtask bench`).
        #[arg(long)]
        latency_out: Option<PathBuf>,
        #[command(flatten)]
        alloc: AllocArgs,
    },
    /// Move the camera once by a small increment (commissioning): exactly one driver command,
    /// refused (exit 2, nothing sent) beyond the `[limits]` of the configuration.
    Jog {
        /// The robot's TOML configuration (`[limits]`, `[hand_eye]`, the driver's section).
        #[arg(long)]
        config: PathBuf,
        /// Overrides the configuration's `driver`.
        #[arg(long, value_parser = ["sim", "hses"])]
        driver: Option<String>,
        /// Overrides `hses.address` (HOST:PORT of the controller); hses only.
        #[arg(long, value_name = "HOST:PORT")]
        address: Option<String>,
        /// Camera-frame increment: translation in mm, rotation vector in degrees.
        #[arg(
            long,
            num_args = 6,
            required = true,
            allow_negative_numbers = true,
            value_names = ["TX_MM", "TY_MM", "TZ_MM", "RX_DEG", "RY_DEG", "RZ_DEG"]
        )]
        camera_increment: Vec<f64>,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotConfig {
    /// `sim` or `hses`.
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
    #[serde(default)]
    safety: SafetySection,
    /// SCHED_FIFO, mlockall, CPU affinity (`ipc_types::realtime`), applied at start.
    #[serde(default)]
    realtime: ipc_types::realtime::RealtimeSection,
    /// Settings of the HSES driver (`HsesDriverConfig::from_table`), used with `driver = "hses"`.
    #[serde(default)]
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
struct SafetySection {
    /// A moving robot holds when its controller has sent no status and no command for this
    /// long (`robot_adapter::watch`).
    controller_timeout_ms: f64,
}

impl Default for SafetySection {
    fn default() -> Self {
        Self {
            controller_timeout_ms: 500.0,
        }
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
    controller_timeout_ns: u64,
    driver: DriverSettings,
}

/// The validated settings of the configured driver.
#[derive(Debug, Clone)]
enum DriverSettings {
    Sim(SimConfig),
    Hses(HsesDriverConfig),
}

/// The `[hses]` table (with `address` replaced by the `--address` override, if any), parsed and
/// validated by the driver's own rules; errors name `hses.<key>` and the allowed range.
fn hses_settings(
    check: &Check,
    table: Option<&toml::Table>,
    address: Option<&str>,
) -> Result<HsesDriverConfig, ConfigError> {
    let mut t = table.cloned().unwrap_or_default();
    if let Some(a) = address {
        t.insert("address".into(), toml::Value::String(a.into()));
    }
    if !t.contains_key("address") {
        return Err(check.invalid(
            "hses.address",
            &"(missing)",
            "\"HOST:PORT\" of the controller (required with driver = \"hses\"; port 10040)",
        ));
    }
    HsesDriverConfig::from_table(&t).map_err(|e| match e {
        HsesConfigError::Invalid {
            key,
            value,
            allowed,
        } => check.invalid(&format!("hses.{key}"), &value, &allowed),
        HsesConfigError::Parse(reason) => check.invalid(
            "hses",
            &reason,
            "the keys address, timeout_ms, read_retries, translation_speed_mm_s, \
             rotation_speed_deg_s, settle_timeout_ms, poll_interval_ms (docs/HSES.md)",
        ),
    })
}

/// Validates `c`; `address` is the `--address` override of `hses.address` (jog only).
fn validate(path: &Path, c: &RobotConfig, address: Option<&str>) -> Result<Settings, ConfigError> {
    let check = Check::new(path);
    if c.driver != "sim" && c.driver != "hses" {
        return Err(check.invalid("driver", &format!("{:?}", c.driver), "\"sim\", \"hses\""));
    }
    if let Some(a) = address
        && c.driver != "hses"
    {
        return Err(check.invalid(
            "--address",
            &format!("{a:?}"),
            "only with driver = \"hses\" (or --driver hses)",
        ));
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
    let controller_timeout_ms = check.range(
        "safety.controller_timeout_ms",
        c.safety.controller_timeout_ms,
        10.0,
        60_000.0,
    )?;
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
    let driver = if c.driver == "hses" {
        DriverSettings::Hses(hses_settings(&check, c.hses.as_ref(), address)?)
    } else {
        DriverSettings::Sim(SimConfig {
            initial_pose,
            motion_time_ns: (motion_ms * 1e6) as u64,
            noise_translation_m: nt * 1e-3,
            noise_rotation_rad: nr.to_radians(),
            seed: s.seed,
        })
    };
    Ok(Settings {
        ipc,
        limits,
        hand_eye,
        state_period: Duration::from_secs_f64(1.0 / rate),
        controller_timeout_ns: (controller_timeout_ms * 1e6) as u64,
        driver,
    })
}

/// The configured driver, not yet configured or activated (nothing is sent here).
fn make_driver(d: &DriverSettings) -> Result<Box<dyn RobotDriver>> {
    Ok(match d {
        DriverSettings::Sim(c) => Box::new(SimDriver::new(*c)),
        DriverSettings::Hses(c) => {
            Box::new(HsesDriver::new(c.clone()).context("the [hses] settings")?)
        }
    })
}

fn main() -> ExitCode {
    ipc_types::logging::init();
    let (config, latency_out, alloc) = match Cli::parse().command {
        Command::Run {
            config,
            latency_out,
            alloc,
        } => (config, latency_out, alloc),
        Command::Jog {
            config,
            driver,
            address,
            camera_increment,
        } => return jog_main(&config, driver, address.as_deref(), &camera_increment),
    };
    let file = config.display().to_string();
    let (settings, realtime) = match load::<RobotConfig>(&config).and_then(|c| {
        c.realtime.validate(&file)?;
        Ok((validate(&config, &c, None)?, c.realtime))
    }) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("vs-robot: configuration error: {e}");
            return ExitCode::from(2);
        }
    };
    // Before the services and the loop: threads and memory created later inherit it.
    ipc_types::realtime::apply("vs-robot", &realtime);
    match run(&settings, latency_out.as_deref(), &alloc) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            error!("vs-robot: {e:#}");
            ExitCode::from(1)
        }
    }
}

/// `vs-robot jog`: limits first (exit 2, nothing sent), then the driver, one command, report.
fn jog_main(
    config: &Path,
    driver: Option<String>,
    address: Option<&str>,
    increment: &[f64],
) -> ExitCode {
    let settings = load::<RobotConfig>(config).and_then(|mut c| {
        if let Some(d) = driver {
            c.driver = d;
        }
        validate(config, &c, address)
    });
    let settings = match settings {
        Ok(s) => s,
        Err(e) => {
            eprintln!("vs-robot: configuration error: {e}");
            return ExitCode::from(2);
        }
    };
    let Ok(values) = <[f64; 6]>::try_from(increment) else {
        eprintln!(
            "vs-robot jog: --camera-increment takes 6 values (TX TY TZ mm, RX RY RZ deg), got {}",
            increment.len()
        );
        return ExitCode::from(2);
    };
    let inc = parse_camera_increment_mm_deg(values);
    // Before the driver even exists: nothing can be sent for a refused increment.
    if let Err(e) = check_camera_increment(&inc, &settings.limits) {
        eprintln!("vs-robot jog: {e}");
        return ExitCode::from(2);
    }
    let mut driver = match make_driver(&settings.driver) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("vs-robot: configuration error: {e:#}");
            return ExitCode::from(2);
        }
    };
    match jog::jog(driver.as_mut(), &settings.hand_eye, &inc, &settings.limits) {
        Ok(report) => {
            print_jog_report(&report);
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("vs-robot jog: {e}");
            ExitCode::from(if e.is_input_error() { 2 } else { 1 })
        }
    }
}

/// `translation [x, y, z] mm, rpy [r, p, y] deg` (R = Rz(yaw)·Ry(pitch)·Rx(roll)).
fn fmt_pose(p: &Isometry3<f64>) -> String {
    let t = p.translation.vector * 1e3;
    let (r, pi, y) = p.rotation.euler_angles();
    format!(
        "translation [{:.3}, {:.3}, {:.3}] mm, rpy [{:.4}, {:.4}, {:.4}] deg",
        t.x,
        t.y,
        t.z,
        r.to_degrees(),
        pi.to_degrees(),
        y.to_degrees()
    )
}

fn print_jog_report(r: &JogReport) {
    let t = r.camera_increment.translation * 1e3;
    let w = r.camera_increment.rotation.map(f64::to_degrees);
    println!("driver: {}", r.driver);
    println!(
        "camera increment: [{:.3}, {:.3}, {:.3}] mm, rotation vector [{:.4}, {:.4}, {:.4}] deg",
        t.x, t.y, t.z, w.x, w.y, w.z
    );
    println!(
        "end-effector motion (eq 16): {}",
        fmt_pose(&r.end_effector_motion)
    );
    println!("start pose:    {}", fmt_pose(&r.start_pose));
    println!("end pose:      {}", fmt_pose(&r.end_pose));
    println!("expected pose: {}", fmt_pose(&r.expected_end_pose));
    println!(
        "end - expected: {:.4} mm, {:.5} deg; motion time {:.3} s",
        r.translation_error_m * 1e3,
        r.rotation_error_rad.to_degrees(),
        r.motion_time.as_secs_f64()
    );
}

/// Builds and sends RobotState messages.
struct StateOut {
    sender: Sender<RobotState>,
    session_ns: u64,
    seq: u64,
    executed: u32,
    /// Moves that should never have reached the driver (must stay 0).
    audit: ExecutionAudit,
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
            executed_late: self.audit.late,
            executed_over_limit: self.audit.over_limit,
            motion_state: motion.as_u8(),
            _pad: [0; 3],
        };
        self.last_motion = Some(motion);
        self.sender.send(&msg).context("publishing RobotState")
    }
}

fn run(s: &Settings, latency_out: Option<&Path>, alloc: &AllocArgs) -> Result<()> {
    let mut latency = latency_out.map(|_| {
        LatencyLog::new(
            ["frame_seq", "seq", "stamp_ns", "recv_ns"],
            latency::DEFAULT_CAPACITY,
        )
    });
    info!(
        deviation = s.hand_eye.deviation,
        "hand-eye rotation orthonormalized (Frobenius distance to the given matrix)"
    );
    let node = ipc::open_node("vs-robot", &s.ipc)?;
    let commands = Receiver::<PoseCommand>::open(&node, services::COMMAND)?;
    // The controller's heartbeat for the controller watch.
    let statuses = Receiver::<ControllerStatus>::open(&node, services::CONTROLLER_STATUS)?;
    let sender = Sender::<RobotState>::open(&node, services::ROBOT_STATE)?;
    // The loop only sees the trait.
    let mut driver = make_driver(&s.driver)?;
    driver.configure().context("configuring the driver")?;
    driver.activate().context("activating the driver")?;
    info!(driver = driver.name(), "robot active");

    let mut gate = CommandGate::new(s.limits);
    let mut out = StateOut {
        sender,
        session_ns: monotonic_ns(),
        seq: 0,
        executed: 0,
        audit: ExecutionAudit::default(),
        last_motion: None,
    };
    // A dead or frozen controller must not leave the robot moving (robot_adapter::watch).
    let mut watch = ControllerWatch::new(s.controller_timeout_ns);

    let mut waiter = Waiter::new()?;
    let commands_token = waiter.add_receiver(&commands)?;
    waiter.add_receiver(&statuses)?;
    // `[realtime] spin_window_us`: the controller's commands are the periodic input.
    waiter.anticipate(commands_token);
    // The state clock: a timerfd on absolute deadlines (drift-free, not rounded to ms).
    let tick_token =
        waiter.add_timer(u64::try_from(s.state_period.as_nanos()).unwrap_or(u64::MAX))?;
    let mut allocs = alloc.window();

    let st = driver.read_state(monotonic_ns())?;
    let mut last_pose = st.pose;
    // Motion state of the last successful read (a move preempting a motion stops it first).
    let mut last_read_motion = st.motion;
    out.publish(&st.pose, st.motion, st.settled_ns, &gate)?;
    // systemd: services open, driver active.
    let mut sd = SdNotify::from_env();
    sd.ready(
        &format!("{}, driver {}", st.motion.name(), driver.name()),
        monotonic_ns(),
    );

    loop {
        let mut tick = false;
        let wake = waiter.wait(None, |t| {
            if t == tick_token {
                tick = true;
            }
        })?;
        if wake == Wake::Terminate {
            break;
        }
        let now = monotonic_ns();
        let mut changed = false;
        // Drained on every wake-up (see vs-camera): the tick bounds the delay if a restarted
        // controller's notifier has not reached this listener yet.
        {
            statuses.drain(|st| watch.heard(st.session_ns, now))?;
            let mut newest: Option<(Accepted, u64, u64)> = None;
            commands.drain(|c| {
                if let Some(log) = latency.as_mut() {
                    log.record([c.frame_seq, c.header.seq, c.header.stamp_ns, monotonic_ns()]);
                }
                // Even a rejected command shows its controller is alive.
                watch.heard(c.session_ns, now);
                match gate.check(c, now) {
                    Ok(a) => newest = Some((a, c.deadline_ns, c.session_ns)),
                    Err(r) => {
                        changed = true;
                        warn!(seq = c.header.seq, reason = r.name(), "command rejected");
                    }
                }
            })?;
            // Within one wake-up only the newest accepted command is executed.
            if let Some((accepted, deadline_ns, session_ns)) = newest {
                changed = true;
                let r = match accepted {
                    Accepted::Hold => {
                        watch.disarm();
                        out.executed = out.executed.saturating_add(1);
                        driver.hold(now)
                    }
                    Accepted::Move(inc) => {
                        let motion = s.hand_eye.end_effector_motion(&inc);
                        move_before_deadline(
                            driver.as_mut(),
                            (&inc, &s.limits),
                            &motion,
                            (deadline_ns, session_ns),
                            now,
                            last_read_motion,
                            &mut gate,
                            &mut out,
                            &mut watch,
                        )
                    }
                };
                if let Err(e) = r {
                    error!("driver refused a command: {e}");
                    gate.counts.invalid = gate.counts.invalid.saturating_add(1);
                }
            }
        }
        if let Some(silent_ns) = watch.expired(now) {
            let silent_ms = silent_ns as f64 * 1e-6;
            if last_read_motion == MotionState::Moving {
                warn!(
                    silent_ms,
                    "the controller fell silent during a move: holding"
                );
            } else {
                info!(
                    silent_ms,
                    "the controller fell silent after its last move: holding"
                );
            }
            if let Err(e) = driver.hold(now) {
                error!("driver hold failed: {e}");
            }
            changed = true;
        }
        // A fresh clock: the driver calls above may have blocked (hses).
        let healthy;
        match driver.read_state(monotonic_ns()) {
            Ok(st) => {
                healthy = st.motion != MotionState::Fault;
                last_pose = st.pose;
                last_read_motion = st.motion;
                if changed || tick || out.last_motion != Some(st.motion) {
                    out.publish(&st.pose, st.motion, st.settled_ns, &gate)?;
                }
            }
            Err(e) => {
                healthy = false;
                error!("reading the robot state failed: {e}");
                out.publish(&last_pose, MotionState::Fault, 0, &gate)?;
            }
        }
        // The watchdog is pinged from this loop only, and not while the driver faults.
        sd.tick(now, healthy, |b| {
            let c = gate.counts;
            let rejected = c.deadline + c.sequence + c.limit + c.invalid;
            let motion = out.last_motion.map_or("Unknown", MotionState::name);
            let executed = out.executed;
            write_status(
                b,
                format_args!("{motion}, executed {executed}, rejected {rejected}"),
            );
        });
        // Once the window is complete the report goes out while the system still runs.
        allocs
            .cycle_and_report("vs-robot", alloc.alloc_report.as_deref())
            .context("writing the allocation report")?;
    }
    // Before anything at exit allocates.
    let alloc_report_data = allocs.finish();
    sd.stopping("Stopping: holding and deactivating the driver");
    info!("termination requested: holding and deactivating");
    waiter.log_spin_stats("vs-robot");
    let now = monotonic_ns();
    driver.hold(now).ok();
    if let Ok(st) = driver.read_state(now) {
        out.publish(&st.pose, MotionState::Holding, st.settled_ns, &gate)
            .ok();
    }
    driver.deactivate().ok();
    if let (Some(path), Some(log)) = (latency_out, latency.as_ref()) {
        log.write(path)
            .with_context(|| format!("writing {}", path.display()))?;
        info!(path = %path.display(), commands = log.len(), dropped = log.dropped(), "latency log written");
    }
    if let Some(r) = alloc_report_data {
        r.publish("vs-robot", alloc.alloc_report.as_deref())
            .context("writing the allocation report")?;
    }
    Ok(())
}

/// Executes an accepted move unless its deadline has passed by the time it can be sent. A motion
/// still in progress is stopped first (`hold`: instant for sim, up to `settle_timeout_ms` for
/// hses), then the deadline is checked again on a fresh clock; a move that became stale while
/// the robot stopped is counted as a deadline rejection and the robot stays holding.
#[allow(clippy::too_many_arguments)]
fn move_before_deadline(
    driver: &mut dyn RobotDriver,
    (inc, limits): (&Increment, &StepLimits),
    motion: &Isometry3<f64>,
    (deadline_ns, session_ns): (u64, u64),
    now: u64,
    last_read_motion: MotionState,
    gate: &mut CommandGate,
    out: &mut StateOut,
    watch: &mut ControllerWatch,
) -> Result<(), DriverError> {
    if last_read_motion == MotionState::Moving {
        watch.disarm();
        driver.hold(now)?;
    }
    // Always a fresh clock: the process may have been stopped (SIGSTOP, scheduling) anywhere
    // between the wake-up stamp `now` and this point.
    let t = monotonic_ns();
    if t > deadline_ns {
        gate.counts.deadline = gate.counts.deadline.saturating_add(1);
        warn!(
            late_ms = (t - deadline_ns) as f64 * 1e-6,
            "command past its deadline once the previous motion had stopped: not executed"
        );
        return Ok(());
    }
    watch.arm(session_ns, t);
    out.executed = out.executed.saturating_add(1);
    out.audit.record(inc, limits, deadline_ns, t);
    driver.command(motion, t)
}
