"""Planners: (instruction, history, observation) -> Plan (`gondola_rt.interfaces.Planner`).

`OraclePlanner` replays a task's ground-truth plan with the simulator's masks (the paper's
ground-truth setting). `gondola_rt.planner.onnx_planner.OnnxPlanner` is the Gondola planner on
ONNX Runtime over a model bundle (not imported here: it pulls in onnxruntime and tokenizers).
"""

from gondola_rt.planner.oracle import OraclePlanner

__all__ = ["OraclePlanner"]
