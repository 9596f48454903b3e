"""`gondola-rt --sim`: run task episodes in the pybullet stand-in and report success rates.

Option checking happens here (`resolve`), before pybullet or the Rust core is touched, so a bad
option is a one-line error. The episodes run in `gondola_rt.sim.runner`.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

RESULTS_FORMAT = "gondola-rt-sim-results/1"
DEFAULT_OUT = "results/sim_results.json"
AC_CHOICES = (1, 5)


class SimOptionError(ValueError):
    """A --sim option that cannot be run; the message names the option and what is allowed."""


@dataclass
class SimRun:
    tasks: list[str]
    levels: dict[str, int]
    episodes: int
    seed: int
    action_chunks: list[int]
    cams: str
    cell_path: str
    planner: str
    policy: str
    max_steps: int
    jobs: int
    record: str | None
    out: str
    demo: bool


def _split(values: Sequence[str] | None) -> list[str]:
    out: list[str] = []
    for v in values or ():
        out += [p.strip() for p in v.split(",") if p.strip()]
    return out


def _policy_option(value: str) -> str:
    """'geometric', or a model bundle directory holding the learned policy (checked here, with its files)."""
    if value == "geometric":
        return value
    if not Path(value).is_dir():
        raise SimOptionError(f"--policy {value!r}: the learned ONNX policy is a model bundle directory with a policy "
                             "graph (neither 'geometric' nor a directory; write one with python "
                             "export/lotus/export_policy.py --policy CKPT --clip DIR --out BUNDLE)")
    from gondola_rt.policy.lotus import PolicyBundle, PolicyBundleError

    try:
        PolicyBundle.read(value)
    except PolicyBundleError as e:
        raise SimOptionError(f"--policy {value!r}: {e}") from None
    return str(Path(value))


def _planner_option(value: str) -> str:
    """'oracle', or a model bundle directory (its manifest is checked here; the files when it loads)."""
    if value == "oracle":
        return value
    from gondola_rt.bundle import BundleError, read_manifest

    if not Path(value).is_dir():
        raise SimOptionError(f"--planner {value!r}: neither 'oracle' nor a model bundle directory (write one with "
                             "python export/to_onnx.py --checkpoint DIR --out BUNDLE)")
    try:
        read_manifest(value)
    except BundleError as e:
        raise SimOptionError(f"--planner {value!r}: {e}") from None
    return str(Path(value))


def resolve(args: Any) -> SimRun:
    """Check the --sim options against the registered tasks and the cell files."""
    from gondola_rt.cell import CellError, load_cell
    from gondola_rt.sim.tasks import all_tasks

    registry = all_tasks()
    planner = _planner_option(args.planner)
    policy = _policy_option(args.policy)

    names = _split(args.task)
    unknown = [n for n in names if n not in registry]
    if unknown:
        raise SimOptionError(f"--task: unknown task(s) {', '.join(map(repr, unknown))} (known: {', '.join(registry)})")
    levels: list[int] = []
    for v in _split(args.level):
        if v not in ("1", "2", "3", "4"):
            raise SimOptionError(f"--level {v!r}: levels are 1, 2, 3, 4")
        levels.append(int(v))
    for lv in levels:
        members = [n for n, t in registry.items() if t.level == lv]
        if not members:
            raise SimOptionError(f"--level {lv}: no tasks are registered at level {lv}")
        names += [n for n in members if n not in names]
    demo = not names
    if demo:  # one task per level: the first registered of each
        for lv in (1, 2, 3, 4):
            first = next((n for n, t in registry.items() if t.level == lv), None)
            if first is not None:
                names.append(first)

    acs: list[int] = []
    for v in _split(args.ac) or (["1", "5"] if demo else ["1"]):
        if not v.isdigit() or int(v) not in AC_CHOICES:
            raise SimOptionError(f"--ac {v!r}: the action chunk is 1 (re-plan after every key pose) or 5")
        if int(v) not in acs:
            acs.append(int(v))

    cams = args.cams or "d435x3"
    try:
        cell_path = str(load_cell(cams).path)
    except (CellError, OSError) as e:
        raise SimOptionError(f"--cams {cams!r}: {e}") from None

    out = args.out or (str(Path(args.record) / "results.json") if args.record else DEFAULT_OUT)
    if Path(out).is_dir():
        raise SimOptionError(f"--out {out!r} is a directory; give a file name such as {Path(out) / 'results.json'}")
    if args.record and Path(args.record).exists() and not Path(args.record).is_dir():
        raise SimOptionError(f"--record {args.record!r} exists and is not a directory")
    episodes = args.episodes or 1
    if args.record:
        from gondola_rt.sim.runner import plan_episodes, record_dir

        for spec in plan_episodes(names, episodes, args.seed, acs):
            d = record_dir(args.record, spec)
            if (d / "episode.jsonl").exists():
                raise SimOptionError(f"--record {args.record!r} already holds a recording of {spec.task} seed "
                                     f"{spec.seed} AC={spec.action_chunk} ({d}); record into a new directory")
    return SimRun(
        tasks=names, levels={n: registry[n].level for n in names}, episodes=episodes, seed=args.seed,
        action_chunks=acs, cams=cams, cell_path=cell_path, planner=planner, policy=policy,
        max_steps=args.max_steps, jobs=args.jobs, record=args.record, out=out, demo=demo,
    )


def list_tasks() -> int:
    from gondola_rt.sim.tasks import all_tasks

    for name, t in sorted(all_tasks().items(), key=lambda kv: (kv[1].level, kv[0])):
        print(f"L{t.level}  {name:<28} e.g. {t.instructions[0]!r}")
    return 0


def _describe(run: SimRun) -> str:
    what = ", ".join(f"{n} (L{run.levels[n]})" for n in run.tasks)
    missing = sorted({1, 2, 3, 4} - set(run.levels.values()))
    eps = f"{run.episodes} episode{'s' if run.episodes > 1 else ''}"
    acs = " and ".join(f"AC={a}" for a in run.action_chunks)
    head = "demo (no --task or --level given): " if run.demo else ""
    planner = "oracle planner" if run.planner == "oracle" else f"ONNX planner {run.planner}"
    policy = "geometric policy" if run.policy == "geometric" else f"ONNX policy {run.policy}"
    s = (f"gondola-rt --sim {head}{eps} of {what}; {planner} + {policy}, {acs}, "
         f"cameras {run.cams}, seeds {run.seed}..{run.seed + run.episodes - 1}, at most {run.max_steps} steps")
    if run.demo and missing:
        s += f" (no tasks registered at level {', '.join(map(str, missing))})"
    return s


def run(run: SimRun, argv: Sequence[str] | None = None) -> int:
    from gondola_rt.sim.runner import plan_episodes, print_progress, run_episodes, summarize, format_table

    print(_describe(run), file=sys.stderr, flush=True)
    specs = plan_episodes(run.tasks, run.episodes, run.seed, run.action_chunks)
    t0 = time.time()
    outcomes: list = []
    interrupted = False

    def progress(done, total, o):
        outcomes.append(o)
        print_progress(done, total, o)

    try:
        run_episodes(specs, run.cell_path, jobs=run.jobs, record_root=run.record, max_steps=run.max_steps,
                     progress=progress, planner=run.planner, policy=run.policy)
    except ValueError as e:  # BundleError / ProviderError: the planner's bundle cannot be used
        from gondola_rt.bundle import BundleError
        from gondola_rt.planner.providers import ProviderError
        from gondola_rt.policy.lotus import PolicyBundleError

        if isinstance(e, PolicyBundleError):
            print(f"gondola-rt: error: --policy {run.policy}: {e}", file=sys.stderr)
            return 2
        if not isinstance(e, (BundleError, ProviderError)):
            raise
        print(f"gondola-rt: error: --planner {run.planner}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        interrupted = True
        print(f"interrupted after {len(outcomes)} of {len(specs)} episodes; writing what finished", file=sys.stderr)
    key = {(s.task, s.seed, s.action_chunk): i for i, s in enumerate(specs)}
    outcomes.sort(key=lambda o: key.get((o.task, o.seed, o.action_chunk), 0))
    summary = summarize(outcomes)
    if outcomes:
        print(format_table(summary), end="")
    doc = {
        "format": RESULTS_FORMAT,
        "command": ["gondola-rt", *(argv if argv is not None else sys.argv[1:])],
        "config": {
            "tasks": run.tasks, "levels": run.levels, "episodes": run.episodes, "seed": run.seed,
            "action_chunks": run.action_chunks, "cams": run.cams, "cell": run.cell_path, "planner": run.planner,
            "policy": run.policy, "max_steps": run.max_steps, "jobs": run.jobs, "record": run.record,
            "demo": run.demo,
        },
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(t0)),
        "wall_s": round(time.time() - t0, 3),
        "interrupted": interrupted,
        "summary": summary,
        "episodes": [o.to_dict() for o in outcomes],
    }
    out = Path(run.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, out)
    print(f"results: {out} ({len(outcomes)} episodes, {doc['wall_s']:.0f} s)", file=sys.stderr)
    if interrupted:
        return 130
    errors = [o for o in outcomes if o.status == "error"]
    if errors:
        print(f"{len(errors)} episode(s) raised an error (status 'error' in the results), e.g. "
              f"{errors[0].task} seed {errors[0].seed}: {errors[0].reason}", file=sys.stderr)
        return 1
    return 0
