//! Unit tests of the index computation: the codes against PTv3's literal encoders, the tables
//! against brute-force definitions, and the errors.

use super::attention::*;
use super::conv::*;
use super::error::*;
use super::grid::*;
use super::index::*;
use super::serialize::*;
use super::*;

fn cloud(points: &[[f32; 3]]) -> Vec<f32> {
    points.iter().flat_map(|p| p.iter().copied()).collect()
}

/// PTv3's bit-array Hilbert encoder, transcribed literally (MSB-first bit lists).
#[allow(clippy::needless_range_loop)]
fn hilbert_bits(g: [u32; 3], nb: u32) -> i64 {
    let nb = nb as usize;
    let mut gray: Vec<Vec<bool>> = (0..3)
        .map(|d| (0..nb).map(|j| (g[d] >> (nb - 1 - j)) & 1 == 1).collect())
        .collect();
    for bit in 0..nb {
        for dim in 0..3 {
            let mask = gray[dim][bit];
            for j in bit + 1..nb {
                gray[0][j] ^= mask;
            }
            for j in bit + 1..nb {
                let flip = !mask && (gray[0][j] ^ gray[dim][j]);
                gray[dim][j] ^= flip;
                gray[0][j] ^= flip;
            }
        }
    }
    let flat: Vec<bool> = (0..nb)
        .flat_map(|j| (0..3).map(move |d| (j, d)))
        .map(|(j, d)| gray[d][j])
        .collect();
    let mut acc = false;
    let mut code: i64 = 0;
    for b in flat {
        acc ^= b;
        code = (code << 1) | i64::from(acc);
    }
    code
}

#[test]
fn hilbert_matches_the_bit_array_transcription() {
    for depth in 1..=6u32 {
        let side = 1u32 << depth;
        let step = (side / 8).max(1);
        for x in (0..side).step_by(step as usize) {
            for y in (0..side).step_by(step as usize) {
                for z in 0..side {
                    assert_eq!(
                        hilbert_code([x, y, z], depth),
                        hilbert_bits([x, y, z], depth),
                        "{x} {y} {z} @ {depth}"
                    );
                }
            }
        }
    }
    assert_eq!(
        hilbert_code([65535, 1, 40000], 16),
        hilbert_bits([65535, 1, 40000], 16)
    );
}

#[test]
fn hilbert_is_a_bijection_with_unit_steps() {
    // Every cell of a 8^3 cube gets a distinct code in 0..512, and consecutive codes are
    // face neighbours: the defining property of a Hilbert curve.
    let depth = 3;
    let mut at = vec![None; 512];
    for x in 0..8u32 {
        for y in 0..8u32 {
            for z in 0..8u32 {
                let c = hilbert_code([x, y, z], depth) as usize;
                assert!(at[c].is_none());
                at[c] = Some([x as i32, y as i32, z as i32]);
            }
        }
    }
    let cells: Vec<[i32; 3]> = at.into_iter().map(|c| c.unwrap_or([-9; 3])).collect();
    for w in cells.windows(2) {
        let d: i32 = (0..3).map(|a| (w[0][a] - w[1][a]).abs()).sum();
        assert_eq!(d, 1, "{:?} -> {:?}", w[0], w[1]);
    }
}

#[test]
fn z_order_interleaves_x_high() {
    assert_eq!(z_order_code([1, 0, 0], 1), 4);
    assert_eq!(z_order_code([0, 1, 0], 1), 2);
    assert_eq!(z_order_code([0, 0, 1], 1), 1);
    assert_eq!(z_order_code([2, 0, 0], 2), 32);
    assert_eq!(Order::ZTrans.encode([1, 0, 0], 1), 2);
    assert_eq!(z_order_code([65535, 65535, 65535], 16), (1i64 << 48) - 1);
}

#[test]
fn grid_is_float32_trunc() {
    let g = grid_coords(&cloud(&[[0.0, 0.0, 0.0], [0.03, 0.0299, 0.1]]), 0.01).unwrap();
    let e = |v: f32| ((v - 0.0f32) / 0.01f32).trunc() as i64;
    assert_eq!(g[1], [e(0.03), e(0.0299), e(0.1)]);
    assert_eq!(g[0], [0, 0, 0]);
}

