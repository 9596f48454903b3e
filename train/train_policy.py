"""Train the 3D-LOTUS++ motion policy (`MotionPlannerPTV3CA`, export/lotus/) on the stand-in's demonstrations.

    python -m train.policy_data DATA --out CACHE.npz                      # fuse the keysteps once
    python train/train_policy.py --train CACHE.npz --val VAL.npz --out DIR [--preset nano|tiny]
        [--epochs N] [--max-minutes M] [--resume] [--seed S] [--threads 1]

The network is the layout the project exports (PTv3 encoder-decoder with a cross-attention block
after every self-attention block, five key poses per call, the original's heads) in a small config
(`--preset nano`: widths 32..128, about 2 M parameters) that trains on a 2-core CPU.

**Text.** The runtime feeds the graph the stored token embeddings of the action name
(`policy_text_embeds.npy`), and nothing else of the instruction: object and location come in
through the point labels (2, 3). Without CLIP weights, each action gets `--text-tokens` learned
token embeddings of width `txt_ft_size`, trained with the network (`LearnedText`); the export
stores them as the bundle's text embeddings, so the graph and runtime are unchanged.

**Losses** (3D-LOTUS++'s `heatmap_disc` / `euler_disc` heads): per step and axis, cross-entropy of
the flattened (point, bin) position logits against the plain heatmap target (every candidate
`coord[n, c] + (b - B)·bin` within one bin of the target, uniform); cross-entropy of the 72 Euler
bins per axis; BCE of the open and stop logits. Steps after the primitive's last pose are masked.

**Augmentation** (`--rot-deg`): a random rotation about z of the centred cloud and its targets (the
Euler z target moves by the same angle, drawn in steps of the Euler resolution so the target stays on a
bin). A translation is a no-op for this network: the input is centred (`xyz - centroid`) and
the decoding adds the centroid back; only `z - table` would change, and the table is fixed.

**Input frame** (`--frame`): `base` trains on the cloud in the base's axes (3D-LOTUS++'s);
`bearing` turns every sample, inputs and targets, so that its object lies straight ahead of the
base (`gondola_rt.policy.lotus.bearing_turn_deg`, the runtime's own turn), before the random
rotation. The choice is stored in the config and the bundle's manifest, and the runtime turns the
same way.

Every step draws the four serialisation orders per stage as the original's randperms do. One cloud
per forward (the graph's contract), `--accum` clouds per optimizer step. Validation after every
epoch decodes with the runtime's decoding: first-pose position error, rotation error (geodesic,
degrees), gripper-state and stop accuracy over the valid steps. `DIR` gets `last.pt` (resumable),
`log.jsonl`, and `export/` (`model.pt` + `config.yaml` + `policy_text.npz`, the best epoch by
validation position error) for `export/lotus/export_policy.py --policy DIR/export/model.pt
--policy-config DIR/export/config.yaml --text DIR/export/policy_text.npz`.
"""

from __future__ import annotations

import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parent.parent
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import random  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402
from torch.nn import functional as F  # noqa: E402

from export.lotus.config import ActionConfig, LotusConfig, PTv3Config  # noqa: E402
from export.lotus.model import MotionPlannerPTV3CA, index_names  # noqa: E402
from gondola_rt.policy.lotus import FRAMES, frame_turn_deg, turn_feat, turn_poses_back  # noqa: E402

PRESETS = ("nano", "tiny")


def preset_config(name: str, frame: str = "base") -> LotusConfig:
    cfg = _preset(name)
    return dataclasses.replace(cfg, action=dataclasses.replace(cfg.action, frame=frame)).validate()


def _preset(name: str) -> LotusConfig:
    if name == "nano":
        p = PTv3Config(enc_channels=(32, 48, 64, 96, 128), enc_num_head=(2, 2, 4, 4, 8),
                       enc_patch_size=(128, 128, 128, 128, 128), dec_channels=(64, 48, 64, 96),
                       dec_num_head=(4, 2, 4, 4), dec_patch_size=(128, 128, 128, 128), ctx_channels=64,
                       attn_drop=0.0, proj_drop=0.0)
        a = ActionConfig(context_channels=64, pc_label_channels=16, traj_embed_size=16, txt_ft_size=64, dropout=0.1)
        return LotusConfig(p, a).validate()
    if name == "tiny":  # the test's: seconds per step
        from export.lotus.tiny import preset_config as tiny_preset

        return tiny_preset("tiny")
    raise ValueError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")


