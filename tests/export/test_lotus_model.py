"""The torch definition of the 3D-LOTUS++ motion planner (export/lotus): checkpoint layout, config,
the torch-side index computation against the Rust core, the sparse-conv tables against spconv's rule
book, and the decoding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from export.lotus import indices_torch as it
from export.lotus.clouds import tabletop
from export.lotus.config import ConfigError, LotusConfig, released
from export.lotus.export_policy import load_policy
from export.lotus.model import MotionPlannerPTV3CA, index_names, num_parameters
from export.lotus.ptv3 import SubMConv3d
from export.lotus.tiny import build_policy, preset_config, write_policy_checkpoint
from gondola_rt import _core
from export.lotus.model import decode
from gondola_rt.policy.lotus import euler_xyz_to_quat

torch.set_num_threads(1)


def test_released_state_dict_layout():
    m = MotionPlannerPTV3CA(released())
    sd = m.state_dict()
    assert len(sd) == 464 and num_parameters(m) == 68_683_189
    groups = {}
    for k in sd:
        g = ".".join(k.split(".")[:2]) if k.startswith("ptv3_model") else k.split(".")[0]
        groups[g] = groups.get(g, 0) + 1
    assert groups == {"ptv3_model.embedding": 6, "ptv3_model.enc": 228, "ptv3_model.dec": 216, "pc_label_embedding": 1,
                      "txt_fc": 2, "txt_attn_fc": 2, "act_proj_head": 9}
    shapes = {k: tuple(v.shape) for k, v in sd.items()}
    # spconv layout (out, kx, ky, kz, in); the label embedding widens the stem input to 4 + 64
    assert shapes["ptv3_model.embedding.stem.conv.weight"] == (64, 5, 5, 5, 68)
    assert shapes["ptv3_model.enc.enc4.block0.cpe.0.weight"] == (768, 3, 3, 3, 768)
    assert shapes["ptv3_model.enc.enc1.down.norm.0.running_var"] == (128,)
    assert shapes["ptv3_model.dec.dec0.up.proj_skip.1.weight"] == (128,)
    assert shapes["ptv3_model.dec.dec3.up.proj.0.weight"] == (512, 768)
    assert shapes["ptv3_model.enc.enc2.ca_block0.attn.kv.weight"] == (512, 256)
    assert shapes["ptv3_model.enc.enc0.block0.attn.q_norm.weight"] == (32,)
    assert shapes["act_proj_head.heatmap_mlp.0.weight"] == (128, 192)
    assert shapes["act_proj_head.heatmap_mlp.3.weight"] == (90, 128)
    assert shapes["act_proj_head.action_mlp.3.weight"] == (218, 128)
    assert shapes["act_proj_head.traj_embedding.weight"] == (5, 64)
    assert shapes["pc_label_embedding.weight"] == (4, 64)


def test_checkpoint_round_trip_is_strict(tmp_path):
    ckpt = write_policy_checkpoint(tmp_path, "tiny", seed=3)
    m = load_policy(ckpt, tmp_path / "config.yaml")
    ref = build_policy("tiny", seed=3)
    for k, v in ref.state_dict().items():
        assert torch.equal(m.state_dict()[k], v), k
    sd = torch.load(ckpt, weights_only=True)
    sd.pop("txt_attn_fc.bias")
    torch.save(sd, tmp_path / "broken.pt")
    with pytest.raises(RuntimeError, match="txt_attn_fc.bias"):
        load_policy(tmp_path / "broken.pt", tmp_path / "config.yaml")


def test_config_keys_and_rejections(tmp_path):
    cfg = LotusConfig.from_dict(released().to_dict())
    assert cfg == released()
    d = released().to_dict()
    d["MODEL"]["ptv3_config"]["pdnorm_bn"] = True
    with pytest.raises(ConfigError, match="pdnorm_bn"):
        LotusConfig.from_dict(d)
    d = released().to_dict()
    d["MODEL"]["ptv3_config"]["enc_depths"] = [2, 1, 1, 1, 1]
    with pytest.raises(ConfigError, match="depth 1"):
        LotusConfig.from_dict(d)
    d = released().to_dict()
    d["MODEL"]["ptv3_config"]["dec_patch_size"] = [64, 128, 128, 128]
    with pytest.raises(ConfigError, match="dec_patch_size"):
        LotusConfig.from_dict(d)


@pytest.mark.parametrize("n,jitter", [(60, 0.0), (800, 0.004), (3000, 0.004)])
def test_torch_indices_match_rust(n, jitter):
    """Everything equal; where stage 0 has cells with several points (argsort ties), the serialized
    order may differ only inside runs of equal codes."""
    cloud = tabletop(n, seed=n, jitter=jitter)
    feat, _ = cloud.features()
    coord = np.ascontiguousarray(feat[:, :3])
    orders = [2, 0, 3, 1, 2]
    rust = _core.ptv3_indices(coord, orders, [128] * 5, debug=True)
    mine = it.torch_indices(torch.from_numpy(coord), orders, [128] * 5)
    for k in index_names(5):
        if k in ("attn0", "attn_inv0"):
            continue
        np.testing.assert_array_equal(mine[k].numpy(), rust[k], err_msg=k)
    code = rust["codes0"][orders[0]]
    r_sorted = code[rust["attn_inv0"].argsort()]
    t_sorted = code[mine["attn_inv0"].numpy().argsort()]
    np.testing.assert_array_equal(r_sorted, t_sorted)  # the same code sequence: only tie order differs
    assert mine["attn0"].shape == rust["attn0"].shape


def test_orders_from_randperm_replay():
    torch.manual_seed(5)
    draws = [torch.randperm(4) for _ in range(5)]
    sigma = list(range(4))
    want = []
    for p in draws:  # the original permutes the code rows: row r of stage s is order sigma[r]
        sigma = [sigma[int(i)] for i in p]
        want.append(sigma[0])
    assert it.orders_from_randperm(draws) == want == it.draw_orders(5, 5)


def _spconv_reference(x: torch.Tensor, w: torch.Tensor, pairs) -> torch.Tensor:
    """spconv's CPU gather-gemm-scatter over the rule book: out[o] += x[i] @ W_k for each pair."""
    k3 = w.shape[1] * w.shape[2] * w.shape[3]
    wf = w.reshape(w.shape[0], k3, w.shape[4])
    out = torch.zeros(x.shape[0], w.shape[0], dtype=torch.float64)
    for t, (pin, pout) in enumerate(pairs):
        if len(pin):
            out.index_add_(0, torch.from_numpy(pout), x[torch.from_numpy(pin)].double() @ wf[:, t].double().t())
    return out


