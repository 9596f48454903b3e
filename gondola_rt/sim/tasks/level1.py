"""Level 1 (seen placements): the six base tasks of the suite.

Colours come from the 20-colour list (`colors.SEEN_COLORS`) and are drawn per episode, so each
coloured object's phrase is its cleaned name with the nearest colour name prepended (the paper's
appendix). Plans are the 3D-LOTUS++ / Gondola annotations: grasp, move grasped object [to X |
up | out], release, push down, push forward.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from gondola_rt.sim.tasks.base import PlanStep, Task, pick_and_place, register
from gondola_rt.sim.tasks.colors import SEEN_COLORS, object_phrase, rgba
from gondola_rt.sim.tasks.objects import (
    GRASP_CLEARANCE,
    ButtonLatch,
    LiftOne,
    Placer,
    add_bowl,
    add_pull_drawer,
    add_target,
    inside_xy,
    resting_in,
    resting_on,
    touches_robot,
    yaw_quat,
)

if TYPE_CHECKING:
    from gondola_rt.sim.world import SimCell

CUBE = 0.04  # edge of a pick / put cube
BLOCK = 0.045  # edge of a stacking block
SLIDE_BLOCK = 0.05


class _L1(Task):
    """Shared helpers: seeded colours, placements and cube distractors."""

    level = 1

    def colors(self, n: int) -> list[str]:
        idx = self.rng.choice(len(SEEN_COLORS), size=n, replace=False)
        return [SEEN_COLORS[int(i)] for i in idx]

    def yaw(self) -> float:
        return float(self.rng.uniform(-math.pi / 4, math.pi / 4))

    def add_cube(self, cell: "SimCell", name: str, color: str, xy: tuple[float, float], size: float = CUBE) -> None:
        cell.add_box(name, (size, size, size), (xy[0], xy[1], cell.cell.table_height + size / 2),
                     yaw_quat(self.yaw()), color=rgba(color), mass=0.08)

    def phrase(self, cell: "SimCell", name: str, kind: str) -> str:
        """The annotated phrase of a scene object: its kind with its nearest colour name."""
        return object_phrase(kind, cell.object(name).color)


@register
class PickCube(LiftOne, _L1):
    name = "pick_cube+0"
    target = "cube"
    instructions = (
        "pick up the {color} cube",
        "pick up the {color} cube and lift it",
        "lift the {color} cube",
        "grasp the {color} cube and raise it up",
        "take the {color} cube off the table",
    )

    def build(self, cell: "SimCell") -> None:
        colors = self.colors(3)
        self.color = colors[0]
        place = Placer(self.rng)
        self.add_cube(cell, "cube", colors[0], place.sample(0.035, clearance=GRASP_CLEARANCE))
        for i, c in enumerate(colors[1:], start=1):
            self.add_cube(cell, f"cube_distractor{i}", c, place.sample(0.035))
        self.table = cell.cell.table_height
        self.obj = self.phrase(cell, "cube", "cube")



@register
class PushButton(_L1):
    name = "push_button+0"
    instructions = (
        "push the {color} button",
        "press the {color} button",
        "push down the {color} button",
        "press down on the {color} button",
    )

    def build(self, cell: "SimCell") -> None:
        colors = self.colors(3)
        self.color = colors[0]
        place = Placer(self.rng)
        n = 1 + int(self.rng.integers(1, 3))  # the button and 1..2 distractor buttons
        for i in range(n):
            x, y = place.sample(0.05, what="button")
            cell.add_button("button" if i == 0 else f"button_distractor{i}", (x, y, cell.cell.table_height),
                            color=rgba(colors[i]), orientation=yaw_quat(self.yaw()))
        self.latch = ButtonLatch(cell, "button")
        self.obj = object_phrase("button", cell.object("button/cap").color)

    def instruction_fields(self) -> dict[str, str]:
        return {"color": self.color}

    def plan(self) -> list[PlanStep]:
        return [PlanStep("push down", self.obj, object_names=("button/cap",))]

    def success(self, cell: "SimCell") -> bool:
        return self.latch.pressed


@register
class PutCubeInBowl(_L1):
    name = "put_cube_in_bowl+0"
    instructions = (
        "put the {cube} cube in the {bowl} bowl",
        "place the {cube} cube into the {bowl} bowl",
        "drop the {cube} cube in the {bowl} bowl",
        "move the {cube} cube to the {bowl} bowl",
    )
    INNER = 0.12

    def build(self, cell: "SimCell") -> None:
        c = self.colors(3)
        self.cube_color, self.bowl_color = c[0], c[1]
        place = Placer(self.rng)
        bowl_xy = place.sample(self.INNER / 2 + 0.02, what="bowl")
        add_bowl(cell, "bowl", bowl_xy, rgba(self.bowl_color), inner=self.INNER, yaw=self.yaw())
        cube_xy = place.sample_near(bowl_xy, 0.035, (0.20, 0.32), "cube", clearance=GRASP_CLEARANCE)
        self.add_cube(cell, "cube", self.cube_color, cube_xy)
        self.add_cube(cell, "cube_distractor1", c[2], place.sample(0.035))
        self.rim = cell.cell.table_height + float(cell.object("bowl").meta["height"])
        self.obj, self.loc = self.phrase(cell, "cube", "cube"), self.phrase(cell, "bowl", "bowl")

    def instruction_fields(self) -> dict[str, str]:
        return {"cube": self.cube_color, "bowl": self.bowl_color}

    def plan(self) -> list[PlanStep]:
        return pick_and_place(self.obj, ("cube",), self.loc, ("bowl",))

    def success(self, cell: "SimCell") -> bool:
        return resting_in(cell, "cube", "bowl", self.rim)


@register
class StackBlocks(_L1):
    name = "stack_blocks+0"
    instructions = (
        "stack the {top} block on the {bottom} block",
        "put the {top} block on top of the {bottom} block",
        "place the {top} block onto the {bottom} block",
        "stack the {top} block on top of the {bottom} one",
    )

    def build(self, cell: "SimCell") -> None:
        c = self.colors(4)
        self.top_color, self.bottom_color = c[0], c[1]
        place = Placer(self.rng)
        bottom_xy = place.sample(0.04, what="block")
        self.add_cube(cell, "block_bottom", self.bottom_color, bottom_xy, BLOCK)
        top_xy = place.sample_near(bottom_xy, 0.04, (0.16, 0.30), clearance=GRASP_CLEARANCE)
        self.add_cube(cell, "block_top", self.top_color, top_xy, BLOCK)
        for i, col in enumerate(c[2 : 2 + int(self.rng.integers(1, 3))], start=1):
            self.add_cube(cell, f"block_distractor{i}", col, place.sample(0.04), BLOCK)
        self.obj = self.phrase(cell, "block_top", "block")
        self.loc = self.phrase(cell, "block_bottom", "block")

    def instruction_fields(self) -> dict[str, str]:
        return {"top": self.top_color, "bottom": self.bottom_color}

    def plan(self) -> list[PlanStep]:
        return pick_and_place(self.obj, ("block_top",), self.loc, ("block_bottom",))

    def success(self, cell: "SimCell") -> bool:
        return resting_on(cell, "block_top", "block_bottom") and not touches_robot(cell, "block_top")


@register
class OpenDrawer(_L1):
    name = "open_drawer+0"
    instructions = (
        "open the drawer",
        "pull the drawer open",
        "slide the drawer out",
        "grip the drawer handle and pull the drawer open",
    )
    DEPTH = 0.25

    def build(self, cell: "SimCell") -> None:
        # the cabinet faces the robot base, so "out" (towards the base) is the drawer's axis
        # (at r < 0.74 the arm's home pose hides the handle from d435x3's overhead camera)
        r = float(self.rng.uniform(0.74, 0.80))
        bearing = float(self.rng.uniform(-0.4, 0.4))
        yaw = bearing + float(self.rng.uniform(-0.05, 0.05))
        xy = (r * math.cos(bearing), r * math.sin(bearing))
        add_pull_drawer(cell, "drawer", xy, yaw=yaw, size=(self.DEPTH, 0.30, 0.10))
        self.travel = float(cell.object("drawer").meta["travel"])
        place = Placer(self.rng, x_range=(0.3, 0.45))
        place.reserve(xy, 0.30)
        self.add_cube(cell, "cube_distractor1", self.colors(1)[0], place.sample(0.035))

    def plan(self) -> list[PlanStep]:
        return [
            PlanStep("grasp", "drawer handle", object_names=("drawer/handle",)),
            PlanStep("move grasped object out"),
            PlanStep("release"),
        ]

    def success(self, cell: "SimCell") -> bool:
        return cell.joint_position("drawer", "slide") >= 0.5 * self.travel


@register
class SlideBlock(_L1):
    name = "slide_block+0"
    instructions = (
        "slide the block to the {color} target",
        "push the block onto the {color} target",
        "slide the block towards the {color} plane",
        "push the block until it is on the {color} target",
    )
    PAD = 0.10

    def build(self, cell: "SimCell") -> None:
        c = self.colors(3)
        self.color = c[0]
        # the pads are sheets on the table (objects slide over them); their 8 mm are only there
        # so the fusion's table removal keeps their points
        place = Placer(self.rng, x_range=(0.32, 0.63), y_range=(-0.28, 0.28), gap=0.02)
        target_xy = place.sample(self.PAD / 2, what="target")
        add_target(cell, "target", target_xy, rgba(self.color), size=self.PAD, collide=False)
        block_xy = place.sample_near(target_xy, 0.04, (0.14, 0.22), "block")
        # the block's colour is fixed (red, as RLBench's slide block); distractor pads vary
        self.add_cube(cell, "block", "red", block_xy, SLIDE_BLOCK)
        for i, col in enumerate(c[1 : 1 + int(self.rng.integers(1, 3))], start=1):
            xy = place.try_sample(self.PAD / 2, what="target")
            if xy is not None:
                add_target(cell, f"target_distractor{i}", xy, rgba(col), size=self.PAD, collide=False)
        self.loc = object_phrase("target", cell.object("target").color)

    def instruction_fields(self) -> dict[str, str]:
        return {"color": self.color}

    def plan(self) -> list[PlanStep]:
        return [PlanStep("push forward", "block", self.loc, object_names=("block",), location_names=("target",))]

    def success(self, cell: "SimCell") -> bool:
        return inside_xy(cell, cell.object_pose("block")[:2], "target")
