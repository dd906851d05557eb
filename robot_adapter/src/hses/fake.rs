//! A fake HSES controller: protocol logic ([`FakeController`]) and a UDP server around it
//! ([`FakeServer`] for in-process tests, [`serve`] for the `vs-fake-hses` binary).
//!
//! It keeps robot 1's flange pose in the base frame and executes straight moves over time:
//! translation at the commanded V (or a default), rotation interpolated proportionally in time
//! (axis-angle scaled by the same fraction); the duration is the larger of the translation and
//! rotation times. Status shows `running` while a move executes. A new move while running is
//! refused with 0x2010 (manipulator operating). Hold, servo off and alarms stop the motion
//! where it is (the remainder is discarded). Error replies follow the manual's codes; which
//! code a real controller picks for each malformed case is a guess and is listed in
//! docs/HSES.md.
//!
//! Alarms: [`FakeController::raise_alarm`] (or `alarm_after_moves`) stops the motion, turns
//! the servo off and refuses moves with 0x2060 until the alarm is cleared, either by an HSES
//! 0x82 alarm reset (refused while [`FakeController::set_alarm_persistent`] says the cause is
//! still there) or by [`FakeController::clear_alarm`] (the operator at the pendant). 0x70 reads
//! the current alarm's code and text.
//!
//! Fault injection on the wire: besides `drop_every` / [`FakeController::drop_next_reply_to`]
//! and the serial `reply_delay`, a reply can be delayed without holding up later requests,
//! duplicated, or held back until after the next reply ([`ReplyFault`], one at a time with
//! [`FakeController::inject_reply_fault`] or at random with [`FakeController::set_chaos`]),
//! and a request can be processed only some time after it arrived
//! ([`FakeController::delay_next_request`]): a move that then executes after the client gave
//! up on it.

use std::collections::VecDeque;
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tracing::{debug, info, warn};

use super::codec::{
    AlarmData, CartesianMove, CartesianPosition, DIVISION_FILE, DIVISION_ROBOT, MoveKind,
    POSITION_INSTANCE_R1_CARTESIAN, Reply, Request, ResetKind, RobotStatus, SpeedClass, added,
    command, coordinate, isometry_from_units, service, status, units_from_isometry,
};
use super::error::CodecError;

/// Fake controller settings and fault injection.
#[derive(Debug, Clone, PartialEq)]
pub struct FakeConfig {
    /// Initial flange pose in the base frame (m, rad).
    pub start_pose: Isometry3<f64>,
    pub servo_on: bool,
    /// Play mode with command remote on; if false, 0x83 and 0x8A are refused with 0x2100.
    pub remote: bool,
    /// Drop every Nth reply (counting all replies); 0 = never.
    pub drop_every: u32,
    /// Delay before each reply is sent.
    pub reply_delay: Duration,
    /// After this many accepted moves, the next move request raises an alarm.
    pub alarm_after_moves: Option<u32>,
    /// Translation speed used when a move is commanded with VR (rotation) speed.
    pub default_translation_mm_s: f64,
    /// Rotation speed used when a move is commanded with V (translation) speed.
    pub default_rotation_deg_s: f64,
}

impl Default for FakeConfig {
    fn default() -> Self {
        Self {
            // 0.5 m in front, 0.4 m up, tool pointing down (Rx = 180°).
            start_pose: Isometry3::new(
                Vector3::new(0.5, 0.0, 0.4),
                Vector3::x() * std::f64::consts::PI,
            ),
            servo_on: false,
            remote: true,
            drop_every: 0,
            reply_delay: Duration::ZERO,
            alarm_after_moves: None,
            default_translation_mm_s: 100.0,
            default_rotation_deg_s: 30.0,
        }
    }
}

/// The alarm the fake raises when no other is given (`raise_alarm`, `alarm_after_moves`).
pub const FAKE_ALARM_CODE: u32 = 4999;
/// Its text.
pub const FAKE_ALARM_TEXT: &str = "FAKE CONTROLLER ALARM";

/// What fault injection does to one reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyFault {
    /// Not sent.
    Drop,
    /// Sent this long after it was produced; later requests are answered meanwhile.
    Delay(Duration),
    /// Sent twice.
    Duplicate,
    /// Held back, and sent right after the next reply that is sent.
    Reorder,
}

/// Random wire faults (probabilities per reply, or per request for `delay_request`), from a
/// seeded generator: the same seed gives the same sequence of decisions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chaos {
    pub seed: u64,
    pub drop: f64,
    /// Probability of [`ReplyFault::Delay`] by `delay_by`.
    pub delay: f64,
    pub delay_by: Duration,
    pub duplicate: f64,
    pub reorder: f64,
    /// Probability that a request is processed only `delay_by` after it arrived.
    pub delay_request: f64,
}

