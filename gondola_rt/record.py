"""Episode recording that survives interruption, and its loader.

Layout of one episode directory::

    episode.jsonl      one JSON object per line: {"type": "begin"|"step"|"end", ...}
    step_0000.npz      arrays of step 0 (images, depth, label images, masks, cloud, key poses)
    step_0001.npz      ...

Each step's `.npz` is written to a temporary name, fsync'ed and renamed before its JSON line is
appended; every line is flushed and fsync'ed. So whatever is in `episode.jsonl` is on disk with
its arrays, and an interrupted run (Ctrl-C, crash, power loss) loses at most the step in flight.
A torn last line is skipped by `load_episode` (`truncated=True`).

A full disk (ENOSPC, a quota, or the process's file-size limit) stops the recording with a
`RecordSpaceError` naming the file and saying "no space left": the step being written is dropped
(its temporary `.npz` removed, a half-written line cut off again), so the recording stays one that
`load_episode` reads, with every step before it; the loop stops the arm and closes the recording
with an end line when there is room for one.

The begin line holds the instruction and the recorder's `meta` (task, seed, cell: what the runs
that create a recorder know), the loop's action chunk and limits. `find_episodes` lists the
episodes under a directory (`--record DIR` writes `DIR/<task>/seed<S>_ac<AC>/`).

`export_rerun` writes a rerun `.rrd` for visual inspection when `rerun-sdk` is installed: per step
the plan, the K views (colour, depth, label images, one segmentation image per plan phrase), the
fused cloud and the key poses with the gripper's orientation. `gondola-rt view` (PNG frames, MP4,
rerun) reads recordings through this module.
"""

from __future__ import annotations

import errno
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gondola_rt.errors import RecordError
from gondola_rt.labels import Label
from gondola_rt.util.fields import field_of

JSONL = "episode.jsonl"
# the write errors of a full disk, a full quota and a file over RLIMIT_FSIZE
NO_SPACE = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


