"""RealSense D435 cameras via pyrealsense2 (robot_io.md §3); implements `Cameras`.

One pipeline per serial in the cell file, depth z16 + colour rgb8 at the cell's resolution
(640x480) and 30 fps. Every frameset goes through the post-processing filters in the recommended
order — decimation (only when > 1; at 640x480 it stays off), depth→disparity, spatial, temporal,
disparity→depth, hole filling — and then `rs.align(rs.stream.color)`, so the depth is aligned to
the colour image, whose intrinsics the Observation carries. Each camera has its own filter and
align instances (the temporal filter keeps per-stream state).

At start the depth scale and the colour intrinsics (size, fx, fy, ppx, ppy) are read from the
device and checked against the cell file; a mismatch raises `CameraConfigError` naming the camera,
the field and both values. `read()` returns one Observation whose frames from all cameras are
matched by timestamp (at most `max_skew_ms` apart, picked from a short per-camera history) and are
newer than the previous read's, or a `FrameTimeout(camera, waited_s)` when a camera delivered no
such frame within `timeout_s` — never an exception for a late frame, never an unbounded wait.

The device source is injectable: `source.open(spec, width, height, fps) -> CameraStream`. The
default `PipelineSource` opens real devices through `rs.pipeline`; tests use software devices
(tests/peers/realsense_soft.py), whose framesets go through the same filters and alignment.
pyrealsense2 is imported lazily.
"""

from __future__ import annotations

import collections
import logging
import math
import re
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import DriverError
from gondola_rt.cell import CameraSpec, Cell
from gondola_rt.interfaces import FrameTimeout, Observation

log = logging.getLogger(__name__)


class CameraError(DriverError):
    """A camera cannot be found, started or used; the message names it and says what to do."""


class CameraConfigError(CameraError):
    """The device disagrees with the cell file (intrinsics, size, depth scale)."""


class CameraBusyError(CameraError):
    """Another process (or another `RealSenseCameras` in this one) has the camera open."""


# how librealsense says a device is taken: the kernel's EBUSY through V4L2 when another process has it
# (Linux: "xioctl(VIDIOC_S_FMT) failed, errno=16 Last Error: Device or resource busy"), and a sensor
# this process already opened or streams ("open(...) failed. UVC device is streaming!")
_BUSY = ("device or resource busy", "errno=16", "already opened", "device is streaming")


def busy_error(spec: CameraSpec, e: BaseException) -> CameraBusyError | None:
    """The CameraBusyError for librealsense's error `e` when it says the camera is taken, else None."""
    if not any(k in str(e).lower() for k in _BUSY):
        return None
    return CameraBusyError(
        f"camera {spec.name!r} (serial {spec.serial}) is busy: another process has it open ({e}). Close the "
        "other program (realsense-viewer, a second gondola-rt, a ROS camera node), or leave this camera out "
        "(--cams)")


class RealSenseImportError(CameraError):
    """pyrealsense2 cannot be imported: `what` is the real cause, `fix` what to do about it."""

    def __init__(self, what: str, fix: str) -> None:
        super().__init__(f"{what}: {fix}")
        self.what, self.fix = what, fix


# system libraries pyrealsense2's extension links against, and the Debian/Ubuntu package of each
_SYSTEM_LIBRARIES = {"libusb-1.0": "libusb-1.0-0", "libudev": "libudev1"}


def rs_import_problem(e: BaseException) -> RealSenseImportError:
    """Why `import pyrealsense2` failed, told apart: not installed, a system library it cannot load,
    or a broken install."""
    if isinstance(e, ModuleNotFoundError) and (e.name or "").split(".")[0] == "pyrealsense2":
        return RealSenseImportError(
            "pyrealsense2 is not installed",
            "pip install pyrealsense2 (wheels for CPython 3.11-3.14 on x86-64 Linux; it also needs the system "
            "libusb-1.0) or pip install 'gondola-rt[robot]'")
    text = str(e)
    m = re.search(r"(lib[\w.+-]*?\.so(?:\.\d+)*)", text)
    if m is not None and ("cannot open shared object" in text or "No such file" in text):
        lib = m.group(1)
        pkg = next((v for k, v in _SYSTEM_LIBRARIES.items() if lib.startswith(k + ".so")), None)
        fix = (f"install it with `sudo apt-get install {pkg}`" if pkg is not None
               else f"install the system package that provides {lib} (Debian/Ubuntu: apt-file search {lib})")
        return RealSenseImportError(f"pyrealsense2 is installed but cannot load {lib} ({text})", fix)
    return RealSenseImportError(
        f"pyrealsense2 is installed but does not import ({type(e).__name__}: {text})",
        "reinstall it for this Python: pip install --force-reinstall pyrealsense2")