/// What the fake did to its robot, in order ([`FakeController::events`]; `vs-fake-hses
/// --move-log` writes each as a JSON line): the test's own record of the motion, independent of
/// what the driver or vs-robot report.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum MotionEvent {
    /// Move `n` (accepted moves, from 1) accepted and started: the tool-frame increment
    /// (µm, 0.0001°) it executes.
    Move { n: u32, units: [i32; 6] },
    /// Move `n` stopped (hold, servo off, alarm) at `fraction` ∈ [0, 1) of its duration; the
    /// fake's motion is linear in time, so that fraction of its translation and of its
    /// rotation vector was executed.
    Cut { n: u32, fraction: f64 },
    /// A request held back by fault injection (processed later: [`MotionEvent::Released`]).
    Held { command: u16 },
    /// A held-back request is processed now.
    Released { command: u16 },
    /// The reply to a request for `command` was dropped, delayed, duplicated or reordered.
    ReplyFault { command: u16 },
}

/// A datagram the server is to send `after` the request was handled.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Outgoing {
    pub after: Duration,
    pub bytes: Vec<u8>,
}

/// One datagram the fake processed and what it did with it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestRecord {
    pub request_id: u8,
    /// 0 if the datagram did not decode.
    pub command: u16,
    pub instance: u16,
    /// Status of the reply produced (`None` if no reply could be formed).
    pub reply_status: Option<u8>,
    pub added_status: u16,
    /// The reply was produced but deliberately not sent.
    pub dropped: bool,
    /// The reply's injected fault, if any (a `Drop` also sets `dropped`).
    pub fault: Option<ReplyFault>,
    /// 0x83 / 0x82: the value switched (true = on / 1).
    pub switch: Option<bool>,
    /// 0x8A: the increment requested (µm, 0.0001°), accepted or not.
    pub move_units: Option<[i32; 6]>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Motion {
    from: Isometry3<f64>,
    /// Target = from · local.
    local: Isometry3<f64>,
    started: Instant,
    duration: Duration,
}

impl Motion {
    fn at(&self, now: Instant) -> (Isometry3<f64>, bool) {
        let elapsed = now.saturating_duration_since(self.started);
        if elapsed >= self.duration || self.duration.is_zero() {
            return (self.from * self.local, true);
        }
        let s = elapsed.as_secs_f64() / self.duration.as_secs_f64();
        let t = self.local.translation.vector * s;
        // Axis-angle scaling: never panics, unlike slerp at 180°.
        let r = UnitQuaternion::from_scaled_axis(self.local.rotation.scaled_axis() * s);
        (
            self.from * Isometry3::from_parts(Translation3::from(t), r),
            false,
        )
    }
}

/// `p` with its rotation renormalized. Unit quaternions drift off norm 1 by rounding, and the
/// drift triples with every move (`from · (from⁻¹ · target)` uses the conjugate as inverse):
/// without this the pose visibly drifts after a few dozen moves.
fn normalized(mut p: Isometry3<f64>) -> Isometry3<f64> {
    p.rotation.renormalize();
    p
}

type Refusal = (u8, u16);

fn refuse_added(code: u16) -> Refusal {
    (status::ADDED_STATUS, code)
}

/// The protocol logic of the fake controller, free of I/O (time is passed in).
#[derive(Debug)]
pub struct FakeController {
    config: FakeConfig,
    pose: Isometry3<f64>,
    motion: Option<Motion>,
    servo_on: bool,
    remote: bool,
    hold: bool,
    hlock: bool,
    alarm: Option<AlarmData>,
    /// An 0x82 alarm reset does not clear the alarm (its cause is still there).
    alarm_persistent: bool,
    /// An operation error (status Data 2 bit 5), cleared by 0x82 error cancel.
    error: bool,
    accepted_moves: u32,
    replies: u64,
    drop_next: VecDeque<u16>,
    reply_faults: VecDeque<(u16, ReplyFault)>,
    request_delays: VecDeque<(u16, Duration)>,
    chaos: Option<(Chaos, StdRng)>,
    /// Replies held back by [`ReplyFault::Reorder`].
    held: Vec<Vec<u8>>,
    log: Vec<RequestRecord>,
    events: Vec<MotionEvent>,
}

impl FakeController {
    pub fn new(config: FakeConfig) -> Self {
        Self {
            pose: config.start_pose,
            motion: None,
            servo_on: config.servo_on,
            remote: config.remote,
            hold: false,
            hlock: false,
            alarm: None,
            alarm_persistent: false,
            error: false,
            accepted_moves: 0,
            replies: 0,
            drop_next: VecDeque::new(),
            reply_faults: VecDeque::new(),
            request_delays: VecDeque::new(),
            chaos: None,
            held: Vec::new(),
            log: Vec::new(),
            events: Vec::new(),
            config,
        }
    }

    pub fn config(&self) -> &FakeConfig {
        &self.config
    }

    /// Every datagram received so far, in order.
    pub fn log(&self) -> &[RequestRecord] {
        &self.log
    }

    /// Everything the fake did to its robot so far, in order.
    pub fn events(&self) -> &[MotionEvent] {
        &self.events
    }

