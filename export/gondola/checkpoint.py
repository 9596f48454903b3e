"""Load a local Sa2VA-layout checkpoint directory into a `GondolaPlanner` (CPU, fp32, eval).

Expected files (the layout Sa2VA's `convert_to_hf.py` + `save_pretrained` write):
`config.json`; `model.safetensors`, or `model-0000i-of-0000n.safetensors` shards with
`model.safetensors.index.json`; `tokenizer.json` (HF `tokenizers` JSON; `tokenizer_config.json`
and `special_tokens_map.json` may be present and are not needed). Local paths only: nothing is
ever fetched from a hub.

Strict: every tensor the model has must be in the files and every tensor in the files must be
used, with the shape the config implies; the error lists the offenders and the file. Two
name rules apply: Sa2VA's `.g_weight` is the `sam2` package's `.gamma`, and with
`tie_word_embeddings` the file may omit `language_model.lm_head.weight` (if present it must
equal the input embedding). The LLM's `vocab_size` may exceed the tokenizer's size (padding
rows, as real Qwen2 checkpoints have) but not fall short of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from tokenizers import Tokenizer

from gondola_rt.bundle import ChatTemplate
from gondola_rt.planner.prompt import IMG_CONTEXT, IMG_END, IMG_START

from .config import GondolaConfig
from export.gondola.meta_weights import empty_weights, meta_parameters
from .model import GondolaPlanner
from .safetensors_io import TensorSpec, weight_files
from .sam2_model import from_checkpoint_name, to_checkpoint_name
from .templates import chat_template

CONFIG_NAME = "config.json"
TOKENIZER_NAME = "tokenizer.json"
SEG_TOKEN = "[SEG]"
SPECIAL_TOKENS = (SEG_TOKEN, "<p>", "</p>", IMG_START, IMG_END, IMG_CONTEXT)
LM_HEAD = "language_model.lm_head.weight"
EMBED = "language_model.model.embed_tokens.weight"
_SHOW = 20  # names listed in an error before "... and N more"

Progress = Callable[[str], None]


class CheckpointError(ValueError):
    """The checkpoint's files do not match its config (tensors, shapes, tokenizer)."""


@dataclass
class LoadedCheckpoint:
    model: GondolaPlanner
    config: GondolaConfig
    path: Path
    tokenizer: Tokenizer
    tokenizer_file: Path
    template: ChatTemplate
    special_token_ids: dict[str, int]
    stop_token_ids: list[int]


def build_empty_planner(config: GondolaConfig) -> GondolaPlanner:
    """The planner with every parameter on the meta device (buffers real); load or fill it next."""
    with empty_weights():
        model = GondolaPlanner(config)
    return model.eval()


def expected_tensors(model: GondolaPlanner) -> dict[str, tuple[str, torch.Size]]:
    """Checkpoint name -> (module state-dict name, shape), in module order; lm_head included."""
    out: dict[str, tuple[str, torch.Size]] = {}
    for name, t in model.state_dict(keep_vars=True).items():
        out[to_checkpoint_name(name)] = (name, t.shape)
    return out


def checkpoint_specs(model: GondolaPlanner, dtype: torch.dtype = torch.float32) -> list[TensorSpec]:
    """What a writer stores: every expected tensor, less the tied lm_head (as safetensors dedup does)."""
    tied = model.config.tie_word_embeddings
    return [TensorSpec(k, tuple(shape), dtype) for k, (_, shape) in expected_tensors(model).items()
            if not (tied and k == LM_HEAD)]


def _listing(names: list[str], where: dict[str, Path] | None = None) -> str:
    shown = [f"{n} (in {where[n].name})" if where else n for n in names[:_SHOW]]
    more = f" ... and {len(names) - _SHOW} more" if len(names) > _SHOW else ""
    return ", ".join(shown) + more


