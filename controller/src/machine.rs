//! The controller's state machine, free of IPC so it can be driven by tests.
//!
//! Idle → DepthProbe → Servoing → Converged, with Holding (no valid frame within the feature
//! deadline, a robot that does not execute, a step that fails a check with the default `hold`
//! policy, a step the field-of-view guard cannot make safe, or, in stream mode, a RobotState
//! too old to move on) and Fault (a `fault` policy
//! violation, a failed probe, or too many steps; final: [`Machine::exit_code`] 1). A step that
//! fails a check never becomes a motion unless `violation_policy = "warn"` says so. The run
//! loop feeds it RobotStates, FeatureFrames and clock ticks, sends the command it puts in its
//! outbox and the status it says is due, and exits when [`Machine::should_exit`].
//!
//! It reads no clock. Every call is given the time (`now_ns`, CLOCK_MONOTONIC ns as in the
//! messages' stamps): the time the input was read (a frame's, for [`Machine::on_frame`]) or
//! of the decision. The one measurement the
//! machine makes of itself, a step's compute time against `compute_budget_ns`, reads the
//! `clock` that [`Machine::decide`] is given; tests pass a fake one.
//!
//! Servoing has two phases ([`servo::convergence::Tracker`]): the paper's threshold ends the
//! coarse one, the fine one goes on to `law.fine_threshold_px` at the fine gain. The depths
//! come from the probe (or `depth = { start_m }`'s guess) and are re-estimated from every
//! executed motion.
//!
//! Nothing here allocates after construction: features and depths live on the stack, and the
//! summary rows go into a vector reserved for `max_steps` rows up front.
//!
//! The in-process simulation (`crate::sim`: the study, the demo's `--in-process`) drives this
//! same machine against a simulated plant; its one extra, [`Machine::with_depth_oracle`] (true
//! depths given with each frame), is not reachable from controller.toml.

use ipc_types::msg::{MAX_ABS_NORMALIZED, MAX_ABS_PIXEL, MAX_FRAME_RATE_HZ, MIN_POINT_SEPARATION};
use ipc_types::{
    ControllerState, ControllerStatus, FeatureFrame, FrameStatus, Header, MAX_POINTS, PoseCommand,
    RobotState, ServoMode, services,
};
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
use servo::convergence::{Frame as TrackerFrame, Phase, Tracker};
use servo::depth::DepthEstimator;
use servo::{Depths, Features, Increment, LawInput, Servo, ServoError};
use tracing::{debug, error, info, warn};

use crate::config::{DepthSource, Policy, Settings};

/// One summary row per commanded step (`--summary`, [`crate::summary::Summary::rows`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub step: u64,
    pub frame_seq: u64,
    pub command_seq: u64,
    pub error: f64,
    pub translation_m: [f64; 3],
    pub rotation_rad: [f64; 3],
    pub k: f64,
    pub lambda: f64,
    pub limited: bool,
    /// Valid points in the frame the step was computed from (a count, not a flag).
    pub features_in_view: u8,
    pub mean_depth_m: f64,
    pub compute_us: f64,
    /// The convergence phase the step was computed in.
    #[serde(default)]
    pub phase: StepPhase,
}

/// The convergence phase of a step ([`servo::convergence::Phase`] while stepping).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StepPhase {
    /// Before the paper's threshold.
    #[default]
    Coarse,
    /// Past it: the fine phase (on the average of the frames once within 3 × the fine
    /// threshold).
    Fine,
}

/// Message counts for the summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    pub features: u64,
    pub commands: u64,
    pub states: u64,
}

/// A frame that passed validation.
#[derive(Debug, Clone, Copy)]
struct Frame {
    features: Features,
    frame_seq: u64,
    robot_state_seq: u64,
    capture_ns: u64,
    received_ns: u64,
    n_valid: u8,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pending {
    Probe,
    Step,
    Hold,
}

/// A command sent and not yet seen executed and at rest.
#[derive(Debug, Clone, Copy)]
struct Awaiting {
    seq: u64,
    sent_ns: u64,
    kind: Pending,
}

/// The last motion command, kept to update the depths from the frame after it.
#[derive(Debug, Clone, Copy)]
struct LastMotion {
    seq: u64,
    increment: Increment,
    before: Features,
    /// `header.seq` of the first RobotState showing it executed and at rest.
    done_state_seq: Option<u64>,
}

/// Which limit a step broke.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Violation {
    Monitor,
    ComputeTime,
    CyclePeriod,
    FrameAge,
}

impl Violation {
    fn name(self) -> &'static str {
        match self {
            Self::Monitor => "monitor limit",
            Self::ComputeTime => "compute budget",
            Self::CyclePeriod => "cycle time",
            Self::FrameAge => "frame age",
        }
    }
}

/// Why the machine went to Fault ([`Machine::fault_reason`]).
#[derive(Debug, Clone, PartialEq)]
pub enum FaultReason {
    /// `max_steps` steps without convergence.
    MaxSteps,
    /// The depth probe failed three times; the last failure.
    ProbeFailed(ServoError),
    /// A step failed a check with `violation_policy = "fault"`.
    Violation(Violation),
}

/// Why a frame was rejected (each reason has its counter in ControllerStatus).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Rejection {
    /// Unknown status byte, or a point count above capacity.
    Malformed,
    /// An older camera session, a newer one while the current one still sends, a seq not
    /// after the last accepted one, or one further ahead than a camera can have published
    /// since ([`max_seq_jump`]).
    Sequence,
    /// A stamp not after the last accepted one, captured after publication, or a stamp or
    /// session later than the controller's clock.
    Stamp,
    NonFinite(usize),
    TooFewPoints,
    OutOfRange(usize),
    Duplicate(usize, usize),
}

impl Rejection {
    fn why(self) -> &'static str {
        match self {
            Self::Malformed => "unknown status byte or point count above capacity",
            Self::Sequence => {
                "older camera session, a newer one while the current one still sends, sequence \
                 not after the last, or jumping further ahead than the camera can have published"
            }
            Self::Stamp => {
                "stamp not after the last, captured after publication, or later than now"
            }
            Self::NonFinite(_) => "non-finite point",
            Self::TooFewPoints => "too few points",
            Self::OutOfRange(_) => "coordinate out of range",
            Self::Duplicate(..) => "duplicated point",
        }
    }
}

pub struct Machine {
    s: Settings,
    servo: Servo,
    estimator: Option<DepthEstimator>,
    session_ns: u64,
    state: ControllerState,
    status: ControllerStatus,
    outbox: Option<PoseCommand>,
    status_dirty: bool,
    /// `header.seq` of the last status handed out, and when.
    status_seq: u64,
    last_status_ns: u64,
    exit: bool,
    converged: bool,

    // Frame stream bookkeeping.
    frame_session: u64,
    last_frame_seq: u64,
    last_frame_stamp: u64,
    /// When the last accepted frame was received (`now_ns` of its `on_frame`).
    last_frame_ns: u64,
    latest: Option<Frame>,
    last_used_frame_seq: u64,
    last_valid_ns: u64,

    // Robot bookkeeping.
    robot: Option<RobotState>,
    cmd_seq: u64,
    awaiting: Option<Awaiting>,
    /// Frames must have been captured at or after this RobotState to be used.
    required_state_seq: u64,
    last_motion: Option<LastMotion>,
    probe_before: Option<Features>,
    probes: u32,
    last_step_ns: u64,
    /// `now_ns` of the last [`Machine::decide`] and of the one before it: a frame received
    /// before the previous decision waited (for the robot), and is not charged that wait.
    last_decide_ns: u64,
    prev_decide_ns: u64,

    fault: Option<FaultReason>,
    /// The error the servo core last refused a step with (law or monitor), until a step is
    /// commanded again.
    refusal: Option<ServoError>,
    /// Depths come with the frames ([`Machine::with_depth_oracle`]), not from `s.depth`.
    depth_oracle: bool,
    /// The oracle's depths for the frame `frame_seq` (the first field).
    oracle_depths: Option<(u64, Depths)>,

    /// Two-phase convergence (coarse: the paper's threshold; fine: `law.fine_threshold_px`).
    tracker: Tracker,
    /// Servo steps when the fine phase began (`None`: still coarse).
    fine_from_step: Option<u64>,

    rows: Vec<Row>,
    pub counts: Counts,
}

impl Machine {
    pub fn new(s: Settings, session_ns: u64) -> Result<Self, ServoError> {
        let servo = Servo::new(s.servo)?;
        let estimator = match s.depth {
            DepthSource::Estimated(cfg) => Some(DepthEstimator::new(cfg)?),
            DepthSource::Tracked { config, start } => {
                let mut e = DepthEstimator::new(config)?;
                e.seed(start)?;
                Some(e)
            }
            DepthSource::Constant(_) => None,
        };
        let rows = Vec::with_capacity(s.max_steps as usize + 1);
        let status = ControllerStatus {
            session_ns,
            state: ControllerState::Idle.as_u8(),
            mode: s.mode.as_u8(),
            ..Default::default()
        };
        Ok(Self {
            s,
            servo,
            estimator,
            session_ns,
            state: ControllerState::Idle,
            status,
            outbox: None,
            status_dirty: true,
            status_seq: 0,
            last_status_ns: 0,
            exit: false,
            converged: false,
            frame_session: 0,
            last_frame_seq: 0,
            last_frame_stamp: 0,
            last_frame_ns: 0,
            latest: None,
            last_used_frame_seq: 0,
            last_valid_ns: 0,
            robot: None,
            cmd_seq: 0,
            awaiting: None,
            required_state_seq: 0,
            last_motion: None,
            probe_before: None,
            probes: 0,
            last_step_ns: 0,
            last_decide_ns: 0,
            prev_decide_ns: 0,
            fault: None,
            refusal: None,
            depth_oracle: false,
            oracle_depths: None,
            tracker: Tracker::default(),
            fine_from_step: None,
            rows,
            counts: Counts::default(),
        })
    }

