"""One demonstration from the stand-in's scripted expert, captured for the datasets.

The expert is the closed loop `gondola-rt --sim` runs (the oracle planner + the geometric
policy, `gondola_rt.loop.run_episode`), with thin wrappers that keep what the datasets need:
every observation the loop reads with its segmentation buffer, the plan the oracle gave for it
with the history at that moment, the TCP pose and the commanded gripper state, and a dense
trajectory (`keysteps.TrajectoryLogger`). The frames kept are the first and the loop's
observations that a keystep of the dense trajectory falls on (`keep_frames`).
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import DatasetError
from gondola_rt.data.keysteps import Trajectory, TrajectoryLogger, detect_keysteps
from gondola_rt.sim.tasks.colors import COLORS, clean_name, nearest_color

if TYPE_CHECKING:
    from gondola_rt.sim.runner import SimContext
    from gondola_rt.sim.world import SimCell

# role words in raw scene names that are not part of what an object is ("block_top" is a block)
ROLE_WORDS = frozenset({"top", "bottom", "middle", "first", "second", "third", "base"})
# registered parts named as objects of their own in the referring expressions (the graspable ones)
NAMED_PARTS = frozenset({"handle", "knob"})
_SCENE_KINDS = ("robot", "robot_link", "table", "floor")


@dataclass(frozen=True)
class Instance:
    """A named object instance in the scene: `name` its SimCell name, `phrase` its cleaned name
    (nearest palette colour prepended when its colour is a palette colour), `body`/`link` its
    segmentation ids (link None: all of the body)."""

    name: str
    phrase: str
    body: int
    link: int | None


@dataclass
class Frame:
    """One kept observation: views, segmentation, robot state, and the plan the oracle gave."""

    loop_index: int  # the loop's observation count
    time: float
    rgb: NDArray[np.uint8]  # (K,H,W,3)
    depth: NDArray[np.float32]  # (K,H,W) metres, 0 = no reading
    segmentation: NDArray[np.int32]  # (K,H,W) pybullet object+link buffer
    world_from_camera: NDArray[np.float64]  # (K,4,4)
    joints: NDArray[np.float64]
    tcp_pose: NDArray[np.float64]  # [x y z qx qy qz qw]
    gripper_open: bool
    gripper_width: float
    plan_index: int  # index into Demo.plan
    history: list[str]  # the completed plans before this frame, as history text
    object_masks: NDArray[np.bool_] | None = None
    location_masks: NDArray[np.bool_] | None = None


@dataclass
class Demo:
    variation: str
    level: int
    seed: int
    instruction: str
    success: bool
    status: str
    reason: str
    camera_names: tuple[str, ...]
    intrinsics: NDArray[np.float64]
    plan: list[Any]  # the task's PlanSteps
    frames: list[Frame] = field(default_factory=list)
    instances: list[Instance] = field(default_factory=list)
    trajectory: Trajectory | None = None
    keysteps: list[int] = field(default_factory=list)  # trajectory frame indices
    loop_frames: int = 0  # observations the loop read (kept or not)
    wall_s: float = 0.0


def object_name(raw: str) -> str:
    """The cleaned name of a raw scene name, role words dropped: 'block_top' -> 'block',
    'drawer/handle' -> 'drawer handle', 'cube_distractor2' -> 'cube'."""
    words = [w for w in clean_name(raw).split() if w not in ROLE_WORDS]
    if not words:
        raise DatasetError(f"object name {raw!r} has nothing left after cleaning")
    return " ".join(words)


def _palette_color(rgba: tuple[float, ...]) -> str | None:
    """The palette name of an exact palette colour (a colour a task drew), else None."""
    if len(rgba) < 3:
        return None
    name = nearest_color(rgba[:3])
    return name if np.allclose(COLORS[name], rgba[:3], atol=1e-6) else None


def scene_instances(sim: "SimCell") -> list[Instance]:
    """The task objects of a scene (robot, table and floor dropped) and their graspable parts,
    each with its cleaned name; an object takes the colour of its first palette-coloured part."""
    objs = sim.objects
    out: list[Instance] = []
    for name, o in objs.items():
        if o.kind in _SCENE_KINDS or o.link is not None:
            continue
        colors = [o.color] + [objs[f"{name}/{ln}"].color for ln in o.meta.get("links", ())]
        color = next((c for c in map(_palette_color, colors) if c), None)
        base = object_name(name)
        out.append(Instance(name, f"{color} {base}" if color else base, o.body, None))
        for ln in o.meta.get("links", ()):
            if ln in NAMED_PARTS:
                part = objs[f"{name}/{ln}"]
                out.append(Instance(part.name, object_name(part.name), part.body, part.link))
    return out


def instance_masks(seg: NDArray[np.integer], inst: Instance) -> NDArray[np.bool_]:
    """(K,H,W) mask of one instance in a raw segmentation buffer."""
    from gondola_rt.sim.cameras import decode_segmentation

    body, link = decode_segmentation(seg)
    m = body == inst.body
    if inst.link is not None:
        m &= link == inst.link
    return m


class _Capture:
    """Wraps the loop's cameras, planner, arm and gripper to keep what each step saw and did."""

    def __init__(self, cameras, planner, arm, gripper) -> None:
        self.cameras, self.planner, self.arm, self.gripper = cameras, planner, arm, gripper
        self.open = True  # the commanded gripper state (the cell starts open)
        self.frames: list[Frame] = []
        self._pending: dict[str, Any] | None = None

    # Cameras
    def read(self):
        obs = self.cameras.read()
        if hasattr(obs, "rgb"):
            self._pending = {"obs": obs, "seg": self.cameras.last_segmentation.copy(), "tcp": self.arm.tcp_pose(),
                             "open": self.open}
        return obs

    def close(self) -> None:
        self.cameras.close()

    # Planner
    def plan(self, instruction, history, obs):
        plan = self.planner.plan(instruction, history, obs)
        p = self._pending
        if p is not None and p["obs"] is obs:
            o = obs
            self.frames.append(Frame(
                loop_index=len(self.frames), time=float(o.timestamp), rgb=o.rgb, depth=np.asarray(o.depth, np.float32),
                segmentation=p["seg"], world_from_camera=np.asarray(o.world_from_camera), joints=np.asarray(o.joints),
                tcp_pose=np.asarray(p["tcp"], np.float64), gripper_open=bool(p["open"]),
                gripper_width=float(o.gripper_width), plan_index=self.planner.next_index(history),
                history=[h.history_text() for h in history], object_masks=plan.object_masks,
                location_masks=plan.location_masks,
            ))
            self._pending = None
        return plan

    # Gripper (only the commands the loop sends are wrapped)
    def gripper_open(self) -> bool:
        return self.open

    def open_gripper(self) -> bool:
        self.open = True
        return self.gripper.open()

    def close_gripper(self) -> bool:
        self.open = False
        return self.gripper.close_grip()


