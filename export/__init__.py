"""The export side of gondola-rt: torch definitions, checkpoint I/O, ONNX export (may import torch)."""
