//! The Rust kernels as onnxruntime custom ops in the `gondola.cpu` domain, registered by loading
//! this library with `SessionOptions.register_custom_ops_library` (onnxruntime calls
//! `RegisterCustomOps` below). The runtime rewrites an int4 `llm` graph to them on the CPU
//! execution provider (gondola_rt/planner/q4_kernel.py):
//! - `MatMulQ4` (matmul_q4.rs): one `com.microsoft::MatMulNBits` of the supported form;
//! - `DecodeLayerQ4` and `DecodeHeadQ4` (decode.rs): a whole decoder layer, and the final norm
//!   + lm_head, for the decode branch's one token.
//!
//! Work is split over the session's intra-op threads (KernelContext_ParallelFor).

mod decode;
mod matmul_q4;

use std::ffi::{c_char, c_void, CStr, CString};

use ort_sys::{
    ONNXTensorElementDataType, OrtApi, OrtApiBase, OrtCustomOp,
    OrtCustomOpInputOutputCharacteristic, OrtErrorCode, OrtKernelContext, OrtKernelInfo,
    OrtMemType, OrtSessionOptions, OrtStatusPtr, OrtValue,
};

use crate::decode_layer::Parallel;

/// The oldest onnxruntime C API whose custom-op fields these ops fill (V2 create/compute).
const API_VERSION: u32 = 16;
pub const DOMAIN: &CStr = c"gondola.cpu";

/// A failure inside an op: the message onnxruntime reports, naming the input.
pub(crate) struct OpError(pub String);

impl From<crate::CoreError> for OpError {
    fn from(e: crate::CoreError) -> Self {
        OpError(e.to_string())
    }
}

pub(crate) type OpResult<T> = Result<T, OpError>;

fn status(api: &OrtApi, code: OrtErrorCode, op: &str, msg: &str) -> OrtStatusPtr {
    let text = CString::new(format!("gondola.cpu::{op}: {msg}")).unwrap_or_default();
    // SAFETY: CreateStatus copies the message.
    unsafe { (api.CreateStatus)(code, text.as_ptr()) }
}

/// Turns a returned status into an error carrying its message (and releases it).
pub(crate) unsafe fn check(api: &OrtApi, s: OrtStatusPtr, what: &str) -> OpResult<()> {
    if s.0.is_null() {
        return Ok(());
    }
    let msg = CStr::from_ptr((api.GetErrorMessage)(s.0))
        .to_string_lossy()
        .into_owned();
    (api.ReleaseStatus)(s.0);
    Err(OpError(format!("{what}: {msg}")))
}

pub(crate) unsafe fn attr_i64(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    name: &CStr,
) -> OpResult<i64> {
    let mut v = 0i64;
    check(
        api,
        (api.KernelInfoGetAttribute_int64)(info, name.as_ptr(), &mut v),
        &format!("attribute {name:?}"),
    )?;
    Ok(v)
}

/// A positive integer attribute.
pub(crate) unsafe fn attr_size(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    name: &CStr,
) -> OpResult<usize> {
    let v = attr_i64(api, info, name)?;
    usize::try_from(v)
        .ok()
        .filter(|&v| v > 0)
        .ok_or_else(|| OpError(format!("attribute {name:?} must be positive, got {v}")))
}

pub(crate) unsafe fn attr_f32(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    name: &CStr,
) -> OpResult<f32> {
    let mut v = 0f32;
    check(
        api,
        (api.KernelInfoGetAttribute_float)(info, name.as_ptr(), &mut v),
        &format!("attribute {name:?}"),
    )?;
    Ok(v)
}

/// A tensor's shape, element count and data pointer.
pub(crate) struct Tensor {
    pub shape: Vec<i64>,
    pub count: usize,
    pub data: *mut c_void,
}

impl Tensor {
    /// # Safety
    /// The tensor must hold `count` elements of T and stay alive for 'a.
    pub unsafe fn slice<'a, T>(&self) -> &'a [T] {
        if self.count == 0 {
            &[]
        } else {
            std::slice::from_raw_parts(self.data as *const T, self.count)
        }
    }

    /// # Safety
    /// As `slice`, and nothing else may read or write the data while the slice lives.
    pub unsafe fn slice_mut<'a, T>(&self) -> &'a mut [T] {
        if self.count == 0 {
            &mut []
        } else {
            std::slice::from_raw_parts_mut(self.data as *mut T, self.count)
        }
    }
}

