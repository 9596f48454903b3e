"""PointTransformerV3 with cross-attention blocks (3D-LOTUS++'s `PointTransformerV3CA`), driven by
precomputed index tensors (docs/policy.md §1-2) instead of spconv, torch_scatter and serialisation.

Module and parameter names are the released checkpoint's (`ptv3_model.enc.enc1.down.proj.weight`,
`...block0.cpe.0.weight` with spconv's (out, kx, ky, kz, in) layout, ...), so its state dict loads
strictly. Every forward is gathers, matmuls, softmax attention and max reductions: nothing here
depends on the data's values except through the index tensors, so it exports to ONNX as is.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from export.lotus.config import PTv3Config


def bn(channels: int) -> nn.BatchNorm1d:
    return nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)


RuleBook = tuple[Tensor, Tensor, Tensor]  # (conv_in, conv_out, conv_off), docs/policy.md §2.7


class _TapRun(torch.autograd.Function):
    """`idx[off[t]:off[t+1]]`, exported as one Slice whose bounds are read from `off` at run time
    (traced slicing would bake the example's offsets into the graph)."""

    @staticmethod
    def forward(ctx, idx: Tensor, off: Tensor, t: int) -> Tensor:  # noqa: ARG004
        return idx[int(off[t]) : int(off[t + 1])]

    @staticmethod
    def symbolic(g, idx, off, t):
        start = g.op("Slice", off, g.op("Constant", value_t=torch.tensor([t])), g.op("Constant", value_t=torch.tensor([t + 1])))
        end = g.op("Slice", off, g.op("Constant", value_t=torch.tensor([t + 1])), g.op("Constant", value_t=torch.tensor([t + 2])))
        return g.op("Slice", idx, start, end, g.op("Constant", value_t=torch.tensor([0], dtype=torch.int32)))


class _AddRowsOnce(torch.autograd.Function):
    """`y[rows[h]] += upd[h]` where no row repeats (one tap's run of a rule book), exported as
    ScatterND(y, rows, GatherND(y, rows) + upd) without reduction.

    Why not one ScatterND(reduction add) over all taps: onnxruntime splits a scatter's updates over
    its intra-op threads, and with repeated rows (every output row gets one update per occupied
    tap) concurrent adds to one row race, so the logits changed from run to run at 2 threads. With
    unique rows each element is written once, and the taps are added in a fixed order: the same
    sums, bit-identical at any thread count. The int32 rows are cast to ScatterND's int64 in the graph."""

    @staticmethod
    def forward(ctx, y: Tensor, rows: Tensor, upd: Tensor) -> Tensor:  # noqa: ARG004
        return y.index_add(0, rows.long(), upd)

    @staticmethod
    def symbolic(g, y, rows, upd):
        idx = g.op("Unsqueeze", g.op("Cast", rows, to_i=7), g.op("Constant", value_t=torch.tensor([1])))  # 7 = INT64
        return g.op("ScatterND", y, idx, g.op("Add", g.op("GatherND", y, idx), upd))


class SubMConv3d(nn.Module):
    """Submanifold sparse conv as a table gather: `y_i = Σ_t R[table[i, t]] W_t (+ b)`.

    `R` = `[x; voxel sums; 0]` when `vox_members` is given (stage 0, spconv's repeated-voxel
    rule), else `[x; 0]`. Weight layout (out, k, k, k, in) as spconv stores it.

    `table` is the dense (N, k³) table, or its rule book (the export's form, docs/policy.md §2.7):
    the centre tap is `x W_c`, every other tap t multiplies only its occupied rows
    `R[conv_in[run t]] W_t` and scatter-adds them into `conv_out[run t]` — the same sums without the
    dense form's matmuls over empty taps (three quarters of them at stage 0 on a tabletop).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool) -> None:
        super().__init__()
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(torch.zeros(out_channels, kernel_size, kernel_size, kernel_size, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None

    def forward(self, x: Tensor, table: Tensor | RuleBook, vox_members: Tensor | None = None,
                weight: Tensor | None = None) -> Tensor:
        """`weight` overrides the parameter (the label-folded stem, see `Embedding`)."""
        w = self.weight if weight is None else weight
        if isinstance(table, tuple):
            return self._rule_book_forward(x, table, vox_members, w)
        zero = x.new_zeros(1, x.shape[1])
        if vox_members is not None:
            sums = torch.cat([x, zero])[vox_members].sum(dim=1)
            rows = torch.cat([x, sums, zero])
        else:
            rows = torch.cat([x, zero])
        out_ch, k3c = w.shape[0], w[0].numel()
        y = rows[table].reshape(-1, k3c) @ w.reshape(out_ch, k3c).t()  # gather (N, k³, C), one matmul
        if self.bias is not None:
            y = y + self.bias
        return y

    def _rule_book_forward(self, x: Tensor, rules: RuleBook, vox_members: Tensor | None, w: Tensor) -> Tensor:
        conv_in, conv_out, conv_off = rules
        k3 = self.kernel_size**3
        centre = (k3 - 1) // 2
        if vox_members is not None:  # rows [x; voxel sums] (no zero row: a rule book has no empty taps)
            zero = x.new_zeros(1, x.shape[1])
            rows = torch.cat([x, torch.cat([x, zero])[vox_members].sum(dim=1)])
        else:
            rows = x
        taps = w.reshape(w.shape[0], k3, -1)  # (out, k³, in)
        y = x @ taps[:, centre].t()
        if self.bias is not None:
            y = y + self.bias
        for t in range(k3):  # conv_out[run t]: the output rows of tap t, each once
            if t != centre:
                part = torch.index_select(rows, 0, _TapRun.apply(conv_in, conv_off, t)) @ taps[:, t].t()
                y = _AddRowsOnce.apply(y, _TapRun.apply(conv_out, conv_off, t), part)
        return y


class MLP(nn.Module):
    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(channels, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, channels)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _one(module: nn.Module) -> nn.Sequential:
    """The original wraps single layers in a PointSequential: the parameter names gain `.0`."""
    return nn.Sequential(module)


class SerializedAttention(nn.Module):
    """Self-attention inside serialized patches: gather by `attn` (P, K), attend, gather back by `attn_inv`."""

    def __init__(self, channels: int, num_heads: int, qkv_bias: bool, qk_scale: float | None, qk_norm: bool) -> None:
        super().__init__()
        self.channels, self.num_heads = channels, num_heads
        self.head_dim = channels // num_heads
        self.scale = qk_scale or self.head_dim ** -0.5
        self.qkv = nn.Linear(channels, channels * 3, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=1e-6) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=1e-6) if qk_norm else nn.Identity()

    def forward(self, x: Tensor, attn: Tensor, attn_inv: Tensor) -> Tensor:
        h, d = self.num_heads, self.head_dim
        qkv = self.qkv(x)[attn]  # (P, K, 3C)
        q, kk, v = qkv.reshape(qkv.shape[0], qkv.shape[1], 3, h, d).permute(2, 0, 3, 1, 4).unbind(0)  # (P, H, K, D)
        q, kk = self.q_norm(q), self.k_norm(kk)
        w = torch.softmax((q * self.scale) @ kk.transpose(-2, -1), dim=-1)
        feat = (w @ v).transpose(1, 2).reshape(-1, self.channels)
        return self.proj(feat[attn_inv])


class CrossAttention(nn.Module):
    """Every point attends to every context token (one cloud per forward)."""

    def __init__(self, channels: int, num_heads: int, kv_channels: int, qk_norm: bool) -> None:
        super().__init__()
        self.channels, self.num_heads = channels, num_heads
        self.head_dim = channels // num_heads
        self.scale = self.head_dim ** -0.5
        self.q = nn.Linear(channels, channels, bias=True)
        self.kv = nn.Linear(kv_channels, channels * 2, bias=True)
        self.proj = nn.Linear(channels, channels)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=1e-6) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=1e-6) if qk_norm else nn.Identity()

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        h, d = self.num_heads, self.head_dim
        q = self.q_norm(self.q(x).reshape(-1, h, d)).transpose(0, 1)  # (H, N, D)
        kv = self.kv(context).reshape(-1, 2, h, d)
        k = self.k_norm(kv[:, 0]).transpose(0, 1)  # (H, L, D)
        v = kv[:, 1].transpose(0, 1)
        w = torch.softmax((q @ k.transpose(-2, -1)) * self.scale, dim=-1)  # (H, N, L)
        return self.proj((w @ v).transpose(0, 1).reshape(-1, self.channels))


class Block(nn.Module):
    """cpe (sparse conv + linear + LN) → serialized attention → MLP, pre-norm residuals."""

    def __init__(self, channels: int, num_heads: int, cfg: PTv3Config) -> None:
        super().__init__()
        self.cpe = nn.ModuleList([SubMConv3d(channels, channels, 3, bias=True), nn.Linear(channels, channels),
                                  nn.LayerNorm(channels)])
        self.norm1 = _one(nn.LayerNorm(channels))
        self.attn = SerializedAttention(channels, num_heads, cfg.qkv_bias, cfg.qk_scale, cfg.qk_norm)
        self.norm2 = _one(nn.LayerNorm(channels))
        self.mlp = _one(MLP(channels, int(channels * cfg.mlp_ratio)))

    def forward(self, x: Tensor, conv: Tensor, vox: Tensor | None, attn: Tensor, attn_inv: Tensor,
                conv_in: Tensor | None = None) -> Tensor:
        """`conv_in`: what the cpe conv reads when it is not `x` (see `SerializedUnpooling`)."""
        conv_m, lin, ln = self.cpe
        x = x + ln(lin(conv_m(x if conv_in is None else conv_in, conv, vox)))
        x = x + self.attn(self.norm1(x), attn, attn_inv)
        return x + self.mlp(self.norm2(x))


class CABlock(nn.Module):
    def __init__(self, channels: int, num_heads: int, cfg: PTv3Config) -> None:
        super().__init__()
        self.norm1 = _one(nn.LayerNorm(channels))
        self.attn = CrossAttention(channels, num_heads, cfg.ctx_channels, cfg.qk_norm)
        self.norm2 = _one(nn.LayerNorm(channels))
        self.mlp = _one(MLP(channels, int(channels * cfg.mlp_ratio)))

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x), context)
        return x + self.mlp(self.norm2(x))


class SerializedPooling(nn.Module):
    """proj → max over each cluster's members (`pool`, padded with the first member) → BN → GELU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = _one(bn(out_channels))
        self.act = _one(nn.GELU())

    def forward(self, x: Tensor, pool: Tensor) -> Tensor:
        return self.act(self.norm(self.proj(x)[pool].amax(dim=1)))


class SerializedUnpooling(nn.Module):
    """`proj_skip(skip) + proj(x)[unpool]`, and `proj_skip(skip)` alone for the next block's cpe conv.

    The original keeps a spconv tensor beside the features and refreshes it after every module but
    this one's final addition, so the decoder block's sparse conv reads `proj_skip(skip)` while its
    residual path carries the sum. The released weights were trained that way; this reproduces it.
    """

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int) -> None:
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(in_channels, out_channels), bn(out_channels), nn.GELU())
        self.proj_skip = nn.Sequential(nn.Linear(skip_channels, out_channels), bn(out_channels), nn.GELU())

    def forward(self, x: Tensor, skip: Tensor, unpool: Tensor) -> tuple[Tensor, Tensor]:
        s = self.proj_skip(skip)
        return s + self.proj(x)[unpool], s


