"""`gondola-rt calibrate`: eye-to-hand calibration of the cell's static cameras.

The operator mounts a ChArUco board on the gripper (printed face away from the flange, roughly
centred on the TCP; the exact mount is solved). Then:

1. connect the UR5 (`UR5Arm`, the cell's limits and safety envelope apply to every move);
2. plan `--poses` capture poses (`calibration.plan_poses`): grouped by camera, each showing the
   whole board to one camera according to the cell file's current `world_from_camera` (a rough
   prior is enough), the TCP inside the workspace, reachable along straight lines from the arm's
   current joints, tilted and rolled so the rotations span several axes;
3. for each pose: move (moveL), wait `--settle` s, read every static camera, detect the board
   (`cv2.aruco.CharucoDetector`) and keep the TCP pose the controller reports; a pose the arm
   cannot reach is skipped, a fault (protective stop, lost connection) aborts the run;
4. move back to where it started, solve (`calibration.solve_eye_to_hand`), print the per-camera
   reprojection error and the cross-camera consistency, and write `world_from_camera` per camera
   into the cell file (`--out`, default the cell file itself) unless a camera's reprojection RMS
   is above `--max-rms` px.

`--dry-run` connects read-only, plans the poses and logs the moves it would make; it moves nothing
and writes nothing. When no robot answers (or ur_rtde is not installed) the dry run goes on
offline: it plans the poses from the cell's home joints, renders the board on the nominally
mounted gripper into every calibrated camera where the cell file puts it
(`gondola_rt.cell.synthetic_board`), detects it, solves and prints the same report; still nothing
is written. Exit status: 0 written (or dry run done), 1 failed (the message says why), 2 bad
options, 130 interrupted (the arm is stopped and the control script ended).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from gondola_rt.errors import DriverError, OptionError
from gondola_rt.cell import kinematics as kin
from gondola_rt.cell.calibration import (
    BoardSpec,
    CalibrationError,
    CalibrationResult,
    Capture,
    PlannedPose,
    charuco_detector,
    detect_board,
    plan_poses,
    solve_eye_to_hand,
    way_back,
)
from gondola_rt.cell import Cell, CellError, load_cell, save_cell
from gondola_rt.interfaces import FrameTimeout

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class CalibrateOptionError(OptionError):
    """A bad `calibrate` option; the CLI turns it into a usage error."""


class CalibrationAborted(DriverError):
    """The arm faulted during the capture run (stop, lost connection); nothing was written."""


@dataclass(frozen=True)
class CalibrateRun:
    cell: Cell
    cameras: tuple[str, ...]
    host: str
    poses: int
    board: BoardSpec
    out: Path
    dry_run: bool
    seed: int
    settle_s: float
    max_rms_px: float


def resolve(args: argparse.Namespace) -> CalibrateRun:
    try:
        cell = load_cell(args.cal_cell)
    except CellError as e:
        raise CalibrateOptionError(str(e)) from None
    static = tuple(c.name for c in cell.cameras if not c.is_attached)
    names = static
    if args.cal_cameras:
        names = tuple(n.strip() for n in args.cal_cameras.split(",") if n.strip())
        bad = [n for n in names if n not in static]
        if bad:
            raise CalibrateOptionError(f"--cameras {','.join(bad)}: not static cameras of {cell.path.name} "
                                       f"(static: {', '.join(static)})")
    if not names:
        raise CalibrateOptionError(f"the cell {cell.path.name} has no static camera to calibrate")
    try:
        board = BoardSpec.parse(args.cal_board, args.cal_square_mm, args.cal_marker_mm, args.cal_dict)
        board.cv_board()  # the dictionary exists
    except (ValueError, ImportError) as e:
        raise CalibrateOptionError(str(e)) from None
    if args.cal_poses < 3 * len(names):
        raise CalibrateOptionError(f"--poses {args.cal_poses}: at least 3 per camera ({3 * len(names)} for "
                                   f"{len(names)} cameras; 8 per camera or more is better)")
    out = Path(args.cal_out) if args.cal_out else cell.path
    if out.is_dir():
        raise CalibrateOptionError(f"--out {str(out)!r} is a directory; give the cell file to write")
    return CalibrateRun(cell, names, args.cal_host or cell.robot.host, args.cal_poses, board, out,
                        bool(args.cal_dry_run), args.cal_seed, args.cal_settle, args.cal_max_rms)


# --- the procedure (devices injected) --------------------------------------------------------------


def capture(arm: Any, cameras: Any, planned: Sequence[PlannedPose], board: BoardSpec, *, settle_s: float = 0.5,
            min_corners: int = 6, say: Callable[[str], None] = print) -> list[Capture]:
    """Visit the planned poses; one Capture per pose reached (the measured TCP pose, detections)."""
    detector = charuco_detector(board)
    out: list[Capture] = []
    for k, p in enumerate(planned):
        tag = f"pose {k + 1}/{len(planned)} (for {p.camera})"
        if not arm.move_to(p.tcp_pose()):
            if getattr(arm, "fault", None):
                raise CalibrationAborted(f"{tag}: {arm.last_error}")
            say(f"{tag}: skipped, the arm did not reach it: {arm.last_error}")
            continue
        time.sleep(settle_s)
        obs = cameras.read()
        if isinstance(obs, FrameTimeout):
            obs = cameras.read()
        if isinstance(obs, FrameTimeout):
            say(f"{tag}: skipped, camera {obs.camera!r} gave no frame within {obs.waited_s:.1f} s")
            continue
        tool = kin.matrix_from_pose(arm.tcp_pose())  # as measured, not as planned
        dets = {}
        for i, name in enumerate(obs.camera_names):
            d = detect_board(obs.rgb[i], board, min_corners=min_corners, detector=detector)
            if d is not None:
                dets[name] = d
        seen = ", ".join(f"{n} ({len(d.ids)} corners)" for n, d in dets.items()) or "no camera"
        say(f"{tag}: board seen by {seen}")
        out.append(Capture(tool, dets))
    return out


def calibrate_cell(cell: Cell, captures: Sequence[Capture], board: BoardSpec,
                   names: Sequence[str]) -> tuple[CalibrationResult, Cell]:
    """Solve and return the result and the cell with the new world_from_camera of `names`."""
    res = solve_eye_to_hand(captures, {n: cell.camera(n).K for n in names}, board)
    new = cell
    for n, c in res.cameras.items():
        new = new.with_world_from_camera(n, c.world_from_camera)
    return res, new


def open_arm(r: CalibrateRun) -> Any:
    from gondola_rt.drivers.ur5 import UR5Arm

    return UR5Arm(r.cell, host=r.host, dry_run=r.dry_run)


def open_cameras(r: CalibrateRun, arm: Any) -> Any:
    from gondola_rt.drivers.realsense import RealSenseCameras

    return RealSenseCameras(r.cell, names=r.cameras, arm=arm)


def _planned_summary(r: CalibrateRun, planned: Sequence[PlannedPose]) -> str:
    return (f"calibrate: {len(planned)} capture poses for {', '.join(r.cameras)} with a {r.board.squares_x}x"
            f"{r.board.squares_y} board ({r.board.square * 1000:g} mm squares, {r.board.dictionary})")


def _report(r: CalibrateRun, res: CalibrationResult, say: Callable[[str], None]) -> bool:
    """Print the result; False when a camera's reprojection RMS is over --max-rms (not to be written)."""
    say(res.format())
    worst = max(res.cameras.values(), key=lambda c: c.reprojection_rms_px)
    if worst.reprojection_rms_px > r.max_rms_px:
        say(f"calibrate: NOT written: camera {worst.name} has a reprojection RMS of {worst.reprojection_rms_px:.2f} px "
            f"(> --max-rms {r.max_rms_px:g}); check the board is flat and rigidly mounted, the --board sizes match "
            "the print, and the cell's intrinsics")
        return False
    return True


