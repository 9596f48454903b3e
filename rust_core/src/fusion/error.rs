//! Errors of the fusion core. The Python layer maps `Input` to `ValueError` and `Internal`
//! to `gondola_rt._core.FusionError`.

use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum CoreError {
    /// Bad argument: names the argument and the expected form.
    #[error("{arg}: {msg}")]
    Input { arg: String, msg: String },
    /// Something that should not happen with valid input.
    #[error("internal fusion error: {0}")]
    Internal(String),
}

impl CoreError {
    pub fn input(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        CoreError::Input {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, CoreError>;
