"""gondola_rt.errors: one root, the ValueError/RuntimeError compatibility of each class, every
exception class of the package under that root, and the Rust extension raising these classes (not
exceptions of its own)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import numpy as np
import pytest

import gondola_rt
from gondola_rt import errors

# each class of errors.py and the builtin class it also is (None: its subclasses add one)
BUILTIN = {
    errors.FusionError: ValueError, errors.BundleError: ValueError, errors.PlannerError: ValueError,
    errors.PolicyError: ValueError, errors.SafetyError: ValueError, errors.DriverError: RuntimeError,
    errors.KernelError: ValueError, errors.CellError: ValueError, errors.SimError: RuntimeError,
    errors.SceneError: ValueError, errors.RecordError: ValueError, errors.OptionError: ValueError,
    errors.DataError: None, errors.EvalError: None,
}

# the rooms' own classes and the builtin class callers catch them by
ROOM_CLASSES = {
    "gondola_rt.bundle.providers.ProviderError": ValueError,
    "gondola_rt.policy.lotus.PolicyBundleError": ValueError,
    "gondola_rt.policy.protocol.GroundingError": RuntimeError,
    "gondola_rt.planner.cpu_kernels.fuse_decode_layers.NotFusable": ValueError,
    "gondola_rt.loop.plan_text.PlanParseError": ValueError,
    "gondola_rt.loop.episode._NoFrame": RuntimeError,
    "gondola_rt.cell.option.CellOptionError": ValueError,
    "gondola_rt.cell.calibration.CalibrationError": ValueError,
    "gondola_rt.cell.kinematics.LineIKError": ValueError,
    "gondola_rt.cell.robot_shapes.UrdfError": ValueError,
    "gondola_rt.sim.tasks.objects.PlacementError": RuntimeError,
    "gondola_rt.sim.twin.TwinBlocked": RuntimeError,
    "gondola_rt.drivers.realsense.CameraError": RuntimeError,
    "gondola_rt.drivers.realsense.CameraBusyError": RuntimeError,
    "gondola_rt.drivers.ur5.status.URError": RuntimeError,
    "gondola_rt.drivers.dashboard.DashboardError": RuntimeError,
    "gondola_rt.drivers.rg6.RG6Error": RuntimeError,
    "gondola_rt.data.llm_join.LlmJoinError": RuntimeError,
    "gondola_rt.data.demo_record.DemoRecordError": RuntimeError,
    "gondola_rt.data.rle.RLEError": ValueError,
    "gondola_rt.data.build.BuildError": RuntimeError,
    "gondola_rt.data.from_demo.DemoConvertError": RuntimeError,
    "gondola_rt.eval.suite.SuiteError": ValueError,
    "gondola_rt.eval.ray_backend.RayBackendError": RuntimeError,
    "gondola_rt.eval.run.EvalOutputError": ValueError,
    "gondola_rt.util.results_log.ResultsFileError": ValueError,
    "gondola_rt.record.RecordSpaceError": ValueError,
    "gondola_rt.commands.calibrate.CalibrateOptionError": ValueError,
    "gondola_rt.commands.calibrate.CalibrationAborted": RuntimeError,
    "gondola_rt.commands.robot.RobotOptionError": ValueError,
    "gondola_rt.commands.robot.RobotNotReady": RuntimeError,
    "gondola_rt.commands.sim.SimOptionError": ValueError,
    "gondola_rt.commands.data.DataOptionError": ValueError,
    "gondola_rt.commands.eval.EvalOptionError": ValueError,
    "gondola_rt.commands.view.ViewOptionError": ValueError,
    "gondola_rt.commands.view.ViewError": RuntimeError,
}


def _resolve(dotted: str) -> type:
    module, _, name = dotted.rpartition(".")
    return getattr(importlib.import_module(module), name)


@pytest.mark.parametrize("cls", list(BUILTIN), ids=lambda c: c.__name__)
def test_every_class_is_a_gondola_error_and_a_builtin_one(cls):
    assert issubclass(cls, errors.GondolaError)
    builtin = BUILTIN[cls]
    if builtin is None:
        assert not issubclass(cls, (ValueError, RuntimeError)), f"{cls.__name__}: its subclasses choose the builtin"
    else:
        assert issubclass(cls, builtin)
        other = RuntimeError if builtin is ValueError else ValueError
        assert not issubclass(cls, other), f"{cls.__name__} is both a ValueError and a RuntimeError"


@pytest.mark.parametrize("dotted", list(ROOM_CLASSES))
def test_room_classes_keep_the_builtin_class_their_callers_catch(dotted):
    cls = _resolve(dotted)
    assert issubclass(cls, errors.GondolaError)
    assert issubclass(cls, ROOM_CLASSES[dotted])


def test_the_cell_and_sim_rooms_raise_the_errors_classes():
    from gondola_rt.cell import CellError
    from gondola_rt.sim.world import SimError

    assert CellError is errors.CellError and SimError is errors.SimError


def _class_defs() -> list[tuple[str, str, bool]]:
    """(module, class name, top level?) of every class statement in the package's sources."""
    root = Path(gondola_rt.__file__).parent
    out = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root.parent).with_suffix("")
        module = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        tree = ast.parse(path.read_text(encoding="utf-8"))
        top = {id(n) for n in tree.body}
        out += [(module, n.name, id(n) in top) for n in ast.walk(tree) if isinstance(n, ast.ClassDef)]
    return out


