"""What a simulated task is: a scene builder, instructions, a ground-truth plan and a success check.

Tasks are organised like GemBench's four generalisation levels (L1 seen placements, L2 novel
objects, L3 novel articulated objects, L4 long horizon). Each variation registers itself under a
unique name with `@register`; `gondola_rt.sim.tasks.all_tasks()` lists them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, ClassVar

import numpy as np

from gondola_rt.errors import SceneError

if TYPE_CHECKING:
    from gondola_rt.sim.world import SimCell


@dataclass(frozen=True)
class PlanStep:
    """One ground-truth step as the paper annotates it, plus the sim names that ground its phrases.

    `object_names` / `location_names` are SimCell object (or `object/link`) names whose
    segmentation masks the oracle planner uses for the object (label 2) and location (label 3).
    """

    action: str
    object_phrase: str | None = None
    location_phrase: str | None = None
    object_names: tuple[str, ...] = ()
    location_names: tuple[str, ...] = ()


def pick_and_place(obj: str, obj_names: tuple[str, ...], loc: str, loc_names: tuple[str, ...]) -> list[PlanStep]:
    """The annotated plan of putting one object somewhere: grasp it, move it to the location, release."""
    return [
        PlanStep("grasp", obj, object_names=obj_names),
        PlanStep("move grasped object", location_phrase=loc, location_names=loc_names),
        PlanStep("release"),
    ]


class Task(ABC):
    """One task variation. Instances are built fresh per episode: `build` may keep state on self."""

    name: ClassVar[str]  # unique, e.g. "pick_cube+0"
    level: ClassVar[int]  # 1..4
    instructions: ClassVar[tuple[str, ...]]  # paraphrases; {placeholders} filled by `instruction`

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    @abstractmethod
    def build(self, cell: "SimCell") -> None:
        """Adds the task's objects and distractors at seeded random placements."""

    @abstractmethod
    def plan(self) -> list[PlanStep]:
        """The ground-truth plan for the scene `build` made."""

    @abstractmethod
    def success(self, cell: "SimCell") -> bool:
        """Whether the simulator state satisfies the task."""

    def instruction(self) -> str:
        """One seeded paraphrase, with any `{fields}` filled from `self.instruction_fields()`."""
        text = self.instructions[int(self.rng.integers(len(self.instructions)))]
        return text.format(**self.instruction_fields())

    def instruction_fields(self) -> dict[str, str]:
        return {}


_REGISTRY: dict[str, type[Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    if cls.name in _REGISTRY:
        raise SceneError(f"task name {cls.name!r} is registered twice")
    if cls.level not in (1, 2, 3, 4):
        raise SceneError(f"task {cls.name!r}: level must be 1..4, got {cls.level}")
    _REGISTRY[cls.name] = cls
    return cls


def registry() -> dict[str, type[Task]]:
    return dict(_REGISTRY)


TaskFactory = Callable[[np.random.Generator], Task]
