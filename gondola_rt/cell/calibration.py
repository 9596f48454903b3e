"""Eye-to-hand calibration of the static cameras with a ChArUco board on the gripper: the maths.

Pure functions on robot poses and board detections; the procedure that moves the arm and reads
the cameras is `gondola_rt.commands.calibrate` (`gondola-rt calibrate`). OpenCV (>= 4.7, the
`cv2.aruco.CharucoDetector` API) is imported lazily.

Frames (docs/architecture.md, "Frames"): world = the robot base. At capture i the controller reports the TCP pose
`base_from_tool_i`; the board is mounted rigidly on the tool (`tool_from_board`, unknown); camera
c is fixed (`camera_from_base = inv(world_from_camera)`, unknown). The chain

    camera_from_board_i = camera_from_base @ base_from_tool_i @ tool_from_board

is OpenCV's robot-world/hand-eye problem A_i X = Z B_i (`cv2.calibrateRobotWorldHandEye`) with
A_i = camera_from_board_i (the board's PnP pose), B_i = base_from_tool_i (the robot pose as
reported, not inverted: for a board on the hand seen by a fixed camera, OpenCV's "world" is the
board and its "gripper" is the robot base), X = board_from_tool and Z = camera_from_base.

`solve_eye_to_hand`: PnP per detection -> Shah's closed form per camera -> one Levenberg-Marquardt
refinement of every camera_from_base and the shared tool_from_board on the reprojection error
of all board corners -> the report: per camera the reprojection RMS / max (px), per camera pair
the board corners triangulated by the pair against where the robot chain puts them, and the
corners placed in the world by each camera's own PnP against the other's (mm).
A pose set whose rotations are all about one axis leaves the problem unsolvable
(`check_pose_diversity` raises `CalibrationError` saying so). `plan_poses` generates capture
poses inside the workspace, reachable along straight TCP lines, each showing the board to one camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gondola_rt.errors import CellError, OptionError
from gondola_rt.cell import kinematics as kin


class CalibrationError(CellError):
    """The captures cannot give a calibration; the message says what is missing and what to do."""


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("calibration needs OpenCV >= 4.7: pip install opencv-python-headless "
                          "(or gondola-rt[robot])") from e
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "CharucoDetector"):
        raise ImportError(f"calibration needs OpenCV >= 4.7 with cv2.aruco.CharucoDetector (found {cv2.__version__})")
    return cv2


# --- the board ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares_x x squares_y squares of `square` m, markers of `marker` m from
    the named cv2.aruco dictionary. Board frame (OpenCV): origin at the top-left board corner,
    x along the rows, y down the columns, z into the board (a camera facing it looks along +z)."""

    squares_x: int = 7
    squares_y: int = 5
    square: float = 0.04
    marker: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise CellError(f"a ChArUco board needs >= 3x3 squares (got {self.squares_x}x{self.squares_y})")
        if not 0 < self.marker < self.square:
            raise CellError(f"the marker ({self.marker} m) must be smaller than the square ({self.square} m) and > 0")
        if not self.dictionary.startswith("DICT_"):
            raise CellError(f"dictionary must be a cv2.aruco name such as DICT_5X5_100 (got {self.dictionary!r})")

    @classmethod
    def parse(cls, squares: str, square_mm: float, marker_mm: float, dictionary: str) -> "BoardSpec":
        """From CLI text: squares '7x5', sizes in mm."""
        try:
            sx, sy = (int(v) for v in squares.lower().split("x"))
        except ValueError:
            raise OptionError(f"--board {squares!r}: expected squares as COLSxROWS, e.g. 7x5") from None
        return cls(sx, sy, square_mm / 1000.0, marker_mm / 1000.0, dictionary)

    @property
    def num_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size(self) -> tuple[float, float]:
        return self.squares_x * self.square, self.squares_y * self.square

    def corners(self) -> NDArray[np.float64]:
        """(N,3) the inner chessboard corners in the board frame; row k is ChArUco corner id k."""
        n = self.squares_x - 1
        ids = np.arange(self.num_corners)
        return np.stack([(ids % n + 1) * self.square, (ids // n + 1) * self.square, np.zeros(len(ids))], axis=1)

    def outline(self) -> NDArray[np.float64]:
        """(4,3) the board's outer corners in the board frame."""
        w, h = self.size
        return np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], dtype=np.float64)

    def cv_board(self) -> Any:
        cv2 = _cv2()
        d = getattr(cv2.aruco, self.dictionary, None)
        if d is None:
            raise CellError(f"cv2.aruco has no dictionary {self.dictionary!r}")
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square, self.marker,
                                      cv2.aruco.getPredefinedDictionary(d))

    def render(self, px_per_square: int = 100, margin_px: int | None = None) -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
        """The printable board image (grey u8) and `image_from_board` (3x3): board metres (x, y, 1)
        to pixel coordinates (pixel centres at integers)."""
        m = px_per_square // 2 if margin_px is None else int(margin_px)
        size = (self.squares_x * px_per_square + 2 * m, self.squares_y * px_per_square + 2 * m)
        img = self.cv_board().generateImage(size, marginSize=m, borderBits=1)
        k = px_per_square / self.square
        return img, np.array([[k, 0, m - 0.5], [0, k, m - 0.5], [0, 0, 1.0]])


