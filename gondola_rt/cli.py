"""`gondola-rt`: the command line. Each subcommand lives in its own module and is imported lazily,
so `gondola-rt --help` works without pybullet, robot libraries or a built extension."""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

SIM_OPTIONS = ("task", "level", "list_tasks", "episodes", "ac", "cams", "record", "out", "jobs")
SIM_DEFAULTS = {"seed": 0, "planner": "oracle", "policy": "geometric", "max_steps": 25}
DEFAULT_OUT_HELP = "results/sim_results.json"  # gondola_rt.sim_run.DEFAULT_OUT (not imported: --help stays light)


def _fusion_demo(args: argparse.Namespace) -> int:
    from gondola_rt.fusion_demo import run_demo

    return run_demo(layout=args.layout, threads=args.threads, seed=args.seed)


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _add_sim_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "simulation (--sim)",
        "Run task episodes in the pybullet stand-in of the cell: observe, plan (ground-truth plan and "
        "masks), fuse (Rust core), act (geometric primitives) under the safety envelope, re-plan. Prints "
        "progress, a per-task and per-level success table with the time per loop step by stage, and "
        "writes the results as JSON. Without --task or --level it runs a short demo: one episode of the "
        "first task of each level, at AC=1 and AC=5 unless --ac is given.",
    )
    g.add_argument("--sim", action="store_true", help="run the pybullet stand-in")
    g.add_argument("--task", action="append", metavar="NAME",
                   help="task variation to run; repeat or comma-separate (names: --list-tasks)")
    g.add_argument("--level", action="append", metavar="N",
                   help="every task of level N (1-4); repeat or comma-separate")
    g.add_argument("--list-tasks", action="store_true", help="list the task variations and exit")
    g.add_argument("--episodes", type=_positive, metavar="N",
                   help="episodes per task and action chunk, seeds S..S+N-1 (default: 1)")
    g.add_argument("--seed", type=int, default=SIM_DEFAULTS["seed"], metavar="S",
                   help="first scene seed (default: %(default)s)")
    g.add_argument("--planner", default=SIM_DEFAULTS["planner"], metavar="oracle",
                   help="the planner: 'oracle' = the task's ground-truth plan with the simulator's masks "
                   "(the only one for now)")
    g.add_argument("--policy", default=SIM_DEFAULTS["policy"], metavar="geometric",
                   help="the motion policy: 'geometric' = primitives from the labelled cloud (the only one for now)")
    g.add_argument("--ac", action="append", metavar="1|5",
                   help="action chunk: re-plan after 1 or after up to 5 key poses; '1,5' runs both (default: 1; the "
                   "demo runs both)")
    g.add_argument("--cams", metavar="d435x3|gembench4",
                   help="camera layout: the cell's three 640x480 D435s (d435x3, default), GemBench's four "
                   "256x256 views (gembench4), or a path to a cell .json")
    g.add_argument("--max-steps", type=_positive, default=SIM_DEFAULTS["max_steps"], metavar="N",
                   help="loop steps per episode before it counts as failed (default: %(default)s)")
    g.add_argument("--record", metavar="DIR",
                   help="record every step (images, masks, fused cloud, plan, key poses, timings) under "
                   "DIR/<task>/seed<S>_ac<AC>/ (load with gondola_rt.record.load_episode)")
    g.add_argument("--out", metavar="FILE",
                   help=f"results JSON (default: DIR/results.json with --record, else {DEFAULT_OUT_HELP})")
    g.add_argument("--jobs", type=_positive, metavar="N", help="run episodes in N worker processes (default: 1)")


def _add_robot_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "real cell (--robot)",
        "The UR5 + RG6 + RealSense cell described by the cell file. Today: the preflight (--check).",
    )
    g.add_argument("--robot", metavar="ur5", help="drive the real cell with this arm (only 'ur5')")
    g.add_argument("--host", metavar="IP", help="the robot controller's address (default: the cell file's)")
    g.add_argument("--gripper-host", metavar="IP", help="the RG6 Compute Box's address (default: the cell file's)")
    g.add_argument("--cell", default="d435x3", metavar="NAME|PATH",
                   help="cell file: a built-in name (d435x3, gembench4) or a path (default: %(default)s)")
    g.add_argument("--check", action="store_true",
                   help="preflight: reach the robot, its dashboard state, the gripper and every camera; "
                   "one line each with the fix")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gondola-rt",
        description="Edge runtime for the Gondola grounded VLM planner.",
        epilog="Exit status of --sim: 0 when every episode ran (whether or not it succeeded), 1 when "
        "an episode raised an error, 2 for bad options, 130 when interrupted.",
    )
    _add_sim_options(p)
    _add_robot_options(p)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    demo = sub.add_parser(
        "fusion-demo",
        help="fuse a built-in synthetic scene with the Rust core and print what came out",
        description="Renders an analytic RGB-D scene (table, objects, a capsule arm), runs the "
        "fusion core on it and prints the labelled cloud's size, label counts and stage timings.",
    )
    demo.add_argument("--layout", choices=["d435x3", "gembench4"], default="d435x3", help="camera layout (default: %(default)s)")
    demo.add_argument("--threads", type=int, default=0, help="fusion threads, 0 = all cores (default: %(default)s)")
    demo.add_argument("--seed", type=int, default=0, help="scene and sampling seed (default: %(default)s)")
    demo.set_defaults(func=_fusion_demo)
    return p


def _sim(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    from gondola_rt import sim_run

    if args.list_tasks:
        return sim_run.list_tasks()
    try:
        run = sim_run.resolve(args)
    except sim_run.SimOptionError as e:
        parser.error(str(e))
    return sim_run.run(run, argv)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None and args.robot:
        if args.sim:
            parser.error("--robot and --sim are exclusive")
        from gondola_rt import robot_run

        try:
            return robot_run.run(args)
        except robot_run.RobotOptionError as e:
            parser.error(str(e))
    for opt in ("check", "host", "gripper_host"):
        if getattr(args, opt):
            parser.error(f"--{opt.replace('_', '-')} needs --robot")
    if args.command is None:
        # the sim options share the top level with the subcommands: they need --sim
        given = [o for o in SIM_OPTIONS if getattr(args, o, None) not in (None, False)]
        given += [o for o, d in SIM_DEFAULTS.items() if getattr(args, o) != d]
        if given and not args.sim:
            parser.error(f"--{given[0].replace('_', '-')} needs --sim")
        if args.sim:
            args.jobs = args.jobs or 1
            return _sim(parser, args, argv)
        parser.print_help()
        return 2
    if args.sim:
        parser.error(f"--sim cannot be combined with the {args.command!r} subcommand")
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
