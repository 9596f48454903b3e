"""The learned policy's input frame and view ensemble (`gondola_rt.policy.lotus`): the turn of the
`bearing` frame, turning poses back, merging views, and the policy's behaviour under a turn of the
whole scene about the base, on a tiny exported bundle."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from gondola_rt.policy.lotus import (LotusPolicy, PolicyBundleError, bearing_turn_deg, euler_xyz_to_quat,
                                     merge_views, quat_about_z, quat_mul, turn_feat, turn_poses_back)
from tests.test_lotus_policy import _cloud, bundle  # noqa: F401  (the module's tiny bundle fixture)


def _yaw_deg(q: np.ndarray) -> float:
    x, y, z, w = q
    return math.degrees(math.atan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z)))


def _turned(cloud, deg: float):
    """The whole scene turned by `deg` about the base's vertical axis (not the cloud's centroid)."""
    from types import SimpleNamespace

    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    xyz = cloud.xyz.astype(np.float64)
    out = xyz.copy()
    out[:, 0], out[:, 1] = c * xyz[:, 0] - s * xyz[:, 1], s * xyz[:, 0] + c * xyz[:, 1]
    return SimpleNamespace(xyz=out.astype(np.float32), label=cloud.label, features=cloud.features, rgb=cloud.rgb)


def _bearing_bundle(path, tmp_path):
    out = tmp_path / "bearing"
    shutil.copytree(path, out)
    m = json.loads((out / "manifest.json").read_text())
    m["policy"]["frame"] = "bearing"
    (out / "manifest.json").write_text(json.dumps(m))
    return out


def test_bearing_turn_uses_the_object_then_the_target_then_every_point():
    centroid = np.array([0.5, 0.1, 0.2])
    feat = np.zeros((4, 4), np.float32)
    feat[:, :3] = np.array([[0.1, 0.4, 0], [0.2, 0.2, 0], [-0.5, -0.1, 0], [0.0, -0.3, 0]]) - centroid
    label = np.array([0, 3, 2, 2])  # object points at (-0.5, -0.1) and (0, -0.3): mean (-0.25, -0.2)
    assert bearing_turn_deg(feat, label, centroid) == pytest.approx(-math.degrees(math.atan2(-0.2, -0.25)))
    label = np.array([0, 3, 0, 0])  # no object: the target at (0.2, 0.2)
    assert bearing_turn_deg(feat, label, centroid) == pytest.approx(-45.0)
    label = np.zeros(4, int)  # neither: every point, mean (-0.05, 0.05)
    assert bearing_turn_deg(feat, label, centroid) == pytest.approx(-135.0)


def test_turn_feat_and_turn_poses_back_are_inverse():
    rng = np.random.default_rng(0)
    feat = rng.normal(size=(50, 4)).astype(np.float32)
    turned = turn_feat(feat, 30.0)
    np.testing.assert_allclose(turned[:, 2:], feat[:, 2:])  # z and the height feature stay
    np.testing.assert_allclose(np.linalg.norm(turned[:, :2], axis=1), np.linalg.norm(feat[:, :2], axis=1), rtol=1e-5)
    np.testing.assert_allclose(turn_feat(turned, -30.0), feat, atol=1e-5)
    # a pose predicted in the turned frame: its point is the turned point, its yaw 30° more
    centroid = np.array([0.4, -0.2, 0.1])
    point = np.array([0.6, 0.1, 0.15])
    yaw = 12.0
    turned_point = turn_feat(np.r_[point - centroid, 0.0][None].astype(np.float32), 30.0)[0, :3] + centroid
    pose = np.r_[turned_point, euler_xyz_to_quat(np.array([180.0, 0.0, yaw + 30.0])), 1.0, 0.0][None].astype(np.float32)
    back = turn_poses_back(pose.copy(), centroid, 30.0)
    np.testing.assert_allclose(back[0, :3], point, atol=1e-5)
    want = euler_xyz_to_quat(np.array([180.0, 0.0, yaw]))
    assert abs(float(np.dot(back[0, 3:7], want))) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_array_equal(back[0, 7:], [1.0, 0.0])


def test_quat_about_z_composes_yaws():
    q = quat_mul(quat_about_z(20.0), quat_about_z(25.0))
    assert _yaw_deg(q) == pytest.approx(45.0)


def test_merge_views_medians_positions_and_leaves_out_a_flipped_rotation():
    def pose(x, yaw, opened, q_sign=1.0):
        return np.r_[x, 0.0, 0.2, q_sign * euler_xyz_to_quat(np.array([180.0, 0.0, yaw])), opened, 0.0]

    views = [np.array([pose(0.10, 10.0, 1.0)]), np.array([pose(0.12, 14.0, 1.0, -1.0)]),
             np.array([pose(0.50, 100.0, 0.0)])]  # the third: an outlier position and a 90° flip
    merged = merge_views([v.astype(np.float32) for v in views], reference=0)
    assert merged.shape == (1, 9) and merged.dtype == np.float32
    assert merged[0, 0] == pytest.approx(0.12)  # the median, not the mean 0.24
    # q and -q are one rotation; the 90° view is left out: the mean of 10° and 14°
    assert _yaw_deg(merged[0, 3:7]) % 180 == pytest.approx(12.0, abs=0.05)
    assert merged[0, 7] == pytest.approx(2 / 3)  # open probabilities are averaged over all views


def test_bearing_frame_policy_turns_with_the_scene(bundle, tmp_path):  # noqa: F811
    path, _ = bundle
    policy = LotusPolicy(_bearing_bundle(path, tmp_path), num_threads=1, orders=[0, 1, 2, 3, 0])
    assert policy.spec.frame == "bearing"
    cloud = _cloud(1200, seed=2)
    a = policy.predict("grasp", cloud).poses.copy()
    b = policy.predict("grasp", _turned(cloud, 35.0)).poses.copy()
    # the same network input, so the poses of the turned scene are the first poses turned
    turned_a = turn_poses_back(a.copy(), np.zeros(3), -35.0)
    np.testing.assert_allclose(b[:, :3], turned_a[:, :3], atol=2e-4)
    np.testing.assert_allclose(np.abs(np.sum(b[:, 3:7] * turned_a[:, 3:7], axis=1)), 1.0, atol=1e-4)
    np.testing.assert_allclose(b[:, 7:], a[:, 7:], atol=1e-5)
    # the base frame does not turn with the scene: the same bundle in its base frame sees another input
    base = LotusPolicy(path, num_threads=1, orders=[0, 1, 2, 3, 0])
    assert base.spec.frame == "base"
    pa = base.predict("grasp", cloud).poses
    pb = base.predict("grasp", _turned(cloud, 35.0)).poses
    assert not np.allclose(pb[:, :3], turn_poses_back(pa.copy(), np.zeros(3), -35.0)[:, :3], atol=2e-4)


def test_views_run_the_graph_once_each_and_merge(bundle):  # noqa: F811
    path, _ = bundle
    one = LotusPolicy(path, num_threads=1, orders=[0, 1, 2, 3, 0])
    three = LotusPolicy(path, num_threads=1, orders=[0, 1, 2, 3, 0], views=(-10.0, 0.0, 10.0))
    runs = []
    real = three.session.run
    three.session.run = lambda *a, **k: runs.append(1) or real(*a, **k)
    cloud = _cloud(1000, seed=5)
    p1 = one.predict("grasp", cloud).poses
    p3 = three.predict("grasp", cloud).poses
    assert len(runs) == 3
    views = three.last_decoded["view_poses"]
    assert views.shape == (3, *p3.shape)
    np.testing.assert_allclose(views[1], p1, atol=1e-6)  # the unturned view is the single run
    np.testing.assert_allclose(p3, merge_views(list(views), 1), atol=1e-6)
    with pytest.raises(ValueError, match="views"):
        LotusPolicy(path, views=())
    with pytest.raises(ValueError, match="views"):
        LotusPolicy(path, views=(0.0, float("nan")))


def test_an_unknown_frame_in_the_manifest_is_refused(bundle, tmp_path):  # noqa: F811
    path, _ = bundle
    bad = _bearing_bundle(path, tmp_path)
    m = json.loads((bad / "manifest.json").read_text())
    m["policy"]["frame"] = "camera"
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(PolicyBundleError, match="policy.frame: expected one of"):
        LotusPolicy(bad)


def test_the_manifest_views_are_the_default_and_an_argument_overrides_them(bundle, tmp_path):  # noqa: F811
    path, _ = bundle
    out = tmp_path / "views"
    shutil.copytree(path, out)
    m = json.loads((out / "manifest.json").read_text())
    m["policy"]["views"] = [-20, 0, 20]
    (out / "manifest.json").write_text(json.dumps(m))
    assert LotusPolicy(path).views == (0.0,)  # no field: the single unturned run
    assert LotusPolicy(out).views == (-20.0, 0.0, 20.0)
    assert LotusPolicy(out, views=[0]).views == (0.0,)
    for bad, why in (([], "none"), ([0, 400], "within ±180"), ([10, 10], "each turn once"), (["a"], "policy")):
        m["policy"]["views"] = bad
        (out / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(PolicyBundleError, match=why):
            LotusPolicy(out)


def test_export_stores_the_views(tmp_path):
    from export.lotus.export_policy import main
    from export.lotus.tiny import write_policy_checkpoint, write_tiny_clip

    ckpt = write_policy_checkpoint(tmp_path / "ckpt", "tiny", seed=1)
    clip = write_tiny_clip(tmp_path / "clip", 32, seed=1)
    common = ["--policy", str(ckpt), "--policy-config", str(tmp_path / "ckpt" / "config.yaml"), "--clip", str(clip),
              "--skip-parity"]
    assert main(common + ["--out", str(tmp_path / "b"), "--views=-10,0,10"]) == 0  # "=": the value starts with "-"
    assert json.loads((tmp_path / "b" / "manifest.json").read_text())["policy"]["views"] == [-10.0, 0.0, 10.0]
    assert LotusPolicy(tmp_path / "b").views == (-10.0, 0.0, 10.0)
    assert main(common + ["--out", str(tmp_path / "c"), "--views", "ten"]) == 2
    assert main(common + ["--out", str(tmp_path / "d"), "--views", "0,0"]) == 1
    assert not (tmp_path / "d" / "manifest.json").exists()
