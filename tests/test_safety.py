import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gondola_rt.loop.safety import EnvelopeLimits, SafetyEnvelope, check_all

DOWN = [1.0, 0.0, 0.0, 0.0]  # xyzw: TCP z along world -z


def envelope(**kw):
    base = dict(
        workspace_min=(-0.60, -0.54, 0.0),
        workspace_max=(0.20, 0.54, 0.75),
        table_height=0.01,
        tcp_speed=0.25,
        tcp_accel=1.2,
        max_step=0.30,
    )
    base.update(kw)
    return SafetyEnvelope(EnvelopeLimits(**base))


def pose(x, y, z, q=DOWN):
    return np.array([x, y, z, *q])


def test_inside_is_ok():
    v = envelope().check(pose(-0.3, 0.0, 0.2), pose(-0.3, 0.1, 0.25), speed=0.2, accel=1.0)
    assert v.ok and bool(v) and v.reason == ""


def test_workspace_margin_names_axis_and_numbers():
    env = envelope()
    assert env.check(pose(0.189, 0, 0.2)).ok
    v = env.check(pose(0.195, 0, 0.2))
    assert not v and v.limit == "workspace"
    assert "x=0.195 not in [-0.590, 0.190]" in v.reason
    v = env.check(pose(-0.8, 0.6, 0.9))
    assert "x=-0.800" in v.reason and "y=0.600" in v.reason and "z=0.900" in v.reason


def test_table_clearance():
    env = envelope()
    assert env.check(pose(-0.3, 0, 0.0151)).ok
    v = env.check(pose(-0.3, 0, 0.0149))
    assert not v.ok and v.limit == "table"
    assert "below table 0.0100 + clearance 0.0050 = 0.0150 m" in v.reason


@pytest.mark.parametrize(
    "p,fragment",
    [
        ([-0.3, 0, 0.2, 1, 0, 0, 0.1], "norm 1.0050, not 1"),
        ([-0.3, 0, 0.2, 0, 0, 0, 0], "norm 0.0000"),
        ([-0.3, 0, float("nan"), 1, 0, 0, 0], "non-finite"),
        ([-0.3, 0, 0.2, 1, 0, 0, float("inf")], "non-finite"),
        ([-0.3, 0, 0.2], "must have 7 values"),
    ],
)
def test_bad_poses_are_refused_not_raised(p, fragment):
    v = envelope().check(p)
    assert not v.ok and v.limit == "pose" and fragment in v.reason


def test_nine_value_key_pose_is_accepted():
    assert envelope().check([-0.3, 0, 0.2, *DOWN, 0.0, 1.0]).ok


def test_step_length():
    env = envelope()
    v = env.check(pose(-0.3, 0, 0.2), pose(0.1, 0.0, 0.2))
    assert not v.ok and v.limit == "max_step"
    assert "step 0.400 m" in v.reason and "max_step 0.300 m" in v.reason
    assert env.check(pose(-0.3, 0, 0.2), pose(-0.01, 0.0, 0.2)).ok
    v = env.check(pose(-0.3, 0, 0.2), [0, 0, float("nan"), *DOWN])
    assert not v.ok and "current pose" in v.reason


def test_speed_and_accel():
    env = envelope()
    v = env.check(pose(-0.3, 0, 0.2), speed=0.5)
    assert v.limit == "tcp_speed" and "0.500 m/s > tcp_speed limit 0.250 m/s" in v.reason
    v = env.check(pose(-0.3, 0, 0.2), accel=2.0)
    assert v.limit == "tcp_accel" and "2.000 m/s^2 > tcp_accel limit 1.200" in v.reason
    assert not env.check(pose(-0.3, 0, 0.2), speed=-0.1).ok
    assert not env.check(pose(-0.3, 0, 0.2), speed=float("nan")).ok


def test_keep_out_target_and_path():
    env = envelope(keep_out=(((-0.1, -0.1, 0.0), (0.1, 0.1, 0.4)),))
    v = env.check(pose(0.0, 0.05, 0.2))
    assert v.limit == "keep_out" and "inside keep-out box 0" in v.reason
    # both ends outside, the straight line crosses the box
    v = env.check(pose(-0.05, 0.12, 0.2), pose(0.05, -0.12, 0.2))
    assert v.limit == "keep_out" and "crosses keep-out box 0" in v.reason
    assert env.check(pose(-0.2, 0.2, 0.2), pose(-0.15, -0.05, 0.2)).ok  # passes beside it
    assert env.check(pose(-0.05, 0.12, 0.45), pose(0.05, -0.12, 0.45)).ok  # passes over it


