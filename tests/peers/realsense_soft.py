"""RealSense D435 stand-ins built from `rs.software_device()`, so the real pyrealsense2 runs.

Each `SoftCamera` is a software device with a "Stereo Module" (depth z16, a read-only depth_units
option) and an "RGB Camera" (rgb8), both with their own intrinsics, plus depth→colour extrinsics
registered on the profiles, so `rs.align` has everything a real D435 gives it. Frames go through an
`rs.syncer` (the same matcher a pipeline uses) and are streamed at `fps` by a background thread of
the `SoftRig`, with global-time timestamps in ms from the rig's clock plus a per-camera
`time_offset_ms`. `stall()` stops a camera delivering (it stays open), `resume()` restarts it.
`SoftRig.unplug(serial)` pulls a camera's cable: it stops delivering, leaves the context's device
list, and its frame queue raises RuntimeError as librealsense does for a device that is gone.

What software devices cannot do here (pyrealsense2 2.59): `software_device.add_to(context)` does
not make the device visible to `context.query_devices()`, so `rs.pipeline` cannot open it
("No device connected"). The rig therefore implements the driver's injectable source
(`open(spec, w, h, fps) -> CameraStream`) with the syncer as the frame source, and `SoftContext`
stands in for `rs.context()` (its `query_devices()` returns the real software devices, which answer
`get_info`/`supports` like hardware). Everything after the frames exist — syncer, depth units,
intrinsics and extrinsics on the profiles, the post-processing filters, `rs.align` — is the real
library.

`render_rgbd` ray-casts a `gondola_rt.fusion.scenes` scene twice: depth from the depth imager's pose (the
colour pose times colour_from_depth) with the depth intrinsics, colour (and the ground-truth depth
that alignment must reproduce) from the colour pose.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import pyrealsense2 as rs

from gondola_rt.drivers.realsense import CameraError, CameraStream
from gondola_rt.fusion.scenes import render_view

D435_NAME = "Intel RealSense D435"


def rs_intrinsics(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> rs.intrinsics:
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = width, height, fx, fy, cx, cy
    i.model = rs.distortion.brown_conrady
    i.coeffs = [0.0] * 5
    return i


def rs_extrinsics(to_from: np.ndarray) -> rs.extrinsics:
    """`to_from` (4,4) maps points of the source stream into the target stream (p_to = R p_from + t)."""
    e = rs.extrinsics()
    e.rotation = [float(x) for x in np.asarray(to_from)[:3, :3].flatten(order="F")]  # column-major
    e.translation = [float(x) for x in np.asarray(to_from)[:3, 3]]
    return e


def d435_color_from_depth(angle_deg: float = 0.5) -> np.ndarray:
    """A D435-like depth→colour transform: 15 mm along x plus a small rotation about y."""
    a = np.radians(angle_deg)
    t = np.eye(4)
    t[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    t[:3, 3] = [0.015, 0.0002, 0.0004]
    return t


def render_rgbd(primitives, color_intr, world_from_color, depth_intr, color_from_depth, height, width,
                depth_scale=0.001):
    """(depth u16 in the depth imager's view, rgb u8 in the colour view, true colour-view depth in m)."""
    world_from_depth = np.asarray(world_from_color) @ np.asarray(color_from_depth)
    d_depth, _ = render_view(primitives, np.asarray(depth_intr, float), world_from_depth, height, width)
    d_color, ids = render_view(primitives, np.asarray(color_intr, float), np.asarray(world_from_color), height, width)
    colours = np.array([p.colour for p in primitives] + [(0, 0, 0)], dtype=np.uint8)
    rgb = colours[ids]
    z16 = np.where(np.isfinite(d_depth), np.rint(d_depth / depth_scale), 0.0)
    z16[(z16 < 0) | (z16 > 65535)] = 0
    return z16.astype(np.uint16), rgb, d_color


@dataclass
class SoftCameraSpec:
    serial: str
    color_intrinsics: tuple[float, float, float, float]  # fx fy cx cy
    depth_intrinsics: tuple[float, float, float, float] | None = None  # default: a D435-ish 600/600
    width: int = 640
    height: int = 480
    depth_scale: float = 0.001
    color_from_depth: np.ndarray | None = None
    time_offset_ms: float = 0.0
    usb: str = "3.2"
    baseline_mm: float = 50.0  # the D435's stereo baseline
    name: str = D435_NAME


class SoftCamera:
    def __init__(self, spec: SoftCameraSpec) -> None:
        self.spec = spec
        w, h = spec.width, spec.height
        di = spec.depth_intrinsics or (600.0, 600.0, w / 2 - 0.5 + 3.0, h / 2 - 0.5 - 2.0)
        self.depth_intrinsics = np.array(di, float)
        self.color_intrinsics = np.array(spec.color_intrinsics, float)
        self.color_from_depth = d435_color_from_depth() if spec.color_from_depth is None else spec.color_from_depth
        dev = rs.software_device()
        dev.register_info(rs.camera_info.serial_number, spec.serial)
        dev.register_info(rs.camera_info.name, spec.name)
        dev.register_info(rs.camera_info.usb_type_descriptor, spec.usb)
        dev.register_info(rs.camera_info.firmware_version, "5.16.0.1")
        self.device = dev
        self.depth_sensor = dev.add_sensor("Stereo Module")
        self.color_sensor = dev.add_sensor("RGB Camera")
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.depth, 0, 1
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = w, h, 30, 2, rs.format.z16
        vs.intrinsics = rs_intrinsics(w, h, *di)
        self.depth_profile = self.depth_sensor.add_video_stream(vs)
        cs = rs.video_stream()
        cs.type, cs.index, cs.uid = rs.stream.color, 0, 2
        cs.width, cs.height, cs.fps, cs.bpp, cs.fmt = w, h, 30, 3, rs.format.rgb8
        cs.intrinsics = rs_intrinsics(w, h, *spec.color_intrinsics)
        self.color_profile = self.color_sensor.add_video_stream(cs)
        self.depth_profile.register_extrinsics_to(self.color_profile, rs_extrinsics(self.color_from_depth))
        self.color_profile.register_extrinsics_to(self.depth_profile, rs_extrinsics(np.linalg.inv(self.color_from_depth)))
        self.depth_sensor.add_read_only_option(rs.option.depth_units, spec.depth_scale)
        # without a baseline, rs.disparity_transform passes z16 through unchanged (no disparity domain)
        self.depth_sensor.add_read_only_option(rs.option.stereo_baseline, spec.baseline_mm)
        dev.create_matcher(rs.matchers.default)
        self.syncer: rs.syncer | None = None
        self.depth = np.zeros((h, w), np.uint16)
        self.rgb = np.zeros((h, w, 3), np.uint8)
        self.stalled = False
        self.unplugged = False
        self.frame_number = 0
        self.sent = 0
        self.lock = threading.Lock()

    def set_frames(self, depth_u16: np.ndarray, rgb: np.ndarray) -> None:
        with self.lock:
            self.depth = np.ascontiguousarray(depth_u16, dtype=np.uint16)
            self.rgb = np.ascontiguousarray(rgb, dtype=np.uint8)

    def start(self) -> rs.syncer:
        # the sensors first: a second opener gets librealsense's "already opened" and leaves the
        # holder's syncer in place, as a second process cannot touch the first one's stream
        self.depth_sensor.open(self.depth_profile)
        self.color_sensor.open(self.color_profile)
        syncer = rs.syncer()
        self.depth_sensor.start(syncer)
        self.color_sensor.start(syncer)
        self.syncer = syncer
        return syncer

    def stop(self) -> None:
        if self.syncer is None:
            return
        for s in (self.depth_sensor, self.color_sensor):
            try:
                s.stop()
                s.close()
            except RuntimeError:
                pass
        self.syncer = None

    def inject(self, timestamp_ms: float) -> None:
        if self.syncer is None or self.stalled:
            return
        with self.lock:
            depth, rgb = self.depth, self.rgb
        self.frame_number += 1
        w = self.spec.width
        for sensor, profile, pixels, bpp in ((self.depth_sensor, self.depth_profile, depth, 2),
                                             (self.color_sensor, self.color_profile, rgb, 3)):
            f = rs.software_video_frame()
            f.pixels = pixels
            f.bpp = bpp
            f.stride = w * bpp
            f.timestamp = timestamp_ms + self.spec.time_offset_ms
            f.domain = rs.timestamp_domain.global_time
            f.frame_number = self.frame_number
            f.profile = profile.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = self.spec.depth_scale
            sensor.on_video_frame(f)
        self.sent += 1

    def stall(self) -> None:
        self.stalled = True

    def frames(self) -> "_SoftFrames":
        return _SoftFrames(self)

    def resume(self) -> None:
        self.stalled = False


class _SoftFrames:
    """The camera's syncer as the driver's frame queue, until the camera is unplugged."""

    def __init__(self, cam: SoftCamera) -> None:
        self.cam = cam

    def _syncer(self) -> rs.syncer:
        if self.cam.unplugged or self.cam.syncer is None:
            raise RuntimeError(f"No device connected: RealSense {self.cam.spec.serial} was disconnected")
        return self.cam.syncer

    def poll_for_frames(self):
        return self._syncer().poll_for_frames()

    def try_wait_for_frames(self, timeout_ms: int):
        return self._syncer().try_wait_for_frames(timeout_ms)


class SoftContext:
    """Stands in for `rs.context()`: `query_devices()` lists the rig's software devices."""

    def __init__(self, devices) -> None:
        self._devices = list(devices)

    def query_devices(self):
        return list(self._devices)


class SoftRig:
    """Software D435s keyed by serial, streamed at `fps` by one thread; the driver's `source`."""

    def __init__(self, specs: list[SoftCameraSpec], fps: float = 30.0) -> None:
        self.cameras = {s.serial: SoftCamera(s) for s in specs}
        self.fps = fps
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.opened: list[str] = []

    def __getitem__(self, serial: str) -> SoftCamera:
        return self.cameras[serial]

    def context(self) -> SoftContext:
        return SoftContext(c.device for c in self.cameras.values() if not c.unplugged)

    def unplug(self, serial: str) -> None:
        cam = self.cameras[serial]
        cam.unplugged = cam.stalled = True

    def open(self, spec, width: int, height: int, fps: int) -> CameraStream:
        cam = self.cameras.get(spec.serial)
        if cam is None:
            raise CameraError(f"camera {spec.name!r}: no RealSense with serial {spec.serial} is connected "
                              f"(connected: {sorted(self.cameras)})")
        if (cam.spec.width, cam.spec.height) != (width, height):
            raise CameraError(f"camera {spec.name!r}: the soft device is {cam.spec.width}x{cam.spec.height}")
        if cam.unplugged:
            raise CameraError(f"camera {spec.name!r}: no RealSense with serial {spec.serial} is connected")
        cam.start()
        self.opened.append(spec.serial)
        self._ensure_thread()

        def stop() -> None:
            cam.stop()

        return CameraStream(name=spec.name, serial=spec.serial, device=cam.device, depth_profile=cam.depth_profile,
                            color_profile=cam.color_profile, frames=cam.frames(), stop=stop)

    def _ensure_thread(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="soft-realsense", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        period = 1.0 / self.fps
        nxt = time.monotonic()
        while not self._stop.is_set():
            now_ms = (time.monotonic() - self.t0) * 1e3
            for cam in list(self.cameras.values()):
                try:
                    cam.inject(now_ms)
                except RuntimeError:
                    pass  # a sensor stopped under us
            nxt += period
            delay = nxt - time.monotonic()
            if delay < 0:
                nxt = time.monotonic()  # fell behind: do not burst
            else:
                self._stop.wait(delay)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for cam in self.cameras.values():
            cam.stop()
