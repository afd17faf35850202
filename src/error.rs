//! Typed errors of the library. The binary prints them as one line and exits with code 2.

use thiserror::Error;

/// Everything the library refuses to do, with enough context to fix the input.
#[derive(Debug, Error)]
pub enum Error {
    /// A parameter is out of its domain (NaN, negative, inverted bounds, ...).
    #[error("invalid {name}: {reason}")]
    Invalid { name: String, reason: String },
    /// An input file could not be read or parsed.
    #[error("{path}: {reason}")]
    Input { path: String, reason: String },
    /// A GPU adapter, device or shader failed.
    #[error("gpu: {0}")]
    Gpu(String),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn invalid(name: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Invalid {
            name: name.into(),
            reason: reason.into(),
        }
    }

    pub fn input(path: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Input {
            path: path.into(),
            reason: reason.into(),
        }
    }
}

/// Fails unless `value` is finite.
pub fn finite(name: &str, value: f64) -> Result<f64> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(Error::invalid(
            name,
            format!("{value} is not a finite number"),
        ))
    }
}

/// Fails unless `value` is finite and > 0.
pub fn positive(name: &str, value: f64) -> Result<f64> {
    finite(name, value)?;
    if value > 0.0 {
        Ok(value)
    } else {
        Err(Error::invalid(name, format!("{value} must be > 0")))
    }
}

/// Fails unless `value` is finite and >= 0.
pub fn non_negative(name: &str, value: f64) -> Result<f64> {
    finite(name, value)?;
    if value >= 0.0 {
        Ok(value)
    } else {
        Err(Error::invalid(name, format!("{value} must be >= 0")))
    }
}
