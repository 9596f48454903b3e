//! Submanifold sparse-conv neighbour tables with spconv's repeated-voxel semantics, delivered as
//! rule books (per tap: input rows and output points) so the graph skips empty taps. Two builds of
//! the same tables: a dense box of cell ids for compact clouds (the common case, and faster) and
//! a walk over the sorted cells for clouds too wide for one.

use super::error::{Ptv3Error, Result};
use super::index::Ptv3Params;
use super::Idx;

/// A sparse conv as (input row, output point) pairs grouped by tap: tap t's pairs are
/// `off[t]..off[t+1]`, outputs ascending; the centre tap (always the point itself) has none.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RuleBook {
    pub input: Vec<Idx>,
    pub output: Vec<Idx>,
    pub off: Vec<Idx>,
}

impl RuleBook {
    /// The dense (n, k³) table it was read from (docs/policy.md §2.6): `none` where no pair.
    pub fn dense(&self, n: usize, none: Idx) -> Vec<Idx> {
        let k3 = self.off.len().saturating_sub(1);
        let mut table = vec![none; n * k3];
        for (i, row) in table.chunks_exact_mut(k3.max(1)).enumerate() {
            if k3 > 0 {
                row[(k3 - 1) / 2] = i as Idx;
            }
        }
        for (t, w) in self.off.windows(2).enumerate() {
            let run = w[0] as usize..w[1] as usize;
            for (&i, &j) in self.output[run.clone()].iter().zip(&self.input[run]) {
                table[i as usize * k3 + t] = j;
            }
        }
        table
    }
}

/// Cells are shifted by this much before packing, so `key(g + d) = key(g) + delta(d)` for every
/// kernel displacement |d| <= PAD without a borrow between fields.
pub(super) const PAD: i64 = 4;
const FIELD: u32 = 21;

/// Lexicographic (x, y, z) key of a cell (coordinates + PAD must fit 21 bits: depth <= 16 does).
#[inline]
fn pack(g: [i32; 3]) -> u64 {
    let f = |v: i32| (i64::from(v) + PAD) as u64;
    (f(g[0]) << (2 * FIELD)) | (f(g[1]) << FIELD) | f(g[2])
}

/// The key difference of a displacement (two's complement; added with wrapping arithmetic).
#[inline]
fn delta(a: i64, b: i64, c: i64) -> u64 {
    ((a << (2 * FIELD)) + (b << FIELD) + c) as u64
}

/// Above this many cells (4 bytes each) the neighbour search walks the sorted keys instead of a grid.
const DENSE_GRID_MAX: i64 = 1 << 22;

/// Unique cells of a grid, sorted by (x, y, z), with their points.
pub(super) struct Cells {
    /// Packed keys of the cells, ascending.
    pub(super) keys: Vec<u64>,
    /// `first[c]`: lowest point index in cell c.
    first: Vec<u32>,
    /// Points of cell c: `members[start[c]..start[c+1]]`, ascending.
    start: Vec<u32>,
    members: Vec<u32>,
    /// Cell of each point.
    cell_of: Vec<u32>,
}

impl Cells {
    pub(super) fn new(grid: &[[i32; 3]]) -> Cells {
        let n = grid.len();
        // (packed cell, index) pairs are unique, so the unstable sort is deterministic.
        let mut keyed: Vec<(u64, u32)> = grid
            .iter()
            .enumerate()
            .map(|(i, g)| (pack(*g), i as u32))
            .collect();
        keyed.sort_unstable();
        let mut keys = Vec::new();
        let mut first = Vec::new();
        let mut start = Vec::new();
        let mut cell_of = vec![0u32; n];
        for (k, &(key, i)) in keyed.iter().enumerate() {
            if keys.last() != Some(&key) {
                keys.push(key);
                first.push(i);
                start.push(k as u32);
            }
            cell_of[i as usize] = (keys.len() - 1) as u32;
        }
        start.push(n as u32);
        let members = keyed.into_iter().map(|(_, i)| i).collect();
        Cells {
            keys,
            first,
            start,
            members,
            cell_of,
        }
    }

