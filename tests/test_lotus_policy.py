"""The runtime's learned policy (`gondola_rt.policy.lotus.LotusPolicy`) on a tiny exported bundle:
input preparation, decoding against torch, determinism, the bundle checks and bad inputs."""

from __future__ import annotations

import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from gondola_rt.interfaces import KeyPoses
from gondola_rt.policy import GroundingError
from gondola_rt.policy.lotus import LotusPolicy, PolicyBundleError


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    import torch  # the bundle is written by the export side (fails, not skips, without torch)

    from export.lotus.export_policy import export_policy_into
    from export.lotus.tiny import write_policy_checkpoint, write_tiny_clip

    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("lotus")
    ckpt = write_policy_checkpoint(d / "ckpt", "tiny", seed=4)
    clip = write_tiny_clip(d / "clip", 32, seed=4)
    out = d / "bundle"
    export_policy_into(out, ckpt, config=d / "ckpt" / "config.yaml", clip=clip, quant="fp32", parity=False,
                       log=lambda m: None)
    return out, ckpt


def _cloud(n=1500, seed=0, labels=(0, 1, 2, 3), table=0.0):
    from export.lotus.clouds import tabletop

    c = tabletop(n, seed=seed, labels=labels, table_height=table)
    feat, centroid = c.features()
    return SimpleNamespace(xyz=c.xyz, label=c.label, features=feat, centroid=centroid,
                           rgb=np.zeros((n, 3), np.uint8))


def test_predict_matches_torch_and_is_well_formed(bundle):
    import torch

    from export.lotus.export_policy import load_policy
    from export.lotus.model import decode

    path, ckpt = bundle
    policy = LotusPolicy(path, num_threads=1, seed=7)
    cloud = _cloud(table=0.1)
    kp = policy.predict("grasp", cloud)
    assert isinstance(kp, KeyPoses) and kp.poses.shape == (5, 9) and kp.poses.dtype == np.float32
    assert ((kp.poses[:, 7:] >= 0) & (kp.poses[:, 7:] <= 1)).all()
    assert (kp.poses[:, 2] >= 0.1 + 0.005 - 1e-6).all()  # table read from the cloud's features
    np.testing.assert_allclose(np.linalg.norm(kp.poses[:, 3:7], axis=1), 1, atol=1e-5)
    # the same inputs through torch decode to the same decisions
    model = load_policy(ckpt, ckpt.parent / "config.yaml")
    from gondola_rt import _core

    inp = policy.prepare(cloud)
    orders = policy.last_decoded["orders"].tolist()
    idx = _core.ptv3_indices(np.ascontiguousarray(inp.feat[:, :3]), orders, list(policy.spec.patch_size), dense_conv=True)
    with torch.no_grad():
        out = model.forward_dict(torch.from_numpy(inp.feat), torch.from_numpy(inp.label),
                                 torch.from_numpy(policy.bundle.text["grasp"]), idx)
    ref = decode(out, inp.feat[:, :3], inp.centroid, inp.table_height, model.config)
    np.testing.assert_array_equal(ref["pos_index"], policy.last_decoded["pos_index"])
    np.testing.assert_array_equal(ref["euler_index"], policy.last_decoded["euler_index"])
    np.testing.assert_allclose(ref["poses"], kp.poses, atol=1e-5)
    assert set(policy.last_timings_ms) == {"prepare", "indices", "graph", "decode", "total"}


