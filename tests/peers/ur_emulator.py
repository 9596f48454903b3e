#!/usr/bin/env python3
"""A UR controller emulator (loopback only) that the REAL ur_rtde client libraries connect to.

It serves, on 127.0.0.1 only, the three interfaces `rtde_control.RTDEControlInterface` and
`rtde_receive.RTDEReceiveInterface` use (robot_io.md §1.3, §1.5):

* **Dashboard server** (29999): a line protocol; greeting, `PolyscopeVersion`, `robotmode`,
  `safetymode`, `safetystatus`, `is in remote control`, `get serial number`, `programState`,
  `running`, `close safety popup`, `close popup`, `unlock protective stop` (refused until
  `unlock_delay` seconds after the stop, as on a real UR), `play`, `stop`, `pause`, `power on`,
  `power off`, `brake release`, `restart safety`, `load`, `quit`; anything else is answered
  `could not understand: '<line>'`. Several clients at once (ur_rtde holds one, the driver another).
* **RTDE protocol v2** (30004): header `>HB` (size incl. header, type); V (protocol version,
  v1 and v2 accepted), v (controller version), O (output recipe: frequency + names, answered with a
  recipe id and the type names, NOT_FOUND for unknown names), I (input recipe: names, answered with
  an id and types, IN_USE when another connection owns a register), S/P (start/pause), U (data
  packages: streamed at each connection's requested rate; received ones are decoded by their
  recipe and written into the input registers), M (text messages, ignored).
* **Script ports** (30003, the ScriptClient default, and 30002): programs (`def name(): ... end`)
  are accepted; a new program aborts the running one. A program that is ur_rtde's control script
  (`rtde_control.script`) is *emulated*: its main loop runs every controller cycle (8 ms, CB3) with
  the command-register handshake — the command id in `input_int_register_0` (+ the register
  offset injected into the script), arguments in `input_double_register_*` /
  `input_int_register_1`, `1` (ready) / `2` (done) in `output_int_register_0`, the async progress
  word in `output_int_register_2`, results in `output_double_register_*` / `output_int_register_1`.
  Commands: MOVEJ 1, MOVEJ_IK 2, MOVEL 3, MOVEL_FK 4, SPEED_STOP 15, SERVO_STOP 16, SET_PAYLOAD 17,
  SET_TCP 29, GET_INVERSE_KINEMATICS_ARGS 30, PROTECTIVE_STOP 31, STOPL 33, STOPJ 34,
  SET_WATCHDOG 35, IS_POSE/JOINTS_WITHIN_SAFETY_LIMITS 36/37, GET_TCP_OFFSET 40,
  GET_FORWARD_KINEMATICS 43/44, GET_INVERSE_KINEMATICS_DEFAULT 46, IS_STEADY 47, TEACH_MODE 18,
  END_TEACH_MODE 19, STOP_SCRIPT 255 (the ids of ur_rtde's `rtde.h`); any other id is recorded as unsupported and answered `done`, as
  the real script does for ids it has no branch for. Any other program runs for 0.1 s and ends.

The arm: a UR5 (CB3, PolyScope 3.15 by default, so ur_rtde runs at 125 Hz) whose joints follow the
commanded motions — a moveL is a straight TCP line (position lerp, orientation slerp) solved with
the analytic UR5 IK of `gondola_rt.cell.kinematics`, timed by an online trapezoid under the commanded
speed/acceleration; a moveJ a joint-space line. Two backends: `kinematic` (the joints are the
command) and `pybullet` (the pybullet stand-in `gondola_rt.sim.SimCell` is stepped in real time
with the commands as motor targets; a tracking error over 0.08 rad — the arm is blocked — is a
protective stop, as on the real arm). The RTDE watchdog (`rtde_set_watchdog` via SET_WATCHDOG)
stops the program and the arm when `input_int_register_<offset>` gets no update in 1/f s.

Teach mode (free-drive), as URScript's `teach_mode()` / `end_teach_mode()`: the arm follows a
hand instead of the program. The control channel's `hand_move` (joints, speed) moves it as a hand
would, and only in teach mode (an arm in position control holds against a hand: refused). Ending
the program in any way (stop script, a new program, the watchdog, a protective stop) ends teach
mode; the arm then holds where the hand left it. A motion command in teach mode is a runtime error
that stops the program (emulator choice: the manual says only that the arm cannot follow a
trajectory in this mode).

Faults (control channel): `protective_stop`, `emergency_stop`, `drop_connection` now or when the
running motion reaches a fraction of its path; `release_estop`. A protective stop halts the arm
(fast deceleration), stops the program and shows a popup; `unlock protective stop` clears it. An
emergency stop also powers the arm off (robot mode POWER_OFF) until it is released and the arm is
powered on and its brakes released. A dropped connection closes every client socket and refuses
new ones (`refuse_s` seconds, or until `reset`). `rtde_truncated` sends each RTDE client streaming at that
moment a data package cut off after its first bytes, then closes that connection (a controller that
dies mid-packet; new connections are served normally); `rtde_malformed` sends each one a data
package shorter than its recipe and a package of an unknown type, then streams on (a corrupt
packet on a live link).
`set dashboard_silent=true` makes the dashboard server accept connections and read lines but never
answer, the greeting included (a hung PolyScope); `false` (or `reset`) ends it.

Control channel: JSON lines on an ephemeral 127.0.0.1 port, printed as the first stdout line
(`UR-EMULATOR READY control=<port> ...`). Commands: ping, state, log, counters, program_text,
reset (also restores the startup settings), inject, release_estop, set (remote_control,
unlock_delay, polyscope), hand_move, shutdown. `URControllerEmulatorProcess` (below) runs the emulator as a
subprocess and talks to it. It must be a separate process: ur_rtde's constructors hold the GIL
while they wait for the controller, so an in-process Python server would deadlock.

Emulator simplifications, each documented where it is implemented: `play` restarts the last
uploaded program (a real UR plays the loaded .urp); rotation-dominated moveL are timed at 1 rad/s;
registers keep their values across programs; the realtime/secondary ports send no state stream.

Run by hand: `python tests/peers/ur_emulator.py --backend kinematic` (Ctrl-C to stop).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import math
import os
import re
import select
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

_REPO = Path(__file__).resolve().parents[2]
if str(_REPO) not in sys.path:  # appended: an installed gondola_rt wins over the tree
    sys.path.append(str(_REPO))

from gondola_rt.cell import kinematics as kin  # noqa: E402

LOOPBACK = "127.0.0.1"
DEFAULT_PORTS = {"dashboard": 29999, "rtde": 30004, "script": 30003, "secondary": 30002}
PORT_LOCK_FILE = Path(tempfile.gettempdir()) / "gondola-rt-ur-emulator-ports.lock"

# --- UR enums (RTDE guide; ur_rtde rtde_control_interface.h) ---------------------------------------
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
POWER_OFF, POWER_ON, IDLE, RUNNING = 3, 4, 5, 7
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
# safety_status_bits per safety mode: bit 0 normal, 1 reduced, 2 protective, 3 recovery, 4 safeguard,
# 5 system e-stop, 6 robot e-stop, 7 any e-stop, 8 violation, 9 fault, 10 stopped due to safety
SAFETY_BITS = {1: 1 << 0, 2: 1 << 1, 3: (1 << 2) | (1 << 10), 4: 1 << 3, 5: (1 << 4) | (1 << 10),
               6: (1 << 5) | (1 << 7) | (1 << 10), 7: (1 << 6) | (1 << 7) | (1 << 10), 8: (1 << 8) | (1 << 10),
               9: (1 << 9) | (1 << 10)}
STOPPING, STOPPED, PLAYING = 0, 1, 2  # runtime_state

# ur_rtde command ids (rtde.h RobotCommand::Type)
CMD_NAMES = {0: "NO_CMD", 1: "MOVEJ", 2: "MOVEJ_IK", 3: "MOVEL", 4: "MOVEL_FK", 6: "FORCE_MODE", 7: "FORCE_MODE_STOP",
             8: "ZERO_FT_SENSOR", 9: "SPEEDJ", 10: "SPEEDL", 11: "SERVOJ", 12: "SERVOC", 15: "SPEED_STOP",
             16: "SERVO_STOP", 17: "SET_PAYLOAD", 18: "TEACH_MODE", 19: "END_TEACH_MODE", 24: "SERVOL",
             25: "TOOL_CONTACT", 26: "GET_STEPTIME", 27: "GET_ACTUAL_JOINT_POSITIONS_HISTORY", 28: "GET_TARGET_WAYPOINT",
             29: "SET_TCP", 30: "GET_INVERSE_KINEMATICS_ARGS", 31: "PROTECTIVE_STOP", 33: "STOPL", 34: "STOPJ",
             35: "SET_WATCHDOG", 36: "IS_POSE_WITHIN_SAFETY_LIMITS", 37: "IS_JOINTS_WITHIN_SAFETY_LIMITS",
             38: "GET_JOINT_TORQUES", 39: "POSE_TRANS", 40: "GET_TCP_OFFSET", 41: "JOG_START", 42: "JOG_STOP",
             43: "GET_FORWARD_KINEMATICS_DEFAULT", 44: "GET_FORWARD_KINEMATICS_ARGS", 45: "MOVE_PATH",
             46: "GET_INVERSE_KINEMATICS_DEFAULT", 47: "IS_STEADY", 51: "MOVE_UNTIL_CONTACT", 58: "GET_ACTUAL_TOOL_FLANGE_POSE",
             59: "SET_GRAVITY", 60: "GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT",
             61: "GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS", 62: "START_CONTACT_DETECTION", 63: "STOP_CONTACT_DETECTION",
             64: "READ_CONTACT_DETECTION", 65: "SET_TARGET_PAYLOAD", 66: "DIRECT_TORQUE", 67: "GET_MASS_MATRIX",
             68: "GET_CORIOLIS_AND_CENTRIFUGAL_TORQUES", 69: "GET_TARGET_JOINT_ACCELERATIONS", 70: "GET_JACOBIAN",
             71: "GET_JACOBIAN_TIME_DERIVATIVE", 255: "STOP_SCRIPT"}
# commands the script's main loop treats as real-time (process, then signal ready at once); the set
# is read from the uploaded script's main loop when it can be (ur_rtde 1.6 adds 66-71)
REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58}

# --- RTDE ------------------------------------------------------------------------------------------
V_REQUEST_PROTOCOL_VERSION, V_GET_URCONTROL_VERSION = 86, 118  # 'V', 'v'
TEXT_MESSAGE, DATA_PACKAGE, SETUP_OUTPUTS, SETUP_INPUTS, START, PAUSE = 77, 85, 79, 73, 83, 80
TYPE_FMT = {"DOUBLE": "d", "UINT32": "I", "INT32": "i", "UINT64": "Q", "VECTOR6D": "6d", "VECTOR3D": "3d",
            "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I", "BOOL": "?", "UINT8": "B"}

_OUTPUT_TYPES = {
    "timestamp": "DOUBLE", "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D", "target_moment": "VECTOR6D", "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D",
    "actual_current": "VECTOR6D", "joint_control_output": "VECTOR6D", "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D", "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D", "actual_digital_input_bits": "UINT64", "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE", "robot_mode": "INT32", "joint_mode": "VECTOR6INT32", "safety_mode": "INT32",
    "safety_status": "INT32", "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE", "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32", "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D", "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32", "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE",
    "tool_mode": "UINT32", "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE", "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32", "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32", "payload": "DOUBLE", "payload_cog": "VECTOR3D",
    "payload_inertia": "VECTOR6D", "script_control_line": "UINT32", "ft_raw_wrench": "VECTOR6D",
    "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
    "speed_scaling_combined": "DOUBLE", "actual_tool_flange_pose": "VECTOR6D",
}
_INPUT_TYPES = {
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8", "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8", "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE", "external_force_torque": "VECTOR6D",
}
_REG = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")


def _register_type(name: str) -> str | None:
    m = _REG.match(name)
    if not m:
        return None
    kind, idx = m.group(2), int(m.group(3))
    if kind == "bit":
        return "BOOL" if 64 <= idx <= 127 else None
    if not 0 <= idx <= 47:
        return None
    return "INT32" if kind == "int" else "DOUBLE"


def output_type(name: str) -> str:
    return _OUTPUT_TYPES.get(name) or _register_type(name) or "NOT_FOUND"


def input_type(name: str) -> str:
    if name.startswith("output_"):
        return "NOT_FOUND"
    return _INPUT_TYPES.get(name) or _register_type(name) or "NOT_FOUND"


def _pack(typ: str, value: Any) -> bytes:
    fmt = TYPE_FMT[typ]
    if fmt[0].isdigit():
        return struct.pack(">" + fmt, *value)
    return struct.pack(">" + fmt, value)


def _unpack(types: Sequence[str], data: bytes) -> list[Any]:
    out, off = [], 0
    for t in types:
        fmt = ">" + TYPE_FMT[t]
        n = struct.calcsize(fmt)
        vals = struct.unpack_from(fmt, data, off)
        off += n
        out.append(list(vals) if len(vals) > 1 else vals[0])
    if off != len(data):
        raise ValueError(f"data package has {len(data)} bytes, recipe needs {off}")
    return out


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("peer closed")
        buf += chunk
    return buf


# --- motion -----------------------------------------------------------------------------------------
class ScriptError(RuntimeError):
    """A URScript runtime error: the program stops (as `movel` with no IK solution does on a UR)."""


@dataclass
class Motion:
    """A joint path at equal path-parameter steps, followed under an online trapezoid in s."""

    kind: str  # "movel" | "movej"
    qpath: np.ndarray  # (N,6)
    length: float  # path length in the motion's units (m for movel, rad for movej)
    v: float
    a: float
    target: list[float]
    owner: str  # "sync" | "async"
    s: float = 0.0
    sd: float = 0.0
    stop_decel: float | None = None  # set when stopping: path-units/s^2
    stop_reason: str | None = None

    @property
    def vs(self) -> float:
        return self.v / self.length

    @property
    def as_(self) -> float:
        return self.a / self.length

    @property
    def done(self) -> bool:
        return self.s >= 1.0 or (self.stop_decel is not None and self.sd <= 0.0)

    def stop(self, decel_units: float, reason: str) -> None:
        dec = max(decel_units / self.length, 1e-6)
        self.stop_decel = dec if self.stop_decel is None else max(self.stop_decel, dec)
        self.stop_reason = self.stop_reason or reason

    def stop_within(self, seconds: float, reason: str) -> None:
        self.stop(max(self.sd * self.length / max(seconds, 1e-3), 1e-3), reason)

    def q_at(self, s: float) -> np.ndarray:
        m = len(self.qpath) - 1
        x = min(max(s, 0.0), 1.0) * m
        i = min(int(x), m - 1)
        f = x - i
        return self.qpath[i] * (1 - f) + self.qpath[i + 1] * f

    def step(self, dt: float) -> np.ndarray:
        if self.stop_decel is not None:
            self.sd = max(0.0, self.sd - self.stop_decel * dt)
        else:
            remaining = 1.0 - self.s
            brake = self.sd * self.sd / (2 * self.as_)
            if remaining <= brake + self.sd * dt:
                self.sd = max(self.sd - self.as_ * dt, self.as_ * dt)
            else:
                self.sd = min(self.vs, self.sd + self.as_ * dt)
        self.s = min(1.0, self.s + self.sd * dt)
        return self.q_at(self.s)


def plan_movel(q0: np.ndarray, tcp: np.ndarray, target_ur: Sequence[float], v: float, a: float, owner: str) -> Motion:
    start = kin.flange_from_joints(q0) @ tcp
    goal = kin.matrix_from_ur_pose(np.asarray(target_ur, dtype=np.float64))
    try:
        path = kin.line_ik_path(q0, start, goal, tcp, pos_step=0.01, ang_step=0.05, max_jump=0.5)
    except kin.LineIKError as e:
        raise ScriptError(f"movel: {e}") from None
    dist = float(np.linalg.norm(goal[:3, 3] - start[:3, 3]))
    ang = kin.quat_angle(kin.quat_from_matrix(start), kin.quat_from_matrix(goal))
    w = 1.0  # rad/s: a rotation-dominated moveL is timed at this orientation speed (emulator choice)
    length = max(dist, ang * v / w, 1e-6)
    return Motion("movel", path, length, v, a, list(map(float, target_ur)), owner)


def plan_movej(q0: np.ndarray, q1: Sequence[float], v: float, a: float, owner: str) -> Motion:
    q1a = np.asarray(q1, dtype=np.float64)
    length = max(float(np.abs(q1a - q0).max()), 1e-6)
    return Motion("movej", np.stack([q0, q1a]), length, v, a, list(map(float, q1a)), owner)


# --- backends ---------------------------------------------------------------------------------------
class KinematicBackend:
    """The joints are the commanded joints (perfect tracking)."""

    physical = False

    def __init__(self, q0: np.ndarray) -> None:
        self.q = np.array(q0, dtype=np.float64)

    def command(self, q: np.ndarray, qd: np.ndarray, dt: float) -> None:
        self.q = np.array(q, dtype=np.float64)

    def joints(self) -> np.ndarray:
        return self.q.copy()

    def reset(self, q: np.ndarray) -> None:
        self.q = np.array(q, dtype=np.float64)

    def close(self) -> None:
        pass


class PybulletBackend:
    """The pybullet stand-in (`gondola_rt.sim.SimCell`) stepped in real time; commands are motor targets."""

    physical = True

    def __init__(self, cell_name: str, q0: np.ndarray | None) -> None:
        from gondola_rt.cell import load_cell
        from gondola_rt.sim import SimCell
        from gondola_rt.sim.world import ARM_EFFORT_SCALE

        self.sim = SimCell(load_cell(cell_name))
        self.p = self.sim.p
        desc = self.sim.description
        self.forces = [ARM_EFFORT_SCALE * max(desc.joint(n).effort, 1.0) for n in kin.JOINT_NAMES]
        self._carry = 0.0
        if q0 is not None:
            self.reset(q0)
        self._q_cmd = self.sim.robot_joints()

    def command(self, q: np.ndarray, qd: np.ndarray, dt: float) -> None:
        self._q_cmd = np.array(q, dtype=np.float64)
        self.p.setJointMotorControlArray(
            self.sim.robot, self.sim.arm_joints, self.p.POSITION_CONTROL, targetPositions=self._q_cmd.tolist(),
            targetVelocities=np.asarray(qd, dtype=np.float64).tolist(), forces=self.forces,
            positionGains=[0.6] * 6, velocityGains=[1.0] * 6, physicsClientId=self.sim.client,
        )
        self._carry += dt
        n = int(self._carry / self.sim.time_step)
        if n:
            self._carry -= n * self.sim.time_step
            self.sim.step(n)

    def joints(self) -> np.ndarray:
        return self.sim.robot_joints()

    def reset(self, q: np.ndarray) -> None:
        self.sim.reset_robot(q)
        self._q_cmd = np.array(q, dtype=np.float64)

    def close(self) -> None:
        self.sim.close()


# --- the controller -----------------------------------------------------------------------------------
@dataclass
class Trigger:
    fault: str
    at_fraction: float
    refuse_s: float | None = None


@dataclass
class _Log:
    """Bounded, sequenced event logs the control channel serves."""

    limit: int = 20000
    seq: int = 0
    items: dict[str, deque] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, key: str, /, **data: Any) -> None:
        with self.lock:
            self.seq += 1
            data.update(seq=self.seq, t=round(time.monotonic(), 4))
            self.items.setdefault(key, deque(maxlen=self.limit)).append(data)
            self.counts[key] = self.counts.get(key, 0) + 1

    def last(self, kind: str) -> dict[str, Any]:
        with self.lock:
            return self.items[kind][-1]

    def since(self, seq: int) -> dict[str, list]:
        with self.lock:
            return {k: [d for d in v if d["seq"] > seq] for k, v in self.items.items()}

    def counters(self) -> dict[str, int]:
        with self.lock:
            return dict(self.counts, seq=self.seq)

    def clear(self) -> None:
        with self.lock:
            self.items.clear()
            self.counts.clear()


class Controller:
    """The controller's state, its 125 Hz cycle, the emulated control script and the faults."""

    def __init__(self, *, backend: str, cell: str, home: Sequence[float] | None, frequency: float,
                 polyscope: str, unlock_delay: float, remote_control: bool) -> None:
        self.lock = threading.RLock()
        self.dt = 1.0 / frequency
        self.frequency = frequency
        self._defaults = {"polyscope": polyscope, "unlock_delay": unlock_delay, "remote_control": remote_control}
        self.set_polyscope(polyscope)
        self.unlock_delay = unlock_delay
        self.remote_control = remote_control
        self.cell_name = cell
        if home is None:
            from gondola_rt.cell import load_cell

            home = load_cell(cell).robot.home_joints
        self.home = np.array(home, dtype=np.float64)
        self.backend = PybulletBackend(cell, self.home) if backend == "pybullet" else KinematicBackend(self.home)
        self.backend_name = backend
        self.log = _Log()
        self.servers: list[Any] = []
        self._stop = threading.Event()
        self._reset_state()

    def set_polyscope(self, polyscope: str) -> None:
        self.polyscope = polyscope
        self.version = tuple(int(x) for x in polyscope.split("."))
        # RTDE output rates a controller accepts: CB3 125 Hz, e-Series 500 Hz (the cycle stays at 125 Hz)
        self.max_rtde_frequency = 500.0 if self.version[0] >= 5 else 125.0

    # -- state ---------------------------------------------------------------------------------
    def _reset_state(self, joints: Sequence[float] | None = None) -> None:
        q = self.home if joints is None else np.array(joints, dtype=np.float64)
        self.backend.reset(q)
        self.q = self.backend.joints()
        self.q_cmd = self.q.copy()
        self.qd = np.zeros(6)
        self.qd_cmd = np.zeros(6)
        self.tcp = np.eye(4)  # the installation's TCP: none until set_tcp
        self.tcp_offset = [0.0] * 6
        self._tcp_prev = self._tcp_matrix(self.q)
        self.tcp_speed = np.zeros(6)
        self.time = 0.0
        self.robot_mode = RUNNING
        self.safety_mode = NORMAL
        self.runtime_state = STOPPED
        self.program: Any = None
        self.last_program_text: str | None = None
        self.loaded_program: str | None = None
        self.motion: Motion | None = None
        self.teach_mode = False
        self.hand: Motion | None = None  # the hand moving the arm in teach mode
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.in_bits = [0, 0]
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.out_bits = [0, 0]
        self.speed_slider = 1.0
        self.payload = 0.0
        self.popup: str | None = None
        self.safety_popup: str | None = None
        self.protective_since: float | None = None
        self.watchdog: dict[str, Any] | None = None
        self.triggers: list[Trigger] = []
        self.errors: list[str] = []
        self.accepting_until: float | None = None  # refusing connections until this monotonic time
        self.dashboard_silent = False  # accept, read, never answer
        self.rtde_garble: dict[int, str] = {}  # id(RTDE connection) -> "truncated" | "malformed", sent once

    def _tcp_matrix(self, q: np.ndarray) -> np.ndarray:
        return kin.flange_from_joints(q) @ self.tcp

    def ur_tcp_pose(self, q: np.ndarray | None = None) -> list[float]:
        return kin.ur_pose_from_matrix(self._tcp_matrix(self.q if q is None else q)).tolist()

    @property
    def program_running(self) -> bool:
        return self.runtime_state == PLAYING

    def robot_status_bits(self) -> int:
        bits = 0
        if self.robot_mode in (POWER_ON, IDLE, RUNNING, 6):
            bits |= 1
        if self.program_running:
            bits |= 2
        return bits

    def output_value(self, name: str) -> Any:
        m = _REG.match(name)
        if m:
            io, kind, idx = m.group(1), m.group(2), int(m.group(3))
            if kind == "bit":
                return False  # the single bit registers 64..127 are not modelled
            regs = {("output", "int"): self.out_int, ("output", "double"): self.out_double,
                    ("input", "int"): self.in_int, ("input", "double"): self.in_double}[(io, kind)]
            return regs[idx]
        if name == "timestamp":
            return self.time
        if name in ("actual_q", "target_q"):
            return (self.q if name == "actual_q" else self.q_cmd).tolist()
        if name in ("actual_qd", "target_qd"):
            return (self.qd if name == "actual_qd" else self.qd_cmd).tolist()
        if name == "actual_TCP_pose":
            return self.ur_tcp_pose()
        if name == "target_TCP_pose":
            return self.ur_tcp_pose(self.q_cmd)
        if name == "actual_tool_flange_pose":
            return kin.ur_pose_from_matrix(kin.flange_from_joints(self.q)).tolist()
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            return self.tcp_speed.tolist()
        if name == "robot_mode":
            return self.robot_mode
        if name == "safety_mode" or name == "safety_status":
            return self.safety_mode
        if name == "runtime_state":
            return self.runtime_state
        if name == "robot_status_bits":
            return self.robot_status_bits()
        if name == "safety_status_bits":
            return SAFETY_BITS.get(self.safety_mode, 0)
        if name == "joint_mode":
            return [253 if self.robot_mode == POWER_OFF else 255] * 6  # 255 RUNNING, 253 POWER_OFF
        if name in ("speed_scaling", "target_speed_fraction", "speed_scaling_combined"):
            return self.speed_slider
        if name == "joint_temperatures":
            return [30.0] * 6
        if name == "actual_main_voltage":
            return 48.0
        if name == "actual_robot_voltage":
            return 48.0 if self.robot_mode != POWER_OFF else 0.0
        if name == "payload":
            return self.payload
        if name == "output_bit_registers0_to_31":
            return self.out_bits[0]
        if name == "output_bit_registers32_to_63":
            return self.out_bits[1]
        if name == "input_bit_registers0_to_31":
            return self.in_bits[0]
        if name == "input_bit_registers32_to_63":
            return self.in_bits[1]
        typ = output_type(name)
        return {"DOUBLE": 0.0, "UINT32": 0, "INT32": 0, "UINT64": 0, "VECTOR6D": [0.0] * 6, "VECTOR3D": [0.0] * 3,
                "VECTOR6INT32": [0] * 6, "VECTOR6UINT32": [0] * 6, "BOOL": False, "UINT8": 0}[typ]

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            m = self.motion
            return {
                "time": self.time, "joints": self.q.tolist(), "joints_cmd": self.q_cmd.tolist(), "qd": self.qd.tolist(),
                "tcp_pose": self.ur_tcp_pose(), "flange_pose": kin.ur_pose_from_matrix(kin.flange_from_joints(self.q)).tolist(),
                "tcp_offset": list(self.tcp_offset), "robot_mode": ROBOT_MODES[self.robot_mode],
                "safety_mode": SAFETY_MODES[self.safety_mode], "safety_status_bits": SAFETY_BITS.get(self.safety_mode, 0),
                "runtime_state": self.runtime_state, "program_running": self.program_running,
                "program": None if self.program is None else self.program.name,
                "teach_mode": self.teach_mode, "hand_moving": self.hand is not None,
                "moving": m is not None, "motion": None if m is None else {
                    "kind": m.kind, "s": m.s, "target": m.target, "stopping": m.stop_decel is not None,
                    "stop_reason": m.stop_reason},
                "watchdog": self.watchdog, "popup": self.popup, "safety_popup": self.safety_popup,
                "out_int": self.out_int[:3], "errors": list(self.errors), "accepting": self.accepting(),
                "backend": self.backend_name, "polyscope": self.polyscope,
            }

    def accepting(self) -> bool:
        return self.accepting_until is None or time.monotonic() >= self.accepting_until

    # -- programs ------------------------------------------------------------------------------
    def start_program(self, text: str, port: int) -> None:
        with self.lock:
            name_m = re.match(r"\s*(?:def|sec)\s+(\w+)\s*\(", text)
            name = name_m.group(1) if name_m else "<unnamed>"
            self.log.add("scripts", port=port, name=name, chars=len(text))
            self.last_program_text = text
            if self.program is not None and self.program_running:
                self._end_program(f"aborted by a new program {name!r}")
            if self.robot_mode != RUNNING or self.safety_mode != NORMAL:
                why = f"robot mode {ROBOT_MODES[self.robot_mode]}, safety mode {SAFETY_MODES[self.safety_mode]}"
                self.log.add("events", event="program_rejected", name=name, why=why)
                return
            if "rtde_cmd()" in text and "signal_ready" in text:
                self.program = RtdeControlScript(name, text)
            else:
                self.program = GenericProgram(name)
            self.runtime_state = PLAYING
            self.log.add("events", event="program_started", name=name)
            self.program.start(self)

    def _end_program(self, why: str) -> None:
        """The program stops: its threads die and the arm is stopped (watchdogs are removed)."""
        if self.motion is not None:
            self.motion.stop_within(0.15, f"program stopped: {why}")
        if self.program is not None:
            self.log.add("events", event="program_stopped", name=self.program.name, why=why)
        if self.teach_mode:
            self.set_teach_mode(False, f"program stopped: {why}")
        self.runtime_state = STOPPED
        self.watchdog = None

    def set_teach_mode(self, on: bool, why: str) -> None:
        self.teach_mode = on
        if not on and self.hand is not None:
            self.hand = None  # the arm holds where the hand left it
        self.q_cmd = self.q.copy()
        self.log.add("events", event="teach_mode" if on else "end_teach_mode", why=why)

    def hand_move(self, joints: Sequence[float], speed: float = 0.5, accel: float = 2.0) -> None:
        """A hand pushing the arm towards `joints` (a joint-space line at `speed` rad/s)."""
        with self.lock:
            if not self.teach_mode:
                raise RuntimeError("the arm is not in teach mode (free-drive): in position control it holds "
                                   "against a hand")
            self.hand = plan_movej(self.q_cmd, joints, float(speed), float(accel), "hand")
            self.hand.sd = 0.0
            self.log.add("events", event="hand_move", target=list(map(float, joints)))

    def script_error(self, msg: str) -> None:
        self.errors.append(msg)
        self.log.add("events", event="script_error", message=msg)
        self._end_program(f"runtime error: {msg}")

    # -- faults --------------------------------------------------------------------------------
    def protective_stop(self, why: str = "injected protective stop") -> None:
        with self.lock:
            if self.safety_mode == PROTECTIVE_STOP:
                return
            self.safety_mode = PROTECTIVE_STOP
            self.protective_since = time.monotonic()
            self.safety_popup = f"Protective Stop: {why}"
            self.log.add("events", event="protective_stop", why=why)
            if self.motion is not None:
                self.motion.stop_within(0.05, "protective stop")
            if self.program_running:
                self._end_program("protective stop")

    def emergency_stop(self, why: str = "injected emergency stop") -> None:
        with self.lock:
            self.safety_mode = ROBOT_EMERGENCY_STOP
            self.safety_popup = f"Emergency Stop: {why}"
            self.log.add("events", event="emergency_stop", why=why)
            if self.motion is not None:
                self.motion.stop_within(0.05, "emergency stop")
            if self.program_running:
                self._end_program("emergency stop")
            self.robot_mode = POWER_OFF

    def release_estop(self) -> None:
        with self.lock:
            if self.safety_mode == ROBOT_EMERGENCY_STOP:
                self.safety_mode = NORMAL
                self.log.add("events", event="estop_released")

    def drop_connections(self, refuse_s: float | None) -> None:
        with self.lock:
            self.accepting_until = math.inf if refuse_s is None else time.monotonic() + refuse_s
            self.log.add("events", event="drop_connection", refuse_s=refuse_s)
        for s in self.servers:
            s.drop()
        if refuse_s is not None:
            t = threading.Timer(refuse_s, lambda: [s.reopen() for s in self.servers])
            t.daemon = True
            t.start()

    def inject(self, fault: str, at_fraction: float | None = None, refuse_s: float | None = None) -> None:
        if fault not in ("protective_stop", "emergency_stop", "drop_connection", "rtde_truncated", "rtde_malformed"):
            raise ValueError(f"unknown fault {fault!r}")
        if at_fraction is not None:
            with self.lock:
                self.triggers.append(Trigger(fault, float(at_fraction), refuse_s))
            return
        self._fire(Trigger(fault, 0.0, refuse_s))

    def _fire(self, trig: Trigger) -> None:
        if trig.fault == "protective_stop":
            self.protective_stop("injected protective stop (C153: collision detected)")
        elif trig.fault == "emergency_stop":
            self.emergency_stop("injected emergency stop (pendant e-stop pressed)")
        elif trig.fault in ("rtde_truncated", "rtde_malformed"):
            with self.lock:
                streaming = [k for srv in self.servers for k, rc in getattr(srv, "rconns", {}).items() if rc.started]
                self.rtde_garble.update(dict.fromkeys(streaming, trig.fault.split("_", 1)[1]))
                self.log.add("events", event=trig.fault, connections=len(streaming))
        else:
            threading.Thread(target=self.drop_connections, args=(trig.refuse_s,), daemon=True).start()

    def reset(self, joints: Sequence[float] | None = None) -> None:
        with self.lock:
            self._reset_state(joints)
            self.set_polyscope(self._defaults["polyscope"])
            self.unlock_delay = self._defaults["unlock_delay"]
            self.remote_control = self._defaults["remote_control"]
            self.log.clear()
        for s in self.servers:
            s.reopen()

    # -- inputs from RTDE ------------------------------------------------------------------------
    def write_inputs(self, names: Sequence[str], values: Sequence[Any]) -> None:
        with self.lock:
            for n, v in zip(names, values):
                m = _REG.match(n)
                if m and m.group(1) == "input" and m.group(2) in ("int", "double"):
                    (self.in_int if m.group(2) == "int" else self.in_double)[int(m.group(3))] = v
                    if self.watchdog is not None and n == self.watchdog["variable"]:
                        self.watchdog["last"] = self.time
                elif n == "input_bit_registers0_to_31":
                    self.in_bits[0] = v
                elif n == "input_bit_registers32_to_63":
                    self.in_bits[1] = v
                elif n == "speed_slider_fraction":
                    self.speed_slider = float(v)

    # -- the cycle -------------------------------------------------------------------------------
    def run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.dt
            try:
                self.tick(self.dt)
            except Exception as e:  # the emulator must keep cycling; record what broke
                self.log.add("events", event="tick_error", error=repr(e))
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()

    def stop(self) -> None:
        self._stop.set()

    def tick(self, dt: float) -> None:
        with self.lock:
            self.time += dt
            wd = self.watchdog
            if wd is not None and self.program_running and self.time - wd["last"] > 1.0 / wd["min_frequency"]:
                self.log.add("events", event="watchdog", variable=wd["variable"], silent_s=round(self.time - wd["last"], 3))
                self._end_program(f"RTDE watchdog: no update of {wd['variable']} for {self.time - wd['last']:.3f} s")
            if self.program is not None and self.program_running:
                try:
                    self.program.tick(self)
                except ScriptError as e:
                    self.script_error(str(e))
            q_prev_cmd = self.q_cmd
            m = self.motion
            if self.hand is not None:
                self.q_cmd = self.hand.step(dt)
                if self.hand.done:
                    self.hand = None
            if m is not None:
                self.q_cmd = m.step(dt)
                for trig in list(self.triggers):
                    if m.s >= trig.at_fraction:
                        self.triggers.remove(trig)
                        self._fire(trig)
                if m.done:
                    self.motion = None
                    if self.program is not None:
                        self.program.motion_finished(self, m)
            self.qd_cmd = (self.q_cmd - q_prev_cmd) / dt
            q_prev = self.q
            self.backend.command(self.q_cmd, self.qd_cmd, dt)
            self.q = self.backend.joints()
            self.qd = (self.q - q_prev) / dt
            t_now = self._tcp_matrix(self.q)
            lin = (t_now[:3, 3] - self._tcp_prev[:3, 3]) / dt
            rot = kin.rotvec_from_matrix(t_now[:3, :3] @ self._tcp_prev[:3, :3].T) / dt
            self.tcp_speed = np.concatenate([lin, rot])
            self._tcp_prev = t_now
            if self.backend.physical and self.safety_mode == NORMAL:
                err = float(np.abs(self.q - self.q_cmd).max())
                if err > 0.08:
                    self.protective_stop(f"C153: the arm is blocked (tracking error {err:.3f} rad)")

    # -- helpers for programs ---------------------------------------------------------------------
    def start_motion(self, motion: Motion) -> None:
        if self.motion is not None:
            self.motion.stop_within(0.01, "replaced")
        motion.sd = 0.0
        self.motion = motion
        self.log.add("events", event="motion_started", kind=motion.kind, target=motion.target, v=motion.v, a=motion.a)


