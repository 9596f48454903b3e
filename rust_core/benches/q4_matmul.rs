//! Criterion bench of the 4-bit decode matmul on one token of Qwen2.5-0.5B (the Sa2VA-1B LLM):
//! 24 layers of q/k/v/o/gate/up/down plus the 151936-row lm_head, 0.31 GB of MatMulNBits weights
//! and scales, far more than the L2 cache. Throughput is in weight bytes; compare it with the
//! machine's copy bandwidth (`python bench/planner.py` measures both in one run).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tools, not library code: a failed setup may panic

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
mod common;

use common::Weight;
use gondola_core::int4::q4_matmul::{gemv_columns, QuantizedRow};
use std::hint::black_box;

const HIDDEN: usize = 896;
const KV: usize = 128;
const MLP: usize = 4864;
const VOCAB: usize = 151936;

fn bench(c: &mut Criterion) {
    let mut weights = Vec::new();
    for layer in 0..24u64 {
        for (i, (n, k)) in [
            (HIDDEN, HIDDEN),
            (KV, HIDDEN),
            (KV, HIDDEN),
            (HIDDEN, HIDDEN),
            (MLP, HIDDEN),
            (MLP, HIDDEN),
            (HIDDEN, MLP),
        ]
        .into_iter()
        .enumerate()
        {
            weights.push(Weight::new(k, n, layer * 8 + i as u64, 0.01));
        }
    }
    weights.push(Weight::new(HIDDEN, VOCAB, 999, 0.01));
    let bytes: usize = weights.iter().map(Weight::bytes).sum();
    let a_hidden: Vec<f32> = (0..HIDDEN).map(|i| (i as f32 * 0.37).sin()).collect();
    let a_mlp: Vec<f32> = (0..MLP).map(|i| (i as f32 * 0.11).cos()).collect();
    let mut row_h = QuantizedRow::new();
    let mut row_m = QuantizedRow::new();
    let mut y = vec![0f32; VOCAB];
    let mut group = c.benchmark_group("q4_matmul");
    group.throughput(Throughput::Bytes(bytes as u64));
    group.sample_size(20);
    group.bench_function("decode_token_qwen2.5_0.5b_1_thread", |b| {
        b.iter(|| {
            for w in &weights {
                let q = w.view();
                let row = if w.k == HIDDEN {
                    row_h.quantize(black_box(&a_hidden));
                    &row_h
                } else {
                    row_m.quantize(black_box(&a_mlp));
                    &row_m
                };
                gemv_columns(row, &q, 0..w.n, &mut y[..w.n]).expect("gemv");
            }
            black_box(&y);
        });
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
