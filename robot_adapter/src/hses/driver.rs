//! [`HsesDriver`]: the [`RobotDriver`] lifecycle on a Yaskawa controller over HSES.
//!
//! - `configure`: opens the UDP client, reads status (alarm/error → `Fault` with the alarm's
//!   code and text, not play mode with command remote → `Refused`) and the Cartesian position.
//! - `activate`: refused while a fault is latched; releases a leftover command hold, servo on
//!   (0x83), waits until the status shows the servo on.
//! - `command`: refused with `Fault` while a fault is latched, without sending anything.
//!   Otherwise exactly one 0x8A straight incremental move in the TOOL frame per call, never
//!   resent. The HSES hold left by `hold` is switched off first; a motion still in progress is
//!   stopped first (hold on, wait, hold off) because the controller refuses a move while the
//!   manipulator operates.
//! - `hold`: hold on (the controller stops the motion), wait until `running` clears. The hold
//!   stays on: the robot stays stopped, servo on, until the next `command` switches it off.
//! - `read_state`: status + position (two round trips), at most once per `poll_interval_ms`;
//!   faster calls return the cached state. `Fault` while a fault is latched.
//! - `reset`: the operator's reset: 0x82 alarm reset / error cancel if the status shows one,
//!   then the status again; clears the latched fault only if no alarm or error remains.
//! - `deactivate`: hold on, wait until stopped, servo off, hold off.
//!
//! **Latched faults.** A robot alarm or error, a controller refusal that `map_err` calls a
//! fault (servo power unavailable, home position), a move whose outcome is unknown (no reply,
//! no motion seen), a reply to a move that arrives after its timeout, a move the controller
//! accepted that never shows motion, and a controller that resumes a move when the hold is
//! released all latch the driver in Fault: from then on `command` and `activate` return
//! `Fault` without sending anything, and `read_state` reports `MotionState::Fault`, until
//! [`RobotDriver::reset`]. Clearing the alarm on the controller alone does not unlatch it.
//! `hold` and `deactivate` always work.
//!
//! A lost move reply with motion seen is reported as [`DriverError::Communication`] with the
//! client's evidence; the move is never resent, and the driver keeps reporting `Moving` while
//! the robot executes it. See docs/HSES.md, "Using the hses driver" and "Safety".

use std::net::SocketAddr;
use std::ops::RangeInclusive;
use std::time::{Duration, Instant};

use ipc_types::MotionState;
use nalgebra::Isometry3;
use serde::Deserialize;
use tracing::{info, warn};

use super::client::MoveOutcome;
use super::client::{
    ClientConfig, ClientStats, HsesClient, LateReply, LostMoveReport, MotionEvidence,
};
use super::codec::{
    ALARM_INSTANCE_LATEST, CartesianPosition, MoveSpeed, ResetKind, RobotStatus, added, coordinate,
    tool_increment_from_isometry,
};
use super::error::HsesError;
use crate::driver::{self, DriverError, DriverState, FaultLatch, Lifecycle, RobotDriver};
use crate::section::{DriverSection, SectionError, check_ranges};

/// Allowed range of `timeout_ms`.
pub const TIMEOUT_MS_RANGE: RangeInclusive<u64> = 1..=10_000;
/// Allowed range of `read_retries`.
pub const READ_RETRIES_RANGE: RangeInclusive<u32> = 0..=10;
/// Allowed range of `translation_speed_mm_s`.
pub const TRANSLATION_SPEED_MM_S_RANGE: RangeInclusive<f64> = 0.1..=500.0;
/// Allowed range of `rotation_speed_deg_s`.
pub const ROTATION_SPEED_DEG_S_RANGE: RangeInclusive<f64> = 0.1..=180.0;
/// Allowed range of `settle_timeout_ms`.
pub const SETTLE_TIMEOUT_MS_RANGE: RangeInclusive<u64> = 10..=600_000;
/// Allowed range of `poll_interval_ms`.
pub const POLL_INTERVAL_MS_RANGE: RangeInclusive<u64> = 1..=1_000;

