//! PointTransformerV3 index computation for the ONNX motion policy (docs/policy.md §2).
//!
//! Everything irregular in PTv3 happens here, so the `policy` graph is only gathers, matmuls,
//! attention and reductions: the voxel grid, the serialisation codes (z, z-trans, hilbert,
//! hilbert-trans), the per-stage serialized order, grid pooling (clusters and the unpooling
//! inverse), submanifold sparse-conv neighbour tables with spconv's repeated-voxel semantics, and
//! the attention patches. The numpy reference `tests/ptv3_index_reference.py` implements the same
//! definitions; the Python tests compare the two bit for bit.

use thiserror::Error;

/// Largest serialisation depth (bits per coordinate): PTv3 packs 3 x 16 bits in an int64 code.
pub const MAX_DEPTH: u32 = 16;
/// Number of serialisation orders.
pub const NUM_ORDERS: usize = 4;

/// Element type of every index table: the graph takes int32 (half the bytes of int64 to write and
/// gather; `TooMany` keeps every row number below i32::MAX).
pub type Idx = i32;

#[derive(Debug, Error, PartialEq)]
pub enum Ptv3IndexError {
    #[error("coord: expected at least one point, got 0")]
    Empty,
    #[error("coord: expected (N,3) values, got a buffer of {0} floats")]
    BadLength(usize),
    #[error("coord[{point}, {axis}]: must be finite, got {value}")]
    NonFinite {
        point: usize,
        axis: usize,
        value: f32,
    },
    #[error("coord: at most {max} points, got {got}")]
    TooMany { got: usize, max: usize },
    #[error("grid_size: must be finite and > 0, got {0}")]
    GridSize(f32),
    #[error("orders: expected one order per stage ({stages} stages, from patch_size), got {got}")]
    OrderCount { stages: usize, got: usize },
    #[error("orders: expected at least one stage, got none")]
    NoStages,
    #[error("orders[{stage}]: must be 0 (z), 1 (z-trans), 2 (hilbert) or 3 (hilbert-trans), got {value}")]
    BadOrder { stage: usize, value: i64 },
    #[error("patch_size[{stage}]: must be >= 1, got 0")]
    PatchSize { stage: usize },
    #[error("{arg}: kernel size must be odd and in 1..=7, got {value}")]
    Kernel { arg: &'static str, value: usize },
    #[error(
        "coord: the cloud spans {cells} grid cells of {grid_size} m on one axis; serialisation \
         depth {depth} exceeds {MAX_DEPTH} bits"
    )]
    TooDeep {
        cells: i64,
        grid_size: f32,
        depth: u32,
    },
    #[error("internal ptv3 index error: {0}")]
    Internal(String),
}

pub type Result<T> = std::result::Result<T, Ptv3IndexError>;

/// Serialisation order, numbered as PTv3's default `order` list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    Z = 0,
    ZTrans = 1,
    Hilbert = 2,
    HilbertTrans = 3,
}

impl Order {
    pub const ALL: [Order; NUM_ORDERS] =
        [Order::Z, Order::ZTrans, Order::Hilbert, Order::HilbertTrans];

    pub fn from_index(stage: usize, value: i64) -> Result<Order> {
        match value {
            0 => Ok(Order::Z),
            1 => Ok(Order::ZTrans),
            2 => Ok(Order::Hilbert),
            3 => Ok(Order::HilbertTrans),
            _ => Err(Ptv3IndexError::BadOrder { stage, value }),
        }
    }

    /// The code of one grid cell in this order at `depth` bits per coordinate.
    pub fn encode(self, g: [u32; 3], depth: u32) -> i64 {
        match self {
            Order::Z => z_order_code(g, depth),
            Order::ZTrans => z_order_code([g[1], g[0], g[2]], depth),
            Order::Hilbert => hilbert_code(g, depth),
            Order::HilbertTrans => hilbert_code([g[1], g[0], g[2]], depth),
        }
    }
}

