"""`gondola-rt --robot ur5 ...`: the real cell.

Three ways to run, all through `gondola_rt.loop.run_episode` (the loop the sim uses):

* ``--check``: the preflight (`gondola_rt.drivers.preflight`), one line per item with the fix.
* the live loop: the UR5 (ur_rtde), the RG6 (Modbus) and the RealSense cameras, the ONNX Gondola
  planner from a model bundle (``--planner BUNDLE``, written by ``export/to_onnx.py``) and the
  geometric policy, for one ``--instruction``. Without a bundle it refuses: the oracle planner
  needs the simulator's ground truth. ``--dry-run`` runs the same loop on the live sensors and
  state with the arm and gripper drivers in dry-run mode: every command (with the pose it would
  send) is checked by the safety envelope and logged, none is sent.
* ``--sim-cell --task NAME``: the end-to-end run against the UR controller emulator
  (tests/peers/ur_emulator.py) and the RG6 Modbus emulator (tests/peers/rg6_server.py). A task of
  the sim suite is built in a pybullet `SimCell`; the arm is driven through the REAL ur_rtde
  client (`UR5Arm`) and the gripper through the Modbus driver (`RG6Gripper`), and the sim's robot
  follows them (`gondola_rt.sim.twin`); the cameras and the oracle planner come from the same
  simulation, the task's check decides success.

Exit status: 0 success (live: the episode ran to its end without a stop), 1 a safe stop, no
success, an error or an unreachable device (the message says which and how to fix it), 2 bad
options or a refused run, 130 interrupted (the arm is stopped and the script ended first).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from gondola_rt.errors import DriverError, OptionError
from gondola_rt.cell import Cell

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
LOOPBACK = "127.0.0.1"
SIM_ONLY = ("level", "list_tasks", "episodes", "jobs", "out", "resume", "overwrite")  # --sim options with no meaning here
NEEDS_BUNDLE = (
    "gondola-rt --robot: the live loop needs the Gondola planner from a model bundle: --planner BUNDLE, "
    "a directory written by `python export/to_onnx.py --checkpoint DIR --out BUNDLE` (see docs/bundle.md). "
    "The oracle planner needs the simulator's ground truth: it runs only with --sim, or with --sim-cell "
    "against the UR emulator. Run the preflight with --check."
)


class RobotOptionError(OptionError):
    """A bad --robot option; the CLI turns it into a usage error."""


class RobotNotReady(DriverError):
    """A device connected but cannot run (e.g. the arm is protective-stopped); the message says why."""


@dataclass(frozen=True)
class RobotRun:
    cell: Cell
    cameras: tuple[str, ...]
    host: str
    gripper_host: str
    gripper_port: int
    dry_run: bool
    bundle: Path | None
    sim_cell: bool
    task: str | None
    seed: int
    action_chunk: int
    max_steps: int
    record: Path | None  # the episode directory
    instruction: str | None
    device: str | None = None  # --device: the planner's execution provider (gondola_rt.bundle.providers)


def _device(device: str | None, bundle: Path | None, check: bool) -> str | None:
    """--device applies to the bundle planner only; checked against this onnxruntime build."""
    if device is None:
        return None
    if check:
        raise RobotOptionError(f"--device {device} has no effect with --check (the preflight loads no model)")
    if bundle is None:
        raise RobotOptionError(f"--device {device} has no effect without --planner BUNDLE (no ONNX model is loaded)")
    try:
        from gondola_rt.bundle.providers import ProviderError, choose_providers
    except ImportError:  # no onnxruntime in this install: load_planner says so
        return device
    try:
        choose_providers(device, source="--device")
    except ProviderError as e:
        raise RobotOptionError(f"--device {device}: {e}") from None
    return device


def check_bundle(path: Path) -> None:
    """The bundle's manifest, checked before any device is touched (its files are checked when it loads)."""
    try:
        from gondola_rt.bundle import BundleError, read_manifest
    except ImportError:  # no bundle support in this install: load_planner says so
        return
    try:
        read_manifest(path)
    except BundleError as e:
        raise RobotOptionError(f"--planner {str(path)!r}: {e}") from None


def _bundle(value: str | None) -> Path | None:
    """--planner: None/'oracle' = no bundle, else the bundle directory (it must exist)."""
    if value in (None, "", "oracle"):
        return None
    p = Path(value)
    if not p.is_dir():
        raise RobotOptionError(f"--planner {value!r}: no such bundle directory (write one with export/to_onnx.py)")
    check_bundle(p)
    return p


