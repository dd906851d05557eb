//! The Unix-domain-socket baseline of `cargo xtask bench --uds`: three processes (this binary,
//! hidden subcommand `bench-uds-peer`) shaped like the daemons' pipeline, exchanging messages
//! of the same sizes over `SOCK_DGRAM` Unix sockets with blocking receives:
//!
//! camera (600-byte "FeatureFrame" at the rate) → controller (records, answers with a 112-byte
//! "PoseCommand" carrying the frame's publish stamp) → robot (records).
//!
//! It is not the daemons: no validation, no control law, no epoll set; it measures what the
//! kernel's socket path and wake-up cost on this machine, so the iceoryx2 daemons' hop can be
//! compared with it per percentile.

use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use ipc_types::ipc::monotonic_ns;
use ipc_types::latency::LatencyLog;

/// FeatureFrame and PoseCommand sizes (`ipc_types::msg`).
const FRAME_BYTES: usize = 600;
const COMMAND_BYTES: usize = 112;
/// `seq` of the message that ends a run.
const STOP: u64 = u64::MAX;

#[derive(clap::Args)]
pub struct PeerArgs {
    /// camera | controller | robot
    #[arg(long)]
    pub role: String,
    /// Directory of the sockets (`controller.sock`, `robot.sock`).
    #[arg(long)]
    pub dir: PathBuf,
    /// camera: frames per second.
    #[arg(long, default_value_t = 100.0)]
    pub rate_hz: f64,
    /// camera: seconds to send.
    #[arg(long, default_value_t = 5.0)]
    pub duration_s: f64,
    /// controller / robot: the latency log to write at the end.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// SCHED_FIFO priority (0: off), mlockall.
    #[arg(long, default_value_t = 0)]
    pub sched_fifo: u8,
    #[arg(long)]
    pub mlockall: bool,
}

fn put(buf: &mut [u8], at: usize, v: u64) {
    if let Some(b) = buf.get_mut(at..at + 8) {
        b.copy_from_slice(&v.to_le_bytes());
    }
}

fn get(buf: &[u8], at: usize) -> u64 {
    buf.get(at..at + 8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map_or(0, u64::from_le_bytes)
}

fn wait_for(path: &Path) -> Result<()> {
    let start = Instant::now();
    while !path.exists() {
        if start.elapsed() > Duration::from_secs(10) {
            bail!("{} did not appear", path.display());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(())
}

pub fn peer(a: &PeerArgs) -> Result<()> {
    let rt = ipc_types::realtime::RealtimeSection {
        sched_fifo_priority: a.sched_fifo,
        mlockall: a.mlockall,
        cpu_affinity: Vec::new(),
        busy_poll: false,
    };
    rt.validate("--sched-fifo")?;
    ipc_types::realtime::apply("bench-uds-peer", &rt);
    let controller_sock = a.dir.join("controller.sock");
    let robot_sock = a.dir.join("robot.sock");
    match a.role.as_str() {
        "camera" => {
            wait_for(&controller_sock)?;
            let s = UnixDatagram::unbound()?;
            s.connect(&controller_sock)?;
            let period_ns = (1e9 / a.rate_hz.clamp(0.5, 10_000.0)) as u64;
            let mut buf = [0u8; FRAME_BYTES];
            let start = Instant::now();
            // The daemons' frame clock: a timerfd on absolute deadlines (no drift, no bursts).
            let mut clock = ipc_types::wait::Waiter::new()?;
            clock.add_timer(period_ns)?;
            let mut seq = 0u64;
            while start.elapsed() < Duration::from_secs_f64(a.duration_s.max(0.0)) {
                if clock.wait(None, |_| {})? == ipc_types::wait::Wake::Terminate {
                    break;
                }
                seq += 1;
                put(&mut buf, 0, seq);
                put(&mut buf, 8, monotonic_ns());
                // A full receive queue drops the frame (as the iceoryx2 queue would).
                let _ = s.send(&buf);
            }
            put(&mut buf, 0, STOP);
            s.send(&buf).context("sending the stop message")?;
            Ok(())
        }
        "controller" | "robot" => {
            let is_controller = a.role == "controller";
            let own = if is_controller {
                &controller_sock
            } else {
                &robot_sock
            };
            let _ = std::fs::remove_file(own);
            let s =
                UnixDatagram::bind(own).with_context(|| format!("binding {}", own.display()))?;
            let to_robot = if is_controller {
                wait_for(&robot_sock)?;
                let t = UnixDatagram::unbound()?;
                t.connect(&robot_sock)?;
                Some(t)
            } else {
                None
            };
            let mut log = LatencyLog::new(
                ["seq", "publish_ns", "recv_ns", "unused"],
                ipc_types::latency::DEFAULT_CAPACITY,
            );
            let mut buf = [0u8; FRAME_BYTES];
            let mut cmd = [0u8; COMMAND_BYTES];
            loop {
                let n = s.recv(&mut buf)?;
                let recv_ns = monotonic_ns();
                let (seq, publish_ns) = (get(&buf[..n], 0), get(&buf[..n], 8));
                if let Some(t) = &to_robot {
                    put(&mut cmd, 0, seq);
                    put(&mut cmd, 8, publish_ns);
                    let _ = t.send(&cmd);
                }
                if seq == STOP {
                    break;
                }
                log.record([seq, publish_ns, recv_ns, 0]);
            }
            if let Some(out) = &a.out {
                log.write(out)
                    .with_context(|| format!("writing {}", out.display()))?;
            }
            let _ = std::fs::remove_file(own);
            Ok(())
        }
        other => bail!("unknown role {other:?} (camera, controller, robot)"),
    }
}