/// Largest per-axis difference (µm / 0.0001°) still counted as "not moved" (the client's).
const STILL_TOLERANCE: i32 = 2;

/// Settings of the HSES driver: the `[hses]` section of robot.toml.
#[derive(Debug, Clone, PartialEq, Deserialize)]
// A missing key takes its default; a missing address is empty, which `validate` refuses.
#[serde(deny_unknown_fields, default = "crate::section::unaddressed")]
pub struct HsesDriverConfig {
    /// Controller address, `HOST:PORT` (the robot-control port is 10040).
    pub address: String,
    /// Reply timeout per attempt.
    pub timeout_ms: u64,
    /// Extra attempts for idempotent requests (status, position, servo, hold); never moves.
    pub read_retries: u32,
    /// Straight-move speed V when translation dominates the motion time.
    pub translation_speed_mm_s: f64,
    /// Straight-move speed VR when rotation dominates the motion time.
    pub rotation_speed_deg_s: f64,
    /// How long to wait for the robot to stop (hold, deactivate), the servo to come on, and an
    /// accepted move to show motion.
    pub settle_timeout_ms: u64,
    /// Shortest time between two status/position polls of `read_state`; also the polling period
    /// while waiting for a stop.
    pub poll_interval_ms: u64,
}

/// The `[hses]` section of robot.toml.
impl DriverSection for HsesDriverConfig {
    const NAME: &'static str = "hses";

    /// `address` with every other key at its default.
    fn with_address(address: impl Into<String>) -> Self {
        Self {
            address: address.into(),
            timeout_ms: 200,
            read_retries: 2,
            translation_speed_mm_s: 50.0,
            rotation_speed_deg_s: 10.0,
            settle_timeout_ms: 10_000,
            poll_interval_ms: 10,
        }
    }

    fn validate(&self) -> Result<(), SectionError> {
        if !address_is_well_formed(&self.address) {
            return Err(SectionError::Invalid {
                section: Self::NAME,
                key: "address",
                value: format!("{:?}", self.address),
                allowed: "\"HOST:PORT\" with a port in [1, 65535] (IPv6 as \"[ADDR]:PORT\")".into(),
            });
        }
        check_ranges!(self,
            timeout_ms => TIMEOUT_MS_RANGE,
            read_retries => READ_RETRIES_RANGE,
            translation_speed_mm_s => TRANSLATION_SPEED_MM_S_RANGE,
            rotation_speed_deg_s => ROTATION_SPEED_DEG_S_RANGE,
            settle_timeout_ms => SETTLE_TIMEOUT_MS_RANGE,
            poll_interval_ms => POLL_INTERVAL_MS_RANGE,
        );
        Ok(())
    }
}

impl HsesDriverConfig {
    fn client_config(&self) -> ClientConfig {
        ClientConfig {
            timeout: Duration::from_millis(self.timeout_ms),
            read_retries: self.read_retries,
            settle_poll: Duration::from_millis(self.poll_interval_ms),
            still_tolerance: STILL_TOLERANCE,
        }
    }
}

fn address_is_well_formed(a: &str) -> bool {
    if let Ok(s) = a.parse::<SocketAddr>() {
        // Port 0 would "connect" nowhere: the controller listens on a real port.
        return s.port() != 0;
    }
    let Some((host, port)) = a.rsplit_once(':') else {
        return false;
    };
    let port_ok = port.parse::<u16>().is_ok_and(|p| p != 0);
    let host_ok = !host.is_empty()
        && host
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '.' || c == '-');
    port_ok && host_ok
}

