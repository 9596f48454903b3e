"""`gondola-nano`: Sa2VA's architecture at a size that trains from scratch on a laptop CPU.

Same module tree as Sa2VA/Gondola (`export.gondola.model.GondolaPlanner`): an InternViT tower
(128 px, patch 16 -> 8x8 patches, pixel shuffle 0.5 -> 16 tokens a view) with the
LayerNorm-Linear-GELU-Linear projector, a Qwen2 LLM (qwen_chat template), SAM2 with a small
Hiera, its prompt encoder and mask decoder, and the [SEG] projection `text_hidden_fcs`.

SAM2 runs at 256 px (mask logits 64x64, bilinear to 256 and on to the camera, as the runtime
does). The objects of the stand-in's 256x256 views are small (median 154 pixels, a tenth under 70):
logits of 32x32 (SAM2 at 128 px) can at best reach a mean IoU of 0.54 on them and lose a tenth
entirely, 64x64 can reach 0.84 (the ground truth area-downsampled, upsampled as the runtime does
and thresholded). At this Hiera width 256 px costs about a third more per training step than 128.

The tokenizer is a byte-level BPE trained on the dataset's own text (prompts, plans, referring
queries) plus the template's and Sa2VA's special tokens, as `export/gondola/tiny.py` builds them.
`write_checkpoint` stores a model in the export layout (config.json, model.safetensors, the
tokenizer files), which `export.gondola.checkpoint.load_checkpoint` and `export/to_onnx.py` read.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Iterable

import torch

from export.gondola.checkpoint import CONFIG_NAME, build_empty_planner, checkpoint_specs, expected_tensors
from export.gondola.config import GondolaConfig, Sam2Config
from export.gondola.model import GondolaPlanner
from export.gondola.safetensors_io import write_checkpoint_weights
from export.gondola.templates import TEMPLATES
from export.gondola.tiny import SA2VA_TOKENS, _write_tokenizer_files, template_tokens
from gondola_rt.loop.plan_text import ACTIONS

TEMPLATE = "qwen_chat"
BPE_VOCAB = 1024

VISION = dict(hidden_size=96, num_hidden_layers=3, num_attention_heads=4, intermediate_size=256,
              image_size=128, patch_size=16, qkv_bias=True, qk_normalization=False, norm_type="layer_norm",
              initializer_factor=1.0)
LLM = dict(hidden_size=192, num_hidden_layers=4, num_attention_heads=6, num_key_value_heads=2,
           intermediate_size=512, tie_word_embeddings=True, rope_theta=10000.0, max_position_embeddings=2048)
SAM2 = dict(
    image_size=256, embed_dim=16, num_heads=1, stages=[1, 1, 2, 1], global_att_blocks=[3],
    window_spec=[8, 4, 4, 2], window_pos_embed_bkg_spatial_size=[8, 8], d_model=64,
    backbone_channel_list=[128, 64, 32, 16], fpn_top_down_levels=[2, 3],
    memory_out_dim=16, memory_attention_num_layers=1, memory_attention_dim_feedforward=64,
    memory_attention_feat_sizes=[16, 16], fuser_num_layers=1, num_maskmem=7,
)


def build_tokenizer(texts: Iterable[str], bpe_vocab: int = BPE_VOCAB):
    """Byte-level BPE on `texts` + the template tokens + Sa2VA's special tokens."""
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=bpe_vocab, special_tokens=template_tokens(TEMPLATE),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(list(texts), trainer)
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SA2VA_TOKENS])
    return tok


