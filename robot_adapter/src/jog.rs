//! Commissioning: move the camera by one given increment through any [`RobotDriver`].
//!
//! [`jog`] checks the camera increment against the robot's per-axis step limits before anything
//! is sent, converts it into the end-effector motion with the hand-eye matrix (eq 16), brings the
//! driver up (configure, activate), sends exactly one command, waits until the robot settles,
//! deactivates again and reports where the end effector started, where it ended and where eq 16
//! says it should have ended. `vs-robot jog` is the command-line front end (docs/HSES.md).

use std::fmt;
use std::time::{Duration, Instant};

use ipc_types::MotionState;
use ipc_types::ipc::monotonic_ns;
use nalgebra::{Isometry3, Vector3};
use servo::Increment;
use servo::handeye::HandEye;

use crate::driver::{DriverError, LIMIT_SLACK, Lifecycle, RobotDriver, StepLimits};
use std::sync::atomic::{AtomicBool, Ordering};

use crate::envelope::{Breach, Envelope};

/// One axis of a camera increment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    Tx,
    Ty,
    Tz,
    Rx,
    Ry,
    Rz,
}

impl Axis {
    pub const ALL: [Axis; 6] = [Axis::Tx, Axis::Ty, Axis::Tz, Axis::Rx, Axis::Ry, Axis::Rz];

    pub fn is_rotation(self) -> bool {
        matches!(self, Axis::Rx | Axis::Ry | Axis::Rz)
    }

    /// The command-line unit of this axis.
    pub fn unit(self) -> &'static str {
        if self.is_rotation() { "deg" } else { "mm" }
    }

    /// An SI value (m or rad) in this axis' command-line unit (mm or deg).
    pub fn to_cli_units(self, si: f64) -> f64 {
        if self.is_rotation() {
            si.to_degrees()
        } else {
            si * 1e3
        }
    }

    fn value(self, inc: &Increment) -> f64 {
        match self {
            Axis::Tx => inc.translation.x,
            Axis::Ty => inc.translation.y,
            Axis::Tz => inc.translation.z,
            Axis::Rx => inc.rotation.x,
            Axis::Ry => inc.rotation.y,
            Axis::Rz => inc.rotation.z,
        }
    }
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Axis::Tx => "TX",
            Axis::Ty => "TY",
            Axis::Tz => "TZ",
            Axis::Rx => "RX",
            Axis::Ry => "RY",
            Axis::Rz => "RZ",
        })
    }
}

/// Which step of the jog a driver error came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JogStage {
    Configure,
    Activate,
    ReadState,
    Command,
    Deactivate,
}

impl fmt::Display for JogStage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            JogStage::Configure => "configuring the driver",
            JogStage::Activate => "activating the driver",
            JogStage::ReadState => "reading the robot state",
            JogStage::Command => "commanding the motion",
            JogStage::Deactivate => "deactivating the driver",
        })
    }
}

/// Why a jog failed. Values are SI (m, rad); messages show mm and degrees.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JogError {
    #[error("camera increment {axis} is not finite ({value}); nothing was sent")]
    NonFinite { axis: Axis, value: f64 },
    #[error(
        "camera increment {axis} = {:.4} {} is beyond the per-step limit ±{:.4} {}; nothing was \
         sent",
        axis.to_cli_units(*value), axis.unit(), axis.to_cli_units(*limit), axis.unit()
    )]
    BeyondLimits { axis: Axis, value: f64, limit: f64 },
    #[error(
        "step limits must be finite and > 0 (translation {max_translation_m} m, rotation \
         {max_rotation_rad} rad); nothing was sent"
    )]
    InvalidLimits {
        max_translation_m: f64,
        max_rotation_rad: f64,
    },
    #[error("{stage}: {source}")]
    Driver {
        stage: JogStage,
        #[source]
        source: DriverError,
    },
    #[error("the robot is {0:?} before the jog; nothing was sent")]
    NotReady(MotionState),
    #[error("the flange motion breaks the robot's safety envelope ({}: {:?}); nothing was sent", .0.name(), .0)]
    Envelope(Breach),
    #[error("the robot reported {0:?} before the motion finished")]
    Stopped(MotionState),
    #[error("the robot did not settle within {0:?}")]
    SettleTimeout(Duration),
    #[error("interrupted (SIGINT/SIGTERM) while the robot moved: hold sent")]
    Interrupted,
}

impl JogError {
    /// The increment or limits were refused before the driver was touched, or the controller
    /// refused the driver's setup (a protocol version, a recipe, a mode a person must change):
    /// nothing was sent to the arm and running again cannot help (`vs-robot jog` exits with
    /// code 2 for these).
    pub fn is_input_error(&self) -> bool {
        matches!(
            self,
            JogError::NonFinite { .. }
                | JogError::BeyondLimits { .. }
                | JogError::InvalidLimits { .. }
                | JogError::Envelope(_)
                | JogError::Driver {
                    stage: JogStage::Configure,
                    source: DriverError::Refused(_),
                }
        )
    }

