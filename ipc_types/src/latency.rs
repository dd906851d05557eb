//! A fixed-capacity, allocation-free record of per-message timing (`--latency-out FILE` of the
//! daemons, read by `cargo xtask bench` and the daemon tests).
//!
//! The buffer is reserved once at start; [`LatencyLog::record`] only writes into it (a full log
//! counts the record as dropped), so the steady-state loop never allocates. [`LatencyLog::write`]
//! dumps it on exit as a [`LatencyFile`] in JSON: `{"columns": [...], "dropped": N, "rows":
//! [[u64, ...], ...]}`; readers parse it with [`LatencyFile::read`].

use std::path::Path;

use serde::{Deserialize, Serialize};

/// Values per record.
pub const WIDTH: usize = 4;

/// Records kept by default: over four minutes at 1 kHz (8 MiB).
pub const DEFAULT_CAPACITY: usize = 1 << 18;

/// The controller's log: one record per received FeatureFrame.
pub const CONTROLLER_FRAMES: [&str; WIDTH] = ["frame_seq", "seq", "publish_ns", "recv_ns"];
/// The robot's log: one record per received PoseCommand.
pub const ROBOT_COMMANDS: [&str; WIDTH] = ["frame_seq", "seq", "stamp_ns", "recv_ns"];
/// The camera's log (image sources): one record per detection, `stage` 1 track, 2 roi,
/// 3 full-frame.
pub const CAMERA_DETECTIONS: [&str; WIDTH] =
    ["frame_seq", "stage", "detect_start_ns", "detect_end_ns"];

pub struct LatencyLog {
    columns: [&'static str; WIDTH],
    rows: Vec<[u64; WIDTH]>,
    dropped: u64,
}

impl LatencyLog {
    /// Reserves `capacity` records up front.
    pub fn new(columns: [&'static str; WIDTH], capacity: usize) -> Self {
        Self {
            columns,
            rows: Vec::with_capacity(capacity),
            dropped: 0,
        }
    }

    /// Stores one record without allocating; beyond the capacity it is counted as dropped.
    pub fn record(&mut self, row: [u64; WIDTH]) {
        if self.rows.len() < self.rows.capacity() {
            self.rows.push(row);
        } else {
            self.dropped = self.dropped.saturating_add(1);
        }
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Writes the log as a [`LatencyFile`] (not on the hot path: at exit).
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        let file = LatencyFile {
            columns: self.columns.map(str::to_owned).to_vec(),
            dropped: self.dropped,
            rows: self.rows.clone(),
        };
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        serde_json::to_writer(&mut out, &file).map_err(std::io::Error::other)?;
        std::io::Write::flush(&mut out)
    }
}

/// The file [`LatencyLog::write`] writes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatencyFile {
    /// What each of a row's values is (e.g. [`CONTROLLER_FRAMES`]).
    pub columns: Vec<String>,
    /// Records not kept because the log was full.
    pub dropped: u64,
    pub rows: Vec<[u64; WIDTH]>,
}

/// Why a latency file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum LatencyFileError {
    #[error("{path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not a latency log: {source}")]
    Parse {
        path: String,
        source: serde_json::Error,
    },
    #[error("{path}: columns {found:?}, expected {expected:?}")]
    Columns {
        path: String,
        found: Vec<String>,
        expected: [&'static str; WIDTH],
    },
}

impl LatencyFile {
    /// Reads a log and checks that its columns are `expected` (so a reader's indices mean
    /// what it thinks they mean).
    pub fn read(path: &Path, expected: [&'static str; WIDTH]) -> Result<Self, LatencyFileError> {
        let p = || path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|source| LatencyFileError::Read { path: p(), source })?;
        let file: Self = serde_json::from_str(&text)
            .map_err(|source| LatencyFileError::Parse { path: p(), source })?;
        if file.columns != expected {
            return Err(LatencyFileError::Columns {
                path: p(),
                found: file.columns,
                expected,
            });
        }
        Ok(file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_up_to_capacity_then_counts_drops_and_reads_back_as_written() {
        let mut log = LatencyLog::new(ROBOT_COMMANDS, 2);
        let cap = log.rows.capacity();
        for i in 0..(cap as u64 + 3) {
            log.record([i, i + 1, i + 2, i + 3]);
        }
        assert_eq!(log.len(), cap);
        assert_eq!(log.dropped(), 3);
        assert_eq!(log.rows.capacity(), cap, "record never grows the buffer");
        let dir = std::env::temp_dir().join(format!("vs-latency-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("log.json");
        log.write(&path).unwrap();
        let file = LatencyFile::read(&path, ROBOT_COMMANDS).unwrap();
        assert_eq!(file.columns, ROBOT_COMMANDS);
        assert_eq!(file.dropped, 3);
        assert_eq!(file.rows, log.rows);
        assert_eq!(file.rows[0], [0, 1, 2, 3]);
        // A reader expecting another daemon's log is told so, naming the file.
        let e = LatencyFile::read(&path, CONTROLLER_FRAMES).unwrap_err();
        assert!(matches!(e, LatencyFileError::Columns { .. }), "{e}");
        assert!(e.to_string().contains("log.json"), "{e}");
        // The documented form, field by field.
        let text = std::fs::read_to_string(&path).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["columns"][2], "stamp_ns");
        assert_eq!(v["dropped"], 3);
        assert_eq!(v["rows"][1][3], 4);
        std::fs::write(&path, text.replace("dropped", "lost")).unwrap();
        assert!(matches!(
            LatencyFile::read(&path, ROBOT_COMMANDS),
            Err(LatencyFileError::Parse { .. })
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