class GenericProgram:
    """Any program that is not ur_rtde's control script: it runs 0.1 s and ends."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.t_end = 0.0

    def start(self, ctrl: Controller) -> None:
        self.t_end = ctrl.time + 0.1

    def tick(self, ctrl: Controller) -> None:
        if ctrl.time >= self.t_end:
            ctrl._end_program("program finished")

    def motion_finished(self, ctrl: Controller, m: Motion) -> None:
        pass


class RtdeControlScript:
    """ur_rtde's `rtde_control.script`, emulated: its main loop, handshake and command branches."""

    def __init__(self, name: str, text: str) -> None:
        self.name = name
        self.off_int = self._offset(text, "int")
        self.off_float = self._offset(text, "float")
        self.realtime = self._realtime_cmds(text)
        self.executing = False
        self.blocking: Motion | None = None  # the main loop is inside a sync move/stop
        self.blocking_cmd = 0
        self.async_motion: Motion | None = None
        self.wr_count = 0
        self.op_id = 0

    @staticmethod
    def _offset(text: str, kind: str) -> int:
        m = re.search(rf"reg_offset_{kind}\s*=\s*(?:#[^\n]*\n)?\s*(\d+)", text)
        return int(m.group(1)) if m else 0

    @staticmethod
    def _realtime_cmds(text: str) -> set[int]:
        m = re.search(r"while keep_running:\s*\n\s*cmd = rtde_cmd\(\)\s*\n\s*if (cmd == \d+(?: or cmd == \d+)*):", text)
        return {int(x) for x in re.findall(r"\d+", m.group(1))} if m else set(REALTIME_CMDS)

    # registers, with the script's offsets
    def i(self, ctrl: Controller, idx: int) -> int:
        return int(ctrl.in_int[idx + self.off_int])

    def d(self, ctrl: Controller, idx: int, n: int = 1) -> Any:
        vals = ctrl.in_double[idx + self.off_float: idx + self.off_float + n]
        return vals[0] if n == 1 else list(vals)

    def signal(self, ctrl: Controller, value: int) -> None:
        ctrl.out_int[0 + self.off_int] = value

    def write_async(self, ctrl: Controller, value: int) -> None:
        self.wr_count = 0 if self.wr_count >= 127 else self.wr_count + 1
        if value == 0:
            self.op_id = 0 if self.op_id >= 127 else self.op_id + 1
        reg = self.wr_count * 65536 + self.op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        ctrl.out_int[2 + self.off_int] = reg

    def start(self, ctrl: Controller) -> None:
        self.write_async(ctrl, -1)  # reset_async_progress()
        self.signal(ctrl, 1)  # signal_ready()

    def tick(self, ctrl: Controller) -> None:
        if self.blocking is not None:
            return  # inside a blocking movel/movej/stop: motion_finished() resumes the loop
        cmd = self.i(ctrl, 0)
        if cmd in self.realtime:
            self.process(ctrl, cmd)
            self.signal(ctrl, 1)
        elif cmd == 0:
            self.executing = False
            self.signal(ctrl, 1)
        else:
            if not self.executing:
                self.executing = True
                keep = self.process(ctrl, cmd)
                if not keep:
                    ctrl._end_program("stop script command")
                    return
                if self.blocking is None:
                    self.signal(ctrl, 2)  # signal_done_with_cmd()

    def motion_finished(self, ctrl: Controller, m: Motion) -> None:
        if m is self.blocking:
            self.blocking = None
            if ctrl.program_running:
                self.signal(ctrl, 2)
        elif m is self.async_motion:
            self.async_motion = None
            self.write_async(ctrl, -1)  # signal_async_operation_finished()

    def _stop_async_move(self, ctrl: Controller) -> None:
        if self.async_motion is not None:
            if ctrl.motion is self.async_motion:
                ctrl.motion.stop_within(0.01, "async move killed")
                ctrl.motion = None
            self.async_motion = None
            self.write_async(ctrl, -1)

    def _run_motion(self, ctrl: Controller, motion: Motion) -> None:
        self._stop_async_move(ctrl)
        if motion.owner == "async":
            self.async_motion = motion
            self.write_async(ctrl, 0)  # signal_async_operation_started(), before the main loop signals done
        else:
            self.blocking = motion
        ctrl.start_motion(motion)

    def process(self, ctrl: Controller, cmd: int) -> bool:
        name = CMD_NAMES.get(cmd, f"UNKNOWN_{cmd}")
        args: dict[str, Any] = {}
        keep = True
        if cmd in (1, 2, 3, 4) and ctrl.teach_mode:
            ctrl.log.add("commands", cmd=cmd, name=name, args={"refused": "teach mode"})
            raise ScriptError(f"{name.lower()}: the arm is in teach mode and cannot follow a trajectory")
        if cmd in (1, 2, 3, 4):
            x = self.d(ctrl, 0, 6)
            v, a = self.d(ctrl, 6), self.d(ctrl, 7)
            owner = "async" if self.i(ctrl, 1) == 1 else "sync"
            args = {"target": x, "speed": v, "acceleration": a, "async": owner == "async"}
            ctrl.log.add("commands", cmd=cmd, name=name, args=args)
            if cmd in (1, 4):
                q1 = np.array(x)
                if cmd == 1:
                    motion = plan_movej(ctrl.q_cmd, q1, v, a, owner)
                else:
                    motion = plan_movel(ctrl.q_cmd, ctrl.tcp, ctrl.ur_tcp_pose(q1), v, a, owner)
            else:
                if cmd == 2:
                    q1 = kin.ik(kin.matrix_from_ur_pose(x), ctrl.q_cmd, ctrl.tcp)
                    if q1 is None:
                        raise ScriptError(f"movej_ik: no inverse kinematics solution for p{np.round(x, 4).tolist()}")
                    motion = plan_movej(ctrl.q_cmd, q1, v, a, owner)
                else:
                    motion = plan_movel(ctrl.q_cmd, ctrl.tcp, x, v, a, owner)
            self._run_motion(ctrl, motion)
            return True
        if cmd in (33, 34):  # exec_stopl_stopj(): kill the async move, then stopl/stopj(dec) here or in a thread
            dec, owner = self.d(ctrl, 0), ("async" if self.i(ctrl, 1) == 1 else "sync")
            args = {"deceleration": dec, "async": owner == "async"}
            ctrl.log.add("commands", cmd=cmd, name=name, args=args)
            m = ctrl.motion
            if self.async_motion is not None:
                self.async_motion = None
                self.write_async(ctrl, -1)  # the killed move thread's signal_async_operation_finished()
            if owner == "async":
                self.write_async(ctrl, 0)  # stop_thread(): signal_async_operation_started()
            if m is None:
                if owner == "async":
                    self.write_async(ctrl, -1)
                return True
            # the deceleration is m/s^2 for stopl; for stopj (rad/s^2) on a line, ~0.1 m per rad (emulator choice)
            units = dec if cmd == 33 or m.kind == "movej" else dec * 0.1
            m.stop(max(units, 1e-3), name.lower())
            if owner == "sync":
                self.blocking = m
            else:
                self.async_motion = m
            return True
        ctrl.log.add("commands", cmd=cmd, name=name, args=args)
        entry = ctrl.log.last("commands")
        if cmd == 29:  # set_tcp(pose)
            tcp = self.d(ctrl, 0, 6)
            ctrl.tcp = kin.matrix_from_ur_pose(tcp)
            ctrl.tcp_offset = list(tcp)
            ctrl._tcp_prev = ctrl._tcp_matrix(ctrl.q)
            entry["args"] = {"tcp_offset": tcp}
        elif cmd == 35:  # rtde_set_watchdog("input_int_register_<off>", f, "stop")
            f = self.d(ctrl, 0)
            var = f"input_int_register_{self.off_int}"
            ctrl.watchdog = {"variable": var, "min_frequency": f, "action": "stop", "last": ctrl.time} if f > 0 else None
            entry["args"] = {"min_frequency": f}
        elif cmd == 31:
            ctrl.protective_stop("protective_stop() called by the program")
        elif cmd == 40:  # get_tcp_offset
            ctrl.out_double[self.off_float: self.off_float + 6] = list(ctrl.tcp_offset)
        elif cmd in (43, 44):  # get_forward_kin
            if cmd == 44:
                q, tcp = np.array(self.d(ctrl, 0, 6)), kin.matrix_from_ur_pose(self.d(ctrl, 6, 6))
            else:
                q, tcp = ctrl.q, ctrl.tcp
            pose = kin.ur_pose_from_matrix(kin.flange_from_joints(q) @ tcp).tolist()
            ctrl.out_double[self.off_float: self.off_float + 6] = pose
        elif cmd in (30, 46):  # get_inverse_kin
            x = self.d(ctrl, 0, 6)
            near = np.array(self.d(ctrl, 6, 6)) if cmd == 30 else ctrl.q
            q = kin.ik(kin.matrix_from_ur_pose(x), near, ctrl.tcp)
            if q is None:
                raise ScriptError(f"get_inverse_kin: no solution for p{np.round(x, 4).tolist()}")
            ctrl.out_double[self.off_float: self.off_float + 6] = q.tolist()
        elif cmd == 36:
            x = self.d(ctrl, 0, 6)
            ok = kin.ik(kin.matrix_from_ur_pose(x), ctrl.q, ctrl.tcp) is not None
            ctrl.out_int[1 + self.off_int] = int(ok)
        elif cmd == 37:
            q = np.array(self.d(ctrl, 0, 6))
            ctrl.out_int[1 + self.off_int] = int(bool(np.all(np.abs(q) <= 2 * math.pi)))
        elif cmd == 47:
            ctrl.out_int[1 + self.off_int] = int(ctrl.motion is None and float(np.abs(ctrl.qd).max()) < 1e-3)
        elif cmd in (15, 16):
            if ctrl.motion is not None:
                ctrl.motion.stop(10.0, name.lower())
        elif cmd == 17:
            ctrl.payload = float(self.d(ctrl, 0))
            entry["args"] = {"mass": ctrl.payload, "cog": self.d(ctrl, 1, 3)}
        elif cmd == 18:  # teach_mode()
            ctrl.set_teach_mode(True, "teach_mode()")
        elif cmd == 19:  # end_teach_mode()
            ctrl.set_teach_mode(False, "end_teach_mode()")
        elif cmd == 255:
            keep = False
        else:
            entry["unsupported"] = True
        return keep