class _GripperProxy:
    def __init__(self, cap: _Capture) -> None:
        self._cap = cap

    def open(self) -> bool:
        return self._cap.open_gripper()

    def close_grip(self) -> bool:
        return self._cap.close_gripper()

    def __getattr__(self, name: str):
        return getattr(self._cap.gripper, name)


class _PlannerProxy:
    def __init__(self, cap: _Capture) -> None:
        self._cap = cap

    def plan(self, instruction, history, obs):
        return self._cap.plan(instruction, history, obs)


class _CamerasProxy:
    def __init__(self, cap: _Capture) -> None:
        self._cap = cap

    def read(self):
        return self._cap.read()

    def close(self) -> None:
        self._cap.close()


def keep_frames(frame_times: list[float], traj: Trajectory, keys: list[int], tol: float = 0.1) -> list[int]:
    """Indices of the loop frames to keep: the first, and each frame that a trajectory keystep
    falls on. The loop reads its frames at rest, so a keystep lies within `tol` seconds of one
    (a gripper change is logged just after the frame read before it); a keystep further from
    every frame goes to the first frame after it."""
    if not frame_times:
        return []
    ft = np.asarray(frame_times, np.float64)
    kept = {0}
    for t in np.asarray(traj.time)[keys] if keys else ():
        d = np.abs(ft - t)
        near = int(np.argmin(d))
        if d[near] <= tol:
            kept.add(near)
        else:
            after = np.flatnonzero(ft >= t)
            if len(after):
                kept.add(int(after[0]))
    return sorted(kept)


def run_demo(ctx: "SimContext", task_cls, variation: str, seed: int, *, cameras: tuple[str, ...] | None = None,
             max_steps: int = 25, every: int = 12) -> Demo:
    """Runs the expert on one training episode and returns what it captured (raises on errors
    in the scene build; a failed episode comes back with success False)."""
    from gondola_rt.loop import run_episode
    from gondola_rt.planner.oracle import OraclePlanner
    from gondola_rt.policy import GeometricPolicy
    from gondola_rt.sim.arm import SimArm
    from gondola_rt.sim.cameras import SimCameras
    from gondola_rt.sim.gripper import SimGripper
    from gondola_rt.sim.tasks.train_variations import train_rng
    from gondola_rt.sim.world import SimCell

    t0 = time.perf_counter()
    sim = SimCell(ctx.cell)
    try:
        arm, gripper, cams = SimArm(sim), SimGripper(sim), SimCameras(sim, names=cameras)
        task = task_cls(train_rng(variation, seed))
        task.build(sim)
        sim.settle(0.3)
        instruction = task.instruction()
        oracle = OraclePlanner.for_task(task, cams)
        cap = _Capture(cams, oracle, arm, gripper)
        logger = TrajectoryLogger(sim, cap.gripper_open, every=every)
        logger.sample()
        policy = GeometricPolicy(table_height=ctx.cell.table_height)
        fusion = ctx.fusion

        def fuse(obs, labels):
            return fusion.fuse(obs, labels, seed=seed)

        res = run_episode(instruction, _PlannerProxy(cap), policy, fuse, arm, _GripperProxy(cap), _CamerasProxy(cap),
                          ctx.envelope, action_chunk=1, max_steps=max_steps,
                          success_fn=lambda: bool(task.success(sim)))
        logger.sample()
        logger.close()
        traj = logger.trajectory()
        keys = detect_keysteps(traj)
        kept = keep_frames([f.time for f in cap.frames], traj, keys)
        demo = Demo(
            variation=variation, level=int(task_cls.level), seed=int(seed), instruction=instruction,
            success=bool(res.success), status=res.status, reason=res.reason, camera_names=cams.names,
            intrinsics=cams.intrinsics(), plan=list(oracle.steps), frames=[cap.frames[i] for i in kept],
            instances=scene_instances(sim), trajectory=traj, keysteps=keys, loop_frames=len(cap.frames),
        )
    finally:
        sim.close()
    demo.wall_s = time.perf_counter() - t0
    return demo


def plan_skeleton(steps) -> tuple[tuple[str, str, str], ...]:
    """A plan without its colours: (action, object kind, location kind) per step, where a kind
    is the phrase with palette colour words removed. Compares compositions across tasks."""
    def kind(phrase: str | None) -> str:
        if not phrase:
            return ""
        return " ".join(w for w in re.split(r"\s+", phrase.strip()) if w not in COLORS)

    return tuple((s.action, kind(s.object_phrase), kind(s.location_phrase)) for s in steps)
