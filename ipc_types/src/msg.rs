//! Fixed-layout messages exchanged over shared memory.
//!
//! Every message is `#[repr(C)]`, `Copy`, holds no pointers, and states its fields with
//! [`crate::wire_layout!`], which gives it the iceoryx2 type name
//! `vservo::FeatureFrame.v1.<layout fingerprint>` ([`crate::layout`]): a daemon or peer built
//! against another layout fails to open the service instead of misreading bytes. The byte
//! layout of each message, and what a peer in another language must do: docs/INTERFACE.md.
//! Enumerations travel as `u8`
//! and are decoded with `from_u8`, never transmuted: a peer may write any byte.
//!
//! All stamps are CLOCK_MONOTONIC nanoseconds ([`crate::ipc::monotonic_ns`]), comparable across
//! processes on one machine. `session_ns` is the publisher's start stamp: a restarted publisher
//! begins a new, larger session, so its sequence numbers may restart without being mistaken
//! for a replay.
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment
#![allow(clippy::pub_underscore_fields)] // explicit wire padding, public for struct literals

use core::mem::{align_of, size_of};

use bytemuck::{Pod, Zeroable};

/// Largest number of feature points in a frame: the servo math's capacity, defined once in
/// `servo` (its static matrices are sized for it) and only re-exported here. That direction,
/// because `servo` must stay free of IPC (it cannot depend on this crate, whose iceoryx2 it
/// would pull in), while this crate may depend on the pure math; and a frame must never carry
/// more points than the law can take. A change there changes `FeatureFrame`'s layout: the size
/// assertions below then fail, and the type name's fingerprint changes with it.
pub use servo::MAX_POINTS;

/// Largest accepted `|x|` or `|y|` of a normalized point: 10 is a half field of view of 84°,
/// beyond any lens the detector is used with; larger values are hostile or corrupt.
pub const MAX_ABS_NORMALIZED: f64 = 10.0;
/// Largest accepted `|u|` or `|v|` of a pixel coordinate (a 1e6-pixel-wide sensor).
pub const MAX_ABS_PIXEL: f64 = 1.0e6;
/// Two valid points closer than this (normalized units, ≈ 0.002 px at f = 1900 px) are the
/// same point twice: the interaction matrix would be rank-deficient.
pub const MIN_POINT_SEPARATION: f64 = 1.0e-6;

/// Fastest a camera publishes frames: the top of vs-camera's `trigger.frame_rate_hz` and the
/// replay sources' `rate_hz` range. The controller bounds how far a frame's `header.seq` may
/// jump by it: a real camera numbers 1, 2, 3 … and the controller can only have missed the
/// frames published meanwhile, so a plausible frame numbered 2^64 − 1 is a forgery (it would
/// end the numbering of its camera session).
pub const MAX_FRAME_RATE_HZ: u64 = 1000;

/// The start of every message.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Pod, Zeroable)]
pub struct Header {
    /// Publication counter of the sender, starting at 1 (0 means "never sent").
    pub seq: u64,
    /// When the message was published (CLOCK_MONOTONIC, ns).
    pub stamp_ns: u64,
}