class Embedding(nn.Module):
    """Stem: 5³ sparse conv → BN → GELU.

    Label folding (`label_table` given, used for the ONNX export): the stem's input is
    [features (F) ‖ label embedding (E[label])], and every row the conv gathers (a point, a voxel sum,
    zero) is [f ‖ counts · E] with `counts` the row's one-hot label counts. So the conv equals one on
    [f ‖ counts] (F + 4 channels instead of F + 64) with the weight's embedding part replaced by
    `E · W_emb` — the same sums, 8 instead of 68 channels gathered per tap.
    """

    def __init__(self, in_channels: int, embed_channels: int) -> None:
        super().__init__()
        self.stem = nn.ModuleDict({"conv": SubMConv3d(in_channels, embed_channels, 5, bias=False),
                                   "norm": bn(embed_channels), "act": nn.GELU()})

    def folded_weight(self, label_table: Tensor, feat_channels: int) -> Tensor:
        w = self.stem["conv"].weight  # (out, k, k, k, F + D)
        emb = torch.einsum("ld,okjid->okjil", label_table, w[..., feat_channels:])
        return torch.cat([w[..., :feat_channels], emb], dim=-1)  # (out, k, k, k, F + 4)

    def forward(self, x: Tensor, stem_nbr: Tensor, vox: Tensor, weight: Tensor | None = None) -> Tensor:
        s = self.stem
        return s["act"](s["norm"](s["conv"](x, stem_nbr, vox, weight)))


