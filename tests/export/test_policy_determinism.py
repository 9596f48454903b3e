"""The exported 3D-LOTUS++ policy gives bit-identical outputs run after run, at any thread count.

The block convs sum their taps' products into the output rows; summed by one scatter with
repeated rows, onnxruntime's threads raced on those rows and the logits changed from run to run at
2 threads. The released channel widths are used: with the tiny ones the scatter is too small for
onnxruntime to split it, and the race never shows.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from export.lotus.clouds import tabletop
from export.lotus.onnx_policy import export_onnx, policy_inputs, quantize_int8, run_session, session
from export.lotus.tiny import build_policy

torch.set_num_threads(1)
RUNS = 10


@pytest.fixture(scope="module")
def released_graphs(tmp_path_factory):
    d = tmp_path_factory.mktemp("policy-determinism")
    model = build_policy("released", seed=0)
    txt = np.random.default_rng(0).standard_normal((4, model.config.action.txt_ft_size)).astype(np.float32)
    fp32 = export_onnx(model, d / "policy.onnx", txt)
    quantize_int8(fp32, d / "policy.int8.onnx")
    feeds = policy_inputs(model, tabletop(1024, 1), txt, [0, 1, 2, 3, 0])
    return {"fp32": fp32, "int8": d / "policy.int8.onnx"}, feeds


@pytest.mark.parametrize("precision", ["fp32", "int8"])
@pytest.mark.parametrize("threads", [1, 2, 4])
def test_repeated_runs_are_bit_identical(released_graphs, precision, threads):
    graphs, feeds = released_graphs
    sess = session(graphs[precision], threads=threads)
    first = run_session(sess, feeds)
    for run in range(1, RUNS):
        for name, a, b in zip(("position", "rotation", "open", "stop"), first, run_session(sess, feeds)):
            assert np.array_equal(a, b), (f"{precision} at {threads} threads, run {run}: {name} logits differ by up to "
                                          f"{float(np.abs(a - b).max()):.3g}")


def test_thread_counts_agree(released_graphs):
    """Different thread counts split the matmuls differently, so only rounding may differ."""
    graphs, feeds = released_graphs
    one = run_session(session(graphs["fp32"], threads=1), feeds)
    two = run_session(session(graphs["fp32"], threads=2), feeds)
    for a, b in zip(one, two):
        assert float(np.abs(a - b).max()) <= 1e-4 * (1.0 + float(np.abs(a).max()))
