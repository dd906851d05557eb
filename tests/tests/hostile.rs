//! Hostile input: malformed frames injected into the feature stream, bad configuration files,
//! and a second command publisher. Every test runs its own isolated iceoryx2 system.
//!
//! The test itself plays the camera: it is a publisher on the feature service of the test's
//! system (no vs-camera runs, so the service's two publisher slots are free).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::{Duration, Instant};

use ipc_types::ipc::{self, Receiver, Sender, monotonic_ns};
use ipc_types::{
    ControllerState, ControllerStatus, FeatureFrame, Header, MotionState, PoseCommand, services,
};
use vservo_tests::{Observer, System, base_config, set};

/// A view near Table I (error ≈ 0.09 > the 0.02 threshold): the controller keeps servoing.
const VIEW: [[f64; 2]; 4] = [[-0.25, -0.13], [0.24, -0.14], [0.24, 0.16], [-0.24, 0.17]];

/// Hostile frames carry frame_seq ≥ this, so a command answering one is recognisable.
const HOSTILE_FRAME_SEQ: u64 = 1_000_000;

/// The test's stand-in camera.
struct StubCamera {
    _node: ipc::Node,
    out: Sender<FeatureFrame>,
    session: u64,
    seq: u64,
    last_valid_seq: u64,
    last_valid_stamp: u64,
}

impl StubCamera {
    fn new(sys: &System) -> Self {
        let node = ipc::open_node("vs-test-stubcam", &sys.ipc()).expect("stub node");
        let out = Sender::open(&node, services::FEATURES).expect("feature publisher");
        Self {
            _node: node,
            out,
            session: monotonic_ns(),
            seq: 0,
            last_valid_seq: 0,
            last_valid_stamp: 0,
        }
    }

    /// A valid frame with the next seq and a fresh stamp.
    fn next(&mut self, robot_state_seq: u64) -> FeatureFrame {
        self.seq += 1;
        let now = monotonic_ns();
        let mut f = FeatureFrame {
            header: Header {
                seq: self.seq,
                stamp_ns: now,
            },
            session_ns: self.session,
            frame_seq: self.seq,
            robot_state_seq,
            capture_ns: now,
            detect_ns: now,
            publish_ns: now,
            ..Default::default()
        };
        f.set_valid_points(VIEW.map(|p| (p, [800.0 + 1900.0 * p[0], 600.0 + 1900.0 * p[1]])));
        f
    }

    fn send(&mut self, f: &FeatureFrame) {
        if f.frame_seq < HOSTILE_FRAME_SEQ {
            self.last_valid_seq = f.header.seq;
            self.last_valid_stamp = f.header.stamp_ns;
        }
        self.out.send(f).expect("publishing a frame");
    }

    /// The kinds of hostile frame, each with the counter it must increment.
    fn hostile(&mut self, kind: usize, state_seq: u64) -> (FeatureFrame, &'static str) {
        let mut f = self.next(state_seq);
        f.frame_seq = HOSTILE_FRAME_SEQ + f.header.seq;
        let reason = match kind % 8 {
            0 => {
                f.normalized[2][0] = f64::NAN;
                "non_finite"
            }
            1 => {
                f.pixels[1][1] = f64::INFINITY;
                "non_finite"
            }
            2 => {
                f.normalized[0][1] = 1e300;
                "out_of_range"
            }
            3 => {
                f.point_count = 200;
                "malformed"
            }
            4 => {
                f.normalized[3] = f.normalized[1];
                "duplicate"
            }
            5 => {
                // A new seq, but a stamp before the last valid frame's. (Not before the last
                // frame's: the controller judges a frame against the frames it accepted, and
                // a frame stamped between the last valid one and a rejected one is valid.)
                f.header.stamp_ns = self.last_valid_stamp.saturating_sub(1_000_000);
                f.capture_ns = f.header.stamp_ns;
                "stamp"
            }
            6 => {
                // The last valid frame's seq again (a replay), with a fresh stamp.
                f.header.seq = self.last_valid_seq;
                "sequence"
            }
            _ => {
                f.pixels[0][0] = -1e12;
                "out_of_range"
            }
        };
        (f, reason)
    }
}

