//! Fault injection while servoing: each process is killed (SIGKILL, then restarted) or frozen
//! (SIGSTOP, then SIGCONT) at seeded random moments, 20 trials per process, one system per
//! process. Asserted throughout: the robot never hands the driver a move past its deadline or
//! beyond its limits, by the robot's own audit (RobotState `executed_late`,
//! `executed_over_limit` stay 0) and, at the end, from outside the robot ([`Outside`]: the
//! commands as the controller sent them, from the test's own subscriber, against the motion
//! seen in the poses of consecutive RobotStates);
//! when the controller or the camera dies or freezes, the robot is Holding within the
//! configured timeout (the robot's `safety.controller_timeout_ms`, the controller's
//! `timing.feature_deadline_ms`; from the fault to the stamp of the first Holding RobotState);
//! after each fault the loop servoes again; at the end it converges, and after a clean stop no
//! iceoryx2 file is left. Seed: `VSERVO_FAULT_SEED` (printed; default from the clock).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::PathBuf;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use ipc_types::ipc::{self, EventKind, Receiver, monotonic_ns};
use ipc_types::{PoseCommand, RobotState, services};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use servo::Increment;
use servo::handeye::HandEye;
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

/// The audit from outside the robot: every command as the controller sent it (the test's own
/// subscriber on the command stream) and every RobotState, judged at the end against the
/// robot's configuration (`safety.max_command_age_ms`, the envelope's step, eq 16 with its
/// hand-eye matrix), not against any value the robot computed.
///
/// **Late.** The robot starts a move (`start_move`, the sim's motion start) after it published
/// the state before and before it publishes the first state that shows it Moving: the start
/// `u` is in `(T₀, T₁)` of those two stamps, however loaded the machine (states lost by the
/// subscriber only widen it: an earlier T₀). The command it executes was stamped before `u`
/// and, if not late, has `u ≤ min(deadline, stamp + max_command_age)`; so some command sent
/// before `T₁` must be valid after `T₀`. None such: a move started late. (It cannot see a
/// move started late while another command was still valid: the robot's own audit does.)
///
/// **Over limit.** Between two states at rest with Moving between them, the moves that ran
/// started in that interval, from commands sent before its end and valid after its start; each
/// moved the flange by at most its eq 16 motion (less if cut short), and by at most the
/// envelope's step if the robot obeys it. The flange displacement between the two rest poses
/// is then at most the sum of those (translation norms and rotation angles add up at most, for
/// a composition of rigid motions). More: a move beyond the limits, or one executed twice.
struct Outside {
    _node: ipc::Node,
    commands_rx: Receiver<PoseCommand>,
    states_rx: Receiver<RobotState>,
    commands: Vec<PoseCommand>,
    states: Vec<RobotState>,
    hand_eye: HandEye,
    max_age_ns: u64,
    max_step_m: f64,
    max_step_rad: f64,
}

