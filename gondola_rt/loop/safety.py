"""The safety envelope: every target pose is checked here before it reaches the arm.

A check never raises on bad input (a NaN pose, a wrong shape): it returns a refusal that names the
limit and the numbers, so the loop can log it and carry on. Poses are `[x y z qx qy qz qw]`
(a 9-value key pose is accepted; `open`/`stop` are ignored). World frame, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gondola_rt.errors import SafetyError

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reason: str = ""
    limit: str | None = None  # which limit refused: "pose", "workspace", "table", "keep_out", ...

    def __bool__(self) -> bool:
        return self.ok


OK = Verdict(True)
CELL_MIN_CLEARANCE = 0.02  # TCP above the table for `from_cell`: fingertips 15 mm below + 5 mm


@dataclass(frozen=True)
class EnvelopeLimits:
    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    table_height: float
    tcp_speed: float  # max commanded TCP speed, m/s
    tcp_accel: float  # max commanded TCP acceleration, m/s^2
    max_step: float  # max straight-line TCP travel per key pose, m
    margin: float = 0.01  # targets must stay this far inside the workspace box
    min_clearance: float = 0.005  # TCP must stay this far above the table
    keep_out: tuple[Box, ...] = ()  # boxes (min, max) neither the target nor the path may enter
    max_rotation_step: float | None = None  # rad per key pose; None: unchecked
    quat_tol: float = 1e-3  # allowed | |q| - 1 |

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min, float), np.asarray(self.workspace_max, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise SafetyError(f"workspace_min/max must be 3 finite values, got {self.workspace_min}, {self.workspace_max}")
        if np.any(hi - lo <= 2 * self.margin):
            raise SafetyError(f"workspace {tuple(lo)}..{tuple(hi)} is empty after the {self.margin} m margin")
        for name in ("tcp_speed", "tcp_accel", "max_step"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SafetyError(f"{name} must be a positive finite number, got {v}")
        if not math.isfinite(self.table_height):
            raise SafetyError(f"table_height must be finite, got {self.table_height}")
        for i, (bmin, bmax) in enumerate(self.keep_out):
            if np.any(np.asarray(bmax, float) <= np.asarray(bmin, float)):
                raise SafetyError(f"keep_out[{i}] has max <= min: {bmin}, {bmax}")


def _fmt(v: ArrayLike) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in np.asarray(v, float).ravel()) + ")"


def _as_pose(p: ArrayLike, what: str) -> NDArray[np.float64] | Verdict:
    a = np.asarray(p, dtype=np.float64).ravel() if p is not None else np.zeros(0)
    if a.shape not in ((7,), (9,)):
        return Verdict(False, f"{what} must have 7 values [x y z qx qy qz qw] (or 9), got shape {np.shape(p)}", "pose")
    a = a[:7]
    if not np.all(np.isfinite(a)):
        return Verdict(False, f"{what} has non-finite values {a.tolist()}", "pose")
    return a


def _segment_hits_box(p0: NDArray, p1: NDArray, lo: NDArray, hi: NDArray) -> bool:
    """Slab test: does the segment p0→p1 touch the closed box [lo, hi]?"""
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for i in range(3):
        if abs(d[i]) < 1e-12:
            if p0[i] < lo[i] or p0[i] > hi[i]:
                return False
            continue
        a, b = (lo[i] - p0[i]) / d[i], (hi[i] - p0[i]) / d[i]
        if a > b:
            a, b = b, a
        t0, t1 = max(t0, a), min(t1, b)
        if t0 > t1:
            return False
    return True


@dataclass
class SafetyEnvelope:
    limits: EnvelopeLimits

    @classmethod
    def from_cell(cls, cell: Any, **overrides: Any) -> "SafetyEnvelope":
        """Build from a cell description (`gondola_rt.cell.Cell`: `workspace.min/max`,
        `table_height` = the physical table top, `limits.tcp_speed/tcp_accel/max_step` and
        `limits.max_step_angle`); flat `workspace_min/max` attributes and optional `margin`,
        `min_clearance`, `keep_out` are read too. Keyword overrides win."""
        name = type(cell).__name__
        lim = getattr(cell, "limits", None)
        if lim is None:
            raise SafetyError(f"cell {name} has no `limits` (tcp_speed, tcp_accel, max_step)")
        ws = getattr(cell, "workspace", None)
        kw: dict[str, Any] = {}
        for key, attr in (("workspace_min", "min"), ("workspace_max", "max")):
            v = getattr(cell, key, None)
            if v is None and ws is not None:
                v = getattr(ws, attr, None)
            if v is None:
                raise SafetyError(f"cell {name} has no `{key}` (nor `workspace.{attr}`)")
            kw[key] = tuple(float(x) for x in np.asarray(v, float).ravel())
        if not hasattr(cell, "table_height"):
            raise SafetyError(f"cell {name} has no `table_height`")
        kw["table_height"] = float(cell.table_height)
        for key in ("tcp_speed", "tcp_accel", "max_step"):
            if not hasattr(lim, key):
                raise SafetyError(f"cell.limits has no `{key}`")
            kw[key] = float(getattr(lim, key))
        angle = getattr(lim, "max_step_angle", getattr(lim, "max_rotation_step", None))
        if angle is not None:
            kw["max_rotation_step"] = float(angle)
        # The cell's TCP is the RG6 pad centre and the fingertips reach 15 mm below it
        # (robot/ur5_rg6.urdf), so 5 mm for the TCP would put them in the table.
        kw["min_clearance"] = CELL_MIN_CLEARANCE
        for key in ("margin", "min_clearance", "keep_out"):
            v = getattr(lim, key, getattr(cell, key, None))
            if v is not None:
                kw[key] = v
        if "keep_out" in kw:
            kw["keep_out"] = tuple((tuple(map(float, b[0])), tuple(map(float, b[1]))) for b in kw["keep_out"])
        kw.update(overrides)
        return cls(EnvelopeLimits(**kw))

    @property
    def floor(self) -> float:
        """The lowest TCP z a target may have: the table top plus the clearance."""
        return self.limits.table_height + self.limits.min_clearance

    def check(
        self,
        target_pose: ArrayLike,
        current_pose: ArrayLike | None = None,
        *,
        speed: float | None = None,
        accel: float | None = None,
    ) -> Verdict:
        """Refuse a target outside the limits. `current_pose` enables the step/path checks,
        `speed`/`accel` (the values the move would be commanded with) the rate checks."""
        lim = self.limits
        t = _as_pose(target_pose, "target pose")
        if isinstance(t, Verdict):
            return t
        q = t[3:7]
        qn = float(np.linalg.norm(q))
        if abs(qn - 1.0) > lim.quat_tol:
            return Verdict(False, f"target quaternion {_fmt(q)} has norm {qn:.4f}, not 1 (tol {lim.quat_tol})", "pose")

        for name, val, cap in (("speed", speed, lim.tcp_speed), ("accel", accel, lim.tcp_accel)):
            if val is None:
                continue
            unit = "m/s" if name == "speed" else "m/s^2"
            if not (math.isfinite(val) and val > 0):
                return Verdict(False, f"commanded {name} {val} must be positive and finite", f"tcp_{name}")
            if val > cap:
                return Verdict(False, f"commanded {name} {val:.3f} {unit} > tcp_{name} limit {cap:.3f} {unit}", f"tcp_{name}")

        xyz = t[:3]
        lo = np.asarray(lim.workspace_min) + lim.margin
        hi = np.asarray(lim.workspace_max) - lim.margin
        bad = [
            f"{'xyz'[i]}={xyz[i]:.3f} not in [{lo[i]:.3f}, {hi[i]:.3f}]"
            for i in range(3)
            if not lo[i] <= xyz[i] <= hi[i]
        ]
        if bad:
            return Verdict(False, f"target {_fmt(xyz)} outside the workspace box (margin {lim.margin} m): " + "; ".join(bad), "workspace")
        floor = self.floor
        if xyz[2] < floor:
            return Verdict(
                False,
                f"target z={xyz[2]:.4f} below table {lim.table_height:.4f} + clearance {lim.min_clearance:.4f} = {floor:.4f} m",
                "table",
            )
        for i, (bmin, bmax) in enumerate(lim.keep_out):
            if np.all(xyz >= bmin) and np.all(xyz <= bmax):
                return Verdict(False, f"target {_fmt(xyz)} inside keep-out box {i} {_fmt(bmin)}..{_fmt(bmax)}", "keep_out")

        if current_pose is None:
            return OK
        c = _as_pose(current_pose, "current pose")
        if isinstance(c, Verdict):
            return c
        step = float(np.linalg.norm(xyz - c[:3]))
        if step > lim.max_step:
            return Verdict(False, f"step {step:.3f} m from {_fmt(c[:3])} to {_fmt(xyz)} > max_step {lim.max_step:.3f} m", "max_step")
        if lim.max_rotation_step is not None:
            cq = c[3:7] / max(float(np.linalg.norm(c[3:7])), 1e-12)
            ang = 2.0 * math.acos(min(1.0, abs(float(np.dot(cq, q / qn)))))
            if ang > lim.max_rotation_step:
                return Verdict(
                    False, f"rotation step {math.degrees(ang):.1f} deg > max_rotation_step {math.degrees(lim.max_rotation_step):.1f} deg", "max_rotation_step"
                )
        for i, (bmin, bmax) in enumerate(lim.keep_out):
            if _segment_hits_box(c[:3], xyz, np.asarray(bmin, float), np.asarray(bmax, float)):
                return Verdict(False, f"straight path {_fmt(c[:3])} -> {_fmt(xyz)} crosses keep-out box {i} {_fmt(bmin)}..{_fmt(bmax)}", "keep_out")
        return OK


def check_all(envelope: SafetyEnvelope, poses: Sequence[ArrayLike], current_pose: ArrayLike) -> list[Verdict]:
    """Check a chain of poses as they would be executed, each step from the previous target."""
    out, cur = [], current_pose
    for p in poses:
        v = envelope.check(p, cur)
        out.append(v)
        cur = p
    return out