# --- servers ----------------------------------------------------------------------------------------
class _Server:
    """A loopback TCP listener with per-connection threads; `drop()` closes everything."""

    name = "server"

    def __init__(self, ctrl: Controller, port: int) -> None:
        self.ctrl = ctrl
        self.port = port
        self.conns: set[socket.socket] = set()
        self.conn_lock = threading.Lock()
        self.listener: socket.socket | None = None
        self._closing = False
        self.open()

    def open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((LOOPBACK, self.port))
        except OSError as e:
            s.close()
            raise OSError(e.errno, f"UR emulator: cannot bind {LOOPBACK}:{self.port} ({self.name}): {e.strerror}") from e
        s.listen(16)
        self.listener = s
        threading.Thread(target=self._accept, args=(s,), daemon=True, name=f"{self.name}-accept").start()

    def _accept(self, lst: socket.socket) -> None:
        while True:
            try:
                conn, addr = lst.accept()
            except OSError:
                return
            if not self.ctrl.accepting():
                conn.close()
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self.conn_lock:
                self.conns.add(conn)
            self.ctrl.log.add("connections", server=self.name, port=self.port, peer=f"{addr[0]}:{addr[1]}")
            threading.Thread(target=self._serve_wrap, args=(conn,), daemon=True, name=f"{self.name}-conn").start()

    def _serve_wrap(self, conn: socket.socket) -> None:
        try:
            self.serve(conn)
        except (OSError, ConnectionError, ValueError, struct.error):
            pass
        finally:
            with self.conn_lock:
                self.conns.discard(conn)
            self.closed(conn)
            with contextlib.suppress(OSError):
                conn.close()

    def serve(self, conn: socket.socket) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def closed(self, conn: socket.socket) -> None:
        pass

    def drop(self) -> None:
        """Close the listener and every client connection (a pulled network cable)."""
        lst, self.listener = self.listener, None
        if lst is not None:
            with contextlib.suppress(OSError):
                lst.shutdown(socket.SHUT_RDWR)
            lst.close()
        with self.conn_lock:
            conns = list(self.conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                c.close()

    def reopen(self) -> None:
        if self.listener is None:
            self.open()

    def close(self) -> None:
        self.drop()


class DashboardServer(_Server):
    name = "dashboard"

    def serve(self, conn: socket.socket) -> None:
        if not self.ctrl.dashboard_silent:
            conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buf = b""
        while True:
            data = conn.recv(4096)
            if not data:
                return
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                text = line.decode("utf-8", "replace").strip()
                if self.ctrl.dashboard_silent:  # a hung PolyScope: the line is read, never answered
                    self.ctrl.log.add("dashboard", line=text, reply=None)
                    continue
                reply = self.answer(text)
                self.ctrl.log.add("dashboard", line=text, reply=reply)
                conn.sendall((reply + "\n").encode())
                if text.lower() == "quit":
                    return

    def answer(self, line: str) -> str:
        c = self.ctrl
        cmd = line.lower()
        v = c.version
        modern = v[0] > 5 or (v[0] == 5 and v[1] >= 6)
        with c.lock:
            if cmd == "polyscopeversion":
                return f"URSoftware {c.polyscope} (Mar 15 2022)"
            if cmd == "robotmode":
                return f"Robotmode: {ROBOT_MODES[c.robot_mode]}"
            if cmd == "safetymode":
                return f"Safetymode: {SAFETY_MODES[c.safety_mode]}"
            if cmd == "safetystatus":
                return f"Safetystatus: {SAFETY_MODES[c.safety_mode]}"
            if cmd == "is in remote control" and modern:
                return "true" if c.remote_control else "false"
            if cmd == "get serial number" and modern:
                return "20185500571"
            if cmd == "get robot model":
                return "UR5"
            if cmd == "programstate":
                name = c.program.name if c.program else (c.loaded_program or "<unnamed>")
                return f"{'PLAYING' if c.program_running else 'STOPPED'} {name}"
            if cmd == "running":
                return f"Program running: {'true' if c.program_running else 'false'}"
            if cmd == "close safety popup":
                c.safety_popup = None
                return "closing safety popup"
            if cmd == "close popup":
                c.popup = None
                return "closing popup"
            if cmd.startswith("popup "):
                c.popup = line[6:]
                return "showing popup"
            if cmd == "unlock protective stop":
                if c.safety_mode != PROTECTIVE_STOP:
                    return f"Cannot unlock protective stop, safety mode is {SAFETY_MODES[c.safety_mode]}"
                if time.monotonic() - (c.protective_since or 0.0) < c.unlock_delay:
                    return ("Cannot unlock protective stop until 5s after occurrence. Always inspect cause of "
                            "protective stop before unlocking")
                c.safety_mode = NORMAL
                c.protective_since = None
                c.log.add("events", event="protective_stop_unlocked")
                return "Protective stop releasing"
            if cmd == "play":
                # emulator simplification: play re-runs the last uploaded program
                if c.program_running or c.last_program_text is None or c.robot_mode != RUNNING or c.safety_mode != NORMAL:
                    return "Failed to execute: play"
                text = c.last_program_text
            elif cmd == "stop":
                if not c.program_running:
                    return "Failed to execute: stop"
                c._end_program("dashboard stop")
                return "Stopped"
            elif cmd == "pause":
                return "Failed to execute: pause" if not c.program_running else "Pausing program"
            elif cmd == "power on":
                if c.safety_mode != NORMAL:
                    return f"Failed to execute: power on ({SAFETY_MODES[c.safety_mode]})"
                if c.robot_mode == POWER_OFF:
                    c.robot_mode = IDLE
                return "Powering on"
            elif cmd == "power off":
                if c.program_running:
                    c._end_program("power off")
                c.robot_mode = POWER_OFF
                return "Powering off"
            elif cmd == "brake release":
                if c.robot_mode in (IDLE, POWER_ON):
                    c.robot_mode = RUNNING
                return "Brake releasing"
            elif cmd == "restart safety":
                if c.safety_mode in (8, 9):
                    c.safety_mode, c.robot_mode = NORMAL, POWER_OFF
                return "Restarting safety"
            elif cmd.startswith("load "):
                c.loaded_program = line[5:].strip()
                return f"Loading program: {c.loaded_program}"
            elif cmd == "get loaded program":
                return f"Loaded program: {c.loaded_program}" if c.loaded_program else "No program loaded"
            elif cmd.startswith("addtolog"):
                return "Added log message"
            elif cmd == "isprogramsaved":
                return f"true {c.loaded_program or '<unnamed>'}"
            elif cmd == "quit":
                return "Disconnected"
            elif cmd == "shutdown":
                return "Shutting down"
            else:
                return f"could not understand: '{line}'"
        c.start_program(text, self.port)  # play, outside the lock's early returns
        return "Starting program"


class ScriptServer(_Server):
    """30003/30002: URScript programs; `def`/`sec` blocks end at a top-level `end` line."""

    name = "script"

    def serve(self, conn: socket.socket) -> None:
        buf = ""
        while True:
            data = conn.recv(65536)
            if not data:
                return
            buf += data.decode("utf-8", "replace")
            buf = self._consume(buf)

    def _consume(self, buf: str) -> str:
        while buf:
            stripped = buf.lstrip()
            if re.match(r"(def|sec)\s+\w+\s*\(", stripped):
                m = re.search(r"^end[ \t]*(\n|$)", stripped, flags=re.M)
                if not m or (m.group(1) == "" and not stripped.endswith("end")):
                    return buf  # incomplete: wait for more
                prog, buf = stripped[: m.end()], stripped[m.end():]
                self.ctrl.start_program(prog, self.port)
            elif "\n" in buf:
                line, buf = buf.split("\n", 1)
                if line.strip():
                    self.oneliner(line.strip())
            else:
                return buf
        return buf

    def oneliner(self, line: str) -> None:
        c = self.ctrl
        with c.lock:
            c.log.add("scripts", port=self.port, name="<line>", line=line)
            m = re.match(r"(stopl|stopj)\(\s*([0-9.eE+-]+)", line)
            if m and c.motion is not None:
                c.motion.stop(float(m.group(2)), m.group(1))


@dataclass
class _RtdeConn:
    sock: socket.socket
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    protocol: int = 1
    output: tuple[int, list[str], list[str], float] | None = None  # id, names, types, frequency
    inputs: dict[int, tuple[list[str], list[str]]] = field(default_factory=dict)
    started: bool = False
    sender: threading.Thread | None = None
    owned: set[str] = field(default_factory=set)


class RtdeServer(_Server):
    name = "rtde"

    def __init__(self, ctrl: Controller, port: int) -> None:
        self.owners: dict[str, int] = {}  # input name -> id(conn)
        self.rconns: dict[int, _RtdeConn] = {}
        super().__init__(ctrl, port)

    def _send(self, rc: _RtdeConn, typ: int, payload: bytes) -> None:
        with rc.send_lock:
            rc.sock.sendall(struct.pack(">HB", len(payload) + 3, typ) + payload)

    def serve(self, conn: socket.socket) -> None:
        rc = _RtdeConn(conn)
        self.rconns[id(conn)] = rc
        while True:
            size, typ = struct.unpack(">HB", _recv_exact(conn, 3))
            body = _recv_exact(conn, size - 3) if size > 3 else b""
            self.handle(rc, typ, body)

    def handle(self, rc: _RtdeConn, typ: int, body: bytes) -> None:
        c = self.ctrl
        if typ == V_REQUEST_PROTOCOL_VERSION:
            ver = struct.unpack(">H", body[:2])[0]
            ok = ver in (1, 2)
            if ok:
                rc.protocol = ver
            self._send(rc, typ, struct.pack(">B", int(ok)))
        elif typ == V_GET_URCONTROL_VERSION:
            major, minor, bugfix, build = (list(c.version) + [0, 0, 0, 0])[:4]
            self._send(rc, typ, struct.pack(">IIII", major, minor, bugfix, build))
        elif typ == SETUP_OUTPUTS:
            if rc.protocol >= 2:
                freq = struct.unpack(">d", body[:8])[0]
                names_s = body[8:].decode()
            else:
                freq, names_s = c.frequency, body.decode()
            names = [n for n in names_s.split(",") if n]
            types = [output_type(n) for n in names]
            ok = "NOT_FOUND" not in types and 0 < freq <= c.max_rtde_frequency
            rid = 1 if ok else 0
            if ok:
                rc.output = (rid, names, types, float(freq))
            c.log.add("recipes", direction="output", id=rid, names=names, frequency=freq, types=types)
            self._send(rc, typ, struct.pack(">B", rid) + ",".join(types).encode())
        elif typ == SETUP_INPUTS:
            names = [n for n in body.decode().split(",") if n]
            types = []
            for n in names:
                t = input_type(n)
                owner = self.owners.get(n)
                if t != "NOT_FOUND" and owner is not None and owner != id(rc.sock):
                    t = "IN_USE"
                types.append(t)
            ok = all(t not in ("NOT_FOUND", "IN_USE") for t in types)
            rid = 0
            if ok:
                rid = len(rc.inputs) + 1
                rc.inputs[rid] = (names, types)
                for n in names:
                    self.owners[n] = id(rc.sock)
                    rc.owned.add(n)
            c.log.add("recipes", direction="input", id=rid, names=names, types=types)
            self._send(rc, typ, struct.pack(">B", rid) + ",".join(types).encode())
        elif typ == START:
            ok = rc.output is not None
            self._send(rc, typ, struct.pack(">B", int(ok)))
            if ok and not rc.started:
                rc.started = True
                rc.sender = threading.Thread(target=self._stream, args=(rc,), daemon=True, name="rtde-stream")
                rc.sender.start()
        elif typ == PAUSE:
            rc.started = False
            self._send(rc, typ, struct.pack(">B", 1))
        elif typ == DATA_PACKAGE:
            rid = body[0]
            if rid not in rc.inputs:
                c.log.add("packets", recipe=rid, error="unknown input recipe")
                return
            names, types = rc.inputs[rid]
            try:
                values = _unpack(types, body[1:])
            except (ValueError, struct.error) as e:  # a real controller drops such a package; record it
                c.log.add("packets", recipe=rid, error=str(e), names=names)
                return
            c.write_inputs(names, values)
            c.log.add("packets", recipe=rid, values=dict(zip(names, values)))
        elif typ == TEXT_MESSAGE:
            c.log.add("events", event="client_text_message", bytes=len(body))
        else:
            c.log.add("events", event="rtde_unknown_package", type=typ)

    def _stream(self, rc: _RtdeConn) -> None:
        assert rc.output is not None
        rid, names, types, freq = rc.output
        period = 1.0 / freq
        next_t = time.monotonic()
        while rc.started:
            with self.ctrl.lock:
                payload = struct.pack(">B", rid) + b"".join(_pack(t, self.ctrl.output_value(n)) for n, t in zip(names, types))
                garble = self.ctrl.rtde_garble.pop(id(rc.sock), None)
            try:
                if garble == "truncated":  # the header announces the whole package; 5 bytes follow, then EOF
                    with rc.send_lock:
                        rc.sock.sendall(struct.pack(">HB", len(payload) + 3, DATA_PACKAGE) + payload[:5])
                    self.ctrl.log.add("events", event="rtde_sent_truncated", announced=len(payload) + 3, sent=8)
                    rc.sock.shutdown(socket.SHUT_RDWR)
                    return
                if garble == "malformed":  # one short package, one of an unknown type
                    self._send(rc, DATA_PACKAGE, payload[: max(1, len(payload) // 3)])
                    self._send(rc, 0x7A, os.urandom(29))
                    self.ctrl.log.add("events", event="rtde_sent_malformed", recipe_bytes=len(payload),
                                      sent_bytes=max(1, len(payload) // 3))
                self._send(rc, DATA_PACKAGE, payload)
            except OSError:
                return
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()

    def closed(self, conn: socket.socket) -> None:
        rc = self.rconns.pop(id(conn), None)
        if rc is not None:
            rc.started = False
            for n in rc.owned:
                if self.owners.get(n) == id(conn):
                    del self.owners[n]


class ControlServer:
    """JSON lines on an ephemeral loopback port: the test's side door into the emulator."""

    def __init__(self, emu: "Emulator") -> None:
        self.emu = emu
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((LOOPBACK, 0))
        self.sock.listen(4)
        self.port = self.sock.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True, name="control-accept").start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True, name="control-conn").start()

    def _serve(self, conn: socket.socket) -> None:
        f = conn.makefile("rwb")
        try:
            for raw in f:
                try:
                    req = json.loads(raw)
                    res = {"ok": True, "result": self.emu.control(req.pop("cmd"), **req)}
                except Exception as e:  # report to the caller, keep serving
                    res = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                f.write((json.dumps(res, default=_json_default) + "\n").encode())
                f.flush()
                if req.get("_shutdown"):
                    break
        except OSError:
            pass  # the test closed its side
        except Exception:  # the caller sees the closed channel and the stderr tail: say why here
            traceback.print_exc(file=sys.stderr)
            sys.stderr.flush()
        conn.close()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and math.isinf(o):
        return None
    return str(o)


class Emulator:
    def __init__(self, *, ports: dict[str, int], backend: str = "kinematic", cell: str = "d435x3",
                 home: Sequence[float] | None = None, frequency: float = 125.0, polyscope: str = "3.15.7.106331",
                 unlock_delay: float = 5.0, remote_control: bool = True) -> None:
        self.ctrl = Controller(backend=backend, cell=cell, home=home, frequency=frequency, polyscope=polyscope,
                               unlock_delay=unlock_delay, remote_control=remote_control)
        self.ports = dict(ports)
        servers: list[_Server] = []
        try:
            servers.append(DashboardServer(self.ctrl, ports["dashboard"]))
            servers.append(RtdeServer(self.ctrl, ports["rtde"]))
            for key in ("script", "secondary"):
                if ports.get(key):
                    servers.append(ScriptServer(self.ctrl, ports[key]))
        except OSError:
            for s in servers:
                s.close()
            raise
        self.ctrl.servers = servers
        self.control_server = ControlServer(self)
        self.cycle = threading.Thread(target=self.ctrl.run, daemon=True, name="controller-cycle")
        self.cycle.start()
        self.done = threading.Event()

    def control(self, cmd: str, **kw: Any) -> Any:
        c = self.ctrl
        if cmd == "ping":
            return "pong"
        if cmd == "state":
            return c.snapshot()
        if cmd == "program_text":
            with c.lock:
                return c.last_program_text
        if cmd == "log":
            return c.log.since(int(kw.get("since", 0)))
        if cmd == "counters":
            return c.log.counters()
        if cmd == "reset":
            c.reset(kw.get("joints"))
            return c.snapshot()
        if cmd == "inject":
            c.inject(kw["fault"], kw.get("at_fraction"), kw.get("refuse_s"))
            return True
        if cmd == "release_estop":
            c.release_estop()
            return True
        if cmd == "hand_move":
            c.hand_move(kw["joints"], kw.get("speed", 0.5), kw.get("accel", 2.0))
            return True
        if cmd == "set":
            with c.lock:
                for k in ("remote_control", "unlock_delay", "dashboard_silent"):
                    if k in kw:
                        setattr(c, k, kw[k])
                if "polyscope" in kw:
                    c.set_polyscope(str(kw["polyscope"]))
            return True
        if cmd == "shutdown":
            self.done.set()
            return True
        raise ValueError(f"unknown control command {cmd!r}")

    def close(self) -> None:
        self.ctrl.stop()
        for s in self.ctrl.servers:
            s.close()
        with contextlib.suppress(OSError):
            self.control_server.sock.close()
        self.ctrl.backend.close()


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--host", default=LOOPBACK, help="must be 127.0.0.1: the emulator serves loopback only")
    for key, port in DEFAULT_PORTS.items():
        ap.add_argument(f"--{key}-port", type=int, default=port)
    ap.add_argument("--backend", choices=("kinematic", "pybullet"), default="kinematic")
    ap.add_argument("--cell", default="d435x3")
    ap.add_argument("--home", type=float, nargs=6, default=None)
    ap.add_argument("--frequency", type=float, default=125.0)
    ap.add_argument("--polyscope", default="3.15.7.106331")
    ap.add_argument("--unlock-delay", type=float, default=5.0)
    ap.add_argument("--local-mode", action="store_true", help="answer `is in remote control` with false (PolyScope >= 5.6)")
    ap.add_argument("--parent-pid", type=int, default=None, help="exit when this process is gone")
    a = ap.parse_args(argv)
    if a.host != LOOPBACK:
        ap.error(f"the emulator serves {LOOPBACK} only (got --host {a.host})")
    ports = {k: getattr(a, f"{k}_port") for k in DEFAULT_PORTS}
    emu = Emulator(ports=ports, backend=a.backend, cell=a.cell, home=a.home, frequency=a.frequency,
                   polyscope=a.polyscope, unlock_delay=a.unlock_delay, remote_control=not a.local_mode)
    print(f"UR-EMULATOR READY control={emu.control_server.port} " + " ".join(f"{k}={v}" for k, v in ports.items()), flush=True)
    try:
        while not emu.done.wait(0.5):
            if a.parent_pid is not None and not _alive(a.parent_pid):
                break
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()
    return 0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# --- the parent side ------------------------------------------------------------------------------------
@contextlib.contextmanager
def fixed_ports_lock(timeout: float = 120.0) -> Iterator[None]:
    """ur_rtde hard-codes 29999/30003/30004, so emulators on this machine must take turns.

    An exclusive flock on a file in the temp dir serialises test processes; waiting longer than
    `timeout` raises (a test must fail, not skip, when it cannot get the ports)."""
    import fcntl

    PORT_LOCK_FILE.touch(exist_ok=True)
    fd = os.open(str(PORT_LOCK_FILE), os.O_RDWR)
    t0 = time.monotonic()
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as e:
                if e.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                if time.monotonic() - t0 > timeout:
                    raise TimeoutError(f"another UR emulator has held {PORT_LOCK_FILE} for over {timeout:.0f} s") from None
                time.sleep(0.2)
        yield
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def wait_ports_free(ports: Sequence[int], timeout: float = 10.0) -> None:
    """Raise a clear error naming the port when something else listens on a fixed UR port."""
    t0 = time.monotonic()
    for port in ports:
        while True:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((LOOPBACK, port))
                break
            except OSError as e:
                if time.monotonic() - t0 > timeout:
                    raise RuntimeError(f"{LOOPBACK}:{port} is in use by another process ({e.strerror}); the UR "
                                       "emulator needs it because ur_rtde hard-codes the controller's ports") from e
                time.sleep(0.2)
            finally:
                s.close()


@contextlib.contextmanager
def started_emulator(cell: str = "d435x3", backend: str = "kinematic") -> Iterator["URControllerEmulatorProcess"]:
    """An emulator on the fixed UR ports (taken in turn with other test processes), stopped after."""
    with fixed_ports_lock(timeout=120.0):
        wait_ports_free(list(DEFAULT_PORTS.values()), timeout=15.0)
        proc = URControllerEmulatorProcess(backend=backend, cell=cell).start()
        try:
            yield proc
        finally:
            proc.stop()


class HungTestError(Exception):
    """A test that ran over its bound (see `bounded`)."""


@contextlib.contextmanager
def bounded(emulator: "URControllerEmulatorProcess", limit_s: float) -> Iterator["URControllerEmulatorProcess"]:
    """`emulator` reset, with the test bounded: after `limit_s` the emulator is killed (a blocked
    ur_rtde call then returns), and 3 s later SIGALRM raises HungTestError in the main thread."""
    import signal

    emulator.reset()
    killer = threading.Timer(limit_s, lambda: emulator.proc.kill())

    def on_alarm(signum, frame):
        raise HungTestError(f"the test ran over {limit_s + 3:.0f} s (the emulator was killed): {emulator.stderr_tail()}")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, limit_s + 3)
    killer.start()
    try:
        yield emulator
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        killer.cancel()


class URControllerEmulatorProcess:
    """Runs `ur_emulator.py` as a subprocess on loopback and talks to its control channel."""

    def __init__(self, *, backend: str = "kinematic", cell: str = "d435x3", ports: dict[str, int] | None = None,
                 unlock_delay: float = 5.0, polyscope: str = "3.15.7.106331", extra_args: Sequence[str] = ()) -> None:
        self.ports = dict(DEFAULT_PORTS if ports is None else ports)
        self.args = [sys.executable, "-u", str(Path(__file__).resolve()), "--backend", backend, "--cell", cell,
                     "--unlock-delay", str(unlock_delay), "--polyscope", polyscope, "--parent-pid", str(os.getpid()),
                     *(a for k, v in self.ports.items() for a in (f"--{k}-port", str(v))), *extra_args]
        self.proc: subprocess.Popen | None = None
        self.stderr_path = Path(tempfile.mkstemp(prefix="ur-emulator-", suffix=".log")[1])
        self._sock: socket.socket | None = None
        self._file: Any = None
        self._lock = threading.Lock()

    def start(self, timeout: float = 20.0) -> "URControllerEmulatorProcess":
        err = open(self.stderr_path, "wb")
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL)
        err.close()
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout
        line = b""
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                break
            if self.proc.poll() is not None:
                break
        text = line.decode(errors="replace").strip()
        m = re.search(r"UR-EMULATOR READY control=(\d+)", text)
        if not m:
            self.stop()
            raise RuntimeError(f"the UR emulator did not start ({text or 'no output'}): {self.stderr_tail()}")
        self._sock = socket.create_connection((LOOPBACK, int(m.group(1))), timeout=10.0)
        self._file = self._sock.makefile("rwb")
        return self

    def stderr_tail(self, n: int = 2000) -> str:
        with contextlib.suppress(OSError):
            return self.stderr_path.read_text(errors="replace")[-n:]
        return ""

    def call(self, cmd: str, timeout: float = 10.0, **kw: Any) -> Any:
        if self._file is None or self._sock is None:
            raise RuntimeError("the UR emulator is not running")
        with self._lock:
            self._sock.settimeout(timeout)
            self._file.write((json.dumps(dict(cmd=cmd, **kw)) + "\n").encode())
            self._file.flush()
            raw = self._file.readline()
        if not raw:
            raise RuntimeError(f"the UR emulator closed its control channel: {self.stderr_tail()}")
        res = json.loads(raw)
        if not res["ok"]:
            raise RuntimeError(f"UR emulator: {res['error']}")
        return res["result"]

    # conveniences
    def state(self) -> dict[str, Any]:
        return self.call("state")

    def log(self, since: int = 0) -> dict[str, list]:
        return self.call("log", since=since)

    def counters(self) -> dict[str, int]:
        return self.call("counters")

    def reset(self, joints: Sequence[float] | None = None) -> dict[str, Any]:
        return self.call("reset", joints=None if joints is None else list(map(float, joints)))

    def inject(self, fault: str, at_fraction: float | None = None, refuse_s: float | None = None) -> None:
        self.call("inject", fault=fault, at_fraction=at_fraction, refuse_s=refuse_s)

    def release_estop(self) -> None:
        self.call("release_estop")

    def hand_move(self, joints: Sequence[float], speed: float = 0.5, accel: float = 2.0) -> None:
        """Move the arm as a hand would (teach mode only; the emulator refuses otherwise)."""
        self.call("hand_move", joints=list(map(float, joints)), speed=float(speed), accel=float(accel))

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None and self._file is not None:
            with contextlib.suppress(Exception):
                self.call("shutdown", timeout=2.0)
        with contextlib.suppress(OSError):
            if self._sock is not None:
                self._sock.close()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._sock = self._file = None

    def __enter__(self) -> "URControllerEmulatorProcess":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()


if __name__ == "__main__":
    sys.exit(main())
