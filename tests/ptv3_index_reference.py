"""Plain numpy reference of the PTv3 index computation (docs/policy.md §2).

Written from the definitions, in the style of the original where it matters (the Hilbert code is
PTv3's bit-array algorithm transcribed, not the integer form the Rust code uses), so that the tests
comparing it with `gondola_rt._core.ptv3_indices` check the Rust code against an independent
implementation. Vectorised numpy; fast enough for 4096 points in a test.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

MAX_DEPTH = 16


def grid_coords(coord: NDArray[np.float32], grid_size: float) -> NDArray[np.int64]:
    """`trunc((coord - min) / grid_size)`, every operation in float32."""
    coord = np.asarray(coord, np.float32)
    m = coord.min(axis=0)
    return np.trunc((coord - m) / np.float32(grid_size)).astype(np.int64)


def z_order(g: NDArray[np.int64], depth: int) -> NDArray[np.int64]:
    code = np.zeros(len(g), np.int64)
    for i in range(depth):
        code |= ((g[:, 0] >> i) & 1) << (3 * i + 2)
        code |= ((g[:, 1] >> i) & 1) << (3 * i + 1)
        code |= ((g[:, 2] >> i) & 1) << (3 * i)
    return code


def hilbert(g: NDArray[np.int64], depth: int) -> NDArray[np.int64]:
    """PTv3's `hilbert.encode` (Skilling), on bit arrays: gray[:, dim, bit], bit 0 = MSB."""
    n = len(g)
    if depth == 0:
        return np.zeros(n, np.int64)
    shifts = np.arange(depth - 1, -1, -1)
    gray = ((g[:, :, None] >> shifts[None, None, :]) & 1).astype(bool)  # (n, 3, depth)
    for bit in range(depth):
        for dim in range(3):
            mask = gray[:, dim, bit].copy()
            gray[:, 0, bit + 1 :] ^= mask[:, None]
            to_flip = ~mask[:, None] & (gray[:, 0, bit + 1 :] ^ gray[:, dim, bit + 1 :])
            gray[:, dim, bit + 1 :] ^= to_flip
            gray[:, 0, bit + 1 :] ^= to_flip
    flat = gray.transpose(0, 2, 1).reshape(n, 3 * depth)  # MSB first, x first in each triple
    binary = np.bitwise_xor.accumulate(flat, axis=1)  # Gray -> binary
    weights = (1 << np.arange(3 * depth - 1, -1, -1)).astype(np.int64)
    return (binary.astype(np.int64) * weights).sum(axis=1)


def encode(g: NDArray[np.int64], depth: int) -> NDArray[np.int64]:
    """Codes (4, n) of the orders z, z-trans, hilbert, hilbert-trans."""
    t = g[:, [1, 0, 2]]
    return np.stack([z_order(g, depth), z_order(t, depth), hilbert(g, depth), hilbert(t, depth)])


