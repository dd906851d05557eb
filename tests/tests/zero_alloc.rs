//! Zero allocation in the steady state: the three daemons servo in stream mode at 1 kHz (camera
//! frames, robot states, one command per frame, with pixel noise and a threshold no step
//! reaches, so the controller keeps stepping) and count, with their counting allocator, the
//! heap allocations of 10,000 loop cycles after a warm-up (`--alloc-cycles`).
//!
//! The camera and the controller wait with `[realtime] spin_window_us`, the robot without.
//!
//! And the camera alone on rendered images with the image stream on (`source = "sim-image"`,
//! `[image_stream]`): each frame is rendered into a loaned sample, detected there and sent
//! after its FeatureFrame, with no allocation of its own.
//!
//! Asserted: none outside iceoryx2's publish. Inside it, iceoryx2 0.10 allocates one small block
//! per loaned sample (upstream issue #101); that is asserted to be at most one per sample, so
//! a regression there is caught too.
//!
//! The camera runs under the LD_PRELOAD counter `tools/malloc_count` (built here with `cc`),
//! which also sees what C and C++ code (OpenCV) takes from `malloc`: its count over the same
//! cycles must equal the Rust allocator's, i.e. no C/C++ allocation per frame either.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use ipc_types::ControllerState;
use ipc_types::alloc::AllocReport;
use ipc_types::ipc::EventKind;
use vservo_tests::{System, base_config, read_json, set, workspace_root};

const CYCLES: u64 = 10_000;
/// How long a daemon may take to write its allocation report (a loaded CI machine).
const REPORT_TIMEOUT: Duration = Duration::from_mins(2);

/// The report, once the daemon has written it whole (read with the type that writes it).
fn read(path: &Path) -> Option<AllocReport> {
    read_json(path).ok()
}

#[test]
fn the_three_daemons_steady_state_loops_allocate_nothing_of_their_own_over_10000_cycles() {
    steady_state(EventKind::Socket);
}

/// The same with `[ipc] event = "semaphore"`: the loops sleep on semaphores, helper threads
/// watch the clocks and the other streams (their allocations count too: one allocator).
#[test]
fn with_the_semaphore_event_the_steady_state_allocates_nothing_of_its_own() {
    steady_state(EventKind::Semaphore);
}

/// vs-camera on sim-image with the image stream: rendering into the loaned sample, the detector
/// and both publishes allocate nothing of their own once warm. The robot sends states at
/// 1 kHz, so the camera's loop cycles about 1000 times a second between its 10 frames.
/// The C heap is counted too, by the LD_PRELOAD counter: rendering (the blur included), the
/// tracking detector and the publishes make no C/C++ allocation (no OpenCV call per frame).
#[test]
fn the_camera_rendering_into_the_image_stream_allocates_nothing_of_its_own() {
    const CAMERA_CYCLES: u64 = 4_000;
    let mut sys = System::new("zeroallocimage");
    let mut robot = base_config("robot.toml");
    set(&mut robot, "state", "rate_hz", 1000.0);
    let robot = sys.config("robot.toml", robot);
    let mut camera = base_config("camera-sim-image.toml");
    set(&mut camera, "trigger", "mode", "rate");
    set(&mut camera, "trigger", "frame_rate_hz", 10.0);
    set(&mut camera, "image_stream", "enabled", true);
    let camera = sys.config("camera.toml", camera);
    let report = sys.dir.join("camera-alloc.json");
    let (path, cycles) = (report.display().to_string(), CAMERA_CYCLES.to_string());
    sys.spawn("robot", "vs-robot", &robot, &[]);
    let shim = malloc_counter(&sys.dir);
    sys.spawn_env(
        "camera",
        "vs-camera",
        &camera,
        &["--alloc-report", &path, "--alloc-cycles", &cycles],
        &[("LD_PRELOAD", shim.display().to_string())],
    );
    let r = sys.poll_until(
        REPORT_TIMEOUT,
        Duration::from_millis(50),
        || "camera: no allocation report after 120 s".into(),
        || read(&report),
    );
    sys.stop("camera", Duration::from_secs(10));
    sys.stop("robot", Duration::from_secs(10));
    let logs = sys.logs();
    assert!(r.counting, "{r:?}");
    assert_eq!(r.steady_cycles, CAMERA_CYCLES, "{r:?}");
    // Frames and images went out in the window: a FeatureFrame publish and an image loan
    // each per frame, at 10 frames/s for at least a second.
    assert!(
        r.published >= 20,
        "published {} samples: {r:?}\n{logs}",
        r.published
    );
    assert_eq!(
        (r.other, r.first_alloc_cycle),
        (0, None),
        "camera: allocations of its own in the steady state: {r:?}\n{logs}"
    );
    assert!(
        r.in_publish <= r.published && r.allocations == r.in_publish,
        "{r:?}"
    );
    // Every malloc of the loop's thread is one of those Rust allocations: none from OpenCV.
    assert_eq!(
        r.c_heap_allocations,
        Some(r.allocations),
        "camera: C/C++ heap allocations in the steady state (None: the counter was not \
         preloaded): {r:?}\n{logs}"
    );
    let line = logs
        .lines()
        .find(|l| l.contains("image stream") && l.contains("published="))
        .unwrap_or_else(|| panic!("no image stream summary\n{logs}"));
    assert!(line.contains("failed=0"), "{line}");
}

