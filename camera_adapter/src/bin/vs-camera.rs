//! `vs-camera run --config camera.toml`: the camera daemon. Subscribes to RobotState, asks its
//! frame source for a frame at the configured rate (`trigger.mode = "rate"`) or once the robot
//! has settled after a new command (`"settled"`, for step mode, with a slow keep-alive), and
//! publishes FeatureFrame. The source (`source = ...`, see `camera_adapter::config`) captures
//! and detects; capture/decode failures are counted and logged (and in the periodic log).
//!
//! `vs-camera detect --config camera.toml IMAGE...`: one JSON line per image.
//! `vs-camera teach --config camera.toml --out desired.toml`: the desired-features file.
//!
//! Exit codes: 0 on SIGINT/SIGTERM (or when a non-looping replay ends), 1 on a runtime
//! failure, 2 on a bad configuration (detect: also an unreadable image).

#[path = "vs-camera/commands.rs"]
mod commands;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, anyhow};
use camera_adapter::config::{Settings, TriggerMode, open_source};
use camera_adapter::detector::SearchMode;
use camera_adapter::source::{FrameSource, SourceError};
use clap::{Parser, Subcommand};
use ipc_types::alloc::AllocArgs;
use ipc_types::ipc::{self, Receiver, Sender, monotonic_ns};
use ipc_types::latency::{self, LatencyLog};
use ipc_types::notify::{SdNotify, write_status};
use ipc_types::wait::{Waiter, Wake};
use ipc_types::{FeatureFrame, FrameStatus, Header, RobotState, services};
use tracing::{debug, debug_span, error, info, warn};

