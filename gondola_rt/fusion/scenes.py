"""Analytic synthetic RGB-D scenes: a table cell with objects and a robot arm, ray cast in numpy.

Used by the fusion tests, the demo and the benchmark. Everything is exact geometry (planes, boxes,
vertical cylinders, capsules), so a test can check fused points against the true surfaces.

World = robot base frame, z up, metres; the table top is the plane z = `table_top` (0.0), and
`table_height` is the crop height used by fusion (table top + 1 cm, as the real cell's
`TABLE_HEIGHT = 0.01`: uint16 millimetre depth puts table points up to ~0.5 mm above the plane).
The robot stands at the origin and reaches towards -x, where the workspace box lies
(x in [-0.60, 0.20], y in [-0.54, 0.54], z in [0, 0.75], as the real UR5 cell).

The robot's rendered geometry *is* its collision geometry (capsules and boxes, uninflated); the
`robot_*` arrays describe it in the layout `gondola_rt._core.RobotModel` takes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from gondola_rt.errors import SceneError
from gondola_rt.labels import Label

SHAPE_CAPSULE = 0  # same codes as gondola_rt._core.SHAPE_CAPSULE / SHAPE_BOX
SHAPE_BOX = 1


_NEAR = 0.02  # hits closer than this to the camera are ignored (near clip plane), metres
_DEPTH_SCALE = 0.001  # RealSense native: uint16 millimetres

WORKSPACE_MIN = (-0.60, -0.54, 0.0)
WORKSPACE_MAX = (0.20, 0.54, 0.75)
TABLE_TOP = 0.0
TABLE_HEIGHT = 0.01


@dataclass(frozen=True, eq=False)
class Primitive:
    """One rendered solid. Its local frame is `world_from_local`; `size` depends on `kind`:

    "box": half extents along local x y z; "cylinder": (radius, half_height, 0) along local z
    (rendered as vertical: only the translation of the pose is used, and transforms keep z up);
    "capsule": (radius, half_length, 0) along local z; "plane": infinite plane z_local = 0.
    """

    name: str
    kind: str
    world_from_local: np.ndarray
    size: np.ndarray
    label: int
    colour: tuple[int, int, int]


@dataclass(frozen=True, eq=False, repr=False)
class Scene:
    depth: np.ndarray  # (K,H,W) uint16, times depth_scale = metres, 0 = no reading
    depth_scale: np.ndarray  # (K,) float64
    rgb: np.ndarray  # (K,H,W,3) uint8
    labels: np.ndarray  # (K,H,W) uint8: 0, 2 (object), 3 (target location)
    intrinsics: np.ndarray  # (K,4) float64 fx fy cx cy
    world_from_camera: np.ndarray  # (K,4,4) float64, OpenCV camera frame
    world_from_link: np.ndarray  # (L,4,4) float64
    robot_kind: np.ndarray  # (L,) uint8
    robot_link_from_shape: np.ndarray  # (L,4,4) float64
    robot_size: np.ndarray  # (L,3) float64
    robot_gripper: np.ndarray  # (L,) bool
    robot_padding: np.ndarray  # (L,) float64
    robot_scale: np.ndarray  # (L,) float64
    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    table_height: float
    name: str
    table_top: float = TABLE_TOP
    camera_names: tuple[str, ...] = ()
    primitives: tuple[Primitive, ...] = field(default=())  # everything rendered, robot included

    def __repr__(self) -> str:
        return f"Scene({self.name!r})"

    @property
    def num_views(self) -> int:
        return int(self.depth.shape[0])

    def robot_arrays(self) -> dict:
        """Keyword arguments for `gondola_rt._core.RobotModel(**scene.robot_arrays())`."""
        return dict(
            kind=self.robot_kind,
            link_from_shape=self.robot_link_from_shape,
            size=self.robot_size,
            gripper=self.robot_gripper,
            padding=self.robot_padding,
            scale=self.robot_scale,
        )

    def fuse_inputs(self) -> dict:
        """Keyword arguments for `Fuser.fuse(**scene.fuse_inputs())`."""
        return dict(
            depth=self.depth,
            intrinsics=self.intrinsics,
            world_from_camera=self.world_from_camera,
            labels=self.labels,
            rgb=self.rgb,
            depth_scale=self.depth_scale,
            world_from_link=self.world_from_link,
        )


# ----------------------------------------------------------------------------- transforms


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    t = np.eye(4)
    if rotation is not None:
        t[:3, :3] = rotation
    t[:3, 3] = translation
    return t


def _rigid_inverse(t: np.ndarray) -> np.ndarray:
    r = t[:3, :3]
    return _pose(r.T, -r.T @ t[:3, 3])


def _frame_with_z(axis: np.ndarray) -> np.ndarray:
    """A rotation whose third column is `axis` (unit)."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_from_camera for an OpenCV camera (x right, y down, z forward) at `eye`."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return _pose(np.stack([right, down, forward], axis=1), eye)


