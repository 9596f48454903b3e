"""The robot as the fusion self-filter sees it: one primitive per link, from the URDF.

The URDF (`robot/ur5_rg6.urdf`) gives every link one collision primitive. Here a cylinder becomes
a capsule along its z axis (radius, half length) and a box stays a box (half extents), each with
the cell's per-link padding and scale and a gripper flag (gripper points are labelled 1, arm
points are removed). `RobotPoser` turns joint angles and a gripper width into world_from_link
(L,4,4) by walking the URDF's joint tree with numpy, so the real robot (no pybullet) and the
stand-in report the same link poses.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gondola_rt.errors import CellError
from gondola_rt.cell.kinematics import JOINT_NAMES

if TYPE_CHECKING:
    from gondola_rt.cell.cell_file import Cell, SelfFilterSpec

SHAPE_CAPSULE = 0  # same values as gondola_rt._core.SHAPE_CAPSULE / SHAPE_BOX
SHAPE_BOX = 1
FINGER_JOINTS = ("left_finger_joint", "right_finger_joint")  # each = gripper width / 2


class UrdfError(CellError):
    pass


def _floats(s: str | None, n: int, default: float, where: str) -> NDArray[np.float64]:
    if s is None:
        return np.full(n, default)
    try:
        v = np.array([float(x) for x in s.split()])
    except ValueError as e:
        raise UrdfError(f"{where}: expected {n} numbers, got {s!r}") from e
    if v.shape != (n,):
        raise UrdfError(f"{where}: expected {n} numbers, got {s!r}")
    return v


def _rpy(r: float, p: float, y: float) -> NDArray[np.float64]:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _origin(el: ET.Element | None, where: str) -> NDArray[np.float64]:
    t = np.eye(4)
    if el is None:
        return t
    t[:3, 3] = _floats(el.get("xyz"), 3, 0.0, f"{where} origin xyz")
    t[:3, :3] = _rpy(*_floats(el.get("rpy"), 3, 0.0, f"{where} origin rpy"))
    return t


def _axis_rotation(axis: NDArray[np.float64], angle: float) -> NDArray[np.float64]:
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    C = 1 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    type: str  # revolute, continuous, prismatic, fixed
    parent: str
    child: str
    origin: NDArray[np.float64]  # parent_from_joint at q = 0
    axis: NDArray[np.float64]
    lower: float
    upper: float
    velocity: float
    effort: float

    def motion(self, q: float) -> NDArray[np.float64]:
        """joint_from_child for joint value q."""
        t = np.eye(4)
        if self.type in ("revolute", "continuous"):
            t[:3, :3] = _axis_rotation(self.axis, q)
        elif self.type == "prismatic":
            t[:3, 3] = self.axis * q
        return t


@dataclass(frozen=True)
class UrdfCollision:
    link: str
    geometry: str  # cylinder, box, sphere
    link_from_shape: NDArray[np.float64]
    dims: NDArray[np.float64]  # cylinder (radius, length), box (sx, sy, sz), sphere (radius,)


@dataclass(frozen=True)
class RobotDescription:
    """What gondola-rt needs of a URDF: the joint tree and each link's collision primitives."""

    path: Path
    name: str
    root: str
    links: tuple[str, ...]  # root first, then parents before children
    joints: Mapping[str, UrdfJoint]  # by joint name
    parent_joint: Mapping[str, str]  # child link -> joint name
    collisions: Mapping[str, tuple[UrdfCollision, ...]]

    def joint(self, name: str) -> UrdfJoint:
        if name not in self.joints:
            raise UrdfError(f"{self.path}: no joint {name!r} (has {sorted(self.joints)})")
        return self.joints[name]

    def world_from_links(self, values: Mapping[str, float]) -> dict[str, NDArray[np.float64]]:
        """root_from_link for every link, with joint values by name (missing ones are 0)."""
        out = {self.root: np.eye(4)}
        for link in self.links[1:]:
            j = self.joints[self.parent_joint[link]]
            out[link] = out[j.parent] @ j.origin @ j.motion(float(values.get(j.name, 0.0)))
        return out

    def fixed_transform(self, ancestor: str, link: str) -> NDArray[np.float64]:
        """ancestor_from_link through fixed joints only (e.g. wrist_3_link -> tcp)."""
        t = np.eye(4)
        cur = link
        while cur != ancestor:
            if cur not in self.parent_joint:
                raise UrdfError(f"{self.path}: {link!r} is not below {ancestor!r}")
            j = self.joints[self.parent_joint[cur]]
            if j.type != "fixed":
                raise UrdfError(f"{self.path}: {ancestor!r} -> {link!r} passes the moving joint {j.name!r}")
            t = j.origin @ t
            cur = j.parent
        return t

    def descendants(self, link: str) -> tuple[str, ...]:
        out, frontier = [], [link]
        while frontier:
            cur = frontier.pop()
            kids = [j.child for j in self.joints.values() if j.parent == cur]
            out.extend(kids)
            frontier.extend(kids)
        return tuple(out)


