//! Blocking HSES client over a connected `std::net::UdpSocket`.
//!
//! Request ids: every new request takes the next id (wrapping u8). A retry re-sends the same
//! bytes with the same id, so a late reply to the first attempt is as good as the reply to the
//! retry.
//!
//! Reply matching: a reply is taken for the outstanding request only if it answers it
//! ([`Reply::answers`]: request id, division, service + 0x80 and, for a normal reply to a read,
//! the payload size of that read). Anything else is discarded and counted in
//! `mismatched_replies`. The HSES header does not repeat the command, instance or attribute,
//! so two requests with the same id and service could not be told apart; therefore the id of a
//! request that was given up (no reply after all attempts, or a move's single attempt) stays
//! reserved and is not reused while its reply may still come (at most [`MAX_GIVEN_UP`] such ids
//! are kept; the oldest is forgotten first). A reply to a request that was given up is a *late
//! reply* (`late_replies`); a late reply to a move (`late_move_replies`, kept for
//! [`HsesClient::take_late_move_reply`]) means the controller processed the move after the
//! client stopped waiting for it: the driver treats that as a fault.
//!
//! Retries are only done for idempotent requests: status and position reads, and servo/hold
//! switching (setting the same state twice is harmless).
//!
//! Moves are sent exactly once, never resent. If the move's reply is lost (timeout or a socket
//! error after the datagram went out) the client reads status and position back and decides:
//! - status `running` set → the move started: `Ok(MoveOutcome::StartedReplyLost(report))`;
//! - else, if a reference position is known and the read-back differs from it by more than
//!   `still_tolerance` units on any axis → it started (and maybe already finished): same `Ok`;
//! - otherwise → `Err(HsesError::MoveOutcomeUnknown(report))`: the move may have been lost or
//!   refused, or be too small to see. The caller decides; in a closed visual loop the right
//!   action is to re-measure and compute a fresh increment, not to resend the old one (that
//!   could double the motion).
//!
//! The reference position is the one returned by the last [`HsesClient::wait_settled`] (or set
//! by [`HsesClient::set_settled_reference`]), and only if no move was sent since (any move
//! invalidates it).

use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use tracing::{debug, warn};

use super::codec::{
    AlarmData, CartesianMove, CartesianPosition, MoveKind, MoveSpeed,
    POSITION_INSTANCE_R1_CARTESIAN, PowerSwitch, REPLY_SERVICE_FLAG, Reply, Request, ResetKind,
    RobotStatus, StatusPart, alarm_reset_request, command, hold_servo_request, read_alarm_request,
    read_position_request, read_status_request, tool_increment_from_isometry,
};
use super::error::HsesError;

/// Client tuning.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClientConfig {
    /// How long to wait for a reply to one attempt.
    pub timeout: Duration,
    /// Extra attempts for idempotent requests (total attempts = 1 + this).
    pub read_retries: u32,
    /// Polling period of [`HsesClient::wait_settled`].
    pub settle_poll: Duration,
    /// Largest per-axis difference (µm / 0.0001°) still counted as "not moved".
    pub still_tolerance: i32,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            timeout: Duration::from_millis(200),
            read_retries: 2,
            settle_poll: Duration::from_millis(20),
            still_tolerance: 2,
        }
    }
}

/// Counters for diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClientStats {
    /// Datagrams sent (retries included).
    pub sent: u64,
    pub retries: u64,
    /// Attempts that saw no matching reply in time.
    pub timeouts: u64,
    /// Well-formed replies discarded because they did not answer the outstanding request
    /// (another id, division or service, or the payload size of another read); late replies
    /// included.
    pub mismatched_replies: u64,
    /// Datagrams discarded because they did not decode as a reply.
    pub malformed_replies: u64,
    /// Replies to requests the client had given up on (no reply after all attempts).
    pub late_replies: u64,
    /// Of those, replies to moves: the controller processed a move after its timeout.
    pub late_move_replies: u64,
}

