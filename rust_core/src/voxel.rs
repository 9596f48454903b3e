//! Voxel downsampling (step 5): mean xyz and rgb per voxel, label by priority 2 > 3 > 1 > 0.
//! A dense slot grid over the workspace when it fits, a hash map otherwise. Voxels come out in
//! the order their first point arrived, so the result does not depend on the thread count.

use crate::error::{CoreError, Result};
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
        2 => 3,
        3 => 2,
        1 => 1,
        _ => 0,
    }
}

const LABEL_OF_RANK: [u8; 4] = [0, 1, 3, 2];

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
                return Err(CoreError::input(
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
            return Err(CoreError::input(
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

    /// The voxel key of a world point `floor((p - origin) * inv_voxel)`, linearised; None when out of range.
    #[inline(always)]
    pub fn key(&self, p: [f64; 3]) -> Option<u64> {
        let kx = ((p[0] - self.origin[0]) * self.inv_voxel).floor() as i64;
        let ky = ((p[1] - self.origin[1]) * self.inv_voxel).floor() as i64;
        let kz = ((p[2] - self.origin[2]) * self.inv_voxel).floor() as i64;
        match self.dims {
            Some(d) => {
                // Points come from the cropped box, so keys are in range; clamp guards rounding only.
                let kx = kx.clamp(0, d[0] as i64 - 1) as u64;
                let ky = ky.clamp(0, d[1] as i64 - 1) as u64;
                let kz = kz.clamp(0, d[2] as i64 - 1) as u64;
                Some(kx + d[0] * (ky + d[1] * kz))
            }
            None => {
                let half = AXIS_LIMIT / 2;
                let (x, y, z) = (kx + half, ky + half, kz + half);
                if [x, y, z].iter().any(|c| *c < 0 || *c >= AXIS_LIMIT) {
                    return None;
                }
                Some((x as u64) | ((y as u64) << AXIS_BITS) | ((z as u64) << (2 * AXIS_BITS)))
            }
        }
    }
}

fn check_voxel(voxel_size: f64) -> Result<()> {
    if voxel_size.is_finite() && voxel_size > 0.0 {
        Ok(())
    } else {
        Err(CoreError::input(
            "voxel_size",
            format!("must be finite and > 0 metres, got {voxel_size}"),
        ))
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
    sums: Vec<[f64; 3]>,
    rgb_sums: Vec<[u32; 3]>,
    counts: Vec<u32>,
    ranks: Vec<u8>,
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
        self.sums.clear();
        self.rgb_sums.clear();
        self.counts.clear();
        self.ranks.clear();
        self.spec = Some(spec);
    }

    #[inline(always)]
    fn slot(&mut self, key: u64) -> usize {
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
            self.sums.push([0.0; 3]);
            self.rgb_sums.push([0; 3]);
            self.counts.push(0);
            self.ranks.push(0);
        }
        s as usize
    }

    /// Adds one point (its xyz already cast to f32, per the reference semantics).
    #[inline(always)]
    pub fn add(&mut self, key: u64, xyz: [f32; 3], rgb: [u8; 3], label: u8) {
        let s = self.slot(key);
        let sum = &mut self.sums[s];
        sum[0] += xyz[0] as f64;
        sum[1] += xyz[1] as f64;
        sum[2] += xyz[2] as f64;
        let c = &mut self.rgb_sums[s];
        c[0] += rgb[0] as u32;
        c[1] += rgb[1] as u32;
        c[2] += rgb[2] as u32;
        self.counts[s] += 1;
        let r = label_rank(label);
        if r > self.ranks[s] {
            self.ranks[s] = r;
        }
    }

    pub fn num_voxels(&self) -> usize {
        self.keys.len()
    }

    pub fn finish(&self) -> Voxels {
        let n = self.keys.len();
        let mut out = Voxels {
            xyz: Vec::with_capacity(3 * n),
            rgb: Vec::with_capacity(3 * n),
            label: Vec::with_capacity(n),
        };
        for s in 0..n {
            let c = self.counts[s];
            for a in 0..3 {
                out.xyz.push((self.sums[s][a] / c as f64) as f32);
                out.rgb.push(((self.rgb_sums[s][a] + c / 2) / c) as u8);
            }
            out.label.push(LABEL_OF_RANK[self.ranks[s] as usize]);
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
        return Err(CoreError::input(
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
            return Err(CoreError::input(
                "xyz",
                format!("point {i} is not finite: {p:?}"),
            ));
        }
        let key = spec
            .key([p[0] as f64, p[1] as f64, p[2] as f64])
            .ok_or_else(|| CoreError::input("xyz", format!("point {i} {p:?} is too far from origin {origin:?} for voxel_size {voxel_size}")))?;
        acc.add(
            key,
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
                acc.add(k, [p[0] as f32, p[1] as f32, p[2] as f32], [0; 3], 0);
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
                [p[0] as f32, p[1] as f32, p[2] as f32],
                [0; 3],
                0,
            );
        }
        assert_eq!(hashed.num_voxels(), n_dense);
    }

    #[test]
    fn rejects_bad_voxel_size() {
        assert!(voxel_downsample(&[], &[], &[], 0.0, [0.0; 3]).is_err());
        assert!(voxel_downsample(&[], &[], &[], f64::NAN, [0.0; 3]).is_err());
        assert!(GridSpec::for_box([0.0; 3], [1e6; 3], 1e-4).is_err());
    }
}
