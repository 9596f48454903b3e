"""The Rust core through its Python entry points under hypothesis: every argument is the valid
value, or that value with NaN/inf/huge/negative entries, another dtype, a non-contiguous view, an
empty or random shape, or a non-array; the contract is a typed error (a gondola_rt.errors class,
TypeError or ValueError) or a result of the documented shapes, never a crash, a panic across the
FFI (pyo3's PanicException is a BaseException, so it fails the test) or a hang (faulthandler
ends the process after HANG_S with every thread's stack).

GONDOLA_FUZZ_EXAMPLES sets the examples per entry point (default 300). The examples draw through
`Draws`: from hypothesis (derandomized) in the suite, or with GONDOLA_FUZZ_BACKEND=random from a
`random.Random` seeded with the example's index, which makes the same kinds of input ~50x faster
and carries the long runs of 10^6 examples per entry point (no shrinking there: a failure names
its example index, and `GONDOLA_FUZZ_FIRST=i GONDOLA_FUZZ_EXAMPLES=1` replays it).
GONDOLA_FUZZ_OP_EXAMPLES caps the MatMulQ4 test, which builds an onnxruntime session per example.
The counts of each run go to results/reliability/ for docs/reliability.md."""

from __future__ import annotations

import faulthandler
import math
import os
import random
from collections import Counter
from typing import Any, Callable

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gondola_rt import _core
from reliability_record import record

EXAMPLES = int(os.environ.get("GONDOLA_FUZZ_EXAMPLES", "300"))
OP_EXAMPLES = min(EXAMPLES, int(os.environ.get("GONDOLA_FUZZ_OP_EXAMPLES", str(EXAMPLES))))
BACKEND = os.environ.get("GONDOLA_FUZZ_BACKEND", "hypothesis")
FIRST = int(os.environ.get("GONDOLA_FUZZ_FIRST", "0"))
HANG_S = 120
CONTRACT = (TypeError, ValueError)  # gondola_rt.errors' input classes are ValueErrors
SETTINGS = settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck))

K, H, W = 2, 4, 5
DTYPES = [np.uint8, np.uint16, np.int32, np.int64, np.float32, np.float64, np.bool_]
SPECIAL = [np.nan, np.inf, -np.inf, 1e30, -1e30, -1.0, 0.0, 1e-30, 2.0 ** 40]


class Draws:
    """The choices an example makes. Two sources: hypothesis's `data` (shrinks, the suite's runs)
    and a seeded `random.Random` (fast, the long runs); both draw the same kinds of values."""

    def integer(self, lo: int, hi: int, label: str | None = None) -> int:
        raise NotImplementedError

    def pick(self, seq: list, label: str | None = None) -> Any:
        raise NotImplementedError

    def boolean(self, label: str | None = None) -> bool:
        raise NotImplementedError

    def integers(self, lo: int, hi: int, min_size: int, max_size: int) -> list[int]:
        raise NotImplementedError

    def any_float(self) -> float:
        """Any float: NaN, infinities, subnormals, huge and ordinary values."""
        raise NotImplementedError


class HypothesisDraws(Draws):
    def __init__(self, data) -> None:
        self.data = data

    def integer(self, lo, hi, label=None):
        return self.data.draw(st.integers(lo, hi), label=label)

    def pick(self, seq, label=None):
        return self.data.draw(st.sampled_from(seq), label=label)

    def boolean(self, label=None):
        return self.data.draw(st.booleans(), label=label)

    def integers(self, lo, hi, min_size, max_size):
        return self.data.draw(st.lists(st.integers(lo, hi), min_size=min_size, max_size=max_size))

    def any_float(self):
        return self.data.draw(st.floats(allow_nan=True, allow_infinity=True))


FLOAT_EDGES = [math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308,
               1.7976931348623157e308, -1.7976931348623157e308, 1.0, -1.0]


