"""The int8 graphs compute the same on every x86-64 CPU: proved on the exported integers, whatever CPU
runs this test.

ONNX Runtime's u8 x s8 GEMM on CPUs without VNNI (AVX2's vpmaddubsw) multiplies the u8 activations
with the s8 weights and adds each pair of adjacent products along K into a saturating int16; VNNI and
AMX accumulate in int32 and never clip. A numpy model of that pair sum runs here on the real
activations that reach every MatMulInteger (captured from an ONNX Runtime run) and on the exported
weights: with the bundles' 7-bit weights no pair can leave int16 for any activation, and with the
full 8-bit weights the same activations do clip, so the model can tell the two apart.
"""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import numpy_helper

from export.lotus.clouds import tabletop
from export.lotus.onnx_policy import export_onnx, gemm_to_matmul, policy_inputs
from export.lotus.tiny import build_policy
from export.quantize import INT8_PAIR_LIMIT, INT8_WEIGHT_MAX, int8_weight_magnitude, quantize_dynamic_int8

torch.set_num_threads(1)


def pair_sums(a_u8: np.ndarray, w_s8: np.ndarray) -> np.ndarray:
    """vpmaddubsw's int16 inputs before saturation: a[..., 2j] * w[2j, n] + a[..., 2j+1] * w[2j+1, n]
    for every row of `a` (..., K), pair j and column n, in int32 (K padded to even with zeros)."""
    a = a_u8.reshape(-1, a_u8.shape[-1]).astype(np.int32)
    w = w_s8.astype(np.int32)
    if a.shape[1] % 2:
        a = np.pad(a, ((0, 0), (0, 1)))
        w = np.pad(w, ((0, 1), (0, 0)))
    return np.einsum("mjp,jpn->mjn", a.reshape(len(a), -1, 2), w.reshape(-1, 2, w.shape[1]))


def _matmul_integers(model: onnx.ModelProto) -> list[tuple[str, np.ndarray]]:
    """(activation tensor name, int8 weight) for every MatMulInteger with a constant weight."""
    consts = {t.name: t for t in model.graph.initializer}
    return [(n.input[0], numpy_helper.to_array(consts[n.input[1]]))
            for n in model.graph.node if n.op_type == "MatMulInteger" and n.input[1] in consts]


def _activations(model: onnx.ModelProto, names: list[str], feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The u8 tensors `names` of one ONNX Runtime run, exposed as extra graph outputs."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    known = {o.name for o in m.graph.output}
    for name in dict.fromkeys(names):
        if name not in known:
            m.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.UINT8, None))
    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # keep the captured names
    sess = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    want = {i.name for i in sess.get_inputs()}
    outs = sess.run(list(dict.fromkeys(names)), {k: v for k, v in feeds.items() if k in want})
    return dict(zip(dict.fromkeys(names), outs))


@pytest.fixture(scope="module")
def policy_case(tmp_path_factory):
    """A tiny policy with large logits (the draw the AVX2 machines failed on), its fp32 graph, both
    int8 variants and the feeds of a real 4096-point table-top cloud."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    d = tmp_path_factory.mktemp("int8-saturation")
    model = build_policy("tiny", seed=1, scale=2.0)
    txt = np.random.default_rng(1).standard_normal((4, model.config.action.txt_ft_size)).astype(np.float32)
    fp32 = export_onnx(model, d / "policy.onnx", txt)
    g = onnx.load(str(fp32))
    gemm_to_matmul(g)
    onnx.save_model(g, str(d / "matmul.onnx"))
    quantize_dynamic_int8(d / "matmul.onnx", d / "ours.onnx")
    quantize_dynamic(str(d / "matmul.onnx"), str(d / "full.onnx"), op_types_to_quantize=["MatMul"],
                     weight_type=QuantType.QInt8)  # onnxruntime's default: full-range 8-bit weights
    cloud = tabletop(4096, 3)
    feeds = policy_inputs(model, cloud, txt, [0, 1, 2, 3, 0])
    return {"ours": onnx.load(str(d / "ours.onnx")), "full": onnx.load(str(d / "full.onnx")), "feeds": feeds}


def test_the_exported_weights_cannot_saturate_for_any_activation(policy_case):
    weights = _matmul_integers(policy_case["ours"])
    assert len(weights) >= 30
    # the worst pair any u8 activation can make: all 255 against |w0| + |w1|
    worst = max(int(pair_sums(np.full((1, w.shape[0]), 255, np.uint8), np.abs(w.astype(np.int32))).max())
                for _, w in weights)
    assert int8_weight_magnitude(policy_case["ours"]) <= INT8_WEIGHT_MAX
    assert worst <= INT8_PAIR_LIMIT, worst
    # and the full 8-bit weights would allow it: the bound is what separates the two
    assert int8_weight_magnitude(policy_case["full"]) == 127


def test_on_real_activations_the_avx2_pair_sums_stay_in_int16_only_with_7_bit_weights(policy_case):
    counts = {}
    for variant in ("ours", "full"):
        model = policy_case[variant]
        pairs = _matmul_integers(model)
        acts = _activations(model, [a for a, _ in pairs], policy_case["feeds"])
        clipped = total = 0
        for name, w in pairs:
            s = pair_sums(acts[name], w)
            clipped += int((np.abs(s) > INT8_PAIR_LIMIT).sum())
            total += s.size
        counts[variant] = (clipped, total)
    assert counts["ours"][0] == 0, counts
    assert counts["full"][0] > 0, counts  # the model sees the failure the 8-bit weights cause on AVX2


def test_the_pair_model_matches_onnxruntimes_integer_product():
    """Summing the pair sums (unclipped) is the exact integer matmul MatMulInteger computes."""
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (5, 33), dtype=np.uint8)
    w = rng.integers(-64, 65, (33, 7), dtype=np.int8)
    node = onnx.helper.make_node("MatMulInteger", ["a", "w"], ["y"])
    graph = onnx.helper.make_graph(
        [node], "g", [onnx.helper.make_tensor_value_info("a", onnx.TensorProto.UINT8, [5, 33])],
        [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.INT32, [5, 7])], [numpy_helper.from_array(w, "w")])
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 13)])
    y = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"a": a})[0]
    np.testing.assert_array_equal(pair_sums(a, w).sum(axis=1), y)


def test_every_int8_planner_graph_has_7_bit_weights(tiny_bundle):
    import json

    path = tiny_bundle("tiny-a", "int4")  # int8 vision and SAM2 encoder, int8 prefill inside the llm
    manifest = json.loads((path / "manifest.json").read_text())
    checked = 0
    for name, g in manifest["graphs"].items():
        if g.get("precision") in ("int8", "int4"):
            model = onnx.load(str(path / g["file"]))
            q = int8_weight_magnitude(model)
            assert q <= INT8_WEIGHT_MAX, (name, q)
            checked += q > 0
    assert checked >= 3  # vision, sam2_encoder and the llm's prefill branch hold int8 weights
