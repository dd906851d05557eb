//! robot_adapter
pub mod hses;
