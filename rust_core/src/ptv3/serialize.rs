//! Serialisation: the four space-filling-curve orders of PTv3 (z, z-trans, hilbert,
//! hilbert-trans), the int64 code of a grid cell in each, and the stable argsort that turns codes
//! into a stage's serialized order. Attention patches and pooling clusters are runs along this
//! order, so its bit-exactness with PTv3 is what makes the policy graph match.

use super::error::{Ptv3Error, Result};
use super::{Idx, NUM_ORDERS};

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
            _ => Err(Ptv3Error::BadOrder { stage, value }),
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
pub(super) fn all_codes(g: [i32; 3], depth: u32) -> [i64; NUM_ORDERS] {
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

pub(super) fn bit_length(v: i64) -> u32 {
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
pub(super) fn stable_argsort(keys: &[i64]) -> Vec<Idx> {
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
