//! Yaskawa High-Speed Ethernet Server (HSES) protocol: codec, UDP client, fake controller.
//!
//! HSES is a UDP request/reply protocol on port 10040 (robot control) offered by the FS100,
//! DX200, YRC1000 and YRC1000micro controllers (DX100 with an option). See docs/HSES.md for
//! setup on the controller, frames, units and what still has to be checked on a real arm.

pub mod client;
pub mod codec;
pub mod driver;
pub mod error;
pub mod fake;

pub use client::{
    ClientConfig, ClientStats, HsesClient, LateReply, LostMoveReport, MotionEvidence, MoveOutcome,
};
pub use codec::{
    AlarmData, CartesianMove, CartesianPosition, MoveKind, MoveSpeed, Reply, Request, ResetKind,
    RobotStatus, SpeedClass, isometry_from_units, tool_increment_from_isometry,
};
pub use driver::{HsesDriver, HsesDriverConfig, MoveFate, SentMove};
pub use error::{CodecError, HsesError};
pub use fake::{Chaos, FakeConfig, FakeController, FakeServer, MotionEvent, ReplyFault};
