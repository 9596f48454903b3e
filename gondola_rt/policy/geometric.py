"""Geometric motion primitives computed from the labelled fused cloud alone.

Input: the action name and the fused cloud (`xyz` (N,3) world metres, `label` (N,) u8 with 0
obstacle, 1 gripper, 2 object, 3 target location; `features[:, 3]` = z - table height). Output: up
to 5 key poses `[x y z qx qy qz qw open stop]`, exactly what the learned policy emits. The gripper
always points down (TCP z = world -z); only the yaw varies. Nothing here reads simulator state.

The policy is stateful in one way the learned one is not: it freezes a primitive's poses when the
primitive starts and hands out the rest as the loop reports progress (`PolicyFeedback`), so with
AC=1 each re-plan of the same plan continues the primitive instead of restarting it. It also keeps
the last executed pose, which `release`, `rotate` and `move … up/down/out` start from, and where
`move grasped object to` lifts from (the cloud alone does not give the TCP pose precisely; label-1
points are the fallback). Each primitive's yaw is the one closest to that pose's, modulo pi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import PolicyError
from gondola_rt.labels import Label
from gondola_rt.interfaces import KeyPoses
from gondola_rt.policy.protocol import GroundingError
from gondola_rt.util.fields import field_of



@dataclass(frozen=True)
class PrimitiveParams:
    approach_height: float = 0.10  # pre-grasp / pre-push TCP height above the object's top
    grasp_depth: float = 0.03  # TCP below the object's top when closing (at most half its height)
    lift_height: float = 0.15  # "move grasped object to": the held object's bottom above the table in transit
    max_grasp_width: float = 0.15  # RG6 opens 160 mm; wider narrow sides cannot be grasped
    place_clearance: float = 0.02  # held object's bottom above the location's top
    default_hang: float = 0.05  # held object below the TCP when no grasp was seen
    press_depth: float = 0.01  # push down: fingertips below the object's top
    fingertip_below_tcp: float = 0.015  # the RG6 fingertips reach this far below the TCP
    push_behind: float = 0.03  # push forward: start this far behind the object's back face
    finger_half: float = 0.01  # half thickness of the closed fingers along the push
    push_step: float = 0.10  # longest single push segment
    release_retreat: float = 0.10
    move_delta: float = 0.10  # move grasped object up / down
    out_distance: float = 0.15  # move grasped object out: towards the robot base, horizontally
    rotate_angle: float = math.pi / 2  # rotate grasped object: yaw change
    tcp_clearance: float = 0.02  # lowest TCP above the table: the RG6 fingertips reach 15 mm below it
    min_points: int = 5  # fewer points of a needed label is an empty grounding
    closing_axis: str = "y"  # TCP axis the fingers close along


# ---------------------------------------------------------------------------------------------
# geometry helpers


def quat_down(yaw: float) -> NDArray[np.float64]:
    """xyzw of Rz(yaw)·Rx(pi): TCP z = world -z, TCP x = (cos yaw, sin yaw, 0)."""
    return np.array([math.cos(yaw / 2), math.sin(yaw / 2), 0.0, 0.0])


def yaw_of(quat: NDArray[np.floating]) -> float:
    """Yaw of the TCP x axis projected on the table (any orientation)."""
    x, y, z, w = (float(v) for v in quat)
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + z * w)
    return math.atan2(r10, r00)


def _fold(yaw: float) -> float:
    """Into (-pi/2, pi/2]: a parallel gripper is the same turned by pi."""
    yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2
    return math.pi / 2 if yaw <= -math.pi / 2 + 1e-12 else yaw


def _wrap(yaw: float) -> float:
    return (yaw + math.pi) % (2 * math.pi) - math.pi


def _convex_hull(xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Andrew's monotone chain; counter-clockwise, no repeated end point."""
    pts = np.unique(np.round(xy, 4), axis=0)  # 0.1 mm grid: drops duplicates, bounds the loop
    if len(pts) < 3:
        return pts

    def half(points: NDArray) -> list:
        out: list = []
        for p in points:
            while len(out) >= 2:
                o, a = out[-2], out[-1]
                if (a[0] - o[0]) * (p[1] - o[1]) - (a[1] - o[1]) * (p[0] - o[0]) > 0:
                    break
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


@dataclass(frozen=True)
class Footprint:
    """Minimum-area rectangle of a point set's xy: centre, major-axis yaw, full extents."""

    center: NDArray[np.float64]
    yaw: float  # direction of the long side, folded into (-pi/2, pi/2]
    length: float  # long side
    width: float  # short side