def default_tool_from_board(board: BoardSpec) -> NDArray[np.float64]:
    """The nominal mount: the board's centre on the TCP, its printed face looking along the tool's
    +z (away from the flange), board x along tool x. Only used to aim the capture poses; the
    calibration solves the real mount."""
    t = np.eye(4)
    t[:3, :3] = np.diag([1.0, -1.0, -1.0])  # board z (into the board) = -tool z
    w, h = board.size
    t[:3, 3] = -t[:3, :3] @ np.array([w / 2, h / 2, 0.0])
    return t


# --- detections ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Detection:
    """ChArUco corners found in one image: ids (M,) and pixel positions (M,2)."""

    ids: NDArray[np.int64]
    points: NDArray[np.float64]

    def __post_init__(self) -> None:
        ids, pts = np.asarray(self.ids).ravel(), np.asarray(self.points, dtype=np.float64).reshape(-1, 2)
        if len(ids) != len(pts):
            raise CellError(f"Detection: {len(ids)} ids but {len(pts)} points")
        object.__setattr__(self, "ids", ids.astype(np.int64))
        object.__setattr__(self, "points", pts)


def charuco_detector(board: BoardSpec) -> Any:
    """A `cv2.aruco.CharucoDetector` for the board (make one and reuse it across images)."""
    return _cv2().aruco.CharucoDetector(board.cv_board())


def detect_board(image: NDArray[np.uint8], board: BoardSpec, min_corners: int = 6, detector: Any = None) -> Detection | None:
    """ChArUco corners in an RGB or grey image; None when fewer than `min_corners` were found."""
    cv2 = _cv2()
    img = np.asarray(image)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    det = detector if detector is not None else charuco_detector(board)
    corners, ids, _, _ = det.detectBoard(np.ascontiguousarray(gray))
    if ids is None or len(ids) < min_corners:
        return None
    return Detection(ids.ravel(), corners.reshape(-1, 2))


