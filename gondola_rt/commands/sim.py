"""`gondola-rt --sim`: run task episodes in the pybullet stand-in and report success rates.

Option checking happens here (`resolve`), before pybullet or the Rust core is touched, so a bad
option (an unwritable --out, an existing results file, a resume with other settings) is a
one-line error before the first episode. The episodes run in `gondola_rt.sim.runner`; each one's
outcome goes into the append-only log beside the results JSON as it finishes
(`gondola_rt.util.results_log`), and the results JSON is built from that log.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from gondola_rt.errors import OptionError
from gondola_rt.util.options import action_chunks, model_option, split_values
from gondola_rt.util.suggest import did_you_mean

RESULTS_FORMAT = "gondola-rt-sim-results/2"
DEFAULT_OUT = "results/sim_results.json"


class SimOptionError(OptionError):
    """A --sim option that cannot be run; the message names the option and what is allowed."""


@dataclass
class SimRun:
    tasks: list[str]
    levels: dict[str, int]
    episodes: int
    seed: int
    action_chunks: list[int]
    cell: str  # the --cell value (or the default name)
    cell_path: str
    cameras: tuple[str, ...]
    planner: str
    policy: str
    device: str | None
    max_steps: int
    jobs: int
    record: str | None
    out: str
    demo: bool
    log: str = ""  # the episode log beside `out`
    settings: dict[str, Any] = field(default_factory=dict)  # what the log's episodes were run with
    done: dict[tuple[str, int, int], dict[str, Any]] = field(default_factory=dict)  # --resume: from the log
    resume: bool = False
    note: str = ""  # a warning for the run's header (a shipped planner on another cell than its training cell)


def _policy_option(value: str) -> str:
    """'geometric', or a model bundle directory holding the learned policy (checked here, with its files);
    a shipped policy's name ('lotus') is its directory under models/."""
    from gondola_rt.models import ShippedModelError, shipped, shipped_path

    m = shipped(value, "policy")
    if m is not None:
        try:
            value = str(shipped_path(m))
        except ShippedModelError as e:
            raise SimOptionError(f"--policy {m.name}: {e}") from None
    return model_option("policy", value, "--policy", SimOptionError,
                        "the learned ONNX policy is a model bundle directory with a policy graph (neither "
                        f"'geometric', 'lotus' nor a directory{did_you_mean(value, ['geometric', 'lotus'])}; write one with python "
                        "export/lotus/export_policy.py --policy CKPT --clip DIR --out BUNDLE)")


def _planner_option(value: str | None) -> str:
    """'oracle', or a model bundle directory (its manifest is checked here; the files when it loads):
    a shipped model's name (None: the default, 'nano') is its directory under models/."""
    from gondola_rt.models import DEFAULT_PLANNER, ShippedModelError, shipped, shipped_path

    m = shipped(DEFAULT_PLANNER if value is None else value, "planner")
    if m is not None:
        try:
            value = str(shipped_path(m))
        except ShippedModelError as e:
            raise SimOptionError(f"--planner {m.name}{' (the default)' if value is None else ''}: {e}") from None
    return model_option("planner", value, "--planner", SimOptionError,
                        f"neither 'nano', 'oracle' nor a model bundle directory{did_you_mean(value, ['oracle', 'nano'])} (write one "
                        "with python export/to_onnx.py --checkpoint DIR --out BUNDLE)")


def _device_option(device: str | None, planner: str, policy: str) -> str | None:
    """--device: the execution provider of the bundle planner / policy; checked against this onnxruntime build."""
    if device is None:
        return None
    if planner == "oracle" and policy == "geometric":
        raise SimOptionError(f"--device {device} has no effect: the oracle planner and the geometric policy run no "
                             "ONNX model (give --planner BUNDLE or --policy BUNDLE, or drop --device)")
    from gondola_rt.bundle.providers import ProviderError, choose_providers

    try:
        choose_providers(device, source="--device")
    except ProviderError as e:
        raise SimOptionError(f"--device {device}: {e}") from None
    return device


def _settings(cell_path: str, cameras: Sequence[str], planner: str, policy: str, device: str | None,
              max_steps: int) -> dict[str, Any]:
    """What decides an episode's outcome besides its task, seed and AC: a resumed run must match."""
    from gondola_rt.bundle import sha256_file
    from gondola_rt.util.provenance import bundle_sha256

    def model(value: str, builtin: str) -> str:
        return value if value == builtin else f"bundle sha256 {bundle_sha256(value)}"

    return {"cell_sha256": sha256_file(Path(cell_path)), "cameras": list(cameras),
            "planner": model(planner, "oracle"), "policy": model(policy, "geometric"), "device": device,
            "max_steps": max_steps}


