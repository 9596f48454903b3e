//! proptest over the pure-Rust fusion entry points: `Views::new` + `backproject_all`, `crop_mask`,
//! `voxel_downsample`, `dbscan_clean`, `sample_indices`, `policy_features`, `RobotModel::new` +
//! `posed` / `aabbs` / `classify_points`, and `FusionParams::new` + `Fuser::new` + `fuse` with and
//! without a robot. Each case starts from a valid call (cameras looking down at the workspace, a
//! robot inside it) and makes a random share of its arguments hostile: NaN, ±inf, ±1e30, 1e-30,
//! denormals at random entries, sizes 0 or huge (products that wrap), lengths that do not match
//! the shape, empty views, mismatched view and link counts, non-rigid poses, fx = 0 or NaN, voxel
//! sizes 0 / NaN / 1e-30 / 1e-6 / huge. The contract: Ok with outputs of the documented shapes,
//! or a `FusionError`; never a panic. PROPTEST_CASES sets the case count per entry point (default
//! 256); with GONDOLA_RELIABILITY_DIR set, each test writes `fuzz_rust_<entry>.json` there
//! (docs/reliability.md). Overflow checks on catch arithmetic overflow too:
//! `CARGO_PROFILE_RELEASE_OVERFLOW_CHECKS=true cargo test --release --test fuzz_fusion`.

mod fuzz_common;

use fuzz_common::{
    len_off, len_off_w, length, poison, poison_values, poison_w, pose_fault, pose_fault_w, product,
    real, real_w, runner, size, size_w, spoil_pose, variant, write_row, Fill, PoseFault, Tally,
    HOSTILE_F64, HUGE_SIZES,
};
use gondola_core::fusion::dbscan::{dbscan_clean, DbscanParams};
use gondola_core::fusion::geometry::Workspace;
use gondola_core::fusion::pipeline::{
    backproject_all, classify_points, crop_mask, FusedCloud, Fuser, FusionParams,
};
use gondola_core::fusion::robot::RobotModel;
use gondola_core::fusion::sample::{policy_features, sample_indices};
use gondola_core::fusion::views::{Depth, Views};
use gondola_core::fusion::voxel::voxel_downsample;
use gondola_core::fusion::FusionError;
use proptest::prelude::*;

fn err_name(stage: &str, e: &FusionError) -> String {
    format!("{stage} FusionError::{}", variant(&format!("{e:?}")))
}

// ---------------------------------------------------------------------------------------------
// Camera views

/// What a views argument set is made of; `build` turns it into arrays.
#[derive(Debug, Clone)]
struct ViewKnobs {
    seed: u64,
    k: usize,
    h: usize,
    w: usize,
    f32_depth: bool,
    /// Length changes of depth, depth_scale, intrinsics, world_from_camera, labels, rgb.
    off: Vec<isize>,
    /// 0: no depth_scale, 1: valid, 2: with hostile entries.
    scale_mode: u8,
    depth_poison: Vec<(usize, usize)>,
    scale_poison: Vec<(usize, usize)>,
    intr_poison: Vec<(usize, usize)>,
    pose_fault: PoseFault,
    /// 0: no labels, 1: valid, 2: with other byte values.
    label_mode: u8,
    rgb: bool,
}

/// `calm` scales the weight of the valid values: 1 for the backproject row, more where the views
/// are one argument of many (the fuser's row).
fn view_knobs(calm: u32) -> impl Strategy<Value = ViewKnobs> {
    (
        (
            any::<u64>(),
            size_w(1..4, 12 * calm),
            size_w(1..7, 12 * calm),
            size_w(1..7, 12 * calm),
            any::<bool>(),
        ),
        prop::collection::vec(len_off_w(12 * calm), 6),
        (
            prop_oneof![6 * calm => Just(0u8), 2 * calm => Just(1u8), 1 => Just(2u8)],
            poison_w(3 * calm),
            poison_w(3 * calm),
        ),
        (poison_w(3 * calm), pose_fault_w(30 * calm)),
        (
            prop_oneof![2 * calm => Just(0u8), 6 * calm => Just(1u8), 1 => Just(2u8)],
            any::<bool>(),
        ),
    )
        .prop_map(
            |(
                (seed, k, h, w, f32_depth),
                off,
                (scale_mode, depth_poison, scale_poison),
                (intr_poison, pose_fault),
                (label_mode, rgb),
            )| {
                ViewKnobs {
                    seed,
                    k,
                    h,
                    w,
                    f32_depth,
                    off,
                    scale_mode,
                    depth_poison,
                    scale_poison,
                    intr_poison,
                    pose_fault,
                    label_mode,
                    rgb,
                }
            },
        )
}

