"""Preflight for the real cell (`gondola-rt --robot ur5 --cams 3 --check`): can everything be reached?

`preflight(cell)` runs short, bounded checks and returns one `CheckResult` per item, each saying
what is wrong and how to fix it:

- ``robot.rtde``: a TCP connect to the controller's RTDE port (30004);
- ``robot.dashboard``: the dashboard server (29999) answers its greeting;
- ``robot.remote_control``: PolyScope >= 5.6 must be in Remote Control for ur_rtde to upload its
  script (CB3 / older PolyScope have no such mode: passes with a note);
- ``robot.mode``: the arm is powered with the brakes released (robotmode RUNNING);
- ``robot.safety``: no protective or emergency stop (safetystatus NORMAL or REDUCED);
- ``gripper``: the RG6 Compute Box answers a Modbus read of the status register (unit 65), without
  a safety error;
- ``camera.<name>``: every cell camera's serial is enumerated by pyrealsense2, on USB 3.

The dashboard checks only run when the dashboard answered. Every network wait is bounded by
`timeout_s`. `format_report(results)` renders one line per check.
"""

from __future__ import annotations

import contextlib
import logging
import socket
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

from gondola_rt.cell import Cell

RTDE_PORT = 30004
DASHBOARD_PORT = 29999


@dataclass(frozen=True)
class CheckResult:
    name: str
    ok: bool
    message: str
    fix: str = ""


def _where(cell: Cell) -> str:
    return str(cell.path) if cell.path is not None else f"the cell file ({cell.name})"


def _network_fix(host: str, cell: Cell, what: str) -> str:
    return (f"check the {what} is powered and cabled, that this PC has an address in its subnet (ping {host}), "
            f"and that robot.host in {_where(cell)} (or --host) is right")


def _tcp_check(name: str, host: str, port: int, label: str, timeout_s: float, cell: Cell) -> CheckResult:
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except ConnectionRefusedError:
        return CheckResult(
            name, False, f"{label} {host}:{port} refused the connection (the host is up, nothing listens)",
            "wait for PolyScope to finish booting; on PolyScope 5 enable the RTDE and Dashboard services "
            "(Settings > Security > Services); make sure robot.host is the UR controller, not another device",
        )
    except socket.timeout:
        return CheckResult(name, False, f"no answer from {label} {host}:{port} within {timeout_s:g} s",
                           _network_fix(host, cell, "robot controller"))
    except OSError as e:
        return CheckResult(name, False, f"cannot reach {label} {host}:{port}: {e.strerror or e}",
                           _network_fix(host, cell, "robot controller"))
    return CheckResult(name, True, f"{label} {host}:{port} reachable")


