//! Harness for the daemon integration tests: builds the three binaries once, runs them as
//! child processes of one isolated "system" (unique iceoryx2 prefix and root path, temporary
//! configs), observes their streams over iceoryx2, and cleans everything up on drop.
//! [`procs`] is the process layer underneath (shared with xtask), which returns errors; the
//! test-facing layer here panics with the context instead, as a failed test should.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "the tests' harness fails the test with the context"
)]

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use ipc_types::ipc::{self, EventKind, IpcSettings, Receiver, Transport};
use ipc_types::{ControllerStatus, RobotState, services};

pub use ipc_types::{ControllerState, MotionState};

pub mod procs;
pub mod python;
pub mod record;
pub mod rig;
pub mod scene;
pub mod tool;

pub use procs::{Daemon, read_json, set, workspace_root};
pub use scene::DESIRED_EE_RPY_DEG;
pub use tool::{json_lines, run_tool};

/// The directory holding the binaries of the profile these tests were built with
/// (`target/<profile>/deps/<test>` → `target/<profile>`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    let deps = exe.parent().expect("test binary directory");
    deps.parent().expect("profile directory").to_path_buf()
}

/// Builds [`procs::BINARIES`] once per test process. `cargo test -p vservo-tests` does not
/// build other packages' binaries for an integration-test crate, so the harness asks cargo
/// (`$CARGO`, set by cargo for the tests it runs) for exactly those. `cargo test --workspace`
/// does build them (every one of those packages has integration tests): `cargo xtask test`
/// sets `VSERVO_TESTS_NO_BUILD` then, and the harness only checks they are there.
pub fn ensure_built() {
    static BUILT: OnceLock<()> = OnceLock::new();
    BUILT.get_or_init(|| {
        let bins = procs::BINARIES.map(|(b, _)| b);
        if std::env::var_os("VSERVO_TESTS_NO_BUILD").is_none() {
            let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
            let release = bin_dir().file_name().is_some_and(|n| n == "release");
            let status = procs::build_command(cargo, &bins, release)
                .status()
                .expect("running cargo build");
            assert!(status.success(), "building the daemons failed");
        }
        for bin in bins {
            let path = bin_dir().join(bin);
            assert!(path.is_file(), "{} is not built", path.display());
        }
    });
}

/// A base configuration from `config/`, as an editable TOML table.
pub fn base_config(name: &str) -> toml::Table {
    procs::load_config(name).unwrap_or_else(|e| panic!("{e}"))
}

/// The base robot.toml with the sim driver's moves taking `motion_time_ms`.
pub fn robot_config(motion_time_ms: f64) -> toml::Table {
    let mut robot = base_config("robot.toml");
    set(&mut robot, "sim", "motion_time_ms", motion_time_ms);
    robot
}

/// A JSON file a daemon wrote (its `--summary`, `--alloc-report`), read with its type.
pub fn read<T: serde::de::DeserializeOwned>(path: &Path) -> T {
    read_json(path).unwrap_or_else(|e| panic!("{e}"))
}

/// One isolated system of daemons. Dropping it kills every child and removes its files.
pub struct System {
    pub prefix: String,
    pub dir: PathBuf,
    root: PathBuf,
    daemons: Vec<Daemon>,
    transport: Transport,
    event: EventKind,
}

impl System {
    pub fn new(test: &str) -> Self {
        ensure_built();
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let short: String = test
            .chars()
            .filter(char::is_ascii_alphanumeric)
            .take(12)
            .collect();
        let prefix = format!("vt{}_{n}_{short}_", std::process::id());
        let dir = std::env::temp_dir().join(format!("vservo-{prefix}"));
        let root = dir.join("iox2");
        std::fs::create_dir_all(&root).expect("creating the test directory");
        Self {
            prefix,
            dir,
            root,
            daemons: Vec::new(),
            transport: Transport::Iceoryx2,
            event: EventKind::Socket,
        }
    }

    pub fn ipc(&self) -> IpcSettings {
        IpcSettings {
            prefix: self.prefix.clone(),
            root_path: Some(self.root.display().to_string()),
            transport: self.transport,
            event: self.event,
        }
    }

    /// The daemons of this system (configs written from now on) use `transport`.
    pub fn set_transport(&mut self, transport: Transport) {
        self.transport = transport;
    }

    /// The daemons of this system (configs written from now on) use the iceoryx2 `event` kind.
    pub fn set_event(&mut self, event: EventKind) {
        self.event = event;
    }

