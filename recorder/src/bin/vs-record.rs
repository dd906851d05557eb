//! `vs-record --ipc-prefix P --ipc-root R --out FILE.mcap [--duration-s S]`: records the four
//! vservo streams of one system into an MCAP file (JSON messages, a JSON schema per channel;
//! Foxglove opens it). log_time and publish_time are the publisher's `header.stamp_ns`
//! (CLOCK_MONOTONIC). Stops on SIGINT/SIGTERM or after `--duration-s`, then finishes the file.
//! Exit codes: 0 done, 1 failure.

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
use ipc_types::ipc::{self, Receiver};
use ipc_types::wait::{Waiter, Wake};
use ipc_types::{ControllerStatus, FeatureFrame, PoseCommand, RobotState, services};
use recorder::Recordable;
use tracing::{info, warn};

#[derive(Parser)]
#[command(
    name = "vs-record",
    version,
    about = "record the vservo streams to MCAP"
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
}

fn main() -> ExitCode {
    ipc_types::logging::init();
    ipc_types::daemon::exit("vs-record", run(&Cli::parse()))
}

/// One recorded stream: its receiver, MCAP channel and sequence bookkeeping.
struct Stream<T>
where
    T: Recordable + ipc_types::ipc::Message,
{
    rx: Receiver<T>,
    channel: u16,
    count: Cell<u32>,
    last_seq: Cell<u64>,
    gaps: Cell<u64>,
}

impl<T> Stream<T>
where
    T: Recordable + ipc_types::ipc::Message,
{
    fn open(
        node: &ipc::Node,
        spec: services::StreamSpec,
        w: &mut mcap::Writer<BufWriter<File>>,
    ) -> Result<Self> {
        let rx = Receiver::<T>::open(node, spec)?;
        let channel = recorder::add_channel::<T, _>(w, spec.name).context("adding a channel")?;
        Ok(Self {
            rx,
            channel,
            count: Cell::new(0),
            last_seq: Cell::new(0),
            gaps: Cell::new(0),
        })
    }

    /// Drains the queue into `batch` (log_time, channel, sequence, JSON).
    fn drain(&self, batch: &mut Vec<(u64, u16, u32, Vec<u8>)>) -> Result<()> {
        self.rx.drain(|m| {
            let h = m.header();
            let last = self.last_seq.get();
            if last != 0 && h.seq > last + 1 {
                self.gaps.set(self.gaps.get() + (h.seq - last - 1));
            }
            self.last_seq.set(h.seq);
            let n = self.count.get().wrapping_add(1);
            self.count.set(n);
            batch.push((
                h.stamp_ns,
                self.channel,
                n,
                m.to_json().to_string().into_bytes(),
            ));
        })?;
        Ok(())
    }
}

fn run(cli: &Cli) -> Result<()> {
    let settings = cli.ipc.settings()?;
    let file = File::create(&cli.out).with_context(|| format!("creating {}", cli.out.display()))?;
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .profile("")
        .create(BufWriter::new(file))
        .context("starting the MCAP file")?;
    let node = ipc::open_node("vs-record", &settings)?;
    let frames = Stream::<FeatureFrame>::open(&node, services::FEATURES, &mut w)?;
    let commands = Stream::<PoseCommand>::open(&node, services::COMMAND, &mut w)?;
    let states = Stream::<RobotState>::open(&node, services::ROBOT_STATE, &mut w)?;
    let status = Stream::<ControllerStatus>::open(&node, services::CONTROLLER_STATUS, &mut w)?;

    let mut waiter = Waiter::new()?;
    waiter.add_receiver(&frames.rx)?;
    waiter.add_receiver(&commands.rx)?;
    waiter.add_receiver(&states.rx)?;
    waiter.add_receiver(&status.rx)?;
    // Bounds the delay of a sample whose notification has not arrived, and checks the end.
    waiter.add_timer(50_000_000)?;
    let end = cli
        .duration_s
        .filter(|d| d.is_finite() && *d >= 0.0)
        .map(|d| Instant::now() + Duration::from_secs_f64(d));
    info!(out = %cli.out.display(), "recording");
    let mut batch = Vec::with_capacity(256);
    loop {
        let stop = waiter.wait(None, |_| {})? == Wake::Terminate;
        batch.clear();
        frames.drain(&mut batch)?;
        commands.drain(&mut batch)?;
        states.drain(&mut batch)?;
        status.drain(&mut batch)?;
        // Within a wake-up, in publication order across the streams.
        batch.sort_by_key(|b| b.0);
        for (t, channel, sequence, data) in &batch {
            let header = mcap::records::MessageHeader {
                channel_id: *channel,
                sequence: *sequence,
                log_time: *t,
                publish_time: *t,
            };
            w.write_to_known_channel(&header, data)
                .context("writing a message")?;
        }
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
    info!(?counts, gaps, "recording finished");
    Ok(())
}