def _action_chunk(values: list[str] | None) -> int:
    from gondola_rt.util.options import action_chunks, split_values

    parts = split_values(values)
    if len(parts) > 1:
        raise RobotOptionError(f"--ac with --robot takes one value (1 or 5), got {','.join(parts)}")
    try:
        return (action_chunks(parts) or [1])[0]
    except ValueError as e:
        raise RobotOptionError(str(e)) from None


def resolve(args: argparse.Namespace) -> RobotRun:
    """Check the options of a --robot run (no device is touched)."""
    from gondola_rt.cell.option import CellOptionError, choose_cell
    from gondola_rt.util.suggest import did_you_mean

    if args.robot != "ur5":
        raise RobotOptionError(f"--robot {args.robot!r}: only 'ur5' is supported{did_you_mean(args.robot, ['ur5'])}")
    for opt in SIM_ONLY:
        if getattr(args, opt, None) not in (None, False):
            raise RobotOptionError(f"--{opt.replace('_', '-')} is a --sim option; it has no meaning with --robot")
    try:
        chosen = choose_cell(args.cell, args.cams)
    except CellOptionError as e:
        raise RobotOptionError(str(e)) from None
    cell, names = chosen.cell, chosen.cameras
    sim_cell = bool(getattr(args, "sim_cell", False))
    policy = getattr(args, "policy", "geometric")
    if policy != "geometric":
        raise RobotOptionError(f"--policy {policy!r}: the real cell runs the geometric policy only (for now)")
    tasks = [p.strip() for v in args.task or () for p in v.split(",") if p.strip()]
    if sim_cell:
        from gondola_rt.sim.tasks import all_tasks

        registry = all_tasks()
        if len(tasks) != 1:
            raise RobotOptionError(f"--sim-cell runs one task: give --task NAME (known: {', '.join(registry)})")
        if tasks[0] not in registry:
            raise RobotOptionError(f"--task {tasks[0]!r}: unknown task{did_you_mean(tasks[0], registry)} (known: "
                                   f"{', '.join(registry)})")
        if args.instruction:
            raise RobotOptionError("--instruction with --sim-cell: the instruction is the task's")
    elif tasks:
        raise RobotOptionError("--task with --robot needs --sim-cell (the emulator run)")
    bundle = _bundle(getattr(args, "planner", None))
    if not sim_cell and not tasks and not args.check and not args.instruction and bundle is not None:
        raise RobotOptionError("the live loop needs --instruction TEXT (what the robot should do)")
    if args.check and (sim_cell or args.dry_run):
        raise RobotOptionError("--check runs the preflight only; drop --dry-run / --sim-cell")
    device = _device(getattr(args, "device", None), bundle, bool(args.check))
    host, gripper_host = args.host or cell.robot.host, args.gripper_host or cell.gripper.host
    if sim_cell:  # the emulators serve loopback only; a real controller must never get a simulated task
        host, gripper_host = args.host or LOOPBACK, args.gripper_host or LOOPBACK
        bad = [f"{o} {h}" for o, h in (("--host", host), ("--gripper-host", gripper_host)) if h != LOOPBACK]
        if bad:
            raise RobotOptionError(f"--sim-cell drives the emulators on {LOOPBACK} only, not {', '.join(bad)}")
    ac = _action_chunk(args.ac)
    record = None
    if args.record:
        root = Path(args.record)
        if root.exists() and not root.is_dir():
            raise RobotOptionError(f"--record {args.record!r} exists and is not a directory")
        if sim_cell:
            from gondola_rt.sim.runner import EpisodeSpec, record_dir

            record = record_dir(root, EpisodeSpec(tasks[0], args.seed, ac))
        else:
            record = root / time.strftime("ur5_%Y%m%d_%H%M%S")
        if (record / "episode.jsonl").exists():
            raise RobotOptionError(f"--record {args.record!r} already holds the recording {record}; record into a "
                                   "new directory")
    return RobotRun(
        cell=cell, cameras=names, host=host, gripper_host=gripper_host,
        gripper_port=int(args.gripper_port or cell.gripper.port), dry_run=bool(args.dry_run),
        bundle=bundle, sim_cell=sim_cell, task=tasks[0] if tasks else None,
        seed=int(args.seed), action_chunk=ac, max_steps=int(args.max_steps), record=record,
        instruction=args.instruction, device=device,
    )


def run(args: argparse.Namespace) -> int:
    r = resolve(args)
    if args.check:
        from gondola_rt.drivers.preflight import all_ok, format_report, preflight

        results = preflight(r.cell, host=r.host, gripper_host=r.gripper_host, gripper_port=r.gripper_port,
                            camera_names=r.cameras)
        print(format_report(results))
        return EXIT_OK if all_ok(results) else EXIT_FAILED
    if r.sim_cell:
        return run_sim_cell(r)
    if r.bundle is None:
        print(NEEDS_BUNDLE)
        return EXIT_USAGE
    return run_live(r)