    /// Writes `table` as `name` into the system's directory, with this system's `[ipc]`.
    pub fn config(&self, name: &str, table: toml::Table) -> PathBuf {
        procs::write_config(&self.dir.join(name), table, &self.ipc())
            .unwrap_or_else(|e| panic!("{e}"))
    }

    /// Starts `bin run --config <config> <extra…>` as daemon `name`.
    pub fn spawn(&mut self, name: &str, bin: &str, config: &Path, extra: &[&str]) {
        let mut args: Vec<std::ffi::OsString> = vec!["run".into(), "--config".into()];
        args.push(config.as_os_str().to_owned());
        args.extend(extra.iter().map(std::ffi::OsString::from));
        self.spawn_args(name, bin, &args);
    }

    /// Starts `bin <args…>` (from the harness's binary directory) as daemon `name`.
    pub fn spawn_args<S: AsRef<std::ffi::OsStr>>(&mut self, name: &str, bin: &str, args: &[S]) {
        self.spawn_with(name, bin, args, &[]);
    }

    /// Every spawn: the harness's binary, its own log, no inherited IPC overrides.
    fn spawn_with<S: AsRef<std::ffi::OsStr>>(
        &mut self,
        name: &str,
        bin: &str,
        args: &[S],
        env: &[(&str, String)],
    ) {
        let log = self.dir.join(format!("{name}.log"));
        let mut cmd = Command::new(bin_dir().join(bin));
        cmd.args(args)
            .env("RUST_LOG", test_log())
            .envs(env.iter().map(|(k, v)| (*k, v.as_str())));
        let d = Daemon::spawn(name, cmd, &log).unwrap_or_else(|e| panic!("{e}"));
        self.daemons.push(d);
    }

    fn daemon(&mut self, name: &str) -> &mut Daemon {
        self.daemons
            .iter_mut()
            .rev()
            .find(|d| d.name == name)
            .unwrap_or_else(|| panic!("no daemon {name}"))
    }

    /// Sends `sig` to daemon `name` (e.g. SIGSTOP / SIGCONT).
    pub fn signal(&mut self, name: &str, sig: i32) {
        self.daemon(name).signal(sig);
    }

    /// SIGKILL: the daemon dies without any clean-up, as in a crash.
    pub fn kill(&mut self, name: &str) {
        let d = self.daemon(name);
        d.kill();
        d.name.push_str("(killed)");
    }

    /// SIGTERM: a graceful stop request.
    pub fn terminate(&mut self, name: &str) {
        self.signal(name, libc::SIGTERM);
    }

    /// SIGTERM to daemon `name`; asserts it exits 0 within `timeout` (else the logs).
    pub fn stop(&mut self, name: &str, timeout: Duration) {
        let status = self.daemon(name).terminate(timeout);
        assert!(
            status.as_ref().is_ok_and(ExitStatus::success),
            "{name}: {status:?}\n{}",
            self.logs()
        );
    }

    /// Waits up to `timeout` for daemon `name` to exit.
    pub fn wait_exit(&mut self, name: &str, timeout: Duration) -> Option<ExitStatus> {
        self.daemon(name).wait_exit(timeout)
    }

    /// Every message of `rx`, in order, until daemon `name` exits (its status) or `timeout`
    /// passes (`None`). The receiver is drained every few ms, well within its queue.
    pub fn drain_until_exit<T: ipc_types::ipc::Message>(
        &mut self,
        rx: &Receiver<T>,
        name: &str,
        timeout: Duration,
    ) -> (Vec<T>, Option<ExitStatus>) {
        let mut got = Vec::new();
        let t0 = Instant::now();
        let mut status = None;
        while status.is_none() && t0.elapsed() < timeout {
            rx.drain(|m| got.push(*m)).expect("draining a stream");
            status = self.wait_exit(name, Duration::from_millis(5));
        }
        // What came between the last drain and the exit.
        rx.drain(|m| got.push(*m)).expect("draining a stream");
        (got, status)
    }

    /// Starts vs-controller with `ctl` as daemon `controller`, writing its `--summary` into the
    /// system's directory; returns that summary's path.
    pub fn spawn_controller_with_summary(&mut self, ctl: &Path) -> PathBuf {
        let summary = self.dir.join("summary.json");
        let arg = summary.display().to_string();
        self.spawn("controller", "vs-controller", ctl, &["--summary", &arg]);
        summary
    }

    /// [`System::drain_until_exit`] that fails the test (the status and the logs) unless daemon
    /// `name` exited 0 within `timeout`.
    pub fn drain_until_exit_ok<T: ipc_types::ipc::Message>(
        &mut self,
        rx: &Receiver<T>,
        name: &str,
        timeout: Duration,
    ) -> Vec<T> {
        let (got, status) = self.drain_until_exit(rx, name, timeout);
        assert!(
            status.is_some_and(|s| s.success()),
            "{name}: {status:?}\n{}",
            self.logs()
        );
        got
    }

