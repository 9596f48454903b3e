"""Session-wide tiny checkpoints and bundles for the export and runtime tests.

`tiny_checkpoint(preset)` and `tiny_bundle(preset, quant)` are factories: each checkpoint and
each bundle is written once per test session into a session temp dir and then shared. All
precisions of one preset reuse one set of fp32 graphs (torch exports once per preset).
`tiny_export(preset, quant)` gives the `ExportResult` (parity report, timings) of that bundle.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import pytest
import torch

PRESETS = ("tiny-a", "tiny-b")


@pytest.fixture(scope="session")
def export_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("export-cache")


@pytest.fixture(scope="session")
def tiny_checkpoint(export_cache: Path) -> Callable[[str], Path]:
    from export.gondola.tiny import write_tiny_checkpoint

    made: dict[str, Path] = {}

    def get(preset: str = "tiny-a") -> Path:
        if preset not in made:
            made[preset] = write_tiny_checkpoint(export_cache / "checkpoints" / preset, preset=preset, seed=0)
        return made[preset]

    return get


@pytest.fixture(scope="session")
def tiny_export(tiny_checkpoint, export_cache: Path):
    from export.to_onnx import export_bundle

    made: dict[tuple[str, str], object] = {}

    def get(preset: str = "tiny-a", quant: str = "fp32"):
        key = (preset, quant)
        if key not in made:
            threads = torch.get_num_threads()
            torch.set_num_threads(1)  # a loaded 2-core machine: one thread is the fastest and the steadiest
            try:
                made[key] = export_bundle(
                    tiny_checkpoint(preset), export_cache / "bundles" / f"{preset}-{quant}", quant,
                    threads=1, fp32_dir=export_cache / "fp32" / preset, log=lambda msg: None)
            finally:
                torch.set_num_threads(threads)
        return made[key]

    return get


@pytest.fixture(scope="session")
def tiny_bundle(tiny_export) -> Callable[[str, str], Path]:
    def get(preset: str = "tiny-a", quant: str = "fp32") -> Path:
        return tiny_export(preset, quant).bundle

    return get
