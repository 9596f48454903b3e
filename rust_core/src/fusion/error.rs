//! Errors of the fusion core. `Input` is bad input and names the argument or array and what was
//! expected; `Internal` is a failure that valid input should never cause. Python sees both as
//! `gondola_rt.errors.FusionError` (a ValueError).

use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum FusionError {
    /// Bad argument: names the argument and the expected form.
    #[error("{arg}: {msg}")]
    Input { arg: String, msg: String },
    /// Something that should not happen with valid input.
    #[error("internal fusion error: {0}")]
    Internal(String),
}

impl FusionError {
    pub fn input(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        FusionError::Input {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, FusionError>;
