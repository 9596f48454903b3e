"""The int4 `llm`'s decode branch fused to gondola.cpu::DecodeLayerQ4 / DecodeHeadQ4
(gondola_rt/planner/cpu_kernels/fuse_decode_layers.py, rust_core/src/ort_op/decode.rs): the presents when the
caller does not share one buffer between past and present, a branch of another form left to
MatMulQ4, and the ops' own errors. Logits and tokens against MatMulNBits are in
test_q4_kernel_bundle.py."""

from __future__ import annotations

import logging

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from gondola_rt.bundle import read_manifest
from gondola_rt.planner.cpu_kernels import fuse_decode_layers, rewrite

CPU = ["CPUExecutionProvider"]


def _session(model: bytes | str, *, kernels: bool, threads: int = 1) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    if kernels:
        rewrite.register(so)
    return ort.InferenceSession(model, so, providers=CPU)


def _feeds(m, capacity: int, past: int, rng) -> dict[str, np.ndarray]:
    """One decode step at position `past` over a cache of `capacity` rows, the first `past` random."""
    feeds = {"inputs_embeds": rng.standard_normal((1, 1, m.hidden_size)).astype(np.float32),
             "attention_mask": np.ones((1, past + 1), np.int64),
             "position_ids": np.array([[past]], np.int64)}
    for i in range(m.num_layers):
        for k in ("key", "value"):
            a = np.zeros((1, m.num_kv_heads, capacity, m.head_dim), np.float32)
            a[:, :, :past] = rng.standard_normal(a[:, :, :past].shape)
            feeds[f"past_key_values.{i}.{k}"] = a
    return feeds


@pytest.mark.parametrize("preset,threads", [("tiny-a", 1), ("tiny-b", 1), ("tiny-b", 2)])
def test_presents_are_the_past_with_one_row_written_when_not_bound_in_place(tiny_bundle, preset, threads,
                                                                           int4_kernel_path):
    path = tiny_bundle(preset, "int4")
    m = read_manifest(path).llm
    fused = rewrite.swapped_graph(path / "llm.onnx", "layers")
    assert fused is not None and fused.ops == {"DecodeLayerQ4": m.num_layers, "DecodeHeadQ4": 1}
    feeds = _feeds(m, capacity=12, past=7, rng=np.random.default_rng(1))
    got = _session(fused.model, kernels=True, threads=threads).run(None, feeds)  # 2: KV heads in parallel
    want = _session(str(path / "llm.onnx"), kernels=False).run(None, feeds)
    scale = float(np.abs(want[0]).max())
    assert float(np.abs(got[0] - want[0]).max()) <= 1e-4 * scale  # logits
    np.testing.assert_allclose(got[1], want[1], atol=1e-4)  # hidden states after the final norm
    for i, (g, w) in enumerate(zip(got[2:], want[2:])):
        past = feeds[f"past_key_values.{i // 2}.{('key', 'value')[i % 2]}"]
        np.testing.assert_array_equal(np.delete(g, 7, axis=2), np.delete(past, 7, axis=2))  # untouched rows
        np.testing.assert_allclose(g[:, :, 7], w[:, :, 7], atol=1e-5)  # the new row
        assert np.abs(feeds[f"past_key_values.{i // 2}.{('key', 'value')[i % 2]}"][:, :, 7]).max() == 0  # input kept


def _decode_branch(model: onnx.ModelProto) -> onnx.GraphProto:
    return next(a.g for a in model.graph.node[-1].attribute if a.name == "else_branch")


def test_a_branch_of_another_form_keeps_its_nodes_and_gets_matmulq4(tiny_bundle, tmp_path, caplog):
    path = tiny_bundle("tiny-a", "int4")
    model = onnx.load(str(path / "llm.onnx"))
    rot = next(n for n in _decode_branch(model).node if n.op_type == "RotaryEmbedding")
    next(a for a in rot.attribute if a.name == "interleaved").i = 1
    before = model.SerializeToString()
    with pytest.raises(fuse_decode_layers.NotFusable, match="rotate-half RoPE"):
        fuse_decode_layers.fuse(model)
    assert model.SerializeToString() == before  # untouched
    onnx.save(model, str(tmp_path / "llm.onnx"))
    with caplog.at_level(logging.WARNING, logger=rewrite.__name__):
        sg = rewrite.swapped_graph(tmp_path / "llm.onnx", "layers")
    assert sg is not None and sg.ops == {"MatMulQ4": 7 * read_manifest(path).llm.num_layers + 1}
    assert "decode branch stays as onnxruntime nodes" in caplog.text and "rotate-half RoPE" in caplog.text


def test_graphs_without_a_decode_branch_are_left_alone(tiny_bundle):
    int8 = onnx.load(str(tiny_bundle("tiny-a", "int8") / "llm.onnx"))
    before = int8.SerializeToString()
    assert fuse_decode_layers.fuse(int8) is None
    assert int8.SerializeToString() == before