class RecordSpaceError(RecordError):
    """The disk (or the file-size limit) is full: the message names the file that could not be
    written and what the recording holds."""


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

    def __init__(self, directory: str | os.PathLike, *, save_images: bool = True, compress: bool = True,
                 meta: dict[str, Any] | None = None) -> None:
        self.directory = Path(directory)
        self.meta = dict(meta or {})  # written into the begin line (task, seed, cell, ...)
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / JSONL
        if path.exists() and path.stat().st_size > 0:
            raise FileExistsError(f"{path} already holds an episode; record into a new directory")
        self.save_images = save_images
        self.compress = compress
        self.path = path
        # unbuffered: a write that fails leaves nothing queued to land later, after another line
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        _fsync_dir(self.directory)
        self.num_steps = 0
        self.failed: str | None = None  # the message of the write that stopped the recording

    @property
    def closed(self) -> bool:
        return self._fd is None

    def _holds(self) -> str:
        n = self.num_steps
        last = "no step" if n == 0 else "step 0" if n == 1 else f"steps 0..{n - 1}"
        return f"the recording {self.directory} holds {last} (gondola_rt.record.load_episode reads it)"

    def _write_failed(self, path: Path, what: str, e: OSError) -> RecordError:
        why = e.strerror or str(e)
        if e.errno in NO_SPACE:
            err: RecordError = RecordSpaceError(f"{path}: no space left to write {what} ({why}); {self._holds()}")
        else:
            err = RecordError(f"{path}: cannot write {what} ({why}); {self._holds()}")
        self.failed = str(err)
        return err

    def _line(self, obj: dict[str, Any]) -> None:
        if self._fd is None:
            raise RecordError(f"recorder for {self.directory} is closed")
        data = (json.dumps(obj, default=_jsonable) + "\n").encode("utf-8")
        start = os.fstat(self._fd).st_size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view):]
            os.fsync(self._fd)
        except OSError as e:
            try:  # cut a half-written line off again: every line in the file stays whole
                os.ftruncate(self._fd, start)
            except OSError:
                pass  # the loader skips a torn last line
            raise self._write_failed(self.path, f"the {obj.get('type')} line", e) from None

    def begin(self, instruction: str, **meta: Any) -> None:
        self._line({"type": "begin", "instruction": instruction, "wall_time": time.time(), **self.meta, **meta})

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
                v = field_of(obs, name)
                if v is not None:
                    arrays[name] = np.asarray(v)
            names = field_of(obs, "camera_names")
            if names:
                arrays["camera_names"] = np.asarray([str(n) for n in names])  # unicode, loads without pickle
            if self.save_images:
                for name in ("rgb", "depth"):
                    v = field_of(obs, name)
                    if v is not None:
                        arrays[name] = np.asarray(v)
        if plan is not None:
            for name in ("object_masks", "location_masks"):
                v = field_of(plan, name)
                if v is not None:
                    arrays[name] = np.asarray(v, dtype=bool)
        if label_images is not None:
            arrays["label_images"] = np.asarray(label_images, dtype=np.uint8)
        if cloud is not None:
            for name in ("xyz", "rgb", "label", "features", "centroid"):
                v = field_of(cloud, name)
                if v is not None:
                    arrays[f"cloud_{name}"] = np.asarray(v)
        if key_poses is not None:
            kp = field_of(key_poses, "poses")  # a KeyPoses or a bare (T,9) array
            arrays["key_poses"] = np.asarray(kp if kp is not None else key_poses)
        if executed_poses is not None:
            arrays["executed_poses"] = np.asarray(executed_poses)

        npz_name = None
        if arrays:
            npz_name = f"step_{index:04d}.npz"
            final = self.directory / npz_name
            tmp = self.directory / (npz_name + ".tmp")
            try:
                with open(tmp, "wb") as f:
                    (np.savez_compressed if self.compress else np.savez)(f, **arrays)
                    f.flush()
                    os.fsync(f.fileno())
            except OSError as e:
                tmp.unlink(missing_ok=True)  # the partial file would hold the space the end line needs
                raise self._write_failed(final, f"step {index}'s arrays", e) from None
            os.replace(tmp, final)
            _fsync_dir(self.directory)
        line = {"type": "step", **info, "index": index, "arrays": npz_name}
        if plan is not None:
            line.setdefault("plan_text", field_of(plan, "text"))
            line.setdefault("planner_timings_ms", field_of(plan, "timings_ms"))
        try:
            self._line(line)
        except RecordError:
            if npz_name:  # arrays no line lists: they would only hold space
                (self.directory / npz_name).unlink(missing_ok=True)
            raise
        self.num_steps += 1
        return self.directory / npz_name if npz_name else None

    def end(self, **result: Any) -> None:
        """Write the closing line and close the file (idempotent once closed). After a write that
        failed, the end line is tried once and a second failure is not raised: the first one is
        what the caller is handling, and the recording without an end line loads all the same."""
        if self._fd is None:
            return
        failed_before = self.failed is not None
        try:
            self._line({"type": "end", "wall_time": time.time(), **result})
        except RecordError:
            if not failed_before:
                raise
        finally:
            self.close()

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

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

    @property
    def meta(self) -> dict[str, Any]:
        """The begin line without its bookkeeping: instruction, task, seed, cell, action_chunk, ..."""
        return {k: v for k, v in (self.begin or {}).items() if k not in ("type", "wall_time")}

    @property
    def status(self) -> str:
        if self.end is not None:
            return str(self.end.get("status", "ended"))
        return "truncated" if self.truncated else "incomplete (no end line)"

    def title(self) -> str:
        """One line naming the episode: task, seed, action chunk and cell where recorded, else the folder."""
        m = self.meta
        parts = [str(m["task"]) if m.get("task") else self.directory.name]
        if m.get("seed") is not None:
            parts.append(f"seed {m['seed']}")
        if m.get("action_chunk") is not None:
            parts.append(f"AC={m['action_chunk']}")
        if m.get("cell"):
            parts.append(f"cell {m['cell']}")
        return " ".join(parts)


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
            raise RecordError(f"{path}:{n + 1}: not JSON ({e})") from None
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
            raise RecordError(f"{path}:{n + 1}: unknown record type {kind!r}")
    return ep


