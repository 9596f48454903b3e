"""Level 4 (long horizon): level-1 skills chained into plans of six or three steps.

- `stack_three_blocks+0`: a tower of three blocks in a given order.
- `put_two_in_box+0`: a cube and a cylinder into one box.
- `push_buttons_in_order+0`: three buttons in a given order; a step hook records the order in
  which buttons go down, and any other order (or a distractor press) fails.

Objects are level-1 ones in the seen colours (`colors.SEEN_COLORS`); phrases are cleaned names
with the nearest colour name prepended.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from gondola_rt.sim.tasks.base import PlanStep, Task, pick_and_place, register
from gondola_rt.sim.tasks.colors import SEEN_COLORS, object_phrase, rgba
from gondola_rt.sim.tasks.novel_objects import PressOrder, layout
from gondola_rt.sim.tasks.objects import (
    GRASP_CLEARANCE,
    Placer,
    add_bowl,
    resting_in,
    resting_on,
    touches_robot,
    yaw_quat,
)

if TYPE_CHECKING:
    from gondola_rt.sim.world import SimCell

BLOCK = 0.045
CUBE = 0.04
CYLINDER_R, CYLINDER_H = 0.02, 0.05
# caps wider than the closed fingers' self-filter boxes, so a cap the fingers press still shows
# points around them when AC=1 re-plans mid-press (at 25 mm some presses left none)
BUTTON_R = 0.03


class _L4(Task):
    level = 4

    def colors(self, n: int) -> list[str]:
        idx = self.rng.choice(len(SEEN_COLORS), size=n, replace=False)
        return [SEEN_COLORS[int(i)] for i in idx]

    def yaw(self) -> float:
        return float(self.rng.uniform(-math.pi / 4, math.pi / 4))

    def add_block(self, cell: "SimCell", name: str, color: str, xy: tuple[float, float], size: float) -> None:
        cell.add_box(name, (size, size, size), (xy[0], xy[1], cell.cell.table_height + size / 2),
                     yaw_quat(self.yaw()), color=rgba(color), mass=0.08)

    @staticmethod
    def phrase(cell: "SimCell", name: str, kind: str) -> str:
        return object_phrase(kind, cell.object(name).color)


@register
class StackThreeBlocks(_L4):
    name = "stack_three_blocks+0"
    instructions = (
        "stack the {middle} block on the {bottom} block, then the {top} block on the {middle} block",
        "build a tower with the {bottom} block at the bottom, the {middle} block in the middle and "
        "the {top} block on top",
        "put the {middle} block on top of the {bottom} block and the {top} block on top of the {middle} block",
        "stack the blocks: {bottom} at the bottom, then {middle}, then {top}",
    )
    ROLES = ("bottom", "middle", "top")

    def build(self, cell: "SimCell") -> None:
        c = self.colors(4)
        self.color = dict(zip(self.ROLES, c))
        def spots(place: Placer) -> list:
            grasped = [place.sample(0.035, what="block", clearance=GRASP_CLEARANCE) for _ in range(2)]
            return [place.sample(0.04, what="block")] + grasped

        place, xys = layout(self.rng, spots)
        for role, xy in zip(self.ROLES, xys):
            self.add_block(cell, f"block_{role}", self.color[role], xy, BLOCK)
        if self.rng.random() < 0.5:
            xy = place.try_sample(0.04, what="block")
            if xy is not None:
                self.add_block(cell, "block_distractor1", c[3], xy, BLOCK)
        self.phrases = {r: self.phrase(cell, f"block_{r}", "block") for r in self.ROLES}

    def instruction_fields(self) -> dict[str, str]:
        return dict(self.color)

    def plan(self) -> list[PlanStep]:
        p = self.phrases
        return (pick_and_place(p["middle"], ("block_middle",), p["bottom"], ("block_bottom",))
                + pick_and_place(p["top"], ("block_top",), p["middle"], ("block_middle",)))

    def success(self, cell: "SimCell") -> bool:
        return (
            resting_on(cell, "block_middle", "block_bottom")
            and resting_on(cell, "block_top", "block_middle")
            and not touches_robot(cell, "block_top")
            and not touches_robot(cell, "block_middle")
        )


@register
class PutTwoInBox(_L4):
    name = "put_two_in_box+0"
    instructions = (
        "put the {cube} cube and the {cylinder} cylinder in the {box} box",
        "place the {cube} cube and then the {cylinder} cylinder into the {box} box",
        "pack the {cube} cube and the {cylinder} cylinder in the {box} box",
        "move the {cube} cube and the {cylinder} cylinder to the {box} box",
    )
    INNER, HEIGHT = 0.16, 0.06
    ITEMS = ("cube", "cylinder")

    def build(self, cell: "SimCell") -> None:
        c = self.colors(4)
        self.color = {"cube": c[0], "cylinder": c[1], "box": c[2]}
        th = cell.cell.table_height
        def spots(place: Placer) -> list:
            box = place.sample(self.INNER / 2 + 0.02, x_range=(0.35, 0.65), what="box")
            return [box] + [place.sample_near(box, 0.03, (0.22, 0.36), what, clearance=GRASP_CLEARANCE)
                            for what in self.ITEMS]

        place, (box_xy, cube_xy, xy) = layout(self.rng, spots)
        add_bowl(cell, "box", box_xy, rgba(self.color["box"]), inner=self.INNER, height=self.HEIGHT, yaw=self.yaw())
        cell.add_box("cube", (CUBE, CUBE, CUBE), (cube_xy[0], cube_xy[1], th + CUBE / 2), yaw_quat(self.yaw()),
                     color=rgba(self.color["cube"]), mass=0.08)
        cell.add_cylinder("cylinder", CYLINDER_R, CYLINDER_H, (xy[0], xy[1], th + CYLINDER_H / 2),
                          color=rgba(self.color["cylinder"]), mass=0.06)
        xy = place.try_sample(0.035, what="cube")
        if xy is not None:
            cell.add_box("cube_distractor1", (CUBE, CUBE, CUBE), (xy[0], xy[1], th + CUBE / 2), yaw_quat(self.yaw()),
                         color=rgba(c[3]), mass=0.08)
        self.rim = th + self.HEIGHT
        self.phrases = {k: self.phrase(cell, k, "box" if k == "box" else k) for k in ("cube", "cylinder", "box")}

    def instruction_fields(self) -> dict[str, str]:
        return dict(self.color)

    def plan(self) -> list[PlanStep]:
        p = self.phrases
        return (pick_and_place(p["cube"], ("cube",), p["box"], ("box",))
                + pick_and_place(p["cylinder"], ("cylinder",), p["box"], ("box",)))

    def in_box(self, cell: "SimCell", name: str) -> bool:
        others = [n for n in self.ITEMS if n != name]
        return resting_in(cell, name, "box", self.rim, supports=others)

    def success(self, cell: "SimCell") -> bool:
        return all(self.in_box(cell, n) for n in self.ITEMS)


@register
class PushButtonsInOrder(_L4):
    name = "push_buttons_in_order+0"
    instructions = (
        "push the {first} button, then the {second} button, then the {third} button",
        "press the {first}, {second} and {third} buttons in that order",
        "push the buttons in this order: {first}, {second}, {third}",
        "press the {first} button first, the {second} button second and the {third} button last",
    )
    ORDER = ("first", "second", "third")

    def build(self, cell: "SimCell") -> None:
        n = 3 + int(self.rng.integers(0, 2))  # three buttons to press, maybe one distractor
        c = self.colors(n)
        place = Placer(self.rng, gap=0.04)
        names = [f"button_{o}" for o in self.ORDER] + [f"button_distractor{i}" for i in range(1, n - 2)]
        th = cell.cell.table_height
        for name, col in zip(names, c):
            x, y = place.sample(1.3 * BUTTON_R, what="button")
            cell.add_button(name, (x, y, th), color=rgba(col), radius=BUTTON_R, orientation=yaw_quat(self.yaw()))
        self.color = dict(zip(self.ORDER, c))
        self.targets = tuple(names[:3])
        self.order = PressOrder(cell, names)
        self.phrases = [object_phrase("button", cell.object(f"{b}/cap").color) for b in self.targets]

    def instruction_fields(self) -> dict[str, str]:
        return dict(self.color)

    def plan(self) -> list[PlanStep]:
        return [PlanStep("push down", p, object_names=(f"{b}/cap",)) for p, b in zip(self.phrases, self.targets)]

    def success(self, cell: "SimCell") -> bool:
        return self.order.first_presses() == list(self.targets)
