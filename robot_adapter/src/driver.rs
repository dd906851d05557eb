//! The robot driver interface and the robot-side command checks that hold for every driver.
//!
//! The lifecycle follows ros2_control's hardware interfaces: `configure` (connect, read
//! parameters) → `activate` (servo power on, ready to move) → `command` / `hold` /
//! `read_state` while active → `deactivate` (stop, power off). Every call is fallible with a
//! typed [`DriverError`], because a driver that talks to hardware (the HSES UDP driver) can
//! time out, lose the link or see a robot alarm at any call.

use std::net::{SocketAddr, ToSocketAddrs};

use ipc_types::{MotionState, PoseCommand};
use nalgebra::Isometry3;
use servo::Increment;
use tracing::warn;

/// Where a driver is in its lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lifecycle {
    Unconfigured,
    /// Configured but not accepting motion.
    Inactive,
    Active,
}

impl Lifecycle {
    /// `Ok` in state `want`; otherwise the `WrongState` error of `call`.
    pub fn require(self, want: Lifecycle, call: &'static str) -> Result<(), DriverError> {
        if self == want {
            Ok(())
        } else {
            Err(DriverError::WrongState { call, state: self })
        }
    }

    /// `Ok` once configured (inactive or active); otherwise the `WrongState` error of `call`.
    pub fn require_configured(self, call: &'static str) -> Result<(), DriverError> {
        if self == Lifecycle::Unconfigured {
            Err(DriverError::WrongState { call, state: self })
        } else {
            Ok(())
        }
    }

    /// Moves from `from` to `to`; in any other state it stays and `call` fails with
    /// `WrongState`.
    pub fn advance(
        &mut self,
        call: &'static str,
        from: Lifecycle,
        to: Lifecycle,
    ) -> Result<(), DriverError> {
        self.require(from, call)?;
        *self = to;
        Ok(())
    }
}

/// Why a driver call failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    #[error("`{call}` is not allowed in the {state:?} lifecycle state")]
    WrongState {
        call: &'static str,
        state: Lifecycle,
    },
    #[error("the driver refused the motion: {0}")]
    Refused(String),
    #[error("communication with the robot failed: {0}")]
    Communication(String),
    #[error("no answer from the robot within {0} ms")]
    Timeout(u64),
    #[error("the robot reports a fault: {0}")]
    Fault(String),
}

/// What a driver reports about the robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriverState {
    /// End-effector (flange/tool) pose in the base frame.
    pub pose: Isometry3<f64>,
    pub motion: MotionState,
    /// When the last motion ended (CLOCK_MONOTONIC ns), 0 while moving.
    pub settled_ns: u64,
}

/// A robot the daemon can command with end-effector increments.
pub trait RobotDriver {
    /// A short name for logs (`sim`, `hses`).
    fn name(&self) -> &'static str;
    fn lifecycle(&self) -> Lifecycle;
    /// Unconfigured → Inactive.
    fn configure(&mut self) -> Result<(), DriverError>;
    /// Inactive → Active.
    fn activate(&mut self) -> Result<(), DriverError>;
    /// Starts moving the end effector by `motion`, expressed in the current end-effector frame
    /// (the new flange frame in the old one). A motion in progress is replaced: the new one
    /// starts from wherever the robot is now.
    fn command(&mut self, motion: &Isometry3<f64>, now_ns: u64) -> Result<(), DriverError>;
    /// Stops where the robot is now and stays there until the next command.
    fn hold(&mut self, now_ns: u64) -> Result<(), DriverError>;
    /// The current pose and motion state.
    fn read_state(&mut self, now_ns: u64) -> Result<DriverState, DriverError>;
    /// Active → Inactive (stops any motion first).
    fn deactivate(&mut self) -> Result<(), DriverError>;
    /// An operator's deliberate reset: clears the driver's latched fault and the robot
    /// controller's alarm; servo power is switched on again only by the next activate/command
    /// path as today.
    ///
    /// A driver latches a fault (a robot alarm, an error status, a move whose outcome is
    /// unknown, a reply that came too late): from then on `command` returns
    /// [`DriverError::Fault`] without sending anything and `read_state` reports
    /// [`MotionState::Fault`], until this is called. Nothing calls it on its own: not the
    /// driver, not a timer, not the robot controller clearing its alarm. It fails, and the
    /// fault stays latched, if the alarm persists. Allowed once configured (Inactive or Active);
    /// the lifecycle does not change.
    ///
    /// The default (a driver that has nothing to reset) refuses, so nothing is cleared by
    /// accident; the sim and hses drivers implement it.
    fn reset(&mut self, now_ns: u64) -> Result<(), DriverError> {
        let _ = now_ns;
        Err(DriverError::Refused(format!(
            "the {} driver has no reset",
            self.name()
        )))
    }
}

