//! Recording and replay: a controller re-run on a recording (vs-replay feeding it the recorded
//! FeatureFrames and RobotStates, no robot, no camera) sends bit-identical commands, also when
//! the recording comes from a machine that had been up far longer (stamps and sessions later
//! than this machine's now).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::{Path, PathBuf};
use std::time::Duration;

use ipc_types::PoseCommand;
use recorder::Recorded;
use vservo_tests::record::{ipc_args, start_recorder};
use vservo_tests::{System, base_config, robot_config, set};

fn controller_config(sys: &System, lambda: f64) -> PathBuf {
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "law", "lambda", lambda);
    set(&mut ctl, "", "mode", "step");
    // Decisions driven by the wall clock (a feature deadline, a stale frame) are not part of
    // a recording and cannot replay identically on a loaded machine: keep them out of reach in
    // both runs, so the commands depend on the recorded frames and states alone.
    set(&mut ctl, "timing", "feature_deadline_ms", 20_000.0);
    set(&mut ctl, "timing", "max_frame_age_ms", 20_000.0);
    set(&mut ctl, "timing", "robot_timeout_ms", 30_000.0);
    sys.config("controller.toml", ctl)
}

/// The shipped gain.
const LAMBDA: f64 = 0.6;

fn run_controller(sys: &mut System, name: &str, lambda: f64) {
    let ctl = controller_config(sys, lambda);
    sys.spawn(name, "vs-controller", &ctl, &[]);
}

fn wait_success(sys: &mut System, name: &str) {
    let s = sys.wait_exit(name, Duration::from_secs(25));
    assert!(
        s.is_some_and(|s| s.success()),
        "{name}: {s:?}\n{}",
        sys.logs()
    );
}

/// The recorded controller's commands, in order.
fn commands(path: &Path) -> Vec<PoseCommand> {
    let entries = recorder::read(path).expect("reading the recording");
    let cmds: Vec<PoseCommand> = entries
        .iter()
        .filter_map(|e| match e.msg {
            Recorded::Command(c) => Some(c),
            _ => None,
        })
        .collect();
    let session = cmds.first().map(|c| c.session_ns);
    cmds.into_iter()
        .filter(|c| Some(c.session_ns) == session)
        .collect()
}

/// The recording at `path` as if made `by_ns` later in a machine's uptime: every stamp and
/// session moved by `by_ns`, written to `out`.
fn shifted(path: &Path, out: &Path, by_ns: u64) {
    // 0 stays 0 ("never").
    let later = |times: &mut [&mut u64]| {
        for t in times.iter_mut().filter(|t| ***t != 0) {
            **t += by_ns;
        }
    };
    let mut entries = recorder::read(path).expect("reading the recording");
    for e in &mut entries {
        e.log_time += by_ns;
        match &mut e.msg {
            Recorded::Frame(f) => later(&mut [
                &mut f.header.stamp_ns,
                &mut f.session_ns,
                &mut f.capture_ns,
                &mut f.detect_ns,
                &mut f.publish_ns,
            ]),
            Recorded::Command(c) => later(&mut [
                &mut c.header.stamp_ns,
                &mut c.session_ns,
                &mut c.deadline_ns,
            ]),
            Recorded::State(s) => later(&mut [
                &mut s.header.stamp_ns,
                &mut s.session_ns,
                &mut s.command_session_ns,
                &mut s.settled_ns,
            ]),
            Recorded::Status(s) => later(&mut [&mut s.header.stamp_ns, &mut s.session_ns]),
        }
    }
    recorder::write(out, &entries).expect("writing the shifted recording");
}

/// Replays `recording` into a controller with gain `lambda`, with `vs-replay --verify` (it
/// compares every live command's increment, k, lambda and hold with the recorded one, bit for
/// bit); returns its exit
/// code and the system's logs. The controller must end cleanly either way.
fn replay(recording: &Path, rate: &str, lambda: f64) -> (Option<i32>, String) {
    let mut sys = System::new(&format!("replay{rate}"));
    run_controller(&mut sys, "controller", lambda);
    let mut args = ipc_args(&sys);
    args.extend([
        "--in".into(),
        recording.display().to_string(),
        "--rate".into(),
        rate.into(),
        "--verify".into(),
    ]);
    sys.spawn_args("replay", "vs-replay", &args);
    let code = sys
        .wait_exit("replay", Duration::from_secs(25))
        .and_then(|s| s.code());
    wait_success(&mut sys, "controller");
    (code, sys.logs())
}

#[test]
fn a_controller_rerun_on_a_recording_sends_bit_identical_commands() {
    let mut sys = System::new("record");
    let prefix = sys.prefix.clone();
    let recording = std::env::temp_dir().join(format!("{prefix}recording.mcap"));
    sys.start_robot_and_camera(robot_config(50.0), "settled");
    start_recorder(&mut sys, "recorder", &recording, &[]);
    std::thread::sleep(Duration::from_millis(300)); // frames and states before the controller
    run_controller(&mut sys, "controller", LAMBDA);
    wait_success(&mut sys, "controller");
    std::thread::sleep(Duration::from_millis(100));
    sys.stop("recorder", Duration::from_secs(5));
    drop(sys);

    let original = commands(&recording);
    assert!(
        original.len() >= 8 && original.iter().filter(|c| c.is_hold()).count() >= 1,
        "probe, steps and the final hold: {}",
        original.len()
    );
    // The same run recorded on a machine up for 30 days (this one has been up for less, or
    // the test is meaningless): every stamp and session is in this machine's future.
    let future = std::env::temp_dir().join(format!("{prefix}future.mcap"));
    let month_ns = 30 * 86_400 * 1_000_000_000;
    assert!(
        ipc_types::ipc::monotonic_ns() < month_ns,
        "up for more than 30 days"
    );
    shifted(&recording, &future, month_ns);
    assert_eq!(commands(&future).len(), original.len());
    for (file, rate) in [
        (&recording, "realtime"),
        (&recording, "fast"),
        (&future, "fast"),
    ] {
        let (code, logs) = replay(file, rate, LAMBDA);
        let rate = format!("{rate} ({})", file.display());
        assert_eq!(code, Some(0), "{rate}: vs-replay --verify\n{logs}");
        let count = format!("commands={}", original.len());
        assert!(
            logs.lines()
                .any(|l| l.contains("verified: every live command") && l.ends_with(&count)),
            "{rate}: all {count} verified\n{logs}"
        );
    }
    // The comparison can fail: a controller with another gain sends other commands.
    let (code, logs) = replay(&recording, "fast", LAMBDA / 2.0);
    assert_eq!(code, Some(3), "another gain must diverge\n{logs}");
    assert!(logs.contains("differs from the recorded one"), "{logs}");
    std::fs::remove_file(&recording).ok();
    std::fs::remove_file(&future).ok();
}
