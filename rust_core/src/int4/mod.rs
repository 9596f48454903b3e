//! The int4 decode kernels of the planner's LLM: `q4_matmul` (a 4-bit weight matmul on
//! onnxruntime's MatMulNBits layout) and `decode_layer` (a whole decoder layer and the final
//! norm + lm_head for one token). Pure Rust; `ort_op` exposes them to onnxruntime.

pub mod decode_layer;
pub mod error;
pub mod q4_matmul;

pub use error::{Int4Error, Result};
