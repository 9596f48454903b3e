"""Sa2VA's SAM2 built from the `sam2` package's modules (no hydra), with Sa2VA's settings.

`build_sam2_model(Sam2Config())` is the model Sa2VA's `sam2.py` (`SAM2.build_image_encoder`,
`build_memory_attention`, `build_memory_encoder` and the `SAM2VideoPredictor(...)` call) builds:
SAM2.0 hiera-L, 1024 px, high-res features in the decoder, `directly_add_no_mem_embed`,
multimask output, object-score and object-pointer heads. Smaller sizes come from a
`sam2_config` (see `config.Sam2Config`); every other setting stays Sa2VA's.

Checkpoint names: Sa2VA's `convert_to_hf.py` renames `.gamma` to `.g_weight` (the fuser's
ConvNeXt layer scale); the package calls it `gamma`. `to_checkpoint_name` / `from_checkpoint_name`
map between the two.
"""

from __future__ import annotations

from torch import nn

from sam2.modeling.backbones.hieradet import Hiera
from sam2.modeling.backbones.image_encoder import FpnNeck, ImageEncoder
from sam2.modeling.memory_attention import MemoryAttention, MemoryAttentionLayer
from sam2.modeling.memory_encoder import CXBlock, Fuser, MaskDownSampler, MemoryEncoder
from sam2.modeling.position_encoding import PositionEmbeddingSine
from sam2.modeling.sam.transformer import RoPEAttention
from sam2.modeling.sam2_base import SAM2Base

from .config import Sam2Config

_PKG_GAMMA = ".gamma"
_CKPT_GAMMA = ".g_weight"


def to_checkpoint_name(name: str) -> str:
    """Package parameter name -> Sa2VA checkpoint name."""
    return name[: -len(_PKG_GAMMA)] + _CKPT_GAMMA if name.endswith(_PKG_GAMMA) else name


def from_checkpoint_name(name: str) -> str:
    """Sa2VA checkpoint name -> package parameter name."""
    return name[: -len(_CKPT_GAMMA)] + _PKG_GAMMA if name.endswith(_CKPT_GAMMA) else name


def _image_encoder(c: Sam2Config) -> ImageEncoder:
    trunk = Hiera(
        embed_dim=c.embed_dim,
        num_heads=c.num_heads,
        stages=list(c.stages),
        global_att_blocks=list(c.global_att_blocks),
        window_pos_embed_bkg_spatial_size=list(c.window_pos_embed_bkg_spatial_size),
        window_spec=list(c.window_spec),
    )
    neck = FpnNeck(
        d_model=c.d_model,
        position_encoding=PositionEmbeddingSine(num_pos_feats=c.d_model, normalize=True, scale=None,
                                                temperature=10000, image_size=c.image_size),
        backbone_channel_list=list(c.backbone_channel_list),
        fpn_top_down_levels=list(c.fpn_top_down_levels),
        fpn_interp_model="nearest",
    )
    return ImageEncoder(scalp=1, trunk=trunk, neck=neck)


def _memory_attention(c: Sam2Config) -> MemoryAttention:
    common = dict(rope_theta=10000.0, feat_sizes=list(c.memory_attention_feat_sizes), embedding_dim=c.d_model,
                  num_heads=1, downsample_rate=1, dropout=0.1)
    layer = MemoryAttentionLayer(
        activation="relu",
        dim_feedforward=c.memory_attention_dim_feedforward,
        dropout=0.1,
        pos_enc_at_attn=False,
        d_model=c.d_model,
        pos_enc_at_cross_attn_queries=False,
        pos_enc_at_cross_attn_keys=True,
        self_attention=RoPEAttention(**common),
        cross_attention=RoPEAttention(rope_k_repeat=True, kv_in_dim=c.memory_out_dim, **common),
    )
    return MemoryAttention(d_model=c.d_model, pos_enc_at_input=True, num_layers=c.memory_attention_num_layers, layer=layer)


def _memory_encoder(c: Sam2Config) -> MemoryEncoder:
    fuser = Fuser(
        layer=CXBlock(dim=c.d_model, kernel_size=7, padding=3, layer_scale_init_value=1e-6, use_dwconv=True),
        num_layers=c.fuser_num_layers,
    )
    return MemoryEncoder(
        out_dim=c.memory_out_dim,
        position_encoding=PositionEmbeddingSine(num_pos_feats=c.memory_out_dim, normalize=True, scale=None,
                                                temperature=10000, image_size=c.image_size),
        mask_downsampler=MaskDownSampler(embed_dim=c.d_model, kernel_size=3, stride=2, padding=1),
        fuser=fuser,
        in_dim=c.d_model,
    )


def build_sam2_model(c: Sam2Config) -> SAM2Base:
    """The SAM2 of a Sa2VA checkpoint (random init; build under `torch.device("meta")` to skip allocation)."""
    model = SAM2Base(
        image_encoder=_image_encoder(c),
        memory_attention=_memory_attention(c),
        memory_encoder=_memory_encoder(c),
        num_maskmem=c.num_maskmem,
        image_size=c.image_size,
        sigmoid_scale_for_mem_enc=20.0,
        sigmoid_bias_for_mem_enc=-10.0,
        use_mask_input_as_output_without_sam=True,
        directly_add_no_mem_embed=True,
        use_high_res_features_in_sam=True,
        multimask_output_in_sam=True,
        iou_prediction_use_sigmoid=True,
        use_obj_ptrs_in_encoder=True,
        add_tpos_enc_to_obj_ptrs=False,
        only_obj_ptrs_in_the_past_for_eval=True,
        pred_obj_scores=True,
        pred_obj_scores_mlp=True,
        fixed_no_obj_ptr=True,
        multimask_output_for_tracking=True,
        use_multimask_token_for_obj_ptr=True,
        multimask_min_pt_num=0,
        multimask_max_pt_num=1,
        use_mlp_for_obj_ptr_proj=True,
        compile_image_encoder=False,
        sam_mask_decoder_extra_args={
            "dynamic_multimask_via_stability": True,
            "dynamic_multimask_stability_delta": 0.05,
            "dynamic_multimask_stability_thresh": 0.98,
        },
    )
    return model


class GroundingEncoder(nn.Module):
    """Sa2VA's `grounding_encoder` (class `SAM2`): holds `sam2_model`, nothing else with weights."""

    def __init__(self, c: Sam2Config) -> None:
        super().__init__()
        self.config = c
        self.sam2_model = build_sam2_model(c)
        self.hidden_dim = self.sam2_model.hidden_dim