#[test]
fn errors_name_the_problem() {
    let p = Ptv3Params::default();
    let o = [Order::Z; 5];
    assert_eq!(ptv3_indices(&[], &o, &p), Err(Ptv3Error::Empty));
    assert_eq!(
        ptv3_indices(&[0.0, 1.0], &o, &p),
        Err(Ptv3Error::BadLength(2))
    );
    let nan = ptv3_indices(&[0.0, f32::NAN, 0.0], &o, &p).unwrap_err();
    assert!(matches!(
        nan,
        Ptv3Error::NonFinite {
            point: 0,
            axis: 1,
            ..
        }
    ));
    assert_eq!(
        ptv3_indices(&[0.0; 3], &o[..2], &p),
        Err(Ptv3Error::OrderCount { stages: 5, got: 2 })
    );
    let far = ptv3_indices(&cloud(&[[0.0; 3], [700.0, 0.0, 0.0]]), &o, &p).unwrap_err();
    assert!(matches!(far, Ptv3Error::TooDeep { depth: 17, .. }), "{far}");
    assert!(far.to_string().contains("exceeds 16 bits"));
    let bad = Ptv3Params {
        kernel: 4,
        ..Ptv3Params::default()
    };
    assert!(matches!(
        ptv3_indices(&[0.0; 3], &o, &bad),
        Err(Ptv3Error::Kernel { value: 4, .. })
    ));
    assert!(matches!(
        Order::from_index(3, 7),
        Err(Ptv3Error::BadOrder { stage: 3, value: 7 })
    ));
}

fn lcg_cloud(n: usize, seed: u64, extent: f32) -> Vec<f32> {
    let mut s = seed;
    (0..3 * n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 33) as f32 / (1u64 << 31) as f32) * extent
        })
        .collect()
}

#[test]
fn unique_voxel_conv_is_a_centred_kernel() {
    // Points on distinct cells (grid 1, integer coordinates: no rounding): every tap t names
    // the point at G + d_t, checked by brute force.
    let pts: Vec<[f32; 3]> = (0..60)
        .map(|i| {
            [
                (i % 5) as f32 + 0.5,
                ((i / 5) % 4) as f32 + 0.5,
                (i / 20) as f32 + 0.5,
            ]
        })
        .collect();
    let params = Ptv3Params {
        grid_size: 1.0,
        ..Ptv3Params::default()
    };
    let idx = ptv3_indices(&cloud(&pts), &[Order::Z; 5], &params).unwrap();
    let st = &idx.stages[0];
    let (n, v) = (st.n, idx.num_voxels);
    assert_eq!(v, n);
    let conv = st.rules.dense(n, st.conv_none);
    for i in 0..n {
        for t in 0..27 {
            let d = [
                (t / 9) as i32 - 1,
                ((t / 3) % 3) as i32 - 1,
                (t % 3) as i32 - 1,
            ];
            let want = st
                .grid
                .iter()
                .position(|g| (0..3).all(|a| g[a] == st.grid[i][a] + d[a]));
            let got = conv[i * 27 + t];
            let centre_or_upper = t >= 13;
            match want {
                None => assert_eq!(got, (n + v) as Idx),
                Some(j) if centre_or_upper => assert_eq!(got, j as Idx),
                Some(j) => {
                    // lower half: the voxel-sum row of the neighbour voxel
                    let vid = (got as usize).checked_sub(n).expect("voxel-sum row");
                    assert_eq!(idx.vox_members[vid * idx.vox_width], j as Idx);
                }
            }
        }
    }
}

#[test]
fn repeated_voxels_follow_spconv() {
    // Two points share cell (0,0,0); one point at (1,0,0).
    let pts = [
        [0.001f32, 0.001, 0.001],
        [0.011, 0.001, 0.001],
        [0.002, 0.002, 0.002],
    ];
    let idx = ptv3_indices(&cloud(&pts), &[Order::Z; 5], &Ptv3Params::default()).unwrap();
    let (n, v) = (3usize, idx.num_voxels);
    assert_eq!(v, 2);
    assert_eq!(idx.vox_width, 2);
    assert_eq!(idx.vox_members, vec![0, 2, 1, n as Idx]);
    let c = &idx.stages[0].rules.dense(n, idx.stages[0].conv_none);
    let none = (n + v) as Idx;
    let up = 9 + 9 + 4; // d = (+1, 0, 0)
    let down = 4; // d = (-1, 0, 0)
    assert_eq!(c[up], 1); // first point of cell 0 sees point 1 on the upper tap
    assert_eq!(c[2 * 27 + up], 1); // the repeated point too
    assert_eq!(c[27 + down], n as Idx); // point 1 sees the sum of cell 0 (voxel id 0 -> row n + 0)
    assert_eq!(c[2 * 27 + 13], 2);
    // the repeated point sees nothing on the lower half
    assert!(c[2 * 27..2 * 27 + 13].iter().all(|&x| x == none));
}

