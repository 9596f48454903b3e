"""export/quantize.py and the parity grading of quantised graphs."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from export import parity
from export.onnx_graphs import weight_bytes
from gondola_rt.bundle import PLANNER_GRAPHS
from export.quantize import PLAN, QuantizationError, op_counts, precision_plan, quantize_graph
from gondola_rt.bundle import load_bundle


def test_precision_plan_per_quant():
    assert set(precision_plan("fp32").values()) == {"fp32"}
    assert set(precision_plan("fp16").values()) == {"fp16"}
    for quant, llm in (("int8", "int8"), ("int4", "int4")):
        plan = precision_plan(quant)
        assert plan == {"vision": "int8", "embed_tokens": "fp32", "llm": llm, "seg_proj": "fp32",
                        "sam2_encoder": "int8", "sam2_decoder": "fp32"}
    assert all(set(p) == set(PLANNER_GRAPHS) for p in PLAN.values())
    with pytest.raises(ValueError, match="--quant must be one of"):
        precision_plan("int2")


def _fp32_graph(tiny_export, name: str):
    """A graph of the fp32 tiny-a bundle (its manifest sits beside it)."""
    return tiny_export("tiny-a", "fp32").bundle / f"{name}.onnx"


@pytest.mark.parametrize("precision,op", [("int8", "MatMulInteger"), ("int4", "MatMulNBits")])
def test_llm_quantisation_replaces_every_weight_matmul(precision, op, tiny_export, tmp_path):
    src = _fp32_graph(tiny_export, "llm")
    fp32_ops = op_counts(onnx.load(str(src), load_external_data=False))
    q = quantize_graph("llm", src, tmp_path, precision)
    layers = json.loads((src.parent / "manifest.json").read_text())["llm"]["num_layers"]
    weights = 7 * layers + 1  # q,k,v,o,gate,up,down per layer + lm_head
    activations = fp32_ops["MatMul"] - weights  # QK^T and AV stay fp32: activations only
    assert [f.name for f in q.files] == ["llm.onnx", "llm.onnx.data"]
    model = onnx.load(str(q.path), load_external_data=False)
    fp32_bytes = weight_bytes(onnx.load(str(src), load_external_data=False))
    if precision == "int8":
        assert q.ops.get(op, 0) == weights and q.ops.get("MatMul", 0) == activations
        assert q.size_bytes < sum(f.stat().st_size for f in src.parent.glob("llm.onnx*"))
        return
    # int4: an If on the sequence length; the prefill branch is the int8 graph, decode the int4 one
    switch = [n for n in model.graph.node if n.op_type == "If"]
    assert len(switch) == 1 and q.ops.get("If") == 1
    branches = {a.name: a.g for a in switch[0].attribute}
    pre, dec = op_counts(branches["then_branch"]), op_counts(branches["else_branch"])
    assert pre.get("MatMulInteger", 0) == weights and pre.get("MatMulNBits", 0) == 0
    assert dec.get("MatMulNBits", 0) == weights and dec.get("MatMulInteger", 0) == 0
    assert pre.get("MatMul", 0) == dec.get("MatMul", 0) == activations
    assert weight_bytes(branches["else_branch"]) < fp32_bytes / 4  # what a decode step reads
    node = next(n for n in branches["else_branch"].node if n.op_type == op)
    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    assert (attrs["bits"], attrs["block_size"], attrs["accuracy_level"]) == (4, 32, 4)


def test_int4_llm_runs_int8_for_prefill_and_int4_for_decode(tiny_export, tmp_path):
    src = _fp32_graph(tiny_export, "llm")
    m = json.loads((src.parent / "manifest.json").read_text())["llm"]
    paths = {p: quantize_graph("llm", src, tmp_path / p, p).path for p in ("int8", "int4")}
    from export.quantize import _int4

    onnx.save(_int4(src), str(tmp_path / "plain-int4.onnx"))
    sess = {k: ort.InferenceSession(str(p)) for k, p in (*paths.items(), ("plain", tmp_path / "plain-int4.onnx"))}
    rng = np.random.default_rng(0)

    def run(s, seq, past_len):  # cache buffers with one spare row
        past = {f"past_key_values.{i}.{k}": rng.standard_normal((1, m["num_kv_heads"], past_len + seq + 1, m["head_dim"]))
                .astype(np.float32) for i in range(m["num_layers"]) for k in ("key", "value")}
        feeds = {"inputs_embeds": rng.standard_normal((1, seq, m["hidden_size"])).astype(np.float32),
                 "attention_mask": np.ones((1, past_len + seq), np.int64),
                 "position_ids": np.arange(past_len, past_len + seq)[None], **past}
        return s.run(["logits", "hidden_states"], feeds)

    for seq, twin in ((5, "int8"), (1, "plain")):  # same seed: the same feeds to both
        rng = np.random.default_rng(seq)
        got = run(sess["int4"], seq, 3)
        rng = np.random.default_rng(seq)
        want = run(sess[twin], seq, 3)
        for g, w in zip(got, want):  # int8 and int4 differ by ~1e-2 relative: this tells the branches apart
            np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)


def test_quantising_a_graph_without_matmul_fails_loudly(tmp_path):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 4])
    bias = helper.make_tensor("b", TensorProto.FLOAT, [4], [1.0, 2.0, 3.0, 4.0])
    graph = helper.make_graph([helper.make_node("Add", ["x", "b"], ["y"])], "add", [x], [y], [bias])
    src = tmp_path / "src" / "seg_proj.onnx"
    src.parent.mkdir()
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(src))
    for precision, op in (("int8", "MatMulInteger"), ("int4", "MatMulNBits")):
        with pytest.raises(QuantizationError, match=f"seg_proj: {precision} quantisation produced no {op} node"):
            quantize_graph("seg_proj", src, tmp_path / precision, precision)


def test_fp16_keeps_fp32_io_and_runs(tiny_export, tmp_path):
    src = _fp32_graph(tiny_export, "seg_proj")
    q = quantize_graph("seg_proj", src, tmp_path, "fp16")
    model = onnx.load(str(q.path))
    assert all(v.type.tensor_type.elem_type == TensorProto.FLOAT for v in [*model.graph.input, *model.graph.output])
    assert any(t.data_type == TensorProto.FLOAT16 for t in model.graph.initializer)
    x = np.random.default_rng(0).standard_normal((3, model.graph.input[0].type.tensor_type.shape.dim[1].dim_value))
    ref = ort.InferenceSession(str(src)).run(None, {"hidden_states": x.astype(np.float32)})[0]
    got = ort.InferenceSession(str(q.path)).run(None, {"hidden_states": x.astype(np.float32)})[0]
    assert got.dtype == np.float32 and parity.cosine(got, ref) > 0.999


def test_fp16_bundle_loads_and_reports_parity(tiny_bundle):
    root = tiny_bundle("tiny-a", "fp16")
    b = load_bundle(root, num_threads=1)
    assert {g.precision for g in b.manifest.graphs.values()} == {"fp16"}
    report = json.loads((root / "parity.json").read_text())
    fp16 = [c for c in report["checks"] if c["precision"] == "fp16" and c["fatal"]]
    assert {c["graph"] for c in fp16} == set(PLANNER_GRAPHS) and all(c["ok"] for c in fp16)


def test_quantised_floors_catch_gross_breakage_only():
    ok = parity._check("llm", "int4", "logits_cosine", 0.88)  # what a random 0.5B LLM gives at int4
    broken = parity._check("llm", "int4", "logits_cosine", 0.1)
    assert ok.fatal and ok.ok and broken.fatal and not broken.ok
    assert not parity._check("llm", "int4", "top1", 0.2).fatal  # argmax flips on flat random logits: reported
    assert not parity._check("sam2_encoder", "int8", "cosine", 0.5).ok
    assert not parity._check("vision", "fp32", "rel_max_abs", 1e-3).ok  # fp32 stays strict
    assert not parity._check("vision", "fp32", "cosine", float("nan")).ok
    report = parity.ParityReport("int4", checks=[ok, broken])
    with pytest.raises(parity.ParityError, match=r"llm \[int4\] logits_cosine = 0.1, tolerance >= 0.7"):
        report.raise_on_failure()


def test_mask_iou_metric():
    a = np.zeros((1, 3, 4, 4), np.float32) - 1
    b = a.copy()
    assert parity.mask_iou(a, b) == 1.0  # two empty masks agree
    a[0, :, :2, :2] = 1
    b[0, :, :2, :1] = 1
    assert parity.mask_iou(a, b) == pytest.approx(0.5)


@pytest.mark.parametrize("quant", ["fp32", "int8", "int4"])
def test_in_place_kv_cache_decodes_as_fresh_buffers(quant, tiny_bundle):
    """GreedyDecoder binds one buffer as past and present (TensorScatter writes in place; for int4
    through the If); feeding numpy buffers and carrying the graph's fresh presents forward (the
    copying path) must give the same logits and hidden states, and rows past the end stay zero."""
    from gondola_rt.planner.generate import GreedyDecoder

    b = load_bundle(tiny_bundle("tiny-a", quant), num_threads=1)
    m, llm = b.manifest.llm, b.session("llm")
    dec = GreedyDecoder(llm, b.session("embed_tokens"), num_layers=m.num_layers, num_kv_heads=m.num_kv_heads,
                        head_dim=m.head_dim)
    rng = np.random.default_rng(0)
    chunks = [rng.standard_normal((1, s, m.hidden_size)).astype(np.float32) for s in (6, 1, 1, 3, 1)]
    cache, io = dec.new_cache(20), llm.io_binding()
    past = {n: np.zeros((1, m.num_kv_heads, 20, m.head_dim), np.float32) for n in dec.past_names}
    start = 0
    for e in chunks:
        got = dec.step(io, e, start, cache)
        s = e.shape[1]
        outs = llm.run(None, {"inputs_embeds": e, "attention_mask": np.ones((1, start + s), np.int64),
                              "position_ids": np.arange(start, start + s)[None], **past})
        for g, w, what in zip(got, outs[:2], ("logits", "hidden_states")):
            np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5, err_msg=f"{what} at positions {start}..")
        past = dict(zip(dec.past_names, outs[2:]))
        start += s
    buf = cache.buffers[0].numpy()
    np.testing.assert_array_equal(buf, past["past_key_values.0.key"])
    assert np.abs(buf[:, :, :start]).min() > 0 and not buf[:, :, start:].any()
    with pytest.raises(ValueError, match="KV cache of 20 positions cannot take positions 12..20"):
        dec.step(io, rng.standard_normal((1, 9, m.hidden_size)).astype(np.float32), start, cache)
