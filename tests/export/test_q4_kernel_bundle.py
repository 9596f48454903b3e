"""The int4 bundle's `llm` on the Rust decode kernels against the same bundle on onnxruntime's
MatMulNBits, at both levels (gondola_rt/planner/cpu_kernels/): the decode branch fused to one
gondola.cpu::DecodeLayerQ4 per layer (gondola_rt/planner/cpu_kernels/fuse_decode_layers.py), and each MatMulNBits
as gondola.cpu::MatMulQ4. Same logits within float summation order, same greedy tokens, and the
provider report says what runs."""

from __future__ import annotations

import numpy as np
import pytest

import onnx

from export.quantize import op_counts
from gondola_rt.bundle import load_bundle
from gondola_rt.interfaces import Observation
from gondola_rt.planner.cpu_kernels import matmul_q4, rewrite
from gondola_rt.planner.generate import GreedyDecoder
from gondola_rt.planner.onnx_planner import OnnxPlanner

H, W = 48, 64


def _obs(k: int) -> Observation:
    rgb = np.random.default_rng(7).integers(0, 256, (k, H, W, 3), dtype=np.uint8)
    return Observation(rgb=rgb, depth=np.zeros((k, H, W), np.float32), intrinsics=np.zeros((k, 4)),
                       world_from_camera=np.tile(np.eye(4), (k, 1, 1)), world_from_link=np.zeros((0, 4, 4)),
                       joints=np.zeros(6), gripper_width=0.0, timestamp=0.0)


def _decode_logits(bundle) -> np.ndarray:
    m, llm = bundle.manifest.llm, bundle.session("llm")
    dec = GreedyDecoder(llm, bundle.session("embed_tokens"), num_layers=m.num_layers,
                        num_kv_heads=m.num_kv_heads, head_dim=m.head_dim)
    rng = np.random.default_rng(0)
    cache, io, start, out = dec.new_cache(16), llm.io_binding(), 0, []
    for s in (5, 1, 1, 1, 1):  # a prefill (the int8 branch), then decode steps (the int4 branch)
        logits, _ = dec.step(io, rng.standard_normal((1, s, m.hidden_size)).astype(np.float32), start, cache)
        out.append(logits[0, -1].copy())
        start += s
    return np.stack(out)


@pytest.mark.parametrize("preset", ["tiny-a", "tiny-b"])
@pytest.mark.parametrize("level", ["layers", "matmul"])
def test_int4_llm_on_the_rust_kernels_matches_matmulnbits(tiny_bundle, preset, level, int4_kernel_path):
    path = tiny_bundle(preset, "int4")
    ours = load_bundle(path, num_threads=1, graphs=["llm", "embed_tokens"], cpu_kernels=level)
    ort_k = load_bundle(path, num_threads=1, graphs=["llm", "embed_tokens"], cpu_kernels=False)
    n_nbits = op_counts(onnx.load(str(path / "llm.onnx"), load_external_data=False))["MatMulNBits"]
    layers = ours.manifest.llm.num_layers
    want_ops = {"DecodeLayerQ4": layers, "DecodeHeadQ4": 1} if level == "layers" else {"MatMulQ4": n_nbits}
    assert ours.cpu_kernels == {"llm": want_ops} and n_nbits == 7 * layers + 1 and ort_k.cpu_kernels == {}
    report = ", ".join(f"{n} gondola.cpu::{op}" for op, n in want_ops.items())
    assert f"llm: CPUExecutionProvider + {report}" in str(ours.provider_report())
    got, want = _decode_logits(ours), _decode_logits(ort_k)
    scale = float(np.abs(want).max())
    np.testing.assert_allclose(got[0], want[0], atol=1e-6 * scale)  # prefill: the int8 branch, identical
    assert float(np.abs(got - want).max()) <= 1e-4 * scale
    assert (got.argmax(-1) == want.argmax(-1)).all()


def test_planner_tokens_are_the_same_on_every_kernel(tiny_bundle, int4_kernel_path):
    path = tiny_bundle("tiny-a", "int4")
    runs = {k: OnnxPlanner(path, max_new_tokens=16, num_threads=1, cpu_kernels=k).generate(
        "put the red cube in the blue bowl", [], _obs(3)) for k in ("layers", "matmul", "off")}
    assert runs["layers"].token_ids == runs["off"].token_ids == runs["matmul"].token_ids
    assert runs["layers"].new_tokens >= 1


def test_default_follows_the_cpu_and_the_env_switch(tiny_bundle, monkeypatch):
    path = tiny_bundle("tiny-a", "int4")
    default = load_bundle(path, num_threads=1, graphs=["llm"])
    assert bool(default.cpu_kernels) == rewrite.available()
    monkeypatch.setenv(rewrite.ENV_VAR, "matmul")
    assert set(load_bundle(path, num_threads=1, graphs=["llm"]).cpu_kernels.get("llm", {})) <= {"MatMulQ4"}
    monkeypatch.setenv(rewrite.ENV_VAR, "off")
    assert load_bundle(path, num_threads=1, graphs=["llm"]).cpu_kernels == {}
    # other precisions have no MatMulNBits: nothing is parsed or swapped
    assert load_bundle(tiny_bundle("tiny-a", "int8"), num_threads=1, graphs=["llm"], cpu_kernels=True).cpu_kernels == {}
    monkeypatch.setenv(rewrite.ENV_VAR, "sometimes")
    with pytest.raises(ValueError, match="GONDOLA_CPU_KERNELS='sometimes'"):
        load_bundle(path, num_threads=1, graphs=["llm"])
    with pytest.raises(ValueError, match="cpu_kernels='fast'"):
        load_bundle(path, num_threads=1, graphs=["llm"], cpu_kernels="fast")
