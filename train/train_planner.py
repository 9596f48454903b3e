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
import os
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
from gondola_rt.loop.plan_text import PlanParseError, parse_plan
from gondola_rt.planner.prompt import IMG_CONTEXT

from . import nano
from .data import Frames, Sample, collate, corpus, encode, load_samples, word_vocabulary
from .losses import PhraseHead, forward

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
    device: torch.device = torch.device("cpu")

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
                   mask_views=mask_views, rng=rng).to(ctx.device)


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
        e = ctx.model.embed_tokens(torch.tensor([[nxt]], device=ctx.device))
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
    prompts, phrases = [], []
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
            if out.prompts is not None:
                prompts.append(out.prompts)
                phrases += batch.seg_phrases
            best = out.iou_pred.argmax(-1)  # [P,V]
            P, V = best.shape
            pred = out.mask_logits[torch.arange(P)[:, None], torch.arange(V)[None, :], best] > 0
            gt = batch.gt > 0.5
            for p_ in range(P):
                for v in range(V):
                    iou = mask_iou(pred[p_, v].cpu().numpy(), gt[p_, v].cpu().numpy())
                    ious.append(iou)
                    if gt[p_, v].any():
                        ious_vis.append(iou)
    ctx.model.train()
    n = max(1, len(samples))
    return {"act_acc": act / n, "obj_acc": obj / n, "grd_iou": float(np.mean(ious)) if ious else float("nan"),
            "grd_iou_visible": float(np.mean(ious_vis)) if ious_vis else float("nan"), "n": len(samples),
            "n_masks": len(ious), "prompt_cos": prompt_cosine(torch.cat(prompts) if prompts else None, phrases)}


def prompt_cosine(prompts: torch.Tensor | None, phrases: list[str]) -> float:
    """Mean cosine between the SAM2 prompts of [SEG]s whose phrases differ: near 1 means the prompt
    does not say which object to segment (the decoder can then only find "an object")."""
    if prompts is None or len(set(phrases)) < 2:
        return float("nan")
    x = torch.nn.functional.normalize(prompts.float(), dim=-1)
    cos = x @ x.T
    differ = torch.tensor([[a != b for b in phrases] for a in phrases])
    return float(cos[differ].mean())


def val_subset(samples: list[Sample], n: int) -> list[Sample]:
    if n <= 0 or n >= len(samples):
        return samples
    idx = np.linspace(0, len(samples) - 1, n).round().astype(int)
    return [samples[i] for i in sorted(set(idx.tolist()))]


# ---------------------------------------------------------------------------------------------
# setup, state


def build_ctx(model, tok, cfg: dict, device: str | torch.device = "cpu") -> Ctx:
    template = chat_template(cfg["template"])
    stop_ids = [tok.token_to_id(w) for w in template.stop_words]
    pad = tok.token_to_id("<|endoftext|>")
    return Ctx(model=model, tok=tok, cfg=cfg, template=template, seg_id=tok.token_to_id(SEG_TOKEN),
               ctx_id=tok.token_to_id(IMG_CONTEXT), pad_id=stop_ids[0] if pad is None else pad,
               stop_ids=stop_ids, frames_vit={}, frames_sam={}, device=torch.device(device))


def write_export_checkpoint(ctx: Ctx, work: Path, args: argparse.Namespace, extra: dict) -> Path:
    """WORK/checkpoint in the export layout; LoRA adapters are folded into a copy of the model."""
    model = ctx.model
    if args.mode == "lora":
        import copy

        from .lora import merge_lora

        model = copy.deepcopy(model).cpu()
        merge_lora(model)
    return nano.write_checkpoint(model, ctx.cfg, ctx.tok, work / CKPT, extra=extra)


def save_state(work: Path, ctx: Ctx, opt, step: int, epoch: int, pos: int, args: argparse.Namespace,
               head=None) -> None:
    tmp = work / (STATE + ".tmp")
    torch.save({"model": ctx.model.state_dict(), "optimizer": opt.state_dict(), "step": step, "epoch": epoch,
                "pos": pos, "config": ctx.cfg, "args": vars(args),
                **({"phrase_head": {"words": head.words, "weights": head.state_dict()}} if head is not None else {})},
               tmp)
    tmp.replace(work / STATE)


def all_reduce_grads(params: list[torch.Tensor], world: int) -> None:
    """Average the gradients over the processes (a parameter one process left unused counts zero there)."""
    import torch.distributed as dist

    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        dist.all_reduce(p.grad)
        p.grad /= world


def agree(flag: bool, world: int, device: torch.device) -> bool:
    """Rank 0's decision on every rank (a wall-time stop must be the same everywhere)."""
    if world == 1:
        return bool(flag)
    import torch.distributed as dist

    t = torch.tensor([1 if flag else 0], device=device)
    dist.broadcast(t, 0)
    return bool(t.item())