    fn driver(stage: JogStage) -> impl FnOnce(DriverError) -> JogError {
        move |source| JogError::Driver { stage, source }
    }
}

/// Waiting for the motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JogOptions {
    /// Longest wait from the command until the robot reports `Settled`.
    pub settle_timeout: Duration,
    /// Period of `read_state` while waiting.
    pub poll_interval: Duration,
}

impl Default for JogOptions {
    fn default() -> Self {
        Self {
            settle_timeout: Duration::from_mins(1),
            poll_interval: Duration::from_millis(10),
        }
    }
}

/// What a jog did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JogReport {
    pub driver: &'static str,
    pub camera_increment: Increment,
    /// The end-effector motion sent (eq 16), in the end-effector frame.
    pub end_effector_motion: Isometry3<f64>,
    /// End-effector pose in the base frame before and after the motion.
    pub start_pose: Isometry3<f64>,
    pub end_pose: Isometry3<f64>,
    /// `start_pose · end_effector_motion`.
    pub expected_end_pose: Isometry3<f64>,
    /// Distance between `end_pose` and `expected_end_pose`.
    pub translation_error_m: f64,
    pub rotation_error_rad: f64,
    /// The driver's `settled_ns` at the end.
    pub settled_ns: u64,
    /// From the command until settled was seen.
    pub motion_time: Duration,
}

/// `translation [x, y, z] mm, rpy [r, p, y] deg` (R = Rz(yaw)·Ry(pitch)·Rx(roll)).
struct PoseMmDeg<'a>(&'a Isometry3<f64>);

impl fmt::Display for PoseMmDeg<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = self.0.translation.vector * 1e3;
        let (r, p, y) = self.0.rotation.euler_angles();
        write!(
            f,
            "translation [{:.3}, {:.3}, {:.3}] mm, rpy [{:.4}, {:.4}, {:.4}] deg",
            t.x,
            t.y,
            t.z,
            r.to_degrees(),
            p.to_degrees(),
            y.to_degrees()
        )
    }
}

/// The report `vs-robot jog` prints on stdout, one line each (docs/HSES.md, "Commissioning
/// with jog").
impl fmt::Display for JogReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = self.camera_increment.translation * 1e3;
        let w = self.camera_increment.rotation.map(f64::to_degrees);
        writeln!(f, "driver: {}", self.driver)?;
        writeln!(
            f,
            "camera increment: [{:.3}, {:.3}, {:.3}] mm, rotation vector [{:.4}, {:.4}, {:.4}] deg",
            t.x, t.y, t.z, w.x, w.y, w.z
        )?;
        writeln!(
            f,
            "end-effector motion (eq 16): {}",
            PoseMmDeg(&self.end_effector_motion)
        )?;
        writeln!(f, "start pose:    {}", PoseMmDeg(&self.start_pose))?;
        writeln!(f, "end pose:      {}", PoseMmDeg(&self.end_pose))?;
        writeln!(f, "expected pose: {}", PoseMmDeg(&self.expected_end_pose))?;
        writeln!(
            f,
            "end - expected: {:.4} mm, {:.5} deg; motion time {:.3} s",
            self.translation_error_m * 1e3,
            self.rotation_error_rad.to_degrees(),
            self.motion_time.as_secs_f64()
        )
    }
}

/// `[TX, TY, TZ, RX, RY, RZ]` in mm and degrees (the rotation a rotation vector) → an
/// [`Increment`] in m and rad. Values are not checked here ([`jog`] does).
pub fn parse_camera_increment_mm_deg(v: [f64; 6]) -> Increment {
    let [tx, ty, tz, rx, ry, rz] = v;
    Increment::new(
        Vector3::new(tx, ty, tz) * 1e-3,
        Vector3::new(rx.to_radians(), ry.to_radians(), rz.to_radians()),
    )
}

/// The checks [`jog`] applies before sending anything: every axis finite and within the per-axis
/// limit (with the same 1e-9 relative slack as the command gate).
pub fn check_camera_increment(inc: &Increment, limits: &StepLimits) -> Result<(), JogError> {
    let ok = |l: f64| l.is_finite() && l > 0.0;
    if !ok(limits.max_translation_m) || !ok(limits.max_rotation_rad) {
        return Err(JogError::InvalidLimits {
            max_translation_m: limits.max_translation_m,
            max_rotation_rad: limits.max_rotation_rad,
        });
    }
    if let Some(axis) = Axis::ALL.into_iter().find(|a| !a.value(inc).is_finite()) {
        return Err(JogError::NonFinite {
            axis,
            value: axis.value(inc),
        });
    }
    for axis in Axis::ALL {
        let limit = if axis.is_rotation() {
            limits.max_rotation_rad
        } else {
            limits.max_translation_m
        };
        let value = axis.value(inc);
        if value.abs() > limit * LIMIT_SLACK {
            return Err(JogError::BeyondLimits { axis, value, limit });
        }
    }
    Ok(())
}

