"""Runs `_core.Fuser.fuse` on a bench scene a fixed number of times, for instruction counts under callgrind.

    valgrind --tool=callgrind --callgrind-out-file=/tmp/cg.out python bench/fusion_profile.py d435x3 --runs 3
    callgrind_annotate --inclusive=yes /tmp/cg.out | grep gondola_core

Options: --no-robot (no self-filter), --portable (`_core.set_portable_fusion(True)`), --threads N.
Build with `CARGO_PROFILE_RELEASE_DEBUG=line-tables-only` for per-line counts (`--dump-line=yes`).
"""

from __future__ import annotations

import argparse

from gondola_rt import _core
from gondola_rt.fusion.scenes import make_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", choices=("d435x3", "gembench4"))
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-robot", action="store_true")
    ap.add_argument("--portable", action="store_true")
    args = ap.parse_args()
    scene = make_scene(args.scene)
    inputs = scene.fuse_inputs()
    robot = None if args.no_robot else _core.RobotModel(**scene.robot_arrays())
    if robot is None:
        inputs["world_from_link"] = None
    _core.set_portable_fusion(args.portable)
    fuser = _core.Fuser(scene.workspace_min, scene.workspace_max, scene.table_height, num_threads=args.threads, robot=robot)
    for _ in range(args.runs):
        out = fuser.fuse(**inputs)
    print(f"{args.scene}: {out['num_points']} points, {out['num_voxels']} voxels, pass on {_core.fusion_isa()}")


if __name__ == "__main__":
    main()