fn pose_of(s: &RobotState) -> Isometry3<f64> {
    let [x, y, z, w] = s.rotation_xyzw;
    Isometry3::from_parts(
        Translation3::from(nalgebra::Vector3::from(s.translation_m)),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

impl Outside {
    fn new(sys: &System, robot: &std::path::Path) -> Self {
        let settings = robot_adapter::config::load_run(robot)
            .expect("robot config")
            .0;
        let node = ipc::open_node("vs-test-outside", &sys.ipc()).expect("audit node");
        let commands_rx =
            Receiver::<PoseCommand>::open(&node, services::COMMAND).expect("command tap");
        let states_rx = Receiver::<RobotState>::open(&node, services::ROBOT_STATE).expect("states");
        Self {
            _node: node,
            commands_rx,
            states_rx,
            commands: Vec::new(),
            states: Vec::new(),
            hand_eye: settings.hand_eye,
            max_age_ns: settings.max_command_age_ns,
            max_step_m: settings.envelope.max_step_translation_m,
            max_step_rad: settings.envelope.max_step_rotation_rad,
        }
    }

    fn drain(&mut self) {
        let (c, s) = (&mut self.commands, &mut self.states);
        self.commands_rx.drain(|m| c.push(*m)).expect("commands");
        self.states_rx.drain(|m| s.push(*m)).expect("states");
    }

    /// The moves that may have started in `(t0, t1)`.
    fn candidates(&self, t0: u64, t1: u64) -> impl Iterator<Item = &PoseCommand> {
        self.commands.iter().filter(move |c| {
            let valid_until = c
                .deadline_ns
                .min(c.header.stamp_ns.saturating_add(self.max_age_ns));
            !c.is_hold() && c.header.stamp_ns < t1 && valid_until > t0
        })
    }

    /// Judges everything seen; returns (move starts, rest-to-rest motions) checked.
    fn judge(&mut self, logs: &str) -> (usize, usize) {
        self.drain();
        let at_rest = |s: &RobotState| s.at_rest();
        let moving = |s: &RobotState| s.motion_state() == Some(MotionState::Moving);
        let mut starts = 0;
        for w in self.states.windows(2) {
            let (a, b) = (&w[0], &w[1]);
            if a.session_ns != b.session_ns || !(at_rest(a) && moving(b)) {
                continue;
            }
            starts += 1;
            let (t0, t1) = (a.header.stamp_ns, b.header.stamp_ns);
            assert!(
                self.candidates(t0, t1).next().is_some(),
                "a move started in ({t0}, {t1}) ns with no command valid then: executed late\n{logs}"
            );
        }
        let mut motions = 0;
        let mut rest: Option<usize> = None;
        let mut moved = false;
        for (i, s) in self.states.iter().enumerate() {
            if rest.is_some_and(|r| self.states[r].session_ns != s.session_ns) {
                rest = None;
            }
            if moving(s) {
                moved = true;
                continue;
            }
            if !at_rest(s) {
                rest = None;
                continue;
            }
            if let (Some(r), true) = (rest, moved) {
                let a = &self.states[r];
                let (t0, t1) = (a.header.stamp_ns, s.header.stamp_ns);
                let (mut bound_m, mut bound_rad) = (0.0, 0.0);
                for c in self.candidates(t0, t1) {
                    let inc = Increment::new(c.translation_m.into(), c.rotation_rad.into());
                    let m = self.hand_eye.end_effector_motion(&inc);
                    bound_m += m.translation.vector.norm().min(self.max_step_m);
                    bound_rad += m.rotation.angle().min(self.max_step_rad);
                }
                let d = pose_of(a).inverse() * pose_of(s);
                let (dm, drad) = (d.translation.vector.norm(), d.rotation.angle());
                // Rounding only: the sim has no execution noise in the base robot.toml.
                assert!(
                    dm <= bound_m + 1e-9 && drad <= bound_rad + 1e-9,
                    "the flange moved {dm} m / {drad} rad in ({t0}, {t1}) ns, more than the \
                     commands then allowed ({bound_m} m / {bound_rad} rad): over the limit\n{logs}"
                );
                motions += 1;
            }
            rest = Some(i);
            moved = false;
        }
        (starts, motions)
    }
}

struct Rig {
    sys: System,
    obs: Observer,
    outside: Outside,
    robot: PathBuf,
    camera: PathBuf,
    ctl: PathBuf,
    restarts: usize,
}

impl Rig {
    fn new(name: &str, event: EventKind) -> Self {
        let mut sys = System::new(name);
        sys.set_event(event);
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
        // Before any daemon: the command stream keeps no history.
        let outside = Outside::new(&sys, &robot);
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
            outside,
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

    /// Starts `name` again; a robot is waited for until it publishes (its services are all
    /// open then), so the faults injected here hit a running robot, not one starting up. This
    /// is a rule of the rig, not a workaround: a robot killed while it creates its services no
    /// longer blocks the next start (`ipc_types::stale`, tests/killed_creator.rs there).
    fn respawn(&mut self, name: &str) {
        let old = self.obs.robot.map(|r| r.session_ns);
        let (bin, cfg) = self.config(name);
        self.sys.spawn(name, bin, &cfg, &[]);
        self.restarts += 1;
        if name == "robot" {
            let up = self.wait(Duration::from_secs(10), |o| {
                o.robot.is_some_and(|r| Some(r.session_ns) != old)
            });
            assert!(
                up,
                "the restarted robot did not publish\n{}",
                self.sys.logs()
            );
        }
    }

    /// Polls, checking the audit on every observed RobotState.
    fn poll(&mut self) {
        self.obs.poll();
        self.outside.drain();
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
        self.sys.kill("robot");
        self.respawn("robot");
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
        let (starts, motions) = self.outside.judge(&self.sys.logs());
        eprintln!(
            "judged from outside the robot: {starts} move starts, {motions} rest-to-rest motions"
        );
        // Not vacuous: the loop servoed throughout (20 trials, each servoing again).
        assert!(
            starts >= 20 && motions >= 20,
            "{starts} starts, {motions} motions"
        );
        let Rig {
            sys, obs, outside, ..
        } = self;
        drop(outside);
        drop(obs);
        sys.assert_no_ipc_leftovers();
    }
}

/// One process, TRIALS faults.
fn inject(target: &str, event: EventKind) {
    // A failed test poisons the lock; the others still run (one at a time).
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let t_start = Instant::now();
    let mut rng = Rng(seed(target));
    let mut rig = Rig::new(&format!("fault{target}{}", event.name()), event);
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

/// One test per row: name, the daemon faults are injected into, event kind.
macro_rules! fault_tests {
    ($($name:ident: $target:literal, $event:ident;)*) => {$(
        #[test]
        fn $name() {
            inject($target, EventKind::$event);
        }
    )*};
}

fault_tests! {
    controller_faults_leave_the_robot_holding_within_the_controller_timeout: "controller", Socket;
    camera_faults_make_the_loop_hold_within_the_feature_deadline: "camera", Socket;
    robot_faults_never_execute_a_stale_command_and_the_loop_recovers: "robot", Socket;
    controller_faults_leave_the_robot_holding_with_the_semaphore_event: "controller", Semaphore;
    robot_faults_never_execute_a_stale_command_with_the_semaphore_event: "robot", Semaphore;
}