fn counter(s: &ControllerStatus, reason: &str) -> u32 {
    match reason {
        "non_finite" => s.rejected_non_finite,
        "out_of_range" => s.rejected_out_of_range,
        "malformed" => s.rejected_malformed,
        "duplicate" => s.rejected_duplicate,
        "stamp" => s.rejected_stamp,
        "sequence" => s.rejected_sequence,
        _ => panic!("unknown reason {reason}"),
    }
}

/// Every command the controller sent so far.
fn drain_commands(rx: &Receiver<PoseCommand>, into: &mut Vec<PoseCommand>) {
    rx.drain(|c| into.push(*c)).expect("draining commands");
}

/// The hostile-frame rig: a robot and a stream-mode controller (constant depth, a small gain so
/// the robot stays near its start, a long cycle time), the test as their camera, and a tap on
/// the command stream (opened before the controller starts: the service keeps no history).
struct StubRig {
    // Dropped in this order: the system (which removes its directory) last.
    cmd_rx: Receiver<PoseCommand>,
    _tap_node: ipc::Node,
    cam: StubCamera,
    obs: Observer,
    sys: System,
}

impl StubRig {
    /// Starts the rig and sends valid frames until the controller has stepped twice on them.
    fn servoing(name: &str) -> Self {
        let mut sys = System::new(name);
        let robot = sys.config("robot.toml", base_config("robot.toml"));
        let mut ctl = base_config("controller.toml");
        set(&mut ctl, "", "mode", "stream");
        set(
            &mut ctl,
            "",
            "depth",
            toml::Table::from_iter([("constant_m".to_owned(), 0.6.into())]),
        );
        set(&mut ctl, "law", "lambda", 0.02);
        set(&mut ctl, "timing", "cycle_time_ms", 5000.0);
        let ctl = sys.config("controller.toml", ctl);
        let obs = sys.observer();
        let tap_node = ipc::open_node("vs-test-cmdtap", &sys.ipc()).expect("tap node");
        let cmd_rx = Receiver::<PoseCommand>::open(&tap_node, services::COMMAND).expect("tap");
        let cam = StubCamera::new(&sys);
        sys.spawn("robot", "vs-robot", &robot, &[]);
        sys.spawn("controller", "vs-controller", &ctl, &[]);
        let mut rig = Self {
            cmd_rx,
            _tap_node: tap_node,
            cam,
            obs,
            sys,
        };
        let t0 = Instant::now();
        while rig.obs.controller.is_none_or(|c| c.step < 2) {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "no servoing on valid frames\n{}",
                rig.sys.logs()
            );
            rig.send_valid();
            std::thread::sleep(Duration::from_millis(50));
        }
        rig
    }

    /// The robot's newest state seq (what a frame captured now follows).
    fn state_seq(&mut self) -> u64 {
        self.obs.poll();
        self.obs.robot.map_or(0, |r| r.header.seq)
    }

    /// The next valid frame of the stub camera, sent; returns its frame_seq.
    fn send_valid(&mut self) -> u64 {
        let state_seq = self.state_seq();
        let f = self.cam.next(state_seq);
        self.cam.send(&f);
        f.frame_seq
    }
}

