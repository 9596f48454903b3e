"""The real-cell loop the fault matrix (tests/test_fault_matrix.py) breaks, on loopback peers.

`run_cell_episode` runs `gondola_rt.loop.run_episode` with the real drivers against the peers:
the UR5 through ur_rtde (`UR5Arm`) against tests/peers/ur_emulator.py, the RG6 through pymodbus
(`RG6Gripper`) against tests/peers/rg6_server.py, three D435s through pyrealsense2
(`RealSenseCameras`) on the software devices of tests/peers/realsense_soft.py, and a recorder.
The stages that are models stand in as small scripted objects, so each fault can be put in them
where a model would emit it:

* `ScriptedPlanner` writes plan text and parses it with the loop's grammar (`parse_plan`), as the
  ONNX planner does; its masks are a block in every view. `texts(call)` may return anything.
* `fuse` puts label-2/3 points at `object_at` (default: 5 cm below the TCP).
* `ScriptedPolicy` emits key poses as offsets from the arm's TCP (2 cm moves, so a fault finds the
  arm moving most of the time); `bad` replaces one pose by NaN or a target outside the envelope,
  `follow_cloud` aims the first pose at the object's points (the planner's grounding decides it).
* `MoveHooks` wraps the arm so a fault can be armed just before move n is sent (the emulator's
  triggers fire when the running motion reaches a fraction of its path); `GripperHooks` does the
  same before the gripper's open and close.

Run as a script it is the child process of the signal rows: the same episode, recorded into
`--record`, with `FAULT-CELL READY` on stdout once the devices are connected.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

HERE = Path(__file__).resolve().parent
for p in (HERE, HERE / "peers"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))
if str(HERE.parent) not in sys.path:
    sys.path.append(str(HERE.parent))

from gondola_rt.interfaces import KeyPoses, Plan  # noqa: E402
from gondola_rt.loop.plan_text import ACTIONS, parse_plan  # noqa: E402

LOOPBACK = "127.0.0.1"
GRASP = "Grasp the <p> red cube </p>[SEG]."
CUBE_MM = 100.0  # the object between the RG6's fingers
MOVE_M = 0.02
# two key poses per step: (dx, dy, dz, open, stop); step 1 goes back, so the arm stays near home
STEP_OFFSETS = (((MOVE_M, 0.0, 0.0, 1.0, 0.0), (0.0, MOVE_M, 0.0, 0.0, 1.0)),
                ((-MOVE_M, 0.0, 0.0, 0.0, 0.0), (0.0, -MOVE_M, 0.0, 1.0, 1.0)))


def soft_cell() -> Any:
    """The d435x3 cell with the software cameras' serials and poses (tests/test_realsense_driver.world)."""
    from test_realsense_driver import world

    return world()[0]


def soft_rig() -> Any:
    from test_realsense_driver import make_rig

    return make_rig()


class ScriptedPlanner:
    def __init__(self, texts: Callable[[int], str] | None = None, on_call: Callable[[int], None] | None = None) -> None:
        self.texts = texts or (lambda i: GRASP)
        self.on_call = on_call
        self.calls = 0

    def plan(self, instruction: str, history: tuple, obs: Any) -> Plan:
        i = self.calls
        self.calls += 1
        if self.on_call is not None:
            self.on_call(i)
        text = self.texts(i)
        parsed = parse_plan(text)  # PlanParseError for text outside the grammar, as the ONNX planner raises
        masks = np.zeros(obs.depth.shape[:3], dtype=bool)
        masks[:, 200:280, 280:360] = True
        want_obj, want_loc = ACTIONS[parsed.action]
        return Plan(parsed.action, parsed.object_phrase, parsed.location_phrase, text,
                    object_masks=masks if want_obj else None, location_masks=masks.copy() if want_loc else None)


@dataclass
class Fuse:
    arm: Any
    object_at: np.ndarray | None = None  # world xyz of the object's points; None: 5 cm below the TCP

    def __call__(self, obs: Any, labels: np.ndarray) -> dict[str, np.ndarray]:
        c = self.arm.tcp_pose()[:3] - (0.0, 0.0, 0.05) if self.object_at is None else np.asarray(self.object_at)
        pts, labs = [np.zeros((0, 3))], [np.zeros(0, np.uint8)]
        rng = np.random.default_rng(0)
        for lab in (2, 3):
            if np.any(labels == lab):
                pts.append(c + rng.uniform(-0.01, 0.01, (40, 3)))
                labs.append(np.full(40, lab, np.uint8))
        return {"xyz": np.concatenate(pts), "label": np.concatenate(labs)}


@dataclass
class ScriptedPolicy:
    arm: Any
    bad: dict[tuple[int, int], str] = field(default_factory=dict)  # (call, pose) -> "nan" | "outside"
    follow_cloud: bool = False
    calls: int = 0

    def predict(self, action: str, cloud: Any) -> KeyPoses:
        i = self.calls
        self.calls += 1
        tcp = np.asarray(self.arm.tcp_pose(), dtype=np.float64)
        poses, cur = [], tcp[:3].copy()
        for j, (dx, dy, dz, op, stop) in enumerate(STEP_OFFSETS[i % 2]):
            cur = cur + (dx, dy, dz)
            if j == 0 and self.follow_cloud:
                lab = np.asarray(cloud["label"])
                cur = np.asarray(cloud["xyz"])[lab == 2].mean(axis=0) + (0.0, 0.0, 0.05)
            p = np.concatenate([cur, tcp[3:7], [op, stop]])
            kind = self.bad.get((i, j))
            if kind == "nan":
                p[:3] = np.nan
            elif kind == "outside":
                p[2] = -0.5  # half a metre under the table
            poses.append(p)
        return KeyPoses(np.asarray(poses, dtype=np.float32).astype(np.float64))


