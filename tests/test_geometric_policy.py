"""Geometric primitives on synthetic labelled clouds (the fused cloud's layout, built in numpy)."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from gondola_rt.interfaces import KeyPoses
from gondola_rt.policy import GeometricPolicy, GroundingError, PolicyFeedback, PrimitiveParams
from gondola_rt.policy.geometric import footprint, quat_down, yaw_of

TABLE = 0.01  # crop height, as the real cell


def rot(q):
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def box_surface(center, half, yaw=0.0, step=0.005):
    """Points on a box's faces above the table crop (what fusion keeps of a box on the table)."""
    half = np.asarray(half, float)
    axes = [np.arange(-h, h + 1e-9, step) for h in half]
    pts = []
    for ax in range(3):
        a, b = [i for i in range(3) if i != ax]
        ga, gb = np.meshgrid(axes[a], axes[b], indexing="ij")
        for sign in (-1, 1):
            p = np.zeros((ga.size, 3))
            p[:, a], p[:, b], p[:, ax] = ga.ravel(), gb.ravel(), sign * half[ax]
            pts.append(p)
    p = np.concatenate(pts)
    c, s = math.cos(yaw), math.sin(yaw)
    p = p @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + np.asarray(center, float)
    return p[p[:, 2] > TABLE]


def cloud(*parts, as_dict=False):
    """parts: (points, label). Adds the features the Rust core computes (xyz - c, z - table)."""
    xyz = np.concatenate([p for p, _ in parts]).astype(np.float32) if parts else np.zeros((0, 3), np.float32)
    label = np.concatenate([np.full(len(p), l, np.uint8) for p, l in parts]) if parts else np.zeros(0, np.uint8)
    c = xyz.mean(0) if len(xyz) else np.zeros(3, np.float32)
    feats = np.concatenate([xyz - c, xyz[:, 2:3] - TABLE], axis=1).astype(np.float32)
    d = dict(xyz=xyz, label=label, features=feats, centroid=c, rgb=np.zeros((len(xyz), 3), np.uint8))
    return d if as_dict else SimpleNamespace(**d)


def obstacles():
    rng = np.random.default_rng(0)
    return rng.uniform([-0.6, -0.5, TABLE], [0.1, 0.5, 0.05], (300, 3))


def cube(center=(-0.35, 0.10), size=0.05, yaw=0.0, long=None):
    hx = (long or size) / 2
    return box_surface([center[0], center[1], TABLE - 0.01 + size / 2], [hx, size / 2, size / 2], yaw)


def assert_down(poses):
    for p in poses:
        assert np.linalg.norm(p[3:7]) == pytest.approx(1.0, abs=1e-6)
        assert rot(p[3:7]) @ [0, 0, 1] == pytest.approx([0, 0, -1], abs=1e-6)


def angle_mod(a, period):
    return abs((a + period / 2) % period - period / 2)


# --- helpers -------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw", [0.0, 0.4, -1.2, 2.9])
def test_quat_down(yaw):
    q = quat_down(yaw)
    r = rot(q)
    assert r @ [0, 0, 1] == pytest.approx([0, 0, -1])
    assert r @ [1, 0, 0] == pytest.approx([math.cos(yaw), math.sin(yaw), 0])
    assert yaw_of(q) == pytest.approx(math.atan2(math.sin(yaw), math.cos(yaw)))


def test_footprint_aligns_with_square_faces():
    # A PCA axis is arbitrary for a square; the min-area rectangle is not.
    pts = cube(size=0.05, yaw=math.radians(20))
    fp = footprint(pts[:, :2])
    assert angle_mod(fp.yaw - math.radians(20), math.pi / 2) < math.radians(1)
    assert fp.length == pytest.approx(0.05, abs=2e-3) and fp.width == pytest.approx(0.05, abs=2e-3)
    assert fp.center == pytest.approx([-0.35, 0.10], abs=1e-3)


