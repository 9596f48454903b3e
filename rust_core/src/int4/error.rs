//! Errors of the int4 kernels. `Input` names the weight, activation or dimension and what was
//! expected; `Internal` is a failure that valid input should never cause. Inside onnxruntime they
//! become the op's error status (`crate::ort_op`).

use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum Int4Error {
    /// Bad argument: names the tensor or dimension and the expected form.
    #[error("{arg}: {msg}")]
    Input { arg: String, msg: String },
    /// Something that should not happen with valid input.
    #[error("internal int4 kernel error: {0}")]
    Internal(String),
}

impl Int4Error {
    pub fn input(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Int4Error::Input {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, Int4Error>;