# --- the pieces both runs share ---------------------------------------------------------------------


def load_planner(bundle: Path, device: str | None = None) -> Any:
    """The ONNX Gondola planner of a model bundle (`gondola_rt.planner.onnx_planner.OnnxPlanner`) on the
    execution provider of `device` (default: GONDOLA_EP or the best available)."""
    try:
        from gondola_rt.planner.onnx_planner import OnnxPlanner
    except ImportError as e:
        raise RobotOptionError(
            f"--planner {bundle}: the ONNX planner (gondola_rt.planner.onnx_planner) is not available in this "
            f"install ({e})") from None
    planner = OnnxPlanner(bundle, providers=device)
    print(f"planner {bundle}: {planner.provider_report()}", file=sys.stderr, flush=True)
    return planner


def open_cameras(r: RobotRun, arm: Any, gripper: Any) -> Any:
    """The cell's RealSense cameras, with the arm and gripper filling each Observation's robot state."""
    from gondola_rt.drivers.realsense import RealSenseCameras

    return RealSenseCameras(r.cell, names=r.cameras, arm=arm, gripper=gripper)


def _fusion(cell: Cell, real: bool) -> Any:
    """The Rust fusion for the cell; the real cell's DBSCAN is tighter (eps 0.015 m, keep 40 %)."""
    from gondola_rt.fusion import Fusion, FusionParams

    extra = {"dbscan_eps": 0.015, "dbscan_keep_ratio": 0.4} if real else {}
    return Fusion.for_cell(cell, FusionParams.for_cell(cell, **extra))


@dataclass
class _Devices:
    arm: Any  # UR5Arm
    gripper: Any  # RG6Gripper


def _connect(r: RobotRun, stack: Any) -> _Devices:
    from gondola_rt.drivers.rg6 import RG6Gripper
    from gondola_rt.drivers.ur5 import UR5Arm

    arm = stack.enter_context(UR5Arm(r.cell, host=r.host, dry_run=r.dry_run))
    if arm.fault is not None:
        raise RobotNotReady(f"the UR5 at {r.host} is not ready: {arm.fault}")
    gripper = stack.enter_context(RG6Gripper(r.cell.gripper, host=r.gripper_host, port=r.gripper_port,
                                             dry_run=r.dry_run))
    arm.set_gripper_width_source(gripper.width)
    return _Devices(arm, gripper)


def _episode(r: RobotRun, instruction: str, planner: Any, arm: Any, gripper: Any, cameras: Any, fusion: Any,
             success_fn: Callable[[], bool] | None, seed: int) -> Any:
    from gondola_rt.loop import run_episode
    from gondola_rt.policy import GeometricPolicy
    from gondola_rt.record import EpisodeRecorder
    from gondola_rt.loop.safety import SafetyEnvelope

    recorder = None
    if r.record is not None:
        from gondola_rt.util.provenance import provenance

        report = getattr(planner, "provider_report", None)  # the ONNX planner; the oracle runs no session
        meta = {"task": r.task, "seed": seed, "cell": r.cell.name, "dry_run": r.dry_run,
                "provenance": provenance(providers=report().sessions if report else None, device=r.device,
                                         bundles={"planner": r.bundle} if r.bundle is not None else None)}
        recorder = EpisodeRecorder(r.record, meta=meta)
    try:
        return run_episode(
            instruction, planner, GeometricPolicy(table_height=r.cell.table_height),
            lambda obs, labels: fusion.fuse(obs, labels, seed=seed), arm, gripper, cameras,
            SafetyEnvelope.from_cell(r.cell), action_chunk=r.action_chunk, max_steps=r.max_steps,
            success_fn=success_fn, recorder=recorder,
        )
    finally:
        if recorder is not None:
            recorder.close()


def _report(r: RobotRun, what: str, res: Any, ur5: Any, gripper: Any, wall_s: float) -> int:
    counts = ur5.command_counts
    sent = "logged (dry run)" if r.dry_run else "sent through ur_rtde"
    print(f"{what}: {res.status.upper()} in {res.num_steps} steps, {wall_s:.1f} s ({res.reason})")
    print(f"  moveL {sent}: {counts.get('moveL', 0)}; history: {[p.history_text() for p in res.history]}")
    if r.dry_run:
        print(f"  the {len(ur5.dry_run_log)} UR5 and {len(gripper.dry_run_log)} RG6 commands it would have sent:")
        for line in ur5.dry_run_log + gripper.dry_run_log:
            print(f"    {line}")
    if res.status == "safe_stop":
        print(f"SAFE STOP: {res.reason}")
        print("  The arm is stopped and the control script ended. Check the cell, clear the stop on the pendant "
              "(or UR5Arm.recover()), then run again.")
    if r.record is not None:
        print(f"  recording: {r.record} (gondola_rt.record.load_episode)")
    if not r.sim_cell and res.status == "max_steps":
        print("  (the real cell has no success check: the loop runs until --max-steps; stop it with Ctrl-C)")
    ok = res.success or (r.dry_run and res.status != "safe_stop") or (not r.sim_cell and res.status == "max_steps")
    return EXIT_OK if ok else EXIT_FAILED


