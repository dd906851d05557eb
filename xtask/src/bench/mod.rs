//! `cargo xtask bench [--quick]`: latency of the real daemons (release builds) over iceoryx2.
//!
//! For each camera rate (14 Hz, 100 Hz, 1 kHz) the three daemons run in their own iceoryx2
//! system (unique prefix and root): vs-camera (sim-points, `trigger.mode = "rate"`),
//! vs-controller (stream mode, never converging, constant depth) and vs-robot (sim, short
//! motions). The controller and the robot record every received message with
//! `--latency-out` (`ipc_types::latency`); the step compute comes from the controller's
//! `--summary` rows. Measured (all CLOCK_MONOTONIC, one machine):
//!
//! - hop: controller receive − FeatureFrame.publish_ns (one IPC hop, one way);
//! - e2e: robot receive of the PoseCommand answering a frame − that frame's publish_ns (two
//!   hops and the control step);
//! - step: the controller's frame received → command computed (`compute_us`);
//! - late (e2e > min(0.2 period, 5 ms), too-late included), too late (e2e > period), lost
//!   (gaps in the frame sequence at the controller plus gaps in the command sequence at the
//!   robot), unanswered (frames the controller received that no command answered);
//! - corner detection: three more closed-loop runs at 14 Hz with vs-camera on rendered images
//!   (`camera-sim-image.toml`), one per `detector.first_stage` (track, roi, full-frame), the
//!   camera recording each detection's start and end and the stage that produced it
//!   (`vs-camera run --latency-out`).
//!
//! - the camera image hop ([`image_hop`]): a 2 MB grey image over the zero-copy image stream
//!   against a Unix-domain socket, same payload, same run (`--image-hop-only`: just this).
//!
//! Every rate runs on each of `--transports` (iceoryx2 with the socket event, iceoryx2 with the
//! semaphore event, UDS: the same daemons, `[ipc] transport` / `[ipc] event`), with each of
//! `--spin-window-us` (0: off), interleaved so a change of load hits all of them alike, and the
//! whole sweep `--repeat` times: each iceoryx2 run carries its ratio to the UDS run beside it,
//! and the summary gives the median p50 and p99.9 over the repeats and in how many repeats the
//! shared-memory path beat UDS. Each run records the load average and the CPU time stolen by
//! the hypervisor and spent busy during it (`/proc/stat`).
//!
//! Writes `target/bench/latency.json` ([`report::BenchReport`]) and `image_hop.json`, and
//! prints tables.

mod image_hop;
mod report;

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use controller::summary::Summary;
use hdrhistogram::Histogram;
use ipc_types::ipc::{EventKind, IpcSettings, Transport};
use ipc_types::latency::{self, LatencyFile};

use crate::procs::{Daemon, build, load_config, read_json, section, write_config};
use report::{
    BenchReport, ByStage, DetectRun, Detection, Machine, Percentiles, RateRun, print_detection,
    print_runs,
};

#[derive(clap::Args)]
pub struct BenchArgs {
    /// A shortened run (a few seconds per rate, under 2 minutes in all).
    #[arg(long)]
    pub quick: bool,
    /// Seconds per rate (overrides the defaults: 30 s, 5 s with --quick).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Write `[realtime] sched_fifo_priority` into every daemon's config (0: off).
    #[arg(long, default_value_t = 0)]
    pub sched_fifo: u8,
    /// Write `[realtime] mlockall = true` into every daemon's config.
    #[arg(long)]
    pub mlockall: bool,
    /// Write `[realtime] busy_poll = true` into these daemons' configs (comma-separated:
    /// camera, controller, robot).
    #[arg(long, value_delimiter = ',', value_parser = ["camera", "controller", "robot"])]
    pub busy_poll: Vec<String>,
    /// Write `[realtime] spin_window_us = N` into every daemon's config (spin ± N µs around
    /// the expected frame / command / tick; 0: off); each value is a run of its own.
    #[arg(long, value_delimiter = ',', default_values_t = [0, 100])]
    pub spin_window_us: Vec<u32>,
    /// Give the controller the last core to itself (`cpu_affinity`) and the camera and the
    /// robot the others.
    #[arg(long)]
    pub pin_controller: bool,
    /// Only the camera image hop (zero-copy image stream against UDS), no daemons.
    #[arg(long)]
    pub image_hop_only: bool,
    /// The transports each rate runs on: iceoryx2 with `[ipc] event = "socket"` or
    /// `"semaphore"`, and `[ipc] transport = "uds"` (each iceoryx2 run reports its ratio to UDS).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Variant::Socket, Variant::Semaphore, Variant::Uds])]
    pub transports: Vec<Variant>,
    /// Repeat the whole sweep this often (the summary gives the medians over the repeats).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
}

