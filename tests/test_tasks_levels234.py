"""Level 2–4 tasks: registry, plans, seeded builds, placements and the success checks on
simulator states built by hand (pybullet DIRECT, no rendering except the grounding test)."""

from __future__ import annotations

import math
import re
import string

import numpy as np
import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)

from gondola_rt.cell import load_cell  # noqa: E402
from gondola_rt.loop.plan_text import ACTIONS, format_plan, parse_plan  # noqa: E402
from gondola_rt.planner.oracle import OraclePlanner  # noqa: E402
from gondola_rt.policy.geometric import quat_down  # noqa: E402
from gondola_rt.sim.arm import SimArm  # noqa: E402
from gondola_rt.sim.cameras import SimCameras  # noqa: E402
from gondola_rt.sim.gripper import SimGripper  # noqa: E402
from gondola_rt.sim.runner import episode_rng  # noqa: E402
from gondola_rt.sim.tasks import all_tasks, tasks_at_level  # noqa: E402
from gondola_rt.sim.tasks.colors import COLOR_NAMES, SEEN_COLORS, UNSEEN_COLORS  # noqa: E402
from gondola_rt.sim.world import SimCell  # noqa: E402

MINE = {
    2: ("pick_cylinder+0", "put_star_in_bowl+0", "stack_toy_on_block+0"),
    3: ("open_chest_drawer+0", "open_chest_drawer+1", "open_swivel_lid+0", "open_shutter+0"),
    4: ("stack_three_blocks+0", "put_two_in_box+0", "push_buttons_in_order+0"),
}
NAMES = [n for names in MINE.values() for n in names]
SEEDS = (0, 1, 2)
TH = 0.0  # both cells' table height


@pytest.fixture(scope="module")
def cell_spec():
    return load_cell("gembench4")


@pytest.fixture(scope="module")
def sim(cell_spec):
    s = SimCell(cell_spec)
    yield s
    s.close()


def build(sim: SimCell, name: str, seed: int = 0, settle: float = 0.3):
    sim.reset()
    task = all_tasks()[name](episode_rng(name, seed))
    task.build(sim)
    sim.settle(settle)
    return task


def scene_objects(sim: SimCell) -> list[str]:
    return [n for n, o in sim.objects.items() if o.link is None and o.kind not in ("robot", "table", "floor")]


# --- registry, instructions, plans ------------------------------------------------------------------


def test_registered_with_levels():
    for level, names in MINE.items():
        at = tasks_at_level(level)
        for n in names:
            assert n in at, f"{n} is not registered at level {level}"
    assert len(MINE[2]) >= 3 and len(MINE[3]) >= 2 and len(MINE[4]) >= 3


@pytest.mark.parametrize("name", NAMES)
def test_instructions_are_paraphrases_with_all_fields_filled(sim, name):
    cls = all_tasks()[name]
    assert len(set(cls.instructions)) >= 4
    fields = {f for text in cls.instructions for _, f, _, _ in string.Formatter().parse(text) if f}
    for seed in SEEDS:
        task = build(sim, name, seed, settle=0.0)
        assert fields <= set(task.instruction_fields())
        for _ in range(5):
            text = task.instruction()
            assert "{" not in text and "}" not in text and text.strip() == text and text


@pytest.mark.parametrize("name", NAMES)
def test_plan_is_well_formed_and_grounded_in_scene_names(sim, name):
    for seed in SEEDS:
        task = build(sim, name, seed, settle=0.0)
        steps = task.plan()
        assert steps
        OraclePlanner(steps, lambda names: None)  # validates slots and that needed names are given
        for s in steps:
            parsed = parse_plan(format_plan(s.action, s.object_phrase, s.location_phrase))
            assert (parsed.action, parsed.object_phrase, parsed.location_phrase) == (
                s.action, s.object_phrase, s.location_phrase)
            want_obj, want_loc = ACTIONS[s.action]
            assert bool(s.object_names) == want_obj and bool(s.location_names) == want_loc
            for n in s.object_names + s.location_names:
                sim.object(n)  # raises when the name is not in the scene
            for phrase in (s.object_phrase, s.location_phrase):
                if phrase is not None:
                    assert phrase == phrase.strip().lower() and not re.search(r"\d|_|distractor", phrase)