    /// Drops the next reply to `command` (in addition to `drop_every`).
    pub fn drop_next_reply_to(&mut self, command: u16) {
        self.drop_next.push_back(command);
    }

    pub fn set_reply_delay(&mut self, delay: Duration) {
        self.config.reply_delay = delay;
    }

    pub fn set_remote(&mut self, on: bool) {
        self.remote = on;
    }

    /// The next reply to `command` suffers `fault` (queued: one per call, in order).
    pub fn inject_reply_fault(&mut self, command: u16, fault: ReplyFault) {
        self.reply_faults.push_back((command, fault));
    }

    /// The next request for `command` is processed only `delay` after it arrived (a move then
    /// starts that late); requests arriving meanwhile are answered as usual.
    pub fn delay_next_request(&mut self, command: u16, delay: Duration) {
        self.request_delays.push_back((command, delay));
    }

    /// Random faults on every reply and request from now on (`None`: off).
    pub fn set_chaos(&mut self, chaos: Option<Chaos>) {
        self.chaos = chaos.map(|c| (c, StdRng::seed_from_u64(c.seed)));
    }

    /// Raises the default alarm ([`FAKE_ALARM_CODE`]) now: motion stops, servo goes off.
    pub fn raise_alarm(&mut self, now: Instant) {
        self.raise_alarm_with(now, FAKE_ALARM_CODE, FAKE_ALARM_TEXT);
    }

    /// Raises alarm `code` with `text` now: motion stops, servo goes off.
    pub fn raise_alarm_with(&mut self, now: Instant, code: u32, text: &str) {
        self.stop_motion(now);
        self.alarm = Some(AlarmData {
            code,
            data: 0,
            kind: 0,
            time: "2024/01/01 00:00".into(),
            name: text.into(),
        });
        self.servo_on = false;
    }

    /// Raises an operation error (status bit "error"): motion stops.
    pub fn raise_error(&mut self, now: Instant) {
        self.stop_motion(now);
        self.error = true;
    }

    /// While `true`, an HSES 0x82 alarm reset leaves the alarm on (its cause persists).
    pub fn set_alarm_persistent(&mut self, on: bool) {
        self.alarm_persistent = on;
    }

    /// The operator clears the alarm and the error at the pendant (no HSES request). The servo
    /// stays off.
    pub fn clear_alarm(&mut self) {
        self.alarm = None;
        self.error = false;
    }

    /// The current alarm, if any.
    pub fn alarm(&self) -> Option<&AlarmData> {
        self.alarm.as_ref()
    }

    pub fn accepted_moves(&self) -> u32 {
        self.accepted_moves
    }

    /// Current flange pose in the base frame.
    pub fn pose(&mut self, now: Instant) -> Isometry3<f64> {
        self.advance(now);
        match &self.motion {
            Some(m) => m.at(now).0,
            None => self.pose,
        }
    }

    pub fn status(&mut self, now: Instant) -> RobotStatus {
        self.advance(now);
        RobotStatus {
            continuous: true,
            running: self.motion.is_some(),
            teach: !self.remote,
            play: self.remote,
            remote: self.remote,
            hold_command: self.hold,
            alarm: self.alarm.is_some(),
            error: self.error,
            servo_on: self.servo_on,
            ..RobotStatus::default()
        }
    }

    /// Handles one datagram; returns the reply to send, or `None` (too short to answer, or
    /// dropped by `drop_every` / `drop_next_reply_to`). The [`ReplyFault`]s and delayed requests
    /// are applied only by [`Self::respond`] (what the server uses).
    pub fn handle(&mut self, datagram: &[u8], now: Instant) -> Option<Vec<u8>> {
        self.process(datagram, now).map(|(bytes, _)| bytes)
    }

    /// Handles one datagram as the server does: [`Self::handle`], then the injected
    /// [`ReplyFault`] of its reply, if any. Returns what to send and when.
    pub fn respond(&mut self, datagram: &[u8], now: Instant) -> Vec<Outgoing> {
        let Some((bytes, command)) = self.process(datagram, now) else {
            return Vec::new();
        };
        let fault = self.take_reply_fault(command);
        if let Some(rec) = self.log.last_mut() {
            rec.fault = fault;
            rec.dropped |= fault == Some(ReplyFault::Drop);
        }
        let mut out = Vec::new();
        match fault {
            None => out.push(Outgoing {
                after: Duration::ZERO,
                bytes,
            }),
            Some(ReplyFault::Drop) => {}
            Some(ReplyFault::Delay(after)) => out.push(Outgoing { after, bytes }),
            Some(ReplyFault::Duplicate) => {
                for _ in 0..2 {
                    out.push(Outgoing {
                        after: Duration::ZERO,
                        bytes: bytes.clone(),
                    });
                }
            }
            Some(ReplyFault::Reorder) => self.held.push(bytes),
        }
        // Held-back replies go out right after the next reply that is sent.
        if let Some(after) = out.last().map(|o| o.after)
            && fault != Some(ReplyFault::Reorder)
        {
            out.extend(self.held.drain(..).map(|bytes| Outgoing { after, bytes }));
        }
        if let Some(f) = fault {
            debug!(command, fault = ?f, "fake HSES: reply fault injected");
            self.events.push(MotionEvent::ReplyFault { command });
        }
        out
    }

