"""The closed loop with the real plan grammar, geometric policy and safety envelope; the devices,
the planner and the fusion are small fakes that record what the loop asked of them."""

import json
import time

import numpy as np
import pytest

from gondola_rt.interfaces import FrameTimeout, Observation, Plan
from gondola_rt.loop import STAGES, label_images, run_episode
from gondola_rt.loop.plan_text import PlanParseError, format_plan
from gondola_rt.policy import GeometricPolicy, GroundingError
from gondola_rt.record import EpisodeRecorder, load_episode
from gondola_rt.loop.safety import EnvelopeLimits, SafetyEnvelope

K, H, W = 2, 6, 8
TABLE = 0.01
DOWN = [1.0, 0.0, 0.0, 0.0]


def make_obs():
    return Observation(
        rgb=np.zeros((K, H, W, 3), np.uint8),
        depth=np.ones((K, H, W), np.float32),
        intrinsics=np.tile([500.0, 500.0, W / 2, H / 2], (K, 1)),
        world_from_camera=np.tile(np.eye(4), (K, 1, 1)),
        world_from_link=np.tile(np.eye(4), (7, 1, 1)),
        joints=np.zeros(6),
        gripper_width=0.1,
        timestamp=time.time(),
    )


def box_points(center, half, step=0.01):
    g = [np.arange(-h, h + 1e-9, step) for h in half]
    xx, yy, zz = np.meshgrid(*g, indexing="ij")
    p = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], 1)
    on = np.any(np.isclose(np.abs(p), half), axis=1)  # surface only
    return p[on] + center


CUBE = box_points([-0.35, 0.10, 0.025], [0.025, 0.025, 0.025])
BOWL = box_points([-0.45, 0.25, 0.03], [0.05, 0.05, 0.03])


class FakeFusion:
    """Stands in for the Rust core: scene points take label 2/3 only where the plan's label images
    asked for them (so an unmasked object stays an obstacle, as in real fusion)."""

    def __init__(self, cube=CUBE, drop_object=False):
        self.cube, self.drop_object, self.calls = cube, drop_object, 0

    def __call__(self, obs, labels):
        assert labels.shape == (K, H, W) and labels.dtype == np.uint8
        self.calls += 1
        obj = 2 if (labels == 2).any() and not self.drop_object else 0
        loc = 3 if (labels == 3).any() else 0
        xyz = np.concatenate([self.cube, BOWL]).astype(np.float32)
        label = np.concatenate([np.full(len(self.cube), obj), np.full(len(BOWL), loc)]).astype(np.uint8)
        c = xyz.mean(0)
        return {"xyz": xyz, "label": label, "centroid": c, "features": np.c_[xyz - c, xyz[:, 2] - TABLE]}


def masks(on=True):
    m = np.zeros((K, H, W), bool)
    m[:, 2:4, 3:5] = on
    return m


def mk_plan(action, obj=None, loc=None, obj_masks=None):
    return Plan(
        action, obj, loc, format_plan(action, obj, loc),
        object_masks=(masks() if obj_masks is None else obj_masks) if obj else None,
        location_masks=masks() if loc else None,
    )


TASK = [("grasp", "red cube", None), ("move grasped object", None, "blue bowl"), ("release", None, None)]


class TaskPlanner:
    """Like the oracle: the next ground-truth step after the executed history. `script` maps a
    call number to an exception to raise or a Plan to return instead."""

    def __init__(self, script=None, delay=0.0):
        self.script, self.delay, self.calls = dict(script or {}), delay, []

    def plan(self, instruction, history, obs):
        assert isinstance(obs, Observation)
        self.calls.append([h.history_text() for h in history])
        time.sleep(self.delay)
        n = len(self.calls)
        if n in self.script:
            s = self.script[n]
            if isinstance(s, BaseException):
                raise s
            return s
        return mk_plan(*TASK[min(len(history), len(TASK) - 1)])


