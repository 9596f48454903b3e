//! `gondola.cpu::DecodeLayerQ4` and `gondola.cpu::DecodeHeadQ4`: the decode branch of an int4
//! `llm` graph as one op per decoder layer plus one for the final norm and lm_head
//! (crate::int4::decode_layer has the semantics). B = S = 1 only: the runtime puts them in the branch
//! that runs for one position.
//!
//! DecodeLayerQ4 inputs: 0 hidden [1,1,H], 1 attention_mask int64 [1,L] (its sum is the number of
//! visible rows), 2 position_ids int64 [1,1], 3/4 past key/value [1,kv,capacity,head_dim],
//! 5/6 input/post-attention norm weights [H], then MatMulNBits B (uint8) and scales (float) for
//! q, k, v (each followed by its bias [N]), o, gate, up, down, then the RoPE cos and sin tables
//! [positions, head_dim/2]. Attributes: hidden_size, heads, kv_heads, head_dim,
//! intermediate_size, epsilon. Outputs: 0 hidden [1,1,H], 1/2 present key/value — the past with
//! row L-1 written; when the caller binds one buffer as both past and present (as the runtime's
//! decoder does) only that row is written, otherwise the past is copied first.
//!
//! DecodeHeadQ4 inputs: 0 hidden [1,1,H], 1 norm weight [H], 2/3 lm_head B and scales;
//! attributes hidden_size, vocab_size, epsilon. Outputs: 0 logits [1,1,V], 1 hidden_states
//! [1,1,H] (after the norm).

use std::ffi::CStr;
use std::sync::Mutex;

use ort_sys::{ONNXTensorElementDataType, OrtApi, OrtKernelContext, OrtKernelInfo};

use super::api::{
    attr_f32, attr_size, constant_input, input, is_constant, output, OrtParallel, Tensor,
};
use super::op::OpKind;
use super::{OpResult, OrtOpError};
use crate::int4::decode_layer::{
    check_eps, decode_head, decode_layer, LayerCache, LayerDims, LayerWeights, Rope, Scratch,
};
use crate::int4::q4_matmul::{Q4Weights, QuantizedRow, BLOCK};

use ONNXTensorElementDataType::{
    ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT as F32, ONNX_TENSOR_ELEMENT_DATA_TYPE_INT64 as I64,
    ONNX_TENSOR_ELEMENT_DATA_TYPE_UINT8 as U8,
};

/// The hidden state of one token of batch 1: [1, 1, H].
///
/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
unsafe fn one_token(api: &OrtApi, ctx: *mut OrtKernelContext, hidden: usize) -> OpResult<Tensor> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let t = input(api, ctx, 0, "hidden", F32)?;
        if t.shape != [1, 1, hidden as i64] {
            return Err(OrtOpError::Unsupported(format!(
                "runs one token of batch 1: input hidden must be [1, 1, {hidden}], got {:?}",
                t.shape
            )));
        }
        Ok(t)
    }
}

/// Reads input `index`, named `name`, of the given type: per run from the kernel context, or
/// once at kernel creation from the constant initialisers.
type Fetch<'f> = dyn Fn(usize, &str, ONNXTensorElementDataType) -> OpResult<Tensor> + 'f;

/// MatMulNBits weight `name` (B at `index`, scales at index + 1) with K = `k`; N from B's shape.
///
/// # Safety
/// The tensors `fetch` returns must stay alive and unwritten for 'a: this run's inputs, or
/// the session's initialisers (which outlive its kernels).
unsafe fn q4_input<'a>(
    fetch: &Fetch,
    index: usize,
    name: &str,
    k: usize,
) -> OpResult<Q4Weights<'a>> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let b = fetch(index, &format!("{name}.B"), U8)?;
        let scales = fetch(index + 1, &format!("{name}.scales"), F32)?;
        let blocks = k.div_ceil(BLOCK) as i64;
        let n = match b.shape.as_slice() {
            [n, b1, 16] if *b1 == blocks && *n > 0 => *n as usize,
            s => {
                return Err(OrtOpError::input(
                    &format!("{name}.B"),
                    format!("must be [N, {blocks}, 16] for K={k}, got {s:?}"),
                ))
            }
        };
        Q4Weights::new(b.slice::<u8>(), scales.slice::<f32>(), n, k).map_err(|source| {
            OrtOpError::Weight {
                name: name.to_string(),
                source,
            }
        })
    }
}

