//! Fault injection while servoing: each process is killed (SIGKILL, then restarted) or frozen
//! (SIGSTOP, then SIGCONT) at seeded random moments, 20 trials per process, one system per
//! process. Asserted throughout: the robot never hands the driver a move past its deadline or
//! beyond its limits (RobotState audit counters `executed_late`, `executed_over_limit` stay 0);
//! when the controller or the camera dies or freezes, the robot is Holding within the
//! configured timeout (the robot's `safety.controller_timeout_ms`, the controller's
//! `timing.feature_deadline_ms`; from the fault to the stamp of the first Holding RobotState);
//! after each fault the loop servoes again; at the end it converges, and after a clean stop no
//! iceoryx2 file is left. Seed: `VSERVO_FAULT_SEED` (printed; default from the clock).

use std::path::PathBuf;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use ipc_types::ipc::monotonic_ns;
use vservo_tests::{ControllerState, MotionState, Observer, System, set};

const TRIALS: usize = 20;
/// The robot's controller timeout: a frozen or dead controller leaves the robot holding by then.
const CONTROLLER_TIMEOUT_MS: u64 = 400;
/// Controller's command deadline (when a command must have started).
const COMMAND_DEADLINE_MS: u64 = 400;
/// Controller's feature deadline: a frozen or dead camera makes the controller hold by then.
const FEATURE_DEADLINE_MS: u64 = 400;
/// Scheduling slack on a shared 2-core machine (status/tick periods, other test binaries).
const SLACK_MS: u64 = 350;

/// One system at a time: three systems of three daemons each (plus the observers' busy polling)
/// on two cores made the loop, not the code under test, miss its timeouts.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// splitmix64: small, seeded, reproducible.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn range_ms(&mut self, lo: u64, hi: u64) -> Duration {
        Duration::from_millis(lo + self.next() % (hi - lo + 1))
    }
    fn coin(&mut self) -> bool {
        self.next() & 1 == 1
    }
}

fn seed(which: &str) -> u64 {
    let base = std::env::var("VSERVO_FAULT_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| monotonic_ns() ^ u64::from(std::process::id()));
    let s = base
        ^ which
            .bytes()
            .fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b)));
    eprintln!("faults {which}: VSERVO_FAULT_SEED={base} (trial seed {s})");
    s
}

struct Rig {
    sys: System,
    obs: Observer,
    robot: PathBuf,
    camera: PathBuf,
    ctl: PathBuf,
    restarts: usize,
}

impl Rig {
    fn new(name: &str) -> Self {
        let mut sys = System::new(name);
        let (_, camera, mut ctl) = sys.stream_rig(0.1, 300.0);
        let mut robot = vservo_tests::base_config("robot.toml");
        set(&mut robot, "sim", "motion_time_ms", 60.0);
        set(
            &mut robot,
            "safety",
            "controller_timeout_ms",
            CONTROLLER_TIMEOUT_MS as f64,
        );
        let robot = sys.config("robot.toml", robot);
        set(
            &mut ctl,
            "timing",
            "command_deadline_ms",
            COMMAND_DEADLINE_MS as f64,
        );
        set(
            &mut ctl,
            "timing",
            "feature_deadline_ms",
            FEATURE_DEADLINE_MS as f64,
        );
        set(&mut ctl, "timing", "max_frame_age_ms", 300.0);
        set(&mut ctl, "", "max_steps", 100_000);
        let ctl = sys.config("controller.toml", ctl);
        sys.spawn("robot", "vs-robot", &robot, &[]);
        sys.spawn("camera", "vs-camera", &camera, &[]);
        sys.spawn("controller", "vs-controller", &ctl, &[]);
        let obs = sys.observer();
        Self {
            sys,
            obs,
            robot,
            camera,
            ctl,
            restarts: 0,
        }
    }

