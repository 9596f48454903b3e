//! proptest over the pure-Rust int4 entry points: `Q4Weights::new` + `q4_matmul::matmul`,
//! `QuantizedRow::quantize` + `gemv_columns` / `gemv` / `gemv_group`, `decode_layer` and
//! `decode_head`. Each case starts from a valid call (small weights in MatMulNBits' layout) and
//! makes a random share of its arguments hostile: N, K, M, the layer's sizes, the cache capacity,
//! the position and the visible rows 0 or huge (products that wrap), buffer lengths that do not
//! match the shape, K of one weight off against the activation or the layer, NaN/inf/1e30/
//! denormal activations, scales, norms, biases and RoPE tables, epsilon NaN/negative. The
//! contract: Ok (every output written) or an `Int4Error`; never a panic. The kernels run their
//! portable path on CPUs without AVX-512 VNNI, the fast one where the CPU has it. PROPTEST_CASES
//! sets the case count per entry point (default 256); with GONDOLA_RELIABILITY_DIR set, each test
//! writes `fuzz_rust_<entry>.json` there (docs/reliability.md). Overflow checks on catch
//! arithmetic overflow too: `CARGO_PROFILE_RELEASE_OVERFLOW_CHECKS=true cargo test --release
//! --test fuzz_int4`.

mod fuzz_common;

use std::cell::RefCell;

use fuzz_common::{
    len_off, len_off_w, length, poison, poison_values, product, real, runner, size, size_w,
    variant, write_row, Fill, Tally,
};
use gondola_core::int4::decode_layer::{
    decode_head, decode_layer, gemv, gemv_group, LayerCache, LayerDims, LayerWeights, Parallel,
    Rope, Scratch, Serial,
};
use gondola_core::int4::q4_matmul::{gemv_columns, matmul, Q4Weights, QuantizedRow, BLOCK};
use gondola_core::int4::Int4Error;
use proptest::prelude::*;

fn err_name(stage: &str, e: &Int4Error) -> String {
    format!("{stage} Int4Error::{}", variant(&format!("{e:?}")))
}

/// Runs the tasks last to first: another order than `Serial`, as a thread pool may take them.
struct Reversed;

impl Parallel for Reversed {
    fn run(&self, tasks: usize, task: &(dyn Fn(usize) + Sync)) {
        (0..tasks).rev().for_each(task);
    }
}

fn par(reversed: bool) -> &'static dyn Parallel {
    if reversed {
        &Reversed
    } else {
        &Serial
    }
}

/// One weight's buffers: packed nibbles and scales for `n` x `k` (lengths changed by `off`),
/// scales at times hostile.
#[derive(Debug, Clone)]
struct WeightKnobs {
    off_b: isize,
    off_s: isize,
    scale_poison: Vec<(usize, usize)>,
}

fn weight_knobs() -> impl Strategy<Value = WeightKnobs> {
    weight_knobs_w(12)
}

/// `weight_knobs` with buffer lengths right at weight `w` (off at 1).
fn weight_knobs_w(w: u32) -> impl Strategy<Value = WeightKnobs> {
    (len_off_w(w), len_off_w(w), poison()).prop_map(|(off_b, off_s, scale_poison)| WeightKnobs {
        off_b,
        off_s,
        scale_poison,
    })
}

struct WeightBufs {
    packed: Vec<u8>,
    scales: Vec<f32>,
    n: usize,
    k: usize,
}

impl WeightKnobs {
    fn build(&self, fill: &mut Fill, n: usize, k: usize) -> WeightBufs {
        let blocks = k.div_ceil(BLOCK);
        let nb = length(product(&[n, blocks, BLOCK / 2]), self.off_b, fill, 1 << 16);
        let ns = length(product(&[n, blocks]), self.off_s, fill, 1 << 12);
        let packed = fill.bytes(nb);
        let mut scales = fill.f32s(ns, -0.05, 0.05);
        poison_values(&mut scales, &self.scale_poison);
        WeightBufs {
            packed,
            scales,
            n,
            k,
        }
    }
}

impl WeightBufs {
    fn weights(&self) -> Result<Q4Weights<'_>, Int4Error> {
        Q4Weights::new(&self.packed, &self.scales, self.n, self.k)
    }
}

fn activations(fill: &mut Fill, n: usize, bad: &[(usize, usize)]) -> Vec<f32> {
    let mut a = fill.f32s(n, -2.0, 2.0);
    poison_values(&mut a, bad);
    a
}

