"""`gondola-rt view DIR`: look at what `--record DIR` wrote.

DIR is one episode (a directory with `episode.jsonl`) or a `--record` tree of them
(`DIR/<task>/seed<S>_ac<AC>/`). Without an output option it prints each episode's task, seed,
cell, instruction, status and plan per step. The outputs:

- ``--png OUT``: one PNG per step (`step_NNNN.png`): the K views side by side with the plan's
  masks overlaid (object orange, location blue) and the episode, instruction and plan as text;
- ``--mp4 FILE``: those frames as a video (OpenCV's `VideoWriter`, mp4v);
- ``--rerun [FILE]``: a rerun recording (`gondola_rt.record.export_rerun`): FILE, or without FILE
  `<episode>/episode.rrd`, then opened in the rerun viewer when one is installed and a display is
  there.

With several episodes OUT and FILE are folders: each episode goes to its path below DIR
(`OUT/<task>/seed<S>_ac<AC>/` for PNGs, `.../seed<S>_ac<AC>.mp4`, `.rrd`). Exit status: 0 done,
1 an export failed (the message says why), 2 bad options (no recording in DIR).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence, TextIO

import numpy as np

from gondola_rt.errors import GondolaError, OptionError
from gondola_rt.record import LABEL_COLORS, RecordedEpisode, RecordedStep, find_episodes, load_episode

EXIT_OK, EXIT_FAILED = 0, 1
MASK_ALPHA = 0.45
TEXT_COLOR, FAIL_COLOR, BAND_COLOR = (235, 235, 235), (255, 110, 110), (24, 24, 24)


class ViewOptionError(OptionError):
    """A bad `view` option or a DIR without a recording; the CLI turns it into a usage error."""


class ViewError(GondolaError, RuntimeError):
    """An export cannot be written; the message says what to install or change."""


@dataclass(frozen=True)
class ViewRun:
    root: Path
    episodes: tuple[Path, ...]
    rerun: str | None  # None: no rerun export; "": next to each episode, then the viewer
    png: Path | None
    mp4: Path | None
    fps: float

    @property
    def several(self) -> bool:
        return len(self.episodes) > 1 or self.episodes[0] != self.root

    def out_path(self, base: Path, episode: Path, suffix: str = "") -> Path:
        """`base` itself for one episode; `base/<episode below root><suffix>` for several."""
        if not self.several:
            return base
        rel = episode.relative_to(self.root)
        return base / rel.parent / (rel.name + suffix)


def resolve(args: argparse.Namespace) -> ViewRun:
    root = Path(args.view_dir)
    try:
        episodes = tuple(find_episodes(root))
    except FileNotFoundError as e:
        raise ViewOptionError(str(e)) from None
    if args.view_fps <= 0:
        raise ViewOptionError(f"--fps {args.view_fps:g}: expected frames per second > 0")
    png = Path(args.view_png) if args.view_png else None
    mp4 = Path(args.view_mp4) if args.view_mp4 else None
    run = ViewRun(root, episodes, args.view_rerun, png, mp4, float(args.view_fps))
    rrd = Path(args.view_rerun) if args.view_rerun else None
    for opt, p, is_file in (("--png", png, False), ("--mp4", mp4, not run.several), ("--rerun", rrd, not run.several)):
        if p is None or not p.exists():
            continue
        if is_file and p.is_dir():
            raise ViewOptionError(f"{opt} {str(p)!r} is a directory; give the file to write")
        if not is_file and not p.is_dir():
            what = "the PNG frames" if opt == "--png" else f"one file per episode of {root}"
            raise ViewOptionError(f"{opt} {str(p)!r} is a file; give a directory to write {what} into")
    return run


# --- progress ------------------------------------------------------------------------------------------
class Progress:
    """One status line on a terminal (rewritten in place), otherwise one line per finished export."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def step(self, label: str) -> Callable[[int, int], None]:
        def update(done: int, total: int) -> None:
            if self.tty:
                self.stream.write(f"\r{label}: step {done}/{total}")
                if done == total:
                    self.stream.write("\n")
                self.stream.flush()

        return update

    def done(self, text: str) -> None:
        print(text, file=self.stream, flush=True)