/// One way of carrying the streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Variant {
    /// iceoryx2, socket event (iceoryx2's default).
    Socket,
    /// iceoryx2, semaphore event.
    Semaphore,
    /// Unix domain sockets.
    Uds,
}

impl Variant {
    fn transport(self) -> Transport {
        match self {
            Variant::Socket | Variant::Semaphore => Transport::Iceoryx2,
            Variant::Uds => Transport::Uds,
        }
    }

    fn event(self) -> EventKind {
        match self {
            Variant::Semaphore => EventKind::Semaphore,
            Variant::Socket | Variant::Uds => EventKind::Socket,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Variant::Socket => "iceoryx2-socket",
            Variant::Semaphore => "iceoryx2-semaphore",
            Variant::Uds => "uds",
        }
    }
}

const RATES_HZ: [f64; 3] = [14.0, 100.0, 1000.0];
/// Records in the first part of a run (start-up, first subscriptions) are not measured.
const WARMUP_NS: u64 = 1_000_000_000;
/// Nor those of the last part (the stop).
const COOLDOWN_NS: u64 = 300_000_000;

struct Run<'a> {
    args: &'a BenchArgs,
    dir: PathBuf,
    prefix: String,
    root: String,
    transport: Transport,
    event: EventKind,
    spin_window_us: u32,
}

impl Run<'_> {
    fn write(&self, name: &str, mut t: toml::Table) -> Result<PathBuf> {
        let daemon = name.trim_end_matches(".toml");
        if self.args.sched_fifo > 0 || self.args.mlockall {
            let mut priority = i64::from(self.args.sched_fifo);
            // A consumer spinning at the producer's priority would keep the producer off the
            // core until its window ends (SCHED_FIFO does not preempt an equal priority).
            if daemon == "camera" && priority > 0 && self.spin_window_us > 0 {
                priority = (priority + 1).min(99);
            }
            let r = section(&mut t, "realtime");
            r.insert("sched_fifo_priority".into(), priority.into());
            r.insert("mlockall".into(), self.args.mlockall.into());
        }
        if self.spin_window_us > 0 {
            section(&mut t, "realtime").insert(
                "spin_window_us".into(),
                i64::from(self.spin_window_us).into(),
            );
        }
        if self.args.busy_poll.iter().any(|d| d == daemon) {
            section(&mut t, "realtime").insert("busy_poll".into(), true.into());
        }
        if self.args.pin_controller {
            let n = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
            if n < 2 {
                bail!("--pin-controller needs at least 2 cores, this machine has {n}");
            }
            let cores: Vec<toml::Value> = if daemon == "controller" {
                vec![toml::Value::Integer(n as i64 - 1)]
            } else {
                (0..n as i64 - 1).map(toml::Value::Integer).collect()
            };
            section(&mut t, "realtime").insert("cpu_affinity".into(), cores.into());
        }
        let ipc = IpcSettings {
            prefix: self.prefix.clone(),
            root_path: Some(self.root.clone()),
            transport: self.transport,
            event: self.event,
        };
        Ok(write_config(&self.dir.join(name), t, &ipc)?)
    }
}

fn histogram() -> Result<Histogram<u64>> {
    // 1 ns .. 100 s, 3 significant digits.
    Histogram::new_with_bounds(1, 100_000_000_000, 3).context("histogram bounds")
}

/// Missing values in a sorted, deduplicated sequence between its first and last element.
fn gaps(seqs: &mut Vec<u64>) -> u64 {
    seqs.sort_unstable();
    seqs.dedup();
    match (seqs.first(), seqs.last()) {
        (Some(&a), Some(&b)) => (b - a + 1).saturating_sub(seqs.len() as u64),
        _ => 0,
    }
}

fn machine() -> Machine {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
        .map_or_else(|_| "unknown".into(), |s| s.trim().to_string());
    let load = std::fs::read_to_string("/proc/loadavg").map_or_else(
        |_| "unknown".into(),
        |s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
    );
    let cores = std::thread::available_parallelism().map_or(0, std::num::NonZero::get);
    Machine {
        cpu,
        cores,
        kernel,
        load,
        load_before: None,
    }
}

