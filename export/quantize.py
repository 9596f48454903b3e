"""Per-graph precision of a bundle, and the quantisers that produce it from the fp32 graphs.

Recipes as measured by bench/planner.py and bench/planner_levers.py (docs/benchmarks.md):
- int4: MatMulNBits, 4 bits, block 32, symmetric, accuracy_level 4 (int8 activations, 1.5x faster).
  The `llm` graph holds it for decode only: an If on the sequence length runs the int8 graph for
  any call with more than one position (prefill), where MatMulNBits is no faster than fp32 (see
  `prefill_switch`).
- int8: dynamic QInt8 on MatMul only (Conv stays fp32: better mask IoU and faster on the SAM2 encoder),
  with 7-bit weights so that no CPU's integer kernel can saturate (`quantize_dynamic_int8`).
- fp16: onnxruntime's float16 converter with fp32 I/O, for GPU targets.
Each quantised graph is checked to hold the quantised op; none is an error, never a silent fp32 file.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import onnx

from export.onnx_graphs import EXTERNAL_DATA_BYTES, save_graph, weight_bytes
from gondola_rt.bundle import PLANNER_GRAPHS

QUANTS: tuple[str, ...] = ("fp32", "fp16", "int8", "int4")

_INT8_OUTSIDE_LLM = {"vision": "int8", "sam2_encoder": "int8"}
PLAN: dict[str, dict[str, str]] = {
    "fp32": {g: "fp32" for g in PLANNER_GRAPHS},
    "fp16": {g: "fp16" for g in PLANNER_GRAPHS},
    "int8": {g: "fp32" for g in PLANNER_GRAPHS} | _INT8_OUTSIDE_LLM | {"llm": "int8"},
    "int4": {g: "fp32" for g in PLANNER_GRAPHS} | _INT8_OUTSIDE_LLM | {"llm": "int4"},
}

# The op whose presence proves a precision was applied.
PROOF_OP = {"int8": "MatMulInteger", "int4": "MatMulNBits"}

INT4_BLOCK_SIZE = 32
INT4_ACCURACY_LEVEL = 4


# Int8 weights are quantised to 7 bits, |q| <= 64 (onnxruntime's `reduce_range`). ONNX Runtime's
# u8 x s8 GEMM on x86-64 CPUs without VNNI (AVX2's vpmaddubsw) adds each pair of adjacent products
# into a saturating 16-bit lane: 255 * (|w0| + |w1|) stays within 32767 for every activation only
# when |w| <= 64. With full 8-bit weights the pair sums clip on AVX2 (logits off by a third of their
# scale on the policy) while AVX-512 VNNI and AMX, which accumulate in 32 bits, never clip: the same
# bundle would give different results on different CPUs. Per-output-channel scales win back most of
# the bit that the smaller range gives up.
INT8_WEIGHT_MAX = 64
INT8_PAIR_LIMIT = 32767  # the int16 lane that AVX2's vpmaddubsw saturates at
INT8_PER_CHANNEL = True


class QuantizationError(RuntimeError):
    """A quantiser ran but did not produce the quantised graph it should have."""


def quantize_dynamic_int8(src: Path, dst: Path, op_types: tuple[str, ...] = ("MatMul",), **options) -> None:
    """Dynamic int8 of the `op_types` nodes in `src` (the bundles: MatMul only), written to `dst`: u8
    activations quantised per call, 7-bit signed per-channel weights (see INT8_WEIGHT_MAX).
    `options` go to onnxruntime's quantize_dynamic."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    level = logging.getLogger().level
    logging.getLogger().setLevel(logging.ERROR)  # the quantiser logs every skipped node at INFO
    try:
        quantize_dynamic(str(src), str(dst), op_types_to_quantize=list(op_types), weight_type=QuantType.QInt8,
                         reduce_range=True, per_channel=INT8_PER_CHANNEL, **options)
    finally:
        logging.getLogger().setLevel(level)


def int8_weight_magnitude(model: onnx.ModelProto | onnx.GraphProto) -> int:
    """The largest |q| over the constant int8 weights of every MatMulInteger (subgraphs included);
    0 when there are none."""
    from onnx import numpy_helper

    graph = model.graph if isinstance(model, onnx.ModelProto) else model
    consts = {t.name: t for t in graph.initializer}
    largest = 0
    for node in graph.node:
        if node.op_type == "MatMulInteger" and len(node.input) > 1 and node.input[1] in consts:
            w = numpy_helper.to_array(consts[node.input[1]]).astype("int32")
            if w.size:
                largest = max(largest, int(abs(w).max()))
        for attr in node.attribute:
            for sub in ([attr.g] if attr.type == onnx.AttributeProto.GRAPH else list(attr.graphs)):
                largest = max(largest, int8_weight_magnitude(sub))
    return largest


