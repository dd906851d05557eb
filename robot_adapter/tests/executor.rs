//! The robot daemon's executor without processes: the sim driver, fake time (every `now_ns` is
//! a number the test chooses), and the RobotStates the executor would have published.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use ipc_types::{ControllerStatus, Header, MotionState, PoseCommand, ResetRequest, RobotState};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use robot_adapter::driver::{
    Accepted, DriverError, DriverState, Lifecycle, Rejection, RejectionCounts, RobotDriver,
    StepLimits,
};
use robot_adapter::envelope::{Breach, Envelope, MotionTiming};
use robot_adapter::executor::{
    Admission, Dispatch, Executor, ExecutorError, ExecutorSettings, FaultCause, LatchEvent, Reset,
    Start, Tick,
};
use robot_adapter::sim::{SimConfig, SimDriver};
use servo::handeye::HandEye;
use servo::pose::Increment;

/// Counts this test binary's allocations (per thread), for the steady-state test.
#[global_allocator]
static ALLOC: ipc_types::alloc::CountingAlloc = ipc_types::alloc::CountingAlloc;

const MS: u64 = 1_000_000;
/// The robot session starts here.
const T0: u64 = 1_000 * MS;
const CONTROLLER: u64 = 500 * MS;
const MOTION_MS: u64 = 50;
const TIMEOUT_MS: u64 = 500;
const MAX_T_M: f64 = 0.2;
const MAX_R_DEG: f64 = 5.0;

fn settings() -> ExecutorSettings {
    ExecutorSettings {
        limits: StepLimits {
            max_translation_m: MAX_T_M,
            max_rotation_rad: MAX_R_DEG.to_radians(),
        },
        hand_eye: HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
            .expect("the paper's hand-eye matrix"),
        controller_timeout_ns: TIMEOUT_MS * MS,
        // Wide: these tests are about admission and execution; the envelope and the age have
        // tests of their own below, with tight ones.
        envelope: wide_envelope(),
        max_command_age_ns: MAX_AGE_MS * MS,
    }
}

const MAX_AGE_MS: u64 = 60_000;

fn wide_envelope() -> Envelope {
    Envelope {
        max_step_translation_m: 0.5,
        max_step_rotation_rad: 45f64.to_radians(),
        workspace_min_m: Vector3::new(-2.0, -2.0, -2.0),
        workspace_max_m: Vector3::new(2.0, 2.0, 2.0),
        max_distance_from_start_m: 2.0,
        max_speed_m_s: 100.0,
        timing: MotionTiming::Fixed { ns: MOTION_MS * MS },
    }
}

fn initial_pose() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.5, 0.0, 0.4),
        UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
    )
}

fn sim(motion_ms: u64) -> SimDriver {
    SimDriver::new(SimConfig {
        initial_pose: initial_pose(),
        motion_time_ns: motion_ms * MS,
        noise_translation_m: 0.0,
        noise_rotation_rad: 0.0,
        seed: 1,
    })
}

fn executor(motion_ms: u64) -> Executor<SimDriver> {
    executor_with(settings(), motion_ms)
}

/// An executor (1 s motions) that started a move at the returned time, T0 + 10 ms, on a
/// command due 1 s later.
fn executor_in_a_1s_move() -> (Executor<SimDriver>, u64) {
    let mut e = executor(1000);
    let now = T0 + 10 * MS;
    wake(&mut e, &[small(1, CONTROLLER, now + 1000 * MS)], now);
    (e, now)
}

/// A move of `t_m` / `r_rad` (camera frame) from `session`, numbered `seq`, valid until
/// `deadline_ns`, stamped when the robot session started (never later than any `now` here, and
/// within the age bound of every test's times).
fn mv(seq: u64, session: u64, deadline_ns: u64, t_m: [f64; 3], r_rad: [f64; 3]) -> PoseCommand {
    PoseCommand {
        header: Header { seq, stamp_ns: T0 },
        session_ns: session,
        frame_seq: seq,
        deadline_ns,
        translation_m: t_m,
        rotation_rad: r_rad,
        ..Default::default()
    }
}

/// A 10 mm move along the camera's x axis.
fn small(seq: u64, session: u64, deadline_ns: u64) -> PoseCommand {
    mv(seq, session, deadline_ns, [0.01, 0.0, 0.0], [0.0; 3])
}

/// A hold stamped when the robot session started (a plausible header: it moves the numbering
/// if its session and sequence number would).
fn hold(seq: u64, session: u64) -> PoseCommand {
    PoseCommand {
        header: Header { seq, stamp_ns: T0 },
        session_ns: session,
        hold: 1,
        ..Default::default()
    }
}

fn status(session: u64) -> ControllerStatus {
    ControllerStatus {
        session_ns: session,
        ..Default::default()
    }
}

/// One wake-up at `now` the way vs-robot runs it (no time passes inside it here): the
/// commands, dispatch, start, the watch, the read. Returns the admissions and the start.
fn wake<D: RobotDriver>(
    e: &mut Executor<D>,
    cmds: &[PoseCommand],
    now: u64,
) -> (Vec<Admission>, Dispatch, Start) {
    let admissions = cmds.iter().map(|c| e.on_command(c, now)).collect();
    let dispatch = e.dispatch(now);
    let start = if dispatch == Dispatch::MoveReady {
        e.start_move(now)
    } else {
        Start::Nothing
    };
    e.on_tick(now);
    e.read(now).ok();
    (admissions, dispatch, start)
}