class LearnedText(nn.Module):
    """`tokens` learned token embeddings (width `dim`) per action: the graph's `txt_embeds`."""

    def __init__(self, actions: tuple[str, ...], tokens: int, dim: int, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.actions = tuple(actions)
        self.embeds = nn.Parameter(torch.randn(len(actions), tokens, dim, generator=g))

    def forward(self, action_id: int) -> torch.Tensor:
        return self.embeds[action_id]

    def save(self, path: Path) -> None:
        e = self.embeds.detach().float().numpy()
        n, t, _ = e.shape
        np.savez(path, embeds=e.reshape(n * t, -1).astype(np.float32), actions=np.asarray(self.actions),
                 offset=np.arange(n, dtype=np.int64) * t, length=np.full(n, t, np.int64))


# ---------------------------------------------------------------------------------------------
# targets and augmentation


def quat_to_euler_xyz_deg(q: np.ndarray) -> np.ndarray:
    """xyzw (..., 4) -> extrinsic x-y-z Euler degrees (R = Rz Ry Rx), the inverse of the runtime's
    `euler_xyz_to_quat`."""
    x, y, z, w = (q[..., i].astype(np.float64) for i in range(4))
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + z * w)
    r20 = 2 * (x * z - y * w)
    r21 = 2 * (y * z + x * w)
    r22 = 1 - 2 * (x * x + y * y)
    ey = np.arcsin(np.clip(-r20, -1, 1))
    return np.degrees(np.stack([np.arctan2(r21, r22), ey, np.arctan2(r10, r00)], axis=-1))


def euler_bins(euler_deg: np.ndarray, resolution: int) -> np.ndarray:
    n = 360 // resolution
    return np.round((euler_deg + 180.0) / resolution).astype(np.int64) % n


