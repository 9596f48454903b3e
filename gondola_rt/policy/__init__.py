"""Motion policies: (action name, labelled fused cloud) -> up to 5 key poses.

`GeometricPolicy` computes motion primitives from the cloud; the learned ONNX policy plugs into
the same `gondola_rt.interfaces.Policy` protocol. Both raise `GroundingError` when the cloud lacks
the points an action needs, which the loop answers with a re-plan (then a safe stop).

A policy may also implement the optional `PolicyFeedback` hooks; the loop calls them when present
(a stateless learned policy needs none of them).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable


class GroundingError(RuntimeError):
    """The cloud has no (or too few) points with the label an action needs."""


@runtime_checkable
class PolicyFeedback(Protocol):
    def reset(self) -> None:
        """A new episode starts."""

    def on_plan(self, plan_text: str) -> None:
        """Called before `predict` with the plan the prediction is for."""

    def on_executed(self, num_executed: int, completed: bool) -> None:
        """After a chunk: how many of the last prediction's poses ran, and whether a stop pose ran."""


from gondola_rt.policy.geometric import GeometricPolicy, PrimitiveParams  # noqa: E402

__all__ = ["GeometricPolicy", "GroundingError", "PolicyFeedback", "PrimitiveParams"]
