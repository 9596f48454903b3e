"""What every motion policy shares with the loop: the error that asks for a re-plan, and the
optional feedback hooks."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from gondola_rt.errors import GondolaError


class GroundingError(GondolaError, RuntimeError):
    """The cloud has no (or too few) points with the label an action needs."""


@runtime_checkable
class PolicyFeedback(Protocol):
    def reset(self) -> None:
        """A new episode starts."""

    def on_plan(self, plan_text: str) -> None:
        """Called before `predict` with the plan the prediction is for."""

    def on_executed(self, num_executed: int, completed: bool) -> None:
        """After a chunk: how many of the last prediction's poses ran, and whether a stop pose ran."""
