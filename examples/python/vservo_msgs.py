"""vservo wire messages as ctypes structs (docs/INTERFACE.md).

Generated from ipc_types' layout data by `cargo test -p ipc_types --test interface` (VSERVO_BLESS=1 rewrites it): do not edit.
"""

import ctypes

from vservo_layout import WireStruct

MAX_POINTS = 16


class FrameStatus:
    """Wire bytes of `FrameStatus`."""

    OK = 1
    LOST = 2
    PARTIAL = 3


class MotionState:
    """Wire bytes of `MotionState`."""

    MOVING = 1
    SETTLED = 2
    HOLDING = 3
    FAULT = 4


class ControllerState:
    """Wire bytes of `ControllerState`."""

    IDLE = 1
    DEPTH_PROBE = 2
    SERVOING = 3
    CONVERGED = 4
    HOLDING = 5
    FAULT = 6


class ServoMode:
    """Wire bytes of `ServoMode`."""

    STEP = 1
    STREAM = 2


class ImageEncoding:
    """Wire bytes of `ImageEncoding`."""

    MONO8 = 1


class Header(WireStruct):
    """16 bytes."""

    _vservo_name = "vservo::Header"
    _vservo_version = 1
    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_uint64),
    ]


class FeatureFrame(WireStruct):
    """600 bytes."""

    _vservo_name = "vservo::FeatureFrame"
    _vservo_version = 1
    _fields_ = [
        ("header", Header),
        ("session_ns", ctypes.c_uint64),
        ("frame_seq", ctypes.c_uint64),
        ("robot_state_seq", ctypes.c_uint64),
        ("capture_ns", ctypes.c_uint64),
        ("detect_ns", ctypes.c_uint64),
        ("publish_ns", ctypes.c_uint64),
        ("normalized", ((ctypes.c_double * 2) * 16)),
        ("pixels", ((ctypes.c_double * 2) * 16)),
        ("valid", (ctypes.c_uint8 * 16)),
        ("point_count", ctypes.c_uint8),
        ("status", ctypes.c_uint8),
        ("_pad", (ctypes.c_uint8 * 6)),
    ]


class PoseCommand(WireStruct):
    """112 bytes."""

    _vservo_name = "vservo::PoseCommand"
    _vservo_version = 1
    _fields_ = [
        ("header", Header),
        ("session_ns", ctypes.c_uint64),
        ("frame_seq", ctypes.c_uint64),
        ("deadline_ns", ctypes.c_uint64),
        ("translation_m", (ctypes.c_double * 3)),
        ("rotation_rad", (ctypes.c_double * 3)),
        ("k", ctypes.c_double),
        ("lambda", ctypes.c_double),
        ("hold", ctypes.c_uint8),
        ("_pad", (ctypes.c_uint8 * 7)),
    ]


class RobotState(WireStruct):
    """152 bytes."""

    _vservo_name = "vservo::RobotState"
    _vservo_version = 3
    _fields_ = [
        ("header", Header),
        ("session_ns", ctypes.c_uint64),
        ("translation_m", (ctypes.c_double * 3)),
        ("rotation_xyzw", (ctypes.c_double * 4)),
        ("last_command_seq", ctypes.c_uint64),
        ("command_session_ns", ctypes.c_uint64),
        ("settled_ns", ctypes.c_uint64),
        ("executed", ctypes.c_uint32),
        ("rejected_deadline", ctypes.c_uint32),
        ("rejected_sequence", ctypes.c_uint32),
        ("rejected_limit", ctypes.c_uint32),
        ("rejected_invalid", ctypes.c_uint32),
        ("rejected_stale", ctypes.c_uint32),
        ("rejected_envelope", ctypes.c_uint32),
        ("rejected_faulted", ctypes.c_uint32),
        ("executed_late", ctypes.c_uint32),
        ("executed_over_limit", ctypes.c_uint32),
        ("motion_state", ctypes.c_uint8),
        ("fault_latched", ctypes.c_uint8),
        ("_pad", (ctypes.c_uint8 * 6)),
    ]


class ResetRequest(WireStruct):
    """88 bytes."""

    _vservo_name = "vservo::ResetRequest"
    _vservo_version = 1
    _fields_ = [
        ("header", Header),
        ("uid", ctypes.c_uint32),
        ("pid", ctypes.c_uint32),
        ("reason", (ctypes.c_uint8 * 64)),
    ]