#[test]
fn q4_matmul_is_ok_or_an_error() {
    let tally = Tally::default();
    let strategy = (
        any::<u64>(),
        (size(1..12), size(1..100), size(0..4)),
        weight_knobs(),
        (len_off(), len_off(), poison()),
    );
    runner()
        .run(&strategy, |(seed, (n, k, m), wk, (off_a, off_y, bad))| {
            let mut fill = Fill::new(seed);
            let bufs = wk.build(&mut fill, n, k);
            let w = match bufs.weights() {
                Err(e) => {
                    tally.add(&err_name("Q4Weights::new", &e));
                    return Ok(());
                }
                Ok(w) => w,
            };
            let na = length(product(&[m, k]), off_a, &mut fill, 1 << 12);
            let a = activations(&mut fill, na, &bad);
            let ny = length(product(&[m, n]), off_y, &mut fill, 1 << 12);
            let mut y = vec![f32::NAN; ny];
            if let Err(e) = matmul(&a, m, &w, &mut y) {
                tally.add(&err_name("matmul", &e));
            } else {
                // every output written: a finite input row gives finite outputs
                let finite =
                    a.iter().all(|x| x.abs() < 1e35) && bufs.scales.iter().all(|x| x.abs() < 1.0);
                prop_assert!(!finite || y.iter().all(|v| v.is_finite()));
                tally.add("Ok");
            }
            Ok(())
        })
        .unwrap();
    write_row(
        "fuzz_rust_q4_matmul",
        "gondola_core::int4 Q4Weights::new + q4_matmul::matmul (cargo test --release --test fuzz_int4, proptest, \
         deterministic RNG): N 1-11, K 1-99, M 0-3, each at times 0 or huge (2^32, 2^63, usize::MAX: products \
         that wrap), packed-weight, scale, activation and output lengths off by up to 3, NaN/inf/1e30/denormal \
         scales and activations",
        &tally,
    );
}

#[test]
fn q4_gemv_is_ok_or_an_error() {
    let tally = Tally::default();
    let strategy = (
        any::<u64>(),
        (
            prop_oneof![8 => 1usize..12, 1 => 250usize..700],
            1usize..100,
            prop_oneof![8 => Just(0isize), 1 => -40isize..40],
        ),
        weight_knobs(),
        (
            prop_oneof![4 => Just(None), 1 => Just(Some((0usize, 0usize))), 1 => (0usize..800, 0usize..800).prop_map(Some)],
            len_off(),
            poison(),
            0u8..3,
            any::<bool>(),
        ),
    );
    let row = RefCell::new(QuantizedRow::new());
    runner()
        .run(
            &strategy,
            |(seed, (n, k, off_k), wk, (cols, off_y, bad, which, reversed))| {
                let mut fill = Fill::new(seed);
                let bufs = wk.build(&mut fill, n, k);
                let w = match bufs.weights() {
                    Err(e) => {
                        tally.add(&err_name("Q4Weights::new", &e));
                        return Ok(());
                    }
                    Ok(w) => w,
                };
                // the activation row, at times of another K than the weight's
                let a = activations(&mut fill, k.saturating_add_signed(off_k), &bad);
                let mut row = row.borrow_mut();
                row.quantize(&a);
                let result = match which {
                    0 => {
                        let (lo, hi) = cols.unwrap_or((0, n));
                        let mut y = vec![0f32; hi.saturating_sub(lo).saturating_add_signed(off_y)];
                        gemv_columns(&row, &w, lo..hi, &mut y)
                    }
                    1 => {
                        let mut y = vec![0f32; n.saturating_add_signed(off_y)];
                        gemv(par(reversed), &row, &w, &mut y)
                    }
                    _ => {
                        // the same weight twice, as q/k/v share one row
                        let (mut y1, mut y2) =
                            (vec![0f32; n], vec![0f32; n.saturating_add_signed(off_y)]);
                        gemv_group(
                            par(reversed),
                            &row,
                            &mut [(&w, &mut y1[..]), (&w, &mut y2[..])],
                        )
                    }
                };
                match result {
                    Err(e) => tally.add(&err_name(
                        ["gemv_columns", "gemv", "gemv_group"][which as usize],
                        &e,
                    )),
                    Ok(()) => tally.add("Ok"),
                }
                Ok(())
            },
        )
        .unwrap();
    write_row(
        "fuzz_rust_q4_gemv",
        "gondola_core::int4 QuantizedRow::quantize + gemv_columns / gemv / gemv_group (serial and in reverse \
         task order) (cargo test --release --test fuzz_int4): N 1-11 or 250-699 (several tasks), K 1-99, the \
         activation row's K off by up to 40, column ranges reversed or past N, output lengths off by up to 3, \
         NaN/inf/1e30/denormal activations and scales, one QuantizedRow reused across cases",
        &tally,
    );
}

