"""The training split: its size, and that it holds none of levels 2–4's objects, colours and
compositions (checked on scenes built from the task definitions, pybullet DIRECT, no rendering)."""

from __future__ import annotations

import numpy as np
import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)

from gondola_rt.cell import load_cell
from gondola_rt.data.expert import object_name, plan_skeleton
from gondola_rt.sim.runner import episode_rng
from gondola_rt.sim.tasks import all_tasks, tasks_at_level, training_tasks
from gondola_rt.sim.tasks.colors import COLORS, UNSEEN_COLORS
from gondola_rt.sim.tasks.train_variations import task_family, train_registry, train_rng
from gondola_rt.sim.world import SimCell

SEEDS = (0, 1, 2)
SCENE_KINDS = ("robot", "robot_link", "table", "floor")


@pytest.fixture(scope="module")
def sim():
    s = SimCell(load_cell("gembench4"))
    yield s
    s.close()


def scenes(sim, tasks, rng_of):
    """Per task variation: (scene object names, palette colours used, plan skeletons, plan kinds)."""
    out = {}
    for name, cls in tasks.items():
        names, colors, skels, kinds = set(), set(), set(), set()
        for s in SEEDS:
            sim.reset()
            t = cls(rng_of(name, s))
            t.build(sim)
            for o in sim.objects.values():
                if o.kind in SCENE_KINDS:
                    continue
                if o.link is None:
                    names.add(object_name(o.name))
                if len(o.color) >= 3:
                    exact = [c for c, rgb in COLORS.items() if np.allclose(rgb, o.color[:3], atol=1e-6)]
                    colors.update(exact)
            plan = t.plan()
            skels.add(plan_skeleton(plan))
            kinds.update(k for step in plan_skeleton(plan) for k in step[1:] if k)
        out[name] = (names, colors, skels, kinds)
    return out


@pytest.fixture(scope="module")
def built(sim):
    test = {lv: scenes(sim, tasks_at_level(lv), episode_rng) for lv in (1, 2, 3, 4)}
    train = scenes(sim, training_tasks(), train_rng)
    return test, train


def test_training_split_size_and_registry():
    train = training_tasks()
    assert len(train) >= 24
    assert len({task_family(n) for n in train}) >= 8
    # level 1's variations are in it; the training-only ones are not in the test suite
    assert set(tasks_at_level(1)) <= set(train)
    assert not set(train_registry()) & set(all_tasks())
    assert not set(train) & {n for lv in (2, 3, 4) for n in tasks_at_level(lv)}


def test_training_scenes_hold_no_novel_object(built):
    test, train = built
    seen = set().union(*(v[0] for v in test[1].values()))
    novel = {n for lv in (2, 3) for v in test[lv].values() for n in v[0]} - seen
    assert {"cylinder", "star", "toy car", "chest", "cabinet"} <= novel  # what levels 2-3 introduce
    novel_kinds = {k for lv in (2, 3) for v in test[lv].values() for k in v[3]} - {
        k for v in test[1].values() for k in v[3]}
    for name, (names, _, _, kinds) in train.items():
        assert not names & novel, f"{name} has level 2-3 objects {sorted(names & novel)}"
        assert not kinds & novel_kinds, f"{name}'s plan names level 2-3 objects {sorted(kinds & novel_kinds)}"


def test_training_scenes_use_only_seen_colours(built):
    test, train = built
    assert any(v[1] & set(UNSEEN_COLORS) for v in test[2].values())  # level 2 does use them
    for name, (_, colors, _, _) in train.items():
        assert colors, f"{name}: no palette colour in its scenes"
        assert not colors & set(UNSEEN_COLORS), f"{name} uses level 2's unseen colours {sorted(colors & set(UNSEEN_COLORS))}"


def test_training_plans_are_not_level4_compositions(built):
    test, train = built
    l4 = set().union(*(v[2] for v in test[4].values()))
    assert all(len(s) >= 3 for s in l4)
    for name, (_, _, skels, _) in train.items():
        assert not skels & l4, f"{name} has a level-4 plan"


def test_the_pair_filter_knows_every_level4_composition(built):
    from gondola_rt.data.long_horizon import level4_skeletons

    test, _ = built
    assert level4_skeletons() == set().union(*(v[2] for v in test[4].values()))


def test_training_placements_differ_from_test_placements():
    a = train_rng("pick_cube+0", 0).random(4)
    b = episode_rng("pick_cube+0", 0).random(4)
    assert not np.allclose(a, b)
    assert np.allclose(a, train_rng("pick_cube+0", 0).random(4))