def sam2_at(image_size: int) -> dict:
    """The SAM2 overrides for another input size (the sizes that follow it: the Hiera's background
    position grid at stride 32, the memory attention's feature grid at stride 16)."""
    if image_size < 64 or image_size % 32:
        raise ValueError(f"SAM2 image size must be a multiple of 32 and at least 64, got {image_size}")
    return dict(image_size=image_size, window_pos_embed_bkg_spatial_size=[image_size // 32] * 2,
                memory_attention_feat_sizes=[image_size // 16] * 2)


def nano_config_dict(vocab_size: int, bos_id: int, eos_id: int, *, llm: dict | None = None,
                     vision: dict | None = None, sam2: dict | None = None) -> dict:
    """config.json of gondola-nano (overrides for tests shrink it further)."""
    v = {**VISION, **(vision or {})}
    lm = {**LLM, **(llm or {})}
    s2 = {**SAM2, **(sam2 or {})}
    vision_cfg = {"architectures": ["InternVisionModel"], "attention_dropout": 0.0, "drop_path_rate": 0.0,
                  "dropout": 0.0, "hidden_act": "gelu", "initializer_range": 0.02, "layer_norm_eps": 1e-6,
                  "model_type": "intern_vit_6b", "num_channels": 3, "use_flash_attn": False, **v}
    llm_cfg = {"architectures": ["Qwen2ForCausalLM"], "attention_dropout": 0.0, "bos_token_id": bos_id,
               "eos_token_id": eos_id, "hidden_act": "silu", "initializer_range": 0.02,
               "max_window_layers": lm["num_hidden_layers"], "model_type": "qwen2", "rms_norm_eps": 1e-6,
               "rope_scaling": None, "sliding_window": lm["max_position_embeddings"], "torch_dtype": "float32",
               "use_cache": True, "use_sliding_window": False, "vocab_size": vocab_size, **lm}
    return {
        "architectures": ["Sa2VAChatModel"], "downsample_ratio": 0.5, "dynamic_image_size": False,
        "force_image_size": v["image_size"], "hidden_size": lm["hidden_size"], "llm_config": llm_cfg,
        "max_dynamic_patch": 1, "min_dynamic_patch": 1, "model_type": "sa2va_chat", "pad2square": False,
        "ps_version": "v2", "select_layer": -1, "template": TEMPLATE, "tie_word_embeddings": lm["tie_word_embeddings"],
        "torch_dtype": "float32", "use_backbone_lora": 0, "use_llm_lora": 0, "use_thumbnail": False,
        "vision_config": vision_cfg,
        "sam2_config": Sam2Config(**{k: tuple(x) if isinstance(x, list) else x for k, x in s2.items()}).to_dict(),
        # the runtime's prompt lists these actions (export/to_onnx.py reads the key): the full plan grammar
        "actions": list(ACTIONS),
        "gondola_nano": {"preset": "gondola-nano"},
    }


def special_ids(tok) -> tuple[int, int]:
    """(pad/bos id, eos id = the template's first stop word)."""
    stop = TEMPLATES[TEMPLATE]["STOP_WORDS"][0]
    return tok.token_to_id("<|endoftext|>"), tok.token_to_id(stop)


def init_model(cfg_dict: dict, seed: int) -> GondolaPlanner:
    """A fresh trainable planner (fp32, train mode) from a config dict, seeded."""
    torch.manual_seed(seed)
    config = GondolaConfig.from_dict(copy.deepcopy(cfg_dict), source="gondola-nano config")
    model = GondolaPlanner(config, attn_implementation="sdpa")
    emb = model.vision_model.embeddings
    with torch.no_grad():  # InternViT draws these N(0, 1); from scratch a small start trains better
        emb.class_embedding.mul_(0.02)
        emb.position_embedding.mul_(0.02)
    if config.tie_word_embeddings:
        model.language_model.tie_weights()
    return model.train()


def write_checkpoint(model: GondolaPlanner, cfg_dict: dict, tok, out_dir: str | Path, *, extra: dict | None = None) -> Path:
    """Store `model` in the export layout in `out_dir` (written to a temporary sibling, then renamed)."""
    out = Path(out_dir)
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    state = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    names = {ck: mod for ck, (mod, _) in expected_tensors(build_empty_planner(model.config)).items()}
    specs = checkpoint_specs(build_empty_planner(model.config), torch.float32)
    write_checkpoint_weights(tmp, specs, lambda s: state[names[s.name]], shards=1)
    cfg = dict(cfg_dict)
    if extra:  # how it was trained (kept as an unknown key by every reader)
        cfg["gondola_train"] = {**cfg.get("gondola_train", {}), **extra}
    (tmp / CONFIG_NAME).write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")
    _write_tokenizer_files(tmp, tok, TEMPLATE)
    if out.exists():
        import shutil

        old = out.with_name(out.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old)
    else:
        tmp.rename(out)
    return out


def parameter_count(model: torch.nn.Module) -> dict[str, int]:
    out = {}
    for name in ("vision_model", "mlp1", "language_model", "text_hidden_fcs", "grounding_encoder"):
        out[name] = sum(p.numel() for p in getattr(model, name).parameters())
    return out
