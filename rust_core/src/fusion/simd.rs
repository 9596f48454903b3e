//! Runtime CPU dispatch for the fusion pixel pass: the same source (`views::Views::scan`) compiled
//! for AVX-512F, AVX2 or the baseline target, chosen once per call. The arithmetic is IEEE float64 without FMA on every
//! path (Rust never contracts `a * b + c`), so every path gives the same bits; `set_portable_only`
//! forces the baseline path so tests can compare the paths on any CPU.

use std::sync::atomic::{AtomicBool, Ordering};

static PORTABLE_ONLY: AtomicBool = AtomicBool::new(false);

/// Run only the baseline (portable) fusion pass (`true`) or the widest the CPU has (`false`, the
/// default), from the next call on.
pub fn set_portable_only(on: bool) {
    PORTABLE_ONLY.store(on, Ordering::Relaxed);
}

/// Whether only the portable fusion pass runs (see `set_portable_only`).
pub fn portable_only() -> bool {
    PORTABLE_ONLY.load(Ordering::Relaxed)
}

/// The instruction set the fusion pass is compiled for on this call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Portable,
    Avx2,
    Avx512,
}

impl Isa {
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512f",
        }
    }
}

/// Whether this CPU can run the `isa` path.
#[inline]
pub fn has(isa: Isa) -> bool {
    match isa {
        Isa::Portable => true,
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => std::arch::is_x86_feature_detected!("avx2"),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
        #[cfg(not(target_arch = "x86_64"))]
        _ => false,
    }
}

/// The widest path this CPU runs, unless `set_portable_only(true)`.
pub fn isa() -> Isa {
    if portable_only() {
        return Isa::Portable;
    }
    [Isa::Avx512, Isa::Avx2]
        .into_iter()
        .find(|i| has(*i))
        .unwrap_or(Isa::Portable)
}
