"""The robot cell as data: cameras, workspace, table, limits, gripper and robot (`robot/*.json`).

The pybullet stand-in and the real drivers read the same file, so a calibrated real cell and its
stand-in see the same views. Loading validates every field and names the file, the field and
the expected form in the error, e.g.

    robot/cell_d435x3.json: cameras[1].world_from_camera must be a rigid 4x4 (got det 0.3)

Conventions (docs/architecture.md, "Frames"): world = the UR base frame, z up, metres; cameras use OpenCV
axes (x right, y down, z forward); `a_from_b` maps points in b to a. `table_height` is the z of
the physical table top; the fusion drops `z <= table_height + table_margin` (see
`fusion_table_height`) so depth noise on the table does not survive as obstacle points.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from gondola_rt.cell.kinematics import is_rigid
from gondola_rt.errors import CellError  # the cell room's root, re-exported as gondola_rt.cell.CellError
from gondola_rt.util.json_fields import field_path, is_int, is_number

FORMAT = "gondola-rt-cell/1"
BUILTIN_CELLS = {"d435x3": "cell_d435x3.json", "gembench4": "cell_gembench4.json"}


def robot_dir() -> Path:
    """The repository's robot/ folder (env GONDOLA_RT_ROBOT_DIR overrides it)."""
    env = os.environ.get("GONDOLA_RT_ROBOT_DIR")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parents[2] / "robot"  # editable install / source tree
    if here.is_dir():
        return here
    # a non-editable install has no robot/ beside it: look for a checkout around the cwd
    for d in (Path.cwd(), *Path.cwd().parents):
        if (d / "robot" / BUILTIN_CELLS["d435x3"]).is_file():
            return d / "robot"
    return here


# --- the dataclasses -----------------------------------------------------------------------------


def _frozen(a: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
    """A read-only float64 copy: a loaded cell is shared by drivers and must not drift."""
    if a is None:
        return None
    out = np.array(a, dtype=np.float64)
    out.setflags(write=False)
    return out


# eq=False: the fields hold numpy arrays, which have no single truth value for ==
@dataclass(frozen=True, eq=False)
class CameraSpec:
    """One camera. Static cameras have `world_from_camera`; a camera on the robot has
    `attached_to` (a URDF link) and `link_from_camera` instead (world pose follows the link)."""

    name: str
    serial: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 0.001
    depth_range: tuple[float, float] = (0.1, 4.0)  # valid depth (m); the sim's near/far planes
    world_from_camera: NDArray[np.float64] | None = None
    attached_to: str | None = None
    link_from_camera: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "world_from_camera", _frozen(self.world_from_camera))
        object.__setattr__(self, "link_from_camera", _frozen(self.link_from_camera))

    @property
    def intrinsics(self) -> NDArray[np.float64]:
        """(4,) fx fy cx cy."""
        return np.array([self.fx, self.fy, self.cx, self.cy])

    @property
    def K(self) -> NDArray[np.float64]:
        """3x3 OpenCV camera matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def is_attached(self) -> bool:
        return self.attached_to is not None


@dataclass(frozen=True, eq=False)
class WorkspaceSpec:
    """Axis-aligned box in the robot base frame: the fusion crop and the safety envelope."""

    min: NDArray[np.float64]
    max: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "min", _frozen(self.min))
        object.__setattr__(self, "max", _frozen(self.max))

    def contains(self, xyz: NDArray[np.float64]) -> bool:
        p = np.asarray(xyz, dtype=np.float64)
        return bool(np.all(p >= self.min) and np.all(p <= self.max))


@dataclass(frozen=True)
class Limits:
    """TCP motion limits the loop's safety envelope and both arms enforce."""

    tcp_speed: float  # m/s
    tcp_accel: float  # m/s^2
    tcp_angular_speed: float  # rad/s, for moves that are mostly rotation
    joint_speed: float  # rad/s for joint moves (home)
    joint_accel: float  # rad/s^2
    max_step: float  # m, longest TCP translation between two consecutive key poses
    max_step_angle: float  # rad, largest TCP rotation between two consecutive key poses


