//! The daemons as child processes for `demo` and `bench`: the process harness the integration
//! tests use too (`vservo_tests::procs`: configs, start, SIGTERM → SIGKILL, the files they
//! write), and building them once the system packages are there.

use std::path::PathBuf;

use anyhow::Result;

pub use vservo_tests::procs::{Daemon, load_config, read_json, section, write_config};

/// Builds vs-controller, vs-robot and vs-camera; returns the directory holding them.
pub fn build(release: bool) -> Result<PathBuf> {
    crate::system::ensure_packages()?;
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let b = vservo_tests::procs::build_command(
        cargo,
        &["vs-controller", "vs-robot", "vs-camera"],
        release,
    );
    let (what, profile) = if release {
        ("building the daemons (release)", "release")
    } else {
        ("building the daemons", "debug")
    };
    crate::run_step(what, b)?;
    Ok(crate::target_dir().join(profile))
}
