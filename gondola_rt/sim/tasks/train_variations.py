"""The training split: the level-1 tasks in more variations, plus two tasks of their own.

GemBench trains on level 1's task variations and tests level 1 on new placements of the same
variations; levels 2–4 are unseen objects, unseen articulated objects and unseen compositions.
So the split here is:

- every level-1 variation (`level1.py`), its scenes drawn with `train_rng` (salted, so training
  placements are not the placements `gondola-rt --sim` tests with the same seed);
- the variations below, registered in their own registry (`train_registry()`), not in the test
  suite's (`tasks.all_tasks()` and `gondola-rt --sim --level 1` do not list them).

Variations change sizes, shapes, distractor counts and kinds, and which objects take a colour.
Colours are only the 14 seen colours (`colors.SEEN_COLORS`); no object here is one of levels 2–3's
(cylinder, star, toy car, chest, swivel box, shutter cabinet) and no plan is one of level 4's
compositions (`tests/test_data_split.py` checks this from the task definitions).
"""

from __future__ import annotations

import math
import zlib
from typing import TYPE_CHECKING

import numpy as np

from gondola_rt.errors import SceneError
from gondola_rt.sim.tasks.base import PlanStep, Task, pick_and_place
from gondola_rt.sim.tasks.colors import object_phrase, rgba
from gondola_rt.sim.tasks.level1 import (
    CUBE,
    OpenDrawer,
    PickCube,
    PushButton,
    PutCubeInBowl,
    SlideBlock,
    StackBlocks,
    _L1,
)
from gondola_rt.sim.tasks.objects import (
    GRASP_CLEARANCE,
    ButtonLatch,
    LiftOne,
    Placer,
    add_bowl,
    add_pull_drawer,
    add_target,
    inside_xy,
    touches_robot,
    yaw_quat,
)

if TYPE_CHECKING:
    from gondola_rt.sim.world import SimCell

# mixed into every training scene rng, so seed S of a training episode is not test seed S
TRAIN_SALT = 0x7EA1

_TRAIN: dict[str, type[Task]] = {}


def register_train(cls: type[Task]) -> type[Task]:
    if cls.name in _TRAIN:
        raise SceneError(f"training variation {cls.name!r} is registered twice")
    _TRAIN[cls.name] = cls
    return cls


def train_registry() -> dict[str, type[Task]]:
    """The variations of this module (without level 1's), in registration order."""
    return dict(_TRAIN)


def train_rng(task: str, seed: int) -> np.random.Generator:
    """The scene rng of a training episode (task, seed); differs from `runner.episode_rng`."""
    return np.random.default_rng([int(seed), zlib.crc32(task.encode()), TRAIN_SALT])


def task_family(name: str) -> str:
    """'pick_cube+2' -> 'pick_cube' (variations of one task share the part before '+')."""
    return name.split("+", 1)[0]


# --- pick_cube ---------------------------------------------------------------------------------


class _PickCubeVariant(PickCube):
    SIZE = CUBE
    DISTRACTORS = 2

    def build(self, cell: "SimCell") -> None:
        colors = self.colors(1 + self.DISTRACTORS)
        self.color = colors[0]
        place = Placer(self.rng)
        self.add_cube(cell, "cube", colors[0], place.sample(self.SIZE * 0.9, clearance=GRASP_CLEARANCE), self.SIZE)
        for i, c in enumerate(colors[1:], start=1):
            xy = place.try_sample(0.035, what="cube")
            if xy is not None:
                self.add_cube(cell, f"cube_distractor{i}", c, xy)
        self.table = cell.cell.table_height
        self.obj = self.phrase(cell, "cube", "cube")


@register_train
class PickSmallCube(_PickCubeVariant):
    name = "pick_cube+1"
    SIZE = 0.032


@register_train
class PickLargeCube(_PickCubeVariant):
    name = "pick_cube+2"
    SIZE = 0.05
    DISTRACTORS = 1


@register_train
class PickCubeCrowded(_PickCubeVariant):
    name = "pick_cube+3"
    DISTRACTORS = 4


# --- push_button -------------------------------------------------------------------------------