    /// How long to hold `datagram` before processing it (an injected request delay), if at all.
    pub fn take_request_delay(&mut self, datagram: &[u8]) -> Option<Duration> {
        let command = datagram
            .get(24..26)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))?;
        let delay = if let Some(i) = self.request_delays.iter().position(|&(c, _)| c == command) {
            self.request_delays.remove(i).map(|(_, d)| d)
        } else {
            let (chaos, rng) = self.chaos.as_mut()?;
            (rng.random::<f64>() < chaos.delay_request).then_some(chaos.delay_by)
        };
        if delay.is_some() {
            self.events.push(MotionEvent::Held { command });
        }
        delay
    }

    fn take_reply_fault(&mut self, command: u16) -> Option<ReplyFault> {
        if let Some(i) = self.reply_faults.iter().position(|&(c, _)| c == command) {
            return self.reply_faults.remove(i).map(|(_, f)| f);
        }
        let (c, rng) = self.chaos.as_mut()?;
        let x = rng.random::<f64>();
        let mut edge = c.drop;
        if x < edge {
            return Some(ReplyFault::Drop);
        }
        edge += c.delay;
        if x < edge {
            return Some(ReplyFault::Delay(c.delay_by));
        }
        edge += c.duplicate;
        if x < edge {
            return Some(ReplyFault::Duplicate);
        }
        edge += c.reorder;
        (x < edge).then_some(ReplyFault::Reorder)
    }

    /// [`Self::handle`], also returning the request's command (0 if it did not decode).
    fn process(&mut self, datagram: &[u8], now: Instant) -> Option<(Vec<u8>, u16)> {
        self.advance(now);
        let mut switch = None;
        let mut move_units = None;
        let (reply, command, instance) = match Request::decode(datagram) {
            Ok(req) => {
                switch = match (req.command, req.payload.as_slice()) {
                    (command::HOLD_SERVO | command::ALARM_RESET, [1, 0, 0, 0]) => Some(true),
                    (command::HOLD_SERVO | command::ALARM_RESET, [2, 0, 0, 0]) => Some(false),
                    _ => None,
                };
                if req.command == command::MOVE_CARTESIAN {
                    move_units = CartesianMove::decode(&req.payload).ok().map(|m| m.units);
                }
                let reply = match self.dispatch(&req, now) {
                    Ok(payload) => Reply::ok(&req, payload),
                    Err((st, add)) => {
                        Reply::error(req.division, req.request_id, req.service, st, add)
                    }
                };
                (reply, req.command, req.instance)
            }
            Err(e) => {
                // Without byte 11 there is no request id to answer to.
                let Some(&request_id) = datagram.get(11) else {
                    debug!(len = datagram.len(), "fake HSES: runt datagram ignored");
                    self.log.push(RequestRecord {
                        request_id: 0,
                        command: 0,
                        instance: 0,
                        reply_status: None,
                        added_status: 0,
                        dropped: false,
                        fault: None,
                        switch: None,
                        move_units: None,
                    });
                    return None;
                };
                let division = match datagram.get(9) {
                    Some(&d) if d == DIVISION_ROBOT || d == DIVISION_FILE => d,
                    _ => DIVISION_ROBOT,
                };
                let svc = datagram.get(29).copied().unwrap_or(0);
                debug!(error = %e, "fake HSES: malformed request");
                let code = format_error_code(&e);
                (
                    Reply::error(division, request_id, svc, status::ADDED_STATUS, code),
                    0,
                    0,
                )
            }
        };
        self.replies += 1;
        let every = self.config.drop_every;
        let mut dropped = every > 0 && self.replies.is_multiple_of(u64::from(every));
        if let Some(i) = self.drop_next.iter().position(|&c| c == command) {
            self.drop_next.remove(i);
            dropped = true;
        }
        self.log.push(RequestRecord {
            request_id: reply.request_id,
            command,
            instance,
            reply_status: Some(reply.status),
            added_status: reply.added_status,
            dropped,
            fault: None,
            switch,
            move_units,
        });
        if dropped {
            debug!(
                id = reply.request_id,
                command, "fake HSES: reply dropped (fault injection)"
            );
            return None;
        }
        reply.encode().ok().map(|b| (b, command))
    }

    fn advance(&mut self, now: Instant) {
        if let Some(m) = &self.motion {
            let (pose, done) = m.at(now);
            if done {
                self.pose = normalized(pose);
                self.motion = None;
            }
        }
    }

    fn stop_motion(&mut self, now: Instant) {
        if let Some(m) = self.motion.take() {
            let (pose, done) = m.at(now);
            self.pose = normalized(pose);
            if !done {
                let elapsed = now.saturating_duration_since(m.started);
                self.events.push(MotionEvent::Cut {
                    n: self.accepted_moves,
                    fraction: elapsed.as_secs_f64() / m.duration.as_secs_f64(),
                });
            }
        }
    }

    fn dispatch(&mut self, req: &Request, now: Instant) -> Result<Vec<u8>, Refusal> {
        if req.division != DIVISION_ROBOT {
            // The fake has no file-control division.
            return Err(refuse_added(added::FORMAT_DIVISION));
        }
        match req.command {
            command::READ_ALARM => self.read_alarm(req),
            command::READ_STATUS => self.read_status(req, now),
            command::READ_POSITION => self.read_position(req, now),
            command::ALARM_RESET => self.alarm_reset(req),
            command::HOLD_SERVO => self.hold_servo(req, now),
            command::MOVE_CARTESIAN => self.cartesian_move(req, now),
            _ => Err((status::UNDEFINED_COMMAND, 0)),
        }
    }

    fn read_status(&mut self, req: &Request, now: Instant) -> Result<Vec<u8>, Refusal> {
        if req.instance != 1 {
            return Err((status::NO_SUCH_INSTANCE, 0));
        }
        if !req.payload.is_empty() {
            return Err(refuse_added(added::DATA_SIZE_ERROR));
        }
        let st = self.status(now);
        let (d1, d2) = st.to_words();
        match (req.service, req.attribute) {
            (service::GET_ALL, 0) => Ok(st.encode().to_vec()),
            (service::GET_SINGLE, 1) => Ok(d1.to_le_bytes().to_vec()),
            (service::GET_SINGLE, 2) => Ok(d2.to_le_bytes().to_vec()),
            (service::GET_ALL | service::GET_SINGLE, _) => {
                Err(refuse_added(added::ATTRIBUTE_ERROR))
            }
            _ => Err((status::UNDEFINED_COMMAND, 0)),
        }
    }

    /// 0x70: instance 1 is the current alarm (the fake has at most one), 2–4 are empty slots.
    fn read_alarm(&mut self, req: &Request) -> Result<Vec<u8>, Refusal> {
        if !(1..=4).contains(&req.instance) {
            return Err((status::NO_SUCH_INSTANCE, 0));
        }
        if !req.payload.is_empty() {
            return Err(refuse_added(added::DATA_SIZE_ERROR));
        }
        let empty = AlarmData::default();
        let alarm = match (req.instance, &self.alarm) {
            (1, Some(a)) => a,
            _ => &empty,
        };
        let all = alarm.encode();
        let field = |r: std::ops::Range<usize>| all.get(r).unwrap_or(&[]).to_vec();
        match (req.service, req.attribute) {
            (service::GET_ALL, 0) => Ok(all.to_vec()),
            (service::GET_SINGLE, 1) => Ok(field(0..4)),
            (service::GET_SINGLE, 2) => Ok(field(4..8)),
            (service::GET_SINGLE, 3) => Ok(field(8..12)),
            (service::GET_SINGLE, 4) => Ok(field(12..28)),
            (service::GET_SINGLE, 5) => Ok(field(28..60)),
            (service::GET_ALL | service::GET_SINGLE, _) => {
                Err(refuse_added(added::ATTRIBUTE_ERROR))
            }
            _ => Err((status::UNDEFINED_COMMAND, 0)),
        }
    }

    /// 0x82: instance 1 alarm reset (kept while the alarm is persistent), 2 error cancel.
    fn alarm_reset(&mut self, req: &Request) -> Result<Vec<u8>, Refusal> {
        let kind = match req.instance {
            1 => ResetKind::AlarmReset,
            2 => ResetKind::ErrorCancel,
            _ => return Err((status::NO_SUCH_INSTANCE, 0)),
        };
        if req.service != service::SET_SINGLE {
            return Err((status::UNDEFINED_COMMAND, 0));
        }
        if req.attribute != 1 {
            return Err(refuse_added(added::ATTRIBUTE_ERROR));
        }
        match req.payload.as_slice() {
            [1, 0, 0, 0] => {}
            [_, _, _, _] => return Err(refuse_added(added::DATA_OUT_OF_RANGE)),
            _ => return Err(refuse_added(added::DATA_SIZE_ERROR)),
        }
        if !self.remote {
            return Err(refuse_added(added::COMMAND_REMOTE_NOT_SET));
        }
        match kind {
            ResetKind::AlarmReset if self.alarm_persistent => {
                warn!("fake HSES: alarm reset, but the alarm persists");
            }
            ResetKind::AlarmReset => {
                self.alarm = None;
                info!("fake HSES: alarm reset");
            }
            ResetKind::ErrorCancel => {
                self.error = false;
                info!("fake HSES: error cancelled");
            }
        }
        Ok(Vec::new())
    }

    fn read_position(&mut self, req: &Request, now: Instant) -> Result<Vec<u8>, Refusal> {
        if req.instance != POSITION_INSTANCE_R1_CARTESIAN {
            return Err((status::NO_SUCH_INSTANCE, 0));
        }
        if req.service != service::GET_ALL {
            return Err((status::UNDEFINED_COMMAND, 0));
        }
        if req.attribute != 0 {
            return Err(refuse_added(added::ATTRIBUTE_ERROR));
        }
        if !req.payload.is_empty() {
            return Err(refuse_added(added::DATA_SIZE_ERROR));
        }
        let pose = self.pose(now);
        let units =
            units_from_isometry(&pose).map_err(|_| refuse_added(added::DATA_OUT_OF_RANGE))?;
        let pos = CartesianPosition {
            data_type: coordinate::BASE,
            units,
            ..Default::default()
        };
        Ok(pos.encode().to_vec())
    }

    fn hold_servo(&mut self, req: &Request, now: Instant) -> Result<Vec<u8>, Refusal> {
        if !(1..=3).contains(&req.instance) {
            return Err((status::NO_SUCH_INSTANCE, 0));
        }
        if req.service != service::SET_SINGLE {
            return Err((status::UNDEFINED_COMMAND, 0));
        }
        if req.attribute != 1 {
            return Err(refuse_added(added::ATTRIBUTE_ERROR));
        }
        let on = match req.payload.as_slice() {
            [1, 0, 0, 0] => true,
            [2, 0, 0, 0] => false,
            [_, _, _, _] => return Err(refuse_added(added::DATA_OUT_OF_RANGE)),
            _ => return Err(refuse_added(added::DATA_SIZE_ERROR)),
        };
        if !self.remote {
            return Err(refuse_added(added::COMMAND_REMOTE_NOT_SET));
        }
        match (req.instance, on) {
            (1, true) => {
                self.stop_motion(now);
                self.hold = true;
            }
            (1, false) => self.hold = false,
            (2, true) if self.alarm.is_some() || self.error => {
                return Err(refuse_added(added::SERVO_POWER_CANNOT_BE_ON));
            }
            (2, true) => self.servo_on = true,
            (2, false) => {
                self.stop_motion(now);
                self.servo_on = false;
            }
            (_, on) => self.hlock = on,
        }
        info!(
            instance = req.instance,
            on, "fake HSES: hold/servo switched"
        );
        Ok(Vec::new())
    }

    fn cartesian_move(&mut self, req: &Request, now: Instant) -> Result<Vec<u8>, Refusal> {
        // Link (joint-interpolated) moves are not simulated.
        let Some(kind @ (MoveKind::StraightAbsolute | MoveKind::StraightIncremental)) =
            MoveKind::from_instance(req.instance)
        else {
            return Err((status::NO_SUCH_INSTANCE, 0));
        };
        if req.service != service::SET_ALL {
            return Err((status::UNDEFINED_COMMAND, 0));
        }
        if req.attribute != 1 {
            return Err(refuse_added(added::ATTRIBUTE_ERROR));
        }
        let mv = CartesianMove::decode(&req.payload).map_err(|e| match e {
            CodecError::BadField { .. } => refuse_added(added::SPEED_SETTING_ERROR),
            _ => refuse_added(added::DATA_SIZE_ERROR),
        })?;
        if self.alarm.is_some() || self.error {
            return Err(refuse_added(added::ALARM_OR_ERROR));
        }
        if !self.remote {
            return Err(refuse_added(added::COMMAND_REMOTE_NOT_SET));
        }
        if self.hold {
            return Err(refuse_added(added::HOLD_COMMAND));
        }
        if !self.servo_on {
            return Err(refuse_added(added::SERVO_OFF));
        }
        if self.motion.is_some() {
            return Err(refuse_added(added::MANIPULATOR_OPERATING));
        }
        if self
            .config
            .alarm_after_moves
            .is_some_and(|n| self.accepted_moves >= n)
        {
            warn!(moves = self.accepted_moves, "fake HSES: injected alarm");
            // One alarm, on the move that follows N accepted moves (as the option says): after a
            // reset the robot moves again.
            self.config.alarm_after_moves = None;
            self.raise_alarm(now);
            return Err(refuse_added(added::ALARM_OR_ERROR));
        }
        if mv.robot != 1 {
            return Err(refuse_added(added::CONTROL_GROUP_ERROR));
        }
        if mv.speed.class == SpeedClass::Link || mv.speed.value == 0 {
            return Err(refuse_added(added::SPEED_SETTING_ERROR));
        }
        let from = self.pose;
        let inc = isometry_from_units(&mv.units);
        let target = match (kind, mv.coordinate) {
            (MoveKind::StraightIncremental, coordinate::TOOL) => from * inc,
            // Base/robot frame increment: translate along base axes, rotate about base axes
            // around the tool centre point.
            (MoveKind::StraightIncremental, coordinate::BASE | coordinate::ROBOT) => {
                Isometry3::from_parts(
                    Translation3::from(from.translation.vector + inc.translation.vector),
                    inc.rotation * from.rotation,
                )
            }
            (MoveKind::StraightAbsolute, coordinate::BASE | coordinate::ROBOT) => inc,
            _ => return Err(refuse_added(added::COORDINATE_SETTING_ERROR)),
        };
        let local = from.inverse() * normalized(target);
        let duration = self.move_duration(&local, mv.speed.class, mv.speed.value);
        self.motion = Some(Motion {
            from,
            local,
            started: now,
            duration,
        });
        self.accepted_moves += 1;
        self.events.push(MotionEvent::Move {
            n: self.accepted_moves,
            units: mv.units,
        });
        info!(kind = ?kind, units = ?mv.units, ?duration, "fake HSES: move accepted");
        Ok(Vec::new())
    }

    fn move_duration(&self, local: &Isometry3<f64>, class: SpeedClass, value: u32) -> Duration {
        let tenth = f64::from(value) / 10.0;
        let (v_mm_s, w_deg_s) = match class {
            SpeedClass::Translation => (tenth, self.config.default_rotation_deg_s),
            SpeedClass::Rotation => (self.config.default_translation_mm_s, tenth),
            SpeedClass::Link => (
                self.config.default_translation_mm_s,
                self.config.default_rotation_deg_s,
            ),
        };
        let dist_mm = local.translation.vector.norm() * 1000.0;
        let angle_deg = local.rotation.angle().to_degrees();
        let secs = (dist_mm / v_mm_s.max(1e-3)).max(angle_deg / w_deg_s.max(1e-3));
        Duration::try_from_secs_f64(secs).unwrap_or(Duration::from_hours(1))
    }
}

