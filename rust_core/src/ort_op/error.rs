//! Errors of the onnxruntime custom ops. Each becomes the error status the op returns, prefixed
//! with `gondola.cpu::<op>:`, which onnxruntime raises in Python from session creation (kernel
//! create) or `run` (compute); the message names the attribute or tensor and what was expected.

use thiserror::Error;

use crate::int4::Int4Error;

#[derive(Debug, Error)]
pub enum OrtOpError {
    /// An onnxruntime C API call failed; `msg` is onnxruntime's own message.
    #[error("{call}: {msg}")]
    Api { call: String, msg: String },
    /// An attribute is missing or out of range.
    #[error("attribute \"{name}\" {msg}")]
    Attribute { name: String, msg: String },
    /// An input or output (`tensor` is e.g. "input A") is missing, or of the wrong type or shape.
    #[error("{tensor} {msg}")]
    Tensor { tensor: String, msg: String },
    /// The node asks for a form the op does not implement (another bit width, a batch).
    #[error("{0}")]
    Unsupported(String),
    /// A weight input the int4 kernels reject.
    #[error("{name}: {source}")]
    Weight { name: String, source: Int4Error },
    /// The kernels rejected the inputs or failed.
    #[error(transparent)]
    Kernel(#[from] Int4Error),
    /// A kernel's scratch buffer lock was poisoned by a panic in an earlier run.
    #[error("scratch buffer poisoned by an earlier failure")]
    Poisoned,
    /// The op panicked: a bug, reported as an error instead of unwinding into onnxruntime.
    #[error("panicked: {0} (a bug in gondola_core; the session and process stay usable)")]
    Panicked(String),
}

impl OrtOpError {
    /// A bad input tensor `name`: "input {name} {msg}".
    pub fn input(name: &str, msg: impl Into<String>) -> Self {
        OrtOpError::Tensor {
            tensor: format!("input {name}"),
            msg: msg.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, OrtOpError>;
