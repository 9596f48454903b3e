"""The simulated task suite. `all_tasks()` imports every level module and lists their variations.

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


__all__ = ["PlanStep", "Task", "register", "registry", "all_tasks", "tasks_at_level"]
