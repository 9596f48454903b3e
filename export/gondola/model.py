"""`GondolaPlanner`: Sa2VA's `Sa2VAChatModel` module tree (names and forward math), CPU fp32.

Top-level modules and checkpoint prefixes: `vision_model` (InternViT), `language_model`
(transformers' own `Qwen2ForCausalLM`), `mlp1` (LayerNorm, Linear, GELU, Linear),
`text_hidden_fcs` (Linear, ReLU, Linear, Dropout(0)) and `grounding_encoder.sam2_model`
(SAM2). The methods are the pieces the ONNX graphs are cut along (docs/bundle.md); none of
them has Python control flow on the batch size, so they trace with a dynamic batch.
"""

from __future__ import annotations

import torch
from torch import nn
from transformers import Qwen2Config, Qwen2ForCausalLM

from .config import GondolaConfig
from .intern_vit import InternVisionModel
from .sam2_model import GroundingEncoder


def qwen2_config(cfg: GondolaConfig, attn_implementation: str = "sdpa") -> Qwen2Config:
    llm = dict(cfg.llm_config)
    # Keys from the writer's transformers version that describe the file, not the model.
    for key in ("torch_dtype", "dtype", "transformers_version", "_name_or_path", "auto_map"):
        llm.pop(key, None)
    conf = Qwen2Config(**llm)
    conf._attn_implementation = attn_implementation
    return conf


class GondolaPlanner(nn.Module):
    def __init__(self, config: GondolaConfig, *, attn_implementation: str = "sdpa") -> None:
        super().__init__()
        self.config = config
        vit_hidden = config.vision_config.hidden_size
        llm_hidden = config.llm_hidden_size
        self.select_layer = config.select_layer
        self.downsample_ratio = config.downsample_ratio
        self.ps_version = config.ps_version
        self.num_image_tokens = config.num_image_tokens

        self.vision_model = InternVisionModel(config.vision_config)
        self.language_model = Qwen2ForCausalLM(qwen2_config(config, attn_implementation))
        shuffled = vit_hidden * int(round(1 / config.downsample_ratio)) ** 2
        self.mlp1 = nn.Sequential(
            nn.LayerNorm(shuffled),
            nn.Linear(shuffled, llm_hidden),
            nn.GELU(),
            nn.Linear(llm_hidden, llm_hidden),
        )
        self.grounding_encoder = GroundingEncoder(config.sam2_config)
        out_dim = self.grounding_encoder.hidden_dim
        self.text_hidden_fcs = nn.Sequential(
            nn.Linear(llm_hidden, llm_hidden), nn.ReLU(inplace=True),
            nn.Linear(llm_hidden, out_dim), nn.Dropout(0.0),
        )

    @property
    def sam2_model(self):
        return self.grounding_encoder.sam2_model

    # -- vision -------------------------------------------------------------------------------
    def pixel_shuffle(self, x: torch.Tensor) -> torch.Tensor:
        """Sa2VA's pixel_shuffle on [N, W, H, C]; v1 leaves H and W transposed, v2 swaps back."""
        scale = self.downsample_ratio
        n, w, h, c = x.size()
        x = x.view(n, w, int(h * scale), int(c / scale))
        x = x.permute(0, 2, 1, 3).contiguous()
        x = x.view(n, int(h * scale), int(w * scale), int(c / (scale * scale)))
        if self.ps_version != "v1":
            x = x.permute(0, 2, 1, 3).contiguous()
        return x

    def extract_feature(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """[N,3,I,I] (ImageNet-normalised) -> [N, num_image_tokens, H_llm]."""
        vit = self.vision_model(pixel_values, select_layer=self.select_layer)
        vit = vit[:, 1:, :]  # drop CLS
        side = self.config.image_size // self.config.patch_size
        vit = vit.reshape(vit.shape[0], side, side, vit.shape[-1])
        vit = self.pixel_shuffle(vit)
        vit = vit.reshape(vit.shape[0], -1, vit.shape[-1])
        return self.mlp1(vit)

    # -- language -----------------------------------------------------------------------------
    def embed_tokens(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.language_model.get_input_embeddings()(input_ids)

    # -- SAM2 ---------------------------------------------------------------------------------
    def sam2_encode(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """[N,3,J,J] -> image_embed [N,C,E,E] (+no_mem_embed), feat_s0 [N,C/8,4E,4E], feat_s1 [N,C/4,2E,2E].

        `forward_image` applies conv_s0/conv_s1 to FPN levels 0/1; an initial conditioning frame
        with `directly_add_no_mem_embed` skips memory attention and adds `no_mem_embed` to level 2.
        """
        sam = self.sam2_model
        fpn = sam.forward_image(image)["backbone_fpn"]
        image_embed = fpn[2] + sam.no_mem_embed.view(1, -1, 1, 1)
        return image_embed, fpn[0], fpn[1]

    def sam2_decode(
        self,
        image_embed: torch.Tensor,
        feat_s0: torch.Tensor,
        feat_s1: torch.Tensor,
        prompt_embeds: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Language-prompted mask decoder: -> low_res_masks [B,3,4E,4E] (logits), iou [B,3].

        Sa2VA's `_forward_sam_heads` with no points and no mask: the prompt encoder gets one
        dummy point with label -1 and pads one more, so the sparse prompt is two copies of
        `not_a_point_embed`; the [SEG] embedding is appended (-> [B,3,C]); the dense prompt is
        `no_mask_embed`. Built here from those weights directly (same values, no boolean
        indexing to trace).
        """
        sam = self.sam2_model
        pe = sam.sam_prompt_encoder
        b = prompt_embeds.shape[0]
        c = pe.embed_dim
        not_a_point = pe.not_a_point_embed.weight.reshape(1, 1, c).expand(b, 2, c)
        sparse = torch.cat([not_a_point, prompt_embeds.reshape(b, 1, c)], dim=1)
        e_h, e_w = pe.image_embedding_size
        dense = pe.no_mask_embed.weight.reshape(1, c, 1, 1).expand(b, c, e_h, e_w)
        masks, iou, _, _ = sam.sam_mask_decoder(
            image_embeddings=image_embed,
            image_pe=pe.get_dense_pe(),
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
            multimask_output=True,
            repeat_image=False,
            high_res_features=[feat_s0, feat_s1],
        )
        return masks, iou
