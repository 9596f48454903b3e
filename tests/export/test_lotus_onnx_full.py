"""The `policy` graph at the released 3D-LOTUS++ widths (68.7 M random parameters): fp32 and int8
against torch at 50, 1000 and 4096 points, with and without some labels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from export.lotus.onnx_policy import export_onnx, policy_parity, quantize_int8, session
from export.lotus.tiny import build_policy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    model = build_policy("released", seed=11)
    txt = np.random.default_rng(11).standard_normal((3, 512)).astype(np.float32)
    d = tmp_path_factory.mktemp("policy_full")
    fp32 = export_onnx(model, d / "policy.onnx", txt)
    quantize_int8(fp32, d / "policy.int8.onnx")
    return model, txt, {"fp32": session(fp32), "int8": session(d / "policy.int8.onnx")}


def test_full_size_parity(full):
    model, txt, sessions = full
    assert sum(p.numel() for p in model.parameters()) == 68_683_189
    report = policy_parity(model, sessions, txt, ((4096, (0, 1, 2, 3)), (50, (0, 2)), (1000, (0, 1, 2))), seed=2)
    print(report.table())
    assert not report.failures, report.failures
    fp32 = [c for c in report.cases if c.precision == "fp32"]
    assert max(c.rel for c in fp32) < 1e-5 and sum(c.pos_flips + c.rot_flips for c in fp32) == 0
    int8 = [c for c in report.cases if c.precision == "int8"]
    assert max(c.rel for c in int8) < 0.1
