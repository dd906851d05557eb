//! [`UrDriver`]: the [`RobotDriver`] lifecycle on a Universal Robots controller: state over
//! RTDE (TCP 30004), motion by the URScript control program ([`super::program`]) fed through
//! RTDE input registers.
//!
//! - `configure`: RTDE handshake (protocol version 2, controller version, the output recipe
//!   [`OUTPUTS`] at `frequency_hz`, the input recipe [`INPUTS`], start), writes a hold command
//!   with id 0 and a fresh session token, reads the first data package: robot mode running and
//!   safety mode normal or reduced, else `Refused`. Every handshake failure (refused
//!   connection, refused version, a recipe with `NOT_FOUND` or `IN_USE`) is `Communication` or
//!   `Refused` with the controller's words; nothing was sent to the arm.
//! - `activate`: refused while a fault is latched; waits until the controller's input
//!   registers hold this session's command id and token (read back in the output recipe),
//!   sends the control program over the secondary interface (30002) and waits until
//!   `runtime_state` is playing and the program echoes the session token; otherwise `Fault`
//!   ("the control program did not start").
//! - `command`: `Fault` while latched, without writing anything; otherwise the next command id
//!   with the increment `p[x, y, z, rx, ry, rz]` (tool frame) and its motion time at the
//!   configured speeds. The program acknowledges the id, stops a motion in progress and
//!   starts `movel(pose_trans(get_actual_tcp_pose(), p[...]))`; `read_state` reports `Moving`
//!   until the program reports that id finished.
//! - `hold`: a hold command (`stopl` at `stop_deceleration_mm_s2`), waits until the program
//!   reports it done.
//! - `read_state`: reads every data package that arrived (non-blocking); the newest gives the
//!   pose (`actual_TCP_pose`) and the modes.
//! - `deactivate`: hold, then the stop program replaces the control program.
//! - `reset`: reconnects RTDE if the session broke, checks the robot and safety modes (a
//!   protective stop that persists keeps the fault: unlock it on the pendant), restarts the
//!   control program if the driver is active and it stopped, then clears the latch.
//!
//! **Latched faults** (until `reset`): no data package for `stale_timeout_ms`, a broken RTDE
//! connection, a malformed message, a controller timestamp that does not advance, a safety
//! mode other than normal/reduced (protective stop, emergency stops, violation, fault), a
//! robot mode other than running while active, the control program not playing or not ours
//! while active, a command not finished within its motion time + `settle_timeout_ms`.

use std::net::SocketAddr;
use std::ops::RangeInclusive;
use std::time::{Duration, Instant};

use ipc_types::MotionState;
use ipc_types::ipc::monotonic_ns;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use tracing::{info, warn};

use super::client::{RtdeClient, send_script};
use super::error::RtdeError;
use super::program::{INPUTS, KIND_HOLD, KIND_MOVE, OUTPUTS, control_program, stop_program};
use super::rtde::{Value, VarType, output_type, robot_mode, runtime_state, safety_mode};
use crate::driver::{self, DriverError, DriverState, FaultLatch, Lifecycle, RobotDriver};
use crate::envelope::MotionTiming;
use crate::section::{DriverSection, SectionError, check_ranges};

pub const FREQUENCY_HZ_RANGE: RangeInclusive<f64> = 1.0..=500.0;
pub const CONNECT_TIMEOUT_MS_RANGE: RangeInclusive<u64> = 10..=10_000;
pub const STALE_TIMEOUT_MS_RANGE: RangeInclusive<u64> = 5..=5_000;
pub const TRANSLATION_SPEED_MM_S_RANGE: RangeInclusive<f64> = 0.1..=1000.0;
pub const ROTATION_SPEED_DEG_S_RANGE: RangeInclusive<f64> = 0.1..=180.0;
pub const ACCELERATION_MM_S2_RANGE: RangeInclusive<f64> = 10.0..=5000.0;
pub const SETTLE_TIMEOUT_MS_RANGE: RangeInclusive<u64> = 10..=600_000;

