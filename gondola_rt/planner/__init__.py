"""Planners: (instruction, history, observation) -> Plan (`gondola_rt.interfaces.Planner`).

`OraclePlanner` replays a task's ground-truth plan with the simulator's masks (the paper's
ground-truth setting). `gondola_rt.planner.onnx_planner.OnnxPlanner` is the Gondola planner on
ONNX Runtime over a model bundle. Both are imported when first used, so importing a submodule
(the prompt, the CPU kernels) loads neither the simulator nor onnxruntime.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from gondola_rt.planner.oracle import OraclePlanner

__all__ = ["OraclePlanner"]


def __getattr__(name: str):
    if name == "OraclePlanner":
        from gondola_rt.planner.oracle import OraclePlanner

        return OraclePlanner
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
