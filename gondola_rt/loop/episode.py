"""The closed loop, one implementation for the pybullet stand-in and the real cell.

Each step: observe → plan → label images from the plan's masks (2 object, 3 location) → fuse →
policy → execute 1 (AC=1) or up to 5 (AC=5) key poses, each checked by the safety envelope first.
A plan completes (joins the history) when a pose with stop > 0.5 has executed; the next step
re-plans. A plan that does not parse, or grounds to nothing, gets one re-plan (on a fresh
observation); a second failure in a row stops the arm safely and ends the episode. A refused pose
ends its chunk and the step counts as failed; the episode goes on. Any exception (Ctrl-C
included) stops the arm, closes the recording and is re-raised.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import DriverError, OptionError, PlannerError
from gondola_rt.labels import Label
from gondola_rt.interfaces import Arm, Cameras, FrameTimeout, Gripper, KeyPoses, Observation, Plan, Planner, Policy
from gondola_rt.loop.plan_text import ACTIONS, PlanParseError, validate_slots
from gondola_rt.fusion.cloud import paint_label_images
from gondola_rt.policy import GroundingError
from gondola_rt.loop.safety import SafetyEnvelope
from gondola_rt.util.fields import field_of

log = logging.getLogger(__name__)

STAGES = ("observe", "plan", "fuse", "policy", "execute")
FuseFn = Callable[[Observation, NDArray[np.uint8]], Any]


@dataclass
class StepLog:
    index: int
    plan_text: str | None = None
    action: str | None = None
    object_phrase: str | None = None
    location_phrase: str | None = None
    num_poses: int = 0  # predicted by the policy
    executed: int = 0  # poses the arm reached
    completed: bool = False  # a stop pose executed: the plan joined the history
    refused: str | None = None  # the envelope's reason, when it refused a pose
    failure: str | None = None  # why the step failed (None: it did not)
    events: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))

    @property
    def failed(self) -> bool:
        return self.failure is not None


@dataclass
class EpisodeResult:
    instruction: str
    status: str  # "success" | "max_steps" | "safe_stop"
    reason: str
    steps: list[StepLog]
    history: list[Plan]

    @property
    def success(self) -> bool:
        return self.status == "success"

    @property
    def num_steps(self) -> int:
        return len(self.steps)

    @property
    def failed_steps(self) -> int:
        return sum(s.failed for s in self.steps)

    def stage_timings_ms(self) -> dict[str, list[float]]:
        return {k: [s.timings_ms.get(k, 0.0) for s in self.steps] for k in STAGES}

    def mean_timings_ms(self) -> dict[str, float]:
        return {k: float(np.mean(v)) if v else 0.0 for k, v in self.stage_timings_ms().items()}

    def to_dict(self) -> dict[str, Any]:
        return {
            "instruction": self.instruction,
            "status": self.status,
            "success": self.success,
            "reason": self.reason,
            "num_steps": self.num_steps,
            "failed_steps": self.failed_steps,
            "history": [p.history_text() for p in self.history],
            "mean_timings_ms": self.mean_timings_ms(),
            "steps": [asdict(s) for s in self.steps],
        }


class _Timer:
    def __init__(self, timings: dict[str, float], stage: str) -> None:
        self.timings, self.stage = timings, stage

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: Any) -> None:
        self.timings[self.stage] = self.timings.get(self.stage, 0.0) + (time.perf_counter() - self.t0) * 1e3


def _required_masks(plan: Plan) -> list[tuple[int, str, str | None, Any]]:
    want_obj, want_loc = ACTIONS[plan.action]
    out = []
    if want_loc:
        out.append((Label.LOCATION, "location", plan.location_phrase, plan.location_masks))
    if want_obj:  # written last: the object wins where masks overlap (fusion's 2 > 3 priority)
        out.append((Label.OBJECT, "object", plan.object_phrase, plan.object_masks))
    return out


def label_images(plan: Plan, obs: Observation) -> NDArray[np.uint8]:
    """Per-view uint8 label images (K,H,W): 0, 2 where the object mask is, 3 for the location.
    GroundingError when a phrase the action needs has no mask pixel in any view."""
    shape = tuple(obs.depth.shape[:3])
    masks_by_label: dict[int, NDArray[np.bool_]] = {}
    for lab, role, phrase, masks in _required_masks(plan):
        if masks is None:
            raise GroundingError(f"the plan has no masks for its {role} phrase {phrase!r}")
        m = np.asarray(masks, dtype=bool)
        if m.shape != shape:
            raise PlannerError(f"{role} masks have shape {m.shape}, the observation's views are {shape}")
        if not m.any():
            raise GroundingError(f"the {role} phrase {phrase!r} grounded to empty masks in all {shape[0]} views")
        masks_by_label[lab] = m
    return paint_label_images(shape, objects=masks_by_label.get(Label.OBJECT),
                              locations=masks_by_label.get(Label.LOCATION))


def _check_cloud(plan: Plan, cloud: Any, labels: NDArray[np.uint8]) -> None:
    lab = field_of(cloud, "label")
    lab = np.zeros(0, np.uint8) if lab is None else np.asarray(lab)
    for want, role, phrase, _ in _required_masks(plan):
        if not np.any(lab == want):
            raise GroundingError(
                f"the {role} phrase {phrase!r} has {int(np.count_nonzero(labels == want))} mask pixels "
                f"but no label-{want} points survive fusion ({len(lab)} points in the cloud)"
            )


class _NoFrame(DriverError):
    """A camera timed out; handled like a failed planning attempt (retry, then safe stop)."""


def _safe_stop(arm: Arm) -> None:
    try:
        arm.stop()
    except Exception:  # the stop must never mask the reason we are stopping
        log.exception("arm.stop() failed")


def run_episode(
    instruction: str,
    planner: Planner,
    policy: Policy,
    fuse_fn: FuseFn,
    arm: Arm,
    gripper: Gripper,
    cameras: Cameras,
    envelope: SafetyEnvelope,
    *,
    action_chunk: int = 1,
    max_steps: int = 25,
    success_fn: Callable[[], bool] | None = None,
    recorder: Any = None,
    speed: float | None = None,
    accel: float | None = None,
    replans: int = 1,
) -> EpisodeResult:
    """Run one episode; see the module docstring. `speed`/`accel` default to the envelope's
    limits; `recorder` is an `gondola_rt.record.EpisodeRecorder` (or anything with its methods)."""
    if action_chunk not in (1, 2, 3, 4, 5):
        raise OptionError(f"action_chunk must be 1..5 (the policy emits at most 5 poses), got {action_chunk}")
    if max_steps < 1:
        raise OptionError(f"max_steps must be >= 1, got {max_steps}")
    speed = envelope.limits.tcp_speed if speed is None else float(speed)
    accel = envelope.limits.tcp_accel if accel is None else float(accel)
    history: list[Plan] = []
    steps: list[StepLog] = []
    gripper_open: bool | None = None  # last commanded state; None: not commanded yet
    status, reason = "max_steps", f"no success within {max_steps} steps"
    hooks = {n: getattr(policy, n, None) for n in ("reset", "on_plan", "on_executed")}

    try:
        # inside the try: a Ctrl-C while the begin line is being synced still closes the recording
        if recorder is not None:
            recorder.begin(instruction, action_chunk=action_chunk, max_steps=max_steps, speed=speed, accel=accel)
        if hooks["reset"]:
            hooks["reset"]()
        for index in range(max_steps):
            st = StepLog(index)
            steps.append(st)
            t = st.timings_ms
            obs = plan = labels = cloud = kp = None
            executed: list[NDArray] = []

            # --- observe → plan → ground → fuse → policy, with `replans` retries --------------
            for attempt in range(1 + replans):
                obs = plan = labels = cloud = kp = None
                try:
                    with _Timer(t, "observe"):
                        frame = cameras.read()
                    if isinstance(frame, FrameTimeout):
                        raise _NoFrame(f"camera {frame.camera!r} gave no frame within {frame.waited_s:.2f} s")
                    obs = frame
                    with _Timer(t, "plan"):
                        plan = planner.plan(instruction, tuple(history), obs)  # a copy: the loop owns it
                        st.plan_text, st.action = plan.text, plan.action
                        st.object_phrase, st.location_phrase = plan.object_phrase, plan.location_phrase
                        validate_slots(plan.action, plan.object_phrase, plan.location_phrase)
                    with _Timer(t, "fuse"):
                        labels = label_images(plan, obs)
                        cloud = fuse_fn(obs, labels)
                        _check_cloud(plan, cloud, labels)
                    with _Timer(t, "policy"):
                        if hooks["on_plan"]:
                            hooks["on_plan"](plan.text)
                        kp = policy.predict(plan.action, cloud)
                    break
                except (PlanParseError, GroundingError, _NoFrame) as e:
                    kind = (
                        "plan parse" if isinstance(e, PlanParseError)
                        else "grounding" if isinstance(e, GroundingError)
                        else "camera"
                    )
                    st.events.append(f"attempt {attempt + 1}: {kind} failure: {e}")
                    log.warning("step %d attempt %d: %s failure: %s", index, attempt + 1, kind, e)
            if kp is None:
                st.failure = st.events[-1] if st.events else "no key poses"
                _safe_stop(arm)
                status, reason = "safe_stop", f"step {index}: {1 + replans} planning attempts failed; last: {st.events[-1]}"
                _record(recorder, st, obs, plan, labels, cloud, kp, executed)
                break

            # --- execute -----------------------------------------------------------------------
            poses = np.asarray(kp.poses if isinstance(kp, KeyPoses) else kp, dtype=np.float64)
            st.num_poses = len(poses)
            arm_fault = False
            with _Timer(t, "execute"):
                for i, pose in enumerate(poses[:action_chunk]):
                    verdict = envelope.check(pose[:7], arm.tcp_pose(), speed=speed, accel=accel)
                    if not verdict.ok:
                        st.refused = verdict.reason
                        st.failure = f"pose {i} refused by the safety envelope ({verdict.limit}): {verdict.reason}"
                        log.warning("step %d: %s", index, st.failure)
                        break
                    if not arm.move_to(pose[:7].copy(), speed, accel):
                        why = getattr(arm, "last_error", None)  # e.g. the driver's stop and safety status
                        st.failure = f"pose {i}: the arm did not complete the move" + (f" ({why})" if why else "")
                        arm_fault = True
                        break
                    want_open = bool(pose[7] >= 0.5)
                    if want_open != gripper_open:
                        held = gripper.open() if want_open else gripper.close_grip()
                        st.events.append(f"pose {i}: gripper {'open' if want_open else 'close'} -> {held}")
                        gripper_open = want_open
                    st.executed += 1
                    executed.append(pose)
                    if pose[8] > 0.5:
                        st.completed = True
                        history.append(plan)
                        break
            if hooks["on_executed"]:
                hooks["on_executed"](st.executed, st.completed)
            if arm_fault:
                _safe_stop(arm)
                status, reason = "safe_stop", f"step {index}: {st.failure}"
                _record(recorder, st, obs, plan, labels, cloud, kp, executed)
                break
            _record(recorder, st, obs, plan, labels, cloud, kp, executed)
            if success_fn is not None and success_fn():
                status, reason = "success", f"success after {index + 1} steps"
                break
    except BaseException as e:
        _safe_stop(arm)
        if recorder is not None:
            try:
                recorder.end(
                    status="interrupted" if isinstance(e, KeyboardInterrupt) else "error",
                    reason=repr(e),
                    num_steps=len(steps),
                    history=[p.history_text() for p in history],
                )
            except Exception:
                log.exception("could not close the recording")
        raise

    result = EpisodeResult(instruction, status, reason, steps, history)
    if recorder is not None:
        d = result.to_dict()
        d.pop("steps")
        recorder.end(**d)
    return result


def _record(recorder: Any, st: StepLog, obs: Any, plan: Any, labels: Any, cloud: Any, kp: Any, executed: Sequence) -> None:
    if recorder is None:
        return
    recorder.record_step(
        asdict(st),
        obs=obs,
        plan=plan,
        label_images=labels,
        cloud=cloud,
        key_poses=kp,
        executed_poses=np.asarray(executed) if executed else None,
    )