def _dashboard_checks(host: str, port: int, timeout_s: float, cell: Cell) -> list[CheckResult]:
    from gondola_rt.drivers.dashboard import DashboardClient, DashboardError

    out: list[CheckResult] = []
    db = DashboardClient(host, port, timeout=timeout_s)
    try:
        try:
            db.connect()
        except DashboardError as e:
            refused = "refused" in str(e).lower()
            fix = ("wait for PolyScope to finish booting, or enable the Dashboard service (PolyScope 5: Settings > "
                   "Security > Services)") if refused else _network_fix(host, cell, "robot controller")
            return [CheckResult("robot.dashboard", False, str(e), fix)]
        out.append(CheckResult("robot.dashboard", True, f"dashboard {host}:{port}: {db.greeting or 'connected'}"))
        version: tuple[int, ...] | None = None
        try:
            version = db.polyscope_version()
            remote = db.is_in_remote_control()
        except DashboardError as e:
            out.append(CheckResult("robot.remote_control", False, f"could not read the control mode: {e}",
                                   "check the dashboard server answers PolyscopeVersion / is in remote control"))
        else:
            vs = ".".join(str(x) for x in version)
            if remote is None:
                out.append(CheckResult("robot.remote_control", True,
                                       f"PolyScope {vs} has no local/remote mode (nothing to switch)"))
            elif remote:
                out.append(CheckResult("robot.remote_control", True, f"PolyScope {vs} is in Remote Control"))
            else:
                out.append(CheckResult(
                    "robot.remote_control", False, f"PolyScope {vs} is in Local Control: ur_rtde cannot upload its script",
                    "on the teach pendant tap the Local/Remote icon (top right) and choose Remote Control "
                    "(enable it first under Settings > System > Remote Control)",
                ))
        try:
            mode = db.robot_mode()
        except DashboardError as e:
            out.append(CheckResult("robot.mode", False, f"could not read the robot mode: {e}", "retry; check the dashboard"))
        else:
            if mode.upper() == "RUNNING":
                out.append(CheckResult("robot.mode", True, "robot mode RUNNING (powered, brakes released)"))
            else:
                out.append(CheckResult(
                    "robot.mode", False, f"robot mode {mode}: the arm is not ready to move",
                    "on the teach pendant power the arm on and release the brakes (Initialize > ON, then START)",
                ))
        try:
            safety = db.safety_status()
        except DashboardError as e:
            out.append(CheckResult("robot.safety", False, f"could not read the safety status: {e}", "retry; check the dashboard"))
        else:
            s = safety.upper()
            if s in ("NORMAL", "REDUCED"):
                out.append(CheckResult("robot.safety", True, f"safety status {safety}"))
            elif "PROTECTIVE" in s:
                out.append(CheckResult("robot.safety", False, f"safety status {safety}",
                                       "find what the arm hit, then confirm the protective stop on the teach pendant"))
            elif "EMERGENCY" in s:
                out.append(CheckResult("robot.safety", False, f"safety status {safety}",
                                       "release the emergency stop button, then reset and re-initialise on the pendant"))
            else:
                out.append(CheckResult("robot.safety", False, f"safety status {safety}",
                                       "read the fault on the teach pendant's log; restart the controller if it persists"))
    finally:
        db.close()
    return out


@contextlib.contextmanager
def _quiet_logger(name: str) -> Iterator[None]:
    """Drop the named library logger's records (all levels) for the duration of a probe."""
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        logger.setLevel(level)


def _gripper_check(cell: Cell, host: str | None, port: int | None, timeout_s: float) -> CheckResult:
    from gondola_rt.drivers.rg6 import RG6Error, RG6Gripper

    g = cell.gripper
    where = f"{host or g.host}:{port or g.port} (unit {g.unit})"
    with _quiet_logger("pymodbus"):  # its own log lines would repeat what the check reports
        try:
            grip = RG6Gripper(g, host=host, port=port, timeout_s=timeout_s)
        except RG6Error as e:
            return CheckResult("gripper", False, e.what, e.fix or "check the Compute Box and gripper.host/port")
        try:
            st = grip.status()
            width = grip.width()
        except RG6Error as e:
            return CheckResult(
                "gripper", False, f"the Compute Box at {where} does not answer Modbus reads: {e}",
                f"check gripper.unit in {_where(cell)} is 65 (the Compute Box's Modbus unit) and the RG6 is plugged "
                "into the box",
            )
        finally:
            grip.close()
    if st.safety_error or not st.safety_ok:
        return CheckResult("gripper", False, f"RG6 at {where} reports a safety problem ({st.describe()})",
                           "free the fingers and check the tool cable, then power-cycle the Compute Box")
    return CheckResult("gripper", True, f"{g.model} at {where}: width {width * 1000:.1f} mm, {st.describe()}")