/// Parameters of the index computation (the model config's values).
#[derive(Debug, Clone, PartialEq)]
pub struct Ptv3Params {
    /// `voxel_size` of the model (0.01 m), applied in float32 as the original does.
    pub grid_size: f32,
    /// Attention patch size per stage (`enc_patch_size`); its length is the number of stages.
    pub patch_size: Vec<usize>,
    /// Stem sparse-conv kernel (5).
    pub stem_kernel: usize,
    /// Block (cpe) sparse-conv kernel (3).
    pub kernel: usize,
}

impl Default for Ptv3Params {
    fn default() -> Self {
        Ptv3Params {
            grid_size: 0.01,
            patch_size: vec![128; 5],
            stem_kernel: 5,
            kernel: 3,
        }
    }
}

/// The tables of one stage. Row-major flat vectors; widths are given alongside.
#[derive(Debug, Clone, PartialEq)]
pub struct Stage {
    /// Points at this stage (N_s).
    pub n: usize,
    /// Serialisation depth D_s.
    pub depth: u32,
    /// Grid coordinates G_s, (n, 3).
    pub grid: Vec<[i32; 3]>,
    /// Codes of the 4 orders, `codes[o][i]`.
    pub codes: [Vec<i64>; NUM_ORDERS],
    /// The order this stage attends in (o_s).
    pub order_used: Order,
    /// σ: stable argsort of `codes[order_used]`.
    pub order: Vec<Idx>,
    /// Attention patches (num_patches, patch), flat.
    pub attn: Vec<Idx>,
    pub patch: usize,
    pub num_patches: usize,
    /// rank = inverse of σ, (n,).
    pub attn_inv: Vec<Idx>,
    /// The block conv (kernel³ taps) as a rule book (docs/policy.md §2.7).
    pub rules: RuleBook,
    /// The conv's "no neighbour" row (n + voxels at stage 0, n above).
    pub conv_none: Idx,
    /// Pooling members (n, pool_width), flat; empty at stage 0.
    pub pool: Vec<Idx>,
    pub pool_width: usize,
    /// Cluster of each previous-stage point, (n_{s-1},); empty at stage 0.
    pub unpool: Vec<Idx>,
}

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

/// All index tensors of one forward.
#[derive(Debug, Clone, PartialEq)]
pub struct Ptv3Index {
    pub stages: Vec<Stage>,
    /// Stem conv table (n, stem_kernel³), flat, into rows `[x; voxel sums; 0]`.
    pub stem: Vec<Idx>,
    /// Stage-0 voxel members (num_voxels, vox_width), flat, padded with n.
    pub vox_members: Vec<Idx>,
    pub num_voxels: usize,
    pub vox_width: usize,
}

// -------------------------------------------------------------------------------------------
// codes