# ----------------------------------------------------------------------------- ray casting
# Rays are o + t * d with d = R @ ((u-cx)/fx, (v-cy)/fy, 1), so the ray parameter t of a hit is
# directly the camera-frame depth z. Every intersector returns t (inf where missed).


def _hit_plane(o, d, pose, size):
    # plane z_local = 0, seen from either side
    n = pose[:3, 2]
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((pose[:3, 3] - o) @ n) / denom
    return np.where(t > _NEAR, t, np.inf)


def _hit_box(o, d, pose, half):
    r = pose[:3, :3]
    ol = r.T @ (o - pose[:3, 3])
    dl = d @ r  # rows: R^T d
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1 = (-half - ol) * inv
        t2 = (half - ol) * inv
    lo, hi = np.fmin(t1, t2), np.fmax(t1, t2)  # fmin/fmax: NaN (ray in a slab plane) is ignored
    t_enter = np.fmax(np.fmax(lo[..., 0], lo[..., 1]), lo[..., 2])
    t_exit = np.fmin(np.fmin(hi[..., 0], hi[..., 1]), hi[..., 2])
    hit = (t_exit >= t_enter) & (t_enter > _NEAR)
    return np.where(hit, t_enter, np.inf)


def _hit_sphere(o, dn, centre, radius):
    # dn unit directions; returns distance along dn
    oc = o - centre
    b = dn @ oc
    c = oc @ oc - radius * radius
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    return np.where((disc >= 0.0) & (t > 0.0), t, np.inf)


def _hit_capsule(o, d, pose, size):
    radius, half = size[0], size[1]
    axis = pose[:3, 2]
    a = pose[:3, 3] - half * axis
    b = pose[:3, 3] + half * axis
    scale = np.linalg.norm(d, axis=-1)
    dn = d / scale[..., None]
    # infinite cylinder around the segment, accepted only between the end spheres
    ba = b - a
    oa = o - a
    baba = ba @ ba
    bard = dn @ ba
    baoa = ba @ oa
    rdoa = dn @ oa
    qa = baba - bard * bard
    qb = baba * rdoa - baoa * bard
    qc = baba * (oa @ oa) - baoa * baoa - radius * radius * baba
    disc = qb * qb - qa * qc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_body = (-qb - np.sqrt(disc)) / qa
    y = baoa + t_body * bard
    body_ok = (disc >= 0.0) & (qa > 1e-12) & (y > 0.0) & (y < baba) & (t_body > 0.0)
    t = np.where(body_ok, t_body, np.inf)
    t = np.minimum(t, _hit_sphere(o, dn, a, radius))
    t = np.minimum(t, _hit_sphere(o, dn, b, radius))
    t = t / scale  # distance -> depth
    return np.where(t > _NEAR, t, np.inf)


def _hit_cylinder(o, d, pose, size):
    radius, half = size[0], size[1]
    c = pose[:3, 3]
    z0, z1 = c[2] - half, c[2] + half
    ox, oy = o[0] - c[0], o[1] - c[1]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    qa = dx * dx + dy * dy
    qb = ox * dx + oy * dy
    qc = ox * ox + oy * oy - radius * radius
    disc = qb * qb - qa * qc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-qb - np.sqrt(disc)) / qa
        z = o[2] + t_side * dz
        side_ok = (disc >= 0.0) & (qa > 0.0) & (z >= z0) & (z <= z1) & (t_side > _NEAR)
        t = np.where(side_ok, t_side, np.inf)
        for zc in (z0, z1):  # caps
            tc = (zc - o[2]) / dz
            px, py = ox + tc * dx, oy + tc * dy
            cap_ok = (tc > _NEAR) & (px * px + py * py <= radius * radius)
            t = np.minimum(t, np.where(cap_ok, tc, np.inf))
    return t