@lru_cache(maxsize=8)
def _parse_cached(path: str, mtime: float) -> RobotDescription:
    p = Path(path)
    try:
        root_el = ET.parse(p).getroot()
    except (OSError, ET.ParseError) as e:
        raise UrdfError(f"{p}: cannot parse URDF ({e})") from e
    link_names = [l.get("name") for l in root_el.findall("link")]
    if not link_names or any(not n for n in link_names):
        raise UrdfError(f"{p}: every <link> needs a name")
    joints: dict[str, UrdfJoint] = {}
    parent_joint: dict[str, str] = {}
    for j in root_el.findall("joint"):
        name = j.get("name") or ""
        where = f"{p}: joint {name!r}"
        par, chi = j.find("parent"), j.find("child")
        if par is None or chi is None:
            raise UrdfError(f"{where} needs <parent> and <child>")
        typ = j.get("type", "")
        if typ not in ("revolute", "continuous", "prismatic", "fixed"):
            raise UrdfError(f"{where}: unsupported type {typ!r}")
        axis = _floats(j.find("axis").get("xyz") if j.find("axis") is not None else None, 3, 0.0, where)
        if typ != "fixed":
            if not np.any(axis):
                axis = np.array([1.0, 0.0, 0.0])  # URDF default
            axis = axis / np.linalg.norm(axis)
        lim = j.find("limit")
        g = (lambda k, d: float(lim.get(k, d))) if lim is not None else (lambda k, d: d)
        uj = UrdfJoint(
            name=name, type=typ, parent=par.get("link", ""), child=chi.get("link", ""),
            origin=_origin(j.find("origin"), where), axis=axis,
            lower=g("lower", -math.inf if typ == "continuous" else 0.0),
            upper=g("upper", math.inf if typ == "continuous" else 0.0),
            velocity=g("velocity", 0.0), effort=g("effort", 0.0),
        )
        joints[name] = uj
        if uj.child in parent_joint:
            raise UrdfError(f"{where}: link {uj.child!r} has two parent joints")
        parent_joint[uj.child] = name
    roots = [l for l in link_names if l not in parent_joint]
    if len(roots) != 1:
        raise UrdfError(f"{p}: expected one root link, found {roots}")
    order, frontier = [roots[0]], [roots[0]]
    while frontier:
        cur = frontier.pop(0)
        for jn in joints.values():
            if jn.parent == cur:
                order.append(jn.child)
                frontier.append(jn.child)
    collisions: dict[str, tuple[UrdfCollision, ...]] = {}
    for l in root_el.findall("link"):
        name = l.get("name")
        shapes = []
        for c in l.findall("collision"):
            where = f"{p}: link {name!r} collision"
            g = c.find("geometry")
            if g is None or len(g) != 1:
                raise UrdfError(f"{where} needs exactly one geometry")
            el = g[0]
            if el.tag == "cylinder":
                dims = np.array([float(el.get("radius")), float(el.get("length"))])
            elif el.tag == "box":
                dims = _floats(el.get("size"), 3, 0.0, f"{where} box size")
            elif el.tag == "sphere":
                dims = np.array([float(el.get("radius"))])
            else:
                raise UrdfError(f"{where}: {el.tag!r} is not a primitive (cylinder, box, sphere)")
            shapes.append(UrdfCollision(name, el.tag, _origin(c.find("origin"), where), dims))
        collisions[name] = tuple(shapes)
    return RobotDescription(
        path=p, name=root_el.get("name", ""), root=roots[0], links=tuple(order),
        joints=joints, parent_joint=parent_joint, collisions=collisions,
    )


def parse_urdf(path: str | Path) -> RobotDescription:
    """Parse (and cache, keyed on the file's mtime) a primitive-geometry URDF."""
    p = Path(path).resolve()
    if not p.is_file():
        raise UrdfError(f"URDF not found: {p}")
    return _parse_cached(str(p), p.stat().st_mtime)


# --- shapes for gondola_rt._core.RobotModel ---------------------------------------------------------


