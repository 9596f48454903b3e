"""The pybullet world of the stand-in cell: floor, table, the UR5 + RG6, and named task objects.

One `SimCell` owns one pybullet DIRECT client (so several cells can live in one process) and
a registry of named objects, so segmentation ids map back to names for ground-truth masks.
Tasks build their scenes with `add_box`, `add_cylinder`, `add_sphere`, `add_compound` and
`add_articulated` (with `add_button`, `add_drawer` and `add_hinged_lid` built on it).

Sizes are full extents in metres (a 4 cm cube is `size=(0.04, 0.04, 0.04)`); positions and
orientations ([x y z], [qx qy qz qw]) are in the world (robot base) frame; colours RGBA 0..1.
Physics runs at a fixed 1/240 s step and never sleeps: `step()` is as fast as bullet is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import SceneError, SimError
from gondola_rt.cell import Cell
from gondola_rt.cell.kinematics import JOINT_NAMES
from gondola_rt.cell.robot_shapes import FINGER_JOINTS, RobotPoser, parse_urdf, robot_shapes

TIME_STEP = 1.0 / 240.0
# pybullet's velocity-constraint motors need headroom over the UR's rated joint torques
ARM_EFFORT_SCALE = 4.0
Vec3 = Sequence[float]
Quat = Sequence[float]
Color = Sequence[float]
IDENTITY_QUAT = (0.0, 0.0, 0.0, 1.0)


def _pybullet():
    try:
        import pybullet
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("the pybullet stand-in needs pybullet: pip install 'gondola-rt[sim]'") from e
    return pybullet


@dataclass(frozen=True)
class Part:
    """One primitive of a body or link, in that body/link's frame.

    size: box (x, y, z) full extents; cylinder (radius, height) along z; sphere (radius,).
    """

    shape: str
    size: Sequence[float]
    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: Quat = IDENTITY_QUAT
    color: Color = (0.6, 0.6, 0.6, 1.0)

    def __post_init__(self) -> None:
        n = {"box": 3, "cylinder": 2, "sphere": 1}.get(self.shape)
        if n is None:
            raise SceneError(f"Part.shape must be 'box', 'cylinder' or 'sphere' (got {self.shape!r})")
        if len(self.size) != n or not all(s > 0 for s in self.size):
            raise SceneError(f"Part.size for a {self.shape} must be {n} positive numbers (got {tuple(self.size)})")
        if len(self.color) not in (3, 4):
            raise SceneError(f"Part.color must be RGB or RGBA in 0..1 (got {tuple(self.color)})")


@dataclass(frozen=True)
class ArticulatedLink:
    """A link of an articulated object, joined to `parent` (None = the base).

    position/orientation: the joint (= link) frame in the parent's frame. joint: 'fixed',
    'prismatic' or 'revolute' along/about `axis` (in the link frame) within `limits`.
    friction: joint friction force (N) or torque (N m). spring: (rest position, max force) of a
    position motor that pulls the joint back (a button's spring).
    """

    name: str
    parts: Sequence[Part]
    parent: str | None = None
    joint: str = "fixed"
    axis: Vec3 = (0.0, 0.0, 1.0)
    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: Quat = IDENTITY_QUAT
    limits: tuple[float, float] | None = None
    mass: float = 0.2
    friction: float = 0.0
    spring: tuple[float, float] | None = None


@dataclass(frozen=True)
class SimObject:
    """A named thing in the scene. link None = the whole body; -1 = its base; >= 0 a link."""

    name: str
    body: int
    link: int | None
    kind: str
    color: tuple[float, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)


def _rgba(c: Color) -> list[float]:
    c = list(c)
    return c + [1.0] if len(c) == 3 else c


class SimCell:
    """The stand-in cell built from a `Cell`: a fixed-base UR5 + RG6 on a table at table_height."""

    def __init__(
        self,
        cell: Cell,
        *,
        time_step: float = TIME_STEP,
        solver_iterations: int = 100,
        table_size: tuple[float, float] = (1.5, 1.6),
        table_center_xy: tuple[float, float] = (0.4, 0.0),
    ) -> None:
        self.p = p = _pybullet()
        self.cell = cell
        self.time_step = float(time_step)
        self.client = p.connect(p.DIRECT)
        self._objects: dict[str, SimObject] = {}
        self._by_body: dict[int, list[SimObject]] = {}
        self.sim_time = 0.0
        self._step_hooks: list = []
        self._reset_hooks: list = []
        cid = self.client
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.time_step, numSolverIterations=solver_iterations,
            numSubSteps=0, physicsClientId=cid,
        )
        th = cell.table_height
        # the floor is far below so every camera ray hits something, as in a real room
        self.floor = self._static_box("floor", (6.0, 6.0, 0.02), (0.4, 0.0, th - 0.76), (0.42, 0.42, 0.45, 1))
        tx, ty = table_size
        self.table = self._static_box(
            "table", (tx, ty, 0.04), (table_center_xy[0], table_center_xy[1], th - 0.02), (0.78, 0.72, 0.62, 1),
            friction=0.6,
        )
        self._load_robot()

    # --- robot -------------------------------------------------------------------------------
    def _load_robot(self) -> None:
        p, cid = self.p, self.client
        urdf = self.cell.robot.urdf
        self.description = parse_urdf(urdf)
        self.shapes = robot_shapes(self.description, self.cell.self_filter)
        self.poser = RobotPoser(self.description, self.shapes.link_names)
        flags = p.URDF_USE_INERTIA_FROM_FILE
        self.robot = p.loadURDF(str(urdf), basePosition=(0, 0, 0), useFixedBase=True, flags=flags,
                                physicsClientId=cid)
        self.joint_index: dict[str, int] = {}
        self.link_index: dict[str, int] = {self.description.root: -1}
        for j in range(p.getNumJoints(self.robot, physicsClientId=cid)):
            info = p.getJointInfo(self.robot, j, physicsClientId=cid)
            self.joint_index[info[1].decode()] = j
            self.link_index[info[12].decode()] = j
        missing = [n for n in JOINT_NAMES + FINGER_JOINTS if n not in self.joint_index]
        if missing:
            raise SimError(f"{urdf}: the robot lacks joint(s) {missing}")
        self.arm_joints = [self.joint_index[n] for n in JOINT_NAMES]
        self.finger_joints = [self.joint_index[n] for n in FINGER_JOINTS]
        self.tcp_link = self.link_index[self.cell.robot.tcp_link]
        self._register(SimObject("robot", self.robot, None, "robot"))
        for name, idx in self.link_index.items():
            self._register(SimObject(f"robot/{name}", self.robot, idx, "robot_link"))
        self.reset_robot(self.cell.robot.home_joints, self.cell.gripper.width_max)

    def reset_robot(self, joints: Sequence[float], gripper_width: float | None = None) -> None:
        """Teleport the robot (for episode resets only) and hold it there."""
        p, cid = self.p, self.client
        q = np.asarray(joints, dtype=np.float64)
        for j, v in zip(self.arm_joints, q):
            p.resetJointState(self.robot, j, float(v), 0.0, physicsClientId=cid)
        if gripper_width is not None:
            for j in self.finger_joints:
                p.resetJointState(self.robot, j, float(gripper_width) / 2, 0.0, physicsClientId=cid)
        # hold the pose until a driver takes over (a robot without SimArm must not sag)
        arm_forces = [ARM_EFFORT_SCALE * max(self.description.joint(n).effort, 1.0) for n in JOINT_NAMES]
        p.setJointMotorControlArray(self.robot, self.arm_joints, p.POSITION_CONTROL, targetPositions=q.tolist(),
                                    forces=arm_forces, physicsClientId=cid)
        half = self.gripper_width() / 2
        p.setJointMotorControlArray(self.robot, self.finger_joints, p.POSITION_CONTROL,
                                    targetPositions=[half, half], forces=[self.cell.gripper.default_force] * 2,
                                    physicsClientId=cid)
        for hook in list(self._reset_hooks):
            hook(q, gripper_width)

    def reset(self) -> None:
        """Between episodes: remove the task objects, robot back home with the gripper open."""
        self.clear_objects()
        self.reset_robot(self.cell.robot.home_joints, self.cell.gripper.width_max)

    def add_reset_hook(self, hook) -> None:
        """Drivers register a callback (joints, width) to re-aim their motors after reset_robot."""
        self._reset_hooks.append(hook)

    def robot_joints(self) -> NDArray[np.float64]:
        states = self.p.getJointStates(self.robot, self.arm_joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def robot_joint_velocities(self) -> NDArray[np.float64]:
        states = self.p.getJointStates(self.robot, self.arm_joints, physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def finger_positions(self) -> NDArray[np.float64]:
        states = self.p.getJointStates(self.robot, self.finger_joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def gripper_width(self) -> float:
        return float(self.finger_positions().sum())

    def world_from_link(self) -> NDArray[np.float64]:
        """(L,4,4) self-filter link poses from the measured joints (same maths as the real robot)."""
        return self.poser.world_from_link(self.robot_joints(), self.gripper_width())

    def link_pose(self, link: str) -> NDArray[np.float64]:
        """world_from_link (4,4) of any URDF link from the measured joints, via the URDF tree."""
        frames = self.poser.all_links(self.robot_joints(), self.gripper_width())
        if link not in frames:
            raise KeyError(f"the robot has no link {link!r}")
        return frames[link]

    # --- stepping ------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance the physics n fixed steps (no sleeping: as fast as bullet runs)."""
        p, cid = self.p, self.client
        for _ in range(int(n)):
            for hook in self._step_hooks:
                hook()
            p.stepSimulation(physicsClientId=cid)
            self.sim_time += self.time_step

    def add_step_hook(self, hook) -> None:
        """A callable run before every physics step (drivers stream joint targets through it)."""
        self._step_hooks.append(hook)

    def remove_step_hook(self, hook) -> None:
        if hook in self._step_hooks:
            self._step_hooks.remove(hook)

    def settle(self, seconds: float = 0.5) -> None:
        self.step(int(round(seconds / self.time_step)))

    # --- registry ------------------------------------------------------------------------------
    def _register(self, obj: SimObject) -> SimObject:
        if obj.name in self._objects:
            raise SimError(f"an object named {obj.name!r} already exists")
        self._objects[obj.name] = obj
        self._by_body.setdefault(obj.body, []).append(obj)
        return obj

    @property
    def objects(self) -> dict[str, SimObject]:
        return dict(self._objects)

    def object(self, name: str) -> SimObject:
        try:
            return self._objects[name]
        except KeyError:
            raise KeyError(f"no object {name!r} in the scene (have {sorted(self._objects)})") from None

    def body_id(self, name: str) -> int:
        return self.object(name).body

    def name_of(self, body: int, link: int | None = None) -> str | None:
        """The most specific registered name for a segmentation (body, link)."""
        objs = self._by_body.get(int(body), [])
        for o in objs:
            if link is not None and o.link == link:
                return o.name
        for o in objs:
            if o.link is None:
                return o.name
        return None

    def segmentation_ids(self, name: str) -> tuple[int, int | None]:
        """(body uid, link or None) to match in a segmentation buffer."""
        o = self.object(name)
        return o.body, o.link

    def remove(self, name: str) -> None:
        """Remove an object (with all its registered parts) from the scene."""
        o = self.object(name)
        if o.kind in ("robot", "robot_link", "table", "floor") or o.link is not None:
            raise SimError(f"{name!r} cannot be removed (only whole task objects can)")
        self.p.removeBody(o.body, physicsClientId=self.client)
        for other in self._by_body.pop(o.body, []):
            self._objects.pop(other.name, None)

    def clear_objects(self) -> None:
        """Remove every task object (between episodes); the robot, table and floor stay."""
        for name, o in list(self._objects.items()):
            if o.link is None and o.kind not in ("robot", "table", "floor") and name in self._objects:
                self.remove(name)

    # --- building bodies -------------------------------------------------------------------------
    def _shape_arrays(self, parts: Sequence[Part]) -> tuple[int, int]:
        p, cid = self.p, self.client
        types, half, radii, lengths, pos, orn, colors = [], [], [], [], [], [], []
        for part in parts:
            if part.shape == "box":
                types.append(p.GEOM_BOX)
                half.append([s / 2 for s in part.size])
                radii.append(0.0)
                lengths.append(0.0)
            elif part.shape == "cylinder":
                types.append(p.GEOM_CYLINDER)
                half.append([0.0, 0.0, 0.0])
                radii.append(float(part.size[0]))
                lengths.append(float(part.size[1]))
            else:
                types.append(p.GEOM_SPHERE)
                half.append([0.0, 0.0, 0.0])
                radii.append(float(part.size[0]))
                lengths.append(0.0)
            pos.append(list(part.position))
            orn.append(list(part.orientation))
            colors.append(_rgba(part.color))
        col = p.createCollisionShapeArray(
            types, radii=radii, halfExtents=half, lengths=lengths,
            collisionFramePositions=pos, collisionFrameOrientations=orn, physicsClientId=cid,
        )
        vis = p.createVisualShapeArray(
            types, radii=radii, halfExtents=half, lengths=lengths, visualFramePositions=pos,
            visualFrameOrientations=orn, rgbaColors=colors, physicsClientId=cid,
        )
        if col < 0 or vis < 0:
            raise SimError(f"pybullet could not create shapes for {parts}")
        return col, vis

    def _static_box(self, name: str, size: Vec3, position: Vec3, color: Color, friction: float = 0.8) -> int:
        col, vis = self._shape_arrays([Part("box", size, color=color)])
        body = self.p.createMultiBody(0.0, col, vis, list(position), physicsClientId=self.client)
        self.p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=self.client)
        self._register(SimObject(name, body, None, name, tuple(_rgba(color))))
        return body

    def _check_name(self, name: str) -> None:
        if not name or "/" in name:
            raise SimError(f"object names must be non-empty without '/' (got {name!r})")
        if name in self._objects:
            raise SimError(f"an object named {name!r} already exists")

    def _set_dynamics(self, body: int, link: int, friction: float, restitution: float = 0.0) -> None:
        self.p.changeDynamics(
            body, link, lateralFriction=friction, spinningFriction=0.002, rollingFriction=0.0001,
            restitution=restitution, physicsClientId=self.client,
        )

    def add_compound(
        self,
        name: str,
        parts: Sequence[Part],
        position: Vec3,
        orientation: Quat = IDENTITY_QUAT,
        mass: float = 0.1,
        fixed: bool = False,
        friction: float = 0.8,
        kind: str = "compound",
        **meta: Any,
    ) -> int:
        """A rigid body of several primitives (one segmentation id). Returns the body uid."""
        self._check_name(name)
        if not parts:
            raise SimError(f"{name!r}: a compound needs at least one part")
        col, vis = self._shape_arrays(parts)
        body = self.p.createMultiBody(
            0.0 if fixed else float(mass), col, vis, list(position), list(orientation),
            physicsClientId=self.client,
        )
        self._set_dynamics(body, -1, friction)
        color = tuple(_rgba(parts[0].color))
        self._register(SimObject(name, body, None, kind, color, dict(meta)))
        return body

    def add_box(
        self, name: str, size: Vec3, position: Vec3, orientation: Quat = IDENTITY_QUAT,
        color: Color = (0.8, 0.1, 0.1, 1.0), mass: float = 0.1, fixed: bool = False,
        friction: float = 0.8, **meta: Any,
    ) -> int:
        return self.add_compound(name, [Part("box", size, color=color)], position, orientation, mass, fixed,
                                 friction, kind="box", **meta)

    def add_cylinder(
        self, name: str, radius: float, height: float, position: Vec3, orientation: Quat = IDENTITY_QUAT,
        color: Color = (0.1, 0.6, 0.1, 1.0), mass: float = 0.1, fixed: bool = False,
        friction: float = 0.8, **meta: Any,
    ) -> int:
        return self.add_compound(name, [Part("cylinder", (radius, height), color=color)], position,
                                 orientation, mass, fixed, friction, kind="cylinder", **meta)

    def add_sphere(
        self, name: str, radius: float, position: Vec3, color: Color = (0.1, 0.1, 0.8, 1.0),
        mass: float = 0.05, fixed: bool = False, friction: float = 0.8, **meta: Any,
    ) -> int:
        return self.add_compound(name, [Part("sphere", (radius,), color=color)], position, IDENTITY_QUAT,
                                 mass, fixed, friction, kind="sphere", **meta)

    def add_articulated(
        self,
        name: str,
        base_parts: Sequence[Part],
        links: Sequence[ArticulatedLink],
        position: Vec3,
        orientation: Quat = IDENTITY_QUAT,
        base_mass: float = 0.0,
        friction: float = 0.8,
        kind: str = "articulated",
        **meta: Any,
    ) -> int:
        """A multibody with named links. Registers `name` (all of it), `name/base` and
        `name/<link>` for each link, so masks can pick a handle or a button cap alone."""
        p, cid = self.p, self.client
        self._check_name(name)
        names = [l.name for l in links]
        if len(set(names)) != len(names) or "base" in names or any("/" in n or not n for n in names):
            raise SimError(f"{name!r}: link names must be unique, non-empty, without '/', not 'base' ({names})")
        index = {n: i for i, n in enumerate(names)}
        jt = {"fixed": p.JOINT_FIXED, "prismatic": p.JOINT_PRISMATIC, "revolute": p.JOINT_REVOLUTE}
        bcol, bvis = self._shape_arrays(base_parts) if base_parts else (-1, -1)
        cols, viss, parents, types = [], [], [], []
        for l in links:
            if l.joint not in jt:
                raise SimError(f"{name}/{l.name}: joint must be fixed, prismatic or revolute (got {l.joint!r})")
            if l.parent is not None and (l.parent not in index or index[l.parent] >= index[l.name]):
                raise SimError(f"{name}/{l.name}: parent {l.parent!r} must be an earlier link (or None)")
            c, v = self._shape_arrays(l.parts)
            cols.append(c)
            viss.append(v)
            parents.append(0 if l.parent is None else index[l.parent] + 1)
            types.append(jt[l.joint])
        body = p.createMultiBody(
            baseMass=float(base_mass), baseCollisionShapeIndex=bcol, baseVisualShapeIndex=bvis,
            basePosition=list(position), baseOrientation=list(orientation),
            linkMasses=[float(l.mass) for l in links], linkCollisionShapeIndices=cols,
            linkVisualShapeIndices=viss, linkPositions=[list(l.position) for l in links],
            linkOrientations=[list(l.orientation) for l in links],
            linkInertialFramePositions=[[0, 0, 0]] * len(links),
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * len(links),
            linkParentIndices=parents, linkJointTypes=types,
            linkJointAxis=[list(l.axis) for l in links], physicsClientId=cid,
        )
        if body < 0:
            raise SimError(f"pybullet could not create the articulated object {name!r}")
        self._set_dynamics(body, -1, friction)
        for i, l in enumerate(links):
            self._set_dynamics(body, i, friction)
            if l.limits is not None:
                lo, hi = l.limits
                p.changeDynamics(body, i, jointLowerLimit=float(lo), jointUpperLimit=float(hi),
                                 jointLimitForce=1000.0, physicsClientId=cid)
            if l.joint != "fixed":
                # joint friction as a velocity motor towards 0 with a bounded force
                p.setJointMotorControl2(body, i, p.VELOCITY_CONTROL, targetVelocity=0.0,
                                        force=float(l.friction), physicsClientId=cid)
                if l.spring is not None:
                    rest, force = l.spring
                    p.setJointMotorControl2(body, i, p.POSITION_CONTROL, targetPosition=float(rest),
                                            force=float(force), positionGain=0.05, velocityGain=1.0,
                                            physicsClientId=cid)
        color = tuple(_rgba(base_parts[0].color)) if base_parts else ()
        self._register(SimObject(name, body, None, kind, color, dict(meta, links=names)))
        self._register(SimObject(f"{name}/base", body, -1, "part", color))
        for i, l in enumerate(links):
            self._register(SimObject(f"{name}/{l.name}", body, i, "part", tuple(_rgba(l.parts[0].color)),
                                     {"joint": l.joint, "limits": l.limits}))
        return body

    def add_button(
        self, name: str, position: Vec3, color: Color = (0.9, 0.1, 0.1, 1.0), radius: float = 0.025,
        travel: float = 0.01, base_color: Color = (0.25, 0.25, 0.28, 1.0), spring_force: float = 4.0,
        orientation: Quat = IDENTITY_QUAT,
    ) -> int:
        """A push button on the table: a fixed housing and a sprung cap (link `cap`) that travels
        down `travel` metres. `button_pressed(name)` tells whether it is pressed now."""
        h_base, h_cap = 0.02, 0.015
        base = [Part("box", (2.6 * radius, 2.6 * radius, h_base), (0, 0, h_base / 2), color=base_color)]
        cap = ArticulatedLink(
            "cap", [Part("cylinder", (radius, h_cap), color=color)], joint="prismatic", axis=(0, 0, 1),
            position=(0, 0, h_base + h_cap / 2), limits=(-travel, 0.0), mass=0.02,
            spring=(0.0, spring_force),
        )
        return self.add_articulated(name, base, [cap], position, orientation, kind="button", travel=travel)

    def button_pressed(self, name: str, fraction: float = 0.6) -> bool:
        o = self.object(name)
        travel = float(o.meta.get("travel", 0.01))
        return self.joint_position(name, "cap") <= -fraction * travel

    def add_drawer(
        self, name: str, position: Vec3, yaw: float = 0.0, size: Vec3 = (0.3, 0.3, 0.12),
        travel: float = 0.2, color: Color = (0.55, 0.4, 0.25, 1.0),
        handle_color: Color = (0.15, 0.15, 0.15, 1.0), friction: float = 2.0,
    ) -> int:
        """A cabinet (fixed) with one drawer (link `drawer`) that slides out along the cabinet's -x
        (towards the robot for yaw 0) up to `travel`; its handle is link `handle`."""
        sx, sy, sz = size
        t = 0.01  # wall thickness
        base = [
            Part("box", (sx, sy, t), (0, 0, t / 2), color=color),  # floor
            Part("box", (sx, sy, t), (0, 0, sz - t / 2), color=color),  # top
            Part("box", (sx, t, sz), (0, sy / 2 - t / 2, sz / 2), color=color),
            Part("box", (sx, t, sz), (0, -sy / 2 + t / 2, sz / 2), color=color),
            Part("box", (t, sy, sz), (sx / 2 - t / 2, 0, sz / 2), color=color),  # back
        ]
        dx, dy, dz = sx - 2 * t - 0.004, sy - 2 * t - 0.004, sz - 2 * t - 0.006
        front = tuple(c * 0.85 for c in color[:3]) + (1.0,)
        drawer_parts = [
            Part("box", (dx, dy, t), (0, 0, -dz / 2 + t / 2), color=color),
            Part("box", (dx, t, dz), (0, dy / 2 - t / 2, 0), color=color),
            Part("box", (dx, t, dz), (0, -dy / 2 + t / 2, 0), color=color),
            Part("box", (t, dy, dz), (dx / 2 - t / 2, 0, 0), color=color),
            Part("box", (t, dy, dz), (-dx / 2 + t / 2, 0, 0), color=front),  # front panel
        ]
        links = [
            ArticulatedLink("drawer", drawer_parts, joint="prismatic", axis=(-1, 0, 0),
                            position=(0.0, 0.0, sz / 2), limits=(0.0, travel), mass=0.3, friction=friction),
            ArticulatedLink("handle", [Part("box", (0.02, 0.1, 0.02), color=handle_color)], parent="drawer",
                            position=(-dx / 2 - 0.02, 0.0, 0.0), mass=0.05),
        ]
        orn = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        return self.add_articulated(name, base, links, position, orn, kind="drawer", travel=travel)

    def add_hinged_lid(
        self, name: str, position: Vec3, yaw: float = 0.0, size: Vec3 = (0.2, 0.2, 0.1),
        color: Color = (0.2, 0.4, 0.8, 1.0), lid_color: Color | None = None, max_angle: float = 2.0,
        friction: float = 0.2,
    ) -> int:
        """An open-top box (fixed) with a lid (link `lid`, with a `knob` link at its front) hinged on
        the box's back (+x) top edge; the lid opens by rotating up to `max_angle` rad."""
        sx, sy, sz = size
        t = 0.01
        base = [
            Part("box", (sx, sy, t), (0, 0, t / 2), color=color),
            Part("box", (sx, t, sz), (0, sy / 2 - t / 2, sz / 2), color=color),
            Part("box", (sx, t, sz), (0, -sy / 2 + t / 2, sz / 2), color=color),
            Part("box", (t, sy, sz), (sx / 2 - t / 2, 0, sz / 2), color=color),
            Part("box", (t, sy, sz), (-sx / 2 + t / 2, 0, sz / 2), color=color),
        ]
        lc = lid_color or color
        links = [
            # the lid frame is on the hinge; the lid plate extends towards -x
            ArticulatedLink("lid", [Part("box", (sx, sy, t), (-sx / 2, 0, t / 2), color=lc)], joint="revolute",
                            axis=(0, 1, 0), position=(sx / 2, 0, sz), limits=(0.0, max_angle), mass=0.1,
                            friction=friction),
            ArticulatedLink("knob", [Part("box", (0.02, 0.06, 0.02), color=(0.1, 0.1, 0.1, 1))], parent="lid",
                            position=(-sx - 0.01, 0.0, t / 2), mass=0.01),
        ]
        orn = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        return self.add_articulated(name, base, links, position, orn, kind="hinged_lid", max_angle=max_angle)

    # --- state queries for tasks ------------------------------------------------------------------
    def _link_index(self, name: str, link: str | None) -> tuple[int, int]:
        o = self.object(name if link is None else f"{name}/{link}")
        return o.body, (-1 if o.link is None else o.link)

    def object_pose(self, name: str) -> NDArray[np.float64]:
        """[x y z qx qy qz qw] of an object's base (or of a registered part's link frame)."""
        o = self.object(name)
        p, cid = self.p, self.client
        if o.link is None or o.link == -1:
            pos, orn = p.getBasePositionAndOrientation(o.body, physicsClientId=cid)
        else:
            st = p.getLinkState(o.body, o.link, computeForwardKinematics=True, physicsClientId=cid)
            pos, orn = st[4], st[5]
        return np.array(list(pos) + list(orn))

    def set_object_pose(self, name: str, position: Vec3, orientation: Quat = IDENTITY_QUAT) -> None:
        """Teleport an object's base (scene set-up only, never while the gripper holds it)."""
        o = self.object(name)
        self.p.resetBasePositionAndOrientation(o.body, list(position), list(orientation),
                                               physicsClientId=self.client)
        self.p.resetBaseVelocity(o.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def object_velocity(self, name: str) -> NDArray[np.float64]:
        lin, ang = self.p.getBaseVelocity(self.object(name).body, physicsClientId=self.client)
        return np.array(list(lin) + list(ang))

    def aabb(self, name: str) -> NDArray[np.float64]:
        """(2,3) world AABB of an object (all links) or of one registered part."""
        o = self.object(name)
        p, cid = self.p, self.client
        links = [o.link] if o.link is not None else [-1] + list(range(p.getNumJoints(o.body, physicsClientId=cid)))
        boxes = np.array([p.getAABB(o.body, l, physicsClientId=cid) for l in links])
        return np.stack([boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)])

    def joint_position(self, name: str, link: str) -> float:
        """Position of the joint that moves link `link` of articulated object `name`."""
        body, idx = self._link_index(name, link)
        return float(self.p.getJointState(body, idx, physicsClientId=self.client)[0])

    def set_joint_position(self, name: str, link: str, value: float) -> None:
        body, idx = self._link_index(name, link)
        self.p.resetJointState(body, idx, float(value), 0.0, physicsClientId=self.client)

    def in_contact(self, a: str, b: str) -> bool:
        """True when the two named things (objects, parts or robot links) touch now."""
        oa, ob = self.object(a), self.object(b)
        kw: dict[str, int] = {}
        if oa.link is not None:
            kw["linkIndexA"] = oa.link
        if ob.link is not None:
            kw["linkIndexB"] = ob.link
        pts = self.p.getContactPoints(oa.body, ob.body, physicsClientId=self.client, **kw)
        return len(pts) > 0

    def contacts_with_robot(self, name: str) -> list[str]:
        """Robot link names touching an object now."""
        o = self.object(name)
        pts = self.p.getContactPoints(self.robot, o.body, physicsClientId=self.client)
        inv = {v: k for k, v in self.link_index.items()}
        return sorted({inv.get(pt[3], str(pt[3])) for pt in pts})

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            try:
                self.p.disconnect(physicsClientId=self.client)
            except Exception:  # already gone
                pass
            self.client = -1

    def __enter__(self) -> SimCell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # a dropped cell must not leak its pybullet client
        try:
            self.close()
        except Exception:
            pass
