//! The daemons as child processes, shared by the integration tests (through [`crate::System`])
//! and `cargo xtask demo` / `bench`: building them, writing their configurations into an
//! isolated system, starting them with a log each, stopping them (SIGTERM, then SIGKILL), and
//! reading the files they write. Errors are returned, never panicked: xtask reports them.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use ipc_types::ipc::{EventKind, IpcSettings, Transport};
use serde::de::DeserializeOwned;

/// Why starting, stopping or configuring a daemon, or reading one of its files, failed.
#[derive(Debug, thiserror::Error)]
pub enum ProcError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("starting {bin}: {source}")]
    Spawn { bin: String, source: std::io::Error },
    #[error("{name} did not stop within {timeout:?} of SIGTERM (killed)")]
    Timeout { name: String, timeout: Duration },
    #[error("{path}: {reason}")]
    Parse { path: String, reason: String },
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> ProcError + '_ {
    move |source| ProcError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The workspace root (this crate lives in `<root>/tests`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf)
}

/// The workspace's binaries the harness and xtask start, with their packages.
pub const BINARIES: [(&str, &str); 7] = [
    ("vs-controller", "controller"),
    ("vs-robot", "robot_adapter"),
    ("vs-camera", "camera_adapter"),
    ("vs-fake-hses", "robot_adapter"),
    ("vs-fake-ur", "robot_adapter"),
    ("vs-record", "recorder"),
    ("vs-replay", "recorder"),
];

/// `cargo build [--release] -p PACKAGE… --bin BIN…` in the workspace root for `bins` (names
/// of [`BINARIES`]).
pub fn build_command(cargo: impl AsRef<OsStr>, bins: &[&str], release: bool) -> Command {
    let mut cmd = Command::new(cargo);
    cmd.current_dir(workspace_root()).arg("build");
    if release {
        cmd.arg("--release");
    }
    let mut packages: Vec<&str> = BINARIES
        .iter()
        .filter(|(b, _)| bins.contains(b))
        .map(|(_, p)| *p)
        .collect();
    packages.dedup();
    for p in packages {
        cmd.args(["-p", p]);
    }
    for b in bins {
        cmd.args(["--bin", b]);
    }
    cmd
}

