/* vservo wire messages for C and C++ peers (docs/INTERFACE.md).
 * Generated from ipc_types' layout data by `cargo test -p ipc_types --test interface` (VSERVO_BLESS=1 rewrites it): do not edit.
 */
#ifndef VSERVO_H
#define VSERVO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
#define VSERVO_STATIC_ASSERT(c, m) static_assert(c, m)
#define VSERVO_ALIGNOF(t) alignof(t)
extern "C" {
#else
#define VSERVO_STATIC_ASSERT(c, m) _Static_assert(c, m)
#define VSERVO_ALIGNOF(t) _Alignof(t)
#endif

/* The layout checks below: a struct's size and alignment, a field's offset. */
#define VSERVO_ASSERT_LAYOUT(t, size, align) \
    VSERVO_STATIC_ASSERT(sizeof(t) == (size), #t " size"); \
    VSERVO_STATIC_ASSERT(VSERVO_ALIGNOF(t) == (align), #t " alignment")
#define VSERVO_ASSERT_OFFSET(t, f, offset) \
    VSERVO_STATIC_ASSERT(offsetof(t, f) == (offset), #t "." #f " offset")

#define VSERVO_MAX_POINTS 16

/* FrameStatus: a uint8_t field; any other byte is invalid. */
#define VSERVO_FRAME_STATUS_OK 1
#define VSERVO_FRAME_STATUS_LOST 2
#define VSERVO_FRAME_STATUS_PARTIAL 3

/* MotionState: a uint8_t field; any other byte is invalid. */
#define VSERVO_MOTION_STATE_MOVING 1
#define VSERVO_MOTION_STATE_SETTLED 2
#define VSERVO_MOTION_STATE_HOLDING 3
#define VSERVO_MOTION_STATE_FAULT 4

/* ControllerState: a uint8_t field; any other byte is invalid. */
#define VSERVO_CONTROLLER_STATE_IDLE 1
#define VSERVO_CONTROLLER_STATE_DEPTH_PROBE 2
#define VSERVO_CONTROLLER_STATE_SERVOING 3
#define VSERVO_CONTROLLER_STATE_CONVERGED 4
#define VSERVO_CONTROLLER_STATE_HOLDING 5
#define VSERVO_CONTROLLER_STATE_FAULT 6

/* ServoMode: a uint8_t field; any other byte is invalid. */
#define VSERVO_SERVO_MODE_STEP 1
#define VSERVO_SERVO_MODE_STREAM 2

/* ImageEncoding: a uint8_t field; any other byte is invalid. */
#define VSERVO_IMAGE_ENCODING_MONO8 1

/* Header: 16 bytes, alignment 8. */
#define VSERVO_HEADER_TYPE_NAME "vservo::Header.v1.b26af1cbdfc7b197"
#define VSERVO_HEADER_SIZE 16
typedef struct vservo_Header {
    uint64_t seq;
    uint64_t stamp_ns;
} vservo_Header;
VSERVO_ASSERT_LAYOUT(vservo_Header, 16, 8);
VSERVO_ASSERT_OFFSET(vservo_Header, seq, 0);
VSERVO_ASSERT_OFFSET(vservo_Header, stamp_ns, 8);

/* FeatureFrame: 600 bytes, alignment 8. */
#define VSERVO_FEATURE_FRAME_TYPE_NAME "vservo::FeatureFrame.v1.e65f348272bfdc56"
#define VSERVO_FEATURE_FRAME_SIZE 600
typedef struct vservo_FeatureFrame {
    vservo_Header header;
    uint64_t session_ns;
    uint64_t frame_seq;
    uint64_t robot_state_seq;
    uint64_t capture_ns;
    uint64_t detect_ns;
    uint64_t publish_ns;
    double normalized[16][2];
    double pixels[16][2];
    uint8_t valid[16];
    uint8_t point_count;
    uint8_t status;
    uint8_t _pad[6];
} vservo_FeatureFrame;
VSERVO_ASSERT_LAYOUT(vservo_FeatureFrame, 600, 8);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, header, 0);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, session_ns, 16);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, frame_seq, 24);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, robot_state_seq, 32);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, capture_ns, 40);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, detect_ns, 48);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, publish_ns, 56);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, normalized, 64);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, pixels, 320);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, valid, 576);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, point_count, 592);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, status, 593);
VSERVO_ASSERT_OFFSET(vservo_FeatureFrame, _pad, 594);