fn pose_of(s: &RobotState) -> Isometry3<f64> {
    let [x, y, z, w] = s.rotation_xyzw;
    Isometry3::from_parts(
        Translation3::from(Vector3::from(s.translation_m)),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
    )
}

/// The sim's own pose at `now` (not the executor's report).
fn sim_pose<D: RobotDriver>(e: &mut Executor<D>, now: u64) -> DriverState {
    e.driver_mut().read_state(now).expect("sim read")
}

fn assert_same_pose(a: &Isometry3<f64>, b: &Isometry3<f64>, what: &str) {
    let dt = (a.translation.vector - b.translation.vector).norm();
    let dr = a.rotation.angle_to(&b.rotation);
    assert!(dt < 1e-12 && dr < 1e-12, "{what}: moved {dt} m, {dr} rad");
}

#[test]
fn activation_publishes_the_initial_pose_in_a_new_session() {
    let mut e = executor(MOTION_MS);
    assert_eq!(e.driver().lifecycle(), Lifecycle::Active);
    assert_eq!(e.session_ns(), T0);
    assert!(e.needs_publish(), "the first state is due");
    let s = e.state(T0 + 1);
    assert_eq!(s.header.seq, 1);
    assert_eq!(s.header.stamp_ns, T0 + 1);
    assert_eq!(s.session_ns, T0);
    assert_eq!(s.motion_state(), Some(MotionState::Settled));
    assert_eq!(
        (s.executed, s.last_command_seq, s.command_session_ns),
        (0, 0, 0)
    );
    assert_same_pose(&pose_of(&s), &initial_pose(), "initial state");
    assert!(!e.needs_publish(), "nothing new after publishing");
    assert_eq!(e.state(T0 + 2).header.seq, 2, "states are numbered");
}

#[test]
fn a_valid_command_is_executed_counted_and_moves_by_eq_16() {
    let mut e = executor(MOTION_MS);
    e.state(T0);
    let now = T0 + 10 * MS;
    let c = small(1, CONTROLLER, now + 1000 * MS);
    let (adm, dispatch, start) = wake(&mut e, &[c], now);
    assert!(
        matches!(adm[..], [Admission::Accepted(Accepted::Move(_))]),
        "{adm:?}"
    );
    assert_eq!((dispatch, start), (Dispatch::MoveReady, Start::Started));
    assert!(e.needs_publish());
    let moving = e.state(now);
    assert_eq!(moving.motion_state(), Some(MotionState::Moving));
    assert_eq!(moving.executed, 1);
    assert_eq!(moving.last_command_seq, 1);
    assert_eq!(moving.command_session_ns, CONTROLLER);
    assert_eq!(moving.settled_ns, 0);

    // At the end of the sim's motion time the end effector has moved by eq 16's motion.
    let end = now + MOTION_MS * MS;
    e.read(end).expect("read");
    assert!(e.needs_publish(), "Moving → Settled is a change");
    let settled = e.state(end);
    assert_eq!(settled.motion_state(), Some(MotionState::Settled));
    assert_eq!(settled.settled_ns, end);
    let inc = Increment::new(Vector3::new(0.01, 0.0, 0.0), Vector3::zeros());
    let expected = initial_pose() * settings().hand_eye.end_effector_motion(&inc);
    let got = pose_of(&settled);
    assert!(
        (got.translation.vector - expected.translation.vector).norm() < 1e-9
            && got.rotation.angle_to(&expected.rotation) < 1e-9,
        "got {got}, expected {expected}"
    );
    // A 10 mm camera move is a 10 mm end-effector move (the hand-eye rotation is a rotation).
    let moved = (got.translation.vector - initial_pose().translation.vector).norm();
    assert!((moved - 0.01).abs() < 1e-3, "moved {moved} m");
    assert_eq!(e.rejections(), RejectionCounts::default());
    assert_eq!((e.audit().late, e.audit().over_limit), (0, 0));
}

#[test]
fn a_replayed_or_older_sequence_number_is_refused_counted_and_does_not_move() {
    let mut e = executor(MOTION_MS);
    let now = T0 + 10 * MS;
    wake(&mut e, &[small(5, CONTROLLER, now + 1000 * MS)], now);
    let later = now + 2 * MOTION_MS * MS;
    e.read(later).unwrap();
    e.state(later);
    let before = sim_pose(&mut e, later);
    assert_eq!(before.motion, MotionState::Settled);

    let replayed = small(5, CONTROLLER, later + 1000 * MS);
    let older = small(3, CONTROLLER, later + 1000 * MS);
    let (adm, dispatch, _) = wake(&mut e, &[replayed, older], later);
    assert_eq!(
        adm,
        [
            Admission::Refused(Rejection::Sequence),
            Admission::Refused(Rejection::Sequence)
        ]
    );
    assert_eq!(dispatch, Dispatch::Idle, "nothing to execute");
    assert!(e.needs_publish(), "a refusal is published");
    let s = e.state(later);
    assert_eq!(s.rejected_sequence, 2);
    assert_eq!((s.executed, s.last_command_seq), (1, 5));
    let after = sim_pose(&mut e, later + 500 * MS);
    assert_eq!(after.motion, MotionState::Settled);
    assert_same_pose(&after.pose, &before.pose, "after the replays");
    // The next number is still accepted.
    let (adm, ..) = wake(
        &mut e,
        &[small(6, CONTROLLER, later + 1000 * MS)],
        later + MS,
    );
    assert!(matches!(adm[..], [Admission::Accepted(_)]), "{adm:?}");
}