@pytest.mark.parametrize("name", MINE[2])
def test_level2_objects_are_in_unseen_colours_and_named_by_them(sim, name):
    for seed in SEEDS:
        task = build(sim, name, seed, settle=0.0)
        phrase = task.plan()[0].object_phrase
        color, *kind = phrase.split()
        assert color in UNSEEN_COLORS and kind and kind[-1] in ("cylinder", "star", "car")


@pytest.mark.parametrize("name", MINE[4])
def test_level4_colours_are_seen_ones(sim, name):
    task = build(sim, name, 0, settle=0.0)
    for s in task.plan():
        for phrase in (s.object_phrase, s.location_phrase):
            if phrase is not None:
                assert phrase.split()[0] in SEEN_COLORS and phrase.split()[0] in COLOR_NAMES


# --- seeded builds and placements ----------------------------------------------------------------------


def snapshot(sim: SimCell, task) -> tuple:
    poses = {n: np.round(sim.object_pose(n), 9).tolist() for n in sorted(scene_objects(sim))}
    plan = [(s.action, s.object_phrase, s.location_phrase, s.object_names, s.location_names) for s in task.plan()]
    return poses, plan, task.instruction()


@pytest.mark.parametrize("name", NAMES)
def test_seeded_builds_are_deterministic_and_seeds_differ(sim, name):
    a = snapshot(sim, build(sim, name, 5, settle=0.0))
    b = snapshot(sim, build(sim, name, 5, settle=0.0))
    c = snapshot(sim, build(sim, name, 6, settle=0.0))
    assert a == b
    assert a[0] != c[0]


def _gap_below(sim: SimCell, a: str, b: str, gap: float) -> bool:
    """Whether two bodies come closer than `gap` (pybullet's closest points, all links)."""
    pts = sim.p.getClosestPoints(sim.body_id(a), sim.body_id(b), gap, physicsClientId=sim.client)
    return len(pts) > 0


@pytest.mark.parametrize("name", NAMES)
def test_placements_do_not_overlap_stay_put_and_are_reachable(sim, cell_spec, name):
    arm = SimArm(sim)
    for seed in range(6):
        task = build(sim, name, seed, settle=0.0)
        objs = scene_objects(sim)
        before = {n: sim.object_pose(n)[:3] for n in objs}
        for i, a in enumerate(objs):
            for b in objs[i + 1:]:
                assert not _gap_below(sim, a, b, 0.02), f"seed {seed}: {a} is within 2 cm of {b}"
        sim.settle(0.5)
        for n in objs:  # nothing was dropped into something or pushed away by a neighbour
            assert np.linalg.norm(sim.object_pose(n)[:3] - before[n]) < 0.01, f"seed {seed}: {n} moved"
        # every grounded object can be reached from above, pointing down, as the primitives do
        for s in task.plan():
            for n in s.object_names + s.location_names:
                box = sim.aabb(n)
                c = (box[0] + box[1]) / 2
                assert 0.25 <= math.hypot(c[0], c[1]) <= 0.78, f"seed {seed}: {n} at {c}"
                pose = np.concatenate([[c[0], c[1], box[1, 2] + 0.10], quat_down(0.0)])
                assert arm.ik(pose, cell_spec.robot.home_joints) is not None, f"seed {seed}: cannot reach above {n}"


@pytest.mark.parametrize("name", NAMES)
def test_first_step_grounds_to_masks_in_some_view(sim, name):
    task = build(sim, name, 0)
    cams = SimCameras(sim)
    cams.read()
    for s in task.plan()[:2]:
        for names in (s.object_names, s.location_names):
            if names:
                assert cams.masks_for(names).any(), f"{names} is not visible in any view"


# --- success checks on constructed states ------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_initial_state_is_not_success(sim, name):
    for seed in SEEDS:
        task = build(sim, name, seed)
        assert not task.success(sim), f"seed {seed}"


def _top(sim: SimCell, name: str) -> float:
    return float(sim.aabb(name)[1, 2])