    /// [`System::spawn`] with extra environment variables (e.g. `NOTIFY_SOCKET`).
    pub fn spawn_env(
        &mut self,
        name: &str,
        bin: &str,
        config: &Path,
        extra: &[&str],
        env: &[(&str, String)],
    ) {
        let mut args: Vec<std::ffi::OsString> = vec!["run".into(), "--config".into()];
        args.push(config.as_os_str().to_owned());
        args.extend(extra.iter().map(std::ffi::OsString::from));
        self.spawn_with(name, bin, &args, env);
    }

    /// Starts a robot and a controller with the base configs (no camera: nothing moves unless
    /// commanded) and waits until both publish.
    pub fn start_robot_and_controller(&mut self) -> Observer {
        let robot = self.config("robot.toml", base_config("robot.toml"));
        let ctl = self.config("controller.toml", base_config("controller.toml"));
        let mut obs = self.observer();
        self.spawn("robot", "vs-robot", &robot, &[]);
        self.spawn("controller", "vs-controller", &ctl, &[]);
        assert!(
            obs.wait_for(Duration::from_secs(10), |o| o.robot.is_some()
                && o.controller.is_some()),
            "daemons did not start\n{}",
            self.logs()
        );
        obs
    }

    /// Writes `robot` and the base camera with `trigger.mode` = `trigger` as robot.toml and
    /// camera.toml and starts both; returns their config paths (robot, camera).
    pub fn start_robot_and_camera(
        &mut self,
        robot: toml::Table,
        trigger: &str,
    ) -> (PathBuf, PathBuf) {
        let robot = self.config("robot.toml", robot);
        let mut camera = base_config("camera.toml");
        set(&mut camera, "trigger", "mode", trigger);
        let camera = self.config("camera.toml", camera);
        self.spawn("robot", "vs-robot", &robot, &[]);
        self.spawn("camera", "vs-camera", &camera, &[]);
        (robot, camera)
    }

    /// The streaming system of the lifecycle, notify and fault tests: robot configs with 60 ms
    /// motions, the base camera, and a stream-mode controller that does not exit on
    /// convergence, with gain `lambda` and `cycle_time_ms`. Returns the robot's and the
    /// camera's config paths and the controller's table for the test's own settings.
    pub fn stream_rig(&self, lambda: f64, cycle_time_ms: f64) -> (PathBuf, PathBuf, toml::Table) {
        let robot = self.config("robot.toml", robot_config(60.0));
        let camera = self.config("camera.toml", base_config("camera.toml"));
        let mut ctl = base_config("controller.toml");
        set(&mut ctl, "", "mode", "stream");
        set(&mut ctl, "", "exit_on_converged", false);
        set(&mut ctl, "law", "lambda", lambda);
        set(&mut ctl, "timing", "cycle_time_ms", cycle_time_ms);
        (robot, camera, ctl)
    }