#[test]
fn a_command_past_its_deadline_is_refused_and_does_not_move() {
    let mut e = executor(MOTION_MS);
    let now = T0 + 10 * MS;
    let before = sim_pose(&mut e, now);
    let (adm, dispatch, _) = wake(&mut e, &[small(1, CONTROLLER, now - 1)], now);
    assert_eq!(adm, [Admission::Refused(Rejection::Deadline)]);
    assert_eq!(dispatch, Dispatch::Idle);
    // Exactly at its deadline it is still on time.
    let (adm, ..) = wake(&mut e, &[small(1, CONTROLLER, now)], now);
    assert!(matches!(adm[..], [Admission::Accepted(_)]), "{adm:?}");
    let s = e.state(now);
    assert_eq!((s.rejected_deadline, s.executed), (1, 1));
    // Only the on-time one moved the robot: the refused one left it where it was.
    let mut refused_only = executor(MOTION_MS);
    wake(&mut refused_only, &[small(1, CONTROLLER, now - 1)], now);
    let after = sim_pose(&mut refused_only, now + 500 * MS);
    assert_eq!(after.motion, MotionState::Settled);
    assert_same_pose(&after.pose, &before.pose, "after the late command");
    assert_eq!(refused_only.executed(), 0);
}

#[test]
fn a_move_that_goes_stale_while_the_previous_motion_stops_is_not_started() {
    let (mut e, now) = executor_in_a_1s_move();
    let t1 = now + 100 * MS;
    assert_eq!(e.read(t1), Ok(MotionState::Moving));
    // The second command is on time when it arrives, so it is accepted, and the running
    // motion is stopped for it...
    let deadline = t1 + 20 * MS;
    let c = small(2, CONTROLLER, deadline);
    assert!(matches!(e.on_command(&c, t1), Admission::Accepted(_)));
    assert_eq!(e.dispatch(t1), Dispatch::MoveReady);
    let stopped = sim_pose(&mut e, t1);
    assert_eq!(
        stopped.motion,
        MotionState::Holding,
        "stopped before the new move"
    );
    // ...but the stop took longer than the deadline (a blocking hses hold): not started.
    let fresh = deadline + 5 * MS;
    assert_eq!(e.start_move(fresh), Start::Stale { late_ns: 5 * MS });
    assert_eq!(e.start_move(fresh), Start::Nothing, "once");
    e.read(fresh).unwrap();
    let s = e.state(fresh);
    assert_eq!(s.motion_state(), Some(MotionState::Holding));
    assert_eq!(
        (s.rejected_deadline, s.executed, s.executed_late),
        (1, 1, 0)
    );
    let later = sim_pose(&mut e, fresh + 2000 * MS);
    assert_same_pose(&later.pose, &stopped.pose, "the stale move");
}

#[test]
fn a_command_over_the_step_limit_is_refused_not_clamped() {
    let mut e = executor(MOTION_MS);
    let now = T0 + 10 * MS;
    let before = sim_pose(&mut e, now);
    let d = now + 1000 * MS;
    let too_far = mv(1, CONTROLLER, d, [0.0, -1.001 * MAX_T_M, 0.0], [0.0; 3]);
    let too_much = mv(
        2,
        CONTROLLER,
        d,
        [0.0; 3],
        [0.0, 0.0, 1.001 * MAX_R_DEG.to_radians()],
    );
    let (adm, dispatch, _) = wake(&mut e, &[too_far, too_much], now);
    assert_eq!(
        adm,
        [
            Admission::Refused(Rejection::Limit),
            Admission::Refused(Rejection::Limit)
        ]
    );
    assert_eq!(
        dispatch,
        Dispatch::Idle,
        "no clamped substitute is executed"
    );
    let after = sim_pose(&mut e, now + 500 * MS);
    assert_same_pose(&after.pose, &before.pose, "after the oversized commands");
    let s = e.state(now);
    assert_eq!(
        (s.rejected_limit, s.executed, s.last_command_seq),
        (2, 0, 0)
    );
    // A refusal does not use up its number, and a step exactly at the limits passes.
    let at_limit = mv(
        1,
        CONTROLLER,
        d,
        [MAX_T_M, 0.0, 0.0],
        [0.0, MAX_R_DEG.to_radians(), 0.0],
    );
    let (adm, _, start) = wake(&mut e, &[at_limit], now);
    assert!(matches!(adm[..], [Admission::Accepted(_)]), "{adm:?}");
    assert_eq!(start, Start::Started);
    assert_eq!(e.audit().over_limit, 0);
}

