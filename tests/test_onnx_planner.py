"""OnnxPlanner on the synthetic bundle (tests/synthetic_bundle.py): the scripted text comes back, the
[SEG] hidden states, SAM2 batching, best-IoU choice, resize and phrase roles match a numpy/torch
mirror of the graphs, the KV cache stays in ORT, and malformed output is a PlanParseError."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import synthetic_bundle as sb
from gondola_rt.bundle import BundleError
from gondola_rt.interfaces import Observation, Plan
from gondola_rt.loop.plan_text import PlanParseError
from gondola_rt.planner.onnx_planner import STAGES, OnnxPlanner
from gondola_rt.planner.preprocess import sam2_pixels, vision_pixels

INSTR = "put the red cube in the blue bowl"


def _obs(k=3, h=40, w=56, seed=0):
    rgb = np.random.default_rng(seed).integers(0, 256, (k, h, w, 3), dtype=np.uint8)
    return Observation(rgb=rgb, depth=np.zeros((k, h, w), np.float32), intrinsics=np.zeros((k, 4)),
                       world_from_camera=np.tile(np.eye(4), (k, 1, 1)), world_from_link=np.zeros((0, 4, 4)),
                       joints=np.zeros(6), gripper_width=0.0, timestamp=0.0,
                       camera_names=tuple(f"cam{i}" for i in range(k)))


@pytest.fixture
def synth(tmp_path):
    return sb.build(tmp_path / "b")


def _planner(s, **kw):
    return OnnxPlanner(s.root, num_threads=1, **kw)


def reference(s: sb.Synthetic, obs: Observation, history: str, gen: list[int]) -> dict:
    """The numpy/torch mirror: [SEG] hidden states, prompts and (P,K,H,W) masks with their logits."""
    d, w = s.dims, s.weights
    rgb = obs.rgb
    K, H, W = rgb.shape[:3]
    n = min(K, d.max_views)
    ids = np.asarray(s.prompt_ids(INSTR if history is None else INSTR, history, n))
    emb = w.table[ids].copy()
    feats = sb.np_vision(d, w, vision_pixels(rgb[:n], d.I, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]))
    emb[ids == s.special["<IMG_CONTEXT>"]] = feats.reshape(-1, d.H)
    seq = np.concatenate([emb, w.table[np.asarray(gen, np.int64)]])
    S = len(ids)
    seg_pos = [S + i for i, t in enumerate(gen[:-1]) if t == s.special["[SEG]"]]
    hidden = np.stack([sb.np_hidden(d, w, seq, t) for t in seg_pos]) if seg_pos else np.zeros((0, d.H), np.float32)
    prompts = hidden @ w.seg
    e, s0, s1 = sb.np_sam2_encoder(d, w, sam2_pixels(rgb, d.J, sb.SAM2_MEAN, sb.SAM2_STD))
    P = len(prompts)
    logits = np.zeros((P, K, H, W), np.float32)
    for p in range(P):
        low, iou = sb.np_sam2_decoder(d, e, s0, s1, np.repeat(prompts[p][None, None], K, axis=0))
        best = low[np.arange(K), iou.argmax(1)]
        up = F.interpolate(torch.from_numpy(best[:, None].astype(np.float32)), size=(d.J, d.J), mode="bilinear",
                           align_corners=False)  # Sa2VA: to the SAM2 image size first, then to the camera
        logits[p] = F.interpolate(up, size=(H, W), mode="bilinear", align_corners=False)[:, 0].numpy()
    return {"hidden": hidden, "logits": logits, "prompt_len": S}


def _assert_masks(got, ref_logits):
    sure = np.abs(ref_logits) > 1e-4  # pixels on the 0 level set may go either way in float32
    assert got.shape == ref_logits.shape and got.dtype == bool
    np.testing.assert_array_equal(got[sure], (ref_logits > 0)[sure])
    assert 0 < got.mean() < 1  # a non-trivial mask


def test_two_phrase_plan_end_to_end(synth):
    text = "Push forward the <p> red cube </p>[SEG] to <p> blue bowl </p>[SEG]."
    gen = synth.script(INSTR, "", 3, text)
    planner = _planner(synth)
    obs = _obs(3)
    plan = planner.plan(INSTR, [], obs)
    assert plan.text == text  # special tokens kept, the stop token dropped
    assert (plan.action, plan.object_phrase, plan.location_phrase) == ("push forward", "red cube", "blue bowl")
    st = planner.last_stats
    assert st.token_ids == gen and st.new_tokens == len(gen) and st.stopped
    ref = reference(synth, obs, "", gen)
    assert st.prompt_tokens == ref["prompt_len"]
    _assert_masks(plan.object_masks, ref["logits"][0])  # the first [SEG] is the object ...
    _assert_masks(plan.location_masks, ref["logits"][1])  # ... the second the location
    assert not np.array_equal(plan.object_masks, plan.location_masks)
    for k in STAGES:
        assert plan.timings_ms[k] > 0, k
    assert plan.timings_ms["new_tokens"] == len(gen) and plan.timings_ms["prompt_tokens"] == ref["prompt_len"]


def test_seg_hidden_states_match_the_mirror(synth):
    text = "Move the grasped object to <p> blue bowl </p>[SEG]."
    gen = synth.script(INSTR, "", 2, text)
    planner = _planner(synth)
    obs = _obs(2, seed=3)
    captured = {}
    run = planner.bundle.sessions["seg_proj"].run

    class Spy:
        def __getattr__(self, name):
            return getattr(planner.bundle.sessions["_real_seg"], name)

        def run(self, names, feeds):
            captured["hidden"] = feeds["hidden_states"].copy()
            return run(names, feeds)

    planner.bundle.sessions["_real_seg"] = planner.bundle.sessions["seg_proj"]
    planner.bundle.sessions["seg_proj"] = Spy()
    plan = planner.plan(INSTR, [], obs)
    ref = reference(synth, obs, "", gen)
    np.testing.assert_allclose(captured["hidden"], ref["hidden"], rtol=1e-5, atol=1e-5)
    assert plan.object_masks is None and plan.location_masks.shape == (2, 40, 56)
    _assert_masks(plan.location_masks, ref["logits"][0])


def test_history_goes_into_the_prompt(synth):
    hist = [Plan("grasp", "red cube", None, "Grasp the <p> red cube </p>[SEG].")]
    text = "Move the grasped object to <p> blue bowl </p>[SEG]."
    gen = synth.script(INSTR, "grasp the red cube", 3, text)
    plan = _planner(synth).plan(INSTR, hist, _obs(3))
    assert plan.text == text and plan.action == "move grasped object"
    # without the history the prompt is shorter: the script no longer lines up
    with pytest.raises(PlanParseError):
        _planner(synth).plan(INSTR, [], _obs(3))
    assert len(gen) > 3


def test_only_max_llm_views_reach_the_llm_every_view_gets_masks(tmp_path):
    s = sb.build(tmp_path / "b", dims=sb.Dims(max_views=2))
    s.script(INSTR, "", 2, "Grasp the <p> red cube </p>[SEG].")
    planner = _planner(s)
    obs = _obs(4, seed=5)
    plan = planner.plan(INSTR, [], obs)
    assert planner.last_stats.llm_views == 2
    assert plan.object_masks.shape == (4, 40, 56)
    ref = reference(s, obs, "", planner.last_stats.token_ids)
    _assert_masks(plan.object_masks, ref["logits"][0])


def test_plan_without_phrases_runs_no_sam2(synth):
    synth.script(INSTR, "", 3, "Release.")
    plan = _planner(synth).plan(INSTR, [], _obs(3))
    assert plan.action == "release" and plan.object_masks is None and plan.location_masks is None
    assert plan.timings_ms["sam2_encoder"] == 0 and plan.timings_ms["sam2_decoder"] == 0


class _RecordingBinding:
    def __init__(self, real, log):
        self.real, self.log = real, log

    def bind_cpu_input(self, name, arr):
        self.log.append(("cpu", name, tuple(arr.shape)))
        return self.real.bind_cpu_input(name, arr)

    def bind_ortvalue_input(self, name, v):
        self.log.append(("ort", name, tuple(v.shape()), v.data_ptr()))
        return self.real.bind_ortvalue_input(name, v)

    def bind_ortvalue_output(self, name, v):
        self.log.append(("ort out", name, tuple(v.shape()), v.data_ptr()))
        return self.real.bind_ortvalue_output(name, v)

    def __getattr__(self, name):
        return getattr(self.real, name)


class _RecordingSession:
    def __init__(self, real, log):
        self.real, self.log = real, log

    def io_binding(self):
        return _RecordingBinding(self.real.io_binding(), self.log)

    def run_with_iobinding(self, io):
        self.log.append(("run",))
        return self.real.run_with_iobinding(io.real)

    def __getattr__(self, name):
        return getattr(self.real, name)


def test_kv_cache_stays_in_ort_is_updated_in_place_and_the_prompt_is_fed_once(synth):
    gen = synth.script(INSTR, "", 3, "Grasp the <p> red cube </p>[SEG].")
    planner = _planner(synth)
    log: list = []
    planner.decoder.llm = _RecordingSession(planner.decoder.llm, log)
    plan = planner.plan(INSTR, [], _obs(3))
    runs = [i for i, e in enumerate(log) if e[0] == "run"]
    assert len(runs) == len(gen)  # prefill + one step per generated token but the last
    S, L, d = planner.last_stats.prompt_tokens, synth.dims.L, synth.dims
    capacity = S + planner.max_new_tokens
    buffers = None
    for n, (a, b) in enumerate(zip([-1] + runs, runs)):
        step = log[a + 1: b]
        assert ("cpu", "inputs_embeds", (1, S if n == 0 else 1, d.H)) in step  # the prompt once, then one token
        assert ("cpu", "position_ids", (1, S if n == 0 else 1)) in step
        assert ("cpu", "attention_mask", (1, S + n)) in step
        past = {e[1]: e[3] for e in step if e[0] == "ort"}
        present = {e[1].replace("present", "past_key_values"): e[3] for e in step if e[0] == "ort out"}
        shapes = {e[2] for e in step if e[0] in ("ort", "ort out")}
        # one [1,kv,capacity,hd] buffer per layer and kind, bound as both past and present, the same every step
        assert len(past) == 2 * L and past == present and shapes == {(1, d.kv, capacity, d.hd)}
        assert len(set(past.values())) == 2 * L
        buffers = buffers or past
        assert past == buffers
    # the hidden states read the cache: a stale or re-fed cache would change the [SEG] prompt's mask
    assert plan.object_masks is not None


def test_seg_generated_last_gets_no_hidden_state(synth):
    toks = synth.script(INSTR, "", 3, "Grasp the <p> red cube </p>[SEG]", stop=False, then=synth.special["<|im_end|>"])
    planner = _planner(synth, max_new_tokens=len(toks))
    with pytest.raises(PlanParseError, match=r"1 phrase\(s\) but 0 \[SEG\] hidden state\(s\).*generated last"):
        planner.plan(INSTR, [], _obs(3))
    assert not planner.last_stats.stopped and planner.last_stats.new_tokens == len(toks)
    # one more token: the [SEG] was fed back, so it has its hidden state
    plan = _planner(synth, max_new_tokens=len(toks) + 1).plan(INSTR, [], _obs(3))
    assert plan.object_phrase == "red cube" and plan.object_masks is not None


@pytest.mark.parametrize("text, match", [
    ("Grasp the red cube.", "needs an object phrase"),
    ("Jump over the <p> red cube </p>[SEG].", "unknown action"),
    ("Grasp the <p> red cube [SEG].", r"\[SEG\] inside an open phrase"),
    ("Grasp the <p> red cube </p>.", "is not followed by"),
    ("Release the <p> red cube </p>[SEG].", "trailing text"),
])
def test_malformed_text_is_a_plan_parse_error(synth, text, match):
    synth.script(INSTR, "", 3, text)
    with pytest.raises(PlanParseError, match=match):
        _planner(synth).plan(INSTR, [], _obs(3))


def test_max_new_tokens_without_a_stop(synth):
    synth.script(INSTR, "", 3, "Grasp the", stop=False, then=synth.encode("!")[0])
    planner = _planner(synth, max_new_tokens=7)
    with pytest.raises(PlanParseError):
        planner.plan(INSTR, [], _obs(3))
    assert planner.last_stats.new_tokens == 7 and not planner.last_stats.stopped
    assert planner.last_stats.text.startswith("Grasp the!")


def test_bad_observation_is_a_value_error(synth):
    planner = _planner(synth)
    obs = _obs(3)
    bad = Observation(**{**obs.__dict__, "rgb": obs.rgb.astype(np.float32)})
    with pytest.raises(ValueError, match=r"observation rgb has dtype float32, expected \(K,H,W,3\) uint8"):
        planner.plan(INSTR, [], bad)


def test_tokenizer_disagreeing_with_manifest_is_a_bundle_error(synth):
    synth.manifest["special_tokens"]["<p>"] = synth.special["</p>"]
    synth.write_manifest()
    with pytest.raises(BundleError, match=r"tokenizer.json: token '<p>' has id 4 in the tokenizer, 5 in manifest.json"):
        _planner(synth)


def test_provider_report(synth):
    rep = _planner(synth).provider_report()
    assert rep.sessions["llm"][0] == "CPUExecutionProvider" and rep.source in ("default", "GONDOLA_EP")


def test_max_new_tokens_must_be_positive(synth):
    with pytest.raises(ValueError, match="max_new_tokens"):
        _planner(synth, max_new_tokens=0)


# --- gondola-rt --sim --planner BUNDLE: option errors (the episode itself: tests/export/test_sim_onnx_planner.py)


def _cli_error(capsys, argv) -> tuple[int, str]:
    from gondola_rt.cli import main

    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def test_sim_planner_directory_without_manifest(capsys, tmp_path):
    code, err = _cli_error(capsys, ["--sim", "--planner", str(tmp_path), "--task", "pick_cube+0"])
    assert code == 2 and f"--planner {str(tmp_path)!r}: {tmp_path / 'manifest.json'}: missing" in err


def test_sim_planner_bad_manifest_field(capsys, synth):
    del synth.manifest["llm"]["head_dim"]
    synth.write_manifest()
    code, err = _cli_error(capsys, ["--sim", "--planner", str(synth.root), "--task", "pick_cube+0"])
    assert code == 2 and "manifest.json: llm.head_dim: missing" in err


def test_sim_planner_corrupt_graph_fails_before_any_episode(capsys, synth, tmp_path):
    p = synth.root / "vision.onnx"
    p.write_bytes(p.read_bytes()[:-1] + bytes([p.read_bytes()[-1] ^ 1]))
    code, err = _cli_error(capsys, ["--sim", "--planner", str(synth.root), "--task", "pick_cube+0", "--cell",
                                    "gembench4", "--out", str(tmp_path / "r.json")])
    assert code == 2 and "vision.onnx: sha256 mismatch" in err and "[1/1]" not in err


def test_planning_imports_no_torch_or_onnx(synth):
    import subprocess
    import sys

    synth.script(INSTR, "", 3, "Grasp the <p> red cube </p>[SEG].")
    code = f"""
import sys
import numpy as np
from gondola_rt.interfaces import Observation
from gondola_rt.planner.onnx_planner import OnnxPlanner
k, h, w = 3, 40, 56
rgb = np.random.default_rng(0).integers(0, 256, (k, h, w, 3), dtype=np.uint8)
obs = Observation(rgb=rgb, depth=np.zeros((k, h, w), np.float32), intrinsics=np.zeros((k, 4)),
                  world_from_camera=np.tile(np.eye(4), (k, 1, 1)), world_from_link=np.zeros((0, 4, 4)),
                  joints=np.zeros(6), gripper_width=0.0, timestamp=0.0)
plan = OnnxPlanner({str(synth.root)!r}, num_threads=1).plan({INSTR!r}, [], obs)
assert plan.object_masks.shape == (k, h, w)
bad = sorted(m for m in ("torch", "transformers", "onnx", "torchvision") if m in sys.modules)
assert not bad, bad
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]