/// `tools/malloc_count` built into `dir` (the C compiler the opencv crate's build needs).
fn malloc_counter(dir: &Path) -> PathBuf {
    let src = workspace_root().join("tools/malloc_count/malloc_count.c");
    let out = dir.join("malloc_count.so");
    let status = Command::new("cc")
        .args(["-O2", "-shared", "-fPIC", "-o"])
        .arg(&out)
        .arg(&src)
        .status()
        .expect("running cc");
    assert!(status.success(), "cc {}: {status}", src.display());
    out
}

fn steady_state(event: EventKind) {
    let mut sys = System::new(&format!("zeroalloc{}", event.name()));
    sys.set_event(event);
    let mut robot = base_config("robot.toml");
    set(&mut robot, "state", "rate_hz", 1000.0);
    set(&mut robot, "sim", "motion_time_ms", 1.0);
    let robot = sys.config("robot.toml", robot);
    let mut camera = base_config("camera.toml");
    set(&mut camera, "trigger", "frame_rate_hz", 1000.0);
    set(&mut camera, "sim_points", "pixel_noise_px", 0.3);
    // The camera and the controller wait with spin windows (deadline timer, spin, sleep), the
    // robot plainly: both ways of waiting are counted.
    set(&mut camera, "realtime", "spin_window_us", 50);
    let camera = sys.config("camera.toml", camera);
    let mut ctl = base_config("controller.toml");
    set(&mut ctl, "", "mode", "stream");
    set(&mut ctl, "", "exit_on_converged", false);
    set(&mut ctl, "", "max_steps", 100_000);
    // Below the noise: the controller never converges and steps on every frame.
    set(&mut ctl, "law", "threshold", 1e-6);
    // At 1 kHz a command may act on a frame taken before the previous motion ended; a small
    // gain keeps that delayed loop stable on a loaded machine (with 0.6 it once drove the
    // pattern out of view), and a constant depth skips the probe.
    set(&mut ctl, "law", "lambda", 0.1);
    let mut depth = toml::Table::new();
    depth.insert("constant_m".into(), 0.6.into());
    set(&mut ctl, "", "depth", toml::Value::Table(depth));
    set(&mut ctl, "timing", "cycle_time_ms", 150.0);
    set(&mut ctl, "realtime", "spin_window_us", 50);
    let ctl = sys.config("controller.toml", ctl);

    let cycles = CYCLES.to_string();
    let daemons = [
        ("robot", "vs-robot", robot),
        ("camera", "vs-camera", camera),
        ("controller", "vs-controller", ctl),
    ];
    for (name, bin, config) in &daemons {
        let report = sys.dir.join(format!("{name}-alloc.json"));
        let report = report.display().to_string();
        sys.spawn(
            name,
            bin,
            config,
            &["--alloc-report", &report, "--alloc-cycles", &cycles],
        );
    }
    let mut obs = sys.observer();
    sys.wait_until(
        &mut obs,
        Duration::from_secs(20),
        "the controller never servoed",
        |o| o.controller_state() == Some(ControllerState::Servoing),
    );
    let steps_at_start = obs.controller.map_or(0, |c| c.step);

    // Each daemon writes its report once its window is complete.
    let mut reports = Vec::new();
    for (name, _, _) in &daemons {
        let path = sys.dir.join(format!("{name}-alloc.json"));
        let r = sys.poll_until(
            REPORT_TIMEOUT,
            Duration::from_millis(50),
            || format!("{name}: no allocation report after 120 s"),
            || read(&path),
        );
        reports.push((*name, r));
    }
    // Still servoing at the end: the window was the steady state, not a hold or a fault.
    obs.poll();
    let c = obs.controller.expect("controller status");
    assert_eq!(c.state(), Some(ControllerState::Servoing), "{}", sys.logs());
    assert!(
        c.step > steps_at_start + CYCLES / 4,
        "the controller stepped {} times meanwhile\n{}",
        c.step - steps_at_start,
        sys.logs()
    );
    for name in ["controller", "camera", "robot"] {
        sys.stop(name, Duration::from_secs(10));
    }
    for (name, r) in &reports {
        assert!(r.counting, "{name}: no counting allocator: {r:?}");
        assert_eq!(r.steady_cycles, CYCLES, "{name}: {r:?}");
        assert!(r.published > 0, "{name}: published nothing: {r:?}");
        assert_eq!(
            (r.other, r.first_alloc_cycle),
            (0, None),
            "{name}: allocations of its own in the steady state: {r:?}\n{}",
            sys.logs()
        );
        assert!(
            r.in_publish <= r.published && r.allocations == r.in_publish,
            "{name}: {r:?}"
        );
    }
}