#[test]
fn hostile_frames_are_rejected_by_reason_and_persistent_ones_hold() {
    // (Bindings drop in reverse: the system last.)
    let StubRig {
        sys,
        mut obs,
        mut cam,
        _tap_node,
        cmd_rx,
    } = StubRig::servoing("hostile");
    let mut commands = Vec::new();

    // Each hostile kind once, between valid frames: rejected and counted by its reason.
    for kind in 0..8 {
        obs.poll();
        let before = obs.controller.expect("status");
        let state_seq = obs.robot.map_or(0, |r| r.header.seq);
        let (f, reason) = cam.hostile(kind, state_seq);
        cam.send(&f);
        let counted = obs.wait_for(Duration::from_secs(2), |o| {
            o.controller
                .is_some_and(|c| counter(&c, reason) == counter(&before, reason) + 1)
        });
        assert!(
            counted,
            "kind {kind}: `{reason}` not counted\n{}",
            sys.logs()
        );
        let valid = cam.next(state_seq);
        cam.send(&valid);
        std::thread::sleep(Duration::from_millis(30));
    }
    obs.poll();
    let s = obs.controller.expect("status");
    assert_eq!(s.rejected_non_finite, 2, "{s:?}");
    assert_eq!(s.rejected_out_of_range, 2, "{s:?}");
    assert_eq!(
        (
            s.rejected_malformed,
            s.rejected_duplicate,
            s.rejected_stamp,
            s.rejected_sequence
        ),
        (1, 1, 1, 1),
        "{s:?}"
    );
    assert_eq!(s.state(), Some(ControllerState::Servoing));
    assert_eq!(s.holds, 0);

    // Only hostile frames from now on: no valid frame within the feature deadline → hold.
    let hostile_from = Instant::now();
    let hostile_from_ns = monotonic_ns();
    let mut kind = 0;
    let mut held_after = None;
    while hostile_from.elapsed() < Duration::from_millis(1500) {
        obs.poll();
        let state_seq = obs.robot.map_or(0, |r| r.header.seq);
        let (f, _) = cam.hostile(kind, state_seq);
        kind += 1;
        cam.send(&f);
        if held_after.is_none() && obs.controller_state() == Some(ControllerState::Holding) {
            // By the controller's stamp of its first Holding status, not this loop's clock.
            let since = obs.controller_state_since_ns();
            held_after = Some(Duration::from_nanos(since.saturating_sub(hostile_from_ns)));
        }
        std::thread::sleep(Duration::from_millis(40));
    }
    let held_after = held_after.expect("the controller did not hold on persistent hostile input");
    // feature_deadline_ms = 500, plus the status tick.
    assert!(
        held_after < Duration::from_millis(900),
        "held after {held_after:?}"
    );
    sys.wait_until(
        &mut obs,
        Duration::from_secs(2),
        "the robot did not hold",
        |o| o.robot_motion() == Some(MotionState::Holding),
    );
    obs.poll();
    let s = obs.controller.expect("status");
    assert_eq!(s.state(), Some(ControllerState::Holding));
    assert_eq!(s.holds, 1, "{s:?}");
    drain_commands(&cmd_rx, &mut commands);
    assert!(
        commands.iter().any(ipc_types::PoseCommand::is_hold),
        "no hold command"
    );
    assert!(
        commands.iter().all(|c| c.frame_seq < HOSTILE_FRAME_SEQ),
        "a command answered a hostile frame"
    );
    let first_hold = commands
        .iter()
        .position(ipc_types::PoseCommand::is_hold)
        .expect("hold");
    assert!(
        commands[first_hold..]
            .iter()
            .all(ipc_types::PoseCommand::is_hold),
        "a motion command after the hold, on hostile input only"
    );
}

#[test]
fn a_second_command_publisher_is_refused() {
    let mut sys = System::new("secondpub");
    let mut obs = sys.start_robot_and_controller();
    // The same configuration as the running controller's.
    let ctl = sys.dir.join("controller.toml");
    // A second controller: refused the command stream, exit 1, and says why.
    sys.spawn("controller2", "vs-controller", &ctl, &[]);
    let second = sys.wait_exit("controller2", Duration::from_secs(5));
    assert!(
        second.is_some_and(|s| s.code() == Some(1)),
        "second controller: {second:?}"
    );
    let log = std::fs::read_to_string(sys.dir.join("controller2.log")).unwrap_or_default();
    assert!(log.contains("another controller"), "{log}");
    // Any other process: no publisher either.
    let node = ipc::open_node("vs-test-intruder", &sys.ipc()).expect("node");
    assert!(Sender::<PoseCommand>::open(&node, services::COMMAND).is_err());
    // The first controller is unaffected and the robot executed nothing it did not send.
    obs.poll();
    assert_eq!(obs.controller_state(), Some(ControllerState::Idle));
    assert_eq!(obs.robot.expect("robot state").executed, 0);
}