def check_int8_weights(name: str, model: onnx.ModelProto) -> None:
    """Refuse an int8 graph whose weights could saturate a 16-bit pair sum on AVX2 CPUs."""
    q = int8_weight_magnitude(model)
    if q > INT8_WEIGHT_MAX:
        raise QuantizationError(
            f"{name}: an int8 weight has |q| = {q} > {INT8_WEIGHT_MAX}; on CPUs without VNNI the u8 x s8 pair sum "
            f"255 * {2 * q} would saturate int16 ({INT8_PAIR_LIMIT}), so the graph would compute differently "
            "there; quantise with quantize_dynamic_int8 (7-bit weights)")


def precision_plan(quant: str) -> dict[str, str]:
    if quant not in PLAN:
        raise ValueError(f"--quant must be one of {QUANTS}, got {quant!r}")
    return dict(PLAN[quant])


def op_counts(model: onnx.ModelProto | onnx.GraphProto) -> dict[str, int]:
    """Node counts by op type, the nodes of subgraphs (If branches) included."""
    graph = model.graph if isinstance(model, onnx.ModelProto) else model
    counts: dict[str, int] = {}
    for node in graph.node:
        counts[node.op_type] = counts.get(node.op_type, 0) + 1
        for attr in node.attribute:
            for sub in ([attr.g] if attr.type == onnx.AttributeProto.GRAPH else list(attr.graphs)):
                for op, n in op_counts(sub).items():
                    counts[op] = counts.get(op, 0) + n
    return counts


def count_fp16_initializers(model: onnx.ModelProto) -> int:
    return sum(1 for t in model.graph.initializer if t.data_type == onnx.TensorProto.FLOAT16)


@dataclass(frozen=True)
class QuantizedGraph:
    name: str
    precision: str
    path: Path
    files: tuple[Path, ...]
    ops: dict[str, int]
    seconds: float

    @property
    def size_bytes(self) -> int:
        return sum(f.stat().st_size for f in self.files)

    def summary(self) -> str:
        if self.ops.get("If") and self.precision == "int4":
            return (f"{self.ops.get('MatMulNBits', 0)} MatMulNBits for decode, {self.ops.get('MatMulInteger', 0)} "
                    f"MatMulInteger for prefill")
        if self.precision in PROOF_OP:
            op = PROOF_OP[self.precision]
            return f"{self.ops.get(op, 0)} {op}, {self.ops.get('MatMul', 0)} MatMul left"
        return self.precision


def _verify(name: str, precision: str, model: onnx.ModelProto) -> dict[str, int]:
    ops = op_counts(model)
    if precision in PROOF_OP:
        op = PROOF_OP[precision]
        if ops.get(op, 0) == 0:
            raise QuantizationError(
                f"{name}: {precision} quantisation produced no {op} node ({ops.get('MatMul', 0)} MatMul left, "
                f"ops: {sorted(ops)}); refusing to ship it as {precision}")
    elif precision == "fp16" and count_fp16_initializers(model) == 0:
        raise QuantizationError(f"{name}: fp16 conversion left no float16 initialiser")
    if ops.get("MatMulInteger"):
        check_int8_weights(name, model)
    return ops


def _int8(src: Path, work: Path) -> onnx.ModelProto:
    dst = work / "int8.onnx"
    # DefaultTensorType: ONNX shape inference cannot type the outputs of com.microsoft ops (the fused
    # MultiHeadAttention of the image encoders), which the quantiser otherwise requires.
    quantize_dynamic_int8(src, dst, use_external_data_format=True,
                          extra_options={"DefaultTensorType": onnx.TensorProto.FLOAT})
    return onnx.load(str(dst), load_external_data=True)


def _int4(src: Path) -> onnx.ModelProto:
    from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

    q = MatMulNBitsQuantizer(onnx.load(str(src), load_external_data=True), bits=4, block_size=INT4_BLOCK_SIZE,
                             is_symmetric=True, accuracy_level=INT4_ACCURACY_LEVEL, op_types_to_quantize=("MatMul",))
    q.process()
    return q.model.model


PREFILL_BRANCH, DECODE_BRANCH = "prefill", "decode"


