//! gondola_core: the Rust core of gondola-rt, one module per domain.
//!
//! - `fusion`: multi-view RGB-D fusion and point labelling (docs/fusion.md; the numpy reference
//!   is `tests/fusion_reference.py`);
//! - `ptv3`: the PTv3 index tensors of the motion policy graph (docs/policy.md);
//! - `int4`: the int4 decode kernels of the planner's LLM (docs/bundle.md);
//! - `ort_op` (feature `ort-ops`): those kernels as onnxruntime custom ops;
//! - `python` (feature `python`): the PyO3 bindings, `gondola_rt._core`.
//!
//! Each domain has its own error enum; the bindings raise them as the classes of
//! `gondola_rt.errors`.

pub mod fusion;
pub mod int4;
pub mod ptv3;

#[cfg(feature = "ort-ops")]
pub mod ort_op;
#[cfg(feature = "python")]
mod python;