def footprint(xy: NDArray[np.floating]) -> Footprint:
    """Rotating-calipers style search over hull edge directions. A PCA axis is not enough: for
    a square top face the covariance is isotropic and PCA returns any direction, so the fingers
    would land on the corners; the min-area rectangle aligns with the faces."""
    xy = np.asarray(xy, np.float64)
    hull = _convex_hull(xy)
    if len(hull) < 3:  # degenerate: a point or a segment
        c = xy.mean(axis=0)
        if len(hull) == 2:
            d = hull[1] - hull[0]
            return Footprint(c, _fold(math.atan2(d[1], d[0])), float(np.hypot(*d)), 0.0)
        return Footprint(c, 0.0, 0.0, 0.0)
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.unique(np.round(np.arctan2(edges[:, 1], edges[:, 0]) % (math.pi / 2), 6))
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    u = hull[:, 0] * c + hull[:, 1] * s  # (A, H) coordinates along each candidate axis
    v = -hull[:, 0] * s + hull[:, 1] * c
    du, dv = u.max(1) - u.min(1), v.max(1) - v.min(1)
    k = int(np.argmin(du * dv))
    a = float(angles[k])
    uc, vc = (u[k].max() + u[k].min()) / 2, (v[k].max() + v[k].min()) / 2
    center = np.array([uc * math.cos(a) - vc * math.sin(a), uc * math.sin(a) + vc * math.cos(a)])
    if du[k] >= dv[k]:
        return Footprint(center, _fold(a), float(du[k]), float(dv[k]))
    return Footprint(center, _fold(a + math.pi / 2), float(dv[k]), float(du[k]))


def field_of(cloud: Any, name: str) -> Any:
    if isinstance(cloud, dict):
        return cloud.get(name)
    return getattr(cloud, name, None)


def _pose(xyz: NDArray, yaw: float, open_: float, stop: float) -> NDArray[np.float64]:
    return np.concatenate([np.asarray(xyz, np.float64), quat_down(yaw), [open_, stop]])


@dataclass
class _Active:
    action: str
    poses: NDArray[np.float32]
    next: int = 0
    plan_text: str | None = None


# ---------------------------------------------------------------------------------------------