    /// The system's iceoryx2 root directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The iceoryx2 files this system has left: every file (not directory) below its root path
    /// and every `/dev/shm` entry with its prefix. Empty once every node was dropped cleanly.
    pub fn ipc_leftovers(&self) -> Vec<String> {
        fn walk(dir: &Path, out: &mut Vec<String>) {
            let Ok(entries) = std::fs::read_dir(dir) else {
                return;
            };
            for e in entries.flatten() {
                let p = e.path();
                if p.is_dir() {
                    walk(&p, out);
                } else {
                    out.push(p.display().to_string());
                }
            }
        }
        let mut out = Vec::new();
        walk(&self.root, &mut out);
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(&self.prefix) {
                    out.push(e.path().display().to_string());
                }
            }
        }
        out.sort();
        out
    }

    /// Asserts that nothing of the system is left after a clean stop but iceoryx2's per-domain
    /// global management segment (`<prefix>…_node.<version>.global_mgmt`: a node counter that
    /// iceoryx2 0.10 keeps persistent by design, removable only when no process of the domain
    /// can run). Every node of the test (observers too) must be dropped first.
    pub fn assert_no_ipc_leftovers(&self) {
        let left: Vec<String> = self
            .ipc_leftovers()
            .into_iter()
            .filter(|f| !f.ends_with(".global_mgmt"))
            .collect();
        assert!(
            left.is_empty(),
            "iceoryx2 files left after a clean stop:\n{}",
            left.join("\n")
        );
    }

    /// Calls `f` every `period` until it gives a value; fails the test with `what()` and the
    /// logs if it does not within `timeout`. For what no [`Observer`] sees (files, sockets).
    pub fn poll_until<T>(
        &self,
        timeout: Duration,
        period: Duration,
        what: impl FnOnce() -> String,
        mut f: impl FnMut() -> Option<T>,
    ) -> T {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Some(v) = f() {
                return v;
            }
            std::thread::sleep(period);
        }
        // One last look: a value that came during the last sleep is not a timeout.
        f().unwrap_or_else(|| panic!("{}\n{}", what(), self.logs()))
    }

    /// Polls `obs` until `pred` holds; fails the test with `what` and the logs if it does not
    /// within `timeout`.
    pub fn wait_until(
        &self,
        obs: &mut Observer,
        timeout: Duration,
        what: &str,
        pred: impl FnMut(&Observer) -> bool,
    ) {
        assert!(obs.wait_for(timeout, pred), "{what}\n{}", self.logs());
    }

    /// [`vs_robot_reset`] against the running robot: asserts it exits 0 and that the robot
    /// reports its fault unlatched within 5 s.
    pub fn reset_robot(&self, obs: &mut Observer, robot: &Path, reason: &str, extra: &[&str]) {
        let (code, text) = vs_robot_reset(robot, reason, extra);
        assert_eq!(code, Some(0), "{text}\n{}", self.logs());
        self.wait_until(
            obs,
            Duration::from_secs(5),
            "still latched after the reset",
            |o| o.robot.is_some_and(|r| r.fault_latched == 0),
        );
    }

    /// Waits up to `timeout` for daemon `name` to exit; fails the test (its status and the
    /// logs) unless it exited 0.
    pub fn wait_exit_ok(&mut self, name: &str, timeout: Duration) {
        let status = self.wait_exit(name, timeout);
        assert!(
            status.is_some_and(|s| s.success()),
            "{name}: {status:?}\n{}",
            self.logs()
        );
    }

    /// Every daemon's log, for failure messages.
    pub fn logs(&self) -> String {
        let mut out = String::new();
        for d in &self.daemons {
            let text = std::fs::read_to_string(&d.log).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(40).collect();
            let _ = writeln!(out, "--- {} (last lines) ---", d.name);
            for l in tail.iter().rev() {
                out.push_str(l);
                out.push('\n');
            }
        }
        out
    }

    pub fn observer(&self) -> Observer {
        Observer::new(&self.ipc())
    }

    /// Starts `vs-fake-hses --bind 127.0.0.1:0 <extra…>` as daemon `name` (killed on drop like
    /// the others, stderr in its log) and returns the address it printed (`listening on ADDR`).
    pub fn spawn_fake_hses(&mut self, name: &str, extra: &[&str]) -> std::net::SocketAddr {
        use std::io::BufRead;
        let log = self.dir.join(format!("{name}.log"));
        let file = std::fs::File::create(&log).expect("creating log");
        let mut child = Command::new(bin_dir().join("vs-fake-hses"))
            .args(["--bind", "127.0.0.1:0"])
            .args(extra)
            .env("RUST_LOG", test_log())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(file)
            .spawn()
            .unwrap_or_else(|e| panic!("spawning vs-fake-hses: {e}"));
        let stdout = child.stdout.take().expect("piped stdout");
        self.daemons.push(Daemon::from_child(name, child, &log));
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            // Drained until the fake exits, so it never writes into a closed pipe.
            for line in std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
            {
                if line.starts_with("listening on ") {
                    tx.send(line).ok();
                }
            }
        });
        let line = rx
            .recv_timeout(Duration::from_secs(10))
            .unwrap_or_else(|e| panic!("vs-fake-hses printed no address ({e})\n{}", self.logs()));
        line.strip_prefix("listening on ")
            .and_then(|a| a.trim().parse().ok())
            .unwrap_or_else(|| panic!("vs-fake-hses: unexpected first line {line:?}"))
    }
}

impl Drop for System {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("{}", self.logs());
        }
        for d in &mut self.daemons {
            d.kill();
        }
        // Shared-memory objects are named after the prefix; killed daemons leave some behind.
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(&self.prefix) {
                    std::fs::remove_file(e.path()).ok();
                }
            }
        }
        // VSERVO_TESTS_KEEP=1 keeps configs and full logs for a post-mortem.
        if std::env::var_os("VSERVO_TESTS_KEEP").is_none() {
            std::fs::remove_dir_all(&self.dir).ok();
        } else {
            eprintln!("kept {}", self.dir.display());
        }
    }
}

