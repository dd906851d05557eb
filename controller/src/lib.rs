//! vservo servo math: the blocks of the paper "A New Image-Based Visual Servoing Method with
//! Rotational Compensation" as a pure library (no IPC, no I/O).

pub mod camera;
pub mod handeye;
pub mod pose;
