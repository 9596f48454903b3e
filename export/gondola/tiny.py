"""Random-weight Gondola checkpoints in the Sa2VA layout, for tests and benchmarks.

`write_tiny_checkpoint(out_dir, preset)` writes `config.json`, the safetensors weights
(`shards > 1` -> `model-0000i-of-0000n.safetensors` + index) and the tokenizer files
(`tokenizer.json`, `tokenizer_config.json`, `special_tokens_map.json`).

Presets: `tiny-a` and `tiny-b` export to ONNX in seconds (different widths, depths, KV heads,
pixel-shuffle version, qk-norm, norm type, tying and template); `sa2va-1b` has the real
Sa2VA-1B shapes (InternViT-300M, Qwen2.5-0.5B) with SAM2.1 hiera-tiny sizes, for benchmarks.
It is written tensor by tensor (peak memory ~ the largest tensor) in bfloat16, as Sa2VA ships.

Tokenizer: a byte-level BPE trained with `tokenizers` on generated planner text, plus the
template's own tokens (`<|endoftext|>`, `<|im_start|>`, `<|im_end|>` for qwen_chat) and
Sa2VA's `[SEG] <p> </p> <vp> </vp> <img> </img> <IMG_CONTEXT>`. `llm_config.vocab_size` is
always `len(tokenizer)` (Sa2VA's rule, no padding). For `sa2va-1b` the trained BPE is extended
with synthetic byte-pair merges to Qwen2.5's size (151,674 tokens in all) so the embedding and
LM-head shapes are the real ones.

[SEG]: random LLMs loop on one or two tokens whatever the input; the tiny presets give [SEG]
that token's rows (`plant_seg`), so greedy plans contain [SEG] and the mask path runs.

Values: every tensor is drawn from one seeded generator: matrices ~ N(0, 1/fan_in), norm weights
1 + 0.2 N, biases 0.1 N, layer scales (`ls1`, `ls2`, fuser `gamma`) 0.5 + 0.2 N, embeddings and
free position/token parameters 0.5 N — nothing keeps its default constant, so a tensor that is
not loaded changes the outputs.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import random
import re
import shutil
import sys
from pathlib import Path

import torch
from torch import nn

from gondola_rt.planner.prompt import IMG_CONTEXT, IMG_END, IMG_START, SYSTEM_TEXT

from .checkpoint import CONFIG_NAME, EMBED as EMBED_KEY, LM_HEAD as HEAD_KEY, TOKENIZER_NAME, build_empty_planner, checkpoint_specs
from .config import GondolaConfig, Sam2Config
from .safetensors_io import TensorSpec, write_checkpoint_weights
from .sam2_model import from_checkpoint_name
from .templates import TEMPLATES

SA2VA_TOKENS = ("[SEG]", "<p>", "</p>", "<vp>", "</vp>", IMG_START, IMG_END, IMG_CONTEXT)

_TINY_SAM2_A = dict(
    image_size=256, embed_dim=8, num_heads=1, stages=[1, 1, 1, 1], global_att_blocks=[0],
    window_spec=[8, 4, 4, 2], window_pos_embed_bkg_spatial_size=[4, 4], d_model=32,
    backbone_channel_list=[64, 32, 16, 8], fpn_top_down_levels=[2, 3],
    memory_out_dim=16, memory_attention_num_layers=1, memory_attention_dim_feedforward=64,
    memory_attention_feat_sizes=[16, 16], fuser_num_layers=1, num_maskmem=7,
)
_TINY_SAM2_B = dict(
    image_size=128, embed_dim=16, num_heads=1, stages=[1, 1, 2, 1], global_att_blocks=[3],
    window_spec=[8, 4, 4, 2], window_pos_embed_bkg_spatial_size=[4, 4], d_model=32,
    backbone_channel_list=[128, 64, 32, 16], fpn_top_down_levels=[2, 3],
    memory_out_dim=16, memory_attention_num_layers=2, memory_attention_dim_feedforward=64,
    memory_attention_feat_sizes=[8, 8], fuser_num_layers=2, num_maskmem=7,
)
# sam2.1_hiera_t sizes (configs/sam2.1/sam2.1_hiera_t.yaml) with Sa2VA's other settings.
_HIERA_TINY = dict(
    image_size=1024, embed_dim=96, num_heads=1, stages=[1, 2, 7, 2], global_att_blocks=[5, 7, 9],
    window_spec=[8, 4, 14, 7], window_pos_embed_bkg_spatial_size=[7, 7], d_model=256,
    backbone_channel_list=[768, 384, 192, 96], fpn_top_down_levels=[2, 3],
)

PRESETS: dict[str, dict] = {
    "tiny-a": dict(
        template="qwen_chat", ps_version="v2", dtype="float32", bpe_vocab=640, total_vocab=None,
        vision=dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                    qkv_bias=True, qk_normalization=False, norm_type="layer_norm"),
        llm=dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=1,
                 intermediate_size=64, tie_word_embeddings=False, rope_theta=1000000.0),
        sam2=_TINY_SAM2_A,
    ),
    "tiny-b": dict(
        template="phi3_chat", ps_version="v1", dtype="float32", bpe_vocab=900, total_vocab=None,
        vision=dict(hidden_size=48, num_hidden_layers=2, num_attention_heads=3, intermediate_size=96,
                    qkv_bias=False, qk_normalization=True, norm_type="rms_norm"),
        llm=dict(hidden_size=48, num_hidden_layers=3, num_attention_heads=6, num_key_value_heads=2,
                 intermediate_size=96, tie_word_embeddings=True, rope_theta=10000.0),
        sam2=_TINY_SAM2_B,
    ),
    "sa2va-1b": dict(
        template="qwen_chat", ps_version="v2", dtype="bfloat16", bpe_vocab=1000, total_vocab=151_674,
        vision=dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096,
                    qkv_bias=True, qk_normalization=False, norm_type="layer_norm", drop_path_rate=0.1),
        llm=dict(hidden_size=896, num_hidden_layers=24, num_attention_heads=14, num_key_value_heads=2,
                 intermediate_size=4864, tie_word_embeddings=True, rope_theta=1000000.0),
        sam2=_HIERA_TINY,
    ),
}

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


# ---------------------------------------------------------------------------------------------
# tokenizer
# ---------------------------------------------------------------------------------------------
def template_tokens(template: str) -> list[str]:
    """`<|...|>` tokens the template's text uses, `<|endoftext|>` first (the pad token)."""
    t = TEMPLATES[template]
    text = " ".join([t.get("SYSTEM", ""), t["INSTRUCTION"], t.get("SUFFIX", ""), *t["STOP_WORDS"]])
    found = ["<|endoftext|>"]
    for tok in re.findall(r"<\|[a-z_]+\|>", text):
        if tok not in found:
            found.append(tok)
    return found


