//! Errors of the HSES codec and client.
//!
//! Status / added-status meanings are from the Yaskawa HSES manual ("FS100 Options Instructions
//! for High-Speed Ethernet Server Function", 160766-1CD, section "Added status"), as transcribed
//! in masayuki-kono/moto-hses `docs/specs/hses-protocol.md`.

use std::time::Duration;

use super::client::LostMoveReport;
use super::codec::{added, status};

/// Why bytes could not be encoded or decoded as an HSES datagram or payload.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    #[error("datagram of {len} bytes is shorter than the 32-byte header")]
    TooShort { len: usize },
    #[error("identifier {found:02x?} is not \"YERC\"")]
    BadIdentifier { found: [u8; 4] },
    #[error("header size field {0:#06x}, expected 0x0020")]
    BadHeaderSize(u16),
    #[error("payload size field says {declared} bytes but {actual} bytes follow the header")]
    PayloadSizeMismatch { declared: u16, actual: usize },
    #[error("payload of {0} bytes exceeds the 479-byte maximum")]
    PayloadTooLarge(usize),
    #[error("reserved byte 8 is {0}, expected 3")]
    BadReservedMagic(u8),
    #[error("reserved bytes 16..24 are not \"99999999\"")]
    BadReserved,
    #[error("ACK field is {found}, expected {expected}")]
    BadAck { found: u8, expected: u8 },
    #[error("division {0} is neither robot control (1) nor file control (2)")]
    BadDivision(u8),
    #[error("block number {0:#010x} in a request, expected 0")]
    BadBlockNumber(u32),
    #[error("{what}: payload of {len} bytes, expected {expected}")]
    PayloadLength {
        what: &'static str,
        len: usize,
        expected: usize,
    },
    #[error("{what}: invalid value {value}")]
    BadField { what: &'static str, value: i64 },
}

/// Everything that can go wrong talking to an HSES controller.
#[derive(Debug, thiserror::Error)]
pub enum HsesError {
    #[error("socket error: {0}")]
    Io(#[from] std::io::Error),
    #[error("malformed reply: {0}")]
    Codec(#[from] CodecError),
    #[error("no reply after {attempts} attempt(s) of {timeout:?} each")]
    Timeout { attempts: u32, timeout: Duration },

    // --- values refused before anything is sent ---
    #[error("{what} is not finite")]
    NonFinite { what: &'static str },
    #[error("{what} = {value} is outside the encodable range")]
    OutOfRange { what: &'static str, value: f64 },

    // --- controller replies with status != 0 ---
    #[error("controller: requested command is not defined (status 0x08)")]
    UndefinedCommand,
    #[error("controller: invalid data element number (status 0x09)")]
    InvalidElement,
    #[error("controller: the requested instance does not exist (status 0x28)")]
    NoSuchInstance,
    #[error("controller: alarm or error occurring (added status 0x2060)")]
    Alarm,
    #[error("controller: servo is off (added status {added_status:#06x})")]
    ServoOff { added_status: u16 },
    #[error("controller: not in remote/play mode (added status {added_status:#06x})")]
    NotRemote { added_status: u16 },
    #[error("controller: robot is on hold (added status {added_status:#06x})")]
    Hold { added_status: u16 },
    #[error("controller: manipulator operating (added status 0x2010)")]
    RobotOperating,
    #[error("controller: home position not registered (added status 0x3040)")]
    HomePositionNotRegistered,
    #[error("controller: servo power cannot be turned on (added status 0x3450)")]
    ServoPowerUnavailable,
    #[error(
        "controller refused: status {status:#04x}, added status {added_status:#06x} ({})",
        added::describe(*added_status).unwrap_or("undocumented code")
    )]
    Controller { status: u8, added_status: u16 },

    // --- client-level outcomes ---
    /// A move request got no reply and no motion was seen afterwards. The move was NOT resent;
    /// the robot may or may not execute it. See [`super::client`] for the rule.
    #[error("move reply lost and no motion seen; outcome unknown (not resent)")]
    MoveOutcomeUnknown(Box<LostMoveReport>),
    #[error("robot not settled within {0:?}")]
    SettleTimeout(Duration),
}

impl HsesError {
    /// Maps a non-zero reply status (and its added status) to a typed error.
    /// `added_status` is only meaningful when `status == 0x1F`.
    pub fn from_status(status: u8, added_status: u16) -> Self {
        match status {
            status::UNDEFINED_COMMAND => Self::UndefinedCommand,
            status::INVALID_ELEMENT => Self::InvalidElement,
            status::NO_SUCH_INSTANCE => Self::NoSuchInstance,
            status::ADDED_STATUS => match added_status {
                added::ALARM_OR_ERROR => Self::Alarm,
                added::SERVO_OFF | added::TURN_ON_SERVO_POWER => Self::ServoOff { added_status },
                added::INCORRECT_MODE | added::COMMAND_REMOTE_NOT_SET => {
                    Self::NotRemote { added_status }
                }
                added::HOLD_PENDANT
                | added::HOLD_PLAYBACK_PANEL
                | added::HOLD_EXTERNAL
                | added::HOLD_COMMAND => Self::Hold { added_status },
                added::MANIPULATOR_OPERATING => Self::RobotOperating,
                added::PERFORM_HOME_POSITIONING => Self::HomePositionNotRegistered,
                added::SERVO_POWER_CANNOT_BE_ON => Self::ServoPowerUnavailable,
                _ => Self::Controller {
                    status,
                    added_status,
                },
            },
            _ => Self::Controller {
                status,
                added_status,
            },
        }
    }
}
