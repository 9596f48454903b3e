"""The `policy` graph against the torch definition: tiny random-weight policies at 50..4096 points,
every label set, degenerate clouds (one point, one voxel, a line) that make dynamic axes 1, and int8.
Argmax flips count only where torch's own top-2 margin is below the logit difference."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from export.lotus.clouds import Cloud, tabletop
from export.lotus.onnx_policy import (compare, export_onnx, policy_inputs, policy_parity, quantize_int8, run_session,
                                      run_torch, session)
from export.lotus.tiny import build_policy

torch.set_num_threads(1)
CASES = ((50, (0, 1, 2, 3)), (129, (0, 2)), (300, (0, 2, 3)), (1000, (0, 1, 2)), (4096, (0, 1, 2, 3)), (700, (0,)),
         (400, (0, 3)))


@pytest.fixture(scope="module", params=[0, 1], ids=["weights0", "weights1"])
def exported(request, tmp_path_factory):
    seed = request.param
    model = build_policy("tiny", seed=seed, scale=1.0 + seed)  # two weight draws, the second with larger logits
    txt = np.random.default_rng(seed).standard_normal((4, model.config.action.txt_ft_size)).astype(np.float32)
    d = tmp_path_factory.mktemp(f"policy{seed}")
    fp32 = export_onnx(model, d / "policy.onnx", txt)
    ops = quantize_int8(fp32, d / "policy.int8.onnx")
    return model, txt, {"fp32": session(fp32), "int8": session(d / "policy.int8.onnx")}, ops


def test_parity_over_sizes_and_label_sets(exported):
    model, txt, sessions, _ = exported
    report = policy_parity(model, sessions, txt, CASES, seed=3)
    print(report.table())
    assert not report.failures, report.failures
    fp32 = [c for c in report.cases if c.precision == "fp32"]
    assert len(fp32) == len(CASES)
    assert max(c.rel for c in fp32) < 1e-5
    assert sum(c.pos_flips + c.rot_flips for c in fp32) == 0
    assert max(c.poses_max_abs for c in fp32) < 1e-5
    # the logits are not flat: position decisions have real margins, so parity is a real test
    ref = run_torch(model, policy_inputs(model, tabletop(300, 1), txt, [0, 1, 2, 3, 0]))
    assert np.std(ref[0]) > 0.1 and np.ptp(ref[1]) > 0.5


def test_int8_is_quantised_and_close(exported):
    model, txt, sessions, ops = exported
    assert ops["MatMulInteger"] >= 30 and ops.get("Gemm", 0) == 0
    report = policy_parity(model, {"int8": sessions["int8"]}, txt, CASES[:4], seed=5)
    assert not report.failures, report.table()
    assert max(c.rel for c in report.cases) < 0.25


def _degenerate():
    rng = np.random.default_rng(0)
    one = Cloud(np.array([[0.1, 0.2, 0.03]], np.float32), np.array([2], np.uint8), 0.0)
    voxel = Cloud((rng.random((6, 3)) * 0.008).astype(np.float32), np.array([0, 1, 2, 3, 2, 2], np.uint8), 0.0)
    line = Cloud(np.c_[np.linspace(0, 0.5, 40), np.zeros(40), np.full(40, 0.02)].astype(np.float32),
                 np.zeros(40, np.uint8), 0.0)
    two = Cloud(np.array([[0, 0, 0], [0.3, 0.3, 0.3]], np.float32), np.array([3, 0], np.uint8), 0.0)
    return {"one-point": one, "one-voxel": voxel, "line": line, "two-far": two}


@pytest.mark.parametrize("name", list(_degenerate()))
def test_degenerate_clouds_run_and_match(exported, name):
    model, txt, sessions, _ = exported
    cloud = _degenerate()[name]
    feeds = policy_inputs(model, cloud, txt, [3, 2, 1, 0, 3])
    ref = run_torch(model, feeds)
    got = run_session(sessions["fp32"], feeds)
    r = compare(name, "fp32", ref, got, cloud, feeds, model)
    assert r.rel < 1e-5 and r.ok, r
    assert got[0].shape == (5, 3, len(cloud.xyz), 30)


def test_policy_joins_a_planner_bundle(tiny_bundle, tmp_path):
    """export/to_onnx.py's --policy path: the policy is added into a planner bundle whose manifest
    the runtime's bundle loader still accepts, with the policy session's I/O checked too."""
    import shutil

    from export.lotus.export_policy import export_policy_into
    from export.lotus.tiny import write_policy_checkpoint, write_tiny_clip
    from gondola_rt.bundle import load_bundle
    from gondola_rt.policy.lotus import LotusPolicy

    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle("tiny-a", "fp32"), bundle)
    ckpt = write_policy_checkpoint(tmp_path / "ckpt", "tiny", seed=0)
    clip = write_tiny_clip(tmp_path / "clip", 32)
    export_policy_into(bundle, ckpt, config=tmp_path / "ckpt" / "config.yaml", clip=clip, quant="int8",
                       log=lambda m: None)
    loaded = load_bundle(bundle, graphs=["policy", "seg_proj"], num_threads=1)
    assert loaded.manifest.graphs["policy"].precision == "int8"
    assert {i.name for i in loaded.session("policy").get_inputs()} >= {"feat", "stem_nbr", "attn4", "unpool4"}
    report = json.loads((bundle / "policy_parity.json").read_text())
    assert report["failures"] == [] and {c["precision"] for c in report["cases"]} == {"fp32", "int8"}
    p = LotusPolicy(bundle, num_threads=1)
    assert p.predict("grasp", {"xyz": tabletop(500, 1).xyz, "label": tabletop(500, 1).label}).poses.shape == (5, 9)
