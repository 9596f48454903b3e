"""Level-1 tasks: the colour table and name cleaning, seeded scenes, well-formed ground-truth plans,
and success checks on constructed simulator states (true and false)."""

from __future__ import annotations

import re

import numpy as np
import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)

from gondola_rt.cell import load_cell  # noqa: E402
from gondola_rt.loop.plan_text import ACTIONS, format_plan, parse_plan  # noqa: E402
from gondola_rt.sim.arm import SimArm  # noqa: E402
from gondola_rt.sim.gripper import SimGripper  # noqa: E402
from gondola_rt.sim.runner import episode_rng  # noqa: E402
from gondola_rt.sim.tasks import all_tasks, tasks_at_level  # noqa: E402
from gondola_rt.sim.tasks.colors import (  # noqa: E402
    COLOR_NAMES,
    COLORS,
    SEEN_COLORS,
    UNSEEN_COLORS,
    clean_name,
    nearest_color,
    object_phrase,
    rgba,
)
from gondola_rt.sim.tasks.objects import Placer, PlacementError  # noqa: E402
from gondola_rt.sim.world import SimCell  # noqa: E402

L1 = ("pick_cube+0", "push_button+0", "put_cube_in_bowl+0", "stack_blocks+0", "open_drawer+0", "slide_block+0")
PAPER_COLORS = ("red maroon lime green blue navy yellow cyan magenta silver gray orange olive purple teal "
                "azure violet rose black white").split()


@pytest.fixture(scope="module")
def cell():
    return load_cell("gembench4")


@pytest.fixture
def sim(cell):
    s = SimCell(cell)
    yield s
    s.close()


def built(sim, name, seed=0):
    task = all_tasks()[name](episode_rng(name, seed))
    task.build(sim)
    sim.settle(0.3)
    return task


# --- colours and names -------------------------------------------------------------------------------


def test_the_twenty_colours_of_the_paper():
    assert COLOR_NAMES == tuple(PAPER_COLORS)
    assert set(SEEN_COLORS) | set(UNSEEN_COLORS) == set(COLOR_NAMES) and not set(SEEN_COLORS) & set(UNSEEN_COLORS)
    assert len(UNSEEN_COLORS) == 6
    for name, rgb in COLORS.items():
        assert nearest_color(rgb) == name
        assert rgba(name, 0.5) == (*rgb, 0.5)


def test_nearest_colour_and_errors():
    assert nearest_color((0.9, 0.1, 0.1, 1.0)) == "red"
    assert nearest_color((0.45, 0.05, 0.02)) == "maroon"
    assert nearest_color((0.7, 0.7, 0.72)) == "silver"
    with pytest.raises(KeyError, match="unknown colour 'pink'"):
        rgba("pink")
    with pytest.raises(ValueError, match="RGB triple"):
        nearest_color((np.nan, 0, 0))


def test_name_cleaning_as_in_the_appendix():
    assert clean_name("distractor_2_block1") == "block"
    assert clean_name("drawerHandle_success") == "drawer handle"
    assert clean_name("bottom_drawer-handle") == "bottom drawer handle"
    assert clean_name("target") == "target"
    with pytest.raises(ValueError, match="nothing left"):
        clean_name("distractor_3")
    assert object_phrase("block1", (0.95, 0.05, 0.0, 1.0)) == "red block"
    assert object_phrase("green_block", (0.0, 0.0, 1.0)) == "blue block"  # the colour is the object's
    assert object_phrase("drawer_handle") == "drawer handle"


def test_placer_keeps_gaps_and_fails_clearly():
    pl = Placer(np.random.default_rng(0))
    pts = [pl.sample(0.03) for _ in range(8)]
    for i, a in enumerate(pts):
        assert 0.33 <= a[0] <= 0.62 and -0.27 <= a[1] <= 0.27
        for b in pts[i + 1:]:
            assert np.hypot(a[0] - b[0], a[1] - b[1]) >= 0.06 + pl.gap - 1e-9
    with pytest.raises(PlacementError, match="does not fit"):
        pl.sample(0.5)
    crowded = Placer(np.random.default_rng(0), tries=50)
    with pytest.raises(PlacementError, match="no free spot"):
        for _ in range(100):
            crowded.sample(0.08)
    assert crowded.try_sample(0.08) is None


