//! Runs the PTv3 index computation on a cloud (raw little-endian f32 xyz triples) a number of
//! times, for timing and instruction-count profiling:
//! `valgrind --tool=callgrind target/release/examples/ptv3_profile coord.f32 5`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tools, not library code: a failed setup may panic

use gondola_core::ptv3::{ptv3_indices, Order, Ptv3Params};
use std::time::Instant;

fn main() {
    let mut args = std::env::args().skip(1);
    let Some(path) = args.next() else {
        eprintln!("usage: ptv3_profile COORD.f32 [RUNS]");
        std::process::exit(2);
    };
    let runs: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(5).max(1);
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("{path}: {e}");
            std::process::exit(1);
        }
    };
    let coord: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let orders = [
        Order::Z,
        Order::ZTrans,
        Order::Hilbert,
        Order::HilbertTrans,
        Order::Z,
    ];
    let params = Ptv3Params::default();
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        match ptv3_indices(&coord, &orders, &params) {
            Ok(idx) => std::hint::black_box(idx),
            Err(e) => {
                eprintln!("{e}");
                std::process::exit(1);
            }
        };
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let (best, median) = (times[0], times[times.len() / 2]);
    println!(
        "{} points, {runs} runs: median {median:.3} ms, best {best:.3} ms",
        coord.len() / 3
    );
}
