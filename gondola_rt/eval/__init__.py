"""Evaluation at scale: running a planner or a policy over many episodes or a dataset split and
reporting metrics with their provenance. Empty so far; `gondola-rt --sim` (gondola_rt.commands.sim)
runs the task suite, and train/eval_onnx.py scores a planner bundle on a dataset. An evaluation
backend (another simulator, a benchmark's server, a batch runner) goes here, one module each.
"""