/// A boxed driver is a driver (`vs-robot` picks one at run time).
impl<T: RobotDriver + ?Sized> RobotDriver for Box<T> {
    fn name(&self) -> &'static str {
        (**self).name()
    }
    fn lifecycle(&self) -> Lifecycle {
        (**self).lifecycle()
    }
    fn configure(&mut self) -> Result<(), DriverError> {
        (**self).configure()
    }
    fn activate(&mut self) -> Result<(), DriverError> {
        (**self).activate()
    }
    fn command(&mut self, motion: &Isometry3<f64>, now_ns: u64) -> Result<(), DriverError> {
        (**self).command(motion, now_ns)
    }
    fn hold(&mut self, now_ns: u64) -> Result<(), DriverError> {
        (**self).hold(now_ns)
    }
    fn read_state(&mut self, now_ns: u64) -> Result<DriverState, DriverError> {
        (**self).read_state(now_ns)
    }
    fn deactivate(&mut self) -> Result<(), DriverError> {
        (**self).deactivate()
    }
    fn reset(&mut self, now_ns: u64) -> Result<(), DriverError> {
        (**self).reset(now_ns)
    }
}

/// A driver's latched fault (see [`RobotDriver::reset`]): the first cause is kept, and every
/// move is refused without reaching the robot, until an operator's reset clears it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FaultLatch {
    /// The driver's name in the log line a latch writes (`HSES`, `UR`, `sim`).
    driver: &'static str,
    cause: Option<String>,
}

impl FaultLatch {
    pub const fn new(driver: &'static str) -> Self {
        Self {
            driver,
            cause: None,
        }
    }

    /// The latched cause, if any.
    pub fn cause(&self) -> Option<&str> {
        self.cause.as_deref()
    }

    pub fn is_latched(&self) -> bool {
        self.cause.is_some()
    }

    /// Latches `cause` (a cause already latched is kept) and returns it as the error of the
    /// call that found it.
    pub fn latch(&mut self, cause: String) -> DriverError {
        if self.cause.is_none() {
            warn!(fault = %cause, "{} driver in Fault until reset()", self.driver);
            self.cause = Some(cause.clone());
        }
        DriverError::Fault(cause)
    }

    /// While latched, the `Fault` error of a move (`call`) refused without sending anything.
    pub fn refuse(&self, call: &str) -> Result<(), DriverError> {
        match &self.cause {
            Some(f) => Err(DriverError::Fault(format!(
                "{call} refused: the driver is in Fault until reset() ({f})"
            ))),
            None => Ok(()),
        }
    }

    /// Unlatches (an operator's reset); the cause that was latched.
    pub fn clear(&mut self) -> Option<String> {
        self.cause.take()
    }

    /// Latches `cause` in place of whatever is latched, without a log line (a failed reset
    /// puts back the fault it took, or latches why it failed).
    pub fn restore(&mut self, cause: String) {
        self.cause = Some(cause);
    }
}

/// `r`, its `Fault` latched through `latch` (the driver's own, which also forgets what the
/// fault makes stale); any other result passes.
pub fn latch_faults<T>(
    r: Result<T, DriverError>,
    latch: impl FnOnce(String) -> DriverError,
) -> Result<T, DriverError> {
    match r {
        Err(DriverError::Fault(msg)) => Err(latch(msg)),
        other => other,
    }
}

/// When the robot came to rest, after a read that found it in `motion` at `now_ns`: 0 while
/// it moves, else the time of the first read that found it still (at least 1), kept.
pub fn settled_since(settled_ns: u64, motion: MotionState, now_ns: u64) -> u64 {
    match motion {
        MotionState::Moving => 0,
        _ if settled_ns == 0 => now_ns.max(1),
        _ => settled_ns,
    }
}

