//! `cargo xtask`: the project's front door (`test`, `demo`).

mod bench;
mod demo;
mod install;
mod procs;
mod study;
mod system;

use std::process::{Command, ExitCode};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "cargo xtask", about = "vservo developer tasks")]
struct Cli {
    #[command(subcommand)]
    task: Task,
}

#[derive(Subcommand)]
enum Task {
    /// Install missing system packages, then fmt --check, clippy -D warnings and every test.
    Test,
    /// Run the main job on the built-in simulation and print what it did.
    Demo(demo::DemoArgs),
    /// Reproduce the paper's experiment and compare the laws (writes results/).
    Study(study::StudyArgs),
    /// Install the daemons as systemd services (binaries, /etc/vservo configs, units, user).
    Install(install::InstallArgs),
    /// Latency of the real daemons (release) at 14 Hz, 100 Hz and 1 kHz (target/bench/).
    Bench(bench::BenchArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.task {
        Task::Test => test(),
        Task::Demo(args) => demo::run(&args),
        Task::Study(args) => study::run(&args),
        Task::Install(args) => install::run(&args),
        Task::Bench(args) => bench::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("xtask: {e:#}");
            ExitCode::from(exit_status(&e))
        }
    }
}

/// 2 for a setup problem the operator must fix (packages missing, not root), 1 otherwise.
fn exit_status(e: &anyhow::Error) -> u8 {
    if e.downcast_ref::<system::NeedsRoot>().is_some() {
        2
    } else {
        1
    }
}

/// The workspace root (xtask lives one level below it).
pub fn root() -> std::path::PathBuf {
    let here = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    here.parent().unwrap_or(here).to_path_buf()
}

/// Cargo's target directory (`CARGO_TARGET_DIR` or `<root>/target`).
pub fn target_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map_or_else(|| root().join("target"), std::path::PathBuf::from)
}

pub fn cargo() -> Command {
    let mut c = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    c.current_dir(root());
    c
}

pub fn run_step(name: &str, mut cmd: Command) -> Result<()> {
    eprintln!("==> {name}");
    let status = cmd.status().with_context(|| format!("starting {name}"))?;
    if !status.success() {
        bail!("{name} failed ({status})");
    }
    Ok(())
}

fn test() -> Result<()> {
    system::ensure_packages()?;
    let mut fmt = cargo();
    fmt.args(["fmt", "--all", "--", "--check"]);
    run_step("cargo fmt --check", fmt)?;
    let mut clippy = cargo();
    clippy.args([
        "clippy",
        "--workspace",
        "--all-targets",
        "--",
        "-D",
        "warnings",
    ]);
    run_step("cargo clippy", clippy)?;
    // The cross-language tests' venv, prepared here so no test spends its time on pip.
    let python = vservo_tests::python::ensure_venv(&target_dir())?;
    eprintln!("==> Python test environment: {}", python.display());
    let mut test = cargo();
    // `cargo test --workspace` builds every package's binaries itself (each daemon's package
    // has integration tests), so the harness in tests/ must not build them again: its own
    // `cargo build -p …` resolves features differently and rebuilt them inside the first
    // test (minutes, on a fresh machine, charged to access.rs).
    test.args(["test", "--workspace"])
        .env("VSERVO_TESTS_NO_BUILD", "1");
    run_step("cargo test", test)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_packages_as_non_root_print_the_sudo_line_and_exit_2() {
        let e: anyhow::Error = system::NeedsRoot {
            missing: vec!["libaravis-dev".into(), "fonts-dejavu-core".into()],
        }
        .into();
        assert!(
            e.to_string()
                .contains("sudo apt-get install -y libaravis-dev fonts-dejavu-core"),
            "{e}"
        );
        assert_eq!(exit_status(&e), 2);
        assert_eq!(exit_status(&anyhow::anyhow!("cargo test failed")), 1);
    }
}
