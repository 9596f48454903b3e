//! gondola_core: multi-view RGB-D fusion and point labelling for gondola-rt, and the PTv3 index
//! tensors of the motion policy graph (`ptv3_index`, docs/policy.md).
//!
//! Pure Rust; the PyO3 bindings (`gondola_rt._core`) live in `python.rs` behind the `python`
//! feature. Semantics are specified in `docs/fusion.md` and mirrored by the numpy reference in
//! `tests/fusion_reference.py`.

pub mod error;
pub mod fusion;
pub mod int4;
pub mod ptv3;

#[cfg(feature = "ort-ops")]
pub mod ort_op;
#[cfg(feature = "python")]
mod python;

pub use error::{CoreError, Result};
