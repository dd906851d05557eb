//! [`RtdeClient`]: a blocking RTDE v2 client over `std::net::TcpStream`, and
//! [`send_script`] for the secondary interface.
//!
//! The handshake is the controller's order: protocol version, controller version, output
//! recipe, input recipe, start. After the start the controller streams data packages at the
//! recipe's frequency; [`RtdeClient::poll`] reads whatever has arrived without blocking and keeps
//! the newest.

use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use tracing::{info, warn};

use super::error::RtdeError;
use super::rtde::{
    Deframer, Message, PROTOCOL_VERSION, Recipe, Value, kind, parse_setup_reply,
    parse_text_message, setup_outputs_payload,
};

fn io_error(what: &'static str, addr: SocketAddr) -> impl FnOnce(std::io::Error) -> RtdeError {
    move |e| RtdeError::Io {
        what,
        addr: addr.to_string(),
        reason: e.to_string(),
    }
}

/// One RTDE session with a controller.
#[derive(Debug)]
pub struct RtdeClient {
    stream: TcpStream,
    addr: SocketAddr,
    deframer: Deframer,
    timeout: Duration,
    output: Option<Recipe>,
    input: Option<Recipe>,
    buf: Box<[u8; 8192]>,
    /// Text messages the controller sent (the last few, for errors).
    texts: Vec<String>,
    packages: u64,
    /// The input message being written (reused: no allocation per command).
    out: Vec<u8>,
}

