"""A real demonstration (`gondola-rt data record-demo`) turned into the three datasets.

The recording holds the dense trajectory (`trajectory.jsonl`) and camera frames (the episode
recorder's steps). Here:

- **keysteps**: `keysteps.detect_keysteps` on the dense trajectory; each keystep takes the camera
  frame it falls on (`expert.keep_frames`: the nearest within 0.1 s, else the next), and the first
  frame is always kept. N kept frames make N-1 segments;
- **plans**: one plan per segment, from a plan file (a JSON list of plans in the plan grammar, or
  `{"plans": [...]}`) or, without one, from the instruction read as history text ("grasp the red
  cube, move grasped object to the bowl, release"). Consecutive equal plans are one plan step
  that spans several segments (the history names it once, when it is done);
- **masks**: per kept frame, view and phrase, from a COCO-style annotation file whose images are
  named `k<NN>_<view>.png` (`--export-frames` writes them): `segmentation` as RLE (compressed or
  uncompressed) or polygons, or only a `bbox` (filled: a coarse mask). A phrase with no
  annotation on a view is an empty mask there (not visible), as in the simulated data.

The episode folder and lines are written in the format of `records.write_episode`; the dataset
JSONLs and the manifest are then rebuilt over every episode in the folder (`build.assemble`), so
`gondola-rt data validate` checks it like a simulated dataset. Each demonstration is the variation
`<task>+real`, its seed the next free index.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import DataError, DatasetError
from gondola_rt.labels import Label
from gondola_rt.data import rle
from gondola_rt.data.records import (
    DEPTH_SCALE,
    FORMAT,
    IMAGE_TOKEN,
    REFER_ANSWER,
    REFER_QUERY,
    episode_dir_name,
    fsync_dir,
    masks_rle,
    prompt_text,
    write_json,
    write_jsonl,
)
from gondola_rt.loop.plan_text import ParsedPlan, PlanParseError, format_plan, parse_history, parse_plan

REAL_SUFFIX = "+real"
REAL_LEVEL = 0  # not a GemBench level: a demonstration on the user's cell
REAL_CAMS = "real"


class DemoConvertError(DataError, RuntimeError):
    """The demonstration, plan file or annotation file cannot be used; the message says why and what to do."""


@dataclass(frozen=True)
class FromDemoConfig:
    demo: str
    out: str
    masks: str
    plans: str | None = None
    task: str | None = None
    long_pairs: int | None = None


@dataclass
class FromDemoReport:
    out: str
    episode: str
    keysteps: int
    empty_masks: int
    lines: dict[str, int] = field(default_factory=dict)


@dataclass
class DemoFrame:
    step: int
    time: float
    event: str
    rgb: NDArray[np.uint8]  # (K,H,W,3)
    depth: NDArray[np.float32]  # (K,H,W) metres
    intrinsics: NDArray[np.float64]
    world_from_camera: NDArray[np.float64]
    joints: NDArray[np.float64]
    tcp_pose: NDArray[np.float64]
    gripper_open: bool
    gripper_width: float


@dataclass
class Demo:
    directory: Path
    instruction: str
    task: str | None
    views: tuple[str, ...]
    frames: list[DemoFrame]  # every camera frame of the recording
    dense: Any  # demo_record.DenseTrajectory
    keysteps: list[int]  # trajectory indices
    kept: list[int]  # indices into frames


def load_demo(directory: str | os.PathLike) -> Demo:
    from gondola_rt.data.demo_record import KIND, load_trajectory
    from gondola_rt.data.expert import keep_frames
    from gondola_rt.data.keysteps import detect_keysteps
    from gondola_rt.record import load_episode

    d = Path(directory)
    try:
        ep = load_episode(d)
        dense = load_trajectory(d)
    except (FileNotFoundError, ValueError) as e:
        raise DemoConvertError(str(e)) from None
    if ep.meta.get("kind") != KIND:
        raise DemoConvertError(f"{d}: not a demonstration (its begin line has kind {ep.meta.get('kind')!r}); record "
                               "one with `gondola-rt data record-demo`")
    frames: list[DemoFrame] = []
    views: tuple[str, ...] = tuple(ep.meta.get("views") or ())
    for st in ep.steps:
        a = st.arrays()
        if "rgb" not in a:
            continue  # a camera timeout: no frame at this step
        names = tuple(str(x) for x in a.get("camera_names", views))
        views = views or names
        if names != views:
            raise DemoConvertError(f"{st.path}: cameras {names}, the recording's begin line says {views}")
        scale = np.asarray(a.get("depth_scale", np.full(len(names), DEPTH_SCALE)), np.float64).reshape(-1)
        depth = np.asarray(a["depth"])
        depth_m = (depth.astype(np.float32) * scale[:, None, None].astype(np.float32)
                   if np.issubdtype(depth.dtype, np.integer) else depth.astype(np.float32))
        info = st.info
        joints = np.asarray(a.get("joints", info.get("joints_now")), np.float64)
        if not np.all(np.isfinite(joints)):
            joints = np.asarray(info.get("joints_now"), np.float64)
        width = info.get("gripper_width")
        frames.append(DemoFrame(
            step=st.index, time=float(info["time"]), event=str(info.get("event", "")), rgb=np.asarray(a["rgb"]),
            depth=depth_m, intrinsics=np.asarray(a["intrinsics"], np.float64),
            world_from_camera=np.asarray(a["world_from_camera"], np.float64), joints=joints,
            tcp_pose=np.asarray(info["tcp_pose"], np.float64), gripper_open=bool(info["gripper_open"]),
            gripper_width=float("nan") if width is None else float(width)))
    if not frames:
        raise DemoConvertError(f"{d}: no camera frames in the recording (every camera read timed out?)")
    keys = detect_keysteps(dense.trajectory)
    kept = keep_frames([f.time for f in frames], dense.trajectory, keys)
    return Demo(d, str(ep.meta.get("instruction", "")), ep.meta.get("task"), views, frames, dense, keys, kept)


# --- plans --------------------------------------------------------------------------------------------


def _parse_one(text: str, where: str) -> ParsedPlan:
    try:
        return parse_plan(text)
    except PlanParseError as e:
        try:
            items = parse_history(text)
        except PlanParseError:
            items = []
        if len(items) == 1:
            return items[0]
        raise DemoConvertError(f"{where}: {text!r} is not a plan in the plan grammar ({e}); write it as e.g. "
                               "'Grasp the <p> red cube </p>[SEG].' or 'grasp the red cube'") from None


def load_plans(path: str | None, instruction: str) -> list[ParsedPlan]:
    """The plan of each segment, from the plan file or the instruction (see the module docstring)."""
    if path is None:
        try:
            plans = parse_history(instruction)
        except PlanParseError as e:
            raise DemoConvertError(f"the instruction {instruction!r} does not read as a list of plans ({e}); give "
                                   "--plans FILE (a JSON list with one plan per keystep segment)") from None
        if not plans:
            raise DemoConvertError("the instruction is empty; give --plans FILE")
        return plans
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise DemoConvertError(f"--plans {p}: cannot read it as JSON ({e})") from None
    items = data.get("plans") if isinstance(data, dict) else data
    if not isinstance(items, list) or not items or not all(isinstance(x, str) for x in items):
        raise DemoConvertError(f"--plans {p}: expected a JSON list of plan strings (or {{\"plans\": [...]}}), one "
                               "per keystep segment")
    return [_parse_one(x, f"--plans {p}: plans[{i}]") for i, x in enumerate(items)]


def plan_steps(plans: Sequence[ParsedPlan]) -> tuple[list[ParsedPlan], list[int]]:
    """(the distinct plan steps, the step index of each segment): consecutive equal plans are one step."""
    steps: list[ParsedPlan] = []
    of_segment: list[int] = []
    for p in plans:
        if not steps or (p.action, p.object_phrase, p.location_phrase) != (
                steps[-1].action, steps[-1].object_phrase, steps[-1].location_phrase):
            steps.append(p)
        of_segment.append(len(steps) - 1)
    return steps, of_segment


# --- annotations ----------------------------------------------------------------------------------------


def _polygon_mask(polys: Any, h: int, w: int) -> NDArray[np.bool_]:
    from PIL import Image, ImageDraw

    im = Image.new("L", (w, h), 0)
    draw = ImageDraw.Draw(im)
    for poly in polys:
        xy = [float(v) for v in poly]
        if len(xy) >= 6:
            draw.polygon(xy, fill=1, outline=1)
    return np.asarray(im, bool)


def _box_mask(box: Any, h: int, w: int) -> NDArray[np.bool_]:
    x, y, bw, bh = (float(v) for v in box)
    m = np.zeros((h, w), bool)
    x0, y0 = max(0, int(np.floor(x))), max(0, int(np.floor(y)))
    x1, y1 = min(w, int(np.ceil(x + bw))), min(h, int(np.ceil(y + bh)))
    m[y0:y1, x0:x1] = True
    return m


def _uncompressed_rle(seg: dict[str, Any], h: int, w: int) -> NDArray[np.bool_]:
    counts = np.asarray(seg["counts"], np.int64)
    if counts.sum() != h * w:
        raise rle.RLEError(f"uncompressed RLE runs cover {int(counts.sum())} pixels, the image has {h * w}")
    vals = np.zeros(len(counts), bool)
    vals[1::2] = True
    return np.repeat(vals, counts).reshape(w, h).T  # column-major, as COCO


def load_annotations(path: str, views: Sequence[str], num_frames: int, size: tuple[int, int]
                     ) -> dict[tuple[int, str], dict[str, NDArray[np.bool_]]]:
    """{(keystep, view): {phrase: mask}} from a COCO-style file (see the module docstring)."""
    p = Path(path)
    try:
        coco = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise DemoConvertError(f"--masks {p}: cannot read it as JSON ({e})") from None
    if not isinstance(coco, dict) or not all(isinstance(coco.get(k), list) for k in ("images", "categories", "annotations")):
        raise DemoConvertError(f"--masks {p}: expected a COCO-style object with 'images', 'categories' and "
                               "'annotations' lists")
    h, w = size
    images: dict[Any, tuple[int, str]] = {}
    for i, im in enumerate(coco["images"]):
        name = Path(str(im.get("file_name", ""))).name
        stem = name.rsplit(".", 1)[0]
        k_part, _, view = stem.partition("_")
        if not (k_part.startswith("k") and k_part[1:].isdigit() and view in views):
            raise DemoConvertError(f"--masks {p}: images[{i}].file_name {im.get('file_name')!r}: expected "
                                   f"k<NN>_<view>.png with a view of {list(views)} (the names --export-frames writes)")
        k = int(k_part[1:])
        if k >= num_frames:
            raise DemoConvertError(f"--masks {p}: images[{i}].file_name {name!r}: keystep {k}, the demonstration "
                                   f"has {num_frames} (k00..k{num_frames - 1:02d}); re-export the frames")
        if (im.get("height"), im.get("width")) not in ((None, None), (h, w)):
            raise DemoConvertError(f"--masks {p}: images[{i}] is {im.get('height')}x{im.get('width')}, the "
                                   f"frames are {h}x{w}")
        images[im.get("id")] = (k, view)
    cats = {c.get("id"): str(c.get("name", "")).strip() for c in coco["categories"]}
    out: dict[tuple[int, str], dict[str, NDArray[np.bool_]]] = {}
    for i, a in enumerate(coco["annotations"]):
        where = f"--masks {p}: annotations[{i}]"
        if a.get("image_id") not in images:
            raise DemoConvertError(f"{where}.image_id: {a.get('image_id')!r} is not an id in 'images'")
        if not cats.get(a.get("category_id")):
            raise DemoConvertError(f"{where}.category_id: {a.get('category_id')!r} is not a named id in 'categories'")
        seg = a.get("segmentation")
        try:
            if isinstance(seg, dict) and isinstance(seg.get("counts"), str):
                m = rle.decode(seg)
            elif isinstance(seg, dict) and isinstance(seg.get("counts"), list):
                m = _uncompressed_rle(seg, h, w)
            elif isinstance(seg, list) and seg:
                m = _polygon_mask(seg, h, w)
            elif a.get("bbox") is not None:
                m = _box_mask(a["bbox"], h, w)
            else:
                raise DatasetError("no 'segmentation' (RLE or polygons) and no 'bbox'")
        except (ValueError, TypeError, KeyError, rle.RLEError) as e:
            raise DemoConvertError(f"{where}.segmentation: {e}") from None
        if m.shape != (h, w):
            raise DemoConvertError(f"{where}.segmentation: mask is {m.shape[0]}x{m.shape[1]}, the frames are {h}x{w}")
        key, phrase = images[a["image_id"]], cats[a["category_id"]]
        by = out.setdefault(key, {})
        by[phrase] = by[phrase] | m if phrase in by else m
    return out


# --- frames for annotation ---------------------------------------------------------------------------------


def export_frames(demo_dir: str, folder: str, plans: str | None = None) -> list[Path]:
    """Writes the kept frames as `k<NN>_<view>.png` into `folder` and `annotations.template.json`
    (a COCO file with the images and, when the plans read, their phrases as categories).
    Returns the paths written, the template last."""
    from PIL import Image

    demo = load_demo(demo_dir)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    paths, images = [], []
    h, w = demo.frames[0].rgb.shape[1:3]
    for k, fi in enumerate(demo.kept):
        for v, view in enumerate(demo.views):
            name = f"k{k:02d}_{view}.png"
            Image.fromarray(np.ascontiguousarray(demo.frames[fi].rgb[v])).save(out / name)
            paths.append(out / name)
            images.append({"id": len(images) + 1, "file_name": name, "height": int(h), "width": int(w)})
    phrases: list[str] = []
    try:
        for pl in load_plans(plans, demo.instruction):
            for ph in (pl.object_phrase, pl.location_phrase):
                if ph and ph not in phrases:
                    phrases.append(ph)
    except DemoConvertError:
        pass  # the template then has no categories: the user adds them
    template = {"images": images, "categories": [{"id": i + 1, "name": ph} for i, ph in enumerate(phrases)],
                "annotations": [],
                "info": {"description": f"{len(demo.kept)} keysteps of {demo.directory}; segments: {len(demo.kept) - 1}"}}
    t = out / "annotations.template.json"
    t.write_text(json.dumps(template, indent=1) + "\n", encoding="utf-8")
    return paths + [t]


# --- the episode folder -------------------------------------------------------------------------------------


def _png(path: Path, array: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(array).save(path, optimize=False, compress_level=6)


def _plan_dict(p: ParsedPlan) -> dict[str, Any]:
    return {"action": p.action, "object_phrase": p.object_phrase, "location_phrase": p.location_phrase,
            "object_names": [p.object_phrase] if p.object_phrase else [],
            "location_names": [p.location_phrase] if p.location_phrase else [],
            "text": format_plan(p.action, p.object_phrase, p.location_phrase)}


def write_demo_episode(demo: Demo, plans: list[ParsedPlan], masks: dict[tuple[int, str], dict[str, NDArray[np.bool_]]],
                       root: Path, rel: str, variation: str, seed: int, into: str) -> int:
    """Writes the episode folder (as `records.write_episode` does) into `root/into`, paths naming
    `rel`; returns the number of empty phrase masks."""
    d = root / into
    (d / "rgb").mkdir(parents=True)
    (d / "depth").mkdir()
    views = list(demo.views)
    frames = [demo.frames[i] for i in demo.kept]
    n, h, w = len(frames), *frames[0].rgb.shape[1:3]
    steps, of_segment = plan_steps(plans)
    images, depths = [], []
    for k, f in enumerate(frames):
        imgs, deps = [], []
        for v, view in enumerate(views):
            ip, dp = f"rgb/k{k:02d}_{view}.png", f"depth/k{k:02d}_{view}.png"
            _png(d / ip, np.ascontiguousarray(f.rgb[v]))
            _png(d / dp, np.clip(np.rint(f.depth[v] / DEPTH_SCALE), 0, 65535).astype(np.uint16))
            imgs.append(f"{rel}/{ip}")
            deps.append(f"{rel}/{dp}")
        images.append(imgs)
        depths.append(deps)
    names = sorted({ph for by in masks.values() for ph in by})
    label = {ph: i for i, ph in enumerate(names)}
    seg = np.full((n, len(views), h, w), -1, np.int32)  # the annotation's phrase index per pixel (-1 none)
    for (k, view), by in masks.items():
        for ph in names:
            if ph in by:
                seg[k, views.index(view)][by[ph]] = label[ph]
    tcp = np.array([f.tcp_pose for f in frames]).reshape(n, 7)
    grip = np.array([f.gripper_open for f in frames], bool)
    action = np.concatenate([np.roll(tcp, -1, axis=0), np.roll(grip, -1)[:, None].astype(np.float64)], axis=1)
    action[-1] = np.concatenate([tcp[-1], [float(grip[-1])]])  # the last keystep holds still
    np.savez_compressed(
        d / "state.npz", time=np.array([f.time for f in frames], np.float64),
        joints=np.array([f.joints for f in frames]).reshape(n, -1), tcp_pose=tcp, gripper_open=grip,
        gripper_width=np.array([f.gripper_width for f in frames], np.float64),
        world_from_camera=np.array([f.world_from_camera for f in frames]).reshape(n, len(views), 4, 4),
        segmentation=seg, action=action)
    traj_t = demo.dense.trajectory.time
    write_json(d / "meta.json", {
        "format": FORMAT, "variation": variation, "task": variation.split("+", 1)[0], "level": REAL_LEVEL,
        "seed": int(seed), "instruction": demo.instruction, "success": True, "views": views,
        "image_size": [int(h), int(w)], "intrinsics": frames[0].intrinsics.tolist(), "depth_scale": DEPTH_SCALE,
        "num_keysteps": n, "loop_frames": len(demo.frames),
        "trajectory_keysteps": [float(traj_t[k]) for k in demo.keysteps],
        "plan": [_plan_dict(s) for s in steps],
        "instances": [{"name": ph, "phrase": ph, "body": label[ph], "link": None} for ph in names],
        "source": {"kind": "real demonstration", "recording": str(demo.directory),
                   "frames": [demo.frames[i].step for i in demo.kept],
                   "segmentation": "index into 'instances' of the annotated phrase per pixel, -1 none"},
    })
    empty = 0
    planning, referring = [], []
    base = {"variation": variation, "task": variation.split("+", 1)[0], "level": REAL_LEVEL, "episode": rel,
            "views": views}
    for k in range(n):
        by_view = [masks.get((k, view), {}) for view in views]
        if k < len(plans):
            si = of_segment[k]
            step = steps[si]
            history = [s.history_text() for s in steps[:si]]
            target = format_plan(step.action, step.object_phrase, step.location_phrase)
            mlist = []
            for role, lab, ph in (("object", Label.OBJECT, step.object_phrase),
                                  ("location", Label.LOCATION, step.location_phrase)):
                if ph is None:
                    continue
                ms = np.stack([bv.get(ph, np.zeros((h, w), bool)) for bv in by_view])
                empty += int(sum(1 for m in ms if not m.any()))
                mlist.append({"role": role, "label": lab, "phrase": ph, "names": [ph], "rle": masks_rle(ms)})
            planning.append({
                "id": f"{rel}/k{k:02d}", "dataset": "planning", **base, "keystep": k, "images": images[k],
                "depth": depths[k], "instruction": demo.instruction, "history": history,
                "plan": {"action": step.action, "object_phrase": step.object_phrase,
                         "location_phrase": step.location_phrase, "text": target},
                "conversations": [{"from": "human", "value": prompt_text(demo.instruction, history, len(views))},
                                  {"from": "gpt", "value": target}],
                "masks": mlist})
        objects = []
        for ph in names:
            ms = np.stack([bv.get(ph, np.zeros((h, w), bool)) for bv in by_view])
            if ms.any():
                objects.append({"name": ph, "rle": masks_rle(ms)})
        conv = []
        for i, o in enumerate(objects):
            conv.append({"from": "human", "value": ((IMAGE_TOKEN + "\n") * len(views) if i == 0 else "")
                         + REFER_QUERY.format(name=o["name"])})
            conv.append({"from": "gpt", "value": REFER_ANSWER})
        if objects:
            referring.append({"id": f"{rel}/k{k:02d}", "dataset": "referring", **base, "keystep": k,
                              "images": images[k], "objects": objects, "conversations": conv})
    write_jsonl(d / "planning.jsonl", planning)
    write_jsonl(d / "referring.jsonl", referring)
    return empty


# --- the whole conversion ------------------------------------------------------------------------------------


def _check_dataset_config(root: Path) -> None:
    from gondola_rt.data.build import CONFIG

    path = root / CONFIG
    want = {"cams": REAL_CAMS, "views": None, "max_steps": 0, "format": FORMAT}
    if path.is_file():
        have = json.loads(path.read_text(encoding="utf-8"))
        if have.get("cams") != REAL_CAMS or have.get("format") != FORMAT:
            raise DemoConvertError(f"{path}: this folder holds simulated episodes (cams={have.get('cams')!r}); write "
                                   "real demonstrations into a folder of their own (a trainer can read both)")
    else:
        path.write_text(json.dumps(want, indent=1) + "\n", encoding="utf-8")


def _episodes(root: Path) -> list[Any]:
    from gondola_rt.data.build import EpisodeSummary

    out = []
    for meta in sorted((root / "episodes").glob(f"*{REAL_SUFFIX}/seed*/meta.json")):
        m = json.loads(meta.read_text(encoding="utf-8"))
        out.append(EpisodeSummary(m["variation"], int(m["seed"]), "done", meta.parent.relative_to(root).as_posix(),
                                  num_keysteps=int(m["num_keysteps"])))
    return out


def convert(cfg: FromDemoConfig) -> FromDemoReport:
    """Adds the demonstration to the dataset folder `cfg.out` and rebuilds its JSONLs and manifest."""
    from gondola_rt.data.build import BuildConfig, assemble

    demo = load_demo(cfg.demo)
    plans = load_plans(cfg.plans, demo.instruction)
    segments = len(demo.kept) - 1
    if len(plans) != segments:
        times = ", ".join(f"{demo.frames[i].time:.2f} s ({demo.frames[i].event})" for i in demo.kept)
        raise DemoConvertError(
            f"{'--plans ' + cfg.plans if cfg.plans else 'the instruction'} gives {len(plans)} plan(s), the demonstration "
            f"has {segments} keystep segment(s) between its {len(demo.kept)} keysteps at {times}; give one plan per "
            "segment (repeat a plan that spans several)")
    h, w = demo.frames[0].rgb.shape[1:3]
    masks = load_annotations(cfg.masks, demo.views, len(demo.kept), (h, w))
    phrases = {ph for p in plans for ph in (p.object_phrase, p.location_phrase) if ph}
    annotated = {ph for by in masks.values() for ph in by}
    missing = sorted(phrases - annotated)
    if missing:
        raise DemoConvertError(f"--masks {cfg.masks}: no annotation of {missing} on any keystep image; add them (a "
                               f"category named exactly as the plan's phrase), or a box per phrase and view")
    task = cfg.task or demo.task or "demo"
    if "+" in task or "/" in task or not task.strip():
        raise DemoConvertError(f"--task {task!r}: a plain name without '+' or '/' (e.g. put_cube_in_bowl)")
    variation = task + REAL_SUFFIX
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    _check_dataset_config(root)
    for stale in (root / "episodes").glob(f"*{REAL_SUFFIX}/.*.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    taken = {e.seed for e in _episodes(root) if e.variation == variation}
    seed = max(taken) + 1 if taken else 0
    rel = episode_dir_name(variation, seed)
    tmp_rel = f"{Path(rel).parent.as_posix()}/.{Path(rel).name}.tmp-{os.getpid()}"
    (root / tmp_rel).parent.mkdir(parents=True, exist_ok=True)
    empty = write_demo_episode(demo, plans, masks, root, rel, variation, seed, into=tmp_rel)
    fsync_dir(root / tmp_rel)
    os.replace(root / tmp_rel, root / rel)
    fsync_dir((root / rel).parent)
    done = _episodes(root)
    variations = tuple(dict.fromkeys(e.variation for e in done))
    per = max(sum(1 for e in done if e.variation == v) for v in variations)
    tasks = {v.split("+", 1)[0] for v in variations}
    pairs = cfg.long_pairs if cfg.long_pairs is not None else (len(done) if len(tasks) > 1 else 0)
    bcfg = BuildConfig(out=str(root), variations=variations, episodes=per, seed=0, cams=REAL_CAMS, views=None,
                       max_steps=0, jobs=1, long_pairs=pairs)
    try:
        lines = assemble(bcfg, done)
    except ImportError as e:
        raise DemoConvertError(f"the long-horizon pairs are checked against the stand-in's level-4 compositions, which "
                               f"needs pybullet ({e}): pip install pybullet, or pass --long-pairs 0") from None
    return FromDemoReport(str(root), rel, len(demo.kept), empty, lines)