def test_floor_raises_only_the_poses_below_it_and_the_envelope_accepts_them(bundle):
    from gondola_rt.loop.safety import EnvelopeLimits, SafetyEnvelope

    path, _ = bundle
    cloud = _cloud(900, seed=0)
    free = LotusPolicy(path, seed=3).predict("push down", cloud).poses
    # a floor between the lowest and the highest predicted z, at a height float32 rounds below
    z = free[:, 2].astype(np.float64)
    floor = float(np.float32((z.min() + z.max()) / 2)) + 1e-9
    env = SafetyEnvelope(EnvelopeLimits((-5, -5, -5), (5, 5, 5), table_height=0.0, min_clearance=floor,
                                        tcp_speed=1, tcp_accel=1, max_step=10))
    assert env.floor == pytest.approx(floor)
    clamped = LotusPolicy(path, seed=3, floor=env.floor).predict("push down", cloud).poses
    low = z < floor
    assert low.any() and (~low).any(), z
    np.testing.assert_array_equal(clamped[~low], free[~low])  # untouched above the floor
    np.testing.assert_array_equal(clamped[low][:, [0, 1, 3, 4, 5, 6, 7, 8]], free[low][:, [0, 1, 3, 4, 5, 6, 7, 8]])
    assert (clamped[low, 2] >= floor).all() and (clamped[low, 2] - floor < 1e-6).all()
    for pose in clamped:
        assert env.check(pose[:7].astype(np.float64)).ok
    with pytest.raises(ValueError, match="floor: expected a finite height"):
        LotusPolicy(path, floor=float("nan"))


def test_reached_drops_the_leading_poses_the_arm_already_holds(bundle):
    path, _ = bundle
    cloud = _cloud(900, seed=0)
    orders = [0, 1, 2, 3, 0]
    p = LotusPolicy(path, orders=orders, reached=0.02)
    first = p.predict("push down", cloud).poses
    assert len(first) == 5  # nothing executed yet: nothing to compare with
    for held in range(3):  # the arm stands at pose `held` of that prediction
        p.reset()
        p.predict("push down", cloud)
        p.on_executed(held + 1, False)
        again = p.predict("push down", cloud).poses
        k = 5 - len(again)
        np.testing.assert_array_equal(again, first[k:])  # the same prediction, its head cut
        at = first[held]
        for pose in first[:k]:  # every dropped pose: where the arm is, same gripper, no stop
            assert np.linalg.norm(pose[:3] - at[:3]) <= 0.02 and (pose[7] >= 0.5) == (at[7] >= 0.5) and pose[8] < 0.5
        nxt = again[0]
        assert len(again) == 1 or np.linalg.norm(nxt[:3] - at[:3]) > 0.02 or (nxt[7] >= 0.5) != (at[7] >= 0.5) \
            or nxt[8] >= 0.5
    np.testing.assert_array_equal(LotusPolicy(path, orders=orders).predict("push down", cloud).poses, first)
    with pytest.raises(ValueError, match="reached: expected a positive distance"):
        LotusPolicy(path, reached=0.0)

    # the rule on hand-built poses: the arm holds [0.5, 0, 0.2], gripper open
    def pose(x, y, z, open_=1.0, stop=0.0):
        return [x, y, z, 0.0, 0.0, 0.0, 1.0, open_, stop]

    p._last_poses = np.array([pose(0.5, 0.0, 0.2)], np.float32)
    p.on_executed(1, False)
    far = pose(0.5, 0.0, 0.05)
    cases = {
        "two within 2 cm, then a move": ([pose(0.51, 0.0, 0.2), pose(0.5, 0.015, 0.2), far], 2),
        "already a move": ([far, pose(0.5, 0.0, 0.2)], 0),
        "same place, the gripper closes": ([pose(0.5, 0.0, 0.2, open_=0.0), far], 0),
        "same place, a stop": ([pose(0.5, 0.0, 0.2, stop=1.0), far], 0),
        "every pose where it is: the last is kept": ([pose(0.5, 0.0, 0.2)] * 5, 4),
    }
    for name, (poses, k) in cases.items():
        assert p._first_move(np.array(poses, np.float32)) == k, name


