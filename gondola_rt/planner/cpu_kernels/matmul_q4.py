"""The `gondola.cpu::MatMulQ4` rewrite: each int4 MatMulNBits node of the one form the Rust
kernel computes (4 bits, block 32, symmetric, fp32 scales, no g_idx or bias) becomes MatMulQ4,
in place; the helpers here read ONNX nodes and are shared with fuse_decode_layers.py."""

from __future__ import annotations

from typing import Any

DOMAIN = "gondola.cpu"
OP = "MatMulQ4"


def node_attrs(node: Any) -> dict[str, Any]:
    import onnx

    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def graphs_of(graph: Any) -> list[Any]:
    """`graph` and every subgraph under it (If branches included)."""
    import onnx

    out = [graph]
    for node in graph.node:
        for a in node.attribute:
            for sub in ([a.g] if a.type == onnx.AttributeProto.GRAPH else list(a.graphs)):
                out += graphs_of(sub)
    return out


def supported(node: Any, attrs: dict[str, Any], float_inits: set[str]) -> bool:
    """A MatMulNBits node of the one form MatMulQ4 computes."""
    extra = [i for i in node.input[3:] if i]
    return (attrs.get("bits", 4) == 4 and attrs.get("block_size") == 32 and not extra and len(node.input) >= 3
            and node.input[2] in float_inits and "K" in attrs and "N" in attrs)


def float_initializers(model: Any) -> set[str]:
    import onnx

    return {t.name for g in graphs_of(model.graph) for t in g.initializer if t.data_type == onnx.TensorProto.FLOAT}


def swap(model: Any) -> int:
    """Rewrites, in place, the supported MatMulNBits nodes of `model` (If branches included) to
    gondola.cpu::MatMulQ4; returns how many."""
    import onnx

    float_inits = float_initializers(model)
    n = 0
    for node in (node for g in graphs_of(model.graph) for node in g.node):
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
