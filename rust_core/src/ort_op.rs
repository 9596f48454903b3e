//! The 4-bit decode matmul as an onnxruntime custom op, `gondola.cpu::MatMulQ4`, registered by
//! loading this library with `SessionOptions.register_custom_ops_library` (onnxruntime calls
//! `RegisterCustomOps` below). The runtime swaps it in for `com.microsoft::MatMulNBits` nodes of
//! the supported form on the CPU execution provider (gondola_rt/planner/q4_kernel.py).
//!
//! Inputs: A float [..., K], B uint8 [N, ceil(K/32), 16], scales float [N * ceil(K/32)] (or
//! [N, ceil(K/32)]); attributes K, N, bits (4), block_size (32). Output Y float [..., N].
//! Columns are split over the session's intra-op threads (KernelContext_ParallelFor).

use std::ffi::{c_char, c_void, CStr, CString};
use std::sync::atomic::{AtomicBool, Ordering};

use ort_sys::{
    ONNXTensorElementDataType, OrtApi, OrtApiBase, OrtCustomOp,
    OrtCustomOpInputOutputCharacteristic, OrtErrorCode, OrtKernelContext, OrtKernelInfo,
    OrtMemType, OrtSessionOptions, OrtStatusPtr, OrtValue,
};

use crate::q4_matmul::{gemv_columns, Q4Weights, QuantizedRow, BLOCK};

/// The oldest onnxruntime C API whose custom-op fields this op fills (V2 create/compute).
const API_VERSION: u32 = 16;
pub const DOMAIN: &CStr = c"gondola.cpu";
const OP_NAME: &CStr = c"MatMulQ4";
/// Columns per ParallelFor task.
const CHUNK: usize = 256;

/// A failure inside the op: the message onnxruntime reports, naming the input.
struct OpError(String);

impl From<crate::CoreError> for OpError {
    fn from(e: crate::CoreError) -> Self {
        OpError(e.to_string())
    }
}

fn status(api: &OrtApi, code: OrtErrorCode, msg: &str) -> OrtStatusPtr {
    let text = CString::new(format!("gondola.cpu::MatMulQ4: {msg}")).unwrap_or_default();
    // SAFETY: CreateStatus copies the message.
    unsafe { (api.CreateStatus)(code, text.as_ptr()) }
}

/// Turns a returned status into an error carrying its message (and releases it).
unsafe fn check(api: &OrtApi, s: OrtStatusPtr, what: &str) -> Result<(), OpError> {
    if s.0.is_null() {
        return Ok(());
    }
    let msg = CStr::from_ptr((api.GetErrorMessage)(s.0))
        .to_string_lossy()
        .into_owned();
    (api.ReleaseStatus)(s.0);
    Err(OpError(format!("{what}: {msg}")))
}

struct Kernel {
    api: &'static OrtApi,
    k: usize,
    n: usize,
}

unsafe fn attr(api: &OrtApi, info: *const OrtKernelInfo, name: &CStr) -> Result<i64, OpError> {
    let mut v = 0i64;
    check(
        api,
        (api.KernelInfoGetAttribute_int64)(info, name.as_ptr(), &mut v),
        &format!("attribute {name:?}"),
    )?;
    Ok(v)
}

unsafe fn create(api: &'static OrtApi, info: *const OrtKernelInfo) -> Result<Kernel, OpError> {
    let (k, n) = (attr(api, info, c"K")?, attr(api, info, c"N")?);
    let (bits, block) = (attr(api, info, c"bits")?, attr(api, info, c"block_size")?);
    if bits != 4 || block != BLOCK as i64 {
        return Err(OpError(format!(
            "supports bits=4 and block_size={BLOCK}, got bits={bits} block_size={block}"
        )));
    }
    if k <= 0 || n <= 0 {
        return Err(OpError(format!(
            "K and N must be positive, got K={k} N={n}"
        )));
    }
    Ok(Kernel {
        api,
        k: k as usize,
        n: n as usize,
    })
}