/// The added status the fake answers for a request that failed to decode.
fn format_error_code(e: &CodecError) -> u16 {
    match e {
        CodecError::BadIdentifier { .. } => added::FORMAT_IDENTIFIER,
        CodecError::BadHeaderSize(_)
        | CodecError::BadReservedMagic(_)
        | CodecError::BadReserved => added::FORMAT_HEADER_SIZE,
        CodecError::BadAck { .. } => added::FORMAT_ACK,
        CodecError::BadDivision(_) => added::FORMAT_DIVISION,
        CodecError::BadBlockNumber(_) => added::FORMAT_BLOCK_NUMBER,
        CodecError::TooShort { .. }
        | CodecError::PayloadSizeMismatch { .. }
        | CodecError::PayloadTooLarge(_)
        | CodecError::PayloadLength { .. }
        | CodecError::BadField { .. } => added::FORMAT_SIZE_MISMATCH,
    }
}

fn lock(m: &Mutex<FakeController>) -> MutexGuard<'_, FakeController> {
    // A panic elsewhere must not take the fake down with a second panic.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Work the server does later: a delayed reply, or a request processed late.
#[derive(Debug)]
enum Job {
    Send(Vec<u8>),
    Process(Vec<u8>),
}

/// Handles one datagram now and sends (or schedules) what it produces.
fn process_now(
    socket: &UdpSocket,
    controller: &Mutex<FakeController>,
    datagram: &[u8],
    from: SocketAddr,
    jobs: &mut Vec<(Instant, SocketAddr, Job)>,
) {
    let (out, delay) = {
        let mut c = lock(controller);
        (c.respond(datagram, Instant::now()), c.config.reply_delay)
    };
    if out.is_empty() {
        return;
    }
    // The serial delay: a slow controller answers nothing else meanwhile.
    if !delay.is_zero() {
        std::thread::sleep(delay);
    }
    let now = Instant::now();
    for o in out {
        if o.after.is_zero() {
            send(socket, &o.bytes, from);
        } else {
            jobs.push((now + o.after, from, Job::Send(o.bytes)));
        }
    }
}

