"""The paper's fine-tuning recipe for real checkpoints: LoRA on the LLM, frozen encoders.

Section 4.2: the image encoder and the SAM2 image encoder frozen, LoRA (rank 128) on the LLM,
the SAM2 mask decoder fine-tuned. As Sa2VA does, the projector (`mlp1`), the [SEG] projection
(`text_hidden_fcs`) and the LLM's input/output embeddings (rows of the added special tokens) also
train. LoRA wraps every linear layer of the Qwen2 decoder layers (q/k/v/o, gate/up/down;
alpha = 2 x rank, Sa2VA's setting); `merge_lora` folds the adapters back into the weights so the
written checkpoint has Sa2VA's tensor names and nothing else.
"""

from __future__ import annotations

import math

import torch
from torch import nn

TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


class LoRALinear(nn.Module):
    """`base(x) + scale * B(A(x))`; `base` frozen, `B` starts at zero (the wrapped layer unchanged)."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float, dropout: float = 0.0) -> None:
        super().__init__()
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.base = base
        for p in base.parameters():
            p.requires_grad_(False)
        self.lora_a = nn.Parameter(torch.empty(rank, base.in_features, dtype=base.weight.dtype, device=base.weight.device))
        self.lora_b = nn.Parameter(torch.zeros(base.out_features, rank, dtype=base.weight.dtype, device=base.weight.device))
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))
        self.scale = alpha / rank
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + (self.dropout(x) @ self.lora_a.T @ self.lora_b.T) * self.scale

    def merged(self) -> nn.Linear:
        with torch.no_grad():
            self.base.weight += self.scale * (self.lora_b @ self.lora_a)
        return self.base


def add_lora(llm: nn.Module, rank: int = 128, alpha: float | None = None, dropout: float = 0.05) -> int:
    """Wrap the target linears of `llm`'s decoder layers in place; returns how many were wrapped."""
    alpha = 2.0 * rank if alpha is None else alpha
    n = 0
    for name, module in list(llm.named_modules()):
        for child_name, child in list(module.named_children()):
            if child_name in TARGETS and isinstance(child, nn.Linear) and ".layers." in f".{name}.":
                setattr(module, child_name, LoRALinear(child, rank, alpha, dropout))
                n += 1
    if n == 0:
        raise ValueError("add_lora found no q/k/v/o/gate/up/down projections in the LLM's decoder layers")
    return n


def merge_lora(model: nn.Module) -> int:
    """Replace every LoRALinear in `model` by its base layer with the adapter folded in."""
    n = 0
    for module in list(model.modules()):
        for child_name, child in list(module.named_children()):
            if isinstance(child, LoRALinear):
                setattr(module, child_name, child.merged())
                n += 1
    return n


def freeze_for_lora(model) -> list[str]:
    """The paper's trainable set on a `GondolaPlanner` with LoRA added; returns the trainable names."""
    for p in model.parameters():
        p.requires_grad_(False)
    trainable = [model.mlp1, model.text_hidden_fcs, model.sam2_model.sam_mask_decoder,
                 model.language_model.get_input_embeddings(), model.language_model.get_output_embeddings()]
    for mod in trainable:
        for p in mod.parameters():
            p.requires_grad_(True)
    for mod in model.language_model.modules():
        if isinstance(mod, LoRALinear):
            mod.lora_a.requires_grad_(True)
            mod.lora_b.requires_grad_(True)
    return [n for n, p in model.named_parameters() if p.requires_grad]
