"""The simulated task suite. `all_tasks()` imports every level module and lists their variations.

`training_tasks()` is the training split (level 1's variations plus `train_variations`), kept
apart from the test levels 2–4.

Shared pieces for the level modules: `base` (Task, PlanStep, register), `colors` (the paper's 20
colour names, name cleaning), `objects` (placements, bowl, target pad, pull drawer, state checks).
"""

from __future__ import annotations

from gondola_rt.sim.tasks.base import PlanStep, Task, register, registry

_MODULES = ("level1", "level2", "level3", "level4")


def all_tasks() -> dict[str, type[Task]]:
    """Every registered task variation by name, in registration order (imports the level modules
    on first call; a level module that is missing or fails to import is an error)."""
    import importlib

    for m in _MODULES:
        importlib.import_module(f"gondola_rt.sim.tasks.{m}")
    return registry()


def tasks_at_level(level: int) -> dict[str, type[Task]]:
    return {n: t for n, t in all_tasks().items() if t.level == level}


def training_tasks() -> dict[str, type[Task]]:
    """The training split: every level-1 variation, then the training-only variations of
    `train_variations` (not in `all_tasks()`), by name."""
    from gondola_rt.sim.tasks.train_variations import train_registry

    return {**tasks_at_level(1), **train_registry()}


__all__ = ["PlanStep", "Task", "register", "registry", "all_tasks", "tasks_at_level", "training_tasks"]
