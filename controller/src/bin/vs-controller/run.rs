//! `vs-controller run --config controller.toml [--summary FILE] [--latency-out FILE]
//! [--alloc-report FILE [--alloc-cycles N]]`: the controller daemon.
//!
//! One [`Waiter`] waits on the feature stream, the robot-state stream and a tick timer (the
//! status period, and often enough that a dead camera's feature deadline or a robot timeout is
//! noticed promptly). After each wake-up
//! every queued sample is drained (notifications coalesce), the state machine
//! ([`machine::Machine`]) acts, and its command and status are published.
//!
//! Exit codes: 0 after convergence (with `exit_on_converged`) or on SIGINT/SIGTERM (a hold is
//! sent first), 1 on a runtime failure or a fault, 2 on a bad configuration.

mod config;
mod machine;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, anyhow};
use ipc_types::alloc::AllocArgs;
use ipc_types::config::load;
use ipc_types::ipc::{self, Receiver, Sender, monotonic_ns};
use ipc_types::latency::{self, LatencyLog};
use ipc_types::notify::{SdNotify, write_status};
use ipc_types::services;
use ipc_types::wait::{Waiter, Wake};
use ipc_types::{ControllerState, ControllerStatus, FeatureFrame, PoseCommand, RobotState};
use serde::Serialize;
use tracing::{error, info};

use config::{ControllerConfig, Settings};
use machine::{Counts, Machine, Row};

#[derive(clap::Args)]
pub struct RunArgs {
    /// The controller's TOML configuration.
    #[arg(long)]
    pub config: PathBuf,
    /// Write a JSON summary of every step to this file on exit.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// Benchmarks: record every received frame (frame_seq, header.seq, publish_ns, receive
    /// time; CLOCK_MONOTONIC ns) into a buffer reserved at start, written to this JSON file on
    /// exit (`ipc_types::latency`, read by `cargo xtask bench`).
    #[arg(long)]
    pub latency_out: Option<PathBuf>,
    #[command(flatten)]
    pub alloc: AllocArgs,
}

pub fn main(args: RunArgs) -> ExitCode {
    ipc_types::logging::init();
    let file = args.config.display().to_string();
    let (settings, realtime) = match load::<ControllerConfig>(&args.config).and_then(|c| {
        c.realtime.validate(&file)?;
        Ok((config::validate(&args.config, &c)?, c.realtime))
    }) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("vs-controller: configuration error: {e}");
            return ExitCode::from(2);
        }
    };
    // Before the services and the loop: threads and memory created later inherit it.
    ipc_types::realtime::apply("vs-controller", &realtime);
    let out = Outputs {
        summary: args.summary.as_deref(),
        latency: args.latency_out.as_deref(),
        alloc: &args.alloc,
    };
    match run(settings, &out) {
        Ok(code) => code,
        Err(e) => {
            error!("vs-controller: {e:#}");
            ExitCode::from(1)
        }
    }
}

/// The files written on exit.
struct Outputs<'a> {
    summary: Option<&'a Path>,
    latency: Option<&'a Path>,
    alloc: &'a AllocArgs,
}

/// The `--summary` file.
#[derive(Serialize)]
struct Summary<'a> {
    law: &'static str,
    translation_term: &'static str,
    mode: &'static str,
    converged: bool,
    final_state: &'static str,
    steps: u64,
    final_error: f64,
    threshold: f64,
    rows: &'a [Row],
    messages: Counts,
    violations: Violations,
    rejected_frames: Rejected,
}

#[derive(Serialize)]
struct Violations {
    monitor: u32,
    compute_budget: u32,
    cycle_time: u32,
    frame_age: u32,
    law_errors: u32,
    holds: u32,
}

#[derive(Serialize)]
struct Rejected {
    non_finite: u32,
    too_few_points: u32,
    sequence: u32,
    stamp: u32,
    malformed: u32,
    duplicate: u32,
    out_of_range: u32,
}