def test_footprint_degenerate():
    assert footprint(np.array([[0.1, 0.2]])).length == 0.0
    fp = footprint(np.array([[0.0, 0.0], [0.1, 0.1]]))
    assert fp.yaw == pytest.approx(math.pi / 4) and fp.width == 0.0


# --- grasp ---------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw", [0.0, 0.6, -1.0, 1.5])
def test_grasp_crosses_the_narrow_side(yaw):
    obj = cube(center=(-0.30, -0.05), size=0.04, long=0.12, yaw=yaw)
    pol = GeometricPolicy()
    kp = pol.predict("grasp", cloud((obstacles(), 0), (obj, 2)))
    p = kp.poses
    assert isinstance(kp, KeyPoses) and p.shape == (3, 9) and p.dtype == np.float32
    assert_down(p)
    # fingers close along TCP y, so TCP x lies along the long side
    r = rot(p[1, 3:7])
    long_axis = [math.cos(yaw), math.sin(yaw), 0]
    assert abs(np.dot(r[:, 0], long_axis)) == pytest.approx(1.0, abs=1e-3)
    assert abs(np.dot(r[:, 1], long_axis)) < 1e-3
    assert p[:, :2] == pytest.approx(np.tile([-0.30, -0.05], (3, 1)), abs=3e-3)
    top = TABLE - 0.01 + 0.04
    assert TABLE < p[1, 2] < top  # descends between table and top
    assert p[0, 2] > top + 0.05  # the approach clears the object
    assert p[2, :7] == pytest.approx(p[1, :7])  # closes where it descended, no lift
    assert p[:, 7].tolist() == [1, 1, 0]  # open, open, close
    assert p[:, 8].tolist() == [0, 0, 1]  # stop once closed


def test_grasp_closing_axis_x_turns_the_yaw():
    obj = cube(size=0.04, long=0.12, yaw=0.3)
    p = GeometricPolicy(params=PrimitiveParams(closing_axis="x")).predict("grasp", cloud((obj, 2))).poses
    assert abs(np.dot(rot(p[1, 3:7])[:, 0], [math.cos(0.3), math.sin(0.3), 0])) < 1e-3


def test_grasp_height_from_top_only():
    # Only the top face is seen: the object is taken to stand on the table.
    top = cube(size=0.06)
    top = top[top[:, 2] > top[:, 2].max() - 1e-6]
    p = GeometricPolicy().predict("grasp", cloud((top, 2))).poses
    z_top = top[0, 2]
    assert p[1, 2] == pytest.approx(z_top - min(0.03, (z_top - TABLE) / 2), abs=1e-4)


def test_table_height_read_from_features():
    # features[:, 3] = z - table height: the cloud carries the table height, the argument is a fallback.
    obj = cube(size=0.02)
    c = cloud((obj, 2))
    assert GeometricPolicy(table_height=0.5).predict("grasp", c).poses[1, 2] < 0.05
    c.features = None  # no features: the argument's table (0.5 + 2 cm clearance) is the floor
    assert GeometricPolicy(table_height=0.5).predict("grasp", c).poses[1, 2] == pytest.approx(0.52)


def test_grasp_needs_object_points():
    pol = GeometricPolicy()
    with pytest.raises(GroundingError, match=r"object \(label 2\) points but the cloud has 0 .* label counts \{0: 300\}"):
        pol.predict("grasp", cloud((obstacles(), 0)))
    with pytest.raises(GroundingError, match="the fused cloud is empty"):
        pol.predict("grasp", cloud())
    with pytest.raises(GroundingError, match="has 3"):
        pol.predict("grasp", cloud((cube()[:3], 2)))


def test_grasp_refuses_too_wide():
    obj = box_surface([-0.3, 0, 0.03], [0.2, 0.1, 0.02])
    with pytest.raises(GroundingError, match="narrow side is 0.200 m"):
        GeometricPolicy().predict("grasp", cloud((obj, 2)))