#[test]
fn pooling_clusters_and_tables() {
    let pts = lcg_cloud(500, 3, 0.3);
    let params = Ptv3Params::default();
    let orders = [
        Order::Hilbert,
        Order::Z,
        Order::HilbertTrans,
        Order::ZTrans,
        Order::Z,
    ];
    let idx = ptv3_indices(&pts, &orders, &params).unwrap();
    for s in 1..5 {
        let (prev, st) = (&idx.stages[s - 1], &idx.stages[s]);
        assert_eq!(st.unpool.len(), prev.n);
        // every member of cluster j has the coarse cell of j
        for (i, &j) in st.unpool.iter().enumerate() {
            let p = u32::from(prev.depth >= 1);
            let g = prev.grid[i];
            assert_eq!([g[0] >> p, g[1] >> p, g[2] >> p], st.grid[j as usize]);
        }
        // the pool table lists exactly the members
        for j in 0..st.n {
            let row = &st.pool[j * st.pool_width..(j + 1) * st.pool_width];
            let mut want: Vec<Idx> = (0..prev.n as Idx)
                .filter(|&i| st.unpool[i as usize] == j as Idx)
                .collect();
            let head = want[0];
            want.resize(st.pool_width, head);
            assert_eq!(row, &want[..]);
        }
        // clusters are numbered by the previous stage's order code
        let key = &prev.codes[prev.order_used as usize];
        let p = u32::from(prev.depth >= 1);
        for j in 1..st.n {
            let a = key[st.pool[(j - 1) * st.pool_width] as usize] >> (3 * p);
            let b = key[st.pool[j * st.pool_width] as usize] >> (3 * p);
            assert!(a < b);
        }
    }
}

#[test]
fn rule_books_from_the_grid_match_the_sorted_cells_tables() {
    // the dense-box path reads the rule books off the grids; the wide-cloud path reads them off
    // tables built from sorted cells: the same pairs
    // a sparse cloud, and a dense one whose stage 0 repeats cells
    for (n, extent) in [(700, 0.3), (400, 0.04)] {
        let pts = lcg_cloud(n, 5, extent);
        let idx = ptv3_indices(&pts, &[Order::Z; 5], &Ptv3Params::default()).unwrap();
        assert!(extent > 0.1 || idx.num_voxels < n / 2);
        check_rule_books(&idx);
    }
}

fn check_rule_books(idx: &Ptv3Index) {
    for (s, st) in idx.stages.iter().enumerate() {
        let cells = Cells::new(&st.grid);
        let table = if s == 0 {
            let (vox_of_cell, _, _) = voxel_members(&cells, st.n);
            repeated_conv_table(&cells, &vox_of_cell, 3)
        } else {
            unique_conv_table(&cells, 3).unwrap()
        };
        let none = if s == 0 { st.n + idx.num_voxels } else { st.n } as Idx;
        assert_eq!(st.conv_none, none);
        assert_eq!(st.rules, rule_book(&table, 27, none), "stage {s}");
        assert_eq!(st.rules.off[13], st.rules.off[14]); // the centre tap is implicit
        assert_eq!(st.rules.dense(st.n, none), table);
        for t in 0..27 {
            let run = st.rules.off[t] as usize..st.rules.off[t + 1] as usize;
            let outs = &st.rules.output[run];
            assert!(
                outs.windows(2).all(|w| w[0] < w[1]),
                "outputs ascend within a tap"
            );
        }
    }
}

#[test]
fn attention_patches_borrow_from_the_previous_patch() {
    let order: Vec<Idx> = (0..300).rev().collect();
    let (attn, k, p, inv) = attention_tables(&order, 128);
    assert_eq!((k, p), (128, 3));
    assert_eq!(&attn[..300], &order[..]);
    assert_eq!(&attn[300..], &order[300 - 128..256]);
    assert_eq!(inv[299], 0);
    let small: Vec<Idx> = (0..50).rev().collect();
    let (attn, k, p, _) = attention_tables(&small, 128);
    assert_eq!((k, p, attn.len()), (50, 1, 50));
    let exact: Vec<Idx> = (0..256).collect();
    let (attn, k, p, _) = attention_tables(&exact, 128);
    assert_eq!((k, p, attn.len()), (128, 2, 256));
}

