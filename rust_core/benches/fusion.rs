//! Criterion benches of the fusion core on a synthetic 3×640×480 scene (a tilted plane with holes).
//! The side-by-side comparison with numpy and Open3D is `python bench/fusion.py`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tools, not library code: a failed setup may panic

mod fusion_rig;

use criterion::{criterion_group, criterion_main, Criterion};
use gondola_core::fusion::pipeline::Fuser;
use gondola_core::fusion::views::{Depth, Views};
use std::hint::black_box;

fn scene(k: usize, h: usize, w: usize) -> (Vec<u16>, Vec<u8>, Vec<f64>, Vec<f64>) {
    let mut depth = vec![0u16; k * h * w];
    let mut labels = vec![0u8; k * h * w];
    let mut state = 1u64;
    for (i, d) in depth.iter_mut().enumerate() {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let (v, u) = ((i / w) % h, i % w);
        if state >> 59 != 0 {
            *d = (700.0 + 0.4 * v as f64 + 0.1 * u as f64) as u16;
        }
        if (u / 40 + v / 40) % 7 == 0 {
            labels[i] = 2;
        }
    }
    (
        depth,
        labels,
        fusion_rig::intrinsics(k, h, w),
        fusion_rig::poses(k),
    )
}

fn bench(c: &mut Criterion) {
    for (name, k, h, w) in [("3x640x480", 3, 480, 640), ("4x256x256", 4, 256, 256)] {
        let (depth, labels, intr, poses) = scene(k, h, w);
        let views = Views::new(
            k,
            h,
            w,
            Depth::U16(&depth),
            None,
            &intr,
            &poses,
            Some(&labels),
            None,
        )
        .expect("views");
        let params = fusion_rig::params();
        for threads in [1, 0] {
            let mut fuser = Fuser::new(params, None, threads).expect("fuser");
            let label = format!("fuse/{name}/threads={}", fuser.threads());
            c.bench_function(&label, |b| {
                b.iter(|| black_box(fuser.fuse(&views, None, 0).expect("fuse")));
            });
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
