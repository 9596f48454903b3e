"""The int4 `llm` graph's decode branch rewritten to one Rust op per decoder layer
(`gondola.cpu::DecodeLayerQ4`) and one for the final norm and lm_head (`gondola.cpu::DecodeHeadQ4`),
in memory, on the CPU execution provider (rust_core/src/ort_op/decode.rs).

Why: at Sa2VA-1B size the branch is ~3000 onnxruntime nodes for one token; apart from the 169
int4 matmuls they cost ~10 ms of a ~43 ms step in per-node overhead, and attention over the
cache another ~5 ms (docs/benchmarks.md, "Planner"). Two dozen fused nodes leave the weight reads.

The branch is the one `export/quantize.py::prefill_switch` writes (an If whose else branch is
named "decode"). Its structure is read, not assumed: the MatMulNBits nodes in order (q, k, v, o,
gate, up, down per layer, then lm_head) with the shapes that order implies, the q/k/v biases,
the RMSNorm weights and epsilons, the RoPE tables of the RotaryEmbedding nodes and the SiLU gate.
Anything else is `NotFusable`, and the caller keeps the branch (its matmuls still run MatMulQ4).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from gondola_rt.errors import KernelError
from gondola_rt.planner.cpu_kernels.matmul_q4 import DOMAIN, float_initializers, node_attrs, supported

LAYER_OP, HEAD_OP = "DecodeLayerQ4", "DecodeHeadQ4"
DECODE_BRANCH = "decode"  # export/quantize.py's name for the one-position branch
ROLES = ("q", "k", "v", "o", "gate", "up", "down")


class NotFusable(KernelError):
    """The decode branch is not of the form the fused ops compute; says where it differs."""


class _Graph:
    """Producer / consumer / constant lookups over one graph."""

    def __init__(self, g: Any) -> None:
        from onnx import numpy_helper

        self.producer = {o: n for n in g.node for o in n.output}
        self.consumers: dict[str, list[Any]] = {}
        for n in g.node:
            for i in n.input:
                self.consumers.setdefault(i, []).append(n)
        self.tensors = {t.name: t for t in g.initializer}
        for n in g.node:
            if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value":
                self.tensors[n.output[0]] = n.attribute[0].t  # its own name may differ: see initializer()
        self._np = numpy_helper

    def const(self, name: str):
        from onnx import TensorProto

        t = self.tensors.get(name)
        if t is None or t.data_location == TensorProto.EXTERNAL:  # external data is not read here
            return None
        return self._np.to_array(t)

    def initializer(self, name: str) -> Any:
        """The constant `name` as an initializer of that name (a copy)."""
        from onnx import TensorProto

        t = TensorProto()
        t.CopyFrom(self.tensors[name])
        t.name = name
        return t

    def only_consumer(self, name: str, op: str) -> Any:
        users = self.consumers.get(name, [])
        if len(users) != 1 or users[0].op_type != op:
            raise NotFusable(f"{name}: expected one {op} to use it, got {[u.op_type for u in users]}")
        return users[0]

    def made_by(self, name: str, op: str) -> Any:
        node = self.producer.get(name)
        if node is None or node.op_type != op:
            raise NotFusable(f"{name}: expected a {op} to make it, got {node.op_type if node else 'a graph input'}")
        return node

    def weight_input(self, node: Any) -> tuple[str, str]:
        """(initializer input, other input) of a two-input node with one weight."""
        a, b = node.input[0], node.input[1]
        if a in self.tensors and b not in self.tensors:
            return a, b
        if b in self.tensors and a not in self.tensors:
            return b, a
        raise NotFusable(f"{node.name}: expected exactly one constant input")


def _norm(gr: _Graph, name: str) -> tuple[str, float]:
    """(weight, epsilon) of the RMSNorm whose output is `name`: weight * Cast(x * 1/sqrt(mean(x^2) + eps))."""
    weight, x = gr.weight_input(gr.made_by(name, "Mul"))
    frontier, seen = [x], []
    while frontier and len(seen) < 12:  # Cast, Mul, Div, Sqrt, Add(ReduceMean(Pow(x)), eps)
        node = gr.producer.get(frontier.pop(0))
        if node is None or node.op_type == "Constant":
            continue
        seen.append(node.op_type)
        if node.op_type == "Add" and any(gr.producer.get(i) is not None and gr.producer[i].op_type == "ReduceMean"
                                         for i in node.input):
            eps = gr.const(gr.weight_input(node)[0])
            if eps is None or eps.size != 1:
                raise NotFusable(f"{node.name}: RMSNorm epsilon is not a scalar constant")
            return weight, float(eps.reshape(()))
        frontier += [i for i in node.input if i not in gr.tensors]
    raise NotFusable(f"{name}: not an RMSNorm (walked {seen})")


def _is_silu_gate(gr: _Graph, down_in: str, gate_out: str, up_out: str) -> bool:
    mul = gr.made_by(down_in, "Mul")
    if up_out not in mul.input:
        return False
    silu = gr.producer.get(next((i for i in mul.input if i != up_out), ""))
    if silu is None or silu.op_type != "Mul" or gate_out not in silu.input:
        return False
    sig = gr.producer.get(next((i for i in silu.input if i != gate_out), ""))
    return sig is not None and sig.op_type == "Sigmoid" and list(sig.input) == [gate_out]


def _decode_if(model: Any) -> tuple[Any, Any] | None:
    for node in model.graph.node:
        if node.op_type == "If":
            for a in node.attribute:
                if a.name == "else_branch" and a.g.name == DECODE_BRANCH:
                    return node, a
    return None


@dataclass
class _Rope:
    cos: str = ""
    sin: str = ""
    head_dim: int = 0


def _rotary(gr: _Graph, add: Any, rope: _Rope, q_width: int, kv_width: int) -> None:
    """Checks the RotaryEmbedding after a q/k bias Add; the first one fixes the tables (and so
    head_dim), every later one must use the same."""
    rot = gr.only_consumer(add.output[0], "RotaryEmbedding")
    if node_attrs(rot).get("interleaved", 0) != 0 or rot.input[1] != "position_ids":
        raise NotFusable(f"{rot.name}: expected rotate-half RoPE at position_ids")
    if not rope.cos:
        table = gr.const(rot.input[2])
        head_dim = 2 * table.shape[1] if table is not None and table.ndim == 2 else 0
        if head_dim == 0 or q_width % head_dim or kv_width % head_dim:
            raise NotFusable(f"{rot.name}: RoPE tables of {None if table is None else table.shape} "
                             f"do not divide q ({q_width}) and k ({kv_width}) into heads")
        rope.cos, rope.sin, rope.head_dim = rot.input[2], rot.input[3], head_dim
    elif (rot.input[2], rot.input[3]) != (rope.cos, rope.sin):
        raise NotFusable(f"{rot.name}: layers use different RoPE tables")


def _layer_weights(gr: _Graph, i: int, mm: list[Any], rope: _Rope, q_width: int, kv_width: int
                   ) -> tuple[list[str], float]:
    """Layer i's weight inputs of DecodeLayerQ4 (norms, then B / scales / bias of q, k, v and
    B / scales of o, gate, up, down) and its RMSNorm epsilon."""
    q, k, v, o, gate, up, down = mm
    if not (q.input[0] == k.input[0] == v.input[0] and gate.input[0] == up.input[0]):
        raise NotFusable(f"layer {i}: q/k/v (or gate/up) do not share their input")
    biases = []
    for node in (q, k, v):
        add = gr.only_consumer(node.output[0], "Add")
        biases.append(gr.weight_input(add)[0])
        if node is not v:
            _rotary(gr, add, rope, q_width, kv_width)
    in_norm, eps = _norm(gr, q.input[0])
    post_norm, post_eps = _norm(gr, gate.input[0])
    if post_eps != eps:
        raise NotFusable(f"layer {i}: RMSNorm epsilons differ ({eps}, {post_eps})")
    if not _is_silu_gate(gr, down.input[0], gate.output[0], up.output[0]):
        raise NotFusable(f"layer {i}: the MLP is not down(silu(gate(x)) * up(x))")
    qkv = [name for node, bias in zip((q, k, v), biases) for name in (node.input[1], node.input[2], bias)]
    rest = [name for node in (o, gate, up, down) for name in (node.input[1], node.input[2])]
    return [in_norm, post_norm, *qkv, *rest], eps


def fuse(model: Any) -> int | None:
    """Rewrites `model`'s decode branch in place and returns how many layers it fused; None when
    it has no such branch. Raises NotFusable (the model untouched) when the branch differs from
    the form in the module docstring, its MatMulNBits included (matmul_q4.supported). The
    residual wiring and the attention between the checked parts are taken as
    export/onnx_graphs.py::LLMGraph writes them; the tests compare the fused graph's outputs
    with the branch's."""
    import onnx
    from onnx import helper

    found = _decode_if(model)
    if found is None:
        return None
    if_node, attr = found
    gr = _Graph(attr.g)
    outer = list(if_node.output)
    layers = (len(outer) - 2) // 2
    want = ["logits", "hidden_states"] + [f"present.{i}.{k}" for i in range(layers) for k in ("key", "value")]
    if layers < 1 or outer != want:
        raise NotFusable(f"If outputs {outer[:4]}...: expected logits, hidden_states, present.<i>.key/value")
    mm = [n for n in attr.g.node if n.op_type == "MatMulNBits"]
    if len(mm) != 7 * layers + 1:
        raise NotFusable(f"{len(mm)} MatMulNBits nodes for {layers} layers: expected {7 * layers + 1}")
    float_inits = float_initializers(model)
    mm_attrs = [node_attrs(n) for n in mm]
    for n, a in zip(mm, mm_attrs):
        if not supported(n, a, float_inits):
            raise NotFusable(f"{n.name}: a MatMulNBits form the Rust kernel does not read")
    kn = [(a["K"], a["N"]) for a in mm_attrs]
    hidden, q_width = kn[0]
    kv_width, inter = kn[1][1], kn[4][1]
    shapes = [(hidden, q_width), (hidden, kv_width), (hidden, kv_width), (q_width, hidden),
              (hidden, inter), (hidden, inter), (inter, hidden)]

    nodes, keep, rope, h, eps = [], [], _Rope(), "inputs_embeds", 0.0
    outs = [o.name for o in attr.g.output]
    for i in range(layers):
        if kn[7 * i: 7 * i + 7] != shapes:
            raise NotFusable(f"layer {i}: MatMulNBits (K, N) {kn[7 * i: 7 * i + 7]}, expected {shapes} "
                             f"for {', '.join(ROLES)}")
        weights, eps = _layer_weights(gr, i, mm[7 * i: 7 * i + 7], rope, q_width, kv_width)
        ins = [h, "attention_mask", "position_ids", f"past_key_values.{i}.key", f"past_key_values.{i}.value",
               *weights, rope.cos, rope.sin]
        h_next = f"{DECODE_BRANCH}/fused/hidden.{i + 1}"
        nodes.append(helper.make_node(
            LAYER_OP, ins, [h_next, outs[2 + 2 * i], outs[3 + 2 * i]], name=f"{DECODE_BRANCH}/fused/layer.{i}",
            domain=DOMAIN, hidden_size=hidden, heads=q_width // rope.head_dim, kv_heads=kv_width // rope.head_dim,
            head_dim=rope.head_dim, intermediate_size=inter, epsilon=eps))
        keep += ins[5:]
        h = h_next
    lm = mm[-1]
    if kn[-1][0] != hidden:
        raise NotFusable(f"{lm.name}: lm_head K={kn[-1][0]}, expected {hidden}")
    final_norm, final_eps = _norm(gr, outs[1])  # hidden_states: the final norm's output
    last = gr.producer.get(lm.input[0])  # lm_head reads its last row
    if lm.input[0] != outs[1] and not (last is not None and last.op_type == "Slice" and last.input[0] == outs[1]):
        raise NotFusable(f"{lm.name}: lm_head does not read the final norm's output")
    nodes.append(helper.make_node(
        HEAD_OP, [h, final_norm, lm.input[1], lm.input[2]], outs[:2], name=f"{DECODE_BRANCH}/fused/head",
        domain=DOMAIN, hidden_size=hidden, vocab_size=kn[-1][1], epsilon=final_eps))
    keep += [final_norm, lm.input[1], lm.input[2]]

    missing = [n for n in dict.fromkeys(keep) if n not in gr.tensors]
    if missing:
        raise NotFusable(f"weights not found as constants: {missing[:3]}")
    inits = [gr.initializer(n) for n in dict.fromkeys(keep)]
    attr.g.CopyFrom(helper.make_graph(nodes, DECODE_BRANCH, [], list(attr.g.output), inits))
    if not any(o.domain == DOMAIN for o in model.opset_import):
        model.opset_import.append(onnx.helper.make_opsetid(DOMAIN, 1))
    return layers
