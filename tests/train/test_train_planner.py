"""gondola-nano training: the losses fall, a checkpoint exports and runs in the runtime, resume continues."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
import torch

from export.gondola.checkpoint import load_checkpoint
from train import nano
from train.data import corpus, load_samples
from train.train_planner import STATE, TINY, build_ctx, main, make_batch
from train.losses import forward


def _tiny(dataset, seed=0):
    groups = load_samples(dataset)
    tok = nano.build_tokenizer(corpus(groups), 400)
    bos, eos = nano.special_ids(tok)
    cfg = nano.nano_config_dict(tok.get_vocab_size(), bos, eos, **TINY)
    model = nano.init_model(cfg, seed)
    return groups, tok, cfg, model


def test_a_few_steps_reduce_plan_and_mask_losses(synthetic_dataset):
    groups, tok, cfg, model = _tiny(synthetic_dataset)
    ctx = build_ctx(model, tok, cfg)
    samples = groups["planning"][:2] + groups["referring"][:2]
    batch = make_batch(ctx, samples, synthetic_dataset, None, random.Random(0))
    assert batch.gt is not None and batch.gt.shape[1] == 2  # both views supervised
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(15):
        out = forward(model, batch, ctx_id=ctx.ctx_id, seg_id=ctx.seg_id)
        first = first or out.parts
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    last = forward(model, batch, ctx_id=ctx.ctx_id, seg_id=ctx.seg_id).parts
    assert last["plan"] < 0.75 * first["plan"], (first, last)
    assert last["bce"] + last["dice"] < first["bce"] + first["dice"], (first, last)


def test_seg_count_must_match_masks(synthetic_dataset):
    groups, tok, cfg, model = _tiny(synthetic_dataset)
    ctx = build_ctx(model, tok, cfg)
    s = groups["planning"][0]
    s.masks = []  # a grasp plan has one [SEG]
    with pytest.raises(ValueError, match=r"1 \[SEG\] tokens but 0 masks"):
        make_batch(ctx, [s], synthetic_dataset, None, random.Random(0))


def test_checkpoint_round_trips_through_export_and_runtime(synthetic_dataset, tmp_path):
    from export.to_onnx import export_bundle
    from train.eval_onnx import evaluate

    _, tok, cfg, model = _tiny(synthetic_dataset)
    ck = nano.write_checkpoint(model, cfg, tok, tmp_path / "ck", extra={"step": 0})
    loaded = load_checkpoint(ck)
    want = model.state_dict()
    for name, t in loaded.model.state_dict().items():
        assert torch.equal(t, want[name]), name
    assert json.loads((ck / "config.json").read_text())["actions"][2] == "move grasped object up"
    res = export_bundle(ck, tmp_path / "bundle", "int8", threads=1, log=lambda m: None)
    manifest = json.loads((res.bundle / "manifest.json").read_text())
    assert "move grasped object up" in manifest["actions"]
    metrics = evaluate(res.bundle, synthetic_dataset, threads=1, progress=False)
    assert metrics["lines"] == 8 and metrics["masks"] == 8  # 4 grasp lines x 2 views
    assert 0.0 <= metrics["act_acc"] <= 1.0 and 0.0 <= metrics["grd_iou"] <= 1.0


def _run(dataset, out, *extra):
    return main(["--data", str(dataset), "--val-data", str(dataset), "--out", str(out), "--tiny", "--epochs", "1",
                 "--batch-size", "2", "--val-max", "1", "--no-progress", "--save-every", "1", "--threads", "1",
                 "--bpe-vocab", "400", "--log-every", "1", *extra])


def test_resume_continues_from_the_saved_step(synthetic_dataset, tmp_path):
    assert _run(synthetic_dataset, tmp_path / "a", "--resume") == 2  # nothing to resume
    assert _run(synthetic_dataset, tmp_path / "a", "--max-steps", "2") == 0
    assert torch.load(tmp_path / "a" / STATE, weights_only=False)["step"] == 2
    assert _run(synthetic_dataset, tmp_path / "a", "--max-steps", "2") == 2  # would overwrite the run
    assert _run(synthetic_dataset, tmp_path / "a", "--max-steps", "4", "--resume") == 0
    assert _run(synthetic_dataset, tmp_path / "b", "--max-steps", "4") == 0
    a = torch.load(tmp_path / "a" / STATE, weights_only=False)
    b = torch.load(tmp_path / "b" / STATE, weights_only=False)
    assert a["step"] == b["step"] == 4 and a["pos"] == b["pos"] == 8
    steps = [json.loads(x).get("step") for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert [s for s in steps if s is not None and s > 2][:2] == [3, 4]
    for name, t in b["model"].items():
        np.testing.assert_allclose(a["model"][name].numpy(), t.numpy(), rtol=1e-5, atol=1e-6, err_msg=name)
    assert (tmp_path / "a" / "checkpoint" / "model.safetensors").is_file()


def test_lora_mode_fine_tunes_a_checkpoint_with_frozen_encoders(synthetic_dataset, tmp_path):
    from export.gondola.tiny import write_tiny_checkpoint

    init = write_tiny_checkpoint(tmp_path / "init", preset="tiny-a", seed=0)
    args = ["--data", str(synthetic_dataset), "--val-data", str(synthetic_dataset), "--epochs", "1",
            "--batch-size", "2", "--val-max", "1", "--no-progress", "--threads", "1", "--max-steps", "2"]
    assert main(["--mode", "lora", "--out", str(tmp_path / "no-init"), *args]) == 2  # needs --init-checkpoint
    assert main(["--mode", "lora", "--init-checkpoint", str(init), "--lora-rank", "4", "--lr", "1e-3",
                 "--out", str(tmp_path / "w"), *args]) == 0
    before = load_checkpoint(init).model.state_dict()
    after = load_checkpoint(tmp_path / "w" / "checkpoint").model.state_dict()  # strict: Sa2VA names only
    assert after.keys() == before.keys()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert not any(k.startswith("vision_model.") or ".image_encoder." in k for k in changed)
    assert any(".self_attn.q_proj." in k for k in changed)  # LoRA folded in
    assert any(".sam_mask_decoder." in k for k in changed)
    assert any(k.startswith("mlp1.") for k in changed)


def test_two_processes_equal_one_with_gradient_accumulation(synthetic_dataset, tmp_path):
    import os
    import subprocess
    import sys

    common = ["--data", str(synthetic_dataset), "--val-data", str(synthetic_dataset), "--tiny", "--epochs", "1",
              "--batch-size", "1", "--val-max", "1", "--no-progress", "--threads", "1", "--bpe-vocab", "400",
              "--max-steps", "2", "--mask-views", "0"]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", ""), "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          "-m", "train.train_planner", *common, "--out", str(tmp_path / "ddp")],
                         cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert main([*common, "--grad-accum", "2", "--out", str(tmp_path / "accum")]) == 0
    a = torch.load(tmp_path / "ddp" / STATE, weights_only=False)
    b = torch.load(tmp_path / "accum" / STATE, weights_only=False)
    assert a["step"] == b["step"] == 2 and a["pos"] == b["pos"] == 4
    init = nano.init_model(b["config"], 0).state_dict()
    names = [n for n in init if init[n].is_floating_point()]
    moved = torch.cat([(b["model"][n] - init[n]).flatten() for n in names]).norm()
    apart = torch.cat([(a["model"][n] - b["model"][n]).flatten() for n in names]).norm()
    # Adam's first steps amplify rounding in near-zero gradients a little; a wrong all-reduce or
    # sample split moves the weights as far apart as the training moved them
    assert apart < 0.01 * moved, (float(apart), float(moved))


def test_phrase_head_targets_the_words_of_each_seg_phrase(synthetic_dataset):
    from train.data import word_vocabulary
    from train.losses import PhraseHead

    groups, tok, cfg, model = _tiny(synthetic_dataset)
    words = word_vocabulary(groups)
    assert words == sorted(set(words)) and words, words
    ctx = build_ctx(model, tok, cfg)
    samples = groups["planning"][:2] + groups["referring"][:2]
    batch = make_batch(ctx, samples, synthetic_dataset, None, random.Random(0))
    assert len(batch.seg_phrases) == len(batch.seg_sample) == batch.gt.shape[0]
    assert all(p for p in batch.seg_phrases), batch.seg_phrases
    head = PhraseHead(model.text_hidden_fcs[2].out_features, words)
    t = head.targets(batch.seg_phrases)
    for row, phrase in zip(t, batch.seg_phrases):
        named = {words[i] for i in row.nonzero().flatten().tolist()}
        assert named == set(phrase.lower().split()), (phrase, named)
    # the auxiliary loss adds to the objective and trains the prompt path (text_hidden_fcs) and the head
    plain = forward(model, batch, ctx_id=ctx.ctx_id, seg_id=ctx.seg_id)
    aux = forward(model, batch, ctx_id=ctx.ctx_id, seg_id=ctx.seg_id, phrase_head=head, w_phrase=2.0)
    assert aux.loss.item() == pytest.approx(plain.loss.item() + 2.0 * aux.parts["phrase"], rel=1e-5)
    aux.loss.backward()
    assert head.linear.weight.grad is not None and head.linear.weight.grad.abs().sum() > 0
    assert model.text_hidden_fcs[0].weight.grad.abs().sum() > 0


def test_full_mode_trains_every_weight_of_a_checkpoint(synthetic_dataset, tmp_path):
    assert _run(synthetic_dataset, tmp_path / "first", "--max-steps", "1") == 0
    init = tmp_path / "first" / "checkpoint"
    args = ["--data", str(synthetic_dataset), "--val-data", str(synthetic_dataset), "--epochs", "1", "--batch-size", "2",
            "--val-max", "1", "--no-progress", "--threads", "1", "--max-steps", "2", "--lr", "1e-3"]
    assert main(["--mode", "full", "--out", str(tmp_path / "no-init"), *args]) == 2  # needs --init-checkpoint
    assert main(["--mode", "full", "--init-checkpoint", str(init), "--out", str(tmp_path / "second"), *args]) == 0
    before = load_checkpoint(init).model.state_dict()
    after = load_checkpoint(tmp_path / "second" / "checkpoint").model.state_dict()
    assert after.keys() == before.keys()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("vision_model.") for k in changed)
    assert any(".image_encoder." in k for k in changed)
    assert any(".self_attn.q_proj." in k for k in changed)
    state = torch.load(tmp_path / "second" / STATE, weights_only=False)
    assert state["phrase_head"]["words"]  # the default auxiliary loss ran and its head is resumable


def test_prompt_cosine_reads_one_for_a_collapsed_prompt_and_zero_for_distinct_ones():
    from train.train_planner import prompt_cosine

    same = torch.ones(3, 4)
    assert prompt_cosine(same, ["red cube", "blue cube", "red cube"]) == pytest.approx(1.0)
    assert prompt_cosine(torch.eye(3), ["a", "b", "c"]) == pytest.approx(0.0)
    # pairs with the same phrase do not count; one phrase only has no pair to compare
    assert prompt_cosine(torch.tensor([[1.0, 0], [1.0, 0], [0, 1.0]]), ["a", "a", "b"]) == pytest.approx(0.0)
    assert np.isnan(prompt_cosine(same, ["a", "a", "a"]))


def test_sam2_sizes_follow_the_input_size():
    assert nano.SAM2["image_size"] == 256
    assert nano.sam2_at(128) == {"image_size": 128, "window_pos_embed_bkg_spatial_size": [4, 4],
                                 "memory_attention_feat_sizes": [8, 8]}
    with pytest.raises(ValueError, match="multiple of 32"):
        nano.sam2_at(100)
