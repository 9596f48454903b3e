//! One decoder layer of a Qwen2-style LLM for one token (decode) on 4-bit weights, and the final
//! norm + lm_head: what the `llm` graph's decode branch computes, as two calls instead of ~60
//! onnxruntime nodes per layer (docs/bundle.md, "The int4 decode kernels on CPU").
//!
//! Semantics are those of `export/onnx_graphs.py::LLMGraph` for B = S = 1: RMSNorm, q/k/v with
//! bias, rotate-half RoPE from cos/sin tables at the token's position, the new K/V row written at
//! row P of the layer's cache (P = the cached positions), attention of each query head over rows
//! 0..=P of its KV head (head h uses KV head h / (heads / kv_heads)), o_proj, residual, RMSNorm,
//! SiLU-gated MLP, residual. Activations are quantised to int8 per block before each matmul, as
//! `gondola.cpu::MatMulQ4` (and MatMulNBits' accuracy_level 4) does.

use std::ops::Range;
use std::sync::Mutex;

use crate::int4::error::{Int4Error, Result};
use crate::int4::q4_matmul::{gemv_columns, Q4Weights, QuantizedRow};

/// Runs tasks 0..tasks, in parallel where the implementation can.
pub trait Parallel {
    fn run(&self, tasks: usize, task: &(dyn Fn(usize) + Sync));
}

/// Runs the tasks one after the other.
pub struct Serial;

impl Parallel for Serial {
    fn run(&self, tasks: usize, task: &(dyn Fn(usize) + Sync)) {
        (0..tasks).for_each(task);
    }
}

/// One slice that parallel tasks write in disjoint ranges.
struct Disjoint {
    ptr: *mut f32,
    len: usize,
}

// SAFETY: tasks only touch the disjoint ranges `range` hands out (see its contract).
unsafe impl Sync for Disjoint {}

impl Disjoint {
    fn new(s: &mut [f32]) -> Self {
        Self {
            ptr: s.as_mut_ptr(),
            len: s.len(),
        }
    }

    /// # Safety
    /// No two live ranges may overlap, and the slice `new` took must outlive them.
    #[allow(clippy::mut_from_ref)]
    unsafe fn range(&self, r: Range<usize>) -> &mut [f32] {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            debug_assert!(r.start <= r.end && r.end <= self.len);
            std::slice::from_raw_parts_mut(self.ptr.add(r.start), r.end - r.start)
        }
    }
}

/// Keeps the first error of parallel tasks.
#[derive(Default)]
struct FirstError(Mutex<Option<Int4Error>>);

impl FirstError {
    fn set(&self, e: Int4Error) {
        if let Ok(mut slot) = self.0.lock() {
            slot.get_or_insert(e);
        }
    }

    fn result(self) -> Result<()> {
        match self.0.into_inner() {
            Ok(Some(e)) => Err(e),
            Ok(None) => Ok(()),
            Err(_) => Err(Int4Error::Internal("a parallel task panicked".into())),
        }
    }
}

/// Output columns per parallel task of a matmul, at most.
pub const CHUNK: usize = 256;

/// The task count of a matmul is a multiple of this, the tasks of equal width (a multiple of
/// four columns), so that 2 or 4 threads get equal shares: 896 columns in 3.5 chunks of 256
/// left one of two threads idle for a seventh of the matmul (~1 ms a token at 2 threads).
const TASKS_MULTIPLE: usize = 4;

/// y = row · W, the columns split over `par` in equal tasks of at most CHUNK columns.
pub fn gemv(par: &dyn Parallel, row: &QuantizedRow, w: &Q4Weights, y: &mut [f32]) -> Result<()> {
    gemv_group(par, row, &mut [(w, y)])
}

/// y_i = row · W_i for weights that share one activation row (q/k/v, gate/up) as one parallel
/// region: their columns laid end to end and cut into equal tasks, so that a thread does not
/// wait at the end of each small matrix for the other's share.
pub fn gemv_group(
    par: &dyn Parallel,
    row: &QuantizedRow,
    parts: &mut [(&Q4Weights, &mut [f32])],
) -> Result<()> {
    let mut total = 0;
    for (w, y) in parts.iter() {
        if y.len() != w.n() {
            return Err(Int4Error::input(
                "Y",
                format!("expected N={} outputs, got {}", w.n(), y.len()),
            ));
        }
        total += w.n();
    }
    let width = task_width(total);
    let tasks = total.div_ceil(width);
    if tasks <= 1 {
        for (w, y) in parts.iter_mut() {
            gemv_columns(row, w, 0..w.n(), y)?;
        }
        return Ok(());
    }
    let mut outs = Vec::with_capacity(parts.len());
    let mut start = 0;
    for (w, y) in parts.iter_mut() {
        outs.push((**w, Disjoint::new(y), start));
        start += w.n();
    }
    let err = FirstError::default();
    par.run(tasks, &|t| {
        let span = t * width..total.min((t + 1) * width);
        for (w, out, first) in &outs {
            let (lo, hi) = (span.start.max(*first), span.end.min(first + w.n()));
            if lo < hi {
                let cols = lo - first..hi - first;
                // SAFETY: task t owns the columns of its span, disjoint from every other task's.
                let y = unsafe { out.range(cols.clone()) };
                if let Err(e) = gemv_columns(row, w, cols, y) {
                    err.set(e);
                }
            }
        }
    });
    err.result()
}