/// The arrays of one views call.
struct ViewArgs {
    k: usize,
    h: usize,
    w: usize,
    depth_u16: Option<Vec<u16>>,
    depth_f32: Vec<f32>,
    scale: Option<Vec<f64>>,
    intrinsics: Vec<f64>,
    poses: Vec<f64>,
    labels: Option<Vec<u8>>,
    rgb: Option<Vec<u8>>,
}

/// A camera 0.8-1.2 m above the workspace looking down (rotated about its axis), or anywhere.
fn camera_pose(fill: &mut Fill) -> [f64; 16] {
    if fill.below(4) == 0 {
        return fill.rigid(1.0);
    }
    let yaw = fill.f64_in(-3.2, 3.2);
    let (s, c) = yaw.sin_cos();
    // world_from_camera = Rz(yaw) * Rx(180°): camera z points down
    [
        c,
        s,
        0.0,
        fill.f64_in(-0.2, 0.2),
        s,
        -c,
        0.0,
        fill.f64_in(-0.2, 0.2),
        0.0,
        0.0,
        -1.0,
        fill.f64_in(0.8, 1.2),
        0.0,
        0.0,
        0.0,
        1.0,
    ]
}

impl ViewKnobs {
    fn build(&self) -> ViewArgs {
        let mut fill = Fill::new(self.seed);
        let (k, h, w) = (self.k, self.h, self.w);
        let n = product(&[k, h, w]);
        let nd = length(n, self.off[0], &mut fill, 512);
        let (depth_u16, depth_f32) = if self.f32_depth {
            let mut d: Vec<f32> = (0..nd)
                .map(|_| {
                    if fill.below(10) == 0 {
                        0.0
                    } else {
                        fill.f64_in(0.5, 1.3) as f32
                    }
                })
                .collect();
            poison_values(&mut d, &self.depth_poison);
            (None, d)
        } else {
            let d: Vec<u16> = (0..nd)
                .map(|i| match fill.below(12) {
                    0 => 0,
                    1 if !self.depth_poison.is_empty() && i % 3 == 0 => u16::MAX,
                    _ => 500 + fill.below(800) as u16,
                })
                .collect();
            (Some(d), Vec::new())
        };
        let scale = match self.scale_mode {
            0 => None,
            m => {
                let len = length(Some(k), self.off[1], &mut fill, 64);
                let base = if self.f32_depth { 1.0 } else { 0.001 };
                let mut s = vec![base; len];
                if m == 2 {
                    poison_values(&mut s, &self.scale_poison);
                }
                Some(s)
            }
        };
        let ni = length(product(&[k, 4]), self.off[2], &mut fill, 64);
        let mut intrinsics: Vec<f64> = (0..ni)
            .map(|i| match i % 4 {
                0 | 1 => w as f64 * fill.f64_in(0.4, 1.2),
                2 => (w as f64 - 1.0) / 2.0 + fill.f64_in(-1.0, 1.0),
                _ => (h as f64 - 1.0) / 2.0 + fill.f64_in(-1.0, 1.0),
            })
            .collect();
        poison_values(&mut intrinsics, &self.intr_poison);
        let np = length(product(&[k, 16]), self.off[3], &mut fill, 256);
        let mut poses: Vec<f64> = Vec::with_capacity(np);
        while poses.len() < np {
            poses.extend(camera_pose(&mut fill));
        }
        poses.truncate(np);
        if np >= 16 {
            let v = fill.below(np / 16);
            spoil_pose(&mut poses[16 * v..16 * v + 16], self.pose_fault);
        }
        let labels = match self.label_mode {
            0 => None,
            m => {
                let len = length(n, self.off[4], &mut fill, 512);
                let mut l: Vec<u8> = (0..len).map(|_| fill.pick(&[0u8, 0, 0, 2, 3])).collect();
                if m == 2 && !l.is_empty() {
                    let i = fill.below(l.len());
                    l[i] = fill.pick(&[1u8, 4, 7, 200, 255]);
                }
                Some(l)
            }
        };
        let rgb = self.rgb.then(|| {
            let len = length(
                n.and_then(|n| n.checked_mul(3)),
                self.off[5],
                &mut fill,
                1536,
            );
            fill.bytes(len)
        });
        ViewArgs {
            k,
            h,
            w,
            depth_u16,
            depth_f32,
            scale,
            intrinsics,
            poses,
            labels,
            rgb,
        }
    }
}

impl ViewArgs {
    fn views(&self) -> Result<Views<'_>, FusionError> {
        let depth = match &self.depth_u16 {
            Some(d) => Depth::U16(d),
            None => Depth::F32(&self.depth_f32),
        };
        Views::new(
            self.k,
            self.h,
            self.w,
            depth,
            self.scale.as_deref(),
            &self.intrinsics,
            &self.poses,
            self.labels.as_deref(),
            self.rgb.as_deref(),
        )
    }
}

#[allow(clippy::unwrap_used)] // test code
fn one_thread() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
}

