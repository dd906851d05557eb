//! `vs-camera run --config camera.toml`: the camera daemon. Subscribes to RobotState, asks its
//! frame source for a frame at the configured rate (`trigger.mode = "rate"`) or once the robot
//! has settled after a new command (`"settled"`, for step mode, with a slow keep-alive), and
//! publishes FeatureFrame. The source (`source = ...`, see `camera_adapter::config`) captures
//! and detects; capture/decode failures are counted and logged (and in the periodic log).
//!
//! `vs-camera detect --config camera.toml IMAGE...`: one JSON line per image.
//! `vs-camera teach --config camera.toml --out desired.toml`: the desired-features file.
//!
//! `[image_stream] enabled = true` (image sources): every grey image is captured into a loaned
//! sample of `vservo/camera_image` and published after its FeatureFrame
//! (`camera_adapter::image_out`).
//!
//! This file is the wiring: when to take a frame is `camera_adapter::trigger`, the
//! configuration → exit 2, realtime, systemd notifications and reports skeleton is
//! `ipc_types::daemon`'s.
//!
//! Exit codes: 0 on SIGINT/SIGTERM (or when a non-looping replay ends), 1 on a runtime
//! failure, 2 on a bad configuration (detect: also an unreadable image).

#[path = "vs-camera/commands.rs"]
mod commands;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Result, anyhow};
use camera_adapter::config::{CameraConfig, Settings, open_source};
use camera_adapter::detector::SearchMode;
use camera_adapter::image_out::ImageOut;
use camera_adapter::source::{FrameSource, SourceError};
use camera_adapter::trigger::Trigger;
use clap::Subcommand;
use ipc_types::daemon::{self, Lifecycle, RunArgs};
use ipc_types::image::ImageSender;
use ipc_types::ipc::{self, Receiver, Sender, monotonic_ns};
use ipc_types::latency::LatencyLog;
use ipc_types::notify::write_status;
use ipc_types::wait::Waiter;
use ipc_types::{FeatureFrame, FrameStatus, Header, RobotState, services};
use tracing::{debug, debug_span, info, warn};

/// Counts heap allocations, so the steady-state loop can show it makes none (`--alloc-report`).
#[global_allocator]
static ALLOC: ipc_types::alloc::CountingAlloc = ipc_types::alloc::CountingAlloc;

#[derive(Subcommand)]
enum Command {
    /// Run the camera daemon. `--latency-out`: the detector timing of every published frame
    /// (frame_seq, stage: 1 track / 2 roi / 3 full-frame, detection start and end); image
    /// sources only, sim-points has no detector.
    Run(RunArgs),
    /// Detect the pattern in image files: one JSON line per image on stdout
    /// (`{"file", "status", "corners_px", "normalized"}`, invalid corners null; default
    /// order: first corner nearest the top-left, then clockwise; `kind = "aruco"`: plus
    /// `"ids"` found, corners in `marker_ids` order, each TL, TR, BR, BL as printed). Exit 2
    /// on an unreadable file.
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
    match daemon::Cli::<Command>::parse_as(NAME, "vservo camera daemon") {
        Command::Run(args) => daemon::run_command::<CameraConfig, _, _>(NAME, &args, run),
        Command::Detect { config, images } => commands::detect(&config, &images),
        Command::Teach { config, out } => commands::teach(&config, &out),
    }
}

const NAME: &str = "vs-camera";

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
    /// Periodic log: last report and the counters then.
    report_ns: u64,
    reported: [u64; 4],
}

/// Period of the camera's summary log line.
const REPORT_PERIOD_NS: u64 = 10_000_000_000;

