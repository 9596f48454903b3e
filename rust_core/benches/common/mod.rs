//! Random MatMulNBits weights for the int4 benches (q4_matmul.rs, decode_layer.rs).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tools, not library code: a failed setup may panic

use gondola_core::int4::q4_matmul::{Q4Weights, BLOCK};

/// One [K, N] 4-bit weight in MatMulNBits' layout: seeded nibbles, one scale for every block.
pub struct Weight {
    pub packed: Vec<u8>,
    pub scales: Vec<f32>,
    pub n: usize,
    pub k: usize,
}

impl Weight {
    pub fn new(k: usize, n: usize, seed: u64, scale: f32) -> Self {
        let blocks = k.div_ceil(BLOCK);
        let mut s = seed;
        let packed = (0..n * blocks * BLOCK / 2)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 56) as u8
            })
            .collect();
        Self {
            packed,
            scales: vec![scale; n * blocks],
            n,
            k,
        }
    }

    pub fn view(&self) -> Q4Weights<'_> {
        Q4Weights::new(&self.packed, &self.scales, self.n, self.k).expect("weight")
    }

    pub fn bytes(&self) -> usize {
        self.packed.len() + 4 * self.scales.len()
    }
}
