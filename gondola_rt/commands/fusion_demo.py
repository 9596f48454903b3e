"""`gondola-rt fusion-demo`: the fusion core on a built-in analytic scene, reported honestly."""

from __future__ import annotations

import time

import numpy as np

from gondola_rt.labels import Label
from gondola_rt.fusion import Fusion, FusionParams
from gondola_rt.fusion.scenes import make_scene

LABEL_NAMES = {Label.OBSTACLE: "obstacle", Label.ROBOT: "robot (gripper)", Label.OBJECT: "object", Label.LOCATION: "target location"}


def run_demo(layout: str = "d435x3", threads: int = 0, seed: int = 0) -> int:
    from gondola_rt import _core

    t = time.perf_counter()
    scene = make_scene(layout, seed=seed)
    render_ms = (time.perf_counter() - t) * 1e3
    k, h, w = scene.depth.shape
    print(f"scene: synthetic '{scene.name}', {k} views of {w}x{h} (rendered analytically in {render_ms:.0f} ms)")
    fusion = Fusion(
        FusionParams(scene.workspace_min, scene.workspace_max, scene.table_height, num_threads=threads),
        _core.RobotModel(**scene.robot_arrays()),
    )
    inputs = scene.fuse_inputs()
    cloud = fusion.fuse_arrays(**inputs, seed=seed)
    runs = [fusion.fuse_arrays(**inputs, seed=seed).timings_ms["total"] for _ in range(10)]
    valid = int(np.count_nonzero(scene.depth))
    print(f"valid depth pixels: {valid}; in the workspace box above the table, off the arm: {cloud.num_points}")
    print(f"voxels (1 cm): {cloud.num_voxels}; returned points: {len(cloud)} (max {fusion.params.max_points})")
    for label, n in cloud.label_counts().items():
        print(f"  label {label} {LABEL_NAMES[label]:<16} {n:6d}")
    print(f"centroid: {np.round(cloud.centroid.astype(np.float64), 3).tolist()} m")
    stages = ", ".join(f"{k} {v:.2f}" for k, v in cloud.timings_ms.items() if k != "total")
    print(f"fusion on {fusion.num_threads} thread(s): median {np.median(runs):.2f} ms over 10 runs ({stages} ms in the first)")
    return 0