fn ms(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

/// Maps a client error to the driver's error kinds.
fn map_err(e: HsesError) -> DriverError {
    match e {
        HsesError::Timeout { attempts, timeout } => {
            DriverError::Timeout(ms(timeout).saturating_mul(u64::from(attempts)))
        }
        HsesError::SettleTimeout(d) => DriverError::Timeout(ms(d)),
        HsesError::Alarm
        | HsesError::ServoPowerUnavailable
        | HsesError::HomePositionNotRegistered => DriverError::Fault(e.to_string()),
        HsesError::ServoOff { .. }
        | HsesError::NotRemote { .. }
        | HsesError::Hold { .. }
        | HsesError::RobotOperating
        | HsesError::NonFinite { .. }
        | HsesError::OutOfRange { .. }
        | HsesError::Controller { .. } => DriverError::Refused(e.to_string()),
        HsesError::MoveOutcomeUnknown(report) => DriverError::Communication(describe_lost(&report)),
        HsesError::Io(_)
        | HsesError::Codec(_)
        | HsesError::UndefinedCommand
        | HsesError::InvalidElement
        | HsesError::NoSuchInstance => DriverError::Communication(e.to_string()),
    }
}

/// The evidence of a lost move reply, for the error message.
fn describe_lost(r: &LostMoveReport) -> String {
    let evidence = match r.evidence {
        MotionEvidence::Running => "the robot was seen running (the move started)",
        MotionEvidence::MovedFromReference => {
            "the position moved away from where the robot was at rest (the move started)"
        }
        MotionEvidence::NoneSeen => "no motion seen (outcome unknown: it may still execute)",
    };
    let status = match &r.status {
        Some(s) => format!(
            "running={} alarm={} servo_on={}",
            s.running, s.alarm, s.servo_on
        ),
        None => "unreadable".to_owned(),
    };
    let position = match &r.position {
        Some(p) => format!("{:?}", p.units),
        None => "unreadable".to_owned(),
    };
    format!(
        "0x8A move reply lost (request id {}, increment {:?} µm/0.0001°); {evidence}; \
         read back: status {status}, position {position}; NOT resent — re-measure before the \
         next command",
        r.request_id, r.units
    )
}

fn describe_late(l: &LateReply) -> String {
    let answer = if l.status == 0 {
        "accepted".to_owned()
    } else {
        format!(
            "status {:#04x}, added status {:#06x} ({})",
            l.status,
            l.added_status,
            added::describe(l.added_status).unwrap_or("undocumented code")
        )
    };
    format!(
        "the reply to 0x8A move request {} arrived {} ms after the driver had given up on it \
         ({answer}): the controller processed the move late, so it may have executed after \
         its outcome was reported",
        l.request_id,
        ms(l.after_giving_up)
    )
}

fn within(a: &[i32; 6], b: &[i32; 6], tol: i32) -> bool {
    const FULL_TURN: i64 = 360 * 10_000;
    a.iter().zip(b.iter()).enumerate().all(|(i, (x, y))| {
        let mut d = (i64::from(*x) - i64::from(*y)).abs();
        if i >= 3 {
            d %= FULL_TURN;
            d = d.min(FULL_TURN - d);
        }
        d <= i64::from(tol)
    })
}

/// A move that was sent and whose end has not been seen yet.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PendingMove {
    sent_ns: u64,
    /// Position before the move.
    before: [i32; 6],
    /// Large enough (beyond the still tolerance) that its motion must be visible.
    visible: bool,
    /// The controller replied that it accepted the move (false: reply lost).
    confirmed: bool,
    /// `running` or a displacement has been seen since it was sent.
    started: bool,
}

/// What became of a 0x8A the driver sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MoveFate {
    /// The controller replied that it accepted the move.
    Accepted,
    /// The reply was lost, but the robot was seen running or moved away from where it was at
    /// rest: the move is executing (or done).
    StartedReplyLost,
    /// No reply and no motion seen: it may or may not execute. The driver is in Fault.
    Unknown,
    /// The controller answered with a refusal: it does not execute.
    Refused,
}

/// The last 0x8A the driver sent ([`HsesDriver::last_move`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SentMove {
    /// Its number: [`HsesDriver::moves_sent`] right after it was sent.
    pub seq: u64,
    /// The increment (µm, 0.0001°).
    pub units: [i32; 6],
    pub fate: MoveFate,
}