/// Runs `bin run --config path`; returns the exit code and stderr.
fn run_config(bin: &str, path: &std::path::Path) -> (Option<i32>, String) {
    let out = std::process::Command::new(vservo_tests::bin_dir().join(bin))
        .args(["run", "--config"])
        .arg(path)
        .env_remove("VSERVO_IPC_PREFIX")
        .env_remove("VSERVO_IPC_ROOT")
        .output()
        .expect("running daemon");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn scaled(m: &toml::Value, f: f64) -> toml::Value {
    let rows = m.as_array().expect("matrix rows");
    toml::Value::Array(
        rows.iter()
            .map(|r| {
                toml::Value::Array(
                    r.as_array()
                        .expect("row")
                        .iter()
                        .map(|v| toml::Value::Float(v.as_float().expect("number") * f))
                        .collect(),
                )
            })
            .collect(),
    )
}

#[test]
fn bad_configs_of_every_daemon_exit_2_naming_the_key() {
    let sys = System::new("badcfgall");
    // (daemon, base file, case, section, key, value, what the message must name)
    let mut cases: Vec<(&str, std::path::PathBuf, String)> = Vec::new();
    let mut add =
        |bin: &'static str, base: &str, case: &str, edit: &dyn Fn(&mut toml::Table), key: &str| {
            let mut t = base_config(base);
            edit(&mut t);
            let path = sys.config(&format!("{bin}-{case}.toml"), t);
            cases.push((bin, path, key.to_owned()));
        };
    // Unknown keys (a typo in a section).
    add(
        "vs-controller",
        "controller.toml",
        "unknown",
        &|t| set(t, "law", "lamda", 0.5),
        "lamda",
    );
    add(
        "vs-robot",
        "robot.toml",
        "unknown",
        &|t| set(t, "limits", "max_step_mm", 1.0),
        "max_step_mm",
    );
    add(
        "vs-camera",
        "camera.toml",
        "unknown",
        &|t| set(t, "trigger", "fps", 14.0),
        "fps",
    );
    // Out-of-range values.
    add(
        "vs-controller",
        "controller.toml",
        "range",
        &|t| set(t, "law", "lambda", 3.0),
        "law.lambda",
    );
    add(
        "vs-robot",
        "robot.toml",
        "range",
        &|t| set(t, "state", "rate_hz", 5000.0),
        "state.rate_hz",
    );
    add(
        "vs-camera",
        "camera.toml",
        "range",
        &|t| set(t, "trigger", "frame_rate_hz", -1.0),
        "trigger.frame_rate_hz",
    );
    // Hand-eye matrices beyond the orthonormality tolerance (scaled by 1.2: distance ≈ 0.35).
    add(
        "vs-robot",
        "robot.toml",
        "handeye",
        &|t| {
            let m = scaled(&t["hand_eye"]["rotation"], 1.2);
            set(t, "hand_eye", "rotation", m);
        },
        "hand_eye.rotation",
    );
    add(
        "vs-camera",
        "camera.toml",
        "handeye",
        &|t| {
            let m = scaled(&t["sim_points"]["hand_eye"]["rotation"], 1.2);
            t["sim_points"]["hand_eye"]
                .as_table_mut()
                .expect("[sim_points.hand_eye]")
                .insert("rotation".into(), m);
        },
        "sim_points.hand_eye.rotation",
    );
    // The controller has no hand-eye matrix; its geometric check is the desired pattern
    // (three collinear points).
    add(
        "vs-controller",
        "controller.toml",
        "geometry",
        &|t| {
            let pts = toml::Value::try_from([[-0.3, -0.2], [0.0, 0.0], [0.3, 0.2], [-0.3, 0.2]])
                .expect("points");
            set(t, "", "desired_features", pts);
        },
        "desired_features",
    );
    // The robot's [safety] envelope: every key required, the hand-eye lever bounded, a box
    // that is one.
    add(
        "vs-robot",
        "robot.toml",
        "safetymissing",
        &|t| {
            t["safety"]
                .as_table_mut()
                .expect("[safety]")
                .remove("max_command_age_ms");
        },
        "max_command_age_ms",
    );
    add(
        "vs-robot",
        "robot.toml",
        "lever",
        &|t| {
            let v = toml::Value::try_from([0.0, 0.0, 5000.0]).expect("vector");
            set(t, "hand_eye", "translation_mm", v);
        },
        "hand_eye.translation_mm",
    );
    add(
        "vs-robot",
        "robot.toml",
        "box",
        &|t| {
            let v = toml::Value::try_from([1200.0, -600.0, 200.0]).expect("vector");
            set(t, "safety", "workspace_max_mm", v);
        },
        "safety.workspace_max_mm",
    );
    // An HSES driver faster than the envelope's speed bound (robot-hses.toml: 250 mm/s).
    add(
        "vs-robot",
        "robot-hses.toml",
        "speed",
        &|t| set(t, "hses", "translation_speed_mm_s", 400.0),
        "hses.translation_speed_mm_s",
    );
    // Missing files: the message names the file.
    for bin in ["vs-controller", "vs-robot", "vs-camera"] {
        let path = sys.dir.join(format!("{bin}-missing.toml"));
        let key = path.display().to_string();
        cases.push((bin, path, key));
    }
    assert_eq!(cases.len(), 16);
    for (bin, path, key) in &cases {
        let (code, err) = run_config(bin, path);
        assert_eq!(code, Some(2), "{bin} {}: {err}", path.display());
        assert!(
            err.contains(key.as_str()) && err.contains(path.to_str().expect("utf-8 path")),
            "{bin} {}: the message must name `{key}` and the file: {err}",
            path.display()
        );
    }
}

