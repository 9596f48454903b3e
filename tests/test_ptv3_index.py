"""The Rust PTv3 index computation (`_core.ptv3_indices`) against the numpy reference, bit for bit,
plus the properties the graph relies on (docs/policy.md §2)."""

from __future__ import annotations

import numpy as np
import pytest

from gondola_rt import _core
from ptv3_index_reference import hilbert, ptv3_indices as reference, z_order

PATCH = [128] * 5


def tabletop(n: int, seed: int, dup_frac: float = 0.0) -> np.ndarray:
    """A table plane with a few boxes, centred like the policy's input; `dup_frac` of the points are
    near-copies of others (the same 1 cm cell after re-gridding)."""
    rng = np.random.default_rng(seed)
    xy = rng.random((n, 2)) * [0.8, 0.6]
    z = np.where(rng.random(n) < 0.6, 0.0, rng.random(n) * 0.2)
    x = np.c_[xy, z]
    k = int(dup_frac * n)
    if k:
        src = rng.integers(0, n, k)
        x[:k] = x[src] + rng.random((k, 3)) * 0.002
    x = x.astype(np.float32)
    return (x - x.mean(0)).astype(np.float32)


def compare(coord: np.ndarray, orders, patch=PATCH, **kw) -> dict:
    got = _core.ptv3_indices(coord, orders, patch, debug=True, **kw)
    want = reference(coord, list(orders), list(patch), **kw)
    assert set(got) == set(want)
    for key, w in want.items():
        g = got[key]
        if isinstance(w, int):
            assert g == w, key
            continue
        assert g.dtype == w.dtype, key  # int32 index tables, int64 grid and codes
        assert g.shape == w.shape, (key, g.shape, w.shape)
        np.testing.assert_array_equal(g, w, err_msg=key)
    return got


@pytest.mark.parametrize("n", [50, 129, 300, 1000, 4096])
def test_matches_reference_on_tabletops(n):
    rng = np.random.default_rng(n)
    for trial in range(2):
        orders = rng.integers(0, 4, 5).tolist()
        compare(tabletop(n, seed=n + trial, dup_frac=0.3 * trial), orders)


def test_matches_reference_with_many_duplicates_and_small_patches():
    x = tabletop(600, seed=5, dup_frac=0.6)
    got = compare(x, [2, 3, 0, 1, 2], patch=[16, 8, 4, 2, 1])
    assert got["vox_members"].shape[1] >= 3  # cells with 3+ points: the voxel-sum rows are exercised
    assert got["attn0"].shape == (-(-600 // 16), 16)


def test_tiny_configs_and_other_kernels():
    x = tabletop(200, seed=9, dup_frac=0.2)
    compare(x, [1, 0, 3], patch=[32, 32, 32])
    compare(x, [3, 2], patch=[64, 64], stem_kernel=3, kernel=5, grid_size=0.02)


@pytest.mark.parametrize(
    "coord",
    [
        np.zeros((1, 3), np.float32),  # one point
        np.full((7, 3), 0.25, np.float32),  # every point identical
        (np.random.default_rng(0).random((40, 3)) * 0.009).astype(np.float32),  # one voxel, depth 0
        np.c_[np.linspace(-0.5, 0.5, 300), np.zeros(300), np.zeros(300)].astype(np.float32),  # a line
        np.c_[np.random.default_rng(1).random((500, 2)), np.zeros(500)].astype(np.float32),  # a plane
        (np.random.default_rng(2).random((100, 3)) * 4.0).astype(np.float32),  # sparse, wide
    ],
    ids=["one-point", "identical", "one-voxel", "line", "plane", "sparse-wide"],
)
def test_degenerate_clouds(coord):
    got = compare(coord, [0, 1, 2, 3, 0])
    n = len(coord)
    assert got["attn_inv0"].shape == (n,)
    for s in range(1, 5):  # pooling never grows the cloud; depth 0 stops pooling
        assert got[f"unpool{s}"].shape[0] == got[f"attn_inv{s - 1}"].shape[0]
        assert got[f"attn_inv{s}"].shape[0] <= got[f"attn_inv{s - 1}"].shape[0]


def test_codes_against_brute_force_and_bijection():
    g = np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.int64)
    h = hilbert(g, 3)
    assert sorted(h.tolist()) == list(range(512))
    walk = g[np.argsort(h)]
    assert (np.abs(np.diff(walk, axis=0)).sum(1) == 1).all()  # a Hilbert curve: unit steps
    assert z_order(np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]]), 1).tolist() == [4, 2, 1]


