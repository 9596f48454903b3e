"""Train a Gondola planner from scratch on the `gondola-rt data build` datasets (CPU or GPU).

    python -m train.train_planner --data TRAIN_DIR --val-data VAL_DIR --out WORK_DIR
        [--epochs N] [--batch-size B] [--lr LR] [--seed S] [--threads T] [--max-minutes M] [--resume]

WORK_DIR gets `checkpoint/` (the export layout: config.json, model.safetensors, tokenizer files;
`python export/to_onnx.py --checkpoint WORK_DIR/checkpoint ...` takes it), `train_state.pt`
(weights, AdamW state, step, epoch: `--resume` continues from it), `log.jsonl` (one line per
logged step and per validation) and `tokenizer.json` (built from the training text on the first
run, reused on resume).

An epoch is every planning line of the training set plus as many pseudo long-horizon lines and
referring-expression chunks (drawn per epoch), shuffled with the seed and the epoch number; the
order and the supervised views of each batch depend only on the seed and the step, so a resumed
run sees the batches the uninterrupted one would have. Validation (each epoch and at the end) on
the planning lines of --val-data (held-out seeds): action and object accuracy (exact match of the
greedy plan's action and phrases) and grounding IoU (teacher-forced [SEG], best-IoU mask, per view).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from export.gondola.checkpoint import SEG_TOKEN
from export.gondola.reference import IMAGENET_MEAN, IMAGENET_STD, SAM2_MEAN, SAM2_STD
from export.gondola.templates import chat_template
from gondola_rt.plan_text import PlanParseError, parse_plan
from gondola_rt.planner.prompt import IMG_CONTEXT

from . import nano
from .data import Frames, Sample, collate, corpus, encode, load_samples
from .losses import forward

STATE = "train_state.pt"
LOG = "log.jsonl"
CKPT = "checkpoint"
TOKENIZER = "tokenizer.json"


@dataclass
class Ctx:
    model: torch.nn.Module
    tok: object
    cfg: dict
    template: object
    seg_id: int
    ctx_id: int
    pad_id: int
    stop_ids: list[int]
    frames_vit: dict
    frames_sam: dict

    @property
    def n_img(self) -> int:
        return self.model.num_image_tokens


def _frames(ctx: Ctx, root: Path) -> tuple[Frames, Frames]:
    key = str(root)
    if key not in ctx.frames_vit:
        c = ctx.model.config
        ctx.frames_vit[key] = Frames(root, c.image_size)
        ctx.frames_sam[key] = (ctx.frames_vit[key] if c.sam2_config.image_size == c.image_size
                               else Frames(root, c.sam2_config.image_size))
    return ctx.frames_vit[key], ctx.frames_sam[key]


def make_batch(ctx: Ctx, samples: list[Sample], root: Path, mask_views: int | None, rng: random.Random):
    enc = [encode(s, ctx.tok, ctx.template, ctx.n_img) for s in samples]
    fv, fs = _frames(ctx, root)
    return collate(samples, enc, fv, fs, seg_id=ctx.seg_id, pad_id=ctx.pad_id,
                   vit_norm=(IMAGENET_MEAN, IMAGENET_STD), sam_norm=(SAM2_MEAN, SAM2_STD),
                   mask_views=mask_views, rng=rng)


def epoch_order(groups: dict[str, list[Sample]], seed: int, epoch: int) -> list[Sample]:
    rng = random.Random(seed * 7919 + epoch)
    planning = list(groups.get("planning", []))
    n = max(len(planning), 1)
    order = list(planning)
    for name in ("long_horizon", "referring"):  # as many as planning lines, drawn anew each epoch
        group = list(groups.get(name, []))
        order += rng.sample(group, min(len(group), n))
    rng.shuffle(order)
    return order


def lr_at(step: int, total: int, base: float, warmup: int) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    frac = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))


# ---------------------------------------------------------------------------------------------
# validation


@torch.no_grad()
def greedy_text(ctx: Ctx, sample: Sample, root: Path, max_new_tokens: int = 40) -> str:
    """The plan the model writes for the sample's prompt (greedy, KV cache), special tokens kept."""
    from .losses import image_embeds

    user = sample.turns[0][0]
    s = Sample(sample.dataset, sample.id, sample.images, [(user, "")], [])
    batch = make_batch(ctx, [s], root, None, random.Random(0))
    enc = encode(s, ctx.tok, ctx.template, ctx.n_img)
    # drop the (empty) answer's suffix tokens: generation starts right after the prompt
    p_len = len(enc.ids) - len(ctx.tok.encode(ctx.template.suffix, add_special_tokens=False).ids)
    ids = batch.input_ids[:, :p_len]
    batch.input_ids, batch.attention_mask = ids, torch.ones_like(ids)
    embeds = image_embeds(ctx.model, batch, ctx.ctx_id)
    lm = ctx.model.language_model
    out = lm(inputs_embeds=embeds, use_cache=True)
    past, new = out.past_key_values, []
    nxt = int(out.logits[0, -1].argmax())
    for _ in range(max_new_tokens):
        if nxt in ctx.stop_ids:
            break
        new.append(nxt)
        e = ctx.model.embed_tokens(torch.tensor([[nxt]]))
        out = lm(inputs_embeds=e, past_key_values=past, use_cache=True)
        past = out.past_key_values
        nxt = int(out.logits[0, -1].argmax())
    return ctx.tok.decode(new, skip_special_tokens=False).strip()


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """IoU of two boolean masks; 1.0 when both are empty (nothing to find, nothing found)."""
    union = np.logical_or(pred, gt).sum()
    return 1.0 if union == 0 else float(np.logical_and(pred, gt).sum() / union)