    fn len(&self) -> usize {
        self.keys.len()
    }

    fn members(&self, c: usize) -> &[u32] {
        &self.members[self.start[c] as usize..self.start[c + 1] as usize]
    }

    /// Calls `row(cell, hits)` once per cell, in key order, with its occupied taps of a k³ kernel as
    /// (tap, neighbour cell) pairs in tap order, so each cell's table rows are written together.
    /// A dense grid of cell ids when the bounding box is small, else a walk over the sorted keys.
    fn walk(&self, k: usize, mut row: impl FnMut(usize, &[(u32, u32)])) {
        if !self.walk_dense(k, &mut row) {
            self.walk_sorted(k, row);
        }
    }

    /// `walk` through a dense grid of cell ids over the cells' bounding box (padded by r): one
    /// predictable load per tap. Returns false (nothing called) when the box is too large.
    fn walk_dense(&self, k: usize, mut row: impl FnMut(usize, &[(u32, u32)])) -> bool {
        let r = (k / 2) as i64;
        let unpack = |key: u64| {
            [
                (key >> (2 * FIELD)) as i64 - PAD,
                ((key >> FIELD) & ((1 << FIELD) - 1)) as i64 - PAD,
                (key & ((1 << FIELD) - 1)) as i64 - PAD,
            ]
        };
        let mut hi = [0i64; 3];
        for &key in &self.keys {
            let g = unpack(key);
            for a in 0..3 {
                hi[a] = hi[a].max(g[a]);
            }
        }
        let dims = hi.map(|h| h + 1 + 2 * r);
        let cells = dims[0].saturating_mul(dims[1]).saturating_mul(dims[2]);
        if cells > DENSE_GRID_MAX {
            return false;
        }
        let (sy, sx) = (dims[2], dims[1] * dims[2]);
        let mut grid = vec![u32::MAX; cells as usize];
        let mut base = Vec::with_capacity(self.keys.len());
        for (c, &key) in self.keys.iter().enumerate() {
            let g = unpack(key);
            let at = (g[0] + r) * sx + (g[1] + r) * sy + (g[2] + r);
            grid[at as usize] = c as u32;
            base.push(at);
        }
        let offsets: Vec<i64> = (-r..=r)
            .flat_map(|a| (-r..=r).flat_map(move |b| (-r..=r).map(move |c| a * sx + b * sy + c)))
            .collect();
        // Branch-free compaction: every tap is written, the length only grows on a hit (most taps
        // are empty, which a branch would mispredict).
        let mut hits = vec![(0u32, 0u32); offsets.len() + 1];
        for (c, &at) in base.iter().enumerate() {
            let mut len = 0usize;
            for (t, &off) in offsets.iter().enumerate() {
                let nb = grid[(at + off) as usize];
                hits[len] = (t as u32, nb);
                len += usize::from(nb != u32::MAX);
            }
            row(c, &hits[..len]);
        }
        true
    }

    /// `walk` without a grid: for each (a, b) column offset the query keys `key + delta(a, b, -r)`
    /// ascend with the cells, so one forward pointer per offset finds every neighbour run:
    /// O(cells · k² + hits), no search.
    fn walk_sorted(&self, k: usize, mut row: impl FnMut(usize, &[(u32, u32)])) {
        let r = (k / 2) as i64;
        let keys = &self.keys;
        let v = keys.len();
        let offsets: Vec<(u64, usize)> = (-r..=r)
            .flat_map(|a| (-r..=r).map(move |b| (a, b)))
            .map(|(a, b)| {
                (
                    delta(a, b, -r),
                    (((a + r) as usize) * k + (b + r) as usize) * k,
                )
            })
            .collect();
        let mut ptr = vec![0usize; offsets.len()];
        let mut hits: Vec<(u32, u32)> = Vec::with_capacity(k * k * k);
        let span = 2 * r as u64;
        for (c, &key) in keys.iter().enumerate() {
            hits.clear();
            for (&(d, base), j) in offsets.iter().zip(ptr.iter_mut()) {
                let q = key.wrapping_add(d);
                while *j < v && keys[*j] < q {
                    *j += 1;
                }
                let mut m = *j;
                while m < v && keys[m] <= q + span {
                    hits.push(((base + (keys[m] - q) as usize) as u32, m as u32));
                    m += 1;
                }
            }
            row(c, &hits);
        }
    }

