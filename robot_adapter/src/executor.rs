//! The robot daemon's command executor, free of IPC and of clocks so it can be driven by tests.
//!
//! `vs-robot` is its wiring: it feeds the executor the messages it drains and the time
//! (CLOCK_MONOTONIC ns), and publishes the RobotStates the executor builds. The shape follows
//! ros2_control's hardware interface (a lifecycle around a [`RobotDriver`]: [`Executor::activate`]
//! … [`Executor::deactivate`]) and the controller's `Machine` (events in, messages out):
//!
//! ```text
//! activate(now)                     configure + activate the driver, the session starts, first read
//! per wake-up, at its stamp `now`:
//!   on_status(status, now)          a sign of life for the controller watch
//!   on_command(command, now)        admission: Accepted / Refused(reason), refusals counted
//!   dispatch(now)                   the newest admitted command: hold, or stop a running motion
//!   start_move(fresh now)           after MoveReady: the deadline on a fresh clock, then the move
//!   on_tick(now)                    the controller watch: hold a move whose controller fell silent
//!   read(fresh now)                 the driver's pose and motion state
//!   needs_publish() / state(stamp)  the RobotState to publish (also on the state clock)
//! stop(now), state(stamp), deactivate()
//! ```
//!
//! The admission rules (docs/SAFETY.md, docs/DAEMONS.md "Robot daemon"): a command is accepted
//! only if its values are finite and it has a deadline; its stamp and its controller session
//! are not later than the robot's clock (`now`), the stamp is not before this robot session
//! and not older than `safety.max_command_age_ms`; it comes from the current or a newer
//! controller session with a larger sequence number; it arrives before its deadline, itself
//! capped at stamp + `max_command_age_ms`; every axis of its camera increment is within the
//! robot's own `[limits]`. At dispatch the end-effector motion it becomes (eq 16) is judged
//! against the `[safety]` envelope ([`crate::envelope`]: step, workspace box, distance from
//! the session's start pose, speed) from the pose the robot is at. Anything beyond is refused
//! whole (never clamped) and the robot holds. A hold is always obeyed, and never changes the
//! session or the numbering. Refusals are counted by reason ([`RejectionCounts`], in every
//! RobotState). Within one wake-up only the newest accepted command is executed.
//!
//! A command's deadline bounds when its move may *start*; a move that would preempt a running
//! motion stops it first (the driver's `hold`, which blocks with hses), and the caller passes a
//! fresh clock to [`Executor::start_move`], so a move that went stale while the robot stopped is
//! not started (counted in `rejected_deadline`). A running move is stopped by a newer command, a
//! hold, or the controller watch ([`crate::watch`]).
//!
//! No method reads a clock: every time is a parameter. Driver calls may block on their own I/O
//! (hses). Nothing here allocates after construction (the daemons' zero-allocation test,
//! `tests/tests/zero_alloc.rs`); tracing events are emitted only on refusals, failures and
//! watch expiries.

use ipc_types::{ControllerStatus, Header, MotionState, PoseCommand, ResetRequest, RobotState};
use nalgebra::Isometry3;
use servo::handeye::HandEye;
use tracing::{error, info, warn};

use crate::audit::{AuditLimits, ExecutionAudit};
use crate::driver::{
    Accepted, CommandGate, DriverError, Lifecycle, Rejection, RejectionCounts, RobotDriver,
    StepLimits,
};
use crate::envelope::{Breach, Envelope};
use crate::watch::ControllerWatch;

/// What the executor needs of `robot.toml` (`crate::config::Settings::executor`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExecutorSettings {
    /// The robot's own per-axis limits on the camera increment (`[limits]`).
    pub limits: StepLimits,
    /// The calibrated hand-eye matrix M_ex (`[hand_eye]`), for eq 16.
    pub hand_eye: HandEye,
    /// `safety.controller_timeout_ms` in ns.
    pub controller_timeout_ns: u64,
    /// The flange envelope every move is judged against (`[safety]`).
    pub envelope: Envelope,
    /// `safety.max_command_age_ms` in ns.
    pub max_command_age_ns: u64,
}

