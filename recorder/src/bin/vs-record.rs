//! `vs-record --ipc-prefix P --ipc-root R --out FILE.mcap [--duration-s S]
//! [--chunk-interval-ms MS] [--camera-config C --controller-config C] [--robot-config R]`:
//! records the four vservo streams of one system into an MCAP file (JSON messages, a JSON
//! schema per channel, and Foxglove well-known channels derived from them; see
//! `recorder::writer`). Chunks are closed at least every `--chunk-interval-ms`, so a killed
//! recorder loses at most that. Stops on SIGINT/SIGTERM or after `--duration-s`, then
//! finishes the file.
//!
//! `vs-record recover IN OUT`: rewrites a truncated recording (a killed recorder's, without
//! summary or footer) into a complete file, up to its last complete chunk.
//!
//! Exit codes: 0 done, 1 failure, 2 a bad configuration file.

use std::cell::Cell;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use ipc_types::config::IpcArgs;
use ipc_types::image::ImageReceiver;
use ipc_types::ipc::{self, Receiver, monotonic_ns};
use ipc_types::wait::{Waiter, Wake};
use ipc_types::{ControllerStatus, FeatureFrame, PoseCommand, RobotState, services};
use recorder::writer::{self, RecordingWriter};
use recorder::{Recordable, Recorded};
use tracing::{error, info, warn};

#[derive(Parser)]
#[command(
    name = "vs-record",
    version,
    about = "record the vservo streams to MCAP",
    after_help = "`vs-record recover IN OUT`: rewrite a truncated recording (a killed recorder's) \
                  into a complete one, up to its last complete chunk."
)]
struct Cli {
    #[command(flatten)]
    ipc: IpcArgs,
    /// The MCAP file to write.
    #[arg(long)]
    out: PathBuf,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Longest a chunk stays open, [10, 60000] ms: what a kill -9 can lose at most.
    #[arg(long, default_value_t = 1000.0)]
    chunk_interval_ms: f64,
    /// The camera's configuration: `[intrinsics]` and `[distortion]`, to draw the desired
    /// corners (with --controller-config).
    #[arg(long)]
    camera_config: Option<PathBuf>,
    /// The controller's configuration: its desired features (with --camera-config).
    #[arg(long)]
    controller_config: Option<PathBuf>,
    /// The robot's configuration: `[hand_eye]`, for the camera pose.
    #[arg(long)]
    robot_config: Option<PathBuf>,
    /// Record every N-th camera image of the image stream (vs-camera `[image_stream]`) as
    /// `/vservo/image` (foxglove.RawImage, about 2.7 MB of JSON each); 0: no images.
    #[arg(long, default_value_t = 0)]
    image_every: u32,
}

/// `vs-record recover IN OUT` (its own parser: recording takes no subcommand).
#[derive(Parser)]
#[command(
    name = "vs-record recover",
    about = "rewrite a truncated recording into a complete one (up to its last complete chunk)"
)]
struct RecoverCli {
    /// The truncated recording.
    input: PathBuf,
    /// The complete recording to write.
    out: PathBuf,
}

fn main() -> ExitCode {
    ipc_types::logging::init();
    if std::env::args_os().nth(1).is_some_and(|a| a == "recover") {
        let r = RecoverCli::parse_from(std::env::args_os().skip(1));
        return ipc_types::daemon::exit("vs-record", recover(&r.input, &r.out));
    }
    let cli = Cli::parse();
    let opts = match options(&cli) {
        Ok(o) => o,
        Err(e) => {
            error!("{e:#}");
            return ExitCode::from(2);
        }
    };
    ipc_types::daemon::exit("vs-record", run(&cli, opts))
}

fn recover(input: &std::path::Path, out: &std::path::Path) -> Result<()> {
    let r = recorder::recover(input, out)?;
    if let Some(why) = &r.truncated {
        info!(messages = r.messages, out = %out.display(), "recovered a truncated recording: {why}");
    } else {
        info!(messages = r.messages, out = %out.display(), "the recording was complete; copied");
    }
    Ok(())
}

/// The writer's options from the command line: a bad value or file is a configuration error.
fn options(cli: &Cli) -> Result<writer::Options> {
    let ms = cli.chunk_interval_ms;
    if !(10.0..=60_000.0).contains(&ms) {
        anyhow::bail!("--chunk-interval-ms = {ms}: allowed [10, 60000]");
    }
    let overlay = recorder::wellknown::overlay_from(
        cli.camera_config.as_deref(),
        cli.controller_config.as_deref(),
        cli.robot_config.as_deref(),
    )?;
    Ok(writer::Options {
        chunk_interval_ns: (ms * 1e6) as u64,
        overlay,
        images: cli.image_every > 0,
        ..writer::Options::default()
    })
}

