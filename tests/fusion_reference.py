"""Plain numpy reference of the fusion pipeline, step by step as docs/fusion.md ("Reference semantics").

Slow but literal: float64 arithmetic in the documented evaluation order (so back-projection is
bit-identical to the Rust core), voxels via np.unique / bincount, brute-force DBSCAN, SplitMix64
in Python integers. `fuse` mirrors `gondola_rt._core.Fuser.fuse` (without timings).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SHAPE_CAPSULE, SHAPE_BOX = 0, 1
ALLOWED_LABELS = (0, 2, 3)
_U64 = 0xFFFFFFFFFFFFFFFF


@dataclass(frozen=True)
class FuseParams:
    """Same names and defaults as `gondola_rt._core.Fuser`."""

    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    table_height: float
    voxel_size: float = 0.01
    dbscan_eps: float = 0.02
    dbscan_min_points: int = 5
    dbscan_keep_ratio: float = 0.3
    max_points: int = 4096

    def fuser_kwargs(self) -> dict:
        return dict(self.__dict__)


# ----------------------------------------------------------------------------- steps 1 + 3


def _camera_depth(depth_k: np.ndarray, scale: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(valid mask, z metres float64) for one view."""
    if depth_k.dtype == np.uint16:
        return depth_k != 0, depth_k.astype(np.float64) * scale
    z = depth_k.astype(np.float64)
    return np.isfinite(z) & (z != 0.0), z


def backproject_world(depth, intrinsics, world_from_camera, depth_scale=None):
    """Step 1 in float64: world points (N,3) of every valid pixel, its view and flat pixel index.

    Order is view-major, then row-major pixels (the stream order of the spec).
    """
    points, views, pixels = [], [], []
    width = depth.shape[2]
    for k in range(depth.shape[0]):
        scale = None if depth_scale is None else float(depth_scale[k])
        if depth.dtype == np.uint16 and scale is None:
            scale = 0.001
        valid, z_img = _camera_depth(depth[k], scale)
        v, u = np.nonzero(valid)
        z = z_img[v, u]
        fx, fy, cx, cy = (float(c) for c in intrinsics[k])
        x = z * ((u.astype(np.float64) - cx) / fx)
        y = z * ((v.astype(np.float64) - cy) / fy)
        r = world_from_camera[k, :3, :3]
        t = world_from_camera[k, :3, 3]
        p = np.empty((len(z), 3))
        for i in range(3):  # R[i,0]*x + R[i,1]*y + R[i,2]*z + t[i], left to right, no FMA
            p[:, i] = r[i, 0] * x + r[i, 1] * y + r[i, 2] * z + t[i]
        points.append(p)
        views.append(np.full(len(z), k, dtype=np.int64))
        pixels.append(v.astype(np.int64) * width + u)
    return np.concatenate(points), np.concatenate(views), np.concatenate(pixels)


def check_labels(labels: np.ndarray) -> None:
    for k in range(labels.shape[0]):
        bad = ~np.isin(labels[k], ALLOWED_LABELS)
        if bad.any():
            raise ValueError(f"labels view {k} has value {labels[k][bad][0]}, allowed 0, 2, 3")


def _gather(image, views, pixels, channels):
    if image is None:
        shape = (len(views), channels) if channels else (len(views),)
        return np.zeros(shape, dtype=np.uint8)
    k, h, w = image.shape[:3]
    flat = image.reshape((k, h * w) + image.shape[3:])
    return flat[views, pixels]


def backproject(depth, intrinsics, world_from_camera, labels=None, rgb=None, depth_scale=None):
    """Steps 1 + 3: (xyz (N,3) f32, rgb (N,3) u8, label (N,) u8) of every valid pixel."""
    if labels is not None:
        check_labels(labels)
    p, views, pixels = backproject_world(depth, intrinsics, world_from_camera, depth_scale)
    return p.astype(np.float32), _gather(rgb, views, pixels, 3), _gather(labels, views, pixels, 0)


# ----------------------------------------------------------------------------- step 2