/// A tensor input: its shape and a slice over its data.
unsafe fn input<'a, T>(
    api: &OrtApi,
    ctx: *mut OrtKernelContext,
    index: usize,
    name: &str,
    want: ONNXTensorElementDataType,
) -> Result<(Vec<i64>, &'a [T]), OpError> {
    let mut value: *const OrtValue = std::ptr::null();
    check(
        api,
        (api.KernelContext_GetInput)(ctx, index, &mut value),
        name,
    )?;
    if value.is_null() {
        return Err(OpError(format!("input {name} is missing")));
    }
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
    if dtype != want {
        return Err(OpError(format!(
            "input {name} must be {want:?}, got {dtype:?}"
        )));
    }
    let count = shape
        .iter()
        .try_fold(1usize, |acc, &d| usize::try_from(d).ok().map(|d| acc * d));
    let count = count
        .ok_or_else(|| OpError(format!("input {name} has a negative dimension: {shape:?}")))?;
    let mut data: *mut c_void = std::ptr::null_mut();
    check(
        api,
        (api.GetTensorMutableData)(value as *mut OrtValue, &mut data),
        name,
    )?;
    let slice = if count == 0 {
        &[][..]
    } else {
        std::slice::from_raw_parts(data as *const T, count)
    };
    Ok((shape, slice))
}

/// What one ParallelFor task needs: raw pointers because onnxruntime calls back through C.
struct Task<'a> {
    row: &'a QuantizedRow,
    w: Q4Weights<'a>,
    y: *mut f32,
    failed: AtomicBool,
}

unsafe extern "system" fn run_chunk(data: *mut c_void, chunk: usize) {
    // SAFETY: `data` is the &Task passed to ParallelFor, alive for its duration; chunks write
    // disjoint column ranges of y.
    let task = &*(data as *const Task);
    let start = chunk * CHUNK;
    let end = task.w.n().min(start + CHUNK);
    let y = std::slice::from_raw_parts_mut(task.y.add(start), end - start);
    if gemv_columns(task.row, &task.w, start..end, y).is_err() {
        task.failed.store(true, Ordering::Release);
    }
}

unsafe fn compute(kernel: &Kernel, ctx: *mut OrtKernelContext) -> Result<(), OpError> {
    use ONNXTensorElementDataType::*;
    let api = kernel.api;
    let (a_shape, a) = input::<f32>(api, ctx, 0, "A", ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT)?;
    let (_, b) = input::<u8>(api, ctx, 1, "B", ONNX_TENSOR_ELEMENT_DATA_TYPE_UINT8)?;
    let (_, scales) = input::<f32>(api, ctx, 2, "scales", ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT)?;
    if a_shape.last().copied() != Some(kernel.k as i64) {
        return Err(OpError(format!(
            "input A must end in K={}, got shape {a_shape:?}",
            kernel.k
        )));
    }
    let w = Q4Weights::new(b, scales, kernel.n, kernel.k)?;
    let mut y_shape = a_shape.clone();
    if let Some(last) = y_shape.last_mut() {
        *last = kernel.n as i64;
    }
    let mut out: *mut OrtValue = std::ptr::null_mut();
    check(
        api,
        (api.KernelContext_GetOutput)(ctx, 0, y_shape.as_ptr(), y_shape.len(), &mut out),
        "Y",
    )?;
    let mut data: *mut c_void = std::ptr::null_mut();
    check(api, (api.GetTensorMutableData)(out, &mut data), "Y")?;
    let rows = a.len() / kernel.k;
    let mut row = QuantizedRow::new();
    let chunks = kernel.n.div_ceil(CHUNK);
    for r in 0..rows {
        row.quantize(&a[r * kernel.k..(r + 1) * kernel.k]);
        let task = Task {
            row: &row,
            w,
            y: (data as *mut f32).add(r * kernel.n),
            failed: AtomicBool::new(false),
        };
        let task_ptr = &task as *const Task as *mut c_void;
        if chunks == 1 {
            run_chunk(task_ptr, 0);
        } else {
            check(
                api,
                (api.KernelContext_ParallelFor)(ctx, run_chunk, chunks, 0, task_ptr),
                "ParallelFor",
            )?;
        }
        if task.failed.load(Ordering::Acquire) {
            return Err(OpError("a column range was rejected by the kernel".into()));
        }
    }
    Ok(())
}

