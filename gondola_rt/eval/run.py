"""Running a suite: its units through a backend, each outcome appended (fsynced) to the episode
log as it ends, `resume` skipping what the log holds, then the report from the log.

The output folder holds results.json (suite, provenance, summary, every episode),
results.episodes.jsonl (the log), results.md and success.png.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from gondola_rt.errors import EvalError
from gondola_rt.eval.suite import Suite, Unit

RESULTS_FORMAT = "gondola-rt-eval-results/1"
# fields that differ between equal runs (timing, the worker, retries): not part of an outcome's identity
RUN_FIELDS = ("wall_s", "setup_ms", "stage_ms", "worker", "attempts", "record_dir", "providers")


class EvalOutputError(EvalError, ValueError):
    """An output folder that cannot be used as asked; the message names it and what to do."""


@dataclass(frozen=True)
class Outputs:
    dir: Path

    @property
    def results(self) -> Path:
        return self.dir / "results.json"

    @property
    def log(self) -> Path:
        from gondola_rt.util.results_log import log_path

        return log_path(self.results)

    @property
    def markdown(self) -> Path:
        return self.dir / "results.md"

    @property
    def plot(self) -> Path:
        return self.dir / "success.png"


def identity(episode: dict[str, Any]) -> dict[str, Any]:
    """The part of an episode's record that equal runs reproduce."""
    return {k: v for k, v in episode.items() if k not in RUN_FIELDS}


def check_outputs(out: Outputs, suite: Suite, *, resume: bool, overwrite: bool) -> dict[tuple, dict[str, Any]]:
    """Checked before any episode runs; returns the log's finished episodes with --resume."""
    from gondola_rt.util.results_log import (ResultsFileError, check_writable_dir, read_log,
                                             settings_differences)

    if resume and overwrite:
        raise EvalOutputError("--resume and --overwrite contradict each other: --resume finishes the run in the "
                              "episode log, --overwrite starts it again")
    if out.dir.exists() and not out.dir.is_dir():
        raise EvalOutputError(f"--out {str(out.dir)!r} is a file; --out is a folder (results.json, "
                              "results.episodes.jsonl, results.md, success.png go into it)")
    if not resume and not overwrite and (out.results.exists() or out.log.exists()):
        raise EvalOutputError(f"--out {str(out.dir)!r} holds a run ({out.log if out.log.exists() else out.results}); "
                              "pass --resume to finish it, --overwrite to start again, or choose another --out")
    try:
        check_writable_dir(out.dir, f"--out {str(out.dir)!r}")
    except ResultsFileError as e:
        raise EvalOutputError(str(e)) from None
    if not resume or not out.log.exists():
        return {}
    try:
        logged_settings, logged = read_log(out.log)
    except (ResultsFileError, OSError) as e:
        raise EvalOutputError(f"--resume: {e}") from None
    diff = settings_differences(logged_settings, suite.settings())
    if diff:
        raise EvalOutputError(f"--resume: {out.log} was run with other settings ({'; '.join(diff)}); give the same "
                              "suite to finish it, or start again with --overwrite")
    wanted = {u.key for u in suite.units()}
    # an episode that ended in an error is run again: 'error' is no outcome of the task
    return {k: e for k, e in logged.items() if k in wanted and e.get("status") != "error"}


