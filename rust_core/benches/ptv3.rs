//! Criterion bench of the PTv3 index computation on a synthetic 4096-point tabletop (an 0.8 × 0.6 m
//! table at 1 cm with ±4 mm jitter, two boxes above it), as the policy calls it at one thread. The
//! Python-side figure (with the binding) is in `python bench/policy.py`; a cloud from a file:
//! `rust_core/examples/ptv3_profile.rs`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tools, not library code: a failed setup may panic

use criterion::{criterion_group, criterion_main, Criterion};
use gondola_core::ptv3::{ptv3_indices, Order, Ptv3Params};
use std::hint::black_box;

fn tabletop(n: usize) -> Vec<f32> {
    let mut state = 7u64;
    let mut unit = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut pts = Vec::with_capacity(3 * n);
    for i in 0..n {
        let (x, y, z) = if i % 3 == 0 {
            // a box: 0.1 × 0.1 × 0.1 m
            (0.1 * unit() - 0.2, 0.1 * unit(), 0.1 * unit())
        } else {
            (0.8 * unit() - 0.4, 0.6 * unit() - 0.3, 0.0)
        };
        for v in [x, y, z] {
            pts.push((v / 0.01).round() * 0.01 + 0.008 * (unit() - 0.5));
        }
    }
    pts
}

fn bench(c: &mut Criterion) {
    let coord = tabletop(4096);
    let orders = [
        Order::Z,
        Order::ZTrans,
        Order::Hilbert,
        Order::HilbertTrans,
        Order::Z,
    ];
    let params = Ptv3Params::default();
    c.bench_function("ptv3_indices 4096 points", |b| {
        b.iter(|| ptv3_indices(black_box(&coord), &orders, &params));
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