_INTERSECT = {"plane": _hit_plane, "box": _hit_box, "capsule": _hit_capsule, "cylinder": _hit_cylinder}


def _bounding_sphere(p: Primitive) -> tuple[np.ndarray, float] | None:
    c = p.world_from_local[:3, 3]
    s = np.asarray(p.size, dtype=np.float64)
    if p.kind == "plane":
        return None
    if p.kind == "box":
        return c, float(np.linalg.norm(s))
    return c, float(s[0] + s[1]) if p.kind == "capsule" else float(np.hypot(s[0], s[1]))


def _pixel_window(sphere, camera_from_world, k, height, width):
    """Conservative (v0, v1, u0, u1) window containing the sphere's image, or None if unseen."""
    if sphere is None:
        return 0, height, 0, width
    centre, radius = sphere
    c = camera_from_world[:3, :3] @ centre + camera_from_world[:3, 3]
    fx, fy, cx, cy = k
    if c[2] + radius <= _NEAR:
        return None
    if c[2] - radius <= _NEAR:
        return 0, height, 0, width
    zs = np.array([c[2] - radius, c[2] + radius])
    us = fx * (c[0] + np.array([-radius, radius]))[:, None] / zs[None, :] + cx
    vs = fy * (c[1] + np.array([-radius, radius]))[:, None] / zs[None, :] + cy
    u0, u1 = max(int(np.floor(us.min())), 0), min(int(np.ceil(us.max())) + 1, width)
    v0, v1 = max(int(np.floor(vs.min())), 0), min(int(np.ceil(vs.max())) + 1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def render_view(primitives, intrinsics, world_from_camera, height, width):
    """Ray cast one view: returns depth in metres (H,W) float64 (inf = no hit) and primitive ids."""
    fx, fy, cx, cy = intrinsics
    u = (np.arange(width, dtype=np.float64) - cx) / fx
    v = (np.arange(height, dtype=np.float64) - cy) / fy
    cam_dirs = np.empty((height, width, 3))
    cam_dirs[..., 0] = u[None, :]
    cam_dirs[..., 1] = v[:, None]
    cam_dirs[..., 2] = 1.0
    rotation = world_from_camera[:3, :3]
    dirs = cam_dirs @ rotation.T
    origin = world_from_camera[:3, 3]
    camera_from_world = _rigid_inverse(world_from_camera)

    depth = np.full((height, width), np.inf)
    ids = np.full((height, width), -1, dtype=np.int32)
    for i, p in enumerate(primitives):
        window = _pixel_window(_bounding_sphere(p), camera_from_world, intrinsics, height, width)
        if window is None:
            continue
        v0, v1, u0, u1 = window
        t = _INTERSECT[p.kind](origin, dirs[v0:v1, u0:u1], p.world_from_local, np.asarray(p.size))
        sub_depth, sub_ids = depth[v0:v1, u0:u1], ids[v0:v1, u0:u1]
        nearer = t < sub_depth  # nearest hit wins
        sub_depth[nearer] = t[nearer]
        sub_ids[nearer] = i
    return depth, ids


# ----------------------------------------------------------------------------- scene content


def _robot_primitives() -> tuple[list[Primitive], np.ndarray, np.ndarray]:
    """A UR5-like arm of 6 capsules reaching over the table, plus an RG6-like gripper of 3 boxes.

    Returns the primitives, world_from_link (L,4,4) and link_from_shape (L,4,4). Link frames sit
    at the joint (segment start), twisted about the shape axis, so link_from_shape is not trivial.
    """
    grey, dark = (190, 192, 198), (45, 45, 50)
    joints = np.array(
        [
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.09],
            [0.0, -0.13, 0.09],
            [-0.30, -0.13, 0.45],
            [-0.50, -0.10, 0.28],
            [-0.50, 0.0, 0.28],
            [-0.50, 0.0, 0.205],
        ]
    )
    radii = [0.060, 0.055, 0.050, 0.040, 0.035, 0.035]
    prims, world_from_link, link_from_shape = [], [], []
    for i, r in enumerate(radii):
        a, b = joints[i], joints[i + 1]
        half = 0.5 * float(np.linalg.norm(b - a))
        world_from_shape = _pose(_frame_with_z(b - a), 0.5 * (a + b))
        shape_in_link = _pose(_rot_z(0.4 + 0.3 * i), (0.0, 0.0, half))  # joint at segment start
        prims.append(Primitive(f"arm{i}", "capsule", world_from_shape, np.array([r, half, 0.0]), 0, grey))
        world_from_link.append(world_from_shape @ _rigid_inverse(shape_in_link))
        link_from_shape.append(shape_in_link)

    flange = joints[-1]
    tool_rotation = _rot_z(0.15)  # fingers close along (roughly) world y
    boxes = [
        ("palm", (0.0, 0.0, -0.030), (0.030, 0.060, 0.030)),
        ("finger_left", (0.0, 0.045, -0.095), (0.010, 0.008, 0.035)),
        ("finger_right", (0.0, -0.045, -0.095), (0.010, 0.008, 0.035)),
    ]
    world_from_tool = _pose(tool_rotation, flange)
    for name, offset, half in boxes:
        shape_in_link = _pose(None, offset)  # all gripper shapes hang off the tool flange frame
        world_from_shape = world_from_tool @ shape_in_link
        prims.append(Primitive(name, "box", world_from_shape, np.array(half), 0, dark))
        world_from_link.append(world_from_tool)
        link_from_shape.append(shape_in_link)
    return prims, np.array(world_from_link), np.array(link_from_shape)


