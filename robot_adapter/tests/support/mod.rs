//! What the robot_adapter integration tests share: the fake controllers as processes
//! (`vs-fake-hses` for `hses_bin.rs` and `jog_cli.rs`, `vs-fake-ur` for `ur_bin.rs`; the daemon
//! tests in `tests/` have the harness's `System::spawn_fake_hses`).
#![allow(dead_code)] // each test binary uses its part
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use robot_adapter::hses::{ClientConfig, HsesClient};
use robot_adapter::section::SectionError;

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

/// A fake controller process (`what`: `vs-fake-hses`, `vs-fake-ur`), spawned by
/// [`spawn_piped`], and the first line it printed (where it listens), within 10 s; its
/// further output is drained so it never writes into a closed pipe.
pub fn spawn_listening(cmd: &mut Command, what: &str) -> (Child, String) {
    let mut child = spawn_piped(cmd, Stdio::null(), what);
    let stdout = child.stdout.take().expect("piped stdout");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut lines = BufReader::new(stdout).lines();
        if let Some(Ok(line)) = lines.next() {
            tx.send(line).ok();
        }
        for _ in lines {}
    });
    match rx.recv_timeout(Duration::from_secs(10)) {
        Ok(line) => (child, line),
        Err(e) => {
            child.kill().ok();
            child.wait().ok();
            panic!("{what} printed no address: {e}");
        }
    }
}

/// A `vs-fake-hses` process on 127.0.0.1 with an ephemeral port; killed on drop.
pub struct Fake {
    child: Child,
    pub addr: SocketAddr,
}

impl Fake {
    pub fn spawn(extra: &[&str]) -> Fake {
        let (child, line) = spawn_listening(
            Command::new(VS_FAKE_HSES)
                .args(["--bind", "127.0.0.1:0"])
                .args(extra),
            "vs-fake-hses",
        );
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

/// `e` refuses the key `want` of `section` by name (`section.want`) with its allowed range.
pub fn assert_refused_key(e: &SectionError, section: &str, want: &str) {
    let SectionError::Invalid { key, .. } = e else {
        panic!("{section}.{want}: {e:?}");
    };
    assert_eq!(*key, want);
    let text = e.to_string();
    assert!(
        text.contains(&format!("{section}.{want}")) && text.contains("allowed"),
        "{text}"
    );
}