def test_dict_cloud_is_accepted():
    p = GeometricPolicy().predict("grasp", cloud((cube(), 2), as_dict=True)).poses
    assert p.shape == (3, 9)


# --- move, push, release ------------------------------------------------------------------------


def run_all(pol, action, c, text=None):
    pol.on_plan(text or action)
    kp = pol.predict(action, c)
    pol.on_executed(len(kp.poses), True)
    return kp.poses


def test_move_to_location_clears_it_and_keeps_the_grasp_yaw():
    pol = GeometricPolicy()
    obj = cube(center=(-0.30, -0.05), size=0.04, long=0.10, yaw=0.7)
    g = run_all(pol, "grasp", cloud((obj, 2)))
    bowl = box_surface([-0.45, 0.25, 0.03], [0.06, 0.06, 0.03])  # top at 0.06
    m = run_all(pol, "move grasped object", cloud((bowl, 3), (obstacles(), 0)))
    assert m.shape == (3, 9)
    assert_down(m)
    assert m[0, :2] == pytest.approx(g[-1, :2], abs=1e-6)  # straight up from the grasp first
    assert m[1:, :2] == pytest.approx(np.tile([-0.45, 0.25], (2, 1)), abs=2e-3)
    hang = g[1, 2] - (TABLE + 0.0025)  # grasp height - object's lowest kept points (approx)
    assert m[2, 2] == pytest.approx(0.06 + hang + 0.02, abs=5e-3)  # object bottom 2 cm above the rim
    assert m[0, 2] == pytest.approx(m[1, 2]) and m[1, 2] > m[2, 2]
    assert m[0, 2] >= TABLE + hang + 0.15 - 5e-3  # the object's bottom 15 cm above the table in transit
    assert yaw_of(m[2, 3:7]) == pytest.approx(yaw_of(g[1, 3:7]), abs=1e-5)
    assert m[:, 7].tolist() == [0, 0, 0] and m[:, 8].tolist() == [0, 0, 1]


def test_move_needs_location_points():
    with pytest.raises(GroundingError, match=r"target location \(label 3\)"):
        GeometricPolicy().predict("move grasped object", cloud((cube(), 2)))


def test_push_down_presses_below_the_top():
    btn = box_surface([-0.2, 0.2, 0.04], [0.02, 0.02, 0.01])  # top at 0.05
    p = GeometricPolicy().predict("push down", cloud((btn, 2), (obstacles(), 0))).poses
    assert p.shape == (3, 9)
    assert p[1, 2] == pytest.approx(0.04 + 0.015, abs=1e-3)  # fingertips (15 mm below the TCP) 1 cm below the top
    assert p[0, 2] > 0.1 and p[2, 2] > 0.1
    assert p[:, 7].tolist() == [0, 0, 0] and p[:, 8].tolist() == [0, 0, 1]
    assert p[:, :2] == pytest.approx(np.tile([-0.2, 0.2], (3, 1)), abs=2e-3)


def test_push_forward_goes_behind_then_along():
    obj = cube(center=(-0.30, 0.0), size=0.04)
    tgt = box_surface([-0.30, 0.15, 0.012], [0.04, 0.04, 0.002])
    p = GeometricPolicy().predict("push forward", cloud((obj, 2), (tgt, 3))).poses
    assert 4 <= len(p) <= 5
    assert_down(p)
    d = np.array([0.0, 1.0])
    start, end = p[1, :2], p[-2, :2]
    assert (start - [-0.30, 0.0]) @ d < -0.02 - 0.03 + 1e-3  # behind the back face by the offset
    assert abs((start - [-0.30, 0.0]) @ [1, 0]) < 2e-3  # in line with object -> target
    # at the end, the object's centre (TCP + finger + half size ahead) is on the target centre
    assert end + d * (0.02 + 0.01) == pytest.approx([-0.30, 0.15], abs=3e-3)
    low = p[1:-1, 2]
    assert np.allclose(low, low[0]) and TABLE < low[0] < 0.04
    assert p[0, 2] > 0.1 and p[-1, 2] > 0.1
    assert p[:, 8].tolist() == [0] * (len(p) - 1) + [1]
    seg = np.linalg.norm(np.diff(p[1:-1, :2], axis=0), axis=1)
    assert seg.max() <= 0.10 + 1e-6  # pushes in segments no longer than push_step


