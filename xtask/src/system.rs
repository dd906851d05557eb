//! System packages the build needs (OpenCV for the camera adapter, libclang for its bindings,
//! aravis for GenICam cameras), installed with apt-get when missing.

use std::process::Command;

use anyhow::{Result, bail};

/// Debian packages the workspace builds against.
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

fn installed(pkg: &str) -> bool {
    Command::new("dpkg-query")
        .args(["-W", "-f=${Status}", pkg])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).contains("install ok installed"))
        .unwrap_or(false)
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
        .unwrap_or(false)
}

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
    eprintln!(
        "==> installing missing system packages: {}",
        missing.join(" ")
    );
    if !is_root() {
        bail!(
            "missing packages and not root: run `sudo apt-get install -y {}`",
            missing.join(" ")
        );
    }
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
    crate::run_step("apt-get install", install)
}