/// Why the executor could not come up.
#[derive(Debug, thiserror::Error)]
pub enum ExecutorError {
    #[error("configuring the driver")]
    Configure(#[source] DriverError),
    #[error("activating the driver")]
    Activate(#[source] DriverError),
    /// The first state read after activation.
    #[error(transparent)]
    Read(DriverError),
}

/// The outcome of [`Executor::on_command`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Admission {
    /// Passed every check. It is executed by the next [`Executor::dispatch`] unless a newer
    /// command is accepted before that.
    Accepted(Accepted),
    /// Refused, counted by reason in the next RobotState; the robot is not touched.
    Refused(Rejection),
}

/// The outcome of [`Executor::dispatch`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Dispatch {
    /// No command was accepted since the last dispatch.
    Idle,
    /// The newest accepted command was a hold; the driver holds.
    Held,
    /// The newest accepted command is a move; a motion in progress has been stopped. Call
    /// [`Executor::start_move`] with a fresh clock.
    MoveReady,
    /// The driver refused the hold (counted in `rejected_invalid`, logged).
    DriverFailed,
    /// The move's flange motion breaks the envelope: refused (counted in `rejected_envelope`,
    /// logged with the numbers), not clamped, and the robot holds.
    Refused(Breach),
}

/// The outcome of [`Executor::start_move`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// No move was ready.
    Nothing,
    /// Handed to the driver; the controller watch is armed for its session.
    Started,
    /// Its deadline passed before it could start (counted in `rejected_deadline`); not sent.
    Stale { late_ns: u64 },
    /// The driver refused the move (counted in `rejected_invalid`, logged).
    DriverFailed,
}

/// The outcome of [`Executor::on_tick`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tick {
    Quiet,
    /// The controller of the move in progress (or just ended) was silent for longer than
    /// `safety.controller_timeout_ms`: the driver was told to hold.
    HeldSilentController {
        silent_ns: u64,
    },
}

/// Why the robot's fault latched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultCause {
    /// The driver reported the robot in Fault (alarm, error, protective stop, …).
    RobotFault,
    /// A state read failed (the link, a timeout).
    ReadFailed,
    /// The driver refused or failed a command or a hold.
    DriverFailed,
    /// Latched before this process started (the latch file): a restarted robot stays latched.
    Restored,
}

impl FaultCause {
    pub fn name(self) -> &'static str {
        match self {
            Self::RobotFault => "the robot reported a fault",
            Self::ReadFailed => "reading the robot state failed",
            Self::DriverFailed => "the driver failed a command",
            Self::Restored => "latched before this vs-robot started",
        }
    }
}

/// A change of the latch, for the daemon to persist ([`Executor::take_latch_event`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LatchEvent {
    Latched(FaultCause),
    Cleared,
}

/// The outcome of [`Executor::on_reset`].
#[derive(Debug, Clone, PartialEq)]
pub enum Reset {
    /// Nothing was latched; nothing changed.
    NotLatched,
    /// The latch is cleared: the driver is reset (and active again); moves are admitted.
    Cleared,
    /// The reset failed (the driver refused it, or the robot still reports a fault): still
    /// latched.
    Refused(String),
}

/// The newest command accepted since the last dispatch.
#[derive(Debug, Clone, Copy)]
struct Admitted {
    accepted: Accepted,
    deadline_ns: u64,
    session_ns: u64,
    /// The command as it was received, for the audit.
    received: PoseCommand,
}

/// A move through [`Executor::dispatch`], waiting for [`Executor::start_move`].
#[derive(Debug, Clone, Copy)]
struct ReadyMove {
    /// The end-effector motion of eq 16.
    motion: Isometry3<f64>,
    deadline_ns: u64,
    session_ns: u64,
    received: PoseCommand,
}

/// What the next RobotState reports about the robot.
#[derive(Debug, Clone, Copy)]
struct Report {
    pose: Isometry3<f64>,
    motion: MotionState,
    settled_ns: u64,
}

