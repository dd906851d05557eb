//! Every service name and its settings, in one place. Names are the same for every system on a
//! machine: systems are kept apart by the iceoryx2 prefix and root path (`IpcSettings`).

/// A stream: a publish-subscribe service and an event service of the same name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamSpec {
    pub name: &'static str,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// Samples a late subscriber receives on connecting (the newest ones).
    pub history: usize,
    /// Subscriber queue length; when full the oldest sample is dropped (safe overflow).
    pub buffer: usize,
}

/// Camera → controller: `FeatureFrame`. History 1, so a controller started late gets the
/// current view at once.
pub const FEATURES: StreamSpec = StreamSpec {
    name: "vservo/features",
    max_publishers: 2,
    max_subscribers: 8,
    history: 1,
    buffer: 8,
};

/// Controller → robot: `PoseCommand`. Exactly one publisher: a second controller cannot
/// command the robot. No history: a stale command must never be replayed to a new robot.
pub const COMMAND: StreamSpec = StreamSpec {
    name: "vservo/command",
    max_publishers: 1,
    max_subscribers: 4,
    history: 0,
    buffer: 8,
};

/// Robot → all: `RobotState`.
pub const ROBOT_STATE: StreamSpec = StreamSpec {
    name: "vservo/robot_state",
    max_publishers: 1,
    max_subscribers: 8,
    history: 1,
    buffer: 16,
};

/// Controller → all: `ControllerStatus`.
pub const CONTROLLER_STATUS: StreamSpec = StreamSpec {
    name: "vservo/controller_status",
    max_publishers: 1,
    max_subscribers: 8,
    history: 1,
    buffer: 64,
};

/// Operator → robot: `ResetRequest` (`vs-robot reset`). No history: a reset is an act at one
/// moment, never replayed to a robot that starts later.
pub const ROBOT_RESET: StreamSpec = StreamSpec {
    name: "vservo/robot_reset",
    max_publishers: 2,
    max_subscribers: 2,
    history: 0,
    buffer: 4,
};

/// Camera → viewers, vs-record: `CameraImage` (`[image_stream]` of vs-camera). A 2 MB
/// sample per frame in shared memory, written in place: no history (a viewer wants the next
/// frame, not an old one) and a short queue per subscriber (a slow viewer loses the oldest).
pub const CAMERA_IMAGE: StreamSpec = StreamSpec {
    name: "vservo/camera_image",
    max_publishers: 1,
    max_subscribers: 4,
    history: 0,
    buffer: 2,
};

/// All streams, for documentation and tools.
pub const ALL: [StreamSpec; 6] = [
    FEATURES,
    COMMAND,
    ROBOT_STATE,
    CONTROLLER_STATUS,
    ROBOT_RESET,
    CAMERA_IMAGE,
];