/// Columns per task for an N-column matmul: N itself when it fits one chunk.
fn task_width(n: usize) -> usize {
    if n <= CHUNK {
        return n.max(1);
    }
    let tasks = n.div_ceil(CHUNK).div_ceil(TASKS_MULTIPLE) * TASKS_MULTIPLE;
    n.div_ceil(tasks).div_ceil(4) * 4
}

/// The sizes of one layer; `eps` is RMSNorm's epsilon.
#[derive(Clone, Copy, Debug)]
pub struct LayerDims {
    pub hidden: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub intermediate: usize,
    pub eps: f32,
}

impl LayerDims {
    pub fn check(&self) -> Result<()> {
        let d = self;
        if d.hidden == 0
            || d.heads == 0
            || d.kv_heads == 0
            || d.head_dim == 0
            || d.intermediate == 0
        {
            return Err(Int4Error::input(
                "dims",
                format!("all sizes must be positive: {d:?}"),
            ));
        }
        if !d.heads.is_multiple_of(d.kv_heads) || !d.head_dim.is_multiple_of(2) {
            return Err(Int4Error::input(
                "dims",
                format!("heads must be a multiple of kv_heads and head_dim even: {d:?}"),
            ));
        }
        // heads * head_dim sizes the q and attention rows (kv_heads <= heads): it must not wrap,
        // or weights of the wrapped width would pass the shape checks.
        if d.heads.checked_mul(d.head_dim).is_none() {
            return Err(Int4Error::input(
                "dims",
                format!("heads * head_dim is too large to address: {d:?}"),
            ));
        }
        check_eps(d.eps)
    }

    fn q_width(&self) -> usize {
        self.heads * self.head_dim
    }

    fn kv_width(&self) -> usize {
        self.kv_heads * self.head_dim
    }
}

/// RMSNorm's epsilon must be finite and >= 0.
pub fn check_eps(eps: f32) -> Result<()> {
    if !(eps.is_finite() && eps >= 0.0) {
        return Err(Int4Error::input(
            "epsilon",
            format!("must be finite and >= 0, got {eps}"),
        ));
    }
    Ok(())
}

/// One layer's weights, borrowed.
pub struct LayerWeights<'a> {
    pub input_norm: &'a [f32],
    pub post_norm: &'a [f32],
    pub q: Q4Weights<'a>,
    pub q_bias: &'a [f32],
    pub k: Q4Weights<'a>,
    pub k_bias: &'a [f32],
    pub v: Q4Weights<'a>,
    pub v_bias: &'a [f32],
    pub o: Q4Weights<'a>,
    pub gate: Q4Weights<'a>,
    pub up: Q4Weights<'a>,
    pub down: Q4Weights<'a>,
}

fn expect_len(name: &str, got: usize, want: usize) -> Result<()> {
    if got != want {
        return Err(Int4Error::input(
            name,
            format!("expected {want} floats, got {got}"),
        ));
    }
    Ok(())
}

fn expect_shape(name: &str, w: &Q4Weights, k: usize, n: usize) -> Result<()> {
    if w.k() != k || w.n() != n {
        return Err(Int4Error::input(
            name,
            format!("expected K={k} N={n}, got K={} N={}", w.k(), w.n()),
        ));
    }
    Ok(())
}

impl LayerWeights<'_> {
    pub fn check(&self, d: &LayerDims) -> Result<()> {
        d.check()?;
        expect_len("input_norm", self.input_norm.len(), d.hidden)?;
        expect_len("post_norm", self.post_norm.len(), d.hidden)?;
        expect_shape("q", &self.q, d.hidden, d.q_width())?;
        expect_len("q_bias", self.q_bias.len(), d.q_width())?;
        expect_shape("k", &self.k, d.hidden, d.kv_width())?;
        expect_len("k_bias", self.k_bias.len(), d.kv_width())?;
        expect_shape("v", &self.v, d.hidden, d.kv_width())?;
        expect_len("v_bias", self.v_bias.len(), d.kv_width())?;
        expect_shape("o", &self.o, d.q_width(), d.hidden)?;
        expect_shape("gate", &self.gate, d.hidden, d.intermediate)?;
        expect_shape("up", &self.up, d.hidden, d.intermediate)?;
        expect_shape("down", &self.down, d.intermediate, d.hidden)
    }
}

/// RoPE tables [positions, head_dim / 2] (cos and sin), rotate-half layout.
pub struct Rope<'a> {
    cos: &'a [f32],
    sin: &'a [f32],
    half: usize,
}

impl<'a> Rope<'a> {
    pub fn new(cos: &'a [f32], sin: &'a [f32], head_dim: usize) -> Result<Self> {
        let half = head_dim / 2;
        if half == 0 || cos.len() != sin.len() || cos.is_empty() || !cos.len().is_multiple_of(half)
        {
            return Err(Int4Error::input(
                "cos/sin",
                format!(
                    "expected two equal [positions, {half}] tables, got {} and {} floats",
                    cos.len(),
                    sin.len()
                ),
            ));
        }
        Ok(Self { cos, sin, half })
    }

    pub fn positions(&self) -> usize {
        self.cos.len() / self.half
    }

