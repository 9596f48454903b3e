"""`gondola-rt`: the command line. Each subcommand lives in its own module and is imported lazily,
so `gondola-rt --help` works without pybullet, robot libraries or a built extension."""

from __future__ import annotations

import argparse
import difflib
import re
import sys
from typing import NoReturn, Sequence

SIM_OPTIONS = ("task", "level", "list_tasks", "episodes", "ac", "record", "out", "jobs", "resume", "overwrite",
               "planner")
SIM_DEFAULTS = {"seed": 0, "policy": "geometric", "max_steps": 25}
RUN_OPTIONS = ("cell", "cams", "device")  # --sim and --robot
DEFAULT_OUT_HELP = "results/sim_results.json"  # gondola_rt.commands.sim.DEFAULT_OUT (not imported: --help stays light)
CELL_NAMES = ("d435x3", "gembench4")  # gondola_rt.cell.BUILTIN_CELLS (not imported: --help stays light)


class _Parser(argparse.ArgumentParser):
    """argparse with a did-you-mean for a mistyped option or subcommand."""

    def _all_options(self) -> list[str]:
        opts = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
        for a in self._actions:
            if isinstance(a, argparse._SubParsersAction):
                opts += [o for sp in a.choices.values() for o in _Parser._all_options(sp)]
        return opts

    def parse_args(self, args=None, namespace=None):  # type: ignore[override]
        self._argv = list(sys.argv[1:] if args is None else args)
        return super().parse_args(args, namespace)

    def _unknown_option(self, words: Sequence[str]) -> str:
        """'unknown option --tsk (did you mean --task?)' for the first option in `words` that no parser knows."""
        known = self._all_options()
        for word in words:
            opt = word.split("=")[0]
            if opt.startswith("--") and not any(k.startswith(opt) for k in known):
                hit = difflib.get_close_matches(opt, known, n=1)
                return f"unknown option {opt}" + (f" (did you mean {hit[0]}?)" if hit else "")
        return ""

    def error(self, message: str) -> NoReturn:
        if message.startswith("unrecognized arguments: "):
            unknown = self._unknown_option(message.split(": ", 1)[1].split())
            message += f"; {unknown}" if unknown else ""
        m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if m and getattr(self, "_argv", None):
            unknown = self._unknown_option(self._argv)  # '--tsk x': a mistyped option's value read as a COMMAND
            if unknown:
                super().error(f"{unknown} (so {m.group(1)!r} was read as a COMMAND)")
        if m:
            hit = difflib.get_close_matches(m.group(1), re.findall(r"'([^']*)'", m.group(2)), n=1)
            if hit:
                message += f" (did you mean {hit[0]!r}?)"
        super().error(message)


class _Version(argparse.Action):
    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kw) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS,
                         help="print the version (and the git commit when run from a checkout) and exit")

    def __call__(self, parser, namespace, values, option_string=None) -> NoReturn:
        from gondola_rt.util.provenance import git_state, version

        git = git_state()
        where = f" (commit {git['commit'][:12]}{', with uncommitted changes' if git['dirty'] else ''})" \
            if git["commit"] else ""
        print(f"gondola-rt {version()}{where}")
        parser.exit()


def _fusion_demo(args: argparse.Namespace) -> int:
    from gondola_rt.commands.fusion_demo import run_demo

    return run_demo(layout=args.layout, threads=args.threads, seed=args.seed)


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _count(zero: str | None = None):
    """A thread or process count within gondola_rt.util.counts' limit (0 = `zero` where given)."""
    def parse(text: str) -> int:
        from gondola_rt.util.counts import problem

        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'a positive' if zero is None else 'an'} integer, got {text!r}") \
                from None
        why = problem(v, zero=zero)
        if why is not None:
            raise argparse.ArgumentTypeError(why)
        return int(v)
    return parse


