"""Level 2 (novel objects): the level-1 skills on shapes and colours level 1 never shows.

The manipulated objects are a cylinder, a five-pointed star and a toy car (compound bodies), in
the six colours RLBench holds out (`colors.UNSEEN_COLORS`); phrases are the cleaned names with the
nearest colour name prepended (the paper's appendix). Plans are the level-1 annotations: grasp,
move grasped object [to X | up], release.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from gondola_rt.sim.tasks.base import PlanStep, Task, pick_and_place, register
from gondola_rt.sim.tasks.colors import SEEN_COLORS, UNSEEN_COLORS, object_phrase, rgba
from gondola_rt.sim.tasks.novel_objects import add_star, add_toy_car, layout
from gondola_rt.sim.tasks.objects import (
    GRASP_CLEARANCE,
    LiftOne,
    Placer,
    add_bowl,
    resting_in,
    resting_on,
    touches_robot,
    yaw_quat,
)

if TYPE_CHECKING:
    from gondola_rt.sim.world import SimCell

CYLINDER_R, CYLINDER_H = 0.022, 0.07
BLOCK = 0.06  # the block a toy is stacked on
CUBE = 0.04  # distractor cubes


class _L2(Task):
    """Seeded unseen colours, yaws and distractors shared by the level-2 variations."""

    level = 2

    def colors(self, n: int, pool: tuple[str, ...] = UNSEEN_COLORS) -> list[str]:
        idx = self.rng.choice(len(pool), size=n, replace=False)
        return [pool[int(i)] for i in idx]

    def yaw(self) -> float:
        return float(self.rng.uniform(-math.pi / 4, math.pi / 4))

    def add_distractors(self, cell: "SimCell", place: Placer, colors: list[str], count: int) -> None:
        """`count` distractors, alternately a cube and a cylinder, in the given colours."""
        th = cell.cell.table_height
        for i, c in enumerate(colors[:count], start=1):
            xy = place.try_sample(0.035, what="distractor")
            if xy is None:
                continue
            if i % 2:
                cell.add_box(f"cube_distractor{i}", (CUBE, CUBE, CUBE), (xy[0], xy[1], th + CUBE / 2),
                             yaw_quat(self.yaw()), color=rgba(c), mass=0.08)
            else:
                cell.add_cylinder(f"cylinder_distractor{i}", 0.02, 0.05, (xy[0], xy[1], th + 0.025),
                                  color=rgba(c), mass=0.06)

    @staticmethod
    def phrase(cell: "SimCell", name: str, kind: str) -> str:
        return object_phrase(kind, cell.object(name).color)


@register
class PickCylinder(LiftOne, _L2):
    name = "pick_cylinder+0"
    target = "cylinder"
    instructions = (
        "pick up the {color} cylinder",
        "pick up the {color} cylinder and lift it",
        "lift the {color} cylinder",
        "grasp the {color} cylinder and raise it up",
        "take the {color} cylinder off the table",
    )

    def build(self, cell: "SimCell") -> None:
        colors = self.colors(3)
        self.color = colors[0]
        place = Placer(self.rng)
        x, y = place.sample(CYLINDER_R + 0.01, what="cylinder", clearance=GRASP_CLEARANCE)
        self.table = cell.cell.table_height
        cell.add_cylinder("cylinder", CYLINDER_R, CYLINDER_H, (x, y, self.table + CYLINDER_H / 2),
                          color=rgba(self.color), mass=0.08)
        self.add_distractors(cell, place, colors[1:], 1 + int(self.rng.integers(0, 2)))
        self.obj = self.phrase(cell, "cylinder", "cylinder")



@register
class PutStarInBowl(_L2):
    name = "put_star_in_bowl+0"
    instructions = (
        "put the {star} star in the {bowl} bowl",
        "place the {star} star into the {bowl} bowl",
        "drop the {star} star in the {bowl} bowl",
        "move the {star} star to the {bowl} bowl",
    )
    INNER = 0.12

    def build(self, cell: "SimCell") -> None:
        c = self.colors(3)
        self.star_color, self.bowl_color = c[0], c[1]
        def spots(place: Placer) -> tuple:
            bowl = place.sample(self.INNER / 2 + 0.02, what="bowl")
            return bowl, place.sample_near(bowl, 0.045, (0.21, 0.32), "star", clearance=GRASP_CLEARANCE)

        place, (bowl_xy, star_xy) = layout(self.rng, spots)
        add_bowl(cell, "bowl", bowl_xy, rgba(self.bowl_color), inner=self.INNER, yaw=self.yaw())
        add_star(cell, "star", star_xy, rgba(self.star_color), yaw=float(self.rng.uniform(-math.pi, math.pi)))
        # a distractor star in a seen colour: the colour, not the shape, tells which star
        xy = place.try_sample(0.045, what="star")
        if xy is not None:
            add_star(cell, "star_distractor1", xy, rgba(self.colors(1, SEEN_COLORS)[0]),
                     yaw=float(self.rng.uniform(-math.pi, math.pi)))
        self.rim = cell.cell.table_height + float(cell.object("bowl").meta["height"])
        self.obj, self.loc = self.phrase(cell, "star", "star"), self.phrase(cell, "bowl", "bowl")

    def instruction_fields(self) -> dict[str, str]:
        return {"star": self.star_color, "bowl": self.bowl_color}

    def plan(self) -> list[PlanStep]:
        return pick_and_place(self.obj, ("star",), self.loc, ("bowl",))

    def success(self, cell: "SimCell") -> bool:
        return resting_in(cell, "star", "bowl", self.rim)


@register
class StackToyOnBlock(_L2):
    name = "stack_toy_on_block+0"
    instructions = (
        "put the {toy} toy car on the {block} block",
        "stack the {toy} toy car on top of the {block} block",
        "place the {toy} toy car onto the {block} block",
        "set the {toy} toy car down on the {block} block",
    )

    def build(self, cell: "SimCell") -> None:
        c = self.colors(3)
        self.toy_color, self.block_color = c[0], c[1]
        th = cell.cell.table_height
        def spots(place: Placer) -> tuple:
            block = place.sample(0.045, what="block")
            return block, place.sample_near(block, 0.05, (0.2, 0.32), "toy car", clearance=GRASP_CLEARANCE)

        place, (block_xy, toy_xy) = layout(self.rng, spots)
        cell.add_box("block", (BLOCK, BLOCK, BLOCK), (block_xy[0], block_xy[1], th + BLOCK / 2),
                     yaw_quat(self.yaw()), color=rgba(self.block_color), mass=0.15)
        add_toy_car(cell, "toy_car", toy_xy, rgba(self.toy_color), yaw=float(self.rng.uniform(-math.pi, math.pi)))
        # another block in a different unseen colour: the colour tells which block
        xy = place.try_sample(0.045, what="block")
        if xy is not None:
            cell.add_box("block_distractor1", (BLOCK, BLOCK, BLOCK), (xy[0], xy[1], th + BLOCK / 2),
                         yaw_quat(self.yaw()), color=rgba(c[2]), mass=0.15)
        self.obj = self.phrase(cell, "toy_car", "toy car")
        self.loc = self.phrase(cell, "block", "block")

    def instruction_fields(self) -> dict[str, str]:
        return {"toy": self.toy_color, "block": self.block_color}

    def plan(self) -> list[PlanStep]:
        return pick_and_place(self.obj, ("toy_car",), self.loc, ("block",))

    def success(self, cell: "SimCell") -> bool:
        return resting_on(cell, "toy_car", "block") and not touches_robot(cell, "toy_car")