    /// Rotates every head of `x` ([heads * head_dim]) to `position`.
    fn rotate(&self, x: &mut [f32], position: usize) -> Result<()> {
        if position >= self.positions() {
            return Err(Int4Error::input(
                "position_ids",
                format!(
                    "position {position} is past the {} rows of the RoPE tables",
                    self.positions()
                ),
            ));
        }
        let h = self.half;
        let (c, s) = (
            &self.cos[position * h..][..h],
            &self.sin[position * h..][..h],
        );
        for head in x.chunks_exact_mut(2 * h) {
            let (x1, x2) = head.split_at_mut(h);
            for i in 0..h {
                let (a, b) = (x1[i], x2[i]);
                x1[i] = a * c[i] - b * s[i];
                x2[i] = b * c[i] + a * s[i];
            }
        }
        Ok(())
    }
}

/// One layer's K and V cache, each [kv_heads, capacity, head_dim].
pub struct LayerCache<'a> {
    pub key: &'a mut [f32],
    pub value: &'a mut [f32],
    pub capacity: usize,
}

/// Buffers reused across calls.
#[derive(Default)]
pub struct Scratch {
    x: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    attn: Vec<f32>,
    proj: Vec<f32>,
    gate: Vec<f32>,
    up: Vec<f32>,
    scores: Vec<f32>,
    row: QuantizedRow,
}

fn resized(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    // not cleared: every caller overwrites all n values (zeroing them cost ~1 % of a token)
    v.resize(n, 0.0);
    &mut v[..n]
}

/// out = x / sqrt(mean(x^2) + eps) * weight, as Qwen2RMSNorm computes it in float32.
pub fn rms_norm(x: &[f32], weight: &[f32], eps: f32, out: &mut [f32]) {
    let mean = x.iter().map(|v| v * v).sum::<f32>() / x.len() as f32;
    let inv = 1.0 / (mean + eps).sqrt();
    for ((o, &v), &w) in out.iter_mut().zip(x).zip(weight) {
        *o = w * (v * inv);
    }
}

/// One decoder layer for one token at RoPE `position`, attending to cache rows 0..visible
/// (row visible - 1 is written with this token's K/V): `h` [hidden] is updated in place.
#[allow(clippy::too_many_arguments)]
pub fn decode_layer(
    par: &dyn Parallel,
    d: &LayerDims,
    w: &LayerWeights,
    rope: &Rope,
    position: usize,
    visible: usize,
    h: &mut [f32],
    cache: &mut LayerCache,
    s: &mut Scratch,
) -> Result<()> {
    w.check(d)?;
    expect_len("hidden", h.len(), d.hidden)?;
    let (hd, cap) = (d.head_dim, cache.capacity);
    // Checked: a capacity whose cache size wraps would pass with a short cache.
    let cache_len = d
        .kv_width()
        .checked_mul(cap)
        .ok_or_else(|| Int4Error::input("past_key", format!("capacity {cap} is too large")))?;
    expect_len("past_key", cache.key.len(), cache_len)?;
    expect_len("past_value", cache.value.len(), cache_len)?;
    if visible == 0 || visible > cap {
        return Err(Int4Error::input(
            "attention_mask",
            format!("covers {visible} positions, the cache holds 1..={cap}"),
        ));
    }
    let scores_len = d.heads.checked_mul(visible).ok_or_else(|| {
        Int4Error::input(
            "attention_mask",
            format!("{visible} positions for {} heads", d.heads),
        )
    })?;
    if rope.half * 2 != hd {
        return Err(Int4Error::input(
            "cos/sin",
            format!("tables are for head_dim {}, not {hd}", rope.half * 2),
        ));
    }

    rms_norm(h, w.input_norm, d.eps, resized(&mut s.x, d.hidden));
    s.row.quantize(&s.x);
    gemv_group(
        par,
        &s.row,
        &mut [
            (&w.q, resized(&mut s.q, d.q_width())),
            (&w.k, resized(&mut s.k, d.kv_width())),
            (&w.v, resized(&mut s.v, d.kv_width())),
        ],
    )?;
    add_into(&mut s.q, w.q_bias);
    add_into(&mut s.k, w.k_bias);
    add_into(&mut s.v, w.v_bias);
    rope.rotate(&mut s.q, position)?;
    rope.rotate(&mut s.k, position)?;
    let at = visible - 1;
    for g in 0..d.kv_heads {
        let row = (g * cap + at) * hd;
        cache.key[row..row + hd].copy_from_slice(&s.k[g * hd..(g + 1) * hd]);
        cache.value[row..row + hd].copy_from_slice(&s.v[g * hd..(g + 1) * hd]);
    }

    let scale = 1.0 / (hd as f32).sqrt();
    let rep = d.heads / d.kv_heads;
    let attn = Disjoint::new(resized(&mut s.attn, d.q_width()));
    let scores = Disjoint::new(resized(&mut s.scores, scores_len));
    let (q, keys, values) = (&s.q, &*cache.key, &*cache.value);
    par.run(d.kv_heads, &|g| {
        let kv = g * cap * hd..(g * cap + visible) * hd;
        let heads = g * rep..(g + 1) * rep;
        // SAFETY: task `g` owns its heads' rows of `attn` and `scores`.
        let (out, sc) = unsafe {
            (
                attn.range(heads.start * hd..heads.end * hd),
                scores.range(heads.start * visible..heads.end * visible),
            )
        };
        attend_group(
            &q[heads.start * hd..heads.end * hd],
            &keys[kv.clone()],
            &values[kv],
            hd,
            scale,
            sc,
            out,
        );
    });

    s.row.quantize(&s.attn);
    gemv(par, &s.row, &w.o, resized(&mut s.proj, d.hidden))?;
    add_into(h, &s.proj);

    rms_norm(h, w.post_norm, d.eps, resized(&mut s.x, d.hidden));
    s.row.quantize(&s.x);
    gemv_group(
        par,
        &s.row,
        &mut [
            (&w.gate, resized(&mut s.gate, d.intermediate)),
            (&w.up, resized(&mut s.up, d.intermediate)),
        ],
    )?;
    silu_mul(&mut s.gate, &s.up);
    s.row.quantize(&s.gate);
    gemv(par, &s.row, &w.down, resized(&mut s.proj, d.hidden))?;
    add_into(h, &s.proj);
    Ok(())
}

