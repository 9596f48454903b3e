"""Fusion: K depth views and per-view label images -> the labelled point cloud the policy reads.

- `fuse`: `Fusion` and `FusionParams`, the typed front of the Rust core (`gondola_rt._core`);
- `cloud`: the `FusedCloud` it returns, and the label images it takes;
- `scenes`: analytic synthetic scenes (`gondola-rt fusion-demo`, the benches, the fusion tests).
"""

from gondola_rt.fusion.cloud import FusedCloud, paint_label_images
from gondola_rt.fusion.fuse import Fusion, FusionParams

__all__ = ["Fusion", "FusionParams", "FusedCloud", "paint_label_images"]