def _one_layer_model(path) -> tuple[onnx.ModelProto, object]:
    """Layer 0's DecodeLayerQ4 node of the fused tiny-a graph alone, its weights as initializers."""
    m = read_manifest(path).llm
    fused = onnx.load_from_string(rewrite.swapped_graph(path / "llm.onnx", "layers").model)
    branch = _decode_branch(fused)
    node = branch.node[0]
    assert node.op_type == "DecodeLayerQ4"
    weights = [t for t in branch.initializer if t.name in set(node.input[5:])]
    cache = ["B", "kv", "capacity", "D"]  # left to the op to check
    ins = [helper.make_tensor_value_info("inputs_embeds", TensorProto.FLOAT, [1, "S", m.hidden_size]),
           helper.make_tensor_value_info("attention_mask", TensorProto.INT64, [1, "L"]),
           helper.make_tensor_value_info("position_ids", TensorProto.INT64, [1, "S"]),
           helper.make_tensor_value_info(node.input[3], TensorProto.FLOAT, cache),
           helper.make_tensor_value_info(node.input[4], TensorProto.FLOAT, cache)]
    outs = [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in node.output]
    g = helper.make_graph([node], "one_layer", ins, outs, weights)
    return helper.make_model(g, opset_imports=list(fused.opset_import), ir_version=fused.ir_version), m


def test_the_layer_op_names_what_is_wrong(tiny_bundle):
    model, m = _one_layer_model(tiny_bundle("tiny-a", "int4"))
    sess = _session(model.SerializeToString(), kernels=True)
    rng = np.random.default_rng(0)
    past = np.zeros((1, m.num_kv_heads, 4, m.head_dim), np.float32)

    def run(s=1, mask=3, position=2, cache=past):
        return sess.run(None, {"inputs_embeds": rng.standard_normal((1, s, m.hidden_size)).astype(np.float32),
                               "attention_mask": np.ones((1, mask), np.int64),
                               "position_ids": np.full((1, s), position, np.int64),
                               "past_key_values.0.key": cache, "past_key_values.0.value": cache})

    h, k, v = run()
    assert h.shape == (1, 1, m.hidden_size) and k.shape == past.shape and np.abs(k[:, :, 2]).max() > 0
    with pytest.raises(Exception, match=r"gondola.cpu::DecodeLayerQ4: runs one token of batch 1: input hidden must be"):
        run(s=2)
    with pytest.raises(Exception, match=r"input attention_mask sums to 5: expected 1..=4"):
        run(mask=5)
    with pytest.raises(Exception, match=r"position_ids: position 1000000 is past the \d+ rows of the RoPE tables"):
        run(position=1_000_000)
    with pytest.raises(Exception, match=r"input past_key must be \[1, 1, capacity, 8\]"):
        run(cache=np.zeros((1, 2, 4, m.head_dim), np.float32))


def test_the_layer_op_reads_constant_weights_once_and_others_per_run_alike(tiny_bundle):
    """Initializer weights are read when the session is made; weights fed as graph inputs are read
    on every run (rust_core/src/ort_op/decode.rs `constants`): the same layer either way."""
    model, m = _one_layer_model(tiny_bundle("tiny-a", "int4"))
    fed = onnx.ModelProto()
    fed.CopyFrom(model)
    weights = {t.name: onnx.numpy_helper.to_array(t) for t in fed.graph.initializer}
    fed.graph.input.extend(helper.make_tensor_value_info(n, helper.np_dtype_to_tensor_dtype(a.dtype), a.shape)
                           for n, a in weights.items())
    del fed.graph.initializer[:]
    rng = np.random.default_rng(1)
    past = np.zeros((1, m.num_kv_heads, 6, m.head_dim), np.float32)
    past[:, :, :4] = rng.standard_normal(past[:, :, :4].shape)
    feeds = {"inputs_embeds": rng.standard_normal((1, 1, m.hidden_size)).astype(np.float32),
             "attention_mask": np.ones((1, 5), np.int64), "position_ids": np.array([[4]], np.int64),
             "past_key_values.0.key": past, "past_key_values.0.value": past.copy()}
    once = _session(model.SerializeToString(), kernels=True).run(None, feeds)
    per_run = _session(fed.SerializeToString(), kernels=True).run(None, {**feeds, **weights})
    assert np.abs(once[0]).max() > 0
    for a, b in zip(once, per_run):
        np.testing.assert_array_equal(a, b)


def test_a_bad_constant_weight_fails_when_the_session_is_made(tiny_bundle):
    model, _ = _one_layer_model(tiny_bundle("tiny-a", "int4"))
    bias = next(t for t in model.graph.initializer if t.name == model.graph.node[0].input[9])  # q's bias
    short = onnx.numpy_helper.to_array(bias)[:-1]
    bias.CopyFrom(onnx.numpy_helper.from_array(short, bias.name))
    with pytest.raises(Exception, match=r"initialization: gondola.cpu::DecodeLayerQ4: q_bias: expected 32 floats, got 31"):
        _session(model.SerializeToString(), kernels=True)