def test_push_forward_needs_both_labels():
    with pytest.raises(GroundingError, match="label 3"):
        GeometricPolicy().predict("push forward", cloud((cube(), 2)))


def test_release_opens_in_place_then_retreats():
    pol = GeometricPolicy()
    run_all(pol, "grasp", cloud((cube(), 2)))
    bowl = box_surface([-0.45, 0.25, 0.03], [0.06, 0.06, 0.03])
    m = run_all(pol, "move grasped object", cloud((bowl, 3)))
    r = run_all(pol, "release", cloud((obstacles(), 0)))
    assert r[0, :7] == pytest.approx(m[-1, :7], abs=1e-6)
    assert r[1, 2] == pytest.approx(m[-1, 2] + 0.10, abs=1e-6)
    assert r[:, 7].tolist() == [1, 1] and r[:, 8].tolist() == [0, 1]


def test_release_without_history_uses_gripper_points_or_refuses():
    pol = GeometricPolicy()
    with pytest.raises(GroundingError, match="needs the gripper pose"):
        pol.predict("release", cloud((obstacles(), 0)))
    fingers = box_surface([-0.2, 0.1, 0.2], [0.01, 0.04, 0.03])  # lowest points at z = 0.17
    r = pol.predict("release", cloud((fingers, 1))).poses
    assert r[0, :3] == pytest.approx([-0.2, 0.1, 0.17], abs=2e-3)


def test_rotate_up_down_out_start_from_the_last_pose():
    pol = GeometricPolicy()
    g = run_all(pol, "grasp", cloud((cube(center=(-0.4, 0.2)), 2)))
    last = g[-1]
    rot_p = run_all(pol, "rotate grasped object", cloud())
    assert rot_p.shape == (1, 9) and rot_p[0, :3] == pytest.approx(last[:3])
    assert yaw_of(rot_p[0, 3:7]) == pytest.approx(yaw_of(last[3:7]) + math.pi / 2, abs=1e-5)
    assert rot_p[0, 7] == 0 and rot_p[0, 8] == 1  # keeps holding
    up = run_all(pol, "move grasped object up", cloud())
    assert up[0, 2] == pytest.approx(last[2] + 0.10, abs=1e-6)
    run_all(pol, "move grasped object up", cloud())
    down = run_all(pol, "move grasped object down", cloud())
    assert down[0, 2] == pytest.approx(last[2] + 0.10, abs=1e-6)
    out = run_all(pol, "move grasped object out", cloud())
    r0, r1 = np.hypot(*down[0, :2]), np.hypot(*out[0, :2])
    assert r1 == pytest.approx(r0 - 0.15, abs=1e-5) and out[0, 2] == pytest.approx(down[0, 2])
    # direction kept: towards the base
    assert out[0, :2] / r1 == pytest.approx(down[0, :2] / r0, abs=1e-5)