def import_rs() -> Any:
    """pyrealsense2, or RealSenseImportError saying why not (the driver and preflight both use it)."""
    try:
        import pyrealsense2 as rs
    except (ImportError, OSError) as e:
        raise rs_import_problem(e) from e
    return rs


class FrameSource(Protocol):
    """Anything with pyrealsense2's pipeline/syncer polling API."""

    def poll_for_frames(self) -> Any: ...
    def try_wait_for_frames(self, timeout_ms: int) -> tuple[bool, Any]: ...


@dataclass
class CameraStream:
    """A started camera: the rs device (depth scale), its depth and colour stream profiles
    (intrinsics), and the object framesets are polled from (a pipeline, or a syncer)."""

    name: str
    serial: str
    device: Any
    depth_profile: Any
    color_profile: Any
    frames: FrameSource
    stop: Callable[[], None]


class CameraSourceLike(Protocol):
    def open(self, spec: CameraSpec, width: int, height: int, fps: int) -> CameraStream: ...


def connected_serials(context: Any = None) -> dict[str, Any]:
    """serial -> rs.device for the RealSense devices a context sees (platform cameras skipped)."""
    rs = import_rs()
    ctx = context if context is not None else rs.context()
    out = {}
    for dev in ctx.query_devices():
        name = dev.get_info(rs.camera_info.name) if dev.supports(rs.camera_info.name) else ""
        if "platform camera" in name.lower():
            continue
        out[dev.get_info(rs.camera_info.serial_number)] = dev
    return out


def list_cameras(context: Any = None, width: int = 640, height: int = 480, fps: int = 30) -> list[dict[str, Any]]:
    """What to put in the cell file, per connected camera, without streaming: serial, name, USB type,
    firmware, the colour stream's intrinsics at width x height (rgb8 @ fps) and the depth scale."""
    rs = import_rs()
    out = []
    for serial, dev in sorted(connected_serials(context).items()):
        def info(key: Any) -> str:
            return dev.get_info(key) if dev.supports(key) else ""

        row: dict[str, Any] = {"serial": serial, "name": info(rs.camera_info.name),
                               "usb": info(rs.camera_info.usb_type_descriptor),
                               "firmware": info(rs.camera_info.firmware_version)}
        for sensor in dev.query_sensors():
            for prof in sensor.get_stream_profiles():
                if prof.stream_type() != rs.stream.color or prof.format() != rs.format.rgb8 or prof.fps() != fps:
                    continue
                vp = prof.as_video_stream_profile()
                if (vp.width(), vp.height()) == (width, height):
                    i = vp.get_intrinsics()
                    row.update(width=width, height=height, fx=float(i.fx), fy=float(i.fy), cx=float(i.ppx),
                               cy=float(i.ppy))
                    break
        try:
            row["depth_scale"] = float(dev.first_depth_sensor().get_depth_scale())
        except RuntimeError:
            pass
        out.append(row)
    return out


class PipelineSource:
    """Real devices: one `rs.pipeline` and its own `rs.config` per serial."""

    def __init__(self, context: Any = None) -> None:
        self.rs = import_rs()
        self.ctx = context if context is not None else self.rs.context()

    def open(self, spec: CameraSpec, width: int, height: int, fps: int) -> CameraStream:
        rs = self.rs
        devices = connected_serials(self.ctx)
        if spec.serial not in devices:
            raise CameraError(
                f"camera {spec.name!r}: no RealSense with serial {spec.serial} is connected (connected: "
                f"{sorted(devices) or 'none'}); plug it into a USB 3 port, or correct its serial in the cell file"
            )
        dev = devices[spec.serial]
        if dev.supports(rs.camera_info.usb_type_descriptor):
            usb = dev.get_info(rs.camera_info.usb_type_descriptor)
            if usb.startswith("2"):
                log.warning("camera %r (%s) is on USB %s: depth+colour at %dx%d@%d may drop frames; use a USB 3 port",
                            spec.name, spec.serial, usb, width, height, fps)
        pipe = rs.pipeline(self.ctx)
        cfg = rs.config()
        cfg.enable_device(spec.serial)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:
            busy = busy_error(spec, e)
            if busy is not None:
                raise busy from e
            raise CameraError(
                f"camera {spec.name!r} ({spec.serial}): cannot start depth z16 + colour rgb8 {width}x{height}@{fps}: "
                f"{e}. Check it is on USB 3 (rs-enumerate-devices), not opened by another program, and that the hub "
                f"has the bandwidth and power for all cameras"
            ) from e
        device = profile.get_device()
        try:
            depth_sensor = device.first_depth_sensor()
            if depth_sensor.supports(rs.option.global_time_enabled):
                depth_sensor.set_option(rs.option.global_time_enabled, 1.0)  # timestamps comparable across cameras
        except RuntimeError:
            log.warning("camera %r: could not enable global time", spec.name)
        return CameraStream(
            name=spec.name, serial=spec.serial, device=device,
            depth_profile=profile.get_stream(rs.stream.depth), color_profile=profile.get_stream(rs.stream.color),
            frames=pipe, stop=pipe.stop,
        )


