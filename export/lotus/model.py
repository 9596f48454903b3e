"""3D-LOTUS++'s motion planner (`MotionPlannerPTV3CA`) over precomputed index tensors.

`MotionPlannerPTV3CA(config)` has the released checkpoint's state dict (464 tensors at the
released config; `load_checkpoint` loads it strictly). Its `forward` takes the `policy` graph's
inputs in the order of `input_names(num_stages)` and returns the graph's four outputs
(docs/policy.md §1); `decode` turns them into the (T, 9) key poses the runtime returns.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from export.lotus.config import LotusConfig
from export.lotus.ptv3 import PointTransformerV3CA, StageIndex

OUTPUT_NAMES = ("pos_logits", "rot_logits", "open_logit", "stop_logit")


def index_names(num_stages: int, rule_books: bool = False) -> list[str]:
    """The index inputs; `rule_books`: each block conv as its rule book (the graph's form) instead
    of the dense `conv{s}` table (the torch definition's)."""
    names = ["stem_nbr", "vox_members"]
    for s in range(num_stages):
        names += [f"conv_in{s}", f"conv_out{s}", f"conv_off{s}"] if rule_books else [f"conv{s}"]
        names += [f"attn{s}", f"attn_inv{s}"]
        if s > 0:
            names += [f"pool{s}", f"unpool{s}"]
    return names


def input_names(num_stages: int, rule_books: bool = False) -> list[str]:
    return ["feat", "label", "txt_embeds"] + index_names(num_stages, rule_books)


class ActionHead(nn.Module):
    """Per-point position logits and max-pooled rotation / open / stop logits for T future poses."""

    def __init__(self, cfg: LotusConfig) -> None:
        super().__init__()
        a = cfg.action
        hidden = cfg.ptv3.dec_channels[0]
        self.max_traj_len, self.pos_bins, self.euler_bins = a.max_traj_len, a.pos_bins, cfg.euler_bins
        self.traj_embedding = nn.Embedding(a.max_traj_len, a.traj_embed_size)
        width = hidden + a.traj_embed_size
        self.heatmap_mlp = nn.Sequential(nn.Linear(width, hidden), nn.LeakyReLU(0.02), nn.Dropout(a.dropout),
                                         nn.Linear(hidden, 3 * self.pos_bins * 2))
        self.action_mlp = nn.Sequential(nn.Linear(width, hidden), nn.LeakyReLU(0.02), nn.Dropout(a.dropout),
                                        nn.Linear(hidden, self.euler_bins * 3 + 1 + 1))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        t = self.max_traj_len
        traj = self.traj_embedding.weight  # (T, E): the rows of arange(T)
        # heatmap_mlp[0] on [x ‖ traj] = x-part + traj-part, without the (N, T, C+E) concatenation
        lin0 = self.heatmap_mlp[0]
        c = x.shape[1]
        h = (x @ lin0.weight[:, :c].t()).unsqueeze(1) + (traj @ lin0.weight[:, c:].t() + lin0.bias).unsqueeze(0)
        logits = self.heatmap_mlp[3](self.heatmap_mlp[1](h))  # (N, T, 3·2B)
        pos = logits.reshape(-1, t, 3, 2 * self.pos_bins).permute(1, 2, 0, 3)  # (T, 3, N, 2B)
        # max over points of [x ‖ traj_t] = [max x ‖ traj_t]
        pooled = torch.cat([x.amax(dim=0).unsqueeze(0).expand(t, -1), traj], dim=1)
        act = self.action_mlp(pooled)  # (T, 3E + 2)
        rot = act[:, : self.euler_bins * 3].reshape(t, self.euler_bins, 3)
        return pos, rot, act[:, -2], act[:, -1]


class MotionPlannerPTV3CA(nn.Module):
    def __init__(self, config: LotusConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        p, a = config.ptv3, config.action
        self.ptv3_model = PointTransformerV3CA(p, p.in_channels + a.pc_label_channels)
        self.pc_label_embedding = nn.Embedding(4, a.pc_label_channels)  # 0 obstacle, 1 robot, 2 object, 3 target
        self.txt_fc = nn.Linear(a.txt_ft_size, a.context_channels)
        if a.txt_reduce == "attn":
            self.txt_attn_fc = nn.Linear(a.txt_ft_size, 1)  # in the checkpoint; unused by the CA variant
        self.act_proj_head = ActionHead(config)
        # False: the stem as the original computes it; True: label-folded (Embedding), for export
        self.fold_label_stem = False
        # False: block convs over the dense conv{s} tables; True: over their rule books (the export's form)
        self.rule_books = False
        # the folded stem weight as a plain tensor while exporting (a graph constant, not an Einsum)
        self.stem_weight_const: Tensor | None = None

    @property
    def num_stages(self) -> int:
        return self.config.ptv3.num_stages

    @property
    def input_names(self) -> list[str]:
        return input_names(self.num_stages, self.rule_books)

    def forward(self, feat: Tensor, label: Tensor, txt_embeds: Tensor, *indices: Tensor):
        names = index_names(self.num_stages, self.rule_books)
        if len(indices) != len(names):
            raise ValueError(f"expected {len(names)} index tensors ({', '.join(names)}), got {len(indices)}")
        ix = dict(zip(names, indices))

        def conv(s: int):
            return (ix[f"conv_in{s}"], ix[f"conv_out{s}"], ix[f"conv_off{s}"]) if self.rule_books else ix[f"conv{s}"]

        stages = [StageIndex(conv(s), ix[f"attn{s}"], ix[f"attn_inv{s}"], ix.get(f"pool{s}"), ix.get(f"unpool{s}"))
                  for s in range(self.num_stages)]
        context = self.txt_fc(txt_embeds)
        if self.fold_label_stem:  # the export's form: the same sums over 8 instead of 68 channels
            x = torch.cat([feat, torch.nn.functional.one_hot(label, 4).to(feat.dtype)], dim=-1)
            w = self.folded_stem_weight() if self.stem_weight_const is None else self.stem_weight_const
        else:  # the original's form
            x, w = torch.cat([feat, self.pc_label_embedding(label)], dim=-1), None
        point = self.ptv3_model(x, context, ix["stem_nbr"], ix["vox_members"], stages, stem_weight=w)
        return self.act_proj_head(point)

    def folded_stem_weight(self) -> Tensor:
        return self.ptv3_model.embedding.folded_weight(self.pc_label_embedding.weight, self.config.ptv3.in_channels)

    def forward_dict(self, feat: Tensor, label: Tensor, txt_embeds: Tensor, indices: dict) -> tuple[Tensor, ...]:
        names = index_names(self.num_stages, self.rule_books)
        missing = [n for n in names if n not in indices]
        if missing:
            raise ValueError(f"index tensors missing: {', '.join(missing)}")
        return self(feat, label, txt_embeds, *[torch.as_tensor(np.asarray(indices[n])) for n in names])


# ---------------------------------------------------------------------------------------------
# decoding: the runtime's (gondola_rt.policy.lotus.decode), so export checks decode as the robot does


def policy_spec(cfg: LotusConfig):
    from gondola_rt.policy.lotus import PolicySpec

    a = cfg.action
    return PolicySpec(num_stages=cfg.ptv3.num_stages, patch_size=tuple(cfg.ptv3.enc_patch_size), grid_size=a.voxel_size,
                      stem_kernel=5, kernel=3, max_points=cfg.num_points, pos_bins=a.pos_bins,
                      pos_bin_size=a.pos_bin_size, euler_resolution=a.euler_resolution, max_traj_len=a.max_traj_len)


def decode(outputs, coord: np.ndarray, centroid: np.ndarray, table_height: float, cfg: LotusConfig) -> dict:
    from gondola_rt.policy.lotus import decode as runtime_decode

    outs = [o.detach().numpy() if isinstance(o, Tensor) else np.asarray(o) for o in outputs]
    return runtime_decode(outs, coord, centroid, table_height, policy_spec(cfg))


def top2_margin(outputs) -> dict:
    """Per argmax decision, the gap between the best and the second-best logit (for judging flips)."""
    pos, rot = (np.asarray(o.detach().numpy() if isinstance(o, Tensor) else o) for o in outputs[:2])
    t = pos.shape[0]
    flat = np.sort(pos.reshape(t, 3, -1), axis=2)
    r = np.sort(rot, axis=1)
    return {"pos": flat[..., -1] - flat[..., -2], "rot": r[:, -1, :] - r[:, -2, :]}


# ---------------------------------------------------------------------------------------------
# weights


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def load_checkpoint(model: MotionPlannerPTV3CA, path: str | Path) -> None:
    """A released checkpoint (a state dict saved with torch.save), loaded strictly."""
    sd = torch.load(Path(path), map_location="cpu", weights_only=True)
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(sd).__name__}")
    model.load_state_dict(sd, strict=True)


def randomize(model: nn.Module, seed: int, scale: float = 1.0) -> nn.Module:
    """Random weights that make the outputs depend on every tensor (not the flat default init):
    matrices ~ N(0, 1/fan_in)·scale, norm weights 1 + 0.2N, biases and embeddings 0.1N/0.5N,
    BatchNorm running stats around (0, 1)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if t.dtype == torch.long:  # num_batches_tracked
                continue
            r = torch.randn(t.shape, generator=g)
            leaf = name.rsplit(".", 1)[-1]
            if leaf == "running_var":
                t.copy_(1.0 + 0.3 * r.abs())
            elif leaf == "running_mean":
                t.copy_(0.1 * r)
            elif leaf == "bias":
                t.copy_(0.1 * r)
            elif t.ndim == 1:  # norm weights
                t.copy_(1.0 + 0.2 * r)
            elif "embedding" in name:
                t.copy_(0.5 * r)
            else:
                fan_in = t[0].numel()
                t.copy_(r * scale / math.sqrt(fan_in))
    return model