@dataclass(frozen=True)
class RobotShapes:
    """Arrays for `gondola_rt._core.RobotModel`, one row per shape, with the link each is on."""

    link_names: tuple[str, ...]  # (L,) the link of each shape (world_from_link row order)
    kind: NDArray[np.uint8]  # (L,) SHAPE_CAPSULE or SHAPE_BOX
    link_from_shape: NDArray[np.float64]  # (L,4,4)
    size: NDArray[np.float64]  # (L,3) capsule (radius, half_length, 0) along z; box half extents
    gripper: NDArray[np.bool_]  # (L,)
    padding: NDArray[np.float64]  # (L,)
    scale: NDArray[np.float64]  # (L,)

    @property
    def num_links(self) -> int:
        return len(self.link_names)

    def model_args(self) -> tuple[NDArray, ...]:
        """(kind, link_from_shape, size, gripper, padding, scale) as RobotModel takes them."""
        return (self.kind, self.link_from_shape, self.size, self.gripper, self.padding, self.scale)

    def robot_model(self):  # -> gondola_rt._core.RobotModel
        from gondola_rt import _core  # the Rust extension; imported only when asked for

        return _core.RobotModel(*self.model_args())


def robot_shapes(
    description: RobotDescription,
    self_filter: "SelfFilterSpec | None" = None,
    gripper_links: Sequence[str] | None = None,
) -> RobotShapes:
    """Self-filter shapes from the URDF collision primitives (links without one are skipped).

    Gripper links come from `self_filter.gripper_links`, else `gripper_links`, else every link
    below wrist_3_link (the flange).
    """
    if self_filter is not None:
        grip = set(self_filter.gripper_links)
    elif gripper_links is not None:
        grip = set(gripper_links)
    else:
        grip = set(description.descendants("wrist_3_link"))
    unknown = grip - set(description.links)
    if unknown:
        raise UrdfError(f"{description.path}: gripper link(s) {sorted(unknown)} are not in the URDF")
    names, kinds, poses, sizes, flags, pads, scales = [], [], [], [], [], [], []
    for link in description.links:
        for c in description.collisions.get(link, ()):
            if c.geometry == "cylinder":
                kinds.append(SHAPE_CAPSULE)
                sizes.append([c.dims[0], c.dims[1] / 2, 0.0])
            elif c.geometry == "sphere":
                kinds.append(SHAPE_CAPSULE)
                sizes.append([c.dims[0], 0.0, 0.0])
            else:
                kinds.append(SHAPE_BOX)
                sizes.append(list(c.dims / 2))
            lf = self_filter.for_link(link) if self_filter is not None else None
            names.append(link)
            poses.append(c.link_from_shape)
            flags.append(link in grip)
            pads.append(lf.padding if lf else 0.02)
            scales.append(lf.scale if lf else 1.0)
    return RobotShapes(
        link_names=tuple(names), kind=np.array(kinds, dtype=np.uint8),
        link_from_shape=np.array(poses, dtype=np.float64), size=np.array(sizes, dtype=np.float64),
        gripper=np.array(flags, dtype=bool), padding=np.array(pads, dtype=np.float64),
        scale=np.array(scales, dtype=np.float64),
    )


class RobotPoser:
    """world_from_link (L,4,4) for the shape links, from UR joint angles and the gripper width."""

    def __init__(self, description: RobotDescription, link_names: Sequence[str]) -> None:
        missing = [n for n in JOINT_NAMES + FINGER_JOINTS if n not in description.joints]
        if missing:
            raise UrdfError(f"{description.path}: missing joint(s) {missing}")
        self.description = description
        self.link_names = tuple(link_names)

    def joint_values(self, joints: ArrayLike, gripper_width: float) -> dict[str, float]:
        q = np.asarray(joints, dtype=np.float64)
        if q.shape != (6,):
            raise CellError(f"joints must have shape (6,), got {q.shape}")
        vals = {n: float(v) for n, v in zip(JOINT_NAMES, q)}
        for n in FINGER_JOINTS:
            vals[n] = float(gripper_width) / 2.0
        return vals

    def all_links(self, joints: ArrayLike, gripper_width: float) -> dict[str, NDArray[np.float64]]:
        return self.description.world_from_links(self.joint_values(joints, gripper_width))

    def world_from_link(self, joints: ArrayLike, gripper_width: float) -> NDArray[np.float64]:
        frames = self.all_links(joints, gripper_width)
        return np.stack([frames[n] for n in self.link_names])


def shapes_for_cell(cell: "Cell") -> tuple[RobotShapes, RobotPoser]:
    """The self-filter shapes and the matching link poser for a cell's robot."""
    desc = parse_urdf(cell.robot.urdf)
    shapes = robot_shapes(desc, cell.self_filter)
    return shapes, RobotPoser(desc, shapes.link_names)


def world_from_link(cell: "Cell", joints: ArrayLike, gripper_width: float) -> NDArray[np.float64]:
    """(L,4,4) for the cell's self-filter shapes (convenience; build a RobotPoser in loops)."""
    return shapes_for_cell(cell)[1].world_from_link(joints, gripper_width)
