"""The three `gondola-rt data build` datasets as training samples, tokenised as the runtime prompts.

A dataset folder holds `planning.jsonl`, `referring.jsonl` and `long_horizon.jsonl` (one JSON
line per keystep: the view image paths, the conversation, the masks of each [SEG] phrase as
COCO RLE; docs/datasets.md). Here each line becomes a `Sample` of chat turns:

- planning / long-horizon: one turn, the human text with each `<image>` line replaced by the
  view's `<img><IMG_CONTEXT>*n</img>` slot, which is then exactly the text
  `gondola_rt.planner.prompt.build_prompt` gives the runtime planner;
- referring: the line's objects in chunks of `refer_chunk` turns ("Please segment one of the X."
  -> "Sure, [SEG]."), the image slots in the first turn.

Tokens: each user turn is `template.wrap(text)` (no label), each answer is the answer text plus
the template's suffix (the stop word the runtime stops on), labelled; turns are joined by the
template's separator. Views are resized once (PIL bicubic, as the runtime) and kept as uint8.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from PIL import Image

from gondola_rt.data import rle
from gondola_rt.planner.prompt import IMG_CONTEXT, ChatTemplate, image_slots
from gondola_rt.planner.preprocess import _normalise

IMAGE_TOKEN = "<image>"
DATASETS = ("planning", "referring", "long_horizon")
IGNORE = -100


class DataError(ValueError):
    pass


@dataclass
class Sample:
    dataset: str
    id: str
    images: tuple[str, ...]            # view image paths, relative to the dataset root
    turns: list[tuple[str, str]]       # (user text with <image> lines, answer text)
    masks: list[list[dict]]            # per [SEG] in text order: one RLE per view
    plan: dict | None = None           # planning / long-horizon: action, object_phrase, location_phrase
    task: str = ""
    phrases: list[str] = field(default_factory=list)  # per [SEG] in text order: the phrase it grounds


@dataclass
class Frames:
    """View images of a dataset folder, resized to `size` once and kept as uint8 (K,S,S,3)."""

    root: Path
    size: int
    cache: dict[tuple[str, ...], np.ndarray] = field(default_factory=dict)

    def get(self, images: Sequence[str]) -> np.ndarray:
        key = tuple(images)
        if key not in self.cache:
            views = []
            for rel in key:
                path = self.root / rel
                if not path.is_file():
                    raise DataError(f"{path}: view image named by a dataset line is missing (rebuild the dataset)")
                img = Image.open(path).convert("RGB")
                views.append(np.asarray(img.resize((self.size, self.size), Image.Resampling.BICUBIC)))
            self.cache[key] = np.stack(views)
        return self.cache[key]


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise DataError(f"{path} not found (expected a dataset folder written by `gondola-rt data build`)")
    out = []
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if line.strip():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise DataError(f"{path}:{n}: not JSON ({e})") from e
    return out


def _plan_sample(line: dict, path: Path) -> Sample:
    conv = line.get("conversations") or []
    if len(conv) != 2 or conv[0].get("from") != "human" or conv[1].get("from") != "gpt":
        raise DataError(f"{path}: line {line.get('id')!r}: 'conversations' must be one human and one gpt turn")
    return Sample(dataset=line["dataset"], id=line["id"], images=tuple(line["images"]),
                  turns=[(conv[0]["value"], conv[1]["value"])], masks=[m["rle"] for m in line.get("masks", [])],
                  plan=dict(line["plan"]), task=line.get("task", ""),
                  phrases=[m.get("phrase", "") for m in line.get("masks", [])])


def _refer_samples(line: dict, chunk: int) -> list[Sample]:
    objects = line["objects"]
    out = []
    for start in range(0, len(objects), chunk):
        part = objects[start:start + chunk]
        turns = []
        for i, o in enumerate(part):
            q = f"Please segment one of the {o['name']}."
            turns.append((((IMAGE_TOKEN + "\n") * len(line["images"]) if i == 0 else "") + q, "Sure, [SEG]."))
        out.append(Sample(dataset="referring", id=f"{line['id']}#{start}", images=tuple(line["images"]),
                          turns=turns, masks=[o["rle"] for o in part], task=line.get("task", ""),
                          phrases=[o["name"] for o in part]))
    return out


def load_samples(root: str | Path, datasets: Sequence[str] = DATASETS, *, refer_chunk: int = 2) -> dict[str, list[Sample]]:
    """The samples of each dataset in `root` (a `gondola-rt data build` folder)."""
    root = Path(root)
    out: dict[str, list[Sample]] = {}
    for name in datasets:
        if name not in DATASETS:
            raise DataError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
        path = root / f"{name}.jsonl"
        lines = _read_jsonl(path)
        if name == "referring":
            out[name] = [s for line in lines for s in _refer_samples(line, refer_chunk)]
        else:
            out[name] = [_plan_sample(line, path) for line in lines]
    return out


def phrase_words(phrase: str) -> list[str]:
    """The words of a grounded phrase ("lime cube" -> lime, cube): the auxiliary phrase loss's classes."""
    return [w for w in phrase.lower().replace(".", " ").split() if w]


