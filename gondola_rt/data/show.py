"""`gondola-rt data show DIR --out grid.png`: a PNG grid of dataset samples (Pillow).

One row per sample (seeded choice), one column per view, the masks drawn over the images (the
plan's object red, its location blue; a referring line's expressions in turn colours), the
instruction, history and answer written above the row.
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np

from gondola_rt.errors import DatasetError
from gondola_rt.data import rle

COLORS = ((230, 40, 40), (40, 90, 240), (40, 200, 60), (240, 200, 30), (200, 60, 220), (30, 210, 210))
CAPTION_LINES = 3


def _overlay(img: np.ndarray, mask: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    out = img.astype(np.float32)
    out[mask] = 0.45 * out[mask] + 0.55 * np.asarray(color, np.float32)
    return out.astype(np.uint8)


def render_grid(root: str | Path, out: str | Path, dataset: str = "planning", samples: int = 6, seed: int = 0,
                tile: int = 192) -> Path:
    from PIL import Image, ImageDraw

    root, out = Path(root), Path(out)
    path = root / f"{dataset}.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (datasets: planning, referring, long_horizon)")
    lines = [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines() if x.strip()]
    if not lines:
        raise DatasetError(f"{path} has no lines to show")
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(lines), size=min(samples, len(lines)), replace=False).tolist())
    views = max(len(lines[i]["images"]) for i in pick)
    cap_h = 14 * CAPTION_LINES + 6
    grid = Image.new("RGB", (views * tile, len(pick) * (tile + cap_h)), (255, 255, 255))
    draw = ImageDraw.Draw(grid)
    for r, i in enumerate(pick):
        line = lines[i]
        y0 = r * (tile + cap_h)
        if dataset == "referring":
            masks = [(o["rle"], COLORS[k % len(COLORS)]) for k, o in enumerate(line["objects"])]
            text = f"{line['id']}: " + "; ".join(o["name"] for o in line["objects"])
        else:
            masks = [(m["rle"], COLORS[0] if m["role"] == "object" else COLORS[1]) for m in line["masks"]]
            hist = ", ".join(line["history"]) or "-"
            text = f"{line['id']} | {line['instruction']} | done: {hist} | next: {line['plan']['text']}"
        for k, wrapped in enumerate(textwrap.wrap(text, width=max(20, views * tile // 7))[:CAPTION_LINES]):
            draw.text((4, y0 + 2 + 14 * k), wrapped, fill=(0, 0, 0))
        for v, rel in enumerate(line["images"]):
            img = np.asarray(Image.open(root / rel).convert("RGB"))
            for rles, color in masks:
                img = _overlay(img, rle.decode(rles[v]), color)
            grid.paste(Image.fromarray(img).resize((tile, tile)), (v * tile, y0 + cap_h))
    out.parent.mkdir(parents=True, exist_ok=True)
    grid.save(out)
    return out