/// The logs of one run of the three daemons.
struct Logs {
    /// Controller: frame_seq, seq, publish_ns, recv_ns per received FeatureFrame.
    frames: Vec<[u64; 4]>,
    /// Robot: frame_seq, seq, stamp_ns, recv_ns per received PoseCommand.
    commands: Vec<[u64; 4]>,
    /// Camera (image sources): frame_seq, stage, detect start and end (ns) per frame.
    detections: Vec<[u64; 4]>,
    /// The controller's `--summary`, read with the type that writes it.
    summary: Summary,
}

/// The robot and controller configurations of every run; the camera's is the caller's.
fn write_robot_and_controller(run: &Run, period_ms: f64) -> Result<(PathBuf, PathBuf)> {
    let mut robot = load_config("robot.toml")?;
    section(&mut robot, "sim").insert(
        "motion_time_ms".into(),
        (0.5 * period_ms).clamp(1.0, 5.0).into(),
    );
    let r_cfg = run.write("robot.toml", robot)?;

    let mut controller = load_config("controller.toml")?;
    controller.insert("mode".into(), "stream".into());
    controller.insert("exit_on_converged".into(), false.into());
    controller.insert("max_steps".into(), 100_000i64.into());
    let mut depth = toml::Table::new();
    depth.insert("constant_m".into(), 0.6.into());
    controller.insert("depth".into(), toml::Value::Table(depth));
    // Below the pixel noise: the loop never converges and commands every frame.
    section(&mut controller, "law").insert("threshold".into(), 1e-6.into());
    section(&mut controller, "timing")
        .insert("cycle_time_ms".into(), (10.0 * period_ms).max(150.0).into());
    // The bench measures the loop's latency, including its worst cases: a late frame or step
    // must be measured, not turned into a hold that stops commanding (the shipped default is
    // "hold", docs/SAFETY.md "The controller's checks"). The violations are still counted.
    section(&mut controller, "timing").insert("violation_policy".into(), "warn".into());
    let c_cfg = run.write("controller.toml", controller)?;
    Ok((r_cfg, c_cfg))
}

/// A fresh run directory under `target/bench/<name>` with its own iceoryx2 prefix and root.
fn new_run<'a>(
    args: &'a BenchArgs,
    index: usize,
    name: &str,
    variant: Variant,
    spin_window_us: u32,
) -> Result<Run<'a>> {
    let dir = crate::target_dir().join("bench").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    Ok(Run {
        args,
        prefix: format!("vsbench{}_{index}_", std::process::id()),
        // Short and outside the run directory: iceoryx2's socket listeners live below the root,
        // and a Unix socket path has at most 107 bytes.
        root: format!("/tmp/vsbench-{}-{index}/", std::process::id()),
        dir,
        transport: variant.transport(),
        event: variant.event(),
        spin_window_us,
    })
}

