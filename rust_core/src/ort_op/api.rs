//! Safe-ish wrappers over the onnxruntime C API calls the ops make: statuses to `Result`s,
//! attributes, typed input and output tensors, constant initialisers, and the session's intra-op
//! thread pool as a `Parallel`.

use std::any::Any;
use std::ffi::{c_void, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Mutex;

use ort_sys::{
    ONNXTensorElementDataType, OrtApi, OrtErrorCode, OrtKernelContext, OrtKernelInfo, OrtStatusPtr,
    OrtValue,
};

use super::{OpResult, OrtOpError};
use crate::int4::decode_layer::Parallel;

pub(crate) fn status(api: &OrtApi, code: OrtErrorCode, op: &str, msg: &str) -> OrtStatusPtr {
    let text = CString::new(format!("gondola.cpu::{op}: {msg}")).unwrap_or_default();
    // SAFETY: CreateStatus copies the message.
    unsafe { (api.CreateStatus)(code, text.as_ptr()) }
}

/// Turns a returned status into an error carrying its message (and releases it).
///
/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
pub(crate) unsafe fn check(api: &OrtApi, s: OrtStatusPtr, what: &str) -> OpResult<()> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        if s.0.is_null() {
            return Ok(());
        }
        let msg = CStr::from_ptr((api.GetErrorMessage)(s.0))
            .to_string_lossy()
            .into_owned();
        (api.ReleaseStatus)(s.0);
        Err(OrtOpError::Api {
            call: what.to_string(),
            msg,
        })
    }
}

/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
pub(crate) unsafe fn attr_i64(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    name: &CStr,
) -> OpResult<i64> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let mut v = 0i64;
        check(
            api,
            (api.KernelInfoGetAttribute_int64)(info, name.as_ptr(), &mut v),
            &format!("attribute {name:?}"),
        )?;
        Ok(v)
    }
}

/// A positive integer attribute.
///
/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
pub(crate) unsafe fn attr_size(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    name: &CStr,
) -> OpResult<usize> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let v = attr_i64(api, info, name)?;
        usize::try_from(v)
            .ok()
            .filter(|&v| v > 0)
            .ok_or_else(|| OrtOpError::Attribute {
                name: name.to_string_lossy().into_owned(),
                msg: format!("must be positive, got {v}"),
            })
    }
}

/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
pub(crate) unsafe fn attr_f32(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    name: &CStr,
) -> OpResult<f32> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let mut v = 0f32;
        check(
            api,
            (api.KernelInfoGetAttribute_float)(info, name.as_ptr(), &mut v),
            &format!("attribute {name:?}"),
        )?;
        Ok(v)
    }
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
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            if self.count == 0 {
                &[]
            } else {
                std::slice::from_raw_parts(self.data as *const T, self.count)
            }
        }
    }

    /// # Safety
    /// As `slice`, and nothing else may read or write the data while the slice lives.
    pub unsafe fn slice_mut<'a, T>(&self) -> &'a mut [T] {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            if self.count == 0 {
                &mut []
            } else {
                std::slice::from_raw_parts_mut(self.data as *mut T, self.count)
            }
        }
    }
}

/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
unsafe fn describe(
    api: &OrtApi,
    value: *const OrtValue,
    name: &str,
) -> OpResult<(ONNXTensorElementDataType, Tensor)> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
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
            Ok::<_, OrtOpError>(dims)
        })();
        (api.ReleaseTensorTypeAndShapeInfo)(info);
        let shape = shape?;
        let count = shape
            .iter()
            .try_fold(1usize, |acc, &d| usize::try_from(d).ok().map(|d| acc * d))
            .ok_or_else(|| OrtOpError::Tensor {
                tensor: name.to_string(),
                msg: format!("has a negative dimension: {shape:?}"),
            })?;
        let mut data: *mut c_void = std::ptr::null_mut();
        check(
            api,
            (api.GetTensorMutableData)(value.cast_mut(), &mut data),
            name,
        )?;
        Ok((dtype, Tensor { shape, count, data }))
    }
}

/// Input `index`, which must be of type `want`.
///
/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
pub(crate) unsafe fn input(
    api: &OrtApi,
    ctx: *mut OrtKernelContext,
    index: usize,
    name: &str,
    want: ONNXTensorElementDataType,
) -> OpResult<Tensor> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let mut value: *const OrtValue = std::ptr::null();
        check(
            api,
            (api.KernelContext_GetInput)(ctx, index, &mut value),
            name,
        )?;
        if value.is_null() {
            return Err(OrtOpError::input(name, "is missing"));
        }
        typed(api, value, name, want)
    }
}