    /// Simulation only (`controller::sim`, the study's true depths); no controller.toml
    /// selects it. A machine whose depths are the ones given with each frame
    /// ([`Machine::on_frame_with_depths`]) instead of `s.depth`: no probe, no estimate, and no
    /// step on a frame that came without them. Everything else is [`Machine::new`]'s.
    pub fn with_depth_oracle(s: Settings, session_ns: u64) -> Result<Self, ServoError> {
        let mut m = Self::new(s, session_ns)?;
        m.estimator = None;
        m.depth_oracle = true;
        Ok(m)
    }

    pub fn settings(&self) -> &Settings {
        &self.s
    }
    pub fn state(&self) -> ControllerState {
        self.state
    }
    /// The daemon should stop: converged (with `exit_on_converged`) or faulted. The hold that
    /// goes with either is in the outbox first ([`Machine::take_command`]).
    pub fn should_exit(&self) -> bool {
        self.exit
    }
    /// The exit code once [`Machine::should_exit`]: 0 converged, 1 faulted (so systemd's
    /// `Restart=on-failure` and an operator see it); `None` while running.
    pub fn exit_code(&self) -> Option<u8> {
        self.exit
            .then_some(u8::from(self.state == ControllerState::Fault))
    }
    pub fn converged(&self) -> bool {
        self.converged
    }
    /// Why the machine faulted; `None` unless it is in Fault.
    pub fn fault_reason(&self) -> Option<&FaultReason> {
        self.fault.as_ref()
    }
    /// The error the servo core (law or monitor) last refused a step with, if no step has
    /// been commanded since.
    pub fn last_refusal(&self) -> Option<&ServoError> {
        self.refusal.as_ref()
    }
    /// The depths a step on the current frame uses (the last step's, right after it): the
    /// estimate, the constant or the oracle's; `None` before the first estimate.
    pub fn depths(&self) -> Option<&Depths> {
        if self.depth_oracle {
            return self.oracle_depths.as_ref().map(|(_, d)| d);
        }
        match (&self.estimator, &self.s.depth) {
            (Some(e), _) => e.depths(),
            (None, DepthSource::Constant(d)) => Some(d),
            (None, DepthSource::Estimated(_) | DepthSource::Tracked { .. }) => None,
        }
    }
    /// Stream-mode steps turned into a hold because the newest RobotState was too old.
    /// (`ControllerStatus.robot_state_age_holds`, the summary's `violations.robot_state_age`.)
    pub fn robot_state_age_violations(&self) -> u32 {
        self.status.robot_state_age_holds
    }
    /// The convergence phase the last step's frame was in.
    pub fn phase(&self) -> Phase {
        self.tracker.phase()
    }
    /// Frames the fine phase has averaged so far (0 before it settles).
    pub fn averaged_frames(&self) -> u32 {
        self.tracker.averaged_frames()
    }
    /// Servo steps commanded in the coarse phase and in the fine phase (so far).
    pub fn phase_steps(&self) -> (u64, u64) {
        let n = self.status.step;
        match self.fine_from_step {
            Some(k) => (k, n - k),
            None => (n, 0),
        }
    }
    pub fn rows(&self) -> &[Row] {
        &self.rows
    }
    pub fn status_snapshot(&self) -> &ControllerStatus {
        &self.status
    }
    pub fn take_command(&mut self) -> Option<PoseCommand> {
        let c = self.outbox.take();
        if c.is_some() {
            self.counts.commands += 1;
        }
        c
    }

    /// The status to publish now, if one is due: after every change, and at least every
    /// `status_period_ns` (the robot's controller watch and the status readers count on it).
    pub fn status_due(&mut self, now_ns: u64) -> Option<ControllerStatus> {
        let due = core::mem::take(&mut self.status_dirty)
            || now_ns.saturating_sub(self.last_status_ns) >= self.s.status_period_ns;
        due.then(|| {
            self.last_status_ns = now_ns;
            self.status(now_ns)
        })
    }

    /// The status message to publish now, due or not (the last one, at exit).
    pub fn status(&mut self, now_ns: u64) -> ControllerStatus {
        self.status_seq += 1;
        self.status.header = Header {
            seq: self.status_seq,
            stamp_ns: now_ns,
        };
        self.status.state = self.state.as_u8();
        self.status.command_seq = self.cmd_seq;
        self.status
    }

    fn set_state(&mut self, next: ControllerState) {
        if next != self.state {
            info!(
                from = self.state.name(),
                to = next.name(),
                "controller state"
            );
            self.state = next;
            self.status_dirty = true;
        }
    }

    fn command(&mut self, now_ns: u64, frame_seq: u64, inc: &Increment, hold: bool) -> u64 {
        self.cmd_seq += 1;
        let (k, lambda) = (self.status.k, self.status.lambda);
        self.outbox = Some(PoseCommand {
            header: Header {
                seq: self.cmd_seq,
                stamp_ns: now_ns,
            },
            session_ns: self.session_ns,
            frame_seq,
            deadline_ns: now_ns.saturating_add(self.s.command_deadline_ns),
            translation_m: [inc.translation.x, inc.translation.y, inc.translation.z],
            rotation_rad: [inc.rotation.x, inc.rotation.y, inc.rotation.z],
            k,
            lambda,
            hold: u8::from(hold),
            _pad: [0; 7],
        });
        self.status_dirty = true;
        self.cmd_seq
    }

    /// Awaits the reply to `seq`, a hold or the probe (no servo step): no motion of a step is
    /// in flight, and the step clock starts afresh.
    fn await_non_step(&mut self, seq: u64, now_ns: u64, kind: Pending) {
        self.awaiting = Some(Awaiting {
            seq,
            sent_ns: now_ns,
            kind,
        });
        self.last_motion = None;
        self.last_step_ns = 0;
    }

    /// Commands a hold and waits in `next` (Holding or Fault). Fault is final: the daemon sends
    /// the hold and exits with code 1 ([`Machine::exit_code`]).
    pub fn hold(&mut self, now_ns: u64, next: ControllerState) {
        let seq = self.command(now_ns, 0, &Increment::ZERO, true);
        self.await_non_step(seq, now_ns, Pending::Hold);
        if next == ControllerState::Holding && self.state != ControllerState::Holding {
            self.status.holds = self.status.holds.saturating_add(1);
        }
        if next == ControllerState::Fault {
            self.converged = false;
            self.exit = true;
        }
        self.set_state(next);
    }

    /// A RobotState received at `now_ns`.
    pub fn on_robot_state(&mut self, st: &RobotState, now_ns: u64) {
        self.counts.states += 1;
        // A restarted robot numbers its states from 1 again: a frame requirement expressed in
        // the old robot's numbering would never be met.
        if let Some(prev) = self.robot
            && st.session_ns != prev.session_ns
        {
            info!("robot session changed (robot restarted)");
            self.required_state_seq = self.required_state_seq.min(st.header.seq);
            // Its pose may have jumped (a restarted simulation starts at its initial pose, a
            // real robot may have been moved by hand): a probe or motion in flight and the
            // depths estimated so far say nothing about the new pose. Updating them across the
            // jump corrupted the estimate (an ill-conditioned interaction matrix, no
            // convergence ever): forget them, hold, and probe again from Holding.
            self.probe_before = None;
            self.probes = 0;
            if let Some(est) = self.estimator.as_mut() {
                est.reset();
            }
            if matches!(
                self.state,
                ControllerState::Servoing
                    | ControllerState::DepthProbe
                    | ControllerState::Converged
            ) {
                self.hold(now_ns, ControllerState::Holding);
            }
        }
        let mine = st.command_session_ns == self.session_ns;
        if let Some(a) = self.awaiting
            && mine
            && st.last_command_seq >= a.seq
            && st.at_rest()
        {
            self.awaiting = None;
            self.required_state_seq = st.header.seq;
            debug!(seq = a.seq, state_seq = st.header.seq, "command executed");
        }
        if let Some(lm) = &mut self.last_motion
            && lm.done_state_seq.is_none()
            && mine
            && st.last_command_seq == lm.seq
            && st.at_rest()
        {
            lm.done_state_seq = Some(st.header.seq);
        }
        if st.motion_state() == Some(ipc_types::MotionState::Fault)
            && !matches!(
                self.state,
                ControllerState::Holding | ControllerState::Fault
            )
        {
            warn!("the robot reports a fault: holding");
            self.robot = Some(*st);
            self.hold(now_ns, ControllerState::Holding);
            return;
        }
        self.robot = Some(*st);
    }