// ---------------------------------------------------------------------------------------------
// The decode layer

#[derive(Debug, Clone)]
struct LayerKnobs {
    seed: u64,
    /// The sizes the buffers are made for.
    hidden: usize,
    kv_heads: usize,
    rep: usize,
    head_dim: usize,
    intermediate: usize,
    /// The sizes the call is told (mostly the same).
    told: [usize; 5],
    eps: f64,
    weights: Vec<WeightKnobs>,
    /// Which weight gets K + 1 (7: none).
    wrong_k: usize,
    /// Length changes of input_norm, post_norm, q/k/v biases, cos, sin, hidden, key, value.
    off: Vec<isize>,
    positions: usize,
    rope_head_dim: usize,
    position: usize,
    capacity: usize,
    visible: usize,
    poisons: Vec<Vec<(usize, usize)>>,
    reversed: bool,
}

fn layer_knobs() -> impl Strategy<Value = LayerKnobs> {
    (
        (
            any::<u64>(),
            prop::sample::select(vec![8usize, 16, 32, 33, 40]),
            1usize..3,
            1usize..3,
            prop::sample::select(vec![2usize, 4, 8]),
            1usize..40,
        ),
        prop::collection::vec((size_w(1..2, 40), any::<bool>()), 5),
        real(1e-6..1e-5),
        (
            prop::collection::vec(weight_knobs_w(80), 7),
            prop_oneof![12 => Just(7usize), 1 => 0usize..7],
        ),
        prop::collection::vec(len_off_w(50), 10),
        (
            size(1..9),
            prop_oneof![10 => Just(None), 1 => (0usize..10).prop_map(Some)],
        ),
        (size_w(0..10, 30), size_w(1..9, 30), size_w(0..10, 30)),
        (prop::collection::vec(poison(), 6), any::<bool>()),
    )
        .prop_map(
            |(
                (seed, hidden, kv_heads, rep, head_dim, intermediate),
                told,
                eps,
                (weights, wrong_k),
                off,
                (positions, rope_head_dim),
                (position, capacity, visible),
                (poisons, reversed),
            )| {
                let real_dims = [hidden, rep * kv_heads, kv_heads, head_dim, intermediate];
                // mostly the true size; at times 0, huge (from `size`) or one more
                let mut t = [0usize; 5];
                for (i, (s, plus)) in told.iter().enumerate() {
                    t[i] = match s {
                        1 => real_dims[i],
                        0 => 0,
                        _ if *plus => real_dims[i] + 1,
                        huge => *huge,
                    };
                }
                LayerKnobs {
                    seed,
                    hidden,
                    kv_heads,
                    rep,
                    head_dim,
                    intermediate,
                    told: t,
                    eps,
                    weights,
                    wrong_k,
                    off,
                    positions,
                    rope_head_dim: rope_head_dim.unwrap_or(head_dim),
                    // mostly a position inside the tables and a visible count inside the cache
                    position: if position < 10 {
                        position % positions.max(1)
                    } else {
                        position
                    },
                    capacity,
                    visible: if (1..10).contains(&visible) {
                        visible.min(capacity.max(1))
                    } else {
                        visible
                    },
                    poisons,
                    reversed,
                }
            },
        )
}