/// See the module docs.
pub struct Executor<D> {
    s: ExecutorSettings,
    driver: D,
    gate: CommandGate,
    /// A dead or frozen controller must not leave the robot moving.
    watch: ControllerWatch,
    /// Moves that should never have reached the driver (must stay 0).
    audit: ExecutionAudit,
    audit_limits: AuditLimits,
    session_ns: u64,
    /// `header.seq` of the last RobotState built.
    seq: u64,
    /// Commands executed (holds included).
    executed: u32,
    admitted: Option<Admitted>,
    ready: Option<ReadyMove>,
    /// Pose and motion state of the last successful read (a move preempting a motion stops it
    /// first).
    last_pose: Isometry3<f64>,
    /// The flange pose when this session started (`safety.max_distance_from_start_mm`).
    start_pose: Isometry3<f64>,
    last_read_motion: MotionState,
    report: Report,
    /// Motion state of the last RobotState built.
    published_motion: Option<MotionState>,
    /// Something the next RobotState must show happened (a refusal, an execution, a hold).
    dirty: bool,
    /// A latched fault: every move refused until [`Executor::on_reset`].
    latched: Option<FaultCause>,
    latch_event: Option<LatchEvent>,
    resets: u32,
}

impl<D: RobotDriver> Executor<D> {
    /// An executor around a driver that is not configured yet. Nothing is sent here.
    pub fn new(settings: ExecutorSettings, driver: D) -> Self {
        let pose = Isometry3::identity();
        Self {
            gate: CommandGate::new(settings.limits, settings.max_command_age_ns),
            watch: ControllerWatch::new(settings.controller_timeout_ns),
            s: settings,
            driver,
            audit: ExecutionAudit::default(),
            audit_limits: AuditLimits::new(
                settings.limits,
                &settings.envelope,
                settings.max_command_age_ns,
            ),
            session_ns: 0,
            seq: 0,
            executed: 0,
            admitted: None,
            ready: None,
            last_pose: pose,
            start_pose: pose,
            last_read_motion: MotionState::Settled,
            report: Report {
                pose,
                motion: MotionState::Settled,
                settled_ns: 0,
            },
            published_motion: None,
            dirty: false,
            latched: None,
            latch_event: None,
            resets: 0,
        }
    }

    /// Call before [`Executor::activate`] when a fault was latched before this process (the
    /// daemon's latch file): the driver is then only configured, never activated (no servo
    /// power), and every move is refused until a reset.
    pub fn restore_latch(&mut self) {
        self.latched = Some(FaultCause::Restored);
    }

    /// The latched fault, if any.
    pub fn latched(&self) -> Option<FaultCause> {
        self.latched
    }

    /// Resets received (`vs-robot reset`), successful or not.
    pub fn resets(&self) -> u32 {
        self.resets
    }

    /// The latch changed since the last call (persist it: a restarted robot must stay latched).
    pub fn take_latch_event(&mut self) -> Option<LatchEvent> {
        self.latch_event.take()
    }

    fn latch(&mut self, cause: FaultCause) {
        if self.latched.is_none() {
            error!(
                cause = cause.name(),
                "fault latched: every move is refused until `vs-robot reset`"
            );
            self.latched = Some(cause);
            self.latch_event = Some(LatchEvent::Latched(cause));
            self.watch.disarm();
            self.admitted = None;
            self.ready = None;
            self.dirty = true;
        }
    }

    /// A reset request (an operator's `vs-robot reset`) at `now_ns`: resets the driver (HSES:
    /// the robot controller's alarm), (re)activates it (servo power), and reads the robot; only
    /// a robot that then reports no fault is unlatched. Logged and counted.
    pub fn on_reset(&mut self, req: &ResetRequest, now_ns: u64) -> Reset {
        self.resets = self.resets.saturating_add(1);
        self.dirty = true;
        let (uid, pid, reason) = (req.uid, req.pid, req.reason());
        let Some(cause) = self.latched else {
            info!(uid, pid, %reason, "reset requested, but no fault is latched");
            return Reset::NotLatched;
        };
        warn!(uid, pid, %reason, was = cause.name(), "reset requested");
        // Servo power comes back only through activate (an alarm switches it off; the HSES
        // driver's reset never switches it on): an active driver is cycled.
        let attempt = self.driver.reset(now_ns).and_then(|()| {
            if self.driver_active() {
                self.driver.deactivate()?;
            }
            self.driver.activate()?;
            self.driver.read_state(now_ns)
        });
        match attempt {
            Ok(st) if st.motion != MotionState::Fault => {
                self.latched = None;
                self.latch_event = Some(LatchEvent::Cleared);
                self.last_pose = st.pose;
                self.last_read_motion = st.motion;
                self.report = Report {
                    pose: st.pose,
                    motion: st.motion,
                    settled_ns: st.settled_ns,
                };
                info!("reset: fault cleared, moves are admitted again");
                Reset::Cleared
            }
            Ok(_) => {
                let why = "the robot still reports a fault".to_owned();
                warn!("reset refused: {why}");
                Reset::Refused(why)
            }
            Err(e) => {
                warn!("reset refused: {e}");
                Reset::Refused(e.to_string())
            }
        }
    }