    /// Validates a frame received at `now_ns` (read the clock when the frame is read, so an
    /// honest stamp is never later); a valid one becomes the latest usable frame.
    ///
    /// Every check runs before anything of the frame is stored: a rejected frame changes
    /// nothing but its rejection counter (and `counts.features`), so a hostile frame cannot
    /// move the camera session, the sequence number or the stamp the next frames are judged
    /// against. A `lost` frame is a valid report of no pattern: it moves the numbering only.
    pub fn on_frame(&mut self, f: &FeatureFrame, now_ns: u64) {
        self.counts.features += 1;
        match self.check_frame(f, now_ns) {
            Err(reason) => self.count_rejection(reason, f.header.seq),
            Ok(accepted) => {
                // Numbering: only a frame that passed every check gets here.
                if f.session_ns > self.frame_session && self.frame_session != 0 {
                    info!("camera session changed (camera restarted)");
                }
                self.frame_session = f.session_ns;
                self.last_frame_seq = f.header.seq;
                self.last_frame_stamp = f.header.stamp_ns;
                self.last_frame_ns = now_ns;
                let Some((features, n_valid)) = accepted else {
                    debug!(seq = f.header.seq, "pattern lost");
                    return;
                };
                self.status.features_in_view = n_valid;
                self.status.feature_error = features.max_abs_error(&self.s.desired);
                self.latest = Some(Frame {
                    features,
                    frame_seq: f.frame_seq,
                    robot_state_seq: f.robot_state_seq,
                    capture_ns: f.capture_ns,
                    received_ns: now_ns,
                    n_valid,
                });
                self.last_valid_ns = now_ns;
            }
        }
    }

    /// [`Machine::on_frame`] with the true depths of the frame's points, for a machine built
    /// [`Machine::with_depth_oracle`] (otherwise the depths are ignored). Simulation only.
    pub fn on_frame_with_depths(&mut self, f: &FeatureFrame, depths: &Depths, now_ns: u64) {
        self.on_frame(f, now_ns);
        if self.depth_oracle && self.latest.is_some_and(|l| l.frame_seq == f.frame_seq) {
            self.oracle_depths = Some((f.frame_seq, *depths));
        }
    }

    fn count_rejection(&mut self, r: Rejection, seq: u64) {
        let st = &mut self.status;
        let counter = match r {
            Rejection::Malformed => &mut st.rejected_malformed,
            Rejection::Sequence => &mut st.rejected_sequence,
            Rejection::Stamp => &mut st.rejected_stamp,
            Rejection::NonFinite(_) => &mut st.rejected_non_finite,
            Rejection::TooFewPoints => &mut st.rejected_too_few_points,
            Rejection::OutOfRange(_) => &mut st.rejected_out_of_range,
            Rejection::Duplicate(..) => &mut st.rejected_duplicate,
        };
        *counter = counter.saturating_add(1);
        match r {
            // Partial views are routine (the pattern leaving the image): not a warning.
            Rejection::TooFewPoints => debug!(seq, "frame rejected: {}", r.why()),
            Rejection::NonFinite(i) | Rejection::OutOfRange(i) => {
                warn!(seq, point = i, "frame rejected: {}", r.why());
            }
            Rejection::Duplicate(i, j) => {
                warn!(seq, first = i, second = j, "frame rejected: {}", r.why());
            }
            _ => warn!(
                seq,
                last_seq = self.last_frame_seq,
                "frame rejected: {}",
                r.why()
            ),
        }
    }

