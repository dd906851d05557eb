//! `cargo xtask install [--prefix DIR] [--destdir DIR] [--dry-run] [--no-build]`: installs the
//! three daemons as systemd services, and the `vs-calibrate` tool next to them.
//!
//! 1. builds the release binaries (`--no-build` uses the ones already in `target/release`);
//! 2. installs them to `<prefix>/bin` (default `/usr/local/bin`);
//! 3. installs `config/{robot,camera,controller}.toml` to `/etc/vservo/`, never overwriting a
//!    file that exists (an operator's edits survive a re-install);
//! 4. installs `deploy/systemd/*` to `/etc/systemd/system/` (ExecStart rewritten to the prefix)
//!    and `docs/OPERATIONS.md` to `<prefix>/share/doc/vservo/`;
//! 5. as root, without `--destdir`: creates the `vservo` system user if missing
//!    (`useradd --system`: logind's RemoveIPC spares system users' shared memory) and runs
//!    `systemctl daemon-reload`.
//!
//! Every step is printed; `--dry-run` prints them and does nothing. `--destdir` stages the
//! whole tree below a directory (packaging, tests) and skips the user and systemctl steps.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};

/// The daemons and the bring-up tool (docs/BRINGUP.md), as (package, binary).
const BINARIES: [(&str, &str); 4] = [
    ("robot_adapter", "vs-robot"),
    ("camera_adapter", "vs-camera"),
    ("controller", "vs-controller"),
    ("calibration", "vs-calibrate"),
];
const CONFIGS: [&str; 3] = ["robot.toml", "camera.toml", "controller.toml"];
const UNITS: [&str; 4] = [
    "vservo-robot.service",
    "vservo-camera.service",
    "vservo-controller.service",
    "vservo.target",
];
/// The prefix the shipped unit files name in ExecStart.
const UNIT_PREFIX: &str = "/usr/local";
const USER: &str = "vservo";

#[derive(clap::Args, Debug, Clone)]
pub struct InstallArgs {
    /// Installation prefix of the binaries (`<prefix>/bin`) and the documentation.
    #[arg(long, default_value = UNIT_PREFIX)]
    pub prefix: PathBuf,
    /// Stage everything below this directory (no user creation, no systemctl).
    #[arg(long)]
    pub destdir: Option<PathBuf>,
    /// Print what would be done, do nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Do not build; install the binaries already in target/release.
    #[arg(long)]
    pub no_build: bool,
}

/// One installation step.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Step {
    Build,
    /// Copy `src` to `dst` with `mode`; `text` replaces the content (rewritten unit files).
    Copy {
        src: PathBuf,
        dst: PathBuf,
        mode: u32,
        text: Option<String>,
    },
    /// An existing file that is kept.
    Keep(PathBuf),
    CreateUser,
    UserExists,
    /// Not root: what the operator must run.
    Advice(String),
    DaemonReload,
}

impl Step {
    fn describe(&self) -> String {
        match self {
            Step::Build => "build release binaries: cargo build --release -p robot_adapter \
                 -p camera_adapter -p controller -p calibration --bin vs-robot --bin vs-camera \
                 --bin vs-controller --bin vs-calibrate"
                .to_owned(),
            Step::Copy { src, dst, mode, .. } => {
                format!("install -m {mode:o} {} {}", src.display(), dst.display())
            }
            Step::Keep(p) => format!("keep existing {} (not overwritten)", p.display()),
            Step::CreateUser => format!(
                "create system user: useradd --system --user-group --no-create-home \
                 --home-dir /nonexistent --shell /usr/sbin/nologin {USER}"
            ),
            Step::UserExists => format!("user {USER} exists"),
            Step::Advice(s) => s.clone(),
            Step::DaemonReload => "systemctl daemon-reload".to_owned(),
        }
    }
}

/// Where things come from: the workspace and the directory holding the built binaries.
struct Sources {
    root: PathBuf,
    bin_dir: PathBuf,
}

fn under(destdir: Option<&Path>, p: &Path) -> PathBuf {
    match destdir {
        Some(d) => d.join(p.strip_prefix("/").unwrap_or(p)),
        None => p.to_path_buf(),
    }
}

fn user_exists() -> bool {
    Command::new("getent")
        .args(["passwd", USER])
        .output()
        .is_ok_and(|o| o.status.success())
}