def run_suite(suite: Suite, backend: Any, out: Outputs, *, resume: bool = False, overwrite: bool = False,
              quiet: bool = False, argv: Sequence[str] | None = None) -> int:
    """Exit status: 0 every episode ran, 1 some ended in an error, 130 interrupted."""
    from gondola_rt.eval.progress import Progress
    from gondola_rt.sim.runner import WorkerConfig
    from gondola_rt.util.results_log import ResultsLog, read_log

    done = check_outputs(out, suite, resume=resume, overwrite=overwrite)
    units = suite.units()
    pending: list[Unit] = [u for u in units if u.key not in done]
    fresh = not (resume and out.log.exists())
    print(f"gondola-rt eval: {len(units)} episodes ({len(suite.tasks)} tasks x {suite.episodes} episodes x "
          f"{len(suite.seeds)} seeds x {len(suite.action_chunks)} AC) on {backend.name}"
          + (f", {len(done)} already in {out.log}" if done else ""), file=sys.stderr, flush=True)
    cfg = WorkerConfig(suite.cell_path, suite.cameras, suite.planner, suite.policy, suite.device, suite.max_steps)
    progress = Progress(len(units), len(units) - len(pending), quiet=quiet)
    log: ResultsLog | None = None
    t0 = time.time()

    def on_result(i: int, o: Any) -> None:
        nonlocal log
        if log is None:  # opened at the first outcome: a run that fails before it leaves the old log as it was
            log = ResultsLog(out.log, suite.settings(), fresh=fresh)
        u = pending[i]
        log.append({**o.to_dict(), "suite_seed": u.suite_seed, "episode": u.episode})
        progress.update(o)

    interrupted = False
    try:
        if pending:
            backend.run([u.spec for u in pending], cfg, on_result)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if log is not None:
            log.close()
    logged = read_log(out.log)[1] if out.log.exists() else {}
    episodes = [logged[u.key] for u in units if u.key in logged]
    if interrupted:
        print(f"interrupted after {len(episodes)} of {len(units)} episodes; writing what finished (finish the run "
              f"with the same suite and --resume --out {out.dir})", file=sys.stderr)
    doc = build_doc(suite, backend, episodes, len(units), argv, wall_s=time.time() - t0, interrupted=interrupted,
                    resumed=len(units) - len(pending) if resume else 0, log=out.log)
    write_report(doc, out)
    print(summary_text(doc), file=sys.stderr)
    print(f"results: {out.results}, {out.markdown}, {out.plot} ({len(episodes)} episodes, {doc['wall_s']:.0f} s)",
          file=sys.stderr)
    if interrupted:
        return 130
    errors = [e for e in episodes if e.get("status") == "error"]
    if errors:
        print(f"{len(errors)} episode(s) ended in an error (status 'error' in the results), e.g. {errors[0]['task']} "
              f"seed {errors[0]['seed']}: {errors[0].get('reason')}", file=sys.stderr)
        return 1
    return 0


def build_doc(suite: Suite, backend: Any, episodes: Sequence[dict[str, Any]], total: int,
              argv: Sequence[str] | None, *, wall_s: float, interrupted: bool, resumed: int, log: Path) -> dict[str, Any]:
    from gondola_rt.util.provenance import provenance

    used: dict[str, list[str]] = {}
    for e in episodes:
        for graph, providers in (e.get("providers") or {}).items():
            used.setdefault(graph, providers)
    threads = {"backend": backend.name, "workers": backend.workers,
               "fusion_threads_per_worker": getattr(backend, "cpus_per_worker", None) or _local_threads(backend)}
    return {
        "format": RESULTS_FORMAT,
        "suite": suite.to_dict(),
        "backend": {"name": backend.name, "workers": backend.workers,
                    **({"address": backend.address} if hasattr(backend, "address") else {})},
        "provenance": provenance(argv if argv is not None else sys.argv[1:], threads=threads, providers=used,
                                 device=suite.device, bundles=suite.bundles()),
        "wall_s": round(wall_s, 3),
        "interrupted": interrupted,
        "episodes_total": total,
        "episodes_done": len(episodes),
        "resumed_episodes": resumed,
        "episode_log": str(log),
        "summary": _summary(suite, episodes),
        "episodes": list(episodes),
    }


def _local_threads(backend: Any) -> int:
    from gondola_rt.eval.engine import threads_per_worker
    from gondola_rt.util.counts import cores

    return cores() if backend.workers <= 1 else threads_per_worker(backend.workers)


def _summary(suite: Suite, episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    from gondola_rt.eval.aggregate import aggregate

    return aggregate(episodes, suite.levels, suite.seeds, suite.action_chunks)


def write_report(doc: dict[str, Any], out: Outputs) -> None:
    from gondola_rt.eval.report import markdown, plot_png
    from gondola_rt.util.results_log import write_json

    write_json(out.results, doc)
    out.markdown.write_text(markdown(doc), encoding="utf-8")
    plot_png(doc["summary"], out.plot, title=f"success per level ({doc['suite']['planner']} + {doc['suite']['policy']})")


def summary_text(doc: dict[str, Any]) -> str:
    lines = []
    for ac, s in doc["summary"].items():
        cells = [f"L{lv} {100 * r['mean']:.1f} ± {100 * r['std']:.1f}" for lv, r in s["levels"].items()]
        lines.append(f"AC={ac}: " + ", ".join(cells) + f" (% success, mean ± std over {len(doc['suite']['seeds'])} seeds)")
    return "\n".join(lines)