/// Output `index`, the past cache with the new row to be written: one buffer bound as past and
/// present already holds the past rows; otherwise the past is copied in (and never read through
/// `past` afterwards, since `present` may alias it).
///
/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to the create or compute call in progress.
/// `past` must be this run's past tensor of f32 with `past.count` elements.
unsafe fn present<'a>(
    api: &OrtApi,
    ctx: *mut OrtKernelContext,
    index: usize,
    name: &str,
    past: &Tensor,
) -> OpResult<&'a mut [f32]> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let present = output(api, ctx, index, name, &past.shape)?;
        if present.data != past.data {
            std::ptr::copy_nonoverlapping(
                past.data as *const f32,
                present.data as *mut f32,
                past.count,
            );
        }
        Ok(present.slice_mut::<f32>())
    }
}

/// # Safety
/// The tensors `fetch` returns must stay alive and unwritten for 'a: this run's inputs, or
/// the session's initialisers (which outlive its kernels).
unsafe fn floats<'a>(fetch: &Fetch, index: usize, name: &str) -> OpResult<&'a [f32]> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe { Ok(fetch(index, name, F32)?.slice::<f32>()) }
}

/// A layer's inputs from the norms on (weights and RoPE tables), the same on every run.
struct LayerInputs<'a> {
    weights: LayerWeights<'a>,
    rope: Rope<'a>,
}

/// Input index of the first of LayerInputs (input_norm).
const FIRST_WEIGHT: usize = 5;

/// # Safety
/// The tensors `fetch` returns must stay alive and unwritten for 'a: this run's inputs, or
/// the session's initialisers (which outlive its kernels).
unsafe fn layer_inputs<'a>(fetch: &Fetch, d: &LayerDims) -> OpResult<LayerInputs<'a>> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let q_width = d.heads * d.head_dim;
        let weights = LayerWeights {
            input_norm: floats(fetch, 5, "input_norm")?,
            post_norm: floats(fetch, 6, "post_norm")?,
            q: q4_input(fetch, 7, "q", d.hidden)?,
            q_bias: floats(fetch, 9, "q.bias")?,
            k: q4_input(fetch, 10, "k", d.hidden)?,
            k_bias: floats(fetch, 12, "k.bias")?,
            v: q4_input(fetch, 13, "v", d.hidden)?,
            v_bias: floats(fetch, 15, "v.bias")?,
            o: q4_input(fetch, 16, "o", q_width)?,
            gate: q4_input(fetch, 18, "gate", d.hidden)?,
            up: q4_input(fetch, 20, "up", d.hidden)?,
            down: q4_input(fetch, 22, "down", d.intermediate)?,
        };
        weights.check(d)?;
        let rope = Rope::new(
            floats(fetch, 24, "cos")?,
            floats(fetch, 25, "sin")?,
            d.head_dim,
        )?;
        Ok(LayerInputs { weights, rope })
    }
}

/// The inputs `first..` read once at kernel creation when they are all constant initialisers
/// (each run then reads only the hidden state, mask, position and cache: ~16 µs less per layer
/// than describing 28 tensors, docs/benchmarks.md); None when any is computed, and each run reads them all.
///
/// # Safety
/// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
/// passed to this kernel creation; `read` gets tensors of the session's initialisers.
unsafe fn constants<T>(
    api: &OrtApi,
    info: *const OrtKernelInfo,
    first: usize,
    count: usize,
    read: impl FnOnce(&Fetch) -> OpResult<T>,
) -> OpResult<Option<T>> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        for i in first..count {
            if !is_constant(api, info, i)? {
                return Ok(None);
            }
        }
        read(&|i, name, want| constant_input(api, info, i, name, want)).map(Some)
    }
}

pub(crate) struct DecodeLayerQ4;

pub(crate) struct LayerKernel {
    api: &'static OrtApi,
    dims: LayerDims,
    // 'static: the session's initialisers, which outlive its kernels (`constants`)
    fixed: Option<LayerInputs<'static>>,
    scratch: Mutex<Scratch>,
}