class RecordingArm:
    def __init__(self, start=(-0.30, 0.0, 0.30), interrupt_on=None, fail_on=None):
        self.pose = np.array([*start, *DOWN])
        self.moves, self.stops, self.calls = [], 0, 0
        self.interrupt_on, self.fail_on = interrupt_on, fail_on

    def tcp_pose(self):
        return self.pose.copy()

    def move_to(self, pose, speed, accel):
        self.calls += 1
        if self.calls == self.interrupt_on:
            raise KeyboardInterrupt
        if self.calls == self.fail_on:
            return False
        assert pose.shape == (7,) and speed == 0.25 and accel == 1.2
        self.moves.append(np.array(pose))
        self.pose = np.array(pose)
        return True

    def stop(self):
        self.stops += 1

    def joints(self):
        return np.zeros(6)

    def link_poses(self):
        return np.tile(np.eye(4), (7, 1, 1))

    def close(self):
        pass


class RecordingGripper:
    def __init__(self):
        self.commands = []

    def open(self):
        self.commands.append("open")
        return True

    def close_grip(self):
        self.commands.append("close")
        return True

    def width(self):
        return 0.1

    def holding(self):
        return self.commands[-1:] == ["close"]

    def close(self):
        pass


class Cameras:
    def __init__(self, timeouts=()):
        self.reads, self.timeouts = 0, set(timeouts)

    def read(self):
        self.reads += 1
        return FrameTimeout("cam1", 0.5) if self.reads in self.timeouts else make_obs()

    def close(self):
        pass


def envelope(**kw):
    lim = dict(workspace_min=(-0.6, -0.54, 0.0), workspace_max=(0.2, 0.54, 0.75), table_height=TABLE,
               tcp_speed=0.25, tcp_accel=1.2, max_step=0.5)
    lim.update(kw)
    return SafetyEnvelope(EnvelopeLimits(**lim))


def placed(arm, gripper):
    """Success: the cube was grasped, then released above the bowl."""
    def check():
        c = gripper.commands
        return "close" in c and c[-1] == "open" and np.allclose(arm.pose[:2], [-0.45, 0.25], atol=0.01)
    return check


def episode(planner=None, arm=None, cameras=None, fuse=None, env=None, gripper=None, **kw):
    planner = planner or TaskPlanner()
    arm = arm or RecordingArm()
    gripper = gripper or RecordingGripper()
    kw.setdefault("success_fn", placed(arm, gripper))
    res = run_episode("put the red cube in the blue bowl", planner, GeometricPolicy(), fuse or FakeFusion(),
                      arm, gripper, cameras or Cameras(), env or envelope(), **kw)
    return res, planner, arm, gripper


HIST = ["grasp the red cube", "move the grasped object to blue bowl", "release"]


# --- the happy paths ---------------------------------------------------------------------------


def test_ac5_one_step_per_plan():
    res, planner, arm, gripper = episode(action_chunk=5)
    assert res.success and res.status == "success" and res.num_steps == 3 and res.failed_steps == 0
    assert [p.history_text() for p in res.history] == HIST
    assert planner.calls == [[], HIST[:1], HIST[:2]]
    assert len(arm.moves) == 3 + 3 + 2 and arm.stops == 0
    assert gripper.commands == ["open", "close", "open"]
    assert [s.executed for s in res.steps] == [3, 3, 2] and all(s.completed for s in res.steps)


def test_ac1_replans_every_pose_and_history_grows_on_stop_only():
    res, planner, arm, gripper = episode(action_chunk=1)
    # success is checked after every step: the cube is placed once the gripper opens, before
    # the release's retreat
    assert res.success and res.num_steps == 7 and len(arm.moves) == 7
    assert [len(c) for c in planner.calls] == [0, 0, 0, 1, 1, 1, 2]
    assert [s.completed for s in res.steps] == [False, False, True, False, False, True, False]
    assert [p.history_text() for p in res.history] == HIST[:2]
    # AC=1 reaches the same poses as AC=5
    res5, _, arm5, _ = episode(action_chunk=5)
    assert np.allclose(np.array(arm.moves), np.array(arm5.moves)[:7], atol=1e-6)


def test_max_steps_without_success():
    res, planner, arm, _ = episode(action_chunk=1, max_steps=2, success_fn=lambda: False)
    assert res.status == "max_steps" and not res.success and res.num_steps == 2
    assert res.history == [] and len(arm.moves) == 2