class RandomDraws(Draws):
    def __init__(self, seed: int) -> None:
        self.r = random.Random(seed)

    def integer(self, lo, hi, label=None):
        return self.r.randint(lo, hi)

    def pick(self, seq, label=None):
        return seq[self.r.randrange(len(seq))]

    def boolean(self, label=None):
        return self.r.random() < 0.5

    def integers(self, lo, hi, min_size, max_size):
        return [self.r.randint(lo, hi) for _ in range(self.r.randint(min_size, max_size))]

    def any_float(self):
        u = self.r.random()
        if u < 0.25:
            return self.pick(FLOAT_EDGES)
        if u < 0.5:
            return self.r.uniform(-10.0, 10.0)
        return self.pick([1.0, -1.0]) * 10.0 ** self.r.uniform(-300.0, 300.0)


def fuzz(example: Callable[[Draws], None], examples: int = EXAMPLES) -> None:
    """Run `example` `examples` times on the chosen backend."""
    if BACKEND == "random":
        for i in range(FIRST, FIRST + examples):
            try:
                example(RandomDraws(i))
            except BaseException as e:
                e.add_note(f"fuzz example {i} (GONDOLA_FUZZ_BACKEND=random GONDOLA_FUZZ_FIRST={i} "
                           "GONDOLA_FUZZ_EXAMPLES=1 replays it)")
                raise
        return
    if BACKEND != "hypothesis":
        raise ValueError(f"GONDOLA_FUZZ_BACKEND={BACKEND!r}: expected 'hypothesis' or 'random'")

    @settings(SETTINGS, max_examples=examples)
    @given(st.data())
    def run(data):
        example(HypothesisDraws(data))
    run()


def _with_specials(data, a: np.ndarray) -> np.ndarray:
    out = np.array(a, copy=True)
    if out.size == 0:
        return out
    n = data.integer(1, max(1, out.size))
    idx = data.integers(0, out.size - 1, n, n)
    v = data.pick(SPECIAL)
    flat = out.reshape(-1)
    if np.issubdtype(out.dtype, np.floating):
        flat[idx] = v
    elif np.issubdtype(out.dtype, np.integer):
        info = np.iinfo(out.dtype)
        flat[idx] = data.pick([info.max, info.min, 0])
    return out


_LEVEL = [1]  # per example: 0 all valid, 3 nearly every argument hostile


def set_level(data) -> None:
    _LEVEL[0] = data.pick([0, 1, 1, 2, 3], label="level")


def _keep(data, name: str) -> bool:
    return data.integer(0, 9, label=f"{name} keep") >= 3 * _LEVEL[0]


def hostile(data, valid: np.ndarray, name: str) -> Any:
    """The valid array, or one of the ways a caller can get it wrong."""
    if _keep(data, name):
        return valid
    how = data.pick(["valid", "valid", "specials", "specials", "dtype", "strided", "transposed",
                     "empty", "shape", "not an array"], label=f"{name} how")
    if how == "valid":
        return valid
    if how == "specials":
        return _with_specials(data, valid)
    if how == "dtype":
        dt = data.pick(DTYPES)
        with np.errstate(all="ignore"):
            return _with_specials(data, valid).astype(dt) if data.boolean() else valid.astype(dt)
    if how == "strided":  # the same values through a stride-2 view
        if valid.ndim == 0:
            return valid
        big = np.repeat(_with_specials(data, valid) if data.boolean() else valid, 2, axis=-1)
        return big[..., ::2]
    if how == "transposed":
        return np.ascontiguousarray(valid.T).T if valid.ndim > 1 else valid[::-1]
    if how == "empty":
        return np.zeros((0,) + valid.shape[1:], valid.dtype) if valid.ndim else np.zeros(0, valid.dtype)
    if how == "shape":
        shape = tuple(data.integers(0, 6, 0, 4))
        return np.zeros(shape, data.pick(DTYPES))
    return data.pick([None, 3, 1.5, "depth", [[1, 2], [3]], object()])