def offline_dry_run(r: CalibrateRun, say: Callable[[str], None] = print) -> tuple[int, CalibrationResult]:
    """The dry run without a robot: the planned poses reached exactly, the captures rendered
    (`gondola_rt.cell.synthetic_board`) from the cell file's cameras, detected, solved and reported; nothing written."""
    from gondola_rt.cell.synthetic_board import BoardCameras, OfflineArm

    arm = OfflineArm(r.cell)
    q0 = arm.joints()
    planned = plan_poses(r.cell, r.poses, r.board, cameras=r.cameras, start_joints=q0,
                         rng=np.random.default_rng(r.seed))
    say(_planned_summary(r, planned) + " (offline: synthetic images of the board where the cell file puts the "
        "cameras, mounted nominally on the TCP)")
    cams = BoardCameras(r.cell, r.cameras, r.board, arm, rng=np.random.default_rng(r.seed))
    captures = capture(arm, cams, planned, r.board, settle_s=0.0, say=say)
    back = way_back(r.cell, planned, q0)
    say(f"calibrate --dry-run: then {len(back)} moves back to the start pose")
    res, _ = calibrate_cell(r.cell, captures, r.board, r.cameras)
    ok = _report(r, res, say)
    say(f"calibrate --dry-run (offline): nothing moved, nothing written; a run on the robot would "
        f"{'write world_from_camera into' if ok else 'refuse to write'} {r.out}")
    return EXIT_OK, res


