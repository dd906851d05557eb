//! ipc_types