fn send(socket: &UdpSocket, bytes: &[u8], to: SocketAddr) {
    if let Err(e) = socket.send_to(bytes, to) {
        warn!(error = %e, %to, "fake HSES: send failed");
    }
}

/// Serves HSES on `socket` until `stop` is set. Used by [`FakeServer`].
pub fn serve(
    socket: &UdpSocket,
    controller: &Mutex<FakeController>,
    stop: &AtomicBool,
) -> io::Result<()> {
    serve_logged(socket, controller, stop, None)
}

/// [`serve`], writing every [`MotionEvent`] as one JSON line to `events` as it happens
/// (flushed: a reader sees it at once). Used by the binary (`--move-log`).
pub fn serve_logged(
    socket: &UdpSocket,
    controller: &Mutex<FakeController>,
    stop: &AtomicBool,
    mut events: Option<&mut dyn io::Write>,
) -> io::Result<()> {
    let mut written = 0;
    // Short receive timeout so the stop flag is seen promptly.
    const IDLE: Duration = Duration::from_millis(20);
    let mut buf = [0u8; 2048];
    let mut jobs: Vec<(Instant, SocketAddr, Job)> = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        // Due jobs first, in the order they fall due.
        let now = Instant::now();
        if jobs.iter().any(|(at, _, _)| *at <= now) {
            let (mut due, later): (Vec<_>, Vec<_>) =
                jobs.drain(..).partition(|(at, _, _)| *at <= now);
            jobs = later;
            due.sort_by_key(|(at, _, _)| *at);
            for (_, to, job) in due {
                match job {
                    Job::Send(bytes) => send(socket, &bytes, to),
                    Job::Process(datagram) => {
                        if let Some(command) = datagram
                            .get(24..26)
                            .map(|b| u16::from_le_bytes([b[0], b[1]]))
                        {
                            lock(controller)
                                .events
                                .push(MotionEvent::Released { command });
                        }
                        process_now(socket, controller, &datagram, to, &mut jobs);
                    }
                }
            }
        }
        let wait = jobs
            .iter()
            .map(|(at, _, _)| at.saturating_duration_since(Instant::now()))
            .min()
            .unwrap_or(IDLE)
            .clamp(Duration::from_millis(1), IDLE);
        socket.set_read_timeout(Some(wait))?;
        match socket.recv_from(&mut buf) {
            Ok((n, from)) => {
                let datagram = buf.get(..n).unwrap_or(&[]);
                let delay = lock(controller).take_request_delay(datagram);
                match delay {
                    Some(d) => {
                        debug!(delay = ?d, "fake HSES: request held back (fault injection)");
                        jobs.push((Instant::now() + d, from, Job::Process(datagram.to_vec())));
                    }
                    None => process_now(socket, controller, datagram, from, &mut jobs),
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::ConnectionRefused
                        | io::ErrorKind::ConnectionReset
                        | io::ErrorKind::Interrupted
                ) => {}
            Err(e) => return Err(e),
        }
        if let Some(out) = events.as_deref_mut() {
            let c = lock(controller);
            for e in c.events.get(written..).unwrap_or(&[]) {
                serde_json::to_writer(&mut *out, e).map_err(io::Error::other)?;
                out.write_all(b"\n")?;
            }
            written = c.events.len();
            out.flush()?;
        }
    }
    Ok(())
}