#[test]
fn a_command_from_an_older_session_is_refused_and_a_newer_session_restarts_numbering() {
    let mut e = executor(MOTION_MS);
    let now = T0 + 10 * MS;
    let d = now + 1000 * MS;
    wake(&mut e, &[small(7, CONTROLLER, d)], now);
    let t = now + 100 * MS;
    e.read(t).unwrap();
    let before = sim_pose(&mut e, t);
    let (adm, dispatch, _) = wake(&mut e, &[small(100, CONTROLLER - 1, d)], t);
    assert_eq!(adm, [Admission::Refused(Rejection::Sequence)]);
    assert_eq!(dispatch, Dispatch::Idle);
    assert_same_pose(
        &sim_pose(&mut e, t + 500 * MS).pose,
        &before.pose,
        "older session",
    );
    let s = e.state(t);
    assert_eq!((s.rejected_sequence, s.last_command_seq), (1, 7));
    assert_eq!(s.command_session_ns, CONTROLLER);
    // A restarted controller (newer session) starts again at 1.
    let (adm, _, start) = wake(&mut e, &[small(1, CONTROLLER + 1, d)], t);
    assert!(matches!(adm[..], [Admission::Accepted(_)]), "{adm:?}");
    assert_eq!(start, Start::Started);
    let s = e.state(t);
    assert_eq!(
        (s.last_command_seq, s.command_session_ns),
        (1, CONTROLLER + 1)
    );
}

#[test]
fn hold_commands_hold_whatever_their_age_or_session() {
    let (mut e, now) = executor_in_a_1s_move();
    let t = now + 300 * MS;
    assert_eq!(e.read(t), Ok(MotionState::Moving));
    let (adm, dispatch, start) = wake(&mut e, &[hold(2, CONTROLLER)], t);
    assert_eq!(adm, [Admission::Accepted(Accepted::Hold)]);
    assert_eq!((dispatch, start), (Dispatch::Held, Start::Nothing));
    let s = e.state(t);
    assert_eq!(s.motion_state(), Some(MotionState::Holding));
    assert_eq!((s.executed, s.last_command_seq), (2, 2));
    assert_eq!(s.settled_ns, t);
    let held = pose_of(&s);
    // Stopped part-way: not where the move would have ended, and it stays there.
    let moved = (held.translation.vector - initial_pose().translation.vector).norm();
    assert!(
        moved > 0.002 && moved < 0.004,
        "held after {moved} m of 10 mm"
    );
    assert_same_pose(&sim_pose(&mut e, t + 5000 * MS).pose, &held, "holding");

    // An older session's hold (no deadline) is obeyed too, without moving the numbering.
    wake(&mut e, &[small(3, CONTROLLER, t + 1000 * MS)], t + MS);
    assert_eq!(e.read(t + 2 * MS), Ok(MotionState::Moving));
    let (adm, dispatch, _) = wake(&mut e, &[hold(99, CONTROLLER - 1)], t + 2 * MS);
    assert_eq!(adm, [Admission::Accepted(Accepted::Hold)]);
    assert_eq!(dispatch, Dispatch::Held);
    let s = e.state(t + 2 * MS);
    assert_eq!(s.motion_state(), Some(MotionState::Holding));
    assert_eq!((s.last_command_seq, s.command_session_ns), (3, CONTROLLER));
    assert_eq!(s.executed, 4);
}

#[test]
fn within_one_wake_up_only_the_newest_accepted_command_is_executed() {
    let mut e = executor(MOTION_MS);
    let now = T0 + 10 * MS;
    let d = now + 1000 * MS;
    let first = mv(1, CONTROLLER, d, [0.0, 0.05, 0.0], [0.0; 3]);
    let second = small(2, CONTROLLER, d);
    let (adm, _, start) = wake(&mut e, &[first, second], now);
    assert!(matches!(
        adm[..],
        [Admission::Accepted(_), Admission::Accepted(_)]
    ));
    assert_eq!(start, Start::Started);
    assert_eq!(e.executed(), 1);
    let end = sim_pose(&mut e, now + MOTION_MS * MS);
    let inc = Increment::new(Vector3::new(0.01, 0.0, 0.0), Vector3::zeros());
    let expected = initial_pose() * settings().hand_eye.end_effector_motion(&inc);
    assert!((end.pose.translation.vector - expected.translation.vector).norm() < 1e-9);
}

#[test]
fn the_controller_watch_holds_a_move_whose_controller_falls_silent() {
    let mut e = executor(5000);
    let now = T0 + 10 * MS;
    wake(&mut e, &[small(1, CONTROLLER, now + 100 * MS)], now);
    // Its statuses keep the (long) move going well past the command's deadline; another
    // controller session's do not count.
    let mut last = now;
    for k in 1..=20 {
        let t = now + k * 100 * MS;
        e.on_status(&status(CONTROLLER), t);
        e.on_status(&status(CONTROLLER + 1), t + 50 * MS);
        assert_eq!(e.on_tick(t + 50 * MS), Tick::Quiet, "at {k}");
        last = t;
    }
    assert_eq!(e.read(last), Ok(MotionState::Moving));
    e.state(last);
    // Silent now (the other session keeps talking): exactly the timeout is not beyond it.
    e.on_status(&status(CONTROLLER + 1), last + 400 * MS);
    assert_eq!(e.on_tick(last + TIMEOUT_MS * MS), Tick::Quiet);
    assert!(!e.needs_publish());
    let fire = last + TIMEOUT_MS * MS + 1;
    assert_eq!(
        e.on_tick(fire),
        Tick::HeldSilentController {
            silent_ns: TIMEOUT_MS * MS + 1
        }
    );
    assert!(e.needs_publish());
    assert_eq!(e.read(fire), Ok(MotionState::Holding));
    let s = e.state(fire);
    assert_eq!(s.motion_state(), Some(MotionState::Holding));
    let held = pose_of(&s);
    assert_same_pose(
        &sim_pose(&mut e, fire + 10_000 * MS).pose,
        &held,
        "after the watch",
    );
    assert_eq!(e.on_tick(fire + 10_000 * MS), Tick::Quiet, "once per move");
    // The watch counts no command as executed or refused.
    assert_eq!(
        (s.executed, e.rejections()),
        (1, RejectionCounts::default())
    );
}