_DISTRACTOR_COLOURS = [(60, 170, 80), (230, 190, 40), (150, 80, 170), (240, 130, 40), (90, 200, 210)]


def _table_primitives(rng: np.random.Generator) -> list[Primitive]:
    """The table, the floor, the object to grasp (label 2), the target (label 3), distractors."""
    prims = [
        Primitive("floor", "plane", _pose(None, (0.0, 0.0, -0.75)), np.zeros(3), 0, (95, 95, 100)),
        Primitive(
            "table", "box", _pose(None, (-0.30, 0.0, TABLE_TOP - 0.02)), np.array([0.65, 0.80, 0.02]), 0, (175, 140, 100)
        ),
    ]
    specs = [("object", "box", Label.OBJECT, (205, 30, 30)), ("target", "cylinder", Label.LOCATION, (40, 80, 205))]
    specs += [(f"distractor{i}", kind, Label.NO_MASK, _DISTRACTOR_COLOURS[i]) for i, kind in enumerate(["box", "cylinder", "cylinder"])]

    placed: list[tuple[float, float, float]] = []  # (x, y, footprint radius), avoids overlaps
    for name, kind, label, colour in specs:
        if name == "target":
            radius, half_h = rng.uniform(0.055, 0.075), rng.uniform(0.010, 0.015)  # a flat plate
            half = None
        elif kind == "box":
            half = rng.uniform([0.020, 0.020, 0.020], [0.040, 0.045, 0.050])
            radius = float(np.hypot(half[0], half[1]))
        else:
            radius, half_h = rng.uniform(0.020, 0.040), rng.uniform(0.030, 0.090)
        for _ in range(1000):
            x, y = rng.uniform(-0.55, -0.12), rng.uniform(-0.42, 0.42)
            clear_of_base = np.hypot(x, y) > radius + 0.12
            if clear_of_base and all(np.hypot(x - px, y - py) > radius + pr + 0.03 for px, py, pr in placed):
                break
        placed.append((x, y, radius))
        if kind == "box":
            pose = _pose(_rot_z(rng.uniform(-np.pi, np.pi)), (x, y, TABLE_TOP + half[2]))
            prims.append(Primitive(name, "box", pose, half, label, colour))
        else:
            pose = _pose(None, (x, y, TABLE_TOP + half_h))
            prims.append(Primitive(name, "cylinder", pose, np.array([radius, half_h, 0.0]), label, colour))
    return prims