/// The Yaskawa HSES robot driver.
#[derive(Debug)]
pub struct HsesDriver {
    config: HsesDriverConfig,
    lifecycle: Lifecycle,
    client: Option<HsesClient>,
    /// Time (the caller's `now_ns`) and result of the last poll.
    cache: Option<(u64, DriverState)>,
    pending: Option<PendingMove>,
    /// The driver switched the HSES hold on (`hold`, or a stop) and has not switched it off
    /// again: the next command does.
    hold_on: bool,
    settled_ns: u64,
    /// The latched fault: set by any fault (see the module docs), cleared only by `reset`.
    fault: FaultLatch,
    /// Position of the last poll that saw the robot still with no move pending.
    still: Option<CartesianPosition>,
    moves_sent: u64,
    last_move: Option<SentMove>,
}

impl HsesDriver {
    /// Validates `config`; nothing is sent until [`RobotDriver::configure`].
    pub fn new(config: HsesDriverConfig) -> Result<Self, SectionError> {
        config.validate()?;
        Ok(Self {
            config,
            lifecycle: Lifecycle::Unconfigured,
            client: None,
            cache: None,
            pending: None,
            hold_on: false,
            settled_ns: 0,
            fault: FaultLatch::new("HSES"),
            still: None,
            moves_sent: 0,
            last_move: None,
        })
    }

    pub fn config(&self) -> &HsesDriverConfig {
        &self.config
    }

    /// 0x8A datagrams sent so far (each at most once).
    pub fn moves_sent(&self) -> u64 {
        self.moves_sent
    }

    /// The last 0x8A sent and what became of it, as far as the driver knows.
    pub fn last_move(&self) -> Option<SentMove> {
        self.last_move
    }

    /// The latched fault, if any (cleared only by [`RobotDriver::reset`]).
    pub fn fault(&self) -> Option<&str> {
        self.fault.cause()
    }

    /// The client's counters, once configured.
    pub fn client_stats(&self) -> Option<ClientStats> {
        self.client.as_ref().map(HsesClient::stats)
    }

    fn settle_timeout(&self) -> Duration {
        Duration::from_millis(self.config.settle_timeout_ms)
    }

    fn poll_interval(&self) -> Duration {
        Duration::from_millis(self.config.poll_interval_ms)
    }

    fn require_active(&self, call: &'static str) -> Result<(), DriverError> {
        self.lifecycle.require(Lifecycle::Active, call)
    }

    /// Latches `msg`; the cached state no longer stands.
    fn latch(&mut self, msg: String) -> DriverError {
        self.cache = None;
        self.fault.latch(msg)
    }

    fn latch_faults<T>(&mut self, r: Result<T, DriverError>) -> Result<T, DriverError> {
        driver::latch_faults(r, |msg| self.latch(msg))
    }

    /// Latches a late move reply the client has seen, if any.
    fn check_late(&mut self) -> Result<(), DriverError> {
        match self
            .client
            .as_mut()
            .and_then(HsesClient::take_late_move_reply)
        {
            Some(late) => Err(self.latch(describe_late(&late))),
            None => Ok(()),
        }
    }

    fn client(&mut self) -> Result<&mut HsesClient, DriverError> {
        self.client
            .as_mut()
            .ok_or_else(|| DriverError::Communication("no HSES client (not configured)".into()))
    }

    fn read_status(&mut self) -> Result<RobotStatus, DriverError> {
        self.client()?.read_status().map_err(map_err)
    }

    fn read_position(&mut self) -> Result<CartesianPosition, DriverError> {
        let p = self.client()?.read_cartesian_position().map_err(map_err)?;
        if p.data_type != coordinate::BASE && p.data_type != coordinate::ROBOT {
            return Err(DriverError::Communication(format!(
                "position reported in coordinate {} (expected 16 base or 17 robot)",
                p.data_type
            )));
        }
        Ok(p)
    }

    fn set_hold(&mut self, on: bool) -> Result<(), DriverError> {
        self.client()?.set_hold(on).map_err(map_err)
    }

