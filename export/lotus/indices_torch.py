"""The index tensors computed the way the original computes them, in torch (for the reference check).

The original PTv3 uses `torch.argsort` (unstable) for the serialized orders, `torch.unique` for the
pooling clusters, `torch.randperm` for the order choice and spconv's rule book for the sparse convs.
This module does the same with the same torch calls, so feeding its tensors to
`export.lotus.model.MotionPlannerPTV3CA` replays the original's forward exactly, ties included.
`spconv_pairs` emulates spconv's CPU submanifold rule book (a hash that keeps the first point, the
lower half of the kernel paired in both directions) literally, and `tables_from_pairs` turns its pairs
into the graph's tables, checking that they say the same thing (docs/policy.md §2.6). The runtime's
indices come from the Rust core; tests compare the two.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def grid_coords(coord: Tensor, grid_size: float) -> Tensor:
    return torch.div(coord - coord.min(0)[0], grid_size, rounding_mode="trunc").int()


def z_order(g: Tensor, depth: int) -> Tensor:
    g = g.long()
    code = torch.zeros(g.shape[0], dtype=torch.long)
    for i in range(depth):
        code |= ((g[:, 0] >> i) & 1) << (3 * i + 2)
        code |= ((g[:, 1] >> i) & 1) << (3 * i + 1)
        code |= ((g[:, 2] >> i) & 1) << (3 * i)
    return code


def hilbert(g: Tensor, depth: int) -> Tensor:
    """Skilling's transform on integer columns (the same code as the bit-array form)."""
    n = g.shape[0]
    if depth == 0:
        return torch.zeros(n, dtype=torch.long)
    x = [g[:, d].long().clone() for d in range(3)]
    q = 1 << (depth - 1)
    while q > 1:
        low = q - 1
        for d in range(3):
            on = (x[d] & q) != 0
            inv = x[0] ^ low
            t = (x[0] ^ x[d]) & low
            if d == 0:
                x[0] = torch.where(on, inv, x[0])
            else:
                x0 = torch.where(on, inv, x[0] ^ t)
                x[d] = torch.where(on, x[d], x[d] ^ t)
                x[0] = x0
        q >>= 1
    h = torch.zeros(n, dtype=torch.long)
    for i in range(depth):
        for d in range(3):
            h |= ((x[d] >> i) & 1) << (3 * i + 2 - d)
    shift = 1
    while shift < 64:
        h ^= h >> shift
        shift <<= 1
    return h


def encode_all(g: Tensor, depth: int) -> Tensor:
    t = g[:, [1, 0, 2]]
    return torch.stack([z_order(g, depth), z_order(t, depth), hilbert(g, depth), hilbert(t, depth)])


def orders_from_randperm(draws: list[Tensor]) -> list[int]:
    """The order each stage attends in, from the original's five `torch.randperm(4)` draws:
    σ_0 = π_0, σ_s = σ_{s-1}[π_s], o_s = σ_s[0] (docs/policy.md §2.3)."""
    sigma = draws[0].clone()
    out = [int(sigma[0])]
    for p in draws[1:]:
        sigma = sigma[p]
        out.append(int(sigma[0]))
    return out


def draw_orders(seed: int, num_stages: int) -> list[int]:
    """Replay: seed torch's global RNG as the caller does before the original forward, draw the
    same randperms, return the orders."""
    torch.manual_seed(seed)
    return orders_from_randperm([torch.randperm(4) for _ in range(num_stages)])