/// One recorded stream: its receiver, MCAP channel and sequence bookkeeping.
struct Stream<T>
where
    T: Recordable + ipc_types::ipc::Message,
{
    rx: Receiver<T>,
    count: Cell<u32>,
    last_seq: Cell<u64>,
    gaps: Cell<u64>,
}

impl<T> Stream<T>
where
    T: Recordable + ipc_types::ipc::Message,
{
    fn open(node: &ipc::Node, spec: services::StreamSpec) -> Result<Self> {
        let rx = Receiver::<T>::open(node, spec)?;
        Ok(Self {
            rx,
            count: Cell::new(0),
            last_seq: Cell::new(0),
            gaps: Cell::new(0),
        })
    }

    /// Drains the queue into `batch` (stamp, message).
    fn drain(&self, batch: &mut Vec<(u64, Recorded)>, wrap: fn(T) -> Recorded) -> Result<()> {
        self.rx.drain(|m| {
            let h = m.header();
            let last = self.last_seq.get();
            if last != 0 && h.seq > last + 1 {
                self.gaps.set(self.gaps.get() + (h.seq - last - 1));
            }
            self.last_seq.set(h.seq);
            let n = self.count.get().wrapping_add(1);
            self.count.set(n);
            batch.push((h.stamp_ns, wrap(*m)));
        })?;
        Ok(())
    }
}

fn run(cli: &Cli, opts: writer::Options) -> Result<()> {
    let settings = cli.ipc.settings()?;
    let out = cli.out.as_path();
    let file = File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut w = RecordingWriter::new(BufWriter::new(file), opts)
        .with_context(|| format!("starting the MCAP file {}", out.display()))?;
    let node = ipc::open_node("vs-record", &settings)?;
    let frames = Stream::<FeatureFrame>::open(&node, services::FEATURES)?;
    let commands = Stream::<PoseCommand>::open(&node, services::COMMAND)?;
    let states = Stream::<RobotState>::open(&node, services::ROBOT_STATE)?;
    let status = Stream::<ControllerStatus>::open(&node, services::CONTROLLER_STATUS)?;

    let images = if cli.image_every > 0 {
        Some(ImageReceiver::open(&node).context("--image-every: the image stream")?)
    } else {
        None
    };
    let mut image_count = 0u64;
    let mut images_recorded = 0u64;

    let mut waiter = Waiter::new()?;
    if let Some(rx) = &images {
        waiter.add_image_receiver(rx)?;
    }
    waiter.add_receiver(&frames.rx)?;
    waiter.add_receiver(&commands.rx)?;
    waiter.add_receiver(&states.rx)?;
    waiter.add_receiver(&status.rx)?;
    // Bounds the delay of a sample whose notification has not arrived, closes chunks on time
    // while the streams are quiet, and checks the end.
    waiter.add_timer(50_000_000)?;
    let end = cli
        .duration_s
        .filter(|d| d.is_finite() && *d >= 0.0)
        .map(|d| Instant::now() + Duration::from_secs_f64(d));
    info!(out = %out.display(), "recording");
    let mut batch = Vec::with_capacity(256);
    loop {
        let stop = waiter.wait(None, |_| {})? == Wake::Terminate;
        batch.clear();
        frames.drain(&mut batch, Recorded::Frame)?;
        commands.drain(&mut batch, Recorded::Command)?;
        states.drain(&mut batch, Recorded::State)?;
        status.drain(&mut batch, Recorded::Status)?;
        // Within a wake-up, in publication order across the streams.
        batch.sort_by_key(|b| b.0);
        let now = monotonic_ns();
        for (stamp, msg) in &batch {
            w.write(msg, *stamp, now).context("writing a message")?;
        }
        if let Some(rx) = &images {
            let every = u64::from(cli.image_every);
            let mut result = Ok(());
            rx.drain(|img| {
                image_count += 1;
                if result.is_ok() && (image_count - 1).is_multiple_of(every) {
                    images_recorded += 1;
                    result = w.write_image(img, now);
                }
            })?;
            result.context("writing an image")?;
        }
        w.tick(monotonic_ns()).context("closing a chunk")?;
        if stop || end.is_some_and(|e| Instant::now() >= e) {
            break;
        }
    }
    w.finish().context("finishing the MCAP file")?;
    let gaps = frames.gaps.get() + commands.gaps.get() + states.gaps.get() + status.gaps.get();
    if gaps > 0 {
        warn!(gaps, "messages lost (queue overflow) while recording");
    }
    let counts = BTreeMap::from([
        ("features", frames.count.get()),
        ("commands", commands.count.get()),
        ("robot_states", states.count.get()),
        ("controller_status", status.count.get()),
    ]);
    info!(?counts, gaps, images_recorded, "recording finished");
    Ok(())
}
