//! Runs the fusion a fixed number of times on the fusion bench's cameras (a tilted plane with
//! holes, no labels), for instruction-count profiling:
//! `valgrind --tool=callgrind target/release/examples/fuse_profile 5`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tools, not library code: a failed setup may panic

#[path = "../benches/fusion_rig/mod.rs"]
mod fusion_rig;

use gondola_core::fusion::pipeline::Fuser;
use gondola_core::fusion::views::{Depth, Views};

fn main() {
    let runs: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(5);
    let (k, h, w) = (3, 480, 640);
    let mut depth = vec![0u16; k * h * w];
    for (i, d) in depth.iter_mut().enumerate() {
        let (v, u) = ((i / w) % h, i % w);
        if (i * 2654435761) % 50 != 0 {
            *d = (700.0 + 0.4 * v as f64 + 0.1 * u as f64) as u16;
        }
    }
    let (intr, poses) = (fusion_rig::intrinsics(k, h, w), fusion_rig::poses(k));
    let views = match Views::new(k, h, w, Depth::U16(&depth), None, &intr, &poses, None, None) {
        Ok(v) => v,
        Err(e) => panic!("{e}"),
    };
    let mut fuser = Fuser::new(fusion_rig::params(), None, 1).expect("fuser");
    let mut total = 0usize;
    for _ in 0..runs {
        total += fuser.fuse(&views, None, 0).expect("fuse").num_points;
    }
    println!("{runs} runs, {} points per run", total / runs);
}
