//! DBSCAN clean-up of the label-2 and label-3 points (step 6) on a uniform grid of cell = eps.

use crate::fusion::error::{FusionError, Result};
use crate::fusion::labels::{LABEL_LOCATION, LABEL_OBJECT, LABEL_OBSTACLE};
use crate::fusion::voxel::KeyMap;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DbscanParams {
    pub eps: f64,
    pub min_points: usize,
    pub keep_ratio: f64,
}

impl DbscanParams {
    pub fn new(eps: f64, min_points: usize, keep_ratio: f64) -> Result<DbscanParams> {
        if !(eps.is_finite() && eps > 0.0) {
            return Err(FusionError::input(
                "dbscan_eps",
                format!("must be finite and > 0 metres, got {eps}"),
            ));
        }
        if min_points == 0 {
            return Err(FusionError::input(
                "dbscan_min_points",
                "must be >= 1, got 0",
            ));
        }
        if !(0.0..=1.0).contains(&keep_ratio) {
            return Err(FusionError::input(
                "dbscan_keep_ratio",
                format!("must be in [0, 1], got {keep_ratio}"),
            ));
        }
        Ok(DbscanParams {
            eps,
            min_points,
            keep_ratio,
        })
    }
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let p = parent[i as usize];
        parent[i as usize] = parent[p as usize];
        i = p;
    }
    i
}

fn cell_of(p: [f64; 3], inv: f64) -> [i64; 3] {
    [
        (p[0] * inv).floor() as i64,
        (p[1] * inv).floor() as i64,
        (p[2] * inv).floor() as i64,
    ]
}

fn pack(c: [i64; 3]) -> u64 {
    // 21 bits per axis, offset so that negative cells pack too; eps-cells of a 1 km scene fit.
    // Wrapping: cells of points far outside that range (eps tiny against the coordinates) only
    // share a key with other far cells, and the distance test sorts them out.
    let o = 1i64 << 20;
    (c[0].wrapping_add(o) as u64 & 0x1F_FFFF)
        | ((c[1].wrapping_add(o) as u64 & 0x1F_FFFF) << 21)
        | ((c[2].wrapping_add(o) as u64 & 0x1F_FFFF) << 42)
}

/// Which of `pts` stay in their label after DBSCAN: `true` for members of kept clusters.
fn kept_members(pts: &[[f64; 3]], params: DbscanParams) -> Vec<bool> {
    let n = pts.len();
    let inv = 1.0 / params.eps;
    let eps2 = params.eps * params.eps;
    let mut cells: KeyMap<Vec<u32>> = KeyMap::default();
    for (i, p) in pts.iter().enumerate() {
        cells
            .entry(pack(cell_of(*p, inv)))
            .or_default()
            .push(i as u32);
    }
    // Neighbour lists (CSR), the point itself included.
    let mut start = Vec::with_capacity(n + 1);
    let mut nbrs: Vec<u32> = Vec::new();
    start.push(0usize);
    for p in pts {
        let c = cell_of(*p, inv);
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let near = [
                        c[0].wrapping_add(dx),
                        c[1].wrapping_add(dy),
                        c[2].wrapping_add(dz),
                    ];
                    if let Some(list) = cells.get(&pack(near)) {
                        for &j in list {
                            let q = pts[j as usize];
                            let (ex, ey, ez) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
                            if ex * ex + ey * ey + ez * ez <= eps2 {
                                nbrs.push(j);
                            }
                        }
                    }
                }
            }
        }
        start.push(nbrs.len());
    }
    let core: Vec<bool> = (0..n)
        .map(|i| start[i + 1] - start[i] >= params.min_points)
        .collect();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    for i in 0..n {
        if !core[i] {
            continue;
        }
        for &j in &nbrs[start[i]..start[i + 1]] {
            if core[j as usize] {
                let (a, b) = (find(&mut parent, i as u32), find(&mut parent, j));
                if a != b {
                    parent[a.max(b) as usize] = a.min(b);
                }
            }
        }
    }
    // Cluster of each point: its own root if core, its lowest-index core neighbour's root if border.
    let mut cluster: Vec<Option<u32>> = vec![None; n];
    for i in 0..n {
        cluster[i] = if core[i] {
            Some(find(&mut parent, i as u32))
        } else {
            nbrs[start[i]..start[i + 1]]
                .iter()
                .filter(|j| core[**j as usize])
                .min()
                .map(|&j| find(&mut parent, j))
        };
    }
    let mut sizes: KeyMap<usize> = KeyMap::default();
    for c in cluster.iter().flatten() {
        *sizes.entry(u64::from(*c)).or_default() += 1;
    }
    let need = params.keep_ratio * n as f64;
    cluster
        .iter()
        .map(|c| c.is_some_and(|c| sizes.get(&u64::from(c)).is_some_and(|s| *s as f64 >= need)))
        .collect()
}