    /// The controller's current alarm (0x70) as text; if it cannot be read, why.
    fn alarm_text(&mut self, st: &RobotStatus) -> String {
        let alarm = self
            .client()
            .and_then(|c| c.read_alarm(ALARM_INSTANCE_LATEST).map_err(map_err));
        let what = match alarm {
            Ok(a) if a.code != 0 => a.to_string(),
            Ok(_) => "no alarm code reported".to_owned(),
            Err(e) => format!("alarm data unreadable: {e}"),
        };
        if st.error && !st.alarm {
            format!("operation error (status bit \"error\"); {what}")
        } else {
            what
        }
    }

    /// Reads the alarm and latches the fault `context: alarm`.
    fn alarm_fault(&mut self, context: &str, st: &RobotStatus) -> DriverError {
        let text = self.alarm_text(st);
        self.latch(format!("{context}: the robot controller reports {text}"))
    }

    /// Polls status until `running` is clear, up to the settle timeout. An alarm stops the
    /// robot too; it is a (latched) fault unless `alarm_ok`.
    fn wait_stopped(&mut self, alarm_ok: bool) -> Result<(), DriverError> {
        let deadline = Instant::now() + self.settle_timeout();
        loop {
            let st = self.read_status()?;
            if (st.alarm || st.error) && !alarm_ok {
                return Err(self.alarm_fault("while stopping", &st));
            }
            if !st.running {
                return Ok(());
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(DriverError::Timeout(self.config.settle_timeout_ms));
            }
            std::thread::sleep(self.poll_interval().min(deadline - now));
        }
    }

    /// Hold on and wait until the robot has stopped; the hold stays on. On a timeout the hold
    /// is on too (nothing moves until a command releases it).
    fn stop(&mut self) -> Result<(), DriverError> {
        self.set_hold(true)?;
        self.hold_on = true;
        self.pending = None;
        self.wait_stopped(false)
    }

    /// Hold off (a move has been admitted), then checks that the robot stays still: a
    /// controller that resumes the interrupted move is held again and latches a fault.
    fn release_hold(&mut self) -> Result<(), DriverError> {
        self.set_hold(false)?;
        self.hold_on = false;
        let st = self.read_status()?;
        if st.alarm || st.error {
            return Err(self.alarm_fault("after releasing the hold", &st));
        }
        if st.running {
            let rehold = self.set_hold(true);
            self.hold_on = rehold.is_ok();
            return Err(self.latch(format!(
                "the controller resumed the interrupted move when the hold was released; hold \
                 switched on again ({})",
                match rehold {
                    Ok(()) => "ok".to_owned(),
                    Err(e) => format!("failed: {e}"),
                }
            )));
        }
        Ok(())
    }

    /// Where the robot is at rest before a move, with the hold off: the still position of the
    /// last poll if nothing changed since, else status and position read now, releasing the
    /// driver's hold or stopping a motion in progress first.
    fn prepare_move(&mut self) -> Result<CartesianPosition, DriverError> {
        if let (None, Some(p), false) = (self.pending, self.still, self.hold_on) {
            return Ok(p);
        }
        let st = self.read_status()?;
        if st.alarm || st.error {
            return Err(self.alarm_fault("before a move", &st));
        }
        if st.running {
            self.stop()?;
        }
        if self.hold_on || st.hold_command {
            self.release_hold()?;
        }
        self.read_position()
    }

    /// V or VR, whichever makes the motion take longer, so neither speed is exceeded.
    fn speed_for(&self, motion: &Isometry3<f64>) -> Result<MoveSpeed, DriverError> {
        let dist_mm = motion.translation.vector.norm() * 1000.0;
        let angle_deg = motion.rotation.angle().to_degrees();
        let v = self.config.translation_speed_mm_s;
        let w = self.config.rotation_speed_deg_s;
        let speed = if angle_deg / w > dist_mm / v {
            MoveSpeed::rotation_deg_per_s(w)
        } else {
            MoveSpeed::translation_mm_per_s(v)
        };
        speed.map_err(map_err)
    }

