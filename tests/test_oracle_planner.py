"""The oracle (ground-truth) planner: next step after the history, plan text in the grammar, and
the simulator's segmentation masks per view."""

from __future__ import annotations

import time

import numpy as np
import pytest

from gondola_rt.interfaces import Observation, Plan
from gondola_rt.loop.plan_text import PlanParseError, parse_plan
from gondola_rt.planner import OraclePlanner
from gondola_rt.sim.tasks.base import PlanStep

K, H, W = 3, 4, 5
STEPS = [
    PlanStep("grasp", "red cube", object_names=("cube",)),
    PlanStep("move grasped object", location_phrase="blue bowl", location_names=("bowl", "bowl/rim")),
    PlanStep("release"),
]


def obs():
    return Observation(
        rgb=np.zeros((K, H, W, 3), np.uint8), depth=np.ones((K, H, W), np.float32),
        intrinsics=np.tile([100.0, 100.0, 2.0, 2.0], (K, 1)), world_from_camera=np.tile(np.eye(4), (K, 1, 1)),
        world_from_link=np.tile(np.eye(4), (3, 1, 1)), joints=np.zeros(6), gripper_width=0.0,
        timestamp=time.time(),
    )


class FakeMasks:
    """Each name lights one pixel column; records what was asked."""

    def __init__(self, shape=(K, H, W)):
        self.shape, self.calls = shape, []

    def __call__(self, names):
        self.calls.append(tuple(names))
        m = np.zeros(self.shape, bool)
        for n in names:
            m[:, :, sum(map(ord, n)) % self.shape[2]] = True
        return m


def hist(n):
    return [Plan(s.action, s.object_phrase, s.location_phrase, "") for s in STEPS[:n]]


def test_next_step_after_the_history():
    masks = FakeMasks()
    planner = OraclePlanner(STEPS, masks)
    texts = [planner.plan("put the red cube in the blue bowl", hist(n), obs()).text for n in range(3)]
    assert texts == [
        "Grasp the <p> red cube </p>[SEG].",
        "Move the grasped object to <p> blue bowl </p>[SEG].",
        "Release.",
    ]
    assert masks.calls == [("cube",), ("bowl", "bowl/rim")]
    for t, s in zip(texts, STEPS):
        p = parse_plan(t)
        assert (p.action, p.object_phrase, p.location_phrase) == (s.action, s.object_phrase, s.location_phrase)


def test_masks_per_role():
    masks = FakeMasks()
    planner = OraclePlanner(STEPS, masks)
    g = planner.plan("x", [], obs())
    assert g.object_masks.shape == (K, H, W) and g.object_masks.dtype == bool and g.object_masks.any()
    assert g.location_masks is None
    m = planner.plan("x", hist(1), obs())
    assert m.object_masks is None and m.location_masks.any()
    assert np.array_equal(m.location_masks, masks(("bowl", "bowl/rim")))
    r = planner.plan("x", hist(2), obs())
    assert r.object_masks is None and r.location_masks is None
    assert "oracle" in r.timings_ms and r.timings_ms["oracle"] >= 0


def test_restarts_once_the_plan_is_exhausted():
    planner = OraclePlanner(STEPS, FakeMasks())
    assert planner.plan("x", hist(3), obs()).action == "grasp"
    assert planner.next_index(hist(3) + hist(1)) == 1
    once = OraclePlanner(STEPS, FakeMasks(), restart=False)
    assert once.plan("x", hist(3), obs()).action == "release"


def test_mask_shape_must_match_the_observation():
    planner = OraclePlanner(STEPS, FakeMasks(shape=(2, H, W)))
    with pytest.raises(ValueError, match=r"object masks for \['cube'\] have shape \(2, 4, 5\)"):
        planner.plan("x", [], obs())


def test_bad_ground_truth_fails_at_construction():
    with pytest.raises(ValueError, match="non-empty"):
        OraclePlanner([], FakeMasks())
    with pytest.raises(PlanParseError, match="unknown action 'fly'"):
        OraclePlanner([PlanStep("fly", "red cube", object_names=("cube",))], FakeMasks())
    with pytest.raises(PlanParseError, match="needs a non-empty location phrase"):
        OraclePlanner([PlanStep("push forward", "block", object_names=("b",), location_names=("t",))], FakeMasks())
    with pytest.raises(ValueError, match="no object_names"):
        OraclePlanner([PlanStep("grasp", "red cube")], FakeMasks())
    with pytest.raises(ValueError, match="no location_names"):
        OraclePlanner([PlanStep("move grasped object", location_phrase="bowl")], FakeMasks())


def test_with_the_simulator_masks():
    import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)
    from gondola_rt.cell import load_cell
    from gondola_rt.sim.cameras import SimCameras
    from gondola_rt.sim.runner import episode_rng
    from gondola_rt.sim.tasks import all_tasks
    from gondola_rt.sim.world import SimCell

    with SimCell(load_cell("gembench4")) as sim:
        cams = SimCameras(sim)
        task = all_tasks()["put_cube_in_bowl+0"](episode_rng("put_cube_in_bowl+0", 0))
        task.build(sim)
        sim.settle(0.2)
        planner = OraclePlanner.for_task(task, cams)
        o = cams.read()
        g = planner.plan(task.instruction(), [], o)
        assert g.object_masks.shape == o.depth.shape
        assert np.array_equal(g.object_masks, cams.masks_for(["cube"]))
        assert g.object_masks.sum() > 20  # the cube is seen
        m = planner.plan(task.instruction(), [g], o)
        assert np.array_equal(m.location_masks, cams.masks_for(["bowl"]))
        assert not (m.location_masks & g.object_masks).any()
