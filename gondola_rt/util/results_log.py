"""A run's results on disk: the append-only log of finished episodes beside the results JSON.

`<out>.episodes.jsonl` (for results/x.json: results/x.episodes.jsonl) gets one line per episode
as it finishes, flushed and fsynced, so an interrupted or killed run keeps every finished
episode; the results JSON is built from it. Its first line holds the run's settings (what
decides an episode's outcome besides its task, seed and action chunk); `--resume` reads the log,
refuses when the settings differ, and skips the episodes it holds.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping

from gondola_rt.errors import RecordError

LOG_FORMAT = "gondola-rt-episodes/1"


class ResultsFileError(RecordError):
    """A results file or log that cannot be written or resumed; the message names the path."""


def log_path(out: str | os.PathLike) -> Path:
    p = Path(out)
    stem = p.with_suffix("") if p.suffix == ".json" else p
    return stem.with_name(stem.name + ".episodes.jsonl")


def check_writable_dir(d: Path, what: str) -> None:
    """Creates `d` if needed and writes (and removes) a probe file in it."""
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".gondola-rt-probe-", dir=d)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ResultsFileError(f"{what}: cannot write into {d} ({e.strerror or e}); choose a writable location") from None


def episode_key(e: Mapping[str, Any]) -> tuple[str, int, int]:
    return (str(e["task"]), int(e["seed"]), int(e["action_chunk"]))


def _lines(path: Path) -> Iterator[tuple[int, dict[str, Any] | None]]:
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            try:
                yield n, json.loads(line)
            except json.JSONDecodeError:
                yield n, None


def read_log(path: Path) -> tuple[dict[str, Any], dict[tuple[str, int, int], dict[str, Any]]]:
    """(settings, key -> the episode's last line). A torn last line (the run was killed while
    writing it) is dropped; a bad line before it is an error."""
    settings: dict[str, Any] | None = None
    episodes: dict[tuple[str, int, int], dict[str, Any]] = {}
    rows = list(_lines(path))
    for i, (n, obj) in enumerate(rows):
        if obj is None:
            if i == len(rows) - 1:
                break
            raise ResultsFileError(f"{path}: line {n} is not JSON; the log is damaged (start again with --overwrite)")
        if n == 1:
            if obj.get("format") != LOG_FORMAT or not isinstance(obj.get("settings"), dict):
                raise ResultsFileError(f"{path}: line 1 is not a {LOG_FORMAT} header")
            settings = obj["settings"]
        elif isinstance(obj.get("episode"), dict):
            try:
                episodes[episode_key(obj["episode"])] = obj["episode"]
            except (KeyError, TypeError, ValueError):
                raise ResultsFileError(f"{path}: line {n}: an episode without task, seed and action_chunk") from None
    if settings is None:
        raise ResultsFileError(f"{path}: empty (no header line)")
    return settings, episodes


def settings_differences(logged: Mapping[str, Any], now: Mapping[str, Any]) -> list[str]:
    return [f"{k}: {logged.get(k)!r} in the log, {now.get(k)!r} now"
            for k in sorted(set(logged) | set(now)) if logged.get(k) != now.get(k)]


class ResultsLog:
    """The open log: `append(episode)` writes one line and fsyncs it."""

    def __init__(self, path: Path, settings: Mapping[str, Any], *, fresh: bool) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "w" if fresh else "a", encoding="utf-8")
        if fresh:
            self._write({"format": LOG_FORMAT, "settings": dict(settings)})

    def _write(self, obj: Mapping[str, Any]) -> None:
        self._file.write(json.dumps(obj) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def append(self, episode: Mapping[str, Any]) -> None:
        self._write({"episode": dict(episode)})

    def close(self) -> None:
        self._file.close()


def write_json(path: Path, doc: Mapping[str, Any]) -> None:
    """Atomically: a temporary file beside it, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    except OSError:
        tmp.unlink(missing_ok=True)  # a full disk: leave no half-written file behind
        raise
    os.replace(tmp, path)