    /// Dense (cells, k³) table of the neighbour cell at each tap (u32::MAX = none), for tests;
    /// `sorted` forces the grid-free walk.
    #[cfg(test)]
    pub(super) fn taps(&self, k: usize, sorted: bool) -> Vec<u32> {
        let k3 = k * k * k;
        let mut out = vec![u32::MAX; self.len() * k3];
        let fill = |c: usize, hits: &[(u32, u32)]| {
            for &(t, nb) in hits {
                out[c * k3 + t as usize] = nb;
            }
        };
        if sorted {
            self.walk_sorted(k, fill);
        } else {
            self.walk(k, fill);
        }
        out
    }
}

/// Conv table for unique cells (stage >= 1): the point at each tap, or n.
pub(super) fn unique_conv_table(cells: &Cells, k: usize) -> Result<Vec<Idx>> {
    let n = cells.cell_of.len();
    if cells.len() != n {
        return Err(Ptv3Error::Internal(format!(
            "pooled stage has {} points in {} cells (cells must be unique after pooling)",
            n,
            cells.len()
        )));
    }
    let k3 = k * k * k;
    let mut out = vec![n as Idx; n * k3];
    let first = &cells.first;
    cells.walk(k, |c, hits| {
        let row = &mut out[first[c] as usize * k3..(first[c] as usize + 1) * k3];
        for &(t, nb) in hits {
            row[t as usize] = first[nb as usize] as Idx;
        }
    });
    Ok(out)
}

/// Stage-0 voxel numbering by first appearance: (voxel id of each cell, members table, width).
pub(super) fn voxel_members(cells: &Cells, n: usize) -> (Vec<u32>, Vec<Idx>, usize) {
    let v = cells.len();
    let mut by_first: Vec<u32> = (0..v as u32).collect();
    by_first.sort_by_key(|&c| cells.first[c as usize]);
    let mut vox_of_cell = vec![0u32; v];
    for (id, &c) in by_first.iter().enumerate() {
        vox_of_cell[c as usize] = id as u32;
    }
    let width = (0..v).map(|c| cells.members(c).len()).max().unwrap_or(0);
    let mut members = vec![n as Idx; v * width];
    for (id, &c) in by_first.iter().enumerate() {
        for (m, &p) in cells.members(c as usize).iter().enumerate() {
            members[id * width + m] = p as Idx;
        }
    }
    (vox_of_cell, members, width)
}

/// Stage-0 conv table with spconv's repeated-voxel semantics (docs/policy.md §2.6), into rows
/// `[x (n); voxel sums (v); 0]`.
pub(super) fn repeated_conv_table(cells: &Cells, vox_of_cell: &[u32], k: usize) -> Vec<Idx> {
    let n = cells.cell_of.len();
    let v = cells.len();
    let k3 = k * k * k;
    let centre = (k3 - 1) / 2;
    let none = (n + v) as Idx;
    let mut out = vec![none; n * k3];
    cells.walk(k, |c, hits| {
        // hits come in tap order: below the centre, the centre (the cell itself), above it
        let split = hits.partition_point(|&(t, _)| (t as usize) < centre);
        let (lower, upper) = hits.split_at(split);
        let first = cells.first[c] as usize;
        for &p in cells.members(c) {
            let p = p as usize;
            let row = &mut out[p * k3..(p + 1) * k3];
            for &(t, nb) in upper {
                row[t as usize] = cells.first[nb as usize] as Idx;
            }
            if p == first {
                for &(t, nb) in lower {
                    row[t as usize] = (n + vox_of_cell[nb as usize] as usize) as Idx;
                }
            }
            row[centre] = p as Idx; // after `upper`, which holds the centre tap too
        }
    });
    out
}