@torch.no_grad()
def validate(ctx: Ctx, samples: list[Sample], root: Path) -> dict:
    ctx.model.eval()
    act = obj = 0
    ious, ious_vis = [], []
    for s in samples:
        text = greedy_text(ctx, s, root)
        try:
            p = parse_plan(text)
            a_ok = p.action == s.plan["action"]
            o_ok = p.object_phrase == s.plan["object_phrase"] and p.location_phrase == s.plan["location_phrase"]
        except PlanParseError:
            a_ok = o_ok = False
        act += a_ok
        obj += o_ok
        if s.masks:
            batch = make_batch(ctx, [s], root, None, random.Random(0))
            out = forward(ctx.model, batch, ctx_id=ctx.ctx_id, seg_id=ctx.seg_id, keep=True)
            best = out.iou_pred.argmax(-1)  # [P,V]
            P, V = best.shape
            pred = out.mask_logits[torch.arange(P)[:, None], torch.arange(V)[None, :], best] > 0
            gt = batch.gt > 0.5
            for p_ in range(P):
                for v in range(V):
                    iou = mask_iou(pred[p_, v].numpy(), gt[p_, v].numpy())
                    ious.append(iou)
                    if gt[p_, v].any():
                        ious_vis.append(iou)
    ctx.model.train()
    n = max(1, len(samples))
    return {"act_acc": act / n, "obj_acc": obj / n, "grd_iou": float(np.mean(ious)) if ious else float("nan"),
            "grd_iou_visible": float(np.mean(ious_vis)) if ious_vis else float("nan"), "n": len(samples),
            "n_masks": len(ious)}


def val_subset(samples: list[Sample], n: int) -> list[Sample]:
    if n <= 0 or n >= len(samples):
        return samples
    idx = np.linspace(0, len(samples) - 1, n).round().astype(int)
    return [samples[i] for i in sorted(set(idx.tolist()))]


# ---------------------------------------------------------------------------------------------
# setup, state


def build_ctx(model, tok, cfg: dict) -> Ctx:
    template = chat_template(cfg["template"])
    stop_ids = [tok.token_to_id(w) for w in template.stop_words]
    return Ctx(model=model, tok=tok, cfg=cfg, template=template, seg_id=tok.token_to_id(SEG_TOKEN),
               ctx_id=tok.token_to_id(IMG_CONTEXT), pad_id=tok.token_to_id("<|endoftext|>"),
               stop_ids=stop_ids, frames_vit={}, frames_sam={})


def save_state(work: Path, ctx: Ctx, opt, step: int, epoch: int, pos: int, args: argparse.Namespace) -> None:
    tmp = work / (STATE + ".tmp")
    torch.save({"model": ctx.model.state_dict(), "optimizer": opt.state_dict(), "step": step, "epoch": epoch,
                "pos": pos, "config": ctx.cfg, "args": vars(args)}, tmp)
    tmp.replace(work / STATE)


def log_line(work: Path, obj: dict) -> None:
    with open(work / LOG, "a", encoding="utf-8") as f:
        f.write(json.dumps(obj) + "\n")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="Train a Gondola planner from scratch (gondola-nano).")
    ap.add_argument("--data", type=Path, required=True, help="training dataset folder (gondola-rt data build)")
    ap.add_argument("--val-data", type=Path, required=True, help="validation dataset folder (held-out seeds)")
    ap.add_argument("--out", type=Path, required=True, help="work folder: checkpoint/, train_state.pt, log.jsonl")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--weight-decay", type=float, default=0.01)
    ap.add_argument("--warmup", type=int, default=30, help="linear warm-up steps, then cosine to lr/10")
    ap.add_argument("--mask-views", type=int, default=2,
                    help="views per sample whose masks are supervised, drawn per batch (0: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--max-minutes", type=float, default=0.0,
                    help="stop (checkpoint written, validated) after this much training time (0: no limit)")
    ap.add_argument("--max-steps", type=int, default=0, help="stop after this many optimizer steps (0: no limit)")
    ap.add_argument("--val-max", type=int, default=48, help="validation samples (spread over the set; 0: all)")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--save-every", type=int, default=50, help="train_state.pt every N steps")
    ap.add_argument("--resume", action="store_true", help="continue from WORK_DIR/train_state.pt")
    ap.add_argument("--bpe-vocab", type=int, default=nano.BPE_VOCAB)
    ap.add_argument("--tiny", action="store_true", help="a much smaller model (tests)")
    ap.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