    /// Every check of a frame, storing nothing: `Ok(None)` for a valid `lost` frame,
    /// `Ok(Some((features, valid points)))` for a usable one.
    fn check_frame(
        &self,
        f: &FeatureFrame,
        now_ns: u64,
    ) -> Result<Option<(Features, u8)>, Rejection> {
        let status = f.status().ok_or(Rejection::Malformed)?;
        if usize::from(f.point_count) > MAX_POINTS {
            return Err(Rejection::Malformed);
        }
        // All stamps are this machine's CLOCK_MONOTONIC: a frame published, captured or of a
        // session started later than now is a lie (a session of 2^64 − 1 would lock the real
        // camera out as "older").
        if f.header.stamp_ns > now_ns
            || f.capture_ns > now_ns
            || f.session_ns > now_ns
            || f.capture_ns > f.header.stamp_ns
        {
            return Err(Rejection::Stamp);
        }
        if f.session_ns < self.frame_session {
            return Err(Rejection::Sequence);
        }
        // A restarted camera (a newer session) numbers its frames from 1 again, from its start.
        let new_session = f.session_ns > self.frame_session;
        // A camera's session ends when the camera dies: a newer session while the current one
        // still sends (a frame accepted within the feature deadline) is a forgery that would
        // make every later frame of the real camera "an older session". A restarted camera is
        // taken once its predecessor has been silent that long (the controller holds by then).
        if new_session
            && self.frame_session != 0
            && now_ns.saturating_sub(self.last_frame_ns) <= self.s.feature_deadline_ns
        {
            return Err(Rejection::Sequence);
        }
        let (last_seq, last_stamp) = if new_session {
            (0, 0)
        } else {
            (self.last_frame_seq, self.last_frame_stamp)
        };
        if f.header.seq <= last_seq {
            return Err(Rejection::Sequence);
        }
        let since_ns = if new_session {
            f.session_ns
        } else {
            last_stamp
        };
        if f.header.seq - last_seq > max_seq_jump(f.header.stamp_ns.saturating_sub(since_ns)) {
            return Err(Rejection::Sequence);
        }
        if f.header.stamp_ns <= last_stamp {
            return Err(Rejection::Stamp);
        }
        if status == FrameStatus::Lost {
            return Ok(None);
        }
        let n = self.s.desired.len();
        let mut xy = [Vector2::zeros(); MAX_POINTS];
        for (i, p) in xy.iter_mut().enumerate().take(n) {
            let [x, y] = f.normalized[i];
            let [u, v] = f.pixels[i];
            if f.valid[i] != 0
                && !(x.is_finite() && y.is_finite() && u.is_finite() && v.is_finite())
            {
                return Err(Rejection::NonFinite(i));
            }
            *p = Vector2::new(x, y);
        }
        // The law pairs point i with desired point i: every desired point must be seen.
        if usize::from(f.point_count) < n || f.valid[..n].contains(&0) {
            return Err(Rejection::TooFewPoints);
        }
        // Finite but physically impossible: a corrupt or hostile frame, not a detection.
        if let Some(i) = (0..n).find(|&i| {
            let [u, v] = f.pixels[i];
            xy[i].x.abs() > MAX_ABS_NORMALIZED
                || xy[i].y.abs() > MAX_ABS_NORMALIZED
                || u.abs() > MAX_ABS_PIXEL
                || v.abs() > MAX_ABS_PIXEL
        }) {
            return Err(Rejection::OutOfRange(i));
        }
        // The same point twice makes the interaction matrix rank-deficient.
        if let Some((i, j)) = (0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .find(|&(i, j)| (xy[i] - xy[j]).amax() < MIN_POINT_SEPARATION)
        {
            return Err(Rejection::Duplicate(i, j));
        }
        let features = Features::from_iter_checked("frame", xy[..n].iter().copied())
            .map_err(|_| Rejection::NonFinite(0))?;
        // Bounded by MAX_POINTS.
        Ok(Some((features, f.valid_count() as u8)))
    }

    /// Time-driven checks: the feature deadline and the robot timeout.
    pub fn on_tick(&mut self, now_ns: u64) {
        let servoing = matches!(
            self.state,
            ControllerState::Servoing | ControllerState::DepthProbe | ControllerState::Converged
        );
        if servoing
            && !self.exit
            && now_ns.saturating_sub(self.last_valid_ns) > self.s.feature_deadline_ns
        {
            warn!(
                deadline_ms = self.s.feature_deadline_ns / 1_000_000,
                "no valid frame within the feature deadline: holding"
            );
            if self.state == ControllerState::DepthProbe {
                self.probe_before = None;
            }
            self.hold(now_ns, ControllerState::Holding);
            return;
        }
        if let Some(a) = self.awaiting
            && now_ns.saturating_sub(a.sent_ns) > self.s.robot_timeout_ns
        {
            match a.kind {
                // Re-send: a restarted robot never saw the first one.
                Pending::Hold => {
                    let next = self.state;
                    self.hold(now_ns, next);
                }
                Pending::Probe | Pending::Step => {
                    warn!(
                        seq = a.seq,
                        "the robot did not execute the command in time: holding"
                    );
                    self.probe_before = None;
                    self.hold(now_ns, ControllerState::Holding);
                }
            }
        }
    }

    /// The newest valid frame if it may be used now.
    fn usable_frame(&self) -> Option<Frame> {
        let f = self.latest?;
        (f.frame_seq != self.last_used_frame_seq && f.robot_state_seq >= self.required_state_seq)
            .then_some(f)
    }

    fn robot_at_rest(&self) -> bool {
        self.robot.is_some_and(|r| r.at_rest())
    }

    /// Stream mode: the age (by its stamp, the robot's CLOCK_MONOTONIC) of the newest
    /// RobotState if it is older than `max_robot_state_age_ns`, or `u64::MAX` without one.
    /// Step mode waits for a RobotState showing each command executed instead (and
    /// `robot_timeout_ns` when none comes), so it has no such bound.
    fn stale_robot_state(&self, now_ns: u64) -> Option<u64> {
        if self.s.mode != ServoMode::Stream {
            return None;
        }
        let age = self
            .robot
            .map_or(u64::MAX, |r| now_ns.saturating_sub(r.header.stamp_ns));
        (age > self.s.max_robot_state_age_ns).then_some(age)
    }

    /// Acts on the current situation at `now_ns`: starts a probe, takes a step, or waits.
    /// `clock` is read once per step, after the law, for the step's compute time: from the
    /// frame's receipt ([`Machine::on_frame`]'s `now_ns`), or, for a frame that was already
    /// there at the previous decision and had to wait (for the robot to execute or report),
    /// from this decision's `now_ns` (the wait is the frame age's to judge, not the compute
    /// budget's). The daemon passes `ipc_types::ipc::monotonic_ns`.
    pub fn decide(&mut self, now_ns: u64, clock: impl FnOnce() -> u64) {
        self.prev_decide_ns = core::mem::replace(&mut self.last_decide_ns, now_ns);
        if self.exit || self.outbox.is_some() {
            return;
        }
        match self.state {
            ControllerState::Fault => {}
            ControllerState::Idle | ControllerState::Holding => {
                // Nothing moves yet: wait (uncounted) for a RobotState fresh enough to move on.
                if self.awaiting.is_some()
                    || !self.robot_at_rest()
                    || self.stale_robot_state(now_ns).is_some()
                {
                    return;
                }
                let Some(f) = self.usable_frame() else { return };
                if now_ns.saturating_sub(f.capture_ns) > self.s.max_frame_age_ns {
                    return;
                }
                let needs_probe = self
                    .estimator
                    .as_ref()
                    .is_some_and(|e| e.depths().is_none());
                if needs_probe {
                    self.start_probe(now_ns, &f);
                } else {
                    self.set_state(ControllerState::Servoing);
                    self.step(now_ns, &f, clock);
                }
            }
            ControllerState::DepthProbe => {
                if self.awaiting.is_some() {
                    return;
                }
                let Some(f) = self.usable_frame() else { return };
                let (Some(before), Some(est)) = (self.probe_before, self.estimator.as_mut()) else {
                    return;
                };
                let probe = est.config().probe;
                match est.update(&before, &f.features, &probe) {
                    Ok(u) => {
                        let z = est.depths().map_or(0.0, mean);
                        info!(
                            estimated = u.estimated,
                            mean_depth_m = z,
                            "depth probe done"
                        );
                        self.set_state(ControllerState::Servoing);
                        self.step(now_ns, &f, clock);
                    }
                    Err(e) if self.probes < 3 => {
                        warn!("depth probe failed ({e}): probing again");
                        self.start_probe(now_ns, &f);
                    }
                    Err(e) => {
                        error!("depth probe failed three times ({e}): fault");
                        self.last_used_frame_seq = f.frame_seq;
                        self.fault = Some(FaultReason::ProbeFailed(e));
                        self.hold(now_ns, ControllerState::Fault);
                    }
                }
            }
            ControllerState::Servoing => {
                if self.s.mode == ServoMode::Step && self.awaiting.is_some() {
                    return;
                }
                if let Some(f) = self.usable_frame() {
                    self.step(now_ns, &f, clock);
                }
            }
            ControllerState::Converged => {
                // Not exiting: watch, and resume if the view drifts (with hysteresis).
                if let Some(f) = self.usable_frame() {
                    self.last_used_frame_seq = f.frame_seq;
                    let thr = self.s.servo.convergence.threshold;
                    if f.features.max_abs_error(&self.s.desired) > 1.5 * thr
                        && self.awaiting.is_none()
                    {
                        self.set_state(ControllerState::Servoing);
                        self.converged = false;
                        self.tracker.reset();
                        self.fine_from_step = None;
                    }
                }
            }
        }
    }

    fn start_probe(&mut self, now_ns: u64, f: &Frame) {
        let Some(est) = &self.estimator else { return };
        let probe = est.config().probe;
        self.probes += 1;
        self.last_used_frame_seq = f.frame_seq;
        self.probe_before = Some(f.features);
        self.status.k = 0.0;
        self.status.lambda = 0.0;
        let seq = self.command(now_ns, f.frame_seq, &probe, false);
        self.await_non_step(seq, now_ns, Pending::Probe);
        info!(seq, "depth probe sent");
        self.set_state(ControllerState::DepthProbe);
    }

    /// A step the servo core refused: counted, kept as the last refusal, and acted on by
    /// kind. A monitor violation is a check that failed (`violation_policy`); no scale of the
    /// step that keeps the view holds, to try again on the next frame; any other (degenerate
    /// geometry, an ill-conditioned matrix) sends nothing for this frame.
    fn refused_step(&mut self, now_ns: u64, e: ServoError) {
        let monitor = matches!(e, ServoError::MonitorViolation { .. });
        let view = matches!(e, ServoError::FieldOfView { .. });
        let counter = if monitor {
            &mut self.status.monitor_violations
        } else {
            &mut self.status.law_errors
        };
        *counter = counter.saturating_add(1);
        warn!("the law refused the step: {e}");
        self.refusal = Some(e);
        if monitor {
            self.violation(now_ns, Violation::Monitor);
        } else if view {
            self.hold(now_ns, ControllerState::Holding);
        }
    }

    /// Handles a violation by policy; returns true if the step must not be commanded.
    fn violation(&mut self, now_ns: u64, v: Violation) -> bool {
        warn!(what = v.name(), policy = ?self.s.policy, "limit violated");
        match self.s.policy {
            Policy::Warn => false,
            Policy::Hold => {
                self.hold(now_ns, ControllerState::Holding);
                true
            }
            Policy::Fault => {
                self.fault = Some(FaultReason::Violation(v));
                self.hold(now_ns, ControllerState::Fault);
                true
            }
        }
    }

    fn step(&mut self, now_ns: u64, f: &Frame, clock: impl FnOnce() -> u64) {
        self.last_used_frame_seq = f.frame_seq;
        // The last motion, if this frame was captured after it finished: the depth update and
        // the fine phase's average use it.
        let executed = self.last_motion.take().filter(|lm| {
            lm.done_state_seq
                .is_some_and(|done| f.robot_state_seq >= done)
        });
        if let Some(lm) = &executed
            && let Some(est) = self.estimator.as_mut()
            && let Err(e) = est.update(&lm.before, &f.features, &lm.increment)
        {
            debug!("depth update skipped: {e}");
        }
        let depths: Depths = match (&self.estimator, &self.s.depth) {
            _ if self.depth_oracle => match self.oracle_depths {
                Some((seq, d)) if seq == f.frame_seq => d,
                _ => return,
            },
            (Some(e), _) => match e.depths() {
                Some(d) => *d,
                None => return,
            },
            (None, DepthSource::Constant(d)) => *d,
            (None, DepthSource::Estimated(_) | DepthSource::Tracked { .. }) => return,
        };
        self.status.mean_depth_m = mean(&depths);
        // Stack copies, so the checks below may borrow `self` mutably.
        let (desired, desired_depths) = (self.s.desired, self.s.desired_depths);
        let error = f.features.max_abs_error(&desired);
        self.status.feature_error = error;
        self.status.frame_seq = f.frame_seq;
        let was_coarse = self.tracker.phase() == Phase::Coarse;
        // The fine phase is millimetres from the taught pose: its average is carried, and its
        // pose uncertainty computed, with the taught depths (exact there; the estimate, from
        // the coarse phase's parallax, is a few per cent off), else with the step's.
        let fine_depths = desired_depths
            .as_ref()
            .filter(|d| d.len() == f.features.len())
            .unwrap_or(&depths);
        let frame = TrackerFrame {
            current: &f.features,
            desired: &desired,
            depths: fine_depths,
            motion: executed.as_ref().map(|lm| (&lm.increment, fine_depths)),
        };
        let phase = match self.tracker.update(&self.s.servo.convergence, &frame) {
            Ok(p) => p,
            Err(e) => {
                // The average could not be carried (a point predicted behind the camera):
                // start it again from the next frame.
                debug!("fine-phase average restarted: {e}");
                self.tracker.restart_average();
                self.tracker.phase()
            }
        };
        // In the fine phase the law acts on the average of the frames, not on this one.
        let features = self.tracker.estimate().copied().unwrap_or(f.features);
        let input = LawInput {
            features: &features,
            desired: &desired,
            depths: &depths,
            desired_depths: desired_depths.as_ref(),
        };
        if was_coarse && phase != Phase::Coarse {
            self.fine_from_step = Some(self.status.step);
            if phase == Phase::Fine {
                info!(
                    steps = self.status.step,
                    error, "coarse phase done: fine phase"
                );
            }
        }
        if phase == Phase::Done {
            info!(steps = self.status.step, error, "converged");
            self.converged = true;
            let exit = self.s.exit_on_converged;
            self.hold(now_ns, ControllerState::Converged);
            self.exit = exit;
            return;
        }
        if self.status.step >= u64::from(self.s.max_steps) {
            error!(
                steps = self.status.step,
                error, "no convergence within max_steps: fault"
            );
            self.fault = Some(FaultReason::MaxSteps);
            self.hold(now_ns, ControllerState::Fault);
            return;
        }
        // Stream mode commands while the robot moves: only on a recent view of it.
        if let Some(age) = self.stale_robot_state(now_ns) {
            self.status.robot_state_age_holds = self.status.robot_state_age_holds.saturating_add(1);
            warn!(
                age_ms = age / 1_000_000,
                bound_ms = self.s.max_robot_state_age_ns / 1_000_000,
                "the newest RobotState is too old to move on: holding"
            );
            self.hold(now_ns, ControllerState::Holding);
            return;
        }
        let mut refused = false;
        if self.last_step_ns != 0 {
            let period = now_ns.saturating_sub(self.last_step_ns);
            self.status.period_ns = period;
            if period > self.s.cycle_time_ns {
                self.status.period_misses = self.status.period_misses.saturating_add(1);
                refused |= self.violation(now_ns, Violation::CyclePeriod);
            }
        }
        if !refused && now_ns.saturating_sub(f.capture_ns) > self.s.max_frame_age_ns {
            self.status.frame_age_violations = self.status.frame_age_violations.saturating_add(1);
            refused |= self.violation(now_ns, Violation::FrameAge);
        }
        if refused {
            return;
        }
        let lambda = servo::convergence::gain(
            &self.tracker,
            &self.s.servo.convergence,
            self.s.servo.lambda,
        );
        let step = match self.servo.step_with_gain(&input, lambda) {
            Ok(s) => s,
            Err(e) => {
                self.refused_step(now_ns, e);
                return;
            }
        };
        let start = if f.received_ns > self.prev_decide_ns {
            f.received_ns
        } else {
            now_ns.max(f.received_ns)
        };
        let compute = clock().saturating_sub(start);
        self.status.compute_ns = compute;
        if compute > self.s.compute_budget_ns {
            self.status.deadline_misses = self.status.deadline_misses.saturating_add(1);
            if self.violation(now_ns, Violation::ComputeTime) {
                return;
            }
        }
        self.status.k = step.k;
        self.status.lambda = step.lambda;
        self.status.limit_bound = u8::from(step.limited);
        let inc = step.increment;
        self.status.translation_m = [inc.translation.x, inc.translation.y, inc.translation.z];
        self.status.rotation_rad = [inc.rotation.x, inc.rotation.y, inc.rotation.z];
        let seq = self.command(now_ns, f.frame_seq, &inc, false);
        self.refusal = None;
        self.status.step += 1;
        self.last_step_ns = now_ns;
        self.last_motion = Some(LastMotion {
            seq,
            increment: inc,
            before: f.features,
            done_state_seq: None,
        });
        if self.s.mode == ServoMode::Step {
            self.awaiting = Some(Awaiting {
                seq,
                sent_ns: now_ns,
                kind: Pending::Step,
            });
        }
        if self.rows.len() < self.rows.capacity() {
            self.rows.push(Row {
                step: self.status.step,
                frame_seq: f.frame_seq,
                command_seq: seq,
                error,
                translation_m: self.status.translation_m,
                rotation_rad: self.status.rotation_rad,
                k: step.k,
                lambda: step.lambda,
                limited: step.limited,
                features_in_view: f.n_valid,
                mean_depth_m: self.status.mean_depth_m,
                compute_us: compute as f64 * 1e-3,
                phase: if phase == Phase::Fine {
                    StepPhase::Fine
                } else {
                    StepPhase::Coarse
                },
            });
        }
        debug!(step = self.status.step, error, k = step.k, "step");
    }
}

/// The largest step of `header.seq` from the last accepted frame of a camera session (or from
/// its start, seq 0 at `session_ns`) to a frame stamped `elapsed_ns` later. A real camera
/// numbers its publications 1, 2, 3 …; the controller misses only frames published meanwhile:
/// at most one per `1 / MAX_FRAME_RATE_HZ` of stamp time, plus the subscriber queue's worth
/// (`services::FEATURES.buffer`) for a camera that scheduling made publish a few back to back.
/// So a real camera never jumps further, and a forged frame numbered far ahead (2^64 − 1,
/// which would end the session's numbering) is refused.
fn max_seq_jump(elapsed_ns: u64) -> u64 {
    let published = elapsed_ns / (1_000_000_000 / MAX_FRAME_RATE_HZ);
    1 + published + services::FEATURES.buffer as u64
}

fn mean(d: &Depths) -> f64 {
    let z = d.as_slice();
    if z.is_empty() {
        0.0
    } else {
        z.iter().sum::<f64>() / z.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use ipc_types::MotionState;

    use super::*;
    use crate::config::{ControllerConfig, validate};

    const SESSION: u64 = 1_000;
    /// A view near Table I, as seen from a little further away.
    const VIEW: [[f64; 2]; 4] = [[-0.25, -0.13], [0.24, -0.14], [0.24, 0.16], [-0.24, 0.17]];

    fn machine(extra: &str) -> Machine {
        let text = format!("mode = \"step\"\n{extra}");
        let c: ControllerConfig = toml::from_str(&text).unwrap();
        Machine::new(validate(Path::new("t.toml"), &c).unwrap(), SESSION).unwrap()
    }

    fn frame(seq: u64, stamp: u64, state_seq: u64) -> FeatureFrame {
        let mut f = FeatureFrame {
            header: Header {
                seq,
                stamp_ns: stamp,
            },
            session_ns: 5,
            frame_seq: seq,
            robot_state_seq: state_seq,
            capture_ns: stamp,
            ..Default::default()
        };
        f.set_valid_points(VIEW.map(|p| (p, [800.0 + 1900.0 * p[0], 600.0 + 1900.0 * p[1]])));
        f
    }

    fn state(seq: u64, last_cmd: u64, motion: MotionState) -> RobotState {
        RobotState {
            header: Header { seq, stamp_ns: seq },
            last_command_seq: last_cmd,
            command_session_ns: SESSION,
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            motion_state: motion.as_u8(),
            ..Default::default()
        }
    }

    #[test]
    fn bad_frames_are_rejected_and_counted_by_reason() {
        let mut m = machine("");
        m.on_frame(&frame(5, 100, 0), 100);
        m.on_frame(&frame(5, 200, 0), 200); // replayed seq
        m.on_frame(&frame(4, 300, 0), 300); // seq backwards
        m.on_frame(&frame(6, 100, 0), 300); // stamp backwards
        let mut nan = frame(7, 400, 0);
        nan.normalized[2][0] = f64::NAN;
        m.on_frame(&nan, 400);
        let mut partial = frame(8, 500, 0);
        partial.valid[3] = 0;
        partial.status = FrameStatus::Partial.as_u8();
        m.on_frame(&partial, 500);
        let mut junk = frame(9, 600, 0);
        junk.status = 77;
        m.on_frame(&junk, 600);
        let mut old_session = frame(10, 700, 0);
        old_session.session_ns = 1;
        m.on_frame(&old_session, 700);
        let mut huge = frame(11, 800, 0);
        huge.normalized[1][1] = 1e300;
        m.on_frame(&huge, 800);
        let mut huge_px = frame(12, 900, 0);
        huge_px.pixels[0][0] = -1e12;
        m.on_frame(&huge_px, 900);
        let mut dup = frame(13, 1000, 0);
        dup.normalized[3] = dup.normalized[0];
        m.on_frame(&dup, 1000);
        let mut too_many = frame(14, 1100, 0);
        too_many.point_count = 17;
        m.on_frame(&too_many, 1100);
        let s = m.status_snapshot();
        assert_eq!(s.rejected_out_of_range, 2);
        assert_eq!(s.rejected_duplicate, 1);
        assert_eq!(s.rejected_sequence, 3);
        assert_eq!(s.rejected_stamp, 1);
        assert_eq!(s.rejected_non_finite, 1);
        assert_eq!(s.rejected_too_few_points, 1);
        assert_eq!(s.rejected_malformed, 2);
        assert_eq!(m.counts.features, 12);
        // A restarted camera (newer session) may start its numbering again.
        // (Once the old one has been silent beyond the feature deadline, 500 ms.)
        let mut restarted = frame(1, 1200, 0);
        restarted.session_ns = 9;
        m.on_frame(&restarted, 501 * MS + 1200);
        assert_eq!(m.status_snapshot().rejected_sequence, 3);
        assert!(m.latest.is_some_and(|f| f.frame_seq == 1));
    }

    #[test]
    fn probe_then_step_then_hold_on_a_dead_camera() {
        let ms = 1_000_000;
        let mut m = machine("");
        m.on_robot_state(&state(1, 0, MotionState::Settled), 5 * ms);
        m.on_frame(&frame(1, 10 * ms, 1), 10 * ms);
        m.decide(10 * ms, || 10 * ms);
        assert_eq!(m.state(), ControllerState::DepthProbe);
        let probe = m.take_command().expect("probe sent");
        assert_eq!(probe.header.seq, 1);
        assert!(!probe.is_hold() && probe.deadline_ns == 10 * ms + 1000 * ms);
        // Nothing more until the robot has executed the probe and a later frame arrived.
        m.on_frame(&frame(2, 20 * ms, 1), 20 * ms);
        m.decide(20 * ms, || 20 * ms);
        assert!(m.take_command().is_none());
        m.on_robot_state(&state(2, 1, MotionState::Moving), 30 * ms);
        m.on_robot_state(&state(3, 1, MotionState::Settled), 80 * ms);
        // The probe moved the camera sideways: the points moved by the parallax.
        let mut after = frame(3, 90 * ms, 3);
        let z = 0.8;
        for p in after.normalized.iter_mut().take(4) {
            p[0] -= probe.translation_m[0] / z;
            p[1] -= probe.translation_m[1] / z;
        }
        m.on_frame(&after, 90 * ms);
        m.decide(90 * ms, || 90 * ms);
        assert_eq!(m.state(), ControllerState::Servoing);
        let step = m.take_command().expect("first step");
        assert_eq!((step.header.seq, step.frame_seq), (2, 3));
        assert!(step.k > 0.0 && step.lambda > 0.0);
        let z_est = m.status_snapshot().mean_depth_m;
        assert!((z_est - z).abs() < 0.02, "depth {z_est}");
        // Step mode: no second command before the first was executed.
        m.on_frame(&frame(4, 100 * ms, 3), 100 * ms);
        m.decide(100 * ms, || 100 * ms);
        assert!(m.take_command().is_none());
        // The camera dies: after the feature deadline the controller holds.
        m.on_tick(100 * ms + 400 * ms);
        assert!(m.take_command().is_none());
        m.on_tick(100 * ms + 501 * ms);
        let hold = m.take_command().expect("hold");
        assert!(hold.is_hold());
        assert_eq!(m.state(), ControllerState::Holding);
        assert_eq!(m.status_snapshot().holds, 1);
        // The camera is back: once the robot holds, servoing resumes from a fresh frame.
        m.on_robot_state(&state(9, hold.header.seq, MotionState::Holding), 650 * ms);
        let t = 700 * ms;
        let mut back = frame(1, t, 9);
        back.session_ns = 6;
        m.on_frame(&back, t);
        m.decide(t, || t);
        assert_eq!(m.state(), ControllerState::Servoing);
        assert!(m.take_command().is_some_and(|c| !c.is_hold()));
    }

    #[test]
    fn constant_depth_skips_the_probe_and_convergence_holds_and_exits() {
        // Single phase (the paper's): converged at the 0.02 threshold.
        let mut m = machine("depth = { constant_m = 0.6 }\n[law]\nfine_threshold_px = 0.0");
        m.on_robot_state(&state(1, 0, MotionState::Settled), 5);
        let mut f = frame(1, 10, 1);
        for (i, p) in crate::config::TABLE_I.iter().enumerate() {
            f.normalized[i] = [p[0] + 0.001, p[1] - 0.001];
        }
        m.on_frame(&f, 10);
        m.decide(10, || 10);
        assert!(m.converged() && m.should_exit());
        assert!(m.take_command().is_some_and(|c| c.is_hold()));
        assert_eq!(m.state(), ControllerState::Converged);
        // Two phases (the default): 0.001 off is 2.7 px RMS, above 0.5 px: a fine step, at the
        // fine gain.
        let mut m = machine("depth = { constant_m = 0.6 }");
        m.on_robot_state(&state(1, 0, MotionState::Settled), 5);
        m.on_frame(&f, 10);
        m.decide(10, || 10);
        assert!(!m.converged());
        assert_eq!(m.phase(), Phase::Fine);
        let c = m.take_command().expect("a fine step");
        assert!(!c.is_hold());
        assert_eq!(m.phase_steps(), (0, 1));
        // 2.7 px is within 3 x 0.5 px of the threshold? No: the coarse gain still applies.
        assert!((c.lambda - 0.6).abs() < 1e-12, "{}", c.lambda);
    }

    #[test]
    fn the_compute_budget_is_measured_on_the_given_clock() {
        let ms = 1_000_000;
        let cfg = "depth = { constant_m = 0.6 }\n[timing]\nviolation_policy = \"hold\"";
        // Within the budget (20 ms): the step is commanded, its compute time recorded.
        let mut m = machine(cfg);
        m.on_robot_state(&state(1, 0, MotionState::Settled), 5 * ms);
        m.on_frame(&frame(1, 10 * ms, 1), 10 * ms);
        m.decide(10 * ms, || 13 * ms);
        assert!(m.take_command().is_some_and(|c| !c.is_hold()));
        assert_eq!(m.status_snapshot().compute_ns, 3 * ms);
        assert_eq!(m.rows()[0].compute_us, 3000.0);
        // Beyond it, with the `hold` policy: a hold instead of the step.
        let mut m = machine(cfg);
        m.on_robot_state(&state(1, 0, MotionState::Settled), 5 * ms);
        m.on_frame(&frame(1, 10 * ms, 1), 10 * ms);
        m.decide(10 * ms, || 35 * ms);
        assert!(m.take_command().is_some_and(|c| c.is_hold()));
        assert_eq!(m.state(), ControllerState::Holding);
        assert_eq!(m.status_snapshot().deadline_misses, 1);
        assert!(m.rows().is_empty());
    }

    fn machine_in(mode: &str, extra: &str) -> Machine {
        let text = format!("mode = \"{mode}\"\n{extra}");
        let c: ControllerConfig = toml::from_str(&text).unwrap();
        Machine::new(validate(Path::new("t.toml"), &c).unwrap(), SESSION).unwrap()
    }

    /// A RobotState stamped `stamp_ns` by the robot.
    fn state_at(seq: u64, last_cmd: u64, motion: MotionState, stamp_ns: u64) -> RobotState {
        RobotState {
            header: Header { seq, stamp_ns },
            ..state(seq, last_cmd, motion)
        }
    }

    const MS: u64 = 1_000_000;
    const CONSTANT: &str = "depth = { constant_m = 0.6 }";

    /// Servoing in step mode (constant depth: no probe) with step 1 commanded from frame 1 at
    /// 10 ms and executed (RobotState 2, settled, at 60 ms); returns step 1's command.
    fn servoing_after_one_step(m: &mut Machine) -> PoseCommand {
        m.on_robot_state(&state_at(1, 0, MotionState::Settled, 5 * MS), 5 * MS);
        m.on_frame(&frame(1, 10 * MS, 1), 10 * MS);
        m.decide(10 * MS, || 10 * MS);
        let c = m.take_command().expect("step 1");
        assert!(!c.is_hold());
        assert_eq!(m.state(), ControllerState::Servoing);
        m.on_robot_state(
            &state_at(2, c.header.seq, MotionState::Settled, 60 * MS),
            60 * MS,
        );
        c
    }

    /// At 5.1 s, the next frame arrives captured 5 s earlier, and the machine decides.
    fn decide_on_a_5_s_old_frame(m: &mut Machine) {
        let now = 5_100 * MS;
        let mut old = frame(2, now, 2);
        old.capture_ns = now - 5_000 * MS;
        m.on_frame(&old, now);
        m.decide(now, || now);
    }

    /// Issue 14: with the shipped policy a frame captured 5 s earlier produced a motion.
    #[test]
    fn by_default_a_stale_frame_gets_a_hold_not_a_motion() {
        // The cycle time out of the way: only the frame's age is judged here.
        let mut m = machine(&format!("{CONSTANT}\n[timing]\ncycle_time_ms = 60000.0"));
        servoing_after_one_step(&mut m);
        decide_on_a_5_s_old_frame(&mut m);
        let c = m.take_command().expect("a command");
        assert!(c.is_hold(), "a motion from a frame captured 5 s ago: {c:?}");
        assert_eq!(m.state(), ControllerState::Holding);
        let s = m.status_snapshot();
        assert_eq!((s.frame_age_violations, s.holds, s.step), (1, 1, 1));
        assert_eq!(m.rows().len(), 1);
    }

    #[test]
    fn by_default_a_late_cycle_or_a_blown_compute_budget_gets_a_hold() {
        // Cycle time 1000 ms: the next step 1.5 s after the first.
        let mut m = machine(CONSTANT);
        servoing_after_one_step(&mut m);
        let now = 1_510 * MS;
        m.on_frame(&frame(2, now, 2), now);
        m.decide(now, || now);
        assert!(m.take_command().is_some_and(|c| c.is_hold()));
        assert_eq!(m.state(), ControllerState::Holding);
        assert_eq!(m.status_snapshot().period_misses, 1);
        assert_eq!(m.rows().len(), 1);
        // Compute budget 20 ms: the law's result is 25 ms after the frame's receipt.
        let mut m = machine(CONSTANT);
        servoing_after_one_step(&mut m);
        m.on_frame(&frame(2, 100 * MS, 2), 100 * MS);
        m.decide(100 * MS, || 125 * MS);
        assert!(m.take_command().is_some_and(|c| c.is_hold()));
        assert_eq!(m.state(), ControllerState::Holding);
        assert_eq!(m.status_snapshot().deadline_misses, 1);
        assert_eq!(m.rows().len(), 1);
    }

    /// A frame that arrived before the robot was ready is stepped on later: its wait is the
    /// frame age's to judge, not counted as compute time (a spurious hold at every start).
    #[test]
    fn a_frame_that_waited_for_the_robot_is_not_charged_the_wait() {
        let mut m = machine(CONSTANT);
        m.on_robot_state(&state_at(1, 0, MotionState::Moving, 5 * MS), 5 * MS);
        m.on_frame(&frame(1, 10 * MS, 1), 10 * MS);
        m.decide(10 * MS, || 10 * MS);
        assert!(m.take_command().is_none(), "the robot is moving");
        m.on_robot_state(&state_at(2, 0, MotionState::Settled, 50 * MS), 50 * MS);
        m.decide(50 * MS, || 51 * MS);
        assert!(m.take_command().is_some_and(|c| !c.is_hold()));
        let s = m.status_snapshot();
        assert_eq!((s.compute_ns, s.deadline_misses, s.holds), (MS, 0, 0));
    }

    /// How a refused step is acted on, by kind: the view guard holds, a monitor violation is a
    /// violation (the default policy holds), anything else sends nothing. Each is counted.
    #[test]
    fn a_refused_step_is_counted_and_acted_on_by_its_kind() {
        let refuse = |e: ServoError| {
            let mut m = machine(CONSTANT);
            servoing_after_one_step(&mut m);
            m.refused_step(100 * MS, e.clone());
            assert_eq!(m.last_refusal(), Some(&e));
            let s = *m.status_snapshot();
            let hold = m.take_command().map(|c| c.is_hold());
            (hold, m.state(), s.law_errors, s.monitor_violations)
        };
        assert_eq!(
            refuse(ServoError::FieldOfView { index: 2 }),
            (Some(true), ControllerState::Holding, 1, 0)
        );
        let over = ServoError::MonitorViolation {
            what: "translation",
            value: 0.3,
            limit: 0.2,
            k: 1.5,
        };
        assert_eq!(refuse(over), (Some(true), ControllerState::Holding, 0, 1));
        assert_eq!(
            refuse(ServoError::NonFiniteCommand),
            (None, ControllerState::Servoing, 1, 0)
        );
    }

    /// `warn` stays selectable for experiments, and does what the docs say: the arm moves.
    #[test]
    fn warn_counts_a_violation_and_lets_the_arm_move() {
        let mut m = machine(&format!(
            "{CONSTANT}\n[timing]\nviolation_policy = \"warn\""
        ));
        servoing_after_one_step(&mut m);
        decide_on_a_5_s_old_frame(&mut m);
        assert!(m.take_command().is_some_and(|c| !c.is_hold()));
        assert_eq!(m.state(), ControllerState::Servoing);
        let s = m.status_snapshot();
        assert_eq!(
            (s.frame_age_violations, s.period_misses, s.holds),
            (1, 1, 0)
        );
    }

    /// What on_frame keeps of the frame stream, besides the rejection counters.
    fn frame_state(m: &Machine) -> (u64, u64, u64, Option<u64>, u64, u8, u64) {
        (
            m.frame_session,
            m.last_frame_seq,
            m.last_frame_stamp,
            m.latest.map(|f| f.frame_seq),
            m.last_valid_ns,
            m.status.features_in_view,
            m.status.feature_error.to_bits(),
        )
    }

    fn rejected(s: &ControllerStatus) -> u32 {
        s.rejected_non_finite
            + s.rejected_too_few_points
            + s.rejected_sequence
            + s.rejected_stamp
            + s.rejected_malformed
            + s.rejected_duplicate
            + s.rejected_out_of_range
    }

    /// Issue 14: the seq and stamp of a frame were stored before its points were checked, so
    /// one NaN frame numbered u64::MAX locked the camera out (the next 20 valid frames were
    /// refused as "sequence").
    #[test]
    fn a_hostile_frame_changes_nothing_but_its_rejection_counter() {
        type Edit = fn(&mut FeatureFrame);
        type Counter = fn(&ControllerStatus) -> u32;
        let hostile: [(Edit, Counter); 7] = [
            (|f| f.normalized[2][0] = f64::NAN, |s| s.rejected_non_finite),
            (
                |f| f.pixels[1][1] = f64::INFINITY,
                |s| s.rejected_non_finite,
            ),
            (|f| f.normalized[0][1] = 1e300, |s| s.rejected_out_of_range),
            (|f| f.pixels[0][0] = -1e12, |s| s.rejected_out_of_range),
            (|f| f.point_count = 200, |s| s.rejected_malformed),
            (
                |f| f.normalized[3] = f.normalized[1],
                |s| s.rejected_duplicate,
            ),
            (|f| f.valid[3] = 0, |s| s.rejected_too_few_points),
        ];
        for (kind, (edit, counter)) in hostile.iter().enumerate() {
            let mut m = machine("");
            let mut t = 100 * MS;
            m.on_frame(&frame(1, t, 0), t);
            // (seq, stamp, session): the current camera session at its largest seq with a
            // plausible stamp (refused for the jump, or for being malformed); the same stamped
            // u64::MAX (refused as from the future, or malformed); a newer session, once the
            // current one has been silent beyond the feature deadline (refused for its points:
            // it must not reset the current one's numbering).
            let checked = kind != 4; // a malformed frame is refused before its numbering is read
            for (seq, stamp, session) in [
                (u64::MAX, None, 5),
                (u64::MAX, Some(u64::MAX), 5),
                (1, None, 50 * MS),
            ] {
                t += if session == 5 { MS } else { 600 * MS };
                let mut f = frame(seq, stamp.unwrap_or(t), 0);
                f.session_ns = session;
                edit(&mut f);
                let before = frame_state(&m);
                let (n, all) = (counter(m.status_snapshot()), rejected(m.status_snapshot()));
                m.on_frame(&f, t);
                let s = m.status_snapshot();
                assert_eq!(rejected(s), all + 1, "kind {kind}: {s:?}");
                if stamp.is_some() && checked {
                    assert_eq!(s.rejected_stamp, 1, "kind {kind}: {s:?}");
                } else if seq == u64::MAX && checked {
                    assert_eq!(s.rejected_sequence, 1, "kind {kind}: {s:?}");
                } else {
                    assert_eq!(counter(s), n + 1, "kind {kind}: {s:?}");
                }
                assert_eq!(
                    frame_state(&m),
                    before,
                    "kind {kind}: a rejected frame was kept"
                );
            }
            // The real camera goes on numbering where it was: every frame is accepted.
            for seq in 2..22 {
                t += 10 * MS;
                m.on_frame(&frame(seq, t, 0), t);
                assert_eq!(m.latest.map(|f| f.frame_seq), Some(seq), "kind {kind}");
                assert_eq!(m.frame_session, 5);
            }
            assert_eq!(rejected(m.status_snapshot()), 3, "kind {kind}");
        }
    }

    #[test]
    fn stamps_and_sessions_later_than_the_controllers_clock_are_refused() {
        let mut m = machine("");
        let t = 100 * MS;
        let mut f = frame(1, t + 1, 0); // published after "now"
        f.capture_ns = t;
        m.on_frame(&f, t);
        let mut f = frame(1, t, 0);
        f.capture_ns = t + 1; // captured after "now"
        m.on_frame(&f, t);
        let mut f = frame(1, t, 0);
        f.session_ns = u64::MAX; // a session not started yet
        m.on_frame(&f, t);
        assert_eq!(m.status_snapshot().rejected_stamp, 3);
        assert!(m.latest.is_none());
        // The honest camera, session 5, seq 1, is then accepted.
        m.on_frame(&frame(1, t, 0), t);
        assert_eq!(m.latest.map(|f| f.frame_seq), Some(1));
        assert_eq!(m.frame_session, 5);
    }

    /// Issue 14: a forged frame with valid points and honest stamps, numbered 2^64 − 1, was
    /// accepted and ended its camera session's numbering: every later real frame was "not
    /// after the last". A seq may now jump only as far as a camera can have published since;
    /// and a newer session is taken only once the current one has fallen silent.
    #[test]
    fn a_plausible_frame_numbered_far_ahead_or_of_a_newer_session_is_refused() {
        let mut m = machine("");
        let mut t = 100 * MS;
        m.on_frame(&frame(1, t, 0), t);
        // The bound: 1 + 1 per ms of stamp time (MAX_FRAME_RATE_HZ) + the queue's 8.
        assert_eq!(max_seq_jump(0), 9);
        assert_eq!(max_seq_jump(10 * MS), 19);
        t += 10 * MS;
        for seq in [u64::MAX, 1 + 20, 1 + 1_000_000] {
            let before = frame_state(&m);
            m.on_frame(&frame(seq, t, 0), t);
            assert_eq!(frame_state(&m), before, "seq {seq} was kept");
        }
        assert_eq!(m.status_snapshot().rejected_sequence, 3);
        assert_eq!(rejected(m.status_snapshot()), 3);
        // The real camera, 10 ms on, having published 2..=19 of which the controller missed
        // all but the last: within the bound, accepted; and it numbers on from there.
        m.on_frame(&frame(19, t, 0), t);
        assert_eq!(m.latest.map(|f| f.frame_seq), Some(19));
        for seq in 20..40 {
            t += 70 * MS;
            m.on_frame(&frame(seq, t, 0), t);
            assert_eq!(m.latest.map(|f| f.frame_seq), Some(seq));
        }
        // A forged newer session while the real camera still sends: refused (else every real
        // frame after it would be "an older session").
        let mut forged = frame(1, t, 0);
        forged.session_ns = t - MS;
        m.on_frame(&forged, t);
        assert_eq!(m.status_snapshot().rejected_sequence, 4);
        assert_eq!(m.frame_session, 5);
        // The real camera dies; its restart, once it has been silent beyond the feature
        // deadline (500 ms), is judged from its start: seq 1 at once, not 10^6.
        t += 501 * MS;
        let mut f = frame(1_000_000, t, 0);
        f.session_ns = t - MS;
        m.on_frame(&f, t);
        assert_eq!(m.status_snapshot().rejected_sequence, 5);
        assert_eq!(m.frame_session, 5);
        f.header.seq = 1;
        m.on_frame(&f, t);
        assert_eq!(m.frame_session, t - MS);
        assert_eq!(rejected(m.status_snapshot()), 5);
    }

    /// Issue 14: a faulted controller never exited (only convergence set the exit flag).
    #[test]
    fn too_many_steps_fault_holds_and_exits_with_code_1() {
        let mut m = machine(&format!("{CONSTANT}\nmax_steps = 1"));
        servoing_after_one_step(&mut m);
        assert!(!m.should_exit());
        m.on_frame(&frame(2, 100 * MS, 2), 100 * MS);
        m.decide(100 * MS, || 100 * MS);
        assert_eq!(m.state(), ControllerState::Fault);
        assert!(m.take_command().is_some_and(|c| c.is_hold()));
        assert!(m.should_exit());
        assert_eq!(m.exit_code(), Some(1));
    }

    #[test]
    fn a_fault_policy_violation_and_three_failed_probes_exit_with_code_1() {
        let mut m = machine(&format!(
            "{CONSTANT}\n[timing]\nviolation_policy = \"fault\""
        ));
        servoing_after_one_step(&mut m);
        let mut old = frame(2, 900 * MS, 2);
        old.capture_ns = 100 * MS;
        m.on_frame(&old, 900 * MS);
        m.decide(900 * MS, || 900 * MS);
        assert_eq!(m.state(), ControllerState::Fault);
        assert!(m.take_command().is_some_and(|c| c.is_hold()));
        assert_eq!((m.should_exit(), m.exit_code()), (true, Some(1)));

        // Estimated depth: every probe shows no parallax (the same view before and after).
        let mut m = machine("");
        let mut t = 10 * MS;
        let mut state_seq = 1;
        m.on_robot_state(&state_at(state_seq, 0, MotionState::Settled, t), t);
        for seq in 1..=4 {
            m.on_frame(&frame(seq, t, state_seq), t);
            m.decide(t, || t);
            if let Some(c) = m.take_command() {
                state_seq += 1;
                t += 50 * MS;
                let motion = if c.is_hold() {
                    MotionState::Holding
                } else {
                    MotionState::Settled
                };
                m.on_robot_state(&state_at(state_seq, c.header.seq, motion, t), t);
            }
            t += 50 * MS;
        }
        assert_eq!(m.state(), ControllerState::Fault);
        assert_eq!((m.should_exit(), m.exit_code()), (true, Some(1)));
    }

    #[test]
    fn convergence_exits_with_code_0_and_running_has_no_exit_code() {
        let mut m = machine(CONSTANT);
        assert_eq!(m.exit_code(), None);
        servoing_after_one_step(&mut m);
        assert_eq!(m.exit_code(), None);
        // Frames at the goal: the first ends the coarse phase and starts the fine phase's
        // average (a fine step); the second, after that step executed, shows no noise, so the
        // pose is known: converged.
        let (mut t, mut state_seq) = (100 * MS, 2);
        for seq in 2..=3 {
            let mut f = frame(seq, t, state_seq);
            for (i, p) in crate::config::TABLE_I.iter().enumerate() {
                f.normalized[i] = *p;
            }
            m.on_frame(&f, t);
            m.decide(t, || t);
            if let Some(c) = m.take_command().filter(|c| !c.is_hold()) {
                state_seq += 1;
                t += 50 * MS;
                m.on_robot_state(
                    &state_at(state_seq, c.header.seq, MotionState::Settled, t),
                    t,
                );
            }
            t += 50 * MS;
        }
        assert_eq!(m.state(), ControllerState::Converged);
        assert_eq!((m.should_exit(), m.exit_code()), (true, Some(0)));
        assert_eq!(m.phase_steps(), (1, 1));
        let phases: Vec<StepPhase> = m.rows().iter().map(|r| r.phase).collect();
        assert_eq!(phases, [StepPhase::Coarse, StepPhase::Fine]);
    }

    /// Issue 14: in stream mode the controller commanded whatever the age of the newest
    /// RobotState. `timing.max_robot_state_age_ms` defaults to 100 ms.
    #[test]
    fn stream_mode_holds_instead_of_moving_on_a_stale_robot_state() {
        let mut m = machine_in("stream", CONSTANT);
        m.on_robot_state(&state_at(1, 0, MotionState::Settled, 0), 0);
        m.on_frame(&frame(1, 10 * MS, 1), 10 * MS);
        m.decide(10 * MS, || 10 * MS);
        let c1 = m.take_command().expect("step 1");
        assert!(!c1.is_hold());
        m.on_robot_state(
            &state_at(2, c1.header.seq, MotionState::Moving, 20 * MS),
            20 * MS,
        );
        // 100 ms after the newest state: still fresh.
        m.on_frame(&frame(2, 120 * MS, 2), 120 * MS);
        m.decide(120 * MS, || 120 * MS);
        let c2 = m.take_command().expect("step 2");
        assert!(!c2.is_hold());
        // 101 ms after it: a hold instead of step 3, counted.
        m.on_frame(&frame(3, 121 * MS, 2), 121 * MS);
        m.decide(121 * MS, || 121 * MS);
        let h = m.take_command().expect("a command");
        assert!(h.is_hold(), "a motion on a stale RobotState: {h:?}");
        assert_eq!(m.state(), ControllerState::Holding);
        assert_eq!(m.robot_state_age_violations(), 1);
        // In the published ControllerStatus, not only in the summary.
        let published = m.status(121 * MS);
        assert_eq!(published.robot_state_age_holds, 1);
        assert_eq!(published.holds, 1);
        assert_eq!(m.rows().len(), 2);
        // The robot shows the hold executed; a later frame, but the state is stale again by
        // then: no motion (and no second count: nothing was about to move).
        m.on_robot_state(
            &state_at(3, h.header.seq, MotionState::Holding, 130 * MS),
            130 * MS,
        );
        m.on_frame(&frame(4, 300 * MS, 3), 300 * MS);
        m.decide(300 * MS, || 300 * MS);
        assert!(m.take_command().is_none());
        assert_eq!(m.state(), ControllerState::Holding);
        // A fresh state: servoing resumes.
        m.on_robot_state(
            &state_at(4, h.header.seq, MotionState::Holding, 310 * MS),
            310 * MS,
        );
        m.on_frame(&frame(5, 320 * MS, 4), 320 * MS);
        m.decide(320 * MS, || 320 * MS);
        assert!(m.take_command().is_some_and(|c| !c.is_hold()));
        assert_eq!(m.state(), ControllerState::Servoing);
        assert_eq!(m.robot_state_age_violations(), 1);
        assert_eq!(m.status(320 * MS).robot_state_age_holds, 1);
    }

    /// Step mode waits for a RobotState showing each command executed, so the age bound is
    /// stream mode's: a step-mode controller steps on a frame long after the settled state.
    #[test]
    fn the_robot_state_age_bound_is_stream_modes() {
        let mut m = machine(CONSTANT);
        servoing_after_one_step(&mut m);
        m.on_frame(&frame(2, 400 * MS, 2), 400 * MS);
        m.decide(400 * MS, || 400 * MS);
        assert!(m.take_command().is_some_and(|c| !c.is_hold()));
    }

    /// Heap allocations by the current thread (tests run on parallel threads; the counters are
    /// per thread): the daemon's counting allocator, installed for this test build in `lib.rs`.
    mod counting {
        pub fn count() -> u64 {
            ipc_types::alloc::allocations()
        }
    }

    #[test]
    fn the_steady_state_loop_does_not_allocate() {
        let ms = 1_000_000;
        let mut m = machine("max_steps = 1000\n[law]\nlambda = 0.01");
        let mut state_seq = 1;
        let mut t = 10 * ms;
        m.on_robot_state(&state(state_seq, 0, MotionState::Settled), t);
        let mut seq = 1;
        m.on_frame(&frame(seq, t, state_seq), t);
        m.decide(t, || t);
        let probe = m.take_command().expect("probe");
        let mut last_cmd = probe.header.seq;
        // The frame after the probe shows its parallax (depth 0.8 m).
        let mut view = VIEW.map(|p| {
            [
                p[0] - probe.translation_m[0] / 0.8,
                p[1] - probe.translation_m[1] / 0.8,
            ]
        });
        let mut run = |m: &mut Machine, view: &mut [[f64; 2]; 4]| {
            // The robot executes the last command and settles; a frame after it arrives.
            state_seq += 1;
            m.on_robot_state(
                &state(state_seq, last_cmd, MotionState::Settled),
                t + 50 * ms,
            );
            seq += 1;
            t += 100 * ms;
            let mut f = frame(seq, t, state_seq);
            // After the probe frame, a tiny alternating shift: the depth update runs (and
            // keeps its estimate, too little parallax) and the law keeps commanding.
            for (i, p) in view.iter_mut().enumerate() {
                if seq > 2 {
                    p[0] += if seq % 2 == 0 { 1e-4 } else { -1e-4 };
                }
                f.normalized[i] = *p;
            }
            m.on_frame(&f, t);
            m.on_tick(t);
            m.decide(t, || t);
            if let Some(c) = m.take_command() {
                last_cmd = c.header.seq;
            }
            let _ = m.status_due(t);
        };
        for _ in 0..5 {
            run(&mut m, &mut view);
        }
        assert_eq!(m.state(), ControllerState::Servoing);
        // A count of 0 must mean "none", not "not counted".
        assert!(ipc_types::alloc::counting());
        let before = counting::count();
        for _ in 0..50 {
            run(&mut m, &mut view);
        }
        let allocations = counting::count() - before;
        assert_eq!(m.state(), ControllerState::Servoing);
        assert!(m.status_snapshot().step >= 50, "{:?}", m.status_snapshot());
        assert_eq!(allocations, 0, "heap allocations in 50 steady-state steps");
    }
}