/// How many given-up request ids stay reserved (half the id space, so a free id always exists).
pub const MAX_GIVEN_UP: usize = 128;

/// A request whose reply did not come in time.
#[derive(Debug, Clone, Copy)]
struct GivenUp {
    id: u8,
    division: u8,
    service: u8,
    command: u16,
    at: Instant,
}

/// A reply that arrived after the client had given up on its request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LateReply {
    pub request_id: u8,
    pub command: u16,
    /// The reply's status and added status (0 / 0: the controller accepted the request).
    pub status: u8,
    pub added_status: u16,
    /// How long after the client gave up it was read.
    pub after_giving_up: Duration,
}

/// Why the client believes a move whose reply was lost did (or did not visibly) start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum MotionEvidence {
    /// Status showed the running bit.
    Running,
    /// Position differs from the settled reference.
    MovedFromReference,
    /// Neither; the outcome is unknown.
    NoneSeen,
}

/// What was known after a move's reply was lost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LostMoveReport {
    pub request_id: u8,
    /// The increment that was sent (µm, 0.0001°).
    pub units: [i32; 6],
    pub reference: Option<CartesianPosition>,
    /// Read back after the loss (`None` if that read failed too).
    pub status: Option<RobotStatus>,
    pub position: Option<CartesianPosition>,
    pub evidence: MotionEvidence,
}

/// Result of a move that was not refused by the controller.
#[derive(Debug, Clone, PartialEq)]
pub enum MoveOutcome {
    /// Normal reply: the controller accepted the move.
    Accepted,
    /// No reply, but the robot was seen moving; the request was not resent.
    StartedReplyLost(Box<LostMoveReport>),
}

/// HSES robot-control client (one outstanding request at a time).
#[derive(Debug)]
pub struct HsesClient {
    socket: UdpSocket,
    peer: SocketAddr,
    config: ClientConfig,
    next_id: u8,
    stats: ClientStats,
    settled: Option<CartesianPosition>,
    /// Requests given up on, oldest first (never more than [`MAX_GIVEN_UP`]).
    given_up: Vec<GivenUp>,
    /// The first late move reply not yet taken.
    late_move: Option<LateReply>,
}

impl HsesClient {
    /// Binds an ephemeral local port and connects it to the controller (port 10040 on a real
    /// controller), so datagrams from other hosts are filtered by the kernel.
    pub fn connect(peer: SocketAddr, config: ClientConfig) -> Result<Self, HsesError> {
        let local: SocketAddr = if peer.is_ipv4() {
            SocketAddr::from(([0, 0, 0, 0], 0))
        } else {
            SocketAddr::from(([0u16; 8], 0))
        };
        let socket = UdpSocket::bind(local)?;
        socket.connect(peer)?;
        Ok(Self {
            socket,
            peer,
            config,
            next_id: 0,
            stats: ClientStats::default(),
            settled: None,
            given_up: Vec::with_capacity(MAX_GIVEN_UP),
            late_move: None,
        })
    }

    pub fn peer(&self) -> SocketAddr {
        self.peer
    }

    pub fn local_addr(&self) -> Result<SocketAddr, HsesError> {
        Ok(self.socket.local_addr()?)
    }

    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    pub fn stats(&self) -> ClientStats {
        self.stats
    }

    /// The reference position used to judge lost move replies, if still valid.
    pub fn settled_reference(&self) -> Option<&CartesianPosition> {
        self.settled.as_ref()
    }

    /// Declares `p` the position the robot is at rest at (the caller read it with the robot
    /// still): the next move's lost reply is judged against it, as after [`Self::wait_settled`].
    pub fn set_settled_reference(&mut self, p: CartesianPosition) {
        self.settled = Some(p);
    }

    /// The first reply to a move that arrived after the client had given up on the move (the
    /// controller processed it late), if one came since the last call. Later ones are counted
    /// in `late_move_replies` only.
    pub fn take_late_move_reply(&mut self) -> Option<LateReply> {
        self.late_move.take()
    }

