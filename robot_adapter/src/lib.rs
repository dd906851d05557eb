//! robot_adapter
