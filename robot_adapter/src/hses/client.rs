//! Blocking HSES client over a connected `std::net::UdpSocket`.
//!
//! Request ids: every new request takes the next id (wrapping u8). A retry re-sends the same
//! bytes with the same id, so a late reply to the first attempt is as good as the reply to the
//! retry. Replies whose id does not match the outstanding request are discarded and counted.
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
//! The reference position is the one returned by the last [`HsesClient::wait_settled`], and
//! only if no move was sent since (any move invalidates it).

use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use tracing::{debug, warn};

use super::codec::{
    CartesianMove, CartesianPosition, MoveKind, MoveSpeed, POSITION_INSTANCE_R1_CARTESIAN,
    PowerSwitch, Reply, Request, RobotStatus, StatusPart, hold_servo_request,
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
    /// Well-formed replies discarded because their request id did not match.
    pub mismatched_replies: u64,
    /// Datagrams discarded because they did not decode as a reply.
    pub malformed_replies: u64,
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
        match self.await_reply(req.request_id) {
            Ok(Some(reply)) => {
                reply.check()?;
                Ok(MoveOutcome::Accepted)
            }
            Ok(None) => {
                self.stats.timeouts += 1;
                warn!(
                    id = req.request_id,
                    "HSES move reply lost; reading back, not resending"
                );
                self.resolve_lost_move(req.request_id, mv.units, reference)
            }
            Err(e) => {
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

    fn take_id(&mut self) -> u8 {
        let id = self.next_id;
        self.next_id = self.next_id.wrapping_add(1);
        id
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
            if let Some(reply) = self.await_reply(req.request_id)? {
                reply.check()?;
                return Ok(reply);
            }
            self.stats.timeouts += 1;
        }
        Err(HsesError::Timeout {
            attempts,
            timeout: self.config.timeout,
        })
    }

    /// Waits up to one timeout for the reply with `id`; `None` if none came.
    fn await_reply(&mut self, id: u8) -> Result<Option<Reply>, std::io::Error> {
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
                    // The request id is the session key (manual); the service is not checked
                    // so that error replies of any form are still matched.
                    Ok(reply) if reply.request_id == id => return Ok(Some(reply)),
                    Ok(reply) => {
                        self.stats.mismatched_replies += 1;
                        debug!(want = id, got = reply.request_id, "HSES reply id mismatch");
                    }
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
