"""Probing a UR controller without ur_rtde (bounded sockets, no GIL held): the preflight's checks."""

from __future__ import annotations

import socket
import struct
from typing import Any

from gondola_rt.drivers.dashboard import DashboardClient, DashboardError
from gondola_rt.drivers.ur5.status import (
    DASHBOARD_PORT, _import_ur_rtde, RTDE_PORT, RUNNING, SCRIPT_PORT,
)


def _recv_exact(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return buf


def probe(host: str, timeout: float = 2.0) -> dict[str, Any]:
    """Check the three ports ur_rtde needs with plain sockets. Returns {"problems": [...], ...}."""
    out: dict[str, Any] = {"host": host, "problems": []}
    try:
        with DashboardClient(host, DASHBOARD_PORT, timeout) as db:
            out["polyscope"] = ".".join(map(str, db.polyscope_version()))
    except (DashboardError, OSError) as e:
        out["problems"].append(f"dashboard {host}:{DASHBOARD_PORT}: {e}")
    try:
        with socket.create_connection((host, RTDE_PORT), timeout=timeout) as s:
            s.settimeout(timeout)
            s.sendall(struct.pack(">HBH", 5, 86, 2))  # V: request protocol version 2
            size, typ = struct.unpack(">HB", _recv_exact(s, 3))
            body = _recv_exact(s, size - 3)
            if typ != 86 or not body or not body[0]:
                raise ConnectionError("the controller does not accept RTDE protocol version 2")
            s.sendall(struct.pack(">HB", 3, 118))  # v: controller version
            size, typ = struct.unpack(">HB", _recv_exact(s, 3))
            body = _recv_exact(s, size - 3)
            if typ == 118 and len(body) >= 16:
                out["controller"] = ".".join(str(x) for x in struct.unpack(">IIII", body[:16]))
    except (OSError, ConnectionError, struct.error) as e:
        out["problems"].append(f"RTDE {host}:{RTDE_PORT}: {getattr(e, 'strerror', None) or e}")
    try:
        with socket.create_connection((host, SCRIPT_PORT), timeout=timeout):
            pass
    except OSError as e:
        out["problems"].append(f"script port {host}:{SCRIPT_PORT}: {e.strerror or e}")
    return out


def check_ur5(host: str, timeout: float = 2.0) -> list[tuple[bool, str]]:
    """Preflight lines (ok, text) for `--check`: ports, PolyScope, remote control, modes, ur_rtde."""
    lines: list[tuple[bool, str]] = []
    p = probe(host, timeout)
    if p["problems"]:
        for msg in p["problems"]:
            lines.append((False, f"UR5: cannot reach {msg} - check the robot is on, the cable, and that "
                                 f"robot.host ({host}) is the robot's IP (pendant: Settings > System > Network)"))
    else:
        lines.append((True, f"UR5 at {host}: dashboard, RTDE (v2, controller {p.get('controller', '?')}) and script ports answer"))
    if "polyscope" in p:
        try:
            with DashboardClient(host, DASHBOARD_PORT, timeout) as db:
                remote = db.is_in_remote_control()
                if remote is False:
                    lines.append((False, "UR5: the robot is in Local control - switch to Remote Control on the "
                                         "pendant (top right: Local/Remote; enable it in Settings > System > Remote Control)"))
                else:
                    lines.append((True, "UR5: remote control " + ("on" if remote else "not needed (PolyScope "
                                                                      f"{p['polyscope']} has no local/remote mode)")))
                rm, sm = db.robot_mode(), db.safety_status()
                lines.append((rm == "RUNNING", f"UR5: robot mode {rm}" + ("" if rm == "RUNNING" else
                              " - power on and release the brakes on the pendant (or let `recover()` do it)")))
                lines.append((sm in ("NORMAL", "REDUCED"), f"UR5: safety {sm}" + ("" if sm in ("NORMAL", "REDUCED") else
                              " - clear it on the pendant (release the e-stop / unlock the protective stop)")))
        except (DashboardError, OSError) as e:
            lines.append((False, f"UR5: dashboard query failed: {e}"))
    try:
        import importlib.metadata as md

        _import_ur_rtde()
        lines.append((True, f"UR5: ur_rtde {md.version('ur-rtde')} installed"))
    except Exception as e:  # ImportError or metadata missing
        lines.append((False, f"UR5: {e}"))
    return lines