TINY = dict(llm=dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, num_key_value_heads=1,
                     intermediate_size=64),
            vision=dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64),
            sam2=dict(d_model=32))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    work: Path = args.out
    work.mkdir(parents=True, exist_ok=True)
    state_file = work / STATE
    if args.resume and not state_file.is_file():
        print(f"error: --resume: {state_file} not found (start without --resume)", file=sys.stderr)
        return 2
    if not args.resume and state_file.exists():
        print(f"error: {state_file} exists; pass --resume to continue it, or choose another --out", file=sys.stderr)
        return 2

    t_load = time.perf_counter()
    groups = load_samples(args.data)
    val_groups = load_samples(args.val_data, ("planning",))
    from tokenizers import Tokenizer

    tok_file = work / TOKENIZER
    if args.resume:
        tok = Tokenizer.from_file(str(tok_file))
        state = torch.load(state_file, map_location="cpu", weights_only=False)
        cfg = state["config"]
    else:
        tok = nano.build_tokenizer(corpus(groups), args.bpe_vocab)
        tok.save(str(tok_file))
        bos, eos = nano.special_ids(tok)
        cfg = nano.nano_config_dict(tok.get_vocab_size(), bos, eos, **(TINY if args.tiny else {}))
        state = None
    model = nano.init_model(cfg, args.seed)
    ctx = build_ctx(model, tok, cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay, betas=(0.9, 0.95))
    step, epoch, pos = 0, 0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        if cfg["tie_word_embeddings"]:
            model.language_model.tie_weights()
        opt.load_state_dict(state["optimizer"])
        step, epoch, pos = state["step"], state["epoch"], state["pos"]
        print(f"resumed from {state_file}: step {step}, epoch {epoch}, position {pos}")
    counts = {k: len(v) for k, v in groups.items()}
    steps_per_epoch = math.ceil(len(epoch_order(groups, args.seed, 0)) / args.batch_size)
    total = steps_per_epoch * args.epochs
    val = val_subset(val_groups["planning"], args.val_max)
    print(f"data: {counts} (train), {len(val)} validation lines; {sum(nano.parameter_count(model).values()):,} "
          f"parameters; {steps_per_epoch} steps/epoch x {args.epochs} epochs; loaded in "
          f"{time.perf_counter() - t_load:.1f} s", flush=True)

    from tqdm import tqdm

    t0 = time.perf_counter()
    seen = 0
    stopped = False
    last_val: dict = {}
    while epoch < args.epochs and not stopped:
        order = epoch_order(groups, args.seed, epoch)
        bar = tqdm(total=steps_per_epoch, initial=pos // args.batch_size, desc=f"epoch {epoch + 1}/{args.epochs}",
                   disable=args.no_progress, dynamic_ncols=True, file=sys.stdout)
        while pos < len(order):
            samples = order[pos:pos + args.batch_size]
            rng = random.Random(args.seed * 1_000_003 + step)
            batch = make_batch(ctx, samples, args.data, args.mask_views or None, rng)
            lr = lr_at(step, total, args.lr, args.warmup)
            for g in opt.param_groups:
                g["lr"] = lr
            out = forward(model, batch, ctx_id=ctx.ctx_id, seg_id=ctx.seg_id)
            opt.zero_grad(set_to_none=True)
            out.loss.backward()
            gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0))
            opt.step()
            step += 1
            pos += len(samples)
            seen += len(samples)
            el = time.perf_counter() - t0
            bar.update(1)
            bar.set_postfix(loss=f"{out.parts['loss']:.3f}", plan=f"{out.parts['plan']:.3f}",
                            dice=f"{out.parts.get('dice', float('nan')):.3f}", sps=f"{seen / el:.2f}")
            if step % args.log_every == 0:
                log_line(work, {"step": step, "epoch": epoch, "lr": lr, "grad_norm": gnorm,
                                "samples_per_s": seen / el, **out.parts})
            if step % args.save_every == 0:
                save_state(work, ctx, opt, step, epoch, pos, args)
            if (args.max_minutes and el > args.max_minutes * 60) or (args.max_steps and step >= args.max_steps):
                stopped = True
                break
        bar.close()
        if not stopped:
            epoch, pos = epoch + 1, 0
        save_state(work, ctx, opt, step, epoch, pos, args)
        nano.write_checkpoint(model, cfg, tok, work / CKPT, extra={"step": step, "epoch": epoch, "seed": args.seed})
        tv = time.perf_counter()
        last_val = validate(ctx, val, args.val_data)
        last_val.update(step=step, epoch=epoch, val_s=time.perf_counter() - tv)
        log_line(work, {"validation": last_val})
        print(f"validation after step {step}: act {last_val['act_acc']:.3f} obj {last_val['obj_acc']:.3f} "
              f"grd IoU {last_val['grd_iou']:.3f} (visible {last_val['grd_iou_visible']:.3f}) on {last_val['n']} "
              f"held-out lines ({last_val['val_s']:.0f} s)", flush=True)
        t0 += time.perf_counter() - tv  # validation time is not training time
    summary = {"step": step, "epoch": epoch, "train_s": time.perf_counter() - t0, "validation": last_val,
               "checkpoint": str(work / CKPT)}
    (work / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"checkpoint: {work / CKPT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
