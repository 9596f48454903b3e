//! What the proptest harnesses of the pure-Rust core share (fuzz_fusion.rs, fuzz_int4.rs): the
//! deterministic runner, the hostile values, a tally of outcomes and the JSON row that
//! `scripts/reliability_table.py` reads. Each case is a valid call with a random share of its
//! arguments made hostile; array contents come from a small seeded generator (`Fill`) so that the
//! cases stay cheap, and proptest picks the seed, the sizes and what is hostile.

#![allow(dead_code)] // each harness uses its own subset
#![allow(clippy::unwrap_used)] // test code: a failed write fails the harness

use std::cell::RefCell;
use std::collections::BTreeMap;

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};

/// A runner with proptest's ChaCha RNG from a fixed seed: the same command gives the same cases.
/// `PROPTEST_CASES` sets the case count (default 256).
pub fn runner() -> TestRunner {
    let config = Config {
        failure_persistence: None,
        rng_algorithm: RngAlgorithm::ChaCha,
        ..Config::default()
    };
    let rng = TestRng::deterministic_rng(config.rng_algorithm);
    TestRunner::new_with_rng(config, rng)
}

/// Floats no valid call has.
pub const HOSTILE_F64: [f64; 14] = [
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    1e30,
    -1e30,
    1e-30,
    -1e-30,
    0.0,
    -0.0,
    f64::MAX,
    f64::MIN_POSITIVE,
    5e-324,
    1e300,
    -1e300,
];

pub const HOSTILE_F32: [f32; 12] = [
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    1e30,
    -1e30,
    1e-30,
    -1e-30,
    0.0,
    -0.0,
    f32::MAX,
    f32::MIN_POSITIVE,
    1e-45,
];

/// Sizes whose products wrap or that no buffer here has.
pub const HUGE_SIZES: [usize; 10] = [
    1 << 31,
    1 << 32,
    (1 << 32) + 1,
    1 << 40,
    1 << 62,
    1 << 63,
    (1 << 63) + 1,
    usize::MAX / 3 + 1,
    usize::MAX - 1,
    usize::MAX,
];

/// A scalar: mostly from `valid`, at times a hostile constant or any f64 bit pattern.
pub fn real(valid: std::ops::Range<f64>) -> BoxedStrategy<f64> {
    real_w(valid, 10)
}

/// `real` with the valid range at weight `w` (hostile values at 3).
pub fn real_w(valid: std::ops::Range<f64>, w: u32) -> BoxedStrategy<f64> {
    prop_oneof![
        w => valid,
        2 => prop::sample::select(HOSTILE_F64.to_vec()),
        1 => any::<f64>(),
    ]
    .boxed()
}

/// A size: mostly from `valid`, at times 0 or huge.
pub fn size(valid: std::ops::Range<usize>) -> BoxedStrategy<usize> {
    size_w(valid, 12)
}

/// `size` with the valid range at weight `w` (0 and huge at 2).
pub fn size_w(valid: std::ops::Range<usize>, w: u32) -> BoxedStrategy<usize> {
    prop_oneof![
        w => valid,
        1 => Just(0usize),
        1 => prop::sample::select(HUGE_SIZES.to_vec()),
    ]
    .boxed()
}

/// A length change: mostly none, at times a few values short or long.
pub fn len_off() -> BoxedStrategy<isize> {
    len_off_w(12)
}

/// `len_off` with no change at weight `w` (a change at 1).
pub fn len_off_w(w: u32) -> BoxedStrategy<isize> {
    prop_oneof![w => Just(0isize), 1 => -3isize..=3].boxed()
}

/// Hostile entries for an array: (position, which hostile value); mostly none.
pub fn poison() -> BoxedStrategy<Vec<(usize, usize)>> {
    poison_w(3)
}

/// `poison` with no hostile entries at weight `w` (some at 1).
pub fn poison_w(w: u32) -> BoxedStrategy<Vec<(usize, usize)>> {
    prop_oneof![
        w => Just(vec![]),
        1 => prop::collection::vec((any::<usize>(), any::<usize>()), 1..4),
    ]
    .boxed()
}

/// The length an array of `n` (None: the shape's size wraps or is huge) gets: `n + off`, or a
/// short random length where no buffer of the shape can exist.
pub fn length(n: Option<usize>, off: isize, fill: &mut Fill, cap: usize) -> usize {
    match n {
        Some(n) if n <= cap => n.saturating_add_signed(off),
        _ => fill.below(9),
    }
}

/// `a * b * ...`, None when it wraps.
pub fn product(sizes: &[usize]) -> Option<usize> {
    sizes.iter().try_fold(1usize, |p, s| p.checked_mul(*s))
}

/// Array contents from the crate's SplitMix64 (proptest picks the seed).
pub struct Fill(gondola_core::fusion::sample::SplitMix64);

impl Fill {
    pub fn new(seed: u64) -> Self {
        Fill(gondola_core::fusion::sample::SplitMix64::new(seed))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn f64_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }

    pub fn byte(&mut self) -> u8 {
        self.next_u64() as u8
    }