fn plan(args: &InstallArgs, src: &Sources) -> Result<Vec<Step>> {
    if !args.prefix.is_absolute() {
        bail!(
            "--prefix must be an absolute path: {}",
            args.prefix.display()
        );
    }
    let dest = args.destdir.as_deref();
    let mut steps = Vec::new();
    if !args.no_build {
        steps.push(Step::Build);
    }
    for (_, bin) in BINARIES {
        steps.push(Step::Copy {
            src: src.bin_dir.join(bin),
            dst: under(dest, &args.prefix.join("bin").join(bin)),
            mode: 0o755,
            text: None,
        });
    }
    for c in CONFIGS {
        let dst = under(dest, &Path::new("/etc/vservo").join(c));
        if dst.exists() {
            steps.push(Step::Keep(dst));
        } else {
            steps.push(Step::Copy {
                src: src.root.join("config").join(c),
                dst,
                mode: 0o644,
                text: None,
            });
        }
    }
    let prefix = args.prefix.display().to_string();
    let prefix = prefix.trim_end_matches('/');
    for u in UNITS {
        let path = src.root.join("deploy/systemd").join(u);
        let text =
            fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let text = if prefix == UNIT_PREFIX {
            text
        } else {
            text.replace(&format!("{UNIT_PREFIX}/"), &format!("{prefix}/"))
        };
        steps.push(Step::Copy {
            src: path,
            dst: under(dest, &Path::new("/etc/systemd/system").join(u)),
            mode: 0o644,
            text: Some(text),
        });
    }
    steps.push(Step::Copy {
        src: src.root.join("docs/OPERATIONS.md"),
        dst: under(dest, &args.prefix.join("share/doc/vservo/OPERATIONS.md")),
        mode: 0o644,
        text: None,
    });
    if dest.is_none() {
        if user_exists() {
            steps.push(Step::UserExists);
        } else if crate::system::is_root() {
            steps.push(Step::CreateUser);
        } else {
            steps.push(Step::Advice(format!(
                "not root: create the user yourself: sudo useradd --system --user-group \
                 --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin {USER}"
            )));
        }
        if crate::system::is_root() {
            steps.push(Step::DaemonReload);
        } else {
            steps.push(Step::Advice(
                "not root: run `sudo systemctl daemon-reload`".to_owned(),
            ));
        }
    }
    Ok(steps)
}

fn execute(step: &Step) -> Result<()> {
    match step {
        Step::Build => {
            crate::system::ensure_packages()?;
            let mut c = crate::cargo();
            c.args(["build", "--release"]);
            for (pkg, _) in BINARIES {
                c.args(["-p", pkg]);
            }
            for (_, bin) in BINARIES {
                c.args(["--bin", bin]);
            }
            crate::run_step("cargo build --release", c)
        }
        Step::Copy {
            src,
            dst,
            mode,
            text,
        } => {
            use std::os::unix::fs::PermissionsExt;
            if let Some(dir) = dst.parent() {
                fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            }
            match text {
                Some(t) => fs::write(dst, t),
                None => fs::copy(src, dst).map(|_| ()),
            }
            .with_context(|| format!("installing {} to {}", src.display(), dst.display()))?;
            fs::set_permissions(dst, fs::Permissions::from_mode(*mode))
                .with_context(|| format!("chmod {}", dst.display()))
        }
        Step::CreateUser => {
            let mut c = Command::new("useradd");
            c.args([
                "--system",
                "--user-group",
                "--no-create-home",
                "--home-dir",
                "/nonexistent",
                "--shell",
                "/usr/sbin/nologin",
                USER,
            ]);
            crate::run_step("useradd", c)
        }
        Step::DaemonReload => {
            // Not fatal: a container or chroot has no running systemd.
            match Command::new("systemctl").arg("daemon-reload").status() {
                Ok(s) if s.success() => {}
                Ok(s) => eprintln!("    (systemctl daemon-reload failed: {s}; run it later)"),
                Err(e) => eprintln!("    (systemctl not available: {e})"),
            }
            Ok(())
        }
        Step::Keep(_) | Step::UserExists | Step::Advice(_) => Ok(()),
    }
}

fn install(args: &InstallArgs, src: &Sources) -> Result<()> {
    let steps = plan(args, src)?;
    let tag = if args.dry_run { "would" } else { "==>" };
    for s in &steps {
        eprintln!("{tag} {}", s.describe());
        if !args.dry_run {
            execute(s)?;
        }
    }
    if args.dry_run {
        eprintln!("dry run: nothing was changed");
    } else {
        eprintln!(
            "installed. Start with: sudo systemctl enable --now vservo.target \
             (see docs/OPERATIONS.md)"
        );
    }
    Ok(())
}