    /// Configures and activates the driver (servo on with hses) and reads the first state at
    /// `now_ns`, which is also this robot session's `session_ns` (a restarted daemon's is larger).
    pub fn activate(&mut self, now_ns: u64) -> Result<(), ExecutorError> {
        self.driver.configure().map_err(ExecutorError::Configure)?;
        if let Some(cause) = self.latched {
            // No servo power for a robot whose fault nobody has reset.
            warn!(
                driver = self.driver.name(),
                cause = cause.name(),
                "fault latched: the driver is configured but not activated until `vs-robot reset`"
            );
        } else {
            self.driver.activate().map_err(ExecutorError::Activate)?;
            info!(driver = self.driver.name(), "robot active");
        }
        self.session_ns = now_ns;
        self.gate.start_session(now_ns);
        self.read(now_ns).map_err(ExecutorError::Read)?;
        self.start_pose = self.last_pose;
        Ok(())
    }

    /// A ControllerStatus received at `now_ns`: its session is alive.
    pub fn on_status(&mut self, status: &ControllerStatus, now_ns: u64) {
        self.watch.heard(status.session_ns, now_ns);
    }

    /// A PoseCommand received at `now_ns` (read the clock when the command is read: an honest
    /// stamp is never later): checked (see the module docs), a refusal counted and logged.
    /// Even a refused command shows its controller is alive.
    pub fn on_command(&mut self, cmd: &PoseCommand, now_ns: u64) -> Admission {
        self.watch.heard(cmd.session_ns, now_ns);
        if self.latched.is_some() && !cmd.is_hold() {
            self.gate.counts.count(Rejection::Faulted);
            self.dirty = true;
            warn!(
                seq = cmd.header.seq,
                reason = Rejection::Faulted.name(),
                "command rejected"
            );
            return Admission::Refused(Rejection::Faulted);
        }
        match self.gate.check(cmd, now_ns) {
            Ok(accepted) => {
                self.admitted = Some(Admitted {
                    accepted,
                    deadline_ns: self.gate.deadline_ns(cmd),
                    session_ns: cmd.session_ns,
                    received: *cmd,
                });
                Admission::Accepted(accepted)
            }
            Err(r) => {
                self.dirty = true;
                warn!(seq = cmd.header.seq, reason = r.name(), "command rejected");
                Admission::Refused(r)
            }
        }
    }

    /// Executes the newest command accepted since the last dispatch, at `now_ns` (the wake-up's
    /// stamp): a hold is sent; a move stops a motion in progress first and is then
    /// [`Dispatch::MoveReady`] for [`Executor::start_move`].
    pub fn dispatch(&mut self, now_ns: u64) -> Dispatch {
        let Some(cmd) = self.admitted.take() else {
            return Dispatch::Idle;
        };
        self.dirty = true;
        match cmd.accepted {
            Accepted::Hold => {
                self.watch.disarm();
                self.executed = self.executed.saturating_add(1);
                if !self.driver_active() {
                    // Restored latched: never powered, nothing to stop.
                    return Dispatch::Held;
                }
                match self.driver.hold(now_ns) {
                    Ok(()) => Dispatch::Held,
                    Err(e) => self.driver_refused(&e, Dispatch::DriverFailed),
                }
            }
            Accepted::Move(increment) => {
                // Eq 16: the camera increment becomes the end-effector motion
                // T_e = M_ex · T_ca · M_ex⁻¹ through the calibrated hand-eye matrix.
                let motion = self.s.hand_eye.end_effector_motion(&increment);
                // A motion in progress is stopped first (instant for sim, up to
                // `settle_timeout_ms` for hses), and the pose read where it stopped: the
                // envelope judges the move from there.
                if self.last_read_motion == MotionState::Moving {
                    self.watch.disarm();
                    if let Err(e) = self.driver.hold(now_ns) {
                        return self.driver_refused(&e, Dispatch::DriverFailed);
                    }
                    if let Err(e) = self.read(now_ns) {
                        return self.driver_refused(&e, Dispatch::DriverFailed);
                    }
                }
                if let Err(breach) =
                    self.s
                        .envelope
                        .check(&self.last_pose, &motion, &self.start_pose)
                {
                    self.gate.counts.count(Rejection::Envelope);
                    warn!(
                        reason = breach.name(),
                        detail = ?breach,
                        "move refused: beyond the robot's safety envelope; holding"
                    );
                    self.watch.disarm();
                    if let Err(e) = self.driver.hold(now_ns) {
                        error!("driver hold failed: {e}");
                    }
                    return Dispatch::Refused(breach);
                }
                self.ready = Some(ReadyMove {
                    motion,
                    deadline_ns: cmd.deadline_ns,
                    session_ns: cmd.session_ns,
                    received: cmd.received,
                });
                Dispatch::MoveReady
            }
        }
    }