@dataclass(frozen=True)
class DeviceCalibration:
    """What a camera reports about itself (colour stream intrinsics; depth aligns to them)."""

    name: str
    serial: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float
    model: str
    coeffs: tuple[float, ...]

    @property
    def intrinsics(self) -> NDArray[np.float64]:
        return np.array([self.fx, self.fy, self.cx, self.cy])


def read_calibration(stream: CameraStream) -> DeviceCalibration:
    intr = stream.color_profile.as_video_stream_profile().get_intrinsics()
    scale = float(stream.device.first_depth_sensor().get_depth_scale())
    return DeviceCalibration(
        name=stream.name, serial=stream.serial, width=int(intr.width), height=int(intr.height),
        fx=float(intr.fx), fy=float(intr.fy), cx=float(intr.ppx), cy=float(intr.ppy), depth_scale=scale,
        model=str(intr.model), coeffs=tuple(float(c) for c in intr.coeffs),
    )


def check_calibration(spec: CameraSpec, cal: DeviceCalibration, *, cell_where: str = "the cell file",
                      tol_px: float = 0.5, scale_rtol: float = 1e-4) -> list[str]:
    """Mismatches between the device and the cell file, one string per field naming both values."""
    bad = []
    for field, dev, cel in (("width", cal.width, spec.width), ("height", cal.height, spec.height)):
        if dev != cel:
            bad.append(f"{field}: device {dev}, {cell_where} {cel}")
    for field, dev, cel in (("fx", cal.fx, spec.fx), ("fy", cal.fy, spec.fy), ("cx", cal.cx, spec.cx),
                            ("cy", cal.cy, spec.cy)):
        if not abs(dev - cel) <= tol_px:
            bad.append(f"{field}: device {dev:.3f}, {cell_where} {cel:.3f} (tolerance {tol_px} px)")
    if not math.isclose(cal.depth_scale, spec.depth_scale, rel_tol=scale_rtol):
        bad.append(f"depth_scale: device {cal.depth_scale:.6g}, {cell_where} {spec.depth_scale:.6g}")
    return bad


@dataclass
class _Frame:
    fs: Any  # rs.composite_frame with depth and colour
    ts_ms: float
    number: int


class _Pipeline:
    """Per-camera post-processing: filters in the recommended order, then alignment to colour."""

    def __init__(self, rs: Any, decimation: int, postprocess: bool, hole_filling: int | None) -> None:
        self.blocks: list[Any] = []
        if decimation > 1:
            dec = rs.decimation_filter()
            dec.set_option(rs.option.filter_magnitude, float(decimation))
            self.blocks.append(dec)
        if postprocess:
            self.blocks += [rs.disparity_transform(True), rs.spatial_filter(), rs.temporal_filter(),
                            rs.disparity_transform(False)]
        if hole_filling is not None:
            hf = rs.hole_filling_filter()
            hf.set_option(rs.option.holes_fill, float(hole_filling))
            self.blocks.append(hf)
        self.align = rs.align(rs.stream.color)
        self.rs = rs

    def names(self) -> list[str]:
        return [type(b).__name__ for b in self.blocks] + ["align(color)"]

    def __call__(self, fs: Any) -> tuple[NDArray[np.uint16], NDArray[np.uint8]]:
        f = fs
        for b in self.blocks:
            f = b.process(f)
        aligned = self.align.process(f.as_frameset())
        d, c = aligned.get_depth_frame(), aligned.get_color_frame()
        if not d or not c:
            raise CameraError("alignment returned a frameset without depth or colour")
        depth = np.array(np.asanyarray(d.get_data()), dtype=np.uint16, copy=True)
        rgb = np.array(np.asanyarray(c.get_data()), dtype=np.uint8, copy=True)
        fmt = c.get_profile().format()
        if fmt == self.rs.format.bgr8:
            rgb = rgb[..., ::-1].copy()
        elif fmt not in (self.rs.format.rgb8,):
            raise CameraError(f"colour format {fmt} is not rgb8/bgr8")
        return depth, rgb


