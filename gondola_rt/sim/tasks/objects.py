"""Scene pieces and state checks shared by the task modules (built on `SimCell`'s public API).

- `Placer`: seeded, non-overlapping placements in the region the arm reaches with the gripper
  pointing down (x 0.3–0.65 m, |y| ≤ 0.3 m from the base).
- `add_bowl` (an open box), `add_target` (a flat coloured pad), `add_pull_drawer` (a cabinet
  whose drawer has a pull handle a top-down parallel gripper can grasp).
- State checks: `held_by_gripper`, `resting_on`, `inside_xy`, `ButtonLatch`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from gondola_rt.errors import SimError
from gondola_rt.sim.tasks.base import PlanStep
from gondola_rt.sim.world import ArticulatedLink, Part

if TYPE_CHECKING:
    from gondola_rt.sim.world import SimCell

REACH_X = (0.3, 0.65)
REACH_Y = (-0.3, 0.3)
# The open RG6 reaches 80 mm + a 14 mm finger from the grasp centre along its closing axis, at
# any yaw: a neighbour closer than this (plus its own radius) is in the way of the fingers.
GRASP_CLEARANCE = 0.095
FINGER_LINKS = ("left_finger_link", "right_finger_link")


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class PlacementError(SimError):
    """No free spot was found for an object (the scene is too crowded for the region)."""


@dataclass
class Placer:
    """Draws xy positions whose footprint circles (radius + gap) do not overlap."""

    rng: np.random.Generator
    x_range: tuple[float, float] = REACH_X
    y_range: tuple[float, float] = REACH_Y
    gap: float = 0.03
    tries: int = 500

    def __post_init__(self) -> None:
        self.taken: list[tuple[float, float, float]] = []

    def reserve(self, xy: Sequence[float], radius: float) -> None:
        self.taken.append((float(xy[0]), float(xy[1]), float(radius)))

    def free(self, xy: Sequence[float], radius: float) -> bool:
        return all(math.hypot(xy[0] - x, xy[1] - y) >= radius + r + self.gap for x, y, r in self.taken)

    def sample(self, radius: float, x_range: tuple[float, float] | None = None,
               y_range: tuple[float, float] | None = None, what: str = "object",
               clearance: float | None = None) -> tuple[float, float]:
        """A free xy for a footprint of `radius` (the object fits inside the ranges), reserved.
        `clearance` (>= radius): the radius kept free of other objects, e.g. `GRASP_CLEARANCE` for
        an object to be grasped (it may reach past the ranges)."""
        keep = max(radius, clearance or 0.0)
        xr, yr = x_range or self.x_range, y_range or self.y_range
        lo = np.array([xr[0] + radius, yr[0] + radius])
        hi = np.array([xr[1] - radius, yr[1] - radius])
        if np.any(hi < lo):
            raise PlacementError(f"a {what} of radius {radius:.3f} m does not fit in x {xr}, y {yr}")
        for _ in range(self.tries):
            xy = lo + (hi - lo) * self.rng.random(2)
            if self.free(xy, keep):
                self.reserve(xy, keep)
                return float(xy[0]), float(xy[1])
        raise PlacementError(
            f"no free spot for a {what} of radius {radius:.3f} m in x {xr}, y {yr} after {self.tries} tries "
            f"({len(self.taken)} objects placed)"
        )

    def try_sample(self, radius: float, what: str = "object") -> tuple[float, float] | None:
        """Like `sample`, but None when there is no room (for optional distractors)."""
        try:
            return self.sample(radius, what=what)
        except PlacementError:
            return None

    def sample_near(self, anchor: Sequence[float], radius: float, dist: tuple[float, float],
                    what: str = "object", clearance: float | None = None) -> tuple[float, float]:
        """A free xy at a distance in `dist` from `anchor`, inside the ranges, reserved."""
        xr, yr = self.x_range, self.y_range
        keep = max(radius, clearance or 0.0)
        for _ in range(self.tries):
            a = self.rng.uniform(-math.pi, math.pi)
            d = self.rng.uniform(*dist)
            xy = (anchor[0] + d * math.cos(a), anchor[1] + d * math.sin(a))
            inside = xr[0] + radius <= xy[0] <= xr[1] - radius and yr[0] + radius <= xy[1] <= yr[1] - radius
            if inside and self.free(xy, keep):
                self.reserve(xy, keep)
                return float(xy[0]), float(xy[1])
        raise PlacementError(f"no free spot for a {what} {dist} m from {tuple(anchor)} after {self.tries} tries")


# --- scene pieces ---------------------------------------------------------------------------------


def add_bowl(cell: "SimCell", name: str, position: Sequence[float], color: Sequence[float],
             inner: float = 0.12, height: float = 0.05, wall: float = 0.01, yaw: float = 0.0,
             mass: float = 0.4) -> int:
    """An open square bowl (floor + four walls, one rigid body); `position` is its floor centre
    on the table. Inner width `inner`, rim at `height`."""
    o = inner / 2 + wall / 2
    w = inner + 2 * wall
    parts = [
        Part("box", (w, w, wall), (0, 0, wall / 2), color=color),
        Part("box", (wall, w, height), (o, 0, height / 2), color=color),
        Part("box", (wall, w, height), (-o, 0, height / 2), color=color),
        Part("box", (inner, wall, height), (0, o, height / 2), color=color),
        Part("box", (inner, wall, height), (0, -o, height / 2), color=color),
    ]
    x, y = position[0], position[1]
    z = position[2] if len(position) > 2 else cell.cell.table_height
    return cell.add_compound(name, parts, (x, y, z + 0.001), yaw_quat(yaw), mass=mass, kind="bowl",
                             inner=inner, height=height, wall=wall)


def add_target(cell: "SimCell", name: str, position: Sequence[float], color: Sequence[float],
               size: float = 0.10, thickness: float = 0.008, collide: bool = True) -> int:
    """A flat square pad fixed to the table (a slide/place target). It stands `thickness` proud
    of the table so the fusion's table removal (z <= table + margin) keeps its points. With
    `collide=False` it is a sheet objects slide over (it collides with nothing)."""
    x, y = position[0], position[1]
    z = cell.cell.table_height + thickness / 2
    body = cell.add_box(name, (size, size, thickness), (x, y, z), color=color, fixed=True, friction=0.5,
                        size_xy=size, thickness=thickness)
    if not collide:
        cell.p.setCollisionFilterGroupMask(body, -1, 0, 0, physicsClientId=cell.client)
    return body


def add_pull_drawer(
    cell: "SimCell", name: str, position: Sequence[float], yaw: float = 0.0,
    size: Sequence[float] = (0.25, 0.30, 0.10), travel: float = 0.20,
    color: Sequence[float] = (0.55, 0.4, 0.25, 1.0), handle_color: Sequence[float] = (0.15, 0.15, 0.15, 1.0),
    handle: Sequence[float] = (0.05, 0.024, 0.024), friction: float = 1.5, play: float = 0.004,
) -> int:
    """A cabinet (fixed) with one drawer sliding out along the cabinet's -x (towards the robot
    for yaw 0, position on the table) up to `travel`, with a pull handle (link `handle`): a bar
    sticking out `handle[0]` from the drawer front at mid-height.

    Links: `slide` (the opening joint, `joint_position(name, "slide")` is how far it is open),
    `drawer` (the box, on the slide with `play` metres of sideways play either way, as a drawer
    has in its runners: a rigid gripper closing slightly off-centre centres it instead of
    fighting it) and `handle`.

    Unlike `SimCell.add_drawer`, whose handle is 10 mm off the front panel under the cabinet's
    top, this handle is graspable by the RG6 pointing down: its long side points away from the
    front, so the open fingers straddle it beside the drawer instead of landing on the cabinet."""
    sx, sy, sz = size
    t = 0.01
    base = [
        Part("box", (sx, sy, t), (0, 0, t / 2), color=color),
        Part("box", (sx, sy, t), (0, 0, sz - t / 2), color=color),
        Part("box", (sx, t, sz - 2 * t), (0, sy / 2 - t / 2, sz / 2), color=color),
        Part("box", (sx, t, sz - 2 * t), (0, -sy / 2 + t / 2, sz / 2), color=color),
        Part("box", (t, sy - 2 * t, sz - 2 * t), (sx / 2 - t / 2, 0, sz / 2), color=color),
    ]
    dx, dy, dz = sx - t - 0.004, sy - 2 * t - 0.004 - 2 * play, sz - 2 * t - 0.006
    front = tuple(c * 0.85 for c in color[:3]) + (1.0,)
    drawer = [
        Part("box", (dx, dy, t), (0, 0, -dz / 2 + t / 2), color=color),
        Part("box", (dx, t, dz), (0, dy / 2 - t / 2, 0), color=color),
        Part("box", (dx, t, dz), (0, -dy / 2 + t / 2, 0), color=color),
        Part("box", (t, dy, dz), (dx / 2 - t / 2, 0, 0), color=color),
        Part("box", (t, dy, dz), (-dx / 2 + t / 2, 0, 0), color=front),
    ]
    hx, hy, hz = handle
    links = [
        # the runner: a small block under the drawer's back (hidden inside the cabinet)
        ArticulatedLink("slide", [Part("box", (0.02, 0.02, 0.004), (dx / 2 - 0.03, 0, -dz / 2 - 0.002), color=color)],
                        joint="prismatic", axis=(-1, 0, 0), position=(-sx / 2 + dx / 2, 0.0, sz / 2),
                        limits=(0.0, travel), mass=0.05, friction=friction),
        ArticulatedLink("drawer", drawer, parent="slide", joint="prismatic", axis=(0, 1, 0),
                        limits=(-play, play), mass=0.3, friction=0.3),
        ArticulatedLink("handle", [Part("box", (hx, hy, hz), color=handle_color)], parent="drawer",
                        position=(-dx / 2 - hx / 2, 0.0, 0.0), mass=0.05),
    ]
    x, y = position[0], position[1]
    z = position[2] if len(position) > 2 else cell.cell.table_height
    body = cell.add_articulated(name, base, links, (x, y, z), yaw_quat(yaw), kind="drawer", travel=travel)
    # the runner and the drawer touch by construction: no collisions between the drawer's parts
    p, cid = cell.p, cell.client
    for a in range(-1, 3):
        for b in range(a + 1, 3):
            p.setCollisionFilterPair(body, body, a, b, 0, physicsClientId=cid)
    return body


# --- state checks ------------------------------------------------------------------------------------


def held_by_gripper(cell: "SimCell", name: str) -> bool:
    """Both finger pads touch the object."""
    touching = set(cell.contacts_with_robot(name))
    return all(f in touching for f in FINGER_LINKS)


def touches_robot(cell: "SimCell", name: str) -> bool:
    return bool(cell.contacts_with_robot(name))


def bottom_z(cell: "SimCell", name: str) -> float:
    return float(cell.aabb(name)[0, 2])


def resting_in(cell: "SimCell", item: str, container: str, rim: float, supports: Sequence[str] = ()) -> bool:
    """`item` has been put into `container`: its centre is inside the footprint, its bottom below
    `rim`, it touches the container (or one of `supports`), and the robot has let go of it."""
    return (
        inside_xy(cell, cell.object_pose(item)[:2], container)
        and bottom_z(cell, item) < rim
        and any(cell.in_contact(item, o) for o in (container, *supports))
        and not touches_robot(cell, item)
    )


def inside_xy(cell: "SimCell", point_xy: Sequence[float], region: str, margin: float = 0.0) -> bool:
    """Whether a point lies inside a (yaw-rotated) square region object's footprint less `margin`,
    using the region's `inner` (bowl) or `size_xy` (target) metadata, else its AABB."""
    o = cell.object(region)
    half = o.meta.get("inner", o.meta.get("size_xy"))
    pose = cell.object_pose(region)
    if half is None:
        box = cell.aabb(region)
        return bool(box[0, 0] + margin <= point_xy[0] <= box[1, 0] - margin
                    and box[0, 1] + margin <= point_xy[1] <= box[1, 1] - margin)
    half = float(half) / 2 - margin
    x, y, z, w = pose[3:]
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    d = np.asarray(point_xy[:2], float) - pose[:2]
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    return abs(u) <= half and abs(v) <= half