#[test]
fn decode_layer_is_ok_or_an_error() {
    let tally = Tally::default();
    let scratch = RefCell::new(Scratch::default());
    runner()
        .run(&layer_knobs(), |kn| {
            let mut fill = Fill::new(kn.seed);
            let (hd, kv) = (kn.head_dim, kn.kv_heads);
            let heads = kn.rep * kv;
            let (qw, kvw) = (heads * hd, kv * hd);
            // (K, N) of q, k, v, o, gate, up, down
            let shapes = [
                (kn.hidden, qw),
                (kn.hidden, kvw),
                (kn.hidden, kvw),
                (qw, kn.hidden),
                (kn.hidden, kn.intermediate),
                (kn.hidden, kn.intermediate),
                (kn.intermediate, kn.hidden),
            ];
            let bufs: Vec<WeightBufs> = shapes
                .iter()
                .enumerate()
                .map(|(i, &(k, n))| {
                    kn.weights[i].build(&mut fill, n, if i == kn.wrong_k { k + 1 } else { k })
                })
                .collect();
            let mut ws = Vec::with_capacity(7);
            for b in &bufs {
                match b.weights() {
                    Ok(w) => ws.push(w),
                    Err(e) => {
                        tally.add(&err_name("Q4Weights::new", &e));
                        return Ok(());
                    }
                }
            }
            let mut vecs: Vec<Vec<f32>> = [kn.hidden, kn.hidden, qw, kvw, kvw]
                .iter()
                .zip(&kn.off)
                .map(|(&n, &off)| fill.f32s(n.saturating_add_signed(off), 0.5, 1.5))
                .collect();
            for (v, bad) in vecs.iter_mut().zip(&kn.poisons) {
                poison_values(v, bad);
            }
            let half = kn.rope_head_dim / 2;
            let cos = fill.f32s(
                (kn.positions.min(1 << 10) * half).saturating_add_signed(kn.off[5]),
                -1.0,
                1.0,
            );
            let sin = fill.f32s(
                (kn.positions.min(1 << 10) * half).saturating_add_signed(kn.off[6]),
                -1.0,
                1.0,
            );
            let mut h = activations(
                &mut fill,
                kn.hidden.saturating_add_signed(kn.off[7]),
                &kn.poisons[5],
            );
            let cache_len = product(&[kv, kn.capacity, hd]);
            let (nk, nv) = (
                length(cache_len, kn.off[8], &mut fill, 1 << 12),
                length(cache_len, kn.off[9], &mut fill, 1 << 12),
            );
            let mut key = fill.f32s(nk, -1.0, 1.0);
            let mut value = fill.f32s(nv, -1.0, 1.0);
            let d = LayerDims {
                hidden: kn.told[0],
                heads: kn.told[1],
                kv_heads: kn.told[2],
                head_dim: kn.told[3],
                intermediate: kn.told[4],
                eps: kn.eps as f32,
            };
            let w = LayerWeights {
                input_norm: &vecs[0],
                post_norm: &vecs[1],
                q: ws[0],
                q_bias: &vecs[2],
                k: ws[1],
                k_bias: &vecs[3],
                v: ws[2],
                v_bias: &vecs[4],
                o: ws[3],
                gate: ws[4],
                up: ws[5],
                down: ws[6],
            };
            let rope = match Rope::new(&cos, &sin, kn.rope_head_dim) {
                Err(e) => {
                    tally.add(&err_name("Rope::new", &e));
                    return Ok(());
                }
                Ok(r) => r,
            };
            let mut cache = LayerCache {
                key: &mut key,
                value: &mut value,
                capacity: kn.capacity,
            };
            let mut s = scratch.borrow_mut();
            match decode_layer(
                par(kn.reversed),
                &d,
                &w,
                &rope,
                kn.position,
                kn.visible,
                &mut h,
                &mut cache,
                &mut s,
            ) {
                Err(e) => tally.add(&err_name("decode_layer", &e)),
                Ok(()) => tally.add("Ok"),
            }
            Ok(())
        })
        .unwrap();
    write_row(
        "fuzz_rust_decode_layer",
        "gondola_core::int4 decode_layer::decode_layer (cargo test --release --test fuzz_int4): a layer of \
         hidden 8-40, 1-4 heads over 1-2 KV heads, head_dim 2-8, intermediate 1-39, the sizes it is told each \
         at times 0, one more or huge (2^63 + 1, usize::MAX: products that wrap), one weight's K off by one, \
         buffer lengths (norms, biases, RoPE tables, hidden, K/V cache) off by up to 3, RoPE tables for another \
         head_dim, positions and visible rows past the tables and the cache or huge, cache capacity 0 or huge, \
         NaN/inf/1e30 activations, norms and biases, epsilon NaN/inf/negative, serial or reversed tasks, one \
         Scratch reused across cases",
        &tally,
    );
}

