//! `gondola.cpu::MatMulQ4`: inputs A float [..., K], B uint8 [N, ceil(K/32), 16], scales float
//! [N * ceil(K/32)] (or [N, ceil(K/32)]); attributes K, N, bits (4), block_size (32). Output Y
//! float [..., N]: `com.microsoft::MatMulNBits` of that form, on the Rust kernel.

use std::ffi::CStr;

use ort_sys::{ONNXTensorElementDataType, OrtApi, OrtKernelContext, OrtKernelInfo};

use super::api::{attr_i64, attr_size, input, output, OrtParallel};
use super::op::OpKind;
use super::{OpResult, OrtOpError};
use crate::int4::decode_layer::gemv;
use crate::int4::q4_matmul::{Q4Weights, QuantizedRow, BLOCK};

use ONNXTensorElementDataType::{
    ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT as F32, ONNX_TENSOR_ELEMENT_DATA_TYPE_UINT8 as U8,
};

pub(crate) struct MatMulQ4;

pub(crate) struct Kernel {
    api: &'static OrtApi,
    k: usize,
    n: usize,
}

impl OpKind for MatMulQ4 {
    const NAME: &'static CStr = c"MatMulQ4";
    const INPUTS: &'static [ONNXTensorElementDataType] = &[F32, U8, F32];
    const OUTPUTS: usize = 1;
    type Kernel = Kernel;

    /// # Safety
    /// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
    /// passed to the create or compute call in progress.
    unsafe fn create(api: &'static OrtApi, info: *const OrtKernelInfo) -> OpResult<Kernel> {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let (bits, block) = (
                attr_i64(api, info, c"bits")?,
                attr_i64(api, info, c"block_size")?,
            );
            if bits != 4 || block != BLOCK as i64 {
                return Err(OrtOpError::Unsupported(format!(
                    "supports bits=4 and block_size={BLOCK}, got bits={bits} block_size={block}"
                )));
            }
            let (k, n) = (attr_size(api, info, c"K")?, attr_size(api, info, c"N")?);
            Ok(Kernel { api, k, n })
        }
    }

    /// # Safety
    /// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
    /// passed to the create or compute call in progress.
    unsafe fn compute(kernel: &Kernel, ctx: *mut OrtKernelContext) -> OpResult<()> {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let api = kernel.api;
            let a_t = input(api, ctx, 0, "A", F32)?;
            let b = input(api, ctx, 1, "B", U8)?.slice::<u8>();
            let scales = input(api, ctx, 2, "scales", F32)?.slice::<f32>();
            if a_t.shape.last().copied() != Some(kernel.k as i64) {
                return Err(OrtOpError::input(
                    "A",
                    format!("must end in K={}, got shape {:?}", kernel.k, a_t.shape),
                ));
            }
            let w = Q4Weights::new(b, scales, kernel.n, kernel.k)?;
            let mut y_shape = a_t.shape.clone();
            if let Some(last) = y_shape.last_mut() {
                *last = kernel.n as i64;
            }
            let a = a_t.slice::<f32>();
            let y = output(api, ctx, 0, "Y", &y_shape)?.slice_mut::<f32>();
            let par = OrtParallel { api, ctx };
            let mut row = QuantizedRow::new();
            for (a_row, y_row) in a.chunks_exact(kernel.k).zip(y.chunks_exact_mut(kernel.n)) {
                row.quantize(a_row);
                gemv(&par, &row, &w, y_row)?;
            }
            Ok(())
        }
    }

    fn api(kernel: &Kernel) -> &'static OrtApi {
        kernel.api
    }
}