def _cameras(layout: str):
    """(names, intrinsics (K,4), world_from_camera (K,4,4), height, width) of a layout."""
    target = (-0.32, 0.0, 0.05)
    if layout == "d435x3":
        names = ("front_left", "front_right", "top")
        poses = [
            look_at((-1.15, 0.62, 0.62), target),
            look_at((-1.15, -0.62, 0.62), target),
            look_at((-0.05, 0.02, 1.05), (-0.36, 0.0, 0.0)),
        ]
        intrinsics = [[612.3, 611.8, 320.4, 239.6], [611.7, 612.1, 319.8, 240.3], [612.0, 612.4, 320.1, 240.0]]
        return names, np.array(intrinsics), np.array(poses), 480, 640
    if layout == "gembench4":
        f = 128.0 / np.tan(np.radians(30.0))  # RLBench 60 degree field of view at 256 px: ~221.7
        names = ("front", "left_shoulder", "right_shoulder", "wrist")
        poses = [
            look_at((-1.35, 0.0, 0.55), target),
            look_at((0.05, 0.50, 0.62), (-0.38, 0.0, 0.0)),
            look_at((0.05, -0.50, 0.62), (-0.38, 0.0, 0.0)),
            look_at((-0.44, 0.0, 0.24), (-0.40, 0.0, 0.0)),  # on the wrist, fingers at the image edge
        ]
        # cx = cy = 127.5: the optical axis between pixels, so no pixel column back-projects exactly
        # onto the y = 0 plane (a voxel face), which would make voxelisation rounding-sensitive.
        return names, np.array([[f, f, 127.5, 127.5]] * 4), np.array(poses), 256, 256
    raise SceneError(f"layout must be 'd435x3' or 'gembench4', got {layout!r}")