def test_seeded_orders_are_reproducible_and_vary(bundle):
    path, _ = bundle
    cloud = _cloud(800, seed=2)
    a, b = LotusPolicy(path, seed=1), LotusPolicy(path, seed=1)
    seq_a = [a.predict("push down", cloud).poses for _ in range(3)]
    orders_a = a.last_decoded["orders"]
    seq_b = [b.predict("push down", cloud).poses for _ in range(3)]
    for x, y in zip(seq_a, seq_b):
        np.testing.assert_array_equal(x, y)
    a.reset()
    np.testing.assert_array_equal(a.predict("push down", cloud).poses, seq_a[0])
    fixed = LotusPolicy(path, orders=[0, 0, 0, 0, 0])
    fixed.predict("grasp", cloud)
    assert fixed.last_decoded["orders"].tolist() == [0] * 5
    assert len(orders_a) == 5


def test_text_embeddings_pick_the_action(bundle):
    path, _ = bundle
    p = LotusPolicy(path, orders=[1, 2, 3, 0, 1])
    cloud = _cloud(600, seed=3)
    outs = {a: p.predict(a, cloud).poses for a in ("grasp", "rotate grasped object", "push forward")}
    assert not np.array_equal(outs["grasp"], outs["rotate grasped object"])
    assert len(p.bundle.text["move grasped object up"]) > len(p.bundle.text["grasp"])


def test_more_than_max_points_is_a_seeded_sample(bundle):
    path, _ = bundle
    p = LotusPolicy(path, seed=3)
    big = _cloud(5000, seed=4)
    inp = p.prepare(big)
    assert inp.sampled and inp.feat.shape == (4096, 4)
    np.testing.assert_allclose(inp.feat[:, :3].mean(0), 0, atol=1e-5)  # re-centred on the sample
    np.testing.assert_array_equal(inp.feat, p.prepare(big).feat)
    assert p.predict("grasp", big).poses.shape == (5, 9)


def test_bad_inputs(bundle):
    path, _ = bundle
    p = LotusPolicy(path)
    good = _cloud(300)
    empty = SimpleNamespace(xyz=np.zeros((0, 3), np.float32), label=np.zeros(0, np.uint8), features=None)
    with pytest.raises(GroundingError, match="empty"):
        p.predict("grasp", empty)
    nan = SimpleNamespace(xyz=good.xyz.copy(), label=good.label, features=None)
    nan.xyz[5, 1] = np.nan
    with pytest.raises(ValueError, match=r"cloud.xyz: non-finite .*point 5"):
        p.predict("grasp", nan)
    bad_label = SimpleNamespace(xyz=good.xyz, label=np.where(good.label == 0, 7, good.label), features=None)
    with pytest.raises(ValueError, match="0..3"):
        p.predict("grasp", bad_label)
    with pytest.raises(ValueError, match="unknown action 'fly'.*grasp"):
        p.predict("fly", good)
    with pytest.raises(ValueError, match="labels for"):
        p.predict("grasp", SimpleNamespace(xyz=good.xyz, label=good.label[:-1], features=None))
    # all points one label: an action that needs the object is a grounding failure (strict) ...
    obstacle = SimpleNamespace(xyz=good.xyz, label=np.zeros_like(good.label), features=None)
    with pytest.raises(GroundingError, match="object \\(label 2\\)"):
        p.predict("grasp", obstacle)
    with pytest.raises(GroundingError, match="target location"):
        p.predict("move grasped object", _cloud(300, labels=(0, 2)))
    # ... an action that needs none runs, and so does everything without strict grounding
    assert p.predict("rotate grasped object", obstacle).poses.shape == (5, 9)
    assert LotusPolicy(path, strict_grounding=False).predict("grasp", obstacle).poses.shape == (5, 9)
    # a single point and a cloud inside one voxel run (documented: depth 0, no pooling)
    one = SimpleNamespace(xyz=np.array([[0.1, 0.0, 0.05]], np.float32), label=np.array([2], np.uint8), features=None)
    assert p.predict("grasp", one).poses.shape == (5, 9)


