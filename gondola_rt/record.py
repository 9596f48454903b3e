"""Episode recording that survives interruption, and its loader.

Layout of one episode directory::

    episode.jsonl      one JSON object per line: {"type": "begin"|"step"|"end", ...}
    step_0000.npz      arrays of step 0 (images, depth, label images, masks, cloud, key poses)
    step_0001.npz      ...

Each step's `.npz` is written to a temporary name, fsync'ed and renamed before its JSON line is
appended; every line is flushed and fsync'ed. So whatever is in `episode.jsonl` is on disk with
its arrays, and an interrupted run (Ctrl-C, crash, power loss) loses at most the step in flight.
A torn last line is skipped by `load_episode` (`truncated=True`).

`export_rerun` writes a rerun `.rrd` for visual inspection when `rerun-sdk` is installed.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

JSONL = "episode.jsonl"


def _get(obj: Any, name: str) -> Any:
    if obj is None:
        return None
    if isinstance(obj, dict):
        return obj.get(name)
    return getattr(obj, name, None)


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "__dict__"):
        return {k: v for k, v in vars(o).items() if not k.startswith("_")}
    return repr(o)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return  # not supported on this platform/filesystem
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class EpisodeRecorder:
    """Writes one episode into `directory` (created; must not already hold an episode)."""

    def __init__(self, directory: str | os.PathLike, *, save_images: bool = True, compress: bool = True) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / JSONL
        if path.exists() and path.stat().st_size > 0:
            raise FileExistsError(f"{path} already holds an episode; record into a new directory")
        self.save_images = save_images
        self.compress = compress
        self._file = open(path, "a", encoding="utf-8")
        _fsync_dir(self.directory)
        self.num_steps = 0

    @property
    def closed(self) -> bool:
        return self._file.closed

    def _line(self, obj: dict[str, Any]) -> None:
        if self._file.closed:
            raise ValueError(f"recorder for {self.directory} is closed")
        self._file.write(json.dumps(obj, default=_jsonable) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def begin(self, instruction: str, **meta: Any) -> None:
        self._line({"type": "begin", "instruction": instruction, "wall_time": time.time(), **meta})

    def record_step(
        self,
        info: dict[str, Any],
        *,
        obs: Any = None,
        plan: Any = None,
        label_images: np.ndarray | None = None,
        cloud: Any = None,
        key_poses: Any = None,
        executed_poses: np.ndarray | None = None,
    ) -> Path | None:
        """Write the step's arrays (whatever is given), then its JSON line. Returns the .npz path."""
        index = int(info.get("index", self.num_steps))
        arrays: dict[str, np.ndarray] = {}
        if obs is not None:
            for name in ("intrinsics", "world_from_camera", "world_from_link", "joints", "depth_scale"):
                v = _get(obs, name)
                if v is not None:
                    arrays[name] = np.asarray(v)
            if self.save_images:
                for name in ("rgb", "depth"):
                    v = _get(obs, name)
                    if v is not None:
                        arrays[name] = np.asarray(v)
        if plan is not None:
            for name in ("object_masks", "location_masks"):
                v = _get(plan, name)
                if v is not None:
                    arrays[name] = np.asarray(v, dtype=bool)
        if label_images is not None:
            arrays["label_images"] = np.asarray(label_images, dtype=np.uint8)
        if cloud is not None:
            for name in ("xyz", "rgb", "label", "features", "centroid"):
                v = _get(cloud, name)
                if v is not None:
                    arrays[f"cloud_{name}"] = np.asarray(v)
        if key_poses is not None:
            kp = _get(key_poses, "poses")  # a KeyPoses or a bare (T,9) array
            arrays["key_poses"] = np.asarray(kp if kp is not None else key_poses)
        if executed_poses is not None:
            arrays["executed_poses"] = np.asarray(executed_poses)

        npz_name = None
        if arrays:
            npz_name = f"step_{index:04d}.npz"
            final = self.directory / npz_name
            tmp = self.directory / (npz_name + ".tmp")
            with open(tmp, "wb") as f:
                (np.savez_compressed if self.compress else np.savez)(f, **arrays)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
            _fsync_dir(self.directory)
        line = {"type": "step", **info, "index": index, "arrays": npz_name}
        if plan is not None:
            line.setdefault("plan_text", _get(plan, "text"))
            line.setdefault("planner_timings_ms", _get(plan, "timings_ms"))
        self._line(line)
        self.num_steps += 1
        return self.directory / npz_name if npz_name else None

    def end(self, **result: Any) -> None:
        """Write the closing line and close the file (idempotent once closed)."""
        if self._file.closed:
            return
        try:
            self._line({"type": "end", "wall_time": time.time(), **result})
        finally:
            self.close()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> "EpisodeRecorder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# loading