impl OpKind for DecodeLayerQ4 {
    const NAME: &'static CStr = c"DecodeLayerQ4";
    const INPUTS: &'static [ONNXTensorElementDataType] = &[
        F32, I64, I64, F32, F32, F32, F32, // hidden, mask, positions, past k/v, norms
        U8, F32, F32, U8, F32, F32, U8, F32, F32, // q, k, v (+ bias)
        U8, F32, U8, F32, U8, F32, U8, F32, // o, gate, up, down
        F32, F32, // cos, sin
    ];
    const OUTPUTS: usize = 3;
    type Kernel = LayerKernel;

    /// # Safety
    /// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
    /// passed to the create or compute call in progress.
    unsafe fn create(api: &'static OrtApi, info: *const OrtKernelInfo) -> OpResult<LayerKernel> {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let dims = LayerDims {
                hidden: attr_size(api, info, c"hidden_size")?,
                heads: attr_size(api, info, c"heads")?,
                kv_heads: attr_size(api, info, c"kv_heads")?,
                head_dim: attr_size(api, info, c"head_dim")?,
                intermediate: attr_size(api, info, c"intermediate_size")?,
                eps: attr_f32(api, info, c"epsilon")?,
            };
            dims.check()?;
            let fixed = constants(api, info, FIRST_WEIGHT, Self::INPUTS.len(), |f| {
                layer_inputs(f, &dims)
            })?;
            Ok(LayerKernel {
                api,
                dims,
                fixed,
                scratch: Mutex::new(Scratch::default()),
            })
        }
    }

    /// # Safety
    /// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
    /// passed to the create or compute call in progress.
    unsafe fn compute(kernel: &LayerKernel, ctx: *mut OrtKernelContext) -> OpResult<()> {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let (api, d) = (kernel.api, &kernel.dims);
            let h_in = one_token(api, ctx, d.hidden)?.slice::<f32>();
            let mask = input(api, ctx, 1, "attention_mask", I64)?.slice::<i64>();
            let positions = input(api, ctx, 2, "position_ids", I64)?;
            let position = match (positions.shape.as_slice(), positions.slice::<i64>()) {
                ([1, 1], &[p]) if p >= 0 => p as usize,
                (s, v) => {
                    return Err(OrtOpError::input(
                        "position_ids",
                        format!("must be one non-negative position [1, 1], got {s:?} {v:?}"),
                    ))
                }
            };
            let visible = mask.iter().sum::<i64>();
            let past_k = input(api, ctx, 3, "past_key", F32)?;
            let past_v = input(api, ctx, 4, "past_value", F32)?;
            let cap = match past_k.shape.as_slice() {
                [1, kv, cap, hd]
                    if *kv == d.kv_heads as i64 && *hd == d.head_dim as i64 && *cap > 0 =>
                {
                    *cap as usize
                }
                s => {
                    return Err(OrtOpError::input(
                        "past_key",
                        format!(
                            "must be [1, {}, capacity, {}], got {s:?}",
                            d.kv_heads, d.head_dim
                        ),
                    ))
                }
            };
            if past_v.shape != past_k.shape {
                return Err(OrtOpError::input(
                    "past_value",
                    format!(
                        "must match past_key {:?}, got {:?}",
                        past_k.shape, past_v.shape
                    ),
                ));
            }
            if visible < 1 || visible as usize > cap {
                return Err(OrtOpError::input(
                    "attention_mask",
                    format!("sums to {visible}: expected 1..={cap} (the cache's capacity)"),
                ));
            }
            let per_run;
            let LayerInputs { weights, rope } = if let Some(fixed) = &kernel.fixed {
                fixed
            } else {
                per_run = layer_inputs(&|i, name, want| input(api, ctx, i, name, want), d)?;
                &per_run
            };
            let h = output(api, ctx, 0, "hidden", &[1, 1, d.hidden as i64])?.slice_mut::<f32>();
            h.copy_from_slice(h_in);
            let key = present(api, ctx, 1, "present_key", &past_k)?;
            let value = present(api, ctx, 2, "present_value", &past_v)?;
            let mut cache = LayerCache {
                key,
                value,
                capacity: cap,
            };
            let mut scratch = kernel.scratch.lock().map_err(|_| OrtOpError::Poisoned)?;
            let par = OrtParallel { api, ctx };
            decode_layer(
                &par,
                d,
                weights,
                rope,
                position,
                visible as usize,
                h,
                &mut cache,
                &mut scratch,
            )?;
            Ok(())
        }
    }

    fn api(kernel: &LayerKernel) -> &'static OrtApi {
        kernel.api
    }
}

