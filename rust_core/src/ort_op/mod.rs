//! The Rust kernels as onnxruntime custom ops in the `gondola.cpu` domain, registered by loading
//! this library with `SessionOptions.register_custom_ops_library` (onnxruntime calls
//! `RegisterCustomOps` below). The runtime rewrites an int4 `llm` graph to them on the CPU
//! execution provider (gondola_rt/planner/cpu_kernels/):
//! - `MatMulQ4` (matmul_q4.rs): one `com.microsoft::MatMulNBits` of the supported form;
//! - `DecodeLayerQ4` and `DecodeHeadQ4` (decode.rs): a whole decoder layer, and the final norm
//!   + lm_head, for the decode branch's one token.
//!
//! Work is split over the session's intra-op threads (KernelContext_ParallelFor).

mod api;
mod decode;
mod error;
mod matmul_q4;
mod op;

use std::ffi::CStr;

use ort_sys::{OrtApiBase, OrtCustomOp, OrtErrorCode, OrtSessionOptions, OrtStatusPtr};

use api::{check, status};
use op::custom_op;

/// The oldest onnxruntime C API whose custom-op fields these ops fill (V2 create/compute).
const API_VERSION: u32 = 16;
pub const DOMAIN: &CStr = c"gondola.cpu";

pub use error::OrtOpError;
pub(crate) use error::Result as OpResult;

static MATMUL_Q4: OrtCustomOp = custom_op::<matmul_q4::MatMulQ4>();
static DECODE_LAYER_Q4: OrtCustomOp = custom_op::<decode::DecodeLayerQ4>();
static DECODE_HEAD_Q4: OrtCustomOp = custom_op::<decode::DecodeHeadQ4>();

/// onnxruntime's entry point for a custom-op library: adds the `gondola.cpu` domain to `options`.
///
/// # Safety
/// Called by onnxruntime with valid session options and its API base.
#[no_mangle]
pub unsafe extern "C" fn RegisterCustomOps(
    options: *mut OrtSessionOptions,
    api_base: *const OrtApiBase,
) -> OrtStatusPtr {
    // SAFETY: onnxruntime passes its API base, valid (or null) for the process's lifetime.
    let Some(base) = (unsafe { api_base.as_ref() }) else {
        return OrtStatusPtr::default();
    };
    // SAFETY: GetApi is onnxruntime's own function; it returns its static table or null.
    let api_ptr = unsafe { (base.GetApi)(API_VERSION) };
    // SAFETY: a non-null table returned by GetApi lives as long as the process.
    let Some(api) = (unsafe { api_ptr.as_ref() }) else {
        // No status can be made without the API. The session then fails on the unknown op; the
        // Python side checks the onnxruntime version before registering (gondola_rt/planner/cpu_kernels/).
        eprintln!("gondola.cpu: this onnxruntime does not offer C API version {API_VERSION} (needs onnxruntime >= 1.16)");
        return OrtStatusPtr::default();
    };
    let mut domain = std::ptr::null_mut();
    let steps = || -> OpResult<()> {
        // SAFETY: `options` is the caller's session options (this function's contract); the ops
        // are statics, and the domain, made here, is never released.
        unsafe {
            check(
                api,
                (api.CreateCustomOpDomain)(DOMAIN.as_ptr(), &mut domain),
                "CreateCustomOpDomain",
            )?;
            for op in [&MATMUL_Q4, &DECODE_LAYER_Q4, &DECODE_HEAD_Q4] {
                check(
                    api,
                    (api.CustomOpDomain_Add)(domain, op),
                    "CustomOpDomain_Add",
                )?;
            }
            // The domain must outlive every session made from `options`: it is never released.
            check(
                api,
                (api.AddCustomOpDomain)(options, domain),
                "AddCustomOpDomain",
            )
        }
    };
    // As every entry point onnxruntime calls: a panic becomes an error status, not an abort.
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(steps))
        .unwrap_or_else(|payload| Err(OrtOpError::Panicked(op::panic_message(payload.as_ref()))));
    match outcome {
        Ok(()) => OrtStatusPtr::default(),
        Err(e) => status(
            api,
            OrtErrorCode::ORT_FAIL,
            "RegisterCustomOps",
            &e.to_string(),
        ),
    }
}