/// The final norm and lm_head for one token: `hidden` = RMSNorm(h), `logits` = hidden · W.
#[allow(clippy::too_many_arguments)]
pub fn decode_head(
    par: &dyn Parallel,
    h: &[f32],
    norm: &[f32],
    eps: f32,
    lm_head: &Q4Weights,
    hidden: &mut [f32],
    logits: &mut [f32],
    row: &mut QuantizedRow,
) -> Result<()> {
    check_eps(eps)?;
    expect_len("norm", norm.len(), h.len())?;
    expect_len("hidden_states", hidden.len(), h.len())?;
    expect_shape("lm_head", lm_head, h.len(), logits.len())?;
    rms_norm(h, norm, eps, hidden);
    row.quantize(hidden);
    gemv(par, row, lm_head, logits)
}

fn add_into(y: &mut [f32], x: &[f32]) {
    for (a, b) in y.iter_mut().zip(x) {
        *a += b;
    }
}

/// Whether the AVX-512 versions of the float loops run here.
#[cfg(target_arch = "x86_64")]
fn wide() -> bool {
    !crate::int4::q4_matmul::portable_only()
        && std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("fma")
}

/// softmax(q · keys^T * scale) · values for the query heads of one KV head: `qs` and `out` are
/// [heads, head_dim], `keys` and `values` [rows, head_dim], `scores` [heads, rows] (work space).
fn attend_group(
    qs: &[f32],
    keys: &[f32],
    values: &[f32],
    hd: usize,
    scale: f32,
    scores: &mut [f32],
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if wide() {
        // SAFETY: the features were detected just above; the caller sized the slices as the
        // portable version below reads them.
        if unsafe { avx512::attend_group(qs, keys, values, hd, scale, scores, out) } {
            return;
        }
    }
    let rows = keys.len() / hd;
    for ((q, sc), o) in qs
        .chunks_exact(hd)
        .zip(scores.chunks_exact_mut(rows))
        .zip(out.chunks_exact_mut(hd))
    {
        attend_body(q, keys, values, scale, sc, o);
    }
}