#[test]
fn backproject_is_ok_or_an_error() {
    let pool = one_thread();
    let tally = Tally::default();
    runner()
        .run(&view_knobs(1), |knobs| {
            let args = knobs.build();
            match args.views() {
                Err(e) => tally.add(&err_name("Views::new", &e)),
                Ok(views) => match backproject_all(&views, &pool) {
                    Err(e) => tally.add(&err_name("backproject_all", &e)),
                    Ok((xyz, rgb, label)) => {
                        let n = label.len();
                        prop_assert!(n <= views.num_pixels());
                        prop_assert_eq!(xyz.len(), 3 * n);
                        prop_assert_eq!(rgb.len(), 3 * n);
                        tally.add("Ok");
                    }
                },
            }
            Ok(())
        })
        .unwrap();
    write_row(
        "fuzz_rust_backproject",
        "gondola_core::fusion Views::new + pipeline::backproject_all (cargo test --release --test fuzz_fusion, \
         proptest, deterministic RNG): 1-3 views of up to 6x6 px (uint16 or float32 depth), at times K, H or W \
         0 or huge (2^32, 2^63, usize::MAX: products that wrap), array lengths off by up to 3, NaN/inf/1e30/\
         negative depths, depth scales, intrinsics (fx = 0, NaN, 1e-30), non-rigid/mirrored/NaN poses, \
         label images with other values, rgb or not",
        &tally,
    );
}

// ---------------------------------------------------------------------------------------------
// The per-step functions on flat clouds

/// Up to 40 points around the workspace, at times with hostile entries or a ragged tail.
fn cloud() -> impl Strategy<Value = (u64, usize, Vec<(usize, usize)>, usize)> {
    (
        any::<u64>(),
        0usize..41,
        poison(),
        prop_oneof![8 => Just(0usize), 1 => 1usize..3],
    )
}

fn build_cloud(seed: u64, n: usize, bad: &[(usize, usize)], tail: usize) -> Vec<f32> {
    let mut fill = Fill::new(seed);
    let mut xyz: Vec<f32> = Vec::with_capacity(3 * n + tail);
    // a few clusters, so that DBSCAN and the voxels have neighbours
    let centres: Vec<[f64; 3]> = (0..3)
        .map(|_| {
            [
                fill.f64_in(-0.4, 0.4),
                fill.f64_in(-0.4, 0.4),
                fill.f64_in(0.0, 0.4),
            ]
        })
        .collect();
    for _ in 0..n {
        let c = fill.pick(&centres);
        for x in c {
            xyz.push((x + fill.f64_in(-0.03, 0.03)) as f32);
        }
    }
    poison_values(&mut xyz, bad);
    xyz.extend(std::iter::repeat_n(0.1f32, tail));
    xyz
}

fn vec3(valid: [std::ops::Range<f64>; 3]) -> impl Strategy<Value = [f64; 3]> {
    vec3_w(valid, 10)
}

fn vec3_w(valid: [std::ops::Range<f64>; 3], w: u32) -> impl Strategy<Value = [f64; 3]> {
    let [a, b, c] = valid;
    (real_w(a, w), real_w(b, w), real_w(c, w)).prop_map(|(a, b, c)| [a, b, c])
}

#[test]
fn crop_mask_is_ok_or_an_error() {
    let tally = Tally::default();
    let strategy = (
        cloud(),
        vec3([-0.6..-0.4, -0.6..-0.4, -0.2..0.0]),
        vec3([0.4..0.6, 0.4..0.6, 0.4..0.6]),
        real(-0.05..0.1),
    );
    runner()
        .run(&strategy, |((seed, n, bad, tail), min, max, table)| {
            let xyz = build_cloud(seed, n, &bad, tail);
            match Workspace::new(min, max, table) {
                Err(e) => tally.add(&err_name("Workspace::new", &e)),
                Ok(ws) => {
                    let mask = crop_mask(&xyz, &ws);
                    prop_assert_eq!(mask.len(), xyz.len() / 3);
                    tally.add("Ok");
                }
            }
            Ok(())
        })
        .unwrap();
    write_row(
        "fuzz_rust_crop_mask",
        "gondola_core::fusion Workspace::new + pipeline::crop_mask (cargo test --release --test fuzz_fusion): \
         0-40 points with NaN/inf/1e30 entries or a ragged tail, box corners and table height each valid or \
         NaN/inf/1e30/any f64 (min >= max included)",
        &tally,
    );
}

/// Voxel sizes: valid, tiny but legal, or hostile.
fn voxel_size(valid: std::ops::Range<f64>) -> BoxedStrategy<f64> {
    voxel_size_w(valid, 8)
}

