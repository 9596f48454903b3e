//! A 4-bit weight matmul for one or a few activation rows (LLM decode), reading onnxruntime's
//! `com.microsoft.MatMulNBits` weight layout as it is (bits 4, block 32, symmetric, fp32 scales).
//!
//! Why: onnxruntime 1.32's MLAS kernel streams the weights at ~7 GB/s per core on the target
//! AVX-512 CPU, well under memory speed (docs/bundle.md, "The int4 decode kernels on CPU"). This
//! kernel quantises the activation row to int8 per block (as MatMulNBits' accuracy_level 4 does)
//! and multiplies with AVX-512 VNNI, four blocks per 64-byte load, prefetching ahead of the loads.
//!
//! Layout (MatMulNBits): `packed` is [N, K/32, 16] bytes; byte j of a block holds weight 2j in its
//! low nibble and 2j+1 in its high nibble; weight = (nibble - 8) * scale; `scales` is [N, K/32].
//! W is [K, N] and y[m, n] = sum_k a[m, k] * W[k, n]. K need not be a multiple of 32: the last
//! block's padding nibbles are never multiplied by anything but zero activations.

use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::int4::error::{Int4Error, Result};

pub const BLOCK: usize = 32;
const BLOB: usize = BLOCK / 2;
const ZERO_POINT: i32 = 8;

/// One MatMulNBits weight, borrowed and checked.
#[derive(Clone, Copy)]
pub struct Q4Weights<'a> {
    packed: &'a [u8],
    scales: &'a [f32],
    n: usize,
    k: usize,
    blocks: usize,
}