    fn command_inner(
        &mut self,
        motion: &Isometry3<f64>,
        units: [i32; 6],
        speed: MoveSpeed,
        now_ns: u64,
    ) -> Result<(), DriverError> {
        self.cache = None;
        // A late move reply that came in while the socket was idle forbids this move.
        self.client()?.drain().map_err(map_err)?;
        self.check_late()?;
        let before = self.prepare_move()?;
        self.check_late()?;
        self.still = None;
        self.moves_sent += 1;
        let client = self.client()?;
        // The lost-reply rule judges the move against where the robot was at rest.
        client.set_settled_reference(before);
        let outcome = client.move_straight_incremental_tool(motion, speed);
        let visible = units.iter().any(|u| u.abs() > STILL_TOLERANCE);
        let mut pending = PendingMove {
            sent_ns: now_ns,
            before: before.units,
            visible,
            confirmed: true,
            started: false,
        };
        let (fate, result) = match outcome {
            Ok(MoveOutcome::Accepted) => {
                self.pending = Some(pending);
                self.settled_ns = 0;
                (MoveFate::Accepted, Ok(()))
            }
            Ok(MoveOutcome::StartedReplyLost(report)) => {
                pending.confirmed = false;
                pending.started = true;
                self.pending = Some(pending);
                self.settled_ns = 0;
                let e = DriverError::Communication(describe_lost(&report));
                (MoveFate::StartedReplyLost, Err(e))
            }
            Err(HsesError::MoveOutcomeUnknown(report)) => {
                // It may still execute, at any time: nothing more may be sent.
                let e = self.latch(describe_lost(&report));
                (MoveFate::Unknown, Err(e))
            }
            Err(HsesError::Alarm) => {
                let st = RobotStatus {
                    alarm: true,
                    ..RobotStatus::default()
                };
                let e = self.alarm_fault("the controller refused the move", &st);
                (MoveFate::Refused, Err(e))
            }
            // Refused before the datagram left (encoding, the socket's send): nothing was sent.
            Err(
                e @ (HsesError::Io(_)
                | HsesError::Codec(_)
                | HsesError::NonFinite { .. }
                | HsesError::OutOfRange { .. }),
            ) => {
                self.moves_sent -= 1;
                self.still = Some(before);
                return Err(map_err(e));
            }
            Err(e) => {
                // The controller answered and refused: the robot is where it was.
                let e = map_err(e);
                if !matches!(e, DriverError::Fault(_)) {
                    self.still = Some(before);
                }
                (MoveFate::Refused, Err(e))
            }
        };
        self.last_move = Some(SentMove {
            seq: self.moves_sent,
            units,
            fate,
        });
        // An earlier move's late reply read during this exchange: this move's own result stands
        // (it may well be executing), and the fault shows from the next call on.
        self.check_late().ok();
        result
    }

    /// Reads status and position and derives the motion state.
    fn poll(&mut self, now_ns: u64) -> Result<DriverState, DriverError> {
        let status = self.read_status()?;
        if (status.alarm || status.error) && !self.fault.is_latched() {
            self.alarm_fault("robot controller alarm", &status);
        }
        let pos = self.read_position()?;
        self.check_late().ok();
        let motion = self.classify(&status, &pos, now_ns);
        self.settled_ns = driver::settled_since(self.settled_ns, motion, now_ns);
        // The next command may skip its status read only after a still, fault-free poll.
        self.still = match motion {
            MotionState::Settled | MotionState::Holding if self.pending.is_none() => Some(pos),
            _ => None,
        };
        Ok(DriverState {
            pose: pos.to_isometry(),
            motion,
            settled_ns: self.settled_ns,
        })
    }

