"""The fused cloud the fusion returns and the policies read, and the per-view label images that
go into the fusion."""

from __future__ import annotations

from dataclasses import dataclass, field
import numpy as np
from numpy.typing import NDArray

from gondola_rt.labels import Label


@dataclass(frozen=True)
class FusedCloud:
    """The policy's input: ≤ max_points labelled voxels (0 obstacle, 1 robot, 2 object, 3 target)."""

    xyz: NDArray[np.float32]  # (N,3) world metres
    rgb: NDArray[np.uint8]  # (N,3)
    label: NDArray[np.uint8]  # (N,)
    features: NDArray[np.float32]  # (N,4): xyz - centroid, z - table height
    centroid: NDArray[np.float32]  # (3,)
    num_points: int = 0  # points that entered the voxel grid
    num_voxels: int = 0  # voxels before sampling
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.label.shape[0])

    def label_counts(self) -> dict[int, int]:
        counts = np.bincount(self.label, minlength=len(Label))
        return {i: int(c) for i, c in enumerate(counts[:len(Label)])}

    def points_with(self, label: int) -> NDArray[np.float32]:
        return self.xyz[self.label == label]


def paint_label_images(shape: tuple[int, int, int], *, objects: NDArray[np.bool_] | None = None,
                       locations: NDArray[np.bool_] | None = None) -> NDArray[np.uint8]:
    """(K,H,W) uint8 label images: LOCATION where `locations` is set, OBJECT where `objects` is
    (written last: the object wins where masks overlap, as in the fusion), NO_MASK elsewhere."""
    out = np.zeros(shape, np.uint8)
    if locations is not None:
        out[np.asarray(locations, dtype=bool)] = Label.LOCATION
    if objects is not None:
        out[np.asarray(objects, dtype=bool)] = Label.OBJECT
    return out
