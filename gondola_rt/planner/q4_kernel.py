"""The Rust int4 decode kernels (rust_core/src/ort_op/) in place of onnxruntime's
`com.microsoft::MatMulNBits` on the CPU execution provider.

Why: onnxruntime 1.32's MLAS kernel for MatMulNBits streams the int4 `llm` weights at ~7 GB/s
per core, under memory speed, and the ~3000 small nodes around the matmuls cost another quarter
of a decode step (docs/bundle.md, "The int4 decode kernels on CPU"). The bundle keeps the
standard ops (they run on every provider); at load time, on CPU only, the runtime rewrites the
graph in memory and registers the op library (the `gondola_rt._core` extension itself exports
`RegisterCustomOps`). Levels:
- `layers` (the default): the decode branch becomes one `gondola.cpu::DecodeLayerQ4` per decoder
  layer and one `gondola.cpu::DecodeHeadQ4` (gondola_rt/planner/decode_fusion.py); a branch of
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

DOMAIN = "gondola.cpu"
OP = "MatMulQ4"
ENV_VAR = "GONDOLA_CPU_KERNELS"
LEVELS = ("layers", "matmul", "off")
_ENV_WORDS = {"": "layers", "on": "layers", "1": "layers", "true": "layers", "yes": "layers", "layers": "layers",
              "matmul": "matmul", "off": "off", "0": "off", "false": "off", "no": "off"}
log = logging.getLogger(__name__)


def env_level(env: Mapping[str, str] | None = None) -> str:
    """The level GONDOLA_CPU_KERNELS asks for (unset: layers); an unknown value is an error."""
    raw = (os.environ if env is None else env).get(ENV_VAR, "").strip().lower()
    if raw not in _ENV_WORDS:
        raise ValueError(f"{ENV_VAR}={raw!r}: expected on, layers, matmul or off")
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
        raise ValueError(f"cpu_kernels={cpu_kernels!r}: expected True, False, None or one of {', '.join(LEVELS)}")
    return cpu_kernels


def library_path() -> str:
    from gondola_rt import _core

    return str(_core.__file__)


def node_attrs(node: Any) -> dict[str, Any]:
    import onnx

    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def _graphs(graph: Any) -> list[Any]:
    """`graph` and every subgraph under it (If branches included)."""
    import onnx

    out = [graph]
    for node in graph.node:
        for a in node.attribute:
            for sub in ([a.g] if a.type == onnx.AttributeProto.GRAPH else list(a.graphs)):
                out += _graphs(sub)
    return out


def supported(node: Any, attrs: dict[str, Any], float_inits: set[str]) -> bool:
    """A MatMulNBits node of the one form MatMulQ4 computes."""
    extra = [i for i in node.input[3:] if i]
    return (attrs.get("bits", 4) == 4 and attrs.get("block_size") == 32 and not extra and len(node.input) >= 3
            and node.input[2] in float_inits and "K" in attrs and "N" in attrs)


def float_initializers(model: Any) -> set[str]:
    import onnx

    return {t.name for g in _graphs(model.graph) for t in g.initializer if t.data_type == onnx.TensorProto.FLOAT}


def swap(model: Any) -> int:
    """Rewrites, in place, the supported MatMulNBits nodes of `model` (If branches included) to
    gondola.cpu::MatMulQ4; returns how many."""
    import onnx

    float_inits = float_initializers(model)
    n = 0
    for node in (node for g in _graphs(model.graph) for node in g.node):
        if node.op_type != "MatMulNBits" or node.domain != "com.microsoft":
            continue
        attrs = node_attrs(node)
        if not supported(node, attrs, float_inits):
            continue
        inputs = list(node.input[:3])
        del node.input[:]
        node.input.extend(inputs)
        del node.attribute[:]
        node.attribute.extend(onnx.helper.make_attribute(k, int(attrs.get(k, 4))) for k in ("K", "N", "bits", "block_size"))
        node.op_type, node.domain = OP, DOMAIN
        n += 1
    if n and not any(o.domain == DOMAIN for o in model.opset_import):
        model.opset_import.append(onnx.helper.make_opsetid(DOMAIN, 1))
    return n


def fuse_layers(model: Any, where: Any = "") -> dict[str, int]:
    """`model`'s decode branch fused in place (decode_fusion.fuse) -> {op: nodes}; {} when it has
    none, or when it is of another form (logged; the model is then untouched)."""
    from gondola_rt.planner import decode_fusion

    try:
        layers = decode_fusion.fuse(model)
    except decode_fusion.NotFusable as e:
        log.warning("%s: the decode branch stays as onnxruntime nodes (%s)", where, e)
        return {}
    return {decode_fusion.LAYER_OP: layers, decode_fusion.HEAD_OP: 1} if layers else {}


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
        raise ValueError(f"level {level!r}: expected one of {', '.join(LEVELS)}")
    if level == "off":
        return None
    model = onnx.load(str(path), load_external_data=False)
    ops = fuse_layers(model, path) if level == "layers" else {}
    n = swap(model)
    if n:
        ops[OP] = n
    if not ops:
        return None
    external = sum(int(kv.value) for g in _graphs(model.graph) for t in g.initializer
                   if t.data_location == onnx.TensorProto.EXTERNAL for kv in t.external_data if kv.key == "length")
    if model.ByteSize() + external > PROTO_LIMIT:
        log.warning("%s: %.1f GB is too large to rewrite for the Rust kernels in memory; onnxruntime's "
                    "MatMulNBits runs", path, (model.ByteSize() + external) / 1e9)
        return None
    onnx.load_external_data_for_model(model, str(path.parent))
    return SwappedGraph(model.SerializeToString(), ops)


def register(so: Any) -> None:
    so.register_custom_ops_library(library_path())
