//! camera_adapter