/// The first socket address `address` (`HOST:PORT`, or a `(host, port)` pair; `shown` names
/// it in the error) resolves to.
pub fn resolve(address: impl ToSocketAddrs, shown: &str) -> Result<SocketAddr, DriverError> {
    address
        .to_socket_addrs()
        .map_err(|e| DriverError::Communication(format!("resolving {shown:?}: {e}")))?
        .next()
        .ok_or_else(|| DriverError::Communication(format!("{shown:?} resolves to nothing")))
}

/// What a hardware driver's `Drop` does: an active driver going away stops the robot and
/// powers it off (best effort; a failure is logged).
pub fn deactivate_if_active(driver: &mut impl RobotDriver) {
    if driver.lifecycle() == Lifecycle::Active
        && let Err(e) = driver.deactivate()
    {
        warn!(driver = driver.name(), error = %e, "driver dropped while active: deactivation failed");
    }
}

/// Relative slack on every step bound (the per-axis limits here, the envelope's step, the jog's
/// check, the audit): a controller whose monitor scaled a step exactly to a limit must pass
/// despite rounding (through eq 16, for the envelope).
pub const LIMIT_SLACK: f64 = 1.0 + 1e-9;

/// The robot's own per-step limits, on the camera increment, per axis (as the paper limits
/// "each direction"), independent of whatever the controller's monitor did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepLimits {
    pub max_translation_m: f64,
    pub max_rotation_rad: f64,
}

/// Why a command was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// Received after its deadline.
    Deadline,
    /// Sequence number not after the last accepted one, or from an older controller session.
    Sequence,
    /// An axis of the camera increment beyond the robot's own per-step `[limits]`.
    Limit,
    /// Non-finite values, a missing deadline, or a stamp or session from the future (every
    /// stamp is CLOCK_MONOTONIC of this machine, so no honest sender's is later than now).
    Invalid,
    /// Older than `safety.max_command_age_ms` on arrival, by the robot's clock, or stamped
    /// before this robot session started.
    Stale,
    /// The flange motion it asks for breaks the robot's envelope (`crate::envelope`).
    Envelope,
    /// A move while the robot's fault is latched (until a reset).
    Faulted,
}

impl Rejection {
    pub fn name(self) -> &'static str {
        match self {
            Self::Deadline => "deadline",
            Self::Sequence => "sequence",
            Self::Limit => "limit",
            Self::Invalid => "invalid",
            Self::Stale => "stale",
            Self::Envelope => "envelope",
            Self::Faulted => "fault latched",
        }
    }
}

/// What to do with an accepted command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Accepted {
    Hold,
    Move(Increment),
}

/// Rejection counts, as published in RobotState.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RejectionCounts {
    pub deadline: u32,
    pub sequence: u32,
    pub limit: u32,
    pub invalid: u32,
    pub stale: u32,
    pub envelope: u32,
    pub faulted: u32,
}

impl RejectionCounts {
    /// Counts one rejection.
    pub fn count(&mut self, r: Rejection) {
        let c = match r {
            Rejection::Deadline => &mut self.deadline,
            Rejection::Sequence => &mut self.sequence,
            Rejection::Limit => &mut self.limit,
            Rejection::Invalid => &mut self.invalid,
            Rejection::Stale => &mut self.stale,
            Rejection::Envelope => &mut self.envelope,
            Rejection::Faulted => &mut self.faulted,
        };
        *c = c.saturating_add(1);
    }

    /// All of them.
    pub fn total(&self) -> u32 {
        [
            self.deadline,
            self.sequence,
            self.limit,
            self.invalid,
            self.stale,
            self.envelope,
            self.faulted,
        ]
        .iter()
        .fold(0u32, |a, b| a.saturating_add(*b))
    }
}

/// The checks a robot applies to every command before a driver sees it, judged by the robot's
/// own clock (`now_ns`) and its own session start, never by what the sender claims alone.
#[derive(Debug, Clone)]
pub struct CommandGate {
    limits: StepLimits,
    /// `safety.max_command_age_ms` in ns.
    max_age_ns: u64,
    /// When this robot session started: anything stamped earlier was meant for another robot.
    robot_session_ns: u64,
    session_ns: u64,
    last_seq: u64,
    pub counts: RejectionCounts,
}