_OBJECTS = ["cube", "block", "bowl", "plate", "mug", "cup", "box", "drawer", "button", "lid", "jar", "bin",
            "towel", "bottle", "can", "star", "cylinder", "triangle", "ring", "peg", "shelf", "tray"]
_COLORS = ["red", "green", "blue", "yellow", "black", "white", "orange", "purple", "pink", "gray", "brown", "cyan"]
_ACTIONS = ["grasp", "move grasped object", "rotate grasped object", "push down", "push forward", "release"]
_PLACES = ["into", "onto", "next to", "left of", "right of", "behind", "in front of", "on top of", "inside"]


def _corpus(seed: int, lines: int = 3000) -> list[str]:
    rng = random.Random(seed)

    def thing() -> str:
        return f"{rng.choice(_COLORS)} {rng.choice(_OBJECTS)}"

    out = [SYSTEM_TEXT.format(actions=", ".join(_ACTIONS))]
    for _ in range(lines):
        a = rng.choice(_ACTIONS)
        kind = rng.random()
        if kind < 0.4:
            out.append(f"{a} <p> {thing()} </p>[SEG].")
        elif kind < 0.7:
            out.append(f"Task: put the {thing()} {rng.choice(_PLACES)} the {thing()}. "
                       f"You have completed the following action plans: {a} {thing()}.")
        else:
            word = "".join(rng.choice("abcdefghijklmnopqrstuvwxyz") for _ in range(rng.randint(2, 9)))
            out.append(f"{word} {rng.randint(0, 999)} {a}, {thing()}; {word.upper()}!")
    return out


