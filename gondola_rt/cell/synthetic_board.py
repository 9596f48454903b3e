"""Synthetic ChArUco captures: the board on the tool as the cell's cameras would see it.

`render_board` warps the printable board (`BoardSpec.render`) into a camera by the homography of
its pose (K [r1 r2 t]), on a mid-grey background, with a slight blur and sensor noise: what the
real detector (`calibration.detect_board`) can run on. `BoardCameras` is a `Cameras` that renders
the board wherever an arm's TCP is; `OfflineArm` is an arm that is wherever it was last sent. With
both, `gondola-rt calibrate --dry-run` rehearses the whole procedure (poses, detection, solver,
report) without a robot; the tests use them to check the solver against a known truth.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gondola_rt.cell import kinematics as kin
from gondola_rt.cell.calibration import BoardSpec, _cv2, default_tool_from_board
from gondola_rt.interfaces import Observation

BACKGROUND = 110  # grey level around the board


def render_board(board: BoardSpec, cam: Any, world_from_camera: ArrayLike, world_from_board: ArrayLike,
                 rng: np.random.Generator, board_img: tuple[NDArray[np.uint8], NDArray[np.float64]] | None = None,
                 noise: float = 2.0) -> NDArray[np.uint8]:
    """The board as camera `cam` (a CameraSpec: K, width, height) sees it: grey u8 (H, W).
    `board_img`: a `board.render(...)` to reuse across calls."""
    cv2 = _cv2()
    img, image_from_board = board_img or board.render(80)
    cfb = kin.inv_rigid(np.asarray(world_from_camera, dtype=np.float64)) @ np.asarray(world_from_board, dtype=np.float64)
    out = np.full((cam.height, cam.width), BACKGROUND, np.uint8)
    if cfb[2, 2] > 0.1 and np.all((board.outline() @ cfb[:3, :3].T + cfb[:3, 3])[:, 2] > 0.1):  # facing, in front
        h = cam.K @ np.column_stack([cfb[:3, 0], cfb[:3, 1], cfb[:3, 3]]) @ np.linalg.inv(image_from_board)
        out = cv2.warpPerspective(img, h, (cam.width, cam.height), flags=cv2.INTER_AREA,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND)
    out = cv2.GaussianBlur(out, (3, 3), 0.6).astype(np.float64) + rng.normal(0, noise, out.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


class OfflineArm:
    """An `Arm` for rehearsals: every move succeeds at once and the TCP is where it was sent."""

    fault = None
    last_error = None

    def __init__(self, cell: Any, start_joints: ArrayLike | None = None) -> None:
        q = np.asarray(cell.robot.home_joints if start_joints is None else start_joints, dtype=np.float64)
        self._q = q
        self._pose = kin.pose_from_matrix(kin.tcp_from_joints(q, kin.matrix_from_ur_pose(cell.robot.tcp_offset)))
        self.moves: list[NDArray[np.float64]] = []

    def joints(self) -> NDArray[np.float64]:
        return self._q.copy()

    def tcp_pose(self) -> NDArray[np.float64]:
        return self._pose.copy()

    def move_to(self, pose: ArrayLike, speed: float | None = None, accel: float | None = None) -> bool:
        self._pose = np.asarray(pose, dtype=np.float64).copy()
        self.moves.append(self._pose.copy())
        return True

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


class BoardCameras:
    """`Cameras` that see the board on the tool where `arm.tcp_pose()` says it is.

    `world_from_camera` (name -> 4x4) are the true camera poses (default: the cell file's) and
    `tool_from_board` the true mount (default: the nominal one)."""

    def __init__(self, cell: Any, names: Sequence[str], board: BoardSpec, arm: Any, *,
                 world_from_camera: Mapping[str, ArrayLike] | None = None, tool_from_board: ArrayLike | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.specs = [cell.camera(n) for n in names]
        self.board, self.arm = board, arm
        self.truth = {c.name: np.asarray(c.world_from_camera if world_from_camera is None else world_from_camera[c.name],
                                         dtype=np.float64) for c in self.specs}
        self.tool_from_board = (default_tool_from_board(board) if tool_from_board is None
                                else np.asarray(tool_from_board, dtype=np.float64))
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.board_img = board.render(80)
        self.reads = 0

    def read(self) -> Observation:
        wfb = kin.matrix_from_pose(self.arm.tcp_pose()) @ self.tool_from_board
        grey = [render_board(self.board, c, self.truth[c.name], wfb, self.rng, self.board_img) for c in self.specs]
        self.reads += 1
        k = len(self.specs)
        return Observation(
            rgb=np.stack([np.repeat(g[..., None], 3, axis=2) for g in grey]),
            depth=np.zeros((k, *grey[0].shape), np.uint16), intrinsics=np.stack([c.intrinsics for c in self.specs]),
            world_from_camera=np.stack([np.asarray(c.world_from_camera) for c in self.specs]),
            world_from_link=np.zeros((0, 4, 4)), joints=self.arm.joints(), gripper_width=float("nan"),
            timestamp=float(self.reads), camera_names=tuple(c.name for c in self.specs))

    def close(self) -> None:
        pass

    def __enter__(self) -> "BoardCameras":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
