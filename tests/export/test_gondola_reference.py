"""The torch reference of one planning step (Sa2VA's predict_forward path on K views)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from export.gondola.checkpoint import load_checkpoint
from export.gondola.reference import (
    DEFAULT_ACTIONS, SAM2_MEAN, SAM2_STD, best_masks, preprocess_sam2, preprocess_vision, torch_plan_step,
)
from export.gondola.tiny import write_tiny_checkpoint
from gondola_rt.planner.prompt import IMG_CONTEXT, IMG_START

torch.set_num_threads(1)
H, W = 48, 64
TASK, HISTORY = "put the red cube in the bowl", "grasp <p> red cube </p>"


def _views(k: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(k)]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    ck = load_checkpoint(write_tiny_checkpoint(tmp_path_factory.mktemp("ref") / "a", "tiny-a", seed=3))
    assert ck.config.raw["gondola_tiny"]["seg_like_token"] is not None  # the writer planted [SEG]
    return ck


@pytest.fixture(scope="module")
def steps(ckpt):
    return {k: torch_plan_step(ckpt, _views(k), TASK, HISTORY, max_new_tokens=12) for k in (3, 4)}


def _full_forward_last_hidden(ck, step, k: int) -> torch.Tensor:
    """The whole prompt + generated tokens through the LLM in one forward (no cache)."""
    model = ck.model
    ids = torch.tensor([step.prompt_ids + step.new_token_ids[:-1]])
    with torch.no_grad():
        feats = model.extract_feature(preprocess_vision(_views(k)[:5], ck.config.image_size))
        emb = model.embed_tokens(ids).clone()
        emb[0, ids[0] == ck.special_token_ids[IMG_CONTEXT]] = feats.reshape(-1, feats.shape[-1])
        out = model.language_model(inputs_embeds=emb, attention_mask=torch.ones_like(ids), output_hidden_states=True)
    return out.hidden_states[-1][0], ids[0]


@pytest.mark.parametrize("k", [3, 4])
def test_plan_step_shapes_and_masks(k, ckpt, steps):
    step = steps[k]
    seg = ckpt.special_token_ids["[SEG]"]
    n_seg = step.new_token_ids[:-1].count(seg)
    assert n_seg >= 1, step.text
    m = ckpt.config.sam2_config.mask_size
    assert step.seg_hidden.shape == (n_seg, ckpt.config.llm_hidden_size)
    assert step.prompt_embeds.shape == (n_seg, ckpt.config.sam2_config.hidden_dim)
    assert step.low_res_masks.shape == (n_seg, k, 3, m, m) and step.iou.shape == (n_seg, k, 3)
    assert step.masks.shape == (n_seg, k, H, W) and step.masks.dtype == bool
    want = best_masks(torch.from_numpy(step.low_res_masks.reshape(-1, 3, m, m)), torch.from_numpy(step.iou.reshape(-1, 3)), H, W,
                      sam2_size=ckpt.config.sam2_config.image_size)
    np.testing.assert_array_equal(step.masks, want.numpy().reshape(n_seg, k, H, W))
    assert 0 < step.masks.mean() < 1  # not degenerate
    assert step.prompt.count(IMG_START) == k and step.prompt_ids.count(ckpt.special_token_ids[IMG_CONTEXT]) == 256 * k
    assert step.new_token_ids[-1] in ckpt.stop_token_ids or len(step.new_token_ids) == 12
    assert "[SEG]" in step.text


@pytest.mark.parametrize("k", [3, 4])
def test_seg_hidden_is_the_state_where_seg_is_the_input(k, ckpt, steps):
    step = steps[k]
    hidden, ids = _full_forward_last_hidden(ckpt, step, k)
    p = len(step.prompt_ids)
    positions = [i for i in range(p, len(ids)) if int(ids[i]) == ckpt.special_token_ids["[SEG]"]]
    assert len(positions) == len(step.seg_hidden) >= 1
    np.testing.assert_allclose(step.seg_hidden, hidden[positions].numpy(), rtol=0, atol=2e-5)
    # not the state one step earlier (the one that produced [SEG])
    assert np.abs(step.seg_hidden - hidden[[i - 1 for i in positions]].numpy()).max() > 1e-2
    with torch.no_grad():
        proj = ckpt.model.text_hidden_fcs(torch.from_numpy(step.seg_hidden)).numpy()
    np.testing.assert_allclose(step.prompt_embeds, proj, rtol=0, atol=1e-6)
    # greedy: each generated token is the argmax of the full forward's logits
    with torch.no_grad():
        logits = ckpt.model.language_model.lm_head(hidden)
    assert logits[p - 1:].argmax(-1).tolist() == step.new_token_ids


def test_plan_step_is_deterministic(ckpt, steps):
    again = torch_plan_step(ckpt, _views(3), TASK, HISTORY, max_new_tokens=12)
    first = steps[3]
    assert again.new_token_ids == first.new_token_ids and again.text == first.text
    for name in ("seg_hidden", "prompt_embeds", "low_res_masks", "iou", "masks"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))


def test_views_beyond_five_reach_sam2_only(ckpt):
    step = torch_plan_step(ckpt, _views(6, seed=1), TASK, max_new_tokens=8)
    assert step.prompt.count(IMG_START) == 5
    assert step.masks.shape[1:] == (6, H, W)


def test_each_view_gets_its_own_mask(ckpt, steps):
    step = steps[4]
    # same [SEG] prompt on every view, different images -> different logits per view
    assert not np.allclose(step.low_res_masks[0, 0], step.low_res_masks[0, 1])


def test_prompt_follows_the_paper_and_template(ckpt, steps):
    prompt = steps[3].prompt
    assert prompt.startswith("<|im_start|>user\n<img>") and prompt.endswith("<|im_end|>\n<|im_start|>assistant\n")
    assert "You can perform the following actions: " + ", ".join(DEFAULT_ACTIONS[:-1]) + ", and release." in prompt
    assert f"Task: {TASK}." in prompt and f"You have completed the following action plans: {HISTORY}." in prompt
    assert ckpt.tokenizer.encode(prompt, add_special_tokens=False).ids == steps[3].prompt_ids


def test_preprocessing_constants_and_values():
    assert SAM2_MEAN == (0.484375, 0.455078125, 0.40625)
    assert SAM2_STD == (0.228515625, 0.2236328125, 0.224609375)
    gray = [np.full((30, 50, 3), 128, np.uint8)]
    v = preprocess_vision(gray, 448)
    assert v.shape == (1, 3, 448, 448) and v.dtype == torch.float32
    want = (128 / 255 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    np.testing.assert_allclose(v[0, :, 100, 200].numpy(), want, rtol=0, atol=1e-6)
    s = preprocess_sam2(gray, 256)
    want = (np.float32(128) / np.float32(255) - np.array(SAM2_MEAN, np.float32)) / np.array(SAM2_STD, np.float32)
    assert s.shape == (1, 3, 256, 256)
    np.testing.assert_allclose(s[0, :, 7, 9].numpy(), want, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="view 1"):
        preprocess_vision([gray[0], np.zeros((30, 50), np.uint8)], 448)
    with pytest.raises(ValueError, match="share one size"):
        preprocess_sam2([gray[0], np.zeros((31, 50, 3), np.uint8)], 256)


def test_config_keys_of_older_transformers_do_not_change_generation(ckpt, steps, tmp_path):
    """A real Sa2VA config.json carries transformers-4.42 generation defaults (max_length 20, top_k 50, ...)."""
    import json
    import shutil

    path = tmp_path / "legacy"
    shutil.copytree(ckpt.path, path)
    cfg = json.loads((path / "config.json").read_text())
    legacy = {"max_length": 5, "min_length": 0, "do_sample": False, "top_k": 50, "top_p": 1.0, "temperature": 1.0,
              "num_beams": 1, "repetition_penalty": 1.0, "output_hidden_states": False, "return_dict_in_generate": False,
              "use_bfloat16": False, "torchscript": False, "_name_or_path": "/ckpt/Qwen2.5-0.5B-Instruct"}
    cfg["llm_config"].update(legacy, torch_dtype="bfloat16")
    cfg.update(legacy)
    (path / "config.json").write_text(json.dumps(cfg))
    legacy_ck = load_checkpoint(path)
    with torch.no_grad():  # same [SEG] rows as the fixture's in-memory model
        for name, t in ckpt.model.state_dict().items():
            assert torch.equal(legacy_ck.model.state_dict()[name], t), name
    again = torch_plan_step(legacy_ck, _views(3), TASK, HISTORY, max_new_tokens=12)
    assert again.new_token_ids == steps[3].new_token_ids
    np.testing.assert_array_equal(again.seg_hidden, steps[3].seg_hidden)
