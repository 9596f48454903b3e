//! Voxel downsampling (step 5): mean xyz and rgb per voxel, label by priority object > location >
//! robot > obstacle (2 > 3 > 1 > 0).
//! A dense slot grid over the workspace when it fits, a hash map otherwise. Voxels come out in
//! the order their first point arrived, so the result does not depend on the thread count.

use crate::fusion::error::{FusionError, Result};
use crate::fusion::labels::{LABEL_LOCATION, LABEL_OBJECT, LABEL_OBSTACLE, LABEL_ROBOT};
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// Above this many cells the dense grid (4 bytes a cell) gives way to a hash map.
pub const DENSE_MAX_CELLS: u64 = 1 << 23;
const AXIS_BITS: u32 = 21;
const AXIS_LIMIT: i64 = 1 << AXIS_BITS;

/// Rank of a label in the voxel vote: 2 (object) > 3 (target) > 1 (robot) > 0 (obstacle).
#[inline(always)]
pub fn label_rank(label: u8) -> u8 {
    match label {
        LABEL_OBJECT => 3,
        LABEL_LOCATION => 2,
        LABEL_ROBOT => 1,
        _ => 0,
    }
}

/// The inverse of `label_rank`.
const LABEL_OF_RANK: [u8; 4] = [LABEL_OBSTACLE, LABEL_ROBOT, LABEL_LOCATION, LABEL_OBJECT];

/// Multiplicative hash for voxel keys (keys are structured integers; SipHash is needlessly slow).
#[derive(Default)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0 ^ u64::from(*b)).wrapping_mul(0x100000001b3);
        }
    }
    fn write_u64(&mut self, k: u64) {
        self.0 = (k ^ (k >> 29)).wrapping_mul(0x9E3779B97F4A7C15);
    }
}

pub type KeyMap<V> = HashMap<u64, V, BuildHasherDefault<KeyHasher>>;

/// The grid's geometry: origin, inverse voxel size and (for dense mode) the cell counts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridSpec {
    pub origin: [f64; 3],
    pub inv_voxel: f64,
    /// Cells per axis when the extent is known (a workspace box), else None (unbounded hash).
    pub dims: Option<[u64; 3]>,
}

impl GridSpec {
    pub fn for_box(min: [f64; 3], max: [f64; 3], voxel_size: f64) -> Result<GridSpec> {
        check_voxel(voxel_size)?;
        let inv_voxel = 1.0 / voxel_size;
        let mut dims = [0u64; 3];
        for a in 0..3 {
            let cells = ((max[a] - min[a]) * inv_voxel).floor() + 1.0;
            if cells >= AXIS_LIMIT as f64 {
                return Err(FusionError::input(
                    "voxel_size",
                    format!("{voxel_size} m is too small for the workspace: axis {a} would need {cells} cells (max {AXIS_LIMIT})"),
                ));
            }
            dims[a] = cells as u64;
        }
        Ok(GridSpec {
            origin: min,
            inv_voxel,
            dims: Some(dims),
        })
    }

    pub fn unbounded(origin: [f64; 3], voxel_size: f64) -> Result<GridSpec> {
        check_voxel(voxel_size)?;
        if origin.iter().any(|x| !x.is_finite()) {
            return Err(FusionError::input(
                "origin",
                format!("must be finite, got {origin:?}"),
            ));
        }
        Ok(GridSpec {
            origin,
            inv_voxel: 1.0 / voxel_size,
            dims: None,
        })
    }

    fn dense_cells(&self) -> Option<u64> {
        self.dims
            .map(|d| d[0] * d[1] * d[2])
            .filter(|c| *c <= DENSE_MAX_CELLS)
    }

