//! `vs-robot jog` (and the `[hses]` checks of `vs-robot run`) as processes, against
//! `vs-fake-hses` processes. Every datagram vs-robot sends goes through a counting UDP relay in
//! front of the fake, so "nothing was sent" and "exactly one 0x8A" are observed on the wire.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

mod support;

use std::io::Read;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Vector3};
use robot_adapter::hses::Request;
use robot_adapter::hses::codec::command;
use servo::Increment;
use servo::handeye::HandEye;
use support::{Fake, spawn_piped};

const VS_ROBOT: &str = env!("CARGO_BIN_EXE_vs-robot");

fn shipped_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/robot.toml")
}

/// Forwards datagrams between vs-robot and a fake, recording the command of every request.
struct Relay {
    addr: SocketAddr,
    requests: Arc<Mutex<Vec<u16>>>,
    stop: Arc<AtomicBool>,
    /// Receive timeouts of the request side: each one means its queue was empty.
    idle: Arc<AtomicU64>,
    threads: Vec<JoinHandle<()>>,
}

impl Relay {
    fn new(to: SocketAddr) -> Relay {
        let front = UdpSocket::bind("127.0.0.1:0").expect("relay front");
        let back = UdpSocket::bind("127.0.0.1:0").expect("relay back");
        back.connect(to).expect("relay connect");
        for s in [&front, &back] {
            s.set_read_timeout(Some(Duration::from_millis(10)))
                .expect("timeout");
        }
        let addr = front.local_addr().expect("relay address");
        let requests = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let peer: Arc<Mutex<Option<SocketAddr>>> = Arc::new(Mutex::new(None));
        let (f2, b2) = (
            front.try_clone().expect("clone"),
            back.try_clone().expect("clone"),
        );
        let idle = Arc::new(AtomicU64::new(0));
        let (r, s1, p1, i1) = (requests.clone(), stop.clone(), peer.clone(), idle.clone());
        let up = std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while !s1.load(Ordering::Relaxed) {
                if let Ok((n, from)) = front.recv_from(&mut buf) {
                    let d = &buf[..n];
                    r.lock()
                        .unwrap()
                        .push(Request::decode(d).map_or(0, |q| q.command));
                    *p1.lock().unwrap() = Some(from);
                    back.send(d).ok();
                } else {
                    i1.fetch_add(1, Ordering::Relaxed);
                }
            }
        });
        let s2 = stop.clone();
        let down = std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while !s2.load(Ordering::Relaxed) {
                if let Ok(n) = b2.recv(&mut buf) {
                    let to = *peer.lock().unwrap();
                    if let Some(to) = to {
                        f2.send_to(&buf[..n], to).ok();
                    }
                }
            }
        });
        Relay {
            addr,
            requests,
            stop,
            idle,
            threads: vec![up, down],
        }
    }

    /// The commands of all requests sent so far (call once the client has exited): waits until
    /// the relay has found its request queue empty twice since the call, however slowly its
    /// thread runs on a loaded machine.
    fn requests(&self) -> Vec<u16> {
        let seen = self.idle.load(Ordering::Relaxed);
        let t0 = Instant::now();
        while self.idle.load(Ordering::Relaxed) < seen + 2 {
            assert!(t0.elapsed() < Duration::from_secs(10), "the relay stopped");
            std::thread::sleep(Duration::from_millis(1));
        }
        self.requests.lock().unwrap().clone()
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            t.join().ok();
        }
    }
}

