"""A vectorised numpy fusion pipeline: the fair single-threaded peer of the Rust core in bench/fusion.py.

Same semantics as docs/fusion.md, written for speed rather than as a literal reference (the
literal one, which the tests compare against bit for bit, is tests/fusion_reference.py): float32
structure-of-arrays, world z first so table and background pixels cost one multiply-add, no
Python loop over points or pixels (loops only over views, robot links, the DBSCAN labels and the
sampler's swaps). Float32 moves a few points near a voxel face into the neighbouring voxel, so it
agrees with the Rust core by a tolerance (voxel and per-label counts), not bit for bit.

    steps = fuse(**scene.fuse_inputs(), params=params, robot=robot_arrays)   # dict of outputs
    fuse_timed(...)  # the same, plus per-stage wall times in ms under "timings_ms"
"""

from __future__ import annotations

import time

import numpy as np

_RANK = np.array([0, 1, 3, 2], dtype=np.uint8)  # rank of labels 0, 1, 2, 3: 2 > 3 > 1 > 0
_LABEL_OF_RANK = np.array([0, 1, 3, 2], dtype=np.uint8)
_ALLOWED = np.zeros(256, dtype=bool)
_ALLOWED[[0, 2, 3]] = True
_GAMMA, _M1, _M2 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def backproject_crop(depth, intrinsics, world_from_camera, labels, rgb, depth_scale, lo, hi, table_height):
    """Steps 1-3 per view: (xyz f32 (N,3), rgb u8 (N,3), label u8 (N,)) of the pixels in the box."""
    k, h, w = depth.shape
    if labels is not None and not _ALLOWED[labels].all():
        raise ValueError("labels: values must be 0, 2 or 3")
    z_lo = np.float32(max(table_height, lo[2]))
    xs, cs, ls = [], [], []
    for v in range(k):
        fx, fy, cx, cy = (float(c) for c in intrinsics[v])
        m = np.asarray(world_from_camera[v], dtype=np.float32)
        ax = ((np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx))[None, :]
        ay = ((np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy))[:, None]
        if depth.dtype == np.uint16:
            scale = np.float32(0.001 if depth_scale is None else depth_scale[v])
            z = depth[v].astype(np.float32) * scale
        else:
            z = np.where(np.isfinite(depth[v]) & (depth[v] > 0), depth[v], np.float32(0)).astype(np.float32)
        # world = z * (R @ [ax, ay, 1]) + t: one coefficient image per axis
        wz = z * (m[2, 0] * ax + m[2, 1] * ay + m[2, 2]) + m[2, 3]
        idx = np.flatnonzero((z > 0) & (wz > z_lo) & (wz >= lo[2]) & (wz < hi[2]))
        zk = z.ravel()[idx]
        u, r = idx % w, idx // w
        axk, ayk = ax[0, u], ay[r, 0]
        wx = zk * (m[0, 0] * axk + m[0, 1] * ayk + m[0, 2]) + m[0, 3]
        wy = zk * (m[1, 0] * axk + m[1, 1] * ayk + m[1, 2]) + m[1, 3]
        inside = (wx >= lo[0]) & (wx < hi[0]) & (wy >= lo[1]) & (wy < hi[1])
        sel = idx[inside]
        xs.append(np.stack([wx[inside], wy[inside], wz.ravel()[sel]], axis=1))
        cs.append(np.zeros((len(sel), 3), np.uint8) if rgb is None else rgb[v].reshape(-1, 3)[sel])
        ls.append(np.zeros(len(sel), np.uint8) if labels is None else labels[v].ravel()[sel])
    return np.concatenate(xs), np.concatenate(cs), np.concatenate(ls)