def _place_on(sim: SimCell, obj: str, under: str, dz: float = 0.002) -> None:
    """Teleport `obj` (upright, keeping its yaw) so its bottom rests just above `under`'s top centre."""
    b = sim.aabb(under)
    pose = sim.object_pose(obj)
    lo = sim.aabb(obj)[0, 2]
    z = pose[2] - lo + b[1, 2] + dz
    sim.set_object_pose(obj, [(b[0, 0] + b[1, 0]) / 2, (b[0, 1] + b[1, 1]) / 2, z], pose[3:])


def test_pick_cylinder_needs_it_held_above_the_table(sim):
    task = build(sim, "pick_cylinder+0", 0)
    arm, gripper = SimArm(sim), SimGripper(sim)
    gripper.open()
    p = sim.object_pose("cylinder")
    top = _top(sim, "cylinder")
    down = quat_down(0.0)
    assert arm.move_to(np.concatenate([[p[0], p[1], top + 0.08], down]))
    assert arm.move_to(np.concatenate([[p[0], p[1], top - 0.03], down]))
    assert gripper.close_grip()
    assert not task.success(sim)  # held, but still on the table
    assert arm.move_to(np.concatenate([[p[0], p[1], top + 0.08], down]))
    assert task.success(sim)
    gripper.open()
    sim.settle(0.05)
    assert not task.success(sim)  # let go: falling, not held
    # lifted by hand, not by the gripper
    build(sim, "pick_cylinder+0", 0)
    q = sim.object_pose("cylinder")
    sim.set_object_pose("cylinder", [q[0], q[1], 0.2], q[3:])
    assert not task.success(sim)


def test_star_in_bowl(sim):
    task = build(sim, "put_star_in_bowl+0", 1)
    b = sim.object_pose("bowl")
    s = sim.object_pose("star")
    sim.set_object_pose("star", [b[0], b[1], 0.03], s[3:])
    sim.settle(0.5)
    assert task.success(sim)
    sim.set_object_pose("star", [b[0] + 0.2, b[1], 0.02], s[3:])  # on the table beside it
    sim.settle(0.5)
    assert not task.success(sim)
    if "star_distractor1" in sim.objects:  # the other star in the bowl is not the task
        d = sim.object_pose("star_distractor1")
        sim.set_object_pose("star_distractor1", [b[0], b[1], 0.03], d[3:])
        sim.settle(0.5)
        assert not task.success(sim)


def test_toy_on_block(sim):
    task = build(sim, "stack_toy_on_block+0", 2)
    _place_on(sim, "toy_car", "block")
    sim.settle(0.5)
    assert task.success(sim)
    if "block_distractor1" in sim.objects:
        _place_on(sim, "toy_car", "block_distractor1")
        sim.settle(0.5)
        assert not task.success(sim)
    build(sim, "stack_toy_on_block+0", 2)
    b = sim.object_pose("block")
    t = sim.object_pose("toy_car")
    sim.set_object_pose("toy_car", [b[0] + 0.1, b[1], t[2]], t[3:])  # next to it
    sim.settle(0.3)
    assert not task.success(sim)


@pytest.mark.parametrize("name,which", [("open_chest_drawer+0", "left"), ("open_chest_drawer+1", "right")])
def test_chest_drawer_open_only_counts_for_the_asked_one(sim, name, which):
    other = "right" if which == "left" else "left"
    task = build(sim, name, 0)
    travel = task.travel
    sim.set_joint_position("chest", f"{other}_drawer", travel)
    sim.settle(0.1)
    assert not task.success(sim)
    sim.set_joint_position("chest", f"{which}_drawer", 0.4 * travel)
    sim.settle(0.1)
    assert not task.success(sim)
    sim.set_joint_position("chest", f"{which}_drawer", 0.6 * travel)
    sim.settle(0.1)
    assert task.success(sim)


def test_swivel_lid_counts_open_when_the_opening_centre_is_uncovered(sim):
    task = build(sim, "open_swivel_lid+0", 0)
    for angle, want in ((0.5, False), (1.1, False), (1.35, True), (1.6, True)):
        sim.set_joint_position("box", "lid", angle)
        assert task.success(sim) == want, angle