def augment(feat: np.ndarray, pose: np.ndarray, centroid: np.ndarray, rot_deg: float, resolution: int,
            rng: np.random.Generator, turn: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(feat', target xyz relative to the centroid (T,3), Euler degrees (T,3)) turned about z by
    `turn` (the input frame's turn, degrees) plus a random rotation within ±`rot_deg`."""
    rel = pose[:, :3].astype(np.float64) - centroid.astype(np.float64)
    euler = quat_to_euler_xyz_deg(pose[:, 3:7])
    steps = int(rot_deg // resolution) if rot_deg > 0 else 0
    theta = float(turn) + (float(rng.integers(-steps, steps + 1) * resolution) if steps else 0.0)
    if theta == 0.0:
        return feat, rel.astype(np.float32), euler
    c, s = math.cos(math.radians(theta)), math.sin(math.radians(theta))
    f = turn_feat(feat, theta)
    rel[:, :2] = rel[:, :2] @ np.array([[c, -s], [s, c]]).T
    euler = euler.copy()
    euler[:, 2] = (euler[:, 2] + theta + 180.0) % 360.0 - 180.0
    return f, rel.astype(np.float32), euler


def indices_for(coord: np.ndarray, cfg: LotusConfig, orders) -> dict:
    from gondola_rt import _core

    idx = _core.ptv3_indices(np.ascontiguousarray(coord, np.float32), list(orders), list(cfg.ptv3.enc_patch_size),
                             grid_size=cfg.action.voxel_size, stem_kernel=5, kernel=3, dense_conv=True)
    return {k: torch.as_tensor(np.asarray(idx[k])) for k in index_names(cfg.ptv3.num_stages)}


HEATMAPS = ("plain", "dist", "grounded")


def position_target(coord: torch.Tensor, rel: torch.Tensor, num_bins: int, cfg: LotusConfig, heatmap: str = "plain",
                    label: torch.Tensor | None = None) -> torch.Tensor:
    """The (T, 3, N·2B) distribution the position logits are trained towards, per step and axis.
    Candidates are `coord[n, c] + (b - B)·bin` within one bin of the target `rel` (T, 3). `plain`:
    uniform over them; `dist`: by 1/distance; `grounded`: uniform over the candidates on object and
    target points (labels 2, 3) where any is in the window, else plain. Near a large surface (a drawer
    front, a cabinet side) the plain window holds thousands of obstacle candidates at the target's
    height, so the target there says little about where on the object the pose belongs. No candidate
    in the window: the nearest one."""
    if heatmap not in HEATMAPS:
        raise ValueError(f"heatmap: expected one of {HEATMAPS}, got {heatmap!r}")
    a = cfg.action
    t, n = rel.shape[0], coord.shape[0]
    shift = (torch.arange(num_bins, dtype=torch.float32) - a.pos_bins) * a.pos_bin_size  # (2B,)
    cands = coord.t()[:, :, None] + shift  # (3, N, 2B)
    dist = (rel[:, :, None, None] - cands[None]).abs()  # (T, 3, N, 2B)
    near = dist <= a.pos_bin_size
    if heatmap == "grounded":
        if label is None:
            raise ValueError("heatmap 'grounded' needs the point labels")
        grounded = near & ((label == 2) | (label == 3))[None, None, :, None]
        near = torch.where(grounded.flatten(2).any(-1)[..., None, None], grounded, near)
    if heatmap == "dist":  # the closest candidates dominate
        target = (near.float() / dist.clamp(min=1e-4)).reshape(t, 3, -1)
    else:
        target = near.float().reshape(t, 3, -1)
    empty = target.sum(-1) == 0
    if empty.any():
        nearest = dist.reshape(t, 3, -1).argmin(-1)
        target = torch.where(empty[..., None], F.one_hot(nearest, n * num_bins).float(), target)
    return target / target.sum(-1, keepdim=True)


def losses(outputs, coord: torch.Tensor, rel: torch.Tensor, ebins: torch.Tensor, pose: torch.Tensor,
           valid: torch.Tensor, cfg: LotusConfig, heatmap: str = "plain",
           label: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    pos, rot, open_l, stop_l = outputs
    t, _, _, nb = pos.shape
    v = valid.float()
    nv = v.sum().clamp(min=1)
    target = position_target(coord, rel, nb, cfg, heatmap, label)
    logp = F.log_softmax(pos.reshape(t, 3, -1), dim=-1)
    pos_loss = (-(target * logp).sum(-1).mean(-1) * v).sum() / nv
    rot_ce = F.cross_entropy(rot.permute(0, 2, 1).reshape(t * 3, -1), ebins.reshape(-1), reduction="none").reshape(t, 3)
    rot_loss = (rot_ce.mean(-1) * v).sum() / nv
    open_loss = (F.binary_cross_entropy_with_logits(open_l, (pose[:, 7] > 0.5).float(), reduction="none") * v).sum() / nv
    stop_loss = (F.binary_cross_entropy_with_logits(stop_l, (pose[:, 8] > 0.5).float(), reduction="none") * v).sum() / nv
    total = pos_loss + rot_loss + open_loss + stop_loss
    return {"loss": total, "pos": pos_loss, "rot": rot_loss, "open": open_loss, "stop": stop_loss}


def step_sample(model: MotionPlannerPTV3CA, text: LearnedText, cache, i: int, rng: np.random.Generator,
                rot_deg: float, orders=None, heatmap: str = "plain"):
    """Forward and losses of cache sample i, in the config's input frame (augmented with `rng` when
    rot_deg > 0). Also returns the frame's turn (degrees) and the network's input coordinates."""
    cfg = model.config
    feat, label, aid, pose, valid, centroid, _ = cache.sample(i)
    turn = frame_turn_deg(cfg.action.frame, feat, label, centroid)
    feat2, rel, euler = augment(feat, pose, centroid, rot_deg, cfg.action.euler_resolution, rng, turn)
    if orders is None:
        orders = rng.integers(0, 4, cfg.ptv3.num_stages).tolist()
    ix = indices_for(feat2[:, :3], cfg, orders)
    feat_t = torch.as_tensor(feat2)
    out = model.forward_dict(feat_t, torch.as_tensor(label), text(aid), ix)
    ls = losses(out, feat_t[:, :3], torch.as_tensor(rel), torch.as_tensor(euler_bins(euler, cfg.action.euler_resolution)),
                torch.as_tensor(pose), torch.as_tensor(valid), cfg, heatmap, torch.as_tensor(label))
    return out, ls, turn, feat2[:, :3]


# ---------------------------------------------------------------------------------------------
# validation


def quat_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(np.sum(a / np.linalg.norm(a, axis=-1, keepdims=True) * b / np.linalg.norm(b, axis=-1, keepdims=True), -1))
    return np.degrees(2 * np.arccos(np.clip(d, 0, 1)))


@torch.no_grad()
def validate(model: MotionPlannerPTV3CA, text: LearnedText, cache, seed: int = 0, heatmap: str = "plain") -> dict:
    from export.lotus.model import decode

    model.eval()
    rng = np.random.default_rng(seed)
    pos_err, pos_err_all, rot_err, rot_err_all, grip_ok, stop_ok, loss = [], [], [], [], [], [], []
    for i in range(len(cache)):
        feat, label, aid, pose, valid, centroid, table = cache.sample(i)
        orders = rng.integers(0, 4, model.num_stages).tolist()
        out, ls, turn, coord = step_sample(model, text, cache, i, rng, 0.0, orders, heatmap)
        loss.append(float(ls["loss"]))
        dec = decode(out, coord, centroid, table, model.config)["poses"]
        if turn:
            turn_poses_back(dec, centroid, turn)
        v = valid.astype(bool)
        e = np.linalg.norm(dec[:, :3] - pose[:, :3], axis=1)
        r = quat_angle_deg(dec[:, 3:7].astype(np.float64), pose[:, 3:7].astype(np.float64))
        pos_err.append(e[0])
        rot_err.append(r[0])
        pos_err_all += e[v].tolist()
        rot_err_all += r[v].tolist()
        grip_ok += ((dec[v, 7] > 0.5) == (pose[v, 7] > 0.5)).tolist()
        stop_ok += ((dec[v, 8] > 0.5) == (pose[v, 8] > 0.5)).tolist()
    model.train()
    return {"n": len(cache), "loss": float(np.mean(loss)), "pos_err_m": float(np.mean(pos_err)),
            "pos_err_median_m": float(np.median(pos_err)), "pos_err_all_m": float(np.mean(pos_err_all)),
            "pos_within_2cm": float(np.mean(np.asarray(pos_err) < 0.02)),
            "rot_err_deg": float(np.mean(rot_err)), "rot_err_median_deg": float(np.median(rot_err)),
            "rot_err_all_deg": float(np.mean(rot_err_all)), "gripper_acc": float(np.mean(grip_ok)),
            "stop_acc": float(np.mean(stop_ok))}


# ---------------------------------------------------------------------------------------------
# checkpoints


def write_export(dir_: Path, model: MotionPlannerPTV3CA, text: LearnedText, meta: dict) -> Path:
    from export.lotus.tiny import write_config_yaml

    dir_.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), dir_ / "model.pt")
    write_config_yaml(model.config, dir_ / "config.yaml")
    text.save(dir_ / "policy_text.npz")
    (dir_ / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return dir_ / "model.pt"


def save_state(path: Path, model, text, opt, step: int, epoch: int, pos: int, best: dict | None, args) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"model": model.state_dict(), "text": text.state_dict(), "optimizer": opt.state_dict(), "step": step,
                "epoch": epoch, "pos": pos, "best": best, "config": model.config.to_dict(),
                "preset": args.preset, "text_tokens": args.text_tokens}, tmp)
    tmp.replace(path)


def lr_at(step: int, total: int, base: float, warmup: int) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    frac = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python train/train_policy.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--train", required=True, type=Path, help="policy cache npz (python -m train.policy_data)")
    p.add_argument("--val", type=Path, default=None, help="validation cache npz")
    p.add_argument("--out", required=True, type=Path, help="work directory")
    p.add_argument("--preset", choices=PRESETS, default="nano")
    p.add_argument("--text-tokens", type=int, default=4, help="learned text tokens per action")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--accum", type=int, default=8, help="clouds per optimizer step")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=0.05)
    p.add_argument("--warmup", type=int, default=30, help="optimizer steps of linear warm-up")
    p.add_argument("--heatmap", choices=HEATMAPS, default="plain",
                   help="position target: uniform over the candidates within one bin (plain), 1/distance (dist), or "
                        "plain over the object and target points' candidates where any is within the bin (grounded)")
    p.add_argument("--init", type=Path, default=None,
                   help="start from an export directory of an earlier run (model.pt + policy_text.npz); the "
                        "optimizer and schedule start afresh")
    p.add_argument("--rot-deg", type=float, default=20.0, help="random z rotation range (± degrees; 0 = off)")
    p.add_argument("--frame", choices=FRAMES, default="base",
                   help="the cloud's input frame: the base's axes (base, 3D-LOTUS++'s) or turned so the action's "
                        "grounded points lie straight ahead of the base (bearing); stored in the config")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--max-minutes", type=float, default=None, help="stop (and checkpoint) after this much training time")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many optimizer steps")
    p.add_argument("--max-samples", type=int, default=None, help="use only the first N training samples")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from train.policy_data import PolicyCache

    torch.set_num_threads(args.threads)
    work = args.out
    work.mkdir(parents=True, exist_ok=True)
    state_file = work / "last.pt"
    state = None
    if args.resume:
        if not state_file.is_file():
            print(f"error: --resume: {state_file} does not exist", file=sys.stderr)
            return 2
        state = torch.load(state_file, map_location="cpu", weights_only=False)
        if state["preset"] != args.preset or state["text_tokens"] != args.text_tokens:
            print(f"error: {state_file} was trained with --preset {state['preset']} --text-tokens "
                  f"{state['text_tokens']}; resume with the same options", file=sys.stderr)
            return 2
    train = PolicyCache(args.train)
    val = PolicyCache(args.val) if args.val else None
    n_train = min(len(train), args.max_samples) if args.max_samples else len(train)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    cfg = preset_config(args.preset, args.frame)
    model = MotionPlannerPTV3CA(cfg)
    text = LearnedText(train.actions, args.text_tokens, cfg.action.txt_ft_size, args.seed)
    params = list(model.parameters()) + list(text.parameters())
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    step, epoch, pos, best = 0, 0, 0, None
    if args.init is not None and state is None:
        model.load_state_dict(torch.load(args.init / "model.pt", map_location="cpu", weights_only=True))
        z = np.load(args.init / "policy_text.npz")
        if tuple(str(a) for a in z["actions"]) != text.actions or z["embeds"].size != text.embeds.numel():
            print(f"error: --init {args.init}: its text table does not fit --text-tokens {args.text_tokens}", file=sys.stderr)
            return 2
        with torch.no_grad():
            text.embeds.copy_(torch.as_tensor(z["embeds"]).reshape(text.embeds.shape))
        print(f"initialised from {args.init}")
    if state is not None:
        model.load_state_dict(state["model"])
        text.load_state_dict(state["text"])
        opt.load_state_dict(state["optimizer"])
        step, epoch, pos, best = state["step"], state["epoch"], state["pos"], state["best"]
        print(f"resumed from {state_file}: step {step}, epoch {epoch}, position {pos}")
    model.train()
    steps_per_epoch = math.ceil(n_train / args.accum)
    total = steps_per_epoch * args.epochs
    nparam = sum(p.numel() for p in model.parameters())
    print(f"data: {n_train} training samples, {len(val) if val else 0} validation; {nparam:,} network + "
          f"{text.embeds.numel():,} text parameters; {steps_per_epoch} steps/epoch x {args.epochs} epochs", flush=True)
    log = (work / "log.jsonl").open("a")
    from tqdm import tqdm

    t0, seen, stopped = time.perf_counter(), 0, False
    ema = None
    while epoch < args.epochs and not stopped:
        order = np.random.default_rng(args.seed * 1000 + epoch).permutation(n_train)
        bar = tqdm(total=steps_per_epoch, initial=pos // args.accum, desc=f"epoch {epoch + 1}/{args.epochs}",
                   disable=args.no_progress, dynamic_ncols=True, file=sys.stdout)
        while pos < n_train:
            lr = lr_at(step, total, args.lr, args.warmup)
            for g in opt.param_groups:
                g["lr"] = lr
            opt.zero_grad(set_to_none=True)
            parts = {k: 0.0 for k in ("loss", "pos", "rot", "open", "stop")}
            k = 0
            while k < args.accum and pos < n_train:
                i = int(order[pos])
                rng = np.random.default_rng([args.seed, epoch, pos])
                ls = step_sample(model, text, train, i, rng, args.rot_deg, heatmap=args.heatmap)[1]
                (ls["loss"] / args.accum).backward()
                for key in parts:
                    parts[key] += ls[key].item()
                pos, k, seen = pos + 1, k + 1, seen + 1
            parts = {key: v / k for key, v in parts.items()}
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, 1.0))
            opt.step()
            step += 1
            el = time.perf_counter() - t0
            ema = parts["loss"] if ema is None else 0.95 * ema + 0.05 * parts["loss"]
            bar.update(1)
            bar.set_postfix(loss=f"{ema:.3f}", pos=f"{parts['pos']:.2f}", rot=f"{parts['rot']:.2f}",
                            sps=f"{seen / el:.2f}")
            log.write(json.dumps({"step": step, "epoch": epoch, "lr": lr, "grad_norm": gnorm,
                                  "samples_per_s": seen / el, **parts}) + "\n")
            log.flush()
            if (args.max_minutes and el > args.max_minutes * 60) or (args.max_steps and step >= args.max_steps):
                stopped = True
                break
        bar.close()
        if not stopped:
            epoch, pos = epoch + 1, 0
        tv = time.perf_counter()
        meta = {"step": step, "epoch": epoch, "pos": pos, "seed": args.seed, "preset": args.preset,
                "heatmap": args.heatmap, "init": str(args.init) if args.init else None,
                "train": str(args.train), "samples": n_train, "samples_per_s": seen / max(1e-9, tv - t0)}
        if val is not None:
            res = validate(model, text, val, args.seed, args.heatmap)
            res.update(step=step, epoch=epoch, val_s=time.perf_counter() - tv)
            log.write(json.dumps({"validation": res}) + "\n")
            log.flush()
            print(f"validation after step {step} (epoch {epoch}): first-pose position error {res['pos_err_m'] * 100:.1f} cm "
                  f"(median {res['pos_err_median_m'] * 100:.1f}, {res['pos_within_2cm']:.0%} within 2 cm), rotation "
                  f"{res['rot_err_deg']:.1f} deg (median {res['rot_err_median_deg']:.1f}), gripper {res['gripper_acc']:.3f}, "
                  f"stop {res['stop_acc']:.3f}, loss {res['loss']:.3f} on {res['n']} samples", flush=True)
            meta["validation"] = res
            if best is None or res["pos_err_m"] < best["pos_err_m"]:
                best = res
                write_export(work / "export", model, text, meta)
        else:
            write_export(work / "export", model, text, meta)
        write_export(work / "final", model, text, meta)
        save_state(state_file, model, text, opt, step, epoch, pos, best, args)
        t0 += time.perf_counter() - tv  # validation time is not training time
    summary = {"step": step, "epoch": epoch, "train_s": time.perf_counter() - t0, "samples_seen_this_run": seen,
               "best_validation": best, "export": str(work / "export" / "model.pt")}
    (work / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"export checkpoint: {work / 'export' / 'model.pt'} (best validation: "
          f"{json.dumps(best) if best else 'none'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
