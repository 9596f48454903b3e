"""`gondola-rt data record-demo` and `gondola-rt data from-demo`: datasets from real demonstrations.

record-demo opens the cell's UR5 (ur_rtde), RG6 (Modbus) and RealSense cameras, puts the arm in
free-drive and records until the operator types `q` (or Ctrl-C). from-demo turns a recording
into the dataset format of `gondola-rt data build`. docs/datasets.md, "Real demonstrations".

Exit status: 0 done, 1 failed (a device, the files), 2 bad options, 130 interrupted (the
recording so far is kept, teach mode was left).
"""

from __future__ import annotations

import argparse
import contextlib
import queue
import sys
import threading

KEYS_HELP = ("keys (type one, then Enter): o open the gripper, c close it, k take a frame now, q end the "
             "demonstration (Ctrl-D too); Ctrl-C stops at once, keeping what was recorded")


def _stdin_commands(q: "queue.Queue[str]") -> threading.Thread:
    def run() -> None:
        for line in sys.stdin:
            key = line.strip().lower()[:1]
            if key:
                q.put(key)
        q.put("q")  # end of input ends the demonstration

    t = threading.Thread(target=run, daemon=True, name="demo-keys")
    t.start()
    return t


def record(args: argparse.Namespace) -> int:
    from gondola_rt.cell.option import CellOptionError, choose_cell
    from gondola_rt.data.demo_record import DemoRecordConfig, DemoRecordError, record_demo

    try:
        chosen = choose_cell(args.demo_cell, None)
        cfg = DemoRecordConfig(out=args.demo_out, instruction=args.demo_instruction, task=args.demo_task,
                               cell=chosen.option, rate_hz=args.demo_rate, gripper_control=args.demo_gripper)
    except (CellOptionError, DemoRecordError) as e:
        print(f"gondola-rt data record-demo: {e}", file=sys.stderr)
        return 2
    from pathlib import Path

    from gondola_rt.data.demo_record import TRAJECTORY
    from gondola_rt.record import JSONL

    taken = [p for p in (Path(cfg.out) / JSONL, Path(cfg.out) / TRAJECTORY) if p.is_file() and p.stat().st_size]
    if taken:  # refused before any device is opened
        print(f"gondola-rt data record-demo: --out {cfg.out} already holds a recording ({taken[0].name}); record "
              "into a new folder", file=sys.stderr)
        return 2
    from gondola_rt.drivers.realsense import RealSenseCameras
    from gondola_rt.drivers.rg6 import RG6Gripper
    from gondola_rt.drivers.ur5 import UR5Arm

    cell = chosen.cell
    try:
        with contextlib.ExitStack() as stack:
            arm = stack.enter_context(UR5Arm(cell, host=args.demo_host))
            gripper = stack.enter_context(RG6Gripper(cell.gripper, host=args.demo_gripper_host,
                                                     port=args.demo_gripper_port))
            arm.set_gripper_width_source(gripper.width)
            cams = stack.enter_context(RealSenseCameras(cell, names=chosen.cameras, arm=arm, gripper=gripper))
            commands: "queue.Queue[str]" = queue.Queue()
            print(f"recording into {cfg.out}: the arm goes into FREE-DRIVE now; hold it and keep the cell clear "
                  f"(operator guide: free-drive)\n{KEYS_HELP}", flush=True)
            _stdin_commands(commands)
            s = record_demo(cfg, arm, gripper, cams, commands, echo=lambda text: print(text, flush=True))
    except KeyboardInterrupt:
        print(f"\ninterrupted: teach mode was left; what was recorded is in {cfg.out}", file=sys.stderr)
        return 130
    except FileExistsError as e:
        print(f"gondola-rt data record-demo: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a device or file error: say which, teach mode is already left
        print(f"gondola-rt data record-demo: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print(f"{s.out}: {s.samples} samples, {s.frames} frames, {s.gripper_changes} gripper change(s), "
          f"{s.duration_s:.1f} s; next: gondola-rt data from-demo {s.out} --masks FILE --out DATASET")
    return 0


def from_demo(args: argparse.Namespace) -> int:
    from gondola_rt.data.from_demo import DemoConvertError, FromDemoConfig, convert, export_frames

    try:
        if args.demo_export:
            paths = export_frames(args.demo_dir, args.demo_export, plans=args.demo_plans)
            print(f"{args.demo_export}: {len(paths) - 1} keystep image(s) and {paths[-1].name} (annotate them, then "
                  f"run: gondola-rt data from-demo {args.demo_dir} --masks FILE --out DATASET)")
            return 0
        if not args.demo_masks or not args.demo_out:
            print("gondola-rt data from-demo: give --masks FILE and --out DATASET (or --export-frames FOLDER to "
                  "get the images to annotate)", file=sys.stderr)
            return 2
        cfg = FromDemoConfig(demo=args.demo_dir, out=args.demo_out, masks=args.demo_masks, plans=args.demo_plans,
                             task=args.demo_task, long_pairs=args.demo_long_pairs)
        rep = convert(cfg)
    except DemoConvertError as e:
        print(f"gondola-rt data from-demo: {e}", file=sys.stderr)
        return 1
    print(f"{rep.out}: episode {rep.episode} with {rep.keysteps} keystep(s) ({rep.empty_masks} empty phrase "
          f"mask(s)); dataset lines: " + ", ".join(f"{k} {v}" for k, v in rep.lines.items()))
    return 0
