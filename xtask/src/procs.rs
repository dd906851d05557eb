//! The daemons as child processes, shared by `demo` and `bench`: building them, writing their
//! configs, starting and stopping them.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

/// A child daemon, terminated (SIGTERM, then SIGKILL) when dropped.
pub struct Daemon {
    pub name: &'static str,
    pub child: Child,
}

impl Daemon {
    pub fn spawn(name: &'static str, bin: &Path, args: &[&str], log: &Path) -> Result<Self> {
        let out =
            std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
        let err = out.try_clone()?;
        let child = Command::new(bin)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        Ok(Self { name, child })
    }

    pub fn terminate(&mut self, timeout: Duration) -> Result<Option<i32>> {
        if let Some(s) = self.child.try_wait()? {
            return Ok(s.code());
        }
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Some(s) = self.child.try_wait()? {
                return Ok(s.code());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.child.kill()?;
        self.child.wait()?;
        bail!("{} did not stop within {timeout:?} of SIGTERM", self.name)
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Builds vs-controller, vs-robot and vs-camera; returns the directory holding them.
pub fn build(release: bool) -> Result<PathBuf> {
    crate::system::ensure_packages()?;
    let mut b = crate::cargo();
    b.arg("build");
    if release {
        b.arg("--release");
    }
    b.args([
        "-p",
        "controller",
        "-p",
        "robot_adapter",
        "-p",
        "camera_adapter",
    ]);
    b.args([
        "--bin",
        "vs-controller",
        "--bin",
        "vs-robot",
        "--bin",
        "vs-camera",
    ]);
    let (what, profile) = if release {
        ("building the daemons (release)", "release")
    } else {
        ("building the daemons", "debug")
    };
    crate::run_step(what, b)?;
    Ok(crate::target_dir().join(profile))
}

/// A config file from `config/` as an editable table.
pub fn load_table(name: &str) -> Result<toml::Table> {
    let path = crate::root().join("config").join(name);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// `t[name]` as a table, created (or replaced) if it is not one.
pub fn section<'a>(t: &'a mut toml::Table, name: &str) -> &'a mut toml::Table {
    let v = t
        .entry(name)
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if !v.is_table() {
        *v = toml::Value::Table(toml::Table::new());
    }
    match v {
        toml::Value::Table(t) => t,
        _ => unreachable!("just made a table"),
    }
}