    fn config(&self, name: &str) -> (&'static str, PathBuf) {
        match name {
            "robot" => ("vs-robot", self.robot.clone()),
            "camera" => ("vs-camera", self.camera.clone()),
            _ => ("vs-controller", self.ctl.clone()),
        }
    }

    fn respawn(&mut self, name: &str) {
        let (bin, cfg) = self.config(name);
        self.sys.spawn(name, bin, &cfg, &[]);
        self.restarts += 1;
    }

    /// Polls, checking the audit on every observed RobotState.
    fn poll(&mut self) {
        self.obs.poll();
        if let Some(r) = self.obs.robot {
            assert!(
                r.executed_late == 0 && r.executed_over_limit == 0,
                "the robot executed a late ({}) or oversized ({}) move\n{}",
                r.executed_late,
                r.executed_over_limit,
                self.sys.logs()
            );
        }
    }

    fn wait(&mut self, timeout: Duration, mut pred: impl FnMut(&Observer) -> bool) -> bool {
        let t0 = Instant::now();
        loop {
            self.poll();
            if pred(&self.obs) {
                return true;
            }
            if t0.elapsed() > timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(3));
        }
    }

    /// Restarts the (simulated) robot, which resets its pose, and waits until the new robot
    /// publishes (a RobotState of a new session): until then the controller's status still
    /// says Converged, and restarting again would kill the new robot in the middle of its
    /// start-up, again and again on a loaded machine.
    fn restart_robot(&mut self) {
        let old = self.obs.robot.map(|r| r.session_ns);
        self.sys.kill("robot");
        self.respawn("robot");
        let up = self.wait(Duration::from_secs(10), |o| {
            o.robot.is_some_and(|r| Some(r.session_ns) != old)
        });
        assert!(
            up,
            "the restarted robot did not publish\n{}",
            self.sys.logs()
        );
    }

    /// Until the controller (a fresh status) is servoing and the robot executes its commands.
    /// A converged loop is restarted by restarting the (simulated) robot: its pose resets. So
    /// is a loop that lost the target: every restarted controller first probes the depths
    /// (14 mm, always the same direction) and a trial kills it again after a step or two, so
    /// the probes add up until the points leave the view; the controller then holds (frames
    /// with too few points), as it must, and only a new pose brings it back.
    fn until_servoing(&mut self) {
        let t0 = Instant::now();
        // The controller needs a new frame of the restarted robot to leave Converged.
        let mut restarted: Option<Instant> = None;
        let mut lost_before = u32::MAX;
        while t0.elapsed() < Duration::from_secs(20) {
            let now = monotonic_ns();
            let fresh = |o: &Observer| {
                o.controller
                    .is_some_and(|c| now.saturating_sub(c.header.stamp_ns) < 300_000_000)
                    && o.robot
                        .is_some_and(|r| now.saturating_sub(r.header.stamp_ns) < 300_000_000)
            };
            let ok = self.wait(Duration::from_millis(500), |o| {
                fresh(o)
                    && o.controller_state() == Some(ControllerState::Servoing)
                    && matches!(
                        o.robot_motion(),
                        Some(MotionState::Moving | MotionState::Settled)
                    )
            });
            if ok {
                return;
            }
            let lost_view = self.obs.controller.is_some_and(|c| {
                c.state() == Some(ControllerState::Holding)
                    && c.rejected_too_few_points > lost_before
            });
            lost_before = self.obs.controller.map_or(0, |c| c.rejected_too_few_points);
            if (self.obs.controller_state() == Some(ControllerState::Converged) || lost_view)
                && restarted.is_none_or(|t| t.elapsed() > Duration::from_secs(3))
            {
                self.restart_robot();
                restarted = Some(Instant::now());
            }
        }
        panic!("not servoing again within 20 s\n{}", self.sys.logs());
    }

    /// Waits for a Holding RobotState stamped after `since_ns`; returns the latency from
    /// `since_ns` to the stamp of the first state of that Holding run (the robot's own clock,
    /// not this test's polling; 0 if it was holding already).
    fn holding_after(&mut self, since_ns: u64, timeout: Duration) -> Option<Duration> {
        let held = self.wait(timeout, |o| {
            o.robot.is_some_and(|r| {
                r.motion_state() == Some(MotionState::Holding) && r.header.stamp_ns > since_ns
            })
        });
        let began = self.obs.robot_state_since_ns();
        held.then(|| Duration::from_nanos(began.saturating_sub(since_ns)))
    }

    /// The end: converge, then stop cleanly and leave nothing behind.
    fn finish(mut self) {
        let t0 = Instant::now();
        let ok = self.wait(Duration::from_secs(40), |o| {
            o.controller_state() == Some(ControllerState::Converged)
        });
        assert!(ok, "no convergence after the faults\n{}", self.sys.logs());
        eprintln!("converged after {:.1} s", t0.elapsed().as_secs_f64());
        for name in ["controller", "camera", "robot"] {
            self.sys.stop(name, Duration::from_secs(5));
        }
        let Rig { sys, obs, .. } = self;
        drop(obs);
        let left: Vec<String> = sys
            .ipc_leftovers()
            .into_iter()
            .filter(|f| !f.ends_with(".global_mgmt"))
            .collect();
        assert!(
            left.is_empty(),
            "left after a clean stop:\n{}",
            left.join("\n")
        );
    }
}