    /// Starts the move [`Executor::dispatch`] made ready, unless its deadline has passed at
    /// `now_ns`. Pass a fresh clock: the process may have been stopped (SIGSTOP, scheduling)
    /// and the driver may have blocked stopping the previous motion since the wake-up; a move
    /// that became stale meanwhile is counted as a deadline rejection and the robot stays
    /// holding.
    pub fn start_move(&mut self, now_ns: u64) -> Start {
        let Some(m) = self.ready.take() else {
            return Start::Nothing;
        };
        self.dirty = true;
        if now_ns > m.deadline_ns {
            let late_ns = now_ns - m.deadline_ns;
            self.gate.counts.deadline = self.gate.counts.deadline.saturating_add(1);
            warn!(
                late_ms = late_ns as f64 * 1e-6,
                "command past its deadline once the previous motion had stopped: not executed"
            );
            return Start::Stale { late_ns };
        }
        self.watch.arm(m.session_ns, now_ns);
        self.executed = self.executed.saturating_add(1);
        self.audit
            .record(&m.received, &m.motion, &self.audit_limits, now_ns);
        match self.driver.command(&m.motion, now_ns) {
            Ok(()) => Start::Started,
            Err(e) => self.driver_refused(&e, Start::DriverFailed),
        }
    }

    /// Time passes (call it on every wake-up, after the messages): the controller watch holds a
    /// move whose controller has been silent for `safety.controller_timeout_ms` at `now_ns`.
    pub fn on_tick(&mut self, now_ns: u64) -> Tick {
        let Some(silent_ns) = self.watch.expired(now_ns) else {
            return Tick::Quiet;
        };
        let silent_ms = silent_ns as f64 * 1e-6;
        if self.last_read_motion == MotionState::Moving {
            warn!(
                silent_ms,
                "the controller fell silent during a move: holding"
            );
        } else {
            info!(
                silent_ms,
                "the controller fell silent after its last move: holding"
            );
        }
        if let Err(e) = self.driver.hold(now_ns) {
            error!("driver hold failed: {e}");
        }
        self.dirty = true;
        Tick::HeldSilentController { silent_ns }
    }

    /// Reads the driver's state at `now_ns` for the next RobotState. On an error the next
    /// RobotState reports `Fault` at the last pose read (and must be published).
    /// A robot that reports Fault, or a failed read, latches the fault; while latched the
    /// RobotState reports `Fault` whatever the driver says. The returned state is the
    /// driver's own (the daemon's watchdog follows it, not the latch).
    pub fn read(&mut self, now_ns: u64) -> Result<MotionState, DriverError> {
        match self.driver.read_state(now_ns) {
            Ok(st) => {
                self.last_pose = st.pose;
                self.last_read_motion = st.motion;
                if st.motion == MotionState::Fault {
                    self.latch(FaultCause::RobotFault);
                }
                self.report = Report {
                    pose: st.pose,
                    motion: if self.latched.is_some() {
                        MotionState::Fault
                    } else {
                        st.motion
                    },
                    settled_ns: st.settled_ns,
                };
                Ok(st.motion)
            }
            Err(e) => {
                self.latch(FaultCause::ReadFailed);
                self.report = Report {
                    pose: self.last_pose,
                    motion: MotionState::Fault,
                    settled_ns: 0,
                };
                self.dirty = true;
                Err(e)
            }
        }
    }