    /// Integer voxel coordinates of a point in a bounded grid; None outside it.
    #[inline(always)]
    pub fn cell(&self, p: [f64; 3]) -> Option<[u64; 3]> {
        let d = self.dims?;
        let k = [
            floor_i64((p[0] - self.origin[0]) * self.inv_voxel),
            floor_i64((p[1] - self.origin[1]) * self.inv_voxel),
            floor_i64((p[2] - self.origin[2]) * self.inv_voxel),
        ];
        if k[0] < 0 || k[1] < 0 || k[2] < 0 {
            return None;
        }
        let k = [k[0] as u64, k[1] as u64, k[2] as u64];
        if k[0] >= d[0] || k[1] >= d[1] || k[2] >= d[2] {
            return None;
        }
        Some(k)
    }

    /// `cell` for a point known to lie in the box the grid was made for (`for_box`), which every
    /// point of the fused pass does: there `p - origin >= 0`, so truncation is the floor, and
    /// rounding is monotonic, so the key is below `dims`. The clamp only keeps a point from
    /// elsewhere (or NaN) on the grid. Saturating casts cost a few instructions; `floor_i64` more.
    #[inline(always)]
    pub fn cell_in_box(&self, p: [f64; 3]) -> [u64; 3] {
        let d = self.dims.unwrap_or([1; 3]);
        let axis = |a: usize| {
            let k = ((p[a] - self.origin[a]) * self.inv_voxel) as u32;
            u64::from(k).min(d[a] - 1)
        };
        [axis(0), axis(1), axis(2)]
    }

    /// The linear key of bounded-grid coordinates from `cell`.
    #[inline(always)]
    pub fn linear(&self, k: [u64; 3]) -> u64 {
        let d = self.dims.unwrap_or([0; 3]);
        k[0] + d[0] * (k[1] + d[1] * k[2])
    }

    /// The voxel key of a world point `floor((p - origin) * inv_voxel)`, linearised; None when out of range.
    #[inline(always)]
    pub fn key(&self, p: [f64; 3]) -> Option<u64> {
        let kx = floor_i64((p[0] - self.origin[0]) * self.inv_voxel);
        let ky = floor_i64((p[1] - self.origin[1]) * self.inv_voxel);
        let kz = floor_i64((p[2] - self.origin[2]) * self.inv_voxel);
        if let Some(d) = self.dims {
            // Points come from the cropped box, so 0 <= key < dims by monotonic rounding;
            // out-of-range keys (points from outside the box) are refused, not wrapped.
            if kx < 0 || ky < 0 || kz < 0 {
                return None;
            }
            let (kx, ky, kz) = (kx as u64, ky as u64, kz as u64);
            if kx >= d[0] || ky >= d[1] || kz >= d[2] {
                return None;
            }
            Some(kx + d[0] * (ky + d[1] * kz))
        } else {
            let half = AXIS_LIMIT / 2;
            let (Some(x), Some(y), Some(z)) = (
                kx.checked_add(half),
                ky.checked_add(half),
                kz.checked_add(half),
            ) else {
                return None;
            };
            if [x, y, z].iter().any(|c| *c < 0 || *c >= AXIS_LIMIT) {
                return None;
            }
            Some((x as u64) | ((y as u64) << AXIS_BITS) | ((z as u64) << (2 * AXIS_BITS)))
        }
    }
}

/// `x.floor() as i64` without the libm call that baseline x86-64 (no SSE4.1 `roundsd`) makes.
#[inline(always)]
pub fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    // saturating: below i64::MIN the cast saturates, and t - 1 would wrap to i64::MAX
    if (t as f64) > x {
        t.saturating_sub(1)
    } else {
        t
    }
}

fn check_voxel(voxel_size: f64) -> Result<()> {
    if voxel_size.is_finite() && voxel_size > 0.0 {
        Ok(())
    } else {
        Err(FusionError::input(
            "voxel_size",
            format!("must be finite and > 0 metres, got {voxel_size}"),
        ))
    }
}

/// One voxel's running sums. Sums of f32 coordinates in f64 are exact for any realistic count
/// (a voxel's coordinates share an exponent range), so accumulation order does not change the
/// result: threads accumulate separately and merge, and the output still matches the sequential
/// reference bit for bit.
#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    sum: [f64; 3],
    rgb: [u32; 3],
    count: u32,
    rank: u8,
    /// Stream position of the voxel's first point: the output order.
    first: u64,
}

