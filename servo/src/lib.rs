//! vservo servo math: the blocks of the paper "A New Image-Based Visual Servoing Method with
//! Rotational Compensation" as a pure library (no IPC, no I/O, no heap in a control step).
//!
//! - [`interaction`]: eq 3, 5, 8, 10 and the least-squares solves.
//! - [`law`]: traditional (eq 6) and rotational compensation (eq 6, 7, 9).
//! - [`monitor`]: eq 11, 12; [`fov`]: the predictive field-of-view guard after it.
//! - [`two_half_d`] (Malis et al. 1999) on [`homography`], and [`partitioned`] (Corke &
//!   Hutchinson 2001): laws that take rotations about the optical axis up to 180°.
//! - [`depth`]: eq 4 and its exact least-squares form.
//! - [`convergence`] (with [`feature_filter`], the fine phase's average), [`servo`] (one control step), [`sim`] (the simulated plant: scene,
//!   camera noise, the robot's executed motion; the closed loop is `controller::sim`).
//! - [`camera`] (eq 1, 13, 14), [`handeye`] (eq 15, 16), [`pose`] (SE(3) increments).
//!
//! Its only dependencies are nalgebra, serde, thiserror and rand: the processes around it
//! (`controller`'s `vs-controller`, `robot_adapter`, `camera_adapter`) bring IPC, files and logs.

#![forbid(unsafe_code)]

pub mod camera;
pub mod convergence;
pub mod depth;
pub mod error;
pub mod feature_filter;
pub mod features;
pub mod fov;
pub mod handeye;
pub mod homography;
pub mod interaction;
pub mod law;
pub mod monitor;
pub mod partitioned;
pub mod pose;
pub mod servo;
pub mod sim;
pub mod two_half_d;

pub use error::ServoError;
pub use features::{Depths, Features, MAX_POINTS};
pub use law::{InteractionChoice, Law, LawInput, LawKind, TranslationTerm};
pub use monitor::{Monitor, Norm};
pub use pose::Increment;
pub use servo::{Servo, ServoConfig, Step};
