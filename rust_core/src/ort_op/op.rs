//! The op table onnxruntime reads for each op (`custom_op`): the `OpKind` trait an op implements
//! and the `extern "system"` callbacks that onnxruntime calls, which turn the op's `Result`s into
//! onnxruntime statuses.

use std::ffi::{c_char, c_void, CStr};

use ort_sys::{
    ONNXTensorElementDataType, OrtApi, OrtCustomOp, OrtCustomOpInputOutputCharacteristic,
    OrtErrorCode, OrtKernelContext, OrtKernelInfo, OrtMemType, OrtStatusPtr,
};

use super::api::status;
use super::{OpResult, API_VERSION};

/// What an op declares to onnxruntime, beside its kernel.
pub(crate) trait OpKind {
    const NAME: &'static CStr;
    const INPUTS: &'static [ONNXTensorElementDataType];
    const OUTPUTS: usize;
    type Kernel;
    unsafe fn create(api: &'static OrtApi, info: *const OrtKernelInfo) -> OpResult<Self::Kernel>;
    unsafe fn compute(kernel: &Self::Kernel, ctx: *mut OrtKernelContext) -> OpResult<()>;
    fn api(kernel: &Self::Kernel) -> &'static OrtApi;
}

fn op_name<K: OpKind>() -> String {
    K::NAME.to_string_lossy().into_owned()
}

pub(super) unsafe extern "system" fn create_kernel_v2<K: OpKind>(
    _op: *const OrtCustomOp,
    api_in: *const OrtApi,
    info: *const OrtKernelInfo,
    kernel: *mut *mut c_void,
) -> OrtStatusPtr {
    // SAFETY: onnxruntime passes its static API table (of the version these ops declare); it is
    // never null, and without it no error status could be made.
    let Some(api) = api_in.as_ref() else {
        return OrtStatusPtr::default();
    };
    match K::create(api, info) {
        Ok(k) => {
            *kernel = Box::into_raw(Box::new(k)) as *mut c_void;
            OrtStatusPtr::default()
        }
        Err(e) => status(
            api,
            OrtErrorCode::ORT_INVALID_ARGUMENT,
            &op_name::<K>(),
            &e.to_string(),
        ),
    }
}

pub(super) unsafe extern "system" fn compute_v2<K: OpKind>(
    kernel: *mut c_void,
    ctx: *mut OrtKernelContext,
) -> OrtStatusPtr {
    // SAFETY: `kernel` is the K::Kernel create_kernel_v2 boxed.
    let kernel = &*(kernel as *const K::Kernel);
    match K::compute(kernel, ctx) {
        Ok(()) => OrtStatusPtr::default(),
        Err(e) => status(
            K::api(kernel),
            OrtErrorCode::ORT_INVALID_ARGUMENT,
            &op_name::<K>(),
            &e.to_string(),
        ),
    }
}

pub(super) unsafe extern "system" fn destroy<K: OpKind>(kernel: *mut c_void) {
    if !kernel.is_null() {
        drop(Box::from_raw(kernel as *mut K::Kernel));
    }
}

pub(super) unsafe extern "system" fn name<K: OpKind>(_: *const OrtCustomOp) -> *const c_char {
    K::NAME.as_ptr()
}

pub(super) unsafe extern "system" fn provider(_: *const OrtCustomOp) -> *const c_char {
    c"CPUExecutionProvider".as_ptr()
}

pub(super) unsafe extern "system" fn input_type<K: OpKind>(
    _: *const OrtCustomOp,
    i: usize,
) -> ONNXTensorElementDataType {
    K::INPUTS
        .get(i)
        .copied()
        .unwrap_or(ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_UNDEFINED)
}

pub(super) unsafe extern "system" fn input_count<K: OpKind>(_: *const OrtCustomOp) -> usize {
    K::INPUTS.len()
}

pub(super) unsafe extern "system" fn output_type(
    _: *const OrtCustomOp,
    _: usize,
) -> ONNXTensorElementDataType {
    ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT
}

pub(super) unsafe extern "system" fn output_count<K: OpKind>(_: *const OrtCustomOp) -> usize {
    K::OUTPUTS
}

pub(super) unsafe extern "system" fn required(
    _: *const OrtCustomOp,
    _: usize,
) -> OrtCustomOpInputOutputCharacteristic {
    OrtCustomOpInputOutputCharacteristic::INPUT_OUTPUT_REQUIRED
}

pub(super) unsafe extern "system" fn memory_type(_: *const OrtCustomOp, _: usize) -> OrtMemType {
    OrtMemType::OrtMemTypeDefault
}

/// The op table onnxruntime reads for op K (every output is float).
pub(super) const fn custom_op<K: OpKind>() -> OrtCustomOp {
    OrtCustomOp {
        version: API_VERSION,
        CreateKernel: None,
        GetName: Some(name::<K>),
        GetExecutionProviderType: Some(provider),
        GetInputType: Some(input_type::<K>),
        GetInputTypeCount: Some(input_count::<K>),
        GetOutputType: Some(output_type),
        GetOutputTypeCount: Some(output_count::<K>),
        KernelCompute: None,
        KernelDestroy: Some(destroy::<K>),
        GetInputCharacteristic: Some(required),
        GetOutputCharacteristic: Some(required),
        GetInputMemoryType: Some(memory_type),
        GetVariadicInputMinArity: None,
        GetVariadicInputHomogeneity: None,
        GetVariadicOutputMinArity: None,
        GetVariadicOutputHomogeneity: None,
        CreateKernelV2: Some(create_kernel_v2::<K>),
        KernelComputeV2: Some(compute_v2::<K>),
        InferOutputShapeFn: None,
        GetStartVersion: None,
        GetEndVersion: None,
        GetMayInplace: None,
        ReleaseMayInplace: None,
        GetAliasMap: None,
        ReleaseAliasMap: None,
    }
}