def test_timings_by_stage():
    res, *_ = episode(planner=TaskPlanner(delay=0.003), action_chunk=5)
    for s in res.steps:
        assert set(s.timings_ms) == set(STAGES) and all(v >= 0 for v in s.timings_ms.values())
        assert s.timings_ms["plan"] >= 3.0
    assert set(res.mean_timings_ms()) == set(STAGES)
    json.dumps(res.to_dict())  # serialisable for the results file


# --- re-plan, then safe stop -------------------------------------------------------------------------


def test_parse_error_triggers_one_replan():
    planner = TaskPlanner({1: PlanParseError("phrase 'x' is not followed by [SEG]", "Grasp <p> x </p>.")})
    cams = Cameras()
    res, _, arm, _ = episode(planner=planner, cameras=cams, action_chunk=5)
    assert res.success and res.num_steps == 3
    assert len(planner.calls) == 4 and cams.reads == 4  # re-planned on a fresh frame
    assert "attempt 1: plan parse failure" in res.steps[0].events[0]
    assert not res.steps[0].failed and arm.stops == 0


def test_two_failures_in_a_row_stop_safely_without_moving():
    err = PlanParseError("unknown action 'fly'", "Fly.")
    res, planner, arm, _ = episode(planner=TaskPlanner({1: err, 2: err}), action_chunk=5)
    assert res.status == "safe_stop" and "2 planning attempts failed" in res.reason and "unknown action" in res.reason
    assert arm.stops == 1 and arm.moves == [] and res.num_steps == 1 and res.steps[0].failed


def test_plan_with_wrong_slots_counts_as_a_parse_failure():
    bad = Plan("grasp", None, None, "Grasp.")
    res, planner, arm, _ = episode(planner=TaskPlanner({1: bad}), action_chunk=5)
    assert res.success and "needs a non-empty object phrase" in res.steps[0].events[0]


def test_empty_mask_is_a_grounding_failure_then_replan():
    empty = mk_plan("grasp", "red cube", obj_masks=masks(on=False))
    res, planner, *_ = episode(planner=TaskPlanner({1: empty}), action_chunk=5)
    assert res.success
    assert "grounding failure" in res.steps[0].events[0] and "empty masks in all 2 views" in res.steps[0].events[0]


def test_object_lost_in_fusion_stops_safely():
    res, _, arm, _ = episode(fuse=FakeFusion(drop_object=True), action_chunk=5)
    assert res.status == "safe_stop" and arm.stops == 1 and arm.moves == []
    assert "no label-2 points survive fusion" in res.reason


def test_policy_grounding_error_is_handled():
    # 3 object points survive fusion: the loop's check passes, the policy refuses (< 5 points).
    res, _, arm, _ = episode(fuse=FakeFusion(cube=CUBE[:3]), action_chunk=5)
    assert res.status == "safe_stop" and "needs object (label 2) points but the cloud has 3 (< 5)" in res.reason


def test_camera_timeout_is_retried():
    res, *_ = episode(cameras=Cameras(timeouts={1}), action_chunk=5)
    assert res.success and "camera failure: camera 'cam1' gave no frame" in res.steps[0].events[0]


# --- the envelope ----------------------------------------------------------------------------------------


def test_refused_far_target_never_reaches_the_arm():
    far = CUBE + [0.75, 0.0, 0.0]  # x = 0.40, beyond the workspace's 0.20
    res, planner, arm, gripper = episode(fuse=FakeFusion(cube=far), action_chunk=5, max_steps=3)
    assert arm.moves == [] and gripper.commands == [] and arm.stops == 0
    assert res.status == "max_steps" and res.failed_steps == 3
    for s in res.steps:
        assert s.executed == 0 and "outside the workspace box" in s.refused and "x=0.400" in s.refused
        assert s.failure.startswith("pose 0 refused by the safety envelope (workspace)")
    assert res.history == []


def test_refusal_mid_chunk_stops_that_chunk():
    # A keep-out box where the transit above the bowl would end: the move's lift runs, the
    # transit is refused.
    box = ((-0.50, 0.20, 0.15), (-0.40, 0.30, 0.30))
    res, planner, arm, gripper = episode(env=envelope(keep_out=(box,)), action_chunk=5, max_steps=3)
    assert res.steps[0].executed == 3 and res.steps[0].completed  # the grasp
    s = res.steps[1]
    assert s.num_poses == 3 and s.executed == 1 and not s.completed and "keep-out box 0" in s.refused
    assert len(arm.moves) == 4
    assert not any(np.all((m[:3] >= box[0]) & (m[:3] <= box[1])) for m in arm.moves)
    assert gripper.commands == ["open", "close"]
    assert [p.history_text() for p in res.history] == HIST[:1]  # the move never completed
    # the next step retries the refused transit, not the whole move
    assert res.steps[2].num_poses == 2 and res.steps[2].executed == 0


