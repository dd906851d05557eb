//! camera_adapter: the camera side of vservo: frame sources behind [`source::FrameSource`].
pub mod config;
pub mod detector;
pub mod image_out;
pub mod render;
pub mod sim_points;
pub mod source;
pub mod sources;
pub mod trigger;