class GripperHooks:
    """The gripper, with `hooks["open"|"close"]()` called just before that command is sent."""

    def __init__(self, gripper: Any, hooks: dict[str, Callable[[], None]] | None = None) -> None:
        self._gripper = gripper
        self.hooks = dict(hooks or {})

    def open(self) -> bool:
        if "open" in self.hooks:
            self.hooks.pop("open")()
        return self._gripper.open()

    def close_grip(self, force: float | None = None) -> bool:
        if "close" in self.hooks:
            self.hooks.pop("close")()
        return self._gripper.close_grip(force)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._gripper, name)


class MoveHooks:
    """The arm, with `hooks[n]()` called just before move n (0-based over the episode) is sent."""

    def __init__(self, arm: Any, hooks: dict[int, Callable[[], None]] | None = None) -> None:
        self._arm = arm
        self.hooks = dict(hooks or {})
        self.moves = 0

    def move_to(self, pose: Any, speed: float | None = None, accel: float | None = None) -> bool:
        n = self.moves
        self.moves += 1
        if n in self.hooks:
            self.hooks[n]()
        return self._arm.move_to(pose, speed, accel)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._arm, name)


@dataclass
class CellRun:
    result: Any = None  # the EpisodeResult, when run_episode returned
    error: BaseException | None = None  # what it raised (re-raised by the loop after its safe stop)
    arm_error: str | None = None  # UR5Arm.last_error at the end
    planner: Any = None
    policy: Any = None
    arm: Any = None

    @property
    def message(self) -> str:
        if self.error is not None:
            return f"{type(self.error).__name__}: {self.error}"
        return self.result.reason


@contextlib.contextmanager
def devices(cell: Any, rig: Any, gripper_port: int, *, unlock_wait_s: float = 1.0, camera_timeout_s: float = 0.3):
    """UR5Arm, RG6Gripper and RealSenseCameras on the peers, closed (bounded) on exit."""
    from gondola_rt.drivers.realsense import RealSenseCameras
    from gondola_rt.drivers.rg6 import RG6Gripper
    from gondola_rt.drivers.ur5 import UR5Arm

    with contextlib.ExitStack() as stack:
        arm = stack.enter_context(UR5Arm(cell, host=LOOPBACK, unlock_wait_s=unlock_wait_s, call_timeout=2.0))
        gripper = stack.enter_context(RG6Gripper(cell.gripper, host=LOOPBACK, port=gripper_port, timeout_s=0.5,
                                                 busy_timeout_s=1.0))
        arm.set_gripper_width_source(gripper.width)
        cameras = stack.enter_context(RealSenseCameras(cell, source=rig, arm=arm, gripper=gripper, warmup_frames=1,
                                                       timeout_s=camera_timeout_s))
        yield arm, gripper, cameras


def run_cell_episode(arm: Any, gripper: Any, cameras: Any, cell: Any, record: Path | None, *,
                     planner: ScriptedPlanner | None = None, policy_kw: dict | None = None,
                     object_at: Any = None, move_hooks: dict[int, Callable[[], None]] | None = None,
                     gripper_hooks: dict[str, Callable[[], None]] | None = None, max_steps: int = 2) -> CellRun:
    from gondola_rt.loop import run_episode
    from gondola_rt.loop.safety import SafetyEnvelope
    from gondola_rt.record import EpisodeRecorder

    hooked = MoveHooks(arm, move_hooks)
    planner = planner or ScriptedPlanner()
    policy = ScriptedPolicy(arm, **(policy_kw or {}))
    out = CellRun(planner=planner, policy=policy, arm=hooked)
    recorder = EpisodeRecorder(record, meta={"cell": cell.name}) if record is not None else None
    try:
        out.result = run_episode("pick up the red cube", planner, policy, Fuse(arm, object_at), hooked,
                                 GripperHooks(gripper, gripper_hooks),
                                 cameras, SafetyEnvelope.from_cell(cell), action_chunk=5, max_steps=max_steps,
                                 recorder=recorder)
    except Exception as e:  # the loop stopped the arm, closed the recording and re-raised
        out.error = e
    finally:
        if recorder is not None:
            recorder.close()
    out.arm_error = arm.last_error
    return out


def main(argv: list[str] | None = None) -> int:
    """The child of the signal rows: connect, say READY, run a long episode; 130 on Ctrl-C."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--record", type=Path, required=True)
    ap.add_argument("--gripper-port", type=int, required=True)
    ap.add_argument("--max-steps", type=int, default=6)
    a = ap.parse_args(argv)
    cell = soft_cell()
    rig = soft_rig()
    try:
        with devices(cell, rig, a.gripper_port) as (arm, gripper, cameras):
            print("FAULT-CELL READY", flush=True)
            try:
                run = run_cell_episode(arm, gripper, cameras, cell, a.record, max_steps=a.max_steps)
            except KeyboardInterrupt:
                print("interrupted: the arm was stopped and the control script ended", flush=True)
                return 130
            print(f"FAULT-CELL END {run.message}", flush=True)
            return 0
    except KeyboardInterrupt:
        return 130
    finally:
        rig.close()


if __name__ == "__main__":
    sys.exit(main())