/// Settings of the UR driver: the `[ur]` section of robot.toml.
#[derive(Debug, Clone, PartialEq, Deserialize)]
// A missing key takes its default; a missing address is empty, which `validate` refuses.
#[serde(deny_unknown_fields, default = "crate::section::unaddressed")]
pub struct UrDriverConfig {
    /// The controller's host name or IP address (no port).
    pub address: String,
    pub rtde_port: u16,
    pub script_port: u16,
    /// RTDE output frequency (125 Hz on CB3, up to 500 Hz on e-Series).
    pub frequency_hz: f64,
    /// Connecting and each handshake reply.
    pub connect_timeout_ms: u64,
    /// No data package for this long is a fault.
    pub stale_timeout_ms: u64,
    pub translation_speed_mm_s: f64,
    pub rotation_speed_deg_s: f64,
    /// `movel`'s acceleration.
    pub acceleration_mm_s2: f64,
    /// `stopl`'s deceleration (hold, a replaced move, deactivate).
    pub stop_deceleration_mm_s2: f64,
    /// Longest wait for the program to start, a hold to finish, and beyond a move's time.
    pub settle_timeout_ms: u64,
}

/// The `[ur]` section of robot.toml.
impl DriverSection for UrDriverConfig {
    const NAME: &'static str = "ur";

    /// `address` with every other key at its default.
    fn with_address(address: impl Into<String>) -> Self {
        Self {
            address: address.into(),
            rtde_port: 30004,
            script_port: 30002,
            frequency_hz: 125.0,
            connect_timeout_ms: 1000,
            stale_timeout_ms: 100,
            translation_speed_mm_s: 50.0,
            rotation_speed_deg_s: 10.0,
            acceleration_mm_s2: 500.0,
            stop_deceleration_mm_s2: 1000.0,
            settle_timeout_ms: 5_000,
        }
    }

    fn validate(&self) -> Result<(), SectionError> {
        let a = &self.address;
        if a.is_empty() || a.contains(char::is_whitespace) || a.contains(['/', ',']) {
            return Err(SectionError::Invalid {
                section: Self::NAME,
                key: "address",
                value: format!("{a:?}"),
                allowed: "a host name or IP address (no port: see rtde_port, script_port)".into(),
            });
        }
        for (key, p) in [
            ("rtde_port", self.rtde_port),
            ("script_port", self.script_port),
        ] {
            Self::check_range(key, p, &(1..=u16::MAX))?;
        }
        check_ranges!(self,
            frequency_hz => FREQUENCY_HZ_RANGE,
            connect_timeout_ms => CONNECT_TIMEOUT_MS_RANGE,
            stale_timeout_ms => STALE_TIMEOUT_MS_RANGE,
        );
        // Two package periods at least: one late package alone is not a fault.
        let period_ms = 1000.0 / self.frequency_hz;
        if (self.stale_timeout_ms as f64) < 2.0 * period_ms {
            return Err(SectionError::Invalid {
                section: Self::NAME,
                key: "stale_timeout_ms",
                value: self.stale_timeout_ms.to_string(),
                allowed: format!(
                    "at least two package periods of ur.frequency_hz = {} ({:.1} ms)",
                    self.frequency_hz,
                    2.0 * period_ms
                ),
            });
        }
        check_ranges!(self,
            translation_speed_mm_s => TRANSLATION_SPEED_MM_S_RANGE,
            rotation_speed_deg_s => ROTATION_SPEED_DEG_S_RANGE,
            acceleration_mm_s2 => ACCELERATION_MM_S2_RANGE,
            stop_deceleration_mm_s2 => ACCELERATION_MM_S2_RANGE,
            settle_timeout_ms => SETTLE_TIMEOUT_MS_RANGE,
        );
        Ok(())
    }
}