// -------------------------------------------------------------------------------------------
// dense-box neighbour tables (the common case: a cloud of a metre or two at 1 cm)

/// Above this many cells (4 bytes each) the tables are built from the sorted cells instead.
const VALUE_GRID_MAX: i64 = 1 << 22;
/// Scratch grids larger than this (bytes) are freed after the call instead of kept.
const SCRATCH_KEEP: usize = 32 << 20;

/// The dense grids of table entries, kept per thread between calls: a fresh megabyte-sized buffer
/// per call costs more in page faults than the tables themselves.
#[derive(Default)]
struct Scratch {
    upper: Vec<Idx>,
    lower: Vec<Idx>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// `f` with this thread's scratch grids (fresh ones if they are in use: no re-entrant call exists,
/// but a borrow failure must not panic).
fn with_scratch<T>(f: impl FnOnce(&mut Scratch) -> T) -> T {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut s) => {
            let out = f(&mut s);
            if 4 * (s.upper.capacity() + s.lower.capacity()) > SCRATCH_KEEP {
                *s = Scratch::default();
            }
            out
        }
        Err(_) => f(&mut Scratch::default()),
    })
}

/// `v` as `len` copies of `value`, reusing its allocation.
pub(super) fn filled(v: &mut Vec<Idx>, len: usize, value: Idx) -> &mut [Idx] {
    v.clear();
    v.resize(len, value);
    v
}

/// A dense array over a grid's bounding box, padded by `pad` cells on each side so every tap of a
/// k <= 2·pad + 1 kernel lands inside. Axis 2 is contiguous.
struct DenseBox {
    cells: usize,
    sx: usize,
    sy: usize,
    pad: usize,
}

impl DenseBox {
    /// None when the padded box holds more than `VALUE_GRID_MAX` cells. `hi` = the largest
    /// coordinate on each axis (coordinates are >= 0).
    fn new(hi: [i32; 3], pad: usize) -> Option<DenseBox> {
        let dims = hi.map(|h| i64::from(h) + 1 + 2 * pad as i64);
        let cells = dims[0].checked_mul(dims[1])?.checked_mul(dims[2])?;
        if cells > VALUE_GRID_MAX {
            return None;
        }
        Some(DenseBox {
            cells: cells as usize,
            sx: (dims[1] * dims[2]) as usize,
            sy: dims[2] as usize,
            pad,
        })
    }

    #[inline]
    fn at(&self, g: [i32; 3]) -> usize {
        (g[0] as usize + self.pad) * self.sx
            + (g[1] as usize + self.pad) * self.sy
            + g[2] as usize
            + self.pad
    }

    /// Start of each (a, b) column of a k³ kernel relative to a cell, in tap order: a·sx + b·sy - r.
    fn columns(&self, k: usize) -> Vec<isize> {
        let r = (k / 2) as isize;
        let (sx, sy) = (self.sx as isize, self.sy as isize);
        (-r..=r)
            .flat_map(|a| (-r..=r).map(move |b| a * sx + b * sy - r))
            .collect()
    }

