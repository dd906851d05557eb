//! `vs-robot reset`: a person's request to unlatch the robot's fault (docs/SAFETY.md). It is
//! sent to the running daemon as a `ResetRequest` on `vservo/robot_reset`; the daemon answers
//! in its RobotState (`fault_latched`). With no daemon answering, the latch file is removed:
//! the next start activates the robot.

use std::time::{Duration, Instant};

use ipc_types::ipc::{self, IpcError, IpcSettings, Receiver, Sender, monotonic_ns};
use ipc_types::{ResetRequest, RobotState, services};

use crate::latch::LatchFile;

/// What came of a reset request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// The running robot reports no latched fault (any more).
    Unlatched,
    /// The running robot is still latched: it refused the reset (its log says why).
    StillLatched,
    /// No robot answered; the latch file (this path) was removed.
    RemovedFile(String),
    /// No robot answered, and nothing was latched on disk.
    NothingLatched,
}

impl Outcome {
    /// Whether the robot is (or will start) unlatched.
    pub fn unlatched(&self) -> bool {
        !matches!(self, Self::StillLatched)
    }
}

impl std::fmt::Display for Outcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Unlatched => f.write_str("the robot is not latched"),
            Self::StillLatched => f.write_str(
                "the robot is still latched: the reset was refused (its log says why: \
                 journalctl -u vservo-robot)",
            ),
            Self::RemovedFile(p) => write!(
                f,
                "no running vs-robot answered; removed the latch file {p} (the next start \
                 activates the robot)"
            ),
            Self::NothingLatched => {
                f.write_str("no running vs-robot answered, and no fault is latched")
            }
        }
    }
}

/// Why a reset request could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ResetError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("the latch file {path}: {source}")]
    File {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// Sends one reset request to the system `ipc` and waits up to `timeout` for the robot's
/// answer (a RobotState stamped after the request).
pub fn request(ipc: &IpcSettings, reason: &str, timeout: Duration) -> Result<Outcome, ResetError> {
    let node = ipc::open_node("vs-robot-reset", ipc)?;
    let states = Receiver::<RobotState>::open(&node, services::ROBOT_STATE)?;
    let requests = Sender::<ResetRequest>::open(&node, services::ROBOT_RESET)?;
    let mut req = ResetRequest {
        header: ipc_types::Header {
            seq: 1,
            stamp_ns: monotonic_ns(),
        },
        uid: rustix::process::getuid().as_raw(),
        pid: std::process::id(),
        ..ResetRequest::default()
    };
    req.set_reason(reason);
    requests.send(&req)?;
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        let mut answer = None;
        states.drain(|st| {
            if st.header.stamp_ns > req.header.stamp_ns {
                answer = Some(*st);
            }
        })?;
        if let Some(st) = answer {
            if st.fault_latched == 0 {
                return Ok(Outcome::Unlatched);
            }
            // The robot publishes on every change and on its state clock: give a reset that
            // is being tried (an HSES alarm reset takes round trips) half the time.
            if t0.elapsed() > timeout / 2 {
                return Ok(Outcome::StillLatched);
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // Nobody answered: no daemon of this system runs. A person asked: unlatch on disk.
    let latch = LatchFile::for_system(ipc);
    let file_error = |source| ResetError::File {
        path: latch.path().display().to_string(),
        source,
    };
    if latch.load().map_err(file_error)?.is_some() {
        latch.clear().map_err(file_error)?;
        return Ok(Outcome::RemovedFile(latch.path().display().to_string()));
    }
    Ok(Outcome::NothingLatched)
}