def test_release_uses_the_last_executed_pose(bundle):
    path, _ = bundle
    p = LotusPolicy(path)
    cloud = _cloud(500)
    kp = p.predict("grasp", cloud)
    p.on_executed(2, completed=False)
    rel = p.predict("release", cloud).poses
    assert rel.shape == (1, 9)
    np.testing.assert_array_equal(rel[0, :7], kp.poses[1, :7])
    assert rel[0, 7] == 1 and rel[0, 8] == 1
    fresh = LotusPolicy(path)  # nothing executed: the geometric release from the gripper points
    assert fresh.predict("release", cloud).poses[0, 7] == 1


def test_bundle_is_checked_before_loading(bundle, tmp_path):
    path, _ = bundle
    broken = tmp_path / "b"
    shutil.copytree(path, broken)
    with open(broken / "policy_text_embeds.npy", "r+b") as f:
        f.seek(200)
        f.write(b"\x01\x02")
    with pytest.raises(PolicyBundleError, match="policy_text_embeds.npy: sha256"):
        LotusPolicy(broken)
    m = json.loads((path / "manifest.json").read_text())
    del m["policy"]
    (broken / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(PolicyBundleError, match="no policy in this bundle"):
        LotusPolicy(broken)
    with pytest.raises(PolicyBundleError, match="no manifest.json"):
        LotusPolicy(tmp_path)
    with pytest.raises(ValueError, match="orders"):
        LotusPolicy(path, orders=[0, 1])


def test_a_graph_with_the_former_dense_inputs_is_refused(bundle, tmp_path):
    import torch

    from export.bundle_writer import sha256_file
    from export.lotus.export_policy import load_policy
    from export.lotus.onnx_policy import export_onnx

    path, ckpt = bundle
    old = tmp_path / "old"
    shutil.copytree(path, old)
    model = load_policy(ckpt, ckpt.parent / "config.yaml")
    txt = np.random.default_rng(0).standard_normal((3, model.config.action.txt_ft_size)).astype(np.float32)
    torch.set_num_threads(1)
    export_onnx(model, old / "policy.onnx", txt, rule_books=False)  # the former inputs: dense conv{s} tables
    m = json.loads((old / "manifest.json").read_text())
    m["graphs"]["policy"]["sha256"] = sha256_file(old / "policy.onnx")
    (old / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(PolicyBundleError, match="export it again"):
        LotusPolicy(old)


def test_sim_option_and_one_episode(bundle, tmp_path):
    from gondola_rt.sim.runner import EpisodeSpec, run_episodes
    from gondola_rt.commands.sim import SimOptionError, _policy_option

    path, _ = bundle
    assert _policy_option("geometric") == "geometric"
    assert _policy_option(str(path)) == str(path)
    with pytest.raises(SimOptionError, match="no policy in this bundle"):
        (tmp_path / "manifest.json").write_text(json.dumps({"format": "gondola-bundle", "graphs": {}}))
        _policy_option(str(tmp_path))
    # the loop runs with it (random weights: the poses are the plumbing's, not a success)
    out = run_episodes([EpisodeSpec("pick_cube+0", 0, 1)], "d435x3", max_steps=2, policy=str(path))
    assert out[0].status != "error", out[0].reason
    assert out[0].num_steps >= 1 and out[0].stage_ms.get("policy", 0) > 0


def test_a_policy_that_does_not_fit_is_refused_before_its_session(bundle, monkeypatch):
    """The memory check (gondola_rt.bundle.memory) runs for the policy's graph too, before onnxruntime."""
    import onnxruntime as ort

    from gondola_rt.bundle import memory

    path, _ = bundle

    def refuse(*a, **k):
        raise AssertionError("a session was created")

    monkeypatch.setattr(ort, "InferenceSession", refuse)
    monkeypatch.setattr(memory, "available_memory", lambda: (64 << 20, "a test figure"))
    with pytest.raises(PolicyBundleError, match=r"graphs policy need about \d+ MiB to load .* more than the 64 MiB "
                       r"available \(a test figure\)"):
        LotusPolicy(path, num_threads=1)