fn voxel_size_w(valid: std::ops::Range<f64>, w: u32) -> BoxedStrategy<f64> {
    prop_oneof![
        w => valid,
        1 => prop::sample::select(vec![1e-3, 1e-4, 1e-5, 1e-6]),
        2 => prop::sample::select(HOSTILE_F64.to_vec()),
        1 => any::<f64>(),
    ]
    .boxed()
}

#[test]
fn voxel_downsample_is_ok_or_an_error() {
    let tally = Tally::default();
    let strategy = (
        cloud(),
        (len_off(), len_off(), any::<bool>()),
        voxel_size(0.005..0.1),
        vec3([-1.0..1.0, -1.0..1.0, -1.0..1.0]),
    );
    runner()
        .run(
            &strategy,
            |((seed, n, bad, tail), (off_rgb, off_label, any_label), voxel, origin)| {
                let xyz = build_cloud(seed, n, &bad, tail);
                let mut fill = Fill::new(seed ^ 1);
                let rgb = fill.bytes((3 * n).saturating_add_signed(off_rgb));
                let label: Vec<u8> = (0..n.saturating_add_signed(off_label))
                    .map(|_| {
                        if any_label {
                            fill.byte()
                        } else {
                            fill.pick(&[0u8, 1, 2, 3])
                        }
                    })
                    .collect();
                match voxel_downsample(&xyz, &rgb, &label, voxel, origin) {
                    Err(e) => tally.add(&err_name("voxel_downsample", &e)),
                    Ok(v) => {
                        let m = v.len();
                        prop_assert!(m <= label.len() && (m > 0 || label.is_empty()));
                        prop_assert_eq!(v.xyz.len(), 3 * m);
                        prop_assert_eq!(v.rgb.len(), 3 * m);
                        prop_assert!(v.label.iter().all(|l| *l <= 3));
                        prop_assert!(v.xyz.iter().all(|x| x.is_finite()));
                        tally.add("Ok");
                    }
                }
                Ok(())
            },
        )
        .unwrap();
    write_row(
        "fuzz_rust_voxel_downsample",
        "gondola_core::fusion voxel::voxel_downsample (cargo test --release --test fuzz_fusion): 0-40 points \
         with NaN/inf/1e30 entries or a ragged tail, rgb and label lengths off by up to 3, any label byte, voxel \
         sizes valid, 1e-6-1e-3, 0, negative, NaN, inf, 1e-30, denormal, 1e300 or any f64, origins valid or hostile",
        &tally,
    );
}

#[test]
fn dbscan_clean_is_ok_or_an_error() {
    let tally = Tally::default();
    let strategy = (
        cloud(),
        (len_off(), any::<bool>()),
        voxel_size(0.01..0.1),
        size(1..6),
        prop_oneof![6 => 0.0f64..1.0, 1 => prop::sample::select(vec![-0.1, 1.1, -0.0, 1.0]), 1 => real(0.0..1.0)],
    );
    runner()
        .run(
            &strategy,
            |((seed, n, bad, tail), (off_label, any_label), eps, min_points, keep)| {
                let xyz = build_cloud(seed, n, &bad, tail);
                let mut fill = Fill::new(seed ^ 2);
                let label: Vec<u8> = (0..n.saturating_add_signed(off_label))
                    .map(|_| {
                        if any_label {
                            fill.byte()
                        } else {
                            fill.pick(&[0u8, 1, 2, 2, 3, 3])
                        }
                    })
                    .collect();
                match DbscanParams::new(eps, min_points, keep) {
                    Err(e) => tally.add(&err_name("DbscanParams::new", &e)),
                    Ok(params) => {
                        let mut out = label.clone();
                        if let Err(e) = dbscan_clean(&xyz, &mut out, params) {
                            tally.add(&err_name("dbscan_clean", &e));
                        } else {
                            // only object and location points may change, and only to obstacle
                            for (a, b) in label.iter().zip(&out) {
                                prop_assert!(a == b || ((*a == 2 || *a == 3) && *b == 0));
                            }
                            tally.add("Ok");
                        }
                    }
                }
                Ok(())
            },
        )
        .unwrap();
    write_row(
        "fuzz_rust_dbscan_clean",
        "gondola_core::fusion DbscanParams::new + dbscan::dbscan_clean (cargo test --release --test fuzz_fusion): \
         0-40 clustered points with NaN/inf/1e30 entries or a ragged tail, label lengths off by up to 3, any \
         label byte, eps valid, 1e-6-1e-3 or hostile (0, NaN, inf, 1e-30, denormal, 1e300), min_points 0 to \
         usize::MAX, keep ratios outside [0, 1] or NaN",
        &tally,
    );
}

