"""The Rust int4 decode kernels (rust_core/src/ort_op/) in place of onnxruntime's
`com.microsoft::MatMulNBits` on the CPU execution provider.

Why: onnxruntime 1.32's MLAS kernel for MatMulNBits streams the int4 `llm` weights at ~7 GB/s
per core, under memory speed, and the ~3000 small nodes around the matmuls cost another quarter
of a decode step (docs/bundle.md, "The int4 decode kernels on CPU"). The bundle keeps the
standard ops (they run on every provider); at load time, on CPU only, the runtime rewrites the
graph in memory and registers the op library (the `gondola_rt._core` extension itself exports
`RegisterCustomOps`). Levels:
- `layers` (the default): the decode branch becomes one `gondola.cpu::DecodeLayerQ4` per decoder
  layer and one `gondola.cpu::DecodeHeadQ4` (fuse_decode_layers.py); a branch of
  another form is kept (logged) and gets the next level;
- `matmul`: each MatMulNBits node of the supported form — 4 bits, block 32, symmetric (no zero
  points), fp32 scales, no g_idx or bias — becomes `gondola.cpu::MatMulQ4`; others stay;
- `off`: onnxruntime's own kernels.

`GONDOLA_CPU_KERNELS=on|layers|matmul|off` (or `load_bundle(..., cpu_kernels=...)`) chooses.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from gondola_rt.errors import KernelError
from gondola_rt.planner.cpu_kernels import fuse_decode_layers
from gondola_rt.planner.cpu_kernels.matmul_q4 import DOMAIN, OP, graphs_of, swap

ENV_VAR = "GONDOLA_CPU_KERNELS"
LEVELS = ("layers", "matmul", "off")
_ENV_WORDS = {"": "layers", "on": "layers", "1": "layers", "true": "layers", "yes": "layers", "layers": "layers",
              "matmul": "matmul", "off": "off", "0": "off", "false": "off", "no": "off"}
log = logging.getLogger(__name__)


def env_level(env: Mapping[str, str] | None = None) -> str:
    """The level GONDOLA_CPU_KERNELS asks for (unset: layers); an unknown value is an error."""
    raw = (os.environ if env is None else env).get(ENV_VAR, "").strip().lower()
    if raw not in _ENV_WORDS:
        raise KernelError(f"{ENV_VAR}={raw!r}: expected on, layers, matmul or off")
    return _ENV_WORDS[raw]


def available() -> bool:
    """Whether this CPU runs the kernel's AVX-512 VNNI path (elsewhere MLAS is the faster one)."""
    from gondola_rt import _core

    return bool(_core.q4_fast_path())


def level_of(cpu_kernels: bool | str | None) -> str:
    """load_bundle's `cpu_kernels` as a level: None follows GONDOLA_CPU_KERNELS where this CPU has
    the fast path (off elsewhere), True is layers, False is off."""
    if cpu_kernels is None:
        level = env_level()
        return level if available() else "off"
    if isinstance(cpu_kernels, bool):
        return "layers" if cpu_kernels else "off"
    if cpu_kernels not in LEVELS:
        raise KernelError(f"cpu_kernels={cpu_kernels!r}: expected True, False, None or one of {', '.join(LEVELS)}")
    return cpu_kernels


def library_path() -> str:
    from gondola_rt import _core

    return str(_core.__file__)


def fuse_layers(model: Any, where: Any = "") -> dict[str, int]:
    """`model`'s decode branch fused in place (fuse_decode_layers.fuse) -> {op: nodes}; {} when it has
    none, or when it is of another form (logged; the model is then untouched)."""
    try:
        layers = fuse_decode_layers.fuse(model)
    except fuse_decode_layers.NotFusable as e:
        log.warning("%s: the decode branch stays as onnxruntime nodes (%s)", where, e)
        return {}
    return {fuse_decode_layers.LAYER_OP: layers, fuse_decode_layers.HEAD_OP: 1} if layers else {}


@dataclass(frozen=True)
class SwappedGraph:
    """A graph to create the session from: the rewritten model, weights included, as bytes, and
    the Rust ops it now holds ({op name: nodes})."""

    model: bytes
    ops: dict[str, int]


# protobuf's limit on one serialised message
PROTO_LIMIT = 2**31 - 1


def swapped_graph(path: Path, level: str = "layers") -> SwappedGraph | None:
    """The graph at `path` rewritten at `level` (module docstring), or None when nothing in it is
    rewritten or it is too large for one protobuf message (2 GB; it then keeps onnxruntime's ops,
    and says so). External data is read into the message: onnxruntime refuses external data
    paths outside the working directory for a model given as bytes. Drop the bytes once the
    session exists (loading peaks at about three times the graph's size)."""
    import onnx

    if level not in LEVELS:
        raise KernelError(f"level {level!r}: expected one of {', '.join(LEVELS)}")
    if level == "off":
        return None
    model = onnx.load(str(path), load_external_data=False)
    ops = fuse_layers(model, path) if level == "layers" else {}
    n = swap(model)
    if n:
        ops[OP] = n
    if not ops:
        return None
    external = sum(int(kv.value) for g in graphs_of(model.graph) for t in g.initializer
                   if t.data_location == onnx.TensorProto.EXTERNAL for kv in t.external_data if kv.key == "length")
    if model.ByteSize() + external > PROTO_LIMIT:
        log.warning("%s: %.1f GB is too large to rewrite for the Rust kernels in memory; onnxruntime's "
                    "MatMulNBits runs", path, (model.ByteSize() + external) / 1e9)
        return None
    onnx.load_external_data_for_model(model, str(path.parent))
    return SwappedGraph(model.SerializeToString(), ops)


def register(so: Any) -> None:
    so.register_custom_ops_library(library_path())
