//! A fake Universal Robots controller on loopback ([`FakeUr`]; also the `vs-fake-ur` binary):
//! an RTDE server (port 30004 on a real controller) and a secondary-interface listener (30002).
//!
//! RTDE as a controller speaks it: the 16-bit big-endian size and type byte framing, protocol
//! version negotiation (2 accepted, anything else refused), the controller version, output and
//! input recipe setup from the controller's variable tables ([`super::rtde::output_type`]) with
//! `NOT_FOUND` for unknown variables and `IN_USE` for inputs another client writes, start and
//! pause, data packages at the recipe's frequency, input data packages written to the input
//! registers. Several clients at once (ur_rtde's receive interface next to the driver).
//!
//! The secondary interface takes a URScript program per connection. The fake has no URScript
//! interpreter: it recognises vservo's control program by its header and marker
//! ([`super::program`]) and executes the protocol that program implements on a simulated TCP
//! pose: a new command id in `input_int_register_0` stops a motion in progress, then a move goes
//! `pose · p[...]` linearly (translation interpolated, rotation slerped) over the time in
//! `input_double_register_6`, a hold stops; the id is acknowledged in `output_int_register_0` and
//! reported finished in `output_int_register_1`. The stop program ends it; any other program
//! replaces it and ends at once (runtime state stopped).
//!
//! Fault injection ([`FakeUrConfig`], [`Robot::protective_stop`]): a refused protocol version,
//! a program that does not start, a robot mode other than running, a protective stop on the
//! move after N, and wire faults after N data packages of a connection (dropped connection, a
//! late stretch, garbage bytes, a truncated package).

use std::collections::HashMap;
use std::io::{self, ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, Vector3};
use tracing::{debug, info, warn};

use super::driver::{UrDriverConfig, isometry_from_pose_vector, pose_vector_from_isometry};
use super::program::{KIND_MOVE, PROGRAM_HEADER, PROGRAM_MARKER, STOP_HEADER};
use super::rtde::{
    Deframer, Message, PROTOCOL_VERSION, Recipe, Value, VarType, input_type, kind, output_type,
    robot_mode, runtime_state, safety_mode, split_names, text_message_payload,
};
use crate::section::DriverSection;

/// What goes wrong on a connection after some data packages.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WireFault {
    /// The controller closes the connection.
    Drop,
    /// No package for this long (once), then packages again.
    Late(Duration),
    /// Bytes that are no RTDE message (a size field below the header).
    Garbage,
    /// A data package shorter than its recipe.
    Truncated,
    /// From then on the `timestamp` stays where it was (a controller whose clock stopped).
    FrozenTimestamp,
}

/// Fake controller settings and fault injection.
#[derive(Debug, Clone, PartialEq)]
pub struct FakeUrConfig {
    /// Initial TCP pose in the base frame.
    pub start_pose: Isometry3<f64>,
    /// Major, minor, bugfix, build (5.x: e-Series).
    pub controller_version: [u32; 4],
    /// Accept protocol version 2 (false: every version is refused).
    pub accept_protocol: bool,
    /// The control program starts when it arrives (false: it never plays).
    pub program_starts: bool,
    pub robot_mode: i32,
    /// After this many moves, the next move request triggers a protective stop instead.
    pub protective_stop_after_moves: Option<u32>,
    /// After this many data packages on a connection, this fault on it.
    pub wire_fault: Option<(u32, WireFault)>,
    /// Variables this controller does not have (an older PolyScope): `NOT_FOUND` in a setup.
    pub missing_variables: Vec<String>,
    /// How long after its arrival an input data package reaches the registers (a busy
    /// controller, or its RTDE thread descheduled); the output stream goes on meanwhile.
    pub input_delay: Duration,
}

impl Default for FakeUrConfig {
    fn default() -> Self {
        Self {
            start_pose: Isometry3::new(
                Vector3::new(0.4, 0.0, 0.4),
                Vector3::x() * std::f64::consts::PI,
            ),
            controller_version: [5, 12, 0, 0],
            accept_protocol: true,
            program_starts: true,
            robot_mode: robot_mode::RUNNING,
            protective_stop_after_moves: None,
            wire_fault: None,
            missing_variables: Vec::new(),
            input_delay: Duration::ZERO,
        }
    }
}