/// Watches RobotState and ControllerStatus of a system.
///
/// Besides the newest message of each stream it keeps, from the daemons' own stamps, when the
/// current motion state and controller state began: the stamp of the first message of the run
/// of messages with that state. Latencies measured from it are the daemons' (what a fault
/// bound is about), not this observer's polling delay on a loaded machine; the streams' queues
/// (16 states, 64 statuses) keep every message of a poll interval.
pub struct Observer {
    _node: ipc::Node,
    states: Receiver<RobotState>,
    status: Receiver<ControllerStatus>,
    pub robot: Option<RobotState>,
    pub controller: Option<ControllerStatus>,
    robot_since_ns: u64,
    controller_since_ns: u64,
}

impl Observer {
    fn new(settings: &IpcSettings) -> Self {
        let node = ipc::open_node("vs-test-observer", settings).expect("observer node");
        let states = Receiver::open(&node, services::ROBOT_STATE).expect("robot state stream");
        let status = Receiver::open(&node, services::CONTROLLER_STATUS).expect("status stream");
        Self {
            _node: node,
            states,
            status,
            robot: None,
            controller: None,
            robot_since_ns: 0,
            controller_since_ns: 0,
        }
    }

    /// Drains both streams, in order, into `robot` / `controller` and the state-change stamps.
    pub fn poll(&mut self) {
        let (robot, since) = (&mut self.robot, &mut self.robot_since_ns);
        let _ = self.states.drain(|s| {
            if robot.is_none_or(|r| r.motion_state() != s.motion_state()) {
                *since = s.header.stamp_ns;
            }
            *robot = Some(*s);
        });
        let (controller, since) = (&mut self.controller, &mut self.controller_since_ns);
        let _ = self.status.drain(|s| {
            if controller.is_none_or(|c| c.state() != s.state()) {
                *since = s.header.stamp_ns;
            }
            *controller = Some(*s);
        });
    }

    /// The robot stamp (ns) of the first RobotState in the current motion state.
    pub fn robot_state_since_ns(&self) -> u64 {
        self.robot_since_ns
    }

    /// The controller stamp (ns) of the first ControllerStatus in the current state.
    pub fn controller_state_since_ns(&self) -> u64 {
        self.controller_since_ns
    }

    /// Polls until `pred` holds or `timeout` passes; returns whether it held.
    pub fn wait_for(&mut self, timeout: Duration, mut pred: impl FnMut(&Self) -> bool) -> bool {
        let t0 = Instant::now();
        loop {
            self.poll();
            if pred(self) {
                return true;
            }
            if t0.elapsed() > timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    pub fn controller_state(&self) -> Option<ControllerState> {
        self.controller.and_then(|c| c.state())
    }

    pub fn robot_motion(&self) -> Option<MotionState> {
        self.robot.and_then(|r| r.motion_state())
    }

    /// The end-effector position (m), if a RobotState arrived.
    pub fn robot_position(&self) -> Option<[f64; 3]> {
        self.robot.map(|r| r.translation_m)
    }
}

/// The daemons' log level: `VSERVO_TEST_LOG`, else `info`.
fn test_log() -> String {
    std::env::var("VSERVO_TEST_LOG").unwrap_or_else(|_| "info".into())
}

/// The scenario's desired end-effector position (m), see config/robot.toml.
pub const DESIRED_EE_M: [f64; 3] = [0.568029, 0.020696, 0.548604];

impl Observer {
    /// Waits up to `timeout` for the robot to hold; then its distance (m) from
    /// [`DESIRED_EE_M`] (`None`: it did not hold).
    pub fn held_distance_from_desired(&mut self, timeout: Duration) -> Option<f64> {
        self.wait_for(timeout, |o| o.robot_motion() == Some(MotionState::Holding))
            .then(|| self.robot_position().map(|p| distance(p, DESIRED_EE_M)))
            .flatten()
    }
}

/// Euclidean distance between two positions.
pub fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// `vs-robot reset --config <robot> --reason <reason> <extra…>` against the running daemon
/// (its IPC from the config, not the environment): its exit code and output.
pub fn vs_robot_reset(robot: &Path, reason: &str, extra: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(bin_dir().join("vs-robot"))
        .args(["reset", "--config"])
        .arg(robot)
        .args(["--reason", reason])
        .args(extra)
        .env_remove("VSERVO_IPC_PREFIX")
        .env_remove("VSERVO_IPC_ROOT")
        .env_remove("STATE_DIRECTORY")
        .output()
        .expect("running vs-robot reset");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.code(), text)
}