@dataclass(frozen=True)
class GripperSpec:
    model: str
    host: str
    port: int
    unit: int  # Modbus unit / slave id of the Compute Box
    width_min: float  # m
    width_max: float  # m
    force_min: float  # N
    force_max: float  # N
    default_force: float  # N
    speed: float  # m/s of the width while moving (sim)

    def clamp_width(self, w: float) -> float:
        return float(min(max(w, self.width_min), self.width_max))

    def clamp_force(self, f: float) -> float:
        return float(min(max(f, self.force_min), self.force_max))


@dataclass(frozen=True, eq=False)
class RobotSpec:
    model: str
    host: str
    urdf: Path  # resolved against the cell file's folder
    tcp_link: str
    tcp_offset: NDArray[np.float64]  # (6,) [x y z rx ry rz] for ur_rtde setTcp
    home_joints: NDArray[np.float64]  # (6,) radians

    def __post_init__(self) -> None:
        object.__setattr__(self, "tcp_offset", _frozen(self.tcp_offset))
        object.__setattr__(self, "home_joints", _frozen(self.home_joints))


@dataclass(frozen=True)
class LinkFilter:
    padding: float
    scale: float


@dataclass(frozen=True)
class SelfFilterSpec:
    """Per-link inflation of the robot shapes for the fusion self-filter (MoveIt style)."""

    padding: float
    scale: float
    gripper_links: tuple[str, ...]
    links: Mapping[str, LinkFilter] = field(default_factory=dict)

    def for_link(self, name: str) -> LinkFilter:
        return self.links.get(name, LinkFilter(self.padding, self.scale))


@dataclass(frozen=True, eq=False)
class Cell:
    name: str
    description: str
    path: Path | None
    cameras: tuple[CameraSpec, ...]
    workspace: WorkspaceSpec
    table_height: float
    table_margin: float
    limits: Limits
    gripper: GripperSpec
    robot: RobotSpec
    self_filter: SelfFilterSpec

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def fusion_table_height(self) -> float:
        """What to pass as the fusion's `table_height`: points at or below it are the table."""
        return self.table_height + self.table_margin

    def camera(self, name: str) -> CameraSpec:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"cell {self.name!r} has no camera {name!r} (has {list(self.camera_names)})")

    def intrinsics(self) -> NDArray[np.float64]:
        """(K,4) fx fy cx cy in camera order."""
        return np.stack([c.intrinsics for c in self.cameras])

    def with_world_from_camera(self, name: str, world_from_camera: NDArray[np.float64]) -> Cell:
        """A copy with one static camera's extrinsics replaced (calibration writes this back)."""
        t = np.asarray(world_from_camera, dtype=np.float64)
        ok, why = is_rigid(t)
        if not ok:
            raise CellError(f"world_from_camera for {name!r} must be a rigid 4x4 (got {why})")
        cam = self.camera(name)
        if cam.is_attached:
            raise CellError(f"camera {name!r} is attached to {cam.attached_to!r}; set link_from_camera")
        cams = tuple(replace(c, world_from_camera=t.copy()) if c.name == name else c for c in self.cameras)
        return replace(self, cameras=cams)


