//! vservo IPC: the fixed-layout messages the daemons exchange ([`msg`]), the service names and
//! their settings ([`services`]), the shared iceoryx2 plumbing ([`ipc`]), and what every daemon
//! shares around it: the configuration vocabulary ([`config`], [`realtime`]) and the daemon
//! skeleton ([`daemon`]: exit codes, sd-notify, latency and allocation reports).

pub mod alloc;
pub mod config;
pub mod daemon;
pub mod debug_fields;
pub mod image;
pub mod interface;
pub mod ipc;
pub mod latency;
pub mod layout;
pub mod logging;
pub mod msg;
pub mod notify;
pub mod realtime;
pub mod services;
pub mod stale;
pub mod uds;
pub mod wait;

/// Re-exported so the daemons use exactly the iceoryx2 this crate was built with.
pub use iceoryx2;

pub use msg::{
    CameraImage, ControllerState, ControllerStatus, FeatureFrame, FrameStatus, Header, MAX_POINTS,
    MotionState, PoseCommand, ResetRequest, RobotState, ServoMode,
};
