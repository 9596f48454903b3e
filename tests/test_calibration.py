"""Eye-to-hand calibration (`gondola_rt.cell.calibration`, `gondola-rt calibrate`) on synthetic data.

The ground truth is the cell file's cameras; the board sits on the tool with a mount that is
not the nominal one. Captures come from the planned poses, as (a) board corners projected
directly into the cameras plus pixel noise (detection-free), (b) ChArUco images rendered by
`CharucoBoard.generateImage` and warped into each camera by the homography of its pose (the real
detector runs on them; `gondola_rt.cell.synthetic_board`), (c) the whole `gondola-rt calibrate`
run with the arm moved through ur_rtde against the UR emulator and the cameras rendering the board
where the emulator's TCP is, and (d) its dry run offline, with no controller to reach.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from gondola_rt.cell import synthetic_board as synthetic
from gondola_rt.cell import kinematics as kin
from gondola_rt.cell.calibration import (
    BoardSpec,
    CalibrationError,
    Capture,
    Detection,
    board_pose,
    board_visible,
    check_pose_diversity,
    default_tool_from_board,
    detect_board,
    plan_poses,
    solve_eye_to_hand,
)
from gondola_rt.cell import load_cell


CELL = load_cell("d435x3")
STATIC = [c for c in CELL.cameras if not c.is_attached]
BOARD = BoardSpec()  # 7x5, 40 mm squares, 30 mm markers, DICT_5X5_100
# the real mount: off the nominal one by a few mm and degrees (the solver must find it)
TOOL_FROM_BOARD = default_tool_from_board(BOARD) @ kin.matrix_from_ur_pose([0.004, -0.006, 0.012, 0.03, -0.04, 0.08])


def _errors(est, truth):
    return (1e3 * float(np.linalg.norm(est[:3, 3] - truth[:3, 3])),
            float(np.degrees(kin.quat_angle(kin.quat_from_matrix(est), kin.quat_from_matrix(truth)))))


def _project(cam, world_from_camera, world_from_board):
    cfb = kin.inv_rigid(world_from_camera) @ world_from_board
    p = BOARD.corners() @ cfb[:3, :3].T + cfb[:3, 3]
    uv = p[:, :2] / p[:, 2:] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
    inside = (p[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    facing = cfb[2, 2] > 0.2  # the printed face towards the camera (board z away from it)
    return uv, inside & facing


def _projected_captures(poses, rng, noise_px=0.2, truth=None):
    truth = truth or {c.name: np.asarray(c.world_from_camera) for c in STATIC}
    caps = []
    for p in poses:
        dets = {}
        for cam in STATIC:
            uv, ok = _project(cam, truth[cam.name], p.base_from_tool @ TOOL_FROM_BOARD)
            if ok.sum() >= 6:
                dets[cam.name] = Detection(np.nonzero(ok)[0], uv[ok] + rng.normal(0, noise_px, (int(ok.sum()), 2)))
        caps.append(Capture(p.base_from_tool.copy(), dets))
    return caps


def render_board(cam, world_from_camera, world_from_board, rng, board_img=None):
    """The board as camera `cam` sees it (grey u8 HxW): generateImage warped by K [r1 r2 t],
    a mid-grey background, a slight blur and sensor noise (the runtime's synthetic capture)."""
    return synthetic.render_board(BOARD, cam, world_from_camera, world_from_board, rng, board_img)


@pytest.fixture(scope="module")
def poses():
    return plan_poses(CELL, 24, BOARD, rng=np.random.default_rng(1))


# --- the board ---------------------------------------------------------------------------------------
def test_board_corners_are_opencvs_charuco_corner_ids():
    cv_corners = np.asarray(BOARD.cv_board().getChessboardCorners())
    assert np.allclose(BOARD.corners(), cv_corners)
    assert BoardSpec.parse("7x5", 40, 30, "DICT_5X5_100") == BOARD
    with pytest.raises(ValueError, match="COLSxROWS"):
        BoardSpec.parse("seven", 40, 30, "DICT_5X5_100")
    with pytest.raises(ValueError, match="smaller than the square"):
        BoardSpec(7, 5, 0.03, 0.04)


def test_a_rendered_board_is_detected_and_its_pose_recovered(poses):
    rng = np.random.default_rng(3)
    cam = CELL.camera(poses[0].camera)
    wfb = poses[0].base_from_tool @ TOOL_FROM_BOARD
    img = render_board(cam, np.asarray(cam.world_from_camera), wfb, rng)
    det = detect_board(np.repeat(img[..., None], 3, axis=2), BOARD)  # RGB like the cameras give
    assert det is not None and len(det.ids) == BOARD.num_corners
    uv, _ = _project(cam, np.asarray(cam.world_from_camera), wfb)
    assert np.abs(det.points - uv[det.ids]).max() < 1.0  # sub-pixel corners where the board is
    est, rms = board_pose(det, BOARD, cam.K)
    truth = kin.inv_rigid(np.asarray(cam.world_from_camera)) @ wfb
    mm, deg = _errors(est, truth)
    assert rms < 0.5 and mm < 5.0 and deg < 1.0
    assert detect_board(np.full_like(img, 110), BOARD) is None  # nothing there: None, not an error


# --- the solver --------------------------------------------------------------------------------------
def test_projected_corners_recover_every_camera(poses):
    caps = _projected_captures(poses, np.random.default_rng(2), noise_px=0.2)
    res = solve_eye_to_hand(caps, {c.name: c.K for c in STATIC}, BOARD)
    assert set(res.cameras) == {c.name for c in STATIC}
    for cam in STATIC:
        got = res.cameras[cam.name]
        mm, deg = _errors(got.world_from_camera, np.asarray(cam.world_from_camera))
        assert mm < 2.0 and deg < 0.2, (cam.name, mm, deg)
        # the residual is the noise: 0.2 px per axis is 0.28 px per corner
        assert 0.18 < got.reprojection_rms_px < 0.4 and got.views >= 3
    mm, deg = _errors(res.tool_from_board, TOOL_FROM_BOARD)
    assert mm < 2.0 and deg < 0.2
    assert len(res.pairs) == 3
    for p in res.pairs:
        assert p.views >= 1 and 0.0 < p.triangulated_rms_mm < 3.0 and p.pnp_rms_mm < 10.0
    text = res.format()
    assert "reprojection RMS" in text and "triangulated vs robot" in text


def test_a_wrong_prior_is_what_calibration_fixes(poses):
    """The cell's world_from_camera only aims the poses; the solution comes from the data."""
    rng = np.random.default_rng(4)
    truth = {c.name: np.asarray(c.world_from_camera) @ kin.matrix_from_ur_pose([0.03, -0.02, 0.01, 0.02, 0.03, -0.02])
             for c in STATIC}
    caps = _projected_captures(poses, rng, truth=truth)
    res = solve_eye_to_hand(caps, {c.name: c.K for c in STATIC}, BOARD)
    for cam in STATIC:
        mm, deg = _errors(res.cameras[cam.name].world_from_camera, truth[cam.name])
        assert mm < 2.0 and deg < 0.2
        assert _errors(np.asarray(cam.world_from_camera), truth[cam.name])[0] > 20.0  # the prior was off


def test_a_misdetection_is_left_out(poses):
    caps = _projected_captures(poses, np.random.default_rng(9))
    bad = next(c for c in caps if "front_left" in c.detections)
    d = bad.detections["front_left"]
    pts = d.points.copy()
    pts[:3] += [25.0, -20.0]  # three corners snapped to the wrong place (glare, a marker edge)
    bad.detections["front_left"] = Detection(d.ids, pts)
    res = solve_eye_to_hand(caps, {c.name: c.K for c in STATIC}, BOARD)
    views = sum("front_left" in c.detections for c in caps)
    assert res.cameras["front_left"].views == views - 1
    mm, deg = _errors(res.cameras["front_left"].world_from_camera, np.asarray(CELL.camera("front_left").world_from_camera))
    assert mm < 2.0 and deg < 0.2 and res.cameras["front_left"].reprojection_max_px < 2.0


def test_rendered_images_calibrate_within_2mm_and_0_2deg(poses):
    rng = np.random.default_rng(5)
    board_img = BOARD.render(80)
    caps = []
    for p in poses:
        dets = {}
        for cam in STATIC:
            img = render_board(cam, np.asarray(cam.world_from_camera), p.base_from_tool @ TOOL_FROM_BOARD, rng, board_img)
            d = detect_board(img, BOARD)
            if d is not None:
                dets[cam.name] = d
        caps.append(Capture(p.base_from_tool.copy(), dets))
    assert sum(len(c.detections) for c in caps) >= 30
    res = solve_eye_to_hand(caps, {c.name: c.K for c in STATIC}, BOARD)
    for cam in STATIC:
        got = res.cameras[cam.name]
        mm, deg = _errors(got.world_from_camera, np.asarray(cam.world_from_camera))
        assert mm < 2.0 and deg < 0.2, (cam.name, mm, deg)
        assert got.reprojection_rms_px < 0.6
    assert all(p.triangulated_rms_mm < 3.0 for p in res.pairs)


def test_a_degenerate_pose_set_is_a_clear_error(poses):
    # every capture rotates the tool about the same (base z) axis: the hand-eye problem is singular
    base = poses[0].base_from_tool
    degenerate = []
    for k in range(8):
        t = base.copy()
        t[:3, :3] = kin.matrix_from_rotvec([0, 0, np.radians(-20 + 6 * k)]) @ base[:3, :3]
        t[:3, 3] += [0.02 * k, -0.01 * k, 0.005 * k]
        degenerate.append(t)
    with pytest.raises(CalibrationError, match=r"degenerate pose set: every rotation .* is about one axis .*"
                                               r"\[0\.00 0\.00 1\.00\]"):
        check_pose_diversity(degenerate, "camera 'front_left'")
    # and through the solver, naming the camera
    rng = np.random.default_rng(6)
    cam = CELL.camera(poses[0].camera)
    caps = []
    for t in degenerate:
        uv, ok = _project(cam, np.asarray(cam.world_from_camera), t @ TOOL_FROM_BOARD)
        caps.append(Capture(t, {cam.name: Detection(np.nonzero(ok)[0], uv[ok] + rng.normal(0, 0.2, (int(ok.sum()), 2)))}))
    with pytest.raises(CalibrationError, match=f"camera '{cam.name}': degenerate pose set"):
        solve_eye_to_hand(caps, {cam.name: cam.K}, BOARD)
    with pytest.raises(CalibrationError, match="barely rotate"):
        check_pose_diversity([base, base @ kin.translation(0.1), base @ kin.translation(0, 0.1)])
    with pytest.raises(CalibrationError, match="2 usable captures"):
        check_pose_diversity(degenerate[:2])


def test_a_camera_that_rarely_saw_the_board_is_named(poses):
    caps = _projected_captures(poses, np.random.default_rng(7))
    for c in caps[2:]:
        c.detections.pop("overhead", None)
    with pytest.raises(CalibrationError, match=r"too few board detections for camera\(s\) 'overhead'"):
        solve_eye_to_hand(caps, {c.name: c.K for c in STATIC}, BOARD)


# --- the poses ---------------------------------------------------------------------------------------
def test_planned_poses_are_inside_the_workspace_reachable_and_seen(poses):
    assert len(poses) == 24 and [p.camera for p in poses[:8]] == [STATIC[0].name] * 8
    flange_from_tcp = kin.matrix_from_ur_pose(CELL.robot.tcp_offset)
    q = np.asarray(CELL.robot.home_joints)
    t = kin.tcp_from_joints(q, flange_from_tcp)
    for p in poses:
        assert CELL.workspace.contains(p.base_from_tool[:3, 3])
        assert board_visible(BOARD, p.base_from_tool @ default_tool_from_board(BOARD), CELL.camera(p.camera))
        path = kin.line_ik_path(q, t, p.base_from_tool, flange_from_tcp, pos_step=0.01, ang_step=0.05, max_jump=0.5)
        assert np.allclose(kin.tcp_from_joints(path[-1], flange_from_tcp), p.base_from_tool, atol=1e-6)
        q, t = path[-1], p.base_from_tool
    for cam in STATIC:
        check_pose_diversity([p.base_from_tool for p in poses if p.camera == cam.name], cam.name)
    with pytest.raises(CalibrationError, match="at least 3 per camera"):
        plan_poses(CELL, 5, BOARD)


# --- the whole run against the UR emulator -----------------------------------------------------------
sys.path.insert(0, str(Path(__file__).resolve().parent / "peers"))
import ur_emulator as emu_mod  # noqa: E402


def test_gondola_rt_calibrate_dry_run_then_run_through_ur_rtde_writes_the_cell(tmp_path, monkeypatch, capsys):
    try:
        import rtde_control  # noqa: F401
    except ImportError as e:
        pytest.fail(f"the calibrate run needs ur_rtde ({e})", pytrace=False)
    from gondola_rt.commands import calibrate as calibrate_command
    from gondola_rt.cli import main

    # the cell file's extrinsics are a prior 1-3 cm / 1-2 deg off the truth
    truth = {c.name: np.asarray(c.world_from_camera) for c in STATIC}
    doc = json.loads(CELL.path.read_text())
    prior_offsets = {"front_left": [0.02, -0.01, 0.01, 0.02, -0.01, 0.02], "front_right": [-0.01, 0.02, 0.0, 0.0, 0.02, -0.02],
                     "overhead": [0.015, 0.015, -0.02, -0.02, 0.0, 0.01]}
    for c in doc["cameras"]:
        c["world_from_camera"] = (truth[c["name"]] @ kin.matrix_from_ur_pose(prior_offsets[c["name"]])).tolist()
    doc["robot"]["urdf"] = str(CELL.robot.urdf)
    cell_file, out_file = tmp_path / "cell.json", tmp_path / "calibrated.json"
    cell_file.write_text(json.dumps(doc))
    seen = {}

    def cameras(r, arm):
        # the board on the tool where the controller says the TCP is, seen from the TRUE camera poses
        seen["cams"] = synthetic.BoardCameras(r.cell, r.cameras, BOARD, arm, world_from_camera=truth,
                                              tool_from_board=TOOL_FROM_BOARD, rng=np.random.default_rng(8))
        return seen["cams"]

    monkeypatch.setattr(calibrate_command, "open_cameras", cameras)
    limit = 80.0
    with emu_mod.fixed_ports_lock(timeout=120.0):
        emu_mod.wait_ports_free(list(emu_mod.DEFAULT_PORTS.values()), timeout=15.0)
        with emu_mod.URControllerEmulatorProcess(backend="kinematic", cell="d435x3") as emu:
            killer = threading.Timer(limit, lambda: emu.proc.kill())

            def on_alarm(signum, frame):
                raise TimeoutError(f"the calibrate run took over {limit + 3:.0f} s: {emu.stderr_tail()}")

            old = signal.signal(signal.SIGALRM, on_alarm)
            signal.setitimer(signal.ITIMER_REAL, limit + 3)
            killer.start()
            try:
                argv = ["calibrate", "--cell", str(cell_file), "--host", "127.0.0.1", "--poses", "9", "--settle", "0.02",
                        "--out", str(out_file)]
                assert main([*argv, "--dry-run"]) == 0
                dry = capsys.readouterr().out
                log = emu.log()
                assert not log.get("commands") and not log.get("scripts") and not log.get("packets")
                assert dry.count("moveL([") == 9 and "nothing moved, nothing written" in dry
                assert not out_file.exists() and "cams" not in seen
                rc = main(argv)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, old)
                killer.cancel()
            moves = [c for c in emu.log().get("commands", []) if c["name"] == "MOVEL"]
            st = emu.state()
    out = capsys.readouterr().out
    assert rc == 0, out
    assert seen["cams"].reads == 9 and len(moves) > 9  # 9 captures, then back the way it came
    start = kin.tcp_from_joints(np.asarray(CELL.robot.home_joints), kin.matrix_from_ur_pose(CELL.robot.tcp_offset))
    assert np.allclose(moves[-1]["args"]["target"][:3], start[:3, 3], atol=1e-6)
    assert np.allclose(st["tcp_pose"][:3], start[:3, 3], atol=1e-4) and st["program_running"] is False
    assert "reprojection RMS" in out and "triangulated vs robot" in out and f"into {out_file}" in out
    new = load_cell(out_file)
    for cam in STATIC:
        mm, deg = _errors(np.asarray(new.camera(cam.name).world_from_camera), truth[cam.name])
        assert mm < 2.0 and deg < 0.2, (cam.name, mm, deg)
    assert json.loads(cell_file.read_text()) == doc  # --out: the input cell file is untouched