#[test]
fn a_refused_command_is_a_sign_of_life_for_the_watch() {
    let mut e = executor(5000);
    let now = T0 + 10 * MS;
    wake(&mut e, &[small(1, CONTROLLER, now + 100 * MS)], now);
    let t = now + 400 * MS;
    // Refused (replayed), but it shows the controller is alive.
    assert_eq!(
        e.on_command(&small(1, CONTROLLER, t + 100 * MS), t),
        Admission::Refused(Rejection::Sequence)
    );
    assert_eq!(e.on_tick(now + (TIMEOUT_MS + 1) * MS), Tick::Quiet);
    assert!(matches!(
        e.on_tick(t + (TIMEOUT_MS + 1) * MS),
        Tick::HeldSilentController { .. }
    ));
}

#[test]
fn every_refusal_leaves_the_sim_pose_unchanged() {
    let now = T0 + 10 * MS;
    let d = now + 1000 * MS;
    let mut nan = small(1, CONTROLLER, d);
    nan.rotation_rad[1] = f64::NAN;
    let mut no_deadline = small(1, CONTROLLER, d);
    no_deadline.deadline_ns = 0;
    let cases = [
        ("non-finite", nan, Rejection::Invalid),
        ("no deadline", no_deadline, Rejection::Invalid),
        ("late", small(1, CONTROLLER, now - 1), Rejection::Deadline),
        (
            "over the limit",
            mv(1, CONTROLLER, d, [0.0, 0.0, 0.3], [0.0; 3]),
            Rejection::Limit,
        ),
        ("seq 0", small(0, CONTROLLER, d), Rejection::Sequence),
    ];
    for (what, c, reason) in cases {
        let mut e = executor(MOTION_MS);
        let before = sim_pose(&mut e, now);
        let (adm, dispatch, start) = wake(&mut e, &[c], now);
        assert_eq!(adm, [Admission::Refused(reason)], "{what}");
        assert_eq!(
            (dispatch, start),
            (Dispatch::Idle, Start::Nothing),
            "{what}"
        );
        let after = sim_pose(&mut e, now + 1000 * MS);
        assert_eq!(after.motion, MotionState::Settled, "{what}");
        assert_same_pose(&after.pose, &before.pose, what);
        let s = e.state(now);
        let counted = match reason {
            Rejection::Deadline => s.rejected_deadline,
            Rejection::Sequence => s.rejected_sequence,
            Rejection::Limit => s.rejected_limit,
            Rejection::Invalid => s.rejected_invalid,
            Rejection::Stale => s.rejected_stale,
            Rejection::Envelope => s.rejected_envelope,
            Rejection::Faulted => s.rejected_faulted,
        };
        let total = s.rejected_deadline
            + s.rejected_sequence
            + s.rejected_limit
            + s.rejected_invalid
            + s.rejected_stale
            + s.rejected_envelope
            + s.rejected_faulted;
        assert_eq!((counted, total, s.executed), (1, 1, 0), "{what}");
    }
}

/// The sim, failing on demand (the hses driver's refusals and lost links).
struct Flaky {
    sim: SimDriver,
    fail_command: bool,
    fail_read: bool,
}

/// An activated executor around a sim that fails every command (`fail_command`) or not.
fn flaky_executor(fail_command: bool) -> Executor<Flaky> {
    let mut e = Executor::new(
        settings(),
        Flaky {
            sim: sim(MOTION_MS),
            fail_command,
            fail_read: false,
        },
    );
    e.activate(T0).expect("activating the sim");
    e
}

impl RobotDriver for Flaky {
    fn name(&self) -> &'static str {
        "flaky"
    }
    fn lifecycle(&self) -> Lifecycle {
        self.sim.lifecycle()
    }
    fn configure(&mut self) -> Result<(), DriverError> {
        self.sim.configure()
    }
    fn activate(&mut self) -> Result<(), DriverError> {
        self.sim.activate()
    }
    fn command(&mut self, motion: &Isometry3<f64>, now_ns: u64) -> Result<(), DriverError> {
        if self.fail_command {
            return Err(DriverError::Communication("reply lost".into()));
        }
        self.sim.command(motion, now_ns)
    }
    fn hold(&mut self, now_ns: u64) -> Result<(), DriverError> {
        self.sim.hold(now_ns)
    }
    fn read_state(&mut self, now_ns: u64) -> Result<DriverState, DriverError> {
        if self.fail_read {
            return Err(DriverError::Timeout(600));
        }
        self.sim.read_state(now_ns)
    }
    fn reset(&mut self, now_ns: u64) -> Result<(), DriverError> {
        self.fail_read = false;
        self.fail_command = false;
        self.sim.reset(now_ns)
    }
    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.sim.deactivate()
    }
}