class RealSenseCameras:
    """The cell's RealSense cameras as one `Cameras` (see the module docstring).

    `names`: a subset of the cell's cameras (default all, in cell order). `source`: where streams
    come from (default `PipelineSource()`, real devices). `timeout_s`: how long `read()` waits for a
    matched set of new frames. `max_skew_ms`: the largest timestamp spread inside one set.
    `warmup_frames`: framesets dropped per camera after start (auto exposure), waited for at most
    `start_timeout_s`. `postprocess`, `decimation`, `hole_filling` (mode 0/1/2, None = off)
    configure the filters. `arm`/`gripper` (optional) fill the robot state of each Observation
    (joints, link poses, width) right after the frames are matched; without them joints and the
    width are NaN and there are no link poses. `tol_px`: intrinsics tolerance of the cell check.
    """

    def __init__(
        self,
        cell: Cell,
        *,
        names: Sequence[str] | None = None,
        source: CameraSourceLike | None = None,
        fps: int = 30,
        timeout_s: float = 1.0,
        max_skew_ms: float = 20.0,
        warmup_frames: int = 15,
        start_timeout_s: float = 5.0,
        postprocess: bool = True,
        decimation: int = 1,
        hole_filling: int | None = 1,
        arm: Any = None,
        gripper: Any = None,
        tol_px: float = 0.5,
        history: int = 3,
    ) -> None:
        if timeout_s <= 0 or max_skew_ms < 0 or start_timeout_s <= 0:
            raise ValueError("timeout_s and start_timeout_s must be > 0, max_skew_ms >= 0")
        if decimation < 1:
            raise ValueError(f"decimation must be >= 1 (got {decimation})")
        self.rs = import_rs()
        self.cell = cell
        self.specs: tuple[CameraSpec, ...] = cell.cameras if names is None else tuple(cell.camera(n) for n in names)
        if not self.specs:
            raise ValueError("RealSenseCameras needs at least one camera")
        sizes = {(c.width, c.height) for c in self.specs}
        if len(sizes) != 1:
            raise CameraConfigError(f"all cameras of one Observation must share a resolution (cell has {sorted(sizes)})")
        self.width, self.height = sizes.pop()
        attached = [c.name for c in self.specs if c.is_attached]
        if attached and arm is None:
            raise CameraConfigError(f"camera(s) {attached} are attached to a robot link: pass arm= to place them")
        self.fps = int(fps)
        self.timeout_s = float(timeout_s)
        self.max_skew_ms = float(max_skew_ms)
        self.arm, self.gripper = arm, gripper
        self._poser = None
        if attached:
            from gondola_rt.cell.robot_shapes import shapes_for_cell

            self._poser = shapes_for_cell(cell)[1]
        self.source = source if source is not None else PipelineSource()
        self._history = [collections.deque(maxlen=max(1, history)) for _ in self.specs]
        self._last_ts = [-math.inf] * len(self.specs)
        self._last_number = [-1] * len(self.specs)
        self.last_timestamps_ms: NDArray[np.float64] | None = None
        self.last_error: str | None = None
        self._pull_error: str | None = None
        self.streams: list[CameraStream] = []
        self._warned_domain = False
        where = str(cell.path) if cell.path is not None else f"cell {cell.name!r}"
        try:
            for spec in self.specs:
                try:
                    self.streams.append(self.source.open(spec, self.width, self.height, self.fps))
                except CameraError:
                    raise
                except RuntimeError as e:  # librealsense's own, from a source that does not map it
                    busy = busy_error(spec, e)
                    if busy is None:
                        raise
                    raise busy from e
            self.calibration = [read_calibration(s) for s in self.streams]
            for spec, cal in zip(self.specs, self.calibration):
                bad = check_calibration(spec, cal, cell_where=where, tol_px=tol_px)
                if bad:
                    raise CameraConfigError(
                        f"camera {spec.name!r} (serial {spec.serial}) disagrees with {where}: " + "; ".join(bad)
                        + ". Copy the device's values into the cell file (or check the serial is the right camera)"
                    )
                if any(abs(c) > 1e-6 for c in cal.coeffs):
                    log.warning("camera %r reports distortion %s %s; the fusion assumes a pinhole",
                                spec.name, cal.model, cal.coeffs)
            self._proc = [_Pipeline(self.rs, decimation, postprocess, hole_filling) for _ in self.specs]
            if warmup_frames > 0:
                self._warm_up(warmup_frames, start_timeout_s)
        except BaseException:
            self.close()
            raise

    # --- properties ------------------------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.specs)

    def intrinsics(self) -> NDArray[np.float64]:
        """(K,4) fx fy cx cy as the devices report them (checked against the cell at start)."""
        return np.stack([c.intrinsics for c in self.calibration])

    def depth_scales(self) -> NDArray[np.float64]:
        return np.array([c.depth_scale for c in self.calibration])

    def filter_chain(self) -> list[str]:
        return self._proc[0].names()

    # --- frames ----------------------------------------------------------------------------------

    def _timestamp(self, fs: Any) -> float:
        c = fs.get_color_frame()
        if len(self.specs) > 1 and c.get_frame_timestamp_domain() == self.rs.timestamp_domain.hardware_clock:
            if not self._warned_domain:
                log.warning("a camera reports hardware-clock timestamps (no global time): matching by arrival time")
                self._warned_domain = True
            return time.monotonic() * 1e3
        return float(c.get_timestamp())

    def _accept(self, i: int, fs: Any) -> bool:
        if not fs:
            return False
        fs = fs.as_frameset()
        if not fs or not fs.get_depth_frame() or not fs.get_color_frame():
            return False  # an incomplete set (e.g. the first colour frame alone)
        ts = self._timestamp(fs)
        if ts <= self._last_ts[i]:
            return False  # not newer than what the previous read returned
        h = self._history[i]
        if h and ts <= h[-1].ts_ms:
            return False
        h.append(_Frame(fs, ts, int(fs.get_frame_number())))
        return True

    def _pull(self, i: int, wait_ms: int) -> bool:
        """Drain camera i's queue into its history; wait up to wait_ms when nothing is queued."""
        frames = self.streams[i].frames
        got = False
        try:
            for _ in range(64):  # bounded drain
                fs = frames.poll_for_frames()
                if not fs:
                    break
                got |= self._accept(i, fs)
            if not got and wait_ms > 0:
                ok, fs = frames.try_wait_for_frames(int(wait_ms))
                if ok:
                    got = self._accept(i, fs)
        except RuntimeError as e:  # e.g. the device was unplugged: no frame, read() times out
            self._pull_error = f"camera {self.specs[i].name!r} ({self.specs[i].serial}): {e}"
            log.warning("%s", self._pull_error)
            time.sleep(min(wait_ms, 20) / 1e3)  # do not spin on a dead device
        return got

    def _match(self) -> list[_Frame] | None:
        if any(not h for h in self._history):
            return None
        newest = [h[-1] for h in self._history]
        ref = min(f.ts_ms for f in newest)
        nearest = [min(h, key=lambda f: abs(f.ts_ms - ref)) for h in self._history]
        for cand in (nearest, newest):
            ts = [f.ts_ms for f in cand]
            if max(ts) - min(ts) <= self.max_skew_ms:
                return cand
        return None

    def _lagging(self) -> list[int]:
        """Cameras to wait on: those without a frame, else those whose newest frame is oldest."""
        empty = [i for i, h in enumerate(self._history) if not h]
        if empty:
            return empty
        newest = [h[-1].ts_ms for h in self._history]
        top = max(newest)
        lag = [i for i, t in enumerate(newest) if t < top - self.max_skew_ms]
        return lag or [int(np.argmin(newest))]

    def _warm_up(self, frames: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        counts = [0] * len(self.specs)
        while min(counts) < frames:
            if time.monotonic() >= deadline:
                bad = [f"{self.specs[i].name!r} ({self.specs[i].serial}): {c} frames"
                       for i, c in enumerate(counts) if c < frames]
                raise CameraError(
                    f"camera(s) did not deliver {frames} framesets within {timeout_s:g} s after start: "
                    + ", ".join(bad) + ". Check the USB 3 connection and cable (rs-enumerate-devices)"
                )
            for i in range(len(self.specs)):
                if counts[i] < frames and self._pull(i, 20):
                    counts[i] += len(self._history[i])
                    self._history[i].clear()

    def read(self) -> Observation | FrameTimeout:
        """A matched set of new frames from every camera, or FrameTimeout for the camera that
        kept the set from completing within `timeout_s`."""
        t0 = time.monotonic()
        deadline = t0 + self.timeout_s
        self._pull_error = None
        for h in self._history:
            h.clear()  # frames from before this read are stale
        for i in range(len(self.specs)):
            self._pull(i, 0)
        chosen = self._match()
        while chosen is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return self._timeout(t0)
            lag = self._lagging()
            for i in range(len(self.specs)):  # keep every history current, wait only on the laggards
                self._pull(i, max(1, min(int(remaining * 1e3), 30)) if i in lag else 0)
            chosen = self._match()
        return self._observe(chosen)

    def _timeout(self, t0: float) -> FrameTimeout:
        waited = time.monotonic() - t0
        empty = [j for j, h in enumerate(self._history) if not h]
        if empty:
            i = empty[0]
        else:  # all delivered but never within max_skew: blame the one farthest from the median
            newest = np.array([h[-1].ts_ms for h in self._history])
            i = int(np.argmax(np.abs(newest - np.median(newest))))
        spec = self.specs[i]
        if not self._history[i]:
            why = f"no new frame from camera {spec.name!r} ({spec.serial}) within {waited:.2f} s"
        else:
            ts = {self.specs[j].name: round(h[-1].ts_ms, 1) for j, h in enumerate(self._history) if h}
            why = (f"camera {spec.name!r} ({spec.serial}) frames never came within {self.max_skew_ms:g} ms of the "
                   f"others in {waited:.2f} s (newest timestamps ms: {ts})")
        if self._pull_error:
            why += f"; last error: {self._pull_error}"
        self.last_error = why
        log.warning("%s", why)
        for h in self._history:
            h.clear()
        return FrameTimeout(camera=spec.name, waited_s=waited)

    def _robot_state(self) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        if self.arm is None:
            joints, links = np.full(6, np.nan), np.zeros((0, 4, 4))
        else:
            joints = np.asarray(self.arm.joints(), dtype=np.float64)
            links = np.asarray(self.arm.link_poses(), dtype=np.float64)
        width = float(self.gripper.width()) if self.gripper is not None else float("nan")
        return joints, links, width

    def _observe(self, chosen: list[_Frame]) -> Observation:
        joints, links, width = self._robot_state()
        depths, rgbs = [], []
        for i, f in enumerate(chosen):
            d, c = self._proc[i](f.fs)
            if d.shape != (self.height, self.width) or c.shape != (self.height, self.width, 3):
                raise CameraError(f"camera {self.specs[i].name!r}: got depth {d.shape}, colour {c.shape}; "
                                  f"expected {self.height}x{self.width}")
            depths.append(d)
            rgbs.append(c)
            self._last_ts[i], self._last_number[i] = f.ts_ms, f.number
        for h in self._history:
            h.clear()  # release the librealsense frames
        wfc = []
        frames = None
        for spec in self.specs:
            if spec.is_attached:
                if frames is None:
                    frames = self._poser.all_links(joints, 0.0 if math.isnan(width) else width)
                wfc.append(frames[spec.attached_to] @ spec.link_from_camera)
            else:
                wfc.append(np.array(spec.world_from_camera))
        ts = np.array([f.ts_ms for f in chosen])
        self.last_timestamps_ms = ts
        self.last_error = None
        return Observation(
            rgb=np.stack(rgbs), depth=np.stack(depths), intrinsics=self.intrinsics(),
            world_from_camera=np.stack(wfc), world_from_link=links, joints=joints, gripper_width=width,
            timestamp=float(ts.max()) / 1e3, depth_scale=self.depth_scales(), camera_names=self.names,
        )

    def close(self) -> None:
        streams, self.streams = self.streams, []
        for h in self._history:
            h.clear()
        for s in streams:
            try:
                s.stop()
            except Exception:
                log.exception("stopping camera %r failed", s.name)

    def __enter__(self) -> RealSenseCameras:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