/// The portable attention of one query head: the definition the AVX-512 one is tested against.
fn attend_body(
    q: &[f32],
    keys: &[f32],
    values: &[f32],
    scale: f32,
    scores: &mut [f32],
    out: &mut [f32],
) {
    let hd = q.len();
    for (s, k) in scores.iter_mut().zip(keys.chunks_exact(hd)) {
        *s = q.iter().zip(k).map(|(a, b)| a * b).sum::<f32>() * scale;
    }
    let max = scores.iter().fold(f32::MIN, |m, &v| m.max(v));
    let mut total = 0f32;
    for v in scores.iter_mut() {
        *v = exp(*v - max);
        total += *v;
    }
    out.fill(0.0);
    for (&p, v) in scores.iter().zip(values.chunks_exact(hd)) {
        for (o, &x) in out.iter_mut().zip(v) {
            *o += p * x;
        }
    }
    let inv = 1.0 / total;
    for o in out.iter_mut() {
        *o *= inv;
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::{
        __m512, _mm512_add_ps, _mm512_div_ps, _mm512_fmadd_ps, _mm512_fnmadd_ps, _mm512_loadu_ps,
        _mm512_max_ps, _mm512_min_ps, _mm512_mul_ps, _mm512_permutexvar_ps, _mm512_reduce_add_ps,
        _mm512_reduce_max_ps, _mm512_roundscale_ps, _mm512_scalef_ps, _mm512_set1_ps,
        _mm512_set_epi32, _mm512_setzero_ps, _mm512_shuffle_f32x4, _mm512_shuffle_ps,
        _mm512_storeu_ps, _mm512_sub_ps, _MM_FROUND_NO_EXC, _MM_FROUND_TO_NEAREST_INT,
    };

    pub const LANES: usize = 16;

    /// e^x, 16 lanes: exp's polynomial with the 2^n step done by vscalefps.
    ///
    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn exp16(x: __m512) -> __m512 {
        let x = _mm512_max_ps(
            _mm512_min_ps(x, _mm512_set1_ps(87.0)),
            _mm512_set1_ps(-87.0),
        );
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
        );
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(super::LN2_HI), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(super::LN2_LO), r);
        let mut p = _mm512_set1_ps(super::EXP_POLY[0]);
        for &c in &super::EXP_POLY[1..] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let p = _mm512_fmadd_ps(
            _mm512_mul_ps(p, r),
            r,
            _mm512_add_ps(r, _mm512_set1_ps(1.0)),
        );
        _mm512_scalef_ps(p, n)
    }

    /// As super::attend_group; false (nothing done) unless head_dim is 16 * C, C in 1, 2, 4, 8.
    ///
    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[target_feature(enable = "avx512f,fma")]
    pub unsafe fn attend_group(
        qs: &[f32],
        keys: &[f32],
        values: &[f32],
        hd: usize,
        scale: f32,
        scores: &mut [f32],
        out: &mut [f32],
    ) -> bool {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            match hd {
                16 => group_c::<1>(qs, keys, values, scale, scores, out),
                32 => group_c::<2>(qs, keys, values, scale, scores, out),
                64 => group_c::<4>(qs, keys, values, scale, scores, out),
                128 => group_c::<8>(qs, keys, values, scale, scores, out),
                _ => return false,
            }
            true
        }
    }

    /// Scores of every head from one pass over the keys (each key row loaded once for all the
    /// group's heads), softmax per head, then values in batches of up to four heads.
    ///
    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn group_c<const C: usize>(
        qs: &[f32],
        keys: &[f32],
        values: &[f32],
        scale: f32,
        scores: &mut [f32],
        out: &mut [f32],
    ) {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let hd = C * LANES;
            let heads = qs.len() / hd;
            let rows = scores.len() / heads;
            debug_assert!(
                keys.len() >= rows * hd && values.len() >= rows * hd && out.len() == heads * hd
            );
            let (qp, kp, sp) = (qs.as_ptr(), keys.as_ptr(), scores.as_mut_ptr());
            let scale_v = _mm512_set1_ps(scale);
            let blocked = rows / LANES * LANES;
            for first in (0..blocked).step_by(LANES) {
                let block = kp.add(first * hd);
                for h in 0..heads {
                    let q = qp.add(h * hd);
                    let mut qv = [_mm512_setzero_ps(); C];
                    for (c, v) in qv.iter_mut().enumerate() {
                        *v = _mm512_loadu_ps(q.add(c * LANES));
                    }
                    let mut dots = [_mm512_setzero_ps(); LANES];
                    for (r, dot) in dots.iter_mut().enumerate() {
                        let row = block.add(r * hd);
                        let mut acc = _mm512_mul_ps(qv[0], _mm512_loadu_ps(row));
                        for (c, v) in qv.iter().enumerate().skip(1) {
                            acc = _mm512_fmadd_ps(*v, _mm512_loadu_ps(row.add(c * LANES)), acc);
                        }
                        *dot = acc;
                    }
                    _mm512_storeu_ps(
                        sp.add(h * rows + first),
                        _mm512_mul_ps(sums16(&dots), scale_v),
                    );
                }
            }
            for p in blocked..rows {
                let row = kp.add(p * hd);
                let mut k = [_mm512_setzero_ps(); C];
                for (c, v) in k.iter_mut().enumerate() {
                    *v = _mm512_loadu_ps(row.add(c * LANES));
                }
                for h in 0..heads {
                    let q = qp.add(h * hd);
                    let mut acc = _mm512_mul_ps(_mm512_loadu_ps(q), k[0]);
                    for (c, v) in k.iter().enumerate().skip(1) {
                        acc = _mm512_fmadd_ps(_mm512_loadu_ps(q.add(c * LANES)), *v, acc);
                    }
                    *sp.add(h * rows + p) = _mm512_reduce_add_ps(acc) * scale;
                }
            }
            // values: every head of the batch in one pass over the rows, 32 (or 16) dims at a time
            let mut inv = [0f32; MAX_HEADS];
            for h0 in (0..heads).step_by(MAX_HEADS) {
                let batch = MAX_HEADS.min(heads - h0);
                for (b, slot) in inv.iter_mut().enumerate().take(batch) {
                    *slot = 1.0 / softmax(&mut scores[(h0 + b) * rows..(h0 + b + 1) * rows]);
                }
                let (vp, srow) = (values.as_ptr(), scores.as_ptr().add(h0 * rows));
                let outp = out.as_mut_ptr().add(h0 * hd);
                if C.is_multiple_of(2) {
                    values_batch::<2>(vp, hd, rows, srow, batch, &inv, outp);
                } else {
                    values_batch::<1>(vp, hd, rows, srow, batch, &inv, outp);
                }
            }
        }
    }

    /// Heads per pass of the values loop: 8 heads x 2 vectors of accumulators fill half the
    /// registers, leaving room for the value rows.
    const MAX_HEADS: usize = 8;

    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn values_batch<const W: usize>(
        values: *const f32,
        hd: usize,
        rows: usize,
        scores: *const f32,
        batch: usize,
        inv: &[f32; MAX_HEADS],
        out: *mut f32,
    ) {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            match batch {
                1 => values_w::<W, 1>(values, hd, rows, scores, inv, out),
                2 => values_w::<W, 2>(values, hd, rows, scores, inv, out),
                3 => values_w::<W, 3>(values, hd, rows, scores, inv, out),
                4 => values_w::<W, 4>(values, hd, rows, scores, inv, out),
                5 => values_w::<W, 5>(values, hd, rows, scores, inv, out),
                6 => values_w::<W, 6>(values, hd, rows, scores, inv, out),
                7 => values_w::<W, 7>(values, hd, rows, scores, inv, out),
                _ => values_w::<W, 8>(values, hd, rows, scores, inv, out),
            }
        }
    }

    /// out[b] = inv[b] * sum_p scores[b][p] * values[p] for B heads (score rows `rows` apart),
    /// W vectors of dims at a time, so each value row is read once for all B heads.
    ///
    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn values_w<const W: usize, const B: usize>(
        values: *const f32,
        hd: usize,
        rows: usize,
        scores: *const f32,
        inv: &[f32; MAX_HEADS],
        out: *mut f32,
    ) {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            for d0 in (0..hd).step_by(W * LANES) {
                let mut acc = [[_mm512_setzero_ps(); W]; B];
                for p in 0..rows {
                    let row = values.add(p * hd + d0);
                    let mut v = [_mm512_setzero_ps(); W];
                    for (c, x) in v.iter_mut().enumerate() {
                        *x = _mm512_loadu_ps(row.add(c * LANES));
                    }
                    for (b, a) in acc.iter_mut().enumerate() {
                        let w = _mm512_set1_ps(*scores.add(b * rows + p));
                        for (c, x) in a.iter_mut().enumerate() {
                            *x = _mm512_fmadd_ps(w, v[c], *x);
                        }
                    }
                }
                for (b, a) in acc.iter().enumerate() {
                    let s = _mm512_set1_ps(inv[b]);
                    for (c, x) in a.iter().enumerate() {
                        _mm512_storeu_ps(out.add(b * hd + d0 + c * LANES), _mm512_mul_ps(*x, s));
                    }
                }
            }
        }
    }

    /// Lane i = the sum of the 16 lanes of v[i]: a shuffle tree halving the vectors each level.
    ///
    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn sums16(v: &[__m512; LANES]) -> __m512 {
        let mut halves = [_mm512_setzero_ps(); 8];
        for (i, z) in halves.iter_mut().enumerate() {
            let (x, y) = (v[2 * i], v[2 * i + 1]);
            // 256-bit halves of x then y, each the sum of its vector's two halves
            *z = _mm512_add_ps(
                _mm512_shuffle_f32x4::<0x44>(x, y),
                _mm512_shuffle_f32x4::<0xEE>(x, y),
            );
        }
        let mut quarters = [_mm512_setzero_ps(); 4];
        for (j, t) in quarters.iter_mut().enumerate() {
            let (x, y) = (halves[2 * j], halves[2 * j + 1]);
            // 128-bit chunk c holds four partial sums of vector 4j + c
            *t = _mm512_add_ps(
                _mm512_shuffle_f32x4::<0x88>(x, y),
                _mm512_shuffle_f32x4::<0xDD>(x, y),
            );
        }
        let mut pairs = [_mm512_setzero_ps(); 2];
        for (m, p) in pairs.iter_mut().enumerate() {
            let (x, y) = (quarters[2 * m], quarters[2 * m + 1]);
            *p = _mm512_add_ps(
                _mm512_shuffle_ps::<0x44>(x, y),
                _mm512_shuffle_ps::<0xEE>(x, y),
            );
        }
        let (x, y) = (pairs[0], pairs[1]);
        let sums = _mm512_add_ps(
            _mm512_shuffle_ps::<0x88>(x, y),
            _mm512_shuffle_ps::<0xDD>(x, y),
        );
        // lane 4c + j of `sums` is vector 4j + c
        let order = _mm512_set_epi32(15, 11, 7, 3, 14, 10, 6, 2, 13, 9, 5, 1, 12, 8, 4, 0);
        _mm512_permutexvar_ps(order, sums)
    }

    /// gate = gate / (1 + e^-gate) * up, 16 at a time (both lengths a multiple of 16).
    ///
    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[target_feature(enable = "avx512f,fma")]
    pub unsafe fn silu_mul(gate: &mut [f32], up: &[f32]) {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let one = _mm512_set1_ps(1.0);
            for (g, u) in gate.chunks_exact_mut(LANES).zip(up.chunks_exact(LANES)) {
                let x = _mm512_loadu_ps(g.as_ptr());
                let e = exp16(_mm512_sub_ps(_mm512_setzero_ps(), x));
                let y = _mm512_mul_ps(
                    _mm512_div_ps(x, _mm512_add_ps(one, e)),
                    _mm512_loadu_ps(u.as_ptr()),
                );
                _mm512_storeu_ps(g.as_mut_ptr(), y);
            }
        }
    }

    /// scores <- exp(scores - max) in place; returns their sum.
    ///
    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn softmax(scores: &mut [f32]) -> f32 {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let full = scores.len() / LANES * LANES;
            let sp = scores.as_mut_ptr();
            let mut maxv = _mm512_set1_ps(f32::MIN);
            for i in (0..full).step_by(LANES) {
                maxv = _mm512_max_ps(maxv, _mm512_loadu_ps(sp.add(i)));
            }
            let max = scores[full..]
                .iter()
                .fold(_mm512_reduce_max_ps(maxv), |m, &v| m.max(v));
            let mv = _mm512_set1_ps(max);
            let mut sumv = _mm512_setzero_ps();
            for i in (0..full).step_by(LANES) {
                let e = exp16(_mm512_sub_ps(_mm512_loadu_ps(sp.add(i)), mv));
                _mm512_storeu_ps(sp.add(i), e);
                sumv = _mm512_add_ps(sumv, e);
            }
            let mut total = _mm512_reduce_add_ps(sumv);
            for v in &mut scores[full..] {
                *v = super::exp(*v - max);
                total += *v;
            }
            total
        }
    }
}