    /// The k³ table, one row per cell `base[i]`, from two grids of entries (`none` where empty):
    /// the taps after the centre read `upper`, the taps before it `lower` when `gets_lower(i)`
    /// (else `none`), the centre is i. A tap column (k cells along axis 2) is a plain copy from
    /// the grid. Rows are written in point order: the output streams, and the grids, small enough
    /// for L2, take the random reads.
    fn table(
        &self,
        k: usize,
        upper: &[Idx],
        lower: &[Idx],
        base: &[usize],
        gets_lower: impl Fn(usize) -> bool,
        none: Idx,
    ) -> Result<Vec<Idx>> {
        match k {
            1 => Ok(self.table_k::<1>(upper, lower, base, gets_lower, none)),
            3 => Ok(self.table_k::<3>(upper, lower, base, gets_lower, none)),
            5 => Ok(self.table_k::<5>(upper, lower, base, gets_lower, none)),
            7 => Ok(self.table_k::<7>(upper, lower, base, gets_lower, none)),
            _ => Err(Ptv3Error::Internal(format!("dense table for kernel {k}"))),
        }
    }

    /// The rule book of the k³ conv `table` would build (docs/policy.md §2.7), straight from the
    /// grids: tap by tap, every point's cell read (`lower` taps only where `lower_ok[i]`), appended
    /// branch-free (every entry written, the length grows on a hit: a quarter of the taps hit at
    /// stage 0, a branch would mispredict; the slot past a run's end is the next run's first).
    fn rules(
        &self,
        k: usize,
        upper: &[Idx],
        lower: &[Idx],
        base: &[usize],
        lower_ok: Option<&[bool]>,
        none: Idx,
    ) -> RuleBook {
        let k3 = k * k * k;
        let centre = (k3 - 1) / 2;
        let r = (k / 2) as isize;
        let (sx, sy) = (self.sx as isize, self.sy as isize);
        let n = base.len();
        let mut input: Vec<Idx> = Vec::with_capacity(n * 8);
        let mut output: Vec<Idx> = Vec::with_capacity(n * 8);
        let mut off = vec![0 as Idx; k3 + 1];
        for t in 0..k3 {
            if t != centre {
                let d = ((t / (k * k)) as isize - r) * sx
                    + (((t / k) % k) as isize - r) * sy
                    + ((t % k) as isize - r);
                let grid = if t > centre { upper } else { lower };
                let start = input.len();
                input.resize(start + n + 1, 0);
                output.resize(start + n + 1, 0);
                let (dst_in, dst_out) = (&mut input[start..], &mut output[start..]);
                let mut len = 0usize;
                match lower_ok {
                    Some(ok) if t < centre => {
                        for (i, (&b, &ok)) in base.iter().zip(ok).enumerate() {
                            let v = if ok {
                                grid[b.wrapping_add_signed(d)]
                            } else {
                                none
                            };
                            dst_in[len] = v;
                            dst_out[len] = i as Idx;
                            len += usize::from(v != none);
                        }
                    }
                    _ => {
                        for (i, &b) in base.iter().enumerate() {
                            let v = grid[b.wrapping_add_signed(d)];
                            dst_in[len] = v;
                            dst_out[len] = i as Idx;
                            len += usize::from(v != none);
                        }
                    }
                }
                input.truncate(start + len);
                output.truncate(start + len);
            }
            off[t + 1] = input.len() as Idx;
        }
        RuleBook { input, output, off }
    }

