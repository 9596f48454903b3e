"""`gondola-rt data stats DIR`: what a dataset folder holds, as text.

Lines per dataset; per task and per level the episodes and lines; histograms (text bars) of the
mask areas (fraction of the view, every view of every mask, empty views counted apart), of the
plan length (steps per episode) and of the history length per planning line. Areas come from the
RLE counts without decoding.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Sequence

from gondola_rt.data import rle
from gondola_rt.data.build import DATASETS, MANIFEST

AREA_BINS = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0)


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines() if x.strip()]


def histogram(title: str, labels: Sequence[str], counts: Sequence[int], width: int = 40) -> list[str]:
    top = max(counts) if counts and max(counts) > 0 else 1
    out = [title]
    lw = max((len(s) for s in labels), default=0)
    for lab, c in zip(labels, counts):
        out.append(f"  {lab:>{lw}} | {'#' * int(round(width * c / top)):<{width}} {c}")
    return out


def area_histogram(fractions: Iterable[float], empty: int, title: str) -> list[str]:
    fr = list(fractions)
    lo = 0.0
    labels, counts = ["empty"], [empty]
    for hi in AREA_BINS:
        labels.append(f"{100 * lo:g}-{100 * hi:g} %")
        counts.append(sum(1 for f in fr if lo < f <= hi))
        lo = hi
    return histogram(title, labels, counts)


def _mask_fracs(rles: Iterable[dict[str, Any]]) -> tuple[list[float], int]:
    fr, empty = [], 0
    for r in rles:
        h, w = r["size"]
        a = rle.area(r)
        if a == 0:
            empty += 1
        else:
            fr.append(a / float(h * w))
    return fr, empty


def stats_text(root: str | Path) -> str:
    root = Path(root)
    manifest_path = root / MANIFEST
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{manifest_path}: missing; is {root} a folder written by `gondola-rt data build`?")
    manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    data = {name: _jsonl(root / f"{name}.jsonl") for name in DATASETS}
    out = [f"{root}: {len(manifest.get('episodes', []))} episodes, {len(manifest.get('failed', []))} failed demonstrations "
           f"(not in the data)"]
    for name, lines in data.items():
        extra = ""
        if name == "referring":
            extra = f", {sum(len(x['objects']) for x in lines)} expressions"
        out.append(f"  {name}: {len(lines)} lines{extra}")
    out.append("")
    eps = Counter(e["variation"].split("+", 1)[0] for e in manifest.get("episodes", []))
    per_task = {n: Counter(x["task"] for x in lines) for n, lines in data.items() if n != "long_horizon"}
    levels = {x["task"]: x["level"] for x in data["planning"]}
    head = f"{'task':<22} {'level':>5} {'episodes':>8} " + " ".join(f"{n:>10}" for n in per_task)
    out += [head, "-" * len(head)]
    for task in sorted(set(eps) | set(levels)):
        out.append(f"{task:<22} {levels.get(task, '?')!s:>5} {eps.get(task, 0):>8} "
                   + " ".join(f"{per_task[n].get(task, 0):>10}" for n in per_task))
    by_level = Counter(x["level"] for x in data["planning"])
    out.append("planning lines per level: " + ", ".join(f"L{k} {v}" for k, v in sorted(by_level.items())))
    out.append("")
    for name, key in (("planning", "masks"), ("referring", "objects")):
        fr, empty = _mask_fracs(r for x in data[name] for m in x[key] for r in m["rle"])
        out += area_histogram(fr, empty, f"{name} mask area per view (fraction of the image)")
        out.append("")
    lengths = Counter(len(e["plan"]) for e in map(lambda d: json.loads((root / d["dir"] / "meta.json").read_text()),
                                                   manifest.get("episodes", [])))
    ks = sorted(lengths)
    out += histogram("plan length (steps per episode)", [str(k) for k in ks], [lengths[k] for k in ks])
    out.append("")
    for name in ("planning", "long_horizon"):
        h = Counter(len(x["history"]) for x in data[name])
        ks = sorted(h)
        out += histogram(f"{name}: history length per line", [str(k) for k in ks], [h[k] for k in ks])
        out.append("")
    keysteps = Counter(e["num_keysteps"] for e in manifest.get("episodes", []))
    ks = sorted(keysteps)
    out += histogram("keysteps per episode", [str(k) for k in ks], [keysteps[k] for k in ks])
    return "\n".join(out) + "\n"
