"""The on-disk form of one demonstration: its episode folder and its dataset lines.

An episode folder (`episodes/<variation>/seed<S>/`, LeRobot-style: one folder per episode with
its frames and per-frame state) holds

    meta.json            variation, level, seed, instruction, views, intrinsics, plan, instances
    rgb/k<NN>_<view>.png    the K views at keystep NN (8-bit RGB)
    depth/k<NN>_<view>.png  depth at keystep NN, 16-bit PNG in millimetres (0 = no reading)
    state.npz            per keystep: time, joints, tcp_pose (keypose), gripper_open, gripper_width,
                         world_from_camera (N,K,4,4), segmentation (N,K,H,W) raw pybullet buffer,
                         action (N,8): the next keystep's TCP pose and gripper state
    planning.jsonl       this episode's robot grounded planning lines
    referring.jsonl      this episode's referring expression lines

The dataset JSONLs at the root are these parts concatenated (`build`). Paths in lines are
relative to the dataset root. docs/datasets.md describes every field.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from gondola_rt.labels import Label
from gondola_rt.data import rle
from gondola_rt.data.expert import Demo, instance_masks
from gondola_rt.loop.plan_text import ACTIONS, format_plan, history_text
from gondola_rt.planner.prompt import user_text

FORMAT = "gondola-rt-data/1"
IMAGE_TOKEN = "<image>"
REFER_QUERY = "Please segment one of the {name}."
REFER_ANSWER = "Sure, [SEG]."
DEPTH_SCALE = 0.001  # metres per unit of the 16-bit depth PNGs


def episode_dir_name(variation: str, seed: int) -> str:
    return f"episodes/{variation}/seed{int(seed):04d}"


def prompt_text(instruction: str, history: list[str], num_views: int) -> str:
    """The human turn: one <image> per view, then the runtime planner's prompt text (system
    text, task, history, request; `gondola_rt.planner.prompt.user_text`)."""
    return (IMAGE_TOKEN + "\n") * num_views + user_text(instruction, ", ".join(history), list(ACTIONS))


def write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=False) + "\n", encoding="utf-8")


def write_jsonl(path: Path, lines: list[dict[str, Any]]) -> None:
    with open(path, "w", encoding="utf-8") as f:
        for line in lines:
            f.write(json.dumps(line, separators=(",", ":")) + "\n")


def _png(path: Path, array: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(array).save(path, optimize=False, compress_level=6)


def masks_rle(masks: np.ndarray) -> list[dict[str, Any]]:
    return [rle.encode(m) for m in masks]


def plan_masks(step, frame) -> list[dict[str, Any]]:
    """The masks of a plan step's phrases, in [SEG] order (object first, then location)."""
    out = []
    if step.object_phrase is not None:
        out.append({"role": "object", "label": Label.OBJECT, "phrase": step.object_phrase,
                    "names": list(step.object_names), "rle": masks_rle(frame.object_masks)})
    if step.location_phrase is not None:
        out.append({"role": "location", "label": Label.LOCATION, "phrase": step.location_phrase,
                    "names": list(step.location_names), "rle": masks_rle(frame.location_masks)})
    return out


