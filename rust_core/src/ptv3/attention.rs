//! Attention patches: a stage's serialized order cut into patches of `patch_size` points (the
//! last one padded from the patch before, as PTv3 does), and the inverse permutation that puts
//! the attended features back in point order.

use super::Idx;

pub(super) fn attention_tables(
    order: &[Idx],
    patch_max: usize,
) -> (Vec<Idx>, usize, usize, Vec<Idx>) {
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