def _camera_count(text: str) -> int:
    if text in CELL_NAMES or text.endswith(".json"):
        raise argparse.ArgumentTypeError(f"{text!r} is a cell, not a camera count: use --cell {text} (--cams N "
                                         "uses the first N of the cell's cameras)")
    return _positive(text)


def _port(text: str) -> int:
    v = _positive(text)
    if v > 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 1..65535, got {v}")
    return v


def _add_sim_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "simulation (--sim)",
        "Run task episodes in the pybullet stand-in of the cell: observe, plan (the shipped gondola-nano "
        "planner on ONNX, the ground-truth oracle, or the ONNX planner of --planner BUNDLE), fuse (Rust core), act (geometric primitives) under the safety envelope, re-plan. Prints "
        "progress, a per-task and per-level success table with the time per loop step by stage, and "
        "writes the results as JSON. Without --task or --level it runs a short demo: one episode of the "
        "first task of each level, at AC=1 and AC=5 unless --ac is given, and with a learned planner the "
        "oracle on the same episodes beside it.",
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
    g.add_argument("--planner", metavar="nano|oracle|BUNDLE",
                   help="the planner: 'nano' = the shipped gondola-nano bundle (models/gondola-nano, trained on the "
                   "stand-in; its cell gembench4 becomes the default --cell); 'oracle' = the task's ground-truth plan "
                   "with the simulator's masks, the reference setting; or a model bundle directory written by "
                   "export/to_onnx.py (execution provider: --device). The demo runs the oracle on the same episodes "
                   "beside a learned planner (default: nano)")
    g.add_argument("--policy", default=SIM_DEFAULTS["policy"], metavar="geometric|lotus|BUNDLE",
                   help="the motion policy: 'geometric' = primitives from the labelled cloud; 'lotus' = the shipped "
                   "models/lotus-nano, the 3D-LOTUS++ policy trained on the stand-in (below the geometric policy's "
                   "success: docs/policy_training.md); or a model bundle directory with a policy graph = that "
                   "learned 3D-LOTUS++ policy on ONNX (docs/policy.md) (default: geometric)")
    g.add_argument("--ac", action="append", metavar="1|5",
                   help="action chunk: re-plan after 1 or after up to 5 key poses; '1,5' runs both (default: 1; the "
                   "demo runs both)")
    g.add_argument("--max-steps", type=_positive, default=SIM_DEFAULTS["max_steps"], metavar="N",
                   help="loop steps per episode before it counts as failed (default: %(default)s)")
    g.add_argument("--record", metavar="DIR",
                   help="record every step (images, masks, fused cloud, plan, key poses, timings) under "
                   "DIR/<task>/seed<S>_ac<AC>/ (load with gondola_rt.record.load_episode)")
    g.add_argument("--out", metavar="FILE",
                   help=f"results JSON (default: DIR/results.json with --record, else {DEFAULT_OUT_HELP}, or the "
                   "first free sim_results_N.json beside it); each episode also goes into FILE's episode log "
                   "(results.json -> results.episodes.jsonl) as it finishes")
    g.add_argument("--overwrite", action="store_true",
                   help="replace an existing results file and its episode log (without it, an existing one is an error)")
    g.add_argument("--resume", action="store_true",
                   help="finish an interrupted run: skip the episodes already in the episode log of --out (the "
                   "cell, cameras, planner, policy, device and --max-steps must be the same) and run the rest")
    g.add_argument("--jobs", type=_count(), metavar="N", help="run episodes in N worker processes (default: 1)")


def _add_run_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("the cell and the models (--sim and --robot)")
    g.add_argument("--cell", metavar="NAME|PATH",
                   help="the cell file: a built-in name (d435x3: the cell's three 640x480 D435s; gembench4: "
                   "GemBench's four 256x256 views) or a path to a cell .json (default: d435x3)")
    g.add_argument("--cams", type=_camera_count, metavar="N",
                   help="use the first N of the cell's cameras (default: all of them)")
    g.add_argument("--device", metavar="cpu|cuda|tensorrt|openvino|...",
                   help="the ONNX Runtime execution provider of the bundle planner or policy (directml, coreml too, "
                   "or a comma list in priority order; overrides GONDOLA_EP); one this onnxruntime build lacks is an "
                   "error naming the package that has it (default: the best available for the planner, cpu for the "
                   "policy)")