#[test]
fn one_voxel_cloud_is_depth_zero_and_never_pools() {
    let pts = cloud(&[[0.0; 3], [0.001, 0.002, 0.003], [0.004, 0.0, 0.0]]);
    let idx = ptv3_indices(&pts, &[Order::Hilbert; 5], &Ptv3Params::default()).unwrap();
    for st in &idx.stages {
        assert_eq!(st.depth, 0);
        assert!(st.codes.iter().all(|c| c.iter().all(|&x| x == 0)));
    }
    assert_eq!(idx.stages[0].n, 3);
    assert_eq!(idx.stages[1].n, 1); // all three share the code 0: one cluster
    assert_eq!(idx.stages[2].n, 1);
    assert_eq!(idx.stages[1].pool, vec![0, 1, 2]);
}

#[test]
fn walk_finds_every_neighbour() {
    let pts = lcg_cloud(300, 11, 0.2);
    let grid: Vec<[i32; 3]> = grid_coords(&pts, 0.01)
        .unwrap()
        .iter()
        .map(|g| [g[0] as i32, g[1] as i32, g[2] as i32])
        .collect();
    let cells = Cells::new(&grid);
    let coords: Vec<[i64; 3]> = cells
        .keys
        .iter()
        .map(|&k| {
            [
                (k >> 42) as i64 - PAD,
                ((k >> 21) & 0x1f_ffff) as i64 - PAD,
                (k & 0x1f_ffff) as i64 - PAD,
            ]
        })
        .collect();
    for k in [3usize, 5] {
        let taps = cells.taps(k, false);
        assert_eq!(
            taps,
            cells.taps(k, true),
            "the dense grid and the sorted walk agree"
        );
        let r = (k / 2) as i64;
        for (c, g) in coords.iter().enumerate() {
            for t in 0..k * k * k {
                let d = [
                    (t / (k * k)) as i64 - r,
                    ((t / k) % k) as i64 - r,
                    (t % k) as i64 - r,
                ];
                let want = coords
                    .iter()
                    .position(|h| (0..3).all(|a| h[a] == g[a] + d[a]));
                assert_eq!(
                    taps[c * k * k * k + t],
                    want.map_or(u32::MAX, |w| w as u32),
                    "cell {c} tap {t}"
                );
            }
        }
    }
}

mod timing {
    use super::*;
    use std::time::Instant;

    /// `cargo test --release -p gondola_core phase_timings -- --ignored --nocapture` with
    /// PTV3_COORD=coord.f32 (raw f32 xyz) prints where the time goes (best of 20 per phase).
    #[test]
    #[ignore = "a profile, run by hand with PTV3_COORD set"]
    fn phase_timings() {
        let Ok(path) = std::env::var("PTV3_COORD") else {
            return;
        };
        let Ok(bytes) = std::fs::read(path) else {
            return;
        };
        let pts: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let params = Ptv3Params::default();
        let orders = [
            Order::Z,
            Order::ZTrans,
            Order::Hilbert,
            Order::HilbertTrans,
            Order::Z,
        ];
        let best = |f: &mut dyn FnMut()| {
            (0..20)
                .map(|_| {
                    let t = Instant::now();
                    f();
                    t.elapsed().as_secs_f64() * 1e6
                })
                .fold(f64::INFINITY, f64::min)
        };
        let (grid0, max_cell) = grid_cells(&pts, 0.01).unwrap();
        let depth = bit_length(max_cell);
        let mut hi = [0i32; 3];
        for g in &grid0 {
            for a in 0..3 {
                hi[a] = hi[a].max(g[a]);
            }
        }
        let t_grid = best(&mut || {
            std::hint::black_box(grid_cells(&pts, 0.01).unwrap());
        });
        let t_codes = best(&mut || {
            let c: Vec<[i64; 4]> = grid0.iter().map(|&g| all_codes(g, depth)).collect();
            std::hint::black_box(c);
        });
        let key0: Vec<i64> = grid0.iter().map(|&g| all_codes(g, depth)[0]).collect();
        let order = stable_argsort(&key0);
        let t_stage0 = best(&mut || {
            std::hint::black_box(stage0_dense(&grid0, hi, &key0, &order, &params).unwrap());
        });
        let key: Vec<i64> = grid0.iter().map(|&g| all_codes(g, depth)[2]).collect();
        let t_sort = best(&mut || {
            std::hint::black_box(stable_argsort(&key));
        });
        let t_all = best(&mut || {
            std::hint::black_box(ptv3_indices(&pts, &orders, &params).unwrap());
        });
        eprintln!(
            "{} points: grid {t_grid:.0} us, codes {t_codes:.0} us, stage-0 voxels + stem + conv0 \
             {t_stage0:.0} us, one argsort {t_sort:.0} us | total {t_all:.0} us",
            grid0.len()
        );
    }
}
