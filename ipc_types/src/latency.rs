//! A fixed-capacity, allocation-free record of per-message timing (`--latency-out FILE` of the
//! daemons, read by `cargo xtask bench`).
//!
//! The buffer is reserved once at start; [`LatencyLog::record`] only writes into it (a full log
//! counts the record as dropped), so the steady-state loop never allocates. [`LatencyLog::write`]
//! dumps it as JSON on exit: `{"columns": [...], "dropped": N, "rows": [[u64, ...], ...]}`.

use std::io::Write;
use std::path::Path;

/// Values per record.
pub const WIDTH: usize = 4;

/// Records kept by default: over four minutes at 1 kHz (8 MiB).
pub const DEFAULT_CAPACITY: usize = 1 << 18;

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

    /// Writes the log as JSON (not on the hot path: at exit).
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        write!(out, "{{\"columns\": [")?;
        for (i, c) in self.columns.iter().enumerate() {
            let sep = if i == 0 { "" } else { ", " };
            write!(out, "{sep}\"{c}\"")?;
        }
        write!(out, "], \"dropped\": {}, \"rows\": [", self.dropped)?;
        for (i, r) in self.rows.iter().enumerate() {
            let sep = if i == 0 { "\n" } else { ",\n" };
            write!(out, "{sep}[{}, {}, {}, {}]", r[0], r[1], r[2], r[3])?;
        }
        writeln!(out, "\n]}}")?;
        out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_up_to_capacity_then_counts_drops_and_writes_json() {
        let mut log = LatencyLog::new(["a", "b", "c", "d"], 2);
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
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with("{\"columns\": [\"a\", \"b\", \"c\", \"d\"], \"dropped\": 3"));
        assert!(text.contains("[0, 1, 2, 3]"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