/// What the fake did to its robot (for tests).
#[derive(Debug, Clone, PartialEq)]
pub enum FakeEvent {
    /// A program arrived; `started` if it is the control program and it runs.
    Program {
        control: bool,
        started: bool,
    },
    Move {
        id: i32,
        increment: [f64; 6],
    },
    Hold {
        id: i32,
    },
    ProtectiveStop,
}

#[derive(Debug, Clone, Copy)]
struct Motion {
    from: Isometry3<f64>,
    to: Isometry3<f64>,
    start: Instant,
    duration_s: f64,
    id: i32,
}

/// The simulated controller state.
#[derive(Debug)]
pub struct Robot {
    config: FakeUrConfig,
    t0: Instant,
    pose: Isometry3<f64>,
    motion: Option<Motion>,
    pub safety_mode: i32,
    pub robot_mode: i32,
    pub runtime_state: u32,
    inputs_int: [i32; 48],
    inputs_double: [f64; 48],
    outputs_int: [i32; 48],
    /// The control program runs: the last command id it took.
    program_last: Option<i32>,
    moves: u32,
    input_owner: HashMap<String, u64>,
    events: Vec<FakeEvent>,
}

impl Robot {
    pub fn new(config: FakeUrConfig, now: Instant) -> Self {
        Self {
            pose: config.start_pose,
            robot_mode: config.robot_mode,
            config,
            t0: now,
            motion: None,
            safety_mode: safety_mode::NORMAL,
            runtime_state: runtime_state::STOPPED,
            inputs_int: [0; 48],
            inputs_double: [0.0; 48],
            outputs_int: [0; 48],
            program_last: None,
            moves: 0,
            input_owner: HashMap::new(),
            events: Vec::new(),
        }
    }

    pub fn config(&self) -> &FakeUrConfig {
        &self.config
    }

    pub fn events(&self) -> &[FakeEvent] {
        &self.events
    }

    /// Moves accepted by the control program.
    pub fn moves(&self) -> u32 {
        self.moves
    }

    /// The TCP pose at `now`.
    pub fn pose(&mut self, now: Instant) -> Isometry3<f64> {
        self.advance(now);
        self.pose
    }

    pub fn is_moving(&mut self, now: Instant) -> bool {
        self.advance(now);
        self.motion.is_some()
    }

    fn stop_motion(&mut self, now: Instant) {
        self.advance(now);
        self.motion = None;
    }

    /// A protective stop: the motion stops where it is, the program pauses.
    pub fn protective_stop(&mut self, now: Instant) {
        self.stop_motion(now);
        self.safety_mode = safety_mode::PROTECTIVE_STOP;
        if self.program_last.is_some() {
            self.runtime_state = runtime_state::PAUSED;
        }
        self.events.push(FakeEvent::ProtectiveStop);
        warn!("fake UR: protective stop");
    }

    /// The operator unlocks the protective stop (the paused program stays paused).
    pub fn unlock_protective_stop(&mut self) {
        self.safety_mode = safety_mode::NORMAL;
    }

    /// Interpolates the motion to `now` and runs the control program's step.
    fn advance(&mut self, now: Instant) {
        if let Some(m) = self.motion {
            let s = now.saturating_duration_since(m.start).as_secs_f64();
            if m.duration_s <= 0.0 || s >= m.duration_s {
                self.pose = m.to;
                self.motion = None;
                self.outputs_int[1] = m.id;
            } else {
                let f = s / m.duration_s;
                let t = m.from.translation.vector.lerp(&m.to.translation.vector, f);
                let r = m.from.rotation.slerp(&m.to.rotation, f);
                self.pose = Isometry3::from_parts(Translation3::from(t), r);
            }
        }
        let Some(last) = self.program_last else {
            return;
        };
        if self.runtime_state != runtime_state::PLAYING {
            return;
        }
        let id = self.inputs_int[0];
        if id == last {
            return;
        }
        self.program_last = Some(id);
        self.motion = None;
        if self.inputs_int[1] == KIND_MOVE {
            if self
                .config
                .protective_stop_after_moves
                .is_some_and(|n| self.moves >= n)
            {
                self.protective_stop(now);
                return;
            }
            let inc: [f64; 6] = std::array::from_fn(|i| self.inputs_double[i]);
            let to = self.pose * isometry_from_pose_vector(&inc);
            self.moves += 1;
            self.outputs_int[0] = id;
            self.events.push(FakeEvent::Move { id, increment: inc });
            self.motion = Some(Motion {
                from: self.pose,
                to,
                start: now,
                duration_s: self.inputs_double[6],
                id,
            });
            // Logged at info: the tests count the moves the arm made from this log.
            info!(id, ?inc, "fake UR: move");
        } else {
            self.outputs_int[0] = id;
            self.outputs_int[1] = id;
            self.events.push(FakeEvent::Hold { id });
        }
    }

