"""The RealSense driver on software devices: the real pyrealsense2 syncer, filters and rs.align run.

The scene is `gondola_rt.fusion.scenes.make_scene("d435x3")`, ray-cast per camera from the depth imager's
pose (depth intrinsics differ from colour ones; depth→colour is 15 mm plus a 0.5° rotation) and from
the colour pose. What software devices cannot do is in tests/peers/realsense_soft.py's docstring
(no `rs.pipeline` on them, so the driver's injectable source is used).
"""

from __future__ import annotations

import functools
import time
from dataclasses import replace

import numpy as np
import pyrealsense2 as rs  # a hard requirement of these tests: no skipping into green
import pytest
from numpy.lib.stride_tricks import sliding_window_view

from gondola_rt.cell import CameraSpec, load_cell
from gondola_rt.drivers.realsense import (
    CameraConfigError,
    CameraError,
    PipelineSource,
    RealSenseCameras,
    connected_serials,
    list_cameras,
)
from gondola_rt.interfaces import FrameTimeout, Observation
from gondola_rt.fusion.scenes import make_scene
from peers.realsense_soft import SoftCameraSpec, SoftRig, d435_color_from_depth, render_rgbd

H, W = 480, 640
CHAIN = ["disparity_transform", "spatial_filter", "temporal_filter", "disparity_transform",
         "hole_filling_filter", "align(color)"]


@functools.lru_cache(maxsize=None)
def world():
    """(cell with the scene's cameras, per-camera (depth u16, rgb, truth z, edge mask))."""
    scene = make_scene("d435x3", 0)
    base = load_cell("d435x3")
    specs, frames = [], []
    for i, name in enumerate(scene.camera_names):
        fx, fy, cx, cy = (float(x) for x in scene.intrinsics[i])
        spec = CameraSpec(name=name, serial=f"81761207{i:04d}", width=W, height=H, fx=fx, fy=fy, cx=cx, cy=cy,
                          depth_scale=0.001, world_from_camera=scene.world_from_camera[i])
        specs.append(spec)
        cfd = d435_color_from_depth()
        depth_intr = (600.0, 600.0, W / 2 + 2.5, H / 2 - 2.5)
        depth, rgb, z_color = render_rgbd(scene.primitives, spec.intrinsics, spec.world_from_camera, depth_intr,
                                          cfd, H, W)
        # rs.align writes each depth pixel's own z (the depth imager's), at the colour pixel it maps to
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        pts = np.stack([(u - cx) / fx * z_color, (v - cy) / fy * z_color, z_color], -1)
        depth_from_color = np.linalg.inv(cfd)
        z_truth = pts @ depth_from_color[2, :3] + depth_from_color[2, 3]
        win = sliding_window_view(np.pad(z_color, 2, mode="edge"), (5, 5))
        edge = (win.max(axis=(-1, -2)) - win.min(axis=(-1, -2))) > 0.02  # depth steps: occlusion boundaries
        frames.append((depth, rgb, z_truth, edge, depth_intr))
    return replace(base, cameras=tuple(specs)), frames


def make_rig(overrides: dict[int, dict] | None = None) -> SoftRig:
    """overrides: {camera index: dict of SoftCameraSpec fields}."""
    cell, frames = world()
    specs = []
    for i, c in enumerate(cell.cameras):
        kw = dict(serial=c.serial, color_intrinsics=(c.fx, c.fy, c.cx, c.cy), depth_intrinsics=frames[i][4])
        kw.update((overrides or {}).get(i, {}))
        specs.append(SoftCameraSpec(**kw))
    rig = SoftRig(specs)
    for i, c in enumerate(cell.cameras):
        if c.serial in rig.cameras:
            rig[c.serial].set_frames(frames[i][0], frames[i][1])
    return rig


@pytest.fixture
def rig():
    r = make_rig()
    yield r
    r.close()


def cameras(rig: SoftRig, **kw) -> RealSenseCameras:
    kw.setdefault("warmup_frames", 1)
    kw.setdefault("timeout_s", 1.0)
    return RealSenseCameras(world()[0], source=rig, **kw)


def read_obs(cams: RealSenseCameras, tries: int = 3) -> Observation:
    for _ in range(tries):
        o = cams.read()
        if isinstance(o, Observation):
            return o
    raise AssertionError(f"no Observation in {tries} reads: {o} ({cams.last_error})")


