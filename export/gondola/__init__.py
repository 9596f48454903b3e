"""The Gondola planner in the Sa2VA Hugging Face checkpoint layout (torch, CPU fp32).

- `config`: `GondolaConfig`, parsed and validated from a checkpoint's `config.json`.
- `model`: `GondolaPlanner` (InternViT + Qwen2 + mlp1 + text_hidden_fcs + SAM2).
- `checkpoint`: `load_checkpoint(dir)` for a local Sa2VA-layout directory.
- `tiny`: `write_tiny_checkpoint(dir, preset)`, random-weight checkpoints for tests and benchmarks.
- `reference`: `torch_plan_step(...)`, the torch side of the ONNX parity checks.

Submodules are imported on use (`from export.gondola.checkpoint import load_checkpoint`).
"""