@pytest.mark.parametrize("k", [3, 5])
def test_conv_tables_reproduce_the_spconv_rule_book(k):
    cloud = tabletop(400, seed=7, jitter=0.005)
    feat, _ = cloud.features()
    coord = np.ascontiguousarray(feat[:, :3])
    idx = _core.ptv3_indices(coord, [0] * 5, [128] * 5, stem_kernel=k, debug=True)
    assert idx["vox_members"].shape[1] >= 2  # repeated cells present
    grid = idx["grid0"]
    conv = SubMConv3d(6, 5, k, bias=False).double()
    torch.manual_seed(0)
    torch.nn.init.normal_(conv.weight)
    x = torch.randn(len(coord), 6, dtype=torch.float64)
    got = conv(x, torch.from_numpy(idx["stem_nbr"]), torch.from_numpy(idx["vox_members"]))
    want = _spconv_reference(x, conv.weight.detach(), it.spconv_pairs(grid, k))
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    # and a plain centred conv would not: the repeated points are where they differ
    naive_table = idx["stem_nbr"].copy()
    n, v = len(coord), len(idx["vox_members"])
    lower = naive_table[:, : (k**3) // 2]
    assert ((lower >= n) & (lower < n + v)).any()


def test_euler_quaternion_convention():
    rng = np.random.default_rng(0)
    e = rng.integers(0, 72, (200, 3)) * 5 - 180.0
    q = euler_xyz_to_quat(e)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-12)

    def rot(axis, deg):
        a = np.deg2rad(deg)
        c, s = np.cos(a), np.sin(a)
        return {0: np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), 1: np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
                2: np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]

    for (ex, ey, ez), (x, y, z, w) in zip(e, q):
        want = rot(2, ez) @ rot(1, ey) @ rot(0, ex)  # extrinsic x, then y, then z
        got = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(got, want, atol=1e-12)
    # the sign is the Hamilton product qz*qy*qx itself (scipy's as_quat, not canonicalised)
    assert (q[:, 3] < 0).any()