class GeometricPolicy:
    """Motion primitives from the labelled cloud. `table_height` is read from the cloud's
    features (z - height) when they are there; the argument is the fallback."""

    ACTIONS = (
        "grasp",
        "move grasped object",
        "move grasped object up",
        "move grasped object down",
        "move grasped object out",
        "rotate grasped object",
        "push down",
        "push forward",
        "release",
    )

    def __init__(self, table_height: float = 0.0, params: PrimitiveParams | None = None) -> None:
        self.table_height = float(table_height)
        self.params = params or PrimitiveParams()
        if self.params.closing_axis not in ("x", "y"):
            raise PolicyError(f"closing_axis must be 'x' or 'y', got {self.params.closing_axis!r}")
        self.reset()

    # -- PolicyFeedback ------------------------------------------------------------------------
    def reset(self) -> None:
        self._active: _Active | None = None
        self._plan_text: str | None = None
        self._last_pose: NDArray[np.float64] | None = None  # last executed [x y z qx qy qz qw]
        self._holding = False
        self._hang = self.params.default_hang  # held object's extent below the TCP

    def on_plan(self, plan_text: str) -> None:
        if self._active is not None and self._active.plan_text != plan_text:
            self._active = None  # a different plan: its primitive starts afresh
        self._plan_text = plan_text

    def on_executed(self, num_executed: int, completed: bool) -> None:
        a = self._active
        if a is None:
            return
        if num_executed > 0:
            last = a.poses[min(a.next + num_executed, len(a.poses)) - 1]
            self._last_pose = last[:7].astype(np.float64)
            self._holding = bool(last[7] < 0.5)
            a.next += num_executed
        if completed or a.next >= len(a.poses):
            self._active = None

    # -- Policy --------------------------------------------------------------------------------
    def predict(self, action: str, cloud: Any) -> KeyPoses:
        if action not in self.ACTIONS:
            raise PolicyError(f"unknown action {action!r} for the geometric policy (known: {', '.join(self.ACTIONS)})")
        a = self._active
        if a is not None and a.action == action and a.plan_text == self._plan_text and a.next < len(a.poses):
            return KeyPoses(a.poses[a.next :].copy())
        poses = np.asarray(self._primitive(action, cloud), np.float32)
        self._active = _Active(action, poses, 0, self._plan_text)
        return KeyPoses(poses.copy())

    # -- cloud access --------------------------------------------------------------------------
    def _arrays(self, cloud: Any) -> tuple[NDArray[np.float64], NDArray[np.uint8], float]:
        xyz, label = field_of(cloud, "xyz"), field_of(cloud, "label")
        if xyz is None or label is None:
            raise GroundingError(f"cloud {type(cloud).__name__} has no xyz/label arrays")
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        label = np.asarray(label).reshape(-1)
        if len(label) != len(xyz):
            raise GroundingError(f"cloud has {len(xyz)} points but {len(label)} labels")
        table = self.table_height
        feats = field_of(cloud, "features")
        if feats is not None and len(xyz):
            f = np.asarray(feats)
            if f.ndim == 2 and f.shape == (len(xyz), 4):
                table = float(np.median(xyz[:, 2] - f[:, 3]))  # features[:,3] = z - table height
        return xyz, label, table

    def _points(self, action: str, xyz: NDArray, label: NDArray, want: int) -> NDArray[np.float64]:
        name = {Label.OBJECT: "object (label 2)", Label.LOCATION: "target location (label 3)",
                Label.ROBOT: "gripper (label 1)"}[want]
        if len(xyz) == 0:
            raise GroundingError(f"{action!r}: the fused cloud is empty, no {name} points")
        pts = xyz[label == want]
        if len(pts) < self.params.min_points:
            counts = {int(k): int(v) for k, v in zip(*np.unique(label, return_counts=True))}
            raise GroundingError(
                f"{action!r} needs {name} points but the cloud has {len(pts)} "
                f"(< {self.params.min_points}); label counts {counts}"
            )
        return pts

    def _grip_yaw(self, fp: Footprint) -> float:
        # Fingers close across the short side: the closing axis is perpendicular to the long side.
        return self._near_yaw(fp.yaw if self.params.closing_axis == "y" else _fold(fp.yaw + math.pi / 2))

    def _near_yaw(self, yaw: float) -> float:
        """The yaw + k*pi closest to the last executed pose's yaw (a parallel gripper is the same
        turned by pi): the wrist turns at most pi/2 per primitive instead of winding up towards
        its joint limit. Without an executed pose: the yaw folded into (-pi/2, pi/2]."""
        if self._last_pose is None:
            return _fold(yaw)
        ref = yaw_of(self._last_pose[3:])
        return _wrap(ref + _fold(yaw - ref))

    def _current(self, action: str, xyz: NDArray, label: NDArray) -> NDArray[np.float64]:
        """The TCP pose the primitive starts from: last executed, else from the gripper points."""
        if self._last_pose is not None:
            return self._last_pose.copy()
        if len(xyz) and np.count_nonzero(label == Label.ROBOT) >= self.params.min_points:
            g = xyz[label == Label.ROBOT]
            # The fingertips (TCP) are the lowest gripper points when pointing down.
            tip = np.array([g[:, 0].mean(), g[:, 1].mean(), np.percentile(g[:, 2], 2)])
            return np.concatenate([tip, quat_down(0.0)])
        raise GroundingError(
            f"{action!r} needs the gripper pose: no key pose executed yet and fewer than "
            f"{self.params.min_points} gripper (label 1) points in the cloud"
        )

    # -- primitives ----------------------------------------------------------------------------
    def _primitive(self, action: str, cloud: Any) -> list[NDArray[np.float64]]:
        xyz, label, table = self._arrays(cloud)
        p = self.params
        floor = table + p.tcp_clearance
        if action == "grasp":
            return self._grasp(xyz, label, table, floor)
        if action == "push down":
            obj = self._points(action, xyz, label, Label.OBJECT)
            fp, top = footprint(obj[:, :2]), float(np.percentile(obj[:, 2], 98))
            yaw = self._grip_yaw(fp)
            above = np.array([*fp.center, top + p.approach_height])
            press = np.array([*fp.center, max(top - p.press_depth + p.fingertip_below_tcp, floor)])
            return [_pose(above, yaw, 0, 0), _pose(press, yaw, 0, 0), _pose(above, yaw, 0, 1)]
        if action == "push forward":
            return self._push_forward(xyz, label, table, floor)
        if action == "move grasped object":
            loc = self._points(action, xyz, label, Label.LOCATION)
            fp, top = footprint(loc[:, :2]), float(np.percentile(loc[:, 2], 98))
            yaw = yaw_of(self._last_pose[3:]) if self._last_pose is not None else self._grip_yaw(fp)
            place = np.array([*fp.center, max(top + self._hang + p.place_clearance, floor)])
            # transit with the held object's bottom >= lift_height above the table, never lower
            # than the gripper is now; straight up first, so it clears what is around it
            high = max(place[2] + p.approach_height, table + self._hang + p.lift_height)
            poses = []
            if self._last_pose is not None:
                high = max(high, float(self._last_pose[2]))
                if self._last_pose[2] < high - 1e-3:
                    poses.append(_pose([*self._last_pose[:2], high], yaw, 0, 0))
            return poses + [_pose([*place[:2], high], yaw, 0, 0), _pose(place, yaw, 0, 1)]

        cur = self._current(action, xyz, label)
        pos, yaw = cur[:3], yaw_of(cur[3:])
        grip = 0.0 if (self._holding or self._last_pose is None) else 1.0
        if action == "release":
            up = pos + [0, 0, p.release_retreat]
            return [_pose(pos, yaw, 1, 0), _pose(up, yaw, 1, 1)]
        if action == "rotate grasped object":
            return [_pose(pos, _wrap(yaw + p.rotate_angle), grip, 1)]
        if action == "move grasped object up":
            return [_pose(pos + [0, 0, p.move_delta], yaw, grip, 1)]
        if action == "move grasped object down":
            low = max(pos[2] - p.move_delta, floor + (self._hang if self._holding else 0.0))
            return [_pose([pos[0], pos[1], low], yaw, grip, 1)]
        # "move grasped object out": back towards the robot base, horizontally.
        r = math.hypot(pos[0], pos[1])
        if r < 1e-6:
            return [_pose(pos + [0, 0, p.move_delta], yaw, grip, 1)]
        step = min(p.out_distance, r)
        return [_pose([pos[0] * (1 - step / r), pos[1] * (1 - step / r), pos[2]], yaw, grip, 1)]

    def _grasp(self, xyz: NDArray, label: NDArray, table: float, floor: float) -> list[NDArray]:
        p = self.params
        obj = self._points("grasp", xyz, label, Label.OBJECT)
        fp = footprint(obj[:, :2])
        if fp.width > p.max_grasp_width:
            raise GroundingError(
                f"'grasp': the object's narrow side is {fp.width:.3f} m, wider than the "
                f"gripper's max_grasp_width {p.max_grasp_width:.3f} m"
            )
        top = float(np.percentile(obj[:, 2], 98))
        bottom = float(np.percentile(obj[:, 2], 1))
        if top - bottom < 0.01:  # only the top face seen: assume it stands on the table
            bottom = table
        grasp_z = max(top - min(p.grasp_depth, 0.5 * (top - bottom)), floor)
        yaw = self._grip_yaw(fp)
        self._hang = max(grasp_z - bottom, 0.0)
        above = np.array([*fp.center, top + p.approach_height])
        at = np.array([*fp.center, grasp_z])
        # The grasp ends closed where it closed: lifting is the next plan's job ("move grasped
        # object to X" lifts first; "... out" pulls a handle horizontally, which a lift would tear
        # out of the fingers).
        return [_pose(above, yaw, 1, 0), _pose(at, yaw, 1, 0), _pose(at, yaw, 0, 1)]

    def _push_forward(self, xyz: NDArray, label: NDArray, table: float, floor: float) -> list[NDArray]:
        p = self.params
        obj = self._points("push forward", xyz, label, Label.OBJECT)
        tgt = self._points("push forward", xyz, label, Label.LOCATION)
        fo, ft = footprint(obj[:, :2]), footprint(tgt[:, :2])
        d = ft.center - fo.center
        dist = float(np.hypot(*d))
        if dist < 1e-3:
            raise GroundingError("'push forward': the object is already on the target (centres < 1 mm apart)")
        d = d / dist
        back = float(np.max(-(obj[:, :2] - fo.center) @ d))  # object's extent behind its centre
        top = float(np.percentile(obj[:, 2], 98))
        push_z = max(table + 0.5 * (top - table), floor)
        yaw = self._near_yaw(math.atan2(d[1], d[0]))  # TCP x along the push: the fingers' broad face leads
        start = fo.center - d * (back + p.push_behind + p.finger_half)
        end = ft.center - d * (back + p.finger_half)
        travel = float((end - start) @ d)
        # above, down, n push segments, up: at most 5 poses.
        n = int(min(2, max(1, math.ceil(travel / p.push_step)))) if travel > 0 else 1
        poses = [_pose([*start, top + p.approach_height], yaw, 0, 0), _pose([*start, push_z], yaw, 0, 0)]
        for k in range(1, n + 1):
            poses.append(_pose([*(start + (end - start) * k / n), push_z], yaw, 0, 0))
        poses.append(_pose([*end, top + p.approach_height], yaw, 0, 1))
        return poses
