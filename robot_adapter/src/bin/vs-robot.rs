//! `vs-robot run --config robot.toml`: the robot daemon. Receives PoseCommands, checks them
//! against its own limits, deadline and sequence, converts each camera increment into an
//! end-effector motion with the hand-eye matrix (eq 16), drives the robot (`driver = "sim"`,
//! `"hses"` or `"ur"`), and publishes RobotState at a fixed rate and on every change. The rules live in
//! `robot_adapter::executor` (and `robot_adapter::config` for robot.toml); this file is the
//! wiring: command line, IPC, the wait loop feeding the executor with messages and the clock;
//! the configuration → exit 2, realtime, systemd notifications and reports skeleton is
//! `ipc_types::daemon`'s.
//!
//! `vs-robot jog --config robot.toml [--driver hses|ur|sim] [--address HOST:PORT | HOST]
//! --camera-increment TX_MM TY_MM TZ_MM RX_DEG RY_DEG RZ_DEG`: one small camera move for
//! commissioning (`robot_adapter::jog`), checked against `[limits]` before the driver exists
//! (`vs-robot/commands.rs`, with `reset`).
//!
//! `vs-robot reset --config robot.toml [--reason TEXT]`: a person's deliberate reset of a
//! latched fault (docs/SAFETY.md): sent to the running daemon, which resets the driver and
//! answers in its RobotState; with no daemon running, the latch file is removed.
//!
//! Exit codes: 0 on SIGINT/SIGTERM (jog: moved and settled; reset: not latched any more), 1 on
//! a runtime failure (reset: still latched), 2 on a bad configuration, or a driver setup the
//! controller refuses (jog: also an increment beyond the limits or the envelope; nothing was
//! sent).
//!
//! The loop is single-threaded and the driver calls block: with `hses` a `read_state` is two
//! UDP round trips (up to `timeout_ms × (1 + read_retries)` each when replies are lost), a hold
//! waits until the robot has stopped (up to `settle_timeout_ms`). No RobotState is published
//! while a call blocks; commands arriving meanwhile queue (8 deep) and are checked against their
//! deadlines when the call returns.

#[path = "vs-robot/commands.rs"]
mod commands;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;
use ipc_types::daemon::{self, Lifecycle, RunArgs};
use ipc_types::ipc::{self, Receiver, Sender, monotonic_ns};
use ipc_types::notify::write_status;
use ipc_types::wait::Waiter;
use ipc_types::{ControllerStatus, MotionState, PoseCommand, ResetRequest, RobotState, services};
use robot_adapter::config::{self, DriverKind, DriverSettings, RobotConfig, Settings};
use robot_adapter::driver::{DriverError, RobotDriver};
use robot_adapter::executor::{Dispatch, Executor, ExecutorError, LatchEvent};
use robot_adapter::latch::LatchFile;
use tracing::{error, info};

/// Counts heap allocations, so the steady-state loop can show it makes none (`--alloc-report`).
#[global_allocator]
static ALLOC: ipc_types::alloc::CountingAlloc = ipc_types::alloc::CountingAlloc;

