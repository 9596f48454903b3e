"""Offline grounded-planning metrics of a model bundle, through the runtime's ONNX planner.

    python -m train.eval_onnx BUNDLE DATASET [--max N] [--threads T] [--out FILE.json]

For each line of DATASET/planning.jsonl (a `gondola-rt data build` folder; use held-out seeds):
the line's views (and depth, so the observation is complete) as an `Observation`, its history as
executed plans, `OnnxPlanner.plan(instruction, history, obs)`, then (the paper's section 4.1)

- action accuracy: the planned action equals the ground truth's;
- object accuracy: the planned object and location phrases both equal the ground truth's;
- grounding IoU: per phrase of the ground truth and per view, the IoU of the planner's mask for
  that role (object / location) with the ground-truth mask; a missing phrase or an unparsable
  plan scores 0; a view where both masks are empty scores 1. `grd_iou_visible` averages only the
  views where the ground truth shows the phrase.

numpy and onnxruntime only (no torch), as the runtime.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from gondola_rt.data import rle
from gondola_rt.interfaces import Observation
from gondola_rt.loop.plan_text import PlanParseError, history_text


@dataclass(frozen=True)
class Executed:
    """A history plan as the planner's prompt needs it."""

    action: str
    object_phrase: str | None
    location_phrase: str | None


def history_table(root: Path) -> dict[str, Executed]:
    """History text -> its plan, from every episode's meta.json plan."""
    table: dict[str, Executed] = {}
    for meta in sorted(root.glob("episodes/*/*/meta.json")):
        for p in json.loads(meta.read_text(encoding="utf-8")).get("plan", []):
            e = Executed(p["action"], p["object_phrase"], p["location_phrase"])
            table[history_text(e.action, e.object_phrase, e.location_phrase)] = e
    return table


def observation(root: Path, line: dict) -> Observation:
    rgb = np.stack([np.asarray(Image.open(root / p).convert("RGB")) for p in line["images"]])
    depth = np.stack([np.asarray(Image.open(root / p)) for p in line["depth"]]).astype(np.float32) * 0.001
    k = rgb.shape[0]
    return Observation(rgb=rgb, depth=depth, intrinsics=np.zeros((k, 4)), world_from_camera=np.tile(np.eye(4), (k, 1, 1)),
                       world_from_link=np.zeros((0, 4, 4)), joints=np.zeros(6), gripper_width=0.0, timestamp=0.0,
                       camera_names=tuple(line["views"]))


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    union = np.logical_or(pred, gt).sum()
    return 1.0 if union == 0 else float(np.logical_and(pred, gt).sum() / union)


def evaluate(bundle: str | Path, dataset: str | Path, *, max_lines: int = 0, threads: int | None = None,
             progress: bool = True) -> dict:
    from gondola_rt.planner.onnx_planner import OnnxPlanner

    root = Path(dataset)
    path = root / "planning.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (expected a dataset folder written by `gondola-rt data build`)")
    lines = [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines() if x.strip()]
    if max_lines and max_lines < len(lines):
        idx = np.linspace(0, len(lines) - 1, max_lines).round().astype(int)
        lines = [lines[i] for i in sorted(set(idx.tolist()))]
    table = history_table(root)
    planner = OnnxPlanner(bundle, num_threads=threads)
    act = obj = parsed_ok = 0
    ious: list[float] = []
    ious_vis: list[float] = []
    per_task: dict[str, dict[str, float]] = {}
    t0 = time.perf_counter()
    for n, line in enumerate(lines, 1):
        try:
            history = [table[h] for h in line["history"]]
        except KeyError as e:
            raise ValueError(f"{path}: line {line['id']}: history plan {e.args[0]!r} is in no episode's meta.json plan") from None
        obs = observation(root, line)
        gt = line["plan"]
        try:
            plan = planner.plan(line["instruction"], history, obs)
            parsed_ok += 1
            a_ok = plan.action == gt["action"]
            o_ok = plan.object_phrase == gt["object_phrase"] and plan.location_phrase == gt["location_phrase"]
            by_role = {"object": plan.object_masks, "location": plan.location_masks}
        except PlanParseError:
            a_ok = o_ok = False
            by_role = {}
        act += a_ok
        obj += o_ok
        t = per_task.setdefault(line["task"], {"n": 0, "act": 0, "obj": 0})
        t["n"] += 1
        t["act"] += a_ok
        t["obj"] += o_ok
        for m in line.get("masks", []):
            pred = by_role.get(m["role"])
            for v, r in enumerate(m["rle"]):
                g = rle.decode(r)
                iou = mask_iou(pred[v], g) if pred is not None else 0.0
                ious.append(iou)
                if g.any():
                    ious_vis.append(iou)
        if progress:
            print(f"\r{n}/{len(lines)} lines, act {act / n:.3f} obj {obj / n:.3f} "
                  f"IoU {np.mean(ious) if ious else float('nan'):.3f}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    n = max(1, len(lines))
    return {
        "bundle": str(bundle), "dataset": str(root), "lines": len(lines), "parsed": parsed_ok,
        "act_acc": act / n, "obj_acc": obj / n,
        "grd_iou": float(np.mean(ious)) if ious else float("nan"),
        "grd_iou_visible": float(np.mean(ious_vis)) if ious_vis else float("nan"),
        "masks": len(ious), "seconds": time.perf_counter() - t0,
        "per_task": {k: {"n": v["n"], "act_acc": v["act"] / v["n"], "obj_acc": v["obj"] / v["n"]}
                     for k, v in sorted(per_task.items())},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Act/Obj accuracy and grounding IoU of a bundle on a dataset (ONNX runtime).")
    ap.add_argument("bundle", type=Path)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--max", type=int, default=0, help="lines to evaluate, spread over the file (0: all)")
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    ap.add_argument("--out", type=Path, default=None, help="write the metrics as JSON here")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    res = evaluate(args.bundle, args.dataset, max_lines=args.max, threads=args.threads, progress=not args.quiet)
    text = json.dumps(res, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
