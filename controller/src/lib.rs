//! The vservo controller process: everything `vs-controller run` decides, as a library free of
//! IPC, so tests and the in-process simulation drive the daemon's own logic.
//!
//! - [`config`]: `controller.toml`, validated into SI [`config::Settings`].
//! - [`machine`]: the state machine [`machine::Machine`] (Idle → DepthProbe → Servoing →
//!   Converged, Holding, Fault) around the servo math of the `servo` crate. It reads no clock:
//!   every call is given the time.
//! - [`summary`]: the `--summary` file, written by the daemon and read back with the same types.
//! - [`sim`]: the in-process closed loop, the same [`machine::Machine`] against the simulated
//!   plant of `servo::sim` on a virtual clock (the study, the demo's `--in-process`, tests).
//! - [`law_reply`]: the answer of `vs-controller law`, likewise.
//!
//! The `vs-controller` binary wires them to the iceoryx2 streams (docs/DAEMONS.md).

pub mod config;
pub mod law_reply;
pub mod machine;
pub mod sim;
pub mod summary;

// The machine's tests count heap allocations as the daemon does (its `main.rs` installs the
// same allocator): a test build of this library has no `main.rs`.
#[cfg(test)]
#[global_allocator]
static ALLOC: ipc_types::alloc::CountingAlloc = ipc_types::alloc::CountingAlloc;
