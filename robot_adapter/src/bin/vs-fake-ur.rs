//! `vs-fake-ur`: a fake Universal Robots controller (RTDE server and secondary interface) on
//! loopback, for integration tests and the demo (`robot_adapter::ur::fake`).

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use robot_adapter::hses::fake::parse_pose_mm_deg;
use robot_adapter::ur::rtde::robot_mode;
use robot_adapter::ur::{FakeUr, FakeUrConfig, WireFault};

/// Fake Universal Robots controller: RTDE (protocol v2) and the secondary interface.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1")]
    listen: IpAddr,
    /// RTDE port (0 picks a free port; both ports are printed).
    #[arg(long, default_value_t = 30004)]
    rtde_port: u16,
    /// Secondary-interface port (URScript programs).
    #[arg(long, default_value_t = 30002)]
    script_port: u16,
    /// Start TCP pose in the base frame: "x,y,z,roll,pitch,yaw" in mm and degrees
    /// (R = Rz(yaw)·Ry(pitch)·Rx(roll), as vs-fake-hses --start and sim.initial_rpy_deg).
    #[arg(long, default_value = "400,0,400,180,0,0", allow_hyphen_values = true)]
    start: String,
    /// The controller version reported: "MAJOR.MINOR.BUGFIX.BUILD" (3.x is a CB3).
    #[arg(long, default_value = "5.12.0.0")]
    controller_version: String,
    /// Refuse every RTDE protocol version.
    #[arg(long)]
    refuse_protocol: bool,
    /// Accept the control program but never run it.
    #[arg(long)]
    program_does_not_start: bool,
    /// Report this robot mode (7 running; 3 power off, 5 idle).
    #[arg(long, default_value_t = robot_mode::RUNNING, allow_hyphen_values = true)]
    robot_mode: i32,
    /// A protective stop on the move request that follows N moves.
    #[arg(long)]
    protective_stop_after: Option<u32>,
    /// Close each RTDE connection after N data packages.
    #[arg(long, conflicts_with_all = ["late_after", "garbage_after", "truncate_after", "freeze_timestamp_after"])]
    drop_after: Option<u32>,
    /// After N data packages of a connection, send none for --late-ms (once).
    #[arg(long, conflicts_with_all = ["garbage_after", "truncate_after", "freeze_timestamp_after"])]
    late_after: Option<u32>,
    #[arg(long, default_value_t = 500)]
    late_ms: u64,
    /// After N data packages, bytes that are no RTDE message.
    #[arg(long, conflicts_with_all = ["truncate_after", "freeze_timestamp_after"])]
    garbage_after: Option<u32>,
    /// After N data packages, a data package shorter than its recipe.
    #[arg(long, conflicts_with = "freeze_timestamp_after")]
    truncate_after: Option<u32>,
    /// After N data packages, the timestamp stops advancing.
    #[arg(long)]
    freeze_timestamp_after: Option<u32>,
    /// A variable this controller does not have (NOT_FOUND in a recipe setup); repeatable.
    #[arg(long, value_name = "NAME")]
    missing_variable: Vec<String>,
    /// Put each input data package into the registers this long after it arrives (a busy
    /// controller).
    #[arg(long, default_value_t = 0)]
    input_delay_ms: u64,
}

fn parse_version(s: &str) -> Result<[u32; 4]> {
    let v: Vec<u32> = s
        .split('.')
        .map(str::parse)
        .collect::<Result<_, _>>()
        .with_context(|| format!("--controller-version {s:?}"))?;
    <[u32; 4]>::try_from(v.as_slice())
        .map_err(|_| anyhow::anyhow!("--controller-version {s:?}: four numbers expected"))
}

fn main() -> Result<()> {
    // Logs on stderr: stdout carries only the "listening on" line for scripts.
    ipc_types::logging::init();
    let a = Args::parse();
    let start_pose = parse_pose_mm_deg(&a.start)
        .map_err(anyhow::Error::msg)
        .context("invalid --start")?;
    // At most one: the flags conflict with each other.
    let wire_fault = [
        a.drop_after.map(|n| (n, WireFault::Drop)),
        a.late_after
            .map(|n| (n, WireFault::Late(Duration::from_millis(a.late_ms)))),
        a.garbage_after.map(|n| (n, WireFault::Garbage)),
        a.truncate_after.map(|n| (n, WireFault::Truncated)),
        a.freeze_timestamp_after
            .map(|n| (n, WireFault::FrozenTimestamp)),
    ]
    .into_iter()
    .flatten()
    .next();
    let config = FakeUrConfig {
        start_pose,
        controller_version: parse_version(&a.controller_version)?,
        accept_protocol: !a.refuse_protocol,
        program_starts: !a.program_does_not_start,
        robot_mode: a.robot_mode,
        protective_stop_after_moves: a.protective_stop_after,
        wire_fault,
        missing_variables: a.missing_variable,
        input_delay: Duration::from_millis(a.input_delay_ms),
    };
    let mut fake = FakeUr::spawn(
        SocketAddr::new(a.listen, a.rtde_port),
        SocketAddr::new(a.listen, a.script_port),
        config,
    )
    .with_context(|| {
        format!(
            "listening on {} ports {} and {}",
            a.listen, a.rtde_port, a.script_port
        )
    })?;
    println!(
        "listening on rtde {} script {}",
        fake.rtde_addr(),
        fake.script_addr()
    );
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("signal handler")?;
    }
    fake.wait(&stop);
    Ok(())
}
