//! Errors of the RTDE codec and client.

use std::time::Duration;

/// Everything that can go wrong on an RTDE or secondary-interface connection.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RtdeError {
    #[error("{what} ({addr}): {reason}")]
    Io {
        what: &'static str,
        addr: String,
        reason: String,
    },
    #[error("the controller closed the {0} connection")]
    Closed(&'static str),
    #[error("no {what} from the controller within {timeout:?}")]
    Timeout {
        what: &'static str,
        timeout: Duration,
    },
    #[error("message size field {0} is below the 3-byte header (garbage on the stream)")]
    BadSize(usize),
    #[error("message of {0} bytes is beyond the 16-bit size field")]
    TooLong(usize),
    #[error("{what}: {len} bytes, expected {expected}")]
    Truncated {
        what: &'static str,
        len: usize,
        expected: usize,
    },
    #[error("{0}: the types are not text")]
    NotText(&'static str),
    #[error("data package for recipe {0}, which was never set up")]
    UnknownRecipe(u8),
    #[error("values do not match the recipe's types")]
    RecipeMismatch,
    #[error("the controller refused RTDE protocol version {0}")]
    VersionRefused(u16),
    #[error("the controller refused the {what}: {variables}")]
    RecipeRefused {
        what: &'static str,
        variables: String,
    },
    #[error("the controller refused to {0} the RTDE data synchronisation")]
    StartRefused(&'static str),
    #[error("unexpected message type {found:?} while waiting for {expected:?}")]
    UnexpectedMessage { found: char, expected: char },
}