/// gate = silu(gate) * up.
fn silu_mul(gate: &mut [f32], up: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if wide() {
        // SAFETY: the features were detected just above.
        unsafe { silu_mul_wide(gate, up) };
        return;
    }
    silu_mul_body(gate, up);
}

/// # Safety
/// The CPU must have the target features enabled on this function (its dispatching caller
/// checks them at run time), and the slices must have the lengths documented above.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn silu_mul_wide(gate: &mut [f32], up: &[f32]) {
    // SAFETY: the caller upholds this function's `# Safety` contract.
    unsafe {
        let full = gate.len().min(up.len()) / avx512::LANES * avx512::LANES;
        avx512::silu_mul(&mut gate[..full], &up[..full]);
        silu_mul_body(&mut gate[full..], &up[full..]);
    }
}

#[inline(always)]
fn silu_mul_body(gate: &mut [f32], up: &[f32]) {
    for (g, &u) in gate.iter_mut().zip(up) {
        *g = *g / (1.0 + exp(-*g)) * u;
    }
}

const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Cephes' expf polynomial for e^r - 1 - r over r in [-ln2/2, ln2/2], highest power first.
const EXP_POLY: [f32; 6] = [
    1.987_569_1e-4,
    1.398_199_9e-3,
    8.333_452e-3,
    4.166_579_6e-2,
    1.666_666_5e-1,
    0.5,
];