    fn table_k<const K: usize>(
        &self,
        upper: &[Idx],
        lower: &[Idx],
        base: &[usize],
        gets_lower: impl Fn(usize) -> bool,
        none: Idx,
    ) -> Vec<Idx> {
        let mid = (K * K - 1) / 2; // the column holding the centre
        let r = K / 2;
        let cols = self.columns(K);
        let mut out = Vec::with_capacity(base.len() * K * K * K);
        // A row is assembled column by column (a tap's z-column is contiguous in the grid and the
        // row) in a buffer that stays in L1, then appended whole.
        let mut row = vec![[0 as Idx; K]; K * K];
        for (i, &b) in base.iter().enumerate() {
            let lower_taps = gets_lower(i);
            for (c, (dst, &off)) in row.iter_mut().zip(&cols).enumerate() {
                let start = b.wrapping_add_signed(off);
                let (up, low) = (&upper[start..start + K], &lower[start..start + K]);
                #[allow(clippy::comparison_chain)] // three cases of one tap column, read in order
                if c > mid {
                    dst.copy_from_slice(up);
                } else if c < mid {
                    if lower_taps {
                        dst.copy_from_slice(low);
                    } else {
                        *dst = [none; K];
                    }
                } else {
                    if lower_taps {
                        dst[..r].copy_from_slice(&low[..r]);
                    } else {
                        dst[..r].fill(none);
                    }
                    dst[r + 1..].copy_from_slice(&up[r + 1..]);
                    dst[r] = i as Idx;
                }
            }
            out.extend_from_slice(row.as_flattened());
        }
        out
    }
}

/// Stage-0 voxels and tables (docs/policy.md §2.6).
pub(super) struct Stage0Tables {
    pub(super) stem: Vec<Idx>,
    pub(super) rules: RuleBook,
    pub(super) vox_members: Vec<Idx>,
    pub(super) num_voxels: usize,
    pub(super) vox_width: usize,
}

/// Stage-0 voxels from the serialized order σ of the stage-0 codes: a code names one cell, so the
/// runs of equal codes along σ are the voxels, each run ascending (σ is stable). Returns the
/// members table (voxels numbered by first appearance, padded with n), its width, the voxel of
/// each point and the first point of each voxel.
fn voxels_from_order(key: &[i64], order: &[Idx]) -> (Vec<Idx>, usize, Vec<u32>, Vec<u32>) {
    let n = key.len();
    // run of each point, and each run's extent along σ
    let mut run_of = vec![0u32; n];
    let mut run_start: Vec<u32> = Vec::new();
    let mut last = None;
    for (j, &i) in order.iter().enumerate() {
        let c = key[i as usize];
        if last != Some(c) {
            last = Some(c);
            run_start.push(j as u32);
        }
        run_of[i as usize] = (run_start.len() - 1) as u32;
    }
    let v = run_start.len();
    run_start.push(n as u32);
    // number the runs by first appearance: the first point of a run is its lowest index
    let mut vox_of_run = vec![u32::MAX; v];
    let mut first = Vec::with_capacity(v);
    let mut vox = vec![0u32; n];
    for (i, &run) in run_of.iter().enumerate() {
        let id = &mut vox_of_run[run as usize];
        if *id == u32::MAX {
            *id = first.len() as u32;
            first.push(i as u32);
        }
        vox[i] = *id;
    }
    let width = run_start
        .windows(2)
        .map(|w| (w[1] - w[0]) as usize)
        .max()
        .unwrap_or(0);
    let mut members = vec![n as Idx; v * width];
    for (run, w) in run_start.windows(2).enumerate() {
        let row = vox_of_run[run] as usize * width;
        members[row..row + (w[1] - w[0]) as usize]
            .copy_from_slice(&order[w[0] as usize..w[1] as usize]);
    }
    (members, width, vox, first)
}