/// Consecutive points of one voxel, summed before they touch the grid: neighbouring pixels mostly
/// fall in the same voxel, and the sums are exact (see `Acc`), so adding a run equals adding its
/// points one by one.
#[derive(Debug, Clone, Copy)]
pub struct Run {
    pub key: u64,
    /// Stream position of the run's first point.
    pub first: u64,
    sum: [f64; 3],
    rgb: [u32; 3],
    count: u32,
    rank: u8,
}

impl Run {
    #[inline(always)]
    pub fn start(key: u64, first: u64) -> Run {
        Run {
            key,
            first,
            sum: [0.0; 3],
            rgb: [0; 3],
            count: 0,
            rank: 0,
        }
    }

    #[inline(always)]
    pub fn push(&mut self, xyz: [f32; 3], rgb: [u8; 3], label: u8) {
        for k in 0..3 {
            self.sum[k] += f64::from(xyz[k]);
            self.rgb[k] += u32::from(rgb[k]);
        }
        self.count += 1;
        self.rank = self.rank.max(label_rank(label));
    }
}

/// Accumulates points into voxels; reusable across frames without reallocating the grid.
#[derive(Debug, Default)]
pub struct VoxelAccumulator {
    spec: Option<GridSpec>,
    /// Dense mode: slot + 1 per cell (0 = empty).
    dense: Vec<u32>,
    hash: KeyMap<u32>,
    keys: Vec<u64>,
    accs: Vec<Acc>,
    /// Consecutive pixels mostly fall in the same voxel: skip the lookup for them.
    last: Option<(u64, u32)>,
}

/// The downsampled cloud, flat: xyz (3N), rgb (3N), label (N).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Voxels {
    pub xyz: Vec<f32>,
    pub rgb: Vec<u8>,
    pub label: Vec<u8>,
}

impl Voxels {
    pub fn len(&self) -> usize {
        self.label.len()
    }
    pub fn is_empty(&self) -> bool {
        self.label.is_empty()
    }
}

impl VoxelAccumulator {
    /// Starts a new frame on `spec`, clearing only the cells the last frame touched.
    pub fn reset(&mut self, spec: GridSpec) {
        match spec.dense_cells() {
            Some(c) if self.dense.len() == c as usize => {
                for k in &self.keys {
                    if let Some(cell) = self.dense.get_mut(*k as usize) {
                        *cell = 0;
                    }
                }
            }
            Some(c) => self.dense = vec![0; c as usize],
            None => self.dense = Vec::new(),
        }
        self.hash.clear();
        self.keys.clear();
        self.accs.clear();
        self.last = None;
        self.spec = Some(spec);
    }

    #[inline(always)]
    fn slot(&mut self, key: u64, first: u64) -> usize {
        if let Some((k, s)) = self.last {
            if k == key {
                return s as usize;
            }
        }
        let next = self.keys.len() as u32;
        let s = if self.dense.is_empty() {
            *self.hash.entry(key).or_insert(next)
        } else {
            let cell = &mut self.dense[key as usize];
            if *cell == 0 {
                *cell = next + 1;
            }
            *cell - 1
        };
        if s == next {
            self.keys.push(key);
            self.accs.push(Acc {
                first,
                ..Acc::default()
            });
        }
        self.last = Some((key, s));
        s as usize
    }

    /// Adds one point (its xyz already cast to f32, per the reference semantics) found at stream
    /// position `pos`; positions must grow within one accumulator.
    #[inline(always)]
    pub fn add(&mut self, key: u64, pos: u64, xyz: [f32; 3], rgb: [u8; 3], label: u8) {
        let mut run = Run::start(key, pos);
        run.push(xyz, rgb, label);
        self.add_run(&run);
    }