/// Counts heap allocations, so the steady-state loop can show it makes none (`--alloc-report`).
#[global_allocator]
static ALLOC: ipc_types::alloc::CountingAlloc = ipc_types::alloc::CountingAlloc;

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
        /// Benchmarks: record the detector timing of every published frame (frame_seq, stage:
        /// 1 track / 2 roi / 3 full-frame, detection start and end; CLOCK_MONOTONIC ns) into a
        /// buffer reserved at start, written to this JSON file on exit (`ipc_types::latency`,
        /// read by `cargo xtask bench`). Image sources only: sim-points has no detector.
        #[arg(long)]
        latency_out: Option<PathBuf>,
        #[command(flatten)]
        alloc: AllocArgs,
    },
    /// Detect the pattern in image files: one JSON line per image on stdout
    /// (`{"file", "status", "corners_px", "normalized"}`, invalid corners null; default
    /// order: first corner nearest the top-left, then clockwise). Exit 2 on an unreadable file.
    Detect {
        #[arg(long)]
        config: PathBuf,
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Capture the desired image from the configured source (sim sources: at `[teach]`'s pose
    /// or the robot's current one), detect it and write the desired-features file.
    Teach {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> ExitCode {
    ipc_types::logging::init();
    let (config, latency_out, alloc) = match Cli::parse().command {
        Command::Run {
            config,
            latency_out,
            alloc,
        } => (config, latency_out, alloc),
        Command::Detect { config, images } => return commands::detect(&config, &images),
        Command::Teach { config, out } => return commands::teach(&config, &out),
    };
    let file = config.display().to_string();
    let loaded =
        ipc_types::config::load::<camera_adapter::config::CameraConfig>(&config).and_then(|c| {
            c.realtime.validate(&file)?;
            Ok((camera_adapter::config::validate(&config, &c)?, c.realtime))
        });
    let (settings, realtime) = match loaded {
        Ok(s) => s,
        Err(e) => {
            eprintln!("vs-camera: configuration error: {e}");
            return ExitCode::from(2);
        }
    };
    // Before the services and the loop: threads and memory created later inherit it.
    ipc_types::realtime::apply("vs-camera", &realtime);
    match run(&settings, latency_out.as_deref(), &alloc) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            error!("vs-camera: {e:#}");
            ExitCode::from(1)
        }
    }
}

/// Numbers and publishes frames.
struct FrameOut {
    sender: Sender<FeatureFrame>,
    session_ns: u64,
    seq: u64,
    last_ns: u64,
    /// The last capture failed (a source error, not "no robot state yet"): no watchdog ping.
    failing: bool,
    /// Frames the source failed to capture or decode (every one is also logged).
    failed: u64,
    /// Published frames with status lost / partial.
    lost: u64,
    partial: u64,
    /// A replayed source ran out of frames.
    ended: bool,
    /// `--latency-out`: the detector timing per published frame.
    latency: Option<LatencyLog>,
    /// Periodic log: last report and the counters then.
    report_ns: u64,
    reported: [u64; 4],
}

/// Period of the camera's summary log line.
const REPORT_PERIOD_NS: u64 = 10_000_000_000;

impl FrameOut {
    fn capture(&mut self, source: &mut dyn FrameSource, latest: Option<&RobotState>) -> Result<()> {
        let now = monotonic_ns();
        let _frame = debug_span!("frame", seq = self.seq + 1, source = source.name()).entered();
        match source.next_frame(latest, now) {
            Ok(mut frame) => {
                self.seq += 1;
                frame.frame_seq = self.seq;
                frame.session_ns = self.session_ns;
                match frame.status() {
                    Some(FrameStatus::Lost) => self.lost += 1,
                    Some(FrameStatus::Partial) => self.partial += 1,
                    _ => {}
                }
                let _publish = debug_span!("publish").entered();
                frame.publish_ns = monotonic_ns();
                frame.header = Header {
                    seq: self.seq,
                    stamp_ns: frame.publish_ns,
                };
                self.last_ns = now;
                self.failing = false;
                self.sender.send(&frame)?;
                if let (Some(log), Some(t)) = (self.latency.as_mut(), source.last_detection()) {
                    let stage = match t.mode {
                        SearchMode::Track => 1,
                        SearchMode::Roi => 2,
                        SearchMode::FullFrame => 3,
                    };
                    log.record([self.seq, stage, t.start_ns, t.end_ns]);
                }
                debug!(
                    frame = self.seq,
                    status = frame.status,
                    valid = frame.valid_count(),
                    capture_to_detect_us = frame.detect_ns.saturating_sub(frame.capture_ns) / 1000,
                    detect_to_publish_us = frame.publish_ns.saturating_sub(frame.detect_ns) / 1000,
                    "frame published"
                );
            }
            // Expected until the robot is up; not worth a log line per frame.
            Err(SourceError::NoRobotState) => {}
            Err(SourceError::EndOfStream) => {
                info!(frames = self.seq, "the source has no more frames");
                self.ended = true;
            }
            Err(e) => {
                self.failing = true;
                self.failed += 1;
                warn!(failed = self.failed, "no frame: {e}");
            }
        }
        Ok(())
    }

    /// Every `REPORT_PERIOD_NS`: frames published, failed, lost and partial since the start
    /// and in the last period.
    fn report(&mut self, now: u64) {
        if now.saturating_sub(self.report_ns) < REPORT_PERIOD_NS {
            return;
        }
        let c = [self.seq, self.failed, self.lost, self.partial];
        let d: [u64; 4] = std::array::from_fn(|i| c[i] - self.reported[i]);
        info!(
            frames = c[0],
            failed = c[1],
            lost = c[2],
            partial = c[3],
            new_frames = d[0],
            new_failed = d[1],
            "camera counters"
        );
        self.report_ns = now;
        self.reported = c;
    }
}

fn run(s: &Settings, latency_out: Option<&Path>, alloc: &AllocArgs) -> Result<()> {
    let node = ipc::open_node("vs-camera", &s.ipc)?;
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE)?;
    let sender = Sender::<FeatureFrame>::open(&node, services::FEATURES)?;
    let mut source = open_source(s, s.order_reference())
        .map_err(|e| anyhow!("opening the camera source: {e}"))?;
    info!(
        source = source.name(),
        mode = ?s.mode,
        ordered_by_desired = s.desired.is_some(),
        "camera running"
    );
    let mut out = FrameOut {
        sender,
        session_ns: monotonic_ns(),
        seq: 0,
        last_ns: 0,
        failing: false,
        failed: 0,
        lost: 0,
        partial: 0,
        ended: false,
        latency: latency_out.map(|_| {
            LatencyLog::new(
                ["frame_seq", "stage", "detect_start_ns", "detect_end_ns"],
                latency::DEFAULT_CAPACITY,
            )
        }),
        report_ns: monotonic_ns(),
        reported: [0; 4],
    };

    let mut waiter = Waiter::new()?;
    waiter.add_receiver(&states)?;
    let tick_period = match s.mode {
        // A replayed source (files, video) sets its own pace.
        TriggerMode::Rate => source.frame_period().unwrap_or(s.frame_period),
        // Checked often enough to keep the keep-alive period.
        TriggerMode::Settled => std::time::Duration::from_nanos(s.keepalive_ns / 4),
    };
    // The frame clock: a timerfd on absolute deadlines, so the frame rate does not drift and
    // is not rounded to milliseconds.
    let tick_token = waiter.add_timer(u64::try_from(tick_period.as_nanos()).unwrap_or(u64::MAX))?;
    // `[realtime] spin_window_us`: in rate mode the frame clock is the periodic input.
    if s.mode == TriggerMode::Rate {
        waiter.anticipate(tick_token);
    }

    // systemd: services open, loop about to start.
    let mut sd = SdNotify::from_env();
    sd.ready("Waiting for the robot state", monotonic_ns());

    let mut latest: Option<RobotState> = None;
    // (controller session, command seq) the last settled-trigger frame was taken for.
    let mut triggered_for: Option<(u64, u64)> = None;
    let mut allocs = alloc.window();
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
        // Drained on every wake-up, not only after a notification: a restarted publisher may
        // take a moment to reach this listener, and the tick then bounds the delay.
        if let Some(st) = states.latest()? {
            latest = Some(st);
        }
        match s.mode {
            TriggerMode::Rate => {
                if tick {
                    out.capture(source.as_mut(), latest.as_ref())?;
                }
            }
            TriggerMode::Settled => {
                let now = monotonic_ns();
                let settled_on = latest
                    .filter(|st| st.at_rest())
                    .map(|st| (st.command_session_ns, st.last_command_seq));
                if settled_on.is_some() && settled_on != triggered_for {
                    triggered_for = settled_on;
                    out.capture(source.as_mut(), latest.as_ref())?;
                } else if tick && now.saturating_sub(out.last_ns) >= s.keepalive_ns {
                    out.capture(source.as_mut(), latest.as_ref())?;
                }
            }
        }
        if out.ended {
            break;
        }
        out.report(monotonic_ns());
        // The watchdog is pinged from this loop only, and not while the source fails.
        sd.tick(monotonic_ns(), !out.failing, |b| {
            if latest.is_none() {
                b.push_str("Waiting for the robot state");
            } else {
                write_status(b, format_args!("Publishing, frame {}", out.seq));
            }
        });
        // Once the window is complete the report goes out while the system still runs.
        allocs
            .cycle_and_report("vs-camera", alloc.alloc_report.as_deref())
            .context("writing the allocation report")?;
    }
    // Before anything at exit allocates.
    let alloc_report_data = allocs.finish();
    sd.stopping("Stopping");
    waiter.log_spin_stats("vs-camera");
    info!(
        frames = out.seq,
        failed = out.failed,
        lost = out.lost,
        partial = out.partial,
        // Frame-clock periods that passed while a capture was still running.
        missed_ticks = waiter.missed(tick_token),
        "camera stopped"
    );
    if let (Some(path), Some(log)) = (latency_out, out.latency.as_ref()) {
        log.write(path)
            .with_context(|| format!("writing {}", path.display()))?;
        info!(path = %path.display(), frames = log.len(), dropped = log.dropped(), "latency log written");
    }
    if let Some(r) = alloc_report_data {
        r.publish("vs-camera", alloc.alloc_report.as_deref())
            .context("writing the allocation report")?;
    }
    Ok(())
}