def hostile_float(data, valid: float, name: str) -> Any:
    if _keep(data, name):
        return valid
    way = data.integer(0, 3, label=name)
    if way == 0:
        return valid
    if way == 1:
        return data.any_float()
    return data.pick([0.0, -valid, 1e-300, 1e300, 2.0 ** 63] if way == 2 else [None, "x", (1.0,)])


def hostile_int(data, valid: int, name: str) -> Any:
    if _keep(data, name):
        return valid
    way = data.integer(0, 3, label=name)
    if way == 0:
        return valid
    if way == 1:
        return data.integer(-(2 ** 70), 2 ** 70)
    return data.integer(-3, 10) if way == 2 else data.pick([None, 1.5, "3"])


def hostile_triple(data, valid: tuple, name: str) -> Any:
    if _keep(data, name):
        return valid
    way = data.integer(0, 2, label=name)
    if way == 0:
        return valid
    if way == 1:
        return (data.any_float(), data.any_float(), data.any_float())
    return data.pick([(), (1.0, 2.0), None, "abc"])


class Outcomes:
    def __init__(self):
        self.c: Counter = Counter()

    def call(self, fn: Callable[[], Any], check: Callable[[Any], None] | None = None,
             typed: tuple[type[BaseException], ...] = CONTRACT) -> None:
        faulthandler.dump_traceback_later(HANG_S, exit=True)
        try:
            out = fn()
        except typed as e:
            self.c[type(e).__name__] += 1
            return
        finally:
            faulthandler.cancel_dump_traceback_later()
        if check is not None:
            check(out)
        self.c["result"] += 1


def _finish(row: str, entry: str, oc: Outcomes, tried: str, examples: int = EXAMPLES) -> None:
    n = sum(oc.c.values())
    record(row, tried=f"{entry}: {tried}", cases=n, outcome=", ".join(f"{k} {v}" for k, v in sorted(oc.c.items())),
           failures=0, examples_setting=examples, backend=BACKEND)


# ----------------------------------------------------------------------------------------------

def _view():
    return dict(depth=np.full((K, H, W), 800, np.uint16), intrinsics=np.array([[5.0, 5.0, 2.0, 1.5]] * K),
                world_from_camera=np.stack([np.eye(4)] * K), labels=np.zeros((K, H, W), np.uint8),
                rgb=np.zeros((K, H, W, 3), np.uint8), depth_scale=np.full(K, 0.001))


def _robot():
    return dict(kind=np.array([0, 1], np.uint8), link_from_shape=np.stack([np.eye(4)] * 2),
                size=np.array([[0.05, 0.1, 0.0], [0.02, 0.03, 0.04]]), gripper=np.array([False, True]),
                padding=np.array([0.01, 0.01]), scale=np.array([1.0, 1.0]))


def _check_cloud(out):
    xyz, rgb, lab = out
    assert xyz.ndim == 2 and xyz.shape[1] == 3 and rgb.shape == (len(xyz), 3) and lab.shape == (len(xyz),)


def test_fuzz_backproject():
    oc = Outcomes()

    def example(data: Draws) -> None:
        set_level(data)
        args = {k: hostile(data, v, k) for k, v in _view().items()}
        for k in ("labels", "rgb", "depth_scale"):
            if data.boolean(label=f"omit {k}"):
                args[k] = None
        if data.boolean():
            args["depth"] = hostile(data, np.full((K, H, W), 0.8, np.float32), "depth f32")
            args["depth_scale"] = None
        oc.call(lambda: _core.backproject(**args, num_threads=1), _check_cloud)
    fuzz(example)
    _finish("fuzz_backproject", "backproject", oc, "depth (uint16/float32), intrinsics, poses, labels, rgb, "
            "depth_scale each valid or hostile")


CLOUD_STEPS = ("crop", "voxel", "dbscan", "sample", "features")