class _PushButtonVariant(PushButton):
    RADIUS = 0.025
    DISTRACTORS = (1, 2)  # inclusive range

    def build(self, cell: "SimCell") -> None:
        lo, hi = self.DISTRACTORS
        n = 1 + int(self.rng.integers(lo, hi + 1))
        colors = self.colors(n)
        self.color = colors[0]
        place = Placer(self.rng, gap=0.04)
        for i in range(n):
            x, y = place.sample(1.3 * self.RADIUS, what="button")
            cell.add_button("button" if i == 0 else f"button_distractor{i}", (x, y, cell.cell.table_height),
                            color=rgba(colors[i]), radius=self.RADIUS, orientation=yaw_quat(self.yaw()))
        self.latch = ButtonLatch(cell, "button")
        self.obj = object_phrase("button", cell.object("button/cap").color)


@register_train
class PushButtonMany(_PushButtonVariant):
    name = "push_button+1"
    DISTRACTORS = (3, 3)


@register_train
class PushLargeButton(_PushButtonVariant):
    name = "push_button+2"
    RADIUS = 0.032
    DISTRACTORS = (1, 1)


@register_train
class PushButtonAlone(_PushButtonVariant):
    name = "push_button+3"
    RADIUS = 0.03
    DISTRACTORS = (0, 0)


# --- put_cube_in_bowl ----------------------------------------------------------------------------


class _BowlVariant(PutCubeInBowl):
    INNER = 0.12
    SIZE = CUBE
    CUBES = 1  # distractor cubes
    BOWLS = 0  # distractor bowls

    def build(self, cell: "SimCell") -> None:
        c = self.colors(2 + self.CUBES + self.BOWLS)
        self.cube_color, self.bowl_color = c[0], c[1]
        place = Placer(self.rng)
        bowl_xy = place.sample(self.INNER / 2 + 0.02, what="bowl")
        add_bowl(cell, "bowl", bowl_xy, rgba(self.bowl_color), inner=self.INNER, yaw=self.yaw())
        cube_xy = place.sample_near(bowl_xy, 0.035, (0.20, 0.32), "cube", clearance=GRASP_CLEARANCE)
        self.add_cube(cell, "cube", self.cube_color, cube_xy, self.SIZE)
        rest = c[2:]
        for i, col in enumerate(rest[: self.BOWLS], start=1):
            xy = place.try_sample(0.10 / 2 + 0.02, what="bowl")
            if xy is not None:
                add_bowl(cell, f"bowl_distractor{i}", xy, rgba(col), inner=0.10, yaw=self.yaw())
        for i, col in enumerate(rest[self.BOWLS :], start=1):
            xy = place.try_sample(0.035, what="cube")
            if xy is not None:
                self.add_cube(cell, f"cube_distractor{i}", col, xy)
        self.rim = cell.cell.table_height + float(cell.object("bowl").meta["height"])
        self.obj, self.loc = self.phrase(cell, "cube", "cube"), self.phrase(cell, "bowl", "bowl")


@register_train
class PutCubeInBowlTwoBowls(_BowlVariant):
    name = "put_cube_in_bowl+1"
    BOWLS = 1


@register_train
class PutSmallCubeInLargeBowl(_BowlVariant):
    name = "put_cube_in_bowl+2"
    INNER = 0.15
    SIZE = 0.034
    CUBES = 0


@register_train
class PutCubeInBowlCrowded(_BowlVariant):
    name = "put_cube_in_bowl+3"
    CUBES = 3


# --- stack_blocks ------------------------------------------------------------------------------


class _StackVariant(StackBlocks):
    TOP = 0.045
    BOTTOM = 0.045
    DISTRACTORS = (1, 2)

    def build(self, cell: "SimCell") -> None:
        lo, hi = self.DISTRACTORS
        c = self.colors(2 + hi)
        self.top_color, self.bottom_color = c[0], c[1]
        place = Placer(self.rng)
        bottom_xy = place.sample(self.BOTTOM * 0.9, what="block")
        self.add_cube(cell, "block_bottom", self.bottom_color, bottom_xy, self.BOTTOM)
        top_xy = place.sample_near(bottom_xy, 0.04, (0.16, 0.30), clearance=GRASP_CLEARANCE)
        self.add_cube(cell, "block_top", self.top_color, top_xy, self.TOP)
        for i, col in enumerate(c[2 : 2 + int(self.rng.integers(lo, hi + 1))], start=1):
            xy = place.try_sample(0.04, what="block")
            if xy is not None:
                self.add_cube(cell, f"block_distractor{i}", col, xy, 0.045)
        self.obj = self.phrase(cell, "block_top", "block")
        self.loc = self.phrase(cell, "block_bottom", "block")