def test_frames_come_out_with_the_right_shapes_dtypes_and_metadata(rig):
    cell = world()[0]
    with cameras(rig) as cams:
        assert cams.filter_chain() == CHAIN  # recommended order, decimation off at 640x480, align last
        o = read_obs(cams)
        assert o.rgb.shape == (3, H, W, 3) and o.rgb.dtype == np.uint8
        assert o.depth.shape == (3, H, W) and o.depth.dtype == np.uint16
        np.testing.assert_allclose(o.depth_scale, [0.001] * 3, rtol=1e-6)
        np.testing.assert_allclose(o.intrinsics, cell.intrinsics(), atol=1e-3)  # the colour stream's
        np.testing.assert_allclose(o.world_from_camera, np.stack([c.world_from_camera for c in cell.cameras]))
        assert o.camera_names == cell.camera_names and o.num_views == 3
        for i in range(3):
            np.testing.assert_array_equal(o.rgb[i], world()[1][i][1])  # colour passes through untouched
        assert np.isnan(o.joints).all() and o.world_from_link.shape == (0, 4, 4)
        o2 = read_obs(cams)
        assert np.all(cams.last_timestamps_ms > 0) and o2.timestamp > o.timestamp  # every read is new frames


@pytest.mark.parametrize("filters", [True, False], ids=["filtered", "unfiltered"])
def test_aligned_depth_matches_the_injected_geometry(rig, filters):
    kw = {} if filters else dict(postprocess=False, hole_filling=None)
    with cameras(rig, **kw) as cams:
        assert cams.filter_chain()[-1] == "align(color)"
        o = read_obs(cams)
        o = read_obs(cams)  # the temporal filter has seen a frame before
    for i, (depth_raw, _, z_truth, edge, _) in enumerate(world()[1]):
        m = ~edge & (z_truth < 4.0)  # the D435's useful range; not across occlusion edges
        d = o.depth[i] * 0.001
        assert (d[m] > 0).mean() > 0.98, f"camera {i}: aligned depth missing on {(d[m] == 0).mean():.1%} of pixels"
        ok = m & (d > 0)
        err = np.abs(d[ok] - z_truth[ok])
        assert np.median(err) < 0.002 and np.percentile(err, 95) < 0.005 and np.percentile(err, 99) < 0.008, (
            i, np.median(err), np.percentile(err, 95), np.percentile(err, 99))
        # over every pixel in range (edges included): few are off by > 1 cm after alignment, while the
        # injected depth-imager image, read as if it were in colour pixels, is off on many (control)
        in_range = z_truth < 4.0
        off = {}
        for key, img in (("aligned", d), ("raw", depth_raw * 0.001)):
            sel = in_range & (img > 0)
            off[key] = float((np.abs(img[sel] - z_truth[sel]) > 0.01).mean())
        assert off["aligned"] < 0.04 and off["raw"] > 4 * off["aligned"], (i, off)


def test_intrinsics_mismatch_is_an_error_naming_the_camera_field_and_values():
    rig = make_rig({1: dict(color_intrinsics=(600.0, 612.1, 319.8, 240.3))})
    try:
        with pytest.raises(CameraConfigError) as ei:
            cameras(rig)
        msg = str(ei.value)
        assert "'front_right'" in msg and "817612070001" in msg
        assert "fx: device 600.000" in msg and "611.700" in msg
        assert "fy" not in msg.split("fx:")[1].split(";")[0]  # only the wrong field is listed
        assert all(c.syncer is None for c in rig.cameras.values())  # everything opened was stopped again
    finally:
        rig.close()


def test_depth_scale_mismatch_is_an_error():
    rig = make_rig({2: dict(depth_scale=0.0001)})
    try:
        with pytest.raises(CameraConfigError, match=r"'top'.*depth_scale: device 0\.0001, .* 0\.001"):
            cameras(rig)
    finally:
        rig.close()


def test_a_missing_serial_is_an_error_naming_the_camera(rig):
    cell = world()[0]
    cams = list(cell.cameras)
    cams[0] = replace(cams[0], serial="000000000000")
    with pytest.raises(CameraError, match=r"'front_left'.*000000000000"):
        RealSenseCameras(replace(cell, cameras=tuple(cams)), source=rig, warmup_frames=0)