def _rigid(rvec: ArrayLike, tvec: ArrayLike) -> NDArray[np.float64]:
    t = np.eye(4)
    t[:3, :3] = kin.matrix_from_rotvec(np.asarray(rvec, dtype=np.float64).ravel())
    t[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return t


def _project(k: NDArray[np.float64], p_cam: NDArray[np.float64]) -> NDArray[np.float64]:
    z = p_cam[:, 2:3]
    return (p_cam[:, :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)) * k[[0, 1], [0, 1]] + k[[0, 1], [2, 2]]


def _undistort(points: NDArray[np.float64], k: NDArray[np.float64], dist: NDArray[np.float64] | None) -> NDArray[np.float64]:
    """Observed pixels as an ideal pinhole with matrix k would have seen them."""
    if dist is None or not np.any(np.asarray(dist)):
        return points
    cv2 = _cv2()
    return cv2.undistortPoints(points.reshape(-1, 1, 2), k, np.asarray(dist, dtype=np.float64), P=k).reshape(-1, 2)


def board_pose(det: Detection, board: BoardSpec, k: ArrayLike, dist: ArrayLike | None = None) -> tuple[NDArray[np.float64], float]:
    """camera_from_board (4,4) from one detection (planar PnP, LM-refined) and its RMS error (px)."""
    cv2 = _cv2()
    k = np.asarray(k, dtype=np.float64)
    obj = board.corners()[det.ids]
    if len(obj) < 4 or np.linalg.matrix_rank(obj[:, :2] - obj[:, :2].mean(0), tol=1e-6) < 2:
        raise CalibrationError(f"a detection with {len(obj)} corners on one line cannot give the board's pose")
    pts = _undistort(det.points, k, None if dist is None else np.asarray(dist))
    ok, rvec, tvec = cv2.solvePnP(obj, pts, k, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError("solvePnP failed on a board detection")
    rvec, tvec = cv2.solvePnPRefineLM(obj, pts, k, None, rvec, tvec)
    t = _rigid(rvec, tvec)
    p_cam = obj @ t[:3, :3].T + t[:3, 3]
    rms = float(np.sqrt(np.mean(np.sum((_project(k, p_cam) - pts) ** 2, axis=1))))
    return t, rms


# --- captures, checks and the solver -------------------------------------------------------------------
@dataclass
class Capture:
    """One arm pose: the TCP pose the controller reported and what each camera detected."""

    base_from_tool: NDArray[np.float64]
    detections: dict[str, Detection] = field(default_factory=dict)


def check_pose_diversity(base_from_tool: Sequence[ArrayLike], what: str = "the captures", *, min_poses: int = 3,
                         min_angle_deg: float = 10.0, min_axis_spread: float = 0.1) -> None:
    """Raise CalibrationError when the robot poses cannot determine a hand-eye calibration: too
    few, barely rotating, or all rotations about one axis (which leaves the translation along
    that axis unobservable). `min_axis_spread`: the second to first principal spread of the
    angle-weighted relative rotation axes (~ the axes' angular spread in radians)."""
    rots = [np.asarray(t, dtype=np.float64)[:3, :3] for t in base_from_tool]
    if len(rots) < min_poses:
        raise CalibrationError(f"{what}: {len(rots)} usable captures; hand-eye calibration needs at least "
                               f"{min_poses} (better 10 or more) with the board detected")
    m = np.zeros((3, 3))
    largest = 0.0
    for a, b in combinations(rots, 2):
        rv = kin.rotvec_from_matrix(b @ a.T)  # relative rotation, axis in the base frame
        th = float(np.linalg.norm(rv))
        if th > 1e-9:
            m += th * th * np.outer(rv / th, rv / th)
            largest = max(largest, th)
    if math.degrees(largest) < min_angle_deg:
        raise CalibrationError(f"{what}: the poses barely rotate (largest relative rotation "
                               f"{math.degrees(largest):.1f} deg < {min_angle_deg:g} deg); tilt the board between captures")
    w, v = np.linalg.eigh(m)  # ascending
    spread = math.sqrt(max(w[1], 0.0) / w[2])
    if spread < min_axis_spread:
        # sign fixed by the largest component; rounded and + 0.0 so a tiny negative prints as 0.00, not -0.00
        axis = np.round(v[:, 2] * np.sign(v[np.argmax(np.abs(v[:, 2])), 2]), 2) + 0.0
        raise CalibrationError(
            f"{what}: degenerate pose set: every rotation between the {len(rots)} poses is about one axis "
            f"(~[{axis[0]:.2f} {axis[1]:.2f} {axis[2]:.2f}] in the base frame, axis spread {spread:.3f} < "
            f"{min_axis_spread:g}), so the calibration is not determined; add poses rotated about at least two "
            "non-parallel axes (gondola-rt calibrate generates such poses)")


@dataclass(frozen=True)
class CameraCalibration:
    name: str
    world_from_camera: NDArray[np.float64]
    views: int  # captures in which the board was detected
    corners: int  # corner observations used
    reprojection_rms_px: float  # of the calibrated chain (robot pose -> board -> camera)
    reprojection_max_px: float
    pnp_rms_px: float  # mean over views of the per-view PnP fit (detection quality)


@dataclass(frozen=True)
class PairConsistency:
    cameras: tuple[str, str]
    views: int  # captures both cameras detected the board in
    corners: int  # corners both saw
    triangulated_rms_mm: float  # corners triangulated by the pair vs the robot chain's corners
    triangulated_max_mm: float
    pnp_rms_mm: float  # corners in the world from camera a's PnP vs camera b's


@dataclass(frozen=True)
class CalibrationResult:
    cameras: dict[str, CameraCalibration]
    tool_from_board: NDArray[np.float64]
    pairs: tuple[PairConsistency, ...]
    captures: int
    iterations: int

    def max_reprojection_rms_px(self) -> float:
        return max(c.reprojection_rms_px for c in self.cameras.values())

    def format(self) -> str:
        lines = [f"calibration from {self.captures} captures ({self.iterations} refinement iterations):"]
        for c in self.cameras.values():
            t = c.world_from_camera[:3, 3]
            lines.append(f"  camera {c.name}: {c.views} views, {c.corners} corners, reprojection RMS "
                         f"{c.reprojection_rms_px:.2f} px (max {c.reprojection_max_px:.2f}), PnP RMS {c.pnp_rms_px:.2f} px, "
                         f"position [{t[0]:.4f} {t[1]:.4f} {t[2]:.4f}] m")
        for p in self.pairs:
            lines.append(f"  {p.cameras[0]} / {p.cameras[1]}: {p.views} shared views, {p.corners} corners: triangulated "
                         f"vs robot {p.triangulated_rms_mm:.2f} mm RMS (max {p.triangulated_max_mm:.2f}), PnP vs PnP "
                         f"{p.pnp_rms_mm:.2f} mm RMS")
        if not self.pairs and len(self.cameras) > 1:
            lines.append("  no capture was seen by two cameras: no cross-camera check")
        b = self.tool_from_board[:3, 3]
        lines.append(f"  board mount (tool_from_board) translation [{b[0]:.4f} {b[1]:.4f} {b[2]:.4f}] m")
        return "\n".join(lines)


@dataclass
class _Obs:
    """One camera's corner observations, flattened (one row per corner)."""

    view: NDArray[np.int64]  # capture index
    board_pts: NDArray[np.float64]  # (M,3) board frame
    pixels: NDArray[np.float64]  # (M,2) undistorted
    b_rot: NDArray[np.float64]  # (M,3,3) base_from_tool rotation of the capture
    b_t: NDArray[np.float64]  # (M,3)


def _vec(t: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.concatenate([kin.rotvec_from_matrix(t[:3, :3]), t[:3, 3]])


def _mat(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return _rigid(v[:3], v[3:6])


def _residuals(params: NDArray[np.float64], obs: list[_Obs], ks: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    y = _mat(params[-6:])  # tool_from_board
    out = []
    for c, (o, k) in enumerate(zip(obs, ks)):
        x = _mat(params[6 * c: 6 * c + 6])  # camera_from_base
        p_tool = o.board_pts @ y[:3, :3].T + y[:3, 3]
        p_base = np.einsum("mij,mj->mi", o.b_rot, p_tool) + o.b_t
        p_cam = p_base @ x[:3, :3].T + x[:3, 3]
        out.append((_project(k, p_cam) - o.pixels).ravel())
    return np.concatenate(out)


def _levenberg_marquardt(params: NDArray[np.float64], obs: list[_Obs], ks: list[NDArray[np.float64]],
                         max_iter: int = 50, tol: float = 1e-10) -> tuple[NDArray[np.float64], int]:
    """Minimise the reprojection error (numeric Jacobian: a few dozen parameters)."""
    p = params.copy()
    r = _residuals(p, obs, ks)
    cost = float(r @ r)
    lam = 1e-3
    it = 0
    for it in range(1, max_iter + 1):
        jac = np.empty((len(r), len(p)))
        for j in range(len(p)):
            h = 1e-6 * max(1.0, abs(p[j]))
            dp = p.copy()
            dp[j] += h
            jac[:, j] = (_residuals(dp, obs, ks) - r) / h
        jtj, jtr = jac.T @ jac, jac.T @ r
        improved = False
        for _ in range(10):
            a = jtj + lam * np.diag(np.diag(jtj) + 1e-12)
            step = np.linalg.solve(a, -jtr)
            cand = p + step
            rc = _residuals(cand, obs, ks)
            c2 = float(rc @ rc)
            if c2 < cost:
                done = cost - c2 < tol * max(cost, 1e-12) or np.linalg.norm(step) < 1e-12
                p, r, cost, lam, improved = cand, rc, c2, max(lam / 10, 1e-9), True
                break
            lam *= 10
        if not improved or done:
            break
    return p, it


def _shah(a_list: list[NDArray[np.float64]], b_list: list[NDArray[np.float64]]) -> tuple[NDArray, NDArray]:
    """(board_from_tool, camera_from_base) from A_i = camera_from_board_i, B_i = base_from_tool_i."""
    cv2 = _cv2()
    r_bw, t_bw, r_gc, t_gc = cv2.calibrateRobotWorldHandEye(
        [a[:3, :3] for a in a_list], [a[:3, 3].reshape(3, 1) for a in a_list],
        [b[:3, :3] for b in b_list], [b[:3, 3].reshape(3, 1) for b in b_list],
        method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    x, z = np.eye(4), np.eye(4)
    x[:3, :3], x[:3, 3] = r_bw, np.ravel(t_bw)
    z[:3, :3], z[:3, 3] = r_gc, np.ravel(t_gc)
    return x, z


def solve_eye_to_hand(
    captures: Sequence[Capture],
    intrinsics: Mapping[str, ArrayLike],
    board: BoardSpec,
    *,
    distortion: Mapping[str, ArrayLike] | None = None,
    min_views: int = 3,
    refine: bool = True,
    max_iter: int = 50,
    max_pnp_rms_px: float = 3.0,
) -> CalibrationResult:
    """world_from_camera for every camera in `intrinsics` (name -> 3x3 K) from the captures.

    A detection whose own PnP fit is worse than `max_pnp_rms_px` (a misdetection, motion blur) or
    whose corners lie on one line is left out. Raises CalibrationError naming the camera when it
    saw the board too rarely or from a degenerate set of poses."""
    names = list(intrinsics)
    ks = {n: np.asarray(intrinsics[n], dtype=np.float64) for n in names}
    dist = {n: (None if distortion is None or n not in distortion else np.asarray(distortion[n])) for n in names}
    corners = board.corners()
    pnp: dict[str, dict[int, tuple[NDArray, float]]] = {n: {} for n in names}
    for i, cap in enumerate(captures):
        for n, det in cap.detections.items():
            if n not in pnp:
                continue
            try:
                pose, rms = board_pose(det, board, ks[n], dist[n])
            except CalibrationError:  # collinear corners
                continue
            if rms <= max_pnp_rms_px:
                pnp[n][i] = (pose, rms)
    missing = [f"{n!r} ({len(pnp[n])} of {len(captures)})" for n in names if len(pnp[n]) < min_views]
    if missing:
        raise CalibrationError(f"too few board detections for camera(s) {', '.join(missing)}; each needs >= "
                               f"{min_views}: check the camera faces the capture poses, the lighting and the --board "
                               "parameters")
    init_x: dict[str, NDArray] = {}
    init_y = None
    for n in sorted(names, key=lambda n: -len(pnp[n])):
        views = sorted(pnp[n])
        check_pose_diversity([captures[i].base_from_tool for i in views], f"camera {n!r}")
        board_from_tool, cam_from_base = _shah([pnp[n][i][0] for i in views], [captures[i].base_from_tool for i in views])
        init_x[n] = cam_from_base
        if init_y is None:  # the camera with the most views gives the shared board mount
            init_y = kin.inv_rigid(board_from_tool)
    assert init_y is not None

    obs: list[_Obs] = []
    for n in names:
        rows = [(i, cap.detections[n]) for i, cap in enumerate(captures) if i in pnp[n]]
        view = np.concatenate([np.full(len(d.ids), i) for i, d in rows])
        b = np.stack([captures[i].base_from_tool for i in view])
        obs.append(_Obs(view, corners[np.concatenate([d.ids for _, d in rows])],
                        np.concatenate([_undistort(d.points, ks[n], dist[n]) for _, d in rows]), b[:, :3, :3], b[:, :3, 3]))
    params = np.concatenate([*(_vec(init_x[n]) for n in names), _vec(init_y)])
    iters = 0
    if refine:
        params, iters = _levenberg_marquardt(params, obs, [ks[n] for n in names], max_iter=max_iter)
    y = _mat(params[-6:])
    res = _residuals(params, obs, [ks[n] for n in names]).reshape(-1, 2)
    cams: dict[str, CameraCalibration] = {}
    start = 0
    for c, n in enumerate(names):
        m = len(obs[c].view)
        e = np.linalg.norm(res[start:start + m], axis=1)
        start += m
        cams[n] = CameraCalibration(
            name=n, world_from_camera=kin.inv_rigid(_mat(params[6 * c: 6 * c + 6])), views=len(pnp[n]), corners=m,
            reprojection_rms_px=float(np.sqrt(np.mean(e ** 2))), reprojection_max_px=float(e.max()),
            pnp_rms_px=float(np.mean([v[1] for v in pnp[n].values()])))
    pairs = tuple(p for a, b in combinations(names, 2)
                  if (p := _pair(a, b, captures, cams, pnp, ks, dist, board, y)) is not None)
    return CalibrationResult(cams, y, pairs, len(captures), iters)


def _pair(a: str, b: str, captures: Sequence[Capture], cams: dict[str, CameraCalibration], pnp: dict,
          ks: dict, dist: dict, board: BoardSpec, tool_from_board: NDArray) -> PairConsistency | None:
    cv2 = _cv2()
    shared = sorted(set(pnp[a]) & set(pnp[b]))
    if not shared:
        return None
    corners = board.corners()
    proj = {n: ks[n] @ kin.inv_rigid(cams[n].world_from_camera)[:3] for n in (a, b)}
    tri_err, pnp_err = [], []
    for i in shared:
        da, db = captures[i].detections[a], captures[i].detections[b]
        ids, ia, ib = np.intersect1d(da.ids, db.ids, return_indices=True)
        if len(ids) == 0:
            continue
        pa = _undistort(da.points, ks[a], dist[a])[ia]
        pb = _undistort(db.points, ks[b], dist[b])[ib]
        h = cv2.triangulatePoints(proj[a], proj[b], pa.T.astype(np.float64), pb.T.astype(np.float64))
        tri = (h[:3] / h[3]).T
        chain = captures[i].base_from_tool @ tool_from_board
        truth = corners[ids] @ chain[:3, :3].T + chain[:3, 3]
        tri_err.append(np.linalg.norm(tri - truth, axis=1))
        wa = cams[a].world_from_camera @ pnp[a][i][0]
        wb = cams[b].world_from_camera @ pnp[b][i][0]
        pnp_err.append(np.linalg.norm((corners[ids] @ wa[:3, :3].T + wa[:3, 3]) - (corners[ids] @ wb[:3, :3].T + wb[:3, 3]),
                                      axis=1))
    if not tri_err:
        return None
    t, q = np.concatenate(tri_err) * 1e3, np.concatenate(pnp_err) * 1e3
    return PairConsistency((a, b), len(shared), len(t), float(np.sqrt(np.mean(t ** 2))), float(t.max()),
                           float(np.sqrt(np.mean(q ** 2))))


# --- capture poses ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlannedPose:
    camera: str  # the camera this pose shows the board to
    base_from_tool: NDArray[np.float64]
    joints: NDArray[np.float64]  # the IK solution the straight line from the previous pose ends in

    def tcp_pose(self) -> NDArray[np.float64]:
        """[x y z qx qy qz qw] for Arm.move_to."""
        return kin.pose_from_matrix(self.base_from_tool)


def way_back(cell: Any, planned: Sequence[PlannedPose], start_joints: ArrayLike) -> list[NDArray[np.float64]]:
    """TCP poses (4x4) that lead from the last planned pose back to the start along straight lines:
    back through the planned poses in reverse (each of those lines was followable forwards) until
    the start is reachable from one of them. [] when there is nothing to go back from."""
    if not planned:
        return []
    flange_from_tcp = kin.matrix_from_ur_pose(cell.robot.tcp_offset)
    q_start = np.asarray(start_joints, dtype=np.float64)
    start = kin.tcp_from_joints(q_start, flange_from_tcp)
    route: list[NDArray[np.float64]] = []
    for p in reversed(planned):
        route.append(p.base_from_tool)
        try:
            kin.line_ik_path(p.joints, p.base_from_tool, start, flange_from_tcp, pos_step=0.01, ang_step=0.05,
                             max_jump=0.3)
        except kin.LineIKError:
            continue
        return [*route[1:], start]
    return [*route[1:], start]  # back along the whole forward path: its first line started at the start


def board_visible(board: BoardSpec, world_from_board: NDArray, cam: Any, *, margin: float = 0.05,
                  max_obliquity_deg: float = 60.0) -> bool:
    """The whole board is in front of the camera, inside the image (with a margin) and not too oblique."""
    cam_from_board = kin.inv_rigid(np.asarray(cam.world_from_camera)) @ world_from_board
    p = board.outline() @ cam_from_board[:3, :3].T + cam_from_board[:3, 3]
    if np.any(p[:, 2] < max(cam.depth_range[0], 0.05) + 0.05) or np.any(p[:, 2] > cam.depth_range[1]):
        return False
    uv = _project(cam.K, p)
    mx, my = margin * cam.width, margin * cam.height
    if np.any(uv[:, 0] < mx) or np.any(uv[:, 0] > cam.width - mx) or np.any(uv[:, 1] < my) or np.any(uv[:, 1] > cam.height - my):
        return False
    centre = cam_from_board[:3, :3] @ np.array([*np.asarray(board.size) / 2, 0.0]) + cam_from_board[:3, 3]
    normal_towards_camera = -cam_from_board[:3, 2]  # the printed face looks along board -z
    cos = float(normal_towards_camera @ (-centre) / np.linalg.norm(centre))
    return cos > math.cos(math.radians(max_obliquity_deg))


def _random_tilt(rng: np.random.Generator, n: NDArray, max_deg: float) -> NDArray:
    """n rotated by a random angle <= max_deg about a random axis perpendicular to it."""
    a = rng.normal(size=3)
    a -= a @ n * n
    a /= np.linalg.norm(a)
    return kin.matrix_from_rotvec(a * math.radians(rng.uniform(0.3, 1.0) * max_deg)) @ n


def plan_poses(
    cell: Any,
    n: int,
    board: BoardSpec,
    *,
    cameras: Sequence[str] | None = None,
    tool_from_board: NDArray[np.float64] | None = None,
    start_joints: ArrayLike | None = None,
    rng: np.random.Generator | None = None,
    max_tilt_deg: float = 30.0,
    max_roll_deg: float = 45.0,
    attempts: int = 3000,
) -> list[PlannedPose]:
    """`n` capture poses, grouped by camera (every static camera of the cell, or `cameras`), each
    showing the whole board to its camera (by the cell's current `world_from_camera`, a prior),
    with the TCP inside the workspace and reachable along a straight TCP line from the previous
    pose (the first from `start_joints`, default home), with the board tilted and rolled at
    random so the rotations span several axes. CalibrationError when a camera gets no pose."""
    rng = np.random.default_rng(0) if rng is None else rng
    specs = [c for c in cell.cameras if not c.is_attached and (cameras is None or c.name in cameras)]
    if cameras is not None:
        unknown = set(cameras) - {c.name for c in specs}
        if unknown:
            raise CalibrationError(f"camera(s) {sorted(unknown)} are not static cameras of cell {cell.name!r}")
    if not specs:
        raise CalibrationError(f"cell {cell.name!r} has no static camera to calibrate")
    if n < 3 * len(specs):
        raise CalibrationError(f"--poses {n}: at least 3 per camera ({3 * len(specs)} for {len(specs)} cameras)")
    y = default_tool_from_board(board) if tool_from_board is None else np.asarray(tool_from_board, dtype=np.float64)
    flange_from_tcp = kin.matrix_from_ur_pose(cell.robot.tcp_offset)
    q = np.asarray(cell.robot.home_joints if start_joints is None else start_joints, dtype=np.float64)
    t_prev = kin.tcp_from_joints(q, flange_from_tcp)
    ws = cell.workspace
    lo = np.array([ws.min[0] + 0.1, ws.min[1] + 0.1, cell.table_height + 0.2])
    hi = np.array([ws.max[0] - 0.1, ws.max[1] - 0.1, min(ws.max[2] - 0.1, cell.table_height + 0.55)])
    counts = [n // len(specs) + (1 if i < n % len(specs) else 0) for i in range(len(specs))]
    out: list[PlannedPose] = []
    for cam, count in zip(specs, counts):
        eye = np.asarray(cam.world_from_camera)[:3, 3]
        for _ in range(count):
            for _try in range(attempts):
                centre = rng.uniform(lo, hi)
                facing = _random_tilt(rng, (eye - centre) / np.linalg.norm(eye - centre), max_tilt_deg)
                z = -facing
                x = np.cross([0.0, 0.0, 1.0], z)
                x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
                x = kin.matrix_from_rotvec(z * math.radians(rng.uniform(-max_roll_deg, max_roll_deg))) @ x
                wfb = np.eye(4)
                wfb[:3, 0], wfb[:3, 1], wfb[:3, 2] = x, np.cross(z, x), z
                wfb[:3, 3] = centre - wfb[:3, :3] @ np.array([*np.asarray(board.size) / 2, 0.0])
                tool = wfb @ kin.inv_rigid(y)
                if not ws.contains(tool[:3, 3]) or not board_visible(board, wfb, cam):
                    continue
                try:
                    path = kin.line_ik_path(q, t_prev, tool, flange_from_tcp, pos_step=0.01, ang_step=0.05, max_jump=0.3)
                except kin.LineIKError:
                    continue
                q, t_prev = path[-1], tool
                out.append(PlannedPose(cam.name, tool, q.copy()))
                break
            else:
                raise CalibrationError(
                    f"no reachable capture pose shows the board to camera {cam.name!r} after {attempts} tries: check "
                    f"its world_from_camera in the cell file (a rough prior is enough), the workspace and the board size")
    return out