/// Runs a process to completion within `timeout` (killed and failed otherwise).
fn run(cmd: &mut Command, timeout: Duration) -> Output {
    let mut child = spawn_piped(cmd, Stdio::piped(), "vs-robot");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("try_wait") {
            break s;
        }
        if t0.elapsed() > timeout {
            child.kill().ok();
            child.wait().ok();
            panic!("{cmd:?} did not finish within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let (mut stdout, mut stderr) = (Vec::new(), Vec::new());
    if let Some(mut o) = child.stdout.take() {
        o.read_to_end(&mut stdout).ok();
    }
    if let Some(mut e) = child.stderr.take() {
        e.read_to_end(&mut stderr).ok();
    }
    Output {
        status,
        stdout,
        stderr,
    }
}

fn jog(driver_args: &[&str], increment: &[&str]) -> Output {
    run(
        Command::new(VS_ROBOT)
            .arg("jog")
            .arg("--config")
            .arg(shipped_config())
            .args(driver_args)
            .arg("--camera-increment")
            .args(increment),
        Duration::from_secs(30),
    )
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// The `[hand_eye]` of the shipped robot.toml, as vs-robot builds it.
fn shipped_hand_eye() -> HandEye {
    let text = std::fs::read_to_string(shipped_config()).expect("robot.toml");
    let t: toml::Table = toml::from_str(&text).expect("robot.toml parses");
    let he = t["hand_eye"].as_table().expect("[hand_eye]");
    let num = |v: &toml::Value| v.as_float().expect("number");
    let rows = he["rotation"].as_array().expect("rotation");
    let mut r = [[0.0; 3]; 3];
    for (i, row) in rows.iter().enumerate() {
        for (j, v) in row.as_array().expect("row").iter().enumerate() {
            r[i][j] = num(v);
        }
    }
    let tr = he["translation_mm"].as_array().expect("translation_mm");
    let tm = [num(&tr[0]) * 1e-3, num(&tr[1]) * 1e-3, num(&tr[2]) * 1e-3];
    HandEye::from_matrix(r, tm, num(&he["orthonormal_tolerance"])).expect("hand-eye")
}

#[test]
fn jog_within_limits_sends_one_move_and_the_fake_moves_as_eq16_predicts() {
    let fake = Fake::spawn(&[]);
    let relay = Relay::new(fake.addr);
    let start = fake.client().read_cartesian_position().expect("position");
    let address = relay.addr.to_string();
    let out = jog(
        &["--driver", "hses", "--address", &address],
        &["3", "-2", "1", "0.5", "-0.5", "1"],
    );
    let stdout = text(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "stdout: {stdout}\nstderr: {}",
        text(&out.stderr)
    );
    for key in ["start pose:", "end pose:", "expected pose:", "driver: hses"] {
        assert!(stdout.contains(key), "{key} missing in {stdout}");
    }
    let sent = relay.requests();
    let moves = sent
        .iter()
        .filter(|&&c| c == command::MOVE_CARTESIAN)
        .count();
    assert_eq!(moves, 1, "requests {sent:x?}");
    assert!(!sent.contains(&0), "undecodable request in {sent:x?}");

    // The fake's pose, read directly: start · T_e (eq 16) within the wire resolution.
    let mut client = fake.client();
    let end = client.read_cartesian_position().expect("position");
    assert_ne!(end.units, start.units, "the fake did not move");
    let inc = Increment::new(
        Vector3::new(3.0, -2.0, 1.0) * 1e-3,
        Vector3::new(0.5, -0.5, 1.0).map(f64::to_radians),
    );
    let expected: Isometry3<f64> =
        start.to_isometry() * shipped_hand_eye().end_effector_motion(&inc);
    let got = end.to_isometry();
    let dt = (got.translation.vector - expected.translation.vector).norm();
    let dr = got.rotation.angle_to(&expected.rotation);
    assert!(dt < 1e-5, "end pose {dt} m from eq 16's");
    assert!(dr < 1e-5, "end orientation {dr} rad from eq 16's");
    // jog deactivates at the end: servo off, nothing running.
    let st = client.read_status().expect("status");
    assert!(!st.servo_on && !st.running, "{st:?}");
}

#[test]
fn jog_beyond_limits_exits_2_naming_the_axis_and_sends_nothing() {
    let fake = Fake::spawn(&["--servo-on"]);
    let relay = Relay::new(fake.addr);
    let mut client = fake.client();
    let before = (
        client.read_cartesian_position().expect("position").units,
        client.read_status().expect("status"),
    );
    let address = relay.addr.to_string();
    let cases: [(&[&str], &str); 4] = [
        (&["0", "0", "0", "0", "-6", "0"], "RY = -6.0000 deg"),
        (&["250", "0", "0", "0", "0", "0"], "TX = 250.0000 mm"),
        (&["0", "0", "-200.5", "0", "0", "0"], "TZ = -200.5000 mm"),
        (&["0", "0", "0", "0", "0", "nan"], "RZ is not finite"),
    ];
    for (increment, message) in cases {
        let out = jog(&["--driver", "hses", "--address", &address], increment);
        let stderr = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{increment:?}: {stderr}");
        assert!(
            stderr.contains(message) && stderr.contains("nothing was sent"),
            "{increment:?}: {stderr}"
        );
        assert!(
            out.stdout.is_empty(),
            "{increment:?}: {}",
            text(&out.stdout)
        );
    }
    // Not a single datagram (not even a status read) reached the relay.
    assert_eq!(relay.requests(), Vec::<u16>::new());
    let after = (
        client.read_cartesian_position().expect("position").units,
        client.read_status().expect("status"),
    );
    assert_eq!(before, after);
}

#[test]
fn jog_refuses_a_camera_increment_whose_flange_motion_breaks_the_envelope() {
    // 200 mm and 5 deg on every camera axis is within [limits], but the flange would move
    // about 350 mm (eq 16): beyond safety.max_step_translation_mm = 200.
    let fake = Fake::spawn(&["--servo-on"]);
    let relay = Relay::new(fake.addr);
    let mut client = fake.client();
    let before = client.read_cartesian_position().expect("position").units;
    let address = relay.addr.to_string();
    let out = jog(
        &["--driver", "hses", "--address", &address],
        &["200", "200", "200", "5", "5", "5"],
    );
    let stderr = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("safety envelope") && stderr.contains("nothing was sent"),
        "{stderr}"
    );
    let sent = relay.requests();
    assert!(
        !sent.contains(&command::MOVE_CARTESIAN),
        "a move reached the robot: {sent:x?}"
    );
    assert_eq!(
        client.read_cartesian_position().expect("position").units,
        before
    );
    // The sim driver: refused the same way.
    let out = jog(&[], &["200", "200", "200", "5", "5", "5"]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
}

#[test]
fn ctrl_c_during_a_jog_holds_the_robot_and_exits_1() {
    let fake = Fake::spawn(&["--servo-on"]);
    let mut client = fake.client();
    let before = client.read_cartesian_position().expect("position").units;
    let address = fake.addr.to_string();
    // 150 mm along the camera's z axis at the driver's default 100 mm/s: 1.5 s of motion.
    let mut child = spawn_piped(
        Command::new(VS_ROBOT)
            .arg("jog")
            .arg("--config")
            .arg(shipped_config())
            .args(["--driver", "hses", "--address", &address])
            .arg("--camera-increment")
            .args(["0", "0", "150", "0", "0", "0"]),
        Stdio::piped(),
        "vs-robot jog",
    );
    // Once the fake reports motion, interrupt.
    let t0 = Instant::now();
    while !client.read_status().expect("status").running {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the jog never moved"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc_kill(i32::try_from(child.id()).expect("pid"), 2) };
    let status = loop {
        if let Some(s) = child.try_wait().expect("try_wait") {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "jog did not exit on SIGINT"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let mut stderr = String::new();
    if let Some(mut e) = child.stderr.take() {
        e.read_to_string(&mut stderr).ok();
    }
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("interrupted"), "{stderr}");
    // Held part-way: short of the full move, and not moving any more.
    let a = client.read_cartesian_position().expect("position").units;
    std::thread::sleep(Duration::from_millis(300));
    let b = client.read_cartesian_position().expect("position").units;
    assert_eq!(a, b, "still moving after the hold");
    let moved_um = (0..3)
        .map(|i| (f64::from(a[i]) - f64::from(before[i])).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        moved_um > 0.0 && moved_um < 140_000.0,
        "moved {moved_um} µm of 150 mm"
    );
}

unsafe extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

#[test]
fn jog_with_the_sim_driver_and_bad_overrides() {
    let out = jog(&[], &["1", "0", "0", "0", "0", "0.5"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("driver: sim"));
    // --address only with hses; an unknown driver is refused by the command line.
    let out = jog(
        &["--address", "127.0.0.1:10040"],
        &["1", "0", "0", "0", "0", "0"],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("--address"));
    let out = jog(&["--driver", "ur"], &["1", "0", "0", "0", "0", "0"]);
    assert_eq!(out.status.code(), Some(2));
    // A controller that does not answer: runtime failure (exit 1), not a hang.
    let silent = UdpSocket::bind("127.0.0.1:0").expect("socket");
    let address = silent.local_addr().expect("address").to_string();
    let out = jog(
        &["--driver", "hses", "--address", &address],
        &["1", "0", "0", "0", "0", "0"],
    );
    assert_eq!(out.status.code(), Some(1), "{}", text(&out.stderr));
    assert!(
        text(&out.stderr).contains("configuring the driver"),
        "{}",
        text(&out.stderr)
    );
}

/// `vs-robot run` with a bad `[hses]` exits 2 naming `hses.<key>` and the range, before any
/// IPC or network activity.
#[test]
fn run_with_bad_hses_settings_exits_2_naming_the_key() {
    let base = std::fs::read_to_string(shipped_config()).expect("robot.toml");
    let base = base.replacen("driver = \"sim\"", "driver = \"hses\"", 1);
    assert!(base.contains("driver = \"hses\""));
    let cases = [
        ("", "hses.address"),
        ("[hses]\naddress = \"127.0.0.1:0\"\n", "hses.address"),
        (
            "[hses]\naddress = \"127.0.0.1:10040\"\ntimeout_ms = 0\n",
            "hses.timeout_ms",
        ),
        (
            "[hses]\naddress = \"127.0.0.1:10040\"\ntranslation_speed_mm_s = 600.0\n",
            "[0.1, 500]",
        ),
        (
            "[hses]\naddress = \"127.0.0.1:10040\"\nspeed = 1\n",
            "unknown field `speed`",
        ),
    ];
    let dir = std::env::temp_dir().join(format!("vs-robot-hses-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    for (i, (section, expected)) in cases.iter().enumerate() {
        let path = dir.join(format!("robot{i}.toml"));
        std::fs::write(&path, format!("{base}\n{section}")).expect("config");
        let out = run(
            Command::new(VS_ROBOT).arg("run").arg("--config").arg(&path),
            Duration::from_secs(10),
        );
        let stderr = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{section}: {stderr}");
        assert!(
            stderr.contains(expected) && stderr.contains(path.to_str().unwrap()),
            "{section}: {stderr}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
