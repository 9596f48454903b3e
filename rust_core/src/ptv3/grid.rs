//! The voxel grid of stage 0: `trunc((coord - min) / grid_size)` in float32, as PTv3 computes it,
//! with the checks (finite coordinates, a positive grid size) that name the bad input; and grid
//! pooling between stages: the clusters of one stage's points that become the next stage's points.

use super::error::{Ptv3Error, Result};
use super::index::Stage;
use super::{Idx, NUM_ORDERS};

/// The stage-0 grid `trunc((coord - min) / grid_size)` in float32, and its largest cell
/// coordinate (as i64, taken before the cast to i32, so the depth check sees overflowing clouds).
pub(super) fn grid_cells(coord: &[f32], grid_size: f32) -> Result<(Vec<[i32; 3]>, i64)> {
    if !coord.len().is_multiple_of(3) {
        return Err(Ptv3Error::BadLength(coord.len()));
    }
    if !(grid_size.is_finite() && grid_size > 0.0) {
        return Err(Ptv3Error::GridSize(grid_size));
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
                return Err(Ptv3Error::NonFinite {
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

/// One grid pooling: the next stage's points (one per cluster) and the tables that move
/// features down (`pool`, members per cluster) and back up (`unpool`, cluster per point).
pub(super) struct Pooled {
    pub grid: Vec<[i32; 3]>,
    pub depth: u32,
    pub codes: [Vec<i64>; NUM_ORDERS],
    /// Members of each cluster (m, width), ascending, padded with the first member.
    pub pool: Vec<Idx>,
    pub width: usize,
    /// Cluster of each point of `prev`.
    pub unpool: Vec<Idx>,
}

/// Pools `prev` one level up (a stage at depth 0 stays at depth 0: its clusters are its cells).
pub(super) fn pool(prev: &Stage) -> Pooled {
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
    Pooled {
        grid,
        depth,
        codes,
        pool,
        width,
        unpool,
    }
}