def test_table_semantics():
    x = tabletop(800, seed=3, dup_frac=0.4)
    d = _core.ptv3_indices(x, [0, 2, 1, 3, 0], PATCH, debug=True)
    n = len(x)
    g0 = d["grid0"]
    v, m = d["vox_members"].shape
    conv = d["conv0"]
    assert conv.min() >= 0 and conv.max() <= n + v
    np.testing.assert_array_equal(conv[:, 13], np.arange(n))
    # upper taps name a point at exactly G + d
    d_up = np.array([1, 0, 0])
    hit = conv[:, 22] < n
    np.testing.assert_array_equal(g0[conv[hit, 22]], g0[hit] + d_up)
    # voxel members share their cell and are ascending
    mem = d["vox_members"]
    for row in mem[:50]:
        pts = row[row < n]
        assert (np.diff(pts) > 0).all() and (g0[pts] == g0[pts[0]]).all()
    # pooling: members of a cluster share the coarse cell; unpool inverts pool
    for s in range(1, 5):
        pool, unpool = d[f"pool{s}"], d[f"unpool{s}"]
        np.testing.assert_array_equal(unpool[pool], np.broadcast_to(np.arange(len(pool))[:, None], pool.shape))
        assert np.bincount(unpool).min() >= 1
    # rule books: the non-centre taps of each conv table, tap by tap, rebuild it exactly
    for s in range(5):
        table = d[f"conv{s}"]
        none = n + v if s == 0 else len(table)
        cin, cout, off = d[f"conv_in{s}"], d[f"conv_out{s}"], d[f"conv_off{s}"]
        assert off.shape == (28,) and off[0] == 0 and off[13] == off[14] and off[-1] == len(cin) == len(cout)
        tap = np.repeat(np.arange(27), np.diff(off))
        rebuilt = np.full_like(table, none)
        rebuilt[:, 13] = np.arange(len(table))
        rebuilt[cout, tap] = cin
        np.testing.assert_array_equal(rebuilt, table)
        assert (cin != none).all()
    # attention: every point appears in its own slot; padded slots repeat earlier points
    for s in range(5):
        attn, inv = d[f"attn{s}"], d[f"attn_inv{s}"]
        flat = attn.reshape(-1)
        np.testing.assert_array_equal(flat[inv], np.arange(len(inv)))
        assert attn.shape[1] == min(len(inv), 128)


def test_plain_call_returns_the_graph_inputs_only():
    x = tabletop(500, seed=6, dup_frac=0.2)
    plain = _core.ptv3_indices(x, [1, 2, 3, 0, 1], PATCH)
    dense = _core.ptv3_indices(x, [1, 2, 3, 0, 1], PATCH, dense_conv=True)
    graph = ["stem_nbr", "vox_members"] + [f"{k}{s}" for s in range(5) for k in
                                           ("conv_in", "conv_out", "conv_off", "attn", "attn_inv")
                                           + (("pool", "unpool") if s else ())]
    assert sorted(plain) == sorted(graph)
    assert all(v.dtype == np.int32 and v.flags.c_contiguous for v in plain.values())
    assert sorted(dense) == sorted(graph + [f"conv{s}" for s in range(5)])
    for k, v in plain.items():
        np.testing.assert_array_equal(dense[k], v)


def test_errors_are_clear():
    ok = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="at least one point"):
        _core.ptv3_indices(np.zeros((0, 3), np.float32), [0] * 5, PATCH)
    bad = ok.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"coord\[2, 1\]: must be finite"):
        _core.ptv3_indices(bad, [0] * 5, PATCH)
    with pytest.raises(ValueError, match="one order per stage"):
        _core.ptv3_indices(ok, [0] * 4, PATCH)
    with pytest.raises(ValueError, match=r"orders\[1\]"):
        _core.ptv3_indices(ok, [0, 4, 0, 0, 0], PATCH)
    with pytest.raises(ValueError, match="exceeds 16 bits"):
        _core.ptv3_indices(np.array([[0, 0, 0], [800, 0, 0]], np.float32), [0] * 5, PATCH)
    with pytest.raises(TypeError, match="coord"):
        _core.ptv3_indices(ok.astype(np.float64), [0] * 5, PATCH)
    with pytest.raises(ValueError, match="patch_size"):
        _core.ptv3_indices(ok, [0] * 5, [128, 0, 128, 128, 128])
    with pytest.raises(TypeError, match="orders"):
        _core.ptv3_indices(ok, "zzzzz", PATCH)
