//! `vs-camera detect` and `vs-camera teach`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use camera_adapter::config::{Settings, load_settings, open_source};
use camera_adapter::detector::DetectLine;
use camera_adapter::source::SourceError;
use camera_adapter::sources::ImagePipeline;
use ipc_types::daemon;
use ipc_types::ipc::{self, Receiver, monotonic_ns};
use ipc_types::{FeatureFrame, FrameStatus, RobotState, services};
use nalgebra::Isometry3;
use opencv::core::MatTraitConst;
use opencv::imgcodecs;
use serde_json::json;
use tracing::{info, warn};

fn settings_or_exit(config: &Path, cmd: &str) -> Result<Settings, ExitCode> {
    load_settings(config).map_err(|e| daemon::config_error(&format!("vs-camera {cmd}"), &e))
}

/// `detect --config camera.toml IMAGE...`: one JSON line per readable image on stdout, in
/// the detector's default order; exit 2 if any image could not be read (after the others).
pub fn detect(config: &Path, images: &[PathBuf]) -> ExitCode {
    let s = match settings_or_exit(config, "detect") {
        Ok(s) => s,
        Err(code) => return code,
    };
    let mut pipeline = match ImagePipeline::new(s.intrinsics, s.distortion, s.detector_kind(), None)
    {
        Ok(p) => p,
        Err(e) => {
            eprintln!("vs-camera detect: {e}");
            return ExitCode::from(daemon::EXIT_FAILURE);
        }
    };
    let mut unreadable = 0usize;
    for file in images {
        let image = match imgcodecs::imread(file, imgcodecs::IMREAD_GRAYSCALE) {
            Ok(m) if !m.empty() => m,
            Ok(_) => {
                eprintln!(
                    "vs-camera detect: {}: cannot read or decode the image",
                    file.display()
                );
                unreadable += 1;
                continue;
            }
            Err(e) => {
                eprintln!("vs-camera detect: {}: {e}", file.display());
                unreadable += 1;
                continue;
            }
        };
        match pipeline.detect_once(&image) {
            Ok(det) => println!("{}", json!(DetectLine::new(file, &det))),
            Err(SourceError::Decode(m)) => {
                eprintln!("vs-camera detect: {}: {m}", file.display());
                unreadable += 1;
            }
            Err(e) => {
                eprintln!("vs-camera detect: {}: {e}", file.display());
                return ExitCode::from(daemon::EXIT_FAILURE);
            }
        }
    }
    if unreadable > 0 {
        ExitCode::from(daemon::EXIT_CONFIG)
    } else {
        ExitCode::SUCCESS
    }
}

/// A RobotState carrying an end-effector pose (for a sim source at a configured pose).
fn state_at(pose: &Isometry3<f64>) -> RobotState {
    let q = pose.rotation.quaternion();
    let mut st = RobotState {
        translation_m: pose.translation.vector.into(),
        rotation_xyzw: [q.i, q.j, q.k, q.w],
        ..Default::default()
    };
    st.header.seq = 1;
    st
}