unsafe fn describe(
    api: &OrtApi,
    value: *const OrtValue,
    name: &str,
) -> OpResult<(ONNXTensorElementDataType, Tensor)> {
    let mut info = std::ptr::null_mut();
    check(api, (api.GetTensorTypeAndShape)(value, &mut info), name)?;
    let mut dtype = ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_UNDEFINED;
    let mut rank = 0usize;
    let shape = (|| {
        check(api, (api.GetTensorElementType)(info, &mut dtype), name)?;
        check(api, (api.GetDimensionsCount)(info, &mut rank), name)?;
        let mut dims = vec![0i64; rank];
        check(
            api,
            (api.GetDimensions)(info, dims.as_mut_ptr(), rank),
            name,
        )?;
        Ok::<_, OpError>(dims)
    })();
    (api.ReleaseTensorTypeAndShapeInfo)(info);
    let shape = shape?;
    let count = shape
        .iter()
        .try_fold(1usize, |acc, &d| usize::try_from(d).ok().map(|d| acc * d))
        .ok_or_else(|| OpError(format!("{name} has a negative dimension: {shape:?}")))?;
    let mut data: *mut c_void = std::ptr::null_mut();
    check(
        api,
        (api.GetTensorMutableData)(value as *mut OrtValue, &mut data),
        name,
    )?;
    Ok((dtype, Tensor { shape, count, data }))
}

/// Input `index`, which must be of type `want`.
pub(crate) unsafe fn input(
    api: &OrtApi,
    ctx: *mut OrtKernelContext,
    index: usize,
    name: &str,
    want: ONNXTensorElementDataType,
) -> OpResult<Tensor> {
    let mut value: *const OrtValue = std::ptr::null();
    check(
        api,
        (api.KernelContext_GetInput)(ctx, index, &mut value),
        name,
    )?;
    if value.is_null() {
        return Err(OpError(format!("input {name} is missing")));
    }
    typed(api, value, name, want)
}

unsafe fn typed(
    api: &OrtApi,
    value: *const OrtValue,
    name: &str,
    want: ONNXTensorElementDataType,
) -> OpResult<Tensor> {
    let (dtype, t) = describe(api, value, &format!("input {name}"))?;
    if dtype != want {
        return Err(OpError(format!(
            "input {name} must be {want:?}, got {dtype:?}"
        )));
    }
    Ok(t)
}

/// Whether input `index` is a constant initialiser, known at kernel creation.
pub(crate) unsafe fn is_constant(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    index: usize,
) -> OpResult<bool> {
    Ok(constant_value(api, info, index)?.is_some())
}

unsafe fn constant_value(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    index: usize,
) -> OpResult<Option<*const OrtValue>> {
    let (mut constant, mut value) = (0, std::ptr::null::<OrtValue>());
    check(
        api,
        (api.KernelInfoGetConstantInput_tensor)(info, index, &mut constant, &mut value),
        "KernelInfoGetConstantInput_tensor",
    )?;
    Ok((constant != 0 && !value.is_null()).then_some(value))
}

/// Constant input `index` of type `want`, read at kernel creation: the tensor is the session's
/// initialiser, which outlives the session's kernels.
pub(crate) unsafe fn constant_input(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    index: usize,
    name: &str,
    want: ONNXTensorElementDataType,
) -> OpResult<Tensor> {
    match constant_value(api, info, index)? {
        Some(value) => typed(api, value, name, want),
        None => Err(OpError(format!(
            "input {name} is not a constant initialiser"
        ))),
    }
}

/// Output `index` allocated (or bound by the caller) with `shape`.
pub(crate) unsafe fn output(
    api: &OrtApi,
    ctx: *mut OrtKernelContext,
    index: usize,
    name: &str,
    shape: &[i64],
) -> OpResult<Tensor> {
    let mut value: *mut OrtValue = std::ptr::null_mut();
    check(
        api,
        (api.KernelContext_GetOutput)(ctx, index, shape.as_ptr(), shape.len(), &mut value),
        name,
    )?;
    Ok(describe(api, value, &format!("output {name}"))?.1)
}

/// Tasks over the session's intra-op thread pool.
pub(crate) struct OrtParallel<'a> {
    pub api: &'a OrtApi,
    pub ctx: *mut OrtKernelContext,
}