def robot_classify(p, robot: dict, world_from_link) -> np.ndarray:
    """Step 4 in float32 on x, y, z columns: 0 outside, 1 in a gripper link, 2 in an arm link.

    Per link: a one-axis cull, then the rest of the AABB on the survivors, then the closed form.
    """
    shapes = np.asarray(world_from_link, dtype=np.float64) @ np.asarray(robot["link_from_shape"], dtype=np.float64)
    size = np.asarray(robot["size"], dtype=np.float64) * np.asarray(robot["scale"], dtype=np.float64)[:, None]
    pad = np.asarray(robot["padding"], dtype=np.float64)
    x, y, z = (np.ascontiguousarray(p[:, i]) for i in range(3))
    cls = np.zeros(len(p), dtype=np.uint8)
    for l, pose in enumerate(shapes):
        r, t = pose[:3, :3].astype(np.float32), pose[:3, 3]
        capsule = int(robot["kind"][l]) == 0
        s = size[l].copy()
        if capsule:
            s[0] += pad[l]
            reach = np.abs(pose[:3, 2]) * s[1] + s[0]
        else:
            s += pad[l]
            reach = np.abs(pose[:3, :3]) @ s
        a, b = (t - reach).astype(np.float32), (t + reach).astype(np.float32)
        near = np.flatnonzero((x >= a[0]) & (x <= b[0]))
        near = near[(y[near] >= a[1]) & (y[near] <= b[1]) & (z[near] >= a[2]) & (z[near] <= b[2])]
        dx, dy, dz = x[near] - np.float32(t[0]), y[near] - np.float32(t[1]), z[near] - np.float32(t[2])
        q = [dx * r[0, i] + dy * r[1, i] + dz * r[2, i] for i in range(3)]  # shape_from_world * p
        if capsule:
            e = q[2] - np.clip(q[2], np.float32(-s[1]), np.float32(s[1]))
            inside = q[0] * q[0] + q[1] * q[1] + e * e <= np.float32(s[0] * s[0])
        else:
            h = s.astype(np.float32)
            inside = (np.abs(q[0]) <= h[0]) & (np.abs(q[1]) <= h[1]) & (np.abs(q[2]) <= h[2])
        hit = near[inside]
        cls[hit] = np.maximum(cls[hit], 1 if robot["gripper"][l] else 2)
    return cls


