//! `cargo xtask demo`: the main job on the built-in simulation. By default it builds the three
//! daemons, runs them as separate processes over iceoryx2 once per law, and prints a per-step
//! table and the final pose error; `--in-process` runs the servo loop in this process instead.

mod daemons;
mod in_process;

pub use in_process::initial_pose;

use anyhow::{Context, Result};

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
}

pub fn run(args: &DemoArgs) -> Result<()> {
    if args.in_process {
        in_process::run()
    } else {
        daemons::run(args)
    }
}

/// One row of the per-step table.
pub struct Row {
    pub label: String,
    pub error: f64,
    pub translation_m: [f64; 3],
    pub rotation_rad: [f64; 3],
    pub k: f64,
    pub lambda: f64,
}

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
            r.label, r.error, t[0], t[1], t[2], w[0], w[1], w[2], r.k, r.lambda
        );
    }
}

pub fn write_summary(v: &serde_json::Value) -> Result<()> {
    let dir = crate::target_dir().join("demo");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(v)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    println!("summary written to {}", path.display());
    Ok(())
}