def test_arm_fault_stops_safely():
    res, _, arm, _ = episode(arm=RecordingArm(fail_on=2), action_chunk=5)
    assert res.status == "safe_stop" and arm.stops == 1 and len(arm.moves) == 1
    assert "pose 1: the arm did not complete the move" in res.reason


# --- interruption -----------------------------------------------------------------------------------------


def test_keyboard_interrupt_stops_the_arm_and_keeps_the_recording(tmp_path):
    rec = EpisodeRecorder(tmp_path / "ep")
    arm = RecordingArm(interrupt_on=3)
    with pytest.raises(KeyboardInterrupt):
        episode(arm=arm, action_chunk=1, recorder=rec)
    assert arm.stops == 1 and rec.closed
    ep = load_episode(tmp_path / "ep")
    assert [s.index for s in ep.steps] == [0, 1]  # everything before the interrupt
    assert ep.end["status"] == "interrupted" and "KeyboardInterrupt" in ep.end["reason"]
    a = ep.steps[1].arrays()
    assert a["label_images"].shape == (K, H, W) and (a["label_images"] == 2).any()
    assert a["cloud_xyz"].shape[1] == 3 and a["key_poses"].shape == (2, 9)  # the grasp's last two
    assert a["executed_poses"].shape == (1, 9)
    assert ep.steps[0].info["plan_text"] == "Grasp the <p> red cube </p>[SEG]."


def test_any_exception_stops_the_arm_and_is_reraised(tmp_path):
    rec = EpisodeRecorder(tmp_path)
    arm = RecordingArm()
    with pytest.raises(RuntimeError, match="onnx session died"):
        episode(planner=TaskPlanner({2: RuntimeError("onnx session died")}), arm=arm, action_chunk=5, recorder=rec)
    assert arm.stops == 1
    ep = load_episode(tmp_path)
    assert len(ep.steps) == 1 and ep.end["status"] == "error"


def test_recording_of_a_full_episode(tmp_path):
    rec = EpisodeRecorder(tmp_path)
    res, *_ = episode(action_chunk=5, recorder=rec)
    ep = load_episode(tmp_path)
    assert ep.complete and ep.end["status"] == "success" and ep.end["history"] == HIST
    assert [s.info["executed"] for s in ep.steps] == [3, 3, 2]
    assert ep.begin["action_chunk"] == 5


# --- label images ----------------------------------------------------------------------------------------


def test_label_images_object_wins_overlaps():
    p = mk_plan("push forward", "block", "target")
    p.location_masks = np.ones((K, H, W), bool)
    lab = label_images(p, make_obs())
    assert lab.dtype == np.uint8 and set(np.unique(lab)) == {2, 3}
    assert (lab[p.object_masks] == 2).all() and (lab[~p.object_masks] == 3).all()
    assert not label_images(mk_plan("release"), make_obs()).any()


def test_label_images_errors():
    p = mk_plan("grasp", "cube")
    p.object_masks = np.ones((K, H + 1, W), bool)
    with pytest.raises(ValueError, match=r"object masks have shape \(2, 7, 8\)"):
        label_images(p, make_obs())
    p.object_masks = None
    with pytest.raises(GroundingError, match="no masks for its object phrase 'cube'"):
        label_images(p, make_obs())


def test_bad_arguments():
    with pytest.raises(ValueError, match="action_chunk must be 1..5"):
        episode(action_chunk=6)


def test_runtime_modules_import_no_torch():
    import subprocess
    import sys

    code = (
        "import sys, gondola_rt.loop, gondola_rt.record, gondola_rt.loop.safety, gondola_rt.loop.plan_text, gondola_rt.policy; "
        "bad = [m for m in ('torch', 'pybullet', 'rerun') if m in sys.modules]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