def resting_on(cell: "SimCell", top: str, bottom: str, xy_tol: float | None = None) -> bool:
    """`top` touches `bottom`, lies above it (its bottom within 1 cm of `bottom`'s top), its centre
    within `xy_tol` (default: half of `bottom`'s smaller side) of `bottom`'s, and it is not moving."""
    if not cell.in_contact(top, bottom):
        return False
    a, b = cell.aabb(top), cell.aabb(bottom)
    if abs(a[0, 2] - b[1, 2]) > 0.01:
        return False
    ca, cb = (a[0, :2] + a[1, :2]) / 2, (b[0, :2] + b[1, :2]) / 2
    tol = xy_tol if xy_tol is not None else 0.5 * float(np.min(b[1, :2] - b[0, :2]))
    if np.linalg.norm(ca - cb) > tol:
        return False
    return float(np.linalg.norm(cell.object_velocity(top)[:3])) < 0.05


class ButtonLatch:
    """Remembers whether a button was ever pressed: the cap springs back once released, so the
    task's success is latched by a physics step hook, as RLBench checks its conditions each step."""

    def __init__(self, cell: "SimCell", name: str, every: int = 4) -> None:
        self.cell, self.name, self.every = cell, name, every
        self.pressed = False
        self._n = 0
        cell.add_step_hook(self._hook)

    def _hook(self) -> None:
        self._n += 1
        if not self.pressed and self._n % self.every == 0 and self.cell.button_pressed(self.name):
            self.pressed = True


# --- the pick-and-lift goal ----------------------------------------------------------------------------

LIFT = 0.05  # "lifted": held with its bottom this far above the table (the plans lift 10 cm)


class LiftOne:
    """The goal that the pick-and-lift tasks share: the body named `target` (its phrase `self.obj`,
    its colour `self.color` in the instruction) grasped, then held with its bottom LIFT above the
    table (`self.table`). Listed before the task's base class, so these methods are the task's."""

    target: str
    obj: str
    color: str
    table: float

    def instruction_fields(self) -> dict[str, str]:
        return {"color": self.color}

    def plan(self) -> list[PlanStep]:
        return [PlanStep("grasp", self.obj, object_names=(self.target,)), PlanStep("move grasped object up")]

    def success(self, cell: "SimCell") -> bool:
        return bottom_z(cell, self.target) >= self.table + LIFT and held_by_gripper(cell, self.target)