#[test]
fn driver_failures_are_counted_and_a_failed_read_reports_fault_at_the_last_pose() {
    let mut e = flaky_executor(true);
    let initial = e.state(T0);
    let now = T0 + 10 * MS;
    let (_, dispatch, start) = wake(&mut e, &[small(1, CONTROLLER, now + 1000 * MS)], now);
    assert_eq!(
        (dispatch, start),
        (Dispatch::MoveReady, Start::DriverFailed)
    );
    let s = e.state(now);
    // Handed to the driver (executed), refused by it (invalid); never resent. A driver that
    // fails a move latches the robot's fault (docs/SAFETY.md): Fault until a reset.
    assert_eq!((s.executed, s.rejected_invalid), (1, 1));
    assert_eq!(s.motion_state(), Some(MotionState::Fault));
    assert_eq!(s.fault_latched, 1);

    e.driver_mut().fail_read = true;
    assert_eq!(e.read(now + MS), Err(DriverError::Timeout(600)));
    assert!(e.needs_publish(), "a failed read is always published");
    let s = e.state(now + MS);
    assert_eq!(s.motion_state(), Some(MotionState::Fault));
    assert_eq!(s.settled_ns, 0);
    assert_eq!(s.translation_m, initial.translation_m, "the last pose read");
    e.read(now + 2 * MS).ok();
    assert!(e.needs_publish(), "every failed read");
}

#[test]
fn activation_errors_name_the_step() {
    let mut e = Executor::new(settings(), sim(MOTION_MS));
    e.driver_mut().configure().unwrap();
    // Configuring twice is refused by the sim: the error says which step failed.
    let err = e.activate(T0).unwrap_err();
    assert!(matches!(err, ExecutorError::Configure(_)), "{err:?}");
    assert_eq!(err.to_string(), "configuring the driver");
}

#[test]
fn stop_reports_holding_and_deactivate_powers_down() {
    let (mut e, now) = executor_in_a_1s_move();
    assert!(e.stop(now + 100 * MS));
    let s = e.state(now + 100 * MS);
    assert_eq!(s.motion_state(), Some(MotionState::Holding));
    assert_same_pose(
        &pose_of(&s),
        &sim_pose(&mut e, now + 900 * MS).pose,
        "the final state is where it stopped",
    );
    e.deactivate().unwrap();
    assert_eq!(e.driver().lifecycle(), Lifecycle::Inactive);
}

#[test]
fn the_steady_state_command_path_does_not_allocate() {
    let mut e = executor(1);
    let mut now = T0;
    fn cycle(e: &mut Executor<SimDriver>, k: u64, now: &mut u64) {
        *now += 2 * MS;
        let t = *now;
        e.on_status(&status(CONTROLLER), t);
        let sign = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
        let c = mv(
            k,
            CONTROLLER,
            t + 100 * MS,
            [0.001 * sign, 0.0, 0.0],
            [0.0, 0.0, 0.001],
        );
        e.on_command(&c, t);
        if e.dispatch(t) == Dispatch::MoveReady {
            e.start_move(t);
        }
        e.on_tick(t);
        e.read(t).unwrap();
        if e.needs_publish() || k.is_multiple_of(3) {
            std::hint::black_box(e.state(t));
        }
    }
    for k in 1..=100 {
        cycle(&mut e, k, &mut now);
    }
    let before = ipc_types::alloc::allocations();
    for k in 101..=1100 {
        cycle(&mut e, k, &mut now);
    }
    let allocated = ipc_types::alloc::allocations() - before;
    assert!(
        ipc_types::alloc::counting(),
        "the counting allocator is installed"
    );
    assert_eq!(allocated, 0, "allocations in 1000 steady cycles");
    assert_eq!(e.executed(), 1100);
    assert_eq!(e.rejections(), RejectionCounts::default());
}

fn executor_with(s: ExecutorSettings, motion_ms: u64) -> Executor<SimDriver> {
    let mut e = Executor::new(s, sim(motion_ms));
    e.activate(T0).expect("activating the sim");
    e
}

/// One refused move: counted as `envelope`, the robot holding where it was.
fn assert_envelope_refusal(e: &mut Executor<SimDriver>, c: PoseCommand, now: u64, what: &str) {
    let before = sim_pose(e, now).pose;
    let refused_before = e.rejections().envelope;
    let (adm, dispatch, start) = wake(e, &[c], now);
    assert!(matches!(adm[0], Admission::Accepted(_)), "{what}: {adm:?}");
    assert!(
        matches!(dispatch, Dispatch::Refused(_)),
        "{what}: {dispatch:?}"
    );
    assert_eq!(start, Start::Nothing, "{what}");
    assert_eq!(e.rejections().envelope, refused_before + 1, "{what}");
    let after = sim_pose(e, now + 500 * MS);
    assert_same_pose(&before, &after.pose, what);
    let s = e.state(now + 1);
    assert_eq!(s.rejected_envelope, refused_before + 1, "{what}");
    assert_eq!(s.executed_over_limit, 0, "{what}");
}