def log_line(work: Path, obj: dict) -> None:
    with open(work / LOG, "a", encoding="utf-8") as f:
        f.write(json.dumps(obj) + "\n")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="Train a Gondola planner: from scratch (gondola-nano) or the paper's "
                                             "LoRA fine-tuning of a checkpoint.")
    ap.add_argument("--mode", choices=("scratch", "full", "lora"), default="scratch",
                    help="scratch: every weight from random init (gondola-nano); full: every weight from "
                         "--init-checkpoint (a second stage); lora: fine-tune --init-checkpoint with frozen encoders "
                         "and LoRA on the LLM (the paper's recipe)")
    ap.add_argument("--init-checkpoint", type=Path, default=None,
                    help="full, lora: the checkpoint to start from (Sa2VA layout; its tokenizer is kept)")
    ap.add_argument("--mask-weight", type=float, default=1.0,
                    help="weight of the mask losses (BCE and Dice) against the plan's cross-entropy")
    ap.add_argument("--phrase-weight", type=float, default=None,
                    help="weight of the auxiliary phrase loss on the [SEG] prompts (train/losses.py: PhraseHead; "
                         "training only, not exported); default 1 for scratch and full, 0 for lora")
    ap.add_argument("--lora-rank", type=int, default=128)
    ap.add_argument("--grad-accum", type=int, default=1, help="micro-batches per optimizer step")
    ap.add_argument("--device", default="cpu", help="torch device: cpu or cuda (torchrun: one GPU per process)")
    ap.add_argument("--data", type=Path, required=True, help="training dataset folder (gondola-rt data build)")
    ap.add_argument("--val-data", type=Path, required=True, help="validation dataset folder (held-out seeds)")
    ap.add_argument("--out", type=Path, required=True, help="work folder: checkpoint/, train_state.pt, log.jsonl")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=None, help="default: 1e-3 (scratch), 2e-5 (lora)")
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
    ap.add_argument("--sam2-size", type=int, default=None,
                    help=f"scratch: SAM2's input size in px (default {nano.SAM2['image_size']}, 128 with --tiny; mask "
                         "logits are a quarter of it)")
    ap.add_argument("--tiny", action="store_true", help="a much smaller model (tests)")
    ap.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


