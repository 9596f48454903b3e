"""The ground-truth planner: the task's annotated plan, grounded by the simulator's masks.

The next plan is the ground-truth step after the executed history (`len(history)`); when the
whole plan has executed without success it starts over from the first step, as 3D-LOTUS++'s
ground-truth pipeline restarts its plan. Masks are the segmentation masks of the step's
`object_names` / `location_names` in the observation just read (K views).
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import PlannerError
from gondola_rt.interfaces import Observation, Plan
from gondola_rt.loop.plan_text import ACTIONS, format_plan, validate_slots
from gondola_rt.sim.tasks.base import PlanStep

MasksFn = Callable[[Sequence[str]], NDArray[np.bool_]]


class OraclePlanner:
    """`masks_for(names) -> (K,H,W) bool` gives the masks of named scene parts in the last
    observation (`SimCameras.masks_for`). The steps are validated against the plan grammar here,
    so a malformed ground-truth plan fails at construction, not mid-episode."""

    def __init__(self, steps: Sequence[PlanStep], masks_for: MasksFn, *, restart: bool = True) -> None:
        if not steps:
            raise PlannerError("OraclePlanner needs a non-empty ground-truth plan")
        for i, s in enumerate(steps):
            validate_slots(s.action, s.object_phrase, s.location_phrase)
            want_obj, want_loc = ACTIONS[s.action]
            if want_obj and not s.object_names:
                raise PlannerError(f"step {i} ({s.action!r} {s.object_phrase!r}) has no object_names to ground it")
            if want_loc and not s.location_names:
                raise PlannerError(f"step {i} ({s.action!r} to {s.location_phrase!r}) has no location_names to ground it")
        self.steps = tuple(steps)
        self.masks_for = masks_for
        self.restart = restart

    @classmethod
    def for_task(cls, task, cameras) -> "OraclePlanner":
        """From a built `Task` and the `SimCameras` that render its scene."""
        return cls(task.plan(), cameras.masks_for)

    def next_index(self, history: Sequence[Plan]) -> int:
        n = len(history)
        if n < len(self.steps):
            return n
        return n % len(self.steps) if self.restart else len(self.steps) - 1

    def _masks(self, names: Sequence[str], obs: Observation, role: str) -> NDArray[np.bool_] | None:
        if not names:
            return None
        m = np.asarray(self.masks_for(tuple(names)), dtype=bool)
        want = tuple(obs.depth.shape[:3])
        if m.shape != want:
            raise PlannerError(f"{role} masks for {list(names)} have shape {m.shape}, the observation's views are {want}")
        return m

    def plan(self, instruction: str, history: Sequence[Plan], obs: Observation) -> Plan:
        t0 = time.perf_counter()
        step = self.steps[self.next_index(history)]
        text = format_plan(step.action, step.object_phrase, step.location_phrase)
        plan = Plan(
            action=step.action,
            object_phrase=step.object_phrase,
            location_phrase=step.location_phrase,
            text=text,
            object_masks=self._masks(step.object_names, obs, "object"),
            location_masks=self._masks(step.location_names, obs, "location"),
        )
        plan.timings_ms["oracle"] = (time.perf_counter() - t0) * 1e3
        return plan