impl<'a> Q4Weights<'a> {
    pub fn new(packed: &'a [u8], scales: &'a [f32], n: usize, k: usize) -> Result<Self> {
        if n == 0 || k == 0 {
            return Err(Int4Error::input(
                "MatMulNBits",
                format!("N and K must be positive, got N={n} K={k}"),
            ));
        }
        let blocks = k.div_ceil(BLOCK);
        // Checked: a product that wraps would match a short buffer.
        let (Some(n_scales), Some(n_bytes)) = (
            n.checked_mul(blocks),
            n.checked_mul(blocks).and_then(|s| s.checked_mul(BLOB)),
        ) else {
            return Err(Int4Error::input(
                "MatMulNBits",
                format!("N={n} K={k} is too large to address"),
            ));
        };
        if packed.len() != n_bytes {
            return Err(Int4Error::input(
                "B",
                format!(
                    "expected N*ceil(K/32)*16 = {n_bytes} bytes for N={n} K={k}, got {}",
                    packed.len()
                ),
            ));
        }
        if scales.len() != n_scales {
            return Err(Int4Error::input(
                "scales",
                format!(
                    "expected N*ceil(K/32) = {n_scales} floats for N={n} K={k}, got {}",
                    scales.len()
                ),
            ));
        }
        Ok(Self {
            packed,
            scales,
            n,
            k,
            blocks,
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn k(&self) -> usize {
        self.k
    }
}

/// One activation row quantised to int8 per block, laid out for the kernels. Blocks go in
/// groups of four (the last blocks of a row alone): a group holds the even-indexed values of its
/// blocks (16 each, in block order), then the odd-indexed ones, which is the order in which the
/// low and high nibbles of the group's packed bytes come out. Per 4-value lane of the dot product
/// it keeps -8 * (sum of the lane's even and odd values), the zero point's share; per block the
/// activation scale.
#[derive(Default)]
pub struct QuantizedRow {
    q: Vec<i8>,
    scale: Vec<f32>,
    lane_offset: Vec<i32>,
    blocks: usize,
}

/// Blocks per group of the kernels' main loop.
const GROUP: usize = 4;

/// The group a block belongs to: (first block, blocks in the group).
fn group_of(b: usize, blocks: usize) -> (usize, usize) {
    let full = blocks / GROUP * GROUP;
    if b < full {
        (b / GROUP * GROUP, GROUP)
    } else {
        (b, 1)
    }
}

impl QuantizedRow {
    pub fn new() -> Self {
        Self::default()
    }

    /// Quantises `a` (length K) for a weight with ceil(K/32) blocks. Every element of the
    /// buffers is written, so they are only resized, not cleared, between rows.
    pub fn quantize(&mut self, a: &[f32]) {
        let blocks = a.len().div_ceil(BLOCK);
        self.blocks = blocks;
        self.q.resize(blocks * BLOCK, 0);
        self.scale.resize(blocks, 0.0);
        self.lane_offset.resize(blocks * BLOB / 4, 0);
        let mut padded = [0f32; BLOCK];
        for b in 0..blocks {
            let src = &a[b * BLOCK..a.len().min((b + 1) * BLOCK)];
            let x: &[f32; BLOCK] = if let Ok(full) = src.try_into() {
                full
            } else {
                padded[..src.len()].copy_from_slice(src);
                &padded
            };
            let (first, size) = group_of(b, blocks);
            let even_at = first * BLOCK + (b - first) * BLOB;
            let (head, tail) = self.q.split_at_mut(even_at + size * BLOB);
            let (even, odd) = (&mut head[even_at..], &mut tail[..BLOB]);
            let (scale, sums) = quantize_block_fast(x, even, odd);
            self.scale[b] = scale;
            for (slot, sum) in self.lane_offset[b * BLOB / 4..][..BLOB / 4]
                .iter_mut()
                .zip(sums)
            {
                *slot = -ZERO_POINT * sum;
            }
        }
    }
}

fn quantize_block_fast(
    x: &[f32; BLOCK],
    even: &mut [i8],
    odd: &mut [i8],
) -> (f32, [i32; BLOB / 4]) {
    #[cfg(target_arch = "x86_64")]
    if fast_path_available() {
        // SAFETY: the features were detected just above; `even` and `odd` hold at least BLOB
        // bytes each (the caller's slices of the row).
        return unsafe { avx512::quantize_block(x, even, odd) };
    }
    quantize_block(x, even, odd)
}

/// One block: its scale (amax / 127), the even-indexed values rounded (ties to even, as the
/// AVX-512 conversion does) into `even`, the odd ones into `odd`, and per 4-value lane the sum
/// of its even and odd values.
fn quantize_block(x: &[f32; BLOCK], even: &mut [i8], odd: &mut [i8]) -> (f32, [i32; BLOB / 4]) {
    let amax = x.iter().fold(0f32, |m, v| m.max(v.abs()));
    let (scale, inv) = scale_of(amax);
    let mut sums = [0i32; BLOB / 4];
    for j in 0..BLOB {
        let e = (x[2 * j] * inv).round_ties_even() as i8;
        let o = (x[2 * j + 1] * inv).round_ties_even() as i8;
        even[j] = e;
        odd[j] = o;
        sums[j / 4] += i32::from(e) + i32::from(o);
    }
    (scale, sums)
}

/// (scale, 1 / scale) of a block whose largest magnitude is `amax`; 0 for an all-zero block.
fn scale_of(amax: f32) -> (f32, f32) {
    let scale = amax / 127.0;
    (scale, if scale > 0.0 { 1.0 / scale } else { 0.0 })
}

/// Set: the portable kernels run even where the CPU has AVX-512, so that a machine with it can
/// test the path every other machine takes.
static PORTABLE_ONLY: AtomicBool = AtomicBool::new(false);

/// Run only the portable kernels (`true`) or the fastest the CPU has (`false`, the default), for
/// the int4 matmul and the decode layer alike, from the next call on.
pub fn set_portable_only(on: bool) {
    PORTABLE_ONLY.store(on, Ordering::Relaxed);
}

/// Whether only the portable kernels run (see `set_portable_only`).
pub fn portable_only() -> bool {
    PORTABLE_ONLY.load(Ordering::Relaxed)
}

/// Whether the AVX-512 VNNI kernel runs here; otherwise the portable one runs (correct, slow).
pub fn fast_path_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        !portable_only()
            && std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// y[c - cols.start] = row · W[:, c] for the columns in `cols`.
pub fn gemv_columns(
    row: &QuantizedRow,
    w: &Q4Weights,
    cols: Range<usize>,
    y: &mut [f32],
) -> Result<()> {
    if row.blocks != w.blocks {
        return Err(Int4Error::input(
            "A",
            format!("row has {} blocks, the weight {}", row.blocks, w.blocks),
        ));
    }
    if cols.end > w.n || cols.start > cols.end || y.len() != cols.len() {
        return Err(Int4Error::input(
            "Y",
            format!("columns {cols:?} of N={} into {} outputs", w.n, y.len()),
        ));
    }
    #[cfg(target_arch = "x86_64")]
    if fast_path_available() {
        // SAFETY: the features the function is compiled for were detected just above; all
        // reads stay inside the lengths checked by Q4Weights::new and QuantizedRow::quantize.
        unsafe { avx512::gemv_columns(row, w, cols, y) };
        return Ok(());
    }
    portable_columns(row, w, cols, y);
    Ok(())
}

/// y = A · W for `m` rows of A (row-major [m, K]), serially.
pub fn matmul(a: &[f32], m: usize, w: &Q4Weights, y: &mut [f32]) -> Result<()> {
    // Checked: with a product that wraps, short buffers would pass and the rows overrun them.
    if m.checked_mul(w.k) != Some(a.len()) {
        return Err(Int4Error::input(
            "A",
            format!("expected {m}x{} floats, got {}", w.k, a.len()),
        ));
    }
    if m.checked_mul(w.n) != Some(y.len()) {
        return Err(Int4Error::input(
            "Y",
            format!("expected {m}x{} floats, got {}", w.n, y.len()),
        ));
    }
    let mut row = QuantizedRow::new();
    for r in 0..m {
        row.quantize(&a[r * w.k..(r + 1) * w.k]);
        gemv_columns(&row, w, 0..w.n, &mut y[r * w.n..(r + 1) * w.n])?;
    }
    Ok(())
}

/// The same arithmetic as the AVX-512 kernel, lane by lane.
fn portable_columns(row: &QuantizedRow, w: &Q4Weights, cols: Range<usize>, y: &mut [f32]) {
    for (out, c) in y.iter_mut().zip(cols) {
        let packed = &w.packed[c * w.blocks * BLOB..][..w.blocks * BLOB];
        let scales = &w.scales[c * w.blocks..][..w.blocks];
        let mut acc = 0f32;
        let mut b = 0;
        while b < w.blocks {
            let (_, size) = group_of(b, w.blocks);
            let bytes = &packed[b * BLOB..][..size * BLOB];
            let even = &row.q[b * BLOCK..][..size * BLOB];
            let odd = &row.q[b * BLOCK + size * BLOB..][..size * BLOB];
            for lane in 0..size * BLOB / 4 {
                let mut dot = row.lane_offset[b * BLOB / 4 + lane];
                for i in 4 * lane..4 * lane + 4 {
                    dot += i32::from(bytes[i] & 0x0F) * i32::from(even[i])
                        + i32::from(bytes[i] >> 4) * i32::from(odd[i]);
                }
                let blk = b + lane / (BLOB / 4);
                acc += dot as f32 * (scales[blk] * row.scale[blk]);
            }
            b += size;
        }
        *out = acc;
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Q4Weights, QuantizedRow, BLOB, BLOCK, GROUP};
    use std::arch::x86_64::{
        _mm512_abs_ps, _mm512_add_epi32, _mm512_and_si512, _mm512_castps128_ps512,
        _mm512_cvtepi32_epi8, _mm512_cvtepi32_ps, _mm512_cvtps_epi32, _mm512_dpbusd_epi32,
        _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_loadu_si512, _mm512_max_ps, _mm512_mul_ps,
        _mm512_permutex2var_ps, _mm512_permutexvar_ps, _mm512_reduce_add_ps, _mm512_reduce_max_ps,
        _mm512_set1_epi8, _mm512_set1_ps, _mm512_set_epi32, _mm512_setzero_ps, _mm512_srli_epi16,
        _mm512_storeu_si512, _mm_add_ps, _mm_add_ss, _mm_and_si128, _mm_cvtepi32_ps, _mm_cvtss_f32,
        _mm_dpbusd_epi32, _mm_loadu_ps, _mm_loadu_si128, _mm_movehl_ps, _mm_mul_ps, _mm_prefetch,
        _mm_set1_epi8, _mm_shuffle_ps, _mm_srli_epi16, _mm_storeu_si128, _MM_HINT_T0,
    };
    use std::ops::Range;

    /// Columns processed together: they share the activation loads.
    const TILE: usize = 4;

    /// How far ahead of its loads the kernel prefetches each column's weights: 8 KiB measured
    /// best on the target VM (2 KiB: -15 %, 16 KiB: -25 %, none: -55 % on a 151936 x 896 weight).
    const PREFETCH_BYTES: usize = 8192;

    /// As super::quantize_block, 16 lanes at a time; the same products and the same rounding
    /// (vcvtps2dq under the default round-to-nearest-even), so the same bytes.
    ///
    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub unsafe fn quantize_block(
        x: &[f32; BLOCK],
        even: &mut [i8],
        odd: &mut [i8],
    ) -> (f32, [i32; BLOB / 4]) {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            debug_assert!(even.len() >= BLOB && odd.len() >= BLOB);
            let (x0, x1) = (
                _mm512_loadu_ps(x.as_ptr()),
                _mm512_loadu_ps(x.as_ptr().add(16)),
            );
            let amax = _mm512_reduce_max_ps(_mm512_max_ps(_mm512_abs_ps(x0), _mm512_abs_ps(x1)));
            let (scale, inv) = super::scale_of(amax);
            let inv = _mm512_set1_ps(inv);
            let evens = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
            let odds = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
            let e = _mm512_cvtps_epi32(_mm512_mul_ps(_mm512_permutex2var_ps(x0, evens, x1), inv));
            let o = _mm512_cvtps_epi32(_mm512_mul_ps(_mm512_permutex2var_ps(x0, odds, x1), inv));
            _mm_storeu_si128(even.as_mut_ptr() as *mut _, _mm512_cvtepi32_epi8(e));
            _mm_storeu_si128(odd.as_mut_ptr() as *mut _, _mm512_cvtepi32_epi8(o));
            let mut lanes = [0i32; 16];
            _mm512_storeu_si512(lanes.as_mut_ptr() as *mut _, _mm512_add_epi32(e, o));
            let mut sums = [0i32; BLOB / 4];
            for (j, s) in sums.iter_mut().enumerate() {
                *s = lanes[4 * j..4 * j + 4].iter().sum();
            }
            (scale, sums)
        }
    }

    /// Per group of four blocks and column: one 64-byte load gives the even (low nibble) and odd
    /// (high nibble) weights of all four blocks, whose two dot products land in the same int32
    /// lanes (lanes 4g..4g+3 belong to block g), so one scale vector serves both.
    ///
    /// # Safety
    /// The CPU must have the target features enabled on this function (its dispatching caller
    /// checks them at run time), and the slices must have the lengths documented above.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    pub unsafe fn gemv_columns(
        row: &QuantizedRow,
        w: &Q4Weights,
        cols: Range<usize>,
        y: &mut [f32],
    ) {
        // SAFETY: the caller upholds this function's `# Safety` contract.
        unsafe {
            let blocks = w.blocks;
            let groups = blocks / GROUP;
            let low = _mm512_set1_epi8(0x0F);
            let lane_block = _mm512_set_epi32(3, 3, 3, 3, 2, 2, 2, 2, 1, 1, 1, 1, 0, 0, 0, 0);
            let q = row.q.as_ptr();
            let asc = row.scale.as_ptr();
            let off = row.lane_offset.as_ptr();
            let mut c = cols.start;
            let mut out = 0;
            while c < cols.end {
                let tile = TILE.min(cols.end - c);
                let mut acc = [_mm512_setzero_ps(); TILE];
                let mut wp = [std::ptr::null::<u8>(); TILE];
                let mut sp = [std::ptr::null::<f32>(); TILE];
                for t in 0..tile {
                    wp[t] = w.packed.as_ptr().add((c + t) * blocks * BLOB);
                    sp[t] = w.scales.as_ptr().add((c + t) * blocks);
                }
                for g in 0..groups {
                    let b = g * GROUP;
                    let even = _mm512_loadu_si512(q.add(b * BLOCK) as *const _);
                    let odd = _mm512_loadu_si512(q.add(b * BLOCK + GROUP * BLOB) as *const _);
                    let lane_off = _mm512_loadu_si512(off.add(b * BLOB / 4) as *const _);
                    let a_scale = _mm_loadu_ps(asc.add(b));
                    for t in 0..tile {
                        // far enough ahead that DRAM latency overlaps the arithmetic (the hardware
                        // prefetcher alone leaves the kernel at ~60 % of the read bandwidth)
                        _mm_prefetch::<_MM_HINT_T0>(
                            wp[t].wrapping_add(b * BLOB + PREFETCH_BYTES) as *const i8
                        );
                        if g % 4 == 0 {
                            _mm_prefetch::<_MM_HINT_T0>(
                                sp[t].wrapping_add(b + PREFETCH_BYTES / 4) as *const i8
                            );
                        }
                        let bytes = _mm512_loadu_si512(wp[t].add(b * BLOB) as *const _);
                        let lo = _mm512_and_si512(bytes, low);
                        let hi = _mm512_and_si512(_mm512_srli_epi16(bytes, 4), low);
                        let dot =
                            _mm512_dpbusd_epi32(_mm512_dpbusd_epi32(lane_off, lo, even), hi, odd);
                        let s = _mm_mul_ps(_mm_loadu_ps(sp[t].add(b)), a_scale);
                        let s = _mm512_permutexvar_ps(lane_block, _mm512_castps128_ps512(s));
                        acc[t] = _mm512_fmadd_ps(_mm512_cvtepi32_ps(dot), s, acc[t]);
                    }
                }
                let mut sums = [0f32; TILE];
                for t in 0..tile {
                    sums[t] = _mm512_reduce_add_ps(acc[t]);
                }
                let low128 = _mm_set1_epi8(0x0F);
                for b in groups * GROUP..blocks {
                    let even = _mm_loadu_si128(q.add(b * BLOCK) as *const _);
                    let odd = _mm_loadu_si128(q.add(b * BLOCK + BLOB) as *const _);
                    let lane_off = _mm_loadu_si128(off.add(b * BLOB / 4) as *const _);
                    for t in 0..tile {
                        let bytes = _mm_loadu_si128(wp[t].add(b * BLOB) as *const _);
                        let lo = _mm_and_si128(bytes, low128);
                        let hi = _mm_and_si128(_mm_srli_epi16(bytes, 4), low128);
                        let dot = _mm_dpbusd_epi32(_mm_dpbusd_epi32(lane_off, lo, even), hi, odd);
                        let v = _mm_cvtepi32_ps(dot);
                        let v = _mm_add_ps(v, _mm_movehl_ps(v, v));
                        let v = _mm_add_ss(v, _mm_shuffle_ps(v, v, 1));
                        sums[t] += _mm_cvtss_f32(v) * (*sp[t].add(b) * *asc.add(b));
                    }
                }
                // element by element: a slice copy of a runtime length is a memcpy call, ~1 ms per
                // token over the 456k columns of a decode step
                for (t, &v) in sums.iter().enumerate().take(tile) {
                    y[out + t] = v;
                }
                c += tile;
                out += tile;
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A seeded LCG: the tests' inputs, reproducible without a dependency.
    pub(crate) struct Lcg(pub u64);
    impl Lcg {
        pub fn next(&mut self) -> u64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            self.0 >> 33
        }
        /// Uniform in [-1, 1], in steps of 1e-4.
        pub fn f32(&mut self) -> f32 {
            (self.next() % 20001) as f32 / 10000.0 - 1.0
        }
    }

    fn random_weight(rng: &mut Lcg, n: usize, k: usize) -> (Vec<u8>, Vec<f32>) {
        let blocks = k.div_ceil(BLOCK);
        let packed = (0..n * blocks * BLOB).map(|_| rng.next() as u8).collect();
        let scales = (0..n * blocks)
            .map(|_| 0.01 + rng.f32().abs() * 0.05)
            .collect();
        (packed, scales)
    }

    /// The dequantised weight, [K, N] row-major: the definition the kernels are tested against.
    fn dequantize(w: &Q4Weights) -> Vec<f32> {
        let mut out = vec![0f32; w.k * w.n];
        for n in 0..w.n {
            for b in 0..w.blocks {
                let s = w.scales[n * w.blocks + b];
                let blob = &w.packed[(n * w.blocks + b) * BLOB..][..BLOB];
                for (j, &byte) in blob.iter().enumerate() {
                    for (h, nib) in [(0, byte & 0x0F), (1, byte >> 4)] {
                        let k = b * BLOCK + 2 * j + h;
                        if k < w.k {
                            out[k * w.n + n] = (i32::from(nib) - ZERO_POINT) as f32 * s;
                        }
                    }
                }
            }
        }
        out
    }

    /// y from the dequantised weight and the int8-rounded activations, in f64.
    fn reference(a: &[f32], w: &Q4Weights) -> Vec<f64> {
        let dense = dequantize(w);
        let mut aq = a.to_vec();
        for chunk in aq.chunks_mut(BLOCK) {
            let amax = chunk.iter().fold(0f32, |m, v| m.max(v.abs()));
            let s = amax / 127.0;
            for v in chunk.iter_mut() {
                *v = if s > 0.0 { (*v / s).round() * s } else { 0.0 };
            }
        }
        (0..w.n)
            .map(|n| {
                (0..w.k)
                    .map(|k| f64::from(aq[k]) * f64::from(dense[k * w.n + n]))
                    .sum()
            })
            .collect()
    }

    fn check(n: usize, k: usize, seed: u64) {
        let mut rng = Lcg(seed);
        let (packed, scales) = random_weight(&mut rng, n, k);
        let w = Q4Weights::new(&packed, &scales, n, k).expect("weight");
        let a: Vec<f32> = (0..k).map(|_| rng.f32() * 3.0).collect();
        let want = reference(&a, &w);
        let mut got = vec![0f32; n];
        matmul(&a, 1, &w, &mut got).expect("matmul");
        let mut row = QuantizedRow::new();
        row.quantize(&a);
        let mut portable = vec![0f32; n];
        portable_columns(&row, &w, 0..n, &mut portable);
        for i in 0..n {
            let tol = 1e-4 * (1.0 + want[i].abs());
            assert!(
                (f64::from(got[i]) - want[i]).abs() < tol,
                "N={n} K={k} col {i}: {} vs {}",
                got[i],
                want[i]
            );
            assert!(
                (f64::from(portable[i]) - want[i]).abs() < tol,
                "portable col {i}: {} vs {}",
                portable[i],
                want[i]
            );
        }
    }

    #[test]
    fn matches_the_dequantised_weight_for_even_odd_and_partial_block_counts() {
        for (n, k, seed) in [
            (5, 64, 1),
            (8, 896, 2),
            (7, 96, 3),
            (3, 70, 4),
            (1, 32, 5),
            (13, 4864, 6),
            (4, 20, 7),
        ] {
            check(n, k, seed);
        }
    }

    #[test]
    fn column_ranges_give_the_same_values_as_the_whole() {
        let mut rng = Lcg(9);
        let (n, k) = (11, 160);
        let (packed, scales) = random_weight(&mut rng, n, k);
        let w = Q4Weights::new(&packed, &scales, n, k).expect("weight");
        let a: Vec<f32> = (0..k).map(|_| rng.f32()).collect();
        let mut row = QuantizedRow::new();
        row.quantize(&a);
        let mut whole = vec![0f32; n];
        gemv_columns(&row, &w, 0..n, &mut whole).expect("whole");
        let mut part = vec![0f32; 6];
        gemv_columns(&row, &w, 3..9, &mut part).expect("part");
        assert_eq!(&whole[3..9], &part[..]);
    }

    #[test]
    fn the_avx512_quantisation_writes_the_portable_bytes() {
        if !fast_path_available() {
            return;
        }
        let mut rng = Lcg(11);
        for case in 0..200 {
            let mut x = [0f32; BLOCK];
            for v in &mut x {
                *v = rng.f32() * 10.0;
            }
            if case % 3 == 0 {
                // exact halves after scaling: the rounding mode decides them
                x[0] = 127.0;
                for (j, v) in x.iter_mut().enumerate().skip(1) {
                    *v = (j as f32 - 16.0) + 0.5;
                }
            }
            let (mut e0, mut o0, mut e1, mut o1) =
                ([0i8; BLOB], [0i8; BLOB], [0i8; BLOB], [0i8; BLOB]);
            let portable = quantize_block(&x, &mut e0, &mut o0);
            // SAFETY: the features were checked above.
            let wide = unsafe { avx512::quantize_block(&x, &mut e1, &mut o1) };
            assert_eq!(portable, wide, "case {case}");
            assert_eq!((e0, o0), (e1, o1), "case {case}");
        }
    }

    #[test]
    fn portable_only_turns_the_fast_path_off() {
        set_portable_only(true);
        let forced = fast_path_available();
        set_portable_only(false);
        assert!(!forced);
    }

    #[test]
    fn wrong_lengths_name_the_array() {
        let e = Q4Weights::new(&[0u8; 10], &[0f32; 2], 2, 64)
            .err()
            .expect("error");
        assert!(e.to_string().starts_with("B: expected"), "{e}");
        let e = Q4Weights::new(&[0u8; 64], &[0f32; 3], 2, 64)
            .err()
            .expect("error");
        assert!(e.to_string().starts_with("scales: expected"), "{e}");
        let packed = [0u8; 64];
        let scales = [0f32; 4];
        let w = Q4Weights::new(&packed, &scales, 2, 64).expect("weight");
        let mut y = [0f32; 2];
        assert!(matmul(&[0f32; 63], 1, &w, &mut y).is_err());
    }
}
