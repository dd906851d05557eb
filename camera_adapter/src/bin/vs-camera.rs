//! `vs-camera run --config camera.toml`: the camera daemon. Subscribes to RobotState, asks its
//! frame source for a frame at the configured rate (`trigger.mode = "rate"`) or once the robot
//! has settled after a new command (`"settled"`, for step mode, with a slow keep-alive), and
//! publishes FeatureFrame.
//!
//! Exit codes: 0 on SIGINT/SIGTERM, 1 on a runtime failure, 2 on a bad configuration.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Result, anyhow};
use camera_adapter::sim_points::{SimPoints, SimPointsConfig};
use camera_adapter::source::{FrameSource, SourceError};
use clap::{Parser, Subcommand};
use controller::camera::{Distortion, Intrinsics};
use controller::handeye::HandEye;
use ipc_types::config::{Check, ConfigError, IpcSection, load};
use ipc_types::iceoryx2::prelude::{CallbackProgression, WaitSetAttachmentId};
use ipc_types::iceoryx2::waitset::WaitSetRunResult;
use ipc_types::ipc::{self, IpcSettings, Receiver, Sender, Svc, monotonic_ns};
use ipc_types::notify::{SdNotify, write_status};
use ipc_types::{FeatureFrame, Header, MAX_POINTS, RobotState, services};
use nalgebra::Point3;
use serde::Deserialize;
use tracing::{error, info, warn};