impl UrDriverConfig {
    /// How long a motion takes (the envelope's speed bound and the program's time register).
    pub fn timing(&self) -> MotionTiming {
        MotionTiming::Speeds {
            translation_m_s: self.translation_speed_mm_s * 1e-3,
            rotation_rad_s: self.rotation_speed_deg_s.to_radians(),
        }
    }

    fn resolve(&self, port: u16) -> Result<SocketAddr, DriverError> {
        driver::resolve((self.address.as_str(), port), &self.address)
    }
}

/// A UR pose vector `[x, y, z, rx, ry, rz]` (m, rotation vector) → an isometry.
pub fn isometry_from_pose_vector(p: &[f64; 6]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_scaled_axis(Vector3::new(p[3], p[4], p[5])),
    )
}

/// An isometry → a UR pose vector (rotation vector of angle in [0, π]).
pub fn pose_vector_from_isometry(m: &Isometry3<f64>) -> [f64; 6] {
    let t = m.translation.vector;
    let r = m.rotation.scaled_axis();
    [t.x, t.y, t.z, r.x, r.y, r.z]
}

/// The newest data package of the output recipe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The controller's time since its start (s).
    pub timestamp: f64,
    pub tcp_pose: [f64; 6],
    pub robot_mode: i32,
    pub safety_mode: i32,
    pub runtime_state: u32,
    /// Id of the last command the program took.
    pub ack: i32,
    /// Id of the last command the program finished.
    pub done: i32,
    /// The session token the program echoed.
    pub token: i32,
    /// The command id and session token the controller's input registers hold.
    pub held_id: i32,
    pub held_token: i32,
}