def test_yaw_stays_within_a_quarter_turn_of_the_last_pose():
    """A parallel gripper turned by pi is the same: each primitive picks the yaw + k*pi closest to
    the last executed one, so consecutive moves never wind the wrist up by more than pi/2."""
    pol = GeometricPolicy()
    g = run_all(pol, "grasp", cloud((cube(center=(-0.30, 0.0), size=0.04, long=0.10, yaw=1.4), 2)))
    last = yaw_of(g[-1, 3:7])
    assert angle_mod(last - 1.4, math.pi) == pytest.approx(0.0, abs=0.02)
    run_all(pol, "release", cloud())
    d = -1.45  # push direction: folded into (-pi/2, pi/2] it is ~pi away from the last yaw
    obj = cube(center=(-0.30, 0.0), size=0.04)
    tgt = box_surface([-0.30 + 0.15 * math.cos(d), 0.15 * math.sin(d), 0.012], [0.04, 0.04, 0.002])
    p = run_all(pol, "push forward", cloud((obj, 2), (tgt, 3)))
    y = yaw_of(p[0, 3:7])
    assert abs(math.remainder(y - last, 2 * math.pi)) <= math.pi / 2 + 1e-6
    assert angle_mod(y - d, math.pi) == pytest.approx(0.0, abs=0.02)  # still along the push
    b = run_all(pol, "push down", cloud((cube(center=(-0.2, 0.1), size=0.04, yaw=-1.5), 2)))
    assert abs(math.remainder(yaw_of(b[0, 3:7]) - yaw_of(p[-1, 3:7]), 2 * math.pi)) <= math.pi / 2 + 1e-6


def test_unknown_action():
    with pytest.raises(ValueError, match="unknown action 'fly'"):
        GeometricPolicy().predict("fly", cloud((cube(), 2)))


# --- progress bookkeeping (AC=1) -----------------------------------------------------------------


def test_ac1_continues_the_primitive_instead_of_restarting():
    pol = GeometricPolicy()
    assert isinstance(pol, PolicyFeedback)
    c = cloud((cube(), 2))
    pol.on_plan("Grasp the <p> red cube </p>[SEG].")
    full = pol.predict("grasp", c).poses
    pol.on_executed(1, False)
    pol.on_plan("Grasp the <p> red cube </p>[SEG].")
    rest = pol.predict("grasp", cloud((cube(center=(-0.2, 0.0)), 2))).poses  # frozen: new cloud ignored
    assert rest == pytest.approx(full[1:])
    pol.on_executed(1, False)
    pol.on_plan("Grasp the <p> blue cube </p>[SEG].")  # a different plan starts afresh
    fresh = pol.predict("grasp", cloud((cube(center=(-0.2, 0.0)), 2))).poses
    assert len(fresh) == 3 and fresh[0, 0] == pytest.approx(-0.2, abs=2e-3)
    pol.on_executed(3, True)
    pol.on_plan("Grasp the <p> blue cube </p>[SEG].")  # same text after completion: afresh too
    assert len(pol.predict("grasp", c).poses) == 3
    pol.reset()
    with pytest.raises(GroundingError):
        pol.predict("release", cloud())


# --- on clouds from the real fusion core -------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 2, 5])
def test_grasp_on_a_fused_rendered_scene(seed):
    """Ray-cast RGB-D of three cameras -> Rust fusion -> grasp: the pose matches the true box."""
    import gondola_rt._core as core
    import gondola_rt.fusion.scenes as scenes
    sc = scenes.make_scene("d435x3", seed)
    fuser = core.Fuser(sc.workspace_min, sc.workspace_max, sc.table_height, robot=core.RobotModel(**sc.robot_arrays()))
    c = fuser.fuse(**sc.fuse_inputs())
    box = next(p for p in sc.primitives if p.name == "object")
    t, half = box.world_from_local, box.size
    long_yaw = math.atan2(t[1, 0], t[0, 0]) + (0.0 if half[0] >= half[1] else math.pi / 2)
    g = GeometricPolicy(table_height=0.0).predict("grasp", c).poses  # table read from the features
    assert g[1, :2] == pytest.approx(t[:2, 3], abs=3e-3)
    assert angle_mod(yaw_of(g[1, 3:7]) - long_yaw, math.pi) < math.radians(3)
    top = t[2, 3] + half[2]
    assert sc.table_height < g[1, 2] < top - 0.01
