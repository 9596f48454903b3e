"""Simulated cameras from the cell file: OpenCV intrinsics and extrinsics -> pybullet matrices.

pybullet's camera is OpenGL's: it looks down -z with +y up, so
`view = inv(world_from_camera_cv @ diag(1,-1,-1,1))` (column-major for pybullet), and the
frustum is built from fx fy cx cy so that pixel (u, v) of the rendered image is the OpenCV ray
((u - cx)/fx, (v - cy)/fy, 1) (see `projection_matrix` for the tiny renderer's sampling). The depth buffer is
linearised to z along the optical axis (RealSense's convention) in metres; 0 = no reading.
The segmentation buffer (object uid + link) gives the ground-truth masks.
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import SceneError, SimError
from gondola_rt.cell import CameraSpec
from gondola_rt.interfaces import Observation
from gondola_rt.sim.world import SimCell

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def view_matrix(world_from_camera: NDArray[np.float64]) -> list[float]:
    """pybullet viewMatrix (16 floats, column-major) for an OpenCV world_from_camera."""
    camera_gl_from_world = np.linalg.inv(np.asarray(world_from_camera, dtype=np.float64) @ _GL_FROM_CV)
    return camera_gl_from_world.T.reshape(-1).tolist()


def projection_matrix(
    fx: float, fy: float, cx: float, cy: float, width: int, height: int, near: float, far: float
) -> list[float]:
    """pybullet projectionMatrix (16 floats, column-major) for OpenCV intrinsics.

    The tiny renderer samples image pixel (u, v) at the frustum's edge coordinates (u, v + 1)
    (its rows are flipped from GL's bottom-up window), so for the OpenCV ray of pixel (u, v),
    ((u - cx)/fx, (v - cy)/fy, 1), the frustum is shifted by one row. Measured: a box rendered
    this way matches ray casting with the cell intrinsics with 0 silhouette pixels and < 1e-5 m
    depth difference (tests/test_sim_cell.py checks the back-projection).
    """
    left = -cx * near / fx
    right = (width - cx) * near / fx
    top = (cy + 1.0) * near / fy
    bottom = -(height - cy - 1.0) * near / fy
    m = np.zeros((4, 4))
    m[0, 0] = 2 * near / (right - left)
    m[1, 1] = 2 * near / (top - bottom)
    m[0, 2] = (right + left) / (right - left)
    m[1, 2] = (top + bottom) / (top - bottom)
    m[2, 2] = -(far + near) / (far - near)
    m[2, 3] = -2 * far * near / (far - near)
    m[3, 2] = -1.0
    return m.T.reshape(-1).tolist()


def depth_from_buffer(buffer: NDArray[np.floating], near: float, far: float) -> NDArray[np.float32]:
    """Metric z (float32 m) from the non-linear [0,1] depth buffer; 0 where nothing was hit."""
    d = np.asarray(buffer, dtype=np.float64)
    z = far * near / (far - (far - near) * d)
    z[d >= 1.0 - 1e-7] = 0.0  # the far plane: no surface there
    return z.astype(np.float32)


def decode_segmentation(seg: NDArray[np.integer]) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    """(body uid, link index) per pixel from ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX; -1 = none."""
    s = np.asarray(seg, dtype=np.int64)
    bg = s < 0
    body = np.where(bg, -1, s & ((1 << 24) - 1)).astype(np.int32)
    link = np.where(bg, -2, (s >> 24) - 1).astype(np.int32)
    return body, link


class SimCameras:
    """The cell's cameras rendered by pybullet's tiny renderer; implements `Cameras`.

    `read()` returns an Observation with rgb (K,H,W,3) uint8, depth (K,H,W) float32 metres (or
    uint16 with depth_scale when depth_format="uint16", like the RealSense driver), the current
    world_from_camera (attached cameras follow their link), link poses, joints and gripper width.
    `masks_for(names)` gives the ground-truth masks of named objects in the last read.
    """

    def __init__(
        self,
        sim: SimCell,
        names: Sequence[str] | None = None,
        depth_format: str = "float32",
        shadows: bool = False,
    ) -> None:
        if depth_format not in ("float32", "uint16"):
            raise SceneError(f"depth_format must be 'float32' or 'uint16' (got {depth_format!r})")
        self.sim = sim
        self.specs: tuple[CameraSpec, ...] = (
            sim.cell.cameras if names is None else tuple(sim.cell.camera(n) for n in names)
        )
        if not self.specs:
            raise SceneError("SimCameras needs at least one camera")
        sizes = {(c.width, c.height) for c in self.specs}
        if len(sizes) != 1:
            raise SceneError(f"all cameras of one Observation must share a resolution (got {sorted(sizes)})")
        for c in self.specs:
            if c.is_attached and c.attached_to not in sim.link_index:
                raise SceneError(f"camera {c.name!r} is attached to {c.attached_to!r}, not a link of the robot")
        self.depth_format = depth_format
        self.shadows = shadows
        self._proj = [
            projection_matrix(c.fx, c.fy, c.cx, c.cy, c.width, c.height, c.depth_range[0], c.depth_range[1])
            for c in self.specs
        ]
        self.last_segmentation: NDArray[np.int32] | None = None
        self.last_render_ms: float = 0.0

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.specs)

    def intrinsics(self) -> NDArray[np.float64]:
        return np.stack([c.intrinsics for c in self.specs])

    def world_from_cameras(self) -> NDArray[np.float64]:
        """(K,4,4) now; an attached camera's pose comes from its link's pose (URDF kinematics)."""
        frames = None
        out = []
        for c in self.specs:
            if c.is_attached:
                if frames is None:
                    frames = self.sim.poser.all_links(self.sim.robot_joints(), self.sim.gripper_width())
                out.append(frames[c.attached_to] @ c.link_from_camera)
            else:
                out.append(c.world_from_camera)
        return np.stack(out)

    def render(self, index: int, world_from_camera: NDArray[np.float64]):
        """(rgb (H,W,3) u8, depth (H,W) f32 m, seg (H,W) i32) of one camera."""
        p, c = self.sim.p, self.specs[index]
        _, _, rgba, dbuf, seg = p.getCameraImage(
            c.width, c.height, viewMatrix=view_matrix(world_from_camera), projectionMatrix=self._proj[index],
            renderer=p.ER_TINY_RENDERER, shadow=int(self.shadows),
            flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX, physicsClientId=self.sim.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(c.height, c.width, 4)[..., :3]
        depth = depth_from_buffer(np.asarray(dbuf).reshape(c.height, c.width), *c.depth_range)
        return rgb, depth, np.asarray(seg, dtype=np.int32).reshape(c.height, c.width)

    def read(self) -> Observation:
        t0 = time.perf_counter()
        joints = self.sim.robot_joints()
        width = self.sim.gripper_width()
        wfc = self.world_from_cameras()
        rgbs, depths, segs = [], [], []
        for i in range(len(self.specs)):
            rgb, depth, seg = self.render(i, wfc[i])
            rgbs.append(rgb)
            depths.append(depth)
            segs.append(seg)
        depth = np.stack(depths)
        scale = None
        if self.depth_format == "uint16":
            scales = np.array([c.depth_scale for c in self.specs])
            depth = np.clip(np.rint(depth / scales[:, None, None]), 0, 65535).astype(np.uint16)
            scale = scales
        self.last_segmentation = np.stack(segs)
        self.last_render_ms = (time.perf_counter() - t0) * 1e3
        return Observation(
            rgb=np.stack(rgbs), depth=depth, intrinsics=self.intrinsics(), world_from_camera=wfc,
            world_from_link=self.sim.poser.world_from_link(joints, width), joints=joints,
            gripper_width=width, timestamp=self.sim.sim_time, depth_scale=scale, camera_names=self.names,
        )

    def masks_for(self, names: str | Sequence[str]) -> NDArray[np.bool_]:
        """(K,H,W) union of the ground-truth masks of the named objects/parts in the last read.

        A whole object ('drawer1') covers all its links; a part ('drawer1/handle') only its link.
        """
        if self.last_segmentation is None:
            raise SimError("masks_for needs a read() first")
        if isinstance(names, str):
            names = [names]
        body, link = decode_segmentation(self.last_segmentation)
        out = np.zeros(body.shape, dtype=bool)
        for n in names:
            uid, lnk = self.sim.segmentation_ids(n)
            m = body == uid
            if lnk is not None:
                m &= link == lnk
            out |= m
        return out

    def label_images(
        self, object_names: Sequence[str] = (), location_names: Sequence[str] = ()
    ) -> NDArray[np.uint8]:
        """(K,H,W) uint8 per-view labels: 2 = object to manipulate, 3 = target location, 0 else."""
        if self.last_segmentation is None:
            raise SimError("label_images needs a read() first")
        from gondola_rt.fusion.cloud import paint_label_images

        return paint_label_images(self.last_segmentation.shape,
                                  objects=self.masks_for(object_names) if object_names else None,
                                  locations=self.masks_for(location_names) if location_names else None)

    def close(self) -> None:
        pass