# --- registry, scenes and plans -------------------------------------------------------------------------


def test_six_level1_variations_are_registered():
    lv1 = tasks_at_level(1)
    assert set(L1) <= set(lv1)
    for name in L1:
        t = lv1[name]
        assert t.level == 1 and len(t.instructions) >= 3 and len(set(t.instructions)) == len(t.instructions)


@pytest.mark.parametrize("name", L1)
def test_plan_is_well_formed_and_grounded_in_the_scene(sim, name):
    task = built(sim, name, seed=3)
    plan = task.plan()
    assert plan
    for step in plan:
        want_obj, want_loc = ACTIONS[step.action]
        text = format_plan(step.action, step.object_phrase, step.location_phrase)
        parsed = parse_plan(text)
        assert (parsed.action, parsed.object_phrase, parsed.location_phrase) == (
            step.action, step.object_phrase, step.location_phrase)
        assert bool(step.object_names) == want_obj and bool(step.location_names) == want_loc
        for n in step.object_names + step.location_names:
            sim.object(n)  # a registered scene part (raises KeyError otherwise)
        for phrase in (step.object_phrase, step.location_phrase):
            if phrase is None:
                continue
            # cleaned: lower-case words, no digits, underscores or distractor/success words
            assert re.fullmatch(r"[a-z]+( [a-z]+)*", phrase), phrase
            assert not {"distractor", "success"} & set(phrase.split())
            words = phrase.split()
            if words[0] in COLORS:
                assert words[0] in SEEN_COLORS  # level 1 draws seen colours only
    # the coloured phrases name the colour of the part their masks come from
    for step in plan:
        for phrase, names in ((step.object_phrase, step.object_names), (step.location_phrase, step.location_names)):
            if phrase and phrase.split()[0] in COLORS:
                assert nearest_color(sim.object(names[0]).color) == phrase.split()[0]


@pytest.mark.parametrize("name", L1)
def test_instruction_names_the_plan_colours(sim, name):
    task = built(sim, name, seed=5)
    text = task.instruction()
    assert "{" not in text
    for step in task.plan():
        for phrase in (step.object_phrase, step.location_phrase):
            if phrase and phrase.split()[0] in COLORS:
                assert phrase.split()[0] in text


@pytest.mark.parametrize("name", L1)
def test_scenes_are_seeded(cell, name):
    def scene(seed):
        with SimCell(cell) as s:
            t = built(s, name, seed)
            names = sorted(n for n, o in s.objects.items() if o.link is None and o.kind not in ("robot", "table", "floor"))
            return names, np.round([s.object_pose(n)[:2] for n in names], 6), t.instruction()

    a, b, c = scene(7), scene(7), scene(8)
    assert a[0] == b[0] and np.array_equal(a[1], b[1]) and a[2] == b[2]
    assert a[0] != c[0] or a[1].shape != c[1].shape or not np.allclose(a[1], c[1])
    assert len(a[0]) >= 2  # the task's objects and at least one distractor


@pytest.mark.parametrize("name", L1)
def test_not_solved_at_the_start(sim, name):
    for seed in range(3):
        sim.reset()
        task = built(sim, name, seed)
        assert not task.success(sim)


# --- success checks on constructed states -------------------------------------------------------------


def _drop_on(sim, top, bottom, dx=0.0):
    box = sim.aabb(bottom)
    xy = sim.object_pose(bottom)[:2] + [dx, 0.0]
    half = (sim.aabb(top)[1, 2] - sim.aabb(top)[0, 2]) / 2
    sim.set_object_pose(top, (xy[0], xy[1], box[1, 2] + half + 0.002))
    sim.settle(0.8)