    pub fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.byte()).collect()
    }

    pub fn f64s(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f64> {
        (0..n).map(|_| self.f64_in(lo, hi)).collect()
    }

    pub fn f32s(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f32> {
        (0..n).map(|_| self.f64_in(lo, hi) as f32).collect()
    }

    pub fn pick<T: Copy>(&mut self, from: &[T]) -> T {
        from[self.below(from.len())]
    }

    /// A random rotation (unit quaternion) and a translation in `[-t, t]^3`, row-major 4x4.
    pub fn rigid(&mut self, t: f64) -> [f64; 16] {
        let mut q = [0.0f64; 4];
        let mut norm = 0.0;
        while norm < 1e-3 {
            q = [
                self.f64_in(-1.0, 1.0),
                self.f64_in(-1.0, 1.0),
                self.f64_in(-1.0, 1.0),
                self.f64_in(-1.0, 1.0),
            ];
            norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        }
        let [w, x, y, z] = q.map(|v| v / norm);
        let tr = [self.f64_in(-t, t), self.f64_in(-t, t), self.f64_in(-t, t)];
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
            tr[0],
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
            tr[1],
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
            tr[2],
            0.0,
            0.0,
            0.0,
            1.0,
        ]
    }
}

/// Floats with a table of hostile values.
pub trait Hostile: Copy + 'static {
    const TABLE: &'static [Self];
}

impl Hostile for f64 {
    const TABLE: &'static [f64] = &HOSTILE_F64;
}

impl Hostile for f32 {
    const TABLE: &'static [f32] = &HOSTILE_F32;
}

/// Puts the hostile values `poison` names into `v`.
pub fn poison_values<T: Hostile>(v: &mut [T], poison: &[(usize, usize)]) {
    if v.is_empty() {
        return;
    }
    let n = v.len();
    for &(i, h) in poison {
        v[i % n] = T::TABLE[h % T::TABLE.len()];
    }
}

/// How a 4x4 pose argument is spoiled (or not).
#[derive(Debug, Clone, Copy)]
pub enum PoseFault {
    None,
    /// One entry NaN, inf or huge.
    Entry(usize, usize),
    /// The rotation scaled by 2.
    Scaled,
    /// A reflection (det -1).
    Mirrored,
    /// The last row not [0 0 0 1].
    LastRow,
    /// All zeros.
    Zero,
}

pub fn pose_fault() -> BoxedStrategy<PoseFault> {
    pose_fault_w(30)
}

/// `pose_fault` with no fault at weight `w` (a fault at 6).
pub fn pose_fault_w(w: u32) -> BoxedStrategy<PoseFault> {
    prop_oneof![
        w => Just(PoseFault::None),
        2 => (0usize..16, any::<usize>()).prop_map(|(i, h)| PoseFault::Entry(i, h)),
        1 => Just(PoseFault::Scaled),
        1 => Just(PoseFault::Mirrored),
        1 => Just(PoseFault::LastRow),
        1 => Just(PoseFault::Zero),
    ]
    .boxed()
}

pub fn spoil_pose(p: &mut [f64], fault: PoseFault) {
    if p.len() < 16 {
        return;
    }
    match fault {
        PoseFault::None => {}
        PoseFault::Entry(i, h) => p[i] = HOSTILE_F64[h % HOSTILE_F64.len()],
        PoseFault::Scaled => {
            for r in 0..3 {
                for c in 0..3 {
                    p[4 * r + c] *= 2.0;
                }
            }
        }
        PoseFault::Mirrored => {
            for r in 0..3 {
                p[4 * r] = -p[4 * r];
            }
        }
        PoseFault::LastRow => p[14] = 0.5,
        PoseFault::Zero => p[..16].fill(0.0),
    }
}

/// Outcomes by name, in the order of their names.
#[derive(Default)]
pub struct Tally(RefCell<BTreeMap<String, usize>>);

impl Tally {
    pub fn add(&self, what: &str) {
        *self.0.borrow_mut().entry(what.to_string()).or_default() += 1;
    }

    pub fn total(&self) -> usize {
        self.0.borrow().values().sum()
    }

    /// "Err A 12, Ok 3, no panic": errors first, then the Ok kinds.
    pub fn outcome(&self) -> String {
        let m = self.0.borrow();
        let (oks, errs): (Vec<_>, Vec<_>) = m.iter().partition(|(k, _)| k.starts_with("Ok"));
        let mut parts: Vec<String> = errs.iter().map(|(k, v)| format!("{k} {v}")).collect();
        if oks.is_empty() {
            parts.push("Ok 0".into());
        }
        parts.extend(oks.iter().map(|(k, v)| format!("{k} {v}")));
        format!("{}, no panic", parts.join(", "))
    }
}

/// The variant name of an error's Debug form: `Input { .. }` gives "Input".
pub fn variant(debug: &str) -> &str {
    debug
        .split(|c: char| !c.is_alphanumeric() && c != '_')
        .next()
        .unwrap_or(debug)
}

/// With GONDOLA_RELIABILITY_DIR set, writes `<row>.json` there (docs/reliability.md's table).
pub fn write_row(row: &str, tried: &str, tally: &Tally) {
    let Ok(dir) = std::env::var("GONDOLA_RELIABILITY_DIR") else {
        return;
    };
    std::fs::create_dir_all(&dir).unwrap();
    let esc = |s: &str| s.replace('\\', "\\\\").replace('"', "\\\"");
    let json = format!(
        "{{\"row\": \"{row}\", \"cases\": {}, \"failures\": 0, \"tried\": \"{}\", \"outcome\": \"{}\"}}\n",
        tally.total(),
        esc(tried),
        esc(&tally.outcome())
    );
    std::fs::write(format!("{dir}/{row}.json"), json).unwrap();
}