#[test]
fn sample_indices_is_ok_or_an_error() {
    let tally = Tally::default();
    let huge_n: Vec<usize> = HUGE_SIZES
        .iter()
        .copied()
        .chain([u32::MAX as usize])
        .collect();
    let strategy = (
        prop_oneof![10 => 0usize..3000, 1 => prop::sample::select(huge_n)],
        prop_oneof![10 => 0usize..4000, 1 => prop::sample::select(HUGE_SIZES.to_vec())],
        any::<u64>(),
    );
    runner()
        .run(&strategy, |(n, max_points, seed)| {
            // A valid call drawing billions of points from billions returns them all (up to 16 GiB
            // at n = 2^32 - 1): not a case to run here.
            let max_points = if n > 1 << 20 && max_points > 1 << 20 {
                max_points % 5000
            } else {
                max_points
            };
            match sample_indices(n, max_points, seed) {
                Err(e) => tally.add(&err_name("sample_indices", &e)),
                Ok(idx) => {
                    prop_assert_eq!(idx.len(), n.min(max_points));
                    prop_assert!(idx.windows(2).all(|w| w[0] < w[1]));
                    prop_assert!(idx.last().is_none_or(|&i| (i as usize) < n));
                    tally.add("Ok");
                }
            }
            Ok(())
        })
        .unwrap();
    write_row(
        "fuzz_rust_sample_indices",
        "gondola_core::fusion sample::sample_indices (cargo test --release --test fuzz_fusion): n 0-2999, \
         2^31, 2^32 - 1 or above (2^32, 2^63, usize::MAX), max_points 0-3999 or huge (below 5000 where n is \
         in the billions), any seed; a valid result is \
         min(n, max_points) sorted distinct indices below n",
        &tally,
    );
}

#[test]
fn policy_features_is_ok_or_an_error() {
    let tally = Tally::default();
    let strategy = (cloud(), real(-0.1..0.1));
    runner()
        .run(&strategy, |((seed, n, bad, tail), table)| {
            let xyz = build_cloud(seed, n, &bad, tail);
            let (features, centroid) = policy_features(&xyz, table);
            prop_assert_eq!(features.len(), 4 * (xyz.len() / 3));
            prop_assert!(xyz.len() >= 3 || centroid == [0.0; 3]);
            tally.add("Ok");
            Ok(())
        })
        .unwrap();
    write_row(
        "fuzz_rust_policy_features",
        "gondola_core::fusion sample::policy_features (cargo test --release --test fuzz_fusion): 0-40 points \
         with NaN/inf/1e30 entries or a ragged tail (ignored), table heights valid or hostile; it returns no \
         error, a valid result is (N,4) features and a centroid (zeros when empty)",
        &tally,
    );
}

// ---------------------------------------------------------------------------------------------
// The robot model

#[derive(Debug, Clone)]
struct RobotKnobs {
    seed: u64,
    links: usize,
    /// Length changes of kind, link_from_shape, size, gripper, padding, scale.
    off: Vec<isize>,
    bad_kind: bool,
    shape_fault: PoseFault,
    size_poison: Vec<(usize, usize)>,
    padding: f64,
    scale: f64,
}

/// `calm` as for `view_knobs`.
fn robot_knobs(calm: u32) -> impl Strategy<Value = RobotKnobs> {
    (
        any::<u64>(),
        prop_oneof![20 => 0usize..5, 1 => Just(65usize)],
        prop::collection::vec(len_off_w(12 * calm), 6),
        prop_oneof![15 * calm => Just(false), 1 => Just(true)],
        pose_fault_w(30 * calm),
        poison_w(3 * calm),
        real_w(0.0..0.02, 10 * calm),
        real_w(0.5..1.5, 10 * calm),
    )
        .prop_map(
            |(seed, links, off, bad_kind, shape_fault, size_poison, padding, scale)| RobotKnobs {
                seed,
                links,
                off,
                bad_kind,
                shape_fault,
                size_poison,
                padding,
                scale,
            },
        )
}

struct RobotArgs {
    kind: Vec<u8>,
    link_from_shape: Vec<f64>,
    size: Vec<f64>,
    gripper: Vec<bool>,
    padding: Vec<f64>,
    scale: Vec<f64>,
}