def spconv_pairs(grid: np.ndarray, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """spconv's CPU `generate_subm_conv_inds`, literally: per filter offset, (in, out) index pairs."""
    grid = np.asarray(grid, np.int64)
    n = len(grid)
    r = k // 2
    kv = k ** 3
    table: dict[tuple[int, int, int], int] = {}
    for i, g in enumerate(map(tuple, grid)):
        table.setdefault(g, i)  # hash.insert: the first point of a cell wins
    offs = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pairs_in: list[list[int]] = [[] for _ in range(kv)]
    pairs_out: list[list[int]] = [[] for _ in range(kv)]
    for f in range(kv // 2):
        loc = grid + r - offs[f]  # the output location this input reaches through offset f
        for i, p in enumerate(map(tuple, loc)):
            j = table.get(p)
            if j is not None:
                pairs_in[f].append(i)
                pairs_out[f].append(j)
                pairs_in[kv - 1 - f].append(j)
                pairs_out[kv - 1 - f].append(i)
    pairs_in[kv // 2] = list(range(n))
    pairs_out[kv // 2] = list(range(n))
    return [(np.array(a, np.int64), np.array(b, np.int64)) for a, b in zip(pairs_in, pairs_out)]


def tables_from_pairs(grid: np.ndarray, k: int, pairs) -> tuple[np.ndarray, np.ndarray]:
    """The graph's (table into [x; voxel sums; 0], vox_members) expressing the same sums as `pairs`;
    raises if a tap's inputs are not one point or exactly one voxel's points."""
    grid = np.asarray(grid, np.int64)
    n = len(grid)
    keys = [tuple(g) for g in grid]
    first: dict[tuple, int] = {}
    members: dict[tuple, list[int]] = {}
    for i, key in enumerate(keys):
        first.setdefault(key, i)
        members.setdefault(key, []).append(i)
    cells = sorted(first, key=lambda c: first[c])  # voxel ids by first appearance
    vid = {c: v for v, c in enumerate(cells)}
    v = len(cells)
    width = max(len(m) for m in members.values())
    vox = np.full((v, width), n, np.int64)
    for c, mem in members.items():
        vox[vid[c], : len(mem)] = mem
    kv = k ** 3
    out = np.full((n, kv), n + v, np.int64)
    for t, (pin, pout) in enumerate(pairs):
        by_out: dict[int, list[int]] = {}
        for a, b in zip(pin.tolist(), pout.tolist()):
            by_out.setdefault(b, []).append(a)
        for o, ins in by_out.items():
            if len(ins) == 1 and (t >= kv // 2 or len(members[keys[ins[0]]]) == 1):
                out[o, t] = ins[0]
                if t < kv // 2:  # a single-point voxel: its sum row is the same row
                    out[o, t] = n + vid[keys[ins[0]]]
                continue
            cell = keys[ins[0]]
            if sorted(ins) != members[cell]:
                raise AssertionError(f"tap {t} of point {o}: inputs {sorted(ins)} are not one voxel {members[cell]}")
            out[o, t] = n + vid[cell]
    return out, vox


def unique_rows(table: np.ndarray, vox: np.ndarray) -> np.ndarray:
    """A stage with one point per voxel: voxel-sum rows are the points themselves, rows `[x; 0]`."""
    n, v = len(table), len(vox)
    if vox.shape[1] != 1:
        raise AssertionError("pooled stage with repeated voxels")
    direct = np.concatenate([np.arange(n), vox[:, 0], [n]])  # row of [x; S; 0] -> row of [x; 0]
    return direct[table]


def torch_indices(coord: Tensor, orders: list[int], patch_size: list[int], grid_size: float = 0.01,
                  stem_kernel: int = 5, kernel: int = 3) -> dict[str, Tensor]:
    """The graph's index tensors, computed the original's way (see the module docstring)."""
    coord = coord.float()
    g = grid_coords(coord, grid_size)
    depth = int(g.max()).bit_length()
    assert depth <= 16, f"depth {depth} > 16"
    codes = encode_all(g, depth)
    out: dict[str, Tensor] = {}
    g_np = g.long().numpy()
    stem, vox = tables_from_pairs(g_np, stem_kernel, spconv_pairs(g_np, stem_kernel))
    conv0, _ = tables_from_pairs(g_np, kernel, spconv_pairs(g_np, kernel))
    out["stem_nbr"], out["vox_members"], out["conv0"] = map(torch.from_numpy, (stem, vox, conv0))
    prev = None
    for s, o in enumerate(orders):
        if s > 0:
            p = 1 if depth >= 1 else 0
            depth -= p
            shifted = codes >> (3 * p)
            _, cluster, counts = torch.unique(shifted[prev], sorted=True, return_inverse=True, return_counts=True)
            _, by_cluster = torch.sort(cluster, stable=True)
            ptr = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])
            head = by_cluster[ptr[:-1]]
            width = int(counts.max())
            slot = torch.arange(len(cluster)) - torch.repeat_interleave(ptr[:-1], counts)
            pool = by_cluster[ptr[:-1]].unsqueeze(1).repeat(1, width)
            pool[cluster[by_cluster], slot] = by_cluster
            out[f"pool{s}"], out[f"unpool{s}"] = pool, cluster
            codes = shifted[:, head]
            g = g[head] >> p
            g_np = g.long().numpy()
            conv, vox_s = tables_from_pairs(g_np, kernel, spconv_pairs(g_np, kernel))
            out[f"conv{s}"] = torch.from_numpy(unique_rows(conv, vox_s))
        order = torch.argsort(codes)[o]  # unstable, over all four rows, as the original
        n = order.shape[0]
        k = min(n, patch_size[s])
        rank = torch.empty_like(order)
        rank[order] = torch.arange(n)
        if n <= patch_size[s]:
            attn = order.unsqueeze(0)
        else:
            j = torch.arange(-(-n // k) * k)
            attn = order[torch.where(j < n, j, j - k)].reshape(-1, k)
        out[f"attn{s}"], out[f"attn_inv{s}"] = attn, rank
        prev = o
    return out
