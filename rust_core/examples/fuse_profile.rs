//! Runs the fusion a fixed number of times on the bench scene, for instruction-count profiling:
//! `valgrind --tool=callgrind target/release/examples/fuse_profile 5`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tools, not library code: a failed setup may panic

use gondola_core::fusion::dbscan::DbscanParams;
use gondola_core::fusion::geometry::Workspace;
use gondola_core::fusion::pipeline::{Fuser, FusionParams};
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
    let intr: Vec<f64> = (0..k).flat_map(|_| [612.0, 612.0, 320.0, 240.0]).collect();
    let poses: Vec<f64> = (0..k)
        .flat_map(|c| {
            [
                1.,
                0.,
                0.,
                -0.2 + 0.1 * c as f64,
                0.,
                -1.,
                0.,
                0.,
                0.,
                0.,
                -1.,
                1.0,
                0.,
                0.,
                0.,
                1.,
            ]
        })
        .collect();
    let views = match Views::new(k, h, w, Depth::U16(&depth), None, &intr, &poses, None, None) {
        Ok(v) => v,
        Err(e) => panic!("{e}"),
    };
    let ws = Workspace::new([-0.6, -0.55, -0.05], [0.6, 0.55, 0.75], 0.0).expect("ws");
    let params = FusionParams::new(ws, 0.01, DbscanParams::new(0.02, 5, 0.3).expect("db"), 4096)
        .expect("params");
    let mut fuser = Fuser::new(params, None, 1).expect("fuser");
    let mut total = 0usize;
    for _ in 0..runs {
        total += fuser.fuse(&views, None, 0).expect("fuse").num_points;
    }
    println!("{runs} runs, {} points per run", total / runs);
}
