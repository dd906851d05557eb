//! `vs-replay --in FILE.mcap --ipc-prefix P --ipc-root R [--rate realtime|fast]
//! [--start controller|beginning]`: plays a recording's FeatureFrames and RobotStates back into
//! a system's services, in the recorded order (by log_time, the publish stamp), so that a
//! controller re-run on them computes the same commands.
//!
//! - `--start controller` (default): playback starts at the frame the recorded controller's
//!   first command answered (with the newest robot state before it), then everything after:
//!   what the controller had received before that frame did not influence it.
//! - Times are moved onto this boot's clock ([`recorder::Retime`]): each message's stamps by
//!   now − its log_time, so frame ages and deadlines hold as they did, and every session by
//!   one offset that puts the newest at the start of the replay, so a recording from a
//!   machine with a longer uptime has no stamp or session in the future.
//!   `RobotState.command_session_ns` of the recorded controller is rewritten to the live
//!   controller's session (read from its ControllerStatus), so the live controller sees its
//!   own commands executed.
//! - Pacing: before a message recorded after the recorded controller's n-th command, wait
//!   until the live controller has sent its n-th command (so it reacts to the same inputs);
//!   `realtime` also keeps the recorded spacing, `fast` does not sleep.
//!
//! A truncated recording (a killed recorder's, without summary or footer) is played up to its
//! last complete chunk, with a warning.
//!
//! `--verify` compares every live command with the recorded one, bit for bit.
//!
//! Exit codes: 0 played (and, with `--verify`, identical), 1 failure, 3 `--verify` found a
//! difference.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use ipc_types::config::IpcArgs;
use ipc_types::ipc::{self, Receiver, Sender, monotonic_ns};
use ipc_types::{ControllerStatus, FeatureFrame, PoseCommand, RobotState, services};
use recorder::replay::{Plan, Start, Verifier};
use recorder::{Recorded, Retime};
use tracing::{info, warn};

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Rate {
    /// Keep the recorded spacing between messages.
    Realtime,
    /// As fast as the live controller keeps up.
    Fast,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum StartArg {
    /// Where the recorded controller started.
    Controller,
    /// The first recorded message.
    Beginning,
}

#[derive(Parser)]
#[command(name = "vs-replay", version, about = "play a vservo recording back")]
struct Cli {
    /// The MCAP recording (from vs-record).
    #[arg(long = "in")]
    input: PathBuf,
    #[command(flatten)]
    ipc: IpcArgs,
    #[arg(long, value_enum, default_value = "realtime")]
    rate: Rate,
    #[arg(long, value_enum, default_value = "controller")]
    start: StartArg,
    /// How long to wait for the live controller (its first ControllerStatus), and for each of
    /// its commands.
    #[arg(long, default_value_t = 10.0)]
    wait_s: f64,
    /// Compare every command of the live controller with the recorded one (increment, k,
    /// lambda, hold, bit for bit) and exit 3 unless all are identical and as many. vs-replay
    /// reads each live command before it plays the next frame, so none can be lost on the
    /// way, which an observer such as vs-record cannot promise.
    #[arg(long)]
    verify: bool,
}

/// `--verify` found the live controller's commands differ from the recorded ones: exit 3.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct Diverged(String);

fn main() -> ExitCode {
    ipc_types::logging::init();
    match run(&Cli::parse()) {
        Err(e) if e.downcast_ref::<Diverged>().is_some() => {
            tracing::error!("{e:#}");
            ExitCode::from(3)
        }
        r => ipc_types::daemon::exit("vs-replay", r),
    }
}

fn run(cli: &Cli) -> Result<()> {
    let recording = recorder::read_recording(&cli.input)?;
    if let Some(why) = &recording.truncated {
        warn!(
            messages = recording.entries.len(),
            "{}: truncated, playing it up to its last complete chunk: {why}",
            cli.input.display()
        );
    }
    let start = match cli.start {
        StartArg::Controller => Start::Controller,
        StartArg::Beginning => Start::Beginning,
    };
    let plan = Plan::new(&recording.entries, start);
    let mut verifier = Verifier::new(&plan.commands);
    if plan.play.is_empty() {
        bail!(
            "{}: no FeatureFrame or RobotState to play",
            cli.input.display()
        );
    }
    let settings = cli.ipc.settings()?;
    let node = ipc::open_node("vs-replay", &settings)?;
    let frames = Sender::<FeatureFrame>::open(&node, services::FEATURES)?;
    let states = Sender::<RobotState>::open(&node, services::ROBOT_STATE)
        .context("opening the robot-state stream (is a robot running?)")?;
    let status = Receiver::<ControllerStatus>::open(&node, services::CONTROLLER_STATUS)?;
    let commands = Receiver::<PoseCommand>::open(&node, services::COMMAND)?;
    let wait = Duration::from_secs_f64(cli.wait_s.clamp(0.0, 3600.0));

    // The live controller: its session, so the replayed states show its commands executed.
    let t0 = Instant::now();
    let live_session = loop {
        if let Some(s) = status.latest()? {
            break Some(s.session_ns);
        }
        if t0.elapsed() > wait {
            warn!("no live controller: states are replayed unchanged");
            break None;
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    info!(
        messages = plan.play.len(),
        recorded_commands = plan.command_times.len(),
        "replaying"
    );
    let count_live = |verifier: &mut Verifier<'_>| -> Result<()> {
        commands.drain(|c| {
            if Some(c.session_ns) == live_session {
                verifier.on_live(c);
            }
        })?;
        Ok(())
    };
    let retime = Retime::new(&plan.play, monotonic_ns());
    let mut prev: Option<(u64, Instant)> = None;
    let mut diverged = false;
    for e in &plan.play {
        // Causality: the recorded commands sent before this message must have been sent live.
        let due = plan.commands_due(e.log_time);
        let t0 = Instant::now();
        while live_session.is_some() && !diverged {
            count_live(&mut verifier)?;
            if verifier.live() >= due {
                break;
            }
            if t0.elapsed() > wait {
                warn!(
                    expected = due,
                    got = verifier.live(),
                    "the live controller did not send the recorded commands: no more waiting"
                );
                diverged = true;
                break;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        if cli.rate == Rate::Realtime
            && let Some((t, at)) = prev
        {
            let gap = Duration::from_nanos(e.log_time.saturating_sub(t));
            if let Some(rest) = gap.checked_sub(at.elapsed()) {
                std::thread::sleep(rest);
            }
        }
        prev = Some((e.log_time, Instant::now()));
        match retime.apply(e, monotonic_ns()) {
            Recorded::Frame(f) => frames.send(&f)?,
            Recorded::State(mut s) => {
                if let (Some(live), Some(rec)) = (live_session, plan.session)
                    && s.command_session_ns == retime.session(rec)
                {
                    s.command_session_ns = live;
                }
                states.send(&s)?;
            }
            _ => {}
        }
    }
    // The commands that answered the last messages.
    let t0 = Instant::now();
    while live_session.is_some()
        && !diverged
        && verifier.live() < plan.command_times.len()
        && t0.elapsed() < wait
    {
        count_live(&mut verifier)?;
        std::thread::sleep(Duration::from_millis(1));
    }
    info!(
        played = plan.play.len(),
        live_commands = verifier.live(),
        recorded_commands = plan.command_times.len(),
        "replay finished"
    );
    if cli.verify {
        verifier.verdict().map_err(|d| Diverged(d.to_string()))?;
        info!(
            commands = verifier.live(),
            "verified: every live command is bit-identical to the recorded one"
        );
    }
    Ok(())
}
