"""Real demonstrations: `record_demo` against the loopback peers, then `from-demo` into a dataset.

The arm is the REAL ur_rtde client against the UR controller emulator (tests/peers/ur_emulator.py,
kinematic backend, teach mode emulated as URScript's teach_mode()/end_teach_mode(); the test
moves the arm "by hand" with the emulator's hand_move), the gripper the RG6 Modbus driver against
the RG6 server, the cameras the RealSense driver on software devices. Nothing skips; each test is
bounded (a timer kills the emulator, SIGALRM fails the test).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "peers"))
import ur_emulator as emu_mod  # noqa: E402
from rg6_server import RG6Server  # noqa: E402

from gondola_rt.cell import CameraSpec, load_cell  # noqa: E402
from gondola_rt.data import rle  # noqa: E402

HOST = emu_mod.LOOPBACK
H, W = 120, 160
TEST_LIMIT_S = 40.0
OBJECT_MM = 40.0


@pytest.fixture(scope="module")
def emulator():
    import rtde_control  # noqa: F401  (a hard requirement: fail, never skip)

    with emu_mod.started_emulator(cell="d435x3") as proc:
        yield proc


@pytest.fixture
def emu(emulator):
    with emu_mod.bounded(emulator, TEST_LIMIT_S) as e:
        yield e


def _scene(i: int) -> tuple[np.ndarray, np.ndarray]:
    """A grey table with a red square (the cube) and a blue ring (the bowl), shifted per view."""
    rgb = np.full((H, W, 3), 110, np.uint8)
    rgb[40 + 4 * i:60 + 4 * i, 30:50] = (220, 30, 30)
    rgb[30:80, 90 + 3 * i:140 + 3 * i] = (30, 40, 220)
    rgb[45:65, 105 + 3 * i:125 + 3 * i] = 110
    return np.full((H, W), 800, np.uint16), rgb


@pytest.fixture
def devices(emu):
    """(cell, arm, gripper, cameras, rg6 server) on the loopback peers; all closed afterwards."""
    import pyrealsense2  # noqa: F401

    from gondola_rt.drivers.realsense import RealSenseCameras
    from gondola_rt.drivers.rg6 import RG6Gripper
    from gondola_rt.drivers.ur5 import UR5Arm
    from peers.realsense_soft import SoftCameraSpec, SoftRig

    base = load_cell("d435x3")
    specs = [CameraSpec(name=n, serial=f"90000000{i:04d}", width=W, height=H, fx=150.0, fy=150.0, cx=W / 2,
                        cy=H / 2, world_from_camera=np.eye(4))
             for i, n in enumerate(("front", "side"))]
    cell = replace(base, cameras=tuple(specs))
    rig = SoftRig([SoftCameraSpec(serial=s.serial, color_intrinsics=(s.fx, s.fy, s.cx, s.cy), width=W, height=H)
                   for s in specs])
    for i, s in enumerate(specs):
        rig[s.serial].set_frames(*_scene(i))
    srv = RG6Server(object_width_mm=OBJECT_MM).__enter__()
    arm = gripper = cams = None
    try:
        arm = UR5Arm(cell, host=HOST)
        gripper = RG6Gripper(cell.gripper, host=srv.host, port=srv.port)
        cams = RealSenseCameras(cell, source=rig, arm=arm, gripper=gripper, warmup_frames=1, postprocess=False,
                                hole_filling=None)
        yield cell, arm, gripper, cams, srv
    finally:
        for d in (cams, gripper, arm):
            if d is not None:
                d.close()
        rig.close()
        srv.__exit__(None, None, None)


def _wait(cond, what: str, timeout: float = 15.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


class _Hand:
    """The operator: moves the arm through the emulator while record_demo runs in the main thread."""

    def __init__(self, emu, commands: "queue.Queue[str]", echoed: list[str]) -> None:
        self.emu, self.commands, self.echoed = emu, commands, echoed
        self.error: BaseException | None = None

    def seen(self, text: str) -> int:
        return sum(1 for e in self.echoed if text in e)

    def move(self, joints, rests_before: int) -> None:
        self.emu.hand_move(joints, speed=0.8)
        _wait(lambda: self.seen(": rest") > rests_before, "the rest frame after a hand move")

    def key(self, k: str, echo: str, before: int) -> None:
        self.commands.put(k)
        _wait(lambda: self.seen(echo) > before, f"{echo!r} after key {k!r}")

    def run(self, script) -> threading.Thread:
        def go() -> None:
            try:
                _wait(lambda: self.emu.state()["teach_mode"] and self.seen(": start"), "teach mode and the first frame")
                script(self)
            except BaseException as e:  # reported by the test
                self.error = e
                self.commands.put("q")

        t = threading.Thread(target=go, daemon=True)
        t.start()
        return t


def _plans_file(path: Path) -> Path:
    path.write_text(json.dumps(["Grasp the <p> red cube </p>[SEG].", "grasp the red cube",
                                "Move the grasped object to <p> blue bowl </p>[SEG].", "Release."]))
    return path


def _annotations(path: Path, keysteps: int) -> Path:
    """Boxes for the cube, a polygon and an RLE for the bowl, on every keystep image."""
    cube_box = [30, 40, 20, 20]
    bowl_poly = [[90, 30, 140, 30, 140, 80, 90, 80]]
    bowl_mask = np.zeros((H, W), bool)
    bowl_mask[30:80, 93:143] = True
    images, anns = [], []
    for k in range(keysteps):
        for view in ("front", "side"):
            images.append({"id": len(images) + 1, "file_name": f"frames/k{k:02d}_{view}.png", "height": H, "width": W})
            anns.append({"id": len(anns) + 1, "image_id": len(images), "category_id": 1, "bbox": cube_box})
            seg = rle.encode(bowl_mask) if view == "side" else bowl_poly
            anns.append({"id": len(anns) + 1, "image_id": len(images), "category_id": 2, "segmentation": seg})
    path.write_text(json.dumps({"images": images, "categories": [{"id": 1, "name": "red cube"},
                                                                  {"id": 2, "name": "blue bowl"}],
                                "annotations": anns}))
    return path


def test_a_hand_guided_demo_is_recorded_converted_and_validated(devices, emu, tmp_path, capsys):
    from gondola_rt.cli import main
    from gondola_rt.data.demo_record import DemoRecordConfig, load_trajectory, record_demo
    from gondola_rt.data.from_demo import load_demo
    from gondola_rt.record import load_episode

    cell, arm, gripper, cams, srv = devices
    home = np.array(cell.robot.home_joints, float)
    over_cube = home + [0.35, -0.1, 0.15, 0.0, 0.0, 0.0]
    over_bowl = over_cube + [-0.6, 0.12, -0.1, 0.0, 0.0, 0.1]
    commands: "queue.Queue[str]" = queue.Queue()
    echoed: list[str] = []
    hand = _Hand(emu, commands, echoed)

    def script(h: _Hand) -> None:
        h.move(over_cube, 0)
        h.key("c", ": closed", 0)
        h.move(over_bowl, 1)
        h.key("o", ": opened", 0)
        h.commands.put("q")

    demo_dir = tmp_path / "demo"
    t = hand.run(script)
    cfg = DemoRecordConfig(out=str(demo_dir), instruction="put the red cube in the blue bowl", task="cube_in_bowl",
                           cell="d435x3", rate_hz=20.0)
    summary = record_demo(cfg, arm, gripper, cams, commands, echo=echoed.append)
    t.join(5.0)
    assert hand.error is None, (hand.error, echoed, [e for e in emu.log()["events"] if e["event"] != "motion_started"])
    assert summary.status == "done" and summary.gripper_changes == 2, summary
    st = emu.state()
    assert not st["teach_mode"] and st["program_running"]  # left by endTeachMode, the script still runs
    events = [e["event"] for e in emu.log()["events"] if e["event"] in ("teach_mode", "end_teach_mode")]
    assert events == ["teach_mode", "end_teach_mode"]
    assert srv.emulator.width_mm > 100  # opened again at the end

    ep = load_episode(demo_dir)
    assert ep.end["status"] == "done" and ep.meta["kind"] == "demonstration"
    assert [s.info["event"] for s in ep.steps] == ["start", "rest", "closed", "rest", "opened"]
    dense = load_trajectory(demo_dir)
    traj = dense.trajectory
    assert len(traj) == summary.samples > 40
    assert np.abs(traj.joints[-1] - over_bowl).max() < 1e-3  # the hand's moves are in the dense trajectory
    changes = np.flatnonzero(traj.gripper_open[1:] != traj.gripper_open[:-1]) + 1
    assert len(changes) == 2 and not traj.gripper_open[changes[0]] and traj.gripper_open[changes[1]]

    demo = load_demo(demo_dir)
    assert set(changes.tolist()) <= set(demo.keysteps)  # keysteps at the gripper changes
    assert [demo.frames[i].event for i in demo.kept] == ["start", "rest", "closed", "rest", "opened"]
    assert [demo.frames[i].gripper_open for i in demo.kept] == [True, True, False, False, True]

    assert main(["data", "keysteps", str(demo_dir)]) == 0
    assert "5 keysteps, 4 segment(s)" in capsys.readouterr().out
    assert main(["data", "from-demo", str(demo_dir), "--export-frames", str(tmp_path / "frames"),
                 "--plans", str(_plans_file(tmp_path / "plans.json"))]) == 0
    template = json.loads((tmp_path / "frames/annotations.template.json").read_text())
    names = [im["file_name"] for im in template["images"]]
    assert names == [f"k{k:02d}_{v}.png" for k in range(5) for v in ("front", "side")]
    assert all((tmp_path / "frames" / n).is_file() for n in names)
    assert [c["name"] for c in template["categories"]] == ["red cube", "blue bowl"]

    out = tmp_path / "dataset"
    rc = main(["data", "from-demo", str(demo_dir), "--masks", str(_annotations(tmp_path / "ann.json", 5)),
               "--plans", str(_plans_file(tmp_path / "plans.json")), "--out", str(out)])
    assert rc == 0, capsys.readouterr()
    capsys.readouterr()
    assert main(["data", "validate", str(out)]) == 0, capsys.readouterr().out
    lines = [json.loads(x) for x in (out / "planning.jsonl").read_text().splitlines()]
    assert [x["plan"]["action"] for x in lines] == ["grasp", "grasp", "move grasped object", "release"]
    assert [x["history"] for x in lines] == [[], [], ["grasp the red cube"],
                                            ["grasp the red cube", "move the grasped object to blue bowl"]]
    cube = rle.decode(lines[0]["masks"][0]["rle"][0])
    assert cube.sum() == 400 and cube[40:60, 30:50].all()  # the box, filled
    bowl = rle.decode(lines[2]["masks"][0]["rle"][1])
    assert bowl.sum() == 50 * 50 and bowl[30:80, 93:143].all()  # the RLE, as given
    ref = [json.loads(x) for x in (out / "referring.jsonl").read_text().splitlines()]
    assert len(ref) == 5 and [o["name"] for o in ref[0]["objects"]] == ["blue bowl", "red cube"]
    meta = json.loads((out / "episodes/cube_in_bowl+real/seed0000/meta.json").read_text())
    assert meta["num_keysteps"] == 5 and [p["action"] for p in meta["plan"]] == ["grasp", "move grasped object", "release"]

    # a second demonstration goes into the same folder as the next seed, and the folder stays valid
    rc = main(["data", "from-demo", str(demo_dir), "--masks", str(tmp_path / "ann.json"),
               "--plans", str(tmp_path / "plans.json"), "--out", str(out)])
    assert rc == 0 and (out / "episodes/cube_in_bowl+real/seed0001/meta.json").is_file()
    capsys.readouterr()
    assert main(["data", "validate", str(out)]) == 0, capsys.readouterr().out

    # a plan file with the wrong number of segments is refused, naming the counts
    (tmp_path / "short.json").write_text(json.dumps(["Release."]))
    rc = main(["data", "from-demo", str(demo_dir), "--masks", str(tmp_path / "ann.json"),
               "--plans", str(tmp_path / "short.json"), "--out", str(tmp_path / "other")])
    err = capsys.readouterr().err
    assert rc == 1 and "gives 1 plan(s)" in err and "4 keystep segment(s)" in err, err


def test_teach_mode_is_left_after_an_interrupt(devices, emu, tmp_path):
    from gondola_rt.data.demo_record import DemoRecordConfig, load_trajectory, record_demo
    from gondola_rt.record import load_episode

    cell, arm, gripper, cams, _ = devices
    home = np.array(cell.robot.home_joints, float)
    commands: "queue.Queue[str]" = queue.Queue()
    echoed: list[str] = []
    hand = _Hand(emu, commands, echoed)

    def script(h: _Hand) -> None:
        h.emu.hand_move(home + [0.5, 0, 0, 0, 0, 0], speed=0.5)
        _wait(lambda: h.emu.state()["hand_moving"], "the hand to move the arm")
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C in the middle of the demonstration

    t = hand.run(script)
    cfg = DemoRecordConfig(out=str(tmp_path / "demo"), instruction="grasp the red cube", rate_hz=20.0)
    with pytest.raises(KeyboardInterrupt):
        record_demo(cfg, arm, gripper, cams, commands, echo=echoed.append)
    t.join(5.0)
    assert hand.error is None, hand.error
    st = emu.state()
    assert not st["teach_mode"] and not st["hand_moving"], st
    ends = [e for e in emu.log()["events"] if e["event"] == "end_teach_mode"]
    assert [e["why"] for e in ends] == ["end_teach_mode()"]  # endTeachMode, not the program being stopped
    assert not arm.teaching
    ep = load_episode(tmp_path / "demo")
    assert ep.end["status"] == "interrupted" and ep.steps[0].info["event"] == "start"
    assert len(load_trajectory(tmp_path / "demo").trajectory) >= 1


def test_teach_mode_frees_the_arm_for_a_hand_and_refuses_moves(devices, emu):
    cell, arm, *_ = devices
    q0 = np.array(cell.robot.home_joints, float)
    with pytest.raises(RuntimeError, match="not in teach mode"):
        emu.hand_move(q0 + 0.1)  # position control holds against a hand
    with arm.teach_mode():
        emu.hand_move(q0 + [0.2, 0, 0, 0, 0, 0], speed=1.0)
        _wait(lambda: not emu.state()["hand_moving"], "the hand move")
        assert abs(arm.joints()[0] - (q0[0] + 0.2)) < 1e-3  # read back through RTDE receive
        assert arm.move_to(arm.tcp_pose()) is False and "teach mode" in arm.last_error
        assert [c["name"] for c in emu.log()["commands"]].count("MOVEL") == 0  # refused before sending
    assert not emu.state()["teach_mode"]
    with pytest.raises(RuntimeError, match="not in teach mode"):
        emu.hand_move(q0)


def test_the_pendant_works_the_gripper_and_the_recorder_sees_it(devices, emu, tmp_path):
    from gondola_rt.data.demo_record import DemoRecordConfig, load_trajectory, record_demo
    from gondola_rt.record import load_episode

    cell, arm, gripper, cams, srv = devices
    commands: "queue.Queue[str]" = queue.Queue()
    echoed: list[str] = []
    hand = _Hand(emu, commands, echoed)

    def script(h: _Hand) -> None:
        h.commands.put("c")  # ignored: the pendant has the gripper
        srv.emulator.write(16, 0, [400, 0, 16])  # the operator closes it on the Compute Box
        _wait(lambda: h.seen(": gripper") > 0, "the frame of the gripper change")
        h.commands.put("q")

    t = hand.run(script)
    cfg = DemoRecordConfig(out=str(tmp_path / "demo"), instruction="grasp the red cube", rate_hz=20.0,
                           gripper_control="external")
    summary = record_demo(cfg, arm, gripper, cams, commands, echo=echoed.append)
    t.join(5.0)
    assert hand.error is None, hand.error
    assert summary.gripper_changes == 1
    writes = [w for w in srv.emulator.writes if w[1] == 0]
    assert len(writes) == 1  # only the pendant's: the recorder sent nothing
    ep = load_episode(tmp_path / "demo")
    assert [s.info["event"] for s in ep.steps] == ["start", "gripper"]
    g = load_trajectory(tmp_path / "demo").trajectory.gripper_open
    assert g[0] and not g[-1] and np.count_nonzero(g[1:] != g[:-1]) == 1


def test_annotations_read_rle_polygons_and_boxes_and_name_what_is_wrong(tmp_path):
    from gondola_rt.data.from_demo import DemoConvertError, load_annotations, load_plans, plan_steps

    m = np.zeros((H, W), bool)
    m[10:20, 5:9] = True
    counts = [int(x) for x in rle.counts_of(m)]
    coco = {"images": [{"id": 7, "file_name": "x/k01_front.png"}, {"id": 8, "file_name": "k01_side.png"}],
            "categories": [{"id": 1, "name": "red cube"}, {"id": 2, "name": "bowl"}],
            "annotations": [{"image_id": 7, "category_id": 1, "segmentation": {"size": [H, W], "counts": counts}},
                            {"image_id": 7, "category_id": 1, "bbox": [100, 50, 10, 5]},
                            {"image_id": 8, "category_id": 2, "segmentation": [[0, 0, 9, 0, 9, 9, 0, 9]]}]}
    p = tmp_path / "a.json"
    p.write_text(json.dumps(coco))
    got = load_annotations(str(p), ["front", "side"], 3, (H, W))
    cube = got[(1, "front")]["red cube"]
    assert cube[10:20, 5:9].all() and cube[50:55, 100:110].all() and cube.sum() == 40 + 50  # RLE + box merged
    assert got[(1, "side")]["bowl"][0:10, 0:10].all() and set(got) == {(1, "front"), (1, "side")}

    coco["images"][0]["file_name"] = "k09_front.png"
    p.write_text(json.dumps(coco))
    with pytest.raises(DemoConvertError, match=r"images\[0\].file_name 'k09_front.png': keystep 9"):
        load_annotations(str(p), ["front", "side"], 3, (H, W))
    coco["images"][0]["file_name"] = "front_1.png"
    p.write_text(json.dumps(coco))
    with pytest.raises(DemoConvertError, match=r"expected k<NN>_<view>.png"):
        load_annotations(str(p), ["front", "side"], 3, (H, W))
    coco["images"][0]["file_name"] = "k01_front.png"
    coco["annotations"][2].pop("segmentation")
    p.write_text(json.dumps(coco))
    with pytest.raises(DemoConvertError, match=r"annotations\[2\].segmentation: no 'segmentation'"):
        load_annotations(str(p), ["front", "side"], 3, (H, W))

    plans = load_plans(None, "grasp the red cube, move grasped object to bowl, release")
    assert [x.action for x in plans] == ["grasp", "move grasped object", "release"]
    steps, of_segment = plan_steps(load_plans(None, "grasp the red cube, grasp the red cube, release"))
    assert [s.action for s in steps] == ["grasp", "release"] and of_segment == [0, 0, 1]
    (tmp_path / "bad.json").write_text(json.dumps(["Fly to the moon."]))
    with pytest.raises(DemoConvertError, match=r"plans\[0\]: 'Fly to the moon.' is not a plan"):
        load_plans(str(tmp_path / "bad.json"), "")


def test_a_protective_stop_ends_the_recording_with_an_error(devices, emu, tmp_path):
    from gondola_rt.data.demo_record import DemoRecordConfig, DemoRecordError, record_demo
    from gondola_rt.record import load_episode

    cell, arm, gripper, cams, _ = devices
    commands: "queue.Queue[str]" = queue.Queue()
    echoed: list[str] = []
    hand = _Hand(emu, commands, echoed)
    t = hand.run(lambda h: h.emu.inject("protective_stop"))
    cfg = DemoRecordConfig(out=str(tmp_path / "demo"), instruction="grasp the red cube", rate_hz=20.0)
    with pytest.raises(DemoRecordError, match="free-drive ended by the controller: .*PROTECTIVE_STOP"):
        record_demo(cfg, arm, gripper, cams, commands, echo=echoed.append)
    t.join(5.0)
    assert hand.error is None, hand.error
    assert not emu.state()["teach_mode"] and not arm.teaching
    ep = load_episode(tmp_path / "demo")
    assert ep.end["status"] == "error" and "PROTECTIVE_STOP" in ep.end["reason"]