/// e^x for x in float range (within 2 ulp over the range softmax and SiLU use; inputs are
/// clamped to +-87).
#[inline(always)]
fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 87.0);
    let n = (x * std::f32::consts::LOG2_E).round();
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = EXP_POLY.iter().skip(1).fold(EXP_POLY[0], |p, &c| p * r + c);
    (p * r * r + r + 1.0) * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::int4::q4_matmul::tests::Lcg;
    use crate::int4::q4_matmul::BLOCK;

    #[test]
    fn exp_is_close_to_std() {
        let mut worst = 0f64;
        let mut x = -80.0f32;
        while x < 80.0 {
            let (got, want) = (f64::from(exp(x)), f64::from(x).exp());
            worst = worst.max(((got - want) / want).abs());
            x += 0.0137;
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert!(exp(-1000.0) < 1e-37 && exp(-1000.0) >= 0.0);
    }

    /// softmax(q k^T * scale) v in f64, one head.
    fn reference_attention(q: &[f32], keys: &[f32], values: &[f32], scale: f32) -> Vec<f64> {
        let hd = q.len();
        let rows = keys.len() / hd;
        let s: Vec<f64> = (0..rows)
            .map(|p| {
                (0..hd)
                    .map(|i| f64::from(q[i]) * f64::from(keys[p * hd + i]))
                    .sum::<f64>()
                    * f64::from(scale)
            })
            .collect();
        let m = s.iter().copied().fold(f64::MIN, f64::max);
        let e: Vec<f64> = s.iter().map(|v| (v - m).exp()).collect();
        let z: f64 = e.iter().sum();
        (0..hd)
            .map(|i| {
                (0..rows)
                    .map(|p| e[p] / z * f64::from(values[p * hd + i]))
                    .sum()
            })
            .collect()
    }

    #[test]
    fn grouped_attention_matches_a_plain_softmax_per_head() {
        // head_dim 128 / 64 / 32 / 16 take the AVX-512 path where it exists (rows in 16-row
        // blocks and a remainder; 9 heads = a values pass of 8 and one of 1), 8 and 20 the
        // portable one
        for (hd, heads, rows) in [
            (64, 7, 37),
            (64, 7, 300),
            (32, 3, 19),
            (16, 2, 1),
            (8, 1, 5),
            (20, 3, 19),
            (64, 1, 16),
            (128, 2, 33),
            (32, 9, 40),
        ] {
            let qs: Vec<f32> = (0..heads * hd).map(|i| (i as f32 * 0.7).sin()).collect();
            let keys: Vec<f32> = (0..rows * hd)
                .map(|i| (i as f32 * 0.31).cos() * 2.0)
                .collect();
            let values: Vec<f32> = (0..rows * hd)
                .map(|i| (i as f32 * 0.13).sin() * 2.0)
                .collect();
            let scale = 1.0 / (hd as f32).sqrt();
            let mut scores = vec![0f32; heads * rows];
            let mut out = vec![0f32; heads * hd];
            attend_group(&qs, &keys, &values, hd, scale, &mut scores, &mut out);
            for h in 0..heads {
                let want = reference_attention(&qs[h * hd..(h + 1) * hd], &keys, &values, scale);
                for i in 0..hd {
                    let got = f64::from(out[h * hd + i]);
                    assert!(
                        (got - want[i]).abs() < 1e-5,
                        "hd={hd} heads={heads} rows={rows} head {h} [{i}]: {got} vs {}",
                        want[i]
                    );
                }
            }
        }
    }

    #[test]
    fn matmul_tasks_are_equal_and_cover_the_columns() {
        for n in [1, 128, 256, 257, 896, 1000, 4864, 151936] {
            let width = task_width(n);
            let tasks = n.div_ceil(width);
            assert!(
                width <= CHUNK && tasks * width >= n,
                "N={n}: {tasks} x {width}"
            );
            if n > CHUNK {
                assert_eq!(width % 4, 0, "N={n}");
                // the busiest of 2 or 4 threads has at most ~6 % more than its share
                for threads in [2, 4] {
                    let busiest = tasks.div_ceil(threads) * width;
                    assert!(
                        busiest as f64 <= 1.06 * n as f64 / threads as f64,
                        "N={n}, {threads} threads: {tasks} x {width}"
                    );
                }
            }
        }
    }

    #[test]
    fn silu_mul_matches_the_scalar_definition() {
        let gate: Vec<f32> = (0..4864 + 5)
            .map(|i| (i as f32 * 0.013).sin() * 12.0)
            .collect();
        let up: Vec<f32> = (0..gate.len()).map(|i| (i as f32 * 0.07).cos()).collect();
        let mut got = gate.clone();
        silu_mul(&mut got, &up);
        for (i, ((&g, &u), &y)) in gate.iter().zip(&up).zip(&got).enumerate() {
            let want = f64::from(g) / (1.0 + (-f64::from(g)).exp()) * f64::from(u);
            assert!(
                (f64::from(y) - want).abs() < 1e-5 * (1.0 + want.abs()),
                "[{i}] {y} vs {want}"
            );
        }
    }

    struct Owned {
        packed: Vec<u8>,
        scales: Vec<f32>,
        n: usize,
        k: usize,
    }

    impl Owned {
        fn new(rng: &mut Lcg, k: usize, n: usize) -> Self {
            let blocks = k.div_ceil(BLOCK);
            let packed = (0..n * blocks * BLOCK / 2)
                .map(|_| ((rng.f32() + 1.0) * 127.9) as u8)
                .collect();
            let scales = (0..n * blocks)
                .map(|_| 0.02 + 0.02 * rng.f32().abs())
                .collect();
            Self {
                packed,
                scales,
                n,
                k,
            }
        }
        fn w(&self) -> Q4Weights<'_> {
            Q4Weights::new(&self.packed, &self.scales, self.n, self.k).expect("weight")
        }
    }

    #[test]
    fn parallel_matmul_equals_serial() {
        struct Reverse;
        impl Parallel for Reverse {
            fn run(&self, tasks: usize, task: &(dyn Fn(usize) + Sync)) {
                (0..tasks).rev().for_each(task);
            }
        }
        let mut rng = Lcg(3);
        let w = Owned::new(&mut rng, 96, 1000);
        let a: Vec<f32> = (0..96).map(|_| rng.f32()).collect();
        let mut row = QuantizedRow::new();
        row.quantize(&a);
        let (mut y1, mut y2) = (vec![0f32; 1000], vec![0f32; 1000]);
        gemv(&Serial, &row, &w.w(), &mut y1).expect("serial");
        gemv(&Reverse, &row, &w.w(), &mut y2).expect("reverse");
        assert_eq!(y1, y2);
        assert!(gemv(&Serial, &row, &w.w(), &mut y1[..999]).is_err());

        // a group whose tasks straddle the matrices' ends gives each matrix's own product
        let (q, k) = (Owned::new(&mut rng, 96, 300), Owned::new(&mut rng, 96, 130));
        let (mut yq, mut yk) = (vec![0f32; 300], vec![0f32; 130]);
        gemv_group(
            &Reverse,
            &row,
            &mut [(&w.w(), &mut y2), (&q.w(), &mut yq), (&k.w(), &mut yk)],
        )
        .expect("group");
        assert_eq!(y1, y2);
        let (mut q1, mut k1) = (vec![0f32; 300], vec![0f32; 130]);
        gemv(&Serial, &row, &q.w(), &mut q1).expect("q");
        gemv(&Serial, &row, &k.w(), &mut k1).expect("k");
        assert_eq!((q1, k1), (yq, yk));
        let err = gemv_group(&Serial, &row, &mut [(&q.w(), &mut y1[..299])]);
        assert!(err.is_err_and(|e| e.to_string().contains("N=300")));
    }

    #[test]
    fn a_bad_size_names_the_input() {
        let mut rng = Lcg(5);
        let d = LayerDims {
            hidden: 64,
            heads: 4,
            kv_heads: 2,
            head_dim: 16,
            intermediate: 96,
            eps: 1e-6,
        };
        let (q, k, v, o) = (
            Owned::new(&mut rng, 64, 64),
            Owned::new(&mut rng, 64, 32),
            Owned::new(&mut rng, 64, 32),
            Owned::new(&mut rng, 64, 64),
        );
        let (g, u, dn) = (
            Owned::new(&mut rng, 64, 96),
            Owned::new(&mut rng, 64, 96),
            Owned::new(&mut rng, 96, 64),
        );
        let ones = vec![1f32; 64];
        let bias = vec![0f32; 64];
        let w = LayerWeights {
            input_norm: &ones,
            post_norm: &ones,
            q: q.w(),
            q_bias: &bias,
            k: k.w(),
            k_bias: &bias[..32],
            v: v.w(),
            v_bias: &bias[..31],
            o: o.w(),
            gate: g.w(),
            up: u.w(),
            down: dn.w(),
        };
        let e = w.check(&d).expect_err("error");
        assert!(e.to_string().starts_with("v_bias: expected 32"), "{e}");
        let bad = LayerDims { kv_heads: 3, ..d };
        assert!(bad.check().is_err());
    }
}