/* PoseCommand: 112 bytes, alignment 8. */
#define VSERVO_POSE_COMMAND_TYPE_NAME "vservo::PoseCommand.v1.7c7226f6893585c9"
#define VSERVO_POSE_COMMAND_SIZE 112
typedef struct vservo_PoseCommand {
    vservo_Header header;
    uint64_t session_ns;
    uint64_t frame_seq;
    uint64_t deadline_ns;
    double translation_m[3];
    double rotation_rad[3];
    double k;
    double lambda;
    uint8_t hold;
    uint8_t _pad[7];
} vservo_PoseCommand;
VSERVO_ASSERT_LAYOUT(vservo_PoseCommand, 112, 8);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, header, 0);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, session_ns, 16);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, frame_seq, 24);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, deadline_ns, 32);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, translation_m, 40);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, rotation_rad, 64);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, k, 88);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, lambda, 96);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, hold, 104);
VSERVO_ASSERT_OFFSET(vservo_PoseCommand, _pad, 105);

/* RobotState: 152 bytes, alignment 8. */
#define VSERVO_ROBOT_STATE_TYPE_NAME "vservo::RobotState.v3.dbd0a6bf0524ae20"
#define VSERVO_ROBOT_STATE_SIZE 152
typedef struct vservo_RobotState {
    vservo_Header header;
    uint64_t session_ns;
    double translation_m[3];
    double rotation_xyzw[4];
    uint64_t last_command_seq;
    uint64_t command_session_ns;
    uint64_t settled_ns;
    uint32_t executed;
    uint32_t rejected_deadline;
    uint32_t rejected_sequence;
    uint32_t rejected_limit;
    uint32_t rejected_invalid;
    uint32_t rejected_stale;
    uint32_t rejected_envelope;
    uint32_t rejected_faulted;
    uint32_t executed_late;
    uint32_t executed_over_limit;
    uint8_t motion_state;
    uint8_t fault_latched;
    uint8_t _pad[6];
} vservo_RobotState;
VSERVO_ASSERT_LAYOUT(vservo_RobotState, 152, 8);
VSERVO_ASSERT_OFFSET(vservo_RobotState, header, 0);
VSERVO_ASSERT_OFFSET(vservo_RobotState, session_ns, 16);
VSERVO_ASSERT_OFFSET(vservo_RobotState, translation_m, 24);
VSERVO_ASSERT_OFFSET(vservo_RobotState, rotation_xyzw, 48);
VSERVO_ASSERT_OFFSET(vservo_RobotState, last_command_seq, 80);
VSERVO_ASSERT_OFFSET(vservo_RobotState, command_session_ns, 88);
VSERVO_ASSERT_OFFSET(vservo_RobotState, settled_ns, 96);
VSERVO_ASSERT_OFFSET(vservo_RobotState, executed, 104);
VSERVO_ASSERT_OFFSET(vservo_RobotState, rejected_deadline, 108);
VSERVO_ASSERT_OFFSET(vservo_RobotState, rejected_sequence, 112);
VSERVO_ASSERT_OFFSET(vservo_RobotState, rejected_limit, 116);
VSERVO_ASSERT_OFFSET(vservo_RobotState, rejected_invalid, 120);
VSERVO_ASSERT_OFFSET(vservo_RobotState, rejected_stale, 124);
VSERVO_ASSERT_OFFSET(vservo_RobotState, rejected_envelope, 128);
VSERVO_ASSERT_OFFSET(vservo_RobotState, rejected_faulted, 132);
VSERVO_ASSERT_OFFSET(vservo_RobotState, executed_late, 136);
VSERVO_ASSERT_OFFSET(vservo_RobotState, executed_over_limit, 140);
VSERVO_ASSERT_OFFSET(vservo_RobotState, motion_state, 144);
VSERVO_ASSERT_OFFSET(vservo_RobotState, fault_latched, 145);
VSERVO_ASSERT_OFFSET(vservo_RobotState, _pad, 146);