#[derive(Parser)]
#[command(name = "vs-camera", version, about = "vservo camera daemon")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the camera daemon.
    Run {
        /// The camera's TOML configuration.
        #[arg(long)]
        config: PathBuf,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraConfig {
    /// `sim-points`.
    source: String,
    #[serde(default)]
    ipc: IpcSection,
    #[serde(default)]
    trigger: TriggerSection,
    #[serde(default = "paper_intrinsics")]
    intrinsics: Intrinsics,
    #[serde(default = "paper_distortion")]
    distortion: Distortion,
    #[serde(default)]
    sim_points: SimPointsSection,
}

fn paper_intrinsics() -> Intrinsics {
    Intrinsics::PAPER
}

fn paper_distortion() -> Distortion {
    Distortion::PAPER
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
enum TriggerMode {
    /// A frame every `1 / frame_rate_hz`.
    Rate,
    /// A frame as soon as the robot is at rest after a new command, plus one every
    /// `keepalive_ms` so the controller can tell a live camera from a dead one.
    Settled,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct TriggerSection {
    mode: TriggerMode,
    frame_rate_hz: f64,
    keepalive_ms: f64,
}

impl Default for TriggerSection {
    fn default() -> Self {
        // The paper's camera: MER-200-14GX, 14 fps.
        Self {
            mode: TriggerMode::Rate,
            frame_rate_hz: 14.0,
            keepalive_ms: 250.0,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct SimPointsSection {
    /// Target points in the robot base frame (m), at most 16.
    target_points_m: Vec<[f64; 3]>,
    /// The TRUE hand-eye transform (camera frame in the end-effector frame).
    hand_eye_rotation: [[f64; 3]; 3],
    hand_eye_translation_mm: [f64; 3],
    hand_eye_orthonormal_tolerance: f64,
    pixel_noise_px: f64,
    margin_px: f64,
    seed: u64,
}

/// The scenario target: the four corners at 0.6 m along the Table I rays of a camera at
/// (0.5, 0, 0.7) m looking straight down (Rx(180°)), i.e. on the plane z = 0.1 m.
const SCENARIO_TARGETS: [[f64; 3]; 4] = [
    [0.29348, 0.10986, 0.1],
    [0.69986, 0.11496, 0.1],
    [0.70154, -0.12924, 0.1],
    [0.29864, -0.14010, 0.1],
];

impl Default for SimPointsSection {
    fn default() -> Self {
        let t = HandEye::PAPER_TRANSLATION_M;
        Self {
            target_points_m: SCENARIO_TARGETS.to_vec(),
            hand_eye_rotation: HandEye::PAPER_ROTATION,
            hand_eye_translation_mm: [t[0] * 1e3, t[1] * 1e3, t[2] * 1e3],
            hand_eye_orthonormal_tolerance: 0.1,
            pixel_noise_px: 0.1,
            margin_px: 2.0,
            seed: 7,
        }
    }
}

struct Settings {
    ipc: IpcSettings,
    mode: TriggerMode,
    frame_period: Duration,
    keepalive_ns: u64,
    sim: SimPointsConfig,
}

fn validate(path: &Path, c: &CameraConfig) -> Result<Settings, ConfigError> {
    let check = Check::new(path);
    if c.source != "sim-points" {
        return Err(check.invalid("source", &format!("{:?}", c.source), "\"sim-points\""));
    }
    let ipc = c.ipc.settings(&check)?;
    let rate = check.range(
        "trigger.frame_rate_hz",
        c.trigger.frame_rate_hz,
        0.5,
        1000.0,
    )?;
    let keepalive = check.range(
        "trigger.keepalive_ms",
        c.trigger.keepalive_ms,
        10.0,
        10_000.0,
    )?;
    let i = &c.intrinsics;
    check.range_open_low("intrinsics.kx", i.kx, 0.0, 1e6)?;
    check.range_open_low("intrinsics.ky", i.ky, 0.0, 1e6)?;
    check.range("intrinsics.u0", i.u0, 0.0, f64::from(i.width))?;
    check.range("intrinsics.v0", i.v0, 0.0, f64::from(i.height))?;
    if i.width == 0 || i.height == 0 {
        return Err(check.invalid("intrinsics.width/height", &0, "> 0"));
    }
    let d = &c.distortion;
    check.finite("distortion", &[d.k1, d.k2, d.p1, d.p2])?;
    let s = &c.sim_points;
    let n = s.target_points_m.len();
    if !(4..=MAX_POINTS).contains(&n) {
        return Err(check.invalid(
            "sim_points.target_points_m",
            &format!("{n} points"),
            "4 to 16 points",
        ));
    }
    let mut targets = [Point3::origin(); MAX_POINTS];
    for (k, p) in s.target_points_m.iter().enumerate() {
        check.finite(&format!("sim_points.target_points_m[{k}]"), p)?;
        targets[k] = Point3::new(p[0], p[1], p[2]);
    }
    let tol = check.range_open_low(
        "sim_points.hand_eye_orthonormal_tolerance",
        s.hand_eye_orthonormal_tolerance,
        0.0,
        1.0,
    )?;
    check.finite(
        "sim_points.hand_eye_translation_mm",
        &s.hand_eye_translation_mm,
    )?;
    let he = HandEye::from_matrix(
        s.hand_eye_rotation,
        s.hand_eye_translation_mm.map(|v| v * 1e-3),
        tol,
    )
    .map_err(|e| {
        check.invalid(
            "sim_points.hand_eye_rotation",
            &e,
            "a rotation within the tolerance",
        )
    })?;
    let noise = check.range("sim_points.pixel_noise_px", s.pixel_noise_px, 0.0, 20.0)?;
    let margin = check.range("sim_points.margin_px", s.margin_px, 0.0, 200.0)?;
    Ok(Settings {
        ipc,
        mode: c.trigger.mode,
        frame_period: Duration::from_secs_f64(1.0 / rate),
        keepalive_ns: (keepalive * 1e6) as u64,
        sim: SimPointsConfig {
            intrinsics: *i,
            distortion: *d,
            hand_eye: he.m_ex,
            targets,
            point_count: n,
            pixel_noise_px: noise,
            margin_px: margin,
            seed: s.seed,
        },
    })
}

fn main() -> ExitCode {
    init_logging();
    let Command::Run { config } = Cli::parse().command;
    let settings = match load::<CameraConfig>(&config).and_then(|c| validate(&config, &c)) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("vs-camera: configuration error: {e}");
            return ExitCode::from(2);
        }
    };
    match run(&settings) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            error!("vs-camera: {e:#}");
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

/// Numbers and publishes frames.
struct FrameOut {
    sender: Sender<FeatureFrame>,
    session_ns: u64,
    seq: u64,
    last_ns: u64,
    /// The last capture failed (a source error, not "no robot state yet"): no watchdog ping.
    failing: bool,
}

impl FrameOut {
    fn capture(&mut self, source: &mut dyn FrameSource, latest: Option<&RobotState>) -> Result<()> {
        let now = monotonic_ns();
        match source.next_frame(latest, now) {
            Ok(mut frame) => {
                self.seq += 1;
                frame.frame_seq = self.seq;
                frame.session_ns = self.session_ns;
                frame.publish_ns = monotonic_ns();
                frame.header = Header {
                    seq: self.seq,
                    stamp_ns: frame.publish_ns,
                };
                self.last_ns = now;
                self.failing = false;
                self.sender.send(&frame)?;
            }
            // Expected until the robot is up; not worth a log line per frame.
            Err(SourceError::NoRobotState) => {}
            Err(e) => {
                self.failing = true;
                warn!("no frame: {e}");
            }
        }
        Ok(())
    }
}

fn run(s: &Settings) -> Result<()> {
    let node = ipc::open_node("vs-camera", &s.ipc)?;
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE)?;
    let sender = Sender::<FeatureFrame>::open(&node, services::FEATURES)?;
    let mut source = SimPoints::new(s.sim);
    info!(source = source.name(), mode = ?s.mode, "camera running");
    let mut out = FrameOut {
        sender,
        session_ns: monotonic_ns(),
        seq: 0,
        last_ns: 0,
        failing: false,
    };

    let ws = ipc::waitset()?;
    let state_guard = ws
        .attach_notification(states.listener())
        .map_err(|e| anyhow!("attaching the robot-state listener: {e:?}"))?;
    let tick_period = match s.mode {
        TriggerMode::Rate => s.frame_period,
        // Checked often enough to keep the keep-alive period.
        TriggerMode::Settled => Duration::from_nanos(s.keepalive_ns / 4),
    };
    let tick_guard = ws
        .attach_interval(tick_period)
        .map_err(|e| anyhow!("attaching the frame interval: {e:?}"))?;

    // systemd: services open, loop about to start.
    let mut sd = SdNotify::from_env();
    sd.ready("Waiting for the robot state", monotonic_ns());

    let mut latest: Option<RobotState> = None;
    // (controller session, command seq) the last settled-trigger frame was taken for.
    let mut triggered_for: Option<(u64, u64)> = None;
    loop {
        let (mut got_state, mut tick) = (false, false);
        let result = ws.wait_and_process_once(|id: WaitSetAttachmentId<Svc>| {
            if id.has_event_from(&state_guard) {
                got_state = true;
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
        // Drained on every wake-up, not only after a notification: a restarted publisher may
        // take a moment to reach this listener, and the tick then bounds the delay.
        let _ = got_state;
        if let Some(st) = states.latest()? {
            latest = Some(st);
        }
        match s.mode {
            TriggerMode::Rate => {
                if tick {
                    out.capture(&mut source, latest.as_ref())?;
                }
            }
            TriggerMode::Settled => {
                let now = monotonic_ns();
                let settled_on = latest
                    .filter(|st| st.at_rest())
                    .map(|st| (st.command_session_ns, st.last_command_seq));
                if settled_on.is_some() && settled_on != triggered_for {
                    triggered_for = settled_on;
                    out.capture(&mut source, latest.as_ref())?;
                } else if tick && now.saturating_sub(out.last_ns) >= s.keepalive_ns {
                    out.capture(&mut source, latest.as_ref())?;
                }
            }
        }
        // The watchdog is pinged from this loop only, and not while the source fails.
        sd.tick(monotonic_ns(), !out.failing, |b| {
            if latest.is_none() {
                b.push_str("Waiting for the robot state");
            } else {
                write_status(b, format_args!("Publishing, frame {}", out.seq));
            }
        });
    }
    sd.stopping("Stopping");
    info!(frames = out.seq, "termination requested");
    Ok(())
}