/// Defines a `#[repr(u8)]` enum with a total decoder from raw bytes.
macro_rules! wire_enum {
    ($(#[$m:meta])* $name:ident { $($(#[$vm:meta])* $var:ident = $val:expr),+ $(,)? }) => {
        $(#[$m])*
        #[repr(u8)]
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name { $($(#[$vm])* $var = $val),+ }

        impl $name {
            /// Decodes a wire byte; an unknown value is `None`, never undefined behaviour.
            pub const fn from_u8(v: u8) -> Option<Self> {
                match v { $($val => Some(Self::$var),)+ _ => None }
            }
            pub const fn as_u8(self) -> u8 { self as u8 }
            pub const fn name(self) -> &'static str {
                match self { $(Self::$var => stringify!($var),)+ }
            }
            /// Every variant's name and wire byte (for the generated interface files).
            pub const VARIANTS: &'static [(&'static str, u8)] = &[$((stringify!($var), $val)),+];
        }
    };
}

wire_enum!(
    /// What a frame's detector found. 0 is reserved so zeroed memory decodes to nothing.
    FrameStatus {
        /// Every point of the pattern was found.
        Ok = 1,
        /// The pattern was not found: no valid point.
        Lost = 2,
        /// Some points are valid, others are outside the image or undetected.
        Partial = 3,
    }
);

wire_enum!(
    /// The robot's motion state.
    MotionState {
        /// Executing a commanded motion.
        Moving = 1,
        /// The last accepted command finished; waiting for the next.
        Settled = 2,
        /// Stopped on purpose: a hold command, or the controller of the move fell silent.
        Holding = 3,
        /// The driver reported a fault; commands are refused.
        Fault = 4,
    }
);

wire_enum!(
    /// The controller's state machine.
    ControllerState {
        Idle = 1,
        DepthProbe = 2,
        Servoing = 3,
        Converged = 4,
        Holding = 5,
        Fault = 6,
    }
);

wire_enum!(
    /// How the controller commands the robot.
    ServoMode {
        /// Look-then-move: one command, wait until executed and settled, fresh frame, repeat.
        Step = 1,
        /// One command per frame; the robot executes the newest.
        Stream = 2,
    }
);

/// Camera → controller: one detected frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable)]
pub struct FeatureFrame {
    pub header: Header,
    /// The camera daemon's start stamp (see module docs).
    pub session_ns: u64,
    /// Counter of captured frames (a source may drop frames, so it can skip).
    pub frame_seq: u64,
    /// `header.seq` of the RobotState after which the image was captured (0: none known).
    pub robot_state_seq: u64,
    /// Exposure time stamp (CLOCK_MONOTONIC, ns).
    pub capture_ns: u64,
    /// When detection finished (CLOCK_MONOTONIC, ns).
    pub detect_ns: u64,
    /// When the frame was handed to IPC (CLOCK_MONOTONIC, ns).
    pub publish_ns: u64,
    /// Undistorted normalized coordinates `(x, y)` per point (eq 1 after eq 14 inverted).
    pub normalized: [[f64; 2]; MAX_POINTS],
    /// Measured (distorted) pixel coordinates `(u, v)` per point.
    pub pixels: [[f64; 2]; MAX_POINTS],
    /// 1 if point `i` was detected inside the image, else 0. Only the first `point_count`.
    pub valid: [u8; MAX_POINTS],
    /// Points in the pattern (valid or not), at most [`MAX_POINTS`].
    pub point_count: u8,
    /// A [`FrameStatus`] byte.
    pub status: u8,
    pub _pad: [u8; 6],
}

/// Controller → robot: one per-step camera increment.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable)]
pub struct PoseCommand {
    /// `header.seq` is the command sequence number.
    pub header: Header,
    /// The controller daemon's start stamp (see module docs).
    pub session_ns: u64,
    /// `frame_seq` of the FeatureFrame this command answers (0 for probe or hold).
    pub frame_seq: u64,
    /// The robot must not start this command after this time (CLOCK_MONOTONIC, ns).
    pub deadline_ns: u64,
    /// Camera-frame translation increment (m), in the current camera frame.
    pub translation_m: [f64; 3],
    /// Camera-frame rotation increment as a rotation vector (rad).
    pub rotation_rad: [f64; 3],
    /// Eq 11's `k` at the set gain.
    pub k: f64,
    /// The gain used (eq 12).
    pub lambda: f64,
    /// 1: stop where you are and ignore the increment.
    pub hold: u8,
    pub _pad: [u8; 7],
}

/// Robot → all: the robot's state.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable)]
pub struct RobotState {
    pub header: Header,
    /// The robot daemon's start stamp.
    pub session_ns: u64,
    /// End-effector position in the base frame (m).
    pub translation_m: [f64; 3],
    /// End-effector orientation in the base frame, unit quaternion `[x, y, z, w]`.
    pub rotation_xyzw: [f64; 4],
    /// `header.seq` of the last accepted (executing or executed) command; 0 before any.
    pub last_command_seq: u64,
    /// `session_ns` of the controller that sent that command.
    pub command_session_ns: u64,
    /// When the last motion finished (CLOCK_MONOTONIC, ns), 0 while moving.
    pub settled_ns: u64,
    /// Commands executed since start (holds included).
    pub executed: u32,
    /// Rejected: past their deadline.
    pub rejected_deadline: u32,
    /// Rejected: sequence number not after the last accepted one, or an older session.
    pub rejected_sequence: u32,
    /// Rejected: beyond the robot's own per-step limits.
    pub rejected_limit: u32,
    /// Rejected: non-finite values, a stamp or session from the future, or refused by the
    /// driver.
    pub rejected_invalid: u32,
    /// Rejected: older than the robot's `safety.max_command_age_ms` on arrival, or stamped
    /// before this robot session started.
    pub rejected_stale: u32,
    /// Rejected: the flange motion breaks the robot's safety envelope.
    pub rejected_envelope: u32,
    /// Rejected: a move while the robot's fault is latched (until `vs-robot reset`).
    pub rejected_faulted: u32,
    /// Audit, must stay 0: moves handed to the driver after the command's own deadline or
    /// `safety.max_command_age_ms` after its own stamp, as received (not the gate's values).
    pub executed_late: u32,
    /// Audit, must stay 0: moves whose command as received breaks the per-axis `[limits]`, or
    /// whose flange motion handed to the driver breaks the envelope's step bounds.
    pub executed_over_limit: u32,
    /// A [`MotionState`] byte.
    pub motion_state: u8,
    /// 1 while a fault is latched: the robot refuses every move and reports `Fault` until a
    /// person resets it (`vs-robot reset`); the latch survives a restart of vs-robot.
    pub fault_latched: u8,
    pub _pad: [u8; 6],
}

/// Operator → robot: reset a latched fault (`vs-robot reset`). Only a deliberate act of a
/// person sends it; the robot logs and counts it, and answers in its RobotState.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ResetRequest {
    pub header: Header,
    /// The requesting process's uid and pid (for the robot's log).
    pub uid: u32,
    pub pid: u32,
    /// Why, as the operator typed it (UTF-8, zero-padded).
    pub reason: [u8; 64],
}

/// Controller → all: what the controller is doing, after every step and periodically.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable)]
pub struct ControllerStatus {
    pub header: Header,
    pub session_ns: u64,
    /// Servo steps commanded so far (the probe excluded).
    pub step: u64,
    /// `frame_seq` of the frame the last step used.
    pub frame_seq: u64,
    /// `header.seq` of the last command sent.
    pub command_seq: u64,
    /// The largest `|x − x*|` or `|y − y*|` of the last valid frame.
    pub feature_error: f64,
    /// The gain used in the last step (eq 12).
    pub lambda: f64,
    /// Eq 11's `k` of the last step.
    pub k: f64,
    /// The last step's camera translation (m) and rotation vector (rad).
    pub translation_m: [f64; 3],
    pub rotation_rad: [f64; 3],
    /// Mean estimated depth (m) of the points, 0 before an estimate.
    pub mean_depth_m: f64,
    /// Compute time of the last step: frame received → command published (ns).
    pub compute_ns: u64,
    /// Time between the last two steps (ns).
    pub period_ns: u64,
    /// Steps whose compute time exceeded the budget.
    pub deadline_misses: u32,
    /// Steps whose period exceeded the configured cycle time.
    pub period_misses: u32,
    /// Steps the monitor refused (limit violated after scaling, eq 11–12).
    pub monitor_violations: u32,
    /// Frames older than the allowed age when used.
    pub frame_age_violations: u32,
    /// Steps the law refused (degenerate geometry, ill-conditioned matrix).
    pub law_errors: u32,
    /// Times Holding was entered.
    pub holds: u32,
    /// Rejected frames by reason.
    pub rejected_non_finite: u32,
    pub rejected_too_few_points: u32,
    pub rejected_sequence: u32,
    pub rejected_stamp: u32,
    pub rejected_malformed: u32,
    /// Two valid points at (nearly) the same image position.
    pub rejected_duplicate: u32,
    /// A coordinate beyond any physical camera (see `MAX_ABS_NORMALIZED`, `MAX_ABS_PIXEL`).
    pub rejected_out_of_range: u32,
    /// Stream-mode steps turned into a hold because the newest RobotState was older than
    /// `timing.max_robot_state_age_ms` (the robot may be dead or frozen).
    pub robot_state_age_holds: u32,
    /// A [`ControllerState`] byte.
    pub state: u8,
    /// A [`ServoMode`] byte.
    pub mode: u8,
    /// 1 if a monitor limit bound in the last step (k > 1).
    pub limit_bound: u8,
    /// Valid points in the last valid frame.
    pub features_in_view: u8,
    pub _pad: [u8; 4],
}

// Every field of every message, in declaration order: the layout data behind the type names'
// fingerprints, docs/INTERFACE.md, the C header and the Python structs (`crate::layout`).
crate::wire_layout!(Header, "vservo::Header", 1, { seq, stamp_ns });
crate::wire_layout!(FeatureFrame, "vservo::FeatureFrame", 1, {
    header, session_ns, frame_seq, robot_state_seq, capture_ns, detect_ns, publish_ns,
    normalized, pixels, valid, point_count, status, _pad,
});
crate::wire_layout!(PoseCommand, "vservo::PoseCommand", 1, {
    header, session_ns, frame_seq, deadline_ns, translation_m, rotation_rad, k, lambda, hold,
    _pad,
});
crate::wire_layout!(RobotState, "vservo::RobotState", 3, {
    header, session_ns, translation_m, rotation_xyzw, last_command_seq, command_session_ns,
    settled_ns, executed, rejected_deadline, rejected_sequence, rejected_limit,
    rejected_invalid, rejected_stale, rejected_envelope, rejected_faulted, executed_late,
    executed_over_limit, motion_state, fault_latched, _pad,
});
crate::wire_layout!(ResetRequest, "vservo::ResetRequest", 1, { header, uid, pid, reason });
crate::wire_layout!(ControllerStatus, "vservo::ControllerStatus", 3, {
    header, session_ns, step, frame_seq, command_seq, feature_error, lambda, k, translation_m,
    rotation_rad, mean_depth_m, compute_ns, period_ns, deadline_misses, period_misses,
    monitor_violations, frame_age_violations, law_errors, holds, rejected_non_finite,
    rejected_too_few_points, rejected_sequence, rejected_stamp, rejected_malformed,
    rejected_duplicate, rejected_out_of_range, robot_state_age_holds, state, mode,
    limit_bound, features_in_view, _pad,
});

/// Every message type's layout, for the generated documentation, C header and Python structs.
pub const LAYOUTS: &[&crate::layout::Layout] = &[
    &<Header as crate::layout::WireRecord>::LAYOUT,
    &<FeatureFrame as crate::layout::WireRecord>::LAYOUT,
    &<PoseCommand as crate::layout::WireRecord>::LAYOUT,
    &<RobotState as crate::layout::WireRecord>::LAYOUT,
    &<ResetRequest as crate::layout::WireRecord>::LAYOUT,
    &<ControllerStatus as crate::layout::WireRecord>::LAYOUT,
    &<CameraImage as crate::layout::WireRecord>::LAYOUT,
];

// The sizes, as a second check on the layout data.
const _: () = assert!(size_of::<Header>() == 16 && align_of::<Header>() == 8);
const _: () = assert!(size_of::<FeatureFrame>() == 600 && align_of::<FeatureFrame>() == 8);
const _: () = assert!(size_of::<PoseCommand>() == 112 && align_of::<PoseCommand>() == 8);
const _: () = assert!(size_of::<RobotState>() == 152 && align_of::<RobotState>() == 8);
const _: () = assert!(size_of::<ResetRequest>() == 88 && align_of::<ResetRequest>() == 8);
const _: () = assert!(size_of::<ControllerStatus>() == 208 && align_of::<ControllerStatus>() == 8);

// ---- Camera image (vs-camera → viewers, vs-record): `[image_stream]` of the camera ----------

/// The image stream's sensor size: the paper's MER-200-14GX (1626 × 1238 grey).
pub const IMAGE_MAX_WIDTH: usize = 1626;
pub const IMAGE_MAX_HEIGHT: usize = 1238;
/// Capacity of [`CameraImage::pixels`].
pub const IMAGE_MAX_BYTES: usize = IMAGE_MAX_WIDTH * IMAGE_MAX_HEIGHT;

wire_enum!(
    /// How a [`CameraImage`]'s pixels are stored.
    ImageEncoding {
        /// 8-bit grey, one byte per pixel, rows `stride` bytes apart.
        Mono8 = 1,
    }
);

/// Camera → viewers, recorder: one captured grey image, written in place into a loaned
/// shared-memory sample (never copied by IPC; about 2 MB).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub struct CameraImage {
    /// `header.seq` counts published images; `stamp_ns` is when it was published.
    pub header: Header,
    /// The camera daemon's start stamp.
    pub session_ns: u64,
    /// Exposure time stamp (CLOCK_MONOTONIC, ns): the `capture_ns` of the FeatureFrame
    /// detected in this image.
    pub capture_ns: u64,
    /// Reserved (0).
    pub reserved: u64,
    pub width: u32,
    pub height: u32,
    /// Bytes from one row to the next (`width` for a packed image).
    pub stride: u32,
    /// An [`ImageEncoding`] byte.
    pub encoding: u8,
    pub _pad: [u8; 3],
    /// The first `stride × height` bytes are the image.
    pub pixels: [u8; IMAGE_MAX_BYTES],
    pub _pad_end: [u8; 4],
}

