"""Cell files: the built-in cells load, are sane, and bad files fail naming file and field."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from gondola_rt.cell import kinematics as kin
from gondola_rt.cell import CellError, load_cell, robot_dir, save_cell
from gondola_rt.cell.robot_shapes import parse_urdf, shapes_for_cell

ROBOT = robot_dir()


def _raw(name: str = "cell_d435x3.json") -> dict:
    return json.loads((ROBOT / name).read_text())


def _write(tmp_path: Path, data: dict, name: str = "cell_bad.json") -> Path:
    # next to a copy of the URDF so robot.urdf resolves
    shutil.copy(ROBOT / "ur5_rg6.urdf", tmp_path / "ur5_rg6.urdf")
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return p


def test_d435x3_cell() -> None:
    cell = load_cell("d435x3")
    assert cell.name == "d435x3" and cell.camera_names == ("front_left", "front_right", "overhead")
    centre = (cell.workspace.min + cell.workspace.max) / 2
    for cam in cell.cameras:
        assert (cam.width, cam.height) == (640, 480)
        assert 600 < cam.fx < 625 and 600 < cam.fy < 625
        assert cam.depth_scale == 0.001 and cam.serial.isdigit() and len(cam.serial) == 12
        t = cam.world_from_camera
        assert kin.is_rigid(t)[0]
        # the optical axis passes close to the workspace centre at table level
        eye, z = t[:3, 3], t[:3, 2]
        target = np.array([centre[0], centre[1], 0.0])
        off = np.linalg.norm(np.cross(target - eye, z))
        assert off < 0.25, (cam.name, off)
        assert z[2] < -0.3  # looking down at the table
        # image "down" (+y) points down in the world: the image is upright
        assert t[2, 1] < 0
    size = cell.workspace.max - cell.workspace.min
    np.testing.assert_allclose(size, [0.8, 1.1, 0.75])
    assert cell.table_height == 0.0 and cell.fusion_table_height == pytest.approx(0.005)
    assert cell.limits.tcp_speed <= 0.25 and cell.limits.tcp_accel <= 0.5
    g = cell.gripper
    assert (g.model, g.host, g.port, g.unit) == ("RG6", "192.168.1.1", 502, 65)
    assert (g.width_min, g.width_max, g.force_min, g.force_max) == (0.0, 0.16, 25.0, 120.0)
    assert cell.robot.urdf == (ROBOT / "ur5_rg6.urdf").resolve()
    np.testing.assert_allclose(cell.intrinsics()[:, 0], [c.fx for c in cell.cameras])


def test_gembench4_cell() -> None:
    cell = load_cell("gembench4")
    assert cell.camera_names == ("front", "left_shoulder", "right_shoulder", "wrist")
    for cam in cell.cameras:
        assert (cam.width, cam.height) == (256, 256)
    wrist = cell.camera("wrist")
    assert wrist.is_attached and wrist.attached_to == "wrist_3_link" and wrist.world_from_camera is None
    assert kin.is_rigid(wrist.link_from_camera)[0]
    assert wrist.link_from_camera[2, 2] > 0.9  # looks along the tool axis, past the fingertips
    assert not cell.camera("front").is_attached
    with pytest.raises(KeyError, match="no camera 'nope'"):
        cell.camera("nope")


@pytest.mark.parametrize("name", ["d435x3", "gembench4"])
def test_home_pose_and_tcp_offset_agree_with_the_urdf(name: str) -> None:
    cell = load_cell(name)
    tcp = kin.tcp_from_joints(cell.robot.home_joints)
    assert cell.workspace.contains(tcp[:3, 3])
    assert tcp[2, 2] < -0.99  # gripper pointing down at home
    desc = parse_urdf(cell.robot.urdf)
    flange_from_tcp = desc.fixed_transform("wrist_3_link", cell.robot.tcp_link)
    np.testing.assert_allclose(flange_from_tcp, kin.matrix_from_ur_pose(cell.robot.tcp_offset), atol=1e-12)
    shapes, _ = shapes_for_cell(cell)
    assert set(cell.self_filter.gripper_links) <= set(shapes.link_names)


def test_load_by_path_and_robot_dir_override(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cell = load_cell(ROBOT / "cell_d435x3.json")
    assert cell.path == (ROBOT / "cell_d435x3.json").resolve()
    alt = tmp_path / "robot"
    shutil.copytree(ROBOT, alt)
    data = _raw()
    data["table_height"] = -0.01
    (alt / "cell_d435x3.json").write_text(json.dumps(data))
    monkeypatch.setenv("GONDOLA_RT_ROBOT_DIR", str(alt))
    assert load_cell("d435x3").table_height == -0.01
    with pytest.raises(CellError, match="unknown cell 'd435x9'"):
        load_cell("d435x9")


def test_save_round_trip_with_calibrated_extrinsics(tmp_path: Path) -> None:
    cell = load_cell("d435x3")
    new = cell.camera("overhead").world_from_camera.copy()
    new[:3, 3] += [0.01, -0.02, 0.03]
    cal = cell.with_world_from_camera("overhead", new)
    out = save_cell(cal, tmp_path / "cell_cal.json")
    back = load_cell(out)
    np.testing.assert_allclose(back.camera("overhead").world_from_camera, new, atol=1e-9)
    np.testing.assert_allclose(back.camera("front_left").world_from_camera,
                               cell.camera("front_left").world_from_camera, atol=1e-9)
    assert back.robot.urdf == cell.robot.urdf  # outside the cell's folder: written absolute
    # saved where it was loaded from (next to its URDF) the file comes back byte for byte
    alt = tmp_path / "robot"
    shutil.copytree(ROBOT, alt)
    before = (alt / "cell_d435x3.json").read_text()
    here = save_cell(load_cell(alt / "cell_d435x3.json"))
    assert here == (alt / "cell_d435x3.json").resolve() and here.read_text() == before
    with pytest.raises(CellError, match="rigid 4x4"):
        cell.with_world_from_camera("overhead", np.eye(4) * 2)


def _mutate(path: str, value, data: dict) -> dict:
    d = copy.deepcopy(data)
    keys = path.split(".")
    cur = d
    for k in keys[:-1]:
        cur = cur[int(k)] if isinstance(cur, list) else cur[k]
    last = keys[-1]
    if value is _DELETE:
        del cur[last]
    elif isinstance(cur, list):
        cur[int(last)] = value
    else:
        cur[last] = value
    return d


_DELETE = object()
_SCALED = [[0.67, 0, 0, 0], [0, 0.67, 0, 0], [0, 0, 0.67, 0], [0, 0, 0, 1]]


@pytest.mark.parametrize(
    "path, value, message",
    [
        ("cameras.1.world_from_camera", _SCALED, "cameras[1].world_from_camera must be a rigid 4x4 (got det 0.3"),
        ("cameras.0.world_from_camera", [[1, 0, 0]], "cameras[0].world_from_camera must be a 4x4 list of rows"),
        ("cameras.2.width", "640", "cameras[2].width must be an integer (got '640')"),
        ("cameras.0.fx", -1.0, "cameras[0].fx must be > 0 (got -1.0)"),
        ("cameras.0.cx", 900.0, "cameras[0].cx must be in [0.0, 640.0] (got 900.0)"),
        ("cameras.1.name", "front_left", "cameras[1].name must be unique"),
        ("cameras.0.serial", _DELETE, "cameras[0] is missing serial"),
        ("cameras.0.focal", 1.0, "cameras[0] has unknown field(s) focal"),
        ("cameras.0.depth_range", [2.0, 1.0], "cameras[0].depth_range must be [near, far]"),
        ("cameras.0.attached_to", "wrist_3_link", "cameras[0].world_from_camera must be absent for a camera attached"),
        ("workspace.min", [0.1, -0.55], "workspace.min must be a list of 3 finite numbers"),
        ("workspace.max", [0.0, 0.55, 0.75], "workspace must have min < max on every axis"),
        ("table_height", 2.0, "table_height must lie inside the workspace z range"),
        ("limits.tcp_speed", 1.0, "limits.tcp_speed must be in [0.001, 0.25] (got 1.0)"),
        ("limits.tcp_accel", _DELETE, "limits is missing tcp_accel"),
        ("gripper.width_range", [0.0, 1.6], "gripper.width_range must be [min, max] metres"),
        ("gripper.port", 70000, "gripper.port must be in [1, 65535] (got 70000)"),
        ("gripper.default_force", 200.0, "gripper.default_force must be in [25.0, 120.0]"),
        ("robot.urdf", "missing.urdf", "robot.urdf must name an existing URDF file"),
        ("robot.home_joints", [0, 0, 0], "robot.home_joints must be a list of 6 finite numbers"),
        ("self_filter.links.left_finger_link.padding", -0.1, "self_filter.links.left_finger_link.padding must be in"),
        ("format", "v0", "format must be 'gondola-rt-cell/1' (got 'v0')"),
    ],
)
def test_validation_errors_name_file_and_field(tmp_path: Path, path: str, value, message: str) -> None:
    bad = _write(tmp_path, _mutate(path, value, _raw()))
    with pytest.raises(CellError) as e:
        load_cell(bad)
    text = str(e.value)
    assert text.startswith(f"{bad}: "), text
    assert message in text, text


def test_error_for_a_built_in_cell_names_it_relative_to_the_repository(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    alt = tmp_path / "robot"
    shutil.copytree(ROBOT, alt)
    data = _mutate("cameras.1.world_from_camera", _SCALED, _raw())
    (alt / "cell_d435x3.json").write_text(json.dumps(data))
    monkeypatch.setenv("GONDOLA_RT_ROBOT_DIR", str(alt))
    with pytest.raises(CellError, match=r"^robot/cell_d435x3.json: cameras\[1\].world_from_camera must be a rigid"):
        load_cell("d435x3")


def test_attached_camera_needs_link_from_camera(tmp_path: Path) -> None:
    data = _raw("cell_gembench4.json")
    del data["cameras"][3]["link_from_camera"]
    with pytest.raises(CellError, match=r"cameras\[3\] is attached to 'wrist_3_link' and needs link_from_camera"):
        load_cell(_write(tmp_path, data))


def test_invalid_json_reports_the_line(tmp_path: Path) -> None:
    p = tmp_path / "cell_broken.json"
    p.write_text('{\n  "format": "gondola-rt-cell/1",\n  "name": \n}\n')
    with pytest.raises(CellError, match=r"cell_broken.json: not valid JSON at line 4"):
        load_cell(p)
    with pytest.raises(CellError, match="cannot read cell file"):
        load_cell(tmp_path / "nope.json")