class ControllerStatus(WireStruct):
    """208 bytes."""

    _vservo_name = "vservo::ControllerStatus"
    _vservo_version = 3
    _fields_ = [
        ("header", Header),
        ("session_ns", ctypes.c_uint64),
        ("step", ctypes.c_uint64),
        ("frame_seq", ctypes.c_uint64),
        ("command_seq", ctypes.c_uint64),
        ("feature_error", ctypes.c_double),
        ("lambda", ctypes.c_double),
        ("k", ctypes.c_double),
        ("translation_m", (ctypes.c_double * 3)),
        ("rotation_rad", (ctypes.c_double * 3)),
        ("mean_depth_m", ctypes.c_double),
        ("compute_ns", ctypes.c_uint64),
        ("period_ns", ctypes.c_uint64),
        ("deadline_misses", ctypes.c_uint32),
        ("period_misses", ctypes.c_uint32),
        ("monitor_violations", ctypes.c_uint32),
        ("frame_age_violations", ctypes.c_uint32),
        ("law_errors", ctypes.c_uint32),
        ("holds", ctypes.c_uint32),
        ("rejected_non_finite", ctypes.c_uint32),
        ("rejected_too_few_points", ctypes.c_uint32),
        ("rejected_sequence", ctypes.c_uint32),
        ("rejected_stamp", ctypes.c_uint32),
        ("rejected_malformed", ctypes.c_uint32),
        ("rejected_duplicate", ctypes.c_uint32),
        ("rejected_out_of_range", ctypes.c_uint32),
        ("robot_state_age_holds", ctypes.c_uint32),
        ("state", ctypes.c_uint8),
        ("mode", ctypes.c_uint8),
        ("limit_bound", ctypes.c_uint8),
        ("features_in_view", ctypes.c_uint8),
        ("_pad", (ctypes.c_uint8 * 4)),
    ]


class CameraImage(WireStruct):
    """2013048 bytes."""

    _vservo_name = "vservo::CameraImage"
    _vservo_version = 1
    _fields_ = [
        ("header", Header),
        ("session_ns", ctypes.c_uint64),
        ("capture_ns", ctypes.c_uint64),
        ("reserved", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("stride", ctypes.c_uint32),
        ("encoding", ctypes.c_uint8),
        ("_pad", (ctypes.c_uint8 * 3)),
        ("pixels", (ctypes.c_uint8 * 2012988)),
        ("_pad_end", (ctypes.c_uint8 * 4)),
    ]


# What the Rust types compute (ipc_types::layout): each class's type_name() must match.
EXPECTED_TYPE_NAMES = {
    Header: "vservo::Header.v1.b26af1cbdfc7b197",
    FeatureFrame: "vservo::FeatureFrame.v1.e65f348272bfdc56",
    PoseCommand: "vservo::PoseCommand.v1.7c7226f6893585c9",
    RobotState: "vservo::RobotState.v3.dbd0a6bf0524ae20",
    ResetRequest: "vservo::ResetRequest.v1.51e5623261b82483",
    ControllerStatus: "vservo::ControllerStatus.v3.6ebc3240f6f5751c",
    CameraImage: "vservo::CameraImage.v1.29701971cd5dd58f",
}

# Service name and publish-subscribe settings of each payload type.
SERVICES = {
    FeatureFrame: dict(name="vservo/features", max_publishers=2, max_subscribers=8, history_size=1, subscriber_max_buffer_size=8),
    PoseCommand: dict(name="vservo/command", max_publishers=1, max_subscribers=4, history_size=0, subscriber_max_buffer_size=8),
    RobotState: dict(name="vservo/robot_state", max_publishers=1, max_subscribers=8, history_size=1, subscriber_max_buffer_size=16),
    ControllerStatus: dict(name="vservo/controller_status", max_publishers=1, max_subscribers=8, history_size=1, subscriber_max_buffer_size=64),
    ResetRequest: dict(name="vservo/robot_reset", max_publishers=2, max_subscribers=2, history_size=0, subscriber_max_buffer_size=4),
    CameraImage: dict(name="vservo/camera_image", max_publishers=1, max_subscribers=4, history_size=0, subscriber_max_buffer_size=2),
}