def test_every_exception_class_in_the_package_is_a_gondola_error():
    defs = _class_defs()
    found = []
    for module, name, top in defs:
        assert top, f"{module}.{name}: a class inside a function or class; define it at module level"
        obj = getattr(importlib.import_module(module), name)
        if isinstance(obj, type) and issubclass(obj, BaseException):
            found.append(f"{module}.{name}")
            assert issubclass(obj, errors.GondolaError), f"{module}.{name} does not derive from GondolaError"
    # the scan saw the classes this file names (it would pass vacuously if it read nothing)
    assert set(ROOM_CLASSES) <= set(found), sorted(set(ROOM_CLASSES) - set(found))
    assert {f"gondola_rt.errors.{c.__name__}" for c in BUILTIN} <= set(found)


def test_core_fusion_error_is_the_errors_class():
    from gondola_rt import _core

    assert _core.FusionError is errors.FusionError


def test_fusion_bad_input_raises_fusion_error_naming_the_array():
    from gondola_rt import _core

    depth = np.zeros((1, 4, 4), np.uint16)
    with pytest.raises(errors.FusionError, match=r"intrinsics: expected \(1,4\)") as info:
        _core.backproject(depth, np.zeros((2, 4)), np.tile(np.eye(4), (1, 1, 1)))
    assert isinstance(info.value, ValueError)
    with pytest.raises(errors.FusionError, match="dbscan_min_points"):
        _core.Fuser((0, 0, 0), (1, 1, 1), 0.0, dbscan_min_points=0)


def test_ptv3_bad_input_raises_policy_error():
    from gondola_rt import _core

    with pytest.raises(errors.PolicyError, match="at least one point"):
        _core.ptv3_indices(np.zeros((0, 3), np.float32), [0], [16])


def test_wrong_python_type_stays_a_type_error():
    from gondola_rt import _core

    with pytest.raises(TypeError, match="orders"):
        _core.ptv3_indices(np.zeros((4, 3), np.float32), "z", [16])


# raise sites that still raise a builtin class: the drivers' constructor argument checks
BUILTIN_RAISES_ALLOWED = {"gondola_rt/drivers/realsense.py": 3, "gondola_rt/drivers/rg6.py": 2}


def test_library_code_raises_the_rooms_classes_not_bare_builtins():
    root = Path(gondola_rt.__file__).parent
    found: dict[str, list[int]] = {}
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            exc = node.exc if isinstance(node, ast.Raise) else None
            call = exc.func if isinstance(exc, ast.Call) else exc
            if isinstance(call, ast.Name) and call.id in ("ValueError", "RuntimeError", "Exception"):
                found.setdefault(path.relative_to(root.parent).as_posix(), []).append(node.lineno)
    over = {f: lines for f, lines in found.items() if len(lines) > BUILTIN_RAISES_ALLOWED.get(f, 0)}
    assert not over, f"raise a class of gondola_rt.errors (or a room's subclass) instead, at {over}"


def test_each_layer_raises_its_class():
    from gondola_rt.cell import kinematics
    from gondola_rt.fusion.fuse import FusionParams
    from gondola_rt.interfaces import KeyPoses
    from gondola_rt.loop.plan_text import parse_plan
    from gondola_rt.util.counts import check_count
    from gondola_rt.util.options import action_chunks

    cases = [
        (lambda: KeyPoses(np.zeros((0, 9))), errors.PolicyError, "KeyPoses.poses"),
        (lambda: kinematics.flange_from_joints(np.zeros(5)), errors.CellError, r"shape \(6,\)"),
        (lambda: check_count("--jobs", -1), errors.OptionError, "--jobs"),
        (lambda: FusionParams((0, 0, 0), (1, 1, 1), 0.0, num_threads=-1), errors.FusionError, "num_threads"),
        (lambda: parse_plan("fly away."), errors.PlannerError, "fly away"),
        (lambda: action_chunks(["3"]), errors.OptionError, "--ac '3'"),
    ]
    for call, cls, match in cases:
        with pytest.raises(cls, match=match) as info:
            call()
        assert isinstance(info.value, ValueError)  # as before, for callers that catch the builtin