/// The robot's current state over IPC, waiting up to `timeout`.
fn robot_state(s: &Settings, timeout: Duration) -> Result<RobotState> {
    let node = ipc::open_node("vs-camera-teach", &s.ipc)?;
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE)?;
    let t0 = Instant::now();
    loop {
        if let Some(st) = states.latest()? {
            return Ok(st);
        }
        if t0.elapsed() > timeout {
            bail!(
                "no RobotState within {timeout:?} (is vs-robot running with this [ipc]? or set \
                 [teach] ee_translation_mm / ee_rpy_deg)"
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn fmt_points(points: &[[f64; 2]]) -> String {
    let items: Vec<String> = points
        .iter()
        .map(|p| format!("[{:.7}, {:.7}]", p[0], p[1]))
        .collect();
    format!("[{}]", items.join(", "))
}

/// The desired-features file: `desired_features` (what vs-controller's `desired_file` and
/// vs-camera's `detector.desired_file` read) and, as comments, the pixel corners and where
/// they came from.
fn desired_toml(
    config: &Path,
    source: &str,
    markers: bool,
    state: Option<&RobotState>,
    f: &FeatureFrame,
) -> String {
    let n = usize::from(f.point_count).min(ipc_types::MAX_POINTS);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# Desired features taught by `vs-camera teach --config {}`",
        config.display()
    );
    let _ = writeln!(
        out,
        "# (source \"{source}\", frame captured at CLOCK_MONOTONIC {} ns).",
        f.capture_ns
    );
    if markers {
        let _ = writeln!(
            out,
            "# Order: the markers' (marker_ids order, each marker's TL, TR, BR, BL as printed)."
        );
    } else {
        let _ = writeln!(
            out,
            "# Order: the detector's default (first corner nearest the image's top-left, then"
        );
        let _ = writeln!(
            out,
            "# clockwise as seen in the image; sim-points: the target-point order)."
        );
    }
    let _ = writeln!(
        out,
        "# Use: controller.toml `desired_file = \"<this file>\"`, camera.toml"
    );
    let _ = writeln!(
        out,
        "# `[detector] desired_file = \"<this file>\"` (paths relative to the config file)."
    );
    let _ = writeln!(
        out,
        "# Pixel corners (distorted u, v): {}",
        fmt_points(&f.pixels[..n])
    );
    if let Some(st) = state {
        let t = st.translation_m.map(|v| v * 1e3);
        let _ = writeln!(
            out,
            "# End-effector pose: translation_mm [{:.3}, {:.3}, {:.3}], rotation_xyzw [{:.6}, {:.6}, {:.6}, {:.6}]",
            t[0],
            t[1],
            t[2],
            st.rotation_xyzw[0],
            st.rotation_xyzw[1],
            st.rotation_xyzw[2],
            st.rotation_xyzw[3]
        );
    }
    let _ = writeln!(out, "desired_features = {}", fmt_points(&f.normalized[..n]));
    out
}

/// `teach --config camera.toml --out desired.toml`.
pub fn teach(config: &Path, out: &Path) -> ExitCode {
    let s = match settings_or_exit(config, "teach") {
        Ok(s) => s,
        Err(code) => return code,
    };
    match teach_run(config, &s, out) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("vs-camera teach: {e:#}");
            ExitCode::from(daemon::EXIT_FAILURE)
        }
    }
}

fn teach_run(config: &Path, s: &Settings, out: &Path) -> Result<()> {
    // The desired image is being taught: no order reference, the detector's default order.
    let mut source = open_source(s, None).context("opening the source")?;
    let state = match (s.is_sim(), s.teach_pose) {
        (true, Some(pose)) => Some(state_at(&pose)),
        (true, None) => Some(robot_state(s, s.teach_timeout)?),
        // A real camera does not need the pose.
        (false, _) => None,
    };
    let mut last = String::new();
    for attempt in 1..=s.teach_attempts {
        match source.next_frame(state.as_ref(), monotonic_ns()) {
            Ok(f) if f.status() == Some(FrameStatus::Ok) => {
                let markers = s.markers.is_some() && source.name() != "sim-points";
                let text = desired_toml(config, source.name(), markers, state.as_ref(), &f);
                std::fs::write(out, &text).with_context(|| format!("writing {}", out.display()))?;
                info!(file = %out.display(), attempt, "desired features written");
                print!("{text}");
                return Ok(());
            }
            Ok(f) => {
                last = format!(
                    "frame status {:?} ({} of {} corners)",
                    f.status(),
                    f.valid_count(),
                    f.point_count
                );
                warn!(attempt, "{last}");
            }
            Err(SourceError::EndOfStream) => {
                last = "end of stream".into();
                break;
            }
            Err(e) => {
                last = e.to_string();
                warn!(attempt, "no frame: {e}");
            }
        }
    }
    Err(anyhow!(
        "no frame with all corners in {} attempts (last: {last})",
        s.teach_attempts
    ))
}