TINY = dict(llm=dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, num_key_value_heads=1,
                     intermediate_size=64),
            vision=dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64),
            sam2=dict(d_model=32, **nano.sam2_at(128)))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.lr is None:
        args.lr = {"scratch": 1e-3, "full": 3e-4, "lora": 2e-5}[args.mode]
    if args.phrase_weight is None:
        args.phrase_weight = 0.0 if args.mode == "lora" else 1.0
    if args.mode != "scratch" and args.init_checkpoint is None:
        print(f"error: --mode {args.mode} needs --init-checkpoint DIR (the Sa2VA-layout checkpoint to start from)",
              file=sys.stderr)
        return 2
    if args.grad_accum < 1:
        print(f"error: --grad-accum must be >= 1, got {args.grad_accum}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
    device = torch.device(args.device)
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if world > 1:
        import torch.distributed as dist

        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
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
    state = torch.load(state_file, map_location="cpu", weights_only=False) if args.resume else None
    if args.mode != "scratch":
        from export.gondola.checkpoint import load_checkpoint

        loaded = load_checkpoint(args.init_checkpoint)
        model, tok = loaded.model.train(), loaded.tokenizer
        cfg = json.loads((args.init_checkpoint / "config.json").read_text(encoding="utf-8"))
        torch.manual_seed(args.seed)
        if args.mode == "lora":
            from .lora import add_lora, freeze_for_lora

            add_lora(model.language_model, args.lora_rank)
            freeze_for_lora(model)
        else:  # the loader hands out an inference model: every weight trains again
            model.requires_grad_(True)
            if cfg.get("tie_word_embeddings"):
                model.language_model.tie_weights()
        if rank == 0 and not args.resume:
            tok.save(str(tok_file))
    else:
        if args.resume:
            tok = Tokenizer.from_file(str(tok_file))
            cfg = state["config"]
        else:
            tok = nano.build_tokenizer(corpus(groups), args.bpe_vocab)
            if rank == 0:
                tok.save(str(tok_file))
            bos, eos = nano.special_ids(tok)
            sizes = dict(TINY if args.tiny else {})
            if args.sam2_size:
                sizes["sam2"] = {**sizes.get("sam2", {}), **nano.sam2_at(args.sam2_size)}
            cfg = nano.nano_config_dict(tok.get_vocab_size(), bos, eos, **sizes)
        model = nano.init_model(cfg, args.seed)
    head = None
    if args.phrase_weight > 0:
        torch.manual_seed(args.seed + 1)
        head = PhraseHead(model.text_hidden_fcs[2].out_features, word_vocabulary(groups)).to(device)
    model.to(device)
    ctx = build_ctx(model, tok, cfg, device)
    params = [p for p in model.parameters() if p.requires_grad] + (list(head.parameters()) if head else [])
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay, betas=(0.9, 0.95))
    step, epoch, pos = 0, 0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        if cfg.get("tie_word_embeddings") and args.mode != "lora":
            model.language_model.tie_weights()
        if head is not None:
            if "phrase_head" not in state or state["phrase_head"]["words"] != head.words:
                print(f"error: {state_file} was saved without this phrase head (its --phrase-weight or training "
                      "data differ); resume with the run's own options", file=sys.stderr)
                return 2
            head.load_state_dict(state["phrase_head"]["weights"])
        opt.load_state_dict(state["optimizer"])
        step, epoch, pos = state["step"], state["epoch"], state["pos"]
        if rank == 0:
            print(f"resumed from {state_file}: step {step}, epoch {epoch}, position {pos}")
    counts = {k: len(v) for k, v in groups.items()}
    micro = args.batch_size * world  # samples of one micro-step over all processes
    steps_per_epoch = math.ceil(len(epoch_order(groups, args.seed, 0)) / (micro * args.grad_accum))
    total = steps_per_epoch * args.epochs
    val = val_subset(val_groups["planning"], args.val_max)
    say = print if rank == 0 else (lambda *a, **k: None)
    say(f"data: {counts} (train), {len(val)} validation lines; {sum(nano.parameter_count(model).values()):,} "
          f"parameters; {steps_per_epoch} steps/epoch x {args.epochs} epochs; loaded in "
          f"{time.perf_counter() - t_load:.1f} s", flush=True)

    from tqdm import tqdm

    t0 = time.perf_counter()
    seen = 0
    stopped = False
    last_val: dict = {}
    while epoch < args.epochs and not stopped:
        order = epoch_order(groups, args.seed, epoch)
        bar = tqdm(total=steps_per_epoch, initial=pos // (micro * args.grad_accum), desc=f"epoch {epoch + 1}/{args.epochs}",
                   disable=args.no_progress or rank != 0, dynamic_ncols=True, file=sys.stdout)
        while pos < len(order):
            lr = lr_at(step, total, args.lr, args.warmup)
            for g in opt.param_groups:
                g["lr"] = lr
            opt.zero_grad(set_to_none=True)
            for k in range(args.grad_accum):
                if pos >= len(order):
                    break
                samples = order[pos:pos + micro]
                pos += len(samples)
                seen += len(samples)
                rng = random.Random(args.seed * 1_000_003 + step * args.grad_accum + k)
                mine = samples[rank::world] or samples[:1]  # a short last batch: a rank repeats one sample
                batch = make_batch(ctx, mine, args.data, args.mask_views or None, rng)
                out = forward(model, batch, ctx_id=ctx.ctx_id, seg_id=ctx.seg_id, w_bce=args.mask_weight,
                              w_dice=args.mask_weight, phrase_head=head, w_phrase=args.phrase_weight)
                (out.loss / args.grad_accum if args.grad_accum > 1 else out.loss).backward()
            if world > 1:
                all_reduce_grads(params, world)
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, 1.0))
            opt.step()
            step += 1
            el = time.perf_counter() - t0
            bar.update(1)
            bar.set_postfix(loss=f"{out.parts['loss']:.3f}", plan=f"{out.parts['plan']:.3f}",
                            dice=f"{out.parts.get('dice', float('nan')):.3f}",
                            phrase=f"{out.parts.get('phrase', float('nan')):.3f}", sps=f"{seen / el:.2f}")
            if step % args.log_every == 0 and rank == 0:
                log_line(work, {"step": step, "epoch": epoch, "lr": lr, "grad_norm": gnorm,
                                "samples_per_s": seen / el, **out.parts})
            if step % args.save_every == 0 and rank == 0:
                save_state(work, ctx, opt, step, epoch, pos, args, head)
            if agree((args.max_minutes and el > args.max_minutes * 60) or (args.max_steps and step >= args.max_steps), world, device):
                stopped = True
                break
        bar.close()
        if not stopped:
            epoch, pos = epoch + 1, 0
        tv = time.perf_counter()
        if rank == 0:
            save_state(work, ctx, opt, step, epoch, pos, args, head)
            write_export_checkpoint(ctx, work, args, {"step": step, "epoch": epoch, "seed": args.seed, "mode": args.mode})
            last_val = validate(ctx, val, args.val_data)
            last_val.update(step=step, epoch=epoch, val_s=time.perf_counter() - tv)
            log_line(work, {"validation": last_val})
            print(f"validation after step {step}: act {last_val['act_acc']:.3f} obj {last_val['obj_acc']:.3f} "
                  f"grd IoU {last_val['grd_iou']:.3f} (visible {last_val['grd_iou_visible']:.3f}), [SEG] prompt cosine "
                  f"across phrases {last_val['prompt_cos']:.3f} on {last_val['n']} "
                  f"held-out lines ({last_val['val_s']:.0f} s)", flush=True)
        if world > 1:
            import torch.distributed as dist

            dist.barrier()
        t0 += time.perf_counter() - tv  # validation time is not training time
    if rank == 0:
        summary = {"step": step, "epoch": epoch, "train_s": time.perf_counter() - t0, "validation": last_val,
                   "checkpoint": str(work / CKPT), "mode": args.mode, "world_size": world}
        (work / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(f"checkpoint: {work / CKPT}")
    if world > 1:
        import torch.distributed as dist

        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