def _add_robot_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "real cell (--robot)",
        "The UR5 + RG6 + RealSense cell described by the cell file: the preflight (--check); the live loop "
        "(needs the Gondola planner: --planner BUNDLE, a model bundle written by export/to_onnx.py, and "
        "--instruction), also as a --dry-run that logs every command instead of sending it; and --sim-cell, "
        "a sim task with the arm and gripper driven through their real clients against the UR and RG6 "
        "emulators (tests/peers). --cell, --cams, --device, --ac, --max-steps, --record and --seed apply.",
    )
    g.add_argument("--robot", metavar="ur5", help="drive the real cell with this arm (only 'ur5')")
    g.add_argument("--host", metavar="IP", help="the robot controller's address (default: the cell file's)")
    g.add_argument("--gripper-host", metavar="IP", help="the RG6 Compute Box's address (default: the cell file's)")
    g.add_argument("--gripper-port", type=_port, metavar="PORT",
                   help="the Compute Box's Modbus TCP port (default: the cell file's, 502)")
    g.add_argument("--check", action="store_true",
                   help="preflight: reach the robot, its dashboard state, the gripper and every camera; "
                   "one line each with the fix")
    g.add_argument("--instruction", metavar="TEXT", help="what the robot should do (the live loop)")
    g.add_argument("--dry-run", action="store_true",
                   help="run the loop on the live sensors and robot state; the arm and gripper commands are "
                   "checked by the safety envelope and logged (with the poses), never sent")
    g.add_argument("--sim-cell", action="store_true",
                   help="the emulator run: --task NAME in the pybullet stand-in, the arm moved through ur_rtde "
                   "(--host 127.0.0.1), the gripper through Modbus, the cameras and oracle planner from the sim")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="gondola-rt",
        description="Edge runtime for the Gondola grounded VLM planner.",
        epilog="Exit status of --sim: 0 when every episode ran (whether or not it succeeded), 1 when "
        "an episode raised an error, 2 for bad options, 130 when interrupted.",
    )
    p.add_argument("--version", action=_Version)
    _add_sim_options(p)
    _add_robot_options(p)
    _add_run_options(p)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    demo = sub.add_parser(
        "fusion-demo",
        help="fuse a built-in synthetic scene with the Rust core and print what came out",
        description="Renders an analytic RGB-D scene (table, objects, a capsule arm), runs the "
        "fusion core on it and prints the labelled cloud's size, label counts and stage timings.",
    )
    demo.add_argument("--layout", choices=["d435x3", "gembench4"], default="d435x3", help="camera layout (default: %(default)s)")
    demo.add_argument("--threads", type=_count(zero="all cores"), default=0,
                      help="fusion threads, 0 = all cores (default: %(default)s)")
    demo.add_argument("--seed", type=int, default=0, help="scene and sampling seed (default: %(default)s)")
    demo.set_defaults(func=_fusion_demo)
    _add_calibrate(sub)
    _add_view(sub)
    _add_data(sub)
    _add_eval(sub)
    return p


