"""Evaluation at scale: a planner or a policy run over many episodes or a dataset split, with
metrics and their provenance. An evaluation backend (another simulator, a benchmark's server, a
batch runner) goes here, one module each.
"""