@register_train
class StackSmallBlocks(_StackVariant):
    name = "stack_blocks+1"
    TOP = BOTTOM = 0.04


@register_train
class StackOnLargeBlock(_StackVariant):
    name = "stack_blocks+2"
    BOTTOM = 0.06
    DISTRACTORS = (1, 1)


@register_train
class StackBlocksCrowded(_StackVariant):
    name = "stack_blocks+3"
    DISTRACTORS = (3, 3)


# --- open_drawer -------------------------------------------------------------------------------


class _DrawerVariant(OpenDrawer):
    WIDTH = 0.30
    CABINET_COLOR = True  # a seen palette colour for the cabinet (the phrase stays "drawer handle")
    CUBES = 1

    def build(self, cell: "SimCell") -> None:
        r = float(self.rng.uniform(0.74, 0.80))
        bearing = float(self.rng.uniform(-0.4, 0.4))
        yaw = bearing + float(self.rng.uniform(-0.05, 0.05))
        xy = (r * math.cos(bearing), r * math.sin(bearing))
        colors = self.colors(1 + self.CUBES)
        kw = {"color": rgba(colors[0])} if self.CABINET_COLOR else {}
        add_pull_drawer(cell, "drawer", xy, yaw=yaw, size=(self.DEPTH, self.WIDTH, 0.10), **kw)
        self.travel = float(cell.object("drawer").meta["travel"])
        place = Placer(self.rng, x_range=(0.3, 0.45))
        place.reserve(xy, 0.30)
        for i, col in enumerate(colors[1:], start=1):
            xy_c = place.try_sample(0.035, what="cube")
            if xy_c is not None:
                self.add_cube(cell, f"cube_distractor{i}", col, xy_c)


@register_train
class OpenColoredDrawer(_DrawerVariant):
    name = "open_drawer+1"


@register_train
class OpenWideDrawer(_DrawerVariant):
    name = "open_drawer+2"
    WIDTH = 0.36
    CABINET_COLOR = False
    CUBES = 2


# --- slide_block -------------------------------------------------------------------------------


class _SlideVariant(SlideBlock):
    PAD = 0.10
    PADS = (1, 2)  # distractor pads

    def build(self, cell: "SimCell") -> None:
        lo, hi = self.PADS
        c = self.colors(2 + hi)
        self.color, self.block_color = c[0], c[1]
        place = Placer(self.rng, x_range=(0.32, 0.63), y_range=(-0.28, 0.28), gap=0.02)
        target_xy = place.sample(self.PAD / 2, what="target")
        add_target(cell, "target", target_xy, rgba(self.color), size=self.PAD, collide=False)
        block_xy = place.sample_near(target_xy, 0.04, (0.14, 0.22), "block")
        self.add_cube(cell, "block", self.block_color, block_xy, 0.05)
        for i, col in enumerate(c[2 : 2 + int(self.rng.integers(lo, hi + 1))], start=1):
            xy = place.try_sample(self.PAD / 2, what="target")
            if xy is not None:
                add_target(cell, f"target_distractor{i}", xy, rgba(col), size=self.PAD, collide=False)
        self.loc = object_phrase("target", cell.object("target").color)
        self.obj = object_phrase("block", cell.object("block").color)

    def plan(self) -> list[PlanStep]:
        return [PlanStep("push forward", self.obj, self.loc, object_names=("block",), location_names=("target",))]


@register_train
class SlideColoredBlock(_SlideVariant):
    name = "slide_block+1"
    instructions = (
        "slide the {block} block to the {color} target",
        "push the {block} block onto the {color} target",
        "push the {block} block until it is on the {color} target",
    )

    def instruction_fields(self) -> dict[str, str]:
        return {"color": self.color, "block": self.block_color}


@register_train
class SlideBlockLargePad(_SlideVariant):
    name = "slide_block+2"
    PAD = 0.12
    PADS = (2, 2)
    instructions = SlideColoredBlock.instructions

    def instruction_fields(self) -> dict[str, str]:
        return {"color": self.color, "block": self.block_color}


