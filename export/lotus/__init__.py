"""The 3D-LOTUS++ motion policy (MotionPlannerPTV3CA) over precomputed PTv3 index tensors, and its
ONNX export (docs/policy.md)."""