def word_vocabulary(samples: dict[str, list[Sample]]) -> list[str]:
    """Every word of every [SEG] phrase of the training set, sorted (a stable class order)."""
    return sorted({w for group in samples.values() for s in group for p in s.phrases for w in phrase_words(p)})


def corpus(samples: dict[str, list[Sample]]) -> list[str]:
    """Every text the model reads or writes (the tokenizer's training text)."""
    texts = []
    for group in samples.values():
        for s in group:
            for user, answer in s.turns:
                texts.append(user.replace(IMAGE_TOKEN + "\n", ""))
                texts.append(answer)
    return texts


@dataclass
class Encoded:
    ids: list[int]
    labels: list[int]


def encode(sample: Sample, tok, template: ChatTemplate, num_image_tokens: int) -> Encoded:
    """Token ids and labels (answers and their stop word labelled, the rest IGNORE)."""
    ids: list[int] = []
    labels: list[int] = []
    block = IMAGE_TOKEN + "\n"
    sep = "\n"
    for i, (user, answer) in enumerate(sample.turns):
        k = user.count(block)
        if k:
            head = block * k
            if not user.startswith(head):
                raise DataError(f"sample {sample.id}: the <image> lines must open the first turn")
            user = image_slots(k, num_image_tokens) + user[len(head):]
        prompt = (sep if i else "") + template.wrap(user)
        p_ids = tok.encode(prompt, add_special_tokens=False).ids
        a_ids = tok.encode(answer + template.suffix, add_special_tokens=False).ids
        ids += p_ids + a_ids
        labels += [IGNORE] * len(p_ids) + a_ids
    return Encoded(ids, labels)


@dataclass
class Batch:
    input_ids: torch.Tensor        # [B,S]
    attention_mask: torch.Tensor   # [B,S]
    labels: torch.Tensor           # [B,S]
    vision: torch.Tensor           # [B*K,3,I,I]
    seg_sample: list[int]          # sample index of each [SEG] (text order)
    seg_phrases: list[str]         # the phrase of each [SEG], same order
    sam_views: list[list[int]]     # per sample: the views whose masks are supervised ([] = none)
    sam: torch.Tensor | None       # [sum views,3,J,J] the selected views, sample-major
    gt: torch.Tensor | None        # [P,V,H,W] float ground truth of each [SEG] on its sample's views
    samples: list[Sample]

    def to(self, device: torch.device | str) -> "Batch":
        for name in ("input_ids", "attention_mask", "labels", "vision", "sam", "gt"):
            t = getattr(self, name)
            if t is not None:
                setattr(self, name, t.to(device))
        return self


def collate(samples: Sequence[Sample], encoded: Sequence[Encoded], frames_vit: Frames, frames_sam: Frames, *,
            seg_id: int, pad_id: int, vit_norm: tuple, sam_norm: tuple, mask_views: int | None,
            rng: random.Random) -> Batch:
    """Right-padded ids; ViT pixels of every view; SAM2 pixels and masks of `mask_views` random views
    of each sample that has a [SEG] (None: all views)."""
    S = max(len(e.ids) for e in encoded)
    B = len(samples)
    ids = torch.full((B, S), pad_id, dtype=torch.long)
    att = torch.zeros((B, S), dtype=torch.long)
    lab = torch.full((B, S), IGNORE, dtype=torch.long)
    for b, e in enumerate(encoded):
        ids[b, :len(e.ids)] = torch.tensor(e.ids)
        att[b, :len(e.ids)] = 1
        lab[b, :len(e.labels)] = torch.tensor(e.labels)
    vit = np.concatenate([frames_vit.get(s.images) for s in samples])
    vision = torch.from_numpy(_normalise(vit, *vit_norm))
    seg_sample, seg_phrases, sam_views, sam_px, gts = [], [], [], [], []
    for b, (s, e) in enumerate(zip(samples, encoded)):
        n_seg = e.ids.count(seg_id)
        if n_seg != len(s.masks):
            raise DataError(f"sample {s.id}: {n_seg} [SEG] tokens but {len(s.masks)} masks")
        seg_sample += [b] * n_seg
        seg_phrases += list(s.phrases) if len(s.phrases) == n_seg else [""] * n_seg
        if not n_seg:
            sam_views.append([])
            continue
        k = len(s.images)
        views = list(range(k)) if mask_views is None or mask_views >= k else sorted(rng.sample(range(k), mask_views))
        sam_views.append(views)
        sam_px.append(frames_sam.get(s.images)[views])
        for m in s.masks:
            gts.append(np.stack([rle.decode(m[v]) for v in views]))
    sam = torch.from_numpy(_normalise(np.concatenate(sam_px), *sam_norm)) if sam_px else None
    if gts and len({g.shape for g in gts}) != 1:
        raise DataError("masks of one batch differ in view count or size; use one camera layout per dataset")
    gt = torch.from_numpy(np.stack(gts).astype(np.float32)) if gts else None
    return Batch(ids, att, lab, vision, seg_sample, seg_phrases, sam_views, sam, gt, list(samples))


def count_image_context(ids: Sequence[int], ctx_id: int) -> int:
    return sum(1 for t in ids if t == ctx_id)


__all__ = ["Sample", "Frames", "load_samples", "corpus", "encode", "collate", "Batch", "IMG_CONTEXT",
           "phrase_words", "word_vocabulary"]