    /// Adds a run of points of one voxel (see `Run`).
    #[inline(always)]
    pub fn add_run(&mut self, run: &Run) {
        if run.count == 0 {
            return;
        }
        let s = self.slot(run.key, run.first);
        let a = &mut self.accs[s];
        for k in 0..3 {
            a.sum[k] += run.sum[k];
            a.rgb[k] += run.rgb[k];
        }
        a.count += run.count;
        a.rank = a.rank.max(run.rank);
    }

    /// Folds another accumulator of the same grid into this one.
    pub fn merge(&mut self, other: &VoxelAccumulator) {
        for (key, o) in other.keys.iter().zip(&other.accs) {
            let s = self.slot(*key, o.first);
            let a = &mut self.accs[s];
            for i in 0..3 {
                a.sum[i] += o.sum[i];
                a.rgb[i] += o.rgb[i];
            }
            a.count += o.count;
            a.rank = a.rank.max(o.rank);
            a.first = a.first.min(o.first);
        }
    }

    pub fn num_voxels(&self) -> usize {
        self.keys.len()
    }

    /// Means per voxel, ordered by each voxel's first point.
    pub fn finish(&self) -> Voxels {
        let n = self.keys.len();
        let mut order: Vec<u32> = (0..n as u32).collect();
        if self.accs.windows(2).any(|w| w[0].first > w[1].first) {
            order.sort_unstable_by_key(|i| self.accs[*i as usize].first);
        }
        let mut out = Voxels {
            xyz: Vec::with_capacity(3 * n),
            rgb: Vec::with_capacity(3 * n),
            label: Vec::with_capacity(n),
        };
        for i in order {
            let a = &self.accs[i as usize];
            for k in 0..3 {
                out.xyz.push((a.sum[k] / a.count as f64) as f32);
                out.rgb.push(((a.rgb[k] + a.count / 2) / a.count) as u8);
            }
            out.label.push(LABEL_OF_RANK[a.rank as usize]);
        }
        out
    }
}

