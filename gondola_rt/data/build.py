"""Generation of the three datasets: episodes in worker processes, resumable, with a manifest.

One unit of work is one training episode (variation, seed). A finished episode is a folder
renamed into place from a temporary name, so a killed run leaves either the whole folder or
none (stale temporary folders are removed on the next run); a failed demonstration leaves a
`seed<S>.failed.json` marker. A rerun with the same options skips both and runs the rest.
Per variation, seeds `seed, seed+1, ...` run until `episodes` succeeded (at most
`episodes + max(2, episodes // 4)` tries), so the dataset depends only on the options.

After the episodes: the dataset JSONLs (the episodes' parts concatenated in variation and seed
order, and the pseudo long-horizon pairs) and `manifest.json` (options, episodes, a SHA-256 of
every file), each written to a temporary name and renamed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from gondola_rt.errors import DataError
from gondola_rt.data.records import FORMAT, episode_dir_name, fsync_dir, write_episode

DATASETS = ("planning", "referring", "long_horizon")
MANIFEST = "manifest.json"
CONFIG = "config.json"
# options that change what an episode folder holds: a rerun must use the same ones
EPISODE_OPTIONS = ("cams", "views", "max_steps")


class BuildError(DataError, RuntimeError):
    pass


@dataclass(frozen=True)
class BuildConfig:
    out: str
    variations: tuple[str, ...]
    episodes: int = 1
    seed: int = 0
    cams: str = "gembench4"
    views: tuple[str, ...] | None = None  # a subset of the cell's cameras (None: all)
    max_steps: int = 25
    jobs: int = 1
    long_pairs: int | None = None  # None: as many pairs as planning episodes
    instruction_llm: str | None = None  # an OpenAI-compatible endpoint for the joint instructions
    instruction_llm_model: str = "default"

    def max_attempts(self) -> int:
        return self.episodes + max(2, self.episodes // 4)


@dataclass
class EpisodeSummary:
    variation: str
    seed: int
    status: str  # "done" | "failed" | "error"
    rel: str
    reason: str = ""
    num_keysteps: int = 0
    wall_s: float = 0.0
    skipped: bool = False  # found on disk from an earlier run


@dataclass
class BuildReport:
    out: str
    episodes: list[EpisodeSummary] = field(default_factory=list)
    lines: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0

    def ran(self) -> list[EpisodeSummary]:
        return [e for e in self.episodes if not e.skipped]


# --- one episode (runs in a worker) ---------------------------------------------------------------

_CTX = None
_CTX_CAMS: str | None = None


def _init_worker(cams: str, threads: int) -> None:
    global _CTX, _CTX_CAMS
    from gondola_rt.sim.runner import SimContext

    _CTX, _CTX_CAMS = SimContext(cams, fusion_threads=threads), cams


@dataclass(frozen=True)
class EpisodeWriter:
    """The build's worker config for the episode engine (`gondola_rt.eval.engine`, the one that
    schedules `gondola-rt eval` and `--sim --jobs`): each worker process holds one simulator and
    writes the episodes (variation, seed) it is given; a worker that dies has its episode run again
    a bounded number of times, then it is an error that a rerun retries."""

    out: str
    cams: str
    views: tuple[str, ...] | None
    max_steps: int
    fusion_threads: int = 0
    record_root: str | None = None  # the engine's field; episodes are written under `out`

    def context(self) -> "EpisodeWriter":
        if _CTX is None or _CTX_CAMS != self.cams:
            _init_worker(self.cams, self.fusion_threads)
        return self

    def run(self, spec: tuple[str, int], *, record_root: str | None = None, max_steps: int = 25) -> EpisodeSummary:
        variation, seed = spec
        return run_one(self.out, variation, seed, self.views, max_steps)

    def failed(self, spec: tuple[str, int], reason: str, attempts: int) -> EpisodeSummary:
        variation, seed = spec
        return EpisodeSummary(variation, seed, "error", episode_dir_name(variation, seed), reason=reason)


def _failed_marker(root: Path, rel: str) -> Path:
    return root / (rel + ".failed.json")


def _existing(root: Path, variation: str, seed: int) -> EpisodeSummary | None:
    rel = episode_dir_name(variation, seed)
    meta = root / rel / "meta.json"
    if meta.is_file():
        m = json.loads(meta.read_text(encoding="utf-8"))
        return EpisodeSummary(variation, seed, "done", rel, num_keysteps=int(m["num_keysteps"]), skipped=True)
    fail = _failed_marker(root, rel)
    if fail.is_file():
        m = json.loads(fail.read_text(encoding="utf-8"))
        return EpisodeSummary(variation, seed, "failed", rel, reason=m.get("reason", ""), skipped=True)
    return None


def _atomic_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def run_one(root: str, variation: str, seed: int, views: tuple[str, ...] | None, max_steps: int) -> EpisodeSummary:
    """Runs and writes one episode (in the worker's context); never raises for a failed demo."""
    from gondola_rt.data.expert import run_demo
    from gondola_rt.sim.tasks import training_tasks

    r = Path(root)
    rel = episode_dir_name(variation, seed)
    t0 = time.perf_counter()
    assert _CTX is not None
    try:
        demo = run_demo(_CTX, training_tasks()[variation], variation, seed, cameras=views, max_steps=max_steps)
    except Exception as e:  # a scene that cannot be built is a failed episode, the run goes on
        reason = f"{type(e).__name__}: {e}"
        (r / rel).parent.mkdir(parents=True, exist_ok=True)
        _atomic_json(_failed_marker(r, rel), {"variation": variation, "seed": seed, "reason": reason})
        return EpisodeSummary(variation, seed, "error", rel, reason=reason, wall_s=time.perf_counter() - t0)
    final = r / rel
    final.parent.mkdir(parents=True, exist_ok=True)
    if not demo.success or not demo.frames:
        reason = f"{demo.status}: {demo.reason}"
        _atomic_json(_failed_marker(r, rel), {"variation": variation, "seed": seed, "reason": reason})
        return EpisodeSummary(variation, seed, "failed", rel, reason=reason, wall_s=time.perf_counter() - t0)
    tmp_rel = f"{Path(rel).parent.as_posix()}/.{Path(rel).name}.tmp-{os.getpid()}"
    tmp = r / tmp_rel
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    write_episode(demo, r, rel, into=tmp_rel)
    fsync_dir(tmp)
    os.replace(tmp, final)
    fsync_dir(final.parent)
    return EpisodeSummary(variation, seed, "done", rel, num_keysteps=len(demo.frames), wall_s=time.perf_counter() - t0)


# --- progress -------------------------------------------------------------------------------------


class Progress:
    """A one-line progress bar on a terminal, else a line every 10 %."""

    def __init__(self, total: int, stream=None, width: int = 30) -> None:
        self.total, self.done, self.width = total, 0, width
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._last_decile = -1

    def update(self, summary: EpisodeSummary) -> None:
        self.done += 1
        el = time.perf_counter() - self.t0
        rate = el / self.done
        eta = rate * (self.total - self.done)
        fill = int(self.width * self.done / max(self.total, 1))
        bar = "#" * fill + "." * (self.width - fill)
        msg = (f"[{bar}] {self.done}/{self.total} episodes, {rate:.1f} s each, eta {eta:.0f} s"
               f"  {summary.variation} seed {summary.seed}: {summary.status}")
        if self.tty:
            self.stream.write("\r" + msg[:150].ljust(150))
            if self.done == self.total:
                self.stream.write("\n")
        else:
            decile = 10 * self.done // max(self.total, 1)
            if decile != self._last_decile or summary.status != "done":
                self.stream.write(msg + (f" ({summary.reason})" if summary.reason else "") + "\n")
                self._last_decile = decile
        self.stream.flush()


# --- the whole build --------------------------------------------------------------------------------


def _check_config(root: Path, cfg: BuildConfig) -> None:
    path = root / CONFIG
    want = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items() if k in EPISODE_OPTIONS}
    want["format"] = FORMAT
    if path.is_file():
        have = json.loads(path.read_text(encoding="utf-8"))
        for k, v in want.items():
            if have.get(k) != v:
                raise BuildError(f"{path}: this folder was generated with {k}={have.get(k)!r}, not {v!r}; rerun "
                                 f"with the same --{k.replace('_', '-')} to resume, or write into a new folder")
    else:
        _atomic_json(path, want)


