//! `vs-controller run --config controller.toml [--summary FILE] [--latency-out FILE]
//! [--alloc-report FILE [--alloc-cycles N]]`: the controller daemon.
//!
//! One [`Waiter`] waits on the feature stream, the robot-state stream and a tick timer (the
//! status period, and often enough that a dead camera's feature deadline or a robot timeout is
//! noticed promptly). After each wake-up
//! every queued sample is drained (notifications coalesce), the state machine
//! ([`controller::machine::Machine`]) acts, and its command and status are published. This file
//! is the wiring only: what to do is decided in the `controller` library, and the
//! configuration → exit 2, realtime, systemd notifications and reports skeleton is
//! `ipc_types::daemon`'s.
//!
//! Exit codes: 0 after convergence (with `exit_on_converged`) or on SIGINT/SIGTERM (a hold is
//! sent first), 1 on a runtime failure or once the machine faults (a fault-policy violation,
//! three failed probes, `max_steps` without convergence: the machine's hold is sent first, then
//! the normal teardown: status, summary, STOPPING=1), 2 on a bad configuration.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, anyhow};
use controller::config::{ControllerConfig, Settings};
use controller::machine::Machine;
use controller::summary::Summary;
use ipc_types::daemon::{self, EXIT_FAILURE, Lifecycle};
use ipc_types::ipc::{self, Receiver, Sender, monotonic_ns};
use ipc_types::notify::write_status;
use ipc_types::services;
use ipc_types::wait::{Waiter, Wake};
use ipc_types::{ControllerState, ControllerStatus, FeatureFrame, PoseCommand, RobotState};
use tracing::{error, info};

use crate::NAME;

/// `--latency-out`: every received frame (frame_seq, header.seq, publish_ns, receive time).
#[derive(clap::Args)]
pub struct RunCommand {
    #[command(flatten)]
    pub daemon: daemon::RunArgs,
    /// Write a JSON summary of every step to this file on exit.
    #[arg(long)]
    pub summary: Option<PathBuf>,
}

pub fn main(args: &RunCommand) -> ExitCode {
    ipc_types::logging::init();
    daemon::run::<ControllerConfig, _, _>(NAME, &args.daemon.config, |s| run(&s, args))
}

fn write_summary(path: &Path, m: &Machine) -> Result<()> {
    let json = serde_json::to_string_pretty(&Summary::of(m))?;
    std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))
}

fn run(s: &Settings, args: &RunCommand) -> Result<ExitCode> {
    // (frame_seq, header.seq, publish_ns, receive time) per received frame.
    let mut life = Lifecycle::new(
        NAME,
        &args.daemon,
        ipc_types::latency::CONTROLLER_FRAMES,
        "frames",
    );
    let node = ipc::open_node(NAME, &s.ipc)?;
    let features = Receiver::<FeatureFrame>::open(&node, services::FEATURES)?;
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE)?;
    // max_publishers(1): fails while another controller owns the robot.
    let commands = Sender::<PoseCommand>::open(&node, services::COMMAND)
        .context("opening the command stream (is another controller running?)")?;
    let status_out = Sender::<ControllerStatus>::open(&node, services::CONTROLLER_STATUS)?;

    let session = monotonic_ns();
    let mut m = Machine::new(s.clone(), session).map_err(|e| anyhow!("servo settings: {e}"))?;
    info!(mode = ?s.mode, "controller running");

    let mut waiter = Waiter::new()?;
    let frames_token = waiter.add_receiver(&features)?;
    waiter.add_receiver(&states)?;
    // `[realtime] spin_window_us`: the camera's frames are the periodic input.
    waiter.anticipate(frames_token);
    waiter.add_timer(s.tick_ns())?;

    // systemd: services open, loop about to start.
    life.ready("Idle, waiting for features and the robot", monotonic_ns());

    let mut terminated = false;
    loop {
        // Which source woke the loop does not matter: both queues are drained below, and the
        // tick runs the time-driven checks.
        if waiter.wait(None, |_| {})? == Wake::Terminate {
            terminated = true;
            break;
        }
        let now = monotonic_ns();
        // Robot states first: a frame is usable only after the state it was captured at.
        // Both queues are drained on every wake-up, not only after their own notification: a
        // publisher that restarted may take a moment to reach this listener, and the tick
        // then bounds the latency instead of the samples waiting for a wake-up forever.
        states.drain(|st| m.on_robot_state(st, now))?;
        features.drain(|f| {
            // Each frame is judged at the time it is read: a frame published after `now`
            // was read would otherwise look stamped in the future, and be refused.
            let received = monotonic_ns();
            if let Some(log) = life.latency() {
                log.record([f.frame_seq, f.header.seq, f.publish_ns, received]);
            }
            m.on_frame(f, received);
        })?;
        // The decisions are taken after every input was read.
        let now = monotonic_ns();
        m.on_tick(now);
        // The clock measures the step's compute time (frame received → command computed).
        m.decide(now, monotonic_ns);
        if let Some(mut cmd) = m.take_command() {
            // The header stamp is the publish time, taken after the inputs were read: a stamp
            // from the wake-up (`now`) could precede the frame this command answers, and
            // recordings order by it. The deadline stays relative to the decision.
            cmd.header.stamp_ns = monotonic_ns();
            commands.send(&cmd)?;
        }
        if let Some(status) = m.status_due(now) {
            status_out.send(&status)?;
        }
        // The watchdog is pinged from this loop only, and not once the machine has faulted.
        life.cycle(now, m.state() != ControllerState::Fault, |b| {
            let st = m.status_snapshot();
            write_status(
                b,
                format_args!(
                    "{} step {}, error {:.3}",
                    m.state().name(),
                    st.step,
                    st.feature_error
                ),
            );
        })?;
        if m.should_exit() {
            break;
        }
    }
    let faulted = m.state() == ControllerState::Fault;
    life.stopping(if terminated {
        "Stopping: holding the robot"
    } else if faulted {
        "Stopping: fault (the robot was told to hold)"
    } else {
        "Stopping: done"
    });
    if terminated {
        info!("termination requested: holding");
        m.hold(monotonic_ns(), ControllerState::Holding);
        if let Some(cmd) = m.take_command() {
            commands.send(&cmd).ok();
        }
    }
    status_out.send(&m.status(monotonic_ns())).ok();
    life.finish(&waiter)?;
    if let Some(path) = &args.summary {
        write_summary(path, &m)?;
        info!(path = %path.display(), "summary written");
    }
    let st = m.status_snapshot();
    info!(
        converged = m.converged(),
        steps = st.step,
        error = st.feature_error,
        features = m.counts.features,
        commands = m.counts.commands,
        states = m.counts.states,
        unnotified_features = features.unnotified(),
        unnotified_states = states.unnotified(),
        "controller done"
    );
    if terminated {
        return Ok(ExitCode::SUCCESS);
    }
    // The loop ends otherwise only when the machine says so: converged (0) or faulted (1,
    // after the hold it sent), so that systemd's Restart=on-failure and an operator see it.
    let code = m.exit_code().unwrap_or(EXIT_FAILURE);
    if faulted {
        error!("the controller faulted (a hold was sent): exit {code}");
    }
    Ok(ExitCode::from(code))
}