def test_decode_takes_the_per_axis_argmax():
    cfg = preset_config("tiny")
    t, n, b = 5, 7, 2 * cfg.action.pos_bins
    pos = np.zeros((t, 3, n, b), np.float32)
    pos[:, 0, 3, 20] = 5  # x from point 3, bin 20 -> +5 cm
    pos[:, 1, 6, 0] = 5  # y from point 6, bin 0 -> -15 cm
    pos[:, 2, 1, 15] = 5  # z from point 1, no offset
    rot = np.zeros((t, 72, 3), np.float32)
    rot[:, 36, :] = 1  # 0 degrees
    coord = np.arange(21, dtype=np.float32).reshape(7, 3) / 100
    out = decode([pos, rot, np.zeros(t, np.float32), np.full(t, 10, np.float32)], coord, np.array([1.0, 2.0, 3.0]),
                 -5.0, cfg)
    np.testing.assert_allclose(out["poses"][0, :3], [0.09 + 0.05 + 1, 0.19 - 0.15 + 2, 0.05 + 3], atol=1e-6)
    np.testing.assert_allclose(out["poses"][:, 3:7], [[0, 0, 0, 1]] * 5, atol=1e-7)
    np.testing.assert_allclose(out["poses"][:, 7:], [[0.5, 1 / (1 + np.exp(-10))]] * 5, atol=1e-6)
    low = decode([pos, rot, np.zeros(t), np.zeros(t)], coord, np.zeros(3), 1.0, cfg)
    assert (low["poses"][:, 2] == np.float32(1.005)).all()  # z >= table + 5 mm


def test_label_folded_stem_is_the_same_function():
    model = build_policy("tiny", seed=2, scale=2.0)
    cloud = tabletop(900, seed=4)
    feat, _ = cloud.features()
    idx = _core.ptv3_indices(np.ascontiguousarray(feat[:, :3]), [1, 2, 3, 0, 1], list(model.config.ptv3.enc_patch_size),
                             dense_conv=True)
    txt = torch.randn(5, model.config.action.txt_ft_size)
    args = (torch.from_numpy(feat), torch.from_numpy(cloud.label.astype(np.int64)), txt, idx)
    with torch.no_grad():
        plain = model.forward_dict(*args)
        model.fold_label_stem = True
        folded = model.forward_dict(*args)
    for a, b in zip(plain, folded):
        assert (a - b).abs().max() <= 1e-5 * a.abs().max()


def test_rule_book_convs_are_the_same_function():
    """The graph's block convs (rule books, docs/policy.md §2.7) against the dense tables, in torch."""
    model = build_policy("tiny", seed=3, scale=2.0)
    cloud = tabletop(1200, seed=5)
    feat, _ = cloud.features()
    idx = _core.ptv3_indices(np.ascontiguousarray(feat[:, :3]), [2, 3, 0, 1, 2], list(model.config.ptv3.enc_patch_size),
                             dense_conv=True)
    assert idx["vox_members"].shape[1] >= 2  # repeated stage-0 cells: the voxel-sum rows are in the rule book
    txt = torch.randn(4, model.config.action.txt_ft_size)
    args = (torch.from_numpy(feat), torch.from_numpy(cloud.label.astype(np.int64)), txt, idx)
    with torch.no_grad():
        dense = model.forward_dict(*args)
        model.rule_books = True
        rules = model.forward_dict(*args)
    for a, b in zip(dense, rules):
        assert (a - b).abs().max() <= 1e-5 * a.abs().max()
    assert dense[0].abs().max() > 0.1


def test_decoder_conv_reads_the_skip_projection_only():
    """The original's decoder blocks run their sparse conv on a spconv tensor last refreshed before
    the unpooling sum (found by the reference check against the original): the conv input is
    proj_skip(skip), the residual path carries proj_skip(skip) + proj(x)[unpool]."""
    model = build_policy("tiny", seed=1)
    cloud = tabletop(300, seed=2)
    feat, _ = cloud.features()
    idx = _core.ptv3_indices(np.ascontiguousarray(feat[:, :3]), [0, 1, 2, 3, 0], list(model.config.ptv3.enc_patch_size),
                             dense_conv=True)
    seen = {}
    dec = model.ptv3_model.dec["dec1"]
    h1 = dec.up.proj_skip.register_forward_hook(lambda m, i, o: seen.update(skip=o))
    h2 = dec.up.register_forward_hook(lambda m, i, o: seen.update(total=o[0]))
    h3 = dec.block0.cpe[0].register_forward_hook(lambda m, i, o: seen.update(conv_in=i[0]))
    with torch.no_grad():
        model.forward_dict(torch.from_numpy(feat), torch.from_numpy(cloud.label.astype(np.int64)),
                           torch.randn(3, model.config.action.txt_ft_size), idx)
    for h in (h1, h2, h3):
        h.remove()
    assert torch.equal(seen["conv_in"], seen["skip"])
    assert not torch.allclose(seen["total"], seen["skip"])