#[derive(Subcommand)]
enum Command {
    /// Run the robot daemon. `--latency-out`: every received command (frame_seq, header.seq,
    /// stamp_ns, receive time).
    Run(RunArgs),
    /// Move the camera once by a small increment (commissioning): exactly one driver command,
    /// refused (exit 2, nothing sent) beyond the `[limits]` of the configuration.
    Jog {
        /// The robot's TOML configuration (`[limits]`, `[hand_eye]`, the driver's section).
        #[arg(long)]
        config: PathBuf,
        /// Overrides the configuration's `driver`.
        #[arg(long, value_enum)]
        driver: Option<DriverKind>,
        /// Overrides `hses.address` (HOST:PORT of the controller) or `ur.address` (HOST); hses
        /// and ur only.
        #[arg(long, value_name = "ADDRESS")]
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
    /// Reset a latched fault (a person's deliberate act; logged and counted by the robot).
    Reset {
        /// The robot's TOML configuration (its `[ipc]` finds the running daemon).
        #[arg(long)]
        config: PathBuf,
        /// Why, for the robot's log.
        #[arg(long, default_value = "")]
        reason: String,
        /// How long to wait for the running robot's answer.
        #[arg(long, default_value_t = 10)]
        timeout_s: u64,
    },
}

fn main() -> ExitCode {
    ipc_types::logging::init();
    match daemon::Cli::<Command>::parse_as(NAME, "vservo robot daemon") {
        Command::Run(args) => daemon::run_command::<RobotConfig, _, _>(NAME, &args, run),
        Command::Jog {
            config,
            driver,
            address,
            camera_increment,
        } => commands::jog(&config, driver, address.as_deref(), &camera_increment),
        Command::Reset {
            config,
            reason,
            timeout_s,
        } => commands::reset(&config, &reason, timeout_s),
    }
}

pub(crate) const NAME: &str = "vs-robot";

/// The configured driver, with the error the daemon reports for it.
pub(crate) fn make_driver(d: &DriverSettings) -> Result<Box<dyn RobotDriver>> {
    config::make_driver(d).context("the driver's settings")
}

/// Writes or removes the latch file; a failure is logged loudly (the in-memory latch holds).
fn persist(latch: &LatchFile, event: LatchEvent) {
    let now = monotonic_ns();
    let r = match event {
        LatchEvent::Latched(cause) => latch.store(cause.name(), now),
        LatchEvent::Cleared => latch.clear(),
    };
    if let Err(e) = r {
        error!(file = %latch.path().display(), "cannot update the fault latch file: {e}");
    }
}

fn run(s: &Settings, args: &RunArgs) -> Result<ExitCode> {
    // (frame_seq, header.seq, stamp_ns, receive time) per received command.
    let mut life = Lifecycle::new(NAME, args, ipc_types::latency::ROBOT_COMMANDS, "commands");
    info!(
        deviation = s.hand_eye.deviation,
        "hand-eye rotation orthonormalized (Frobenius distance to the given matrix)"
    );
    let node = ipc::open_node(NAME, &s.ipc)?;
    let commands = Receiver::<PoseCommand>::open(&node, services::COMMAND)?;
    // The controller's heartbeat for the controller watch.
    let statuses = Receiver::<ControllerStatus>::open(&node, services::CONTROLLER_STATUS)?;
    let resets = Receiver::<ResetRequest>::open(&node, services::ROBOT_RESET)?;
    let sender = Sender::<RobotState>::open(&node, services::ROBOT_STATE)?;
    let publish = |st: &RobotState| sender.send(st).context("publishing RobotState");
    // The executor only sees the driver trait.
    let mut exec = Executor::new(s.executor(), make_driver(&s.driver)?);
    let latch = LatchFile::for_system(&s.ipc);
    let stored = latch
        .load()
        .with_context(|| format!("reading the fault latch {}", latch.path().display()))?;
    if let Some(text) = stored {
        error!(file = %latch.path().display(), latched = %text.trim(), "a fault is latched");
        exec.restore_latch();
    }
    match exec.activate(monotonic_ns()) {
        // The controller refused the driver's setup (a protocol version, a recipe, a mode a
        // person must change): nothing was sent and a restart cannot help.
        Err(e @ ExecutorError::Configure(DriverError::Refused(_))) => {
            error!("{:#}", anyhow::Error::from(e));
            return Ok(ExitCode::from(daemon::EXIT_CONFIG));
        }
        r => r?,
    }

    let mut waiter = Waiter::new()?;
    let commands_token = waiter.add_receiver(&commands)?;
    waiter.add_receiver(&statuses)?;
    waiter.add_receiver(&resets)?;
    // `[realtime] spin_window_us`: the controller's commands are the periodic input.
    waiter.anticipate(commands_token);
    // The state clock: a timerfd on absolute deadlines (drift-free, not rounded to ms).
    let tick_token =
        waiter.add_timer(u64::try_from(s.state_period.as_nanos()).unwrap_or(u64::MAX))?;

    publish(&exec.state(monotonic_ns()))?;
    // systemd: services open, driver active.
    let motion = exec.published_motion().map_or("Unknown", MotionState::name);
    life.ready(
        &format!("{motion}, driver {}", exec.driver().name()),
        monotonic_ns(),
    );

    // Until SIGINT/SIGTERM.
    while let Some(tick) = waiter.wait_ticked(tick_token)? {
        let now = monotonic_ns();
        // Drained on every wake-up (see vs-camera): the tick bounds the delay if a restarted
        // controller's notifier has not reached this listener yet.
        statuses.drain(|st| exec.on_status(st, now))?;
        resets.drain(|r| {
            exec.on_reset(r, monotonic_ns());
        })?;
        commands.drain(|c| {
            // Read when the command is read: its stamp (the sender's publish time) is never
            // later, so the executor can refuse a stamp from the future.
            let received = monotonic_ns();
            if let Some(log) = life.latency() {
                log.record([c.frame_seq, c.header.seq, c.header.stamp_ns, received]);
            }
            exec.on_command(c, received);
        })?;
        // Within one wake-up only the newest accepted command is executed; a move is started
        // on a fresh clock (the process may have been stopped, a preempting hold may block).
        if exec.dispatch(now) == Dispatch::MoveReady {
            exec.start_move(monotonic_ns());
        }
        exec.on_tick(now);
        // A fresh clock: the driver calls above may have blocked (hses).
        let healthy = match exec.read(monotonic_ns()) {
            Ok(motion) => motion != MotionState::Fault,
            Err(e) => {
                error!("reading the robot state failed: {e}");
                false
            }
        };
        // A latch change is on disk before the RobotState that shows it goes out.
        if let Some(event) = exec.take_latch_event() {
            persist(&latch, event);
        }
        if tick || exec.needs_publish() {
            publish(&exec.state(monotonic_ns()))?;
        }
        // The watchdog is pinged from this loop only, and not while the driver faults.
        life.cycle(now, healthy, |b| status_line(&exec, b))?;
    }
    life.stopping("Stopping: holding and deactivating the driver");
    info!("termination requested: holding and deactivating");
    if exec.stop(monotonic_ns()) {
        publish(&exec.state(monotonic_ns())).ok();
    }
    exec.deactivate().ok();
    life.finish(&waiter)?;
    Ok(ExitCode::SUCCESS)
}

/// The systemd status line.
fn status_line<D: RobotDriver>(exec: &Executor<D>, b: &mut String) {
    let rejected = exec.rejections().total();
    let executed = exec.executed();
    if let Some(cause) = exec.latched() {
        write_status(
            b,
            format_args!(
                "FAULT LATCHED ({}): run vs-robot reset; executed {executed}, rejected {rejected}",
                cause.name()
            ),
        );
    } else {
        let motion = exec.published_motion().map_or("Unknown", MotionState::name);
        write_status(
            b,
            format_args!("{motion}, executed {executed}, rejected {rejected}"),
        );
    }
}