/// Stage 0 through a dense box of voxel ids.
pub(super) fn stage0_dense(
    grid0: &[[i32; 3]],
    hi: [i32; 3],
    key: &[i64],
    order: &[Idx],
    params: &Ptv3Params,
) -> Result<Option<Stage0Tables>> {
    let pad = params.stem_kernel.max(params.kernel) / 2;
    let Some(bx) = DenseBox::new(hi, pad) else {
        return Ok(None);
    };
    let n = grid0.len();
    let base: Vec<usize> = grid0.iter().map(|&g| bx.at(g)).collect();
    let (vox_members, vox_width, vox, first) = voxels_from_order(key, order);
    let v = first.len();
    let none = (n + v) as Idx;
    with_scratch(|scratch| {
        // upper taps name the neighbour voxel's first point, lower taps (first points only) its
        // voxel-sum row
        let upper = filled(&mut scratch.upper, bx.cells, none);
        for &f in &first {
            upper[base[f as usize]] = f as Idx;
        }
        let lower = filled(&mut scratch.lower, bx.cells, none);
        for (id, &f) in first.iter().enumerate() {
            lower[base[f as usize]] = (n + id) as Idx;
        }
        let (upper, lower) = (&scratch.upper[..], &scratch.lower[..]);
        let is_first = |i: usize| first[vox[i] as usize] as usize == i;
        let stem = bx.table(params.stem_kernel, upper, lower, &base, is_first, none)?;
        let first_mask: Vec<bool> = (0..n).map(is_first).collect();
        let rules = bx.rules(params.kernel, upper, lower, &base, Some(&first_mask), none);
        Ok(Some(Stage0Tables {
            stem,
            rules,
            vox_members,
            num_voxels: v,
            vox_width,
        }))
    })
}

/// Stage-0 tables through the sorted cells (clouds too wide for a dense box).
pub(super) fn stage0_sorted(grid0: &[[i32; 3]], params: &Ptv3Params) -> Stage0Tables {
    let cells = Cells::new(grid0);
    let (vox_of_cell, vox_members, vox_width) = voxel_members(&cells, grid0.len());
    let conv = repeated_conv_table(&cells, &vox_of_cell, params.kernel);
    let none = (grid0.len() + cells.len()) as Idx;
    Stage0Tables {
        stem: repeated_conv_table(&cells, &vox_of_cell, params.stem_kernel),
        rules: rule_book(&conv, params.kernel.pow(3), none),
        vox_members,
        num_voxels: cells.len(),
        vox_width,
    }
}

/// Rule book of a pooled stage's conv (unique cells: the point at each tap, or n).
pub(super) fn pooled_rules(grid: &[[i32; 3]], k: usize) -> Result<RuleBook> {
    let n = grid.len();
    let mut hi = [0i32; 3];
    for g in grid {
        for a in 0..3 {
            hi[a] = hi[a].max(g[a]);
        }
    }
    let Some(bx) = DenseBox::new(hi, k / 2) else {
        let table = unique_conv_table(&Cells::new(grid), k)?;
        return Ok(rule_book(&table, k.pow(3), n as Idx));
    };
    let none = n as Idx;
    let base: Vec<usize> = grid.iter().map(|&g| bx.at(g)).collect();
    with_scratch(|scratch| {
        let grid = filled(&mut scratch.upper, bx.cells, none);
        for (j, &b) in base.iter().enumerate() {
            if grid[b] != none {
                return Err(Ptv3Error::Internal(format!(
                    "pooled stage: points {} and {j} share a cell (cells must be unique after \
                     pooling)",
                    grid[b]
                )));
            }
            grid[b] = j as Idx;
        }
        let grid = &scratch.upper[..];
        Ok(bx.rules(k, grid, grid, &base, None, none))
    })
}

/// The rule book of a dense conv table (docs/policy.md §2.7), for clouds too wide for the dense
/// box: for each tap t except the centre, the pairs (table[i, t], i) with table[i, t] != none,
/// i ascending. The graph multiplies each run by its tap's weight and scatter-adds, skipping the
/// empty taps a dense gather would multiply.
pub(super) fn rule_book(table: &[Idx], k3: usize, none: Idx) -> RuleBook {
    let centre = (k3 - 1) / 2;
    let mut off = vec![0 as Idx; k3 + 1];
    let (mut input, mut output) = (Vec::new(), Vec::new());
    for t in 0..k3 {
        for (i, row) in table.chunks_exact(k3).enumerate() {
            if t != centre && row[t] != none {
                input.push(row[t]);
                output.push(i as Idx);
            }
        }
        off[t + 1] = input.len() as Idx;
    }
    RuleBook { input, output, off }
}
