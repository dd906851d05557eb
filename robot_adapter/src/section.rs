//! A driver's own configuration section (`[hses]`, `[ur]`): parsed with unknown keys refused,
//! every key checked against its allowed range. The errors name `<section>.<key>`, so
//! [`crate::config`] turns them into file/key/range errors without knowing the driver.

use std::ops::RangeInclusive;

/// Why a driver's section was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SectionError {
    #[error("{section}.{key} = {value}: allowed {allowed}")]
    Invalid {
        /// The section, e.g. `hses`.
        section: &'static str,
        /// The key inside it, e.g. `timeout_ms`.
        key: &'static str,
        value: String,
        allowed: String,
    },
    #[error("[{section}]: {reason}")]
    Parse {
        section: &'static str,
        reason: String,
    },
}

/// A driver's section type: its name in robot.toml and its checks. Parsing and the range
/// checks are the same for every driver.
pub trait DriverSection: serde::de::DeserializeOwned {
    /// The section, e.g. `hses`.
    const NAME: &'static str;

    /// Checks every key; the error names the key and its allowed range.
    fn validate(&self) -> Result<(), SectionError>;

    /// `address` with every other key at its default.
    fn with_address(address: impl Into<String>) -> Self;

    /// Parses and validates a table (unknown keys are refused).
    fn from_table(table: &toml::Table) -> Result<Self, SectionError> {
        let c: Self = parse(Self::NAME, table)?;
        c.validate()?;
        Ok(c)
    }

    /// `key = v` of this section must lie in `r`.
    fn check_range<T>(key: &'static str, v: T, r: &RangeInclusive<T>) -> Result<(), SectionError>
    where
        T: PartialOrd + Copy + std::fmt::Display,
    {
        check_range(Self::NAME, key, v, r)
    }
}

/// `check_ranges!(self, key => RANGE, ...)` inside [`DriverSection::validate`]: each
/// `self.key` must lie in `RANGE`, checked in order. The error's key is the field's name, so the
/// config key and the field cannot drift apart.
macro_rules! check_ranges {
    ($s:ident, $($key:ident => $range:expr),+ $(,)?) => {
        $( Self::check_range(stringify!($key), $s.$key, &$range)?; )+
    };
}
pub(crate) use check_ranges;

/// A section with no address and every other key at its default: serde's default for a missing
/// key (`#[serde(default = "crate::section::unaddressed")]`); `validate` refuses the address.
pub fn unaddressed<T: DriverSection>() -> T {
    T::with_address(String::new())
}

/// Deserializes `table` as `section` (the type's serde rules refuse unknown keys).
pub fn parse<T: serde::de::DeserializeOwned>(
    section: &'static str,
    table: &toml::Table,
) -> Result<T, SectionError> {
    toml::Value::Table(table.clone())
        .try_into()
        .map_err(|e: toml::de::Error| SectionError::Parse {
            section,
            reason: e.message().to_owned(),
        })
}

/// `section.key = v` must lie in `r`.
pub fn check_range<T>(
    section: &'static str,
    key: &'static str,
    v: T,
    r: &RangeInclusive<T>,
) -> Result<(), SectionError>
where
    T: PartialOrd + Copy + std::fmt::Display,
{
    if r.contains(&v) {
        Ok(())
    } else {
        Err(SectionError::Invalid {
            section,
            key,
            value: v.to_string(),
            allowed: format!("[{}, {}]", r.start(), r.end()),
        })
    }
}
