//! Universal Robots: state over RTDE (TCP 30004, protocol version 2), motion by a URScript
//! control program sent over the secondary interface (TCP 30002) and fed through RTDE input
//! registers. See docs/UR.md for the protocol, the program, the faults and a real arm's setup.

pub mod client;
pub mod driver;
pub mod error;
pub mod fake;
pub mod program;
pub mod rtde;

pub use client::{RtdeClient, send_script};
pub use driver::{Sample, UrConfigError, UrDriver, UrDriverConfig};
pub use error::RtdeError;
pub use fake::{FakeEvent, FakeUr, FakeUrConfig, Robot, WireFault};