/// Issue 14: the controller stored a frame's seq and stamp before checking its points, so one
/// NaN frame numbered u64::MAX (or stamped u64::MAX) made it refuse every later frame of the
/// real camera; and a forged frame with valid points and an honest stamp, numbered u64::MAX
/// or of a newer camera session, was accepted and ended the real camera's numbering the same
/// way. A rejected frame now changes nothing but its rejection counter, a seq may jump only as
/// far as a camera can have published since the last accepted frame, and a newer session is
/// taken only once the current one has been silent for the feature deadline.
#[test]
fn a_hostile_frame_numbered_u64_max_does_not_lock_the_camera_out() {
    let mut rig = StubRig::servoing("hostilemax");
    rig.obs.poll();
    let before = rig.obs.controller.expect("status");
    // Published directly (the stub's own bookkeeping must not see them), numbered u64::MAX: a
    // NaN point with a plausible stamp (refused for the jump), the same stamped u64::MAX
    // (refused as from the future), and valid points with a plausible stamp (the forgery: only
    // the jump gives it away); and valid points numbered 1 in a camera session started now
    // (refused: the real camera's session still sends).
    let forged: [(bool, bool, bool, &str); 4] = [
        (true, false, false, "sequence"),
        (true, true, false, "stamp"),
        (false, false, false, "sequence"),
        (false, false, true, "sequence"),
    ];
    for (nan, stamped_max, new_session, reason) in forged {
        let state_seq = rig.state_seq();
        let mut f = rig.cam.next(state_seq);
        f.frame_seq = HOSTILE_FRAME_SEQ + f.header.seq;
        f.header.seq = u64::MAX;
        if new_session {
            f.session_ns = monotonic_ns();
            f.header.seq = 1;
        }
        if nan {
            f.normalized[2][0] = f64::NAN;
        }
        if stamped_max {
            f.header.stamp_ns = u64::MAX;
            f.capture_ns = u64::MAX;
        }
        let was = rig.obs.controller.map_or(0, |c| counter(&c, reason));
        rig.cam.out.send(&f).expect("publishing a frame");
        let counted = rig.obs.wait_for(Duration::from_secs(2), |o| {
            o.controller.is_some_and(|c| counter(&c, reason) == was + 1)
        });
        assert!(
            counted,
            "forged frame (nan {nan}, stamp max {stamped_max}) not counted as `{reason}`\n{}",
            rig.sys.logs()
        );
    }
    // 20 valid frames of the real camera, numbered on from where it was: all accepted, and the
    // controller keeps servoing on them.
    let mut last = 0;
    for _ in 0..20 {
        last = rig.send_valid();
        std::thread::sleep(Duration::from_millis(40));
    }
    rig.sys.wait_until(
        &mut rig.obs,
        Duration::from_secs(2),
        "the last valid frame was not used",
        |o| o.controller.is_some_and(|c| c.frame_seq == last),
    );
    let s = rig.obs.controller.expect("status");
    assert_eq!(
        (s.rejected_non_finite, s.rejected_stamp, s.rejected_sequence),
        (
            before.rejected_non_finite,
            before.rejected_stamp + 1,
            before.rejected_sequence + 3
        ),
        "{s:?}"
    );
    assert_eq!(s.state(), Some(ControllerState::Servoing), "{s:?}");
    assert_eq!(s.holds, 0, "{s:?}");
    assert!(
        s.step >= before.step + 10,
        "{} steps on 20 frames",
        s.step - before.step
    );
    let mut commands = Vec::new();
    drain_commands(&rig.cmd_rx, &mut commands);
    assert!(
        commands.iter().all(|c| c.frame_seq < HOSTILE_FRAME_SEQ),
        "a command answered a forged frame"
    );
}
