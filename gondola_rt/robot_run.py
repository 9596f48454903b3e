"""`gondola-rt --robot ur5 --cams N ...`: the real cell.

Today this runs the preflight (`--check`). The live loop needs a planner that works on real camera
images, and the only planner so far is the simulator's oracle; the ONNX Gondola planner is not
available yet, so a run without `--check` says so instead of moving the arm.
"""

from __future__ import annotations

import argparse

from gondola_rt.cell import CellError, load_cell


class RobotOptionError(ValueError):
    """A bad --robot option; the CLI turns it into a usage error."""


def camera_names(cell, cams: str | None) -> tuple[str, ...]:
    names = cell.camera_names
    if cams is None:
        return names
    try:
        n = int(cams)
    except ValueError:
        raise RobotOptionError(f"--cams with --robot is a camera count (1..{len(names)}), got {cams!r}") from None
    if not 1 <= n <= len(names):
        raise RobotOptionError(f"--cams {n}: the cell {cell.path.name} has {len(names)} cameras {names}")
    return names[:n]


def run(args: argparse.Namespace) -> int:
    if args.robot != "ur5":
        raise RobotOptionError(f"--robot {args.robot!r}: only 'ur5' is supported")
    try:
        cell = load_cell(args.cell)
    except CellError as e:
        raise RobotOptionError(str(e)) from None
    names = camera_names(cell, args.cams)
    if args.check:
        from gondola_rt.preflight import all_ok, format_report, preflight

        results = preflight(cell, host=args.host, gripper_host=args.gripper_host, camera_names=names)
        print(format_report(results))
        return 0 if all_ok(results) else 1
    print(
        "gondola-rt --robot: the live loop needs the ONNX Gondola planner, which is not available yet "
        "(the oracle planner works only in the simulator). Run the preflight with --check, or the "
        "stand-in with --sim."
    )
    return 2