# --- put_cube_on_target (a training-only task) -----------------------------------------------------


class _PutCubeOnTarget(_L1):
    instructions = (
        "put the {cube} cube on the {target} target",
        "place the {cube} cube onto the {target} target",
        "move the {cube} cube to the {target} target",
        "set the {cube} cube down on the {target} target",
    )
    PAD = 0.11
    PADS = 1  # distractor pads
    CUBES = 1  # distractor cubes

    def build(self, cell: "SimCell") -> None:
        c = self.colors(2 + self.PADS + self.CUBES)
        self.cube_color, self.target_color = c[0], c[1]
        place = Placer(self.rng)
        pad_xy = place.sample(self.PAD / 2, what="target")
        add_target(cell, "target", pad_xy, rgba(self.target_color), size=self.PAD)
        cube_xy = place.sample_near(pad_xy, 0.035, (0.20, 0.32), "cube", clearance=GRASP_CLEARANCE)
        self.add_cube(cell, "cube", self.cube_color, cube_xy)
        for i, col in enumerate(c[2 : 2 + self.PADS], start=1):
            xy = place.try_sample(self.PAD / 2, what="target")
            if xy is not None:
                add_target(cell, f"target_distractor{i}", xy, rgba(col), size=self.PAD)
        for i, col in enumerate(c[2 + self.PADS :], start=1):
            xy = place.try_sample(0.035, what="cube")
            if xy is not None:
                self.add_cube(cell, f"cube_distractor{i}", col, xy)
        self.obj, self.loc = self.phrase(cell, "cube", "cube"), self.phrase(cell, "target", "target")

    def instruction_fields(self) -> dict[str, str]:
        return {"cube": self.cube_color, "target": self.target_color}

    def plan(self) -> list[PlanStep]:
        return pick_and_place(self.obj, ("cube",), self.loc, ("target",))

    def success(self, cell: "SimCell") -> bool:
        return (inside_xy(cell, cell.object_pose("cube")[:2], "target") and cell.in_contact("cube", "target")
                and not touches_robot(cell, "cube"))


@register_train
class PutCubeOnTarget(_PutCubeOnTarget):
    name = "put_cube_on_target+0"


@register_train
class PutCubeOnTargetPads(_PutCubeOnTarget):
    name = "put_cube_on_target+1"
    PADS = 2
    CUBES = 0


@register_train
class PutCubeOnTargetCubes(_PutCubeOnTarget):
    name = "put_cube_on_target+2"
    PADS = 0
    CUBES = 3


# --- pick_brick (a training-only task: a cuboid, grasped across its short side) ------------------


class _PickBrick(LiftOne, _L1):
    target = "brick"
    instructions = (
        "pick up the {color} brick",
        "lift the {color} brick",
        "grasp the {color} brick and raise it up",
        "take the {color} brick off the table",
    )
    SIZE = (0.035, 0.07, 0.04)
    DISTRACTORS = 2

    def build(self, cell: "SimCell") -> None:
        colors = self.colors(1 + self.DISTRACTORS)
        self.color = colors[0]
        place = Placer(self.rng)
        x, y = place.sample(0.04, what="brick", clearance=GRASP_CLEARANCE)
        th = cell.cell.table_height
        self.table = th
        cell.add_box("brick", self.SIZE, (x, y, th + self.SIZE[2] / 2),
                     yaw_quat(float(self.rng.uniform(-math.pi, math.pi))), color=rgba(self.color), mass=0.1)
        for i, c in enumerate(colors[1:], start=1):
            xy = place.try_sample(0.035, what="cube")
            if xy is not None:
                self.add_cube(cell, f"cube_distractor{i}", c, xy)
        self.obj = self.phrase(cell, "brick", "brick")



@register_train
class PickBrick(_PickBrick):
    name = "pick_brick+0"


@register_train
class PickBrickOnSide(_PickBrick):
    name = "pick_brick+1"
    SIZE = (0.03, 0.08, 0.05)
    DISTRACTORS = 3


__all__ = ["TRAIN_SALT", "register_train", "train_registry", "train_rng", "task_family"]
