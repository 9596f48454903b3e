"""Random-weight 3D-LOTUS++ motion planners and a tiny CLIP text encoder, for tests and benchmarks.

`write_policy_checkpoint(out_dir, preset, seed)` writes what a released run leaves behind:
`model.pt` (the state dict, torch.save) and `config.yaml` (the training config layout,
`MODEL.ptv3_config` / `MODEL.action_config` / `TRAIN_DATASET`). Presets:

- `tiny`: 5 stages of widths 16..48, patch 16 (so padding and several patches happen at a few
  hundred points), 8-d label embedding, 32-d text; exports and runs in about a second;
- `released`: the released 3D-LOTUS++ widths (68.7 M parameters), for the full-size parity test and
  the benchmark.

`write_tiny_clip(out_dir, hidden, seed)` writes a random `CLIPTextModel` (2 layers) and a CLIP-style
tokenizer built locally (a byte-level BPE trained on the action vocabulary with `<|startoftext|>` /
`<|endoftext|>` around every text), loadable with `CLIPTextModel.from_pretrained` /
`AutoTokenizer.from_pretrained`, the way the export loads the real `openai/clip-vit-base-patch32`.

Weights: `export.lotus.model.randomize` (every tensor drawn from one seeded generator, nothing at its
constant default), optionally scaled up (`scale`) so that random position logits have usable margins.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from export.lotus.config import ActionConfig, LotusConfig, PTv3Config, released

from export.lotus.clip_text import DEFAULT_ACTIONS as ACTION_VOCAB

PRESETS = ("tiny", "released")


def preset_config(preset: str) -> LotusConfig:
    if preset == "released":
        return released()
    if preset == "tiny":
        p = PTv3Config(enc_channels=(16, 16, 32, 32, 48), enc_num_head=(2, 2, 4, 4, 4),
                       enc_patch_size=(16, 16, 16, 16, 16), dec_channels=(16, 16, 32, 32),
                       dec_num_head=(2, 2, 4, 4), dec_patch_size=(16, 16, 16, 16), ctx_channels=32)
        a = ActionConfig(context_channels=32, pc_label_channels=8, traj_embed_size=8, txt_ft_size=32)
        return LotusConfig(p, a).validate()
    raise ValueError(f"unknown policy preset {preset!r} (known: {', '.join(PRESETS)})")


def build_policy(preset: str = "tiny", seed: int = 0, scale: float = 1.0):
    from export.lotus.model import MotionPlannerPTV3CA, randomize

    model = MotionPlannerPTV3CA(preset_config(preset))
    return randomize(model, seed, scale).eval()


def write_config_yaml(cfg: LotusConfig, path: Path) -> Path:
    import yaml

    path.write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    return path


def write_policy_checkpoint(out_dir: str | Path, preset: str = "tiny", seed: int = 0, scale: float = 1.0) -> Path:
    """Writes `model.pt` and `config.yaml` into out_dir; returns the checkpoint file."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = build_policy(preset, seed, scale)
    ckpt = out / "model.pt"
    torch.save(model.state_dict(), ckpt)
    write_config_yaml(model.config, out / "config.yaml")
    return ckpt


def _train_tokenizer(texts: list[str]):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers

    tok = Tokenizer(models.BPE(unk_token="<|endoftext|>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=300, special_tokens=["<|startoftext|>", "<|endoftext|>"],
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(texts * 4, trainer)
    bos, eos = tok.token_to_id("<|startoftext|>"), tok.token_to_id("<|endoftext|>")
    tok.post_processor = processors.TemplateProcessing(
        single="<|startoftext|> $A <|endoftext|>", special_tokens=[("<|startoftext|>", bos), ("<|endoftext|>", eos)])
    return tok


def write_tiny_clip(out_dir: str | Path, hidden: int = 32, seed: int = 0) -> Path:
    """A random CLIP text encoder (`hidden` wide, 2 layers) + a locally trained tokenizer."""
    from transformers import CLIPTextConfig, CLIPTextModel, PreTrainedTokenizerFast

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    texts = [*ACTION_VOCAB, "release", "move grasped object in", "open the drawer", "put the cube in the bowl"]
    tok = PreTrainedTokenizerFast(tokenizer_object=_train_tokenizer(texts), bos_token="<|startoftext|>",
                                  eos_token="<|endoftext|>", pad_token="<|endoftext|>", unk_token="<|endoftext|>",
                                  model_max_length=77)
    tok.save_pretrained(out)
    heads = 4 if hidden % 4 == 0 else 1
    cfg = CLIPTextConfig(vocab_size=len(tok), hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=2,
                         num_attention_heads=heads, max_position_embeddings=77, projection_dim=hidden,
                         bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id)
    torch.manual_seed(seed)
    model = CLIPTextModel(cfg).eval()
    model.save_pretrained(out)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.lotus.tiny", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="directory for model.pt + config.yaml")
    p.add_argument("--preset", choices=PRESETS, default="tiny")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scale", type=float, default=1.0, help="scale of the random matrices")
    p.add_argument("--clip", type=Path, default=None, help="also write a tiny CLIP text encoder here")
    args = p.parse_args(argv)
    ckpt = write_policy_checkpoint(args.out, args.preset, args.seed, args.scale)
    print(f"wrote {ckpt} and {ckpt.with_name('config.yaml')}")
    if args.clip is not None:
        hidden = preset_config(args.preset).action.txt_ft_size
        print(f"wrote a tiny CLIP text encoder ({hidden}-d) to {write_tiny_clip(args.clip, hidden, args.seed)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["ACTION_VOCAB", "PRESETS", "build_policy", "preset_config", "write_policy_checkpoint",
           "write_tiny_clip"]