def _free_default(out: Path) -> Path:
    """The default results file, or the first free `<stem>_N.json` beside it (never overwritten)."""
    from gondola_rt.util.results_log import log_path

    n, p = 1, out
    while p.exists() or log_path(p).exists():
        n += 1
        p = out.with_name(f"{out.stem}_{n}{out.suffix}")
    return p


def _outputs(args: Any, specs: Sequence[Any], settings: dict[str, Any]) -> tuple[Path, Path, dict]:
    """The results file and its log, checked before any episode: writable, never overwritten
    without --overwrite; with --resume, the log's finished episodes (its settings must match)."""
    from gondola_rt.util.results_log import ResultsFileError, check_writable_dir, log_path, read_log, settings_differences

    resume, overwrite = bool(getattr(args, "resume", False)), bool(getattr(args, "overwrite", False))
    if resume and overwrite:
        raise SimOptionError("--resume and --overwrite contradict each other: --resume finishes the run in the "
                             "episode log, --overwrite starts it again")
    out = Path(args.out or (Path(args.record) / "results.json" if args.record else DEFAULT_OUT))
    if out.is_dir():
        raise SimOptionError(f"--out {str(out)!r} is a directory; give a file name such as {out / 'results.json'}")
    if not args.out and not args.record and not resume and not overwrite:
        free = _free_default(out)
        if free != out:
            print(f"{out} exists: writing the results to {free} (give --out FILE, --overwrite or --resume to use "
                  f"{out})", file=sys.stderr)
        out = free
    log = log_path(out)
    what = f"--out {str(out)!r}"
    if not resume and not overwrite:
        if out.exists():
            raise SimOptionError(f"{what} exists; pass --overwrite to replace it (and its episode log {log}), or "
                                 "choose another --out")
        if log.exists():
            raise SimOptionError(f"{what}: {log} holds the episodes of an unfinished run; pass --resume to finish "
                                 "it, or --overwrite to start again")
    done: dict = {}
    if resume:
        if out.exists() and not log.exists():
            raise SimOptionError(f"--resume: {out} has no episode log {log} to resume from; run without --resume "
                                 "(with --overwrite to replace it)")
        if log.exists():
            try:
                logged_settings, logged = read_log(log)
            except (ResultsFileError, OSError) as e:
                raise SimOptionError(f"--resume: {e}") from None
            diff = settings_differences(logged_settings, settings)
            if diff:
                raise SimOptionError(f"--resume: {log} was run with other settings ({'; '.join(diff)}); give the "
                                     "same options to finish it, or start again with --overwrite")
            wanted = {(s.task, s.seed, s.action_chunk) for s in specs}
            # an episode that raised is run again: 'error' is no outcome of the task
            done = {k: e for k, e in logged.items() if k in wanted and e.get("status") != "error"}
    try:
        if args.record:
            check_writable_dir(Path(args.record), f"--record {args.record!r}")
        check_writable_dir(out.parent, what)
    except ResultsFileError as e:
        raise SimOptionError(str(e)) from None
    return out, log, done


