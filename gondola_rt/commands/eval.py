"""`gondola-rt eval`: a suite of sim episodes (GemBench's protocol: every variation of the levels,
episodes per variation for each of several seeds, mean ± std over the seeds) on local worker
processes, or on a Ray cluster with --ray. The suite comes from --suite FILE.toml and/or the
options (an option overrides the file's key); everything is checked here before an episode runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

from gondola_rt.errors import OptionError

DEFAULT_OUT = "results/eval"


class EvalOptionError(OptionError):
    """An eval option that cannot be run; the message names it and what is allowed."""


def _ints(text: str | None, what: str) -> list[int] | None:
    from gondola_rt.eval.suite import parse_int_list

    if text is None:
        return None
    try:
        return parse_int_list(text, what)
    except ValueError as e:
        raise EvalOptionError(str(e)) from None


def suite_from_args(args: argparse.Namespace) -> Any:
    from gondola_rt.util.options import split_values
    from gondola_rt.eval.suite import SuiteError, build_suite, suite_input

    tasks = split_values(args.eval_task) or None
    options = {
        "levels": _ints(",".join(args.eval_level), "--level") if args.eval_level else None,
        "tasks": tasks, "episodes": args.eval_episodes, "seeds": _ints(args.eval_seeds, "--seeds"),
        "ac": _ints(args.eval_ac, "--ac"), "cell": args.eval_cell, "cams": args.eval_cams,
        "planner": args.eval_planner, "policy": args.eval_policy, "device": args.eval_device,
        "max_steps": args.eval_max_steps,
    }
    try:
        return build_suite(suite_input(args.eval_suite, options))
    except SuiteError as e:
        raise EvalOptionError(str(e)) from None


def backend_from_args(args: argparse.Namespace) -> Any:
    from gondola_rt.eval.engine import LocalBackend, SerialBackend

    if args.eval_ray:
        if args.eval_jobs:
            raise EvalOptionError("--jobs is for local worker processes; with --ray the cluster's CPUs decide (give "
                                  "--workers N to use fewer)")
        from gondola_rt.eval.ray_backend import RayBackend, import_ray

        import_ray()  # the missing package is an option error, before any episode
        return RayBackend(args.eval_ray, workers=args.eval_workers, cpus_per_worker=args.eval_cpus_per_worker,
                          retries=args.eval_retries)
    if args.eval_workers or args.eval_cpus_per_worker != 1:
        raise EvalOptionError("--workers and --cpus-per-worker are for --ray; locally, give --jobs N")
    jobs = args.eval_jobs or 1
    return SerialBackend() if jobs <= 1 else LocalBackend(jobs, retries=args.eval_retries)


def run(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: Sequence[str] | None = None) -> int:
    from gondola_rt.eval.ray_backend import RayBackendError
    from gondola_rt.eval.run import EvalOutputError, Outputs, check_outputs, run_suite

    try:
        suite = suite_from_args(args)
        backend = backend_from_args(args)
        out = Outputs(Path(args.eval_out or DEFAULT_OUT))
        check_outputs(out, suite, resume=args.eval_resume, overwrite=args.eval_overwrite)
        if args.eval_ray:
            backend.connect()  # an address with no cluster is an option error, before any episode
    except (EvalOptionError, EvalOutputError, RayBackendError) as e:
        parser.error(str(e))
    try:
        return run_suite(suite, backend, out, resume=args.eval_resume, overwrite=args.eval_overwrite,
                         quiet=args.eval_quiet, argv=argv)
    except RayBackendError as e:
        print(f"gondola-rt eval: error: {e}", file=sys.stderr)
        return 1


def add_arguments(p: argparse.ArgumentParser, positive: Any, count: Any, count_or_zero: Any) -> None:
    """The options (dests prefixed eval_: the top level has --seed, --jobs, --out of its own)."""
    s = p.add_argument_group("the suite (each overrides the --suite file's key)")
    s.add_argument("--suite", dest="eval_suite", metavar="FILE.toml",
                   help="the suite as TOML: levels, tasks, episodes, seeds, ac, cell, cams, planner, policy, device, "
                   "max_steps (docs/eval.md)")
    s.add_argument("--level", dest="eval_level", action="append", metavar="N",
                   help="every task of level N (1-4); repeat or comma-separate")
    s.add_argument("--task", dest="eval_task", action="append", metavar="NAME",
                   help="a task variation (gondola-rt --sim --list-tasks); repeat or comma-separate")
    s.add_argument("--episodes", dest="eval_episodes", type=positive, metavar="N",
                   help="episodes per task and seed (default: 20, as GemBench)")
    s.add_argument("--seeds", dest="eval_seeds", metavar="S,S|A-B",
                   help="suite seeds: episode i of seed s builds scene seed s*100000+i (default: 0-4, as GemBench)")
    s.add_argument("--ac", dest="eval_ac", metavar="1|5|1,5", help="action chunk(s) (default: 1)")
    s.add_argument("--cell", dest="eval_cell", metavar="NAME|PATH", help="the cell file (default: d435x3)")
    s.add_argument("--cams", dest="eval_cams", type=positive, metavar="N", help="the first N cameras of the cell")
    s.add_argument("--planner", dest="eval_planner", metavar="oracle|BUNDLE", help="the planner (default: oracle)")
    s.add_argument("--policy", dest="eval_policy", metavar="geometric|BUNDLE", help="the policy (default: geometric)")
    s.add_argument("--device", dest="eval_device", metavar="EP", help="the bundles' ONNX Runtime execution provider")
    s.add_argument("--max-steps", dest="eval_max_steps", type=positive, metavar="N",
                   help="loop steps per episode before it counts as failed (default: 25)")
    r = p.add_argument_group("where it runs and what it writes")
    r.add_argument("--jobs", dest="eval_jobs", type=count, metavar="N",
                   help="local worker processes, the cores shared among them (default: 1, in this process)")
    r.add_argument("--ray", dest="eval_ray", metavar="auto|ADDRESS",
                   help="run on a Ray cluster: auto (the one this machine belongs to) or HEAD:PORT (needs the "
                   "cluster extra on every node)")
    r.add_argument("--workers", dest="eval_workers", type=positive, metavar="N",
                   help="--ray: worker actors (default: the cluster's CPUs / --cpus-per-worker)")
    r.add_argument("--cpus-per-worker", dest="eval_cpus_per_worker", type=positive, default=1, metavar="N",
                   help="--ray: CPUs (and fusion threads) per worker (default: %(default)s)")
    r.add_argument("--retries", dest="eval_retries", type=count_or_zero, default=2, metavar="N",
                   help="runs again of an episode whose worker died, before it is recorded as an error "
                   "(default: %(default)s)")
    r.add_argument("--out", dest="eval_out", metavar="DIR",
                   help=f"the output folder: results.json, results.episodes.jsonl (each episode as it ends), "
                   f"results.md, success.png (default: {DEFAULT_OUT})")
    r.add_argument("--resume", dest="eval_resume", action="store_true",
                   help="finish the run in --out: skip the episodes its log holds (the suite's settings must match)")
    r.add_argument("--overwrite", dest="eval_overwrite", action="store_true", help="start the run in --out again")
    r.add_argument("--quiet", dest="eval_quiet", action="store_true", help="no progress lines")
