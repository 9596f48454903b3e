"""A panic inside a gondola.cpu custom op (rust_core/src/ort_op/op.rs) becomes an onnxruntime
error naming the op, not an abort: session creation or run raises, and the same process then runs
a normal inference. The deliberate panic is switched on by GONDOLA_TEST_PANIC, read when a kernel
is created."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from gondola_rt.planner.cpu_kernels import rewrite

K, N = 64, 8


def _model() -> bytes:
    """One gondola.cpu::MatMulQ4 node, its weights as inputs so nothing is folded away."""
    node = helper.make_node("MatMulQ4", ["A", "B", "scales"], ["Y"], domain="gondola.cpu",
                            K=K, N=N, bits=4, block_size=32)
    g = helper.make_graph([node], "g",
                          [helper.make_tensor_value_info("A", TensorProto.FLOAT, [1, K]),
                           helper.make_tensor_value_info("B", TensorProto.UINT8, [N, K // 32, 16]),
                           helper.make_tensor_value_info("scales", TensorProto.FLOAT, [N * (K // 32)])],
                          [helper.make_tensor_value_info("Y", TensorProto.FLOAT, [1, N])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 21), helper.make_opsetid("gondola.cpu", 1)])
    return m.SerializeToString()


def _session() -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    rewrite.register(so)
    return ort.InferenceSession(_model(), so, providers=["CPUExecutionProvider"])


def _feeds() -> dict[str, np.ndarray]:
    # zero nibbles are -8 and the scales 1: every output is -8 * sum(A)
    return {"A": np.ones((1, K), np.float32), "B": np.zeros((N, K // 32, 16), np.uint8),
            "scales": np.ones(N * (K // 32), np.float32)}


def _runs_normally() -> None:
    (y,) = _session().run(None, _feeds())
    np.testing.assert_allclose(y, np.full((1, N), -8.0 * K, np.float32), rtol=1e-5)


def test_a_panic_in_compute_raises_from_run_and_the_process_goes_on(monkeypatch):
    monkeypatch.setenv("GONDOLA_TEST_PANIC", "compute")
    sess = _session()
    monkeypatch.delenv("GONDOLA_TEST_PANIC")
    with pytest.raises(Exception, match=r"gondola.cpu::MatMulQ4: panicked: GONDOLA_TEST_PANIC=compute") as info:
        sess.run(None, _feeds())
    assert "RUNTIME_EXCEPTION" in str(info.value)  # onnxruntime reports it as a runtime failure, not bad input
    _runs_normally()


def test_a_panic_in_kernel_creation_raises_from_the_session_and_the_process_goes_on(monkeypatch):
    monkeypatch.setenv("GONDOLA_TEST_PANIC", "create")
    with pytest.raises(Exception, match=r"gondola.cpu::MatMulQ4: panicked: GONDOLA_TEST_PANIC=create"):
        _session()
    monkeypatch.delenv("GONDOLA_TEST_PANIC")
    _runs_normally()


def test_without_the_variable_nothing_panics(monkeypatch):
    monkeypatch.delenv("GONDOLA_TEST_PANIC", raising=False)
    _runs_normally()
