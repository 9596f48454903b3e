"""`gondola-rt`: the command line. Each subcommand lives in its own module and is imported lazily,
so `gondola-rt --help` works without pybullet, robot libraries or a built extension."""

from __future__ import annotations

import argparse
import sys
from typing import Sequence


def _fusion_demo(args: argparse.Namespace) -> int:
    from gondola_rt.fusion_demo import run_demo

    return run_demo(layout=args.layout, threads=args.threads, seed=args.seed)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gondola-rt",
        description="Edge runtime for the Gondola grounded VLM planner.",
    )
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
