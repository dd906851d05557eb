//! The daemons' command-line tools (`vs-camera detect`, `vs-camera teach`, …) as the tests run
//! them, and the JSON lines tools and peers print.

use std::process::{Command, Output};

use serde::de::DeserializeOwned;

use crate::{bin_dir, ensure_built};

/// Runs the workspace binary `bin` with `args` to its end, logging warnings only.
pub fn run_tool(bin: &str, args: &[&str]) -> Output {
    ensure_built();
    Command::new(bin_dir().join(bin))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap_or_else(|e| panic!("running {bin}: {e}"))
}

/// Every line of `text` read as one `T` (a test fails on a line that is not one).
pub fn json_lines<T: DeserializeOwned>(text: &str) -> Vec<T> {
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}
