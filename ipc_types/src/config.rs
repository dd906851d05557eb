//! What every daemon's configuration shares: loading a TOML file with errors that name the file,
//! range checks whose errors name the key and the allowed range, and the sections several
//! daemons have: `[ipc]` ([`IpcSection`]), `[realtime]` ([`crate::realtime::RealtimeSection`]),
//! the hand-eye matrix ([`hand_eye`]), per-step limits in mm/deg ([`limits`]) and the desired
//! features ([`desired`]).

pub mod desired;
pub mod hand_eye;
pub mod limits;

use std::path::Path;

use serde::Deserialize;
use serde::de::DeserializeOwned;

use crate::ipc::{DEFAULT_PREFIX, EventKind, IpcSettings, Transport};

pub use desired::{Desired, DesiredFile, desired_features};
pub use hand_eye::HandEyeSection;
pub use limits::{MaxStep, StepLimitsSection};

/// A configuration error. The daemons exit with code 2 on any of these.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read: {reason}")]
    Read { file: String, reason: String },
    #[error("{file}: {reason}")]
    Parse { file: String, reason: String },
    #[error("{file}: `{key}` = {value}: allowed {allowed}")]
    Invalid {
        file: String,
        key: String,
        value: String,
        allowed: String,
    },
}

/// Reads and parses a TOML file into `T` (which should `deny_unknown_fields`).
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
        file: file.clone(),
        reason: e.to_string(),
    })?;
    toml::from_str(&text).map_err(|e| ConfigError::Parse {
        file,
        reason: e.to_string(),
    })
}

/// The `[ipc]` section of every daemon's configuration.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IpcSection {
    /// iceoryx2 file prefix; systems with different prefixes never see each other.
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// iceoryx2 root directory; absent keeps iceoryx2's default.
    #[serde(default)]
    pub root_path: Option<String>,
    /// `"iceoryx2"` (default, zero-copy shared memory) or `"uds"` (Unix domain sockets, for
    /// comparison); every daemon of a system must use the same one.
    #[serde(default)]
    pub transport: Transport,
    /// How iceoryx2 notifications wake a listener: `"socket"` (default, iceoryx2's own, what
    /// peers in other languages use) or `"semaphore"` (a futex in shared memory, faster; see
    /// docs/BENCHMARKS.md); every process of a system must use the same one.
    #[serde(default)]
    pub event: EventKind,
}

fn default_prefix() -> String {
    DEFAULT_PREFIX.to_owned()
}

impl Default for IpcSection {
    fn default() -> Self {
        Self {
            prefix: default_prefix(),
            root_path: None,
            transport: Transport::Iceoryx2,
            event: EventKind::Socket,
        }
    }
}

impl IpcSection {
    /// The settings to use: this section with the environment overrides applied, validated.
    pub fn settings(&self, check: &Check) -> Result<IpcSettings, ConfigError> {
        let s = IpcSettings {
            prefix: self.prefix.clone(),
            root_path: self.root_path.clone(),
            transport: self.transport,
            event: self.event,
        }
        .with_env_overrides();
        if s.prefix.is_empty()
            || !s
                .prefix
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
        {
            return Err(check.invalid(
                "ipc.prefix (or VSERVO_IPC_PREFIX)",
                &s.prefix,
                "a non-empty file name of [A-Za-z0-9_.-]",
            ));
        }
        if let Some(r) = &s.root_path
            && !r.starts_with('/')
        {
            return Err(check.invalid(
                "ipc.root_path (or VSERVO_IPC_ROOT)",
                r,
                "an absolute directory path",
            ));
        }
        s.validate()
            .map_err(|e| check.invalid("ipc", &s.prefix, &e.to_string()))?;
        Ok(s)
    }
}

/// The `[ipc]` section as command-line options, for the tools that join a system without a
/// configuration file (`vs-record`, `vs-replay`; `#[command(flatten)]`).
#[derive(Debug, Clone, clap::Args)]
pub struct IpcArgs {
    /// The system's iceoryx2 prefix (`[ipc] prefix` of its daemons).
    #[arg(long)]
    pub ipc_prefix: String,
    /// The system's iceoryx2 root directory (absent: iceoryx2's default).
    #[arg(long)]
    pub ipc_root: Option<String>,
    /// The system's transport (`[ipc] transport` of its daemons).
    #[arg(long, value_enum, default_value = "iceoryx2")]
    pub transport: Transport,
    /// The system's iceoryx2 event kind (`[ipc] event` of its daemons).
    #[arg(long, value_enum, default_value = "socket")]
    pub ipc_event: EventKind,
}

impl IpcArgs {
    /// The settings these options give, validated (no environment overrides: the command
    /// line names the system).
    pub fn settings(&self) -> Result<IpcSettings, crate::ipc::IpcError> {
        let s = IpcSettings {
            prefix: self.ipc_prefix.clone(),
            root_path: self.ipc_root.clone(),
            transport: self.transport,
            event: self.ipc_event,
        };
        s.validate()?;
        Ok(s)
    }
}

/// Range checks for one file; every error names the file, the key and what is allowed.
#[derive(Debug, Clone)]
pub struct Check {
    file: String,
}

impl Check {
    pub fn new(path: &Path) -> Self {
        Self {
            file: path.display().to_string(),
        }
    }

    pub fn invalid(&self, key: &str, value: &dyn core::fmt::Display, allowed: &str) -> ConfigError {
        ConfigError::Invalid {
            file: self.file.clone(),
            key: key.to_owned(),
            value: value.to_string(),
            allowed: allowed.to_owned(),
        }
    }

    /// `lo <= v <= hi`, finite.
    pub fn range(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(self.invalid(key, &v, &format!("[{lo}, {hi}]")))
        }
    }

    /// `lo < v <= hi`, finite.
    pub fn range_open_low(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > lo && v <= hi {
            Ok(v)
        } else {
            Err(self.invalid(key, &v, &format!("({lo}, {hi}]")))
        }
    }

    /// Every element finite.
    pub fn finite(&self, key: &str, v: &[f64]) -> Result<(), ConfigError> {
        match v.iter().position(|x| !x.is_finite()) {
            None => Ok(()),
            Some(i) => Err(self.invalid(&format!("{key}[{i}]"), &v[i], "a finite number")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_errors_name_file_key_and_range() {
        let c = Check::new(Path::new("robot.toml"));
        let e = c
            .range("limits.max_rotation_step_deg", 99.0, 0.0, 45.0)
            .unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("robot.toml") && s.contains("limits.max_rotation_step_deg"),
            "{s}"
        );
        assert!(s.contains("[0, 45]"), "{s}");
        assert!(c.range_open_low("x", 0.0, 0.0, 1.0).is_err());
        assert!(c.range("x", f64::NAN, 0.0, 1.0).is_err());
    }
}