def _add_calibrate(sub: "argparse._SubParsersAction") -> None:
    # dests are prefixed: the top level has --cell/--host/--dry-run too, and a subparser's defaults
    # would overwrite them
    cal = sub.add_parser(
        "calibrate",
        help="eye-to-hand calibration of the static cameras with a ChArUco board on the gripper",
        description="Moves the UR5 through capture poses (inside the workspace, each showing the board on the "
        "gripper to one camera), detects the ChArUco board in every static camera, solves world_from_camera per "
        "camera with OpenCV's robot-world/hand-eye solver plus a joint refinement, prints the reprojection error "
        "(px) and the cross-camera consistency (mm), and writes world_from_camera into the cell file. Exit status: "
        "0 written, 1 failed (nothing written), 2 bad options, 130 interrupted.",
    )
    cal.add_argument("--cell", dest="cal_cell", default="d435x3", metavar="NAME|PATH",
                     help="cell file (its world_from_camera is the prior that aims the poses; default: %(default)s)")
    cal.add_argument("--host", dest="cal_host", metavar="IP", help="the robot controller (default: the cell file's)")
    cal.add_argument("--cameras", dest="cal_cameras", metavar="A,B", help="calibrate these cameras (default: every static one)")
    cal.add_argument("--poses", dest="cal_poses", type=_positive, default=24, metavar="N",
                     help="capture poses, spread over the cameras (default: %(default)s)")
    cal.add_argument("--board", dest="cal_board", default="7x5", metavar="COLSxROWS",
                     help="ChArUco squares (default: %(default)s)")
    cal.add_argument("--square-mm", dest="cal_square_mm", type=float, default=40.0, metavar="MM",
                     help="square side as printed (default: %(default)s)")
    cal.add_argument("--marker-mm", dest="cal_marker_mm", type=float, default=30.0, metavar="MM",
                     help="marker side as printed (default: %(default)s)")
    cal.add_argument("--dict", dest="cal_dict", default="DICT_5X5_100", metavar="NAME",
                     help="cv2.aruco dictionary (default: %(default)s)")
    cal.add_argument("--out", dest="cal_out", metavar="FILE", help="cell file to write (default: the --cell file)")
    cal.add_argument("--dry-run", dest="cal_dry_run", action="store_true",
                     help="plan the poses and log the moves; move nothing, write nothing")
    cal.add_argument("--seed", dest="cal_seed", type=int, default=0, metavar="S", help="pose sampling seed (default: 0)")
    cal.add_argument("--settle", dest="cal_settle", type=float, default=0.5, metavar="S",
                     help="wait after each move before the capture (default: %(default)s s)")
    cal.add_argument("--max-rms", dest="cal_max_rms", type=float, default=1.0, metavar="PX",
                     help="do not write when a camera's reprojection RMS is above this (default: %(default)s px)")
    cal.set_defaults(func=lambda args: _calibrate(cal, args))


def _add_view(sub: "argparse._SubParsersAction") -> None:
    # dests are prefixed like calibrate's: the top level has options of its own
    view = sub.add_parser(
        "view",
        help="look at a recording of --record DIR: a summary, PNG frames, an MP4 or a rerun recording",
        description="DIR is one episode (a directory with episode.jsonl) or a --record tree of them "
        "(DIR/<task>/seed<S>_ac<AC>/). Without an option: each episode's task, seed, cell, instruction, status "
        "and plan per step. With several episodes the --png, --mp4 and --rerun FILE paths are folders, one entry "
        "per episode at its path below DIR. Give DIR first (--rerun takes an optional value). Exit status: 0 "
        "done, 1 an export failed, 2 bad options or no recording in DIR.",
    )
    view.add_argument("view_dir", metavar="DIR", help="an episode directory or the --record DIR of a run")
    view.add_argument("--png", dest="view_png", metavar="OUT",
                      help="write one PNG per step: the views side by side, the masks overlaid, the plan as text")
    view.add_argument("--mp4", dest="view_mp4", metavar="FILE",
                      help="write those frames as an MP4 video (needs opencv-python-headless: the robot extra)")
    view.add_argument("--fps", dest="view_fps", type=float, default=2.0, metavar="N",
                      help="MP4 frames (steps) per second (default: %(default)s)")
    view.add_argument("--rerun", dest="view_rerun", nargs="?", const="", metavar="FILE",
                      help="write a rerun recording (needs rerun-sdk: the viz extra) to FILE; without FILE to "
                      "<episode>/episode.rrd, then open it in the rerun viewer when one is installed and a display is there")

    def run(args: argparse.Namespace) -> int:
        from gondola_rt.commands import view as view_command

        try:
            return view_command.run(args)
        except view_command.ViewOptionError as e:
            view.error(str(e))

    view.set_defaults(func=run)