def _extend_bpe(tok_json: dict, total: int) -> None:
    """Append synthetic merges (pairs, then triples, of byte-level symbols) until `total` entries."""
    from tokenizers import pre_tokenizers

    model = tok_json["model"]
    vocab: dict[str, int] = model["vocab"]
    merges: list = model["merges"]
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    next_id = max(vocab.values()) + 1

    def add(a: str, b: str) -> bool:
        nonlocal next_id
        if len(vocab) >= total:
            return False
        if a + b not in vocab:
            vocab[a + b] = next_id
            merges.append([a, b])
            next_id += 1
        return True

    pairs = [a + b for a in alphabet for b in alphabet]
    for p in pairs:
        if not add(p[0], p[1]):
            return
    for p in pairs:
        for c in alphabet:
            if not add(p, c):
                return


def build_tokenizer(template: str, bpe_vocab: int, total_vocab: int | None, seed: int):
    """Byte-level BPE + template tokens + Sa2VA tokens; `len == total_vocab` when given."""
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=bpe_vocab, special_tokens=template_tokens(template),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(_corpus(seed), trainer)
    if total_vocab is not None:
        data = json.loads(tok.to_str())
        _extend_bpe(data, total_vocab - len(SA2VA_TOKENS))
        tok = Tokenizer.from_str(json.dumps(data))
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SA2VA_TOKENS])
    if total_vocab is not None and tok.get_vocab_size() != total_vocab:
        raise RuntimeError(f"tokenizer came out with {tok.get_vocab_size()} tokens, wanted {total_vocab}")
    return tok


def _write_tokenizer_files(out_dir: Path, tok, template: str) -> None:
    tok.save(str(out_dir / TOKENIZER_NAME))
    specials = template_tokens(template)
    eos = TEMPLATES[template]["STOP_WORDS"][0]
    added = {str(tok.token_to_id(t)): {"content": t, "lstrip": False, "normalized": False, "rstrip": False,
                                       "single_word": False, "special": True}
             for t in [*specials, *SA2VA_TOKENS]}
    config = {
        "add_prefix_space": False, "added_tokens_decoder": added,
        "additional_special_tokens": [t for t in [*specials, *SA2VA_TOKENS] if t not in ("<|endoftext|>", eos)],
        "bos_token": None, "clean_up_tokenization_spaces": False, "eos_token": eos, "errors": "replace",
        "model_max_length": 32768, "pad_token": "<|endoftext|>", "split_special_tokens": False,
        "tokenizer_class": "PreTrainedTokenizerFast", "unk_token": None,
    }
    (out_dir / "tokenizer_config.json").write_text(json.dumps(config, indent=2) + "\n")
    smap = {"additional_special_tokens": config["additional_special_tokens"], "eos_token": eos, "pad_token": "<|endoftext|>"}
    (out_dir / "special_tokens_map.json").write_text(json.dumps(smap, indent=2) + "\n")


