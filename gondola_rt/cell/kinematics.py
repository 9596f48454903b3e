"""UR5 (CB3) kinematics and rotation helpers, numpy only.

Frames follow the UR controller, so the real robot and the stand-in agree:

* world = the controller's base frame (what `getActualTCPPose` is expressed in), z up;
* the flange frame is the standard UR DH frame 6 (what `getActualTCPPose` reports with a zero
  TCP offset); the TCP is `flange_from_tcp` further (the RG6 fingertip centre by default).

The URDF `robot/ur5_rg6.urdf` puts each arm link's frame on its joint axis at
`DH frame (i-1) · Rz(q_i) · Tz(d_i)`, so `wrist_3_link` *is* the flange frame. `link_frames`
returns exactly those frames.

Quaternions are xyzw (pybullet's order); UR poses are `[x y z rx ry rz]` with a rotation vector.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gondola_rt.errors import CellError

# --- UR5 CB3 Denavit-Hartenberg parameters (ur_description ur5/physical_parameters.yaml) -------
D1, A2, A3, D4, D5, D6 = 0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823
DH_D = np.array([D1, 0.0, 0.0, D4, D5, D6])
DH_A = np.array([0.0, A2, A3, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])

JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
LINK_NAMES = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)
JOINT_LOWER = np.full(6, -2 * math.pi)
JOINT_UPPER = np.full(6, 2 * math.pi)
JOINT_MAX_VELOCITY = np.full(6, 3.15)  # rad/s, UR5 CB3 datasheet (180 deg/s)

# Flange -> RG6 fingertip centre; the same offset as the URDF's fixed `tcp` joint and the cell's
# `robot.tcp_offset` (which the real driver hands to `setTcp`).
TCP_OFFSET_Z = 0.20


def _rot_x(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rot_z(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def translation(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> NDArray[np.float64]:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


FLANGE_FROM_TCP = translation(z=TCP_OFFSET_Z)


def _dh(i: int, q: float) -> NDArray[np.float64]:
    """DH frame (i) from DH frame (i-1): Rz(q) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = math.cos(q), math.sin(q)
    ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
    a, d = DH_A[i], DH_D[i]
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _check_joints(q: ArrayLike) -> NDArray[np.float64]:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (6,):
        raise CellError(f"UR5 joints must have shape (6,), got {q.shape}")
    return q


def flange_from_joints(q: ArrayLike) -> NDArray[np.float64]:
    """base_from_flange (4,4): the UR tool flange, i.e. getActualTCPPose with a zero TCP."""
    q = _check_joints(q)
    t = np.eye(4)
    for i in range(6):
        t = t @ _dh(i, q[i])
    return t


def tcp_from_joints(
    q: ArrayLike, flange_from_tcp: NDArray[np.float64] = FLANGE_FROM_TCP
) -> NDArray[np.float64]:
    """base_from_tcp (4,4)."""
    return flange_from_joints(q) @ flange_from_tcp


def link_frames(q: ArrayLike) -> NDArray[np.float64]:
    """(7,4,4) world_from_link for LINK_NAMES (base_link .. wrist_3_link), as in the URDF.

    Link i (i >= 1) sits on joint i's axis: DH frame (i-1) · Rz(q_i) · Tz(d_i).
    """
    q = _check_joints(q)
    out = np.empty((7, 4, 4))
    out[0] = np.eye(4)
    dh = np.eye(4)
    for i in range(6):
        out[i + 1] = dh @ _rot_z(q[i]) @ translation(z=DH_D[i])
        dh = dh @ _dh(i, q[i])
    return out


# --- analytic inverse kinematics ---------------------------------------------------------------


