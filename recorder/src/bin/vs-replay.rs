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
use recorder::{Entry, Recorded, Retime};
use tracing::{info, warn};

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Rate {
    /// Keep the recorded spacing between messages.
    Realtime,
    /// As fast as the live controller keeps up.
    Fast,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Start {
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
    start: Start,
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

/// What of a command a replay must reproduce: the increment, k, lambda, hold (not the stamps,
/// which are this run's).
fn command_bits(c: &PoseCommand) -> ([u64; 3], [u64; 3], u64, u64, u8) {
    (
        c.translation_m.map(f64::to_bits),
        c.rotation_rad.map(f64::to_bits),
        c.k.to_bits(),
        c.lambda.to_bits(),
        c.hold,
    )
}

/// The live commands against the recorded ones (`--verify`).
#[derive(Default)]
struct Verdict {
    /// The first live command that differs: its index, the recorded one and the live one.
    first_difference: Option<(usize, PoseCommand, PoseCommand)>,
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

/// The messages to play and the recorded controller's commands (log times).
fn plan(entries: &[Entry], start: Start) -> (Vec<Entry>, Vec<u64>, Option<u64>) {
    let session = entries.iter().find_map(|e| match e.msg {
        Recorded::Command(c) => Some(c.session_ns),
        Recorded::Status(s) => Some(s.session_ns),
        _ => None,
    });
    // When each recorded command was sent: its stamp, but never before the frame it answers
    // (an earlier controller stamped a command with its wake-up time, which can precede the
    // frame read in that same wake-up; waiting for such a command before playing its frame
    // would deadlock). A camera restart repeats frame numbers: the first one counts.
    let mut frames = std::collections::HashMap::new();
    for e in entries {
        if let Recorded::Frame(f) = e.msg {
            frames.entry(f.frame_seq).or_insert(e.log_time);
        }
    }
    let frame_time = |seq: u64| frames.get(&seq).copied();
    let mut cmds: Vec<u64> = entries
        .iter()
        .filter_map(|e| match e.msg {
            Recorded::Command(c) if Some(c.session_ns) == session => Some(
                frame_time(c.frame_seq)
                    .filter(|_| c.frame_seq != 0)
                    .map_or(e.log_time, |t| e.log_time.max(t.saturating_add(1))),
            ),
            _ => None,
        })
        .collect();
    cmds.sort_unstable();
    let mut play: Vec<Entry> = entries
        .iter()
        .filter(|e| matches!(e.msg, Recorded::Frame(_) | Recorded::State(_)))
        .copied()
        .collect();
    // Stable: equal stamps keep the file order.
    play.sort_by_key(|e| e.log_time);
    // The frame the recorded controller's first command answered: that is where it started
    // (what iceoryx2's history and the first wake-ups gave it before are superseded by it).
    let first_frame = entries.iter().find_map(|e| match e.msg {
        Recorded::Command(c) if Some(c.session_ns) == session && c.frame_seq != 0 => {
            Some(c.frame_seq)
        }
        _ => None,
    });
    let start_at = match (start, first_frame) {
        (Start::Controller, Some(seq)) => play
            .iter()
            .position(|e| matches!(e.msg, Recorded::Frame(f) if f.frame_seq == seq)),
        _ => None,
    };
    if let Some(at) = start_at {
        // With the newest robot state before that frame.
        let state = play[..at]
            .iter()
            .rposition(|e| matches!(e.msg, Recorded::State(_)));
        play = play
            .iter()
            .enumerate()
            .filter(|(i, _)| *i >= at || Some(*i) == state)
            .map(|(_, e)| *e)
            .collect();
    }
    (play, cmds, session)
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
    let entries = recording.entries;
    let (play, cmds, recorded_session) = plan(&entries, cli.start);
    let recorded: Vec<PoseCommand> = entries
        .iter()
        .filter_map(|e| match e.msg {
            Recorded::Command(c) if Some(c.session_ns) == recorded_session => Some(c),
            _ => None,
        })
        .collect();
    let mut verdict = Verdict::default();
    if play.is_empty() {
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
        messages = play.len(),
        recorded_commands = cmds.len(),
        "replaying"
    );
    let mut live_cmds = 0usize;
    let count_live = |live_cmds: &mut usize, verdict: &mut Verdict| -> Result<()> {
        commands.drain(|c| {
            if Some(c.session_ns) == live_session {
                let n = *live_cmds;
                if verdict.first_difference.is_none()
                    && recorded
                        .get(n)
                        .is_none_or(|r| command_bits(r) != command_bits(c))
                {
                    let r = recorded.get(n).copied().unwrap_or_default();
                    verdict.first_difference = Some((n, r, *c));
                }
                *live_cmds += 1;
            }
        })?;
        Ok(())
    };
    let retime = Retime::new(&play, monotonic_ns());
    let mut prev: Option<(u64, Instant)> = None;
    let mut diverged = false;
    for e in &play {
        // Causality: the recorded commands sent before this message must have been sent live.
        let due = cmds.partition_point(|&t| t < e.log_time);
        let t0 = Instant::now();
        while live_session.is_some() && !diverged {
            count_live(&mut live_cmds, &mut verdict)?;
            if live_cmds >= due {
                break;
            }
            if t0.elapsed() > wait {
                warn!(
                    expected = due,
                    got = live_cmds,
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
                if let (Some(live), Some(rec)) = (live_session, recorded_session)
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
    while live_session.is_some() && !diverged && live_cmds < cmds.len() && t0.elapsed() < wait {
        count_live(&mut live_cmds, &mut verdict)?;
        std::thread::sleep(Duration::from_millis(1));
    }
    info!(
        played = play.len(),
        live_commands = live_cmds,
        recorded_commands = cmds.len(),
        "replay finished"
    );
    if cli.verify {
        if let Some((n, rec, live)) = verdict.first_difference {
            return Err(Diverged(format!(
                "the live controller's command {n} differs from the recorded one: \
                 recorded {rec:?}, live {live:?}"
            ))
            .into());
        }
        if live_cmds != recorded.len() {
            return Err(Diverged(format!(
                "the live controller sent {live_cmds} commands, the recording has {}",
                recorded.len()
            ))
            .into());
        }
        info!(
            commands = live_cmds,
            "verified: every live command is bit-identical to the recorded one"
        );
    }
    Ok(())
}
