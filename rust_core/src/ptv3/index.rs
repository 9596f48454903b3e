//! The index bundle: every index tensor of one policy forward (`Ptv3Index`), computed stage by
//! stage from the parts in the sibling modules: grid, codes and order, stage-0 voxels and convs,
//! then for each later stage the pooling clusters (runs of equal shifted codes), their conv and
//! attention patches.

use super::attention::attention_tables;
use super::conv::{pooled_rules, stage0_dense, stage0_sorted, RuleBook};
use super::error::{Ptv3Error, Result};
use super::grid::{grid_cells, pool, Pooled};
use super::serialize::{all_codes, bit_length, stable_argsort, Order};
use super::{Idx, MAX_DEPTH, NUM_ORDERS};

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

fn check_kernel(arg: &'static str, k: usize) -> Result<()> {
    if k % 2 == 1 && k <= 7 {
        Ok(())
    } else {
        Err(Ptv3Error::Kernel { arg, value: k })
    }
}

/// All index tensors for one cloud (`coord` = the centred xyz, (N,3) flat) and the chosen orders.
pub fn ptv3_indices(coord: &[f32], orders: &[Order], params: &Ptv3Params) -> Result<Ptv3Index> {
    let stages = params.patch_size.len();
    if stages == 0 {
        return Err(Ptv3Error::NoStages);
    }
    if orders.len() != stages {
        return Err(Ptv3Error::OrderCount {
            stages,
            got: orders.len(),
        });
    }
    if let Some(s) = params.patch_size.iter().position(|&p| p == 0) {
        return Err(Ptv3Error::PatchSize { stage: s });
    }
    check_kernel("stem_kernel", params.stem_kernel)?;
    check_kernel("kernel", params.kernel)?;
    let (grid0, max_cell) = grid_cells(coord, params.grid_size)?;
    let n = grid0.len();
    if n == 0 {
        return Err(Ptv3Error::Empty);
    }
    if n > (i32::MAX as usize) / 8 {
        return Err(Ptv3Error::TooMany {
            got: n,
            max: (i32::MAX as usize) / 8,
        });
    }
    let depth0 = bit_length(max_cell);
    if depth0 > MAX_DEPTH {
        return Err(Ptv3Error::TooDeep {
            cells: max_cell.saturating_add(1), // far-apart points saturate the cast to i64::MAX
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
            .ok_or_else(|| Ptv3Error::Internal("no previous stage".into()))?;
        let Pooled {
            grid,
            depth,
            codes,
            pool,
            width,
            unpool,
        } = pool(prev);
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