impl RobotKnobs {
    fn build(&self) -> RobotArgs {
        let mut fill = Fill::new(self.seed);
        let l = self.links;
        let mut kind: Vec<u8> = (0..l.saturating_add_signed(self.off[0]))
            .map(|_| fill.pick(&[0u8, 1]))
            .collect();
        if self.bad_kind && !kind.is_empty() {
            let i = fill.below(kind.len());
            kind[i] = fill.pick(&[2u8, 7, 255]);
        }
        let nl = (16 * l).saturating_add_signed(self.off[1]);
        let mut link_from_shape = Vec::with_capacity(nl);
        while link_from_shape.len() < nl {
            link_from_shape.extend(fill.rigid(0.05));
        }
        link_from_shape.truncate(nl);
        if nl >= 16 {
            let i = fill.below(nl / 16);
            spoil_pose(&mut link_from_shape[16 * i..16 * i + 16], self.shape_fault);
        }
        let mut size = fill.f64s((3 * l).saturating_add_signed(self.off[2]), 0.02, 0.1);
        poison_values(&mut size, &self.size_poison);
        let gripper = (0..l.saturating_add_signed(self.off[3]))
            .map(|_| fill.below(3) == 0)
            .collect();
        let mut padding = vec![0.005; l.saturating_add_signed(self.off[4])];
        let mut scale = vec![1.0; l.saturating_add_signed(self.off[5])];
        if !padding.is_empty() {
            let i = fill.below(padding.len());
            padding[i] = self.padding;
        }
        if !scale.is_empty() {
            let i = fill.below(scale.len());
            scale[i] = self.scale;
        }
        RobotArgs {
            kind,
            link_from_shape,
            size,
            gripper,
            padding,
            scale,
        }
    }
}

impl RobotArgs {
    fn model(&self) -> Result<RobotModel, FusionError> {
        RobotModel::new(
            &self.kind,
            &self.link_from_shape,
            &self.size,
            &self.gripper,
            &self.padding,
            &self.scale,
        )
    }
}

/// World poses of `links` links inside the workspace, `off` values long or short, one spoiled.
fn link_poses(seed: u64, links: usize, off: isize, fault: PoseFault) -> Vec<f64> {
    let mut fill = Fill::new(seed ^ 3);
    let n = (16 * links).saturating_add_signed(off);
    let mut v = Vec::with_capacity(n);
    while v.len() < n {
        let mut p = fill.rigid(0.3);
        p[11] = fill.f64_in(0.0, 0.4);
        v.extend(p);
    }
    v.truncate(n);
    if n >= 16 {
        let i = fill.below(n / 16);
        spoil_pose(&mut v[16 * i..16 * i + 16], fault);
    }
    v
}

#[test]
fn robot_model_is_ok_or_an_error() {
    let tally = Tally::default();
    let strategy = (robot_knobs(1), (len_off(), pose_fault()), cloud());
    runner()
        .run(&strategy, |(knobs, (off, fault), (seed, n, bad, tail))| {
            let args = knobs.build();
            let robot = match args.model() {
                Err(e) => {
                    tally.add(&err_name("RobotModel::new", &e));
                    return Ok(());
                }
                Ok(r) => r,
            };
            let poses = link_poses(knobs.seed, robot.num_links(), off, fault);
            let posed = match robot.posed(&poses) {
                Err(e) => {
                    tally.add(&err_name("RobotModel::posed", &e));
                    return Ok(());
                }
                Ok(p) => p,
            };
            prop_assert_eq!(posed.aabbs().len(), robot.num_links());
            let xyz = build_cloud(seed, n, &bad, tail);
            for exact in [false, true] {
                let class = classify_points(&posed, &xyz, exact);
                prop_assert_eq!(class.len(), xyz.len() / 3);
                prop_assert!(class.iter().all(|c| *c <= 2));
            }
            tally.add("Ok");
            Ok(())
        })
        .unwrap();
    write_row(
        "fuzz_rust_robot_model",
        "gondola_core::fusion RobotModel::new + posed + aabbs + classify_points (fast and exact) (cargo test \
         --release --test fuzz_fusion): 0-4 or 65 capsule/box links, kinds other than 0/1, array lengths off \
         by up to 3, sizes, padding and scale NaN/inf/negative/1e300, non-rigid/NaN link and world poses, \
         0-40 query points with NaN/inf entries",
        &tally,
    );
}

// ---------------------------------------------------------------------------------------------
// The whole pipeline

#[derive(Debug, Clone)]
struct FuserKnobs {
    min: [f64; 3],
    max: [f64; 3],
    table: f64,
    voxel: f64,
    eps: f64,
    min_points: usize,
    keep: f64,
    max_points: usize,
    threads: usize,
    /// None: no robot model.
    robot: Option<RobotKnobs>,
    /// 0: link poses for the robot, 1: none, 2: some without a robot.
    link_mode: u8,
    link_off: isize,
    link_fault: PoseFault,
    seed: u64,
}

