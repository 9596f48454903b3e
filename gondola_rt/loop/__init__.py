"""The closed loop, one implementation for the sim and the real cell: observe, plan, ground, fuse,
act, re-plan (`episode`), with every pose checked by the safety envelope (`safety`) before it runs,
and the plan grammar every planner writes and the loop reads (`plan_text`).

`run_episode` and the rest of `episode` are imported when first used, so that `plan_text` (read by
the planners, the datasets and the training code) loads without the loop.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from gondola_rt.loop.episode import STAGES, EpisodeResult, StepLog, label_images, run_episode

__all__ = ["STAGES", "EpisodeResult", "StepLog", "label_images", "run_episode"]


def __getattr__(name: str):
    if name in __all__:
        from gondola_rt.loop import episode

        return getattr(episode, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
