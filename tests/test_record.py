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


def _rrd(path):
    """(entity path, component) -> the values logged, read back from the .rrd."""
    import rerun as rr

    out = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" not in name or name.startswith("rerun."):
                continue  # row ids and timelines
            rows = batch.column(name).to_pylist()  # one list of instances per row
            out.setdefault((chunk.entity_path, name), []).extend(v for row in rows for v in (row or []))
    return out


def test_metadata_from_the_recorder_goes_into_the_begin_line(tmp_path):
    with EpisodeRecorder(tmp_path, meta={"task": "pick_cube+0", "seed": 3, "cell": "d435x3"}) as rec:
        rec.begin("pick up the red cube", action_chunk=5)
        rec.record_step({"index": 0}, obs=SimpleNamespace(**vars(obs()), camera_names=("front_left", "overhead")))
        rec.end(status="success")
    ep = load_episode(tmp_path)
    assert ep.meta["task"] == "pick_cube+0" and ep.meta["seed"] == 3 and ep.meta["cell"] == "d435x3"
    assert ep.meta["instruction"] == "pick up the red cube" and ep.title() == "pick_cube+0 seed 3 AC=5 cell d435x3"
    assert ep.steps[0].arrays()["camera_names"].tolist() == ["front_left", "overhead"]


def test_rerun_export_has_depth_masks_orientation_and_metadata(tmp_path):
    o = SimpleNamespace(**vars(obs()), camera_names=("front_left", "overhead"))
    obj = np.zeros((2, 4, 5), bool)
    obj[0, 1, 1] = True
    loc = np.zeros((2, 4, 5), bool)
    loc[1, 2, 3] = True
    plan = Plan("put", "red cube", "bowl", "Put the <p> red cube </p>[SEG] in the <p> bowl </p>[SEG].",
                object_masks=obj, location_masks=loc)
    kp = np.zeros((2, 9), np.float32)
    kp[:, :3] = [[0.4, 0.0, 0.3], [0.4, 0.1, 0.2]]
    kp[0, 3:7] = [0, 0, 0, 1]
    kp[1, 3:7] = [1, 0, 0, 0]  # 180 deg about x: the tool z points down
    kp[1, 8] = 1
    with EpisodeRecorder(tmp_path, meta={"task": "put_cube_in_bowl+0", "seed": 7, "cell": "d435x3"}) as rec:
        rec.begin("put the red cube in the bowl")
        rec.record_step({"index": 0, "object_phrase": "red cube", "location_phrase": "bowl"}, obs=o, plan=plan,
                        key_poses=kp)
        rec.end(status="success")
    got = _rrd(export_rerun(tmp_path))
    assert got[("/world/front_left/depth", "DepthImage:meter")] == [pytest.approx(1000.0)]  # depth_scale 0.001
    assert ("/world/overhead/depth", "DepthImage:buffer") in got
    for cam in ("front_left", "overhead"):
        for phrase in ("object", "location"):
            assert (f"/world/{cam}/mask/{phrase}", "SegmentationImage:buffer") in got
    assert got[("/world/key_poses/1", "Transform3D:quaternion")] == [pytest.approx([1, 0, 0, 0])]
    vectors = got[("/world/key_poses/approach", "Arrows3D:vectors")]
    assert np.allclose(vectors, [[0, 0, 0.08], [0, 0, -0.08]], atol=1e-6)
    context = str(got[("/world", "AnnotationContext:context")])
    assert "object: red cube" in context and "location: bowl" in context
    (doc,) = got[("/episode", "TextDocument:text")]
    for text in ("put_cube_in_bowl+0", "seed 7", "cell d435x3", "put the red cube in the bowl", "success"):
        assert text in doc


def test_a_line_that_does_not_fit_is_cut_off_again(tmp_path, monkeypatch):
    """A full disk in the middle of a JSON line: RecordSpaceError naming episode.jsonl, the half line
    and the step's arrays removed, the end line tried once without raising again; the steps before
    it load."""
    import errno
    import os

    from gondola_rt.record import RecordSpaceError

    rec = EpisodeRecorder(tmp_path / "ep")
    rec.begin("pick")
    rec.record_step({"index": 0}, key_poses=np.zeros((1, 9)))
    real = os.write

    def write(fd, data):
        if fd != rec._fd:
            return real(fd, data)
        real(fd, bytes(data[:10]))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", write)
    with pytest.raises(RecordSpaceError, match=r"episode\.jsonl: no space left to write the step line \(No space "
                       r"left on device\); the recording .* holds step 0 "):
        rec.record_step({"index": 1}, key_poses=np.ones((1, 9)))
    assert not (tmp_path / "ep" / "step_0001.npz").exists()  # its arrays went with the line
    rec.end(status="error")  # its failure is not raised: the caller handles the first one
    monkeypatch.undo()
    assert rec.closed
    ep = load_episode(tmp_path / "ep")
    assert [s.index for s in ep.steps] == [0] and not ep.truncated and not ep.complete
    assert (tmp_path / "ep" / "episode.jsonl").read_bytes().endswith(b"\n")
