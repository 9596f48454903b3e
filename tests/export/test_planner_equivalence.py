"""The runtime planner (gondola_rt.planner.onnx_planner) against the torch reference step
(export.gondola.reference.torch_plan_step) on exported tiny checkpoints.

fp32: the same generated token ids, the same text, the [SEG] hidden states within float error, and
the same masks (both sides post-process them as Sa2VA: two bilinear resizes, via J×J): at most
1e-4 of the pixels differ (measured: 1 of 138,240 on tiny-a K=3, none elsewhere) and IoU >= 0.995
per (phrase, view), on tiny-a and tiny-b with K=3 and K=4 (and K=6: only 5 views reach the LLM). The random models rarely emit [SEG], so the checkpoints here are patched
first (as tests/export/test_gondola_reference.py does in memory): [SEG] takes the input row of the
token the model emits most and a 5% larger output row, so greedy decoding emits [SEG] there.
int8 / int4 (tiny-a): the quantised bundles run end to end and give well-formed results.
"""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from export.gondola.checkpoint import load_checkpoint
from export.gondola.reference import torch_plan_step
from export.to_onnx import export_bundle
from gondola_rt.interfaces import Observation
from gondola_rt.loop.plan_text import PlanParseError
from gondola_rt.planner.onnx_planner import OnnxPlanner

torch.set_num_threads(1)
PRESETS = ("tiny-a", "tiny-b")
TASK = "put the red cube in the blue bowl"
H, W = 48, 64
MAX_NEW = 16
EMBED, LM_HEAD = "language_model.model.embed_tokens.weight", "language_model.lm_head.weight"


def _rgb(k: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (k, H, W, 3), dtype=np.uint8)


def _obs(rgb: np.ndarray) -> Observation:
    k = rgb.shape[0]
    return Observation(rgb=rgb, depth=np.zeros((k, H, W), np.float32), intrinsics=np.zeros((k, 4)),
                       world_from_camera=np.tile(np.eye(4), (k, 1, 1)), world_from_link=np.zeros((0, 4, 4)),
                       joints=np.zeros(6), gripper_width=0.0, timestamp=0.0)


def _patch_seg_likely(src: Path, dst: Path) -> None:
    """Copy the checkpoint at `src` to `dst` with [SEG] standing in for the most emitted token."""
    shutil.copytree(src, dst)
    ck = load_checkpoint(dst)
    counts: Counter = Counter()
    for k in (3, 4):
        counts.update(torch_plan_step(ck, list(_rgb(k, seed=k)), TASK, max_new_tokens=MAX_NEW).new_token_ids)
    stops = set(ck.stop_token_ids)
    like = next(t for t, _ in counts.most_common() if t not in stops)
    seg = ck.special_token_ids["[SEG]"]
    path = dst / "model.safetensors"
    tensors = load_file(str(path))
    emb = tensors[EMBED]
    if LM_HEAD in tensors:
        emb[seg] = emb[like]
        tensors[LM_HEAD][seg] = 1.05 * tensors[LM_HEAD][like]
    else:  # tied: one row for both; a larger input row is a small change the test tolerates
        emb[seg] = 1.05 * emb[like]
    save_file(tensors, str(path), metadata={"format": "pt"})


@pytest.fixture(scope="module")
def seg_model(tiny_checkpoint, tmp_path_factory):
    """preset -> (torch checkpoint, OnnxPlanner) of the [SEG]-likely checkpoint's fp32 bundle."""
    made: dict = {}

    def get(preset: str):
        if preset not in made:
            root = tmp_path_factory.mktemp(f"seg-{preset}")
            _patch_seg_likely(tiny_checkpoint(preset), root / "ckpt")
            export_bundle(root / "ckpt", root / "bundle", "fp32", skip_parity=True, threads=1, log=lambda m: None)
            made[preset] = (load_checkpoint(root / "ckpt"),
                            OnnxPlanner(root / "bundle", max_new_tokens=MAX_NEW, num_threads=1))
        return made[preset]

    return get


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


@pytest.mark.parametrize("preset, k", [("tiny-a", 3), ("tiny-a", 4), ("tiny-a", 6), ("tiny-b", 3), ("tiny-b", 4)])
def test_fp32_planner_matches_torch(preset, k, seg_model):
    ck, planner = seg_model(preset)
    rgb = _rgb(k, seed=k)
    ref = torch_plan_step(ck, list(rgb), TASK, max_new_tokens=MAX_NEW)
    st = planner.generate(TASK, [], _obs(rgb))
    assert st.prompt_tokens == len(ref.prompt_ids)
    assert st.llm_views == min(k, 5)
    assert st.token_ids == ref.new_token_ids
    stop = bool(ref.new_token_ids) and ref.new_token_ids[-1] in ck.stop_token_ids
    assert st.stopped == stop
    text_ids = ref.new_token_ids[:-1] if stop else ref.new_token_ids
    assert st.text == ck.tokenizer.decode(text_ids, skip_special_tokens=False).strip()

    n_seg = len(ref.seg_hidden)
    assert n_seg >= 1, f"the patched model emitted no [SEG]: {ref.text!r}"
    assert st.seg_hidden.shape == ref.seg_hidden.shape
    scale = float(np.abs(ref.seg_hidden).max())
    assert float(np.abs(st.seg_hidden - ref.seg_hidden).max()) <= 1e-4 * scale

    masks = planner.segment(rgb, st.seg_hidden)
    assert masks.shape == ref.masks.shape == (n_seg, k, H, W)
    ious = [_iou(masks[p, v], ref.masks[p, v]) for p in range(n_seg) for v in range(k)]
    assert float((masks != ref.masks).mean()) <= 1e-4, int((masks != ref.masks).sum())
    assert min(ious) >= 0.995, ious  # one resize straight to H×W gives 0.93 on tiny-a
    assert 0 < ref.masks.mean() < 1


@pytest.mark.parametrize("quant", ["int8", "int4"])
def test_quantised_bundles_run_and_are_well_formed(quant, tiny_bundle):
    preset = "tiny-a"  # the quantised tiny-a bundles are shared with test_to_onnx.py
    planner = OnnxPlanner(tiny_bundle(preset, quant), max_new_tokens=MAX_NEW, num_threads=1)
    m = planner.manifest
    assert m.quant == quant
    rgb = _rgb(3, seed=7)
    st = planner.generate(TASK, [], _obs(rgb))
    assert 1 <= st.new_tokens <= MAX_NEW and all(0 <= t < m.llm.vocab_size for t in st.token_ids)
    assert st.stopped == (st.token_ids[-1] in m.stop_token_ids)
    hidden = st.seg_hidden if len(st.seg_hidden) else \
        np.random.default_rng(0).standard_normal((2, m.llm.hidden_size)).astype(np.float32)
    masks = planner.segment(rgb, hidden)
    assert masks.shape == (len(hidden), 3, H, W) and masks.dtype == bool
    try:  # random weights: a plan that parses is as fine as a PlanParseError; nothing else may come out
        plan = planner.plan(TASK, [], _obs(rgb))
    except PlanParseError:
        pass
    else:
        assert plan.action and (plan.object_masks is None or plan.object_masks.shape == (3, H, W))
    for stage in ("vision", "prefill", "decode"):
        assert planner.last_stats.timings_ms[stage] > 0
