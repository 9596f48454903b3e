"""InternViT (`InternVisionModel`) with Sa2VA's parameter names, eval-only, no flash-attn.

Names: `embeddings.{class_embedding, patch_embedding, position_embedding}`,
`encoder.layers.N.{norm1, attn.qkv, attn.q_norm, attn.k_norm, attn.proj, ls1, norm2, mlp.fc1, mlp.fc2, ls2}`.
Attention is the naive path (`softmax(q*scale @ k^T) @ v`), which exports to ONNX cleanly;
drop-path and dropout are identities at eval and are left out.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from transformers.activations import ACT2FN

from .config import VisionConfig


class InternRMSNorm(nn.Module):
    def __init__(self, hidden_size: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(hidden_size))
        self.variance_epsilon = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dtype = x.dtype
        x = x.to(torch.float32)
        x = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.variance_epsilon)
        return self.weight * x.to(dtype)


def _norm(cfg: VisionConfig, dim: int) -> nn.Module:
    if cfg.norm_type == "rms_norm":
        return InternRMSNorm(dim, eps=cfg.layer_norm_eps)
    return nn.LayerNorm(dim, eps=cfg.layer_norm_eps)


class InternVisionEmbeddings(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.embed_dim = cfg.hidden_size
        self.image_size = cfg.image_size
        self.patch_size = cfg.patch_size
        self.class_embedding = nn.Parameter(torch.randn(1, 1, self.embed_dim))
        self.patch_embedding = nn.Conv2d(3, self.embed_dim, kernel_size=self.patch_size, stride=self.patch_size)
        self.num_positions = (self.image_size // self.patch_size) ** 2 + 1
        self.position_embedding = nn.Parameter(torch.randn(1, self.num_positions, self.embed_dim))

    def _patch_pos_embed(self, h: int, w: int) -> torch.Tensor:
        grid = self.image_size // self.patch_size
        pos = self.position_embedding[:, 1:, :]
        if (h, w) == (grid, grid):
            # Sa2VA re-interpolates bicubically every forward; at the trained size that resize
            # is the identity (checked in the tests), so it is skipped.
            return pos
        pos = pos.float().reshape(1, grid, grid, -1).permute(0, 3, 1, 2)
        pos = F.interpolate(pos, size=(h, w), mode="bicubic", align_corners=False)
        return pos.reshape(1, -1, h * w).permute(0, 2, 1).to(self.position_embedding.dtype)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        patches = self.patch_embedding(pixel_values)  # [N, C, h, w]
        n, _, h, w = patches.shape
        patches = patches.flatten(2).transpose(1, 2)
        cls = self.class_embedding.expand(n, 1, -1)
        x = torch.cat([cls, patches], dim=1)
        pos = torch.cat([self.position_embedding[:, :1, :], self._patch_pos_embed(h, w)], dim=1)
        return x + pos


class InternAttention(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.embed_dim = cfg.hidden_size
        self.num_heads = cfg.num_attention_heads
        self.head_dim = self.embed_dim // self.num_heads
        self.scale = self.head_dim ** -0.5
        self.qkv = nn.Linear(self.embed_dim, 3 * self.embed_dim, bias=cfg.qkv_bias)
        self.qk_normalization = cfg.qk_normalization
        if self.qk_normalization:
            # Always RMSNorm over the full width, whatever norm_type says (as InternViT).
            self.q_norm = InternRMSNorm(self.embed_dim, eps=cfg.layer_norm_eps)
            self.k_norm = InternRMSNorm(self.embed_dim, eps=cfg.layer_norm_eps)
        self.proj = nn.Linear(self.embed_dim, self.embed_dim)

    def heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """q, k, v [B,heads,N,head_dim] of x [B,N,C], q and k normalised when the config says so."""
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        if self.qk_normalization:
            bh, hh, nh, dh = q.shape
            q = self.q_norm(q.transpose(1, 2).flatten(-2, -1)).view(bh, nh, hh, dh).transpose(1, 2)
            k = self.k_norm(k.transpose(1, 2).flatten(-2, -1)).view(bh, nh, hh, dh).transpose(1, 2)
        return q, k, v

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.heads(x)
        attn = ((q * self.scale) @ k.transpose(-2, -1)).softmax(dim=-1)
        x = (attn @ v).transpose(1, 2).reshape(b, n, c)
        return self.proj(x)


class InternMLP(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.act = ACT2FN[cfg.hidden_act]
        self.fc1 = nn.Linear(cfg.hidden_size, cfg.intermediate_size)
        self.fc2 = nn.Linear(cfg.intermediate_size, cfg.hidden_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class InternVisionEncoderLayer(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        dim = cfg.hidden_size
        self.attn = InternAttention(cfg)
        self.mlp = InternMLP(cfg)
        self.norm1 = _norm(cfg, dim)
        self.norm2 = _norm(cfg, dim)
        self.ls1 = nn.Parameter(cfg.initializer_factor * torch.ones(dim))
        self.ls2 = nn.Parameter(cfg.initializer_factor * torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x)) * self.ls1
        return x + self.mlp(self.norm2(x)) * self.ls2


class InternVisionEncoder(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(InternVisionEncoderLayer(cfg) for _ in range(cfg.num_hidden_layers))


class InternVisionModel(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.embeddings = InternVisionEmbeddings(cfg)
        self.encoder = InternVisionEncoder(cfg)

    def forward(self, pixel_values: torch.Tensor, select_layer: int = -1) -> torch.Tensor:
        """Hidden state `select_layer` of (embeddings, layer 0, ..., layer L-1): -1 = last layer."""
        if pixel_values.dim() != 4:
            raise ValueError(f"pixel_values must be [N,3,H,W], got shape {tuple(pixel_values.shape)}")
        n_states = len(self.encoder.layers) + 1
        stop = select_layer % n_states  # number of layers to run
        x = self.embeddings(pixel_values)
        for layer in self.encoder.layers[:stop]:
            x = layer(x)
        return x