def _camera_checks(cell: Cell, names: Sequence[str] | None, rs_context: Any) -> list[CheckResult]:
    from gondola_rt.drivers.realsense import CameraError, RealSenseImportError, connected_serials, import_rs

    specs = cell.cameras if names is None else tuple(cell.camera(n) for n in names)
    try:
        rs = import_rs()
        devices = connected_serials(rs_context if rs_context is not None else rs.context())
    except RealSenseImportError as e:
        return [CheckResult("cameras", False, e.what, e.fix)]
    except (CameraError, RuntimeError) as e:
        return [CheckResult("cameras", False, f"pyrealsense2 cannot enumerate devices: {e}",
                            "check libusb-1.0 is installed and this user may open USB devices (udev rules)")]
    wanted = {c.serial for c in specs}
    strangers = sorted(s for s in devices if s not in wanted)
    out = []
    for i, spec in enumerate(specs):
        dev = devices.get(spec.serial)
        label = f"camera.{spec.name}"
        if dev is None:
            also = f"; connected but not in the cell file: {', '.join(strangers)}" if strangers else ""
            out.append(CheckResult(
                label, False, f"serial {spec.serial} is not connected ({len(devices)} RealSense found{also})",
                f"plug the camera into a USB 3 port (blue) with a USB 3 cable, or put its serial (rs-enumerate-devices) "
                f"into cameras[{cell.cameras.index(spec)}].serial in {_where(cell)}",
            ))
            continue

        def info(key: Any) -> str:
            return dev.get_info(key) if dev.supports(key) else "?"

        usb = info(rs.camera_info.usb_type_descriptor)
        desc = f"{info(rs.camera_info.name)} serial {spec.serial}, USB {usb}, firmware {info(rs.camera_info.firmware_version)}"
        if usb.startswith("2") or usb.startswith("1"):
            out.append(CheckResult(label, False, f"{desc}: enumerated as USB {usb}, too slow for depth+colour "
                                                 f"{spec.width}x{spec.height}@30 on several cameras",
                                   "replug it into a USB 3 port with a USB 3 cable (plug it in quickly and fully; "
                                   "a slow plug-in can enumerate as USB 2)"))
        else:
            out.append(CheckResult(label, True, desc))
    return out


def preflight(
    cell: Cell,
    *,
    host: str | None = None,
    rtde_port: int = RTDE_PORT,
    dashboard_port: int = DASHBOARD_PORT,
    gripper_host: str | None = None,
    gripper_port: int | None = None,
    camera_names: Sequence[str] | None = None,
    rs_context: Any = None,
    timeout_s: float = 1.0,
    robot: bool = True,
    gripper: bool = True,
    cameras: bool = True,
) -> list[CheckResult]:
    """Check the robot (RTDE + dashboard state), the gripper and every camera; see the module docstring.

    `host` overrides `cell.robot.host`; `gripper_host`/`gripper_port` override the cell's gripper;
    `camera_names` limits the cameras checked; `rs_context` replaces `rs.context()` (tests).
    """
    rhost = host or cell.robot.host
    results: list[CheckResult] = []
    if robot:
        results.append(_tcp_check("robot.rtde", rhost, rtde_port, "RTDE", timeout_s, cell))
        results += _dashboard_checks(rhost, dashboard_port, timeout_s, cell)
    if gripper:
        results.append(_gripper_check(cell, gripper_host, gripper_port, timeout_s))
    if cameras:
        results += _camera_checks(cell, camera_names, rs_context)
    return results


def all_ok(results: Sequence[CheckResult]) -> bool:
    return all(r.ok for r in results)


def format_report(results: Sequence[CheckResult]) -> str:
    """One line per check (`ok` / `FAIL`, name, what was found, and for failures the fix), then a summary."""
    width = max((len(r.name) for r in results), default=0)
    lines = []
    for r in results:
        line = f"{'ok  ' if r.ok else 'FAIL'}  {r.name:<{width}}  {r.message}"
        if not r.ok and r.fix:
            line += f" -> fix: {r.fix}"
        lines.append(line)
    failed = sum(not r.ok for r in results)
    lines.append(f"preflight: all {len(results)} checks passed" if not failed
                 else f"preflight: {failed} of {len(results)} checks failed")
    return "\n".join(lines)