# ---------------------------------------------------------------------------------------------
# config
# ---------------------------------------------------------------------------------------------
def preset_config(preset: str, vocab_size: int, bos_id: int, eos_id: int) -> dict:
    """The `config.json` object for a preset (Sa2VA's key set + the `sam2_config` extension)."""
    if preset not in PRESETS:
        raise KeyError(f"unknown tiny-checkpoint preset {preset!r}; known presets: {', '.join(PRESETS)}")
    p = PRESETS[preset]
    vision = {
        "architectures": ["InternVisionModel"], "attention_dropout": 0.0, "drop_path_rate": 0.0, "dropout": 0.0,
        "hidden_act": "gelu", "image_size": 448, "initializer_factor": 1.0, "initializer_range": 0.02,
        "layer_norm_eps": 1e-6, "model_type": "intern_vit_6b", "num_channels": 3, "patch_size": 14,
        "use_flash_attn": False, **p["vision"],
    }
    llm = {
        "architectures": ["Qwen2ForCausalLM"], "attention_dropout": 0.0, "bos_token_id": bos_id, "eos_token_id": eos_id,
        "hidden_act": "silu", "initializer_range": 0.02, "max_position_embeddings": 32768,
        "max_window_layers": p["llm"]["num_hidden_layers"], "model_type": "qwen2", "rms_norm_eps": 1e-6,
        "rope_scaling": None, "sliding_window": 32768, "torch_dtype": p["dtype"], "use_cache": True,
        "use_sliding_window": False, "vocab_size": vocab_size, **p["llm"],
    }
    cfg = {
        "architectures": ["Sa2VAChatModel"],
        "auto_map": {"AutoConfig": "configuration_sa2va_chat.Sa2VAChatConfig",
                     "AutoModel": "modeling_sa2va_chat.Sa2VAChatModel",
                     "AutoModelForCausalLM": "modeling_sa2va_chat.Sa2VAChatModel"},
        "downsample_ratio": 0.5, "dynamic_image_size": True, "force_image_size": 448,
        "hidden_size": p["llm"]["hidden_size"], "llm_config": llm, "max_dynamic_patch": 12, "min_dynamic_patch": 1,
        "model_type": "sa2va_chat", "pad2square": False, "ps_version": p["ps_version"], "select_layer": -1,
        "template": p["template"], "tie_word_embeddings": False, "torch_dtype": p["dtype"],
        "transformers_version": "4.42.3", "use_backbone_lora": 0, "use_llm_lora": 0, "use_thumbnail": True,
        "vision_config": vision,
    }
    if p["sam2"] is not None:
        cfg["sam2_config"] = Sam2Config(**{k: tuple(v) if isinstance(v, list) else v
                                           for k, v in p["sam2"].items()}).to_dict()
    return cfg


# ---------------------------------------------------------------------------------------------
# weights
# ---------------------------------------------------------------------------------------------
_LAYER_SCALES = ("ls1", "ls2", "gamma")


def _owner_kinds(model: nn.Module) -> dict[str, str]:
    """Module state-dict name -> how to draw it."""
    kinds: dict[str, str] = {}
    for mod_name, mod in model.named_modules():
        prefix = f"{mod_name}." if mod_name else ""
        cls = type(mod).__name__
        for pname, _ in mod.named_parameters(recurse=False):
            full = prefix + pname
            if pname == "bias":
                kinds[full] = "bias"
            elif "Norm" in cls and pname == "weight":
                kinds[full] = "norm"
            elif isinstance(mod, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)) and pname == "weight":
                kinds[full] = "matrix"
            elif pname in _LAYER_SCALES:
                kinds[full] = "scale"
            else:
                kinds[full] = "embedding"  # nn.Embedding rows, class/position embeddings, SAM2 tokens
        for bname, _ in mod.named_buffers(recurse=False):
            kinds[prefix + bname] = "buffer"
    return kinds