def _add_data(sub: "argparse._SubParsersAction") -> None:
    # dests are prefixed like calibrate's: the top level has --seed/--episodes/--jobs/--out too
    data = sub.add_parser(
        "data",
        help="the Gondola training datasets from the pybullet stand-in or real demonstrations: build, "
        "record-demo, from-demo, validate, stats, show",
        description="Robot grounded planning, multi-view referring expressions and pseudo long-horizon tasks from "
        "demonstrations of the scripted expert (oracle planner + geometric policy) on the training split "
        "(docs/datasets.md). Exit status: 0 done (validate: valid), 1 failed (validate: problems found), 2 bad "
        "options, 130 interrupted (build: rerun the same command to resume).",
    )
    dsub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)
    b = dsub.add_parser("build", help="generate the datasets into OUT (resumable: rerun to continue)")
    b.add_argument("data_out", metavar="OUT", help="the dataset folder (created; an existing one is resumed)")
    b.add_argument("--variations", dest="data_variations", metavar="A,B",
                   help="training variations (names: `gondola-rt data split`)")
    b.add_argument("--all", dest="data_all", action="store_true", help="every variation of the training split")
    b.add_argument("--episodes", dest="data_episodes", type=_positive, default=1, metavar="N",
                   help="successful episodes per variation (the paper: 100; default: %(default)s)")
    b.add_argument("--seed", dest="data_seed", type=int, default=0, metavar="S",
                   help="first scene seed; also seeds the long-horizon pairs (default: %(default)s)")
    b.add_argument("--cell", dest="data_cams", default="gembench4", metavar="NAME|PATH",
                   help="the cell whose cameras render the views: gembench4, d435x3 or a cell .json "
                   "(default: %(default)s)")
    b.add_argument("--cams", dest="data_cams_count", metavar="NAME|PATH", help=argparse.SUPPRESS)
    b.add_argument("--views", dest="data_views", metavar="A,B", help="render only these cameras of the layout")
    b.add_argument("--max-steps", dest="data_max_steps", type=_positive, default=25, metavar="N",
                   help="loop steps before a demonstration counts as failed (default: %(default)s)")
    b.add_argument("--jobs", dest="data_jobs", type=_count(), default=1, metavar="N",
                   help="episodes in N worker processes (default: %(default)s)")
    b.add_argument("--long-pairs", dest="data_long_pairs", type=int, metavar="N",
                   help="pseudo long-horizon pairs (default: one per episode)")
    b.add_argument("--instruction-llm", dest="data_instruction_llm", metavar="URL",
                   help="an OpenAI-compatible chat-completions endpoint of your own (e.g. http://127.0.0.1:8080/v1) "
                   "that writes the long-horizon pairs' joint instructions; answers are kept in the dataset folder "
                   "(a bearer token from the GONDOLA_LLM_API_KEY environment variable when set; default: the "
                   "template grammar)")
    b.add_argument("--instruction-llm-model", dest="data_instruction_llm_model", default="default", metavar="NAME",
                   help="the model name sent to --instruction-llm (default: %(default)s)")
    b.add_argument("--quiet", dest="data_quiet", action="store_true", help="no progress bar")
    v = dsub.add_parser("validate", help="check a dataset folder; one line per problem naming the file and field")
    v.add_argument("data_dir", metavar="DIR")
    st = dsub.add_parser("stats", help="counts per task and level, mask-area and plan-length histograms")
    st.add_argument("data_dir", metavar="DIR")
    sh = dsub.add_parser("show", help="a PNG grid of samples with their masks")
    sh.add_argument("data_dir", metavar="DIR")
    sh.add_argument("--out", dest="data_png", required=True, metavar="PNG", help="the grid image to write")
    sh.add_argument("--dataset", dest="data_dataset", default="planning",
                    choices=["planning", "referring", "long_horizon"], help="which dataset (default: %(default)s)")
    sh.add_argument("--samples", dest="data_samples", type=_positive, default=6, metavar="N",
                    help="rows (default: %(default)s)")
    sh.add_argument("--seed", dest="data_seed", type=int, default=0, metavar="S", help="sample choice (default: 0)")
    dsub.add_parser("split", help="list the training split's variations")
    k = dsub.add_parser("keysteps", help="the keystep indices of a recorded episode (--sim --record)")
    k.add_argument("data_dir", metavar="DIR", help="one episode directory (with episode.jsonl)")
    rd = dsub.add_parser("record-demo", help="record a demonstration on the real cell: the UR5 in free-drive, "
                         "moved by hand; o/c + Enter work the gripper, q + Enter ends")
    rd.add_argument("--out", dest="demo_out", required=True, metavar="DIR", help="the recording folder (new)")
    rd.add_argument("--instruction", dest="demo_instruction", required=True, metavar="TEXT",
                    help="the task's instruction, as the planner will be given it")
    rd.add_argument("--task", dest="demo_task", metavar="NAME", help="a task name for the dataset (default: demo)")
    rd.add_argument("--cell", dest="demo_cell", metavar="NAME|PATH", help="the cell file (default: d435x3)")
    rd.add_argument("--host", dest="demo_host", metavar="IP", help="the robot controller (default: the cell file's)")
    rd.add_argument("--gripper-host", dest="demo_gripper_host", metavar="IP",
                    help="the RG6 Compute Box (default: the cell file's)")
    rd.add_argument("--gripper-port", dest="demo_gripper_port", type=int, metavar="P",
                    help="the Compute Box's Modbus port (default: the cell file's)")
    rd.add_argument("--rate", dest="demo_rate", type=float, default=20.0, metavar="HZ",
                    help="arm samples per second for the keystep detector (default: %(default)s)")
    rd.add_argument("--gripper", dest="demo_gripper", choices=["keys", "external"], default="keys",
                    help="keys: o/c commands here; external: the operator's pendant, read over Modbus (default: keys)")
    fd = dsub.add_parser("from-demo", help="turn a recorded demonstration into the datasets (added to DATASET)")
    fd.add_argument("demo_dir", metavar="DIR", help="a record-demo folder")
    fd.add_argument("--masks", dest="demo_masks", metavar="FILE",
                    help="COCO-style annotations of the keystep images (RLE, polygons or boxes per phrase and view)")
    fd.add_argument("--plans", dest="demo_plans", metavar="FILE",
                    help="JSON list of plans, one per keystep segment (default: the instruction read as plans)")
    fd.add_argument("--out", dest="demo_out", metavar="DATASET", help="the dataset folder (created, or added to)")
    fd.add_argument("--task", dest="demo_task", metavar="NAME", help="the task name (default: the recording's)")
    fd.add_argument("--long-pairs", dest="demo_long_pairs", type=int, metavar="N",
                    help="pseudo long-horizon pairs over the folder's episodes (default: one per episode)")
    fd.add_argument("--export-frames", dest="demo_export", metavar="FOLDER",
                    help="only write the keystep images k<NN>_<view>.png and a COCO template to annotate")

    def run(args: argparse.Namespace) -> int:
        from gondola_rt.commands import data as data_command

        return data_command.run(data, args)

    data.set_defaults(func=run)