/// The low 21 bits of v spread to every third bit (bit i -> bit 3i).
#[inline]
fn spread3(v: u32) -> u64 {
    let mut x = u64::from(v) & 0x1f_ffff;
    x = (x | x << 32) & 0x001f_0000_0000_ffff;
    x = (x | x << 16) & 0x001f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

#[inline]
fn depth_mask(depth: u32) -> u32 {
    if depth >= 32 {
        u32::MAX
    } else {
        (1u32 << depth) - 1
    }
}

/// Bit i of x → bit 3i+2, of y → 3i+1, of z → 3i (bits at and above `depth` ignored).
pub fn z_order_code(g: [u32; 3], depth: u32) -> i64 {
    let mask = depth_mask(depth);
    ((spread3(g[0] & mask) << 2) | (spread3(g[1] & mask) << 1) | spread3(g[2] & mask)) as i64
}

/// The axis permutations Skilling's transform can leave the lower bits in.
const PERMS: [[usize; 3]; 6] = [
    [0, 1, 2],
    [0, 2, 1],
    [1, 0, 2],
    [1, 2, 0],
    [2, 0, 1],
    [2, 1, 0],
];

const fn perm_index(p: [usize; 3]) -> usize {
    let mut i = 0;
    while i < PERMS.len() {
        if PERMS[i][0] == p[0] && PERMS[i][1] == p[1] && PERMS[i][2] == p[2] {
            return i;
        }
        i += 1;
    }
    0
}

/// Skilling's transform (docs/policy.md §2.2) as a state machine. The operations at bit level q
/// only touch the bits below q, and each is a flip of X[0] or a swap of X[0] with X[d], so what has
/// been done to the remaining bits is an axis permutation with per-axis flips (state = perm · 8 +
/// flips, X'[d] = X[perm[d]] ^ flip[d]). `HILBERT_STEP[state · 8 + raw]`, `raw` the level's (x, y,
/// z) bits, is (next state << 3) | the level's Gray triple. Built at compile time by running the
/// transform's operations on the state.
const HILBERT_STEP: [u16; 48 * 8] = hilbert_step_table();

const fn hilbert_step_table() -> [u16; 48 * 8] {
    let mut table = [0u16; 48 * 8];
    let mut state = 0;
    while state < 48 {
        let mut raw = 0;
        while raw < 8 {
            let mut perm = PERMS[state / 8];
            let mut flip = [(state >> 2) & 1, (state >> 1) & 1, state & 1];
            let bits = [(raw >> 2) & 1, (raw >> 1) & 1, raw & 1];
            let b = [
                bits[perm[0]] ^ flip[0],
                bits[perm[1]] ^ flip[1],
                bits[perm[2]] ^ flip[2],
            ];
            let gray = (b[0] << 2) | (b[1] << 1) | b[2];
            let mut d = 0;
            while d < 3 {
                if b[d] == 1 {
                    flip[0] ^= 1; // X[0] ^= low
                } else if d != 0 {
                    // swap the low bits of X[0] and X[d]
                    let (p, f) = (perm[0], flip[0]);
                    perm[0] = perm[d];
                    flip[0] = flip[d];
                    perm[d] = p;
                    flip[d] = f;
                }
                d += 1;
            }
            let next = perm_index(perm) * 8 + ((flip[0] << 2) | (flip[1] << 1) | flip[2]);
            table[state * 8 + raw] = ((next << 3) | gray) as u16;
            raw += 1;
        }
        state += 1;
    }
    table
}

/// Two levels per lookup: `HILBERT_STEP2[state · 64 + raw]`, `raw` the (x, y, z) bits of the
/// higher level then the lower one, is (next state << 6) | the two Gray triples. 64 state rows
/// (48 used), so a masked state indexes it without a bounds check.
const HILBERT_STEP2: [u16; 64 * 64] = hilbert_step2_table();

const fn hilbert_step2_table() -> [u16; 64 * 64] {
    let mut table = [0u16; 64 * 64];
    let mut state = 0;
    while state < 48 {
        let mut raw = 0;
        while raw < 64 {
            let hi = HILBERT_STEP[state * 8 + (raw >> 3)] as usize;
            let lo = HILBERT_STEP[(hi >> 3) * 8 + (raw & 7)] as usize;
            table[state * 64 + raw] = (((lo >> 3) << 6) | ((hi & 7) << 3) | (lo & 7)) as u16;
            raw += 1;
        }
        state += 1;
    }
    table
}

/// The Hilbert code from the cell's z-order code: bits 3l..3l+2 of the z code are the cell's
/// (x, y, z) bits at level l, which is what each step of the state machine reads.
#[inline]
fn hilbert_from_z(z: u64, depth: u32) -> i64 {
    let mut level = depth;
    let mut state = 0usize;
    let mut h: u64 = 0;
    if level % 2 == 1 {
        level -= 1;
        let step = HILBERT_STEP[((z >> (3 * level)) & 7) as usize];
        h = u64::from(step & 7);
        state = usize::from(step >> 3);
    }
    while level > 0 {
        level -= 2;
        let step = HILBERT_STEP2[(state & 63) * 64 + ((z >> (3 * level)) & 63) as usize];
        h = (h << 6) | u64::from(step & 63);
        state = usize::from(step >> 6);
    }
    // Gray code -> binary: prefix XOR from the top bit.
    let mut shift = 1;
    while shift < 64 {
        h ^= h >> shift;
        shift <<= 1;
    }
    h as i64
}

/// Skilling's Hilbert index of a cell, as PTv3's `hilbert.encode` computes it (docs/policy.md §2.2).
pub fn hilbert_code(g: [u32; 3], depth: u32) -> i64 {
    hilbert_from_z(z_order_code(g, depth) as u64, depth)
}

/// The four codes of a cell (in `Order::ALL` order), computed together.
#[inline]
fn all_codes(g: [i32; 3], depth: u32) -> [i64; NUM_ORDERS] {
    let mask = depth_mask(depth);
    let [x, y, z] = g.map(|v| spread3(v as u32 & mask));
    let (zo, zt) = ((x << 2) | (y << 1) | z, (y << 2) | (x << 1) | z);
    [
        zo as i64,
        zt as i64,
        hilbert_from_z(zo, depth),
        hilbert_from_z(zt, depth),
    ]
}

fn bit_length(v: i64) -> u32 {
    if v <= 0 {
        0
    } else {
        64 - (v as u64).leading_zeros()
    }
}

/// (key, index) pairs sorted: a stable argsort (ties keep index order). The pairs are unique, so
/// the faster unstable sort gives the same, deterministic, result.
fn sorted_pairs(keys: &[i64]) -> Vec<(i64, u32)> {
    let mut pairs: Vec<(i64, u32)> = keys
        .iter()
        .enumerate()
        .map(|(i, &k)| (k, i as u32))
        .collect();
    pairs.sort_unstable();
    pairs
}

/// Below this many keys the comparison sort beats the radix passes' histograms.
const RADIX_MIN: usize = 256;
const DIGIT: u32 = 11;

/// Stable argsort of codes (non-negative): LSD radix sort on 11-bit digits, only as many passes
/// as the largest key has digits; a comparison sort of (key, index) pairs for short inputs. Both
/// order ties by index.
fn stable_argsort(keys: &[i64]) -> Vec<Idx> {
    let n = keys.len();
    let max = keys.iter().copied().max().unwrap_or(0);
    if n < RADIX_MIN || keys.iter().any(|&k| k < 0) {
        return sorted_pairs(keys)
            .into_iter()
            .map(|(_, i)| i as Idx)
            .collect();
    }
    let passes = bit_length(max).div_ceil(DIGIT) as usize;
    let radix = 1usize << DIGIT;
    let digit = |key: u64, p: usize| ((key >> (p as u32 * DIGIT)) as usize) & (radix - 1);
    let mut hist = vec![0u32; passes * radix];
    for &k in keys {
        for p in 0..passes {
            hist[p * radix + digit(k as u64, p)] += 1;
        }
    }
    let mut key: Vec<u64> = keys.iter().map(|&k| k as u64).collect();
    let mut idx: Vec<u32> = (0..n as u32).collect();
    let mut key2 = vec![0u64; n];
    let mut idx2 = vec![0u32; n];
    for p in 0..passes {
        let h = &mut hist[p * radix..(p + 1) * radix];
        let mut acc = 0u32;
        for c in h.iter_mut() {
            let count = *c;
            *c = acc;
            acc += count;
        }
        for (&k, &i) in key.iter().zip(&idx) {
            let slot = &mut h[digit(k, p)];
            key2[*slot as usize] = k;
            idx2[*slot as usize] = i;
            *slot += 1;
        }
        std::mem::swap(&mut key, &mut key2);
        std::mem::swap(&mut idx, &mut idx2);
    }
    idx.into_iter().map(|i| i as Idx).collect()
}

// -------------------------------------------------------------------------------------------
// attention patches

fn attention_tables(order: &[Idx], patch_max: usize) -> (Vec<Idx>, usize, usize, Vec<Idx>) {
    let n = order.len();
    let mut inv = vec![0 as Idx; n];
    for (j, &p) in order.iter().enumerate() {
        inv[p as usize] = j as Idx;
    }
    if n <= patch_max {
        return (order.to_vec(), n, 1, inv);
    }
    let k = patch_max;
    let p = n.div_ceil(k);
    let mut attn = Vec::with_capacity(p * k);
    for j in 0..p * k {
        attn.push(if j < n { order[j] } else { order[j - k] });
    }
    (attn, k, p, inv)
}

// -------------------------------------------------------------------------------------------
// voxels and neighbour tables

/// Cells are shifted by this much before packing, so `key(g + d) = key(g) + delta(d)` for every
/// kernel displacement |d| <= PAD without a borrow between fields.
const PAD: i64 = 4;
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
struct Cells {
    /// Packed keys of the cells, ascending.
    keys: Vec<u64>,
    /// `first[c]`: lowest point index in cell c.
    first: Vec<u32>,
    /// Points of cell c: `members[start[c]..start[c+1]]`, ascending.
    start: Vec<u32>,
    members: Vec<u32>,
    /// Cell of each point.
    cell_of: Vec<u32>,
}

impl Cells {
    fn new(grid: &[[i32; 3]]) -> Cells {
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
    fn taps(&self, k: usize, sorted: bool) -> Vec<u32> {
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
fn unique_conv_table(cells: &Cells, k: usize) -> Result<Vec<Idx>> {
    let n = cells.cell_of.len();
    if cells.len() != n {
        return Err(Ptv3IndexError::Internal(format!(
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
fn voxel_members(cells: &Cells, n: usize) -> (Vec<u32>, Vec<Idx>, usize) {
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
fn repeated_conv_table(cells: &Cells, vox_of_cell: &[u32], k: usize) -> Vec<Idx> {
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
fn filled(v: &mut Vec<Idx>, len: usize, value: Idx) -> &mut [Idx] {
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
            _ => Err(Ptv3IndexError::Internal(format!(
                "dense table for kernel {k}"
            ))),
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
struct Stage0Tables {
    stem: Vec<Idx>,
    rules: RuleBook,
    vox_members: Vec<Idx>,
    num_voxels: usize,
    vox_width: usize,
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
fn stage0_dense(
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
fn stage0_sorted(grid0: &[[i32; 3]], params: &Ptv3Params) -> Stage0Tables {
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
fn pooled_rules(grid: &[[i32; 3]], k: usize) -> Result<RuleBook> {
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
                return Err(Ptv3IndexError::Internal(format!(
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

// -------------------------------------------------------------------------------------------

fn check_kernel(arg: &'static str, k: usize) -> Result<()> {
    if k % 2 == 1 && k <= 7 {
        Ok(())
    } else {
        Err(Ptv3IndexError::Kernel { arg, value: k })
    }
}

/// The stage-0 grid `trunc((coord - min) / grid_size)` in float32, and its largest cell
/// coordinate (as i64, taken before the cast to i32, so the depth check sees overflowing clouds).
fn grid_cells(coord: &[f32], grid_size: f32) -> Result<(Vec<[i32; 3]>, i64)> {
    if !coord.len().is_multiple_of(3) {
        return Err(Ptv3IndexError::BadLength(coord.len()));
    }
    if !(grid_size.is_finite() && grid_size > 0.0) {
        return Err(Ptv3IndexError::GridSize(grid_size));
    }
    let mut min = [f32::INFINITY; 3];
    let mut finite = true;
    for p in coord.chunks_exact(3) {
        for a in 0..3 {
            finite &= p[a].is_finite();
            min[a] = min[a].min(p[a]);
        }
    }
    if !finite {
        for (i, p) in coord.chunks_exact(3).enumerate() {
            if let Some((a, &value)) = p.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(Ptv3IndexError::NonFinite {
                    point: i,
                    axis: a,
                    value,
                });
            }
        }
    }
    let mut top = 0.0f32;
    let cells: Vec<[i32; 3]> = coord
        .chunks_exact(3)
        .map(|p| {
            // `as` truncates toward zero (the values are >= 0): no libm `truncf` call
            let f = |a: usize| (p[a] - min[a]) / grid_size;
            let g = [f(0), f(1), f(2)];
            top = top.max(g[0]).max(g[1]).max(g[2]);
            g.map(|v| v as i32)
        })
        .collect();
    // `as` is monotone, so the largest cell is the cast of the largest value
    Ok((cells, top as i64))
}

/// The stage-0 grid: `trunc((coord - min) / grid_size)` in float32.
pub fn grid_coords(coord: &[f32], grid_size: f32) -> Result<Vec<[i64; 3]>> {
    let (cells, _) = grid_cells(coord, grid_size)?;
    Ok(cells.iter().map(|g| g.map(i64::from)).collect())
}

/// All index tensors for one cloud (`coord` = the centred xyz, (N,3) flat) and the chosen orders.
pub fn ptv3_indices(coord: &[f32], orders: &[Order], params: &Ptv3Params) -> Result<Ptv3Index> {
    let stages = params.patch_size.len();
    if stages == 0 {
        return Err(Ptv3IndexError::NoStages);
    }
    if orders.len() != stages {
        return Err(Ptv3IndexError::OrderCount {
            stages,
            got: orders.len(),
        });
    }
    if let Some(s) = params.patch_size.iter().position(|&p| p == 0) {
        return Err(Ptv3IndexError::PatchSize { stage: s });
    }
    check_kernel("stem_kernel", params.stem_kernel)?;
    check_kernel("kernel", params.kernel)?;
    let (grid0, max_cell) = grid_cells(coord, params.grid_size)?;
    let n = grid0.len();
    if n == 0 {
        return Err(Ptv3IndexError::Empty);
    }
    if n > (i32::MAX as usize) / 8 {
        return Err(Ptv3IndexError::TooMany {
            got: n,
            max: (i32::MAX as usize) / 8,
        });
    }
    let depth0 = bit_length(max_cell);
    if depth0 > MAX_DEPTH {
        return Err(Ptv3IndexError::TooDeep {
            cells: max_cell + 1,
            grid_size: params.grid_size,
            depth: depth0,
        });
    }
    let mut hi = [0i32; 3];
    let mut codes0: [Vec<i64>; NUM_ORDERS] = std::array::from_fn(|_| Vec::with_capacity(n));
    for &g in &grid0 {
        for a in 0..3 {
            hi[a] = hi[a].max(g[a]);
        }
        for (o, code) in all_codes(g, depth0).into_iter().enumerate() {
            codes0[o].push(code);
        }
    }

    // Stage 0: voxels, stem and conv tables.
    let order0 = stable_argsort(&codes0[orders[0] as usize]);
    let t0 = match stage0_dense(&grid0, hi, &codes0[orders[0] as usize], &order0, params)? {
        Some(t) => t,
        None => stage0_sorted(&grid0, params),
    };
    let mut out_stages = Vec::with_capacity(stages);
    out_stages.push(finish_stage(
        grid0,
        depth0,
        codes0,
        orders[0],
        order0,
        params.patch_size[0],
        (t0.rules, (n + t0.num_voxels) as Idx),
        Vec::new(),
        0,
        Vec::new(),
    ));

    for (&order, &patch) in orders.iter().zip(&params.patch_size).skip(1) {
        let prev = out_stages
            .last()
            .ok_or_else(|| Ptv3IndexError::Internal("no previous stage".into()))?;
        let p = u32::from(prev.depth >= 1);
        let depth = prev.depth - p;
        let shift = 3 * p;
        // Clusters: the runs of equal shifted codes along the previous stage's serialized order
        // (sorted by that order's code, and shifting keeps it sorted), numbered ascending.
        let key = &prev.codes[prev.order_used as usize];
        let mut unpool = vec![0 as Idx; prev.n];
        let mut sizes: Vec<usize> = Vec::new();
        let mut last = None;
        for &i in &prev.order {
            let c = key[i as usize] >> shift;
            if last != Some(c) {
                last = Some(c);
                sizes.push(0);
            }
            let j = sizes.len() - 1;
            sizes[j] += 1;
            unpool[i as usize] = j as Idx;
        }
        let m = sizes.len();
        let width = sizes.iter().copied().max().unwrap_or(1);
        // Members ascending (filled in index order), padded with the first member.
        let mut pool = vec![0 as Idx; m * width];
        let mut fill = vec![0usize; m];
        for (i, &j) in unpool.iter().enumerate() {
            let j = j as usize;
            pool[j * width + fill[j]] = i as Idx;
            fill[j] += 1;
        }
        for (row, &len) in pool.chunks_exact_mut(width).zip(&fill) {
            let head = row[0];
            row[len..].fill(head);
        }
        let heads: Vec<usize> = pool.iter().step_by(width).map(|&h| h as usize).collect();
        let codes: [Vec<i64>; NUM_ORDERS] =
            std::array::from_fn(|o| heads.iter().map(|&h| prev.codes[o][h] >> shift).collect());
        let grid: Vec<[i32; 3]> = heads
            .iter()
            .map(|&h| prev.grid[h].map(|v| v >> p))
            .collect();
        let sigma = stable_argsort(&codes[order as usize]);
        let rules = pooled_rules(&grid, params.kernel)?;
        let none = grid.len() as Idx;
        out_stages.push(finish_stage(
            grid,
            depth,
            codes,
            order,
            sigma,
            patch,
            (rules, none),
            pool,
            width,
            unpool,
        ));
    }

    Ok(Ptv3Index {
        stages: out_stages,
        stem: t0.stem,
        vox_members: t0.vox_members,
        num_voxels: t0.num_voxels,
        vox_width: t0.vox_width,
    })
}

#[allow(clippy::too_many_arguments)]
fn finish_stage(
    grid: Vec<[i32; 3]>,
    depth: u32,
    codes: [Vec<i64>; NUM_ORDERS],
    order_used: Order,
    order: Vec<Idx>,
    patch_max: usize,
    (rules, conv_none): (RuleBook, Idx),
    pool: Vec<Idx>,
    pool_width: usize,
    unpool: Vec<Idx>,
) -> Stage {
    let (attn, patch, num_patches, attn_inv) = attention_tables(&order, patch_max);
    Stage {
        n: grid.len(),
        depth,
        grid,
        codes,
        order_used,
        order,
        attn,
        patch,
        num_patches,
        attn_inv,
        rules,
        conv_none,
        pool,
        pool_width,
        unpool,
    }
}

/// The rule book of a dense conv table (docs/policy.md §2.7), for clouds too wide for the dense
/// box: for each tap t except the centre, the pairs (table[i, t], i) with table[i, t] != none,
/// i ascending. The graph multiplies each run by its tap's weight and scatter-adds, skipping the
/// empty taps a dense gather would multiply.
fn rule_book(table: &[Idx], k3: usize, none: Idx) -> RuleBook {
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

#[cfg(test)]
mod tests {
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
        assert_eq!(ptv3_indices(&[], &o, &p), Err(Ptv3IndexError::Empty));
        assert_eq!(
            ptv3_indices(&[0.0, 1.0], &o, &p),
            Err(Ptv3IndexError::BadLength(2))
        );
        let nan = ptv3_indices(&[0.0, f32::NAN, 0.0], &o, &p).unwrap_err();
        assert!(matches!(
            nan,
            Ptv3IndexError::NonFinite {
                point: 0,
                axis: 1,
                ..
            }
        ));
        assert_eq!(
            ptv3_indices(&[0.0; 3], &o[..2], &p),
            Err(Ptv3IndexError::OrderCount { stages: 5, got: 2 })
        );
        let far = ptv3_indices(&cloud(&[[0.0; 3], [700.0, 0.0, 0.0]]), &o, &p).unwrap_err();
        assert!(
            matches!(far, Ptv3IndexError::TooDeep { depth: 17, .. }),
            "{far}"
        );
        assert!(far.to_string().contains("exceeds 16 bits"));
        let bad = Ptv3Params {
            kernel: 4,
            ..Ptv3Params::default()
        };
        assert!(matches!(
            ptv3_indices(&[0.0; 3], &o, &bad),
            Err(Ptv3IndexError::Kernel { value: 4, .. })
        ));
        assert!(matches!(
            Order::from_index(3, 7),
            Err(Ptv3IndexError::BadOrder { stage: 3, value: 7 })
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
}

#[cfg(test)]
mod timing {
    use super::*;
    use std::time::Instant;

    /// `cargo test --release -p gondola_core phase_timings -- --ignored --nocapture` with
    /// PTV3_COORD=coord.f32 (raw f32 xyz) prints where the time goes (best of 20 per phase).
    #[test]
    #[ignore]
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
