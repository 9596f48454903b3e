//! Criterion bench of one decode token through the 24 decoder layers of Qwen2.5-0.5B (the
//! Sa2VA-1B LLM) with `decode_layer` (gondola.cpu::DecodeLayerQ4's body), at 1 and 900 cached
//! positions: the difference is the attention over the cache. Compare the weight bytes with the
//! machine's bandwidth (`python bench/planner.py` measures the whole step against its baselines).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tools, not library code: a failed setup may panic

mod common;

use common::Weight;
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use gondola_core::int4::decode_layer::{
    decode_layer, LayerCache, LayerDims, LayerWeights, Rope, Scratch, Serial,
};
use std::hint::black_box;

const HIDDEN: usize = 896;
const HEADS: usize = 14;
const KV_HEADS: usize = 2;
const HEAD_DIM: usize = 64;
const MLP: usize = 4864;
const LAYERS: usize = 24;
const CAPACITY: usize = 1024;

fn bench(c: &mut Criterion) {
    let d = LayerDims {
        hidden: HIDDEN,
        heads: HEADS,
        kv_heads: KV_HEADS,
        head_dim: HEAD_DIM,
        intermediate: MLP,
        eps: 1e-6,
    };
    let (q_w, kv_w) = (HEADS * HEAD_DIM, KV_HEADS * HEAD_DIM);
    let layers: Vec<[Weight; 7]> = (0..LAYERS as u64)
        .map(|l| {
            let s = l * 8;
            [
                Weight::new(HIDDEN, q_w, s, 0.002),
                Weight::new(HIDDEN, kv_w, s + 1, 0.002),
                Weight::new(HIDDEN, kv_w, s + 2, 0.002),
                Weight::new(q_w, HIDDEN, s + 3, 0.002),
                Weight::new(HIDDEN, MLP, s + 4, 0.002),
                Weight::new(HIDDEN, MLP, s + 5, 0.002),
                Weight::new(MLP, HIDDEN, s + 6, 0.002),
            ]
        })
        .collect();
    let bytes: usize = layers.iter().flatten().map(Weight::bytes).sum();
    let ones = vec![1f32; HIDDEN];
    let bias = vec![0.01f32; q_w];
    let positions = 4096;
    let cos: Vec<f32> = (0..positions * HEAD_DIM / 2)
        .map(|i| (i as f32 * 1e-3).cos())
        .collect();
    let sin: Vec<f32> = (0..positions * HEAD_DIM / 2)
        .map(|i| (i as f32 * 1e-3).sin())
        .collect();
    let rope = Rope::new(&cos, &sin, HEAD_DIM).expect("rope");
    let cache_len = KV_HEADS * CAPACITY * HEAD_DIM;
    let mut caches: Vec<(Vec<f32>, Vec<f32>)> = (0..LAYERS)
        .map(|l| {
            let f = |i: usize| ((i + l) as f32 * 0.37).sin();
            (
                (0..cache_len).map(f).collect(),
                (0..cache_len).map(|i| f(i + 7)).collect(),
            )
        })
        .collect();
    let mut scratch = Scratch::default();
    let mut group = c.benchmark_group("decode_layer");
    group.throughput(Throughput::Bytes(bytes as u64));
    group.sample_size(20);
    for visible in [1usize, 900] {
        group.bench_function(
            format!("24_layers_qwen2.5_0.5b_{visible}_positions_1_thread"),
            |b| {
                b.iter(|| {
                    let mut h: Vec<f32> = (0..HIDDEN).map(|i| (i as f32 * 0.11).cos()).collect();
                    for (l, (k, v)) in layers.iter().zip(caches.iter_mut()) {
                        let w = LayerWeights {
                            input_norm: &ones,
                            post_norm: &ones,
                            q: l[0].view(),
                            q_bias: &bias,
                            k: l[1].view(),
                            k_bias: &bias[..kv_w],
                            v: l[2].view(),
                            v_bias: &bias[..kv_w],
                            o: l[3].view(),
                            gate: l[4].view(),
                            up: l[5].view(),
                            down: l[6].view(),
                        };
                        let mut cache = LayerCache {
                            key: k,
                            value: v,
                            capacity: CAPACITY,
                        };
                        decode_layer(
                            &Serial,
                            &d,
                            &w,
                            &rope,
                            visible - 1,
                            visible,
                            &mut h,
                            &mut cache,
                            &mut scratch,
                        )
                        .expect("layer");
                    }
                    black_box(&h);
                });
            },
        );
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