def test_shutter_half_open(sim):
    task = build(sim, "open_shutter+0", 0)
    for lift, want in ((0.3, False), (0.45, False), (0.55, True), (1.0, True)):
        sim.set_joint_position("cabinet", "shutter", lift * task.travel)
        sim.settle(0.2)  # the shutter's friction holds it where it is let go
        assert task.success(sim) == want, lift


def test_three_block_tower_in_the_asked_order(sim):
    task = build(sim, "stack_three_blocks+0", 0)
    _place_on(sim, "block_middle", "block_bottom")
    sim.settle(0.3)
    assert not task.success(sim)
    _place_on(sim, "block_top", "block_middle")
    sim.settle(0.5)
    assert task.success(sim)
    task = build(sim, "stack_three_blocks+0", 0)  # the same blocks, the wrong order
    _place_on(sim, "block_top", "block_bottom")
    sim.settle(0.3)
    _place_on(sim, "block_middle", "block_top")
    sim.settle(0.5)
    assert not task.success(sim)


def test_two_items_in_box(sim):
    task = build(sim, "put_two_in_box+0", 3)
    b = sim.object_pose("box")
    c, y = sim.object_pose("cube"), sim.object_pose("cylinder")
    sim.set_object_pose("cube", [b[0] - 0.04, b[1], 0.03], c[3:])
    sim.settle(0.5)
    assert not task.success(sim)  # only one of them
    sim.set_object_pose("cylinder", [b[0] + 0.04, b[1], 0.04], y[3:])
    sim.settle(0.5)
    assert task.success(sim)
    sim.set_object_pose("cylinder", [b[0], b[1], 0.11], y[3:])  # stacked on the cube, inside the box
    sim.set_object_pose("cube", [b[0], b[1], 0.03], c[3:])
    sim.settle(0.05)
    assert not task.success(sim)  # still falling: not resting on anything


def _press(sim: SimCell, button: str) -> None:
    sim.set_joint_position(button, "cap", -0.01)
    sim.step(4)
    sim.set_joint_position(button, "cap", 0.0)
    sim.step(4)


def test_buttons_in_order_are_recorded_by_the_step_hook():
    cell = SimCell(load_cell("gembench4"))
    try:
        seed = next(s for s in range(20) if "button_distractor1" in build_names(cell, s))
        task = build(cell, "push_buttons_in_order+0", seed)
        first, second, third = task.targets
        _press(cell, first)
        _press(cell, second)
        assert not task.success(cell)
        _press(cell, third)
        assert task.success(cell)
        _press(cell, first)  # pressing again after the order is complete changes nothing
        assert task.success(cell)

        task = build(cell, "push_buttons_in_order+0", seed)
        for b in (second, first, third):
            _press(cell, b)
        assert not task.success(cell)

        task = build(cell, "push_buttons_in_order+0", seed)
        for b in (first, "button_distractor1", second, third):
            _press(cell, b)
        assert not task.success(cell)
        assert task.order.presses == [first, "button_distractor1", second, third]
        assert len(cell._step_hooks) == 1  # the earlier episodes' hooks removed themselves
    finally:
        cell.close()


def build_names(cell: SimCell, seed: int) -> list[str]:
    build(cell, "push_buttons_in_order+0", seed, settle=0.0)
    return scene_objects(cell)


# --- end to end: one fixed episode per level --------------------------------------------------------


@pytest.mark.parametrize("name", ["stack_toy_on_block+0", "open_swivel_lid+0", "push_buttons_in_order+0"])
def test_fixed_seed_episode_succeeds_end_to_end(name):
    """Oracle planner + geometric policy in the closed loop (GemBench cameras, AC=5, seed 0)."""
    import gondola_rt._core  # noqa: F401  (a missing extra is a failure, not a skip)
    from gondola_rt.sim.runner import EpisodeSpec, SimContext

    out = SimContext("gembench4", fusion_threads=1).run(EpisodeSpec(name, 0, 5))
    assert out.success, (out.status, out.reason, out.history)
