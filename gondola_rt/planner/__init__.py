"""Planners: (instruction, history, observation) -> Plan (`gondola_rt.interfaces.Planner`).

`OraclePlanner` replays a task's ground-truth plan with the simulator's masks (the paper's
ground-truth setting). The ONNX Gondola planner will implement the same protocol.
"""

from gondola_rt.planner.oracle import OraclePlanner

__all__ = ["OraclePlanner"]