fn write_summary(path: &Path, s: &Settings, m: &Machine) -> Result<()> {
    let st: &ControllerStatus = m.status_snapshot();
    let law = &s.servo.law;
    let summary = Summary {
        law: match law.kind {
            servo::LawKind::Traditional => "traditional",
            servo::LawKind::RotationalCompensation => "rotational-compensation",
        },
        translation_term: match law.translation_term {
            servo::TranslationTerm::Full => "full",
            servo::TranslationTerm::TranslationOnly => "translation-only",
        },
        mode: match s.mode {
            ipc_types::ServoMode::Step => "step",
            ipc_types::ServoMode::Stream => "stream",
        },
        converged: m.converged(),
        final_state: m.state().name(),
        steps: st.step,
        final_error: st.feature_error,
        threshold: s.servo.convergence.threshold,
        rows: m.rows(),
        messages: m.counts,
        violations: Violations {
            monitor: st.monitor_violations,
            compute_budget: st.deadline_misses,
            cycle_time: st.period_misses,
            frame_age: st.frame_age_violations,
            law_errors: st.law_errors,
            holds: st.holds,
        },
        rejected_frames: Rejected {
            non_finite: st.rejected_non_finite,
            too_few_points: st.rejected_too_few_points,
            sequence: st.rejected_sequence,
            stamp: st.rejected_stamp,
            malformed: st.rejected_malformed,
            duplicate: st.rejected_duplicate,
            out_of_range: st.rejected_out_of_range,
        },
    };
    let json = serde_json::to_string_pretty(&summary)?;
    std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))
}

fn run(s: Settings, out: &Outputs<'_>) -> Result<ExitCode> {
    let mut latency = out.latency.map(|_| {
        LatencyLog::new(
            ["frame_seq", "seq", "publish_ns", "recv_ns"],
            latency::DEFAULT_CAPACITY,
        )
    });
    let node = ipc::open_node("vs-controller", &s.ipc)?;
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
    // Frequent enough for the status rate and to notice a timeout promptly.
    let tick_ns = s
        .status_period_ns
        .min(s.feature_deadline_ns / 5)
        .clamp(1_000_000, 100_000_000);
    waiter.add_timer(tick_ns)?;

    // systemd: services open, loop about to start.
    let mut sd = SdNotify::from_env();
    sd.ready("Idle, waiting for features and the robot", monotonic_ns());

    let mut status_seq = 0u64;
    let mut last_status_ns = 0u64;
    let mut terminated = false;
    let mut allocs = out.alloc.window();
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
        states.drain(|st| m.on_robot_state(st))?;
        features.drain(|f| {
            if let Some(log) = latency.as_mut() {
                log.record([f.frame_seq, f.header.seq, f.publish_ns, monotonic_ns()]);
            }
            m.on_frame(f, now)
        })?;
        m.on_tick(now);
        m.decide(now);
        if let Some(mut cmd) = m.take_command() {
            // The header stamp is the publish time, taken after the inputs were read: a stamp
            // from the wake-up (`now`) could precede the frame this command answers, and
            // recordings order by it. The deadline stays relative to the decision.
            cmd.header.stamp_ns = monotonic_ns();
            commands.send(&cmd)?;
        }
        if m.take_status_dirty() || now.saturating_sub(last_status_ns) >= s.status_period_ns {
            status_seq += 1;
            last_status_ns = now;
            status_out.send(&m.status(status_seq, now))?;
        }
        // The watchdog is pinged from this loop only, and not once the machine has faulted.
        sd.tick(now, m.state() != ControllerState::Fault, |b| {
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
        });
        // Once the window is complete the report goes out while the system still runs.
        allocs
            .cycle_and_report("vs-controller", out.alloc.alloc_report.as_deref())
            .context("writing the allocation report")?;
        if m.should_exit() {
            break;
        }
    }
    // Before anything at exit allocates.
    let alloc_report = allocs.finish();
    sd.stopping(if terminated {
        "Stopping: holding the robot"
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
    status_seq += 1;
    status_out.send(&m.status(status_seq, monotonic_ns())).ok();
    if let Some(r) = alloc_report {
        r.publish("vs-controller", out.alloc.alloc_report.as_deref())
            .context("writing the allocation report")?;
    }
    if let (Some(path), Some(log)) = (out.latency, latency.as_ref()) {
        log.write(path)
            .with_context(|| format!("writing {}", path.display()))?;
        info!(path = %path.display(), frames = log.len(), dropped = log.dropped(), "latency log written");
    }
    if let Some(path) = out.summary {
        write_summary(path, &s, &m)?;
        info!(path = %path.display(), "summary written");
    }
    waiter.log_spin_stats("vs-controller");
    let st = m.status_snapshot();
    info!(
        converged = m.converged(),
        steps = st.step,
        error = st.feature_error,
        features = m.counts.features,
        commands = m.counts.commands,
        states = m.counts.states,
        "controller done"
    );
    if terminated || m.converged() {
        Ok(ExitCode::SUCCESS)
    } else {
        Ok(ExitCode::from(1))
    }
}