/* ResetRequest: 88 bytes, alignment 8. */
#define VSERVO_RESET_REQUEST_TYPE_NAME "vservo::ResetRequest.v1.51e5623261b82483"
#define VSERVO_RESET_REQUEST_SIZE 88
typedef struct vservo_ResetRequest {
    vservo_Header header;
    uint32_t uid;
    uint32_t pid;
    uint8_t reason[64];
} vservo_ResetRequest;
VSERVO_ASSERT_LAYOUT(vservo_ResetRequest, 88, 8);
VSERVO_ASSERT_OFFSET(vservo_ResetRequest, header, 0);
VSERVO_ASSERT_OFFSET(vservo_ResetRequest, uid, 16);
VSERVO_ASSERT_OFFSET(vservo_ResetRequest, pid, 20);
VSERVO_ASSERT_OFFSET(vservo_ResetRequest, reason, 24);

/* ControllerStatus: 208 bytes, alignment 8. */
#define VSERVO_CONTROLLER_STATUS_TYPE_NAME "vservo::ControllerStatus.v3.6ebc3240f6f5751c"
#define VSERVO_CONTROLLER_STATUS_SIZE 208
typedef struct vservo_ControllerStatus {
    vservo_Header header;
    uint64_t session_ns;
    uint64_t step;
    uint64_t frame_seq;
    uint64_t command_seq;
    double feature_error;
    double lambda;
    double k;
    double translation_m[3];
    double rotation_rad[3];
    double mean_depth_m;
    uint64_t compute_ns;
    uint64_t period_ns;
    uint32_t deadline_misses;
    uint32_t period_misses;
    uint32_t monitor_violations;
    uint32_t frame_age_violations;
    uint32_t law_errors;
    uint32_t holds;
    uint32_t rejected_non_finite;
    uint32_t rejected_too_few_points;
    uint32_t rejected_sequence;
    uint32_t rejected_stamp;
    uint32_t rejected_malformed;
    uint32_t rejected_duplicate;
    uint32_t rejected_out_of_range;
    uint32_t robot_state_age_holds;
    uint8_t state;
    uint8_t mode;
    uint8_t limit_bound;
    uint8_t features_in_view;
    uint8_t _pad[4];
} vservo_ControllerStatus;
VSERVO_ASSERT_LAYOUT(vservo_ControllerStatus, 208, 8);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, header, 0);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, session_ns, 16);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, step, 24);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, frame_seq, 32);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, command_seq, 40);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, feature_error, 48);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, lambda, 56);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, k, 64);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, translation_m, 72);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, rotation_rad, 96);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, mean_depth_m, 120);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, compute_ns, 128);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, period_ns, 136);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, deadline_misses, 144);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, period_misses, 148);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, monitor_violations, 152);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, frame_age_violations, 156);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, law_errors, 160);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, holds, 164);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, rejected_non_finite, 168);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, rejected_too_few_points, 172);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, rejected_sequence, 176);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, rejected_stamp, 180);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, rejected_malformed, 184);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, rejected_duplicate, 188);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, rejected_out_of_range, 192);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, robot_state_age_holds, 196);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, state, 200);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, mode, 201);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, limit_bound, 202);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, features_in_view, 203);
VSERVO_ASSERT_OFFSET(vservo_ControllerStatus, _pad, 204);

/* CameraImage: 2013048 bytes, alignment 8. */
#define VSERVO_CAMERA_IMAGE_TYPE_NAME "vservo::CameraImage.v1.29701971cd5dd58f"
#define VSERVO_CAMERA_IMAGE_SIZE 2013048
typedef struct vservo_CameraImage {
    vservo_Header header;
    uint64_t session_ns;
    uint64_t capture_ns;
    uint64_t reserved;
    uint32_t width;
    uint32_t height;
    uint32_t stride;
    uint8_t encoding;
    uint8_t _pad[3];
    uint8_t pixels[2012988];
    uint8_t _pad_end[4];
} vservo_CameraImage;
VSERVO_ASSERT_LAYOUT(vservo_CameraImage, 2013048, 8);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, header, 0);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, session_ns, 16);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, capture_ns, 24);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, reserved, 32);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, width, 40);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, height, 44);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, stride, 48);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, encoding, 52);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, _pad, 53);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, pixels, 56);
VSERVO_ASSERT_OFFSET(vservo_CameraImage, _pad_end, 2013044);