def crop_mask(xyz, workspace_min, workspace_max, table_height) -> np.ndarray:
    """Step 2 on float64 values: min <= p < max on each axis and z > table_height."""
    p = np.asarray(xyz, dtype=np.float64)
    lo, hi = np.asarray(workspace_min, dtype=np.float64), np.asarray(workspace_max, dtype=np.float64)
    return np.all((p >= lo) & (p < hi), axis=1) & (p[:, 2] > table_height)


# ----------------------------------------------------------------------------- step 4


def _world_from_shapes(robot: dict, world_from_link: np.ndarray) -> np.ndarray:
    return np.asarray(world_from_link, dtype=np.float64) @ np.asarray(robot["link_from_shape"], dtype=np.float64)


def inflated_sizes(robot: dict) -> np.ndarray:
    """(L,3): capsule (r*scale + padding, h*scale, 0), box h*scale + padding."""
    size = np.asarray(robot["size"], dtype=np.float64)
    scale = np.asarray(robot["scale"], dtype=np.float64)[:, None]
    pad = np.asarray(robot["padding"], dtype=np.float64)
    out = size * scale
    capsule = np.asarray(robot["kind"]) == SHAPE_CAPSULE
    out[capsule, 0] += pad[capsule]
    out[~capsule] += pad[~capsule, None]
    return out


def world_aabbs(robot: dict, world_from_link) -> np.ndarray:
    """(L,2,3) world min/max corners of the inflated shapes (exact for capsules and boxes)."""
    shapes = _world_from_shapes(robot, world_from_link)
    sizes = inflated_sizes(robot)
    out = np.empty((len(sizes), 2, 3))
    for l, (pose, s) in enumerate(zip(shapes, sizes)):
        r, t = pose[:3, :3], pose[:3, 3]
        if robot["kind"][l] == SHAPE_CAPSULE:
            reach = np.abs(r[:, 2]) * s[1] + s[0]
        else:
            reach = np.abs(r) @ s
        out[l] = (t - reach, t + reach)
    return out


def robot_classify(points, robot: dict, world_from_link) -> np.ndarray:
    """Step 4 per point (float64): 0 outside, 1 inside a gripper link, 2 inside an arm link."""
    p = np.asarray(points, dtype=np.float64)
    shapes = _world_from_shapes(robot, world_from_link)
    sizes = inflated_sizes(robot)
    boxes = world_aabbs(robot, world_from_link)
    in_arm = np.zeros(len(p), dtype=bool)
    in_gripper = np.zeros(len(p), dtype=bool)
    for l, (pose, s) in enumerate(zip(shapes, sizes)):
        near = np.nonzero(np.all((p >= boxes[l, 0]) & (p <= boxes[l, 1]), axis=1))[0]  # AABB cull
        q = (p[near] - pose[:3, 3]) @ pose[:3, :3]  # shape_from_world * p
        if robot["kind"][l] == SHAPE_CAPSULE:
            r, h = s[0], s[1]
            dz = q[:, 2] - np.clip(q[:, 2], -h, h)
            inside = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + dz * dz <= r * r
        else:
            inside = np.all(np.abs(q) <= s, axis=1)
        target = in_gripper if robot["gripper"][l] else in_arm
        target[near[inside]] = True
    return np.where(in_arm, 2, np.where(in_gripper, 1, 0)).astype(np.uint8)


# ----------------------------------------------------------------------------- step 5

_PRIORITY = np.array([0, 1, 3, 2], dtype=np.int64)  # rank of labels 0, 1, 2, 3: 2 > 3 > 1 > 0
_LABEL_OF_RANK = np.array([0, 1, 3, 2], dtype=np.uint8)


def voxel_keys(points_f64, origin, voxel_size) -> np.ndarray:
    inv = 1.0 / float(voxel_size)  # the spec multiplies by the reciprocal
    return np.floor((points_f64 - np.asarray(origin, dtype=np.float64)) * inv).astype(np.int64)