const _: () =
    assert!(size_of::<CameraImage>() == 56 + IMAGE_MAX_BYTES + 4 && align_of::<CameraImage>() == 8);

crate::wire_layout!(CameraImage, "vservo::CameraImage", 1, {
    header, session_ns, capture_ns, reserved, width, height, stride, encoding, _pad, pixels,
    _pad_end,
});

// Not the 2 MB of pixels.
crate::debug_fields!(CameraImage {
    header,
    session_ns,
    capture_ns,
    width,
    height,
    stride,
    encoding
});

impl CameraImage {
    /// The image's bytes (`stride × height`, clamped to the capacity).
    pub fn data(&self) -> &[u8] {
        let n = (self.stride as usize)
            .saturating_mul(self.height as usize)
            .min(IMAGE_MAX_BYTES);
        &self.pixels[..n]
    }
}

// ---- end of the camera image block ---------------------------------------------------------

impl FeatureFrame {
    /// The decoded status, `None` for an unknown byte.
    pub fn status(&self) -> Option<FrameStatus> {
        FrameStatus::from_u8(self.status)
    }

    /// A detection of every point: fills the first points with (normalized, pixel) pairs
    /// marked valid, sets `point_count` and status Ok. Points beyond [`MAX_POINTS`] are
    /// ignored.
    pub fn set_valid_points(&mut self, points: impl IntoIterator<Item = ([f64; 2], [f64; 2])>) {
        let mut n = 0;
        for (i, (xy, px)) in points.into_iter().take(MAX_POINTS).enumerate() {
            self.normalized[i] = xy;
            self.pixels[i] = px;
            self.valid[i] = 1;
            n = i + 1;
        }
        // At most MAX_POINTS.
        self.point_count = n as u8;
        self.status = FrameStatus::Ok.as_u8();
    }

