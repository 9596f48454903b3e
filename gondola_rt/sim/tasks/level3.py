"""Level 3 (novel articulated objects): objects with joints level 1 never shows.

- `open_chest_drawer+0/+1`: a low chest of two drawers side by side (wider than level 1's
  cabinet, longer handles); open the left / the right one. Plan: grasp the handle, move out, release.
- `open_swivel_lid+0`: a box whose lid swings off about a vertical pin under its knob. Plan:
  grasp the knob, rotate the grasped object, release.
- `open_shutter+0`: a cabinet closed by a shutter that slides up. Plan: grasp the handle, move up,
  release.

Each motion is one the geometric primitives make exactly (the drawer axis points at the robot
base, so "out" pulls along it; the knob sits on the lid's pin, so "rotate" turns about it; the
shutter slides vertically, so "up" lifts along it). A hinged lid on a horizontal hinge is not
here: its handle moves on an arc, and the primitives only move in straight lines.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from gondola_rt.sim.tasks.base import PlanStep, Task, register
from gondola_rt.sim.tasks.colors import SEEN_COLORS, rgba
from gondola_rt.sim.tasks.novel_objects import (
    add_chest,
    add_shutter_cabinet,
    add_swivel_box,
    chest_bay_offset,
    facing_base,
)
from gondola_rt.sim.tasks.objects import Placer, yaw_quat

if TYPE_CHECKING:
    from gondola_rt.sim.world import SimCell

CUBE = 0.04
BEARING = (0.26, 0.45)  # rad either side of straight ahead, for objects whose handle faces the base


class _L3(Task):
    level = 3

    def add_cubes(self, cell: "SimCell", place: Placer, n: int) -> None:
        th = cell.cell.table_height
        idx = self.rng.choice(len(SEEN_COLORS), size=n, replace=False)
        for i, k in enumerate(idx, start=1):
            xy = place.try_sample(0.035, what="cube")
            if xy is not None:
                yaw = float(self.rng.uniform(-math.pi / 4, math.pi / 4))
                cell.add_box(f"cube_distractor{i}", (CUBE, CUBE, CUBE), (xy[0], xy[1], th + CUBE / 2), yaw_quat(yaw),
                             color=rgba(SEEN_COLORS[int(k)]), mass=0.08)

    def bearing(self) -> float:
        """A bearing from the base, to one side or the other: a handle that faces the robot is
        seen from above only (the front cameras see the backs), and straight ahead the arm, at
        home above x 0.4–0.5 m, hides it from the overhead camera."""
        return float(self.rng.choice([-1.0, 1.0]) * self.rng.uniform(*BEARING))

    def place_facing(self, r: tuple[float, float], yaw_noise: float) -> tuple[tuple[float, float], float]:
        """A position at distance r (uniform) and `bearing()`, with the object's front facing the
        robot base up to `yaw_noise` rad."""
        d = float(self.rng.uniform(*r))
        b = self.bearing()
        xy = (d * math.cos(b), d * math.sin(b))
        return xy, facing_base(xy) + float(self.rng.uniform(-yaw_noise, yaw_noise))


class _OpenChestDrawer(_L3):
    which: str  # "left" | "right" (the robot's left is +y)
    SIZE = (0.24, 0.46, 0.11)
    instructions = (
        "open the {which} drawer",
        "pull the {which} drawer open",
        "slide the {which} drawer of the chest out",
        "open the {which} drawer of the chest",
        "grip the {which} drawer handle and pull it open",
    )

    def build(self, cell: "SimCell") -> None:
        # the wanted drawer's axis points at the robot base (so "out" pulls along it); the chest
        # extends to the other side of it
        sx, sy, _ = self.SIZE
        side = 1.0 if self.which == "left" else -1.0
        d = float(self.rng.uniform(0.63, 0.70))  # the drawer's centre from the base
        b = self.bearing()
        yaw = b + float(self.rng.uniform(-0.04, 0.04))
        off = -side * chest_bay_offset(self.SIZE)  # the chest's centre from the drawer's, across
        xy = (d * math.cos(b) - off * math.sin(yaw), d * math.sin(b) + off * math.cos(yaw))
        add_chest(cell, "chest", xy, yaw=yaw, size=self.SIZE)
        self.travel = float(cell.object("chest").meta["travel"])
        place = Placer(self.rng, x_range=(0.3, 0.46))
        place.reserve(xy, math.hypot(sx / 2 + 0.2, sy / 2))  # the chest and its drawers' pull path
        self.add_cubes(cell, place, int(self.rng.integers(1, 3)))

    def instruction_fields(self) -> dict[str, str]:
        return {"which": self.which}

    def plan(self) -> list[PlanStep]:
        return [
            PlanStep("grasp", f"{self.which} drawer handle", object_names=(f"chest/{self.which}_handle",)),
            PlanStep("move grasped object out"),
            PlanStep("release"),
        ]

    def success(self, cell: "SimCell") -> bool:
        return cell.joint_position("chest", f"{self.which}_drawer") >= 0.5 * self.travel


@register
class OpenChestLeftDrawer(_OpenChestDrawer):
    name = "open_chest_drawer+0"
    which = "left"


@register
class OpenChestRightDrawer(_OpenChestDrawer):
    name = "open_chest_drawer+1"
    which = "right"


@register
class OpenSwivelLid(_L3):
    name = "open_swivel_lid+0"
    instructions = (
        "open the box",
        "swing the lid off the box",
        "turn the knob to swing the box lid open",
        "uncover the box",
        "open the lid of the box",
    )
    SIZE = (0.16, 0.16, 0.07)
    INSET = 0.03

    def build(self, cell: "SimCell") -> None:
        # the pin (under the knob, where the arm turns it) with the circle the lid sweeps round it
        # kept free; the lid may sweep a little outside the reach region, the knob stays inside
        sx, sy, _ = self.SIZE
        swing = math.hypot(sx - self.INSET, sy - self.INSET)
        place = Placer(self.rng)
        pin = place.sample(swing, x_range=(0.40 - swing, 0.55 + swing), y_range=(-0.15 - swing, 0.15 + swing),
                           what="swivel box")
        yaw = float(self.rng.uniform(-math.pi, math.pi))
        c, s = math.cos(yaw), math.sin(yaw)
        off = (sx / 2 - self.INSET, sy / 2 - self.INSET)  # the box centre from the pin, box frame
        center = (pin[0] + c * off[0] - s * off[1], pin[1] + s * off[0] + c * off[1])
        add_swivel_box(cell, "box", center, yaw=yaw, size=self.SIZE, inset=self.INSET)
        self.add_cubes(cell, place, int(self.rng.integers(1, 3)))

    def plan(self) -> list[PlanStep]:
        return [
            PlanStep("grasp", "lid knob", object_names=("box/knob",)),
            PlanStep("rotate grasped object"),
            PlanStep("release"),
        ]

    def success(self, cell: "SimCell") -> bool:
        """The lid no longer covers the centre of the box's opening."""
        sx, sy, _ = self.SIZE
        base, lid = cell.object_pose("box"), cell.object_pose("box/lid")
        x, y, z, w = lid[3:]
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        d = np.asarray(base[:2]) - lid[:2]
        u = math.cos(yaw) * d[0] + math.sin(yaw) * d[1]  # the box centre in the lid frame
        v = -math.sin(yaw) * d[0] + math.cos(yaw) * d[1]
        return not (-self.INSET <= u <= sx - self.INSET and -self.INSET <= v <= sy - self.INSET)


@register
class OpenShutter(_L3):
    name = "open_shutter+0"
    instructions = (
        "open the cabinet",
        "slide the shutter up",
        "raise the shutter of the cabinet",
        "open the shutter",
        "lift the cabinet's shutter open",
    )

    def build(self, cell: "SimCell") -> None:
        xy, yaw = self.place_facing((0.56, 0.64), 0.25)
        add_shutter_cabinet(cell, "cabinet", xy, yaw=yaw, handle=(0.07, 0.022, 0.026))
        self.travel = float(cell.object("cabinet").meta["travel"])
        place = Placer(self.rng, x_range=(0.3, 0.45))
        place.reserve(xy, 0.25)
        self.add_cubes(cell, place, int(self.rng.integers(1, 3)))

    def plan(self) -> list[PlanStep]:
        return [
            PlanStep("grasp", "shutter handle", object_names=("cabinet/handle",)),
            PlanStep("move grasped object up"),
            PlanStep("release"),
        ]

    def success(self, cell: "SimCell") -> bool:
        return cell.joint_position("cabinet", "shutter") >= 0.5 * self.travel
