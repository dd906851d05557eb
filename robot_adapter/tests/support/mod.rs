//! What the robot_adapter integration tests share: `vs-fake-hses` as a process (`hses_bin.rs`,
//! `jog_cli.rs`; the daemon tests in `tests/` have the harness's `System::spawn_fake_hses`).
#![allow(dead_code)] // each test binary uses its part
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use robot_adapter::hses::{ClientConfig, HsesClient};

const VS_FAKE_HSES: &str = env!("CARGO_BIN_EXE_vs-fake-hses");

/// Spawns `cmd` logging warnings only, with no stdin, its stdout piped to the test and its
/// stderr to `stderr`; `what` names it if it cannot start.
pub fn spawn_piped(cmd: &mut Command, stderr: Stdio, what: &str) -> Child {
    cmd.env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .unwrap_or_else(|e| panic!("spawning {what}: {e:?}"))
}

/// A `vs-fake-hses` process on 127.0.0.1 with an ephemeral port; killed on drop.
pub struct Fake {
    child: Child,
    pub addr: SocketAddr,
}

impl Fake {
    pub fn spawn(extra: &[&str]) -> Fake {
        let mut child = spawn_piped(
            Command::new(VS_FAKE_HSES)
                .args(["--bind", "127.0.0.1:0"])
                .args(extra),
            Stdio::null(),
            "vs-fake-hses",
        );
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut lines = BufReader::new(stdout).lines();
            if let Some(Ok(line)) = lines.next() {
                tx.send(line).ok();
            }
            // Keep draining so the fake never writes into a closed pipe.
            for _ in lines {}
        });
        let line = match rx.recv_timeout(Duration::from_secs(10)) {
            Ok(l) => l,
            Err(e) => {
                child.kill().ok();
                child.wait().ok();
                panic!("vs-fake-hses printed no address: {e}");
            }
        };
        let addr = line
            .strip_prefix("listening on ")
            .and_then(|a| a.trim().parse().ok())
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"));
        Fake { child, addr }
    }

    pub fn client(&self) -> HsesClient {
        HsesClient::connect(self.addr, ClientConfig::default()).expect("client")
    }
}

impl Drop for Fake {
    fn drop(&mut self) {
        self.child.kill().ok();
        self.child.wait().ok();
    }
}