@dataclass
class StageIndex:
    """The index tensors of one stage (docs/policy.md §1)."""

    conv: Tensor | RuleBook  # the dense table, or its rule book (the export's form)
    attn: Tensor
    attn_inv: Tensor
    pool: Tensor | None = None  # s >= 1
    unpool: Tensor | None = None  # s >= 1


class Stage(nn.Module):
    """One encoder stage: [down] → block0 → ca_block0 (names as the original's PointSequential)."""

    def __init__(self, s: int, cfg: PTv3Config) -> None:
        super().__init__()
        c, h = cfg.enc_channels[s], cfg.enc_num_head[s]
        if s > 0:
            self.down = SerializedPooling(cfg.enc_channels[s - 1], c)
        self.block0 = Block(c, h, cfg)
        self.ca_block0 = CABlock(c, h, cfg)


class DecStage(nn.Module):
    def __init__(self, s: int, cfg: PTv3Config) -> None:
        super().__init__()
        dec = list(cfg.dec_channels) + [cfg.enc_channels[-1]]
        c, h = dec[s], cfg.dec_num_head[s]
        self.up = SerializedUnpooling(dec[s + 1], cfg.enc_channels[s], c)
        self.block0 = Block(c, h, cfg)
        self.ca_block0 = CABlock(c, h, cfg)


