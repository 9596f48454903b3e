import json
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from gondola_rt.interfaces import KeyPoses, Plan
from gondola_rt.record import EpisodeRecorder, export_rerun, load_episode


def obs(k=2, h=4, w=5):
    return SimpleNamespace(
        rgb=np.arange(k * h * w * 3, dtype=np.uint8).reshape(k, h, w, 3),
        depth=np.full((k, h, w), 700, np.uint16),
        intrinsics=np.tile([600.0, 600.0, 2.0, 1.5], (k, 1)),
        world_from_camera=np.tile(np.eye(4), (k, 1, 1)),
        world_from_link=np.tile(np.eye(4), (7, 1, 1)),
        joints=np.zeros(6),
        depth_scale=np.full(k, 0.001),
    )


def test_round_trip(tmp_path):
    o = obs()
    masks = np.zeros((2, 4, 5), bool)
    masks[0, 1, 1] = True
    plan = Plan("grasp", "red cube", None, "Grasp the <p> red cube </p>[SEG].", object_masks=masks, timings_ms={"llm": 12.5})
    cloud = {"xyz": np.ones((3, 3), np.float32), "label": np.array([0, 2, 2], np.uint8), "centroid": np.ones(3, np.float32)}
    kp = KeyPoses(np.zeros((4, 9), np.float32))
    with EpisodeRecorder(tmp_path / "ep") as rec:
        rec.begin("pick up the red cube", seed=3)
        rec.record_step({"index": 0, "executed": 1, "timings_ms": {"plan": 1.0}}, obs=o, plan=plan,
                        label_images=masks.astype(np.uint8) * 2, cloud=cloud, key_poses=kp,
                        executed_poses=np.zeros((1, 9)))
        rec.record_step({"index": 1, "failure": "grounding"})  # nothing but the info
        rec.end(status="success", num_steps=2)
        assert rec.closed
    ep = load_episode(tmp_path / "ep")
    assert ep.complete and not ep.truncated
    assert ep.begin["instruction"] == "pick up the red cube" and ep.begin["seed"] == 3
    assert [s.index for s in ep.steps] == [0, 1]
    s0 = ep.steps[0]
    assert s0.info["plan_text"] == plan.text and s0.info["planner_timings_ms"] == {"llm": 12.5}
    a = s0.arrays()
    assert np.array_equal(a["rgb"], o.rgb) and a["depth"].dtype == np.uint16
    assert np.array_equal(a["object_masks"], masks) and "location_masks" not in a
    assert a["cloud_label"].tolist() == [0, 2, 2] and a["key_poses"].shape == (4, 9)
    assert a["executed_poses"].shape == (1, 9) and a["intrinsics"].shape == (2, 4)
    assert ep.steps[1].path is None and ep.steps[1].arrays() == {}
    assert ep.end["status"] == "success"


def test_without_images(tmp_path):
    rec = EpisodeRecorder(tmp_path, save_images=False, compress=False)
    rec.begin("x")
    rec.record_step({"index": 0}, obs=obs())
    rec.end(status="max_steps")
    a = load_episode(tmp_path).steps[0].arrays()
    assert "rgb" not in a and "depth" not in a and "world_from_camera" in a


def test_every_line_is_on_disk_before_the_next_step(tmp_path):
    # No close, no end: what a killed process leaves behind.
    rec = EpisodeRecorder(tmp_path)
    rec.begin("x")
    rec.record_step({"index": 0}, key_poses=np.zeros((1, 9)))
    ep = load_episode(tmp_path)
    assert len(ep.steps) == 1 and ep.steps[0].arrays()["key_poses"].shape == (1, 9)
    assert not ep.complete
    assert not list(tmp_path.glob("*.tmp"))


def test_torn_last_line_is_skipped(tmp_path):
    rec = EpisodeRecorder(tmp_path)
    rec.begin("x")
    rec.record_step({"index": 0})
    rec.close()
    with open(tmp_path / "episode.jsonl", "a") as f:
        f.write('{"type": "step", "ind')  # the process died mid-write
    ep = load_episode(tmp_path)
    assert ep.truncated and len(ep.steps) == 1


def test_corrupt_middle_line_is_an_error(tmp_path):
    (tmp_path / "episode.jsonl").write_text('{"type": "begin"}\nnot json\n{"type": "end"}\n')
    with pytest.raises(ValueError, match="episode.jsonl:2: not JSON"):
        load_episode(tmp_path)


def test_refuses_to_mix_episodes(tmp_path):
    rec = EpisodeRecorder(tmp_path)
    rec.begin("x")
    rec.end(status="success")
    rec.end(status="again")  # idempotent once closed
    assert [json.loads(l)["type"] for l in (tmp_path / "episode.jsonl").read_text().splitlines()] == ["begin", "end"]
    with pytest.raises(FileExistsError, match="already holds an episode"):
        EpisodeRecorder(tmp_path)
    with pytest.raises(FileNotFoundError):
        load_episode(tmp_path / "nope")


def test_rerun_export_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    rec = EpisodeRecorder(tmp_path)
    rec.begin("x")
    rec.end(status="success")
    with pytest.raises(ImportError, match="pip install rerun-sdk"):
        export_rerun(tmp_path)


def test_rerun_export(tmp_path):
    o = obs()
    with EpisodeRecorder(tmp_path) as rec:
        rec.begin("x")
        rec.record_step({"index": 0, "failure": None}, obs=o, label_images=np.zeros((2, 4, 5), np.uint8),
                        cloud={"xyz": np.ones((3, 3), np.float32), "label": np.array([0, 2, 3], np.uint8),
                               "rgb": np.zeros((3, 3), np.uint8)},
                        key_poses=np.zeros((2, 9), np.float32))
        rec.end(status="success")
    out = export_rerun(tmp_path)
    assert out == tmp_path / "episode.rrd" and out.stat().st_size > 0