    /// A URScript program from the secondary interface.
    pub fn on_script(&mut self, text: &str, now: Instant) {
        self.stop_motion(now);
        let mut lines = text.trim_start().lines();
        let first = lines.next().unwrap_or("").trim();
        let second = lines.next().unwrap_or("").trim();
        let control = first == PROGRAM_HEADER && second.starts_with(PROGRAM_MARKER);
        let may_run =
            self.robot_mode == robot_mode::RUNNING && safety_mode::allows_motion(self.safety_mode);
        let started = control && self.config.program_starts && may_run;
        if started {
            let last = self.inputs_int[0];
            self.program_last = Some(last);
            self.outputs_int[0] = last;
            self.outputs_int[1] = last;
            self.outputs_int[2] = self.inputs_int[2];
            self.runtime_state = runtime_state::PLAYING;
        } else {
            self.program_last = None;
            self.runtime_state = runtime_state::STOPPED;
        }
        if !control && first != STOP_HEADER {
            warn!(first_line = %first, "fake UR: a program that is not vservo's: it ends at once");
        }
        info!(control, started, "fake UR: program received");
        self.events.push(FakeEvent::Program { control, started });
    }

    /// The value of output variable `name` of type `t`.
    fn value(&self, name: &str, t: VarType, now: Instant) -> Value {
        let reg = |prefix: &str| {
            name.strip_prefix(prefix)
                .and_then(|n| n.parse::<usize>().ok())
                .filter(|&n| n < 48)
        };
        if let Some(n) = reg("output_int_register_") {
            return Value::Int32(self.outputs_int[n]);
        }
        if let Some(n) = reg("input_int_register_") {
            return Value::Int32(self.inputs_int[n]);
        }
        if let Some(n) = reg("input_double_register_") {
            return Value::Double(self.inputs_double[n]);
        }
        match name {
            "timestamp" => Value::Double(now.saturating_duration_since(self.t0).as_secs_f64()),
            "actual_TCP_pose" | "target_TCP_pose" => {
                Value::Vector6d(pose_vector_from_isometry(&self.pose))
            }
            "robot_mode" => Value::Int32(self.robot_mode),
            "safety_mode" | "safety_status" => Value::Int32(self.safety_mode),
            "runtime_state" => Value::Uint32(self.runtime_state),
            "speed_scaling" | "target_speed_fraction" => Value::Double(1.0),
            "joint_mode" => Value::Vector6Int32([253; 6]),
            _ => Value::zero(t),
        }
    }

    fn write_inputs(&mut self, recipe: &Recipe, values: &[Value]) {
        for (name, v) in recipe.names.iter().zip(values) {
            let reg = |prefix: &str| {
                name.strip_prefix(prefix)
                    .and_then(|n| n.parse::<usize>().ok())
                    .filter(|&n| n < 48)
            };
            match (reg("input_int_register_"), reg("input_double_register_"), v) {
                (Some(n), _, Value::Int32(x)) => self.inputs_int[n] = *x,
                (_, Some(n), Value::Double(x)) => self.inputs_double[n] = *x,
                _ => {}
            }
        }
    }
}

fn lock(m: &Mutex<Robot>) -> MutexGuard<'_, Robot> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The fake's servers: RTDE and secondary interface, each on its own listener thread.
#[derive(Debug)]
pub struct FakeUr {
    robot: Arc<Mutex<Robot>>,
    stop: Arc<AtomicBool>,
    rtde_addr: SocketAddr,
    script_addr: SocketAddr,
    threads: Vec<JoinHandle<()>>,
}