/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
unsafe fn typed(
    api: &OrtApi,
    value: *const OrtValue,
    name: &str,
    want: ONNXTensorElementDataType,
) -> OpResult<Tensor> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let (dtype, t) = describe(api, value, &format!("input {name}"))?;
        if dtype != want {
            return Err(OrtOpError::input(
                name,
                format!("must be {want:?}, got {dtype:?}"),
            ));
        }
        Ok(t)
    }
}

/// Whether input `index` is a constant initialiser, known at kernel creation.
///
/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
pub(crate) unsafe fn is_constant(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    index: usize,
) -> OpResult<bool> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe { Ok(constant_value(api, info, index)?.is_some()) }
}

/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
unsafe fn constant_value(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    index: usize,
) -> OpResult<Option<*const OrtValue>> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let (mut constant, mut value) = (0, std::ptr::null::<OrtValue>());
        check(
            api,
            (api.KernelInfoGetConstantInput_tensor)(info, index, &mut constant, &mut value),
            "KernelInfoGetConstantInput_tensor",
        )?;
        Ok((constant != 0 && !value.is_null()).then_some(value))
    }
}

/// Constant input `index` of type `want`, read at kernel creation: the tensor is the session's
/// initialiser, which outlives the session's kernels.
///
/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
pub(crate) unsafe fn constant_input(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    index: usize,
    name: &str,
    want: ONNXTensorElementDataType,
) -> OpResult<Tensor> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        match constant_value(api, info, index)? {
            Some(value) => typed(api, value, name, want),
            None => Err(OrtOpError::input(name, "is not a constant initialiser")),
        }
    }
}

/// Output `index` allocated (or bound by the caller) with `shape`.
///
/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
pub(crate) unsafe fn output(
    api: &OrtApi,
    ctx: *mut OrtKernelContext,
    index: usize,
    name: &str,
    shape: &[i64],
) -> OpResult<Tensor> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let mut value: *mut OrtValue = std::ptr::null_mut();
        check(
            api,
            (api.KernelContext_GetOutput)(ctx, index, shape.as_ptr(), shape.len(), &mut value),
            name,
        )?;
        Ok(describe(api, value, &format!("output {name}"))?.1)
    }
}

/// Tasks over the session's intra-op thread pool.
pub(crate) struct OrtParallel<'a> {
    pub api: &'a OrtApi,
    pub ctx: *mut OrtKernelContext,
}

/// What ParallelFor hands each task: the task, and the first panic of any of them, which is
/// resumed on the calling thread (inside compute's guard) once all have run.
struct Tasks<'a> {
    task: &'a (dyn Fn(usize) + Sync),
    panic: Mutex<Option<Box<dyn Any + Send>>>,
}

/// # Safety
/// Called by onnxruntime's ParallelFor with the `data` OrtParallel::run passed, a `Tasks` alive
/// until ParallelFor returns.
unsafe extern "system" fn run_task(data: *mut c_void, i: usize) {
    // SAFETY: `data` is the &Tasks passed to ParallelFor, alive for its duration.
    let tasks = unsafe { &*(data as *const Tasks) };
    // A panic must not unwind into onnxruntime's thread pool (that aborts): keep it for run().
    if let Err(payload) = catch_unwind(AssertUnwindSafe(|| (tasks.task)(i))) {
        if let Ok(mut slot) = tasks.panic.lock() {
            slot.get_or_insert(payload);
        }
    }
}

impl Parallel for OrtParallel<'_> {
    fn run(&self, tasks: usize, task: &(dyn Fn(usize) + Sync)) {
        if tasks <= 1 {
            (0..tasks).for_each(task);
            return;
        }
        let shared = Tasks {
            task,
            panic: Mutex::new(None),
        };
        let data = std::ptr::from_ref::<Tasks>(&shared) as *mut c_void;
        // SAFETY: onnxruntime calls run_task(data, i) for every i < tasks and returns after all;
        // `shared` outlives the call.
        let failed = unsafe {
            check(
                self.api,
                (self.api.KernelContext_ParallelFor)(self.ctx, run_task, tasks, 0, data),
                "ParallelFor",
            )
        };
        if let Ok(Some(payload)) = shared.panic.into_inner() {
            std::panic::resume_unwind(payload);
        }
        if failed.is_err() {
            (0..tasks).for_each(task);
        }
    }
}