unsafe extern "system" fn run_task(data: *mut c_void, i: usize) {
    // SAFETY: `data` is the &&dyn Fn passed to ParallelFor, alive for its duration.
    let task = &*(data as *const &(dyn Fn(usize) + Sync));
    task(i);
}

impl Parallel for OrtParallel<'_> {
    fn run(&self, tasks: usize, task: &(dyn Fn(usize) + Sync)) {
        if tasks <= 1 {
            (0..tasks).for_each(task);
            return;
        }
        let data = &task as *const &(dyn Fn(usize) + Sync) as *mut c_void;
        // SAFETY: onnxruntime calls run_task(data, i) for every i < tasks and returns after all.
        let failed = unsafe {
            check(
                self.api,
                (self.api.KernelContext_ParallelFor)(self.ctx, run_task, tasks, 0, data),
                "ParallelFor",
            )
        };
        if failed.is_err() {
            (0..tasks).for_each(task);
        }
    }
}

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

unsafe extern "system" fn create_kernel_v2<K: OpKind>(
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
        Err(OpError(msg)) => status(
            api,
            OrtErrorCode::ORT_INVALID_ARGUMENT,
            &op_name::<K>(),
            &msg,
        ),
    }
}

unsafe extern "system" fn compute_v2<K: OpKind>(
    kernel: *mut c_void,
    ctx: *mut OrtKernelContext,
) -> OrtStatusPtr {
    // SAFETY: `kernel` is the K::Kernel create_kernel_v2 boxed.
    let kernel = &*(kernel as *const K::Kernel);
    match K::compute(kernel, ctx) {
        Ok(()) => OrtStatusPtr::default(),
        Err(OpError(msg)) => status(
            K::api(kernel),
            OrtErrorCode::ORT_INVALID_ARGUMENT,
            &op_name::<K>(),
            &msg,
        ),
    }
}

unsafe extern "system" fn destroy<K: OpKind>(kernel: *mut c_void) {
    if !kernel.is_null() {
        drop(Box::from_raw(kernel as *mut K::Kernel));
    }
}

unsafe extern "system" fn name<K: OpKind>(_: *const OrtCustomOp) -> *const c_char {
    K::NAME.as_ptr()
}

unsafe extern "system" fn provider(_: *const OrtCustomOp) -> *const c_char {
    c"CPUExecutionProvider".as_ptr()
}

unsafe extern "system" fn input_type<K: OpKind>(
    _: *const OrtCustomOp,
    i: usize,
) -> ONNXTensorElementDataType {
    K::INPUTS
        .get(i)
        .copied()
        .unwrap_or(ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_UNDEFINED)
}

unsafe extern "system" fn input_count<K: OpKind>(_: *const OrtCustomOp) -> usize {
    K::INPUTS.len()
}

unsafe extern "system" fn output_type(
    _: *const OrtCustomOp,
    _: usize,
) -> ONNXTensorElementDataType {
    ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT
}

unsafe extern "system" fn output_count<K: OpKind>(_: *const OrtCustomOp) -> usize {
    K::OUTPUTS
}

unsafe extern "system" fn required(
    _: *const OrtCustomOp,
    _: usize,
) -> OrtCustomOpInputOutputCharacteristic {
    OrtCustomOpInputOutputCharacteristic::INPUT_OUTPUT_REQUIRED
}

unsafe extern "system" fn memory_type(_: *const OrtCustomOp, _: usize) -> OrtMemType {
    OrtMemType::OrtMemTypeDefault
}

/// The op table onnxruntime reads for op K (every output is float).
const fn custom_op<K: OpKind>() -> OrtCustomOp {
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
    let Some(base) = api_base.as_ref() else {
        return OrtStatusPtr::default();
    };
    let api_ptr = (base.GetApi)(API_VERSION);
    let Some(api) = api_ptr.as_ref() else {
        // No status can be made without the API. The session then fails on the unknown op; the
        // Python side checks the onnxruntime version before registering (gondola_rt/planner/q4_kernel.py).
        eprintln!("gondola.cpu: this onnxruntime does not offer C API version {API_VERSION} (needs onnxruntime >= 1.16)");
        return OrtStatusPtr::default();
    };
    let mut domain = std::ptr::null_mut();
    let mut steps = || -> OpResult<()> {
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
    };
    match steps() {
        Ok(()) => OrtStatusPtr::default(),
        Err(OpError(msg)) => status(api, OrtErrorCode::ORT_FAIL, "RegisterCustomOps", &msg),
    }
}