def world_from_camera_look_at(
    eye: NDArray[np.float64] | list[float],
    target: NDArray[np.float64] | list[float],
    up: NDArray[np.float64] | list[float] = (0.0, 0.0, 1.0),
) -> NDArray[np.float64]:
    """world_from_camera (OpenCV axes: z towards target, y down along -up) for a camera at eye."""
    eye_a, tgt = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    z = tgt - eye_a
    if np.linalg.norm(z) < 1e-9:
        raise CellError("look-at needs eye != target")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-6:
        raise CellError(f"look-at up {list(up)} is parallel to the viewing direction; pick another up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, eye_a
    return t


# --- validation ---------------------------------------------------------------------------------


class _V:
    """Reads typed fields out of JSON with errors that name the file and the field path."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, path: str, msg: str) -> CellError:
        return CellError(f"{self.where}: {path} {msg}")

    def obj(self, d: Any, path: str, required: set[str], optional: set[str] = frozenset()) -> dict:
        if not isinstance(d, dict):
            raise self.fail(path, f"must be an object (got {type(d).__name__})")
        missing = sorted(required - d.keys())
        if missing:
            raise self.fail(path, f"is missing {', '.join(missing)}")
        # keys starting with '_' are comments; anything else unknown is probably a typo
        unknown = sorted(k for k in d if k not in required | optional and not k.startswith("_"))
        if unknown:
            allowed = ", ".join(sorted(required | optional))
            raise self.fail(path, f"has unknown field(s) {', '.join(unknown)} (allowed: {allowed})")
        return d

    def num(self, d: dict, key: str, path: str, lo: float | None = None, hi: float | None = None,
            positive: bool = False, default: float | None = None) -> float:
        full = field_path(path, key)
        if key not in d:
            if default is None:
                raise self.fail(full, "is missing")
            return default
        v = d[key]
        if not is_number(v):
            raise self.fail(full, f"must be a finite number (got {v!r})")
        if positive and not v > 0:
            raise self.fail(full, f"must be > 0 (got {v})")
        if lo is not None and v < lo or hi is not None and v > hi:
            raise self.fail(full, f"must be in [{lo}, {hi}] (got {v})")
        return float(v)

    def int_(self, d: dict, key: str, path: str, lo: int, hi: int) -> int:
        full = field_path(path, key)
        v = d.get(key)
        if not is_int(v):
            raise self.fail(full, f"must be an integer (got {v!r})")
        if not lo <= v <= hi:
            raise self.fail(full, f"must be in [{lo}, {hi}] (got {v})")
        return v

    def str_(self, d: dict, key: str, path: str, default: str | None = None) -> str:
        full = field_path(path, key)
        if key not in d and default is not None:
            return default
        v = d.get(key)
        if not isinstance(v, str) or not v.strip():
            raise self.fail(full, f"must be a non-empty string (got {v!r})")
        return v

    def vec(self, d: dict, key: str, path: str, n: int) -> NDArray[np.float64]:
        full = field_path(path, key)
        v = d.get(key)
        if (
            not isinstance(v, list)
            or len(v) != n
            or not all(is_number(x) for x in v)
        ):
            raise self.fail(full, f"must be a list of {n} finite numbers (got {v!r})")
        return np.array(v, dtype=np.float64)

    def rigid(self, d: dict, key: str, path: str) -> NDArray[np.float64]:
        full = f"{path}.{key}"
        v = d.get(key)
        try:
            a = np.array(v, dtype=np.float64)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape != (4, 4):
            shape = None if a is None else a.shape
            raise self.fail(full, f"must be a 4x4 list of rows (got shape {shape})")
        ok, why = is_rigid(a)
        if not ok:
            raise self.fail(full, f"must be a rigid 4x4 (got {why})")
        return a


def _camera(v: _V, d: Any, path: str) -> CameraSpec:
    d = v.obj(
        d, path,
        {"name", "serial", "width", "height", "fx", "fy", "cx", "cy"},
        {"depth_scale", "depth_range", "world_from_camera", "attached_to", "link_from_camera"},
    )
    width = v.int_(d, "width", path, 16, 8192)
    height = v.int_(d, "height", path, 16, 8192)
    fx = v.num(d, "fx", path, positive=True)
    fy = v.num(d, "fy", path, positive=True)
    cx = v.num(d, "cx", path, lo=0.0, hi=float(width))
    cy = v.num(d, "cy", path, lo=0.0, hi=float(height))
    depth_scale = v.num(d, "depth_scale", path, positive=True, default=0.001)
    rng = (0.1, 4.0)
    if "depth_range" in d:
        r = v.vec(d, "depth_range", path, 2)
        if not 0 < r[0] < r[1]:
            raise v.fail(f"{path}.depth_range", f"must be [near, far] with 0 < near < far (got {r.tolist()})")
        rng = (float(r[0]), float(r[1]))
    attached = d.get("attached_to")
    if attached is None:
        if "link_from_camera" in d:
            raise v.fail(f"{path}.link_from_camera", "needs attached_to (the link it is given in)")
        if "world_from_camera" not in d:
            raise v.fail(path, "needs world_from_camera (a static camera) or attached_to + link_from_camera")
        wfc, lfc = v.rigid(d, "world_from_camera", path), None
    else:
        attached = v.str_(d, "attached_to", path)
        if "world_from_camera" in d:
            raise v.fail(f"{path}.world_from_camera", f"must be absent for a camera attached to {attached!r}")
        if "link_from_camera" not in d:
            raise v.fail(path, f"is attached to {attached!r} and needs link_from_camera")
        wfc, lfc = None, v.rigid(d, "link_from_camera", path)
    return CameraSpec(
        name=v.str_(d, "name", path), serial=v.str_(d, "serial", path), width=width, height=height,
        fx=fx, fy=fy, cx=cx, cy=cy, depth_scale=depth_scale, depth_range=rng,
        world_from_camera=wfc, attached_to=attached, link_from_camera=lfc,
    )


def cell_from_dict(data: Any, where: str = "<cell>", base_dir: Path | None = None) -> Cell:
    """Validate a parsed cell file. `where` names it in errors; `base_dir` resolves robot.urdf."""
    v = _V(where)
    top = v.obj(
        data, "cell",
        {"format", "name", "cameras", "workspace", "table_height", "limits", "gripper", "robot"},
        {"description", "table_margin", "self_filter"},
    )
    if top["format"] != FORMAT:
        raise v.fail("format", f"must be {FORMAT!r} (got {top['format']!r})")

    cams_raw = top["cameras"]
    if not isinstance(cams_raw, list) or not cams_raw:
        raise v.fail("cameras", "must be a non-empty list of camera objects")
    cams = tuple(_camera(v, c, f"cameras[{i}]") for i, c in enumerate(cams_raw))
    names = [c.name for c in cams]
    for i, n in enumerate(names):
        if names.index(n) != i:
            raise v.fail(f"cameras[{i}].name", f"must be unique ({n!r} is also cameras[{names.index(n)}])")

    ws = v.obj(top["workspace"], "workspace", {"min", "max"})
    wmin, wmax = v.vec(ws, "min", "workspace", 3), v.vec(ws, "max", "workspace", 3)
    if not np.all(wmin < wmax):
        raise v.fail("workspace", f"must have min < max on every axis (got min {wmin.tolist()}, max {wmax.tolist()})")
    table_height = v.num(top, "table_height", "")
    if not wmin[2] - 0.05 <= table_height < wmax[2]:
        raise v.fail("table_height", f"must lie inside the workspace z range {wmin[2]}..{wmax[2]} (got {table_height})")
    table_margin = v.num(top, "table_margin", "", lo=0.0, hi=0.05, default=0.005)

    lim = v.obj(top["limits"], "limits",
                {"tcp_speed", "tcp_accel", "tcp_angular_speed", "joint_speed", "joint_accel",
                 "max_step", "max_step_angle"})
    limits = Limits(
        tcp_speed=v.num(lim, "tcp_speed", "limits", lo=1e-3, hi=0.25),
        tcp_accel=v.num(lim, "tcp_accel", "limits", lo=1e-3, hi=0.5),
        tcp_angular_speed=v.num(lim, "tcp_angular_speed", "limits", lo=1e-3, hi=3.15),
        joint_speed=v.num(lim, "joint_speed", "limits", lo=1e-3, hi=3.15),
        joint_accel=v.num(lim, "joint_accel", "limits", lo=1e-3, hi=40.0),
        max_step=v.num(lim, "max_step", "limits", lo=1e-3, hi=2.0),
        max_step_angle=v.num(lim, "max_step_angle", "limits", lo=1e-3, hi=2 * math.pi),
    )

    g = v.obj(top["gripper"], "gripper",
              {"model", "host", "port", "unit", "width_range", "force_range"}, {"default_force", "speed"})
    wr, fr = v.vec(g, "width_range", "gripper", 2), v.vec(g, "force_range", "gripper", 2)
    if not 0 <= wr[0] < wr[1] <= 0.3:
        raise v.fail("gripper.width_range", f"must be [min, max] metres with 0 <= min < max <= 0.3 (got {wr.tolist()})")
    if not 0 < fr[0] <= fr[1] <= 500:
        raise v.fail("gripper.force_range",
                     f"must be [min, max] newtons with 0 < min <= max <= 500 (got {fr.tolist()})")
    default_force = v.num(g, "default_force", "gripper", lo=float(fr[0]), hi=float(fr[1]), default=float(fr[0]))
    gripper = GripperSpec(
        model=v.str_(g, "model", "gripper"), host=v.str_(g, "host", "gripper"),
        port=v.int_(g, "port", "gripper", 1, 65535), unit=v.int_(g, "unit", "gripper", 0, 255),
        width_min=float(wr[0]), width_max=float(wr[1]), force_min=float(fr[0]), force_max=float(fr[1]),
        default_force=default_force, speed=v.num(g, "speed", "gripper", lo=1e-3, hi=1.0, default=0.15),
    )

    r = v.obj(top["robot"], "robot", {"model", "host", "urdf", "home_joints"}, {"tcp_link", "tcp_offset"})
    urdf = Path(v.str_(r, "urdf", "robot"))
    if not urdf.is_absolute():
        urdf = ((base_dir or robot_dir()) / urdf).resolve()
    if not urdf.is_file():
        raise v.fail("robot.urdf", f"must name an existing URDF file relative to the cell file (not found: {urdf})")
    home = v.vec(r, "home_joints", "robot", 6)
    if np.any(np.abs(home) > 2 * math.pi):
        raise v.fail("robot.home_joints", f"must be within +-2*pi rad (got {home.tolist()})")
    tcp_offset = v.vec(r, "tcp_offset", "robot", 6) if "tcp_offset" in r else np.array([0, 0, 0.2, 0, 0, 0.0])
    robot = RobotSpec(
        model=v.str_(r, "model", "robot"), host=v.str_(r, "host", "robot"), urdf=urdf,
        tcp_link=v.str_(r, "tcp_link", "robot", default="tcp"), tcp_offset=tcp_offset, home_joints=home,
    )

    sf_raw = top.get("self_filter", {})
    sf = v.obj(sf_raw, "self_filter", set(), {"padding", "scale", "gripper_links", "links"})
    pad = v.num(sf, "padding", "self_filter", lo=0.0, hi=0.2, default=0.02)
    scale = v.num(sf, "scale", "self_filter", lo=0.5, hi=3.0, default=1.0)
    gl = sf.get("gripper_links", ["gripper_base_link", "left_finger_link", "right_finger_link"])
    if not isinstance(gl, list) or not all(isinstance(x, str) and x for x in gl):
        raise v.fail("self_filter.gripper_links", f"must be a list of link names (got {gl!r})")
    links_raw = sf.get("links", {})
    if not isinstance(links_raw, dict):
        raise v.fail("self_filter.links", f"must be an object of link name -> {{padding, scale}} (got {links_raw!r})")
    links = {}
    for ln, lv in links_raw.items():
        p = f"self_filter.links.{ln}"
        lv = v.obj(lv, p, set(), {"padding", "scale"})
        links[ln] = LinkFilter(v.num(lv, "padding", p, lo=0.0, hi=0.2, default=pad),
                               v.num(lv, "scale", p, lo=0.5, hi=3.0, default=scale))
    self_filter = SelfFilterSpec(padding=pad, scale=scale, gripper_links=tuple(gl), links=links)

    return Cell(
        name=v.str_(top, "name", ""), description=str(top.get("description", "")),
        path=None, cameras=cams, workspace=WorkspaceSpec(wmin, wmax), table_height=table_height,
        table_margin=table_margin, limits=limits, gripper=gripper, robot=robot, self_filter=self_filter,
    )


def resolve_cell_path(path_or_name: str | os.PathLike[str]) -> Path:
    """A built-in name ("d435x3", "gembench4") or a path to a cell JSON."""
    s = os.fspath(path_or_name)
    if s in BUILTIN_CELLS:
        return robot_dir() / BUILTIN_CELLS[s]
    p = Path(s)
    if p.suffix != ".json" and not p.exists():
        raise CellError(f"unknown cell {s!r}: use one of {sorted(BUILTIN_CELLS)} or a path to a .json cell file")
    return p


def load_cell(path_or_name: str | os.PathLike[str]) -> Cell:
    """Load and validate a cell file (or a built-in cell by name)."""
    path = resolve_cell_path(path_or_name)
    where = _display(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise CellError(f"{where}: cannot read cell file ({e.strerror or e})") from e
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise CellError(f"{where}: not valid JSON at line {e.lineno} column {e.colno}: {e.msg}") from e
    cell = cell_from_dict(data, where=where, base_dir=path.resolve().parent)
    return replace(cell, path=path.resolve())


def _display(path: Path) -> str:
    """robot/cell_x.json when it is in the robot folder, else the path as given."""
    try:
        return str(Path("robot") / path.resolve().relative_to(robot_dir().resolve()))
    except ValueError:
        return str(path)


# --- writing -------------------------------------------------------------------------------------


def _mat(t: NDArray[np.float64]) -> list[list[float]]:
    return [[round(float(x), 9) + 0.0 for x in row] for row in np.asarray(t)]  # +0.0: no "-0.0"


def cell_to_dict(cell: Cell, base_dir: Path | None = None) -> dict:
    """The JSON form of a cell; robot.urdf is written relative to `base_dir` when possible."""
    cams = []
    for c in cell.cameras:
        d: dict[str, Any] = {
            "name": c.name, "serial": c.serial, "width": c.width, "height": c.height,
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "depth_scale": c.depth_scale,
            "depth_range": list(c.depth_range),
        }
        if c.is_attached:
            d["attached_to"] = c.attached_to
            d["link_from_camera"] = _mat(c.link_from_camera)
        else:
            d["world_from_camera"] = _mat(c.world_from_camera)
        cams.append(d)
    urdf = cell.robot.urdf.resolve()
    if base_dir is not None and urdf.is_relative_to(base_dir.resolve()):
        urdf = urdf.relative_to(base_dir.resolve())  # next to the cell file: keep it movable
    sf = cell.self_filter
    lim = cell.limits
    g = cell.gripper
    return {
        "format": FORMAT,
        "name": cell.name,
        "description": cell.description,
        "robot": {
            "model": cell.robot.model, "host": cell.robot.host, "urdf": urdf.as_posix(),
            "tcp_link": cell.robot.tcp_link, "tcp_offset": [float(x) for x in cell.robot.tcp_offset],
            "home_joints": [float(x) for x in cell.robot.home_joints],
        },
        "gripper": {
            "model": g.model, "host": g.host, "port": g.port, "unit": g.unit,
            "width_range": [g.width_min, g.width_max], "force_range": [g.force_min, g.force_max],
            "default_force": g.default_force, "speed": g.speed,
        },
        "table_height": cell.table_height,
        "table_margin": cell.table_margin,
        "workspace": {"min": cell.workspace.min.tolist(), "max": cell.workspace.max.tolist()},
        "limits": {
            "tcp_speed": lim.tcp_speed, "tcp_accel": lim.tcp_accel,
            "tcp_angular_speed": lim.tcp_angular_speed, "joint_speed": lim.joint_speed,
            "joint_accel": lim.joint_accel, "max_step": lim.max_step, "max_step_angle": lim.max_step_angle,
        },
        "self_filter": {
            "padding": sf.padding, "scale": sf.scale, "gripper_links": list(sf.gripper_links),
            "links": {k: {"padding": lf.padding, "scale": lf.scale} for k, lf in sf.links.items()},
        },
        "cameras": cams,
    }


def _dumps(x: Any, indent: int = 0) -> str:
    """JSON with every list of plain numbers or strings on one line (so a 4x4 reads as 4 rows)."""
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(x, dict):
        if not x:
            return "{}"
        flat = json.dumps(x)
        if all(not isinstance(e, (dict, list)) for e in x.values()) and len(flat) < 60:
            return flat
        items = [f"{inner}{json.dumps(k)}: {_dumps(val, indent + 1)}" for k, val in x.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(x, list):
        if all(not isinstance(e, (dict, list)) for e in x):
            return "[" + ", ".join(json.dumps(e) for e in x) + "]"
        return "[\n" + ",\n".join(inner + _dumps(e, indent + 1) for e in x) + "\n" + pad + "]"
    return json.dumps(x)


def save_cell(cell: Cell, path: str | os.PathLike[str] | None = None) -> Path:
    """Write a cell (e.g. after calibration updated world_from_camera) atomically; returns the path.

    Defaults to the file it was loaded from. The result loads back to an equal cell.
    """
    out = Path(path) if path is not None else cell.path
    if out is None:
        raise CellError(f"cell {cell.name!r} was not loaded from a file; give a path to save it to")
    out = Path(out)
    text = _dumps(cell_to_dict(cell, base_dir=out.resolve().parent)) + "\n"
    # validate before replacing the file so a bad edit never clobbers a good cell
    cell_from_dict(json.loads(text), where=str(out), base_dir=out.resolve().parent)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    return out