def _wrap(a: NDArray[np.float64] | float) -> NDArray[np.float64]:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def ik_flange_all(
    base_from_flange: NDArray[np.float64], q6_hint: float = 0.0, eps: float = 1e-9
) -> NDArray[np.float64]:
    """All closed-form solutions (N<=8, 6) in (-pi, pi] for a flange pose; N=0 when unreachable.

    The standard UR derivation (Keating, "Analytic inverse kinematics for the Universal Robots
    UR-5/UR-10 arms"): shoulder (2) x wrist (2) x elbow (2). At the wrist singularity
    (sin q5 = 0) q6 is free and `q6_hint` is used.
    """
    t = np.asarray(base_from_flange, dtype=np.float64)
    r = t[:3, :3]
    p06 = t[:3, 3]
    p05 = p06 - D6 * r[:, 2]
    sols: list[NDArray[np.float64]] = []
    rxy = math.hypot(p05[0], p05[1])
    if rxy < abs(D4) - eps:
        return np.empty((0, 6))
    psi = math.atan2(p05[1], p05[0])
    phi = math.acos(max(-1.0, min(1.0, D4 / max(rxy, eps))))
    for q1 in (psi + phi + math.pi / 2, psi - phi + math.pi / 2):
        s1, c1 = math.sin(q1), math.cos(q1)
        c5 = (p06[0] * s1 - p06[1] * c1 - D4) / D6
        if abs(c5) > 1.0 + 1e-9:
            continue
        c5 = max(-1.0, min(1.0, c5))
        for sign5 in (1.0, -1.0):
            q5 = sign5 * math.acos(c5)
            s5 = math.sin(q5)
            if abs(s5) < 1e-9:
                q6 = q6_hint
            else:
                # x and y axes of the base frame seen from the flange frame are the rows of r
                q6 = math.atan2(
                    (-r[0, 1] * s1 + r[1, 1] * c1) / s5, (r[0, 0] * s1 - r[1, 0] * c1) / s5
                )
            t01 = _dh(0, q1)
            t45 = _dh(4, q5)
            t56 = _dh(5, q6)
            t14 = inv_rigid(t01) @ t @ inv_rigid(t45 @ t56)
            # frame 1 to 4 is a planar 2-link arm in frame 1's x-y plane (d4 lies along z1)
            p14x, p14y = t14[0, 3], t14[1, 3]
            d2 = p14x * p14x + p14y * p14y
            c3 = (d2 - A2 * A2 - A3 * A3) / (2 * A2 * A3)
            if abs(c3) > 1.0 + 1e-9:
                continue
            c3 = max(-1.0, min(1.0, c3))
            for sign3 in (1.0, -1.0):
                q3 = sign3 * math.acos(c3)
                q2 = math.atan2(p14y, p14x) - math.atan2(A3 * math.sin(q3), A2 + A3 * math.cos(q3))
                t13 = _dh(1, q2) @ _dh(2, q3)
                t34 = inv_rigid(t13) @ t14
                q4 = math.atan2(t34[1, 0], t34[0, 0])
                sols.append(np.array([q1, q2, q3, q4, q5, q6]))
    if not sols:
        return np.empty((0, 6))
    out = _wrap(np.array(sols))
    # keep only exact solutions (the clamps above can admit near-misses)
    good = [s for s in out if _pose_error(flange_from_joints(s), t) < 1e-6]
    return np.array(good) if good else np.empty((0, 6))


