"""Pseudo long-horizon tasks: two demonstrations of different tasks, one after the other.

As the paper builds them: random pairs of different training sequences, concatenated, with one
joint instruction. The paper asks an LLM for the joint instruction; by default it comes from a small
template grammar (`JOIN_TEMPLATES`, seeded choice), so the data side needs no model (a user's own
LLM endpoint can write them instead: `llm_join`):

    joint := A ", then " B | A " and then " B | "first " A ", then " B | A "; after that, " B
           | A ", and once that is done, " B | A ", followed by: " B

where A and B are the two episodes' own instructions (A without a final period, B's first letter
in lower case). Every keystep of A is a line with A's history; every keystep of B is a line
whose history is all of A's plan followed by B's history (the scene jumps from A's to B's, as in
the paper). A pair is two different tasks (not two variations of one), and a pair whose plan is
the composition of a level-4 task (`level4_skeletons`) is never drawn.
"""

from __future__ import annotations

import copy
from typing import Any, Iterable, Sequence

import numpy as np

from gondola_rt.errors import DatasetError
from gondola_rt.data.records import history_of, prompt_text

JOIN_TEMPLATES: tuple[str, ...] = (
    "{a}, then {b}",
    "{a} and then {b}",
    "first {a}, then {b}",
    "{a}; after that, {b}",
    "{a}, and once that is done, {b}",
    "{a}, followed by: {b}",
)


def joint_instruction(a: str, b: str, template: str) -> str:
    a = a.strip().rstrip(".").strip()
    b = b.strip().rstrip(".").strip()
    if not a or not b:
        raise DatasetError(f"joint_instruction needs two non-empty instructions, got {a!r} and {b!r}")
    b = b[0].lower() + b[1:]
    return template.format(a=a, b=b)


def _kind(phrase: str | None) -> str:
    from gondola_rt.sim.tasks.colors import COLORS

    return " ".join(w for w in (phrase or "").split() if w not in COLORS)


def skeleton_of(plan: Iterable[dict[str, Any]]) -> tuple[tuple[str, str, str], ...]:
    """(action, object kind, location kind) per plan step of plan dicts, colours dropped."""
    return tuple((p["action"], _kind(p.get("object_phrase")), _kind(p.get("location_phrase"))) for p in plan)


def level4_skeletons(seeds: Sequence[int] = (0, 1)) -> set[tuple[tuple[str, str, str], ...]]:
    """The plan skeletons of every level-4 variation, from scenes built in one DIRECT client."""
    from gondola_rt.cell import load_cell
    from gondola_rt.sim.runner import episode_rng
    from gondola_rt.sim.tasks import tasks_at_level
    from gondola_rt.sim.world import SimCell

    out = set()
    sim = SimCell(load_cell("gembench4"))
    try:
        for name, cls in tasks_at_level(4).items():
            for s in seeds:
                sim.reset()
                t = cls(episode_rng(name, s))
                t.build(sim)
                out.add(skeleton_of({"action": p.action, "object_phrase": p.object_phrase,
                                     "location_phrase": p.location_phrase} for p in t.plan()))
    finally:
        sim.close()
    return out


def make_pairs(episodes: Sequence[dict[str, Any]], count: int, seed: int,
               forbidden: set | None = None) -> list[tuple[int, int, int]]:
    """`count` (a, b, template index) over `episodes` (each with "task" and "plan"): a and b of
    different tasks, their joined skeleton not in `forbidden`, no ordered pair twice while
    others are left; seeded."""
    rng = np.random.default_rng([int(seed), 0x10_4E])
    tasks = [e["task"] for e in episodes]
    if len(set(tasks)) < 2:
        return []
    forbidden = forbidden or set()
    out: list[tuple[int, int, int]] = []
    seen: set[tuple[int, int]] = set()
    tries = 0
    while len(out) < count and tries < 50 * max(count, 1):
        tries += 1
        a, b = (int(v) for v in rng.choice(len(episodes), size=2, replace=False))
        if tasks[a] == tasks[b]:
            continue
        # the same ordered pair again only once every distinct pair is drawn
        if (a, b) in seen and len(seen) < _distinct_pairs(tasks):
            continue
        seen.add((a, b))
        if skeleton_of(list(episodes[a]["plan"]) + list(episodes[b]["plan"])) in forbidden:
            continue
        out.append((a, b, int(rng.integers(len(JOIN_TEMPLATES)))))
    return out


def _distinct_pairs(tasks: Sequence[str]) -> int:
    n = len(tasks)
    same = sum(c * (c - 1) for c in (tasks.count(t) for t in set(tasks)))
    return n * (n - 1) - same


def pair_lines(index: int, a: dict[str, Any], b: dict[str, Any], template: int,
               joint: str | None = None) -> list[dict[str, Any]]:
    """The lines of one pair; `a`/`b` are episodes with "meta" and their "planning" lines; `joint`:
    the joint instruction (a user's LLM, `llm_join`), else the pair's template."""
    if joint is None:
        joint = joint_instruction(a["meta"]["instruction"], b["meta"]["instruction"], JOIN_TEMPLATES[template])
    done_a = history_of(a["meta"]["plan"])
    lines = []
    for part, src, prefix in (("a", a, []), ("b", b, done_a)):
        for line in src["planning"]:
            history = prefix + list(line["history"])
            views = line["views"]
            out = copy.deepcopy(line)
            out.update({
                "id": f"long/{index:05d}/{part}/k{line['keystep']:02d}", "dataset": "long_horizon",
                "instruction": joint, "history": history, "pair": [a["meta"]["rel"], b["meta"]["rel"]],
                "part": part, "template": template,
                "conversations": [{"from": "human", "value": prompt_text(joint, history, len(views))},
                                  {"from": "gpt", "value": line["plan"]["text"]}],
            })
            lines.append(out)
    return lines