unsafe extern "system" fn create_kernel_v2(
    _op: *const OrtCustomOp,
    api_in: *const OrtApi,
    info: *const OrtKernelInfo,
    kernel: *mut *mut c_void,
) -> OrtStatusPtr {
    // SAFETY: onnxruntime passes its static API table (of the version this op declares); it is
    // never null, and without it no error status could be made.
    let Some(api) = api_in.as_ref() else {
        return OrtStatusPtr::default();
    };
    match create(api, info) {
        Ok(k) => {
            *kernel = Box::into_raw(Box::new(k)) as *mut c_void;
            OrtStatusPtr::default()
        }
        Err(OpError(msg)) => status(api, OrtErrorCode::ORT_INVALID_ARGUMENT, &msg),
    }
}

unsafe extern "system" fn compute_v2(
    kernel: *mut c_void,
    ctx: *mut OrtKernelContext,
) -> OrtStatusPtr {
    // SAFETY: `kernel` is the Kernel create_kernel_v2 boxed.
    let kernel = &*(kernel as *const Kernel);
    match compute(kernel, ctx) {
        Ok(()) => OrtStatusPtr::default(),
        Err(OpError(msg)) => status(kernel.api, OrtErrorCode::ORT_INVALID_ARGUMENT, &msg),
    }
}

unsafe extern "system" fn destroy(kernel: *mut c_void) {
    if !kernel.is_null() {
        drop(Box::from_raw(kernel as *mut Kernel));
    }
}

unsafe extern "system" fn name(_: *const OrtCustomOp) -> *const c_char {
    OP_NAME.as_ptr()
}

unsafe extern "system" fn provider(_: *const OrtCustomOp) -> *const c_char {
    c"CPUExecutionProvider".as_ptr()
}

unsafe extern "system" fn input_type(_: *const OrtCustomOp, i: usize) -> ONNXTensorElementDataType {
    if i == 1 {
        ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_UINT8
    } else {
        ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT
    }
}

unsafe extern "system" fn input_count(_: *const OrtCustomOp) -> usize {
    3
}

unsafe extern "system" fn output_type(
    _: *const OrtCustomOp,
    _: usize,
) -> ONNXTensorElementDataType {
    ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT
}

unsafe extern "system" fn output_count(_: *const OrtCustomOp) -> usize {
    1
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

static OP: OrtCustomOp = OrtCustomOp {
    version: API_VERSION,
    CreateKernel: None,
    GetName: Some(name),
    GetExecutionProviderType: Some(provider),
    GetInputType: Some(input_type),
    GetInputTypeCount: Some(input_count),
    GetOutputType: Some(output_type),
    GetOutputTypeCount: Some(output_count),
    KernelCompute: None,
    KernelDestroy: Some(destroy),
    GetInputCharacteristic: Some(required),
    GetOutputCharacteristic: Some(required),
    GetInputMemoryType: Some(memory_type),
    GetVariadicInputMinArity: None,
    GetVariadicInputHomogeneity: None,
    GetVariadicOutputMinArity: None,
    GetVariadicOutputHomogeneity: None,
    CreateKernelV2: Some(create_kernel_v2),
    KernelComputeV2: Some(compute_v2),
    InferOutputShapeFn: None,
    GetStartVersion: None,
    GetEndVersion: None,
    GetMayInplace: None,
    ReleaseMayInplace: None,
    GetAliasMap: None,
    ReleaseAliasMap: None,
};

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
    let mut steps = || -> Result<(), OpError> {
        check(
            api,
            (api.CreateCustomOpDomain)(DOMAIN.as_ptr(), &mut domain),
            "CreateCustomOpDomain",
        )?;
        check(
            api,
            (api.CustomOpDomain_Add)(domain, &OP),
            "CustomOpDomain_Add",
        )?;
        // The domain must outlive every session made from `options`: it is never released.
        check(
            api,
            (api.AddCustomOpDomain)(options, domain),
            "AddCustomOpDomain",
        )
    };
    match steps() {
        Ok(()) => OrtStatusPtr::default(),
        Err(OpError(msg)) => status(api, OrtErrorCode::ORT_FAIL, &msg),
    }
}