def test_fuzz_crop_voxel_dbscan_features():
    oc = Outcomes()

    def example(data: Draws) -> None:
        set_level(data)
        n = data.integer(0, 40)
        xyz = np.random.default_rng(n).uniform(-1, 1, (n, 3)).astype(np.float32)
        rgb, lab = np.zeros((n, 3), np.uint8), np.full(n, 2, np.uint8)
        x = hostile(data, xyz, "xyz")
        if which == "crop":
            oc.call(lambda: _core.crop_mask(x, hostile_triple(data, (-1.0, -1.0, -1.0), "min"),
                                            hostile_triple(data, (1.0, 1.0, 1.0), "max"),
                                            hostile_float(data, 0.0, "table")))
        elif which == "voxel":
            oc.call(lambda: _core.voxel_downsample(x, hostile(data, rgb, "rgb"), hostile(data, lab, "label"),
                                                   hostile_float(data, 0.05, "voxel_size"),
                                                   hostile_triple(data, (-1.0, -1.0, -1.0), "origin")), _check_cloud)
        elif which == "dbscan":
            oc.call(lambda: _core.dbscan_clean(x, hostile(data, lab, "label"), hostile_float(data, 0.2, "eps"),
                                               hostile_int(data, 3, "min_points"), hostile_float(data, 0.3, "keep")))
        elif which == "sample":
            oc.call(lambda: _core.sample_indices(hostile_int(data, n, "n"), hostile_int(data, 16, "max_points"),
                                                 hostile_int(data, 0, "seed")))
        else:
            oc.call(lambda: _core.policy_features(x, hostile_float(data, 0.0, "table")))
    for which in CLOUD_STEPS:  # each function its own examples: the long run's count is per entry point
        fuzz(example)
    _finish("fuzz_cloud_steps", "crop_mask, voxel_downsample, dbscan_clean, sample_indices, policy_features", oc,
            "0-40 points, each array and scalar valid or hostile (absurd voxel sizes, eps, NaN boxes, 2^70 counts)")


def test_fuzz_fuser_and_robot():
    oc = Outcomes()

    def example(data: Draws) -> None:
        set_level(data)
        robot_args = {k: hostile(data, v, k) for k, v in _robot().items()}
        robot = None
        if data.boolean(label="robot"):
            try:
                robot = _core.RobotModel(**robot_args)
            except CONTRACT as e:
                oc.c[type(e).__name__] += 1
        if robot is not None:
            links = hostile(data, np.stack([np.eye(4)] * 2), "world_from_link")
            pts = hostile(data, np.zeros((5, 3), np.float32), "xyz")
            oc.call(lambda: robot.classify(pts, links))
            oc.call(lambda: robot.world_aabbs(links))

        def build_and_fuse():
            f = _core.Fuser(hostile_triple(data, (-1.0, -1.0, -1.0), "wmin"), hostile_triple(data, (1.0, 1.0, 2.0), "wmax"),
                            hostile_float(data, 0.1, "table"), voxel_size=hostile_float(data, 0.01, "voxel"),
                            dbscan_eps=hostile_float(data, 0.02, "eps"), dbscan_min_points=hostile_int(data, 5, "minp"),
                            dbscan_keep_ratio=hostile_float(data, 0.3, "keep"),
                            max_points=hostile_int(data, 64, "max_points"), num_threads=1, robot=robot)
            args = {k: hostile(data, v, k) for k, v in _view().items()}
            if robot is not None:
                args["world_from_link"] = hostile(data, np.stack([np.eye(4)] * 2), "world_from_link")
            return f.fuse(**args, seed=hostile_int(data, 0, "seed"))
        oc.call(build_and_fuse)
    fuzz(example)
    _finish("fuzz_fuser", "Fuser(...).fuse, RobotModel(...).classify/world_aabbs", oc,
            "every constructor argument and fuse input valid or hostile, with and without a robot")


