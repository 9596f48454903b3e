"""Typed front of the Rust fusion core: parameters and the per-observation call.

The work happens in `gondola_rt._core` (see docs/fusion.md for the exact semantics); this module
only validates the boundary into dataclasses and keeps one `_core.Fuser` (with its scratch grids)
alive across frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import FusionError
from gondola_rt.fusion.cloud import FusedCloud
from gondola_rt.interfaces import Observation

if TYPE_CHECKING:  # pragma: no cover
    from gondola_rt.cell import Cell


def _core() -> Any:
    try:
        from gondola_rt import _core
    except ImportError as e:  # pragma: no cover - only without a built extension
        raise ImportError(
            "gondola_rt._core (the Rust fusion core) is not built; install the package with "
            "`pip install -e .` (needs a Rust toolchain)"
        ) from e
    return _core


@dataclass(frozen=True)
class FusionParams:
    """Defaults are 3D-LOTUS++'s (the real cell uses eps 0.015 m and keep ratio 0.4)."""

    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    table_height: float
    voxel_size: float = 0.01
    dbscan_eps: float = 0.02
    dbscan_min_points: int = 5
    dbscan_keep_ratio: float = 0.3
    max_points: int = 4096
    num_threads: int = 0  # 0 = all cores

    def __post_init__(self) -> None:
        from gondola_rt.util.counts import check_count

        check_count("FusionParams.num_threads", self.num_threads, zero="all cores", error=FusionError)
        for name in ("max_points", "dbscan_min_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise FusionError(f"FusionParams.{name}: expected a positive integer, got {v!r}")

    @classmethod
    def for_cell(cls, cell: "Cell", **overrides: Any) -> "FusionParams":
        """The cell file's workspace box and fusion table height; `overrides` set the other fields."""
        ws = cell.workspace
        return cls(workspace_min=tuple(float(v) for v in ws.min), workspace_max=tuple(float(v) for v in ws.max),
                   table_height=cell.fusion_table_height, **overrides)


class Fusion:
    """One fuser for a cell: parameters and robot shapes fixed, observations streamed through."""

    def __init__(self, params: FusionParams, robot_model: Any | None = None) -> None:
        self.params = params
        core = _core()
        self._fuser = core.Fuser(
            tuple(float(x) for x in params.workspace_min),
            tuple(float(x) for x in params.workspace_max),
            float(params.table_height),
            voxel_size=params.voxel_size,
            dbscan_eps=params.dbscan_eps,
            dbscan_min_points=params.dbscan_min_points,
            dbscan_keep_ratio=params.dbscan_keep_ratio,
            max_points=params.max_points,
            num_threads=params.num_threads,
            robot=robot_model,
        )
        self._has_robot = robot_model is not None

    @classmethod
    def for_cell(cls, cell: "Cell", params: FusionParams | None = None) -> "Fusion":
        """A fuser whose self-filter is the cell's robot (its URDF shapes and inflation)."""
        from gondola_rt.cell.robot_shapes import shapes_for_cell

        shapes, _ = shapes_for_cell(cell)
        return cls(params or FusionParams.for_cell(cell), shapes.robot_model())

    @property
    def num_threads(self) -> int:
        return int(self._fuser.num_threads)

    def fuse_arrays(
        self,
        depth: NDArray,
        intrinsics: NDArray,
        world_from_camera: NDArray,
        labels: NDArray[np.uint8] | None = None,
        rgb: NDArray[np.uint8] | None = None,
        depth_scale: NDArray | None = None,
        world_from_link: NDArray | None = None,
        seed: int = 0,
    ) -> FusedCloud:
        out = self._fuser.fuse(
            depth,
            np.asarray(intrinsics, dtype=np.float64),
            np.asarray(world_from_camera, dtype=np.float64),
            labels=labels,
            rgb=rgb,
            depth_scale=None if depth_scale is None else np.asarray(depth_scale, dtype=np.float64),
            world_from_link=None if world_from_link is None else np.asarray(world_from_link, dtype=np.float64),
            seed=seed,
        )
        return FusedCloud(**out)

    def fuse(self, obs: Observation, labels: NDArray[np.uint8] | None, seed: int = 0) -> FusedCloud:
        """Fuses an observation with per-view label images (K,H,W) of 0 / 2 / 3."""
        return self.fuse_arrays(
            obs.depth,
            obs.intrinsics,
            obs.world_from_camera,
            labels=labels,
            rgb=obs.rgb,
            depth_scale=obs.depth_scale,
            world_from_link=obs.world_from_link if self._has_robot else None,
            seed=seed,
        )