impl RtdeClient {
    /// Connects (within `timeout`); every later request waits `timeout` for its reply.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self, RtdeError> {
        let stream = TcpStream::connect_timeout(&addr, timeout)
            .map_err(io_error("connecting to RTDE", addr))?;
        stream
            .set_nodelay(true)
            .map_err(io_error("RTDE socket", addr))?;
        Ok(Self {
            stream,
            addr,
            // Room for a read (8 KiB) beside a partial message (< 64 KiB): it never grows.
            deframer: Deframer::with_capacity(80 * 1024),
            timeout,
            output: None,
            input: None,
            buf: Box::new([0; 8192]),
            texts: Vec::new(),
            packages: 0,
            out: Vec::with_capacity(512),
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Data packages read so far.
    pub fn packages(&self) -> u64 {
        self.packages
    }

    pub fn output_recipe(&self) -> Option<&Recipe> {
        self.output.as_ref()
    }

    fn send(&mut self, m: &Message) -> Result<(), RtdeError> {
        let bytes = m.encode()?;
        self.stream
            .write_all(&bytes)
            .map_err(io_error("writing to RTDE", self.addr))
    }

    /// Reads more bytes into the deframer; `Ok(false)` if none were available (non-blocking)
    /// or the read timed out (blocking).
    fn fill(&mut self) -> Result<bool, RtdeError> {
        match self.stream.read(&mut self.buf[..]) {
            Ok(0) => Err(RtdeError::Closed("RTDE")),
            Ok(n) => {
                self.deframer.push(&self.buf[..n]);
                Ok(true)
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => Ok(false),
            Err(e) if e.kind() == ErrorKind::Interrupted => Ok(true),
            Err(e) => Err(io_error("reading from RTDE", self.addr)(e)),
        }
    }

    fn note_text(&mut self, m: &Message) {
        let t = parse_text_message(&m.payload);
        warn!(controller = %self.addr, text = %t, "RTDE text message");
        if self.texts.len() == 8 {
            self.texts.remove(0);
        }
        self.texts.push(t);
    }

    /// Sends `kind` and waits for the reply of the same type (text messages are logged, data
    /// packages of a running synchronisation skipped).
    fn request(
        &mut self,
        kind: u8,
        payload: Vec<u8>,
        what: &'static str,
    ) -> Result<Vec<u8>, RtdeError> {
        self.send(&Message::new(kind, payload))?;
        let deadline = Instant::now() + self.timeout;
        self.stream
            .set_nonblocking(false)
            .map_err(io_error("RTDE socket", self.addr))?;
        loop {
            while let Some(m) = self.deframer.next_message()? {
                if m.kind == kind {
                    return Ok(m.payload);
                }
                match m.kind {
                    kind::TEXT_MESSAGE => self.note_text(&m),
                    kind::DATA_PACKAGE => {}
                    other => {
                        return Err(RtdeError::UnexpectedMessage {
                            found: char::from(other),
                            expected: char::from(kind),
                        });
                    }
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(RtdeError::Timeout {
                    what,
                    timeout: self.timeout,
                });
            }
            self.stream
                .set_read_timeout(Some(deadline - now))
                .map_err(io_error("RTDE socket", self.addr))?;
            self.fill()?;
        }
    }

    /// REQUEST_PROTOCOL_VERSION 2; refused → [`RtdeError::VersionRefused`].
    pub fn negotiate_protocol_version(&mut self) -> Result<(), RtdeError> {
        let p = self.request(
            kind::REQUEST_PROTOCOL_VERSION,
            PROTOCOL_VERSION.to_be_bytes().to_vec(),
            "protocol version reply",
        )?;
        match p.as_slice() {
            [1] => Ok(()),
            [0] => Err(RtdeError::VersionRefused(PROTOCOL_VERSION)),
            _ => Err(RtdeError::Truncated {
                what: "protocol version reply",
                len: p.len(),
                expected: 1,
            }),
        }
    }

    /// GET_URCONTROL_VERSION: major, minor, bugfix, build.
    pub fn controller_version(&mut self) -> Result<[u32; 4], RtdeError> {
        let p = self.request(
            kind::GET_URCONTROL_VERSION,
            Vec::new(),
            "controller version reply",
        )?;
        if p.len() != 16 {
            return Err(RtdeError::Truncated {
                what: "controller version reply",
                len: p.len(),
                expected: 16,
            });
        }
        Ok(std::array::from_fn(|i| {
            u32::from_be_bytes([p[4 * i], p[4 * i + 1], p[4 * i + 2], p[4 * i + 3]])
        }))
    }

    /// CONTROL_PACKAGE_SETUP_OUTPUTS at `frequency_hz`; a `NOT_FOUND` variable is an error
    /// naming it.
    pub fn setup_outputs(
        &mut self,
        names: &[&str],
        frequency_hz: f64,
    ) -> Result<Recipe, RtdeError> {
        let p = self.request(
            kind::CONTROL_PACKAGE_SETUP_OUTPUTS,
            setup_outputs_payload(frequency_hz, names),
            "output recipe reply",
        )?;
        let r = parse_setup_reply(&p, names, "output recipe")?;
        self.output = Some(r.clone());
        Ok(r)
    }

    /// CONTROL_PACKAGE_SETUP_INPUTS; `NOT_FOUND` or `IN_USE` (another client writes it) is an
    /// error naming the variable.
    pub fn setup_inputs(&mut self, names: &[&str]) -> Result<Recipe, RtdeError> {
        let p = self.request(
            kind::CONTROL_PACKAGE_SETUP_INPUTS,
            names.join(",").into_bytes(),
            "input recipe reply",
        )?;
        let r = parse_setup_reply(&p, names, "input recipe")?;
        self.input = Some(r.clone());
        Ok(r)
    }

    /// CONTROL_PACKAGE_START.
    pub fn start(&mut self) -> Result<(), RtdeError> {
        let p = self.request(kind::CONTROL_PACKAGE_START, Vec::new(), "start reply")?;
        if p.as_slice() == [1] {
            info!(controller = %self.addr, "RTDE synchronisation started");
            Ok(())
        } else {
            Err(RtdeError::StartRefused("start"))
        }
    }

    /// CONTROL_PACKAGE_PAUSE.
    pub fn pause(&mut self) -> Result<(), RtdeError> {
        let p = self.request(kind::CONTROL_PACKAGE_PAUSE, Vec::new(), "pause reply")?;
        if p.as_slice() == [1] {
            Ok(())
        } else {
            Err(RtdeError::StartRefused("pause"))
        }
    }

    /// Writes the input recipe's `values`.
    pub fn send_inputs(&mut self, values: &[Value]) -> Result<(), RtdeError> {
        let recipe = self.input.as_ref().ok_or(RtdeError::RecipeMismatch)?;
        recipe.encode_message_into(values, &mut self.out)?;
        self.stream
            .write_all(&self.out)
            .map_err(io_error("writing to RTDE", self.addr))
    }

    /// Reads what has arrived without blocking; the newest data package's values go to `out`.
    /// Returns how many data packages were read (0: `out` untouched). Any malformed message,
    /// a package of another recipe, or an unexpected message type is an error.
    pub fn poll(&mut self, out: &mut Vec<Value>) -> Result<usize, RtdeError> {
        self.stream
            .set_nonblocking(true)
            .map_err(io_error("RTDE socket", self.addr))?;
        let r = self.take_packages(out);
        self.stream
            .set_nonblocking(false)
            .map_err(io_error("RTDE socket", self.addr))?;
        r
    }

    /// Waits up to `timeout` for at least one data package (the newest goes to `out`).
    pub fn wait_package(
        &mut self,
        out: &mut Vec<Value>,
        timeout: Duration,
    ) -> Result<(), RtdeError> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.poll(out)? > 0 {
                return Ok(());
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(RtdeError::Timeout {
                    what: "RTDE data package",
                    timeout,
                });
            }
            self.stream
                .set_read_timeout(Some((deadline - now).min(Duration::from_millis(5))))
                .map_err(io_error("RTDE socket", self.addr))?;
            self.fill()?;
        }
    }

    fn take_packages(&mut self, out: &mut Vec<Value>) -> Result<usize, RtdeError> {
        let mut n = 0;
        loop {
            while let Some((k, payload)) = self.deframer.next_frame()? {
                match k {
                    kind::DATA_PACKAGE => {
                        let recipe = self.output.as_ref().ok_or(RtdeError::UnknownRecipe(
                            payload.first().copied().unwrap_or(0),
                        ))?;
                        recipe.decode_into(payload, out)?;
                        n += 1;
                        self.packages += 1;
                    }
                    kind::TEXT_MESSAGE => {
                        let m = Message::new(k, payload.to_vec());
                        self.note_text(&m);
                    }
                    other => {
                        return Err(RtdeError::UnexpectedMessage {
                            found: char::from(other),
                            expected: char::from(kind::DATA_PACKAGE),
                        });
                    }
                }
            }
            if !self.fill()? {
                return Ok(n);
            }
        }
    }

    /// The controller's last text messages.
    pub fn texts(&self) -> &[String] {
        &self.texts
    }
}

/// Sends `program` to the secondary interface at `addr` and closes the connection (the
/// controller compiles and starts a program once its closing `end` has arrived).
pub fn send_script(addr: SocketAddr, program: &str, timeout: Duration) -> Result<(), RtdeError> {
    let mut s = TcpStream::connect_timeout(&addr, timeout)
        .map_err(io_error("connecting to the secondary interface", addr))?;
    s.set_write_timeout(Some(timeout))
        .map_err(io_error("secondary interface socket", addr))?;
    s.write_all(program.as_bytes())
        .map_err(io_error("sending the URScript program", addr))?;
    s.flush()
        .map_err(io_error("sending the URScript program", addr))?;
    s.shutdown(Shutdown::Write).ok();
    Ok(())
}