def _render(primitives, intrinsics, world_from_camera, height, width, seed, holes, noise_m):
    k = len(intrinsics)
    depth_m = np.empty((k, height, width))
    ids = np.empty((k, height, width), dtype=np.int32)
    for i in range(k):
        depth_m[i], ids[i] = render_view(primitives, intrinsics[i], world_from_camera[i], height, width)
    # separate streams so that holes / noise never move the objects
    noise_rng, hole_rng = (np.random.default_rng([seed, stream]) for stream in (1, 2))
    hit = np.isfinite(depth_m)
    if noise_m > 0.0:
        depth_m = depth_m + noise_rng.normal(0.0, noise_m, depth_m.shape)
    mm = np.where(hit, np.rint(depth_m / _DEPTH_SCALE), 0.0)
    mm[(mm < 0) | (mm > 65535)] = 0
    depth = mm.astype(np.uint16)
    if holes > 0.0:
        depth[hole_rng.random(depth.shape) < holes] = 0

    colours = np.array([p.colour for p in primitives] + [(0, 0, 0)], dtype=np.uint8)  # id -1: black sky
    label_of = np.array([p.label for p in primitives] + [0], dtype=np.uint8)
    return depth, colours[ids], label_of[ids]


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation of (K,H,W) masks by a (2r+1)^2 square, by shifted ORs."""
    padded = np.pad(mask, ((0, 0), (radius, radius), (radius, radius)))
    h, w = mask.shape[1:]
    out = np.zeros_like(mask)
    for dv in range(2 * radius + 1):
        for du in range(2 * radius + 1):
            out |= padded[:, dv : dv + h, du : du + w]
    return out


def _add_mask_errors(labels: np.ndarray, seed: int) -> np.ndarray:
    """Mask errors as a segmenter makes them: masks bleed 2 px over their edges (onto whatever
    lies behind), and each view gets two false-positive blobs per label somewhere else."""
    rng = np.random.default_rng([seed, 3])
    out = labels.copy()
    k, h, w = labels.shape
    vv, uu = np.mgrid[0:h, 0:w]
    for value in (Label.OBJECT, Label.LOCATION):
        bleed = _dilate(labels == value, 2) & (out == 0)
        for view in range(k):
            for _ in range(2):
                cv, cu, r = rng.integers(0, h), rng.integers(0, w), rng.integers(3, 7)
                bleed[view] |= ((vv - cv) ** 2 + (uu - cu) ** 2 <= r * r) & (out[view] == 0)
        out[bleed] = value
    return out


def make_scene(
    layout: str = "d435x3", seed: int = 0, *, holes: float = 0.02, noise_m: float = 0.0, mask_errors: bool = False
) -> Scene:
    """A seeded table scene for `layout` ("d435x3": 3x640x480 RealSense cell; "gembench4": 4x256x256).

    `holes`: fraction of pixels with no depth reading; `noise_m`: Gaussian depth noise (metres);
    `mask_errors`: labels bleed over edges and gain false-positive blobs (what DBSCAN cleans up).
    """
    names, intrinsics, world_from_camera, height, width = _cameras(layout)
    rng = np.random.default_rng([seed, 0])
    robot_prims, world_from_link, link_from_shape = _robot_primitives()
    prims = tuple(_table_primitives(rng) + robot_prims)
    depth, rgb, labels = _render(prims, intrinsics, world_from_camera, height, width, seed, holes, noise_m)
    if mask_errors:
        labels = _add_mask_errors(labels, seed)

    num_links = len(robot_prims)
    return Scene(
        depth=depth,
        depth_scale=np.full(len(names), _DEPTH_SCALE),
        rgb=rgb,
        labels=labels,
        intrinsics=intrinsics,
        world_from_camera=world_from_camera,
        world_from_link=world_from_link,
        robot_kind=np.array([SHAPE_CAPSULE if p.kind == "capsule" else SHAPE_BOX for p in robot_prims], dtype=np.uint8),
        robot_link_from_shape=link_from_shape,
        robot_size=np.array([p.size for p in robot_prims], dtype=np.float64),
        robot_gripper=np.array([p.kind == "box" for p in robot_prims]),
        robot_padding=np.full(num_links, 0.01),
        robot_scale=np.ones(num_links),
        workspace_min=WORKSPACE_MIN,
        workspace_max=WORKSPACE_MAX,
        table_height=TABLE_HEIGHT,
        name=f"{layout}/seed{seed}/holes{holes}/noise{noise_m}" + ("/mask_errors" if mask_errors else ""),
        table_top=TABLE_TOP,
        camera_names=names,
        primitives=prims,
    )


def transform_scene(scene: Scene, world2_from_world: np.ndarray) -> Scene:
    """The same scene seen from a new world frame: images unchanged, every pose left-multiplied.

    Only yaw rotations about z plus translations are accepted (ValueError otherwise), because the
    table crop `z > table_height` must stay a horizontal plane. The workspace box must stay
    axis-aligned: for yaw multiples of 90 degrees it maps exactly onto the moved box; for other yaws
    the new box is the axis-aligned bounding box of the moved box, i.e. larger, so a test comparing
    fusions must keep only the points inside the moved original box.
    """
    w = np.asarray(world2_from_world, dtype=np.float64)
    r = w[:3, :3]
    rigid = w.shape == (4, 4) and np.allclose(r.T @ r, np.eye(3), atol=1e-9) and np.allclose(w[3], [0, 0, 0, 1])
    if not rigid or not np.isclose(r[2, 2], 1.0, atol=1e-9):
        raise SceneError("world2_from_world must be a rigid yaw-about-z rotation plus a translation")
    lo, hi = np.array(scene.workspace_min), np.array(scene.workspace_max)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    moved = corners @ r.T + w[:3, 3]
    dz = float(w[2, 3])
    prims = tuple(replace(p, world_from_local=w @ p.world_from_local) for p in scene.primitives)
    return replace(
        scene,
        world_from_camera=w @ scene.world_from_camera,
        world_from_link=w @ scene.world_from_link,
        workspace_min=tuple(float(c) for c in moved.min(axis=0)),
        workspace_max=tuple(float(c) for c in moved.max(axis=0)),
        table_height=scene.table_height + dz,
        table_top=scene.table_top + dz,
        name=f"{scene.name}/moved",
        primitives=prims,
    )