def test_calibrate_option_errors(capsys):
    from gondola_rt.cli import main

    with pytest.raises(SystemExit) as e:
        main(["calibrate", "--host", "127.0.0.1", "--cameras", "wrist"])
    assert e.value.code == 2 and "--cameras wrist: not static cameras" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["calibrate", "--host", "127.0.0.1", "--board", "7x5", "--square-mm", "30", "--marker-mm", "40"])
    assert e.value.code == 2 and "smaller than the square" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["calibrate", "--host", "127.0.0.1", "--dict", "DICT_NOPE"])
    assert e.value.code == 2 and "no dictionary 'DICT_NOPE'" in capsys.readouterr().err


def test_calibrate_dry_run_without_a_robot_rehearses_offline(tmp_path, capsys):
    """Nothing listens on the UR ports: the dry run plans, renders, detects, solves and reports."""
    import re

    from gondola_rt.cli import main

    out_file = tmp_path / "calibrated.json"
    before = CELL.path.read_bytes()
    with emu_mod.fixed_ports_lock(timeout=120.0):  # no emulator of another test on the fixed ports
        emu_mod.wait_ports_free(list(emu_mod.DEFAULT_PORTS.values()), timeout=15.0)
        rc = main(["calibrate", "--host", "127.0.0.1", "--dry-run", "--poses", "12", "--out", str(out_file)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "cannot reach the UR controller at 127.0.0.1" in out and "rehearsing offline" in out
    assert out.count("board seen by") == 12 and "triangulated vs robot" in out
    assert "nothing moved, nothing written" in out and f"would write world_from_camera into {out_file}" in out
    assert not out_file.exists() and CELL.path.read_bytes() == before
    # the solver ran on the detections: it finds the cameras where the synthetic world put them
    found = dict(re.findall(r"camera (\w+): .* position \[([-\d. ]+)\] m", out))
    assert set(found) == {c.name for c in STATIC}
    for cam in STATIC:
        pos = np.array(found[cam.name].split(), dtype=float)
        assert np.linalg.norm(pos - np.asarray(cam.world_from_camera)[:3, 3]) < 2e-3, (cam.name, pos)


def test_calibrate_without_a_robot_and_without_dry_run_fails(tmp_path, capsys):
    from gondola_rt.cli import main

    out_file = tmp_path / "calibrated.json"
    with emu_mod.fixed_ports_lock(timeout=120.0):
        emu_mod.wait_ports_free(list(emu_mod.DEFAULT_PORTS.values()), timeout=15.0)
        rc = main(["calibrate", "--host", "127.0.0.1", "--poses", "9", "--out", str(out_file)])
    captured = capsys.readouterr()
    assert rc == 1 and "cannot reach the UR controller" in captured.err and "nothing written" in captured.err
    assert "offline" not in captured.out and not out_file.exists()


def test_offline_dry_run_recovers_a_mount_and_refuses_over_max_rms(capsys):
    """`offline_dry_run` on the calibrate run's own objects; --max-rms applies as on the robot."""
    import argparse

    from gondola_rt.commands import calibrate as calibrate_command

    args = argparse.Namespace(cal_cell="d435x3", cal_cameras="front_left,overhead", cal_board="7x5",
                              cal_square_mm=40.0, cal_marker_mm=30.0, cal_dict="DICT_5X5_100", cal_poses=10,
                              cal_out=None, cal_host="127.0.0.1", cal_dry_run=True, cal_seed=2, cal_settle=0.5,
                              cal_max_rms=0.01)
    r = calibrate_command.resolve(args)
    lines = []
    rc, res = calibrate_command.offline_dry_run(r, lines.append)
    assert rc == 0 and set(res.cameras) == {"front_left", "overhead"}
    mm, deg = _errors(res.tool_from_board, default_tool_from_board(BOARD))
    assert mm < 2.0 and deg < 0.2
    assert any("NOT written: camera" in line and "--max-rms 0.01" in line for line in lines)
    assert lines[-1].endswith(f"would refuse to write {CELL.path}")