/// Step 5 on its own, for a flat cloud, with an unbounded hash grid anchored at `origin`.
pub fn voxel_downsample(
    xyz: &[f32],
    rgb: &[u8],
    label: &[u8],
    voxel_size: f64,
    origin: [f64; 3],
) -> Result<Voxels> {
    let n = label.len();
    if xyz.len() != 3 * n || rgb.len() != 3 * n {
        return Err(FusionError::input(
            "xyz/rgb/label",
            format!(
                "expected xyz (N,3), rgb (N,3), label (N,) with one N, got {} / {} / {n} values",
                xyz.len(),
                rgb.len()
            ),
        ));
    }
    let spec = GridSpec::unbounded(origin, voxel_size)?;
    let mut acc = VoxelAccumulator::default();
    acc.reset(spec);
    for i in 0..n {
        let p = [xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]];
        if p.iter().any(|x| !x.is_finite()) {
            return Err(FusionError::input(
                "xyz",
                format!("point {i} is not finite: {p:?}"),
            ));
        }
        let key = spec
            .key([p[0] as f64, p[1] as f64, p[2] as f64])
            .ok_or_else(|| FusionError::input("xyz", format!("point {i} {p:?} is too far from origin {origin:?} for voxel_size {voxel_size}")))?;
        acc.add(
            key,
            i as u64,
            p,
            [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]],
            label[i],
        );
    }
    Ok(acc.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn means_and_priority() {
        let xyz = [0.001f32, 0.0, 0.0, 0.003, 0.0, 0.0, 0.015, 0.0, 0.0];
        let v = voxel_downsample(
            &xyz,
            &[10, 0, 0, 21, 0, 0, 5, 5, 5],
            &[1, 2, 3],
            0.01,
            [0.0; 3],
        )
        .expect("ok");
        assert_eq!(v.len(), 2);
        assert!((v.xyz[0] - 0.002).abs() < 1e-7);
        assert_eq!(v.rgb[0], 16); // (31 + 1) / 2
        assert_eq!(v.label, vec![2, 3]);
    }

    #[test]
    fn priority_order_is_2_3_1_0() {
        let pts = [0.0f32; 12];
        for (labels, want) in [
            ([0, 1, 3, 2], 2),
            ([0, 1, 3, 0], 3),
            ([0, 1, 0, 0], 1),
            ([0, 0, 0, 0], 0),
        ] {
            let v = voxel_downsample(&pts, &[0; 12], &labels, 0.01, [0.0; 3]).expect("ok");
            assert_eq!(v.label, vec![want]);
        }
    }

    #[test]
    fn dense_and_hash_agree_and_reset_clears() {
        let spec_dense = GridSpec::for_box([0.0; 3], [1.0; 3], 0.01).expect("spec");
        let mut acc = VoxelAccumulator::default();
        for round in 0..2 {
            acc.reset(spec_dense);
            for i in 0..1000 {
                let p = [
                    (i % 97) as f64 / 97.0,
                    (i % 13) as f64 / 13.0,
                    0.5 + round as f64 * 0.1,
                ];
                let k = spec_dense.key(p).expect("in range");
                acc.add(
                    k,
                    i as u64,
                    [p[0] as f32, p[1] as f32, p[2] as f32],
                    [0; 3],
                    0,
                );
            }
            assert!(acc.num_voxels() > 0 && acc.num_voxels() <= 1000);
        }
        let n_dense = acc.num_voxels();
        let mut hashed = VoxelAccumulator::default();
        hashed.reset(GridSpec::unbounded([0.0; 3], 0.01).expect("spec"));
        let spec_hash = GridSpec::unbounded([0.0; 3], 0.01).expect("spec");
        for i in 0..1000 {
            let p = [(i % 97) as f64 / 97.0, (i % 13) as f64 / 13.0, 0.6];
            hashed.add(
                spec_hash.key(p).expect("in range"),
                i as u64,
                [p[0] as f32, p[1] as f32, p[2] as f32],
                [0; 3],
                0,
            );
        }
        assert_eq!(hashed.num_voxels(), n_dense);
    }

    #[test]
    fn floor_matches_std() {
        for x in [
            -2.5, -1.0, -0.5, -0.0, 0.0, 0.3, 1.0, 1.999_999, 7.5e9, -7.5e9,
        ] {
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
        }
    }

    #[test]
    fn rejects_bad_voxel_size() {
        assert!(voxel_downsample(&[], &[], &[], 0.0, [0.0; 3]).is_err());
        assert!(voxel_downsample(&[], &[], &[], f64::NAN, [0.0; 3]).is_err());
        assert!(GridSpec::for_box([0.0; 3], [1e6; 3], 1e-4).is_err());
    }
}

#[cfg(test)]
mod merge_tests {
    use super::*;

    #[test]
    fn merged_halves_equal_one_pass() {
        let spec = GridSpec::for_box([0.0; 3], [1.0; 3], 0.05).expect("spec");
        let pts: Vec<[f32; 3]> = (0..5000)
            .map(|i| {
                let t = i as f32 * 0.618;
                [t.fract(), (t * 1.3).fract(), (t * 0.7).fract()]
            })
            .collect();
        let add_range = |acc: &mut VoxelAccumulator, r: std::ops::Range<usize>| {
            for i in r {
                let p = pts[i];
                let key = spec
                    .key([p[0] as f64, p[1] as f64, p[2] as f64])
                    .expect("key");
                acc.add(key, i as u64, p, [i as u8, 0, 0], (i % 4) as u8);
            }
        };
        let mut whole = VoxelAccumulator::default();
        whole.reset(spec);
        add_range(&mut whole, 0..5000);
        let (mut a, mut b) = (VoxelAccumulator::default(), VoxelAccumulator::default());
        a.reset(spec);
        b.reset(spec);
        add_range(&mut a, 2500..5000);
        add_range(&mut b, 0..2500);
        a.merge(&b);
        assert_eq!(whole.finish(), a.finish());
    }
}