def voxel_reduce(xyz, rgb, label, lo, hi, voxel_size):
    """Step 5 on a dense linear key: means, rounded colour means, label by priority, first-point order."""
    if len(xyz) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.uint8)
    inv = np.float32(1.0 / voxel_size)
    dims = (np.floor((np.asarray(hi) - np.asarray(lo)) / voxel_size) + 1).astype(np.int64)
    k = ((xyz - np.asarray(lo, dtype=np.float32)) * inv).astype(np.int64)
    np.clip(k, 0, dims - 1, out=k)
    key = k[:, 0] + dims[0] * (k[:, 1] + dims[1] * k[:, 2])
    order = np.argsort(key, kind="stable")
    sk = key[order]
    start = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    first = order[start]  # stable sort: the first point of each voxel
    group_sorted = np.cumsum(np.r_[False, sk[1:] != sk[:-1]])
    out_pos = np.empty(len(first), np.int64)
    out_pos[np.argsort(first, kind="stable")] = np.arange(len(first))
    group = np.empty(len(key), np.int64)
    group[order] = out_pos[group_sorted]
    m = len(first)
    count = np.bincount(group, minlength=m)
    mean = np.stack([np.bincount(group, weights=xyz[:, i], minlength=m) for i in range(3)], axis=1) / count[:, None]
    csum = np.stack([np.bincount(group, weights=rgb[:, i], minlength=m) for i in range(3)], axis=1).astype(np.int64)
    colour = ((csum + count[:, None] // 2) // count[:, None]).astype(np.uint8)
    present = np.bincount(group * 4 + _RANK[label], minlength=4 * m).reshape(m, 4) > 0
    rank = 3 - np.argmax(present[:, ::-1], axis=1)
    return mean.astype(np.float32), colour, _LABEL_OF_RANK[rank]


def _dbscan_keep(p, eps, min_points, keep_ratio) -> np.ndarray:
    n = len(p)
    if n == 0:
        return np.zeros(0, bool)
    d = p[:, None, :] - p[None, :, :]
    adj = np.einsum("ijk,ijk->ij", d, d) <= eps * eps
    core = adj.sum(1) >= min_points
    cc = adj & core[:, None] & core[None, :]
    comp = np.arange(n)
    while True:  # min-label propagation with pointer jumping: O(log diameter) rounds
        new = np.where(cc, comp[None, :], n).min(1)
        new = np.where(core, np.minimum(new, comp), comp)
        new = new[new]
        if np.array_equal(new, comp):
            break
        comp = new
    cluster = np.where(core, comp, -1)
    border_of = np.where(adj & core[None, :], np.arange(n)[None, :], n).min(1)
    border = ~core & (border_of < n)
    cluster[border] = comp[border_of[border]]
    ids, sizes = np.unique(cluster[cluster >= 0], return_counts=True)
    return np.isin(cluster, ids[sizes >= keep_ratio * n])


def dbscan_clean(xyz, label, eps=0.02, min_points=5, keep_ratio=0.3) -> np.ndarray:
    """Step 6 per label (2 and 3): brute-force neighbourhoods as one matrix."""
    out = label.copy()
    for value in (2, 3):
        members = np.flatnonzero(out == value)
        keep = _dbscan_keep(xyz[members].astype(np.float64), eps, min_points, keep_ratio)
        out[members[~keep]] = 0
    return out


def sample_indices(n: int, max_points: int, seed: int) -> np.ndarray:
    """Step 7: SplitMix64 drawn as one vector; the partial Fisher-Yates swaps stay a loop."""
    if n <= max_points:
        return np.arange(n, dtype=np.uint32)
    with np.errstate(over="ignore"):
        z = np.uint64(seed) + _GAMMA * np.arange(1, max_points + 1, dtype=np.uint64)
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        z ^= z >> np.uint64(31)
    j = (np.arange(max_points, dtype=np.uint64) + z % (np.uint64(n) - np.arange(max_points, dtype=np.uint64))).tolist()
    idx = list(range(n))
    for i, ji in enumerate(j):
        idx[i], idx[ji] = idx[ji], idx[i]
    return np.sort(np.array(idx[:max_points], dtype=np.uint32))


def policy_features(xyz, table_height):
    """Step 8."""
    if len(xyz) == 0:
        return np.zeros((0, 4), np.float32), np.zeros(3, np.float32)
    centroid = xyz.astype(np.float64).mean(0).astype(np.float32)
    return np.concatenate([xyz - centroid, xyz[:, 2:] - np.float32(table_height)], axis=1), centroid


STAGES = ("1-3 backproject+crop+label", "4 robot filter", "5 voxel", "6 dbscan", "7 sample", "8 features")


def fuse_timed(depth, intrinsics, world_from_camera, labels=None, rgb=None, depth_scale=None, world_from_link=None, *, params, robot=None, seed=0):
    """The whole pipeline with per-stage wall times (ms) under "timings_ms"."""
    lo, hi, th = params.workspace_min, params.workspace_max, params.table_height
    t = [time.perf_counter()]
    xyz, colour, label = backproject_crop(depth, intrinsics, world_from_camera, labels, rgb, depth_scale, lo, hi, th)
    t.append(time.perf_counter())
    if robot is not None and world_from_link is not None:
        cls = robot_classify(xyz, robot, world_from_link)
        keep = cls != 2
        xyz, colour, label = xyz[keep], colour[keep], np.where(cls == 1, np.uint8(1), label)[keep]
    t.append(time.perf_counter())
    num_points = len(xyz)
    vxyz, vrgb, vlabel = voxel_reduce(xyz, colour, label, lo, hi, params.voxel_size)
    t.append(time.perf_counter())
    vlabel = dbscan_clean(vxyz, vlabel, params.dbscan_eps, params.dbscan_min_points, params.dbscan_keep_ratio)
    t.append(time.perf_counter())
    idx = sample_indices(len(vxyz), params.max_points, seed)
    out_xyz, out_rgb, out_label = vxyz[idx], vrgb[idx], vlabel[idx]
    t.append(time.perf_counter())
    features, centroid = policy_features(out_xyz, th)
    t.append(time.perf_counter())
    ms = [(b - a) * 1e3 for a, b in zip(t, t[1:])]
    return dict(
        xyz=out_xyz, rgb=out_rgb, label=out_label, features=features, centroid=centroid,
        num_points=num_points, num_voxels=len(vxyz), voxel_label=vlabel,
        timings_ms=dict(zip(STAGES, ms)) | {"total": (t[-1] - t[0]) * 1e3},
    )  # fmt: skip


def fuse(*args, **kwargs) -> dict:
    return fuse_timed(*args, **kwargs)
