"""The action vocabulary's CLIP text-token embeddings, computed once at export (the runtime has no
text encoder).

As 3D-LOTUS++'s `ClipEncoder.forward_text(action, use_prompt=False, output_hidden_states=True)`:
the tokenizer on the bare action name (`padding=True, truncation=True, max_length=77`, one text, so
no padding), then `text_model(...).last_hidden_state[0]`: every token, start and end included.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

DEFAULT_CLIP = "openai/clip-vit-base-patch32"
# The action names 3D-LOTUS++ was trained on (assets/taskvars_target_label_zrange.json); `release`
# never reaches the network.
DEFAULT_ACTIONS = (
    "grasp", "move grasped object", "move grasped object up", "move grasped object down",
    "move grasped object out", "rotate grasped object", "push down", "push forward",
)


@dataclass(frozen=True)
class TextEmbeddings:
    embeds: np.ndarray  # (ΣL, H) float32, the actions' tokens concatenated
    actions: tuple[dict, ...]  # {"name", "offset", "length"} per action
    encoder: str

    def of(self, name: str) -> np.ndarray:
        for a in self.actions:
            if a["name"] == name:
                return self.embeds[a["offset"] : a["offset"] + a["length"]]
        raise KeyError(name)


def load_text_table(path: str | Path) -> TextEmbeddings:
    """Token embeddings trained with the policy instead of a CLIP encoder (train/train_policy.py's
    `policy_text.npz`: `embeds` (ΣL, D) float32, `actions`, `offset`, `length`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--text {path}: no such file (train/train_policy.py writes policy_text.npz)")
    z = np.load(path, allow_pickle=False)
    try:
        embeds, names, offset, length = z["embeds"], z["actions"], z["offset"], z["length"]
    except KeyError as e:
        raise ValueError(f"{path}: missing array {e.args[0]!r} (expected embeds, actions, offset, length)") from None
    if embeds.ndim != 2 or not (len(names) == len(offset) == len(length)) or len(names) == 0:
        raise ValueError(f"{path}: embeds {embeds.shape}, {len(names)} actions, {len(offset)} offsets, "
                         f"{len(length)} lengths do not fit together")
    entries = []
    for n, o, ln in zip(names, offset, length):
        if o < 0 or ln < 1 or o + ln > len(embeds):
            raise ValueError(f"{path}: action {str(n)!r} rows {o}..{o + ln} outside the {len(embeds)} rows")
        entries.append({"name": str(n), "offset": int(o), "length": int(ln)})
    return TextEmbeddings(np.ascontiguousarray(embeds, np.float32), tuple(entries), f"learned:{path.name}")


def load_clip_text(path: str | Path):
    """(tokenizer, CLIPTextModel) from a local directory (no downloads)."""
    from transformers import AutoTokenizer, CLIPTextModel

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"--clip {path}: not a directory (a local copy of {DEFAULT_CLIP} or a tiny CLIP "
                                "written by export.lotus.tiny.write_tiny_clip)")
    tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
    model = CLIPTextModel.from_pretrained(path, local_files_only=True).eval()
    return tok, model


@torch.no_grad()
def text_embeddings(tokenizer, text_model, actions: Sequence[str], encoder: str = DEFAULT_CLIP) -> TextEmbeddings:
    if len(set(actions)) != len(actions) or not actions:
        raise ValueError(f"actions must be a non-empty list of distinct names, got {list(actions)}")
    rows, entries, offset = [], [], 0
    for name in actions:
        enc = tokenizer(name, padding=True, truncation=True, return_tensors="pt", max_length=77)
        out = text_model(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"], return_dict=True)
        e = out.last_hidden_state[0].float().numpy()
        rows.append(e)
        entries.append({"name": name, "offset": offset, "length": int(e.shape[0])})
        offset += e.shape[0]
    return TextEmbeddings(np.ascontiguousarray(np.concatenate(rows), np.float32), tuple(entries), encoder)