def _add_eval(sub: "argparse._SubParsersAction") -> None:
    ev = sub.add_parser(
        "eval",
        help="a GemBench-style suite of sim episodes (levels x tasks x episodes x seeds), locally or on a Ray cluster",
        description="Runs every episode of the suite (from --suite FILE.toml and/or the options) in the pybullet "
        "stand-in, in local worker processes (--jobs) or on a Ray cluster (--ray); each episode goes into the "
        "episode log as it ends, --resume finishes an interrupted run. Reports per-level success as mean +- std "
        "over the seeds, per-task rates and per-stage latency (JSON, Markdown, PNG; docs/eval.md). Exit status: "
        "0 every episode ran, 1 an episode ended in an error, 2 bad options, 130 interrupted.",
    )

    def run(args: argparse.Namespace) -> int:
        from gondola_rt.commands import eval as eval_command

        return eval_command.run(ev, args)

    from gondola_rt.commands.eval import add_arguments

    add_arguments(ev, _positive, _count(), _count(zero="no retries"))
    ev.set_defaults(func=run)


def _calibrate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from gondola_rt.commands import calibrate as calibrate_command

    try:
        return calibrate_command.run(args)
    except calibrate_command.CalibrateOptionError as e:
        parser.error(str(e))


def _sim(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    from gondola_rt.commands import sim as sim_command

    if args.list_tasks:
        return sim_command.list_tasks()
    try:
        run = sim_command.resolve(args)
    except sim_command.SimOptionError as e:
        parser.error(str(e))
    return sim_command.run(run, argv)


def _given_with_subcommand(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[str]:
    """Top-level options given with a subcommand (they do nothing there), e.g. ['--cell']."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    own = {a.dest for a in sub.choices[args.command]._actions}
    return [a.option_strings[0] for a in parser._actions
            if a.option_strings and a.dest not in own and a.dest not in ("help", "command")
            and getattr(args, a.dest, a.default) != a.default]


def main(argv: Sequence[str] | None = None) -> int:
    from gondola_rt.util.counts import env_problems

    parser = build_parser()
    args = parser.parse_args(argv)
    for problem in env_problems():
        parser.error(problem)
    if args.command is not None:
        if args.sim:
            parser.error(f"--sim cannot be combined with the {args.command!r} subcommand")
        given = _given_with_subcommand(parser, args)
        if given:
            opt = given[0]
            sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[args.command]
            mine = any(opt in a.option_strings for a in sub._actions)
            where = f"; {args.command!r} has its own: put it after the subcommand" if mine else ""
            parser.error(f"{opt} has no effect with the {args.command!r} subcommand{where}")
        return int(args.func(args))
    if args.robot:
        if args.sim:
            parser.error("--robot and --sim are exclusive")
        from gondola_rt.commands import robot as robot_command

        try:
            return robot_command.run(args)
        except robot_command.RobotOptionError as e:
            parser.error(str(e))
    for opt in ("check", "host", "gripper_host", "gripper_port", "instruction", "dry_run", "sim_cell"):
        if getattr(args, opt):
            parser.error(f"--{opt.replace('_', '-')} needs --robot")
    # the sim options share the top level with the subcommands: they need --sim
    given = [o for o in SIM_OPTIONS if getattr(args, o, None) not in (None, False)]
    given += [o for o, d in SIM_DEFAULTS.items() if getattr(args, o) != d]
    if given and not args.sim:
        parser.error(f"--{given[0].replace('_', '-')} needs --sim")
    shared = [o for o in RUN_OPTIONS if getattr(args, o) is not None]
    if shared and not args.sim:
        parser.error(f"--{shared[0]} needs --sim or --robot")
    if args.sim:
        if args.list_tasks:
            extra = [o for o in given + shared if o != "list_tasks"]
            if extra:
                parser.error(f"--list-tasks only lists the tasks: --{extra[0].replace('_', '-')} has no effect with it")
        args.jobs = args.jobs or 1
        return _sim(parser, args, argv)
    parser.print_help()
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
