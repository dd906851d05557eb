//! `cargo xtask demo`: the main job on the built-in simulation. By default it builds the three
//! daemons, runs them as separate processes over iceoryx2 once per law, and prints a per-step
//! table and the final pose error; `--in-process` runs the servo loop in this process instead.

mod daemons;
mod in_process;

pub use in_process::initial_pose;

use anyhow::{Context, Result};
use controller::machine::{Counts, Row};
use serde::{Deserialize, Serialize};

#[derive(clap::Args)]
pub struct DemoArgs {
    /// Run the servo loop in-process (no daemons, no IPC).
    #[arg(long)]
    pub in_process: bool,
    /// Give up on a run after this many seconds.
    #[arg(long, default_value_t = 120)]
    pub timeout_s: u64,
    /// The camera configuration in config/: `camera.toml` (sim-points) or
    /// `camera-sim-image.toml` (rendered images through the corner detector).
    #[arg(long, default_value = "camera.toml")]
    pub camera: String,
    /// The robot configuration in config/: `robot.toml` (sim driver) or `robot-ur.toml`
    /// (the UR driver, closing the loop through a vs-fake-ur started on its ports).
    #[arg(long, default_value = "robot.toml")]
    pub robot: String,
    /// Start turned this far about the desired camera's optical axis (deg, sim driver), on a
    /// compact target that stays in view all the way round; only the shipped law runs. 180 is
    /// the start a rectangle cannot tell from none: use it with `camera-sim-aruco.toml`.
    #[arg(long, allow_negative_numbers = true, value_parser = start_rotz_deg)]
    pub start_rotz_deg: Option<f64>,
}

fn start_rotz_deg(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("{s:?}: {e}"))?;
    if (-180.0..=180.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is outside [-180, 180] degrees"))
    }
}

pub fn run(args: &DemoArgs) -> Result<()> {
    if args.in_process {
        if args.start_rotz_deg.is_some() {
            anyhow::bail!(
                "--start-rotz-deg is for the daemons; --in-process has its own 180° start"
            );
        }
        in_process::run()
    } else {
        daemons::run(args)
    }
}

/// The per-step table: the controller's summary rows (the daemon's `--summary`, or the
/// in-process machine's).
pub fn print_table(rows: &[Row]) {
    println!(
        "  {:>5} {:>9}  {:>26}  {:>23}  {:>6} {:>6}",
        "step", "error", "translation (mm)", "rotation (deg)", "k", "lambda"
    );
    for r in rows {
        let t = r.translation_m.map(|v| v * 1e3);
        let w = r.rotation_rad.map(f64::to_degrees);
        println!(
            "  {:>5} {:>9.5}  {:>8.2} {:>8.2} {:>8.2}  {:>7.3} {:>7.3} {:>7.3}  {:>6.3} {:>6.3}",
            r.step, r.error, t[0], t[1], t[2], w[0], w[1], w[2], r.k, r.lambda
        );
    }
}

/// `target/demo/summary.json`: one entry per law.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoSummary {
    pub runs: Vec<DemoRun>,
}

/// One law's run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoRun {
    /// `law.kind` and `law.translation_term` as in controller.toml.
    pub law: String,
    pub translation_term: String,
    pub converged: bool,
    pub steps: u64,
    pub final_pose_error: PoseError,
    /// Every step saw every point of the pattern.
    pub features_in_view_every_step: bool,
    /// `"in-process"` for `--in-process` (there the pose error is the camera's); absent for
    /// the daemons.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
    /// The daemons' process ids (absent in-process).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pids: Option<Pids>,
    /// The controller's message counts (absent in-process).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub messages: Option<Counts>,
}

/// The final end-effector pose relative to the desired one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseError {
    pub translation_mm: [f64; 3],
    /// As a rotation vector (degrees).
    pub rotation_deg: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Pids {
    pub camera: u32,
    pub controller: u32,
    pub robot: u32,
}

pub fn write_summary(v: &DemoSummary) -> Result<()> {
    let dir = crate::target_dir().join("demo");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(v)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    println!("summary written to {}", path.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        demo: DemoArgs,
    }

    #[test]
    fn a_turned_start_is_parsed_in_degrees_and_checked() {
        let c = Cli::try_parse_from([
            "demo",
            "--camera",
            "camera-sim-aruco.toml",
            "--start-rotz-deg",
            "180",
        ])
        .unwrap();
        assert_eq!(c.demo.start_rotz_deg, Some(180.0));
        assert_eq!(c.demo.camera, "camera-sim-aruco.toml");
        let c = Cli::try_parse_from(["demo", "--start-rotz-deg", "-90"]).unwrap();
        assert_eq!(c.demo.start_rotz_deg, Some(-90.0));
        assert_eq!(
            Cli::try_parse_from(["demo"]).unwrap().demo.start_rotz_deg,
            None
        );
        for bad in ["181", "-200", "half", "NaN"] {
            let e = Cli::try_parse_from(["demo", "--start-rotz-deg", bad])
                .err()
                .unwrap_or_else(|| panic!("{bad} accepted"))
                .to_string();
            assert!(e.contains("--start-rotz-deg"), "{bad}: {e}");
        }
    }

    #[test]
    fn the_demo_summary_has_the_documented_fields_and_reads_back() {
        let s = DemoSummary {
            runs: vec![DemoRun {
                law: "traditional".into(),
                translation_term: "full".into(),
                converged: true,
                steps: 6,
                final_pose_error: PoseError {
                    translation_mm: [-1.0, 2.74, -26.03],
                    rotation_deg: [0.18, 0.13, 1.27],
                },
                features_in_view_every_step: true,
                mode: None,
                pids: Some(Pids {
                    camera: 1,
                    controller: 2,
                    robot: 3,
                }),
                messages: None,
            }],
        };
        let text = serde_json::to_string(&s).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let r = &v["runs"][0];
        assert_eq!(r["features_in_view_every_step"], true);
        assert_eq!(r["final_pose_error"]["translation_mm"][2], -26.03);
        assert_eq!(r["pids"]["controller"], 2);
        assert!(r.get("messages").is_none());
        assert_eq!(serde_json::from_str::<DemoSummary>(&text).unwrap(), s);
    }
}