    /// Reads every datagram already waiting on the socket without blocking, sorting out late
    /// replies (see the module docs). Returns how many were read. Call it before a move so that
    /// a late move reply that came in while nothing was being exchanged is seen first.
    pub fn drain(&mut self) -> Result<usize, HsesError> {
        self.socket.set_nonblocking(true)?;
        let mut buf = [0u8; 1024];
        let mut read = 0;
        let result = loop {
            match self.socket.recv(&mut buf) {
                Ok(n) => {
                    read += 1;
                    match Reply::decode(buf.get(..n).unwrap_or(&[])) {
                        Ok(reply) => self.stray(&reply, None),
                        Err(e) => {
                            self.stats.malformed_replies += 1;
                            warn!(error = %e, "HSES malformed reply discarded");
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break Ok(read),
                // A pending ICMP error from an earlier datagram, or a signal: keep draining.
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::Interrupted | std::io::ErrorKind::ConnectionRefused
                    ) => {}
                Err(e) => break Err(HsesError::Io(e)),
            }
        };
        self.socket.set_nonblocking(false)?;
        result
    }

    /// Reads status (0x72, get all).
    pub fn read_status(&mut self) -> Result<RobotStatus, HsesError> {
        let reply = self.exchange_idempotent(read_status_request(StatusPart::All))?;
        Ok(RobotStatus::decode(&reply.payload)?)
    }

    /// Reads robot 1's Cartesian position (0x75, instance 101).
    pub fn read_cartesian_position(&mut self) -> Result<CartesianPosition, HsesError> {
        let req = read_position_request(POSITION_INSTANCE_R1_CARTESIAN);
        let reply = self.exchange_idempotent(req)?;
        Ok(CartesianPosition::decode(&reply.payload)?)
    }

    /// Servo power on/off (0x83 instance 2).
    pub fn set_servo(&mut self, on: bool) -> Result<(), HsesError> {
        self.exchange_idempotent(hold_servo_request(PowerSwitch::Servo, on))
            .map(|_| ())
    }

    /// Hold on/off (0x83 instance 1).
    pub fn set_hold(&mut self, on: bool) -> Result<(), HsesError> {
        self.exchange_idempotent(hold_servo_request(PowerSwitch::Hold, on))
            .map(|_| ())
    }

    /// Reads alarm slot `instance` (0x70; 1 = the latest current alarm). Code 0: none.
    pub fn read_alarm(&mut self, instance: u16) -> Result<AlarmData, HsesError> {
        let reply = self.exchange_idempotent(read_alarm_request(instance))?;
        Ok(AlarmData::decode(&reply.payload)?)
    }

    /// Alarm reset or error cancel (0x82). Resetting twice is harmless, so it is retried like a
    /// read. Whether the alarm is gone shows only in the next status.
    pub fn reset_alarm(&mut self, kind: ResetKind) -> Result<(), HsesError> {
        self.exchange_idempotent(alarm_reset_request(kind))
            .map(|_| ())
    }

    /// Straight incremental move of the tool by `delta` (expressed in the current tool frame,
    /// metres/radians; rotation converted to Rx, Ry, Rz with R = Rz·Ry·Rx).
    pub fn move_straight_incremental_tool(
        &mut self,
        delta: &Isometry3<f64>,
        speed: MoveSpeed,
    ) -> Result<MoveOutcome, HsesError> {
        let units = tool_increment_from_isometry(delta)?;
        self.move_straight_incremental_tool_units(units, speed)
    }

    /// As [`Self::move_straight_incremental_tool`], with the increment already in µm/0.0001°.
    pub fn move_straight_incremental_tool_units(
        &mut self,
        units: [i32; 6],
        speed: MoveSpeed,
    ) -> Result<MoveOutcome, HsesError> {
        let mv = CartesianMove::tool_increment(units, speed);
        self.send_move(&mv, MoveKind::StraightIncremental)
    }

    /// Sends any 0x8A move once (see the module docs for the lost-reply rule).
    pub fn send_move(
        &mut self,
        mv: &CartesianMove,
        kind: MoveKind,
    ) -> Result<MoveOutcome, HsesError> {
        let mut req = mv.request(kind);
        req.request_id = self.take_id();
        let bytes = req.encode()?;
        // Any move invalidates the settled reference, whatever its outcome.
        let reference = self.settled.take();
        // A send error means the datagram never left: nothing can have moved.
        self.socket.send(&bytes)?;
        self.stats.sent += 1;
        match self.await_reply(&req) {
            Ok(Some(reply)) => {
                reply.check()?;
                Ok(MoveOutcome::Accepted)
            }
            Ok(None) => {
                self.stats.timeouts += 1;
                self.give_up(&req);
                warn!(
                    id = req.request_id,
                    "HSES move reply lost; reading back, not resending"
                );
                self.resolve_lost_move(req.request_id, mv.units, reference)
            }
            Err(e) => {
                self.give_up(&req);
                warn!(id = req.request_id, error = %e, "HSES move reply failed; reading back");
                self.resolve_lost_move(req.request_id, mv.units, reference)
            }
        }
    }

    /// Polls status and position until the running bit is clear and two consecutive positions
    /// agree within `still_tolerance`; returns that position and keeps it as the reference.
    pub fn wait_settled(&mut self, timeout: Duration) -> Result<CartesianPosition, HsesError> {
        let deadline = Instant::now() + timeout;
        let mut last: Option<CartesianPosition> = None;
        loop {
            let status = self.read_status()?;
            if status.alarm {
                return Err(HsesError::Alarm);
            }
            if status.running {
                last = None;
            } else {
                let p = self.read_cartesian_position()?;
                if let Some(prev) = last
                    && within(&prev, &p, self.config.still_tolerance)
                {
                    self.settled = Some(p);
                    return Ok(p);
                }
                last = Some(p);
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(HsesError::SettleTimeout(timeout));
            }
            std::thread::sleep(self.config.settle_poll.min(deadline - now));
        }
    }

    /// The next id that is not reserved by a request given up on (there is always one: at
    /// most [`MAX_GIVEN_UP`] of the 256 are reserved).
    fn take_id(&mut self) -> u8 {
        loop {
            let id = self.next_id;
            self.next_id = self.next_id.wrapping_add(1);
            if !self.given_up.iter().any(|g| g.id == id) {
                return id;
            }
        }
    }

    /// Remembers `req` as given up on: its reply, if it still comes, is a late reply.
    fn give_up(&mut self, req: &Request) {
        if self.given_up.len() >= MAX_GIVEN_UP {
            let oldest = self.given_up.remove(0);
            debug!(
                id = oldest.id,
                "HSES: forgetting the oldest request given up on"
            );
        }
        self.given_up.push(GivenUp {
            id: req.request_id,
            division: req.division,
            service: req.service,
            command: req.command,
            at: Instant::now(),
        });
    }

    /// A well-formed reply that does not answer `current`: discarded, counted, and recognised
    /// if it is the late reply to a request given up on.
    fn stray(&mut self, reply: &Reply, current: Option<&Request>) {
        self.stats.mismatched_replies += 1;
        let late = self.given_up.iter().position(|g| {
            g.id == reply.request_id
                && g.division == reply.division
                && g.service.wrapping_add(REPLY_SERVICE_FLAG) == reply.service
        });
        let Some(i) = late else {
            debug!(
                want = current.map(|r| r.request_id),
                got = reply.request_id,
                service = reply.service,
                "HSES reply does not answer the outstanding request: discarded"
            );
            return;
        };
        let g = self.given_up.remove(i);
        self.stats.late_replies += 1;
        let late = LateReply {
            request_id: g.id,
            command: g.command,
            status: reply.status,
            added_status: reply.added_status,
            after_giving_up: g.at.elapsed(),
        };
        if g.command == command::MOVE_CARTESIAN {
            self.stats.late_move_replies += 1;
            warn!(?late, "HSES: a move's reply arrived after its timeout");
            self.late_move.get_or_insert(late);
        } else {
            debug!(?late, "HSES: late reply to a request given up on");
        }
    }

    fn exchange_idempotent(&mut self, mut req: Request) -> Result<Reply, HsesError> {
        req.request_id = self.take_id();
        let bytes = req.encode()?;
        let attempts = 1 + self.config.read_retries;
        for attempt in 1..=attempts {
            if attempt > 1 {
                self.stats.retries += 1;
                debug!(
                    id = req.request_id,
                    attempt,
                    command = req.command,
                    "HSES retry"
                );
            }
            self.socket.send(&bytes)?;
            self.stats.sent += 1;
            match self.await_reply(&req) {
                Ok(Some(reply)) => {
                    reply.check()?;
                    return Ok(reply);
                }
                Ok(None) => self.stats.timeouts += 1,
                Err(e) => {
                    // Sent, but the wait failed: a reply may still come.
                    self.give_up(&req);
                    return Err(e.into());
                }
            }
        }
        self.give_up(&req);
        Err(HsesError::Timeout {
            attempts,
            timeout: self.config.timeout,
        })
    }

    /// Waits up to one timeout for the reply that answers `req`; `None` if none came.
    fn await_reply(&mut self, req: &Request) -> Result<Option<Reply>, std::io::Error> {
        let deadline = Instant::now() + self.config.timeout;
        // Larger than the largest legal datagram (32 + 479) so oversize ones fail to decode.
        let mut buf = [0u8; 1024];
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let wait = (deadline - now).max(Duration::from_millis(1));
            self.socket.set_read_timeout(Some(wait))?;
            match self.socket.recv(&mut buf) {
                Ok(n) => match Reply::decode(buf.get(..n).unwrap_or(&[])) {
                    Ok(reply) if reply.answers(req) => return Ok(Some(reply)),
                    Ok(reply) => self.stray(&reply, Some(req)),
                    Err(e) => {
                        self.stats.malformed_replies += 1;
                        warn!(error = %e, "HSES malformed reply discarded");
                    }
                },
                // A signal (e.g. the daemon's SIGTERM) interrupts the wait: keep waiting until
                // the deadline rather than failing the request.
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock
                            | std::io::ErrorKind::TimedOut
                            | std::io::ErrorKind::Interrupted
                    ) => {}
                Err(e) => return Err(e),
            }
        }
    }