def _guarded(body: Callable[[], int]) -> int:
    """Device errors and a recording that cannot be written (a full disk) are one message and exit 1;
    Ctrl-C is exit 130 (the drivers stopped the arm)."""
    from gondola_rt.drivers.realsense import CameraError
    from gondola_rt.drivers.rg6 import RG6Error
    from gondola_rt.drivers.ur5 import URError
    from gondola_rt.errors import RecordError

    try:
        return body()
    except KeyboardInterrupt:
        print("interrupted: the arm was stopped and the control script ended", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (URError, RG6Error, CameraError, RobotNotReady) as e:
        print(f"gondola-rt --robot: {e}", file=sys.stderr)
        return EXIT_FAILED
    except RecordError as e:  # --record could not be written (a full disk): the loop stopped the arm first
        print(f"gondola-rt --robot: --record: {e}; the arm was stopped", file=sys.stderr)
        return EXIT_FAILED


# --- the live loop -------------------------------------------------------------------------------------


def run_live(r: RobotRun) -> int:
    """The real cell (or its dry run): UR5 + RG6 + RealSense, the bundle's planner."""
    import contextlib

    assert r.bundle is not None and r.instruction
    try:
        planner = load_planner(r.bundle, r.device)  # before any device: a bad bundle fails first
    except RobotOptionError:
        raise
    except Exception as e:  # the bundle's own checks (manifest, checksums) say what is wrong
        print(f"gondola-rt --robot: --planner {r.bundle}: cannot load the bundle: {e}", file=sys.stderr)
        return EXIT_FAILED

    def body() -> int:
        fusion = _fusion(r.cell, real=True)
        with contextlib.ExitStack() as stack:
            dev = _connect(r, stack)
            cameras = stack.enter_context(open_cameras(r, dev.arm, dev.gripper))
            t0 = time.monotonic()
            res = _episode(r, r.instruction, planner, dev.arm, dev.gripper, cameras, fusion, None, r.seed)
            return _report(r, f"ur5 {r.instruction!r}{' (dry run)' if r.dry_run else ''}", res, dev.arm, dev.gripper,
                           time.monotonic() - t0)

    return _guarded(body)


# --- the emulator run ----------------------------------------------------------------------------------


def run_sim_cell(r: RobotRun) -> int:
    """A sim task with the arm and gripper driven through their real clients (see the module docstring)."""
    import contextlib

    assert r.task is not None

    def body() -> int:
        from gondola_rt.planner.oracle import OraclePlanner
        from gondola_rt.sim.cameras import SimCameras
        from gondola_rt.sim.twin import TwinArm, TwinGripper
        from gondola_rt.sim.runner import episode_rng
        from gondola_rt.sim.tasks import all_tasks
        from gondola_rt.sim.world import SimCell

        fusion = _fusion(r.cell, real=False)
        with contextlib.ExitStack() as stack:
            dev = _connect(r, stack)
            sim = SimCell(r.cell)
            stack.callback(sim.close)
            arm, gripper = TwinArm(sim, dev.arm), TwinGripper(sim, dev.gripper)
            stack.callback(arm.close)  # before the sim closes: the driver's stop must not step a closed sim
            task = all_tasks()[r.task](episode_rng(r.task, r.seed))
            task.build(sim)
            sim.settle(0.3)
            cameras = SimCameras(sim, r.cameras)
            planner = load_planner(r.bundle, r.device) if r.bundle is not None else OraclePlanner.for_task(task, cameras)
            instruction = task.instruction()
            print(f"ur5 --sim-cell {r.task} seed {r.seed} AC={r.action_chunk}: {instruction!r} (UR5 at {r.host}, "
                  f"RG6 at {r.gripper_host}:{r.gripper_port}{', dry run' if r.dry_run else ''})", flush=True)
            t0 = time.monotonic()
            res = _episode(r, instruction, planner, arm, gripper, cameras, fusion,
                           lambda: bool(task.success(sim)), r.seed)
            return _report(r, f"ur5 --sim-cell {r.task} seed {r.seed} AC={r.action_chunk}", res, dev.arm, dev.gripper,
                           time.monotonic() - t0)

    return _guarded(body)