/// Each argument mostly valid, so that most cases reach `fuse`.
fn fuser_knobs() -> impl Strategy<Value = FuserKnobs> {
    (
        (
            vec3_w([-0.6..-0.4, -0.6..-0.4, -0.2..0.0], 60),
            vec3_w([0.4..0.6, 0.4..0.6, 0.4..0.6], 60),
            real_w(-0.05..0.1, 60),
            voxel_size_w(0.03..0.2, 40),
        ),
        (
            real_w(0.01..0.1, 60),
            size_w(1..6, 60),
            prop_oneof![40 => 0.0f64..1.0, 1 => real(0.0..1.0)],
            size_w(1..64, 60),
        ),
        prop_oneof![14 => Just(1usize), 1 => Just(2usize), 1 => Just(3usize)],
        prop::option::weighted(0.5, robot_knobs(4)),
        (
            prop_oneof![30 => Just(0u8), 1 => Just(1u8), 1 => Just(2u8)],
            len_off_w(60),
            pose_fault_w(150),
        ),
        any::<u64>(),
    )
        .prop_map(
            |(
                (min, max, table, voxel),
                (eps, min_points, keep, max_points),
                threads,
                robot,
                (link_mode, link_off, link_fault),
                seed,
            )| {
                FuserKnobs {
                    min,
                    max,
                    table,
                    voxel,
                    eps,
                    min_points,
                    keep,
                    max_points,
                    threads,
                    robot,
                    link_mode,
                    link_off,
                    link_fault,
                    seed,
                }
            },
        )
}

#[test]
fn fuser_is_ok_or_an_error() {
    let tally = Tally::default();
    runner()
        .run(&(fuser_knobs(), view_knobs(4)), |(f, v)| {
            let args = v.build();
            let params = match Workspace::new(f.min, f.max, f.table).and_then(|ws| {
                let db = DbscanParams::new(f.eps, f.min_points, f.keep)?;
                FusionParams::new(ws, f.voxel, db, f.max_points)
            }) {
                Err(e) => {
                    tally.add(&err_name("FusionParams::new", &e));
                    return Ok(());
                }
                Ok(p) => p,
            };
            let robot = match f.robot.as_ref().map(|r| r.build().model()).transpose() {
                Err(e) => {
                    tally.add(&err_name("RobotModel::new", &e));
                    return Ok(());
                }
                Ok(r) => r,
            };
            let links = robot.as_ref().map_or(0, RobotModel::num_links);
            let with_robot = robot.is_some();
            let mut fuser = match Fuser::new(params, robot, f.threads) {
                Err(e) => {
                    tally.add(&err_name("Fuser::new", &e));
                    return Ok(());
                }
                Ok(fu) => fu,
            };
            let views = match args.views() {
                Err(e) => {
                    tally.add(&err_name("Views::new", &e));
                    return Ok(());
                }
                Ok(views) => views,
            };
            let poses = match f.link_mode {
                0 if with_robot => Some(link_poses(f.seed, links, f.link_off, f.link_fault)),
                2 => Some(link_poses(f.seed, 1, f.link_off, f.link_fault)),
                _ => None,
            };
            match fuser.fuse(&views, poses.as_deref(), f.seed) {
                Err(e) => tally.add(&err_name("Fuser::fuse", &e)),
                Ok(c) => {
                    let m = c.label.len();
                    prop_assert!(
                        m <= f.max_points && m <= c.num_voxels && c.num_voxels <= c.num_points
                    );
                    prop_assert_eq!(c.xyz.len(), 3 * m);
                    prop_assert_eq!(c.rgb.len(), 3 * m);
                    prop_assert_eq!(c.features.len(), 4 * m);
                    prop_assert!(c.label.iter().all(|l| *l <= 3));
                    tally.add(if with_robot { "Ok (robot)" } else { "Ok" });
                }
            }
            Ok(())
        })
        .unwrap();
    write_row(
        "fuzz_rust_fuser",
        "gondola_core::fusion FusionParams::new + Fuser::new + Fuser::fuse, with and without a RobotModel \
         (cargo test --release --test fuzz_fusion): the views of the backproject row, workspace corners, table \
         height, voxel size (valid, 1e-6-1e-3, 0, NaN, 1e-30, 1e300), DBSCAN eps/min_points/keep ratio and \
         max_points (0 to usize::MAX) each valid or hostile, 1-3 threads, the robot of the robot row, link poses \
         given, missing, of the wrong count or spoiled, or given without a robot",
        &tally,
    );
}

// ---------------------------------------------------------------------------------------------
// Cases the harness found, kept as regressions

#[test]
fn views_whose_size_wraps_are_an_error() {
    // H * W = 2^64 wraps to 0, which an empty depth array matched
    let id = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];
    let r = Views::new(
        1,
        1 << 32,
        1 << 32,
        Depth::U16(&[]),
        None,
        &[1.0, 1.0, 0.0, 0.0],
        &id,
        None,
        None,
    );
    assert!(matches!(r, Err(FusionError::Input { .. })), "{r:?}");
}

/// A 2x2 depth view 1 m above the origin looking down, fused with one robot link at `link_pose`.
fn fuse_one_view_looking_down(
    params: FusionParams,
    robot: RobotModel,
    link_pose: &[f64; 16],
) -> Result<FusedCloud, FusionError> {
    let mut fuser = Fuser::new(params, Some(robot), 1)?;
    let look_down = [
        1., 0., 0., 0., 0., -1., 0., 0., 0., 0., -1., 1., 0., 0., 0., 1.,
    ];
    let depth = [1000u16; 4];
    let views = Views::new(
        1,
        2,
        2,
        Depth::U16(&depth),
        None,
        &[20.0, 20.0, 0.5, 0.5],
        &look_down,
        None,
        None,
    )?;
    fuser.fuse(&views, Some(link_pose), 0)
}

