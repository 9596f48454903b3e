"""The Rust 4-bit decode matmul (`gondola.cpu::MatMulQ4`, rust_core/src/ort_op.rs) in place of
onnxruntime's `com.microsoft::MatMulNBits` on the CPU execution provider.

Why: onnxruntime 1.32's MLAS kernel for MatMulNBits streams the int4 `llm` weights at ~7 GB/s
per core, under memory speed, and it is 80 % of a decode step (docs/bundle.md, "The int4 decode
kernel on CPU"). The bundle keeps the standard op (it runs on every provider); at load time, on CPU
only, the runtime rewrites the nodes it supports in memory — 4 bits, block 32, symmetric (no
zero points), fp32 scales, no g_idx or bias — and registers the op library (the `gondola_rt._core`
extension itself exports `RegisterCustomOps`). Other MatMulNBits nodes stay as they are.

`GONDOLA_CPU_KERNELS=off` (or `load_bundle(..., cpu_kernels=False)`) keeps onnxruntime's kernel.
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
log = logging.getLogger(__name__)


def env_enabled(env: Mapping[str, str] | None = None) -> bool:
    """False when GONDOLA_CPU_KERNELS says off/0/false/no; an unknown value is an error."""
    raw = (os.environ if env is None else env).get(ENV_VAR, "").strip().lower()
    if raw in ("", "on", "1", "true", "yes"):
        return True
    if raw in ("off", "0", "false", "no"):
        return False
    raise ValueError(f"{ENV_VAR}={raw!r}: expected on or off")


def available() -> bool:
    """Whether this CPU runs the kernel's AVX-512 VNNI path (elsewhere MLAS is the faster one)."""
    from gondola_rt import _core

    return bool(_core.q4_fast_path())


def library_path() -> str:
    from gondola_rt import _core

    return str(_core.__file__)


def _attrs(node: Any) -> dict[str, Any]:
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


def _supported(node: Any, attrs: dict[str, Any], float_inits: set[str]) -> bool:
    """A MatMulNBits node of the one form MatMulQ4 computes."""
    extra = [i for i in node.input[3:] if i]
    return (attrs.get("bits", 4) == 4 and attrs.get("block_size") == 32 and not extra and len(node.input) >= 3
            and node.input[2] in float_inits and "K" in attrs and "N" in attrs)


def swap(model: Any) -> int:
    """Rewrites, in place, the supported MatMulNBits nodes of `model` (If branches included) to
    gondola.cpu::MatMulQ4; returns how many."""
    import onnx

    graphs = _graphs(model.graph)
    float_inits = {t.name for g in graphs for t in g.initializer if t.data_type == onnx.TensorProto.FLOAT}
    n = 0
    for node in (node for g in graphs for node in g.node):
        if node.op_type != "MatMulNBits" or node.domain != "com.microsoft":
            continue
        attrs = _attrs(node)
        if not _supported(node, attrs, float_inits):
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


@dataclass(frozen=True)
class SwappedGraph:
    """A graph to create the session from: the rewritten model, weights included, as bytes."""

    model: bytes
    swapped: int


# protobuf's limit on one serialised message
PROTO_LIMIT = 2**31 - 1


def swapped_graph(path: Path) -> SwappedGraph | None:
    """The graph at `path` with its MatMulNBits nodes swapped, or None when it has none the
    kernel supports or it is too large for one protobuf message (2 GB; it then keeps
    MatMulNBits, and says so). External data is read into the message: onnxruntime refuses
    external data paths outside the working directory for a model given as bytes. Drop the bytes
    once the session exists (loading peaks at about three times the graph's size)."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    n = swap(model)
    if n == 0:
        return None
    external = sum(int(kv.value) for g in _graphs(model.graph) for t in g.initializer
                   if t.data_location == onnx.TensorProto.EXTERNAL for kv in t.external_data if kv.key == "length")
    if model.ByteSize() + external > PROTO_LIMIT:
        log.warning("%s: %.1f GB is too large to swap MatMulNBits for gondola.cpu::MatMulQ4 in memory; "
                    "onnxruntime's MatMulNBits runs", path, (model.ByteSize() + external) / 1e9)
        return None
    onnx.load_external_data_for_model(model, str(path.parent))
    return SwappedGraph(model.SerializeToString(), n)


def register(so: Any) -> None:
    so.register_custom_ops_library(library_path())
