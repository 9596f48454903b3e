"""A tiny dataset folder in the `gondola-rt data build` layout, written without the simulator.

Two views of 64x64 px per keystep: a grey table with a red and a blue square at seeded places.
Each episode is "pick up the <color> cube": `Grasp the <p> <color> cube </p>[SEG].` (the square's
mask in both views) then `Move the grasped object up.` Lines are built with the data package's
own prompt text (`gondola_rt.data.records.prompt_text`) and RLE, as the real builder writes them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from gondola_rt.data import rle
from gondola_rt.data.records import prompt_text
from gondola_rt.loop.plan_text import format_plan, history_text

VIEWS = ("front", "wrist")
SIZE = 64
COLORS = {"red": (220, 30, 30), "blue": (30, 30, 220)}


def _frame(rng: np.random.Generator) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    rgb = np.full((len(VIEWS), SIZE, SIZE, 3), 128, np.uint8)
    masks = {c: np.zeros((len(VIEWS), SIZE, SIZE), bool) for c in COLORS}
    for v in range(len(VIEWS)):
        spots = rng.choice(6, size=2, replace=False)
        for color, spot in zip(COLORS, spots):
            y, x = 6 + 18 * (spot // 3), 6 + 18 * (spot % 3)
            rgb[v, y:y + 12, x:x + 12] = COLORS[color]
            masks[color][v, y:y + 12, x:x + 12] = True
    return rgb, masks


def write_dataset(root: Path, episodes: int = 4, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    planning, referring = [], []
    for e in range(episodes):
        color = list(COLORS)[e % len(COLORS)]
        instruction = f"pick up the {color} cube"
        rel = f"episodes/pick_cube+0/seed{e:04d}"
        d = root / rel
        (d / "rgb").mkdir(parents=True)
        (d / "depth").mkdir()
        steps = [("grasp", f"{color} cube", None), ("move grasped object up", None, None)]
        (d / "meta.json").write_text(json.dumps({"plan": [
            {"action": a, "object_phrase": o, "location_phrase": loc} for a, o, loc in steps]}))
        for k, (action, obj, loc) in enumerate(steps):
            rgb, masks = _frame(rng)
            images, depths = [], []
            for v, view in enumerate(VIEWS):
                Image.fromarray(rgb[v]).save(d / f"rgb/k{k:02d}_{view}.png")
                Image.fromarray(np.full((SIZE, SIZE), 800, np.uint16)).save(d / f"depth/k{k:02d}_{view}.png")
                images.append(f"{rel}/rgb/k{k:02d}_{view}.png")
                depths.append(f"{rel}/depth/k{k:02d}_{view}.png")
            history = [history_text(*steps[i]) for i in range(k)]
            target = format_plan(action, obj, loc)
            base = {"id": f"{rel}/k{k:02d}", "variation": "pick_cube+0", "task": "pick_cube", "level": 1,
                    "episode": rel, "views": list(VIEWS), "keystep": k, "images": images}
            planning.append({**base, "dataset": "planning", "depth": depths, "instruction": instruction,
                             "history": history, "plan": {"action": action, "object_phrase": obj,
                                                          "location_phrase": loc, "text": target},
                             "conversations": [{"from": "human", "value": prompt_text(instruction, history, len(VIEWS))},
                                               {"from": "gpt", "value": target}],
                             "masks": ([{"role": "object", "label": 2, "phrase": obj, "names": ["cube"],
                                         "rle": [rle.encode(m) for m in masks[color]]}] if obj else [])})
            referring.append({**base, "dataset": "referring",
                              "objects": [{"name": f"{c} cube", "rle": [rle.encode(m) for m in masks[c]]}
                                          for c in COLORS]})
    for name, lines in (("planning", planning), ("referring", referring),
                        ("long_horizon", [{**line, "dataset": "long_horizon"} for line in planning])):
        with open(root / f"{name}.jsonl", "w", encoding="utf-8") as f:
            for line in lines:
                f.write(json.dumps(line) + "\n")
    return root