def write_episode(demo: Demo, root: Path, rel: str, into: str | None = None) -> dict[str, list[dict[str, Any]]]:
    """Writes the episode folder `root/rel` (which must exist, empty) and returns its lines by
    dataset ("planning", "referring"). With `into`, the files go to `root/into` (a temporary
    folder renamed to `rel` afterwards) while every path written still names `rel`."""
    d = root / (into or rel)
    (d / "rgb").mkdir()
    (d / "depth").mkdir()
    views = list(demo.camera_names)
    n = len(demo.frames)
    images, depths = [], []
    for k, f in enumerate(demo.frames):
        imgs, deps = [], []
        for v, view in enumerate(views):
            ip, dp = f"rgb/k{k:02d}_{view}.png", f"depth/k{k:02d}_{view}.png"
            _png(d / ip, np.ascontiguousarray(f.rgb[v]))
            mm = np.clip(np.rint(f.depth[v] / DEPTH_SCALE), 0, 65535).astype(np.uint16)
            _png(d / dp, mm)
            imgs.append(f"{rel}/{ip}")
            deps.append(f"{rel}/{dp}")
        images.append(imgs)
        depths.append(deps)
    tcp = np.array([f.tcp_pose for f in demo.frames]).reshape(n, 7)
    grip = np.array([f.gripper_open for f in demo.frames], bool)
    action = np.concatenate([np.roll(tcp, -1, axis=0), np.roll(grip, -1)[:, None].astype(np.float64)], axis=1)
    if n:
        action[-1] = np.concatenate([tcp[-1], [float(grip[-1])]])  # the last keystep holds still
    np.savez_compressed(
        d / "state.npz",
        time=np.array([f.time for f in demo.frames], np.float64),
        joints=np.array([f.joints for f in demo.frames]).reshape(n, -1),
        tcp_pose=tcp, gripper_open=grip,
        gripper_width=np.array([f.gripper_width for f in demo.frames], np.float64),
        world_from_camera=np.array([f.world_from_camera for f in demo.frames]).reshape(n, len(views), 4, 4),
        segmentation=np.array([f.segmentation for f in demo.frames], np.int32),
        action=action,
    )
    h, w = demo.frames[0].rgb.shape[1:3] if n else (0, 0)
    write_json(d / "meta.json", {
        "format": FORMAT, "variation": demo.variation, "task": demo.variation.split("+", 1)[0],
        "level": demo.level, "seed": demo.seed, "instruction": demo.instruction, "success": demo.success,
        "views": views, "image_size": [int(h), int(w)], "intrinsics": demo.intrinsics.tolist(),
        "depth_scale": DEPTH_SCALE, "num_keysteps": n, "loop_frames": demo.loop_frames,
        "trajectory_keysteps": [float(demo.trajectory.time[k]) for k in demo.keysteps] if demo.trajectory else [],
        "plan": [{"action": s.action, "object_phrase": s.object_phrase, "location_phrase": s.location_phrase,
                  "object_names": list(s.object_names), "location_names": list(s.location_names),
                  "text": format_plan(s.action, s.object_phrase, s.location_phrase)} for s in demo.plan],
        "instances": [{"name": i.name, "phrase": i.phrase, "body": i.body, "link": i.link} for i in demo.instances],
    })
    planning, referring = [], []
    base = {"variation": demo.variation, "task": demo.variation.split("+", 1)[0], "level": demo.level,
            "episode": rel, "views": views}
    for k, f in enumerate(demo.frames):
        step = demo.plan[f.plan_index]
        target = format_plan(step.action, step.object_phrase, step.location_phrase)
        planning.append({
            "id": f"{rel}/k{k:02d}", "dataset": "planning", **base, "keystep": k,
            "images": images[k], "depth": depths[k], "instruction": demo.instruction, "history": list(f.history),
            "plan": {"action": step.action, "object_phrase": step.object_phrase,
                     "location_phrase": step.location_phrase, "text": target},
            "conversations": [{"from": "human", "value": prompt_text(demo.instruction, f.history, len(views))},
                              {"from": "gpt", "value": target}],
            "masks": plan_masks(step, f),
        })
        objects = []
        by_name: dict[str, np.ndarray] = {}
        for inst in demo.instances:
            m = instance_masks(f.segmentation, inst)
            by_name[inst.phrase] = by_name[inst.phrase] | m if inst.phrase in by_name else m
        for name in sorted(by_name):
            m = by_name[name]
            if m.any():  # an object no view shows is no expression
                objects.append({"name": name, "rle": masks_rle(m)})
        conv = []
        for i, o in enumerate(objects):
            q = REFER_QUERY.format(name=o["name"])
            conv.append({"from": "human", "value": ((IMAGE_TOKEN + "\n") * len(views) if i == 0 else "") + q})
            conv.append({"from": "gpt", "value": REFER_ANSWER})
        if objects:
            referring.append({"id": f"{rel}/k{k:02d}", "dataset": "referring", **base, "keystep": k,
                              "images": images[k], "objects": objects, "conversations": conv})
    write_jsonl(d / "planning.jsonl", planning)
    write_jsonl(d / "referring.jsonl", referring)
    return {"planning": planning, "referring": referring}


def history_of(plans: list[dict[str, Any]]) -> list[str]:
    """History texts of plan dicts (action / object_phrase / location_phrase)."""
    return [history_text(p["action"], p["object_phrase"], p["location_phrase"]) for p in plans]


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