/// [`jog_with`] with the default [`JogOptions`].
pub fn jog(
    driver: &mut dyn RobotDriver,
    hand_eye: &HandEye,
    camera_increment: &Increment,
    limits: &StepLimits,
) -> Result<JogReport, JogError> {
    jog_with(
        driver,
        hand_eye,
        camera_increment,
        limits,
        &JogOptions::default(),
    )
}

/// Moves the camera by `camera_increment` (in the current camera frame) with one driver command.
///
/// The driver is configured and activated if it is not yet; a driver this function activated is
/// deactivated again at the end, also after an error (the first error is returned).
pub fn jog_with(
    driver: &mut dyn RobotDriver,
    hand_eye: &HandEye,
    camera_increment: &Increment,
    limits: &StepLimits,
    options: &JogOptions,
) -> Result<JogReport, JogError> {
    jog_checked(driver, hand_eye, camera_increment, limits, None, options)
}

/// [`jog_with`], and the flange motion judged against the robot's `[safety]` envelope from the
/// pose read right before the command (`vs-robot jog` uses this): beyond it, nothing is sent.
///
/// `stop` is polled while the robot moves (set it from SIGINT/SIGTERM): once set, the robot is
/// told to hold and the jog ends with [`JogError::Interrupted`].
pub fn jog_in_envelope(
    driver: &mut dyn RobotDriver,
    hand_eye: &HandEye,
    camera_increment: &Increment,
    limits: &StepLimits,
    envelope: &Envelope,
    options: &JogOptions,
    stop: &AtomicBool,
) -> Result<JogReport, JogError> {
    jog_checked(
        driver,
        hand_eye,
        camera_increment,
        limits,
        Some((envelope, stop)),
        options,
    )
}

fn jog_checked(
    driver: &mut dyn RobotDriver,
    hand_eye: &HandEye,
    camera_increment: &Increment,
    limits: &StepLimits,
    checked: Option<(&Envelope, &AtomicBool)>,
    options: &JogOptions,
) -> Result<JogReport, JogError> {
    check_camera_increment(camera_increment, limits)?;
    let motion = hand_eye.end_effector_motion(camera_increment);
    if driver.lifecycle() == Lifecycle::Unconfigured {
        driver
            .configure()
            .map_err(JogError::driver(JogStage::Configure))?;
    }
    let activated = driver.lifecycle() == Lifecycle::Inactive;
    if activated {
        driver
            .activate()
            .map_err(JogError::driver(JogStage::Activate))?;
    }
    let result = move_once(driver, camera_increment, &motion, checked, options);
    if activated {
        let deactivated = driver
            .deactivate()
            .map_err(JogError::driver(JogStage::Deactivate));
        return result.and_then(|r| deactivated.map(|()| r));
    }
    result
}

fn move_once(
    driver: &mut dyn RobotDriver,
    camera_increment: &Increment,
    motion: &Isometry3<f64>,
    checked: Option<(&Envelope, &AtomicBool)>,
    options: &JogOptions,
) -> Result<JogReport, JogError> {
    let start = driver
        .read_state(monotonic_ns())
        .map_err(JogError::driver(JogStage::ReadState))?;
    if !matches!(start.motion, MotionState::Settled | MotionState::Holding) {
        return Err(JogError::NotReady(start.motion));
    }
    if let Some((e, _)) = checked {
        // One jog is its own session: the distance from start is the step itself.
        e.check(&start.pose, motion, &start.pose)
            .map_err(JogError::Envelope)?;
    }
    let t0 = Instant::now();
    driver
        .command(motion, monotonic_ns())
        .map_err(JogError::driver(JogStage::Command))?;
    let deadline = t0 + options.settle_timeout;
    let end = loop {
        let st = driver
            .read_state(monotonic_ns())
            .map_err(JogError::driver(JogStage::ReadState))?;
        match st.motion {
            MotionState::Settled => break st,
            MotionState::Moving => {}
            other => return Err(JogError::Stopped(other)),
        }
        if checked.is_some_and(|(_, stop)| stop.load(Ordering::Relaxed)) {
            driver
                .hold(monotonic_ns())
                .map_err(JogError::driver(JogStage::Command))?;
            return Err(JogError::Interrupted);
        }
        let now = Instant::now();
        if now >= deadline {
            return Err(JogError::SettleTimeout(options.settle_timeout));
        }
        std::thread::sleep(options.poll_interval.min(deadline - now));
    };
    let motion_time = t0.elapsed();
    let expected = start.pose * motion;
    Ok(JogReport {
        driver: driver.name(),
        camera_increment: *camera_increment,
        end_effector_motion: *motion,
        start_pose: start.pose,
        end_pose: end.pose,
        expected_end_pose: expected,
        translation_error_m: (end.pose.translation.vector - expected.translation.vector).norm(),
        rotation_error_rad: end.pose.rotation.angle_to(&expected.rotation),
        settled_ns: end.settled_ns,
        motion_time,
    })
}