/* Services: name, then the publish-subscribe settings a peer must use. */
#define VSERVO_SERVICE_FEATURE_FRAME "vservo/features"
#define VSERVO_SERVICE_FEATURE_FRAME_MAX_PUBLISHERS 2
#define VSERVO_SERVICE_FEATURE_FRAME_MAX_SUBSCRIBERS 8
#define VSERVO_SERVICE_FEATURE_FRAME_HISTORY_SIZE 1
#define VSERVO_SERVICE_FEATURE_FRAME_SUBSCRIBER_MAX_BUFFER_SIZE 8
#define VSERVO_SERVICE_FEATURE_FRAME_SAFE_OVERFLOW 1
#define VSERVO_SERVICE_POSE_COMMAND "vservo/command"
#define VSERVO_SERVICE_POSE_COMMAND_MAX_PUBLISHERS 1
#define VSERVO_SERVICE_POSE_COMMAND_MAX_SUBSCRIBERS 4
#define VSERVO_SERVICE_POSE_COMMAND_HISTORY_SIZE 0
#define VSERVO_SERVICE_POSE_COMMAND_SUBSCRIBER_MAX_BUFFER_SIZE 8
#define VSERVO_SERVICE_POSE_COMMAND_SAFE_OVERFLOW 1
#define VSERVO_SERVICE_ROBOT_STATE "vservo/robot_state"
#define VSERVO_SERVICE_ROBOT_STATE_MAX_PUBLISHERS 1
#define VSERVO_SERVICE_ROBOT_STATE_MAX_SUBSCRIBERS 8
#define VSERVO_SERVICE_ROBOT_STATE_HISTORY_SIZE 1
#define VSERVO_SERVICE_ROBOT_STATE_SUBSCRIBER_MAX_BUFFER_SIZE 16
#define VSERVO_SERVICE_ROBOT_STATE_SAFE_OVERFLOW 1
#define VSERVO_SERVICE_CONTROLLER_STATUS "vservo/controller_status"
#define VSERVO_SERVICE_CONTROLLER_STATUS_MAX_PUBLISHERS 1
#define VSERVO_SERVICE_CONTROLLER_STATUS_MAX_SUBSCRIBERS 8
#define VSERVO_SERVICE_CONTROLLER_STATUS_HISTORY_SIZE 1
#define VSERVO_SERVICE_CONTROLLER_STATUS_SUBSCRIBER_MAX_BUFFER_SIZE 64
#define VSERVO_SERVICE_CONTROLLER_STATUS_SAFE_OVERFLOW 1
#define VSERVO_SERVICE_RESET_REQUEST "vservo/robot_reset"
#define VSERVO_SERVICE_RESET_REQUEST_MAX_PUBLISHERS 2
#define VSERVO_SERVICE_RESET_REQUEST_MAX_SUBSCRIBERS 2
#define VSERVO_SERVICE_RESET_REQUEST_HISTORY_SIZE 0
#define VSERVO_SERVICE_RESET_REQUEST_SUBSCRIBER_MAX_BUFFER_SIZE 4
#define VSERVO_SERVICE_RESET_REQUEST_SAFE_OVERFLOW 1
#define VSERVO_SERVICE_CAMERA_IMAGE "vservo/camera_image"
#define VSERVO_SERVICE_CAMERA_IMAGE_MAX_PUBLISHERS 1
#define VSERVO_SERVICE_CAMERA_IMAGE_MAX_SUBSCRIBERS 4
#define VSERVO_SERVICE_CAMERA_IMAGE_HISTORY_SIZE 0
#define VSERVO_SERVICE_CAMERA_IMAGE_SUBSCRIBER_MAX_BUFFER_SIZE 2
#define VSERVO_SERVICE_CAMERA_IMAGE_SAFE_OVERFLOW 1

#ifdef __cplusplus
}
#endif

#endif /* VSERVO_H */