pub fn run(args: &InstallArgs) -> Result<()> {
    let root = crate::root();
    let src = Sources {
        bin_dir: root.join("target/release"),
        root,
    };
    install(args, &src)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("vservo-install-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).map_or_else(|e| panic!("temp dir: {e}"), |()| d)
    }

    fn sources(bins: &Path) -> Sources {
        for (_, b) in BINARIES {
            fs::write(bins.join(b), b"#!/bin/sh\n").unwrap_or_else(|e| panic!("fake bin: {e}"));
        }
        Sources {
            root: crate::root(),
            bin_dir: bins.to_path_buf(),
        }
    }

    #[test]
    fn dry_run_plans_every_file_and_changes_nothing() {
        let d = temp("dry");
        let src = sources(&d);
        let dest = d.join("stage");
        let args = InstallArgs {
            prefix: "/opt/vservo".into(),
            destdir: Some(dest.clone()),
            dry_run: true,
            no_build: false,
        };
        let steps = plan(&args, &src).unwrap_or_else(|e| panic!("{e:#}"));
        let text: Vec<String> = steps.iter().map(Step::describe).collect();
        let all = text.join("\n");
        assert!(text[0].starts_with("build release binaries"), "{all}");
        for needle in [
            "stage/opt/vservo/bin/vs-robot",
            "stage/opt/vservo/bin/vs-camera",
            "stage/opt/vservo/bin/vs-controller",
            "stage/opt/vservo/bin/vs-calibrate",
            "stage/etc/vservo/robot.toml",
            "stage/etc/vservo/controller.toml",
            "stage/etc/systemd/system/vservo.target",
            "stage/etc/systemd/system/vservo-robot.service",
        ] {
            assert!(all.contains(needle), "{needle} missing from\n{all}");
        }
        // --destdir: no user, no systemctl.
        assert!(
            !all.contains("useradd") && !all.contains("daemon-reload"),
            "{all}"
        );
        install(&args, &src).unwrap_or_else(|e| panic!("{e:#}"));
        assert!(!dest.exists(), "a dry run created {}", dest.display());
        let _ = fs::remove_dir_all(&d);
    }

    #[test]
    fn install_into_a_destdir_keeps_existing_configs_and_rewrites_the_prefix() {
        let d = temp("dest");
        let src = sources(&d);
        let dest = d.join("stage");
        let kept = dest.join("etc/vservo/robot.toml");
        fs::create_dir_all(kept.parent().unwrap_or(&dest)).unwrap_or_else(|e| panic!("{e}"));
        fs::write(&kept, "# the operator's robot\n").unwrap_or_else(|e| panic!("{e}"));
        let args = InstallArgs {
            prefix: "/opt/vservo".into(),
            destdir: Some(dest.clone()),
            dry_run: false,
            no_build: true,
        };
        install(&args, &src).unwrap_or_else(|e| panic!("{e:#}"));
        let read =
            |p: &str| fs::read_to_string(dest.join(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
        assert_eq!(read("etc/vservo/robot.toml"), "# the operator's robot\n");
        assert!(read("etc/vservo/camera.toml").contains("[trigger]"));
        let unit = read("etc/systemd/system/vservo-robot.service");
        assert!(
            unit.contains("ExecStart=/opt/vservo/bin/vs-robot run --config /etc/vservo/robot.toml"),
            "{unit}"
        );
        for u in UNITS {
            let t = read(&format!("etc/systemd/system/{u}"));
            // The daemons must share /tmp and /dev/shm (comments may name the keys).
            let set = |k: &str| t.lines().any(|l| l.trim() == k);
            assert!(!set("PrivateTmp=yes") && !set("PrivateDevices=yes"), "{u}");
        }
        for u in &UNITS[..3] {
            let t = read(&format!("etc/systemd/system/{u}"));
            for key in [
                "Type=notify",
                "NotifyAccess=main",
                "WatchdogSec=",
                "Restart=on-failure",
                "User=vservo",
                "Group=vservo",
                "UMask=0077",
                "PartOf=vservo.target",
                // The private IPC root every daemon defaults to (ipc::default_root).
                "RuntimeDirectory=vservo",
                "RuntimeDirectoryMode=0700",
                "RuntimeDirectoryPreserve=yes",
            ] {
                assert!(t.contains(key), "{u}: {key} missing");
            }
        }
        use std::os::unix::fs::PermissionsExt;
        let mode = fs::metadata(dest.join("opt/vservo/bin/vs-controller"))
            .map_or(0, |m| m.permissions().mode() & 0o777);
        assert_eq!(mode, 0o755);
        assert!(
            dest.join("opt/vservo/share/doc/vservo/OPERATIONS.md")
                .exists()
        );
        let _ = fs::remove_dir_all(&d);
    }
}