impl Sample {
    fn from_values(v: &[Value]) -> Option<Self> {
        let [
            Value::Double(timestamp),
            Value::Vector6d(tcp_pose),
            Value::Vector6d(_q),
            Value::Int32(robot_mode),
            Value::Int32(safety_mode),
            Value::Uint32(runtime_state),
            Value::Int32(ack),
            Value::Int32(done),
            Value::Int32(token),
            Value::Int32(held_id),
            Value::Int32(held_token),
        ] = *v
        else {
            return None;
        };
        Some(Self {
            timestamp,
            tcp_pose,
            robot_mode,
            safety_mode,
            runtime_state,
            ack,
            done,
            token,
            held_id,
            held_token,
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Pending {
    id: i32,
    sent_ns: u64,
    duration_ns: u64,
}

/// The Universal Robots driver.
#[derive(Debug)]
pub struct UrDriver {
    config: UrDriverConfig,
    lifecycle: Lifecycle,
    rtde: Option<RtdeClient>,
    values: Vec<Value>,
    sample: Option<Sample>,
    /// The caller's clock when the last data package was read.
    last_package_ns: u64,
    fault: FaultLatch,
    /// The id of the last command written (0 at configure).
    last_id: i32,
    token: i32,
    pending: Option<Pending>,
    hold_on: bool,
    settled_ns: u64,
    controller_version: Option<[u32; 4]>,
    commands_sent: u64,
}

impl UrDriver {
    /// Validates `config`; nothing is sent until [`RobotDriver::configure`].
    pub fn new(config: UrDriverConfig) -> Result<Self, SectionError> {
        config.validate()?;
        Ok(Self {
            config,
            lifecycle: Lifecycle::Unconfigured,
            rtde: None,
            values: Vec::with_capacity(OUTPUTS.len()),
            sample: None,
            last_package_ns: 0,
            fault: FaultLatch::new("UR"),
            last_id: 0,
            token: 0,
            pending: None,
            hold_on: false,
            settled_ns: 0,
            controller_version: None,
            commands_sent: 0,
        })
    }

    pub fn config(&self) -> &UrDriverConfig {
        &self.config
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<&str> {
        self.fault.cause()
    }

    /// Move and hold commands written to the input registers so far.
    pub fn commands_sent(&self) -> u64 {
        self.commands_sent
    }

    /// The controller's version (major, minor, bugfix, build), once configured.
    pub fn controller_version(&self) -> Option<[u32; 4]> {
        self.controller_version
    }

    /// The newest data package.
    pub fn sample(&self) -> Option<Sample> {
        self.sample
    }

    /// Latches `msg`; the move in progress is no longer tracked.
    fn latch(&mut self, msg: String) -> DriverError {
        self.pending = None;
        self.fault.latch(msg)
    }

    fn latch_faults<T>(&mut self, r: Result<T, DriverError>) -> Result<T, DriverError> {
        driver::latch_faults(r, |msg| self.latch(msg))
    }

    fn settle_timeout(&self) -> Duration {
        Duration::from_millis(self.config.settle_timeout_ms)
    }

    fn stale_ns(&self) -> u64 {
        self.config.stale_timeout_ms.saturating_mul(1_000_000)
    }

    /// The RTDE handshake; the client on success.
    fn connect(&mut self) -> Result<RtdeClient, DriverError> {
        let addr = self.config.resolve(self.config.rtde_port)?;
        let timeout = Duration::from_millis(self.config.connect_timeout_ms);
        let comm = |e: RtdeError| DriverError::Communication(format!("RTDE at {addr}: {e}"));
        let refused = |e: RtdeError| DriverError::Refused(format!("RTDE at {addr}: {e}"));
        let mut c = RtdeClient::connect(addr, timeout).map_err(comm)?;
        c.negotiate_protocol_version().map_err(|e| match e {
            RtdeError::VersionRefused(_) => refused(e),
            e => comm(e),
        })?;
        let version = c.controller_version().map_err(comm)?;
        let recipe_error = |e: RtdeError| match e {
            RtdeError::RecipeRefused { .. } => refused(e),
            e => comm(e),
        };
        let out = c
            .setup_outputs(&OUTPUTS, self.config.frequency_hz)
            .map_err(recipe_error)?;
        for (name, t) in OUTPUTS.iter().zip(&out.types) {
            if output_type(name) != Some(*t) {
                return Err(DriverError::Refused(format!(
                    "RTDE at {addr}: the controller gives {name} as {}, expected {}",
                    t.name(),
                    output_type(name).map_or("nothing", VarType::name)
                )));
            }
        }
        c.setup_inputs(&INPUTS).map_err(recipe_error)?;
        c.start().map_err(comm)?;
        self.controller_version = Some(version);
        info!(%addr, ?version, frequency_hz = self.config.frequency_hz, "RTDE session up");
        Ok(c)
    }

    /// Writes one command: id, kind, token, increment, time.
    fn write_command(
        &mut self,
        id: i32,
        kind: i32,
        inc: [f64; 6],
        time_s: f64,
    ) -> Result<(), RtdeError> {
        let mut v = [Value::Int32(0); 10];
        v[0] = Value::Int32(id);
        v[1] = Value::Int32(kind);
        v[2] = Value::Int32(self.token);
        for (i, x) in inc.iter().enumerate() {
            v[3 + i] = Value::Double(*x);
        }
        v[9] = Value::Double(time_s);
        match self.rtde.as_mut() {
            Some(c) => c.send_inputs(&v),
            None => Err(RtdeError::Closed("RTDE")),
        }
    }

    /// Reads the arrived packages (at `now_ns`) and latches what they show; the newest sample.
    fn poll(&mut self, now_ns: u64) -> Result<Sample, DriverError> {
        let Some(c) = self.rtde.as_mut() else {
            return Err(self.latch("no RTDE session (the connection broke earlier)".into()));
        };
        match c.poll(&mut self.values) {
            Ok(0) => {
                let gap = now_ns.saturating_sub(self.last_package_ns);
                if gap > self.stale_ns() {
                    return Err(self.latch(format!(
                        "no RTDE data package for {} ms (ur.stale_timeout_ms = {})",
                        gap / 1_000_000,
                        self.config.stale_timeout_ms
                    )));
                }
            }
            Ok(_) => {
                let Some(s) = Sample::from_values(&self.values) else {
                    return Err(self.latch("RTDE data package does not match the recipe".into()));
                };
                if let Some(prev) = self.sample
                    && s.timestamp.partial_cmp(&prev.timestamp) != Some(std::cmp::Ordering::Greater)
                {
                    return Err(self.latch(format!(
                        "the controller's timestamp did not advance ({} s after {} s)",
                        s.timestamp, prev.timestamp
                    )));
                }
                self.sample = Some(s);
                self.last_package_ns = now_ns;
            }
            Err(e) => {
                self.rtde = None;
                return Err(self.latch(format!("RTDE: {e}")));
            }
        }
        let Some(s) = self.sample else {
            return Err(self.latch("no RTDE data package yet".into()));
        };
        self.check_modes(&s)?;
        Ok(s)
    }

    /// Latches a safety mode that stops the robot, and while active a robot mode other than
    /// running or a control program that is not ours and playing.
    fn check_modes(&mut self, s: &Sample) -> Result<(), DriverError> {
        if !safety_mode::allows_motion(s.safety_mode) {
            return Err(self.latch(format!(
                "the controller reports {} (safety_mode {})",
                safety_mode::name(s.safety_mode),
                s.safety_mode
            )));
        }
        if self.lifecycle == Lifecycle::Active {
            if s.robot_mode != robot_mode::RUNNING {
                return Err(self.latch(format!(
                    "the robot is not running: {} (robot_mode {})",
                    robot_mode::name(s.robot_mode),
                    s.robot_mode
                )));
            }
            if s.runtime_state != runtime_state::PLAYING || s.token != self.token {
                return Err(self.latch(format!(
                    "the control program stopped (runtime_state {}, token {} of {})",
                    runtime_state::name(s.runtime_state),
                    s.token,
                    self.token
                )));
            }
        }
        Ok(())
    }

    /// Polls until `done(sample)`, up to `timeout`.
    fn wait_for(
        &mut self,
        timeout: Duration,
        what: &str,
        mut done: impl FnMut(&Sample) -> bool,
    ) -> Result<Sample, DriverError> {
        let t0 = Instant::now();
        loop {
            let s = self.poll(monotonic_ns())?;
            if done(&s) {
                return Ok(s);
            }
            if t0.elapsed() >= timeout {
                return Err(DriverError::Fault(format!(
                    "{what} within {} ms (runtime_state {}, ack {}, done {}, token {} of {}; \
                     the registers hold id {} and token {})",
                    timeout.as_millis(),
                    runtime_state::name(s.runtime_state),
                    s.ack,
                    s.done,
                    s.token,
                    self.token,
                    s.held_id,
                    s.held_token
                )));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn next_id(&mut self) -> i32 {
        self.last_id = if self.last_id == i32::MAX {
            1
        } else {
            self.last_id + 1
        };
        self.last_id
    }

    /// Sends the control program and waits until it runs with this session's token.
    fn start_program(&mut self) -> Result<(), DriverError> {
        let addr = self.config.resolve(self.config.script_port)?;
        let c = &self.config;
        let program = control_program(
            c.acceleration_mm_s2 * 1e-3,
            c.stop_deceleration_mm_s2 * 1e-3,
            c.translation_speed_mm_s * 1e-3,
        );
        let connect_timeout = Duration::from_millis(c.connect_timeout_ms);
        let token = self.token;
        let id = self.last_id;
        // The program reads the id and token once, at its start: they must be in the
        // controller's registers before it is sent (the RTDE write that put them there may
        // still be on its way, on another connection).
        self.wait_for(
            self.settle_timeout(),
            "the controller did not take this session's command registers",
            |s| s.held_id == id && s.held_token == token,
        )?;
        send_script(addr, &program, connect_timeout)
            .map_err(|e| DriverError::Communication(format!("secondary interface: {e}")))?;
        // Not yet Active: check_modes does not demand the program while it starts.
        self.wait_for(
            self.settle_timeout(),
            "the control program did not start",
            |s| s.runtime_state == runtime_state::PLAYING && s.token == token && s.ack == id,
        )?;
        info!(%addr, "UR control program running");
        Ok(())
    }

    fn hold_inner(&mut self, now_ns: u64) -> Result<(), DriverError> {
        self.poll(now_ns)?;
        if self.pending.is_none() {
            self.hold_on = true;
            return Ok(());
        }
        let id = self.next_id();
        self.commands_sent += 1;
        if let Err(e) = self.write_command(id, KIND_HOLD, [0.0; 6], 0.0) {
            self.rtde = None;
            return Err(self.latch(format!("writing the hold: {e}")));
        }
        self.pending = None;
        self.hold_on = true;
        self.wait_for(self.settle_timeout(), "the hold did not finish", |s| {
            s.done == id
        })?;
        self.settled_ns = monotonic_ns().max(1);
        Ok(())
    }
}

impl RobotDriver for UrDriver {
    fn name(&self) -> &'static str {
        "ur"
    }

    fn lifecycle(&self) -> Lifecycle {
        self.lifecycle
    }

    fn configure(&mut self) -> Result<(), DriverError> {
        self.lifecycle
            .require(Lifecycle::Unconfigured, "configure")?;
        let client = self.connect()?;
        self.rtde = Some(client);
        self.token = (monotonic_ns() as i32 & 0x3fff_ffff) | 1;
        self.last_id = 0;
        let r = (|| {
            self.write_command(0, KIND_HOLD, [0.0; 6], 0.0)
                .map_err(|e| DriverError::Communication(format!("writing the inputs: {e}")))?;
            let timeout = Duration::from_millis(self.config.connect_timeout_ms);
            let c = self
                .rtde
                .as_mut()
                .ok_or_else(|| DriverError::Communication("no RTDE session".into()))?;
            c.wait_package(&mut self.values, timeout)
                .map_err(|e| DriverError::Communication(format!("RTDE: {e}")))?;
            let s = Sample::from_values(&self.values).ok_or_else(|| {
                DriverError::Communication("RTDE data package does not match the recipe".into())
            })?;
            if s.robot_mode != robot_mode::RUNNING {
                return Err(DriverError::Refused(format!(
                    "the robot is not running: {} (robot_mode {}): power it on and release the \
                     brakes",
                    robot_mode::name(s.robot_mode),
                    s.robot_mode
                )));
            }
            if !safety_mode::allows_motion(s.safety_mode) {
                return Err(DriverError::Refused(format!(
                    "the controller reports {} (safety_mode {})",
                    safety_mode::name(s.safety_mode),
                    s.safety_mode
                )));
            }
            Ok(s)
        })();
        match r {
            Ok(s) => {
                self.sample = Some(s);
                self.last_package_ns = monotonic_ns();
                self.lifecycle = Lifecycle::Inactive;
                info!(pose = ?s.tcp_pose, "UR driver configured");
                Ok(())
            }
            Err(e) => {
                self.rtde = None;
                Err(e)
            }
        }
    }

    fn activate(&mut self) -> Result<(), DriverError> {
        self.lifecycle.require(Lifecycle::Inactive, "activate")?;
        self.fault.refuse("activate")?;
        let r = self.start_program();
        self.latch_faults(r)?;
        self.lifecycle = Lifecycle::Active;
        self.hold_on = false;
        self.pending = None;
        self.settled_ns = monotonic_ns().max(1);
        info!("UR driver active");
        Ok(())
    }

    fn command(&mut self, motion: &Isometry3<f64>, now_ns: u64) -> Result<(), DriverError> {
        self.lifecycle.require(Lifecycle::Active, "command")?;
        self.fault.refuse("command")?;
        let inc = pose_vector_from_isometry(motion);
        if !inc.iter().all(|v| v.is_finite()) {
            return Err(DriverError::Refused("the motion is not finite".into()));
        }
        self.poll(now_ns)?;
        let duration_ns = self.config.timing().duration_ns(motion);
        let id = self.next_id();
        self.commands_sent += 1;
        if let Err(e) = self.write_command(id, KIND_MOVE, inc, duration_ns as f64 * 1e-9) {
            // Part of it may have reached the controller: the outcome is unknown.
            self.rtde = None;
            return Err(self.latch(format!("writing move {id}: {e}")));
        }
        self.pending = Some(Pending {
            id,
            sent_ns: now_ns,
            duration_ns,
        });
        self.hold_on = false;
        self.settled_ns = 0;
        Ok(())
    }

    fn hold(&mut self, now_ns: u64) -> Result<(), DriverError> {
        self.lifecycle.require(Lifecycle::Active, "hold")?;
        let r = self.hold_inner(now_ns);
        self.latch_faults(r)
    }

    fn read_state(&mut self, now_ns: u64) -> Result<DriverState, DriverError> {
        self.lifecycle.require_configured("read_state")?;
        let polled = self.poll(now_ns);
        let motion = match (&polled, self.fault.is_latched()) {
            (_, true) | (Err(_), _) => MotionState::Fault,
            (Ok(s), false) => match self.pending {
                Some(p) if s.done == p.id => {
                    self.pending = None;
                    self.settled_ns = now_ns.max(1);
                    MotionState::Settled
                }
                Some(p) => {
                    let limit = p
                        .duration_ns
                        .saturating_add(self.config.settle_timeout_ms.saturating_mul(1_000_000));
                    if now_ns.saturating_sub(p.sent_ns) > limit {
                        let msg = format!(
                            "move {} not finished within its {} ms + ur.settle_timeout_ms \
                             (acknowledged {}, finished {})",
                            p.id,
                            p.duration_ns / 1_000_000,
                            s.ack,
                            s.done
                        );
                        self.latch(msg);
                        MotionState::Fault
                    } else {
                        MotionState::Moving
                    }
                }
                None if self.hold_on => MotionState::Holding,
                None => MotionState::Settled,
            },
        };
        let Some(s) = self.sample else {
            return Err(polled
                .err()
                .unwrap_or_else(|| DriverError::Communication("no RTDE data package".into())));
        };
        self.settled_ns = driver::settled_since(self.settled_ns, motion, now_ns);
        Ok(DriverState {
            pose: isometry_from_pose_vector(&s.tcp_pose),
            motion,
            settled_ns: self.settled_ns,
        })
    }

    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.lifecycle.require(Lifecycle::Active, "deactivate")?;
        let held = if self.fault.is_latched() {
            Ok(())
        } else {
            self.hold(monotonic_ns())
        };
        self.lifecycle = Lifecycle::Inactive;
        self.pending = None;
        let stopped = self
            .config
            .resolve(self.config.script_port)
            .and_then(|addr| {
                send_script(
                    addr,
                    &stop_program(self.config.stop_deceleration_mm_s2 * 1e-3),
                    Duration::from_millis(self.config.connect_timeout_ms),
                )
                .map_err(|e| DriverError::Communication(format!("secondary interface: {e}")))
            })
            .and_then(|()| {
                if self.fault.is_latched() {
                    return Ok(());
                }
                self.wait_for(
                    self.settle_timeout(),
                    "the control program did not stop",
                    |s| s.runtime_state != runtime_state::PLAYING,
                )
                .map(|_| ())
            });
        info!("UR driver inactive (control program stopped)");
        held.and(stopped)
    }

    fn reset(&mut self, now_ns: u64) -> Result<(), DriverError> {
        self.lifecycle.require_configured("reset")?;
        if self.rtde.is_none() {
            let c = self.connect()?;
            self.rtde = Some(c);
            self.sample = None;
            let timeout = Duration::from_millis(self.config.connect_timeout_ms);
            if let Some(c) = self.rtde.as_mut() {
                c.wait_package(&mut self.values, timeout)
                    .map_err(|e| DriverError::Communication(format!("RTDE: {e}")))?;
            }
            self.sample = Sample::from_values(&self.values);
            self.last_package_ns = now_ns;
            // The registers as this session left them (a rebooted controller has zeros): the
            // last id again, so a running program sees no new command and a restarted one
            // starts in sync with it.
            let id = self.last_id;
            self.write_command(id, KIND_HOLD, [0.0; 6], 0.0)
                .map_err(|e| DriverError::Communication(format!("writing the inputs: {e}")))?;
        }
        let fault = self.fault.clear();
        self.pending = None;
        let lifecycle = self.lifecycle;
        // Judged as inactive: a stopped program is restarted below, not a fault.
        self.lifecycle = Lifecycle::Inactive;
        let r = self.poll(monotonic_ns()).and_then(|s| {
            if s.robot_mode == robot_mode::RUNNING {
                Ok(s)
            } else {
                Err(DriverError::Fault(format!(
                    "the robot is not running: {} (robot_mode {})",
                    robot_mode::name(s.robot_mode),
                    s.robot_mode
                )))
            }
        });
        let r = r.and_then(|s| {
            let ours = s.runtime_state == runtime_state::PLAYING && s.token == self.token;
            if lifecycle == Lifecycle::Active && !ours {
                info!("reset: restarting the control program");
                // The program starts in sync with the last id written.
                self.start_program()
            } else {
                Ok(())
            }
        });
        self.lifecycle = lifecycle;
        match r {
            Ok(()) => {
                self.fault.clear();
                self.hold_on = true;
                self.settled_ns = 0;
                info!(
                    cleared = fault.as_deref().unwrap_or("nothing latched"),
                    "UR driver reset"
                );
                Ok(())
            }
            Err(e) => {
                let msg = match &e {
                    DriverError::Fault(m) => format!("the fault persists after the reset: {m}"),
                    other => other.to_string(),
                };
                self.fault.restore(fault.unwrap_or_else(|| msg.clone()));
                warn!("{msg}");
                Err(DriverError::Fault(msg))
            }
        }
    }
}

impl Drop for UrDriver {
    /// An active driver going away stops the arm and the control program (best effort).
    fn drop(&mut self) {
        driver::deactivate_if_active(self);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pose_vector_is_translation_and_rotation_vector() {
        let m = Isometry3::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.0, 0.0, 0.5));
        let p = pose_vector_from_isometry(&m);
        assert!((p[5] - 0.5).abs() < 1e-12 && p[3].abs() < 1e-12, "{p:?}");
        let back = isometry_from_pose_vector(&p);
        assert!((back.translation.vector - m.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&m.rotation) < 1e-12);
    }

    #[test]
    fn every_key_is_checked_with_its_range() {
        let ok = UrDriverConfig::with_address("127.0.0.1");
        assert_eq!(ok.validate(), Ok(()));
        // Every key by its own name: tests/ur_driver.rs.
        let bad = UrDriverConfig {
            stale_timeout_ms: 10,
            frequency_hz: 125.0,
            ..ok.clone()
        };
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("two package periods"), "{e}");
        let bad = UrDriverConfig::with_address("10.0.0.1:30004/x");
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("ur.address")
        );
        let mut t = toml::Table::new();
        t.insert("address".into(), "h".into());
        t.insert("speed".into(), 1.into());
        assert!(matches!(
            UrDriverConfig::from_table(&t),
            Err(SectionError::Parse { .. })
        ));
        // A missing key takes its default; a missing address is refused by name.
        t.remove("speed");
        assert_eq!(
            UrDriverConfig::from_table(&t),
            Ok(UrDriverConfig::with_address("h"))
        );
        let e = UrDriverConfig::from_table(&toml::Table::new()).unwrap_err();
        assert!(e.to_string().contains("ur.address"), "{e}");
    }
}
