"""The 3D-LOTUS++ motion policy's training: the data pipeline (simulated episodes -> the runtime's
fusion and policy input -> replayed geometric targets), a few training steps that lower the losses,
a resumable run whose checkpoint exports and runs in the runtime, and the shipped bundle on a fused
cloud."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("pybullet")

from gondola_rt.cell import load_cell  # noqa: E402
from gondola_rt.data.build import BuildConfig, build  # noqa: E402
from gondola_rt.policy.lotus import NEEDS  # noqa: E402
from train.policy_data import ACTIONS, EpisodeReader, PolicyCache, build_cache, episode_dirs  # noqa: E402
from train.train_policy import (LearnedText, main, position_target, preset_config, quat_to_euler_xyz_deg,  # noqa: E402
                                step_sample)

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "lotus-nano"
VARIATIONS = ("put_cube_in_bowl+0", "push_button+0")  # grasp, move to a location, release; push down


def test_grounded_heatmap_keeps_the_object_candidates_and_falls_back_to_plain():
    cfg = preset_config("nano")
    nb = 2 * cfg.action.pos_bins
    # a wall of obstacle points at the target height, one handle point 5 mm below it, one far away
    coord = torch.tensor([[0.0, 0.0, 0.05]] * 8 + [[0.1, 0.0, 0.045], [0.3, 0.3, 0.4]])
    label = torch.tensor([0] * 8 + [2, 2])
    rel = torch.tensor([[0.1, 0.0, 0.05]])  # one step: x at the handle, z at the wall's height
    plain = position_target(coord, rel, nb, cfg, "plain").reshape(1, 3, 10, nb)
    grounded = position_target(coord, rel, nb, cfg, "grounded", label).reshape(1, 3, 10, nb)
    for t in (plain, grounded):
        torch.testing.assert_close(t.sum((-1, -2)), torch.ones(1, 3))
    assert float(plain[0, 2, :8].sum()) > 0.8  # the wall holds most of the plain target in z
    assert float(grounded[0, 2, :8].sum()) == 0 and float(grounded[0, 2, 8].sum()) == pytest.approx(1)
    # per axis: where no object or target candidate is within the bin (x = -0.2 m is 25 cm from
    # the nearest labelled point, past the 15 bins), grounded is plain; y and z stay grounded
    far = torch.tensor([[-0.2, 0.0, 0.05]])
    g, pl = position_target(coord, far, nb, cfg, "grounded", label), position_target(coord, far, nb, cfg, "plain")
    torch.testing.assert_close(g[:, 0], pl[:, 0])
    assert float(pl[0, 0].sum()) == pytest.approx(1) and not torch.equal(g[:, 2], pl[:, 2])
    with pytest.raises(ValueError, match="labels"):
        position_target(coord, rel, nb, cfg, "grounded")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("policy-data") / "data"
    build(BuildConfig(str(out), VARIATIONS, episodes=1, seed=3), progress=False)
    return out


@pytest.fixture(scope="module")
def cache(dataset, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("policy-cache") / "cache.npz"
    build_cache([dataset], path, progress=False, log=lambda s: None)
    return path


def test_cache_holds_the_runtime_input_and_the_replayed_primitives(cache):
    c = PolicyCache(cache)
    rep = c.report
    assert len(c) >= 5 and rep["episodes"] == 2 and rep["skipped_keysteps"] == 0, rep
    # the replayed geometric policy gives the pose the demonstration went to next
    assert rep["replay_agreement_m"]["n"] >= 3 and rep["replay_agreement_m"]["within_1cm"] == 1.0, rep
    for i in range(len(c)):
        feat, label, aid, pose, valid, centroid, table = c.sample(i)
        assert feat.shape[1] == 4 and 0 < len(feat) <= 4096
        assert np.abs(feat[:, :3].mean(0)).max() < 1e-3  # centred, as policy_features does
        assert set(np.unique(label)) <= {0, 1, 2, 3}
        for want in NEEDS.get(ACTIONS[aid], ()):  # the labels the action's masks painted survive fusion
            assert (label == want).any(), (ACTIONS[aid], np.unique(label))
        assert valid[0] and pose[valid].shape[1] == 9
        assert pose[valid][-1, 8] == 1.0  # the primitive's last pose stops the plan
    grasp = [i for i in range(len(c)) if ACTIONS[c.action_id[i]] == "grasp"]
    assert grasp and any(ACTIONS[a] == "move grasped object" for a in c.action_id)
    # push down goes above, presses and comes back above: at the keystep above the button the
    # targets are the press and the return (not nothing: the return is the same pose as the start)
    push = [i for i in range(len(c)) if ACTIONS[c.action_id[i]] == "push down"]
    assert sorted(int(c.valid[i].sum()) for i in push) == [2, 3], [c.pose[i][c.valid[i]] for i in push]
    later = next(i for i in push if c.valid[i].sum() == 2)
    assert c.pose[later][0, 2] < c.pose[later][1, 2] - 0.05  # the press is below the return
    # gripper down: Euler x = ±180, y = 0
    e = quat_to_euler_xyz_deg(c.pose[grasp[0]][:1, 3:7])
    assert abs(abs(e[0, 0]) - 180) < 1e-3 and abs(e[0, 1]) < 1e-3


def test_a_few_steps_lower_the_losses(cache):
    c = PolicyCache(cache)
    cfg = preset_config("tiny")
    from export.lotus.model import MotionPlannerPTV3CA

    torch.manual_seed(0)
    model = MotionPlannerPTV3CA(cfg).train()
    text = LearnedText(c.actions, 2, cfg.action.txt_ft_size, seed=0)
    opt = torch.optim.AdamW(list(model.parameters()) + list(text.parameters()), lr=3e-3)
    ids = list(range(min(3, len(c))))

    def total():
        rng = np.random.default_rng(0)
        with torch.no_grad():
            return {k: sum(float(step_sample(model, text, c, i, rng, 0.0, [0] * 5)[1][k]) for i in ids)
                    for k in ("loss", "rot", "open")}

    model.eval()
    first = total()
    model.train()
    for s in range(25):
        rng = np.random.default_rng(s)
        opt.zero_grad()
        for i in ids:
            step_sample(model, text, c, i, rng, 0.0)[1]["loss"].backward()
        opt.step()
    model.eval()
    last = total()
    assert last["loss"] < 0.8 * first["loss"], (first, last)
    assert last["rot"] < 0.5 * first["rot"], (first, last)


def test_run_resumes_exports_and_runs_in_the_runtime(cache, dataset, tmp_path):
    from export.lotus.export_policy import export_policy_into
    from gondola_rt.policy.lotus import LotusPolicy

    work = tmp_path / "run"
    common = ["--train", str(cache), "--val", str(cache), "--out", str(work), "--preset", "tiny", "--epochs", "2",
              "--accum", "2", "--text-tokens", "2", "--no-progress"]
    assert main(common + ["--max-steps", "2"]) == 0
    s1 = json.loads((work / "summary.json").read_text())
    assert s1["step"] == 2
    assert main(common + ["--resume"]) == 0
    s2 = json.loads((work / "summary.json").read_text())
    assert s2["step"] > s1["step"] and s2["epoch"] == 2
    log = [json.loads(x) for x in (work / "log.jsonl").read_text().splitlines()]
    assert sum("validation" in x for x in log) >= 2
    bundle = tmp_path / "bundle"
    exp = work / "export"
    export_policy_into(bundle, exp / "model.pt", config=exp / "config.yaml", text_table=exp / "policy_text.npz",
                       quant="fp32", parity=False, log=lambda s: None)  # parity: tests/export/
    policy = LotusPolicy(bundle, table_height=load_cell("gembench4").table_height)
    assert set(ACTIONS) <= set(policy.actions)
    cloud = _fused_cloud(dataset)
    poses = policy.predict("grasp", cloud).poses
    assert poses.shape == (5, 9) and np.isfinite(poses).all()
    lo, hi = cloud.xyz.min(0) - 0.16, cloud.xyz.max(0) + 0.16  # decoding: a point plus at most 15 bins of 1 cm
    assert ((poses[:, :3] >= lo) & (poses[:, :3] <= hi)).all()
    assert np.allclose(np.linalg.norm(poses[:, 3:7], axis=1), 1, atol=1e-5)


def test_bearing_frame_turns_inputs_and_targets_and_reaches_the_bundle(cache, tmp_path):
    from export.lotus.export_policy import export_policy_into
    from gondola_rt.policy.lotus import LotusPolicy, bearing_turn_deg, turn_feat
    from train.train_policy import augment

    c = PolicyCache(cache)
    feat, label, _, pose, _, centroid, _ = c.sample(0)
    turn = bearing_turn_deg(feat, label, centroid)
    assert abs(turn) > 1.0  # the cube is off the base's x axis
    f2, rel, euler = augment(feat, pose, centroid, 0.0, 5, np.random.default_rng(0), turn)
    np.testing.assert_allclose(f2, turn_feat(feat, turn), atol=1e-6)
    want = quat_to_euler_xyz_deg(pose[:, 3:7])[:, 2] + turn
    np.testing.assert_allclose((euler[:, 2] - want + 180) % 360 - 180, 0, atol=1e-6)
    r = np.linalg.norm(pose[:, :2] - centroid[:2], axis=1)
    np.testing.assert_allclose(np.linalg.norm(rel[:, :2], axis=1), r, atol=1e-6)  # turned, not moved
    # --frame bearing is stored in the config and the exported bundle, where the runtime reads it
    work = tmp_path / "run"
    assert main(["--train", str(cache), "--val", str(cache), "--out", str(work), "--preset", "tiny", "--epochs", "1",
                 "--accum", "2", "--text-tokens", "2", "--no-progress", "--max-steps", "1", "--frame", "bearing"]) == 0
    exp = work / "export"
    assert "frame: bearing" in (exp / "config.yaml").read_text()
    bundle = tmp_path / "bundle"
    export_policy_into(bundle, exp / "model.pt", config=exp / "config.yaml", text_table=exp / "policy_text.npz",
                       quant="fp32", parity=False, log=lambda s: None)
    assert LotusPolicy(bundle).spec.frame == "bearing"


def _fused_cloud(dataset: Path, keystep: int = 0):
    reader = EpisodeReader("gembench4")
    ep = episode_dirs(dataset, ["put_cube_in_bowl+0"])[0]  # keystep 0: grasp the cube
    meta = json.loads((ep / "meta.json").read_text())
    z = np.load(ep / "state.npz")
    line = next(json.loads(s) for s in (ep / "planning.jsonl").read_text().splitlines()
                if json.loads(s)["keystep"] == keystep)
    return reader.cloud(ep, meta, z, keystep, line)


@pytest.mark.skipif(not (SHIPPED / "manifest.json").is_file(), reason="models/lotus-nano is not in this checkout")
def test_shipped_bundle_on_a_fused_cloud(dataset):
    from gondola_rt.policy import GeometricPolicy
    from gondola_rt.policy.lotus import LotusPolicy

    cell = load_cell("gembench4")
    policy = LotusPolicy(SHIPPED, table_height=cell.table_height)
    cloud = _fused_cloud(dataset)
    poses = policy.predict("grasp", cloud).poses
    assert poses.shape == (5, 9) and np.isfinite(poses).all()
    lo, hi = np.asarray(cell.workspace.min), np.asarray(cell.workspace.max)
    assert ((poses[:, :3] >= lo) & (poses[:, :3] <= hi)).all(), (poses[:, :3], lo, hi)
    # the first pose goes to the cube: over it within 5 cm of the geometric policy's pre-grasp in xy
    # (not in z: this bundle sometimes goes straight to the grasp height, docs/policy_training.md)
    geo = GeometricPolicy(table_height=cell.table_height).predict("grasp", cloud).poses
    assert np.linalg.norm(poses[0, :2] - geo[0, :2]) < 0.05, (poses[0], geo[0])
