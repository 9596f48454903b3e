"""gondola.cpu::MatMulQ4 (rust_core/src/ort_op/matmul_q4.rs) inside real onnxruntime sessions, against
onnxruntime's own MatMulNBits on weights its quantiser made, and the in-memory swap that puts
it into a graph (gondola_rt/planner/cpu_kernels/)."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper
from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

from gondola_rt import _core
from gondola_rt.planner.cpu_kernels import matmul_q4, rewrite

CPU = ["CPUExecutionProvider"]


def _matmul_model(k: int, n: int, seed: int, *, symmetric: bool = True, block: int = 32) -> onnx.ModelProto:
    """One MatMul A[B, S, K] @ W[K, N], quantised by onnxruntime to MatMulNBits (accuracy_level 4)."""
    w = np.random.default_rng(seed).standard_normal((k, n)).astype(np.float32)
    g = helper.make_graph([helper.make_node("MatMul", ["A", "W"], ["Y"])], "g",
                          [helper.make_tensor_value_info("A", TensorProto.FLOAT, ["B", "S", k])],
                          [helper.make_tensor_value_info("Y", TensorProto.FLOAT, ["B", "S", n])],
                          [numpy_helper.from_array(w, "W")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 21)])
    q = MatMulNBitsQuantizer(m, bits=4, block_size=block, is_symmetric=symmetric, accuracy_level=4,
                             op_types_to_quantize=("MatMul",))
    q.process()
    return q.model.model


def _session(model: onnx.ModelProto, *, kernel: bool, threads: int = 1) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    if kernel:
        rewrite.register(so)
    return ort.InferenceSession(model.SerializeToString(), so, providers=CPU)


def _swapped(model: onnx.ModelProto) -> onnx.ModelProto:
    out = onnx.ModelProto()
    out.CopyFrom(model)
    assert matmul_q4.swap(out) == 1
    return out


@pytest.mark.parametrize("k,n,rows,threads", [
    (64, 70, 1, 1),      # two blocks, a 2-column tail tile
    (200, 300, 3, 2),    # a partial last block; two 256-column tasks over two threads; three rows
    (896, 1000, 1, 2),   # Qwen2.5-0.5B's hidden size: seven groups of four blocks
    (160, 9, 2, 1),      # five blocks: one group and a lone block
])
def test_matmul_q4_equals_onnxruntimes_matmulnbits(k, n, rows, threads, int4_kernel_path):
    model = _matmul_model(k, n, seed=k + n)
    a = np.random.default_rng(1).standard_normal((1, rows, k)).astype(np.float32) * 2
    want = _session(model, kernel=False).run(None, {"A": a})[0]
    swapped = _swapped(model)
    assert [(x.domain, x.op_type) for x in swapped.graph.node] == [(matmul_q4.DOMAIN, matmul_q4.OP)]
    got = _session(swapped, kernel=True, threads=threads).run(None, {"A": a})[0]
    assert got.shape == want.shape == (1, rows, n)
    # both quantise A to int8 per block of 32; they differ by float summation order only
    assert float(np.abs(got - want).max()) <= 1e-5 * float(np.abs(want).max())
    # and both are the int4 weight times A within the int8 rounding of A
    w = numpy_helper.to_array(next(t for t in model.graph.initializer if t.name.startswith("W")))
    assert w.dtype == np.uint8  # the packed weight, not the fp32 original
    w_fp32 = np.random.default_rng(k + n).standard_normal((k, n)).astype(np.float32)
    cos = float((got.ravel() @ (a @ w_fp32).ravel()) / np.linalg.norm(got) / np.linalg.norm(a @ w_fp32))
    assert cos > 0.99


def test_swap_leaves_the_forms_the_kernel_does_not_compute():
    asym = _matmul_model(64, 16, seed=3, symmetric=False)  # zero points
    assert len([i for i in asym.graph.node[0].input if i]) == 4
    assert matmul_q4.swap(asym) == 0 and asym.graph.node[0].op_type == "MatMulNBits"
    b128 = _matmul_model(256, 16, seed=4, block=128)
    assert matmul_q4.swap(b128) == 0
    assert not any(o.domain == matmul_q4.DOMAIN for o in b128.opset_import)


def test_swap_reaches_into_if_branches():
    inner = _matmul_model(64, 8, seed=5)
    branch = helper.make_graph(list(inner.graph.node), "then", [],
                               [helper.make_tensor_value_info("Y", TensorProto.FLOAT, None)], list(inner.graph.initializer))
    other = helper.make_graph([helper.make_node("MatMul", ["A", "Wf"], ["Y2"])], "else", [],
                              [helper.make_tensor_value_info("Y2", TensorProto.FLOAT, None)],
                              [numpy_helper.from_array(np.ones((64, 8), np.float32), "Wf")])
    g = helper.make_graph([helper.make_node("If", ["c"], ["Z"], then_branch=branch, else_branch=other)], "top",
                          [helper.make_tensor_value_info("c", TensorProto.BOOL, []),
                           helper.make_tensor_value_info("A", TensorProto.FLOAT, [1, 1, 64])],
                          [helper.make_tensor_value_info("Z", TensorProto.FLOAT, None)])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 21), helper.make_opsetid("com.microsoft", 1)])
    a = np.random.default_rng(2).standard_normal((1, 1, 64)).astype(np.float32)
    want = _session(m, kernel=False).run(None, {"c": np.array(True), "A": a})[0]
    assert matmul_q4.swap(m) == 1
    got = _session(m, kernel=True).run(None, {"c": np.array(True), "A": a})[0]
    assert float(np.abs(got - want).max()) <= 1e-5 * float(np.abs(want).max())


def test_swapped_graph_reads_external_data_in(tmp_path):
    model = _matmul_model(96, 40, seed=6)
    a = np.random.default_rng(3).standard_normal((1, 1, 96)).astype(np.float32)
    want = _session(model, kernel=False).run(None, {"A": a})[0]
    path = tmp_path / "g.onnx"
    onnx.save(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True, location="g.onnx.data",
              size_threshold=0)
    sg = rewrite.swapped_graph(path)
    assert sg is not None and sg.ops == {matmul_q4.OP: 1}
    so = ort.SessionOptions()
    rewrite.register(so)
    got = ort.InferenceSession(sg.model, so, providers=CPU).run(None, {"A": a})[0]
    assert float(np.abs(got - want).max()) <= 1e-5 * float(np.abs(want).max())
    assert rewrite.swapped_graph(_save(tmp_path / "plain.onnx", _plain_model())) is None
    assert rewrite.swapped_graph(path, "off") is None
    with pytest.raises(ValueError, match="level 'fast'"):
        rewrite.swapped_graph(path, "fast")


def _plain_model() -> onnx.ModelProto:
    g = helper.make_graph([helper.make_node("Relu", ["A"], ["Y"])], "g",
                          [helper.make_tensor_value_info("A", TensorProto.FLOAT, [2])],
                          [helper.make_tensor_value_info("Y", TensorProto.FLOAT, [2])])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 21)])


def _save(path, model):
    onnx.save(model, str(path))
    return path


def _q4_node_model(k: int, n: int, a_shape, **attrs) -> onnx.ModelProto:
    blocks = -(-k // 32)
    node = helper.make_node("MatMulQ4", ["A", "B", "S"], ["Y"], domain=matmul_q4.DOMAIN,
                            **({"K": k, "N": n, "bits": 4, "block_size": 32} | attrs))
    g = helper.make_graph([node], "g", [helper.make_tensor_value_info("A", TensorProto.FLOAT, a_shape)],
                          [helper.make_tensor_value_info("Y", TensorProto.FLOAT, None)],
                          [numpy_helper.from_array(np.zeros((n, blocks, 16), np.uint8), "B"),
                           numpy_helper.from_array(np.ones(n * blocks, np.float32), "S")])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 21), helper.make_opsetid(matmul_q4.DOMAIN, 1)])


def test_bad_inputs_and_attributes_give_the_ops_message():
    sess = _session(_q4_node_model(64, 8, ["B", "K"]), kernel=True)
    with pytest.raises(Exception, match=r"gondola.cpu::MatMulQ4: input A must end in K=64, got shape \[1, 60\]"):
        sess.run(None, {"A": np.zeros((1, 60), np.float32)})
    with pytest.raises(Exception, match=r"supports bits=4 and block_size=32, got bits=4 block_size=64"):
        _session(_q4_node_model(64, 8, [1, 64], block_size=64), kernel=True).run(None, {"A": np.zeros((1, 64), np.float32)})
    # zero weight nibbles are -8: every output is -8 * sum(A) (scales 1), whatever the path
    a = np.arange(64, dtype=np.float32)[None] / 64
    y = sess.run(None, {"A": a})[0]
    assert y.shape == (1, 8) and np.allclose(y, -8 * a.sum(), rtol=1e-2)


def test_env_switch_and_levels():
    env = rewrite.ENV_VAR
    assert rewrite.env_level({}) == rewrite.env_level({env: "on"}) == rewrite.env_level({env: "Layers"}) == "layers"
    assert rewrite.env_level({env: "matmul"}) == "matmul"
    assert rewrite.env_level({env: "off"}) == rewrite.env_level({env: "0"}) == "off"
    with pytest.raises(ValueError, match=r"GONDOLA_CPU_KERNELS='fast': expected on, layers, matmul or off"):
        rewrite.env_level({env: "fast"})
    assert rewrite.level_of(True) == "layers" and rewrite.level_of(False) == "off"
    assert rewrite.level_of("matmul") == "matmul"
    with pytest.raises(ValueError, match=r"cpu_kernels='fast'"):
        rewrite.level_of("fast")
    assert isinstance(_core.q4_fast_path(), bool)


def test_portable_kernels_switch_turns_the_fast_path_off():
    native = _core.q4_fast_path()
    _core.set_portable_kernels(True)
    try:
        assert _core.q4_fast_path() is False
        assert rewrite.level_of(None) == "off"  # the default follows the fast path: MLAS then
    finally:
        _core.set_portable_kernels(False)
    assert _core.q4_fast_path() is native
