//! The op table onnxruntime reads for each op (`custom_op`): the `OpKind` trait an op implements
//! and the `extern "system"` callbacks onnxruntime calls. Every callback runs its body under
//! `catch_unwind`: a panic must not unwind into onnxruntime's C++ (that aborts the process, which
//! on a robot is the process holding the arm). A panic in create or compute becomes an
//! ORT_RUNTIME_EXCEPTION status naming the op, which onnxruntime raises from session creation or
//! `run`; one in a callback that returns no status gets a safe answer and a line on stderr.
//!
//! `GONDOLA_TEST_PANIC=create` or `=compute` in the environment makes every gondola.cpu kernel
//! created while it is set panic there on purpose, for tests of this path
//! (tests/test_ort_op_panic.py); nothing else reads it.

use std::any::Any;
use std::ffi::{c_char, c_void, CStr};
use std::panic::{catch_unwind, AssertUnwindSafe};

use ort_sys::{
    ONNXTensorElementDataType, OrtApi, OrtCustomOp, OrtCustomOpInputOutputCharacteristic,
    OrtErrorCode, OrtKernelContext, OrtKernelInfo, OrtMemType, OrtStatusPtr,
};

use super::api::status;
use super::{OpResult, OrtOpError, API_VERSION};

/// What an op declares to onnxruntime, beside its kernel.
pub(crate) trait OpKind {
    const NAME: &'static CStr;
    const INPUTS: &'static [ONNXTensorElementDataType];
    const OUTPUTS: usize;
    type Kernel;
    /// Reads the node's attributes (and constant inputs) and builds its kernel.
    ///
    /// # Safety
    /// `info` must be the kernel info onnxruntime passed to CreateKernelV2, valid for the call.
    unsafe fn create(api: &'static OrtApi, info: *const OrtKernelInfo) -> OpResult<Self::Kernel>;
    /// Runs the kernel on the context's inputs, writing its outputs.
    ///
    /// # Safety
    /// `ctx` must be the kernel context onnxruntime passed to KernelComputeV2, valid for the call.
    unsafe fn compute(kernel: &Self::Kernel, ctx: *mut OrtKernelContext) -> OpResult<()>;
    fn api(kernel: &Self::Kernel) -> &'static OrtApi;
}

/// The environment variable that makes kernels panic on purpose (module docs).
pub const TEST_PANIC_VAR: &str = "GONDOLA_TEST_PANIC";

/// Where a kernel created now panics on purpose: read once per kernel creation, never per run.
#[derive(Debug, Clone, Copy, PartialEq)]
enum TestPanic {
    None,
    Create,
    Compute,
}

impl TestPanic {
    fn from_env() -> TestPanic {
        match std::env::var(TEST_PANIC_VAR).as_deref() {
            Ok("create") => TestPanic::Create,
            Ok("compute") => TestPanic::Compute,
            _ => TestPanic::None,
        }
    }
}

/// What onnxruntime holds as the kernel: the op's kernel and its test switch.
struct Boxed<K> {
    kernel: K,
    panic_on_compute: bool,
}

fn op_name<K: OpKind>() -> String {
    K::NAME.to_string_lossy().into_owned()
}

/// The message of a panic payload (`panic!` with a literal or a formatted message).
pub(super) fn panic_message(payload: &(dyn Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    }
}

/// `f`'s status: null on success, INVALID_ARGUMENT with the error's message, RUNTIME_EXCEPTION
/// if it panicked.
fn guarded<K: OpKind>(api: &OrtApi, f: impl FnOnce() -> OpResult<()>) -> OrtStatusPtr {
    let (code, e) = match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => return OrtStatusPtr::default(),
        Ok(Err(e)) => (OrtErrorCode::ORT_INVALID_ARGUMENT, e),
        Err(payload) => (
            OrtErrorCode::ORT_RUNTIME_EXCEPTION,
            OrtOpError::Panicked(panic_message(payload.as_ref())),
        ),
    };
    status(api, code, &op_name::<K>(), &e.to_string())
}

/// `f`'s value, or `fallback` (and a line on stderr) if it panicked: for the callbacks that
/// return no status.
fn or_fallback<K: OpKind, T>(what: &str, fallback: T, f: impl FnOnce() -> T) -> T {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|payload| {
        eprintln!(
            "gondola.cpu::{}: {what} panicked: {}",
            op_name::<K>(),
            panic_message(payload.as_ref())
        );
        fallback
    })
}