    fn classify(&mut self, st: &RobotStatus, pos: &CartesianPosition, now_ns: u64) -> MotionState {
        if st.alarm || st.error {
            // An alarm stops the motion.
            self.pending = None;
            return MotionState::Fault;
        }
        if self.fault.is_latched() {
            return MotionState::Fault;
        }
        if self.lifecycle == Lifecycle::Active && !(st.servo_on && st.remote) {
            return MotionState::Fault;
        }
        if st.running {
            if let Some(p) = &mut self.pending {
                p.started = true;
            }
            return MotionState::Moving;
        }
        if let Some(p) = self.pending {
            let moved = !within(&p.before, &pos.units, STILL_TOLERANCE);
            let waited_ns = now_ns.saturating_sub(p.sent_ns);
            let limit_ns = self.config.settle_timeout_ms.saturating_mul(1_000_000);
            if p.started || moved || !p.visible {
                self.pending = None;
            } else if waited_ns <= limit_ns {
                // The running bit may lag the reply: not settled before motion was seen.
                return MotionState::Moving;
            } else {
                self.pending = None;
                self.latch(format!(
                    "the controller {} a move but no motion was seen within {} ms",
                    if p.confirmed {
                        "accepted"
                    } else {
                        "may have received"
                    },
                    self.config.settle_timeout_ms
                ));
                return MotionState::Fault;
            }
        }
        if st.held() || self.hold_on {
            MotionState::Holding
        } else {
            MotionState::Settled
        }
    }

    fn hold_inner(&mut self, now_ns: u64) -> Result<(), DriverError> {
        let t0 = Instant::now();
        self.cache = None;
        self.still = None;
        self.stop()?;
        let pos = self.read_position()?;
        self.still = Some(pos);
        if self.settled_ns == 0 {
            let elapsed = u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX);
            self.settled_ns = now_ns.saturating_add(elapsed).max(1);
        }
        Ok(())
    }

    fn reset_inner(&mut self) -> Result<(), DriverError> {
        // Late replies that came in before the reset are part of what is being reset.
        self.client()?.drain().map_err(map_err)?;
        let late = self
            .client
            .as_mut()
            .and_then(HsesClient::take_late_move_reply);
        if let Some(l) = late {
            info!(late = %describe_late(&l), "reset: acknowledging a late move reply");
        }
        let st = self.read_status()?;
        if st.alarm {
            self.client()?
                .reset_alarm(ResetKind::AlarmReset)
                .map_err(map_err)?;
        }
        if st.error {
            self.client()?
                .reset_alarm(ResetKind::ErrorCancel)
                .map_err(map_err)?;
        }
        let st = self.read_status()?;
        if st.alarm || st.error {
            let text = self.alarm_text(&st);
            let msg = format!("the alarm persists after the reset: the controller reports {text}");
            warn!("{msg}");
            return Err(DriverError::Fault(msg));
        }
        if st.running {
            return Err(DriverError::Refused(
                "the robot is moving: hold and let it stop before the reset".into(),
            ));
        }
        // Anything that arrived late meanwhile is acknowledged by this reset as well.
        self.client()?.drain().map_err(map_err)?;
        let _ = self
            .client
            .as_mut()
            .and_then(HsesClient::take_late_move_reply);
        Ok(())
    }
}

