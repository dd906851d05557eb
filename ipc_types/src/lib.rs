//! vservo IPC: the fixed-layout messages the daemons exchange ([`msg`]), the service names and
//! their settings ([`services`]), and the shared iceoryx2 plumbing ([`ipc`]).

pub mod ipc;
pub mod msg;
pub mod services;

pub use msg::{
    ControllerState, ControllerStatus, FeatureFrame, FrameStatus, Header, MAX_POINTS, MotionState,
    PoseCommand, RobotState, ServoMode,
};