def find_episodes(root: str | os.PathLike) -> list[Path]:
    """The episode directories at or under `root` (one episode, or a `--record` tree), sorted.
    FileNotFoundError saying what was looked for when there is none."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such directory (give a recording: a directory with {JSONL}, or "
                                "the --record DIR of a run)")
    if (root / JSONL).is_file():
        return [root]
    found = sorted(p.parent for p in root.rglob(JSONL) if p.is_file())
    if not found:
        raise FileNotFoundError(f"{root} holds no recording: no {JSONL} in it or below it (record one with "
                                "gondola-rt --sim --record DIR)")
    return found


# ---------------------------------------------------------------------------------------------
# rerun export (optional)

# label ids of the label images and the fused cloud (gondola_rt.loop: object 2 over location 3)
LABEL_COLORS = {Label.ROBOT: (120, 120, 120), Label.OBJECT: (255, 90, 0), Label.LOCATION: (0, 140, 255)}
MAX_KEY_POSES = 5  # interfaces.KeyPoses


def _unit_quats(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T,4) xyzw normalised, identity where a row is zero or non-finite, and the (T,) validity."""
    n = np.linalg.norm(q, axis=1)
    ok = np.isfinite(n) & (n > 1e-9)
    out = np.tile([0.0, 0.0, 0.0, 1.0], (len(q), 1))
    out[ok] = q[ok] / n[ok, None]
    return out, ok


def _tool_z(q: np.ndarray) -> np.ndarray:
    """(T,3) the tool z axis (the approach direction) of unit xyzw quaternions: R[:, :, 2]."""
    x, y, z, w = q.T
    return np.stack([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)], axis=1)