def inv_rigid(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of a rigid 4x4 (transpose the rotation; cheaper and exact vs np.linalg.inv)."""
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def _pose_error(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]) + np.linalg.norm(a[:3, :3] - b[:3, :3]))


def _closest_turn(
    q: NDArray[np.float64], near: NDArray[np.float64], lower: NDArray[np.float64],
    upper: NDArray[np.float64],
) -> NDArray[np.float64] | None:
    """The 2*pi*k shift of every joint of q closest to `near` within the limits (None if none)."""
    out = np.empty(6)
    for j in range(6):
        k = np.round((near[j] - q[j]) / (2 * math.pi))
        best = None
        for kk in (k - 1, k, k + 1):
            v = q[j] + 2 * math.pi * kk
            if lower[j] - 1e-9 <= v <= upper[j] + 1e-9 and (
                best is None or abs(v - near[j]) < abs(best - near[j])
            ):
                best = v
        if best is None:
            return None
        out[j] = best
    return out


def ik_all(
    base_from_tcp: NDArray[np.float64],
    q_near: ArrayLike | None = None,
    flange_from_tcp: NDArray[np.float64] = FLANGE_FROM_TCP,
    lower: ArrayLike = JOINT_LOWER,
    upper: ArrayLike = JOINT_UPPER,
) -> NDArray[np.float64]:
    """All solutions within limits, each shifted by 2*pi*k to lie closest to q_near, sorted by
    distance to q_near (closest first). (N,6), N may be 0."""
    q_near_a = np.zeros(6) if q_near is None else _check_joints(q_near)
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    flange = np.asarray(base_from_tcp, dtype=np.float64) @ inv_rigid(flange_from_tcp)
    cands = []
    for s in ik_flange_all(flange, q6_hint=float(q_near_a[5])):
        s2 = _closest_turn(s, q_near_a, lo, hi)
        if s2 is not None:
            cands.append(s2)
    if not cands:
        return np.empty((0, 6))
    arr = np.array(cands)
    # weight the big joints more: a base or shoulder flip sweeps the whole arm through the cell
    w = np.array([2.0, 2.0, 1.5, 1.0, 1.0, 0.5])
    cost = np.sum(w * (arr - q_near_a) ** 2, axis=1)
    return arr[np.argsort(cost)]


def ik(
    base_from_tcp: NDArray[np.float64],
    q_near: ArrayLike | None = None,
    flange_from_tcp: NDArray[np.float64] = FLANGE_FROM_TCP,
    lower: ArrayLike = JOINT_LOWER,
    upper: ArrayLike = JOINT_UPPER,
) -> NDArray[np.float64] | None:
    """The solution closest to q_near within the joint limits, or None when unreachable."""
    sols = ik_all(base_from_tcp, q_near, flange_from_tcp, lower, upper)
    return sols[0] if len(sols) else None


class LineIKError(CellError):
    """A straight TCP line that the arm cannot follow; the message says where and why."""


def line_ik_path(
    q0: ArrayLike,
    base_from_start: NDArray[np.float64],
    base_from_goal: NDArray[np.float64],
    flange_from_tcp: NDArray[np.float64] = FLANGE_FROM_TCP,
    *,
    pos_step: float,
    ang_step: float,
    max_jump: float,
    lower: ArrayLike = JOINT_LOWER,
    upper: ArrayLike = JOINT_UPPER,
) -> NDArray[np.float64]:
    """Joints along the straight TCP line start → goal (orientation slerped), as moveL follows it:
    one IK solution every `pos_step` metres / `ang_step` radians, each nearest the previous one.
    Raises LineIKError where there is no solution or a joint jumps more than `max_jump` rad."""
    p0, p1 = base_from_start[:3, 3], base_from_goal[:3, 3]
    r0, r1 = quat_from_matrix(base_from_start), quat_from_matrix(base_from_goal)
    dist = float(np.linalg.norm(p1 - p0))
    n = max(2, int(math.ceil(max(dist / pos_step, quat_angle(r0, r1) / ang_step))))
    path = [np.asarray(q0, dtype=np.float64)]
    for i in range(1, n + 1):
        s = i / n
        t = np.eye(4)
        t[:3, :3] = matrix_from_quat(quat_slerp(r0, r1, s))
        t[:3, 3] = p0 + s * (p1 - p0)
        q = ik(t, path[-1], flange_from_tcp, lower, upper)
        if q is None:
            where = "the target" if i == n else f"{100 * s:.0f}% along the line"
            raise LineIKError(f"no IK solution at {where} (x={t[:3, 3].round(4).tolist()})")
        jump = float(np.abs(q - path[-1]).max())
        if jump > max_jump:
            raise LineIKError(
                f"the line passes a singularity or a configuration change {100 * s:.0f}% along it "
                f"(joint jump {jump:.2f} rad)"
            )
        path.append(q)
    return np.array(path)


# --- rotations: xyzw quaternions, rotation vectors, matrices -------------------------------------


def quat_normalize(q: ArrayLike) -> NDArray[np.float64]:
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if q.shape != (4,) or not n > 0:
        raise CellError(f"quaternion must be a non-zero (4,) xyzw, got {q!r}")
    return q / n


def matrix_from_quat(q: ArrayLike) -> NDArray[np.float64]:
    """(3,3) rotation from an xyzw quaternion (normalised first)."""
    x, y, z, w = quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(r: ArrayLike) -> NDArray[np.float64]:
    """xyzw quaternion with w >= 0 from a (3,3) rotation (Shepperd's method, stable near pi)."""
    m = np.asarray(r, dtype=np.float64)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    qa = np.array(q)
    qa /= np.linalg.norm(qa)
    return -qa if qa[3] < 0 else qa


def quat_from_rotvec(rv: ArrayLike) -> NDArray[np.float64]:
    rv = np.asarray(rv, dtype=np.float64)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = rv / angle
    return np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])