impl CommandGate {
    pub fn new(limits: StepLimits, max_age_ns: u64) -> Self {
        Self {
            limits,
            max_age_ns,
            robot_session_ns: 0,
            session_ns: 0,
            last_seq: 0,
            counts: RejectionCounts::default(),
        }
    }

    /// The robot session starts at `ns` (the executor's activation).
    pub fn start_session(&mut self, ns: u64) {
        self.robot_session_ns = ns;
    }

    /// `header.seq` of the last accepted command.
    pub fn last_seq(&self) -> u64 {
        self.last_seq
    }

    /// `session_ns` of the controller whose commands are being accepted.
    pub fn session_ns(&self) -> u64 {
        self.session_ns
    }

    /// The latest time `cmd` may start: its own deadline, capped at its stamp plus the robot's
    /// `max_command_age` (a sender cannot extend how long its command stays valid).
    pub fn deadline_ns(&self, cmd: &PoseCommand) -> u64 {
        cmd.deadline_ns
            .min(cmd.header.stamp_ns.saturating_add(self.max_age_ns))
    }

    /// Checks one command received at `now_ns` (take it when the command is read, so an
    /// honest stamp is never later), counting a rejection by reason.
    pub fn check(&mut self, cmd: &PoseCommand, now_ns: u64) -> Result<Accepted, Rejection> {
        let r = self.classify(cmd, now_ns);
        match r {
            // A hold is obeyed whatever it says, but it moves the numbering (and so shows the
            // controller it was executed) only if it would pass as a move's header would: a
            // forged session from the future cannot lock out the real controller's.
            Ok(Accepted::Hold) if self.numbering(cmd, now_ns).is_err() => {}
            Ok(_) => {
                self.session_ns = cmd.session_ns;
                self.last_seq = cmd.header.seq;
            }
            Err(reason) => self.counts.count(reason),
        }
        r
    }

    /// The checks of a command's stamp, session and sequence number, by the robot's clock.
    fn numbering(&self, cmd: &PoseCommand, now_ns: u64) -> Result<(), Rejection> {
        if cmd.header.stamp_ns > now_ns || cmd.session_ns > now_ns {
            return Err(Rejection::Invalid);
        }
        if cmd.header.stamp_ns < self.robot_session_ns
            || now_ns - cmd.header.stamp_ns > self.max_age_ns
        {
            return Err(Rejection::Stale);
        }
        if cmd.session_ns < self.session_ns {
            return Err(Rejection::Sequence);
        }
        // A restarted controller starts a newer session whose numbering starts again.
        let last = if cmd.session_ns > self.session_ns {
            0
        } else {
            self.last_seq
        };
        if cmd.header.seq <= last {
            return Err(Rejection::Sequence);
        }
        Ok(())
    }