def export_rerun(directory: str | os.PathLike, out_path: str | os.PathLike | None = None, *,
                 progress: Any = None) -> Path:
    """Write `<directory>/episode.rrd` (or `out_path`) for `rerun episode.rrd`. Needs rerun-sdk.
    `progress(done, total)` is called after each step."""
    try:
        import rerun as rr  # lazy: optional dependency
    except ImportError as e:
        raise ImportError("export_rerun needs the rerun SDK: pip install rerun-sdk (or gondola-rt[viz])") from e
    ep = load_episode(directory)
    out = Path(out_path) if out_path is not None else Path(directory) / "episode.rrd"
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("gondola_rt_episode")
    rec.save(str(out))

    def set_step(i: int) -> None:
        if hasattr(rec, "set_time"):
            rec.set_time("step", sequence=i)
        else:  # rerun < 0.23
            rr.set_time_sequence("step", i, recording=rec)

    meta = ep.meta
    doc = [f"# {ep.title()}", "", f"instruction: {meta.get('instruction', '')}", f"status: {ep.status}"]
    doc += [f"{k}: {v}" for k, v in meta.items() if k != "instruction"]
    rec.log("episode", rr.TextDocument("\n".join(doc), media_type="text/markdown"), static=True)
    axes = getattr(rr, "TransformAxes3D", None)  # rerun >= 0.24; before, Transform3D(axis_length=)
    for n, st in enumerate(ep.steps):
        set_step(st.index)
        a = st.arrays()
        text = f"[{st.index}] {st.info.get('plan_text') or ''}"
        if st.info.get("failure"):
            text += f"  FAILED: {st.info['failure']}"
        rec.log("plan", rr.TextLog(text))
        phrases = {2: st.info.get("object_phrase"), 3: st.info.get("location_phrase")}
        rec.log("world", rr.AnnotationContext([
            rr.AnnotationInfo(id=i, label=(f"{w}: {phrases[i]}" if phrases.get(i) else w), color=LABEL_COLORS[i])
            for i, w in ((1, "robot"), (2, "object"), (3, "location"))]))
        if "cloud_xyz" in a:
            rec.log(
                "world/cloud",
                rr.Points3D(a["cloud_xyz"], colors=a.get("cloud_rgb"), class_ids=a.get("cloud_label"), radii=0.004),
            )
        kp_shown: set[int] = set()
        if "key_poses" in a and len(a["key_poses"]):
            kp = np.asarray(a["key_poses"], dtype=np.float64).reshape(-1, 9)
            quats, valid = _unit_quats(kp[:, 3:7])
            opened = kp[:, 7] >= 0.5
            colors = np.where(opened[:, None], [40, 200, 40], [220, 40, 40])
            labels = [f"{i} {'open' if o else 'closed'}{' stop' if s > 0.5 else ''}"
                      for i, (o, s) in enumerate(zip(opened, kp[:, 8]))]
            rec.log("world/key_poses", rr.Points3D(kp[:, :3], radii=0.01, colors=colors, labels=labels))
            if valid.any():
                rec.log("world/key_poses/approach", rr.Arrows3D(origins=kp[valid, :3], vectors=0.08 * _tool_z(quats[valid]),
                                                               colors=colors[valid]))
            for i in np.nonzero(valid)[0]:
                kp_shown.add(int(i))
                path = f"world/key_poses/{i}"
                if axes is not None:
                    rec.log(path, rr.Transform3D(translation=kp[i, :3], quaternion=rr.Quaternion(xyzw=quats[i])))
                    rec.log(path, axes(axis_length=0.05))
                else:
                    rec.log(path, rr.Transform3D(translation=kp[i, :3], quaternion=rr.Quaternion(xyzw=quats[i]),
                                                 axis_length=0.05))
        else:
            rec.log("world/key_poses", rr.Clear(recursive=False))
            rec.log("world/key_poses/approach", rr.Clear(recursive=False))
        for i in set(range(MAX_KEY_POSES)) - kp_shown:  # a shorter chunk than the step before
            rec.log(f"world/key_poses/{i}", rr.Clear(recursive=False))
        if "executed_poses" in a and len(a["executed_poses"]):
            rec.log("world/executed", rr.Points3D(np.asarray(a["executed_poses"])[:, :3], radii=0.006,
                                                  colors=[255, 0, 255]))
        else:
            rec.log("world/executed", rr.Clear(recursive=False))
        names = [str(x) for x in a["camera_names"]] if "camera_names" in a else []
        for k in range(len(a.get("world_from_camera", []))):
            cam = f"world/{names[k] if k < len(names) else f'cam{k}'}"
            t = a["world_from_camera"][k]
            rec.log(cam, rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]))
            size = next((a[n].shape[1:3] for n in ("rgb", "depth") if n in a), None)
            if "intrinsics" in a and size is not None:
                fx, fy, cx, cy = a["intrinsics"][k]
                h, w = size
                rec.log(cam, rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy], width=w, height=h))
            if "rgb" in a:
                rec.log(f"{cam}/rgb", rr.Image(a["rgb"][k]))
            if "depth" in a:
                d = a["depth"][k]
                if np.issubdtype(d.dtype, np.integer) and "depth_scale" in a:
                    meter = 1.0 / float(np.ravel(a["depth_scale"])[min(k, np.size(a["depth_scale"]) - 1)])
                else:
                    meter = 1.0  # float depth is metres
                rec.log(f"{cam}/depth", rr.DepthImage(d, meter=meter))
            if "label_images" in a:
                rec.log(f"{cam}/labels", rr.SegmentationImage(a["label_images"][k]))
            for name, cid in (("object", 2), ("location", 3)):
                masks = a.get(f"{name}_masks")
                if masks is not None and k < len(masks):
                    rec.log(f"{cam}/mask/{name}", rr.SegmentationImage(masks[k].astype(np.uint8) * cid))
                else:
                    rec.log(f"{cam}/mask/{name}", rr.Clear(recursive=False))
        if progress is not None:
            progress(n + 1, len(ep.steps))
    rec.log("episode/result", rr.TextLog(f"{meta.get('instruction', '')}: {ep.status}"))
    if hasattr(rec, "disconnect"):
        rec.disconnect()  # flushes and closes the .rrd
    else:
        rec.flush()
    return out