def rotvec_from_quat(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation vector (axis * angle, angle in [0, pi]) as ur_rtde's rx ry rz."""
    x, y, z, w = quat_normalize(q)
    if w < 0:  # same rotation, angle <= pi
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * math.atan2(s, w)
    return np.array([x, y, z]) / s * angle


def matrix_from_rotvec(rv: ArrayLike) -> NDArray[np.float64]:
    return matrix_from_quat(quat_from_rotvec(rv))


def rotvec_from_matrix(r: ArrayLike) -> NDArray[np.float64]:
    return rotvec_from_quat(quat_from_matrix(r))


def quat_multiply(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Hamilton product a*b of xyzw quaternions (apply b first, then a)."""
    ax, ay, az, aw = np.asarray(a, dtype=np.float64)
    bx, by, bz, bw = np.asarray(b, dtype=np.float64)
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_slerp(a: ArrayLike, b: ArrayLike, t: float) -> NDArray[np.float64]:
    a, b = quat_normalize(a), quat_normalize(b)
    d = float(np.dot(a, b))
    if d < 0:  # take the short way round
        b, d = -b, -d
    if d > 0.9995:
        return quat_normalize(a + t * (b - a))
    th = math.acos(d)
    return (math.sin((1 - t) * th) * a + math.sin(t * th) * b) / math.sin(th)


def quat_angle(a: ArrayLike, b: ArrayLike) -> float:
    """Angle in [0, pi] of the rotation between two quaternions."""
    d = abs(float(np.dot(quat_normalize(a), quat_normalize(b))))
    return 2.0 * math.acos(min(1.0, d))


# --- poses ---------------------------------------------------------------------------------------


def matrix_from_pose(pose: ArrayLike) -> NDArray[np.float64]:
    """4x4 from [x y z qx qy qz qw]."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (7,):
        raise CellError(f"pose must be [x y z qx qy qz qw] (7,), got shape {p.shape}")
    t = np.eye(4)
    t[:3, :3] = matrix_from_quat(p[3:])
    t[:3, 3] = p[:3]
    return t


def pose_from_matrix(t: ArrayLike) -> NDArray[np.float64]:
    """[x y z qx qy qz qw] from a 4x4."""
    t = np.asarray(t, dtype=np.float64)
    return np.concatenate([t[:3, 3], quat_from_matrix(t[:3, :3])])


def ur_pose_from_matrix(t: ArrayLike) -> NDArray[np.float64]:
    """ur_rtde's [x y z rx ry rz] from a 4x4."""
    t = np.asarray(t, dtype=np.float64)
    return np.concatenate([t[:3, 3], rotvec_from_matrix(t[:3, :3])])


def matrix_from_ur_pose(pose: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (6,):
        raise CellError(f"UR pose must be [x y z rx ry rz] (6,), got shape {p.shape}")
    t = np.eye(4)
    t[:3, :3] = matrix_from_rotvec(p[3:])
    t[:3, 3] = p[:3]
    return t


def is_rigid(t: ArrayLike, tol: float = 1e-4) -> tuple[bool, str]:
    """(ok, why) for a 4x4 rigid transform: orthonormal rotation with det +1, last row 0 0 0 1."""
    a = np.asarray(t, dtype=np.float64)
    if a.shape != (4, 4):
        return False, f"shape {a.shape}"
    if not np.all(np.isfinite(a)):
        return False, "non-finite entries"
    if not np.allclose(a[3], [0, 0, 0, 1], atol=tol):
        return False, f"last row {a[3].tolist()}"
    r = a[:3, :3]
    det = float(np.linalg.det(r))
    if abs(det - 1.0) > 10 * tol:
        return False, f"det {det:.4g}"
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > 10 * tol:
        return False, f"rotation not orthonormal (max |R^T R - I| {err:.3g})"
    return True, ""