def _check_keys(path: Path, expected: dict[str, tuple[str, torch.Size]], where: dict[str, Path], tied: bool) -> None:
    optional = {LM_HEAD} if tied else set()
    missing = [k for k in expected if k not in where and k not in optional]
    unexpected = sorted(k for k in where if k not in expected)
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} tensor(s) the config needs are missing from the weight files: {_listing(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} tensor(s) in the weight files are not part of the model: {_listing(unexpected, where)}")
        raise CheckpointError(f"checkpoint {path}: " + "; ".join(parts))


def _read_tensors(expected: dict[str, tuple[str, torch.Size]], where: dict[str, Path], config_file: Path,
                  progress: Progress | None) -> dict[str, torch.Tensor]:
    from safetensors import safe_open

    state: dict[str, torch.Tensor] = {}
    by_file: dict[Path, list[str]] = {}
    for k, f in where.items():
        by_file.setdefault(f, []).append(k)
    for i, (f, keys) in enumerate(sorted(by_file.items())):
        if progress:
            progress(f"reading {f.name} ({i + 1}/{len(by_file)}, {len(keys)} tensors)")
        with safe_open(str(f), framework="pt") as st:
            for k in keys:
                module_name, shape = expected[k]
                got = tuple(st.get_slice(k).get_shape())
                if got != tuple(shape):
                    raise CheckpointError(f"{f}: tensor {k!r} has shape {list(got)}, but {config_file} implies {list(shape)}")
                t = st.get_tensor(k)
                state[module_name] = t.to(torch.float32) if t.is_floating_point() else t
    return state


def _load_tokenizer(path: Path, config: GondolaConfig, template: ChatTemplate) -> tuple[Tokenizer, Path, dict[str, int], list[int]]:
    tok_file = path / TOKENIZER_NAME
    if not tok_file.is_file():
        raise FileNotFoundError(
            f"tokenizer file {tok_file} not found (expected the Hugging Face `tokenizers` JSON; a checkpoint with only "
            f"vocab.json/merges.txt can be converted with transformers' AutoTokenizer(...).save_pretrained)")
    try:
        tok = Tokenizer.from_file(str(tok_file))
    except Exception as e:  # the Rust side raises a bare Exception
        raise CheckpointError(f"{tok_file}: not a readable tokenizers JSON: {e}") from e

    def single_id(token: str, role: str) -> int:
        tid = tok.token_to_id(token)
        if tid is None:
            raise CheckpointError(f"{tok_file}: {role} {token!r} is not in the tokenizer")
        ids = tok.encode(token, add_special_tokens=False).ids
        if ids != [tid]:
            raise CheckpointError(f"{tok_file}: {role} {token!r} (id {tid}) is not an added token: text "
                                  f"{token!r} encodes to {ids}, so the prompt would not carry it")
        return tid

    special = {t: single_id(t, "special token") for t in SPECIAL_TOKENS}
    stops = [single_id(w, f"stop word of template {template.name!r}") for w in template.stop_words]
    size = tok.get_vocab_size(with_added_tokens=True)
    if size > config.vocab_size:
        raise CheckpointError(f"{tok_file} has {size} tokens but {config.source} llm_config.vocab_size is "
                              f"{config.vocab_size}: ids past the embedding table")
    return tok, tok_file, special, stops


def load_checkpoint(path: str | Path, *, progress: Progress | None = None) -> LoadedCheckpoint:
    """Load `path` (a local directory); `progress(message)` is called between stages."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"checkpoint directory {path} does not exist (expected a directory with "
                                f"{CONFIG_NAME}, model*.safetensors and {TOKENIZER_NAME})")
    config_file = path / CONFIG_NAME
    config = GondolaConfig.from_file(config_file)
    template = chat_template(config.template)
    tokenizer, tok_file, special, stops = _load_tokenizer(path, config, template)

    try:
        where = weight_files(path)
    except ValueError as e:
        raise CheckpointError(str(e)) from e
    if progress:
        progress(f"building the model ({config.source})")
    model = build_empty_planner(config)
    expected = expected_tensors(model)
    tied = config.tie_word_embeddings
    _check_keys(path, expected, where, tied)
    state = _read_tensors(expected, where, config_file, progress)

    head, embed = expected[LM_HEAD][0], expected[EMBED][0]
    if tied:
        if head in state and not torch.equal(state[head], state[embed]):
            raise CheckpointError(f"{where[LM_HEAD]}: {LM_HEAD} differs from {EMBED}, but {config.source} "
                                  f"sets llm_config.tie_word_embeddings (the file's lm_head would be dropped)")
        state[head] = state[embed]
    model.load_state_dict(state, strict=True, assign=True)
    if tied:
        model.language_model.lm_head.weight = model.language_model.model.embed_tokens.weight
    left = meta_parameters(model)
    if left:  # a module attribute the state dict does not reach; would be a bug here, not in the file
        raise CheckpointError(f"checkpoint {path}: tensors never loaded: {_listing(left)}")
    for p in model.parameters():
        p.requires_grad_(False)
    model.eval()
    if progress:
        progress(f"loaded {len(where)} tensors from {path}")
    return LoadedCheckpoint(model=model, config=config, path=path, tokenizer=tokenizer, tokenizer_file=tok_file,
                            template=template, special_token_ids=special, stop_token_ids=stops)


def package_name(checkpoint_name: str) -> str:
    """Module state-dict name for a checkpoint tensor name (the g_weight rule)."""
    return from_checkpoint_name(checkpoint_name)