#[test]
fn decode_head_is_ok_or_an_error() {
    let tally = Tally::default();
    let row = RefCell::new(QuantizedRow::new());
    let strategy = (
        any::<u64>(),
        (
            1usize..70,
            prop_oneof![8 => 1usize..20, 1 => 250usize..600],
            prop_oneof![10 => Just(0isize), 1 => -2isize..=2],
        ),
        weight_knobs(),
        (len_off(), len_off(), len_off(), real(1e-6..1e-5)),
        (poison(), poison(), any::<bool>()),
    );
    runner()
        .run(
            &strategy,
            |(
                seed,
                (hidden, vocab, off_k),
                wk,
                (off_norm, off_hidden, off_logits, eps),
                (bad_h, bad_norm, reversed),
            )| {
                let mut fill = Fill::new(seed);
                let bufs = wk.build(&mut fill, vocab, hidden.saturating_add_signed(off_k).max(1));
                let lm = match bufs.weights() {
                    Err(e) => {
                        tally.add(&err_name("Q4Weights::new", &e));
                        return Ok(());
                    }
                    Ok(w) => w,
                };
                let h = activations(&mut fill, hidden, &bad_h);
                let mut norm = fill.f32s(hidden.saturating_add_signed(off_norm), 0.5, 1.5);
                poison_values(&mut norm, &bad_norm);
                let mut out_hidden = vec![0f32; hidden.saturating_add_signed(off_hidden)];
                let mut logits = vec![0f32; vocab.saturating_add_signed(off_logits)];
                let mut row = row.borrow_mut();
                match decode_head(
                    par(reversed),
                    &h,
                    &norm,
                    eps as f32,
                    &lm,
                    &mut out_hidden,
                    &mut logits,
                    &mut row,
                ) {
                    Err(e) => tally.add(&err_name("decode_head", &e)),
                    Ok(()) => tally.add("Ok"),
                }
                Ok(())
            },
        )
        .unwrap();
    write_row(
        "fuzz_rust_decode_head",
        "gondola_core::int4 decode_layer::decode_head (cargo test --release --test fuzz_int4): hidden 1-69, \
         vocab 1-19 or 250-599 (several tasks), lm_head K off by up to 2, packed/scale/norm/output lengths off \
         by up to 3, NaN/inf/1e30/denormal activations, norms and scales, epsilon NaN/inf/negative",
        &tally,
    );
}

// ---------------------------------------------------------------------------------------------
// Cases the harness found, kept as regressions

#[test]
fn matmul_rows_whose_size_wraps_are_an_error() {
    // M * K = 2^63 * 2 wraps to 0, which empty A and Y matched
    let (packed, scales) = (vec![0u8; 2 * 16], vec![1f32; 2]);
    let w = Q4Weights::new(&packed, &scales, 2, 2).unwrap();
    let r = matmul(&[], 1 << 63, &w, &mut []);
    assert!(matches!(r, Err(Int4Error::Input { .. })), "{r:?}");
}

#[test]
fn weights_whose_size_wraps_are_an_error() {
    let r = Q4Weights::new(&[], &[], 1 << 60, 32);
    assert!(matches!(r, Err(Int4Error::Input { .. })));
}

#[test]
fn a_cache_capacity_whose_size_wraps_is_an_error() {
    // kv_heads * capacity * head_dim = 1 * 2^63 * 2 wraps to 0, which an empty cache matched
    let d = LayerDims {
        hidden: 32,
        heads: 1,
        kv_heads: 1,
        head_dim: 2,
        intermediate: 32,
        eps: 1e-6,
    };
    let mut fill = Fill::new(1);
    let make = |fill: &mut Fill, n: usize, k: usize| WeightBufs {
        packed: fill.bytes(n * k.div_ceil(BLOCK) * 16),
        scales: fill.f32s(n * k.div_ceil(BLOCK), -0.05, 0.05),
        n,
        k,
    };
    let bufs = [
        make(&mut fill, 2, 32),
        make(&mut fill, 2, 32),
        make(&mut fill, 2, 32),
        make(&mut fill, 32, 2),
        make(&mut fill, 32, 32),
        make(&mut fill, 32, 32),
        make(&mut fill, 32, 32),
    ];
    let ws: Vec<Q4Weights> = bufs.iter().map(|b| b.weights().unwrap()).collect();
    let (norm, bias) = (vec![1f32; 32], vec![0f32; 2]);
    let w = LayerWeights {
        input_norm: &norm,
        post_norm: &norm,
        q: ws[0],
        q_bias: &bias,
        k: ws[1],
        k_bias: &bias,
        v: ws[2],
        v_bias: &bias,
        o: ws[3],
        gate: ws[4],
        up: ws[5],
        down: ws[6],
    };
    let (cos, sin) = ([1f32], [0f32]);
    let rope = Rope::new(&cos, &sin, 2).unwrap();
    let mut h = vec![0.5f32; 32];
    let mut cache = LayerCache {
        key: &mut [],
        value: &mut [],
        capacity: 1 << 63,
    };
    let r = decode_layer(
        &Serial,
        &d,
        &w,
        &rope,
        0,
        1,
        &mut h,
        &mut cache,
        &mut Scratch::default(),
    );
    assert!(matches!(r, Err(Int4Error::Input { .. })), "{r:?}");
}

#[test]
fn heads_whose_width_wraps_are_an_error() {
    // heads * head_dim = (2^63 + 1) * 2 wraps to 2, the q weight's width
    let d = LayerDims {
        hidden: 32,
        heads: (1 << 63) + 1,
        kv_heads: 1,
        head_dim: 2,
        intermediate: 32,
        eps: 1e-6,
    };
    assert!(matches!(d.check(), Err(Int4Error::Input { .. })));
}