impl FrameOut {
    /// `latency`: `--latency-out`'s log of the detector timing per published frame.
    fn capture(
        &mut self,
        source: &mut dyn FrameSource,
        latest: Option<&RobotState>,
        latency: Option<&mut LatencyLog>,
    ) -> Result<()> {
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
                // The image it was detected in follows it (`[image_stream]`).
                if let Some(images) = source.image_sink() {
                    images.frame_published();
                }
                if let (Some(log), Some(t)) = (latency, source.last_detection()) {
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

fn run(s: &Settings, args: &RunArgs) -> Result<()> {
    // (frame_seq, stage: 1 track / 2 roi / 3 full-frame, detection start, end) per frame.
    let mut life = Lifecycle::new(NAME, args, ipc_types::latency::CAMERA_DETECTIONS, "frames");
    let node = ipc::open_node(NAME, &s.ipc)?;
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE)?;
    let sender = Sender::<FeatureFrame>::open(&node, services::FEATURES)?;
    let mut source = open_source(s, s.order_reference())
        .map_err(|e| anyhow!("opening the camera source: {e}"))?;
    let session_ns = monotonic_ns();
    // `[image_stream]`: every image captured into a loaned sample, sent after its frame.
    let images = if s.image_stream {
        let out = ImageOut::new(ImageSender::open(&node)?, session_ns);
        let counts = (out.published.clone(), out.failed.clone());
        if !source.set_image_sink(Box::new(out)) {
            anyhow::bail!("source {} has no images for [image_stream]", source.name());
        }
        Some(counts)
    } else {
        None
    };
    info!(
        source = source.name(),
        mode = ?s.mode,
        ordered_by_desired = s.desired.is_some(),
        image_stream = s.image_stream,
        "camera running"
    );
    let mut out = FrameOut {
        sender,
        session_ns,
        seq: 0,
        last_ns: 0,
        failing: false,
        failed: 0,
        lost: 0,
        partial: 0,
        ended: false,
        report_ns: monotonic_ns(),
        reported: [0; 4],
    };

    let mut waiter = Waiter::new()?;
    waiter.add_receiver(&states)?;
    let mut trigger = Trigger::new(s.mode, s.keepalive_ns);
    let tick_period = trigger.tick_period(s.frame_period, source.frame_period());
    // The frame clock: a timerfd on absolute deadlines, so the frame rate does not drift and
    // is not rounded to milliseconds.
    let tick_token = waiter.add_timer(u64::try_from(tick_period.as_nanos()).unwrap_or(u64::MAX))?;
    // `[realtime] spin_window_us`: in rate mode the frame clock is the periodic input.
    if trigger.clocked() {
        waiter.anticipate(tick_token);
    }

    // systemd: services open, loop about to start.
    life.ready("Waiting for the robot state", monotonic_ns());

    let mut latest: Option<RobotState> = None;
    // Until SIGINT/SIGTERM.
    while let Some(tick) = waiter.wait_ticked(tick_token)? {
        // Drained on every wake-up, not only after a notification: a restarted publisher may
        // take a moment to reach this listener, and the tick then bounds the delay.
        if let Some(st) = states.latest()? {
            latest = Some(st);
        }
        if trigger.due(tick, latest.as_ref(), monotonic_ns(), out.last_ns) {
            out.capture(source.as_mut(), latest.as_ref(), life.latency())?;
        }
        if out.ended {
            break;
        }
        out.report(monotonic_ns());
        // The watchdog is pinged from this loop only, and not while the source fails.
        life.cycle(monotonic_ns(), !out.failing, |b| {
            if latest.is_none() {
                b.push_str("Waiting for the robot state");
            } else {
                write_status(b, format_args!("Publishing, frame {}", out.seq));
            }
        })?;
    }
    life.stopping("Stopping");
    if let Some((published, failed)) = &images {
        info!(
            published = published.get(),
            failed = failed.get(),
            "image stream"
        );
    }
    info!(
        frames = out.seq,
        failed = out.failed,
        lost = out.lost,
        partial = out.partial,
        // Frame-clock periods that passed while a capture was still running.
        missed_ticks = waiter.missed(tick_token),
        "camera stopped"
    );
    life.finish(&waiter)?;
    Ok(())
}