impl FakeUr {
    /// Binds both listeners (port 0 picks a free port) and serves until dropped.
    pub fn spawn(rtde: SocketAddr, script: SocketAddr, config: FakeUrConfig) -> io::Result<Self> {
        let rtde_listener = TcpListener::bind(rtde)?;
        let script_listener = TcpListener::bind(script)?;
        let rtde_addr = rtde_listener.local_addr()?;
        let script_addr = script_listener.local_addr()?;
        let robot = Arc::new(Mutex::new(Robot::new(config, Instant::now())));
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        {
            let robot = Arc::clone(&robot);
            let stop = Arc::clone(&stop);
            threads.push(std::thread::spawn(move || {
                accept_loop(&rtde_listener, &stop, |s, id| {
                    let robot = Arc::clone(&robot);
                    let stop = Arc::clone(&stop);
                    std::thread::spawn(move || {
                        if let Err(e) = serve_rtde(s, &robot, &stop, id) {
                            debug!("fake UR: RTDE connection {id} ended: {e}");
                        }
                    });
                });
            }));
        }
        {
            let robot = Arc::clone(&robot);
            let stop = Arc::clone(&stop);
            threads.push(std::thread::spawn(move || {
                accept_loop(&script_listener, &stop, |s, _| {
                    let robot = Arc::clone(&robot);
                    std::thread::spawn(move || serve_script(s, &robot));
                });
            }));
        }
        info!(%rtde_addr, %script_addr, "fake UR controller listening");
        Ok(Self {
            robot,
            stop,
            rtde_addr,
            script_addr,
            threads,
        })
    }

    /// Both on 127.0.0.1 with free ports.
    pub fn spawn_local(config: FakeUrConfig) -> io::Result<Self> {
        let any = SocketAddr::from(([127, 0, 0, 1], 0));
        Self::spawn(any, any, config)
    }

    pub fn rtde_addr(&self) -> SocketAddr {
        self.rtde_addr
    }

    pub fn script_addr(&self) -> SocketAddr {
        self.script_addr
    }

    /// The UR driver's settings for this fake: its address and ports, every other key at its
    /// default.
    pub fn driver_config(&self) -> UrDriverConfig {
        UrDriverConfig {
            rtde_port: self.rtde_addr.port(),
            script_port: self.script_addr.port(),
            ..UrDriverConfig::with_address(self.rtde_addr.ip().to_string())
        }
    }

    /// Runs `f` on the robot at `Instant::now()`.
    pub fn with_robot<R>(&self, f: impl FnOnce(&mut Robot, Instant) -> R) -> R {
        f(&mut lock(&self.robot), Instant::now())
    }

    /// Stops serving (open connections end within a few ms).
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            t.join().ok();
        }
    }

    /// Serves until `stop` is set (for the binary).
    pub fn wait(&mut self, stop: &AtomicBool) {
        while !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(50));
        }
        self.stop();
    }
}

impl Drop for FakeUr {
    fn drop(&mut self) {
        self.stop();
    }
}