/// Runs the three daemons with the configurations in `run.dir` for `duration_s` and reads
/// their logs.
fn run_daemons(run: &Run, bins: &Path, label: &str, duration_s: f64) -> Result<Logs> {
    let dir = &run.dir;
    let c_log = dir.join("controller-latency.json");
    let r_log = dir.join("robot-latency.json");
    let k_log = dir.join("camera-latency.json");
    let summary = dir.join("summary.json");

    let out = |p: &Path| ["--latency-out".into(), p.as_os_str().to_owned()];
    let mut robot = Daemon::start_in(bins, dir, "robot", &out(&r_log))?;
    let mut camera = Daemon::start_in(bins, dir, "camera", &out(&k_log))?;
    let mut c_args: Vec<std::ffi::OsString> = vec!["--summary".into(), summary.clone().into()];
    c_args.extend(out(&c_log));
    let mut controller = Daemon::start_in(bins, dir, "controller", &c_args)?;
    eprintln!("==> {label}: {duration_s} s (logs in {})", dir.display());
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs_f64(duration_s) {
        for d in [&mut robot, &mut camera, &mut controller] {
            if let Some(s) = d.try_wait() {
                bail!(
                    "{} exited early ({s}); see {}",
                    d.name,
                    dir.join(format!("{}.log", &d.name[3..])).display()
                );
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let c_code = controller.terminate(Duration::from_secs(5))?.code();
    let k_code = camera.terminate(Duration::from_secs(5))?.code();
    let r_code = robot.terminate(Duration::from_secs(5))?.code();
    let _ = std::fs::remove_dir_all(&run.root);
    if c_code != Some(0) || r_code != Some(0) || k_code != Some(0) {
        bail!(
            "{label}: exit codes controller {c_code:?}, camera {k_code:?}, robot {r_code:?} \
             (logs in {})",
            dir.display()
        );
    }
    Ok(Logs {
        frames: LatencyFile::read(&c_log, latency::CONTROLLER_FRAMES)?.rows,
        commands: LatencyFile::read(&r_log, latency::ROBOT_COMMANDS)?.rows,
        detections: LatencyFile::read(&k_log, latency::CAMERA_DETECTIONS)?.rows,
        summary: read_json(&summary)?,
    })
}

fn duration_s(args: &BenchArgs) -> f64 {
    args.duration_s
        .unwrap_or(if args.quick { 5.0 } else { 30.0 })
}

/// The measurement window: from `WARMUP_NS` after the first to `COOLDOWN_NS` before the
/// last stamp.
fn window(stamps: impl Iterator<Item = u64> + Clone) -> Option<(u64, u64)> {
    let first = stamps.clone().min()?;
    let last = stamps.max()?;
    Some((first + WARMUP_NS, last.saturating_sub(COOLDOWN_NS)))
}

/// What one run of the sweep is.
#[derive(Debug, Clone, Copy)]
struct Point {
    rate_hz: f64,
    variant: Variant,
    spin_window_us: u32,
    repeat: usize,
}

fn one_rate(args: &BenchArgs, bins: &Path, index: usize, p: Point) -> Result<RateRun> {
    let rate_hz = p.rate_hz;
    let period_ms = 1000.0 / rate_hz;
    let period_ns = (period_ms * 1e6) as u64;
    let duration_s = duration_s(args);
    let name = format!(
        "{rate_hz:.0}hz-{}-spin{}-r{}",
        p.variant.name(),
        p.spin_window_us,
        p.repeat
    );
    let run = new_run(args, index, &name, p.variant, p.spin_window_us)?;
    let mut camera = load_config("camera.toml")?;
    let trigger = section(&mut camera, "trigger");
    trigger.insert("mode".into(), "rate".into());
    trigger.insert("frame_rate_hz".into(), rate_hz.into());
    run.write("camera.toml", camera)?;
    write_robot_and_controller(&run, period_ms)?;
    let cpu_before = report::CpuTimes::read();
    let Logs {
        frames,
        commands,
        summary,
        ..
    } = run_daemons(&run, bins, &format!("{rate_hz} Hz, {name}"), duration_s)?;
    let cpu = report::CpuTimes::read()
        .zip(cpu_before)
        .map(|(b, a)| b.since(&a));

    let Some((from, to)) = window(frames.iter().map(|r| r[2])) else {
        bail!("{rate_hz} Hz: the controller received no frame");
    };
    let in_window = |publish_ns: u64| publish_ns >= from && publish_ns <= to;

    let mut hop = histogram()?;
    let mut publish_of: HashMap<u64, u64> = HashMap::new();
    let mut frame_seqs = Vec::new();
    for &[frame_seq, seq, publish_ns, recv_ns] in &frames {
        if !in_window(publish_ns) {
            continue;
        }
        hop.saturating_record(recv_ns.saturating_sub(publish_ns).max(1));
        publish_of.insert(frame_seq, publish_ns);
        frame_seqs.push(seq);
    }
    let late_ns = (period_ns / 5).min(5_000_000);
    let (mut late, mut too_late) = (0u64, 0u64);
    let mut e2e = histogram()?;
    let mut answered = HashSet::new();
    let mut command_seqs = Vec::new();
    for &[frame_seq, seq, _stamp, recv_ns] in &commands {
        // frame_seq 0: a hold.
        let Some(&publish_ns) = publish_of.get(&frame_seq).filter(|_| frame_seq != 0) else {
            continue;
        };
        let d = recv_ns.saturating_sub(publish_ns).max(1);
        e2e.saturating_record(d);
        late += u64::from(d > late_ns);
        too_late += u64::from(d > period_ns);
        answered.insert(frame_seq);
        command_seqs.push(seq);
    }
    let lost = gaps(&mut frame_seqs) + gaps(&mut command_seqs);
    let unanswered = publish_of.len().saturating_sub(answered.len());
    let mut step = histogram()?;
    for us in summary.rows.iter().map(|r| r.compute_us) {
        if us.is_finite() && us >= 0.0 {
            step.saturating_record(((us * 1000.0) as u64).max(1));
        }
    }
    Ok(RateRun {
        rate_hz,
        transport: match p.variant.transport() {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::Uds => "uds",
        }
        .into(),
        event: (p.variant.transport() == Transport::Iceoryx2)
            .then(|| p.variant.event().name().to_owned()),
        repeat: p.repeat,
        load_1min: report::load_1min(),
        steal_pct: cpu.map(|c| c.steal_pct),
        busy_pct: cpu.map(|c| c.busy_pct),
        duration_s,
        sched_fifo_priority: args.sched_fifo,
        mlockall: args.mlockall,
        busy_poll: args.busy_poll.clone(),
        spin_window_us: p.spin_window_us,
        pin_controller: args.pin_controller,
        hop_us: Percentiles::of(&hop),
        e2e_us: Percentiles::of(&e2e),
        step_us: Percentiles::of(&step),
        late,
        late_threshold_us: late_ns as f64 / 1000.0,
        too_late,
        lost,
        unanswered,
        frames_received: frames.len(),
        commands_received: commands.len(),
        iceoryx2_over_uds: None,
        semaphore_over_socket: None,
    })
}

/// The detector's stages (`detector.first_stage` values). A stage's code in the camera's
/// latency log (`vs-camera run --latency-out`) is its index + 1.
const STAGES: [&str; 3] = ["track", "roi", "full-frame"];

/// The paper's camera rate; the sim-image renderer (~40 ms a frame) allows no more.
const DETECT_RATE_HZ: f64 = 14.0;

/// Corner detection in the camera daemon, on rendered images (`camera-sim-image.toml`) in
/// the closed loop: one run per `detector.first_stage`, so each stage is timed on its own
/// (later stages are fallbacks and are reported separately).
fn detection(args: &BenchArgs, bins: &Path, first_index: usize) -> Result<Detection> {
    let period_ms = 1000.0 / DETECT_RATE_HZ;
    let duration_s = duration_s(args);
    let mut runs = Vec::new();
    let mut headline = [Percentiles::default(); 3];
    let mut camera_base = load_config("camera-sim-image.toml")?;
    let intr = section(&mut camera_base, "intrinsics");
    let image_px = ["width", "height"].map(|k| intr.get(k).and_then(toml::Value::as_integer));
    for (i, stage) in STAGES.into_iter().enumerate() {
        let run = new_run(
            args,
            first_index + i,
            &format!("detect-{stage}"),
            Variant::Socket,
            0,
        )?;
        let mut camera = camera_base.clone();
        let trigger = section(&mut camera, "trigger");
        trigger.insert("mode".into(), "rate".into());
        trigger.insert("frame_rate_hz".into(), DETECT_RATE_HZ.into());
        section(&mut camera, "detector").insert("first_stage".into(), stage.into());
        run.write("camera.toml", camera)?;
        write_robot_and_controller(&run, period_ms)?;
        let logs = run_daemons(
            &run,
            bins,
            &format!("detection, first stage {stage}"),
            duration_s,
        )?;
        let Some((from, to)) = window(logs.detections.iter().map(|r| r[2])) else {
            bail!("detection ({stage}): the camera logged no detection");
        };
        let mut by_stage = [histogram()?, histogram()?, histogram()?];
        let mut frames = 0u64;
        for &[_seq, code, start, end] in &logs.detections {
            if start < from || start > to {
                continue;
            }
            frames += 1;
            if let Some(h) = code
                .checked_sub(1)
                .and_then(|j| by_stage.get_mut(j as usize))
            {
                h.saturating_record(end.saturating_sub(start).max(1));
            }
        }
        headline[i] = Percentiles::of(&by_stage[i]);
        runs.push(DetectRun {
            first_stage: stage.into(),
            frames,
            frames_received: logs.frames.len(),
            commands_received: logs.commands.len(),
            by_stage_us: ByStage::of(&by_stage),
        });
    }
    let [track_us, roi_us, full_frame_us] = headline;
    let aruco_full_frame_us = aruco_detection(args, bins, first_index + STAGES.len())?;
    Ok(Detection {
        aruco_full_frame_us,
        source: "sim-image".into(),
        rate_hz: DETECT_RATE_HZ,
        image_px,
        duration_s,
        track_us,
        roi_us,
        full_frame_us,
        runs,
    })
}

/// The marker detector (`camera-sim-aruco.toml`, `[detector] kind = "aruco"`) in the closed
/// loop: it searches the full frame every time (stage 3 in the camera's log).
fn aruco_detection(args: &BenchArgs, bins: &Path, index: usize) -> Result<Percentiles> {
    let run = new_run(args, index, "detect-aruco", Variant::Socket, 0)?;
    let mut camera = load_config("camera-sim-aruco.toml")?;
    let trigger = section(&mut camera, "trigger");
    trigger.insert("mode".into(), "rate".into());
    trigger.insert("frame_rate_hz".into(), DETECT_RATE_HZ.into());
    run.write("camera.toml", camera)?;
    write_robot_and_controller(&run, 1000.0 / DETECT_RATE_HZ)?;
    let logs = run_daemons(&run, bins, "detection, markers", duration_s(args))?;
    let Some((from, to)) = window(logs.detections.iter().map(|r| r[2])) else {
        bail!("detection (aruco): the camera logged no detection");
    };
    let mut h = histogram()?;
    for &[_seq, _stage, start, end] in &logs.detections {
        if (from..=to).contains(&start) {
            h.saturating_record(end.saturating_sub(start).max(1));
        }
    }
    Ok(Percentiles::of(&h))
}

/// Shortest `--duration-s`: start-up, the unmeasured first second and last 0.3 s, and enough
/// samples left at 14 Hz.
const MIN_DURATION_S: f64 = 3.0;

/// The camera image hop ([`image_hop`]): measured, written to `target/bench/image_hop.json`,
/// printed.
fn image_hop(args: &BenchArgs) -> Result<()> {
    let r = image_hop::run(if args.quick { 100 } else { 500 })?;
    let dir = crate::target_dir().join("bench");
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("image_hop.json");
    std::fs::write(&path, serde_json::to_string_pretty(&r)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    image_hop::print(&r);
    println!("written: {}", path.display());
    Ok(())
}

pub fn run(args: &BenchArgs) -> Result<()> {
    if args.image_hop_only {
        return image_hop(args);
    }
    let d = duration_s(args);
    if !(MIN_DURATION_S..=3600.0).contains(&d) {
        bail!(
            "--duration-s {d}: allowed {MIN_DURATION_S} to 3600 s (the first {:.1} s and the last \
             {:.1} s of every run are not measured)",
            WARMUP_NS as f64 * 1e-9,
            COOLDOWN_NS as f64 * 1e-9
        );
    }
    let bins = build(true)?;
    let before = machine();
    let mut runs = Vec::new();
    let mut index = 0;
    for repeat in 0..args.repeat.max(1) {
        for &spin_window_us in &args.spin_window_us {
            for rate_hz in RATES_HZ {
                for &variant in &args.transports {
                    let p = Point {
                        rate_hz,
                        variant,
                        spin_window_us,
                        repeat,
                    };
                    runs.push(one_rate(args, &bins, index, p)?);
                    index += 1;
                }
            }
        }
    }
    report::add_ratios(&mut runs);
    let summary = report::summarise(&runs);
    let detect = detection(args, &bins, index)?;
    let out = BenchReport {
        machine: Machine {
            load_before: Some(before.load),
            ..machine()
        },
        quick: args.quick,
        runs,
        summary,
        detect,
    };
    let dir = crate::target_dir().join("bench");
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("latency.json");
    std::fs::write(&path, serde_json::to_string_pretty(&out)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    print_runs(&out.runs);
    print_detection(&out.detect);
    for r in &out.runs {
        let what = format!(
            "{} Hz, spin {} µs, repeat {}",
            r.rate_hz, r.spin_window_us, r.repeat
        );
        let ev = r.event.as_deref().unwrap_or("-");
        if let Some(ratio) = &r.iceoryx2_over_uds {
            println!(
                "iceoryx2 ({ev}) / UDS, {what}: {}",
                serde_json::to_string(ratio)?
            );
        }
        if let Some(ratio) = &r.semaphore_over_socket {
            println!(
                "semaphore / socket event, {what}: {}",
                serde_json::to_string(ratio)?
            );
        }
    }
    report::print_summary(&out.summary);
    let m = &out.machine;
    println!(
        "\nmachine: {} ({} cores), kernel {}, load {} (before: {})\nwritten: {}",
        m.cpu,
        m.cores,
        m.kernel,
        m.load,
        m.load_before.as_deref().unwrap_or("?"),
        path.display()
    );
    image_hop(args)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_count_missing_sequence_numbers() {
        assert_eq!(gaps(&mut vec![]), 0);
        assert_eq!(gaps(&mut vec![5]), 0);
        assert_eq!(gaps(&mut vec![3, 1, 2, 2]), 0);
        assert_eq!(gaps(&mut vec![1, 4, 2, 7]), 3);
    }
}