@dataclass
class RecordedStep:
    index: int
    info: dict[str, Any]
    path: Path | None  # the .npz, None when the step saved no arrays

    def arrays(self) -> dict[str, np.ndarray]:
        if self.path is None:
            return {}
        with np.load(self.path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}


@dataclass
class RecordedEpisode:
    directory: Path
    begin: dict[str, Any] | None
    steps: list[RecordedStep] = field(default_factory=list)
    end: dict[str, Any] | None = None
    truncated: bool = False  # the last line was torn (the run died while writing it)

    @property
    def complete(self) -> bool:
        return self.end is not None


def load_episode(directory: str | os.PathLike) -> RecordedEpisode:
    directory = Path(directory)
    path = directory / JSONL
    if not path.exists():
        raise FileNotFoundError(f"no {JSONL} in {directory}")
    ep = RecordedEpisode(directory, None)
    lines = path.read_text(encoding="utf-8").split("\n")
    for n, raw in enumerate(lines):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
        except json.JSONDecodeError as e:
            if n >= len(lines) - 2:  # only the last line may be torn
                ep.truncated = True
                break
            raise ValueError(f"{path}:{n + 1}: not JSON ({e})") from None
        kind = obj.get("type")
        if kind == "begin":
            ep.begin = obj
        elif kind == "step":
            arr = obj.get("arrays")
            p = directory / arr if arr else None
            ep.steps.append(RecordedStep(int(obj["index"]), obj, p if p is not None and p.exists() else None))
        elif kind == "end":
            ep.end = obj
        else:
            raise ValueError(f"{path}:{n + 1}: unknown record type {kind!r}")
    return ep


# ---------------------------------------------------------------------------------------------
# rerun export (optional)


def export_rerun(directory: str | os.PathLike, out_path: str | os.PathLike | None = None) -> Path:
    """Write `<directory>/episode.rrd` (or `out_path`) for `rerun episode.rrd`. Needs rerun-sdk."""
    try:
        import rerun as rr  # lazy: optional dependency
    except ImportError as e:
        raise ImportError("export_rerun needs the rerun SDK: pip install rerun-sdk") from e
    ep = load_episode(directory)
    out = Path(out_path) if out_path is not None else Path(directory) / "episode.rrd"
    instruction = (ep.begin or {}).get("instruction", "")
    rr.init("gondola_rt_episode", spawn=False)
    rr.save(str(out))

    def set_step(i: int) -> None:
        if hasattr(rr, "set_time"):
            rr.set_time("step", sequence=i)
        else:  # rerun < 0.23
            rr.set_time_sequence("step", i)

    for st in ep.steps:
        set_step(st.index)
        a = st.arrays()
        text = f"[{st.index}] {st.info.get('plan_text') or ''}"
        if st.info.get("failure"):
            text += f"  FAILED: {st.info['failure']}"
        rr.log("plan", rr.TextLog(text))
        if "cloud_xyz" in a:
            rr.log(
                "world/cloud",
                rr.Points3D(a["cloud_xyz"], colors=a.get("cloud_rgb"), class_ids=a.get("cloud_label"), radii=0.004),
            )
        if "key_poses" in a and len(a["key_poses"]):
            kp = a["key_poses"]
            rr.log("world/key_poses", rr.Points3D(kp[:, :3], radii=0.01, colors=[255, 0, 255]))
        for k in range(len(a.get("world_from_camera", []))):
            cam = f"world/cam{k}"
            t = a["world_from_camera"][k]
            rr.log(cam, rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]))
            if "intrinsics" in a and "rgb" in a:
                fx, fy, cx, cy = a["intrinsics"][k]
                h, w = a["rgb"].shape[1:3]
                rr.log(cam, rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy], width=w, height=h))
            if "rgb" in a:
                rr.log(f"{cam}/rgb", rr.Image(a["rgb"][k]))
            if "label_images" in a:
                rr.log(f"{cam}/labels", rr.SegmentationImage(a["label_images"][k]))
    rr.log("episode", rr.TextLog(f"{instruction}: {(ep.end or {}).get('status', 'incomplete')}"))
    if hasattr(rr, "disconnect"):
        rr.disconnect()  # flushes and closes the .rrd
    return out