def _draw(kind: str, shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    x = torch.randn(shape, generator=gen, dtype=torch.float32)
    if kind == "matrix":
        return x / math.sqrt(max(1, math.prod(shape[1:])))
    if kind == "norm":
        return 1.0 + 0.2 * x
    if kind == "bias":
        return 0.1 * x
    if kind == "scale":
        return 0.5 + 0.2 * x
    if kind == "buffer":
        return x  # SAM's random-Fourier position matrix is N(0, 1) by construction
    return 0.5 * x


def _plant_seg(out: Path, seed: int) -> int | None:
    """Make greedy decoding emit [SEG]: copy the rows of the token the random model emits most.

    Random LLMs fall into an input-independent loop of one or two tokens; giving [SEG] that
    token's input embedding and a 5% larger output row (tied: the shared row, scaled) makes
    the loop run through [SEG], so the mask path is exercised. Returns the token copied.
    """
    from collections import Counter

    import numpy as np
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from .checkpoint import load_checkpoint
    from .reference import torch_plan_step

    ck = load_checkpoint(out)
    rng = np.random.default_rng(seed)
    views = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    step = torch_plan_step(ck, views, "put the red cube in the bowl", max_new_tokens=16)
    skip = set(ck.stop_token_ids) | set(ck.special_token_ids.values())
    counts = Counter(t for t in step.new_token_ids if t not in skip)
    if not counts:
        return None
    like = counts.most_common(1)[0][0]
    seg = ck.special_token_ids["[SEG]"]
    where = {}
    for f in out.glob("*.safetensors"):
        with safe_open(str(f), framework="pt") as st:
            for k in st.keys():
                where[k] = f
    for key, scale in ((EMBED_KEY, 1.05 if ck.config.tie_word_embeddings else 1.0), (HEAD_KEY, 1.05)):
        if key not in where:
            continue  # tied head: not stored
        tensors = load_file(where[key])
        tensors[key][seg] = scale * tensors[key][like]
        save_file(tensors, where[key], metadata={"format": "pt"})
    return like


def write_tiny_checkpoint(out_dir: str | Path, preset: str = "tiny-a", *, seed: int = 0, shards: int = 1,
                          plant_seg: bool | None = None) -> Path:
    """Write a random-weight checkpoint of `preset` into `out_dir` (created; must be empty if it exists).

    `plant_seg` (default: on for the tiny presets, off for `sa2va-1b`) makes the model emit [SEG]
    (see `_plant_seg`); config.json then records the copied token under `gondola_tiny`.
    """
    if preset not in PRESETS:
        raise KeyError(f"unknown tiny-checkpoint preset {preset!r}; known presets: {', '.join(PRESETS)}")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not empty; refusing to mix checkpoints")
    out.mkdir(parents=True, exist_ok=True)
    p = PRESETS[preset]

    tok = build_tokenizer(p["template"], p["bpe_vocab"], p["total_vocab"], seed)
    stop = TEMPLATES[p["template"]]["STOP_WORDS"][0]
    cfg_dict = preset_config(preset, tok.get_vocab_size(), tok.token_to_id("<|endoftext|>"), tok.token_to_id(stop))
    config = GondolaConfig.from_dict(copy.deepcopy(cfg_dict), source=f"preset {preset}")
    model = build_empty_planner(config)
    kinds = _owner_kinds(model)
    dtype = _DTYPES[p["dtype"]]
    specs = checkpoint_specs(model, dtype)
    gen = torch.Generator().manual_seed(seed)

    def produce(spec: TensorSpec) -> torch.Tensor:
        kind = kinds[from_checkpoint_name(spec.name)]
        return _draw(kind, spec.shape, gen).to(spec.dtype)

    try:
        write_checkpoint_weights(out, specs, produce, shards=shards)
        (out / CONFIG_NAME).write_text(json.dumps(cfg_dict, indent=2, sort_keys=True) + "\n")
        _write_tokenizer_files(out, tok, p["template"])
        if plant_seg is None:
            plant_seg = p["total_vocab"] is None  # the tiny presets; running the 1B model here would be slow
        like = _plant_seg(out, seed) if plant_seg else None
        cfg_dict["gondola_tiny"] = {"preset": preset, "seed": seed, "seg_like_token": like}  # kept as an unknown key
        (out / CONFIG_NAME).write_text(json.dumps(cfg_dict, indent=2, sort_keys=True) + "\n")
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)  # never leave a half-written checkpoint behind
        raise
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Write a random-weight Gondola checkpoint (Sa2VA layout).")
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--preset", default="tiny-a", choices=sorted(PRESETS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shards", type=int, default=1)
    ap.add_argument("--plant-seg", dest="plant_seg", action=argparse.BooleanOptionalAction, default=None,
                    help="make greedy decoding emit [SEG] (default: on for tiny presets)")
    args = ap.parse_args(argv)
    path = write_tiny_checkpoint(args.out_dir, args.preset, seed=args.seed, shards=args.shards, plant_seg=args.plant_seg)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