# --- frames --------------------------------------------------------------------------------------------
def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def _overlay(rgb: np.ndarray, mask: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    """rgb with the mask tinted in `color` and its outline drawn in full colour."""
    m = np.asarray(mask, dtype=bool)
    if m.shape != rgb.shape[:2] or not m.any():
        return rgb
    c = np.asarray(color, dtype=np.float32)
    out = rgb.astype(np.float32)
    out[m] = out[m] * (1.0 - MASK_ALPHA) + c * MASK_ALPHA
    inner = m.copy()  # 4-neighbour erosion: the outline is what it removes
    inner[1:, :] &= m[:-1, :]
    inner[:-1, :] &= m[1:, :]
    inner[:, 1:] &= m[:, :-1]
    inner[:, :-1] &= m[:, 1:]
    out[m & ~inner] = c
    return out.astype(np.uint8)


def _depth_as_grey(depth: np.ndarray) -> np.ndarray:
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    lo, hi = (float(d[valid].min()), float(d[valid].max())) if valid.any() else (0.0, 1.0)
    g = np.where(valid, 255.0 * (1.0 - (d - lo) / max(hi - lo, 1e-6)), 0.0)  # near is bright
    return np.repeat(g.astype(np.uint8)[..., None], 3, axis=2)


def _views(arrays: dict[str, np.ndarray]) -> list[np.ndarray] | None:
    """The K views of a step as RGB images with the masks overlaid; None when it saved none."""
    if "rgb" in arrays:
        base = [np.asarray(v, dtype=np.uint8) for v in arrays["rgb"]]
    elif "depth" in arrays:
        base = [_depth_as_grey(v) for v in arrays["depth"]]
    else:
        return None
    out = []
    for k, img in enumerate(base):
        for name, label in (("location_masks", 3), ("object_masks", 2)):  # object drawn over location
            masks = arrays.get(name)
            if masks is not None and k < len(masks):
                img = _overlay(img, masks[k], LABEL_COLORS[label])
        out.append(img)
    return out


def _step_lines(ep: RecordedEpisode, st: RecordedStep, n: int) -> list[tuple[str, tuple[int, int, int]]]:
    info = st.info
    lines = [(f"{ep.title()}  |  {ep.meta.get('instruction', '')}", TEXT_COLOR),
             (f"step {n + 1}/{len(ep.steps)}: {info.get('plan_text') or '(no plan)'}", TEXT_COLOR)]
    phrases = [f"{w}: {info[k]}" for w, k in (("object", "object_phrase"), ("location", "location_phrase")) if info.get(k)]
    done = f"executed {info.get('executed', 0)}/{info.get('num_poses', 0)} key poses"
    if info.get("completed"):
        done += ", plan step completed"
    lines.append(("   ".join([*phrases, done]), TEXT_COLOR))
    if info.get("failure"):
        lines.append((f"FAILED: {info['failure']}", FAIL_COLOR))
    if n == len(ep.steps) - 1:
        lines.append((f"episode: {ep.status}" + (f" ({ep.end.get('reason')})" if ep.end and ep.end.get("reason") else ""),
                      TEXT_COLOR))
    return lines


class FrameRenderer:
    """Frames of one episode, all the same size: the first step with images sets the views' size,
    the step with the most text the band's height."""

    def __init__(self, ep: RecordedEpisode, font_size: int = 16) -> None:
        self.ep = ep
        self.font = _font(font_size)
        self.line_h = font_size + 6
        self.views = (1, 240, 320)  # K, H, W when no step saved images
        for st in ep.steps:
            a = st.arrays()
            v = _views(a)
            if v is not None:
                self.views = (len(v), *v[0].shape[:2])
                break
        k, h, w = self.views
        self.chars = max(20, int(k * w / max(1.0, float(self.font.getlength("M")) * 0.62)))
        most = max((len(self._lines(n)) for n in range(len(ep.steps))), default=1)
        self.size = (k * w + (k * w) % 2, h + self.line_h * most + 8)
        self.size = (self.size[0], self.size[1] + self.size[1] % 2)  # even sizes for video encoders

    def _lines(self, n: int) -> list[tuple[str, tuple[int, int, int]]]:
        return [(part, color) for text, color in _step_lines(self.ep, self.ep.steps[n], n)
                for part in (textwrap.wrap(text, self.chars) or [""])]

    def render(self, n: int) -> Any:
        """The PIL image of step n (0-based position in the episode)."""
        from PIL import Image, ImageDraw

        k, h, w = self.views
        arrays = self.ep.steps[n].arrays()
        views = _views(arrays)
        img = Image.new("RGB", self.size, BAND_COLOR)
        draw = ImageDraw.Draw(img)
        if views is not None and len(views) == k and all(v.shape[:2] == (h, w) for v in views):
            img.paste(Image.fromarray(np.concatenate(views, axis=1)), (0, 0))
            names = [str(x) for x in arrays["camera_names"]] if "camera_names" in arrays else []
            for i, name in enumerate(names[:k]):
                box = draw.textbbox((i * w + 6, 4), name, font=self.font)
                draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(0, 0, 0))
                draw.text((i * w + 6, 4), name, fill=TEXT_COLOR, font=self.font)
        else:
            draw.rectangle((0, 0, k * w - 1, h - 1), fill=(60, 60, 60))
            draw.text((8, 8), "no images recorded for this step", fill=TEXT_COLOR, font=self.font)
        y = h + 4
        for text, color in self._lines(n):
            draw.text((8, y), text, fill=color, font=self.font)
            y += self.line_h
        return img

    def frames(self) -> Iterator[Any]:
        for n in range(len(self.ep.steps)):
            yield self.render(n)


