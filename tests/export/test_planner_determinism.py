"""Every planner graph gives bit-identical outputs run after run, at 1, 2 and 4 threads: the image
graphs on fixed inputs, and the whole planning step (vision, llm prefill and decode, [SEG] states,
SAM2) through OnnxPlanner."""

from __future__ import annotations

import numpy as np
import pytest

from gondola_rt.bundle import load_bundle
from gondola_rt.interfaces import Observation
from gondola_rt.planner.onnx_planner import OnnxPlanner

RUNS = 10
H, W = 48, 64


def _obs(k: int) -> Observation:
    rgb = np.random.default_rng(11).integers(0, 256, (k, H, W, 3), dtype=np.uint8)
    return Observation(rgb=rgb, depth=np.zeros((k, H, W), np.float32), intrinsics=np.zeros((k, 4)),
                       world_from_camera=np.tile(np.eye(4), (k, 1, 1)), world_from_link=np.zeros((0, 4, 4)),
                       joints=np.zeros(6), gripper_width=0.0, timestamp=0.0)


def _float_feeds(sess, rng) -> dict[str, np.ndarray] | None:
    """Random inputs for a graph whose inputs are all float (dynamic dims set to 2); None otherwise."""
    feeds = {}
    for i in sess.get_inputs():
        if i.type != "tensor(float)":
            return None
        shape = [d if isinstance(d, int) and d > 0 else 2 for d in i.shape]
        feeds[i.name] = rng.standard_normal(shape).astype(np.float32)
    return feeds


@pytest.mark.parametrize("quant", ["int8", "int4"])
@pytest.mark.parametrize("threads", [1, 2, 4])
def test_each_float_input_graph_repeats_bit_for_bit(tiny_bundle, quant, threads):
    bundle = load_bundle(tiny_bundle("tiny-a", quant), num_threads=threads)
    checked = []
    for name in bundle.manifest.graphs:
        sess = bundle.session(name)
        feeds = _float_feeds(sess, np.random.default_rng(3))
        if feeds is None:
            continue  # the llm (int64 positions, KV cache): covered by the planning step below
        first = sess.run(None, feeds)
        for run in range(1, RUNS):
            for out, a, b in zip(sess.get_outputs(), first, sess.run(None, feeds)):
                assert np.array_equal(a, b), f"{name}.{out.name} at {threads} threads, run {run}"
        checked.append(name)
    assert {"vision", "sam2_encoder", "sam2_decoder"} <= set(checked), checked


@pytest.mark.parametrize("quant", ["int8", "int4"])
@pytest.mark.parametrize("threads", [1, 2, 4])
def test_the_planning_step_repeats_bit_for_bit(tiny_bundle, quant, threads):
    planner = OnnxPlanner(tiny_bundle("tiny-a", quant), max_new_tokens=12, num_threads=threads)
    obs = _obs(3)
    first = planner.generate("put the red cube in the blue bowl", [], obs)
    assert first.new_tokens >= 1
    for run in range(1, RUNS):
        again = planner.generate("put the red cube in the blue bowl", [], obs)
        assert again.token_ids == first.token_ids, f"run {run}"
        if first.seg_hidden is not None:
            assert np.array_equal(again.seg_hidden, first.seg_hidden), f"[SEG] hidden states, run {run}"