#[test]
fn fuser_with_a_robot_and_a_fine_grid_is_not_out_of_memory() {
    // 10^6 voxels per axis: the robot's coarse link cells would have been 250001^3 words
    let ws = Workspace::new([-0.5; 3], [0.5; 3], -1.0).unwrap();
    let params = FusionParams::new(ws, 1e-6, DbscanParams::new(0.02, 3, 0.3).unwrap(), 64).unwrap();
    let id = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];
    let robot = RobotModel::new(&[1], &id, &[0.1, 0.1, 0.1], &[true], &[0.0], &[1.0]).unwrap();
    let cloud = fuse_one_view_looking_down(params, robot, &id).unwrap();
    assert_eq!(cloud.label, vec![1; cloud.label.len()]);
}

#[test]
fn classify_exact_of_a_nan_point_by_a_zero_length_capsule_is_outside() {
    // parry's point-segment projection asserted on the capsule's zero-length segment
    let id = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];
    let robot = RobotModel::new(&[0], &id, &[0.05, 0.0, 0.0], &[false], &[0.0], &[1.0]).unwrap();
    let posed = robot.posed(&id).unwrap();
    for p in [[f32::NAN, 0.0, 0.0], [0.0, f32::INFINITY, 0.0]] {
        assert_eq!(classify_points(&posed, &p, true), vec![0]);
        assert_eq!(classify_points(&posed, &p, false), vec![0]);
    }
}

#[test]
fn a_robot_shape_that_overflows_when_scaled_is_an_error() {
    let id = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];
    for kind in [0u8, 1] {
        let r = RobotModel::new(
            &[kind],
            &id,
            &[1e300, 1e300, 1e300],
            &[false],
            &[0.0],
            &[1e300],
        );
        assert!(matches!(r, Err(FusionError::Input { .. })));
    }
}

#[test]
fn classify_exact_of_a_point_far_from_a_tiny_capsule_is_outside() {
    // The case robot_model_is_ok_or_an_error found: a capsule scaled by 1e-308 on a shape pose
    // with a hostile translation; the point, NaN in the shape's frame, made parry's point-segment
    // projection assert.
    let knobs = RobotKnobs {
        seed: 1902246601807876023,
        links: 1,
        off: vec![0; 6],
        bad_kind: false,
        shape_fault: PoseFault::Entry(3, 16424200448679229649),
        size_poison: vec![],
        padding: 0.0,
        scale: 1.067328461016426e-308,
    };
    let robot = knobs.build().model().unwrap();
    let poses = link_poses(knobs.seed, 1, 0, PoseFault::None);
    let xyz = build_cloud(0, 1, &[], 0);
    match robot.posed(&poses) {
        Err(e) => assert!(matches!(e, FusionError::Input { .. })),
        Ok(posed) => {
            for exact in [false, true] {
                assert_eq!(classify_points(&posed, &xyz, exact), vec![0]);
            }
        }
    }
}

#[test]
fn a_point_far_below_the_origin_of_a_fine_grid_is_an_error() {
    // voxel_downsample_is_ok_or_an_error with overflow checks: floor_i64 of -2e292 computed
    // i64::MIN - 1
    let r = voxel_downsample(
        &[-0.3, 0.0, 0.0],
        &[0; 3],
        &[0],
        1.4764146513237043e-293,
        [0.0; 3],
    );
    assert!(matches!(r, Err(FusionError::Input { .. })), "{r:?}");
}

#[test]
fn a_robot_link_larger_than_the_workspace_covers_every_coarse_cell() {
    // fuser_is_ok_or_an_error with overflow checks: the AABB's low corner, far below the grid,
    // floored to i64::MIN - 1, which wrapped to i64::MAX and clamped to the grid's last cell, so
    // that only the far corner's coarse cells listed the link and the other points skipped it
    let ws = Workspace::new([-0.5; 3], [0.5; 3], -1.0).unwrap();
    let params = FusionParams::new(ws, 0.03, DbscanParams::new(0.02, 3, 0.3).unwrap(), 64).unwrap();
    let id = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];
    let robot =
        RobotModel::new(&[1], &id, &[1e299, 1e299, 1e299], &[false], &[0.0], &[1.0]).unwrap();
    // every point is inside the arm link: removed
    let cloud = fuse_one_view_looking_down(params, robot, &id).unwrap();
    assert_eq!((cloud.num_points, cloud.label.len()), (0, 0));
}
