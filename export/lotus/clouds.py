"""Synthetic labelled tabletop clouds (the policy's input after fusion) for export examples, parity
checks and benchmarks; no torch.

A table plane, two boxes (the object, label 2, and the target, label 3), a gripper blob (label 1),
snapped to a 1 cm grid like the fusion's voxels and then jittered, so re-gridding relative to the
cloud's minimum puts some pairs of points into one cell (the repeated-voxel case of the sparse conv).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TABLE_HEIGHT = 0.0


@dataclass(frozen=True)
class Cloud:
    xyz: np.ndarray  # (N, 3) float32, world metres
    label: np.ndarray  # (N,) uint8
    table_height: float

    def features(self) -> tuple[np.ndarray, np.ndarray]:
        """(feat (N,4), centroid (3,)) as the runtime computes them (float64 mean, float32 result)."""
        centroid = self.xyz.astype(np.float64).mean(axis=0).astype(np.float32)
        feat = np.empty((len(self.xyz), 4), np.float32)
        feat[:, :3] = self.xyz - centroid
        feat[:, 3] = (self.xyz[:, 2].astype(np.float64) - self.table_height).astype(np.float32)
        return feat, centroid


def _cells(rng, n: int, centre, size) -> np.ndarray:
    """n distinct 1 cm cells inside a box (the fusion outputs one point per voxel), repeats only when
    the box has fewer cells than n."""
    lo = np.floor((np.asarray(centre) - np.asarray(size) / 2) / 0.01).astype(int)
    hi = np.ceil((np.asarray(centre) + np.asarray(size) / 2) / 0.01).astype(int)
    shape = np.maximum(hi - lo, 1)
    total = int(np.prod(shape))
    flat = rng.choice(total, size=n, replace=n > total)
    return (np.stack(np.unravel_index(flat, shape), axis=1) + lo) * 0.01


def tabletop(n: int, seed: int = 0, labels: tuple[int, ...] = (0, 1, 2, 3), table_height: float = TABLE_HEIGHT,
             jitter: float = 0.004) -> Cloud:
    """n points; `labels` says which of the four labels appear (0 is always the table). Points sit
    on distinct 1 cm cells, jittered by up to `jitter` (so a grid relative to the cloud's minimum
    sees some repeated cells, as with real fused clouds)."""
    rng = np.random.default_rng(seed)
    parts, labs = [], []
    shares = {1: 0.08, 2: 0.15, 3: 0.15}
    boxes = {1: ((0.1, -0.1, 0.25), (0.10, 0.06, 0.10)), 2: ((-0.15, 0.05, 0.05), (0.10, 0.08, 0.10)),
             3: ((0.2, 0.15, 0.03), (0.20, 0.20, 0.06))}
    rest = n
    for lab in (1, 2, 3):
        if lab in labels and n >= 8:
            k = min(max(1, int(shares[lab] * n)), rest - 1)
            rest -= k
            centre, size = boxes[lab]
            parts.append(_cells(rng, k, np.add(centre, (0, 0, table_height)), size))
            labs.append(np.full(k, lab))
    parts.append(_cells(rng, rest, (0.0, 0.0, table_height + 0.005), (0.8, 0.6, 0.0)))
    labs.append(np.zeros(rest, int))
    xyz = np.concatenate(parts) + (rng.random((n, 3)) - 0.5) * 2 * jitter
    perm = rng.permutation(n)
    return Cloud(xyz[perm].astype(np.float32), np.concatenate(labs)[perm].astype(np.uint8), table_height)