pub(crate) struct DecodeHeadQ4;

pub(crate) struct HeadKernel {
    api: &'static OrtApi,
    hidden: usize,
    vocab: usize,
    eps: f32,
    // 'static: as LayerKernel::fixed
    fixed: Option<HeadInputs<'static>>,
    row: Mutex<QuantizedRow>,
}

/// The head's norm weight and lm_head.
struct HeadInputs<'a> {
    norm: &'a [f32],
    lm_head: Q4Weights<'a>,
}

/// # Safety
/// The tensors `fetch` returns must stay alive and unwritten for 'a: this run's inputs, or
/// the session's initialisers (which outlive its kernels).
unsafe fn head_inputs<'a>(fetch: &Fetch, hidden: usize, vocab: usize) -> OpResult<HeadInputs<'a>> {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let norm = floats(fetch, 1, "norm")?;
        let lm_head = q4_input(fetch, 2, "lm_head", hidden)?;
        if lm_head.n() != vocab {
            return Err(OrtOpError::input(
                "lm_head.B",
                format!("has N={}, vocab_size is {vocab}", lm_head.n()),
            ));
        }
        Ok(HeadInputs { norm, lm_head })
    }
}

impl OpKind for DecodeHeadQ4 {
    const NAME: &'static CStr = c"DecodeHeadQ4";
    const INPUTS: &'static [ONNXTensorElementDataType] = &[F32, F32, U8, F32];
    const OUTPUTS: usize = 2;
    type Kernel = HeadKernel;

    /// # Safety
    /// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
    /// passed to the create or compute call in progress.
    unsafe fn create(api: &'static OrtApi, info: *const OrtKernelInfo) -> OpResult<HeadKernel> {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let eps = attr_f32(api, info, c"epsilon")?;
            check_eps(eps)?;
            let hidden = attr_size(api, info, c"hidden_size")?;
            let vocab = attr_size(api, info, c"vocab_size")?;
            let fixed = constants(api, info, 1, Self::INPUTS.len(), |f| {
                head_inputs(f, hidden, vocab)
            })?;
            Ok(HeadKernel {
                api,
                hidden,
                vocab,
                eps,
                fixed,
                row: Mutex::new(QuantizedRow::new()),
            })
        }
    }

    /// # Safety
    /// `api` must be onnxruntime's API table, and any kernel info or context the one onnxruntime
    /// passed to the create or compute call in progress.
    unsafe fn compute(kernel: &HeadKernel, ctx: *mut OrtKernelContext) -> OpResult<()> {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let api = kernel.api;
            let h = one_token(api, ctx, kernel.hidden)?.slice::<f32>();
            let per_run;
            let HeadInputs { norm, lm_head } = if let Some(fixed) = &kernel.fixed {
                fixed
            } else {
                let fetch = |i, name: &str, want| input(api, ctx, i, name, want);
                per_run = head_inputs(&fetch, kernel.hidden, kernel.vocab)?;
                &per_run
            };
            let logits =
                output(api, ctx, 0, "logits", &[1, 1, kernel.vocab as i64])?.slice_mut::<f32>();
            let hidden = output(api, ctx, 1, "hidden_states", &[1, 1, kernel.hidden as i64])?
                .slice_mut::<f32>();
            let mut row = kernel.row.lock().map_err(|_| OrtOpError::Poisoned)?;
            decode_head(
                &OrtParallel { api, ctx },
                h,
                norm,
                kernel.eps,
                lm_head,
                hidden,
                logits,
                &mut row,
            )?;
            Ok(())
        }
    }

    fn api(kernel: &HeadKernel) -> &'static OrtApi {
        kernel.api
    }
}