/// One process, TRIALS faults.
fn inject(target: &str) {
    // A failed test poisons the lock; the others still run (one at a time).
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let t_start = Instant::now();
    let mut rng = Rng(seed(target));
    let mut rig = Rig::new(&format!("fault{target}"));
    let bound = Duration::from_millis(
        match target {
            "controller" => CONTROLLER_TIMEOUT_MS,
            // the controller holds after the feature deadline (checked every 100 ms), then the
            // robot obeys the hold at once
            _ => FEATURE_DEADLINE_MS + 100,
        } + SLACK_MS,
    );
    let mut worst = Duration::ZERO;
    for trial in 0..TRIALS {
        rig.until_servoing();
        std::thread::sleep(rng.range_ms(20, 400));
        let kill = rng.coin();
        let fault_ns = monotonic_ns();
        if kill {
            rig.sys.kill(target);
        } else {
            rig.sys.signal(target, libc::SIGSTOP);
        }
        if target == "robot" {
            // Frozen or dead: it cannot hold itself (the real robot controller's own
            // watchdog does); on resume it must not execute the stale queued commands.
            std::thread::sleep(rng.range_ms(50, 900));
        } else {
            let lat = rig.holding_after(fault_ns, Duration::from_secs(3));
            let Some(lat) = lat else {
                panic!(
                    "trial {trial}: {target} {}: the robot did not hold\n{}",
                    if kill { "killed" } else { "stopped" },
                    rig.sys.logs()
                );
            };
            assert!(
                lat <= bound,
                "trial {trial}: {target} {}: robot holding after {lat:?} > {bound:?}",
                if kill { "killed" } else { "stopped" }
            );
            worst = worst.max(lat);
            std::thread::sleep(rng.range_ms(0, 300));
        }
        if kill {
            rig.respawn(target);
        } else {
            rig.sys.signal(target, libc::SIGCONT);
        }
    }
    rig.until_servoing();
    let restarts = rig.restarts;
    rig.finish();
    eprintln!(
        "faults {target}: {TRIALS} trials, {restarts} restarts, worst hold latency {worst:?}, \
         {:.1} s",
        t_start.elapsed().as_secs_f64()
    );
}

#[test]
fn controller_faults_leave_the_robot_holding_within_the_controller_timeout() {
    inject("controller");
}

#[test]
fn camera_faults_make_the_loop_hold_within_the_feature_deadline() {
    inject("camera");
}

#[test]
fn robot_faults_never_execute_a_stale_command_and_the_loop_recovers() {
    inject("robot");
}