def _branch(model: onnx.ModelProto, prefix: str, outer: set[str]) -> onnx.GraphProto:
    """`model`'s graph as an If branch: no inputs (it reads the outer graph's by name), every other
    name prefixed so the two branches and the outer graph stay in single static assignment."""
    g = onnx.GraphProto()
    g.CopyFrom(model.graph)
    rename = lambda n: n if (not n or n in outer) else f"{prefix}/{n}"  # noqa: E731
    for node in g.node:
        node.name = rename(node.name or f"{node.op_type}_{id(node)}")
        node.input[:] = [rename(n) for n in node.input]
        node.output[:] = [rename(n) for n in node.output]
    for t in g.initializer:
        t.name = rename(t.name)
    for v in (*g.output, *g.value_info):
        v.name = rename(v.name)
    del g.input[:]
    g.name = prefix
    return g


def prefill_switch(prefill: onnx.ModelProto, decode: onnx.ModelProto) -> onnx.ModelProto:
    """One graph with `decode`'s I/O that runs `prefill` when the call feeds more than one position
    (inputs_embeds [B,S,H] with S > 1) and `decode` otherwise (an If on S).

    Why: onnxruntime 1.32's MatMulNBits is fast for one row (int4 decode) but no faster than fp32
    for a 900-token prefill, where MatMulInteger (int8) is ~5x faster (docs/benchmarks.md, "Planner")."""
    from onnx import TensorProto, helper

    names = [v.name for v in decode.graph.input]
    if names != [v.name for v in prefill.graph.input] or \
            [v.name for v in decode.graph.output] != [v.name for v in prefill.graph.output]:
        raise QuantizationError("prefill and decode graphs must share their inputs and outputs")
    outer = set(names)
    nodes = [
        helper.make_node("Shape", ["inputs_embeds"], ["switch/seq_len"], start=1, end=2),
        helper.make_node("Greater", ["switch/seq_len", "switch/one"], ["switch/many"]),
        helper.make_node("Squeeze", ["switch/many"], ["switch/is_prefill"]),
        helper.make_node("If", ["switch/is_prefill"], [v.name for v in decode.graph.output], name="switch/if",
                         then_branch=_branch(prefill, PREFILL_BRANCH, outer),
                         else_branch=_branch(decode, DECODE_BRANCH, outer)),
    ]
    one = helper.make_tensor("switch/one", TensorProto.INT64, [1], [1])
    graph = helper.make_graph(nodes, decode.graph.name, list(decode.graph.input), list(decode.graph.output), [one])
    opsets = {o.domain: o.version for o in (*prefill.opset_import, *decode.opset_import)}
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid(d, v) for d, v in opsets.items()],
                              producer_name="gondola-rt export/quantize.py")
    model.ir_version = max(prefill.ir_version, decode.ir_version)
    return model


def _fp16(src: Path) -> onnx.ModelProto:
    from onnxruntime.transformers.float16 import convert_float_to_float16

    model = onnx.load(str(src), load_external_data=True)
    # Shape inference serialises the model in memory, which stops at 2 GiB.
    big = weight_bytes(model) > EXTERNAL_DATA_BYTES
    return convert_float_to_float16(model, keep_io_types=True, disable_shape_infer=big)


def quantize_graph(name: str, src: Path, out_dir: Path, precision: str) -> QuantizedGraph:
    """Write `out_dir/<name>.onnx` (+ data) at `precision` from the fp32 graph `src`."""
    import time

    t0 = time.perf_counter()
    src, out_dir = Path(src), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dst = out_dir / f"{name}.onnx"
    if precision == "fp32":  # the exported graph as it is: copy its files (names keep the data location valid)
        files = [Path(shutil.copyfile(src, dst))]
        data = src.with_name(src.name + ".data")
        if data.exists():
            files.append(Path(shutil.copyfile(data, dst.with_name(dst.name + ".data"))))
        ops = _verify(name, precision, onnx.load(str(dst), load_external_data=False))
        return QuantizedGraph(name, precision, dst, tuple(files), ops, time.perf_counter() - t0)
    work = Path(tempfile.mkdtemp(prefix=f"{name}-{precision}-", dir=out_dir))
    quiet = logging.getLogger().level
    logging.getLogger().setLevel(logging.ERROR)  # the quantisers log every node at INFO/WARNING
    try:
        if precision == "int8":
            model = _int8(src, work)
        elif precision == "int4" and name == "llm":
            model = prefill_switch(_int8(src, work), _int4(src))
        elif precision == "int4":
            model = _int4(src)
        elif precision == "fp16":
            model = _fp16(src)
        else:
            raise ValueError(f"{name}: unknown precision {precision!r}; expected one of {QUANTS}")
        ops = _verify(name, precision, model)
        files = save_graph(model, dst)
    finally:
        logging.getLogger().setLevel(quiet)
        shutil.rmtree(work, ignore_errors=True)
    return QuantizedGraph(name, precision, dst, tuple(files), ops, time.perf_counter() - t0)
