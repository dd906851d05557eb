//! System packages the build needs (OpenCV for the camera adapter, libclang for its bindings,
//! aravis for GenICam cameras, a font for the study's figures), installed with apt-get when
//! missing. Every xtask command that builds the daemons or draws figures calls
//! [`ensure_packages`] first, so each of them works as the first command on a fresh machine.

use std::process::Command;

use anyhow::{Result, bail};

/// Debian packages the workspace builds against (the README lists the same).
pub const PACKAGES: &[&str] = &[
    "pkg-config",
    "clang",
    "libclang-dev",
    "libopencv-dev",
    "libaravis-dev",
    "libusb-1.0-0-dev",
    // DejaVuSans.ttf: the study's figures draw their text with it.
    "fonts-dejavu-core",
];

/// Packages are missing and this process cannot install them: the operator must. `main` exits
/// 2 on it (a setup problem, not a failed task).
#[derive(Debug)]
pub struct NeedsRoot {
    pub missing: Vec<String>,
}

impl std::fmt::Display for NeedsRoot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "missing system packages: {m}; installing them needs root: run\n    \
             sudo apt-get install -y {m}\nand then this command again",
            m = self.missing.join(" ")
        )
    }
}

impl std::error::Error for NeedsRoot {}

fn installed(pkg: &str) -> bool {
    Command::new("dpkg-query")
        .args(["-W", "-f=${Status}", pkg])
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).contains("install ok installed"))
}

pub fn is_root() -> bool {
    rustix::process::geteuid().is_root()
}

/// Installs what is missing of [`PACKAGES`] (`apt-get update`, then `apt-get install`), saying
/// what it installs; as non-root it fails with [`NeedsRoot`] instead.
pub fn ensure_packages() -> Result<()> {
    if Command::new("dpkg-query")
        .arg("--version")
        .output()
        .is_err()
    {
        eprintln!(
            "==> not a Debian system: make sure these are installed: {}",
            PACKAGES.join(" ")
        );
        return Ok(());
    }
    let missing: Vec<&str> = PACKAGES.iter().copied().filter(|p| !installed(p)).collect();
    if missing.is_empty() {
        eprintln!("==> system packages present: {}", PACKAGES.join(" "));
        return Ok(());
    }
    if !is_root() {
        return Err(NeedsRoot {
            missing: missing.iter().map(|s| (*s).to_owned()).collect(),
        }
        .into());
    }
    eprintln!(
        "==> installing missing system packages: {}",
        missing.join(" ")
    );
    crate::run_step("apt-get update", {
        let mut c = Command::new("apt-get");
        c.args(["update", "-qq"]);
        c
    })?;
    let mut install = Command::new("apt-get");
    install
        .env("DEBIAN_FRONTEND", "noninteractive")
        .args(["install", "-y", "-qq"])
        .args(&missing);
    crate::run_step("apt-get install", install)?;
    let still: Vec<&str> = missing.into_iter().filter(|p| !installed(p)).collect();
    if !still.is_empty() {
        bail!(
            "apt-get install finished but these are still missing: {}",
            still.join(" ")
        );
    }
    Ok(())
}