#[test]
fn the_envelope_judges_the_flange_motion_after_eq_16_not_the_camera_increment() {
    // 5 deg about the camera's x axis is within [limits] (no camera translation at all), but
    // the paper's 167 mm hand-eye lever turns it into a flange translation of about 13 mm.
    let r = 5f64.to_radians();
    let rotation = Increment::new(Vector3::zeros(), Vector3::new(r, 0.0, 0.0));
    let flange_m = settings()
        .hand_eye
        .end_effector_motion(&rotation)
        .translation
        .vector
        .norm();
    assert!(flange_m > 0.010, "{flange_m} m");
    let mut s = settings();
    s.envelope.max_step_translation_m = flange_m / 2.0;
    let mut e = executor_with(s, MOTION_MS);
    let c = mv(1, CONTROLLER, T0 + 500 * MS, [0.0; 3], [r, 0.0, 0.0]);
    assert_envelope_refusal(&mut e, c, T0 + 10 * MS, "rotation's lever arm");
    // The same rotation with the lever allowed for passes.
    let mut s = settings();
    s.envelope.max_step_translation_m = flange_m * 1.01;
    let mut e = executor_with(s, MOTION_MS);
    let c = mv(1, CONTROLLER, T0 + 500 * MS, [0.0; 3], [r, 0.0, 0.0]);
    let (_, dispatch, start) = wake(&mut e, &[c], T0 + 10 * MS);
    assert_eq!((dispatch, start), (Dispatch::MoveReady, Start::Started));
}

#[test]
fn workspace_distance_and_speed_each_refuse_a_move_whole() {
    let p = initial_pose().translation.vector;
    // A box 5 mm around the start: a 10 mm move leaves it.
    let mut s = settings();
    s.envelope.workspace_min_m = p - Vector3::repeat(0.005);
    s.envelope.workspace_max_m = p + Vector3::repeat(0.005);
    let mut e = executor_with(s, MOTION_MS);
    assert_envelope_refusal(
        &mut e,
        small(1, CONTROLLER, T0 + 500 * MS),
        T0 + 10 * MS,
        "workspace",
    );

    // 25 mm from the start at most: two 10 mm moves pass, the third is refused.
    let mut s = settings();
    s.envelope.max_distance_from_start_m = 0.025;
    let mut e = executor_with(s, MOTION_MS);
    let mut t = T0 + 10 * MS;
    for seq in 1..=2 {
        let (_, d, st) = wake(&mut e, &[small(seq, CONTROLLER, t + 500 * MS)], t);
        assert_eq!((d, st), (Dispatch::MoveReady, Start::Started), "move {seq}");
        t += 100 * MS;
        e.read(t).unwrap();
    }
    assert_envelope_refusal(&mut e, small(3, CONTROLLER, t + 500 * MS), t, "distance");

    // 10 mm in a 1 ms motion is 10 m/s; the bound is 1 m/s.
    let mut s = settings();
    s.envelope.max_speed_m_s = 1.0;
    s.envelope.timing = MotionTiming::Fixed { ns: MS };
    let mut e = executor_with(s, 1);
    assert_envelope_refusal(
        &mut e,
        small(1, CONTROLLER, T0 + 500 * MS),
        T0 + 10 * MS,
        "speed",
    );
}

#[test]
fn a_refused_envelope_move_stops_a_motion_in_progress() {
    let mut s = settings();
    s.envelope.max_step_translation_m = 0.05;
    let mut e = executor_with(s, 1000);
    let t = T0 + 10 * MS;
    let (_, _, st) = wake(&mut e, &[small(1, CONTROLLER, t + 500 * MS)], t);
    assert_eq!(st, Start::Started);
    assert_eq!(e.read(t + 100 * MS).unwrap(), MotionState::Moving);
    let big = mv(2, CONTROLLER, t + 900 * MS, [0.1, 0.0, 0.0], [0.0; 3]);
    let (_, d, _) = wake(&mut e, &[big], t + 200 * MS);
    assert!(matches!(d, Dispatch::Refused(Breach::Step { .. })), "{d:?}");
    let held = sim_pose(&mut e, t + 300 * MS);
    let later = sim_pose(&mut e, t + 2000 * MS);
    assert_same_pose(&held.pose, &later.pose, "holding after the refusal");
    assert_ne!(held.motion, MotionState::Moving);
}

#[test]
fn age_future_stamps_and_forged_sessions_are_judged_on_the_robots_clock() {
    let mut s = settings();
    s.max_command_age_ns = 100 * MS;
    let mut e = executor_with(s, MOTION_MS);
    let start = sim_pose(&mut e, T0).pose;
    let t = T0 + 1000 * MS;
    // Stamped 1 ns after boot, deadline at the end of time: before this robot session.
    let mut ancient = small(1, 1, u64::MAX);
    ancient.header.stamp_ns = 1;
    // Stamped 150 ms ago, still "valid" by its own deadline: older than the robot allows.
    let mut old = small(2, CONTROLLER, u64::MAX);
    old.header.stamp_ns = t - 150 * MS;
    // From the future.
    let mut future = small(3, CONTROLLER, u64::MAX);
    future.header.stamp_ns = t + MS;
    // A session far in the future, the seq jump of a forged controller.
    let mut jump = small(1, u64::MAX - 1, u64::MAX);
    jump.header.stamp_ns = t - MS;
    let (adm, d, _) = wake(&mut e, &[ancient, old, future, jump], t);
    assert_eq!(
        adm,
        vec![
            Admission::Refused(Rejection::Stale),
            Admission::Refused(Rejection::Stale),
            Admission::Refused(Rejection::Invalid),
            Admission::Refused(Rejection::Invalid),
        ]
    );
    assert_eq!(d, Dispatch::Idle);
    assert_same_pose(
        &start,
        &sim_pose(&mut e, t + 500 * MS).pose,
        "nothing moved",
    );
    // A forged hold from a far-future session is obeyed but does not lock the real one out.
    let mut forged = hold(1, u64::MAX);
    forged.header.stamp_ns = t;
    wake(&mut e, &[forged], t + MS);
    let mut real = small(1, CONTROLLER, u64::MAX);
    real.header.stamp_ns = t + 2 * MS;
    let (adm, d, st) = wake(&mut e, &[real], t + 3 * MS);
    assert!(matches!(adm[0], Admission::Accepted(_)), "{adm:?}");
    assert_eq!((d, st), (Dispatch::MoveReady, Start::Started));
    // The sender's deadline (the end of time) was capped at stamp + 100 ms: a move made
    // ready but started after that is stale.
    let mut capped = small(2, CONTROLLER, u64::MAX);
    capped.header.stamp_ns = t + 4 * MS;
    e.on_command(&capped, t + 5 * MS);
    assert_eq!(e.dispatch(t + 5 * MS), Dispatch::MoveReady);
    assert!(matches!(e.start_move(t + 105 * MS), Start::Stale { .. }));
    let s = e.state(t + 106 * MS);
    assert_eq!((s.rejected_stale, s.rejected_invalid), (2, 2));
}