def write_pngs(ep: RecordedEpisode, out_dir: Path, progress: Callable[[int, int], None] | None = None) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for n, img in enumerate(FrameRenderer(ep).frames()):
        p = out_dir / f"step_{ep.steps[n].index:04d}.png"
        img.save(p)
        paths.append(p)
        if progress is not None:
            progress(n + 1, len(ep.steps))
    return paths


def _cv2_for_video() -> Any:
    try:
        import cv2
    except ImportError as e:
        raise ViewError("--mp4 needs OpenCV's video writer: pip install opencv-python-headless (or pip install "
                        "'gondola-rt[robot]'); --png DIR writes the frames without it") from e
    return cv2


def write_mp4(ep: RecordedEpisode, path: Path, fps: float, progress: Callable[[int, int], None] | None = None) -> Path:
    cv2 = _cv2_for_video()
    if not ep.steps:
        raise ViewError(f"{ep.directory}: the episode has no steps: nothing to put in {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    try:
        for n, img in enumerate(FrameRenderer(ep).frames()):
            if writer is None:
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, img.size)
                if not writer.isOpened():
                    raise ViewError(
                        f"OpenCV {cv2.__version__} has no MP4 (mp4v) encoder to write {path}: install the wheel that "
                        "bundles FFmpeg (pip install opencv-python-headless, in place of a system OpenCV), or use --png DIR")
            writer.write(cv2.cvtColor(np.asarray(img), cv2.COLOR_RGB2BGR))
            if progress is not None:
                progress(n + 1, len(ep.steps))
    finally:
        if writer is not None:
            writer.release()
    if not path.is_file() or path.stat().st_size == 0:
        raise ViewError(f"OpenCV wrote nothing to {path}: check the folder is writable and the disk not full")
    return path


# --- rerun --------------------------------------------------------------------------------------------
def rerun_viewer() -> str | None:
    """The rerun viewer executable when one is installed and a display is there to show it."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return None
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else shutil.which("rerun")


def spawn_viewer(viewer: str, files: Sequence[Path]) -> None:
    subprocess.Popen([viewer, *map(str, files)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True)


# --- the command ----------------------------------------------------------------------------------------
def summary(ep: RecordedEpisode) -> str:
    m = ep.meta
    lines = [f"{ep.directory}: {ep.title()}",
             f"  instruction: {m.get('instruction', '')!r}",
             f"  status: {ep.status}, {len(ep.steps)} steps"]
    for st in ep.steps:
        line = f"  [{st.index}] {st.info.get('plan_text') or '(no plan)'}"
        if st.info.get("failure"):
            line += f"  FAILED: {st.info['failure']}"
        lines.append(line)
    return "\n".join(lines)


def execute(r: ViewRun, progress: Progress | None = None, out: TextIO | None = None) -> int:
    from gondola_rt.record import export_rerun

    progress = progress or Progress()
    out = out if out is not None else sys.stdout
    rrds: list[Path] = []
    for i, d in enumerate(r.episodes):
        ep = load_episode(d)
        tag = f"view: {ep.title()}" + (f" ({i + 1}/{len(r.episodes)})" if len(r.episodes) > 1 else "")
        if r.png is None and r.mp4 is None and r.rerun is None:
            print(summary(ep), file=out)
            continue
        if r.png is not None:
            target = r.out_path(r.png, d)
            paths = write_pngs(ep, target, progress.step(f"{tag} PNG"))
            progress.done(f"{tag}: {len(paths)} PNG frames in {target}")
        if r.mp4 is not None:
            target = write_mp4(ep, r.out_path(r.mp4, d, ".mp4"), r.fps, progress.step(f"{tag} MP4"))
            progress.done(f"{tag}: {len(ep.steps)} frames at {r.fps:g} fps in {target}")
        if r.rerun is not None:
            target = r.out_path(Path(r.rerun), d, ".rrd") if r.rerun else d / "episode.rrd"
            rrds.append(export_rerun(d, target, progress=progress.step(f"{tag} rerun")))
            progress.done(f"{tag}: rerun recording {target}")
    if r.png is None and r.mp4 is None and r.rerun is None:
        print("(--png DIR, --mp4 FILE or --rerun [FILE] show the images)", file=out)
    if r.rerun == "" and rrds:
        viewer = rerun_viewer()
        if viewer is not None:
            spawn_viewer(viewer, rrds)
            progress.done(f"view: opened {len(rrds)} recording(s) in the rerun viewer")
        else:
            progress.done(f"view: no rerun viewer or display here; open it elsewhere with: rerun {' '.join(map(str, rrds))}")
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    r = resolve(args)
    try:
        return execute(r)
    except (ViewError, ImportError, OSError, ValueError) as e:
        print(f"view: {e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("view: interrupted", file=sys.stderr)
        return 130