def attention(order: NDArray[np.int64], patch_max: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    n = len(order)
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    if n <= patch_max:
        return order[None, :].copy(), rank
    k = patch_max
    p = -(-n // k)
    j = np.arange(p * k)
    slot = np.where(j < n, j, j - k)
    return order[slot].reshape(p, k), rank


def _pack(g: NDArray[np.int64]) -> NDArray[np.int64]:
    return (g[..., 0] << 42) | (g[..., 1] << 21) | g[..., 2]


def _offsets(k: int) -> NDArray[np.int64]:
    r = k // 2
    a = np.arange(-r, r + 1)
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)


def _lookup(g: NDArray[np.int64], k: int, cell_keys: NDArray[np.int64]) -> NDArray[np.int64]:
    """Sorted-cell index at each tap of each point, -1 when the cell is empty."""
    nb = g[:, None, :] + _offsets(k)[None, :, :]
    keys = _pack(np.maximum(nb, 0))
    pos = np.searchsorted(cell_keys, keys)
    pos_c = np.minimum(pos, len(cell_keys) - 1)
    hit = (cell_keys[pos_c] == keys) & (nb >= 0).all(axis=-1)
    return np.where(hit, pos_c, -1)


def repeated_conv_table(g: NDArray[np.int64], k: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Stage 0 (spconv semantics): (table into [x; voxel sums; 0], vox_members padded with n)."""
    n = len(g)
    keys = _pack(g)
    cell_keys, first, cell_of = np.unique(keys, return_index=True, return_inverse=True)
    v = len(cell_keys)
    vox_of_cell = np.empty(v, np.int64)
    vox_of_cell[np.argsort(first, kind="stable")] = np.arange(v)
    hit = _lookup(g, k, cell_keys)
    k3 = k**3
    centre = (k3 - 1) // 2
    t = np.arange(k3)[None, :]
    is_first = (first[cell_of] == np.arange(n))[:, None]
    upper = np.where(hit >= 0, first[np.maximum(hit, 0)], n + v)
    lower = np.where((hit >= 0) & is_first, n + vox_of_cell[np.maximum(hit, 0)], n + v)
    table = np.where(t > centre, upper, lower)
    table[:, centre] = np.arange(n)
    # members of each voxel (numbered by first appearance), ascending, padded with n
    vox = vox_of_cell[cell_of]
    counts = np.bincount(vox, minlength=v)
    width = int(counts.max())
    members = np.full((v, width), n, np.int64)
    by_vox = np.argsort(vox, kind="stable")
    slot = np.arange(n) - np.repeat(np.cumsum(counts) - counts, counts)
    members[vox[by_vox], slot] = by_vox
    return table, members


def unique_conv_table(g: NDArray[np.int64], k: int) -> NDArray[np.int64]:
    n = len(g)
    keys = _pack(g)
    order = np.argsort(keys, kind="stable")
    cell_keys = keys[order]
    assert len(np.unique(cell_keys)) == n, "pooled cells must be unique"
    hit = _lookup(g, k, cell_keys)
    return np.where(hit >= 0, order[np.maximum(hit, 0)], n)


def rule_book(table: NDArray[np.int64], none: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """(conv_in, conv_out, conv_off) of a conv table (docs/policy.md §2.7): per tap except the centre,
    the pairs (table[i, t], i) with table[i, t] != none, i ascending; tap t at conv_off[t]:conv_off[t+1]."""
    k3 = table.shape[1]
    hit = table != none
    hit[:, (k3 - 1) // 2] = False
    t, i = np.nonzero(hit.T)  # tap-major, then i ascending
    off = np.zeros(k3 + 1, np.int64)
    off[1:] = np.cumsum(hit.sum(axis=0))
    return table[i, t], i.astype(np.int64), off


# index tables (graph inputs, and the debug order) are int32; grid and codes stay int64
INT32_KEYS = ("stem_nbr", "vox_members", "conv", "attn", "pool", "unpool", "order")


def ptv3_indices(
    coord: NDArray[np.float32],
    orders: list[int],
    patch_size: list[int],
    grid_size: float = 0.01,
    stem_kernel: int = 5,
    kernel: int = 3,
) -> dict[str, object]:
    """The same dictionary as `_core.ptv3_indices(..., debug=True)`."""
    out: dict[str, object] = {}
    g = grid_coords(coord, grid_size)
    depth = int(int(g.max()).bit_length())
    if depth > MAX_DEPTH:
        raise ValueError(f"depth {depth} > {MAX_DEPTH}")
    codes = encode(g, depth)
    out["stem_nbr"], out["vox_members"] = repeated_conv_table(g, stem_kernel)
    out["conv0"], _ = repeated_conv_table(g, kernel)
    for s, o in enumerate(orders):
        if s > 0:
            p = 1 if depth >= 1 else 0
            depth -= p
            shifted = codes >> (3 * p)
            _, head, cluster = np.unique(shifted[prev_order], return_index=True, return_inverse=True)
            m = len(head)
            counts = np.bincount(cluster, minlength=m)
            width = int(counts.max())
            by_cluster = np.argsort(cluster, kind="stable")
            starts = np.cumsum(counts) - counts
            slot = np.arange(len(cluster)) - np.repeat(starts, counts)
            pool = np.repeat(by_cluster[starts][:, None], width, axis=1)
            pool[cluster[by_cluster], slot] = by_cluster
            out[f"pool{s}"], out[f"unpool{s}"] = pool, cluster.astype(np.int64)
            codes = shifted[:, head]
            g = g[head] >> p
            out[f"conv{s}"] = unique_conv_table(g, kernel)
        order = np.argsort(codes[o], kind="stable").astype(np.int64)
        out[f"attn{s}"], out[f"attn_inv{s}"] = attention(order, patch_size[s])
        out[f"grid{s}"], out[f"codes{s}"], out[f"order{s}"], out[f"depth{s}"] = g, codes, order, depth
        none = len(coord) + len(out["vox_members"]) if s == 0 else len(g)
        out[f"conv_in{s}"], out[f"conv_out{s}"], out[f"conv_off{s}"] = rule_book(out[f"conv{s}"], none)
        prev_order = o
    for key, v in out.items():
        if key.startswith(INT32_KEYS):
            assert v.max(initial=0) < 2**31
            out[key] = v.astype(np.int32)
    return out