def test_pick_cube_success_needs_a_grasped_lift(sim):
    task = built(sim, "pick_cube+0")
    arm, grip = SimArm(sim), SimGripper(sim)
    x, y, z = sim.object_pose("cube")[:3]
    yaw = np.arctan2(*reversed(_yaw_axis(sim.object_pose("cube")[3:])))
    down = np.array([np.cos(yaw / 2), np.sin(yaw / 2), 0.0, 0.0])  # TCP x along the cube's side
    assert grip.open()
    assert arm.move_to(np.r_[x, y, 0.12, down]) and arm.move_to(np.r_[x, y, 0.02, down])
    assert grip.close_grip()
    assert not task.success(sim)  # held but still on the table
    assert arm.move_to(np.r_[x, y, 0.14, down])
    assert task.success(sim)
    assert grip.open()
    sim.settle(0.1)
    assert not task.success(sim)  # falling, not held


def _yaw_axis(q):
    x, y, z, w = q
    return np.array([1 - 2 * (y * y + z * z), 2 * (x * y + z * w)])


def test_pick_cube_lifted_without_the_gripper_is_no_success(sim):
    task = built(sim, "pick_cube+0")
    sim.set_object_pose("cube", (0.5, 0.0, 0.3))
    sim.step(2)
    assert not task.success(sim)


def test_push_button_latches_the_right_button(sim):
    task = built(sim, "push_button+0", seed=1)
    assert "button_distractor1" in sim.objects
    sim.set_joint_position("button_distractor1", "cap", -0.01)
    sim.step(8)
    assert not task.success(sim)
    sim.set_joint_position("button", "cap", -0.01)
    sim.step(8)
    assert task.success(sim)
    sim.settle(1.0)  # the cap springs back; the press is remembered
    assert not sim.button_pressed("button") and task.success(sim)


def test_cube_in_bowl(sim):
    task = built(sim, "put_cube_in_bowl+0")
    _drop_on(sim, "cube", "cube_distractor1")
    assert not task.success(sim)
    bowl = sim.object_pose("bowl")[:2]
    sim.set_object_pose("cube", (bowl[0] + 0.02, bowl[1] - 0.01, 0.04))
    sim.settle(0.8)
    assert task.success(sim)
    sim.set_object_pose("cube", (bowl[0], bowl[1], 0.12))  # above the bowl, not in it
    sim.step(1)
    assert not task.success(sim)


def test_stack_blocks(sim):
    task = built(sim, "stack_blocks+0")
    _drop_on(sim, "block_top", "block_distractor1")
    assert not task.success(sim)  # on the wrong block
    _drop_on(sim, "block_top", "block_bottom", dx=0.008)
    assert task.success(sim)
    _drop_on(sim, "block_bottom", "block_top")  # the other way round
    assert not task.success(sim)


def test_open_drawer(sim):
    task = built(sim, "open_drawer+0")
    sim.set_joint_position("drawer", "slide", 0.05)
    assert not task.success(sim)
    sim.set_joint_position("drawer", "slide", 0.15)
    assert task.success(sim)


def test_slide_block(sim):
    task = built(sim, "slide_block+0", seed=2)
    assert "target_distractor1" in sim.objects
    d = sim.object_pose("target_distractor1")[:2]
    sim.set_object_pose("block", (d[0], d[1], 0.025))
    sim.settle(0.3)
    assert not task.success(sim)
    t = sim.object_pose("target")[:2]
    sim.set_object_pose("block", (t[0] + 0.03, t[1] - 0.03, 0.025))
    sim.settle(0.3)
    assert task.success(sim)
    sim.set_object_pose("block", (t[0] + 0.07, t[1], 0.025))  # centre past the pad's edge
    sim.settle(0.3)
    assert not task.success(sim)