def execute(r: CalibrateRun, say: Callable[[str], None] = print) -> int:
    """The whole procedure of the module docstring."""
    from gondola_rt.drivers.ur5 import URConnectionError

    try:
        arm_cm = open_arm(r)
    except (URConnectionError, ImportError) as e:
        if not r.dry_run:
            raise
        say(f"calibrate --dry-run: no robot to read ({e}); rehearsing offline")
        return offline_dry_run(r, say)[0]
    with arm_cm as arm:
        if arm.fault is not None:
            say(f"calibrate: the UR5 at {r.host} is not ready: {arm.fault}")
            return EXIT_FAILED
        q0 = arm.joints()
        planned = plan_poses(r.cell, r.poses, r.board, cameras=r.cameras, start_joints=q0,
                             rng=np.random.default_rng(r.seed))
        say(_planned_summary(r, planned))
        if r.dry_run:
            for k, p in enumerate(planned):
                if not arm.move_to(p.tcp_pose()):
                    say(f"  pose {k + 1}: refused: {arm.last_error}")
            say(f"calibrate --dry-run: the {len(arm.dry_run_log)} commands it would send (nothing moved, nothing written):")
            for line in arm.dry_run_log:
                say(f"  {line}")
            return EXIT_OK
        with open_cameras(r, arm) as cams:
            captures = capture(arm, cams, planned, r.board, settle_s=r.settle_s, say=say)
        for t in way_back(r.cell, planned, q0):
            if not arm.move_to(kin.pose_from_matrix(t)):
                say(f"calibrate: could not move back to the start pose: {arm.last_error}")
                break
    res, new = calibrate_cell(r.cell, captures, r.board, r.cameras)
    if not _report(r, res, say):
        return EXIT_FAILED
    path = save_cell(new, r.out)
    say(f"calibrate: wrote world_from_camera of {', '.join(res.cameras)} into {path}")
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    r = resolve(args)
    from gondola_rt.drivers.realsense import CameraError
    from gondola_rt.drivers.ur5 import URError

    try:
        return execute(r)
    except KeyboardInterrupt:
        print("calibrate: interrupted; the arm was stopped and the control script ended; nothing written",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except (CalibrationError, CalibrationAborted, URError, CameraError, CellError) as e:
        print(f"calibrate: {e}; nothing written", file=sys.stderr)
        return EXIT_FAILED