/// A configuration from the workspace's `config/`, as an editable TOML table.
pub fn load_config(name: &str) -> Result<toml::Table, ProcError> {
    let path = workspace_root().join("config").join(name);
    let text = std::fs::read_to_string(&path).map_err(io_error(&path))?;
    toml::from_str(&text).map_err(|e| ProcError::Parse {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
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

/// Sets `section.key` (or a top-level `key` when `section` is empty).
pub fn set(table: &mut toml::Table, section_name: &str, key: &str, value: impl Into<toml::Value>) {
    let t = if section_name.is_empty() {
        table
    } else {
        section(table, section_name)
    };
    t.insert(key.to_owned(), value.into());
}

/// Writes `table` to `path` with the system's `[ipc]` (prefix, root path, transport), so the
/// daemon joins that system and no other.
pub fn write_config(
    path: &Path,
    mut table: toml::Table,
    ipc: &IpcSettings,
) -> Result<PathBuf, ProcError> {
    let s = section(&mut table, "ipc");
    s.insert("prefix".into(), ipc.prefix.clone().into());
    if let Some(root) = &ipc.root_path {
        s.insert("root_path".into(), root.clone().into());
    }
    if ipc.transport == Transport::Uds {
        s.insert("transport".into(), "uds".into());
    }
    if ipc.event != EventKind::Socket {
        s.insert("event".into(), ipc.event.name().into());
    }
    let text = toml::to_string(&table).map_err(|e| ProcError::Parse {
        path: path.display().to_string(),
        reason: e.to_string(),
    })?;
    std::fs::write(path, text).map_err(io_error(path))?;
    Ok(path.to_path_buf())
}

/// A JSON file a daemon wrote, read with the type that writes it (e.g.
/// `controller::summary::Summary`, `ipc_types::alloc::AllocReport`).
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, ProcError> {
    let text = std::fs::read_to_string(path).map_err(io_error(path))?;
    serde_json::from_str(&text).map_err(|e| ProcError::Parse {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
}

/// A child daemon; killed (SIGKILL) when dropped while it runs.
pub struct Daemon {
    pub name: String,
    child: Child,
    /// Its stdout and stderr.
    pub log: PathBuf,
}

impl Daemon {
    /// Starts `cmd` as daemon `name`: no stdin, stdout and stderr into `log`, and none of the
    /// `VSERVO_IPC_*` overrides of this process (the daemon's config names its system).
    pub fn spawn(name: &str, mut cmd: Command, log: &Path) -> Result<Self, ProcError> {
        let out = std::fs::File::create(log).map_err(io_error(log))?;
        let err = out.try_clone().map_err(io_error(log))?;
        let child = cmd
            .env_remove("VSERVO_IPC_PREFIX")
            .env_remove("VSERVO_IPC_ROOT")
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .map_err(|source| ProcError::Spawn {
                bin: cmd.get_program().to_string_lossy().into_owned(),
                source,
            })?;
        Ok(Self::from_child(name, child, log))
    }

    /// `bin run --config CONFIG EXTRA…` as daemon `name` ([`Daemon::spawn`]).
    pub fn run<S: AsRef<OsStr>>(
        name: &str,
        bin: &Path,
        config: &Path,
        extra: &[S],
        log: &Path,
    ) -> Result<Self, ProcError> {
        let mut cmd = Command::new(bin);
        cmd.arg("run").arg("--config").arg(config).args(extra);
        Self::spawn(name, cmd, log)
    }

    /// `vs-NAME` from `bins` with the config `dir/NAME.toml` and `extra`, logging to
    /// `dir/NAME.log` (the layout of a run directory of `cargo xtask demo` and `bench`).
    pub fn start_in<S: AsRef<OsStr>>(
        bins: &Path,
        dir: &Path,
        name: &str,
        extra: &[S],
    ) -> Result<Self, ProcError> {
        let bin = format!("vs-{name}");
        let config = dir.join(format!("{name}.toml"));
        let log = dir.join(format!("{name}.log"));
        Self::run(&bin, &bins.join(&bin), &config, extra, &log)
    }

    /// A child started elsewhere (e.g. with a piped stdout), managed from now on.
    pub fn from_child(name: &str, child: Child, log: &Path) -> Self {
        Self {
            name: name.to_owned(),
            child,
            log: log.to_path_buf(),
        }
    }

    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// Sends `sig` (e.g. SIGSTOP / SIGCONT / SIGTERM).
    #[allow(unsafe_code, reason = "FFI: kill(2)")]
    pub fn signal(&self, sig: i32) {
        if let Ok(pid) = i32::try_from(self.child.id()) {
            // SAFETY: kill(2) on our own child's pid (not yet reaped while `self.child` lives).
            unsafe { libc::kill(pid, sig) };
        }
    }

    /// Its exit status, if it has exited.
    pub fn try_wait(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// Waits up to `timeout` for it to exit.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.try_wait() {
                return Some(s);
            }
            if t0.elapsed() > timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5).min(timeout));
        }
    }

    /// SIGTERM, then waits up to `timeout` for the exit; past it, SIGKILL and an error.
    pub fn terminate(&mut self, timeout: Duration) -> Result<ExitStatus, ProcError> {
        if let Some(s) = self.try_wait() {
            return Ok(s);
        }
        self.signal(libc::SIGTERM);
        if let Some(s) = self.wait_exit(timeout) {
            return Ok(s);
        }
        self.kill();
        Err(ProcError::Timeout {
            name: self.name.clone(),
            timeout,
        })
    }

    /// SIGKILL: it dies without any clean-up, as in a crash.
    pub fn kill(&mut self) {
        self.child.kill().ok();
        self.child.wait().ok();
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if self.try_wait().is_none() {
            self.kill();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_daemon_that_ignores_sigterm_is_killed_after_the_timeout() {
        let dir = std::env::temp_dir().join(format!("vs-procs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("sh.log");
        let mut cmd = Command::new("sh");
        cmd.args(["-c", "trap '' TERM; echo started; sleep 30"]);
        let mut d = Daemon::spawn("stubborn", cmd, &log).unwrap();
        let t0 = Instant::now();
        while !std::fs::read_to_string(&log).is_ok_and(|l| l.contains("started")) {
            assert!(t0.elapsed() < Duration::from_secs(10), "sh did not start");
            std::thread::sleep(Duration::from_millis(5));
        }
        let e = d.terminate(Duration::from_millis(200)).unwrap_err();
        assert!(matches!(e, ProcError::Timeout { .. }), "{e}");
        assert!(d.try_wait().is_some(), "killed and reaped");

        let mut cmd = Command::new("sh");
        cmd.args(["-c", "sleep 30"]);
        let mut d = Daemon::spawn("polite", cmd, &log).unwrap();
        let s = d.terminate(Duration::from_secs(10)).unwrap();
        assert_eq!(
            std::os::unix::process::ExitStatusExt::signal(&s),
            Some(libc::SIGTERM)
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_config_joins_the_system_it_is_written_for() {
        let dir = std::env::temp_dir().join(format!("vs-procs-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut t = load_config("controller.toml").unwrap();
        set(&mut t, "law", "lambda", 0.3);
        let ipc = IpcSettings {
            prefix: "vsx_".into(),
            root_path: Some("/tmp/vsx".into()),
            transport: Transport::Uds,
            event: EventKind::Semaphore,
        };
        let path = write_config(&dir.join("c.toml"), t, &ipc).unwrap();
        let back: toml::Table = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(back["ipc"]["prefix"].as_str(), Some("vsx_"));
        assert_eq!(back["ipc"]["root_path"].as_str(), Some("/tmp/vsx"));
        assert_eq!(back["ipc"]["transport"].as_str(), Some("uds"));
        assert_eq!(back["ipc"]["event"].as_str(), Some("semaphore"));
        assert_eq!(back["law"]["lambda"].as_float(), Some(0.3));
        let e = read_json::<u32>(&path).unwrap_err();
        assert!(e.to_string().contains("c.toml"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