def test_fuzz_ptv3_indices():
    oc = Outcomes()

    def example(data: Draws) -> None:
        set_level(data)
        n = data.integer(0, 60)
        coord = (np.random.default_rng(n).uniform(-0.3, 0.3, (n, 3))).astype(np.float32)
        stages = data.integer(0, 4)
        orders = data.integers(0, 3, stages, stages) if _keep(data, "orders") \
            else data.integers(-5, 9, 0, 5) if data.boolean() else data.pick([None, "z", [1.5]])
        patch = data.integers(1, 64, stages, stages) if _keep(data, "patch") \
            else data.integers(-3, 2 ** 40, 0, 5) if data.boolean() else data.pick([None, 7])
        oc.call(lambda: _core.ptv3_indices(hostile(data, coord, "coord"), orders, patch,
                                           grid_size=hostile_float(data, 0.01, "grid"),
                                           stem_kernel=hostile_int(data, 5, "stem"), kernel=hostile_int(data, 3, "kernel"),
                                           dense_conv=data.boolean(), debug=data.boolean()))
    fuzz(example)
    _finish("fuzz_ptv3", "ptv3_indices", oc, "0-60 points, coord valid or hostile, orders/patch sizes of any "
            "length and value, absurd grid sizes and kernels")


def test_fuzz_matmul_q4_op():
    """gondola.cpu::MatMulQ4 inside real onnxruntime sessions: hostile K/N/bits/block_size attributes,
    weights and scales of the wrong shape or dtype, inputs of any shape and values; onnxruntime's
    own exception types are the typed errors here (the op's message travels in them)."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper
    from onnxruntime.capi import onnxruntime_pybind11_state as ort_state

    from gondola_rt.planner.cpu_kernels import matmul_q4, rewrite

    ort_errors = tuple(v for v in vars(ort_state).values() if isinstance(v, type) and issubclass(v, Exception))
    oc = Outcomes()

    def example(data: Draws) -> None:
        set_level(data)
        k, n = data.pick([32, 64, 96]), data.integer(1, 20)
        attrs = {"K": hostile_int(data, k, "K"), "N": hostile_int(data, n, "N"), "bits": hostile_int(data, 4, "bits"),
                 "block_size": hostile_int(data, 32, "block")}
        attrs = {a: v for a, v in attrs.items() if isinstance(v, int) and -(2 ** 63) <= v < 2 ** 63}
        b = hostile(data, np.random.default_rng(n).integers(0, 255, (n, k // 32, 16)).astype(np.uint8), "B")
        sc = hostile(data, np.ones(n * (k // 32), np.float32), "S")
        a = hostile(data, np.random.default_rng(k).standard_normal((2, k)).astype(np.float32), "A")
        if not all(isinstance(x, np.ndarray) and x.dtype != np.bool_ for x in (a, b, sc)):
            return
        a = np.asarray(a, np.float32)

        def go():
            node = helper.make_node("MatMulQ4", ["A", "B", "S"], ["Y"], domain=matmul_q4.DOMAIN, **attrs)
            g = helper.make_graph([node], "g", [helper.make_tensor_value_info("A", TensorProto.FLOAT, None)],
                                  [helper.make_tensor_value_info("Y", TensorProto.FLOAT, None)],
                                  [numpy_helper.from_array(np.ascontiguousarray(b), "B"),
                                   numpy_helper.from_array(np.ascontiguousarray(sc), "S")])
            m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 21), helper.make_opsetid(matmul_q4.DOMAIN, 1)])
            so = ort.SessionOptions()
            so.intra_op_num_threads = 1
            so.log_severity_level = 4
            rewrite.register(so)
            sess = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
            return sess.run(None, {"A": a})[0]

        def check(y):
            assert y.shape == a.shape[:-1] + (attrs["N"],)
        oc.call(go, check, typed=CONTRACT + ort_errors)
    fuzz(example, OP_EXAMPLES)
    _finish("fuzz_matmul_q4", "gondola.cpu::MatMulQ4 (onnxruntime custom op)", oc, "K/N/bits/block_size "
            "attributes, packed weights B, scales S and input A each valid or hostile, one session per case",
            OP_EXAMPLES)