def test_a_stalled_camera_yields_frame_timeout_and_recovers(rig):
    with cameras(rig, timeout_s=0.3) as cams:
        read_obs(cams)
        rig["817612070001"].stall()
        time.sleep(0.05)
        outs = [cams.read() for _ in range(2)]  # the first may still get a frame queued before the stall
        to = outs[-1]
        assert isinstance(to, FrameTimeout), outs
        assert to.camera == "front_right"
        assert 0.3 <= to.waited_s < 1.0
        assert "front_right" in cams.last_error
        rig["817612070001"].resume()
        assert isinstance(read_obs(cams), Observation)


def test_frames_are_matched_by_timestamp():
    rig = make_rig({1: dict(time_offset_ms=6.0), 2: dict(time_offset_ms=-5.0)})
    try:
        with cameras(rig, max_skew_ms=15.0) as cams:
            last = None
            for _ in range(3):
                read_obs(cams)
                ts = cams.last_timestamps_ms
                assert ts.max() - ts.min() <= 15.0
                if last is not None:
                    assert np.all(ts > last)
                last = ts
    finally:
        rig.close()


def test_a_camera_whose_frames_never_match_times_out_naming_it():
    rig = make_rig({1: dict(time_offset_ms=250.0)})
    try:
        with cameras(rig, max_skew_ms=20.0, timeout_s=0.3) as cams:
            to = cams.read()
            assert isinstance(to, FrameTimeout) and to.camera == "front_right"
            assert "within 20 ms" in cams.last_error
            # with a tolerance wider than the offset the same cameras match
            cams.max_skew_ms = 400.0
            assert isinstance(read_obs(cams), Observation)
    finally:
        rig.close()


def test_robot_state_comes_from_the_arm_and_gripper(rig):
    class Arm:
        def joints(self):
            return np.arange(6.0)

        def link_poses(self):
            return np.stack([np.eye(4)] * 4)

    class Gripper:
        def width(self):
            return 0.042

    with cameras(rig, arm=Arm(), gripper=Gripper()) as cams:
        o = read_obs(cams)
    np.testing.assert_array_equal(o.joints, np.arange(6.0))
    assert o.world_from_link.shape == (4, 4, 4) and o.gripper_width == 0.042


def test_an_attached_camera_needs_the_arm(rig):
    cell = world()[0]
    cams = list(cell.cameras)
    cams[2] = replace(cams[2], world_from_camera=None, attached_to="wrist_3_link", link_from_camera=np.eye(4))
    with pytest.raises(CameraConfigError, match="attached to a robot link"):
        RealSenseCameras(replace(cell, cameras=tuple(cams)), source=rig)


def test_real_context_without_devices_says_which_camera_is_missing():
    """The hardware path on a host with no RealSense: a real rs.context() lists nothing."""
    assert connected_serials(rs.context()) == {}
    with pytest.raises(CameraError, match=r"camera 'front_left': no RealSense with serial 817612070431 .*none.*USB 3"):
        RealSenseCameras(load_cell("d435x3"), source=PipelineSource(rs.context()))


def test_soft_devices_answer_like_hardware_in_a_context(rig):
    serials = connected_serials(rig.context())
    assert sorted(serials) == sorted(c.serial for c in world()[0].cameras)
    dev = next(iter(serials.values()))
    assert dev.get_info(rs.camera_info.usb_type_descriptor) == "3.2"


def test_list_cameras_gives_what_the_cell_file_needs(rig):
    rows = {r["serial"]: r for r in list_cameras(rig.context())}
    for c in world()[0].cameras:
        r = rows[c.serial]
        assert (r["width"], r["height"]) == (W, H) and r["usb"] == "3.2"
        assert r["fx"] == pytest.approx(c.fx, abs=1e-3) and r["cy"] == pytest.approx(c.cy, abs=1e-3)
        assert r["depth_scale"] == pytest.approx(0.001)


def test_an_unplugged_camera_is_a_frame_timeout_not_an_exception(rig):
    class Unplugged:
        def poll_for_frames(self):
            raise RuntimeError("Frame didn't arrive within 5000 (device disconnected)")

        def try_wait_for_frames(self, timeout_ms):
            raise RuntimeError("device disconnected")

    with cameras(rig, timeout_s=0.3) as cams:
        read_obs(cams)
        cams.streams[0].frames = Unplugged()
        to = cams.read()
        assert isinstance(to, FrameTimeout) and to.camera == "front_left" and to.waited_s < 1.0
        assert "device disconnected" in cams.last_error
