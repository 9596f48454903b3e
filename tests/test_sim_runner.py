"""The sim runner end to end: every level-1 task succeeds on a fixed seed with the oracle planner,
the Rust fusion and the geometric policy (gembench4 cameras, AC=1 and AC=5); failures inside an
episode are recorded, not raised; the aggregation and the table."""

from __future__ import annotations

import numpy as np
import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)
import gondola_rt._core  # noqa: F401  (a missing extra is a failure, not a skip)

from gondola_rt.loop import STAGES  # noqa: E402
from gondola_rt.record import load_episode  # noqa: E402
from gondola_rt.sim import runner  # noqa: E402
from gondola_rt.sim.runner import (  # noqa: E402
    EpisodeOutcome,
    EpisodeSpec,
    SimContext,
    episode_rng,
    format_table,
    plan_episodes,
    progress_line,
    run_episodes,
    summarize,
)
from gondola_rt.sim.tasks.base import Task  # noqa: E402

L1 = ("pick_cube+0", "push_button+0", "put_cube_in_bowl+0", "stack_blocks+0", "open_drawer+0", "slide_block+0")
SEED = 0


@pytest.fixture(scope="module")
def ctx():
    return SimContext("gembench4", fusion_threads=1)


@pytest.mark.parametrize("ac", [1, 5])
@pytest.mark.parametrize("task", L1)
def test_level1_succeeds_on_the_fixed_seed(ctx, task, ac):
    o = ctx.run(EpisodeSpec(task, SEED, ac))
    assert o.success, f"{task} seed {SEED} AC={ac}: {o.status}: {o.reason}\n{o.error or ''}"
    assert o.status == "success" and o.level == 1 and o.error is None
    assert 1 <= o.num_steps <= 25 and o.instruction
    assert set(o.stage_ms) == set(STAGES) and o.stage_ms["observe"] > 0 and o.stage_ms["execute"] > 0
    if ac == 5:  # one loop step per plan step (the plans have at most 3)
        assert o.num_steps <= 3 and o.failed_steps == 0


class _Broken(Task):
    name = "broken+0"
    level = 1
    instructions = ("do nothing",)

    def build(self, cell):
        raise RuntimeError("the scene cannot be built")

    def plan(self):
        return []

    def success(self, cell):
        return False


def test_an_exception_in_one_episode_is_a_recorded_failure(ctx, monkeypatch):
    import gondola_rt.sim.tasks as tasks

    real = tasks.all_tasks
    monkeypatch.setattr(tasks, "all_tasks", lambda: {**real(), "broken+0": _Broken})
    outs = [ctx.run(EpisodeSpec(n, 0, 1)) for n in ("broken+0", "nope+0", "push_button+0")]
    broken, unknown, fine = outs
    assert not broken.success and broken.status == "error"
    assert broken.reason == "RuntimeError: the scene cannot be built" and "build" in broken.error
    assert unknown.status == "error" and "unknown task 'nope+0'" in unknown.reason
    assert fine.success  # the run goes on
    assert "ERROR" in progress_line(1, 3, broken) and "the scene cannot be built" in progress_line(1, 3, broken)


def test_recording_and_two_worker_processes(tmp_path):
    specs = plan_episodes(["push_button+0"], 2, 10, [5])
    assert specs == [EpisodeSpec("push_button+0", 10, 5), EpisodeSpec("push_button+0", 11, 5)]
    seen = []
    outs = run_episodes(specs, "gembench4", jobs=2, record_root=str(tmp_path),
                        progress=lambda d, t, o: seen.append((d, t)))
    assert [o.seed for o in outs] == [10, 11] and sorted(seen) == [(1, 2), (2, 2)]
    for o in outs:
        assert o.success, o.reason
        ep = load_episode(o.record_dir)
        assert ep.complete and ep.end["status"] == "success" and len(ep.steps) == o.num_steps
        arrays = ep.steps[0].arrays()
        assert arrays["rgb"].shape[0] == 4 and (arrays["label_images"] == 2).any()
        assert arrays["key_poses"].shape[1] == 9


def _outcome(task, level, ok, ac=1, steps=4, status=None):
    return EpisodeOutcome(task, level, 0, ac, ok, status or ("success" if ok else "max_steps"), "",
                          num_steps=steps, stage_ms={s: 10.0 * steps for s in STAGES}, wall_s=2.0)


def test_summary_per_task_and_level():
    outs = [_outcome("a", 1, True), _outcome("a", 1, True), _outcome("b", 1, False, status="error"),
            _outcome("b", 1, True), _outcome("c", 2, False), _outcome("a", 1, False, ac=5, steps=2)]
    s = summarize(outs)
    assert set(s) == {"1", "5"}
    t = s["1"]["tasks"]
    assert t["a"]["success_rate"] == 1.0 and t["b"]["success_rate"] == 0.5 and t["b"]["errors"] == 1
    lv = s["1"]["levels"]
    assert lv["1"]["success_rate"] == pytest.approx(0.75) and lv["1"]["tasks"] == 2  # mean over tasks
    assert lv["2"]["success_rate"] == 0.0
    assert s["1"]["all"]["episodes"] == 5 and s["1"]["all"]["successes"] == 3
    assert s["1"]["all"]["step_ms"]["observe"] == pytest.approx(10.0)
    assert s["5"]["tasks"]["a"]["episodes"] == 1
    table = format_table(s)
    assert "level 1 (2 tasks)" in table and "3/5  60.0%" in table and "(1 errors)" in table
    for stage in STAGES:
        assert stage in table


def test_episode_rng_is_stable_and_per_task():
    a = episode_rng("pick_cube+0", 3).random(3)
    assert np.array_equal(a, episode_rng("pick_cube+0", 3).random(3))
    assert not np.array_equal(a, episode_rng("push_button+0", 3).random(3))
    assert not np.array_equal(a, episode_rng("pick_cube+0", 4).random(3))
    assert runner.STATUS_ERROR == "error"
