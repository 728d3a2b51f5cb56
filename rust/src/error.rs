//! The core's error type. Every failure a caller can cause is a variant with context;
//! the core never panics on user input.

use thiserror::Error;

/// Errors raised by the simulation core.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CoreError {
    /// A parameter is outside its physical range (e.g. a non-positive inertia) or NaN.
    #[error("invalid parameter '{name}' = {value}: {reason}")]
    InvalidParameter {
        name: String,
        value: f64,
        reason: String,
    },
    /// A parameter name the core does not know (a misspelt key, for instance).
    #[error("unknown parameter '{name}'")]
    UnknownParameter { name: String },
    /// A required parameter was not given.
    #[error("missing parameter '{name}'")]
    MissingParameter { name: String },
    /// A table input (cam profile, polynomial) is malformed.
    #[error("invalid table '{name}': {reason}")]
    InvalidTable { name: String, reason: String },
    /// The integration produced NaN, inf or a runaway value.
    #[error("simulation diverged at t = {t:.6} s in signal '{signal}' (value {value})")]
    Diverged { t: f64, signal: String, value: f64 },
}

pub type CoreResult<T> = Result<T, CoreError>;

impl CoreError {
    pub fn invalid(name: &str, value: f64, reason: &str) -> Self {
        CoreError::InvalidParameter {
            name: name.to_string(),
            value,
            reason: reason.to_string(),
        }
    }
}
