//! `vs-fake-hses`: a fake Yaskawa HSES controller on UDP, for integration tests and demos.

use std::net::{SocketAddr, UdpSocket};
use std::sync::Mutex;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use robot_adapter::hses::fake::{FakeConfig, FakeController, parse_pose_mm_deg, serve};
use tracing::info;

/// Fake Yaskawa High-Speed Ethernet Server (robot-control division).
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// Address to bind, e.g. 127.0.0.1:10040 (port 0 picks a free port; it is logged).
    #[arg(long)]
    bind: SocketAddr,
    /// Drop every Nth reply (0 = never).
    #[arg(long, default_value_t = 0)]
    drop_every: u32,
    /// Delay every reply by this many milliseconds.
    #[arg(long, default_value_t = 0)]
    delay_ms: u64,
    /// Raise an alarm on the move request that follows N accepted moves.
    #[arg(long)]
    alarm_after: Option<u32>,
    /// Start pose in the base frame: "x,y,z,rx,ry,rz" in mm and degrees (R = Rz·Ry·Rx).
    #[arg(long, default_value = "500,0,400,180,0,0", allow_hyphen_values = true)]
    start: String,
    /// Start with the servo on.
    #[arg(long)]
    servo_on: bool,
    /// Start in teach mode (no command remote): servo and move commands are refused.
    #[arg(long)]
    no_remote: bool,
}

fn main() -> Result<()> {
    // Logs on stderr: stdout carries only the "listening on ADDR" line for scripts.
    ipc_types::logging::init();
    let args = Args::parse();
    let start_pose = parse_pose_mm_deg(&args.start)
        .map_err(anyhow::Error::msg)
        .context("invalid --start")?;
    let config = FakeConfig {
        start_pose,
        servo_on: args.servo_on,
        remote: !args.no_remote,
        drop_every: args.drop_every,
        reply_delay: Duration::from_millis(args.delay_ms),
        alarm_after_moves: args.alarm_after,
        ..FakeConfig::default()
    };
    let socket = UdpSocket::bind(args.bind).with_context(|| format!("binding {}", args.bind))?;
    let addr = socket.local_addr().context("local address")?;
    info!(%addr, ?config, "vs-fake-hses listening");
    // Plain line on stdout so scripts and tests can learn the port when binding port 0.
    println!("listening on {addr}");
    let controller = Mutex::new(FakeController::new(config));
    // Never set: the process runs until it is killed.
    let stop = AtomicBool::new(false);
    serve(&socket, &controller, &stop).context("serving HSES")
}
