//! Seeded subsampling (step 7) and the policy's input features (step 8).

use crate::fusion::error::{FusionError, Result};

/// SplitMix64: tiny, fast, and trivially reproducible from Python.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// Sorted indices of `min(n, max_points)` points: all when n fits, else a partial Fisher–Yates draw.
/// The indices are u32: `n` above `u32::MAX` is an error.
pub fn sample_indices(n: usize, max_points: usize, seed: u64) -> Result<Vec<u32>> {
    let Ok(n32) = u32::try_from(n) else {
        return Err(FusionError::input(
            "n",
            format!("at most {} points, got {n}", u32::MAX),
        ));
    };
    if n <= max_points {
        return Ok((0..n32).collect());
    }
    let mut idx = if n > SPARSE_ABOVE && max_points < n / 16 {
        sparse_draw(n, max_points, seed)
    } else {
        let mut idx: Vec<u32> = (0..n32).collect();
        let mut rng = SplitMix64::new(seed);
        for i in 0..max_points {
            let j = i + (rng.next_u64() % (n - i) as u64) as usize;
            idx.swap(i, j);
        }
        idx.truncate(max_points);
        idx
    };
    idx.sort_unstable();
    Ok(idx)
}

/// Above this many points a draw of few of them keeps only the swapped entries.
const SPARSE_ABOVE: usize = 1 << 20;

/// The same partial Fisher–Yates draw as `sample_indices` over a virtual `0..n` that stores only
/// the entries the swaps moved (memory in `max_points`, not `n`): the same indices.
fn sparse_draw(n: usize, max_points: usize, seed: u64) -> Vec<u32> {
    let mut moved: std::collections::HashMap<usize, u32> = std::collections::HashMap::new();
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::with_capacity(max_points);
    for i in 0..max_points {
        let j = i + (rng.next_u64() % (n - i) as u64) as usize;
        let at_j = moved.get(&j).copied().unwrap_or(j as u32);
        let at_i = moved.get(&i).copied().unwrap_or(i as u32);
        moved.insert(j, at_i);
        out.push(at_j);
    }
    out
}

/// `features = [xyz - centroid, z - table_height]` (N,4) and the centroid (zeros when empty).
pub fn policy_features(xyz: &[f32], table_height: f64) -> (Vec<f32>, [f32; 3]) {
    let n = xyz.len() / 3;
    let mut sum = [0.0f64; 3];
    for p in xyz.chunks_exact(3) {
        for a in 0..3 {
            sum[a] += p[a] as f64;
        }
    }
    let centroid = if n == 0 {
        [0.0; 3]
    } else {
        [
            (sum[0] / n as f64) as f32,
            (sum[1] / n as f64) as f32,
            (sum[2] / n as f64) as f32,
        ]
    };
    let mut features = Vec::with_capacity(4 * n);
    for p in xyz.chunks_exact(3) {
        features.extend([
            p[0] - centroid[0],
            p[1] - centroid[1],
            p[2] - centroid[2],
            (p[2] as f64 - table_height) as f32,
        ]);
    }
    (features, centroid)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_reference_values() {
        // First outputs for seed 0 (the published SplitMix64 test vector).
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn sampling_is_deterministic_sorted_unique() {
        let a = sample_indices(10_000, 4096, 7).unwrap();
        assert_eq!(a, sample_indices(10_000, 4096, 7).unwrap());
        assert_ne!(a, sample_indices(10_000, 4096, 8).unwrap());
        assert_eq!(a.len(), 4096);
        assert!(a.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(
            sample_indices(10, 4096, 1).unwrap(),
            (0..10).collect::<Vec<u32>>()
        );
    }

    #[test]
    fn sparse_draw_is_the_dense_draw() {
        for (n, max_points, seed) in [(100usize, 3usize, 1u64), (5000, 40, 9), (1 << 12, 255, 3)] {
            let mut dense: Vec<u32> = (0..n as u32).collect();
            let mut rng = SplitMix64::new(seed);
            for i in 0..max_points {
                let j = i + (rng.next_u64() % (n - i) as u64) as usize;
                dense.swap(i, j);
            }
            dense.truncate(max_points);
            assert_eq!(sparse_draw(n, max_points, seed), dense);
        }
    }

    #[test]
    fn more_points_than_u32_is_an_error() {
        // `n as u32` truncates (1 << 32) + 5 to 5: the draw then indexed past those 5 indices
        assert!(matches!(
            sample_indices((1 << 32) + 5, 10, 0),
            Err(FusionError::Input { .. })
        ));
        let big = sample_indices(u32::MAX as usize, 100, 7).unwrap();
        assert_eq!(big.len(), 100);
        assert!(big.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn features_are_centred_with_height() {
        let (f, c) = policy_features(&[0.0, 0.0, 1.0, 2.0, 0.0, 3.0], 0.5);
        assert_eq!(c, [1.0, 0.0, 2.0]);
        assert_eq!(f, vec![-1.0, 0.0, -1.0, 0.5, 1.0, 0.0, 1.0, 2.5]);
        let (f, c) = policy_features(&[], 0.0);
        assert!(f.is_empty() && c == [0.0; 3]);
    }
}
