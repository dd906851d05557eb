//! `vs-fake-hses`: a fake Yaskawa HSES controller on UDP, for integration tests and demos.

use std::net::{SocketAddr, UdpSocket};
use std::sync::Mutex;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use robot_adapter::hses::fake::{
    Chaos, FakeConfig, FakeController, parse_pose_mm_deg, serve_logged,
};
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
    /// Random wire faults: each reply is dropped, delayed, duplicated or reordered with this
    /// probability in percent (each), and a request processed late with half of it.
    #[arg(long, default_value_t = 0.0)]
    chaos_percent: f64,
    /// How late a delayed reply or request is, in milliseconds.
    #[arg(long, default_value_t = 400)]
    chaos_delay_ms: u64,
    /// Seed of the random faults (the same seed, the same decisions).
    #[arg(long, default_value_t = 0)]
    chaos_seed: u64,
    /// Append what the fake does to its robot here, one JSON line each: every move accepted
    /// (its increment), every move cut short (the fraction executed), every request held back
    /// and released (MotionEvent in robot_adapter::hses::fake).
    #[arg(long)]
    move_log: Option<std::path::PathBuf>,
}

fn main() -> Result<()> {
    // Logs on stderr: stdout carries only the "listening on ADDR" line for scripts.
    ipc_types::logging::init();
    let args = Args::parse();
    if !(0.0..=25.0).contains(&args.chaos_percent) {
        anyhow::bail!("--chaos-percent {} is outside [0, 25]", args.chaos_percent);
    }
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
    let mut fake = FakeController::new(config);
    if args.chaos_percent > 0.0 {
        let p = args.chaos_percent / 100.0;
        fake.set_chaos(Some(Chaos {
            seed: args.chaos_seed,
            drop: p,
            delay: p,
            delay_by: Duration::from_millis(args.chaos_delay_ms),
            duplicate: p,
            reorder: p,
            delay_request: p / 2.0,
        }));
    }
    let controller = Mutex::new(fake);
    // Never set: the process runs until it is killed.
    let stop = AtomicBool::new(false);
    let mut log = match &args.move_log {
        Some(path) => Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .with_context(|| format!("opening --move-log {}", path.display()))?,
        ),
        None => None,
    };
    let events = log.as_mut().map(|f| f as &mut dyn std::io::Write);
    serve_logged(&socket, &controller, &stop, events).context("serving HSES")
}