    fn classify(&self, cmd: &PoseCommand, now_ns: u64) -> Result<Accepted, Rejection> {
        // A hold is always safe to obey, whatever its age, order or origin.
        if cmd.is_hold() {
            return Ok(Accepted::Hold);
        }
        let values = cmd.translation_m.iter().chain(cmd.rotation_rad.iter());
        if !values.clone().all(|v| v.is_finite()) || cmd.deadline_ns == 0 {
            return Err(Rejection::Invalid);
        }
        self.numbering(cmd, now_ns)?;
        if now_ns > self.deadline_ns(cmd) {
            return Err(Rejection::Deadline);
        }
        let t_max = cmd
            .translation_m
            .iter()
            .fold(0.0_f64, |m, v| m.max(v.abs()));
        let r_max = cmd.rotation_rad.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        if t_max > self.limits.max_translation_m * LIMIT_SLACK
            || r_max > self.limits.max_rotation_rad * LIMIT_SLACK
        {
            return Err(Rejection::Limit);
        }
        Ok(Accepted::Move(Increment::new(
            cmd.translation_m.into(),
            cmd.rotation_rad.into(),
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::Header;

    const AGE: u64 = 1_000;

    fn cmd(seq: u64, session: u64, deadline: u64, t: f64) -> PoseCommand {
        PoseCommand {
            header: Header {
                seq,
                stamp_ns: session.saturating_add(1),
            },
            session_ns: session,
            deadline_ns: deadline,
            translation_m: [t, 0.0, 0.0],
            ..Default::default()
        }
    }

    fn gate() -> CommandGate {
        CommandGate::new(
            StepLimits {
                max_translation_m: 0.2,
                max_rotation_rad: 0.1,
            },
            AGE,
        )
    }

    #[test]
    fn sequence_deadline_and_limits_are_enforced() {
        let mut g = gate();
        assert!(matches!(
            g.check(&cmd(1, 10, 100, 0.1), 50),
            Ok(Accepted::Move(_))
        ));
        assert_eq!(g.check(&cmd(1, 10, 100, 0.1), 50), Err(Rejection::Sequence));
        assert_eq!(
            g.check(&cmd(2, 10, 100, 0.1), 101),
            Err(Rejection::Deadline)
        );
        assert_eq!(g.check(&cmd(3, 10, 100, 0.3), 50), Err(Rejection::Limit));
        assert_eq!(
            g.check(&cmd(4, 10, 100, f64::NAN), 50),
            Err(Rejection::Invalid)
        );
        assert_eq!(g.check(&cmd(5, 9, 100, 0.1), 50), Err(Rejection::Sequence));
        assert_eq!(
            g.counts,
            RejectionCounts {
                deadline: 1,
                sequence: 2,
                limit: 1,
                invalid: 1,
                ..RejectionCounts::default()
            }
        );
        assert_eq!(g.last_seq(), 1);
    }

    #[test]
    fn a_new_session_restarts_numbering_and_holds_always_pass() {
        let mut g = gate();
        assert!(g.check(&cmd(7, 10, 100, 0.0), 20).is_ok());
        assert!(g.check(&cmd(1, 20, 100, 0.0), 30).is_ok());
        assert_eq!(g.check(&cmd(1, 20, 100, 0.0), 30), Err(Rejection::Sequence));
        let mut hold = cmd(1, 5, 1, 0.0);
        hold.hold = 1;
        assert_eq!(g.check(&hold, 1000), Ok(Accepted::Hold));
    }

    #[test]
    fn a_rejected_command_does_not_consume_its_sequence_number() {
        let mut g = gate();
        assert_eq!(g.check(&cmd(1, 10, 100, 0.5), 20), Err(Rejection::Limit));
        assert!(g.check(&cmd(1, 10, 100, 0.1), 20).is_ok());
    }

    #[test]
    fn age_and_session_are_judged_by_the_robots_clock() {
        let mut g = gate();
        g.start_session(10_000);
        // Stamped 1 ns after boot with a deadline at the end of time: from before this robot
        // session, refused whatever its deadline says.
        let mut old = cmd(1, 0, u64::MAX, 0.1);
        old.header.stamp_ns = 1;
        assert_eq!(g.check(&old, 20_000), Err(Rejection::Stale));
        // Older than the robot's own maximum age on arrival.
        let mut late = cmd(1, 10_000, u64::MAX, 0.1);
        late.header.stamp_ns = 10_500;
        assert_eq!(g.check(&late, 10_500 + AGE + 1), Err(Rejection::Stale));
        // Within the age, its far deadline is capped at stamp + age.
        assert_eq!(g.deadline_ns(&late), 10_500 + AGE);
        assert!(g.check(&late, 10_500 + AGE).is_ok());
        // A stamp or a session from the future is a lie on one machine's clock.
        let mut future = cmd(2, 10_000, u64::MAX, 0.1);
        future.header.stamp_ns = 30_000;
        assert_eq!(g.check(&future, 20_000), Err(Rejection::Invalid));
        let mut jump = cmd(1, u64::MAX - 1, u64::MAX, 0.1);
        jump.header.stamp_ns = 19_000;
        assert_eq!(g.check(&jump, 20_000), Err(Rejection::Invalid));
        assert_eq!((g.counts.stale, g.counts.invalid), (2, 2), "{:?}", g.counts);
    }

    #[test]
    fn a_forged_hold_is_obeyed_but_cannot_lock_out_the_controllers_session() {
        let mut g = gate();
        g.start_session(10);
        assert!(g.check(&cmd(5, 100, 10_000, 0.1), 200).is_ok());
        let mut hold = cmd(1, u64::MAX, 0, 0.0);
        hold.hold = 1;
        assert_eq!(g.check(&hold, 300), Ok(Accepted::Hold));
        // The numbering is the real controller's still: its next command passes.
        assert_eq!(g.session_ns(), 100);
        assert!(g.check(&cmd(6, 100, 10_000, 0.1), 400).is_ok());
    }
}
