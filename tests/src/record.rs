//! vs-record (and the other tools that join a system by flags) in a test's [`System`].

use std::path::Path;
use std::time::Duration;

use crate::System;

/// The `--ipc-prefix` and `--ipc-root` arguments that put a tool in `sys`.
pub fn ipc_args(sys: &System) -> Vec<String> {
    let ipc = sys.ipc();
    vec![
        "--ipc-prefix".into(),
        ipc.prefix,
        "--ipc-root".into(),
        ipc.root_path.expect("a test system has its own root"),
    ]
}

/// Starts vs-record as `name` in `sys`, recording into `out` with the further arguments
/// `extra`, and waits until it logs that it records (at most 20 s).
pub fn start_recorder(sys: &mut System, name: &str, out: &Path, extra: &[&str]) {
    let mut args = ipc_args(sys);
    args.extend(["--out".into(), out.display().to_string()]);
    args.extend(extra.iter().map(|&a| a.to_owned()));
    sys.spawn_args(name, "vs-record", &args);
    let log = sys.dir.join(format!("{name}.log"));
    sys.poll_until(
        Duration::from_secs(20),
        Duration::from_millis(10),
        || "no recorder".into(),
        || {
            std::fs::read_to_string(&log)
                .is_ok_and(|l| l.contains("recording"))
                .then_some(())
        },
    );
}