    /// Number of valid points among the first `point_count` (a bad count is clamped).
    pub fn valid_count(&self) -> usize {
        let n = usize::from(self.point_count).min(MAX_POINTS);
        self.valid[..n].iter().filter(|&&v| v != 0).count()
    }
}

impl PoseCommand {
    pub fn is_hold(&self) -> bool {
        self.hold != 0
    }
}

impl Default for ResetRequest {
    fn default() -> Self {
        bytemuck::Zeroable::zeroed()
    }
}

impl ResetRequest {
    /// The reason as text (up to the first zero byte; invalid UTF-8 replaced).
    pub fn reason(&self) -> std::borrow::Cow<'_, str> {
        let n = self
            .reason
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(self.reason.len());
        String::from_utf8_lossy(&self.reason[..n])
    }

    /// `text` cut to fit on a character boundary.
    pub fn set_reason(&mut self, text: &str) {
        let mut n = text.len().min(self.reason.len());
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        self.reason = [0; 64];
        self.reason[..n].copy_from_slice(&text.as_bytes()[..n]);
    }
}

impl RobotState {
    pub fn motion_state(&self) -> Option<MotionState> {
        MotionState::from_u8(self.motion_state)
    }

    /// Settled or holding: the robot is not moving.
    pub fn at_rest(&self) -> bool {
        matches!(
            self.motion_state(),
            Some(MotionState::Settled | MotionState::Holding)
        )
    }
}

