"""Pseudo long-horizon pairs: the template grammar, different tasks only, level-4 compositions
never drawn, seeded."""

from __future__ import annotations

import pytest

from gondola_rt.data.long_horizon import JOIN_TEMPLATES, joint_instruction, make_pairs, skeleton_of


def ep(task, steps):
    return {"task": task, "plan": [{"action": a, "object_phrase": o, "location_phrase": l} for a, o, l in steps]}


STACK = [("grasp", "red block", None), ("move grasped object", None, "blue block"), ("release", None, None)]
PRESS = [("push down", "red button", None)]
PICK = [("grasp", "red cube", None), ("move grasped object up", None, None)]


def test_joint_instruction_templates():
    assert joint_instruction("Pick up the red cube.", "Press the blue button", JOIN_TEMPLATES[0]) == \
        "Pick up the red cube, then press the blue button"
    for t in JOIN_TEMPLATES:
        s = joint_instruction("lift the cube", "open the drawer", t)
        assert "lift the cube" in s and "open the drawer" in s
    with pytest.raises(ValueError, match="non-empty"):
        joint_instruction("", "x", JOIN_TEMPLATES[0])


def test_pairs_are_different_tasks_and_never_forbidden():
    eps = [ep("stack_blocks", STACK), ep("stack_blocks", STACK), ep("push_button", PRESS), ep("pick_cube", PICK)]
    forbidden = {skeleton_of(ep("x", PRESS + PICK)["plan"])}
    pairs = make_pairs(eps, 40, seed=0, forbidden=forbidden)
    assert len(pairs) == 40
    for a, b, t in pairs:
        assert eps[a]["task"] != eps[b]["task"]
        assert (eps[a]["task"], eps[b]["task"]) != ("push_button", "pick_cube")
        assert 0 <= t < len(JOIN_TEMPLATES)
    # every allowed ordered pair is drawn before any repeats: 12 ordered pairs, 2 same-task, 1 forbidden
    assert len(set((a, b) for a, b, _ in pairs[:9])) == 9
    assert pairs == make_pairs(eps, 40, seed=0, forbidden=forbidden)
    assert pairs != make_pairs(eps, 40, seed=1, forbidden=forbidden)
    assert make_pairs(eps[:2], 5, seed=0) == []  # one task only: no pair


def test_colours_do_not_change_a_skeleton():
    a = skeleton_of(ep("x", STACK)["plan"])
    b = skeleton_of(ep("x", [("grasp", "lime block", None), ("move grasped object", None, "navy block"),
                             ("release", None, None)])["plan"])
    assert a == b == (("grasp", "block", ""), ("move grasped object", "", "block"), ("release", "", ""))