def _remove_stale(root: Path) -> None:
    ep = root / "episodes"
    if not ep.is_dir():
        return
    for p in sorted(ep.glob("*/.*.tmp-*")):
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def _run_jobs(cfg: BuildConfig, todo: list[tuple[str, int]], on_done: Callable[[EpisodeSummary], None]) -> list[EpisodeSummary]:
    from gondola_rt.eval.engine import make_local

    out: list[EpisodeSummary] = []

    def on_result(_: int, r: EpisodeSummary) -> None:
        out.append(r)
        on_done(r)

    if todo:
        make_local(cfg.jobs).run(todo, EpisodeWriter(cfg.out, cfg.cams, cfg.views, cfg.max_steps), on_result)
    return out


def build(cfg: BuildConfig, progress: bool = True) -> BuildReport:
    from gondola_rt.sim.tasks import training_tasks

    t0 = time.perf_counter()
    known = training_tasks()
    unknown = [v for v in cfg.variations if v not in known]
    if unknown:
        raise BuildError(f"unknown training variation(s) {unknown}; the training split is: {', '.join(known)}")
    if cfg.episodes < 1:
        raise BuildError(f"episodes must be >= 1, got {cfg.episodes}")
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    _check_config(root, cfg)
    _remove_stale(root)

    results: dict[tuple[str, int], EpisodeSummary] = {}
    tried = {v: 0 for v in cfg.variations}
    bar = Progress(len(cfg.variations) * cfg.episodes) if progress else None
    while True:
        todo: list[tuple[str, int]] = []
        for v in cfg.variations:
            done = sum(1 for (vv, _), r in results.items() if vv == v and r.status == "done")
            need = cfg.episodes - done
            while need > 0 and tried[v] < cfg.max_attempts():
                s = cfg.seed + tried[v]
                tried[v] += 1
                found = _existing(root, v, s)
                if found is not None:
                    results[(v, s)] = found
                    if found.status == "done":
                        need -= 1
                        if bar:
                            bar.update(found)
                    continue
                todo.append((v, s))
                need -= 1
        if not todo:
            break

        def on_done(r: EpisodeSummary) -> None:
            if bar is None:
                return
            if r.status == "done":
                bar.update(r)
            else:
                bar.stream.write(f"  {r.variation} seed {r.seed}: {r.status} ({r.reason}); another seed follows\n")

        for r in _run_jobs(cfg, todo, on_done):
            results[(r.variation, r.seed)] = r
    report = BuildReport(cfg.out, [results[k] for k in sorted(results, key=lambda k: (cfg.variations.index(k[0]), k[1]))])
    report.lines = assemble(cfg, [e for e in report.episodes if e.status == "done"])
    report.wall_s = time.perf_counter() - t0
    return report


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def _write_lines_atomic(path: Path, lines: Sequence[dict[str, Any]]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        for line in lines:
            f.write(json.dumps(line, separators=(",", ":")) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def assemble(cfg: BuildConfig, done: list[EpisodeSummary]) -> dict[str, int]:
    """The dataset JSONLs and the manifest from the finished episodes (in report order)."""
    from gondola_rt.data.long_horizon import level4_skeletons, make_pairs, pair_lines

    root = Path(cfg.out)
    per_var: dict[str, list[EpisodeSummary]] = {}
    for e in done:
        per_var.setdefault(e.variation, []).append(e)
    chosen = [e for v in cfg.variations for e in per_var.get(v, [])[: cfg.episodes]]
    planning, referring, episodes = [], [], []
    for e in chosen:
        d = root / e.rel
        meta = json.loads((d / "meta.json").read_text(encoding="utf-8"))
        meta["rel"] = e.rel
        lines = _read_jsonl(d / "planning.jsonl")
        planning += lines
        referring += _read_jsonl(d / "referring.jsonl")
        episodes.append({"task": meta["task"], "plan": meta["plan"], "meta": meta, "planning": lines})
    count = len(episodes) if cfg.long_pairs is None else cfg.long_pairs
    pairs = make_pairs(episodes, count, cfg.seed, level4_skeletons()) if count else []
    long_lines = []
    joiner = cache = None
    if cfg.instruction_llm and pairs:
        from gondola_rt.data.llm_join import JoinCache, LlmJoiner, LlmJoinError

        joiner, cache = LlmJoiner(cfg.instruction_llm, cfg.instruction_llm_model), JoinCache(root)
    for i, (a, b, t) in enumerate(pairs):
        joint = None
        if joiner is not None:
            ea, eb = episodes[a]["meta"], episodes[b]["meta"]
            try:
                joint = cache.get_or_ask(joiner, ea["rel"], eb["rel"], t, ea["instruction"], eb["instruction"])
            except LlmJoinError as e:
                raise BuildError(str(e)) from None
        long_lines += pair_lines(i, episodes[a], episodes[b], t, joint)
    data = {"planning": planning, "referring": referring, "long_horizon": long_lines}
    for name, lines in data.items():
        _write_lines_atomic(root / f"{name}.jsonl", lines)
    files: dict[str, str] = {}
    for e in chosen:
        for p in sorted((root / e.rel).rglob("*")):
            if p.is_file():
                files[p.relative_to(root).as_posix()] = sha256_file(p)
    manifest = {
        "format": FORMAT,
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items() if k not in ("out", "jobs")},
        "episodes": [{"variation": e.variation, "seed": e.seed, "dir": e.rel, "num_keysteps": e.num_keysteps}
                     for e in chosen],
        "failed": [{"variation": r.variation, "seed": r.seed, "reason": r.reason} for r in _failed(root, cfg)],
        "datasets": {name: {"file": f"{name}.jsonl", "lines": len(lines), "sha256": sha256_file(root / f"{name}.jsonl")}
                     for name, lines in data.items()},
        "pairs": [{"a": episodes[a]["meta"]["rel"], "b": episodes[b]["meta"]["rel"], "template": t} for a, b, t in pairs],
        "files": files,
    }
    _atomic_json(root / MANIFEST, manifest)
    return {k: len(v) for k, v in data.items()}


def _failed(root: Path, cfg: BuildConfig) -> list[EpisodeSummary]:
    out = []
    for v in cfg.variations:
        for p in sorted((root / "episodes" / v).glob("seed*.failed.json")):
            m = json.loads(p.read_text(encoding="utf-8"))
            out.append(EpisodeSummary(v, int(m["seed"]), "failed", p.relative_to(root).as_posix(), reason=m.get("reason", "")))
    return out