/// A fake controller serving on its own thread; stops (and joins) on drop.
#[derive(Debug)]
pub struct FakeServer {
    addr: SocketAddr,
    controller: Arc<Mutex<FakeController>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<io::Result<()>>>,
}

impl FakeServer {
    /// Binds `bind` (use port 0 in tests) and starts serving.
    pub fn spawn(bind: SocketAddr, config: FakeConfig) -> io::Result<Self> {
        let socket = UdpSocket::bind(bind)?;
        let addr = socket.local_addr()?;
        let controller = Arc::new(Mutex::new(FakeController::new(config)));
        let stop = Arc::new(AtomicBool::new(false));
        let (c, s) = (Arc::clone(&controller), Arc::clone(&stop));
        let thread = std::thread::Builder::new()
            .name("vs-fake-hses".into())
            .spawn(move || serve(&socket, &c, &s))?;
        Ok(Self {
            addr,
            controller,
            stop,
            thread: Some(thread),
        })
    }

    /// Convenience: 127.0.0.1 on an ephemeral port.
    pub fn spawn_local(config: FakeConfig) -> io::Result<Self> {
        Self::spawn(SocketAddr::from(([127, 0, 0, 1], 0)), config)
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn port(&self) -> u16 {
        self.addr.port()
    }

    /// Runs `f` on the controller state (e.g. to inject faults or inspect the log).
    pub fn with_controller<R>(&self, f: impl FnOnce(&mut FakeController) -> R) -> R {
        f(&mut lock(&self.controller))
    }

    /// Stops the server thread and returns how it ended.
    pub fn stop(&mut self) -> io::Result<()> {
        self.stop.store(true, Ordering::Relaxed);
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(io::Error::other("fake HSES server thread panicked")),
            None => Ok(()),
        }
    }
}

impl Drop for FakeServer {
    fn drop(&mut self) {
        if let Err(e) = self.stop() {
            warn!(error = %e, "fake HSES server ended with an error");
        }
    }
}

/// Parses "x,y,z,rx,ry,rz" (mm and degrees, R = Rz·Ry·Rx) into a pose in m/rad.
pub fn parse_pose_mm_deg(s: &str) -> Result<Isometry3<f64>, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    let [x, y, z, rx, ry, rz] = v.as_slice() else {
        return Err(format!(
            "expected 6 comma-separated numbers, got {}",
            v.len()
        ));
    };
    if !v.iter().all(|c| c.is_finite()) {
        return Err("pose values must be finite".into());
    }
    Ok(Isometry3::from_parts(
        Translation3::from(Vector3::new(*x, *y, *z) / 1000.0),
        UnitQuaternion::from_euler_angles(rx.to_radians(), ry.to_radians(), rz.to_radians()),
    ))
}