def voxel_reduce(keys, xyz32, rgb, label):
    """Group points by voxel key; voxels ordered by their first point. Returns xyz f32, rgb u8, label u8."""
    n = len(keys)
    if n == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.uint8)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first, kind="stable")  # sorted-key id -> output position by first point
    position = np.empty_like(order)
    position[order] = np.arange(len(order))
    group = position[inverse]
    m = len(order)
    count = np.bincount(group, minlength=m)
    pts = xyz32.astype(np.float64)  # each point cast to float32 first, summed in float64
    mean = np.stack([np.bincount(group, weights=pts[:, i], minlength=m) for i in range(3)], axis=1) / count[:, None]
    rgb_sum = np.stack([np.bincount(group, weights=rgb[:, i].astype(np.float64), minlength=m) for i in range(3)], axis=1)
    rgb_out = (rgb_sum.astype(np.int64) + count[:, None] // 2) // count[:, None]
    rank = np.zeros(m, dtype=np.int64)
    np.maximum.at(rank, group, _PRIORITY[label.astype(np.int64)])
    return mean.astype(np.float32), rgb_out.astype(np.uint8), _LABEL_OF_RANK[rank]


def voxel_downsample(xyz, rgb, label, voxel_size, origin):
    """Step 5 on a float32 cloud (keys from the float32 values, evaluated in float64)."""
    xyz = np.asarray(xyz, dtype=np.float32)
    keys = voxel_keys(xyz.astype(np.float64), origin, voxel_size)
    return voxel_reduce(keys, xyz, np.asarray(rgb), np.asarray(label))


# ----------------------------------------------------------------------------- step 6


def _neighbour_pairs(p: np.ndarray, eps: float, chunk: int = 512):
    """All (i, j) with |p_i - p_j| <= eps, self pairs included (brute force, chunked)."""
    eps2 = eps * eps
    rows, cols = [], []
    for s in range(0, len(p), chunk):
        d = p[s : s + chunk, None, :] - p[None, :, :]
        d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
        i, j = np.nonzero(d2 <= eps2)
        rows.append(i + s)
        cols.append(j)
    return np.concatenate(rows), np.concatenate(cols)


def _components(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Connected-component id (smallest member index) per node, by min-label propagation."""
    comp = np.arange(n)
    while True:
        new = comp.copy()
        np.minimum.at(new, i, comp[j])
        new = new[new]  # pointer jumping
        if np.array_equal(new, comp):
            return comp
        comp = new


def dbscan_keep(xyz, eps: float, min_points: int, keep_ratio: float) -> np.ndarray:
    """Step 6 on one label's points: True for points of kept clusters."""
    n = len(xyz)
    if n == 0:
        return np.zeros(0, dtype=bool)
    p = np.asarray(xyz, dtype=np.float64)
    i, j = _neighbour_pairs(p, eps)
    core = np.bincount(i, minlength=n) >= min_points
    cc = core[i] & core[j]
    cluster = np.full(n, -1)
    comp = _components(n, i[cc], j[cc])
    cluster[core] = comp[core]
    # border: the cluster of its lowest-index core neighbour
    border_edge = ~core[i] & core[j]
    lowest = np.full(n, n)
    np.minimum.at(lowest, i[border_edge], j[border_edge])
    border = ~core & (lowest < n)
    cluster[border] = comp[lowest[border]]
    ids, sizes = np.unique(cluster[cluster >= 0], return_counts=True)
    kept_ids = ids[sizes >= keep_ratio * n]
    return np.isin(cluster, kept_ids) & (cluster >= 0)


def dbscan_clean(xyz, label, eps=0.02, min_points=5, keep_ratio=0.3) -> np.ndarray:
    """Step 6: label-2 and label-3 points outside kept clusters become 0."""
    out = np.array(label, dtype=np.uint8, copy=True)
    for value in (2, 3):
        members = np.nonzero(out == value)[0]
        keep = dbscan_keep(np.asarray(xyz)[members], eps, min_points, keep_ratio)
        out[members[~keep]] = 0
    return out


# ----------------------------------------------------------------------------- step 7


class SplitMix64:
    def __init__(self, seed: int):
        self.state = seed & _U64

    def next_u64(self) -> int:
        self.state = (self.state + 0x9E3779B97F4A7C15) & _U64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _U64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _U64
        return z ^ (z >> 31)


def sample_indices(n: int, max_points: int, seed: int) -> np.ndarray:
    """Step 7: partial Fisher-Yates driven by SplitMix64, sorted (uint32)."""
    if n <= max_points:
        return np.arange(n, dtype=np.uint32)
    rng = SplitMix64(seed)
    idx = list(range(n))
    for i in range(max_points):
        j = i + rng.next_u64() % (n - i)
        idx[i], idx[j] = idx[j], idx[i]
    return np.sort(np.array(idx[:max_points], dtype=np.uint32))


# ----------------------------------------------------------------------------- step 8


def policy_features(xyz, table_height: float):
    """Step 8: (features (N,4) f32 = [xyz - centroid, z - table_height], centroid (3,) f32)."""
    xyz = np.asarray(xyz, dtype=np.float32)
    if len(xyz) == 0:
        return np.zeros((0, 4), np.float32), np.zeros(3, np.float32)
    centroid = (xyz.astype(np.float64).sum(axis=0) / len(xyz)).astype(np.float32)
    features = np.empty((len(xyz), 4), np.float32)
    features[:, :3] = xyz - centroid
    features[:, 3] = (xyz[:, 2].astype(np.float64) - table_height).astype(np.float32)
    return features, centroid


# ----------------------------------------------------------------------------- whole pipeline


def fuse(
    depth,
    intrinsics,
    world_from_camera,
    labels=None,
    rgb=None,
    depth_scale=None,
    world_from_link=None,
    *,
    params: FuseParams,
    robot: dict | None = None,
    seed: int = 0,
) -> dict:
    """Steps 1-8; steps 1-4 per pixel in float64, voxel keys from the float64 world points."""
    if labels is not None:
        check_labels(labels)
    p, views, pixels = backproject_world(depth, intrinsics, world_from_camera, depth_scale)
    label = _gather(labels, views, pixels, 0)
    colour = _gather(rgb, views, pixels, 3)

    keep = crop_mask(p, params.workspace_min, params.workspace_max, params.table_height)
    p, label, colour = p[keep], label[keep], colour[keep]

    if robot is not None and world_from_link is not None:
        cls = robot_classify(p, robot, world_from_link)
        label = np.where(cls == 1, np.uint8(1), label)
        not_arm = cls != 2
        p, label, colour = p[not_arm], label[not_arm], colour[not_arm]

    # num_points: the points that enter the voxel grid (in the box, above the table, not on
    # an arm link), as _core.pyi defines it.
    num_points = len(p)
    keys = voxel_keys(p, params.workspace_min, params.voxel_size)
    xyz, colour, label = voxel_reduce(keys, p.astype(np.float32), colour, label)
    num_voxels = len(xyz)
    label = dbscan_clean(xyz, label, params.dbscan_eps, params.dbscan_min_points, params.dbscan_keep_ratio)
    idx = sample_indices(len(xyz), params.max_points, seed)
    xyz, colour, label = xyz[idx], colour[idx], label[idx]
    features, centroid = policy_features(xyz, params.table_height)
    return dict(
        xyz=xyz,
        rgb=colour,
        label=label,
        features=features,
        centroid=centroid,
        num_points=num_points,
        num_voxels=num_voxels,
    )


def fuse_scene(scene, params: FuseParams | None = None, seed: int = 0, with_robot: bool = True) -> dict:
    """`fuse` on a `gondola_rt.fusion.scenes.Scene` (its own box and table height unless `params` given)."""
    if params is None:
        params = FuseParams(scene.workspace_min, scene.workspace_max, scene.table_height)
    inputs = scene.fuse_inputs()
    if not with_robot:
        inputs["world_from_link"] = None
    return fuse(**inputs, params=params, robot=scene.robot_arrays() if with_robot else None, seed=seed)