def resolve(args: Any) -> SimRun:
    """Check the --sim options against the registered tasks, the cell files and the results files."""
    from gondola_rt.cell.option import CellOptionError, choose_cell
    from gondola_rt.sim.runner import plan_episodes, record_dir
    from gondola_rt.sim.tasks import all_tasks

    registry = all_tasks()
    planner = _planner_option(args.planner)
    policy = _policy_option(args.policy)
    device = _device_option(getattr(args, "device", None), planner, policy)

    names = split_values(args.task)
    unknown = [n for n in names if n not in registry]
    if unknown:
        hint = did_you_mean(unknown[0], registry)
        raise SimOptionError(f"--task: unknown task(s) {', '.join(map(repr, unknown))}{hint} (known: "
                             f"{', '.join(registry)}; --list-tasks describes them)")
    levels: list[int] = []
    for v in split_values(args.level):
        if v not in ("1", "2", "3", "4"):
            raise SimOptionError(f"--level {v!r}: levels are 1, 2, 3, 4{did_you_mean(v.lstrip('Ll'), '1234')}")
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

    try:
        acs = action_chunks(args.ac) or ([1, 5] if demo else [1])
    except ValueError as e:
        raise SimOptionError(str(e)) from None

    from gondola_rt.models import shipped_by_path

    # a shipped model's training cell is the default --cell (the planner's first, then the policy's)
    shipped_models = [m for m in (shipped_by_path(planner) if planner != "oracle" else None,
                                  shipped_by_path(policy) if policy != "geometric" else None) if m is not None]
    trained = shipped_models[0] if shipped_models else None
    note = ""
    if trained is not None and args.cell is not None and args.cell != trained.cell:
        note = (f"note: the {trained.role} {trained.folder} was trained on the {trained.cell} cell's cameras only; "
                f"on --cell {args.cell} expect a lower success rate")
    try:
        cell = choose_cell(args.cell or (trained.cell if trained else None), args.cams)
    except CellOptionError as e:
        raise SimOptionError(str(e)) from None
    cell_path = str(cell.cell.path)

    if args.record and Path(args.record).exists() and not Path(args.record).is_dir():
        raise SimOptionError(f"--record {args.record!r} exists and is not a directory")
    episodes = args.episodes or 1
    specs = plan_episodes(names, episodes, args.seed, acs)
    settings = _settings(cell_path, cell.cameras, planner, policy, device, args.max_steps)
    out, log, done = _outputs(args, specs, settings)
    if args.record:
        for spec in specs:
            d = record_dir(args.record, spec)
            if (spec.task, spec.seed, spec.action_chunk) not in done and (d / "episode.jsonl").exists():
                which = f"{spec.task} seed {spec.seed} AC={spec.action_chunk}"
                if args.resume:
                    raise SimOptionError(f"--record {args.record!r}: {d} holds a recording of {which}, an episode "
                                         f"--resume runs again (it was cut off or ended in an error); remove {d} to "
                                         "run it again, or record into a new directory")
                raise SimOptionError(f"--record {args.record!r} already holds a recording of {which} ({d}); record "
                                     "into a new directory")
    return SimRun(
        tasks=names, levels={n: registry[n].level for n in names}, episodes=episodes, seed=args.seed,
        action_chunks=acs, cell=cell.option, cell_path=cell_path, cameras=cell.cameras, planner=planner,
        policy=policy, device=device, max_steps=args.max_steps, jobs=args.jobs, record=args.record, out=str(out),
        demo=demo, log=str(log), settings=settings, done=done, resume=bool(getattr(args, "resume", False)),
        note=note,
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
    planner = "oracle planner" if run.planner == "oracle" else f"ONNX planner {_model_name(run.planner)}"
    policy = "geometric policy" if run.policy == "geometric" else f"ONNX policy {_model_name(run.policy)}"
    device = f", --device {run.device}" if run.device else ""
    s = (f"gondola-rt --sim {head}{eps} of {what}; {planner} + {policy}{device}, {acs}, "
         f"cell {run.cell} (cameras {', '.join(run.cameras)}), seeds {run.seed}..{run.seed + run.episodes - 1}, "
         f"at most {run.max_steps} steps")
    if run.demo and missing:
        s += f" (no tasks registered at level {', '.join(map(str, missing))})"
    if run.demo and run.planner != "oracle":
        s += "; then the oracle planner on the same episodes, for reference"
    return s + (f"\n{run.note}" if run.note else "")


def _model_name(path: str, short: bool = False) -> str:
    """'gondola-nano (shipped, PATH)' for a shipped bundle, else the bundle path; `short`: the folder name."""
    from gondola_rt.models import shipped_by_path

    m = shipped_by_path(path)
    if short:
        return m.folder if m else Path(path).name
    return f"{m.folder} (shipped, {path})" if m else path


def _oracle_reference(run: SimRun, specs: Sequence[Any]) -> list[Any]:
    """The demo's reference: the same episodes with the oracle planner (not logged, not recorded)."""
    from gondola_rt.sim.runner import print_progress, run_episodes

    print(f"reference: the oracle planner on the same {len(specs)} episodes", file=sys.stderr, flush=True)
    done: list[Any] = []

    def progress(_done, total, o):
        print_progress(len(done) + 1, total, o)
        done.append(o)

    run_episodes(list(specs), run.cell_path, jobs=run.jobs, record_root=None, max_steps=run.max_steps,
                 progress=progress, planner="oracle", policy=run.policy, cameras=run.cameras,
                 device=run.device if run.policy != "geometric" else None)
    return done


def format_comparison(learned: dict[str, Any], oracle: dict[str, Any], name: str) -> str:
    """Success per level and AC, the learned planner beside the oracle on the same episodes."""
    head = f"{'planner':<32} {'AC':>2} " + " ".join(f"{'L' + lv:>11}" for lv in _levels(learned)) + f" {'all':>11}"
    lines = [head, "-" * len(head)]
    for ac in learned:
        for who, summary in ((name, learned), ("oracle (same episodes)", oracle)):
            s = summary.get(ac)
            if s is None:
                continue
            cells = [_cell(s["levels"].get(lv)) for lv in _levels(learned)]
            lines.append(f"{who[:32]:<32} {ac:>2} " + " ".join(f"{c:>11}" for c in cells) + f" {_cell(s['all']):>11}")
    return "\n".join(lines) + "\n"


def _levels(summary: dict[str, Any]) -> list[str]:
    return sorted({lv for s in summary.values() for lv in s["levels"]})


def _cell(r: dict[str, Any] | None) -> str:
    return "-" if r is None else f"{r['successes']}/{r['episodes']} {100 * r['success_rate']:3.0f}%"


def _outcome(d: dict[str, Any]) -> Any:
    from gondola_rt.sim.runner import EpisodeOutcome

    names = {f.name for f in dataclasses.fields(EpisodeOutcome)}
    return EpisodeOutcome(**{k: v for k, v in d.items() if k in names})


def _provenance(run: SimRun, argv: Sequence[str] | None, episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    import os

    from gondola_rt.util.counts import cores
    from gondola_rt.util.provenance import provenance

    used: dict[str, list[str]] = {}
    for e in episodes:
        for graph, providers in (e.get("providers") or {}).items():
            used.setdefault(graph, providers)
    # as gondola_rt.sim.runner sets them: one process uses every core, N workers share them
    per_worker = cores() if run.jobs <= 1 else max(1, (os.cpu_count() or 1) // run.jobs)
    threads = {"jobs": run.jobs, "fusion_threads_per_worker": per_worker,
               "onnx_intra_op_threads_per_worker": "onnxruntime default" if run.jobs <= 1 else per_worker}
    bundles = {role: path for role, path, builtin in (("planner", run.planner, "oracle"),
                                                       ("policy", run.policy, "geometric")) if path != builtin}
    return provenance(argv, threads=threads, providers=used, device=run.device, bundles=bundles)


def run(run: SimRun, argv: Sequence[str] | None = None) -> int:
    from gondola_rt.errors import RecordError
    from gondola_rt.record import RecordSpaceError
    from gondola_rt.util.results_log import ResultsFileError, ResultsLog, read_log, write_json
    from gondola_rt.sim.runner import STATUS_ERROR, plan_episodes, print_progress, run_episodes, summarize, format_table

    print(_describe(run), file=sys.stderr, flush=True)
    specs = plan_episodes(run.tasks, run.episodes, run.seed, run.action_chunks)
    pending = [s for s in specs if (s.task, s.seed, s.action_chunk) not in run.done]
    log_file = Path(run.log)
    if run.resume and log_file.exists():
        print(f"resuming from {log_file}: {len(specs) - len(pending)} of {len(specs)} episodes finished, running "
              f"the other {len(pending)}", file=sys.stderr, flush=True)
    t0 = time.time()
    interrupted = False
    log: ResultsLog | None = None
    fresh = not (run.resume and log_file.exists())

    def progress(done, total, o):
        nonlocal log
        print_progress(len(specs) - len(pending) + done, len(specs), o)
        # a full disk is no episode's outcome: every episode after it would fail the same way
        full = o.status == STATUS_ERROR and o.reason.startswith(f"{RecordSpaceError.__name__}: ")
        try:
            if log is None:  # opened at the first outcome: a run that fails before it leaves the old log as it was
                log = ResultsLog(log_file, run.settings, fresh=fresh)
            log.append(o.to_dict())
        except OSError as e:
            why = f"{log_file}: cannot append the episode to the log ({e.strerror or e})"
            raise RecordError(f"{o.reason.split(': ', 1)[1]}; {why}" if full else why) from None
        if full:
            raise RecordSpaceError(o.reason.split(": ", 1)[1])

    stopped: RecordError | None = None
    try:
        if pending:
            run_episodes(pending, run.cell_path, jobs=run.jobs, record_root=run.record, max_steps=run.max_steps,
                         progress=progress, planner=run.planner, policy=run.policy, cameras=run.cameras,
                         device=run.device)
    except RecordError as e:  # the disk is full: stop here, then write what finished (if there is room)
        stopped = e
    except ValueError as e:  # BundleError / ProviderError: the planner's bundle cannot be used
        from gondola_rt.bundle import BundleError
        from gondola_rt.bundle.providers import ProviderError
        from gondola_rt.policy.lotus import PolicyBundleError

        if isinstance(e, PolicyBundleError):
            print(f"gondola-rt: error: --policy {run.policy}: {e}", file=sys.stderr)
            return 2
        if not isinstance(e, (BundleError, ProviderError)):
            raise
        what = f"--device {run.device}" if isinstance(e, ProviderError) and run.device else f"--planner {run.planner}"
        print(f"gondola-rt: error: {what}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if log is not None:
            try:
                log.close()
            except OSError as e:  # its last line could not be written either
                stopped = stopped or RecordError(f"{log_file}: cannot write the log ({e.strerror or e})")
    try:
        logged = read_log(log_file)[1] if log is not None or not fresh else {}
    except (ResultsFileError, OSError):
        if stopped is None:
            raise
        logged = {}  # the full disk took the log's header too
    episodes = [logged[k] for k in ((s.task, s.seed, s.action_chunk) for s in specs) if k in logged]
    if stopped is not None:
        print(f"gondola-rt: error: {stopped}; the run stopped after {len(episodes)} of {len(specs)} episodes (make "
              f"room, then finish it with the same options and --resume --out {run.out})", file=sys.stderr)
    if interrupted:
        print(f"interrupted after {len(episodes)} of {len(specs)} episodes; writing what finished (finish the run "
              f"with the same options and --resume --out {run.out})", file=sys.stderr)
    outcomes = [_outcome(e) for e in episodes]
    summary = summarize(outcomes)
    if outcomes:
        print(format_table(summary), end="")
    reference: dict[str, Any] | None = None
    if run.demo and run.planner != "oracle" and outcomes and not interrupted and stopped is None:
        try:
            ref = _oracle_reference(run, [s for s in specs if (s.task, s.seed, s.action_chunk) in logged])
        except KeyboardInterrupt:
            interrupted = True
            print("interrupted during the oracle reference; the learned planner's episodes are written",
                  file=sys.stderr)
        else:
            reference = {"planner": "oracle", "summary": summarize(ref), "episodes": [o.to_dict() for o in ref]}
            print("\nthe learned planner beside the oracle on the same episodes:")
            print(format_comparison(summary, reference["summary"], _model_name(run.planner, short=True)), end="")
    doc = {
        "format": RESULTS_FORMAT,
        "command": ["gondola-rt", *(argv if argv is not None else sys.argv[1:])],
        "config": {
            "tasks": run.tasks, "levels": run.levels, "episodes": run.episodes, "seed": run.seed,
            "action_chunks": run.action_chunks, "cell": run.cell_path, "cell_option": run.cell,
            "cameras": list(run.cameras), "planner": run.planner, "policy": run.policy, "device": run.device,
            "max_steps": run.max_steps, "jobs": run.jobs, "record": run.record, "demo": run.demo,
        },
        "provenance": _provenance(run, argv, episodes),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(t0)),
        "wall_s": round(time.time() - t0, 3),
        "interrupted": interrupted,
        "episode_log": str(log_file),
        "resumed_episodes": len(specs) - len(pending) if run.resume else 0,
        "summary": summary,
        "episodes": episodes,
    }
    if reference is not None:
        doc["oracle_reference"] = reference
    out = Path(run.out)
    try:
        write_json(out, doc)
    except OSError as e:
        print(f"gondola-rt: error: cannot write the results to {out} ({e.strerror or e}); the {len(episodes)} "
              f"finished episodes are in {log_file}: run again with --resume and a writable --out", file=sys.stderr)
        return 1
    print(f"results: {out} ({len(episodes)} episodes, {doc['wall_s']:.0f} s)", file=sys.stderr)
    if interrupted:
        return 130
    if stopped is not None:
        return 1
    errors = [o for o in outcomes if o.status == "error"]
    if errors:
        print(f"{len(errors)} episode(s) raised an error (status 'error' in the results), e.g. "
              f"{errors[0].task} seed {errors[0].seed}: {errors[0].reason}", file=sys.stderr)
        return 1
    return 0