impl RobotDriver for HsesDriver {
    fn name(&self) -> &'static str {
        "hses"
    }

    fn lifecycle(&self) -> Lifecycle {
        self.lifecycle
    }

    fn configure(&mut self) -> Result<(), DriverError> {
        self.lifecycle
            .require(Lifecycle::Unconfigured, "configure")?;
        let addr = driver::resolve(self.config.address.as_str(), &self.config.address)?;
        self.client =
            Some(HsesClient::connect(addr, self.config.client_config()).map_err(map_err)?);
        let result = (|| {
            let st = self.read_status()?;
            if st.alarm || st.error {
                let text = self.alarm_text(&st);
                return Err(DriverError::Fault(format!(
                    "controller at {addr} reports {text} (alarm={}, error={})",
                    st.alarm, st.error
                )));
            }
            if !(st.play && st.remote) {
                return Err(DriverError::Refused(format!(
                    "controller at {addr} is not in play mode with command remote (play={}, \
                     remote={})",
                    st.play, st.remote
                )));
            }
            let pos = self.read_position()?;
            Ok((st, pos))
        })();
        match result {
            Ok((st, pos)) => {
                self.still = (!st.running).then_some(pos);
                self.cache = None;
                self.lifecycle = Lifecycle::Inactive;
                info!(%addr, units = ?pos.units, "HSES driver configured");
                Ok(())
            }
            Err(e) => {
                self.client = None;
                Err(e)
            }
        }
    }

    fn activate(&mut self) -> Result<(), DriverError> {
        self.lifecycle.require(Lifecycle::Inactive, "activate")?;
        self.fault.refuse("activate")?;
        let r = (|| {
            let st = self.read_status()?;
            if st.alarm || st.error {
                return Err(self.alarm_fault("activate", &st));
            }
            if !(st.play && st.remote) {
                return Err(DriverError::Refused(
                    "controller is not in play mode with command remote".into(),
                ));
            }
            if st.hold_pendant || st.hold_external {
                return Err(DriverError::Refused(
                    "controller is held by the pendant or an external hold".into(),
                ));
            }
            if st.hold_command {
                // A command hold left by an earlier session (or by our own hold): activation is
                // deliberate, so it is released.
                self.set_hold(false)?;
            }
            self.hold_on = false;
            self.client()?.set_servo(true).map_err(map_err)?;
            let deadline = Instant::now() + self.settle_timeout();
            loop {
                let st = self.read_status()?;
                if st.alarm || st.error {
                    return Err(self.alarm_fault("while turning servo on", &st));
                }
                if st.servo_on {
                    return Ok(());
                }
                let now = Instant::now();
                if now >= deadline {
                    return Err(DriverError::Fault(format!(
                        "servo power did not come on within {} ms",
                        self.config.settle_timeout_ms
                    )));
                }
                std::thread::sleep(self.poll_interval().min(deadline - now));
            }
        })();
        self.latch_faults(r)?;
        self.cache = None;
        self.lifecycle = Lifecycle::Active;
        info!("HSES driver active (servo on)");
        Ok(())
    }

    fn command(&mut self, motion: &Isometry3<f64>, now_ns: u64) -> Result<(), DriverError> {
        self.require_active("command")?;
        self.fault.refuse("command")?;
        let units = tool_increment_from_isometry(motion).map_err(map_err)?;
        let speed = self.speed_for(motion)?;
        let r = self.command_inner(motion, units, speed, now_ns);
        self.latch_faults(r)
    }

    fn hold(&mut self, now_ns: u64) -> Result<(), DriverError> {
        self.require_active("hold")?;
        let r = self.hold_inner(now_ns);
        let r = self.latch_faults(r);
        self.check_late().ok();
        r
    }

    fn read_state(&mut self, now_ns: u64) -> Result<DriverState, DriverError> {
        self.lifecycle.require_configured("read_state")?;
        let interval_ns = self.config.poll_interval_ms.saturating_mul(1_000_000);
        if let Some((t, state)) = self.cache
            && now_ns.saturating_sub(t) < interval_ns
        {
            return Ok(state);
        }
        let state = self.poll(now_ns)?;
        self.cache = Some((now_ns, state));
        Ok(state)
    }

    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.require_active("deactivate")?;
        // Whatever fails, the driver stops accepting motion.
        self.lifecycle = Lifecycle::Inactive;
        self.cache = None;
        self.pending = None;
        self.still = None;
        let stopped = self.set_hold(true).and_then(|()| self.wait_stopped(true));
        let servo = self
            .client()
            .and_then(|c| c.set_servo(false).map_err(map_err));
        let released = self.set_hold(false);
        self.hold_on = released.is_err();
        info!("HSES driver inactive (servo off)");
        self.check_late().ok();
        stopped.and(servo).and(released)
    }

    fn reset(&mut self, now_ns: u64) -> Result<(), DriverError> {
        self.lifecycle.require_configured("reset")?;
        self.cache = None;
        self.reset_inner()?;
        let cleared = self.fault.clear();
        // Nothing about earlier moves is assumed: the next command reads status and position.
        self.pending = None;
        self.still = None;
        self.settled_ns = 0;
        info!(
            now_ns,
            cleared = cleared.as_deref().unwrap_or("nothing latched"),
            "HSES driver reset"
        );
        Ok(())
    }
}

impl Drop for HsesDriver {
    /// An active driver going away stops the robot and turns the servo off (best effort).
    fn drop(&mut self) {
        driver::deactivate_if_active(self);
    }
}