def test_rotation_step():
    env = envelope(max_rotation_step=math.radians(90))
    q_yaw = lambda a: [math.cos(a / 2), math.sin(a / 2), 0, 0]  # noqa: E731
    assert env.check(pose(-0.3, 0, 0.2, q_yaw(1.5)), pose(-0.3, 0, 0.2, q_yaw(0.0))).ok
    v = env.check(pose(-0.3, 0, 0.2, q_yaw(2.0)), pose(-0.3, 0, 0.2, q_yaw(0.0)))
    assert v.limit == "max_rotation_step" and "114.6 deg > max_rotation_step 90.0 deg" in v.reason
    # q and -q are the same rotation
    assert env.check(pose(-0.3, 0, 0.2, [-c for c in q_yaw(0.1)]), pose(-0.3, 0, 0.2, q_yaw(0.0))).ok


def test_check_all_chains_from_previous_target():
    env = envelope()
    vs = check_all(env, [pose(-0.3, 0, 0.2), pose(-0.3, 0.25, 0.2), pose(-0.3, 0.54, 0.2)], pose(-0.3, 0, 0.3))
    assert [v.ok for v in vs] == [True, True, False]


def test_limits_validation():
    with pytest.raises(ValueError, match="tcp_speed must be a positive"):
        envelope(tcp_speed=0.0)
    with pytest.raises(ValueError, match="empty after the 0.01 m margin"):
        envelope(workspace_max=(-0.59, 0.54, 0.75))
    with pytest.raises(ValueError, match="keep_out\\[0\\] has max <= min"):
        envelope(keep_out=(((0, 0, 0), (0, 1, 1)),))


def test_from_cell():
    cell = SimpleNamespace(
        workspace_min=np.array([-0.6, -0.54, 0.0]),
        workspace_max=[0.2, 0.54, 0.75],
        table_height=0.01,
        limits=SimpleNamespace(tcp_speed=0.25, tcp_accel=1.2, max_step=0.3, keep_out=[[[0, 0, 0], [0.1, 0.1, 0.1]]]),
    )
    env = SafetyEnvelope.from_cell(cell, margin=0.02)
    assert env.limits.workspace_min == (-0.6, -0.54, 0.0)
    assert env.limits.margin == 0.02 and env.limits.keep_out == (((0, 0, 0), (0.1, 0.1, 0.1)),)
    assert not env.check(pose(0.19, 0, 0.2)).ok  # the override margin applies
    with pytest.raises(ValueError, match="cell.limits has no `max_step`"):
        SafetyEnvelope.from_cell(SimpleNamespace(**{**vars(cell), "limits": SimpleNamespace(tcp_speed=1, tcp_accel=1)}))
    with pytest.raises(ValueError, match="has no `table_height`"):
        SafetyEnvelope.from_cell(SimpleNamespace(workspace_min=0, workspace_max=0, limits=cell.limits))


@settings(max_examples=300, deadline=None)
@given(st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 3))
def test_ok_iff_inside_box_and_above_table(xyz):
    env = envelope()
    x, y, z = xyz
    inside = -0.59 <= x <= 0.19 and -0.53 <= y <= 0.53 and 0.015 <= z <= 0.74
    v = env.check(pose(x, y, z))
    assert v.ok == inside
    if not v.ok:
        assert v.reason and v.limit in ("workspace", "table")


def test_from_the_real_cell_file():
    import gondola_rt.cell as cell_mod
    cell = cell_mod.load_cell("d435x3")
    env = SafetyEnvelope.from_cell(cell)
    lim = env.limits
    assert lim.workspace_min == tuple(cell.workspace.min) and lim.table_height == cell.table_height
    assert (lim.tcp_speed, lim.tcp_accel, lim.max_step) == (cell.limits.tcp_speed, cell.limits.tcp_accel, cell.limits.max_step)
    assert lim.max_rotation_step == cell.limits.max_step_angle
    # the RG6 fingertips are 15 mm below the TCP: the cell envelope keeps the TCP 20 mm up
    assert lim.min_clearance == 0.02
    mid = (np.asarray(cell.workspace.min) + np.asarray(cell.workspace.max)) / 2
    assert env.check(pose(mid[0], mid[1], cell.table_height + 0.021)).ok
    assert env.check(pose(mid[0], mid[1], cell.table_height + 0.019)).limit == "table"
