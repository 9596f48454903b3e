"""`gondola-rt data build|validate|stats|show|split|keysteps|record-demo|from-demo`: the training
datasets (docs/datasets.md); record-demo and from-demo live in `gondola_rt.commands.demo`.

Exit status: 0 done (validate: the folder is valid), 1 failed (validate: problems found, one a
line; build: no episode succeeded), 2 bad options, 130 interrupted (build: rerun to resume).
"""

from __future__ import annotations

import argparse
import sys

from gondola_rt.errors import OptionError


class DataOptionError(OptionError):
    """A bad option value; the CLI turns it into a usage error (exit 2)."""


def _variations(text: str | None, all_: bool) -> tuple[str, ...]:
    from gondola_rt.sim.tasks import training_tasks

    known = training_tasks()
    if all_:
        if text:
            raise DataOptionError("give --variations or --all, not both")
        return tuple(known)
    if not text:
        raise DataOptionError("name the training variations with --variations A,B (see `gondola-rt data split`) or "
                              "use --all")
    names = tuple(dict.fromkeys(v.strip() for v in text.split(",") if v.strip()))
    bad = [v for v in names if v not in known]
    if bad:
        raise DataOptionError(f"--variations: {', '.join(bad)} not in the training split (see `gondola-rt data split`)")
    return names


def build(args: argparse.Namespace) -> int:
    from gondola_rt.data.build import BuildConfig, BuildError, build as run_build

    variations = _variations(args.data_variations, args.data_all)
    views = tuple(v.strip() for v in args.data_views.split(",") if v.strip()) if args.data_views else None
    if args.data_cams_count is not None:
        raise DataOptionError(f"--cams {args.data_cams_count}: the cell is --cell {args.data_cams_count} (--cams is a "
                              "camera count in gondola-rt; choose the rendered cameras with --views A,B)")
    cfg = BuildConfig(out=args.data_out, variations=variations, episodes=args.data_episodes, seed=args.data_seed,
                      cams=args.data_cams, views=views, max_steps=args.data_max_steps, jobs=args.data_jobs,
                      long_pairs=args.data_long_pairs, instruction_llm=args.data_instruction_llm,
                      instruction_llm_model=args.data_instruction_llm_model)
    try:
        report = run_build(cfg, progress=not args.data_quiet)
    except BuildError as e:
        print(f"gondola-rt data build: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished episodes are kept in {cfg.out}; rerun the same command to resume",
              file=sys.stderr)
        return 130
    done = [e for e in report.episodes if e.status == "done"]
    ran = [e for e in report.ran() if e.status == "done"]
    failed = [e for e in report.episodes if e.status != "done"]
    per = sum(e.wall_s for e in ran) / len(ran) if ran else 0.0
    print(f"{cfg.out}: {len(done)} episode(s) ({len(ran)} run now, {len(done) - len(ran)} from an earlier run), "
          f"{len(failed)} failed demonstration(s); lines: "
          + ", ".join(f"{k} {v}" for k, v in report.lines.items()) + f"; {report.wall_s:.1f} s")
    if ran:
        print(f"{per:.2f} s per episode in a worker (jobs={cfg.jobs})")
    return 0 if done else 1


def validate(args: argparse.Namespace) -> int:
    from gondola_rt.data.validate import validate as run_validate

    problems = run_validate(args.data_dir)
    for p in problems:
        print(p)
    if problems:
        print(f"{args.data_dir}: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    print(f"{args.data_dir}: valid")
    return 0


def stats(args: argparse.Namespace) -> int:
    from gondola_rt.data.stats import stats_text

    try:
        sys.stdout.write(stats_text(args.data_dir))
    except FileNotFoundError as e:
        print(f"gondola-rt data stats: {e}", file=sys.stderr)
        return 1
    return 0


def show(args: argparse.Namespace) -> int:
    from gondola_rt.data.show import render_grid

    try:
        out = render_grid(args.data_dir, args.data_png, dataset=args.data_dataset, samples=args.data_samples,
                          seed=args.data_seed)
    except (FileNotFoundError, ValueError) as e:
        print(f"gondola-rt data show: {e}", file=sys.stderr)
        return 1
    print(out)
    return 0


def split(args: argparse.Namespace) -> int:
    from gondola_rt.sim.tasks import tasks_at_level, training_tasks
    from gondola_rt.sim.tasks.train_variations import task_family

    level1 = set(tasks_at_level(1))
    train = training_tasks()
    for name, cls in train.items():
        where = "level 1 (tested on new placements)" if name in level1 else "training only"
        print(f"{name:<24} {task_family(name):<20} {where}  e.g. {cls.instructions[0]!r}")
    print(f"{len(train)} variations, {len({task_family(n) for n in train})} tasks")
    return 0


def keysteps(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gondola_rt.data.demo_record import TRAJECTORY
    from gondola_rt.data.keysteps import keysteps_of_recording

    if (Path(args.data_dir) / TRAJECTORY).is_file():  # a record-demo folder: keysteps of its dense trajectory
        from gondola_rt.data.from_demo import DemoConvertError, load_demo

        try:
            demo = load_demo(args.data_dir)
        except DemoConvertError as e:
            print(f"gondola-rt data keysteps: {e}", file=sys.stderr)
            return 1
        for k, i in enumerate(demo.kept):
            f = demo.frames[i]
            print(f"k{k:02d} step {f.step} at {f.time:.2f} s ({f.event}, gripper {'open' if f.gripper_open else 'closed'})")
        print(f"{len(demo.kept)} keysteps, {len(demo.kept) - 1} segment(s): a plan file lists one plan per segment")
        return 0
    try:
        keys = keysteps_of_recording(args.data_dir)
    except (FileNotFoundError, ValueError) as e:
        print(f"gondola-rt data keysteps: {e}", file=sys.stderr)
        return 1
    print(" ".join(str(k) for k in keys))
    return 0


def record_demo(args: argparse.Namespace) -> int:
    from gondola_rt.commands.demo import record

    return record(args)


def from_demo(args: argparse.Namespace) -> int:
    from gondola_rt.commands.demo import from_demo as run_from_demo

    return run_from_demo(args)


COMMANDS = {"build": build, "validate": validate, "stats": stats, "show": show, "split": split, "keysteps": keysteps,
            "record-demo": record_demo, "from-demo": from_demo}


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    try:
        return COMMANDS[args.data_command](args)
    except DataOptionError as e:
        parser.error(str(e))
    return 2