    /// Whether a RobotState is due regardless of the state clock: something happened since the
    /// last one (a refusal, an execution, a hold, a failed read) or the motion state changed.
    pub fn needs_publish(&self) -> bool {
        self.dirty || self.published_motion != Some(self.report.motion)
    }

    /// The next RobotState, stamped `stamp_ns` and numbered; it counts as published.
    pub fn state(&mut self, stamp_ns: u64) -> RobotState {
        self.seq += 1;
        let r = self.report;
        let t = r.pose.translation.vector;
        let q = r.pose.rotation.coords; // [x, y, z, w]
        let c = self.gate.counts;
        self.published_motion = Some(r.motion);
        self.dirty = false;
        RobotState {
            header: Header {
                seq: self.seq,
                stamp_ns,
            },
            session_ns: self.session_ns,
            translation_m: [t.x, t.y, t.z],
            rotation_xyzw: [q.x, q.y, q.z, q.w],
            last_command_seq: self.gate.last_seq(),
            command_session_ns: self.gate.session_ns(),
            settled_ns: r.settled_ns,
            executed: self.executed,
            rejected_deadline: c.deadline,
            rejected_sequence: c.sequence,
            rejected_limit: c.limit,
            rejected_invalid: c.invalid,
            rejected_stale: c.stale,
            rejected_envelope: c.envelope,
            rejected_faulted: c.faulted,
            executed_late: self.audit.late,
            executed_over_limit: self.audit.over_limit,
            motion_state: r.motion.as_u8(),
            fault_latched: u8::from(self.latched.is_some()),
            _pad: [0; 6],
        }
    }

    /// Before [`Executor::deactivate`]: holds at `now_ns` and reads the pose. `true` when the
    /// read succeeded; the next [`Executor::state`] then reports `Holding` there.
    pub fn stop(&mut self, now_ns: u64) -> bool {
        self.watch.disarm();
        self.admitted = None;
        self.ready = None;
        if self.driver_active() {
            self.driver.hold(now_ns).ok();
        }
        match self.driver.read_state(now_ns) {
            Ok(st) => {
                self.report = Report {
                    pose: st.pose,
                    motion: if self.latched.is_some() {
                        MotionState::Fault
                    } else {
                        MotionState::Holding
                    },
                    settled_ns: st.settled_ns,
                };
                true
            }
            Err(_) => false,
        }
    }

    /// Deactivates the driver (servo off with hses).
    pub fn deactivate(&mut self) -> Result<(), DriverError> {
        if !self.driver_active() {
            return Ok(());
        }
        self.driver.deactivate()
    }

    /// This robot session (`RobotState.session_ns`), set by [`Executor::activate`].
    pub fn session_ns(&self) -> u64 {
        self.session_ns
    }

    /// Commands executed, holds included (`RobotState.executed`).
    pub fn executed(&self) -> u32 {
        self.executed
    }

    /// Refusals by reason (`RobotState.rejected_*`).
    pub fn rejections(&self) -> RejectionCounts {
        self.gate.counts
    }

    /// Moves handed to the driver late or beyond the limits (must stay 0).
    pub fn audit(&self) -> ExecutionAudit {
        self.audit
    }

    /// The motion state of the last RobotState built, if any.
    pub fn published_motion(&self) -> Option<MotionState> {
        self.published_motion
    }

    pub fn driver(&self) -> &D {
        &self.driver
    }

    pub fn driver_mut(&mut self) -> &mut D {
        &mut self.driver
    }

    /// Whether the driver has servo power (a robot restored latched is only configured).
    fn driver_active(&self) -> bool {
        self.driver.lifecycle() == Lifecycle::Active
    }

    fn driver_refused<T>(&mut self, e: &DriverError, outcome: T) -> T {
        error!("driver refused a command: {e}");
        self.gate.counts.invalid = self.gate.counts.invalid.saturating_add(1);
        self.latch(FaultCause::DriverFailed);
        outcome
    }
}