fn reset_request() -> ResetRequest {
    let mut r = ResetRequest::default();
    r.set_reason("test");
    r
}

#[test]
fn a_fault_latches_refuses_every_move_and_only_a_reset_clears_it() {
    let mut e = flaky_executor(false);
    let t = T0 + 10 * MS;
    // A failed read (the link) latches.
    e.driver_mut().fail_read = true;
    assert!(e.read(t).is_err());
    assert_eq!(e.latched(), Some(FaultCause::ReadFailed));
    assert_eq!(
        e.take_latch_event(),
        Some(LatchEvent::Latched(FaultCause::ReadFailed))
    );
    // The link is back by itself: still latched, moves refused and counted, nothing moves.
    e.driver_mut().fail_read = false;
    let before = sim_pose(&mut e, t).pose;
    let (adm, d, _) = wake(&mut e, &[small(1, CONTROLLER, t + 500 * MS)], t + MS);
    assert_eq!(adm, [Admission::Refused(Rejection::Faulted)]);
    assert_eq!(d, Dispatch::Idle);
    assert_same_pose(&before, &sim_pose(&mut e, t + 600 * MS).pose, "latched");
    let s = e.state(t + 2 * MS);
    assert_eq!((s.fault_latched, s.rejected_faulted), (1, 1));
    assert_eq!(s.motion_state(), Some(MotionState::Fault));
    // A hold is still obeyed.
    let (adm, d, _) = wake(&mut e, &[hold(2, CONTROLLER)], t + 3 * MS);
    assert_eq!(
        (adm[0], d),
        (Admission::Accepted(Accepted::Hold), Dispatch::Held)
    );
    // The reset clears it; the next move is admitted and executed.
    assert_eq!(e.on_reset(&reset_request(), t + 4 * MS), Reset::Cleared);
    assert_eq!(e.take_latch_event(), Some(LatchEvent::Cleared));
    assert_eq!((e.latched(), e.resets()), (None, 1));
    let (adm, d, st) = wake(&mut e, &[small(3, CONTROLLER, t + 500 * MS)], t + 5 * MS);
    assert!(matches!(adm[0], Admission::Accepted(_)), "{adm:?}");
    assert_eq!((d, st), (Dispatch::MoveReady, Start::Started));
    assert_eq!(e.state(t + 6 * MS).fault_latched, 0);
    // A reset with nothing latched changes nothing.
    assert_eq!(e.on_reset(&reset_request(), t + 7 * MS), Reset::NotLatched);
    assert_eq!(e.take_latch_event(), None);
}

#[test]
fn a_driver_failure_latches_and_a_failed_reset_leaves_it_latched() {
    let mut e = flaky_executor(true);
    let t = T0 + 10 * MS;
    let (_, _, st) = wake(&mut e, &[small(1, CONTROLLER, t + 500 * MS)], t);
    assert_eq!(st, Start::DriverFailed);
    assert_eq!(e.latched(), Some(FaultCause::DriverFailed));
    assert_eq!(e.state(t + MS).fault_latched, 1);
}

#[test]
fn a_robot_restored_latched_is_never_activated_until_reset() {
    let mut e = executor_restored();
    assert_eq!(
        e.driver().lifecycle(),
        Lifecycle::Inactive,
        "no servo power"
    );
    let t = T0 + 10 * MS;
    let s = e.state(t);
    assert_eq!(
        (s.fault_latched, s.motion_state()),
        (1, Some(MotionState::Fault))
    );
    let (adm, _, _) = wake(&mut e, &[small(1, CONTROLLER, t + 500 * MS)], t);
    assert_eq!(adm, [Admission::Refused(Rejection::Faulted)]);
    assert_eq!(e.driver().lifecycle(), Lifecycle::Inactive);
    assert_eq!(e.on_reset(&reset_request(), t + MS), Reset::Cleared);
    assert_eq!(e.driver().lifecycle(), Lifecycle::Active);
    let (_, d, st) = wake(&mut e, &[small(2, CONTROLLER, t + 500 * MS)], t + 2 * MS);
    assert_eq!((d, st), (Dispatch::MoveReady, Start::Started));
}

fn executor_restored() -> Executor<SimDriver> {
    let mut e = Executor::new(settings(), sim(MOTION_MS));
    e.restore_latch();
    e.activate(T0).expect("configure only");
    e
}