class PointTransformerV3CA(nn.Module):
    def __init__(self, cfg: PTv3Config, in_channels: int) -> None:
        super().__init__()
        self.cfg = cfg
        s = cfg.num_stages
        self.embedding = Embedding(in_channels, cfg.enc_channels[0])
        self.enc = nn.ModuleDict({f"enc{i}": Stage(i, cfg) for i in range(s)})
        # the original adds decoder stages deepest first: dec3, dec2, dec1, dec0
        self.dec = nn.ModuleDict({f"dec{i}": DecStage(i, cfg) for i in reversed(range(s - 1))})

    def forward(self, feat: Tensor, context: Tensor, stem_nbr: Tensor, vox_members: Tensor,
                stages: list[StageIndex], stem_weight: Tensor | None = None) -> Tensor:
        """feat (N, in) → per-point features (N, dec_channels[0])."""
        x = self.embedding(feat, stem_nbr, vox_members, stem_weight)
        skips = []
        for i, st in enumerate(stages):
            enc = self.enc[f"enc{i}"]
            if i > 0:
                x = enc.down(x, st.pool)
            x = enc.block0(x, st.conv, vox_members if i == 0 else None, st.attn, st.attn_inv)
            x = enc.ca_block0(x, context)
            skips.append(x)
        for i in reversed(range(len(stages) - 1)):
            dec, st = self.dec[f"dec{i}"], stages[i]
            x, conv_in = dec.up(x, skips[i], stages[i + 1].unpool)
            x = dec.block0(x, st.conv, vox_members if i == 0 else None, st.attn, st.attn_inv, conv_in=conv_in)
            x = dec.ca_block0(x, context)
        return x

