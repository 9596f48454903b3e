"""A tiny client for the UR dashboard server (TCP 29999): one command line in, one reply line out.

Pure Python sockets with a timeout on every read and write, so it works (and fails fast) where
ur_rtde's own `DashboardClient` would block, and it can run beside ur_rtde's connection (the
controller serves several dashboard clients). Replies are the controller's text, e.g.

    robotmode            -> "Robotmode: RUNNING"
    safetystatus         -> "Safetystatus: PROTECTIVE_STOP"   (PolyScope >= 3.11 / 5.4; else safetymode)
    is in remote control -> "true" | "false"                   (PolyScope >= 5.6 only)
    unlock protective stop -> "Protective stop releasing", or a refusal within 5 s of the stop

Used by `gondola_rt.drivers.ur5` for the preflight (remote control, modes) and the explicit
recovery path (close the safety popup, unlock the protective stop, power on, release the brakes).
"""

from __future__ import annotations

import re
import socket
import threading
import time

from gondola_rt.errors import DriverError

DASHBOARD_PORT = 29999


class DashboardError(DriverError):
    """The dashboard server cannot be reached, or it refused a command (the reply is in the message)."""


def _version_tuple(text: str) -> tuple[int, ...]:
    m = re.search(r"(\d+)\.(\d+)\.(\d+)(?:\.(\d+))?", text)
    if not m:
        raise DashboardError(f"cannot read a PolyScope version from {text!r}")
    return tuple(int(g) for g in m.groups() if g is not None)


class DashboardClient:
    """`with DashboardClient(host) as db: db.robot_mode()`; thread-safe, reconnects once on a broken socket."""

    def __init__(self, host: str, port: int = DASHBOARD_PORT, timeout: float = 2.0) -> None:
        self.host = host
        self.port = int(port)
        self.timeout = float(timeout)
        self._sock: socket.socket | None = None
        self._buf = b""
        self._lock = threading.Lock()
        self.greeting: str | None = None
        self._version: tuple[int, ...] | None = None

    # --- connection ---------------------------------------------------------------------------
    def connect(self) -> "DashboardClient":
        with self._lock:
            self._connect()
        return self

    def _connect(self) -> None:
        self._close()
        try:
            s = socket.create_connection((self.host, self.port), timeout=self.timeout)
        except OSError as e:
            raise DashboardError(
                f"cannot reach the UR dashboard server at {self.host}:{self.port}: {e.strerror or e}") from e
        s.settimeout(self.timeout)
        self._sock, self._buf = s, b""
        self.greeting = self._readline()

    def _close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._sock = None

    def close(self) -> None:
        with self._lock:
            self._close()

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def __enter__(self) -> "DashboardClient":
        if self._sock is None:
            self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the line protocol ----------------------------------------------------------------------
    def _readline(self) -> str:
        assert self._sock is not None
        deadline = time.monotonic() + self.timeout
        while b"\n" not in self._buf:
            if time.monotonic() > deadline:
                raise DashboardError(f"the UR dashboard server at {self.host}:{self.port} did not answer in {self.timeout} s")
            try:
                chunk = self._sock.recv(4096)
            except socket.timeout as e:
                raise DashboardError(
                    f"the UR dashboard server at {self.host}:{self.port} did not answer in {self.timeout} s") from e
            if not chunk:
                raise ConnectionError("the dashboard server closed the connection")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line.decode("utf-8", "replace").strip()

    def send(self, command: str) -> str:
        """Send one command line; return the reply line. Reconnects once if the socket broke."""
        with self._lock:
            for attempt in (0, 1):
                try:
                    if self._sock is None:
                        self._connect()
                    assert self._sock is not None
                    self._sock.sendall((command.strip() + "\n").encode())
                    return self._readline()
                except (OSError, ConnectionError) as e:
                    self._close()
                    if attempt:
                        raise DashboardError(f"dashboard command {command!r} failed: {e}") from e
        raise AssertionError("unreachable")

    # --- queries --------------------------------------------------------------------------------
    def polyscope_version(self) -> tuple[int, ...]:
        if self._version is None:
            self._version = _version_tuple(self.send("PolyscopeVersion"))
        return self._version

    def _value(self, command: str) -> str:
        reply = self.send(command)
        return reply.split(":", 1)[1].strip() if ":" in reply else reply

    def robot_mode(self) -> str:
        """e.g. RUNNING, IDLE, POWER_OFF."""
        return self._value("robotmode")

    def safety_mode(self) -> str:
        return self._value("safetymode")

    def safety_status(self) -> str:
        """e.g. NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP (falls back to safetymode on old PolyScope)."""
        reply = self.send("safetystatus")
        if reply.lower().startswith("could not understand"):
            return self.safety_mode()
        return reply.split(":", 1)[1].strip() if ":" in reply else reply

    def program_state(self) -> str:
        return self.send("programState")

    def running(self) -> bool:
        return "true" in self.send("running").lower()

    def is_in_remote_control(self) -> bool | None:
        """True/False on PolyScope >= 5.6; None where the controller has no local/remote mode (CB3, < 5.6)."""
        v = self.polyscope_version()
        if not (v[0] > 5 or (v[0] == 5 and v[1] >= 6)):
            return None
        reply = self.send("is in remote control")
        if reply.lower().startswith("could not understand"):
            return None
        return "true" in reply.lower()

    # --- actions --------------------------------------------------------------------------------
    def _expect(self, command: str, ok_prefix: str) -> str:
        reply = self.send(command)
        if not reply.lower().startswith(ok_prefix.lower()):
            raise DashboardError(f"dashboard {command!r} refused: {reply}")
        return reply

    def close_safety_popup(self) -> str:
        return self.send("close safety popup")

    def close_popup(self) -> str:
        return self.send("close popup")

    def unlock_protective_stop(self) -> str:
        """Raises DashboardError with the controller's reason (e.g. within 5 s of the stop)."""
        return self._expect("unlock protective stop", "Protective stop releasing")

    def play(self) -> str:
        return self._expect("play", "Starting program")

    def stop(self) -> str:
        return self._expect("stop", "Stopped")

    def power_on(self) -> str:
        return self._expect("power on", "Powering on")

    def power_off(self) -> str:
        return self._expect("power off", "Powering off")

    def brake_release(self) -> str:
        return self._expect("brake release", "Brake releasing")
