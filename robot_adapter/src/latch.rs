//! The robot's fault latch on disk, so that it survives a restart of vs-robot: a faulted robot
//! that systemd restarts (missed watchdog pings) comes up latched, with no servo power, until a
//! person resets it (`vs-robot reset`). The executor decides; this file only remembers.
//!
//! The file is `<dir>/<prefix>robot-fault.json`, `dir` being `$STATE_DIRECTORY` (the shipped
//! unit's `StateDirectory=vservo`: `/var/lib/vservo`, kept across reboots) or else the system's
//! private IPC root directory. Its content (cause, when) is for people; its existence is the
//! latch.

use std::io;
use std::path::{Path, PathBuf};

use ipc_types::ipc::IpcSettings;

/// Where a system's latch lives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LatchFile {
    path: PathBuf,
}

impl LatchFile {
    /// The latch file of the system `ipc` (see the module docs).
    pub fn for_system(ipc: &IpcSettings) -> Self {
        let dir = std::env::var_os("STATE_DIRECTORY")
            .and_then(|v| {
                // systemd lists several directories separated by ':' when a unit has several.
                let first = v.to_string_lossy().split(':').next().map(PathBuf::from);
                first.filter(|p| p.is_absolute())
            })
            .unwrap_or_else(|| ipc.root());
        Self::at(dir.join(format!("{}robot-fault.json", ipc.prefix)))
    }

    pub fn at(path: PathBuf) -> Self {
        Self { path }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The stored latch's content, if the robot is latched.
    pub fn load(&self) -> io::Result<Option<String>> {
        match std::fs::read_to_string(&self.path) {
            Ok(text) => Ok(Some(text)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Latches: writes the cause (atomically: a crash leaves the old file or the new one).
    pub fn store(&self, cause: &str, now_ns: u64) -> io::Result<()> {
        let wall = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        let text = serde_json::json!({
            "cause": cause,
            "monotonic_ns": now_ns,
            "unix_time_s": wall,
            "reset_with": "vs-robot reset --config <robot.toml>",
        });
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let tmp = self.path.with_extension("json.tmp");
        std::fs::write(&tmp, format!("{text:#}\n"))?;
        std::fs::rename(&tmp, &self.path)
    }

    /// Unlatches. A missing file is not an error.
    pub fn clear(&self) -> io::Result<()> {
        match std::fs::remove_file(&self.path) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn store_load_clear() {
        let dir = std::env::temp_dir().join(format!("vservo-latch-{}", std::process::id()));
        let f = LatchFile::at(dir.join("x_robot-fault.json"));
        assert_eq!(f.load().unwrap(), None);
        f.store("the robot reported a fault", 42).unwrap();
        let text = f.load().unwrap().expect("latched");
        assert!(
            text.contains("the robot reported a fault") && text.contains("42"),
            "{text}"
        );
        f.clear().unwrap();
        assert_eq!(f.load().unwrap(), None);
        f.clear().unwrap();
        std::fs::remove_dir_all(&dir).ok();
    }
}