/// Relabels in place: label-2 and label-3 points outside their kept clusters become 0.
pub fn dbscan_clean(xyz: &[f32], label: &mut [u8], params: DbscanParams) -> Result<()> {
    if xyz.len() != 3 * label.len() {
        return Err(FusionError::input(
            "xyz",
            format!(
                "expected (N,3) for N={} labels, got {} values",
                label.len(),
                xyz.len()
            ),
        ));
    }
    for target in [LABEL_OBJECT, LABEL_LOCATION] {
        let idx: Vec<usize> = (0..label.len()).filter(|i| label[*i] == target).collect();
        if idx.is_empty() {
            continue;
        }
        let pts: Vec<[f64; 3]> = idx
            .iter()
            .map(|i| {
                [
                    xyz[3 * i] as f64,
                    xyz[3 * i + 1] as f64,
                    xyz[3 * i + 2] as f64,
                ]
            })
            .collect();
        if let Some(p) = pts.iter().find(|p| p.iter().any(|x| !x.is_finite())) {
            return Err(FusionError::input(
                "xyz",
                format!("points must be finite, found {p:?}"),
            ));
        }
        for (k, keep) in kept_members(&pts, params).into_iter().enumerate() {
            if !keep {
                label[idx[k]] = LABEL_OBSTACLE;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob(c: [f32; 3], n: usize, step: f32) -> Vec<f32> {
        (0..n)
            .flat_map(|i| {
                [
                    c[0] + step * (i % 5) as f32,
                    c[1] + step * (i / 5) as f32,
                    c[2],
                ]
            })
            .collect()
    }

    #[test]
    fn keeps_big_cluster_drops_small_and_noise() {
        let mut xyz = blob([0.0, 0.0, 0.1], 40, 0.01); // big
        xyz.extend(blob([1.0, 0.0, 0.1], 6, 0.01)); // 6 of 47 points: under 30 %
        xyz.extend([5.0, 5.0, 5.0]); // noise
        let n = xyz.len() / 3;
        let mut label = vec![2u8; n];
        dbscan_clean(
            &xyz,
            &mut label,
            DbscanParams::new(0.02, 5, 0.3).expect("params"),
        )
        .expect("ok");
        assert!(label[..40].iter().all(|l| *l == 2));
        assert!(label[40..].iter().all(|l| *l == 0));
    }

    #[test]
    fn labels_are_cleaned_separately_and_others_untouched() {
        let mut xyz = blob([0.0, 0.0, 0.1], 20, 0.01);
        xyz.extend(blob([1.0, 0.0, 0.1], 20, 0.01));
        let mut label = vec![2u8; 20];
        label.extend(vec![3u8; 19]);
        label.push(1);
        dbscan_clean(
            &xyz,
            &mut label,
            DbscanParams::new(0.02, 5, 0.3).expect("params"),
        )
        .expect("ok");
        assert!(label[..20].iter().all(|l| *l == 2));
        assert!(label[20..39].iter().all(|l| *l == 3));
        assert_eq!(label[39], 1);
    }

    #[test]
    fn border_point_joins_a_cluster() {
        // 5 points 1 cm apart on a line: ends have 2 neighbours (+ self) with eps 0.01 → border.
        let xyz: Vec<f32> = (0..5).flat_map(|i| [0.01 * i as f32, 0.0, 0.0]).collect();
        let mut label = vec![2u8; 5];
        dbscan_clean(
            &xyz,
            &mut label,
            DbscanParams::new(0.0101, 3, 0.5).expect("params"),
        )
        .expect("ok");
        assert_eq!(label, vec![2; 5]);
    }

    #[test]
    fn rejects_bad_params() {
        assert!(DbscanParams::new(0.0, 5, 0.3).is_err());
        assert!(DbscanParams::new(0.02, 0, 0.3).is_err());
        assert!(DbscanParams::new(0.02, 5, 1.5).is_err());
    }
}