/// # Safety
/// Called by onnxruntime: `api_in` is its API table, `info` the node's kernel info and `kernel`
/// where the new kernel goes, all valid for the call.
pub(super) unsafe extern "system" fn create_kernel_v2<K: OpKind>(
    _op: *const OrtCustomOp,
    api_in: *const OrtApi,
    info: *const OrtKernelInfo,
    kernel: *mut *mut c_void,
) -> OrtStatusPtr {
    // SAFETY: onnxruntime passes its static API table (of the version these ops declare); it is
    // never null, and without it no error status could be made.
    let Some(api) = (unsafe { api_in.as_ref() }) else {
        return OrtStatusPtr::default();
    };
    guarded::<K>(api, || {
        let test = TestPanic::from_env();
        assert!(
            test != TestPanic::Create,
            "{TEST_PANIC_VAR}=create: deliberate panic in kernel creation"
        );
        // SAFETY: `info` is the kernel info of this call (the caller's contract).
        let k = unsafe { K::create(api, info) }?;
        let boxed = Box::new(Boxed {
            kernel: k,
            panic_on_compute: test == TestPanic::Compute,
        });
        // SAFETY: `kernel` is onnxruntime's out-pointer for this call; it takes ownership of the
        // box and hands it back to compute_v2 and destroy.
        unsafe { *kernel = Box::into_raw(boxed).cast::<c_void>() };
        Ok(())
    })
}

/// # Safety
/// Called by onnxruntime with a kernel create_kernel_v2::<K> made and not yet destroyed, and the
/// run's kernel context.
pub(super) unsafe extern "system" fn compute_v2<K: OpKind>(
    kernel: *mut c_void,
    ctx: *mut OrtKernelContext,
) -> OrtStatusPtr {
    // SAFETY: `kernel` is the Boxed<K::Kernel> create_kernel_v2 made, alive until destroy.
    let boxed = unsafe { &*kernel.cast::<Boxed<K::Kernel>>() };
    guarded::<K>(K::api(&boxed.kernel), || {
        assert!(
            !boxed.panic_on_compute,
            "{TEST_PANIC_VAR}=compute: deliberate panic in compute"
        );
        // SAFETY: `ctx` is this run's kernel context (the caller's contract).
        unsafe { K::compute(&boxed.kernel, ctx) }
    })
}

/// # Safety
/// Called by onnxruntime once per kernel create_kernel_v2::<K> made (or with null).
pub(super) unsafe extern "system" fn destroy<K: OpKind>(kernel: *mut c_void) {
    if kernel.is_null() {
        return;
    }
    or_fallback::<K, ()>("destroy", (), || {
        // SAFETY: `kernel` is the box create_kernel_v2 leaked; onnxruntime destroys it once.
        drop(unsafe { Box::from_raw(kernel.cast::<Boxed<K::Kernel>>()) });
    });
}

// The schema callbacks: those that return a constant cannot panic; the one that indexes is
// guarded like the rest.

/// # Safety
/// Called by onnxruntime; the argument is unused.
pub(super) unsafe extern "system" fn name<K: OpKind>(_: *const OrtCustomOp) -> *const c_char {
    K::NAME.as_ptr()
}

/// # Safety
/// Called by onnxruntime; the argument is unused.
pub(super) unsafe extern "system" fn provider(_: *const OrtCustomOp) -> *const c_char {
    c"CPUExecutionProvider".as_ptr()
}

/// # Safety
/// Called by onnxruntime; the op pointer is unused.
pub(super) unsafe extern "system" fn input_type<K: OpKind>(
    _: *const OrtCustomOp,
    i: usize,
) -> ONNXTensorElementDataType {
    let undefined = ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_UNDEFINED;
    or_fallback::<K, _>("GetInputType", undefined, || {
        K::INPUTS.get(i).copied().unwrap_or(undefined)
    })
}

/// # Safety
/// Called by onnxruntime; the argument is unused.
pub(super) unsafe extern "system" fn input_count<K: OpKind>(_: *const OrtCustomOp) -> usize {
    K::INPUTS.len()
}

/// # Safety
/// Called by onnxruntime; the arguments are unused.
pub(super) unsafe extern "system" fn output_type(
    _: *const OrtCustomOp,
    _: usize,
) -> ONNXTensorElementDataType {
    ONNXTensorElementDataType::ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT
}

/// # Safety
/// Called by onnxruntime; the argument is unused.
pub(super) unsafe extern "system" fn output_count<K: OpKind>(_: *const OrtCustomOp) -> usize {
    K::OUTPUTS
}

/// # Safety
/// Called by onnxruntime; the arguments are unused.
pub(super) unsafe extern "system" fn required(
    _: *const OrtCustomOp,
    _: usize,
) -> OrtCustomOpInputOutputCharacteristic {
    OrtCustomOpInputOutputCharacteristic::INPUT_OUTPUT_REQUIRED
}

/// # Safety
/// Called by onnxruntime; the arguments are unused.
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