impl ControllerStatus {
    pub fn state(&self) -> Option<ControllerState> {
        ControllerState::from_u8(self.state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_valid_points_fills_marks_and_counts_at_most_max_points() {
        let mut f = FeatureFrame::default();
        f.set_valid_points((0..MAX_POINTS + 3).map(|i| ([i as f64, 0.5], [10.0 * i as f64, 7.0])));
        assert_eq!(usize::from(f.point_count), MAX_POINTS);
        assert_eq!(f.valid_count(), MAX_POINTS);
        assert_eq!(f.status(), Some(FrameStatus::Ok));
        assert_eq!((f.normalized[2], f.pixels[2]), ([2.0, 0.5], [20.0, 7.0]));
        let mut g = FeatureFrame::default();
        g.set_valid_points([([0.1, 0.2], [1.0, 2.0])]);
        assert_eq!((g.point_count, g.valid[0], g.valid[1]), (1, 1, 0));
    }

    #[test]
    fn enums_decode_every_byte_safely() {
        for b in 0..=u8::MAX {
            if let Some(s) = FrameStatus::from_u8(b) {
                assert_eq!(s.as_u8(), b);
            }
            if let Some(s) = MotionState::from_u8(b) {
                assert_eq!(s.as_u8(), b);
            }
            if let Some(s) = ControllerState::from_u8(b) {
                assert_eq!(s.as_u8(), b);
            }
        }
        assert_eq!(FrameStatus::from_u8(0), None);
        assert_eq!(MotionState::from_u8(200), None);
    }

    #[test]
    fn type_names_carry_version_and_the_fingerprint_of_their_layout() {
        use crate::layout::WireRecord;
        use iceoryx2::prelude::ZeroCopySend;
        // SAFETY: type_name only returns the pinned string.
        let names = unsafe {
            [
                <Header as ZeroCopySend>::type_name(),
                <FeatureFrame as ZeroCopySend>::type_name(),
                <PoseCommand as ZeroCopySend>::type_name(),
                <RobotState as ZeroCopySend>::type_name(),
                <ResetRequest as ZeroCopySend>::type_name(),
                <ControllerStatus as ZeroCopySend>::type_name(),
            ]
        };
        for (layout, name) in LAYOUTS.iter().zip(names) {
            // The compile-time name is the run-time rendering of the same layout, and its
            // fingerprint is the hash of the canonical description.
            assert_eq!(layout.type_name(), name);
            let text = layout.canonical();
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            for b in text.bytes() {
                h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
            }
            assert_eq!(h, layout.fingerprint(), "{text}");
            assert!(
                name.starts_with("vservo::") && name.contains(".v"),
                "{name}"
            );
            assert!(layout.is_tiled(), "{name}");
        }
        assert_eq!(Header::LAYOUT.canonical(), "16/8|seq:u64@0;stamp_ns:u64@8;",);
        assert!(
            PoseCommand::LAYOUT
                .canonical()
                .starts_with(&format!("112/8|header:{}@0;", Header::LAYOUT.type_name()))
        );
    }

    #[test]
    fn valid_count_clamps_a_bad_point_count() {
        let f = FeatureFrame {
            point_count: 200,
            valid: [1; MAX_POINTS],
            ..Default::default()
        };
        assert_eq!(f.valid_count(), MAX_POINTS);
    }
}