    fn resolve_lost_move(
        &mut self,
        request_id: u8,
        units: [i32; 6],
        reference: Option<CartesianPosition>,
    ) -> Result<MoveOutcome, HsesError> {
        let status = self.read_status().ok();
        let position = self.read_cartesian_position().ok();
        let evidence = if status.is_some_and(|s| s.running) {
            MotionEvidence::Running
        } else if let (Some(r), Some(p)) = (&reference, &position)
            && !within(r, p, self.config.still_tolerance)
        {
            MotionEvidence::MovedFromReference
        } else {
            MotionEvidence::NoneSeen
        };
        let report = Box::new(LostMoveReport {
            request_id,
            units,
            reference,
            status,
            position,
            evidence,
        });
        match evidence {
            MotionEvidence::NoneSeen => Err(HsesError::MoveOutcomeUnknown(report)),
            _ => Ok(MoveOutcome::StartedReplyLost(report)),
        }
    }
}

/// Per-axis comparison of two positions in wire units. Angles are compared modulo 360° so that
/// Rz = +179.9999° and −179.9999° count as 0.0002° apart. Computed in i64: never overflows.
fn within(a: &CartesianPosition, b: &CartesianPosition, tol: i32) -> bool {
    const FULL_TURN: i64 = 360 * 10_000;
    a.units
        .iter()
        .zip(b.units.iter())
        .enumerate()
        .all(|(i, (x, y))| {
            let mut d = (i64::from(*x) - i64::from(*y)).abs();
            if i >= 3 {
                d %= FULL_TURN;
                d = d.min(FULL_TURN - d);
            }
            d <= i64::from(tol)
        })
}