fn accept_loop(l: &TcpListener, stop: &AtomicBool, mut on: impl FnMut(TcpStream, u64)) {
    static NEXT: AtomicU64 = AtomicU64::new(1);
    if l.set_nonblocking(true).is_err() {
        return;
    }
    while !stop.load(Ordering::Relaxed) {
        match l.accept() {
            Ok((s, peer)) => {
                let id = NEXT.fetch_add(1, Ordering::Relaxed);
                debug!(%peer, id, "fake UR: connection");
                if s.set_nonblocking(false).is_ok() {
                    on(s, id);
                }
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(e) => {
                warn!("fake UR: accept: {e}");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

fn serve_script(mut s: TcpStream, robot: &Mutex<Robot>) {
    s.set_read_timeout(Some(Duration::from_secs(2))).ok();
    let mut text = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => text.extend_from_slice(&buf[..n]),
        }
        // A program is complete with its closing top-level `end`.
        if text.ends_with(b"\nend\n") {
            break;
        }
    }
    let text = String::from_utf8_lossy(&text);
    lock(robot).on_script(&text, Instant::now());
}

fn send(s: &mut TcpStream, kind: u8, payload: Vec<u8>) -> io::Result<()> {
    let bytes = Message::new(kind, payload)
        .encode()
        .map_err(|e| io::Error::new(ErrorKind::InvalidData, e.to_string()))?;
    s.write_all(&bytes)
}

struct Session {
    output: Option<Recipe>,
    period: Duration,
    input: Option<Recipe>,
    streaming: bool,
    next_recipe: u8,
    sent: u32,
    fault_done: bool,
    frozen_timestamp: Option<f64>,
    /// Input packages not yet in the registers ([`FakeUrConfig::input_delay`]): when each is
    /// due, in arrival order.
    delayed: std::collections::VecDeque<(Instant, Vec<Value>)>,
}

fn serve_rtde(
    mut s: TcpStream,
    robot: &Mutex<Robot>,
    stop: &AtomicBool,
    conn: u64,
) -> io::Result<()> {
    s.set_nodelay(true).ok();
    let r = serve_rtde_inner(&mut s, robot, stop, conn);
    // Its inputs are free again.
    lock(robot).input_owner.retain(|_, c| *c != conn);
    r
}

fn serve_rtde_inner(
    s: &mut TcpStream,
    robot: &Mutex<Robot>,
    stop: &AtomicBool,
    conn: u64,
) -> io::Result<()> {
    let mut d = Deframer::default();
    let mut buf = [0u8; 4096];
    let mut session = Session {
        output: None,
        period: Duration::from_millis(8),
        input: None,
        streaming: false,
        next_recipe: 1,
        sent: 0,
        fault_done: false,
        frozen_timestamp: None,
        delayed: std::collections::VecDeque::new(),
    };
    let mut next_send = Instant::now();
    let mut values = Vec::new();
    let wire_fault = lock(robot).config.wire_fault;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        while let (Some((due, _)), Some(r)) = (session.delayed.front(), &session.input)
            && *due <= now
        {
            if let Some((_, v)) = session.delayed.pop_front() {
                let mut rb = lock(robot);
                rb.write_inputs(r, &v);
                rb.advance(now);
            }
        }
        if session.streaming && now >= next_send {
            if let (Some((after, fault)), false) = (wire_fault, session.fault_done)
                && session.sent >= after
            {
                session.fault_done = true;
                warn!(conn, ?fault, "fake UR: wire fault");
                match fault {
                    WireFault::Drop => {
                        s.shutdown(Shutdown::Both).ok();
                        return Ok(());
                    }
                    WireFault::Late(d) => std::thread::sleep(d),
                    WireFault::Garbage => s.write_all(&[0, 1, 0xff, 0xfe, 0x00, 0x42])?,
                    WireFault::Truncated => {
                        if let Some(r) = &session.output {
                            let mut p = vec![r.id];
                            p.resize(r.data_len().saturating_sub(8).max(1), 0);
                            send(s, kind::DATA_PACKAGE, p)?;
                        }
                    }
                    WireFault::FrozenTimestamp => {
                        let t = lock(robot).t0.elapsed().as_secs_f64();
                        session.frozen_timestamp = Some(t);
                    }
                }
            }
            if let Some(r) = &session.output {
                let now = Instant::now();
                let mut rb = lock(robot);
                rb.advance(now);
                values.clear();
                values.extend(r.names.iter().zip(&r.types).map(|(n, t)| {
                    match (n.as_str(), session.frozen_timestamp) {
                        ("timestamp", Some(ts)) => Value::Double(ts),
                        _ => rb.value(n, *t, now),
                    }
                }));
                drop(rb);
                let m = r
                    .encode(&values)
                    .map_err(|e| io::Error::new(ErrorKind::InvalidData, e.to_string()))?;
                let bytes = m
                    .encode()
                    .map_err(|e| io::Error::new(ErrorKind::InvalidData, e.to_string()))?;
                s.write_all(&bytes)?;
                session.sent += 1;
            }
            next_send += session.period;
            // Behind by more than a period (a late stretch): start again from now.
            if next_send + session.period < Instant::now() {
                next_send = Instant::now() + session.period;
            }
        }
        let wait = if session.streaming {
            next_send
                .saturating_duration_since(Instant::now())
                .max(Duration::from_micros(200))
        } else {
            Duration::from_millis(5)
        };
        s.set_read_timeout(Some(wait.min(Duration::from_millis(5))))?;
        match s.read(&mut buf) {
            Ok(0) => return Ok(()),
            Ok(n) => d.push(&buf[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(e) => return Err(e),
        }
        loop {
            let m = match d.next_message() {
                Ok(Some(m)) => m,
                Ok(None) => break,
                Err(e) => {
                    // A controller drops a client whose stream it cannot parse.
                    warn!(conn, "fake UR: {e}; closing");
                    return Ok(());
                }
            };
            handle(s, &m, robot, &mut session, conn, &mut next_send)?;
        }
    }
    Ok(())
}

fn handle(
    s: &mut TcpStream,
    m: &Message,
    robot: &Mutex<Robot>,
    session: &mut Session,
    conn: u64,
    next_send: &mut Instant,
) -> io::Result<()> {
    let p = &m.payload;
    match m.kind {
        kind::REQUEST_PROTOCOL_VERSION => {
            let asked = (p.len() == 2).then(|| u16::from_be_bytes([p[0], p[1]]));
            let ok = lock(robot).config.accept_protocol && asked == Some(PROTOCOL_VERSION);
            send(s, m.kind, vec![u8::from(ok)])
        }
        kind::GET_URCONTROL_VERSION => {
            let v = lock(robot).config.controller_version;
            send(s, m.kind, v.iter().flat_map(|x| x.to_be_bytes()).collect())
        }
        kind::CONTROL_PACKAGE_SETUP_OUTPUTS => {
            if p.len() < 8 {
                return send(s, m.kind, b"\x00".to_vec());
            }
            let mut f = [0u8; 8];
            f.copy_from_slice(&p[..8]);
            let freq = f64::from_be_bytes(f);
            let text = String::from_utf8_lossy(&p[8..]).into_owned();
            let names = split_names(&text);
            let missing = lock(robot).config.missing_variables.clone();
            let types: Vec<Option<VarType>> = names
                .iter()
                .map(|n| output_type(n).filter(|_| !missing.iter().any(|m| m == n)))
                .collect();
            let listed: Vec<&str> = types
                .iter()
                .map(|t| t.map_or("NOT_FOUND", VarType::name))
                .collect();
            let ok = types.iter().all(Option::is_some)
                && !names.is_empty()
                && freq.is_finite()
                && (1.0..=500.0).contains(&freq);
            let id = if ok { session.next_recipe } else { 0 };
            if ok {
                session.next_recipe = session.next_recipe.wrapping_add(1).max(1);
                session.output = Some(Recipe {
                    id,
                    names: names.iter().map(|n| (*n).to_owned()).collect(),
                    types: types.into_iter().flatten().collect(),
                });
                session.period = Duration::from_secs_f64(1.0 / freq);
            }
            let mut reply = vec![id];
            reply.extend_from_slice(listed.join(",").as_bytes());
            send(s, m.kind, reply)
        }
        kind::CONTROL_PACKAGE_SETUP_INPUTS => {
            let text = String::from_utf8_lossy(p).into_owned();
            let names = split_names(&text);
            let mut rb = lock(robot);
            let listed: Vec<&str> = names
                .iter()
                .map(|n| match input_type(n) {
                    None => "NOT_FOUND",
                    Some(_) if rb.config.missing_variables.iter().any(|m| m == n) => "NOT_FOUND",
                    Some(_) if rb.input_owner.get(*n).is_some_and(|c| *c != conn) => "IN_USE",
                    Some(t) => t.name(),
                })
                .collect();
            let ok = !names.is_empty() && listed.iter().all(|t| VarType::from_name(t).is_some());
            let id = if ok { session.next_recipe } else { 0 };
            if ok {
                session.next_recipe = session.next_recipe.wrapping_add(1).max(1);
                for n in &names {
                    rb.input_owner.insert((*n).to_owned(), conn);
                }
                session.input = Some(Recipe {
                    id,
                    names: names.iter().map(|n| (*n).to_owned()).collect(),
                    types: listed
                        .iter()
                        .filter_map(|t| VarType::from_name(t))
                        .collect(),
                });
            }
            drop(rb);
            let mut reply = vec![id];
            reply.extend_from_slice(listed.join(",").as_bytes());
            send(s, m.kind, reply)
        }
        kind::CONTROL_PACKAGE_START => {
            let ok = session.output.is_some() || session.input.is_some();
            session.streaming = ok;
            *next_send = Instant::now();
            send(s, m.kind, vec![u8::from(ok)])
        }
        kind::CONTROL_PACKAGE_PAUSE => {
            session.streaming = false;
            send(s, m.kind, vec![1])
        }
        kind::DATA_PACKAGE => {
            let mut values = Vec::new();
            match &session.input {
                Some(r) if r.decode_into(p, &mut values).is_ok() => {
                    let mut rb = lock(robot);
                    let delay = rb.config.input_delay;
                    if delay.is_zero() {
                        rb.write_inputs(r, &values);
                        rb.advance(Instant::now());
                    } else {
                        session.delayed.push_back((Instant::now() + delay, values));
                    }
                    Ok(())
                }
                _ => send(
                    s,
                    kind::TEXT_MESSAGE,
                    text_message_payload("data package for no input recipe", "RTDE", 2),
                ),
            }
        }
        kind::TEXT_MESSAGE => Ok(()),
        other => {
            debug!(conn, kind = other, "fake UR: unknown message type");
            Ok(())
        }
    }
}
