//! proptest over the pure-Rust PTv3 index entry point: any coordinates (NaN, inf, huge, a length
//! that is not a multiple of 3), any stage count, patch sizes, grid size and kernels give Ok or a
//! typed Ptv3Error, never a panic. Run with overflow checks on to catch arithmetic overflow too:
//! `CARGO_PROFILE_RELEASE_OVERFLOW_CHECKS=true cargo test --release --test fuzz_ptv3`.
//! PROPTEST_CASES sets the case count (default 256); with GONDOLA_RELIABILITY_DIR set, the counts
//! go to fuzz_rust_ptv3.json there (docs/reliability.md).

use std::cell::Cell;

use gondola_core::ptv3::{ptv3_indices, Order, Ptv3Params};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};

fn coord_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => -0.5f32..0.5,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(1e30f32),
        1 => Just(-1e30f32),
        1 => any::<f32>(),
    ]
}

fn grid_size() -> impl Strategy<Value = f32> {
    prop_oneof![
        12 => Just(0.01f32),
        1 => Just(0.0f32),
        1 => Just(-0.01f32),
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(1e-30f32),
        1 => Just(f32::MIN_POSITIVE),
        1 => any::<f32>(),
    ]
}

#[test]
fn ptv3_indices_is_ok_or_an_error() {
    let stages = (0usize..5, 0usize..5, any::<bool>()).prop_flat_map(|(n, m, same)| {
        (
            prop::collection::vec(0i64..4, n),
            // mostly one patch size per order, as a valid call has
            prop::collection::vec(
                prop_oneof![4 => 1usize..64, 1 => Just(0usize), 1 => 64usize..100_000],
                if same { n } else { m },
            ),
        )
    });
    let strategy = (
        // valid points, then at times a few hostile entries and a ragged tail
        (prop::collection::vec(-0.5f32..0.5, 0..40usize).prop_flat_map(|v| {
            let n = v.len();
            (Just(v), prop::collection::vec(-0.5f32..0.5, 2 * n..=2 * n))
        }), prop_oneof![3 => Just(vec![]), 1 => prop::collection::vec((0usize..120, coord_value()), 1..4)],
         prop_oneof![5 => Just(0usize), 1 => 1usize..3])
            .prop_map(|((a, b), bad, tail)| {
                let mut c: Vec<f32> = a.into_iter().chain(b).collect();
                let n = c.len();
                for (i, v) in bad { if n > 0 { c[i % n] = v; } }
                c.extend(std::iter::repeat_n(0.1, tail));
                c
            }),
        stages,
        grid_size(),
        prop_oneof![6 => Just(5usize), 1 => 0usize..12],
        prop_oneof![6 => Just(3usize), 1 => 0usize..12],
    );
    let config = Config {
        failure_persistence: None,
        rng_algorithm: proptest::test_runner::RngAlgorithm::ChaCha,
        ..Config::default()
    };
    let mut runner = TestRunner::new_with_rng(
        config.clone(),
        proptest::test_runner::TestRng::deterministic_rng(config.rng_algorithm),
    );
    let (ok, err) = (Cell::new(0usize), Cell::new(0usize));
    runner
        .run(&strategy, |(coord, (orders, patch), grid, stem, kernel)| {
            let orders: Vec<Order> = orders
                .iter()
                .enumerate()
                .map(|(s, &o)| Order::from_index(s, o).unwrap())
                .collect();
            let params = Ptv3Params {
                grid_size: grid,
                patch_size: patch,
                stem_kernel: stem,
                kernel,
            };
            match ptv3_indices(&coord, &orders, &params) {
                Ok(_) => ok.set(ok.get() + 1),
                Err(_) => err.set(err.get() + 1),
            }
            Ok(())
        })
        .unwrap();
    if let Ok(dir) = std::env::var("GONDOLA_RELIABILITY_DIR") {
        std::fs::create_dir_all(&dir).unwrap();
        let (ok, err) = (ok.get(), err.get());
        let json = format!(
            "{{\"row\": \"fuzz_rust_ptv3\", \"cases\": {}, \"failures\": 0, \"tried\": \"gondola_core::ptv3::ptv3_indices \
             (cargo test --release --test fuzz_ptv3, proptest, deterministic RNG): 0-39 points, at times with NaN/inf/1e30 entries or a ragged tail, \
             0-4 stages, orders and patch sizes of equal or unequal counts, patch sizes 0 to 10^5, absurd grid sizes, \
             kernels 0-11\", \"outcome\": \"Ptv3Error {}, Ok {}, no panic\"}}\n",
            ok + err, err, ok
        );
        std::fs::write(format!("{dir}/fuzz_rust_ptv3.json"), json).unwrap();
    }
}
